//! The Mahalanobis detector: per-class (per-task) means, a tied covariance
//! with Ledoit-Wolf shrinkage, and the distance of a frame's features to its
//! own class mean (or to the nearest class mean).
//!
//! # Conventions
//!
//! * **The distance is not squared**: `d(x) = sqrt((x − μ)ᵀ Σ⁻¹ (x − μ))`, as
//!   the authors' `compute_mahalanobis_np` (`distal/rewards/maha_stats.py`,
//!   `distal/compute_maha_stats.py`) returns `np.sqrt(sum(diff @ cov_inv *
//!   diff))`. [`Mahalanobis::squared_distances`] gives the square.
//! * **Class-conditional** ([`MahalanobisMode::ClassConditional`], the
//!   default): the paper's "class-conditional Mahalanobis distance" (Lee et
//!   al. 2018) with the task as the class: one mean per class, one *tied*
//!   (pooled within-class) covariance `Σ`, and by default the distance to the
//!   frame's own class mean ([`ScoreTarget::OwnClass`]);
//!   [`ScoreTarget::MinOverClasses`] takes Lee et al.'s minimum over classes.
//! * **Single Gaussian** ([`MahalanobisMode::SingleGaussian`]): the authors'
//!   code fits one mean and one covariance to all reference frames
//!   (`fit_gaussian_from_dataset`); class ids are then ignored.
//! * **Ledoit-Wolf** ([`CovarianceEstimator::LedoitWolf`], the default) is
//!   exactly sklearn's `LedoitWolf`: the empirical covariance `S = CᵀC / N`
//!   of the centred data `C` (divisor `N`), the shrinkage estimate of
//!   `ledoit_wolf_shrinkage`, and `(1 − s)·S + s·(tr S / d)·I`. For the tied
//!   covariance, `C` is each frame minus its class mean, treated as
//!   `LedoitWolf(assume_centered=True)`; with one class this is
//!   `LedoitWolf().fit(X)`, the authors' earlier version
//!   (`LedoitWolf(assume_centered=False)`, commits `f4456b5`, `288566c`).
//! * **Empirical** ([`CovarianceEstimator::Empirical`]) is the unbiased
//!   pooled scatter `CᵀC / (N − K)` for `K` classes; with one class it is
//!   `np.cov(X.T)`, the authors' current single-Gaussian fit
//!   (`np.linalg.inv(np.cov(embeddings.T))`).
//!
//! Features are `f32` row-major `(n, d)` and all arithmetic is `f64`. The
//! scatter is accumulated chunk by chunk with a (lower-triangular) faer GEMM,
//! so memory stays at `O(d² + chunk·d)`; distances come from the Cholesky
//! factor `Σ = L Lᵀ` (`d² = ‖L⁻¹(x − μ)‖²`), never from an explicit inverse,
//! and queries are scored in parallel chunks.

use std::collections::HashMap;

use faer::linalg::matmul::triangular::{BlockStructure, matmul};
use faer::linalg::solvers::{DenseSolveCore, Llt, LltError};
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Accum, Mat, MatRef, Par, Side};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, check_finite, invalid};

/// The covariance estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CovarianceEstimator {
    /// sklearn's `LedoitWolf` shrinkage (divisor `N`), always positive
    /// definite unless the data are constant.
    #[default]
    LedoitWolf,
    /// The unbiased pooled empirical covariance (divisor `N − K`); needs more
    /// frames than dimensions to be positive definite.
    Empirical,
}

/// One Gaussian per class with a tied covariance, or one Gaussian for all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MahalanobisMode {
    /// Per-class means and a tied covariance (the paper's detector).
    #[default]
    ClassConditional,
    /// One mean and covariance over all frames (the authors' code).
    SingleGaussian,
}

/// Which class mean a query is measured against (class-conditional mode).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScoreTarget {
    /// The mean of the query's own class (its task); query class ids needed.
    #[default]
    OwnClass,
    /// The minimum distance over all class means (Lee et al. 2018).
    MinOverClasses,
}

/// Settings of [`Mahalanobis::fit`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct MahalanobisConfig {
    /// Class-conditional (default) or single Gaussian.
    pub mode: MahalanobisMode,
    /// Ledoit-Wolf (default) or empirical covariance.
    pub covariance: CovarianceEstimator,
    /// Own class (default) or nearest class mean.
    pub score: ScoreTarget,
}

/// A location and covariance estimate, as sklearn's `location_`,
/// `covariance_` and `shrinkage_`.
#[derive(Debug, Clone, PartialEq)]
pub struct CovarianceFit {
    /// The mean (`d` entries), zeros with `assume_centered`.
    pub location: Vec<f64>,
    /// The `d × d` covariance, row-major (symmetric).
    pub covariance: Vec<f64>,
    /// The Ledoit-Wolf shrinkage in `[0, 1]`.
    pub shrinkage: f64,
}

/// Rows per chunk so that a centred `f64` chunk holds about 4M values.
fn chunk_rows(d: usize) -> usize {
    ((1usize << 22) / d.max(1)).max(1)
}

fn check_features(what: &str, x: &[f32], n: usize, d: usize) -> Result<()> {
    if d == 0 {
        return Err(invalid(format!(
            "{what}: feature dimension d must be at least 1"
        )));
    }
    if n == 0 {
        return Err(invalid(format!("{what}: no rows (n = 0)")));
    }
    if n.checked_mul(d) != Some(x.len()) {
        return Err(invalid(format!(
            "{what} has {} values but (n, d) = ({n}, {d}) needs {}",
            x.len(),
            n as u128 * d as u128
        )));
    }
    check_finite(what, x)
}

/// The within-class scatter: the lower triangle of `Σ_k c_k c_kᵀ` with
/// `c_k = x_k − center(k)`, plus `Σ_k ‖c_k‖⁴` (Ledoit-Wolf's `beta_`).
fn scatter(
    x: &[f32],
    n: usize,
    d: usize,
    center: impl Fn(usize) -> usize + Sync,
    centers: &[f64],
) -> (Mat<f64>, f64) {
    let mut s = Mat::<f64>::zeros(d, d);
    let mut fourth = 0.0;
    let rows = chunk_rows(d).min(n);
    let mut buf = vec![0.0f64; rows * d];
    let mut r0 = 0;
    while r0 < n {
        let b = rows.min(n - r0);
        let chunk = &mut buf[..b * d];
        let norms: Vec<f64> = chunk
            .par_chunks_mut(d)
            .enumerate()
            .map(|(i, out)| {
                let k = r0 + i;
                let mu = &centers[center(k) * d..][..d];
                let src = &x[k * d..][..d];
                let mut sq = 0.0;
                for ((o, &v), &m) in out.iter_mut().zip(src).zip(mu) {
                    *o = f64::from(v) - m;
                    sq += *o * *o;
                }
                sq
            })
            .collect();
        fourth += norms.iter().map(|q| q * q).sum::<f64>();
        let c = MatRef::from_row_major_slice(chunk, b, d);
        matmul(
            s.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            c.transpose(),
            BlockStructure::Rectangular,
            c,
            BlockStructure::Rectangular,
            1.0,
            Par::rayon(0),
        );
        r0 += b;
    }
    (s, fourth)
}

/// Full row-major symmetric matrix from a lower triangle, scaled.
fn symmetric_from_lower(s: &Mat<f64>, scale: f64) -> Vec<f64> {
    let d = s.nrows();
    let mut out = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..=i {
            let v = s[(i, j)] * scale;
            out[i * d + j] = v;
            out[j * d + i] = v;
        }
    }
    out
}

/// sklearn's Ledoit-Wolf shrinkage and shrunk covariance from the empirical
/// covariance `emp = CᵀC / n` (row-major) and `fourth = Σ_k ‖c_k‖⁴`.
fn ledoit_wolf_from_emp(mut emp: Vec<f64>, fourth: f64, n: usize, d: usize) -> (Vec<f64>, f64) {
    if d == 1 {
        // sklearn: "for only one feature, the result is the same whatever the shrinkage".
        return (emp, 0.0);
    }
    let (nf, pf) = (n as f64, d as f64);
    let trace: f64 = (0..d).map(|i| emp[i * d + i]).sum();
    let mu = trace / pf;
    // delta_ = ‖emp‖_F² (sklearn: sum((XᵀX)²) / n²); beta_ = Σ_k ‖c_k‖⁴.
    let delta_: f64 = emp.iter().map(|v| v * v).sum();
    let mut beta = 1.0 / (pf * nf) * (fourth / nf - delta_);
    let delta = (delta_ - 2.0 * mu * trace + pf * mu * mu) / pf;
    beta = beta.min(delta);
    // sklearn: `0 if beta == 0 else beta / delta`. Rounding can make beta a
    // hair negative, or delta zero when emp is already a multiple of I; the
    // estimate is then no shrinkage, and it is clamped to [0, 1].
    let shrinkage = if beta <= 0.0 || delta <= 0.0 {
        0.0
    } else {
        (beta / delta).clamp(0.0, 1.0)
    };
    for v in emp.iter_mut() {
        *v *= 1.0 - shrinkage;
    }
    for i in 0..d {
        emp[i * d + i] += shrinkage * mu;
    }
    (emp, shrinkage)
}

fn column_mean(x: &[f32], n: usize, d: usize) -> Vec<f64> {
    let mut sum = vec![0.0f64; d];
    for row in x.chunks_exact(d) {
        for (s, &v) in sum.iter_mut().zip(row) {
            *s += f64::from(v);
        }
    }
    sum.iter().map(|s| s / n as f64).collect()
}

/// sklearn's `LedoitWolf(assume_centered=…).fit(x)` on `f32` row-major
/// `(n, d)` features: `location_`, `covariance_` and `shrinkage_`.
pub fn ledoit_wolf(x: &[f32], n: usize, d: usize, assume_centered: bool) -> Result<CovarianceFit> {
    check_features("ledoit_wolf features", x, n, d)?;
    let location = if assume_centered {
        vec![0.0; d]
    } else {
        column_mean(x, n, d)
    };
    let (s, fourth) = scatter(x, n, d, |_| 0, &location);
    let emp = symmetric_from_lower(&s, 1.0 / n as f64);
    let (covariance, shrinkage) = ledoit_wolf_from_emp(emp, fourth, n, d);
    Ok(CovarianceFit {
        location,
        covariance,
        shrinkage,
    })
}

/// A fitted Mahalanobis detector.
#[derive(Debug)]
pub struct Mahalanobis {
    config: MahalanobisConfig,
    dim: usize,
    /// Sorted class ids (empty for a single Gaussian).
    class_ids: Vec<i64>,
    class_index: HashMap<i64, usize>,
    counts: Vec<usize>,
    /// `K × d` class means (one row for a single Gaussian).
    means: Vec<f64>,
    /// Mean of all fitted frames.
    grand_mean: Vec<f64>,
    /// `K × d`: `L⁻¹(μ_c − μ̄)`, for the minimum over classes.
    projected_means: Vec<f64>,
    covariance: Vec<f64>,
    shrinkage: Option<f64>,
    llt: Llt<f64>,
}

/// Queries per parallel scoring task.
const SCORE_CHUNK: usize = 256;

impl Mahalanobis {
    /// Fits class means and the tied covariance to `f32` row-major `(n, d)`
    /// features.
    ///
    /// `classes` (one id per row, e.g. the task index) is required in
    /// class-conditional mode and ignored for a single Gaussian. Fails on bad
    /// shapes, NaN/inf, too few frames for the empirical estimate
    /// (`n ≤ K`), and when the covariance is not (numerically) positive
    /// definite: a Cholesky pivot is non-positive, or `min L_ii² ≤ 16·d·ε ·
    /// max Σ_ii` (a condition number beyond what `f64` resolves).
    pub fn fit(
        features: &[f32],
        n: usize,
        d: usize,
        classes: Option<&[i64]>,
        config: &MahalanobisConfig,
    ) -> Result<Self> {
        check_features("mahalanobis fit features", features, n, d)?;
        let (class_ids, class_of): (Vec<i64>, Vec<usize>) = match config.mode {
            MahalanobisMode::SingleGaussian => (Vec::new(), vec![0; n]),
            MahalanobisMode::ClassConditional => {
                let c = classes.ok_or_else(|| {
                    invalid("mahalanobis: class-conditional mode needs a class id per fitted frame")
                })?;
                if c.len() != n {
                    return Err(invalid(format!(
                        "mahalanobis fit classes has {} entries but there are {n} frames",
                        c.len()
                    )));
                }
                let mut ids = c.to_vec();
                ids.sort_unstable();
                ids.dedup();
                let index: HashMap<i64, usize> =
                    ids.iter().enumerate().map(|(i, &c)| (c, i)).collect();
                (ids, c.iter().map(|c| index[c]).collect())
            }
        };
        let k = class_ids.len().max(1);
        let mut counts = vec![0usize; k];
        let mut sums = vec![0.0f64; k * d];
        for (row, &c) in features.chunks_exact(d).zip(&class_of) {
            counts[c] += 1;
            for (s, &v) in sums[c * d..][..d].iter_mut().zip(row) {
                *s += f64::from(v);
            }
        }
        let means: Vec<f64> = sums
            .chunks_exact(d)
            .zip(&counts)
            .flat_map(|(s, &m)| s.iter().map(move |v| v / m as f64))
            .collect();
        let grand_mean: Vec<f64> = (0..d)
            .map(|j| sums.iter().skip(j).step_by(d).sum::<f64>() / n as f64)
            .collect();

        let (s, fourth) = scatter(features, n, d, |r| class_of[r], &means);
        let (covariance, shrinkage) = match config.covariance {
            CovarianceEstimator::LedoitWolf => {
                let emp = symmetric_from_lower(&s, 1.0 / n as f64);
                let (cov, sh) = ledoit_wolf_from_emp(emp, fourth, n, d);
                (cov, Some(sh))
            }
            CovarianceEstimator::Empirical => {
                if n <= k {
                    return Err(invalid(format!(
                        "mahalanobis: the empirical covariance needs more frames than classes (n = {n}, K = {k})"
                    )));
                }
                (symmetric_from_lower(&s, 1.0 / (n - k) as f64), None)
            }
        };
        let what = match config.covariance {
            CovarianceEstimator::LedoitWolf => "Ledoit-Wolf",
            CovarianceEstimator::Empirical => "empirical",
        };
        let not_pd = |detail: String| {
            invalid(format!(
                "mahalanobis: the {what} covariance ({d}×{d}, from {n} frames in {k} classes) is not positive definite ({detail}); use Ledoit-Wolf shrinkage or more frames than dimensions"
            ))
        };
        let cov_mat = MatRef::from_row_major_slice(&covariance, d, d);
        let llt = Llt::new(cov_mat, Side::Lower).map_err(|e| match e {
            LltError::NonPositivePivot { index } => {
                not_pd(format!("Cholesky pivot {index} is not positive"))
            }
        })?;
        let l = llt.L();
        let max_diag = (0..d).map(|i| covariance[i * d + i]).fold(0.0, f64::max);
        let min_pivot = (0..d)
            .map(|i| l[(i, i)] * l[(i, i)])
            .fold(f64::INFINITY, f64::min);
        // `min_pivot` is never NaN here: the inputs are finite and L exists.
        if min_pivot <= 16.0 * d as f64 * f64::EPSILON * max_diag {
            return Err(not_pd(format!(
                "smallest Cholesky pivot² {min_pivot:e} against largest variance {max_diag:e}"
            )));
        }

        let mut diffs = Mat::from_fn(d, k, |j, c| means[c * d + j] - grand_mean[j]);
        solve_lower_triangular_in_place(l, diffs.as_mut(), Par::Seq);
        let projected_means = (0..k)
            .flat_map(|c| diffs.col_as_slice(c).to_vec())
            .collect();

        let class_index = class_ids.iter().enumerate().map(|(i, &c)| (c, i)).collect();
        Ok(Self {
            config: *config,
            dim: d,
            class_ids,
            class_index,
            counts,
            means,
            grand_mean,
            projected_means,
            covariance,
            shrinkage,
            llt,
        })
    }

    /// The configuration it was fitted with.
    pub fn config(&self) -> &MahalanobisConfig {
        &self.config
    }

    /// Feature dimension `d`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Sorted class ids (empty for a single Gaussian).
    pub fn classes(&self) -> &[i64] {
        &self.class_ids
    }

    /// Frames fitted per class (one entry for a single Gaussian), in the
    /// order of [`classes`](Self::classes).
    pub fn class_counts(&self) -> &[usize] {
        &self.counts
    }

    /// Mean of the `c`-th class (index into [`classes`](Self::classes); 0
    /// for a single Gaussian), or `None` past the end.
    pub fn class_mean(&self, c: usize) -> Option<&[f64]> {
        self.means.get(c * self.dim..(c + 1) * self.dim)
    }

    /// Mean over all fitted frames.
    pub fn grand_mean(&self) -> &[f64] {
        &self.grand_mean
    }

    /// The (tied) `d × d` covariance, row-major.
    pub fn covariance(&self) -> &[f64] {
        &self.covariance
    }

    /// The Ledoit-Wolf shrinkage, `None` for the empirical estimate.
    pub fn shrinkage(&self) -> Option<f64> {
        self.shrinkage
    }

    /// The precision `Σ⁻¹` (`d × d`, row-major), as the authors' `cov_inv`;
    /// computed from the Cholesky factor on each call.
    pub fn precision(&self) -> Vec<f64> {
        let inv = self.llt.inverse();
        let d = self.dim;
        let mut out = vec![0.0; d * d];
        for i in 0..d {
            for j in 0..d {
                out[i * d + j] = inv[(i, j)];
            }
        }
        out
    }

    /// Mahalanobis distances (not squared) of `f32` row-major `(m, d)`
    /// queries; see [`squared_distances`](Self::squared_distances).
    pub fn distances(
        &self,
        queries: &[f32],
        m: usize,
        classes: Option<&[i64]>,
    ) -> Result<Vec<f64>> {
        let mut out = self.squared_distances(queries, m, classes)?;
        out.iter_mut().for_each(|v| *v = v.sqrt());
        Ok(out)
    }

    /// Squared Mahalanobis distances `(x − μ)ᵀ Σ⁻¹ (x − μ)` of `(m, d)`
    /// queries, scored in parallel.
    ///
    /// `μ` is the query's own class mean ([`ScoreTarget::OwnClass`]; `classes`
    /// must then give one fitted class id per query), the nearest class mean
    /// ([`ScoreTarget::MinOverClasses`]; `classes` ignored), or the single
    /// Gaussian's mean (`classes` ignored).
    pub fn squared_distances(
        &self,
        queries: &[f32],
        m: usize,
        classes: Option<&[i64]>,
    ) -> Result<Vec<f64>> {
        let d = self.dim;
        if m == 0 && queries.is_empty() {
            return Ok(Vec::new());
        }
        check_features("mahalanobis query features", queries, m, d)?;
        let own_class = self.config.mode == MahalanobisMode::ClassConditional
            && self.config.score == ScoreTarget::OwnClass;
        let query_class: Vec<usize> = if own_class {
            let c = classes.ok_or_else(|| {
                invalid(
                    "mahalanobis: scoring against the own class mean needs a class id per query",
                )
            })?;
            if c.len() != m {
                return Err(invalid(format!(
                    "mahalanobis query classes has {} entries but there are {m} queries",
                    c.len()
                )));
            }
            c.iter()
                .enumerate()
                .map(|(i, id)| {
                    self.class_index.get(id).copied().ok_or_else(|| {
                        invalid(format!(
                            "mahalanobis query classes: class id {id} at query {i} was not among the fitted classes {:?}",
                            self.class_ids
                        ))
                    })
                })
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        let single = self.config.mode == MahalanobisMode::SingleGaussian;
        let l = self.llt.L();
        let mut out = vec![0.0; m];
        out.par_chunks_mut(SCORE_CHUNK)
            .enumerate()
            .for_each(|(chunk, dst)| {
                let q0 = chunk * SCORE_CHUNK;
                // Each query is a column, centred on its own class mean, the
                // single mean, or the grand mean (min over classes).
                let center = |i: usize| -> &[f64] {
                    if own_class {
                        &self.means[query_class[q0 + i] * d..][..d]
                    } else if single {
                        &self.means[..d]
                    } else {
                        &self.grand_mean
                    }
                };
                let mut z = Mat::from_fn(d, dst.len(), |j, i| {
                    f64::from(queries[(q0 + i) * d + j]) - center(i)[j]
                });
                solve_lower_triangular_in_place(l, z.as_mut(), Par::Seq);
                for (i, o) in dst.iter_mut().enumerate() {
                    let col = z.col_as_slice(i);
                    *o = if own_class || single {
                        col.iter().map(|v| v * v).sum()
                    } else {
                        self.projected_means
                            .chunks_exact(d)
                            .map(|pm| {
                                col.iter()
                                    .zip(pm)
                                    .map(|(a, b)| (a - b) * (a - b))
                                    .sum::<f64>()
                            })
                            .fold(f64::INFINITY, f64::min)
                    };
                }
            });
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy() -> (Vec<f32>, Vec<i64>) {
        // Two classes in 2-d, well spread.
        let x = vec![
            0.0, 0.0, 1.0, 0.5, 2.0, 1.5, 0.5, 2.0, 10.0, 10.0, 11.0, 10.5, 12.0, 11.0, 10.0, 12.5,
        ];
        (x, vec![3, 3, 3, 3, 7, 7, 7, 7])
    }

    #[test]
    fn own_class_mean_has_zero_distance() {
        let (x, c) = toy();
        let m = Mahalanobis::fit(&x, 8, 2, Some(&c), &MahalanobisConfig::default()).unwrap();
        assert_eq!(m.classes(), &[3, 7]);
        let mu = m.class_mean(1).unwrap();
        let q = [mu[0] as f32, mu[1] as f32];
        let dist = m.distances(&q, 1, Some(&[7])).unwrap();
        assert!(dist[0] < 1e-6, "{dist:?}");
        // Min over classes picks the nearest mean.
        let cfg = MahalanobisConfig {
            score: ScoreTarget::MinOverClasses,
            ..Default::default()
        };
        let m2 = Mahalanobis::fit(&x, 8, 2, Some(&c), &cfg).unwrap();
        let d_min = m2.distances(&q, 1, None).unwrap();
        assert!(d_min[0] < 1e-6, "{d_min:?}");
    }

    #[test]
    fn rejects_bad_input() {
        let (x, c) = toy();
        let cfg = MahalanobisConfig::default();
        assert!(Mahalanobis::fit(&x, 8, 3, Some(&c), &cfg).is_err());
        assert!(Mahalanobis::fit(&x, 8, 2, None, &cfg).is_err());
        assert!(Mahalanobis::fit(&x, 8, 2, Some(&c[..7]), &cfg).is_err());
        let m = Mahalanobis::fit(&x, 8, 2, Some(&c), &cfg).unwrap();
        let e = m
            .distances(&[0.0, 0.0], 1, Some(&[5]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("class id 5"), "{e}");
        assert!(m.distances(&[0.0, f32::NAN], 1, Some(&[3])).is_err());
        // Constant data: not positive definite, even with shrinkage.
        let e = Mahalanobis::fit(
            &[1.0; 8],
            4,
            2,
            None,
            &MahalanobisConfig {
                mode: MahalanobisMode::SingleGaussian,
                ..Default::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("not positive definite"), "{e}");
    }
}
