//! The inner loops of the exact search: bounded lower bounds from a GEMM,
//! exact rescoring, and the two-round filter-and-refine selection.
//!
//! # Why the result is exact
//!
//! Every candidate generator in this module produces, for one query and every
//! indexed row `j`, a value `lb[j]` that is **guaranteed** to be at most the
//! true squared distance `D_j = ‖q − x_j‖²` (a rigorous floating-point error
//! bound is subtracted; see [`full_bound_coeff`] and [`pca_bound_coeff`]).
//! [`refine`] then
//! 1. rescores exactly (in f64, directly as Σ(q − x)²) the `m` rows with the
//!    smallest `lb`, which gives an upper bound `τ` on the true k-th distance;
//! 2. rescores every other row with `lb[j] ≤ τ`.
//!
//! A row skipped in step 2 has `D_j ≥ lb[j] > τ ≥` the true k-th distance, so
//! it cannot be among the k nearest. The k returned rows are therefore the
//! exact k nearest under f64 distances, ties broken by the lower row.

/// Unit roundoff of f32 (2⁻²⁴).
pub(crate) const U32: f64 = 5.960_464_477_539_063e-8;

/// Coefficient `c` of the bound `|approx − D| ≤ c·(‖c_q‖ + ‖c_x‖)²` for the
/// full-dimensional f32 GEMM path on centred vectors of dimension `d`.
///
/// The terms (with `S = ‖c_q‖ + ‖c_x‖`, `u` the f32 unit roundoff):
/// - rounding the centred inputs to f32 moves `D` by at most `2uS² + u²S²`;
/// - the f32 dot product of length `d` errs by at most `γ_d‖c_q‖‖c_x‖ ≤ γ_d S²/4`,
///   so `−2q·x` errs by at most `γ_d S²/2` (`γ_d = du/(1 − du)`), whatever
///   the summation order of the GEMM;
/// - the two squared norms are rounded to f32 (`≤ uS²` together), and the
///   four f32 additions forming `approx` add at most `4u·2S²`.
///
/// The sum is below `(d/2 + 12)·u·S²`; we use `1.5·(d + 32)·u`, about three
/// times that, and the result stays exact however loose the bound is: a looser
/// bound only rescores a few more candidates.
pub(crate) fn full_bound_coeff(d: usize) -> f32 {
    (1.5 * (d as f64 + 32.0) * U32) as f32
}

/// Coefficient of the same bound for the PCA lower bound
/// `‖y_q − y_x‖² + (ρ_q − ρ_x)²` with `r` projected dimensions.
///
/// The projections `y = P·c` and residual norms `ρ` are computed in f64 with
/// an orthonormal `P` (error ≲ 1e-14·S², and at most ~1e-7·S in `ρ` where the
/// residual is tiny, hence the `2e-6` term); they are rounded to f32 and the
/// reduced distance is formed by an f32 GEMM of length `r`, bounded as in
/// [`full_bound_coeff`].
pub(crate) fn pca_bound_coeff(r: usize) -> f32 {
    (1.5 * (r as f64 + 32.0) * U32 + 2e-6) as f32
}

/// Exact squared distance `Σ (a_i − b_i)²`, accumulated in f64.
///
/// Each difference of two f32 values is exact in f64; the sum carries a
/// relative error of at most `d·2⁻⁵³`, far below what f32 inputs can resolve.
#[inline]
pub(crate) fn sq_dist_f64(a: &[f32], b: &[f32]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0f64; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            let t = f64::from(x[i]) - f64::from(y[i]);
            acc[i] += t * t;
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        let t = f64::from(*x) - f64::from(*y);
        s += t * t;
    }
    s
}

/// The k best (smallest squared distance, then lowest row) seen so far.
#[derive(Debug, Clone)]
pub(crate) struct TopK {
    k: usize,
    /// Sorted ascending by `(dist, row)`.
    items: Vec<(f64, u32)>,
}

impl TopK {
    pub(crate) fn new(k: usize) -> Self {
        Self {
            k,
            items: Vec::with_capacity(k + 1),
        }
    }

    /// Current k-th distance, or +inf while fewer than k are held.
    #[inline]
    pub(crate) fn threshold(&self) -> f64 {
        if self.items.len() < self.k {
            f64::INFINITY
        } else {
            self.items[self.k - 1].0
        }
    }

    #[inline]
    pub(crate) fn push(&mut self, dist: f64, row: u32) {
        let key = (dist, row);
        if self.items.len() == self.k {
            let last = self.items[self.k - 1];
            if (key.0, key.1) >= (last.0, last.1) {
                return;
            }
        }
        let pos = self
            .items
            .partition_point(|&(d, r)| (d, r) < (key.0, key.1));
        self.items.insert(pos, key);
        self.items.truncate(self.k);
    }

    pub(crate) fn len(&self) -> usize {
        self.items.len()
    }

    pub(crate) fn into_items(self) -> Vec<(f64, u32)> {
        self.items
    }
}

/// Which indexed rows a query may not use as neighbours.
#[derive(Clone, Copy)]
pub(crate) struct Exclusion<'a> {
    /// Group (episode) of each indexed row.
    pub groups: &'a [i64],
    /// The query's own group; rows of this group are skipped.
    pub query_group: i64,
}

impl Exclusion<'_> {
    #[inline]
    fn excluded(&self, j: usize) -> bool {
        self.groups[j] == self.query_group
    }
}

/// What [`refine`] concluded for one query.
pub(crate) enum Refined {
    /// The exact k nearest, ascending, and how many rows were rescored.
    Done(Vec<(f64, u32)>, usize),
    /// The bound was too loose: more than the allowed candidates survived.
    TooManyCandidates,
}

/// Two-round filter-and-refine for one query (see the module docs).
///
/// `lb[j]` must be a guaranteed lower bound of the squared distance of row
/// `j`; `rows` is the (N, d) row-major matrix whose exact distances to `q` are
/// wanted. With `limit = Some(L)`, gives up (cheaply, before rescoring) when
/// more than `L` rows survive the filter. The caller guarantees that at least
/// `k` rows are not excluded.
pub(crate) fn refine(
    lb: &[f32],
    q: &[f32],
    rows: &[f32],
    d: usize,
    k: usize,
    exclusion: Option<Exclusion<'_>>,
    limit: Option<usize>,
) -> Refined {
    let n = lb.len();
    let allowed = |j: usize| exclusion.is_none_or(|e| !e.excluded(j));

    // Round 1: the m smallest lower bounds (a bounded max-heap).
    let m = (2 * k).max(k + 8).min(n);
    let mut heap: std::collections::BinaryHeap<(OrdF32, u32)> =
        std::collections::BinaryHeap::with_capacity(m + 1);
    for (j, &v) in lb.iter().enumerate() {
        if heap.len() < m {
            if allowed(j) {
                heap.push((OrdF32(v), j as u32));
            }
        } else if v < heap.peek().map_or(f32::INFINITY, |t| t.0.0) && allowed(j) {
            heap.pop();
            heap.push((OrdF32(v), j as u32));
        }
    }
    let mut first: Vec<u32> = heap.into_iter().map(|(_, j)| j).collect();
    first.sort_unstable();
    let mut top = TopK::new(k);
    for &j in &first {
        let j = j as usize;
        top.push(sq_dist_f64(q, &rows[j * d..(j + 1) * d]), j as u32);
    }
    let mut rescored = first.len();
    debug_assert!(top.len() == k, "caller guarantees k usable rows");

    // Round 2: every other row whose lower bound does not exceed τ.
    let tau = top.threshold();
    if let Some(limit) = limit {
        let survivors = lb.iter().filter(|&&v| f64::from(v) <= tau).count();
        if survivors > limit {
            return Refined::TooManyCandidates;
        }
    }
    for (j, &v) in lb.iter().enumerate() {
        // τ only shrinks as better rows arrive, so test against the current one.
        if f64::from(v) <= top.threshold()
            && allowed(j)
            && first.binary_search(&(j as u32)).is_err()
        {
            top.push(sq_dist_f64(q, &rows[j * d..(j + 1) * d]), j as u32);
            rescored += 1;
        }
    }
    Refined::Done(top.into_items(), rescored)
}

/// f32 with a total order (NaN never occurs: inputs are checked finite).
#[derive(Clone, Copy, PartialEq)]
struct OrdF32(f32);
impl Eq for OrdF32 {}
impl PartialOrd for OrdF32 {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for OrdF32 {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// `dst ← lhs · rhsᵀ` for row-major `lhs` (m, d) and `rhs` (n, d), into the
/// row-major (m, n) `dst`, on the calling thread (parallelism is outside).
pub(crate) fn gemm_abt(dst: &mut [f32], lhs: &[f32], rhs: &[f32], m: usize, n: usize, d: usize) {
    use faer::{Accum, MatMut, MatRef, Par, linalg::matmul::matmul};
    let a = MatRef::from_row_major_slice(lhs, m, d);
    let b = MatRef::from_column_major_slice(rhs, d, n);
    let c = MatMut::from_row_major_slice_mut(dst, m, n);
    matmul(c, Accum::Replace, a, b, 1.0f32, Par::Seq);
}

/// Turns a block of dot products `g = q·x` into guaranteed lower bounds of
/// `‖q − x‖²`, in place: `lb = ‖q‖² + ‖x‖² − 2g + extra − c·(s_q + s_x)²`,
/// where `extra(i, j)` is an additional non-negative term (the PCA residual
/// bound) or zero.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dots_to_lower_bounds(
    block: &mut [f32],
    n: usize,
    q_norm2: &[f32],
    x_norm2: &[f32],
    q_scale: &[f32],
    x_scale: &[f32],
    coeff: f32,
    residual: Option<(&[f32], &[f32])>,
) {
    for (i, row) in block.chunks_exact_mut(n).enumerate() {
        let (qn, qs) = (q_norm2[i], q_scale[i]);
        match residual {
            None => {
                for ((g, &xn), &xs) in row.iter_mut().zip(x_norm2).zip(x_scale) {
                    let s = qs + xs;
                    *g = (qn + xn) - 2.0 * *g - coeff * s * s;
                }
            }
            Some((q_rho, x_rho)) => {
                let qr = q_rho[i];
                for (((g, &xn), &xs), &xr) in row.iter_mut().zip(x_norm2).zip(x_scale).zip(x_rho) {
                    let s = qs + xs;
                    let dr = qr - xr;
                    *g = (qn + xn) - 2.0 * *g + dr * dr - coeff * s * s;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topk_orders_by_distance_then_row() {
        let mut t = TopK::new(3);
        for (d, r) in [(2.0, 5), (1.0, 9), (2.0, 1), (0.5, 7), (2.0, 0)] {
            t.push(d, r);
        }
        assert_eq!(t.into_items(), vec![(0.5, 7), (1.0, 9), (2.0, 0)]);
    }

    #[test]
    fn sq_dist_is_exact_on_small_integers() {
        let a: Vec<f32> = (0..37).map(|i| i as f32).collect();
        let b: Vec<f32> = (0..37).map(|i| (2 * i) as f32).collect();
        let want: f64 = (0..37).map(|i| (i * i) as f64).sum();
        assert_eq!(sq_dist_f64(&a, &b), want);
    }
}
