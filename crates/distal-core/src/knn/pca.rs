//! A principal subspace used only to *prune* candidates.
//!
//! For an orthonormal `P` (r × d) and centred vectors `c`, with `y = P·c` and
//! residual norm `ρ = ‖c − Pᵀy‖`,
//!
//! `‖c_q − c_x‖² = ‖y_q − y_x‖² + ‖res_q − res_x‖² ≥ ‖y_q − y_x‖² + (ρ_q − ρ_x)²`
//!
//! (the triangle inequality on the residuals). On embedding-like data most of
//! the spread lives in a few directions, so this cheap r-dimensional bound
//! rules out almost every row; the survivors are rescored exactly. The basis
//! only changes how much is pruned, never the result.

use faer::{Accum, Mat, MatRef, Par, Side, linalg::matmul::matmul};
use rand::SeedableRng;
use rayon::prelude::*;

use crate::error::{Result, invalid};

/// Rows used to estimate the covariance (the basis needs no more).
const FIT_ROWS: usize = 16_384;
/// Rows projected per GEMM call.
const CHUNK: usize = 2048;

/// The projected index.
#[derive(Debug, Clone)]
pub(crate) struct Pca {
    /// Number of principal directions.
    pub r: usize,
    /// (r, d) row-major, orthonormal rows (f64).
    pub basis: Vec<f64>,
    /// (N, r) row-major projections, rounded to f32.
    pub proj: Vec<f32>,
    /// ‖proj row‖² of the rounded projections.
    pub proj_norm2: Vec<f32>,
    /// Residual norms ρ, rounded to f32.
    pub resid: Vec<f32>,
}

/// Fits an r-dimensional principal basis on (a seeded sample of) the centred
/// rows and returns `(basis, explained_variance_fraction)`.
pub(crate) fn fit_basis(
    centered: &[f32],
    n: usize,
    d: usize,
    r: usize,
    seed: u64,
) -> Result<(Vec<f64>, f64)> {
    if r == 0 || r > d {
        return Err(invalid(format!("PCA dimension {r} must be in 1..={d}")));
    }
    let rows: Vec<usize> = if n > FIT_ROWS {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let mut v = rand::seq::index::sample(&mut rng, n, FIT_ROWS).into_vec();
        v.sort_unstable();
        v
    } else {
        (0..n).collect()
    };
    let s = rows.len();
    let mut sample = Vec::with_capacity(s * d);
    for &i in &rows {
        sample.extend_from_slice(&centered[i * d..(i + 1) * d]);
    }
    // Covariance (up to a factor) in f32: the basis needs no more precision.
    let x = MatRef::from_row_major_slice(&sample, s, d);
    let mut cov = Mat::<f32>::zeros(d, d);
    matmul(
        cov.as_mut(),
        Accum::Replace,
        x.transpose(),
        x,
        1.0f32,
        Par::rayon(0),
    );
    let cov64 = Mat::<f64>::from_fn(d, d, |i, j| f64::from(cov[(i, j)]));
    let evd = cov64
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| invalid(format!("PCA eigendecomposition failed: {e:?}")))?;
    let u = evd.U();
    let vals = evd.S().column_vector();
    let total: f64 = (0..d).map(|i| vals[i].max(0.0)).sum();
    let kept: f64 = (d - r..d).map(|i| vals[i].max(0.0)).sum();
    let mut basis = vec![0f64; r * d];
    for (row, col) in (d - r..d).rev().enumerate() {
        for i in 0..d {
            basis[row * d + i] = u[(i, col)];
        }
    }
    let explained = if total > 0.0 { kept / total } else { 1.0 };
    Ok((basis, explained))
}

/// Projects rows onto the basis: returns `(proj f32 (n, r), ‖proj‖² f32, ρ f32)`.
///
/// Centring and projection run in f64 (`c = x − mean` is exact there), so
/// the only f32 error left is the final rounding, which the search's bound
/// accounts for.
pub(crate) fn project(
    rows: &[f32],
    mean: &[f32],
    n: usize,
    d: usize,
    basis: &[f64],
    r: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut proj = vec![0f32; n * r];
    let mut norm2 = vec![0f32; n];
    let mut resid = vec![0f32; n];
    let p = MatRef::from_row_major_slice(basis, r, d);
    proj.par_chunks_mut(CHUNK * r)
        .zip(norm2.par_chunks_mut(CHUNK))
        .zip(resid.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(ci, ((proj_c, norm_c), resid_c))| {
            let start = ci * CHUNK;
            let len = norm_c.len();
            let mut c = vec![0f64; len * d];
            let mut c_norm2 = vec![0f64; len];
            for (i, (crow, cn)) in c.chunks_exact_mut(d).zip(c_norm2.iter_mut()).enumerate() {
                let x = &rows[(start + i) * d..(start + i + 1) * d];
                let mut s = 0.0;
                for ((ci, &xi), &mi) in crow.iter_mut().zip(x).zip(mean) {
                    *ci = f64::from(xi) - f64::from(mi);
                    s += *ci * *ci;
                }
                *cn = s;
            }
            let cm = MatRef::from_row_major_slice(&c, len, d);
            let mut y = Mat::<f64>::zeros(len, r);
            matmul(
                y.as_mut(),
                Accum::Replace,
                cm,
                p.transpose(),
                1.0f64,
                Par::Seq,
            );
            for i in 0..len {
                let mut yn = 0.0;
                let mut yn32 = 0.0f64;
                for j in 0..r {
                    let v = y[(i, j)];
                    yn += v * v;
                    let v32 = v as f32;
                    proj_c[i * r + j] = v32;
                    yn32 += f64::from(v32) * f64::from(v32);
                }
                norm_c[i] = yn32 as f32;
                resid_c[i] = (c_norm2[i] - yn).max(0.0).sqrt() as f32;
            }
        });
    (proj, norm2, resid)
}
