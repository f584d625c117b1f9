//! Step 3 of DistAL: the value function's categorical output over return
//! bins, its training targets, its expected value and its cross-entropy.
//!
//! ## Geometry
//! [`ValueBins`] splits the return range [-1, 0] into `B` equal bins
//! (default 201) of width `w = 1/B`:
//!
//! * edges `e_i = -1 + i·w` for `i = 0..=B` (computed as `numpy.linspace(-1,
//!   0, B + 1)` does, the last edge exactly 0) — the authors'
//!   `torch.linspace(-1.0, 0.0, num_value_bins + 1)` in `discretize_values`
//!   (`distal/train_value.py`);
//! * centres `c_i = (e_i + e_{i+1}) / 2`, the midpoints. The prediction is
//!   the expected value over these centres (REFERENCE.md: "the expected value
//!   under softmax(logits) over the bin centres").
//!
//! Note that the authors' value network (`distal/value_model.py`) instead
//! takes its expected value over `torch.linspace(v_min, v_max, B)`, i.e.
//! atoms from exactly -1 to exactly 0 that are not the centres of the bins
//! its targets are bucketized into (they differ from the centres by up to
//! half a bin, `1/(2B)`). To read one of their checkpoints exactly, pass
//! [`ValueBins::linspace_support`] to [`expected_values_over`].
//!
//! ## Targets ([`TargetKind`])
//! Every row of a target matrix is a distribution over the `B` bins:
//! * [`TargetKind::OneHot`] (the authors' default): all mass on bin
//!   [`ValueBins::bin_index`], which follows the authors' `torch.bucketize(x,
//!   edges[1:], right=False)` then `clamp(0, B - 1)`: bin `i` holds
//!   `e_i < x ≤ e_{i+1}`, except that bin 0 also holds `x = -1`. So a value on
//!   an interior edge goes to the bin **below** it. The bin's centre is within
//!   `w/2` of the value.
//! * [`TargetKind::TwoHot`] (FlashRT's): the value is split linearly between
//!   the two neighbouring centres, so the expected value of the target is the
//!   value itself. Centres only span `[c_0, c_{B-1}] = [-1 + w/2, -w/2]`: a
//!   value outside that (within half a bin of -1 or 0) puts all its mass on
//!   the end bin, i.e. it is clamped to the nearest centre.
//! * [`TargetKind::HlGauss`] (Farebrother et al. 2024): the mass of
//!   `N(x, σ²)` with `σ = 0.75·w` ([`HL_GAUSS_SIGMA_RATIO`]) integrated over each
//!   bin, `Φ((e_{i+1} - x)/σ) - Φ((e_i - x)/σ)` via erf/erfc (upper- and
//!   lower-tail safe), then renormalised to the support [-1, 0] (divided by
//!   the sum over the bins).
//!
//! Target and logit matrices are flat, row-major `n × B` slices.

use serde::{Deserialize, Serialize};

use crate::error::{Result, check_finite, invalid};
use crate::stats::{erf, erfc};

/// The default number of value bins (the paper's and the authors'
/// `num_value_bins: int = 201`).
pub const DEFAULT_N_BINS: usize = 201;

/// HL-Gauss's σ as a multiple of the bin width (Farebrother et al. 2024).
pub const HL_GAUSS_SIGMA_RATIO: f64 = 0.75;

/// How a scalar return becomes a distribution over bins (see the module
/// docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum TargetKind {
    /// All mass on the value's bin (bucketize; the authors' default).
    #[default]
    OneHot,
    /// Linear split between the two nearest bin centres.
    TwoHot,
    /// Gaussian mass (σ = 0.75 bin widths) integrated over each bin.
    HlGauss,
}

/// Value-target settings: the number of bins and the target kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct ValueTargetConfig {
    /// Number of bins over [-1, 0] (default 201; at least 2).
    pub n_bins: usize,
    /// Target kind (default [`TargetKind::OneHot`]).
    pub kind: TargetKind,
}

impl Default for ValueTargetConfig {
    fn default() -> Self {
        Self {
            n_bins: DEFAULT_N_BINS,
            kind: TargetKind::OneHot,
        }
    }
}

/// `B` equal bins over the return range [-1, 0] (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct ValueBins {
    edges: Vec<f64>,
    centres: Vec<f64>,
}

impl Default for ValueBins {
    /// 201 bins.
    fn default() -> Self {
        Self::new(DEFAULT_N_BINS).expect("201 bins are valid")
    }
}

impl ValueBins {
    /// `n_bins` equal bins over [-1, 0]. Fails unless `n_bins >= 2`.
    pub fn new(n_bins: usize) -> Result<Self> {
        if n_bins < 2 {
            return Err(invalid(format!(
                "value bins: need at least 2 bins, got {n_bins}"
            )));
        }
        // numpy.linspace(-1, 0, n + 1): start + i * step, last edge exact.
        let step = 1.0 / n_bins as f64;
        let mut edges: Vec<f64> = (0..=n_bins).map(|i| i as f64 * step + -1.0).collect();
        edges[n_bins] = 0.0;
        let centres = edges.windows(2).map(|e| (e[0] + e[1]) / 2.0).collect();
        Ok(Self { edges, centres })
    }

    /// Number of bins `B`.
    pub fn n_bins(&self) -> usize {
        self.centres.len()
    }

    /// Bin width `1/B`.
    pub fn width(&self) -> f64 {
        1.0 / self.n_bins() as f64
    }

    /// The `B + 1` edges, from -1 to 0.
    pub fn edges(&self) -> &[f64] {
        &self.edges
    }

    /// The `B` bin centres (midpoints of the edges).
    pub fn centres(&self) -> &[f64] {
        &self.centres
    }

    /// The authors' value support, `torch.linspace(-1, 0, B)` (B atoms from
    /// exactly -1 to exactly 0), for use with [`expected_values_over`] when
    /// reproducing their value networks. Not the bin centres.
    pub fn linspace_support(&self) -> Vec<f64> {
        let n = self.n_bins();
        let step = 1.0 / (n - 1) as f64;
        let mut s: Vec<f64> = (0..n).map(|i| i as f64 * step + -1.0).collect();
        s[n - 1] = 0.0;
        s
    }

    /// The one-hot bin of `value` (the authors' bucketize convention: bins
    /// are `(e_i, e_{i+1}]`, -1 goes to bin 0, out-of-range values are
    /// clamped to the end bins). `value` should be finite; NaN lands in
    /// bin 0 (use [`ValueBins::bin_indices`] for checked input).
    pub fn bin_index(&self, value: f64) -> usize {
        // Number of upper edges strictly below the value.
        let below = self.edges[1..].partition_point(|&e| e < value);
        below.min(self.n_bins() - 1)
    }

    /// [`ValueBins::bin_index`] of every value (the authors' `target_bin`,
    /// the class index their cross-entropy is trained on).
    ///
    /// Errors: a non-finite value or one outside [-1, 0] (the error names
    /// `values` and the index).
    pub fn bin_indices(&self, values: &[f64]) -> Result<Vec<usize>> {
        check_values(values)?;
        Ok(values.iter().map(|&v| self.bin_index(v)).collect())
    }

    /// Target distributions for `values` (normalised returns in [-1, 0]),
    /// as a flat row-major `values.len() × B` matrix; every row sums to 1.
    ///
    /// Errors: a non-finite value or one outside [-1, 0].
    pub fn targets(&self, values: &[f64], kind: TargetKind) -> Result<Vec<f64>> {
        check_values(values)?;
        let b = self.n_bins();
        let mut out = vec![0.0; values.len() * b];
        for (row, &v) in out.chunks_exact_mut(b).zip(values) {
            match kind {
                TargetKind::OneHot => row[self.bin_index(v)] = 1.0,
                TargetKind::TwoHot => self.two_hot_row(v, row),
                TargetKind::HlGauss => self.hl_gauss_row(v, row),
            }
        }
        Ok(out)
    }

    fn two_hot_row(&self, v: f64, row: &mut [f64]) {
        let c = &self.centres;
        let b = c.len();
        if v <= c[0] {
            row[0] = 1.0;
        } else if v >= c[b - 1] {
            row[b - 1] = 1.0;
        } else {
            // c[j] <= v < c[j + 1], with 0 <= j <= b - 2.
            let j = c.partition_point(|&x| x <= v) - 1;
            let hi = (v - c[j]) / (c[j + 1] - c[j]);
            row[j] = 1.0 - hi;
            row[j + 1] = hi;
        }
    }

    fn hl_gauss_row(&self, v: f64, row: &mut [f64]) {
        let sigma = HL_GAUSS_SIGMA_RATIO * self.width();
        let z: Vec<f64> = self.edges.iter().map(|&e| (e - v) / sigma).collect();
        let mut total = 0.0;
        for (p, zz) in row.iter_mut().zip(z.windows(2)) {
            *p = normal_mass(zz[0], zz[1]);
            total += *p;
        }
        for p in row.iter_mut() {
            *p /= total;
        }
    }

    /// The value prediction of every row of `logits` (flat `n × B`): the
    /// expected bin centre under `softmax(row)`, computed stably (the row
    /// maximum is subtracted before exponentiating).
    ///
    /// Errors: `logits.len()` not a multiple of `B`, or a non-finite logit.
    pub fn expected_values(&self, logits: &[f64]) -> Result<Vec<f64>> {
        expected_values_over(logits, &self.centres)
    }

    /// Row-wise `softmax(logits)` (flat `n × B` in and out), computed stably.
    ///
    /// Errors: `logits.len()` not a multiple of `B`, or a non-finite logit.
    pub fn softmax(&self, logits: &[f64]) -> Result<Vec<f64>> {
        let b = self.n_bins();
        check_matrix("logits", logits, b)?;
        let mut out = logits.to_vec();
        for row in out.chunks_exact_mut(b) {
            let m = row_max(row);
            let mut sum = 0.0;
            for x in row.iter_mut() {
                *x = (*x - m).exp();
                sum += *x;
            }
            for x in row.iter_mut() {
                *x /= sum;
            }
        }
        Ok(out)
    }

    /// Cross-entropy of every row of `logits` against the same row of
    /// `targets` (both flat `n × B`):
    /// `H = -Σ_i t_i log softmax(l)_i = Σ_i t_i (logsumexp(l) - l_i)`, computed
    /// stably as `Σ_i t_i ((m - l_i) + ln Σ_j exp(l_j - m))` with `m` the row
    /// maximum. This is `torch.nn.functional.cross_entropy` with
    /// probability targets and `reduction="none"`; with one-hot targets it is
    /// the authors' loss on class indices. Target rows are used as given (not
    /// renormalised).
    ///
    /// Errors: the two lengths differ or are not a multiple of `B`, a
    /// non-finite logit, or a negative / non-finite target.
    pub fn cross_entropy(&self, logits: &[f64], targets: &[f64]) -> Result<Vec<f64>> {
        let b = self.n_bins();
        check_matrix("logits", logits, b)?;
        check_matrix("targets", targets, b)?;
        if logits.len() != targets.len() {
            return Err(invalid(format!(
                "cross-entropy: logits have {} rows but targets have {}",
                logits.len() / b,
                targets.len() / b
            )));
        }
        if let Some(i) = targets.iter().position(|&t| t < 0.0) {
            return Err(invalid(format!(
                "targets hold a negative value ({}) at position {i}",
                targets[i]
            )));
        }
        Ok(logits
            .chunks_exact(b)
            .zip(targets.chunks_exact(b))
            .map(|(l, t)| {
                // logsumexp(l) - l_i = (m - l_i) + ln Σ_j exp(l_j - m), m = max.
                let m = row_max(l);
                let ln_sum = l.iter().map(|&x| (x - m).exp()).sum::<f64>().ln();
                l.iter()
                    .zip(t)
                    .map(|(&li, &ti)| ti * ((m - li) + ln_sum))
                    .sum()
            })
            .collect())
    }

    /// The mean of [`ValueBins::cross_entropy`] over rows (the training loss
    /// with `reduction="mean"`). Errors as `cross_entropy`, and on zero rows.
    pub fn mean_cross_entropy(&self, logits: &[f64], targets: &[f64]) -> Result<f64> {
        let per_row = self.cross_entropy(logits, targets)?;
        crate::stats::mean(&per_row).map_err(|_| invalid("cross-entropy of zero rows"))
    }
}

/// The expected value of every row of `logits` (flat `n × support.len()`)
/// over an arbitrary `support`: `Σ_i softmax(row)_i · support_i`, computed
/// stably. [`ValueBins::expected_values`] uses the bin centres; pass
/// [`ValueBins::linspace_support`] to reproduce the authors' networks.
///
/// Errors: an empty or non-finite `support`, `logits.len()` not a multiple of
/// its length, or a non-finite logit.
pub fn expected_values_over(logits: &[f64], support: &[f64]) -> Result<Vec<f64>> {
    if support.is_empty() {
        return Err(invalid("expected value: empty support"));
    }
    check_finite("support", support)?;
    let b = support.len();
    check_matrix("logits", logits, b)?;
    Ok(logits
        .chunks_exact(b)
        .map(|row| {
            let m = row_max(row);
            let (mut num, mut den) = (0.0, 0.0);
            for (&l, &s) in row.iter().zip(support) {
                let p = (l - m).exp();
                num += p * s;
                den += p;
            }
            num / den
        })
        .collect())
}

/// `P(a < Z < b)` for a standard normal `Z` and `a <= b`, without the
/// cancellation of `Φ(b) - Φ(a)` when both lie in the same tail.
fn normal_mass(a: f64, b: f64) -> f64 {
    let s = std::f64::consts::FRAC_1_SQRT_2;
    if a >= 0.0 {
        0.5 * (erfc(a * s) - erfc(b * s))
    } else if b <= 0.0 {
        0.5 * (erfc(-b * s) - erfc(-a * s))
    } else {
        0.5 * (erf(b * s) - erf(a * s))
    }
}

fn row_max(row: &[f64]) -> f64 {
    row.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

/// Values to bin must be finite and inside [-1, 0].
fn check_values(values: &[f64]) -> Result<()> {
    check_finite("values", values)?;
    if let Some(i) = values.iter().position(|v| !(-1.0..=0.0).contains(v)) {
        return Err(invalid(format!(
            "values must lie in [-1, 0] (normalised returns), got {} at position {i}",
            values[i]
        )));
    }
    Ok(())
}

/// A flat matrix with `cols` columns: length a multiple of `cols`, finite.
fn check_matrix(what: &str, m: &[f64], cols: usize) -> Result<()> {
    if !m.len().is_multiple_of(cols) {
        return Err(invalid(format!(
            "{what} has {} entries, not a multiple of the {cols} bins",
            m.len()
        )));
    }
    check_finite(what, m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mean_of(row: &[f64], centres: &[f64]) -> f64 {
        row.iter().zip(centres).map(|(p, c)| p * c).sum()
    }

    #[test]
    fn geometry() {
        let bins = ValueBins::new(4).unwrap();
        assert_eq!(bins.edges(), &[-1.0, -0.75, -0.5, -0.25, 0.0]);
        assert_eq!(bins.centres(), &[-0.875, -0.625, -0.375, -0.125]);
        // numpy.linspace(-1, 0, 4), bit for bit.
        assert_eq!(
            bins.linspace_support(),
            vec![-1.0, -0.6666666666666667, -0.33333333333333337, 0.0]
        );
        assert_eq!(ValueBins::default().n_bins(), 201);
        assert!(ValueBins::new(1).is_err());
    }

    #[test]
    fn bucketize_follows_the_authors() {
        // torch.bucketize(x, linspace(-1, 0, 5)[1:], right=False).clamp(0, 3)
        let bins = ValueBins::new(4).unwrap();
        let x = [-1.0, -0.9, -0.75, -0.7, -0.5, -0.25, -0.1, 0.0];
        assert_eq!(bins.bin_indices(&x).unwrap(), vec![0, 0, 0, 1, 1, 2, 3, 3]);
    }

    #[test]
    fn targets_by_hand() {
        let bins = ValueBins::new(4).unwrap();
        let t = bins
            .targets(&[-0.5, -1.0, -0.0625], TargetKind::TwoHot)
            .unwrap();
        assert_eq!(&t[..4], &[0.0, 0.5, 0.5, 0.0]);
        assert_eq!(&t[4..8], &[1.0, 0.0, 0.0, 0.0]);
        assert_eq!(&t[8..], &[0.0, 0.0, 0.0, 1.0]);
        let t = bins.targets(&[-0.5], TargetKind::HlGauss).unwrap();
        // Symmetric around -0.5.
        assert!((t[0] - t[3]).abs() < 1e-15 && (t[1] - t[2]).abs() < 1e-15);
        assert!((mean_of(&t, bins.centres()) + 0.5).abs() < 1e-15);
    }

    #[test]
    fn expected_value_and_cross_entropy_by_hand() {
        let bins = ValueBins::new(2).unwrap();
        // softmax([0, ln 3]) = [1/4, 3/4]; centres -0.75, -0.25.
        let l = [0.0, 3f64.ln(), 1000.0, 1000.0];
        let ev = bins.expected_values(&l).unwrap();
        assert!((ev[0] - (-0.75 * 0.25 - 0.25 * 0.75)).abs() < 1e-15);
        assert!((ev[1] + 0.5).abs() < 1e-15);
        let p = bins.softmax(&l).unwrap();
        assert!((p[0] - 0.25).abs() < 1e-15 && (p[3] - 0.5).abs() < 1e-15);
        let ce = bins.cross_entropy(&l, &[0.0, 1.0, 1.0, 0.0]).unwrap();
        assert!((ce[0] - (4.0f64 / 3.0).ln()).abs() < 1e-15);
        assert!((ce[1] - 2f64.ln()).abs() < 1e-15);
        let mean = bins.mean_cross_entropy(&l, &[0.0, 1.0, 1.0, 0.0]).unwrap();
        assert!((mean - (ce[0] + ce[1]) / 2.0).abs() < 1e-15);
        let authors = expected_values_over(&l, &bins.linspace_support()).unwrap();
        assert!((authors[0] + 0.25).abs() < 1e-15);
    }

    #[test]
    fn rejects_bad_input() {
        let bins = ValueBins::new(4).unwrap();
        for v in [f64::NAN, 0.1, -1.5] {
            let e = bins.targets(&[-0.5, v], TargetKind::OneHot).unwrap_err();
            assert!(e.to_string().contains("values"), "{e}");
            assert!(bins.bin_indices(&[v]).is_err());
        }
        assert!(bins.expected_values(&[0.0; 5]).is_err());
        let e = bins
            .expected_values(&[0.0, 0.0, f64::NAN, 0.0])
            .unwrap_err();
        assert!(e.to_string().contains("logits"), "{e}");
        assert!(bins.cross_entropy(&[0.0; 4], &[0.25; 8]).is_err());
        assert!(
            bins.cross_entropy(&[0.0; 4], &[-0.5, 0.5, 0.5, 0.5])
                .is_err()
        );
        assert!(
            bins.cross_entropy(&[0.0; 4], &[f64::NAN, 0.5, 0.5, 0.5])
                .is_err()
        );
        assert!(bins.mean_cross_entropy(&[], &[]).is_err());
        assert!(expected_values_over(&[0.0], &[]).is_err());
    }

    fn n_bins() -> impl Strategy<Value = usize> {
        prop_oneof![Just(201usize), 2usize..64]
    }

    proptest! {
        /// Two-hot targets have the target as their expected value, exactly
        /// (1e-12) inside the centres' span [c_0, c_{B-1}], and the clamped
        /// value outside it.
        #[test]
        fn two_hot_recovers_the_target(b in n_bins(), v in -1.0f64..=0.0) {
            let bins = ValueBins::new(b).unwrap();
            let t = bins.targets(&[v], TargetKind::TwoHot).unwrap();
            let c = bins.centres();
            let want = v.clamp(c[0], c[b - 1]);
            prop_assert!((mean_of(&t, c) - want).abs() <= 1e-12);
            prop_assert!(t.iter().filter(|&&p| p != 0.0).count() <= 2);
            prop_assert!(t.iter().all(|&p| p >= 0.0));
        }

        /// The one-hot bin's centre is within half a bin of the target.
        #[test]
        fn one_hot_centre_within_half_a_bin(b in n_bins(), v in -1.0f64..=0.0) {
            let bins = ValueBins::new(b).unwrap();
            let t = bins.targets(&[v], TargetKind::OneHot).unwrap();
            let i = t.iter().position(|&p| p == 1.0).unwrap();
            prop_assert_eq!(t.iter().sum::<f64>(), 1.0);
            prop_assert!((bins.centres()[i] - v).abs() <= bins.width() / 2.0 + 1e-15);
        }

        /// HL-Gauss rows are distributions: non-negative, summing to 1.
        #[test]
        fn hl_gauss_rows_sum_to_one(b in n_bins(), vs in prop::collection::vec(-1.0f64..=0.0, 1..8)) {
            let bins = ValueBins::new(b).unwrap();
            let t = bins.targets(&vs, TargetKind::HlGauss).unwrap();
            for row in t.chunks(b) {
                prop_assert!(row.iter().all(|&p| p >= 0.0));
                prop_assert!((row.iter().sum::<f64>() - 1.0).abs() <= 1e-12);
            }
        }

        /// Softmax rows sum to 1 and the expected value stays inside the
        /// centres' span, even for huge logits.
        #[test]
        fn expected_value_is_stable(b in n_bins(), scale in prop_oneof![Just(1.0f64), Just(1e4)], seed in prop::collection::vec(-1.0f64..1.0, 201)) {
            let bins = ValueBins::new(b).unwrap();
            let l: Vec<f64> = seed[..b].iter().map(|x| x * scale).collect();
            let ev = bins.expected_values(&l).unwrap()[0];
            let c = bins.centres();
            prop_assert!(ev >= c[0] - 1e-12 && ev <= c[b - 1] + 1e-12);
            let p = bins.softmax(&l).unwrap();
            prop_assert!((p.iter().sum::<f64>() - 1.0).abs() <= 1e-12);
        }
    }
}
