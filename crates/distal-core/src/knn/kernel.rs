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
//!
//! # Kernels
//!
//! The loops here exist once as scalar reference code ([`sq_dist_f64`],
//! [`refine_scalar`], [`dots_to_lower_bounds_scalar`]) and once written in
//! [`Lanes`] operations, which [`refine`] and [`dots_to_lower_bounds`] run
//! under the instruction set of the selected [`Arch`] (see `knn::simd`).
//! Every kernel computes the same values with the same operations in the
//! same order (lane by lane), so the argument above, and the error bounds
//! below, hold for each of them unchanged: the lower bounds are elementwise
//! f32 expressions, the rescoring is the reference's f64 sum with its eight
//! partial sums, and the vector filter scans only skip rows the reference's
//! test skips too.

use std::collections::BinaryHeap;
use std::time::{Duration, Instant};

use pulp::as_arrays;

use super::simd::{Arch, BoundCols, Lanes, RowScalars, f32_at_most};

/// Runs `$scalar` for the scalar kernel, and otherwise the pulp operation
/// `$op` (built from `$s`, the kernel's token) compiled for that kernel's
/// instruction set: one source for every x86 kernel.
macro_rules! dispatch {
    ($arch:expr, $scalar:expr, |$s:ident| $op:expr) => {
        match $arch {
            Arch::Scalar => $scalar,
            #[cfg(target_arch = "x86_64")]
            Arch::V3($s) => $s.vectorize($op),
            #[cfg(target_arch = "x86_64")]
            Arch::V4($s) => $s.vectorize($op),
        }
    };
}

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

/// Two-round filter-and-refine for one query (see the module docs), with
/// the kernel of `arch`.
///
/// `lb[j]` must be a guaranteed lower bound of the squared distance of row
/// `j`; `rows` is the (N, d) row-major matrix whose exact distances to `q` are
/// wanted. With `limit = Some(L)`, gives up (cheaply, before rescoring) when
/// more than `L` rows survive the filter. The caller guarantees that at least
/// `k` rows are not excluded. With `rescore_time`, the time spent in exact
/// rescoring is added to it (the profile of `distal bench knn --profile`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn refine(
    arch: Arch,
    lb: &[f32],
    q: &[f32],
    rows: &[f32],
    d: usize,
    k: usize,
    exclusion: Option<Exclusion<'_>>,
    limit: Option<usize>,
    rescore_time: Option<&mut Duration>,
) -> Refined {
    dispatch!(
        arch,
        refine_scalar(lb, q, rows, d, k, exclusion, limit, rescore_time),
        |s| RefineOp {
            lanes: s,
            lb,
            q,
            rows,
            d,
            k,
            exclusion,
            limit,
            timer: rescore_time,
        }
    )
}

/// [`refine_lanes`] as the operation pulp's `vectorize` compiles for a
/// kernel's instruction set: a struct whose `call` is `#[inline(always)]`,
/// so that the whole loop nest is inlined into the target-feature function
/// (see [`rescore`]).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct RefineOp<'a, L> {
    lanes: L,
    lb: &'a [f32],
    q: &'a [f32],
    rows: &'a [f32],
    d: usize,
    k: usize,
    exclusion: Option<Exclusion<'a>>,
    limit: Option<usize>,
    timer: Option<&'a mut Duration>,
}

impl<L: Lanes> pulp::NullaryFnOnce for RefineOp<'_, L> {
    type Output = Refined;

    #[inline(always)]
    fn call(self) -> Refined {
        refine_lanes(
            self.lanes,
            self.lb,
            self.q,
            self.rows,
            self.d,
            self.k,
            self.exclusion,
            self.limit,
            self.timer,
        )
    }
}

/// Runs `f`, adding its duration to `timer` if there is one.
#[inline(always)]
fn timed<R>(timer: &mut Option<&mut Duration>, f: impl FnOnce() -> R) -> R {
    match timer {
        None => f(),
        Some(acc) => {
            let t = Instant::now();
            let r = f();
            **acc += t.elapsed();
            r
        }
    }
}

/// [`refine`] in scalar code: the reference every kernel must equal.
#[allow(clippy::too_many_arguments)]
pub(crate) fn refine_scalar(
    lb: &[f32],
    q: &[f32],
    rows: &[f32],
    d: usize,
    k: usize,
    exclusion: Option<Exclusion<'_>>,
    limit: Option<usize>,
    mut rescore_time: Option<&mut Duration>,
) -> Refined {
    let n = lb.len();
    let allowed = |j: usize| exclusion.is_none_or(|e| !e.excluded(j));

    // Round 1: the m smallest lower bounds (a bounded max-heap).
    let m = (2 * k).max(k + 8).min(n);
    let mut heap: BinaryHeap<(OrdF32, u32)> = BinaryHeap::with_capacity(m + 1);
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
        let dist = timed(&mut rescore_time, || {
            sq_dist_f64(q, &rows[j * d..(j + 1) * d])
        });
        top.push(dist, j as u32);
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
            let dist = timed(&mut rescore_time, || {
                sq_dist_f64(q, &rows[j * d..(j + 1) * d])
            });
            top.push(dist, j as u32);
            rescored += 1;
        }
    }
    Refined::Done(top.into_items(), rescored)
}

/// Rows per vector test of the filter scans.
const SCAN: usize = 32;

/// `lanes.sq_dist`, timed into `timer` if there is one.
///
/// The dispatched code below calls no closures that hold vector code: pulp
/// compiles a kernel's loops for its instruction set only where they are
/// inlined into its `vectorize` call, and a closure is a function of its own
/// (compiled for baseline x86-64, where every intrinsic becomes a call).
/// Every helper is `#[inline(always)]` instead.
#[inline(always)]
fn rescore<L: Lanes>(lanes: L, timer: &mut Option<&mut Duration>, q: &[f32], row: &[f32]) -> f64 {
    match timer {
        None => lanes.sq_dist(q, row),
        Some(acc) => {
            let t = Instant::now();
            let r = lanes.sq_dist(q, row);
            **acc += t.elapsed();
            r
        }
    }
}

#[inline(always)]
fn allowed(exclusion: Option<Exclusion<'_>>, j: usize) -> bool {
    exclusion.is_none_or(|e| !e.excluded(j))
}

/// Round 1's step for row `j` once the heap is full: the reference's
/// `v < largest kept && allowed(j)` test and replacement.
#[inline(always)]
fn heap_offer(
    heap: &mut BinaryHeap<(OrdF32, u32)>,
    lb: &[f32],
    j: usize,
    exclusion: Option<Exclusion<'_>>,
) {
    let v = lb[j];
    if v < heap.peek().map_or(f32::INFINITY, |t| t.0.0) && allowed(exclusion, j) {
        heap.pop();
        heap.push((OrdF32(v), j as u32));
    }
}

/// What round 2 shares between rows.
struct Round2<'a, L> {
    lanes: L,
    lb: &'a [f32],
    q: &'a [f32],
    rows: &'a [f32],
    d: usize,
    exclusion: Option<Exclusion<'a>>,
    first: &'a [u32],
}

impl<L: Lanes> Round2<'_, L> {
    /// Round 2's step for row `j`: the reference's test and rescoring.
    #[inline(always)]
    fn visit(
        &self,
        top: &mut TopK,
        j: usize,
        rescored: &mut usize,
        timer: &mut Option<&mut Duration>,
    ) {
        if f64::from(self.lb[j]) <= top.threshold()
            && allowed(self.exclusion, j)
            && self.first.binary_search(&(j as u32)).is_err()
        {
            let d = self.d;
            let dist = rescore(self.lanes, timer, self.q, &self.rows[j * d..(j + 1) * d]);
            top.push(dist, j as u32);
            *rescored += 1;
        }
    }
}

/// [`refine_scalar`] in [`Lanes`] operations: the same decisions in the same
/// order. Each scan tests [`SCAN`] lower bounds at once against the
/// threshold at that moment and re-tests the flagged rows one by one
/// exactly as the reference does; the threshold (the heap's largest kept
/// bound in round 1, the k-th rescored distance in round 2) only shrinks,
/// so a row not flagged fails the reference's test as well.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn refine_lanes<L: Lanes>(
    lanes: L,
    lb: &[f32],
    q: &[f32],
    rows: &[f32],
    d: usize,
    k: usize,
    exclusion: Option<Exclusion<'_>>,
    limit: Option<usize>,
    mut timer: Option<&mut Duration>,
) -> Refined {
    let n = lb.len();

    // Round 1: the m smallest lower bounds (a bounded max-heap). First the
    // heap is filled with the first m allowed rows, then each row below its
    // largest replaces it.
    let m = (2 * k).max(k + 8).min(n);
    let mut heap: BinaryHeap<(OrdF32, u32)> = BinaryHeap::with_capacity(m + 1);
    let mut start = 0;
    while start < n && heap.len() < m {
        if allowed(exclusion, start) {
            heap.push((OrdF32(lb[start]), start as u32));
        }
        start += 1;
    }
    if heap.len() == m {
        let (chunks, tail) = as_arrays::<SCAN, f32>(&lb[start..]);
        for (c, chunk) in chunks.iter().enumerate() {
            let largest = heap.peek().map_or(f32::INFINITY, |t| t.0.0);
            let mut mask = lanes.mask_lt(chunk, largest);
            while mask != 0 {
                let j = start + SCAN * c + mask.trailing_zeros() as usize;
                heap_offer(&mut heap, lb, j, exclusion);
                mask &= mask - 1;
            }
        }
        for j in n - tail.len()..n {
            heap_offer(&mut heap, lb, j, exclusion);
        }
    }
    let mut first: Vec<u32> = heap.into_iter().map(|(_, j)| j).collect();
    first.sort_unstable();
    let mut top = TopK::new(k);
    for &j in &first {
        let j = j as usize;
        let dist = rescore(lanes, &mut timer, q, &rows[j * d..(j + 1) * d]);
        top.push(dist, j as u32);
    }
    let mut rescored = first.len();
    debug_assert!(top.len() == k, "caller guarantees k usable rows");

    // Round 2: every other row whose lower bound does not exceed τ.
    // `v <= f32_at_most(τ)` is the reference's `f64::from(v) <= τ`.
    let (chunks, tail) = as_arrays::<SCAN, f32>(lb);
    if let Some(limit) = limit {
        let tau = f32_at_most(top.threshold());
        let mut survivors = 0usize;
        for chunk in chunks {
            survivors += lanes.mask_le(chunk, tau).count_ones() as usize;
            if survivors > limit {
                return Refined::TooManyCandidates;
            }
        }
        survivors += tail.iter().filter(|&&v| v <= tau).count();
        if survivors > limit {
            return Refined::TooManyCandidates;
        }
    }
    let r2 = Round2 {
        lanes,
        lb,
        q,
        rows,
        d,
        exclusion,
        first: &first,
    };
    for (c, chunk) in chunks.iter().enumerate() {
        let mut mask = lanes.mask_le(chunk, f32_at_most(top.threshold()));
        while mask != 0 {
            let j = SCAN * c + mask.trailing_zeros() as usize;
            r2.visit(&mut top, j, &mut rescored, &mut timer);
            mask &= mask - 1;
        }
    }
    for j in n - tail.len()..n {
        r2.visit(&mut top, j, &mut rescored, &mut timer);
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

/// Columns of `dst` (rows of `rhs`) per product in [`gemm_abt`].
///
/// One product over all N rows streams the whole matrix past a block of
/// queries that does not stay in cache; slices of 1024 rows (4.5 MiB at
/// d = 1152) do. Measured with faer 0.24 on AMD EPYC Zen 3 (AVX2), one
/// thread, d = 1152, N = 100k: 62 GFLOP/s for 83 queries over all rows,
/// 69–71 over 1024–2048-row slices, and 78 for 167 queries over 1024 rows
/// (docs/PERFORMANCE.md, "The GEMM's shape").
pub(crate) const GEMM_COLS: usize = 1024;

/// `dst ← lhs · rhsᵀ` for row-major `lhs` (m, d) and `rhs` (n, d), into the
/// row-major (m, n) `dst`, on the calling thread (parallelism is outside),
/// as products over [`GEMM_COLS`] columns at a time. Each entry is one
/// length-`d` dot product in any case, so the error bounds of
/// [`full_bound_coeff`] and [`pca_bound_coeff`] hold however it is sliced.
pub(crate) fn gemm_abt(dst: &mut [f32], lhs: &[f32], rhs: &[f32], m: usize, n: usize, d: usize) {
    use faer::{Accum, MatMut, MatRef, Par, linalg::matmul::matmul};
    let a = MatRef::from_row_major_slice(lhs, m, d);
    let mut c = MatMut::from_row_major_slice_mut(dst, m, n);
    for start in (0..n).step_by(GEMM_COLS) {
        let cols = GEMM_COLS.min(n - start);
        let b = MatRef::from_column_major_slice(&rhs[start * d..(start + cols) * d], d, cols);
        matmul(
            c.as_mut().subcols_mut(start, cols),
            Accum::Replace,
            a,
            b,
            1.0f32,
            Par::Seq,
        );
    }
}

/// Turns a block of dot products `g = q·x` into guaranteed lower bounds of
/// `‖q − x‖²`, in place: `lb = ‖q‖² + ‖x‖² − 2g + extra − c·(s_q + s_x)²`,
/// where `extra(i, j)` is an additional non-negative term (the PCA residual
/// bound) or zero; with the kernel of `arch`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dots_to_lower_bounds(
    arch: Arch,
    block: &mut [f32],
    n: usize,
    q_norm2: &[f32],
    x_norm2: &[f32],
    q_scale: &[f32],
    x_scale: &[f32],
    coeff: f32,
    residual: Option<(&[f32], &[f32])>,
) {
    let q_rho = residual.map(|(q_rho, _)| q_rho);
    let x = BoundCols {
        norm2: x_norm2,
        scale: x_scale,
        rho: residual.map(|(_, x_rho)| x_rho),
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (q_rho, x);
    dispatch!(
        arch,
        dots_to_lower_bounds_scalar(
            block, n, q_norm2, x_norm2, q_scale, x_scale, coeff, residual,
        ),
        |s| BoundsOp {
            lanes: s,
            block,
            n,
            q_norm2,
            q_scale,
            q_rho,
            x,
            coeff,
        }
    )
}

/// [`bounds_lanes`] as a pulp operation (see [`RefineOp`]).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct BoundsOp<'a, L> {
    lanes: L,
    block: &'a mut [f32],
    n: usize,
    q_norm2: &'a [f32],
    q_scale: &'a [f32],
    q_rho: Option<&'a [f32]>,
    x: BoundCols<'a>,
    coeff: f32,
}

impl<L: Lanes> pulp::NullaryFnOnce for BoundsOp<'_, L> {
    type Output = ();

    #[inline(always)]
    fn call(self) {
        bounds_lanes(
            self.lanes,
            self.block,
            self.n,
            self.q_norm2,
            self.q_scale,
            self.x,
            self.coeff,
            self.q_rho,
        );
    }
}

/// [`dots_to_lower_bounds`] row by row in [`Lanes`] operations.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn bounds_lanes<L: Lanes>(
    lanes: L,
    block: &mut [f32],
    n: usize,
    q_norm2: &[f32],
    q_scale: &[f32],
    x: BoundCols<'_>,
    coeff: f32,
    q_rho: Option<&[f32]>,
) {
    for (i, row) in block.chunks_exact_mut(n).enumerate() {
        let q = RowScalars {
            norm2: q_norm2[i],
            scale: q_scale[i],
            rho: q_rho.map(|r| r[i]),
        };
        lanes.bounds_row(row, q, x, coeff);
    }
}

/// [`dots_to_lower_bounds`] in scalar code: the reference.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dots_to_lower_bounds_scalar(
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

    /// Every arch this CPU runs other than scalar (the others print a line).
    fn archs() -> Vec<(crate::knn::Kernel, Arch)> {
        let mut v = Vec::new();
        for k in crate::knn::Kernel::ALL.into_iter().skip(1) {
            match Arch::new(k) {
                Some(a) => v.push((k, a)),
                None => println!("skipped: kernel {k} (this CPU cannot run it)"),
            }
        }
        v
    }

    fn sq_dist_with(arch: Arch, a: &[f32], b: &[f32]) -> f64 {
        dispatch!(arch, sq_dist_f64(a, b), |s| || s.sq_dist(a, b))
    }

    fn rand_vec(rng: &mut rand_chacha::ChaCha8Rng, len: usize, scale: f32) -> Vec<f32> {
        use rand::RngExt;
        (0..len)
            .map(|_| scale * rng.random_range(-1.0f32..1.0))
            .collect()
    }

    #[test]
    fn sq_dist_kernels_are_bit_identical() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for (kernel, arch) in archs() {
            for len in (0..80).chain([1151, 1152, 1153]) {
                for scale in [1e-3f32, 1.0, 3e4] {
                    let a = rand_vec(&mut rng, len, scale);
                    let mut b = rand_vec(&mut rng, len, scale);
                    b.iter_mut().zip(&a).for_each(|(y, x)| *y += 100.0 * x);
                    let want = sq_dist_f64(&a, &b);
                    let got = sq_dist_with(arch, &a, &b);
                    assert_eq!(
                        want.to_bits(),
                        got.to_bits(),
                        "{kernel} len {len}: {want} vs {got}"
                    );
                }
            }
        }
    }

    #[test]
    fn lower_bound_kernels_are_bit_identical() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        for (kernel, arch) in archs() {
            for n in [1usize, 7, 8, 15, 16, 17, 33, 100] {
                let mb = 3;
                let g = rand_vec(&mut rng, mb * n, 50.0);
                let qn: Vec<f32> = rand_vec(&mut rng, mb, 100.0)
                    .iter()
                    .map(|v| v.abs())
                    .collect();
                let xn: Vec<f32> = rand_vec(&mut rng, n, 100.0)
                    .iter()
                    .map(|v| v.abs())
                    .collect();
                let qs: Vec<f32> = qn.iter().map(|v| v.sqrt()).collect();
                let xs: Vec<f32> = xn.iter().map(|v| v.sqrt()).collect();
                let qr: Vec<f32> = rand_vec(&mut rng, mb, 3.0)
                    .iter()
                    .map(|v| v.abs())
                    .collect();
                let xr: Vec<f32> = rand_vec(&mut rng, n, 3.0).iter().map(|v| v.abs()).collect();
                // Coefficients up to where the error term is as large as the
                // rest, so that any reordering of the arithmetic shows.
                for coeff in [1.5e-4, 0.37, 3.1] {
                    for residual in [None, Some((&qr[..], &xr[..]))] {
                        let mut want = g.clone();
                        dots_to_lower_bounds(
                            Arch::Scalar,
                            &mut want,
                            n,
                            &qn,
                            &xn,
                            &qs,
                            &xs,
                            coeff,
                            residual,
                        );
                        let mut got = g.clone();
                        dots_to_lower_bounds(
                            arch, &mut got, n, &qn, &xn, &qs, &xs, coeff, residual,
                        );
                        let wb: Vec<u32> = want.iter().map(|v| v.to_bits()).collect();
                        let gb: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
                        assert_eq!(
                            wb,
                            gb,
                            "{kernel} n {n} coeff {coeff} residual {}",
                            residual.is_some()
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn refine_kernels_make_the_same_decisions() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let d = 13;
        for (kernel, arch) in archs() {
            for (n, tight) in [1usize, 20, 31, 32, 33, 64, 65, 500]
                .into_iter()
                .flat_map(|n| [(n, true), (n, false)])
            {
                // Small integers: many rows at exactly the same distance.
                let rows: Vec<f32> = (0..n * d).map(|_| rng.random_range(0..3) as f32).collect();
                let q: Vec<f32> = (0..d).map(|_| rng.random_range(0..3) as f32).collect();
                // Valid lower bounds: the distance itself rounded down to f32
                // (so bounds equal the threshold, where `<` and `<=` differ),
                // or that minus a coarse slack (many ties among the bounds).
                let lb: Vec<f32> = (0..n)
                    .map(|j| {
                        let t = f32_at_most(sq_dist_f64(&q, &rows[j * d..(j + 1) * d]));
                        if tight {
                            t
                        } else {
                            t - rng.random_range(0..3) as f32
                        }
                    })
                    .collect();
                let groups: Vec<i64> = (0..n as i64).map(|j| j % 5).collect();
                for k in [1, 2.min(n), 4.min(n), n.min(12)] {
                    for excl in [None, Some(2i64)] {
                        let exclusion = excl.map(|g| Exclusion {
                            groups: &groups,
                            query_group: g,
                        });
                        let usable =
                            n - exclusion.map_or(0, |e| (0..n).filter(|&j| e.excluded(j)).count());
                        if usable < k {
                            continue;
                        }
                        for limit in [None, Some(0), Some(k + 2), Some(n)] {
                            let a =
                                refine(Arch::Scalar, &lb, &q, &rows, d, k, exclusion, limit, None);
                            let mut t = Duration::ZERO;
                            let b =
                                refine(arch, &lb, &q, &rows, d, k, exclusion, limit, Some(&mut t));
                            let what =
                                format!("{kernel} n {n} k {k} excl {excl:?} limit {limit:?}");
                            match (a, b) {
                                (Refined::Done(ia, ra), Refined::Done(ib, rb)) => {
                                    assert_eq!(ra, rb, "{what}: rescored");
                                    let ia: Vec<(u64, u32)> =
                                        ia.iter().map(|(d, r)| (d.to_bits(), *r)).collect();
                                    let ib: Vec<(u64, u32)> =
                                        ib.iter().map(|(d, r)| (d.to_bits(), *r)).collect();
                                    assert_eq!(ia, ib, "{what}: neighbours");
                                }
                                (Refined::TooManyCandidates, Refined::TooManyCandidates) => {}
                                _ => panic!("{what}: one gave up, the other did not"),
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn sq_dist_is_exact_on_small_integers() {
        let a: Vec<f32> = (0..37).map(|i| i as f32).collect();
        let b: Vec<f32> = (0..37).map(|i| (2 * i) as f32).collect();
        let want: f64 = (0..37).map(|i| (i * i) as f64).sum();
        assert_eq!(sq_dist_f64(&a, &b), want);
    }
}
