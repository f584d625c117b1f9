//! Small statistics shared by the core's modules.

use crate::error::{Result, check_finite, invalid};

/// The `q`-th percentile (`q` in [0, 100]) of `values`, with numpy's default
/// `linear` interpolation (`np.percentile(values, q)`, `torch.quantile`).
///
/// Fails on empty input, NaN/inf, or `q` outside [0, 100].
pub fn percentile(values: &[f64], q: f64) -> Result<f64> {
    let mut sorted = values.to_vec();
    sort_checked(&mut sorted)?;
    percentile_of_sorted(&sorted, q)
}

/// Several percentiles of the same data, sorting it once.
pub fn percentiles(values: &[f64], qs: &[f64]) -> Result<Vec<f64>> {
    let mut sorted = values.to_vec();
    sort_checked(&mut sorted)?;
    qs.iter().map(|&q| percentile_of_sorted(&sorted, q)).collect()
}

/// [`percentile`] on data that is already sorted ascending and finite.
pub fn percentile_of_sorted(sorted: &[f64], q: f64) -> Result<f64> {
    if sorted.is_empty() {
        return Err(invalid("percentile of an empty array"));
    }
    if !(0.0..=100.0).contains(&q) {
        return Err(invalid(format!("percentile {q} is outside [0, 100]")));
    }
    let n = sorted.len();
    // numpy: virtual index (n - 1) * q / 100, linear between neighbours.
    let pos = (n - 1) as f64 * (q / 100.0);
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let frac = pos - lo as f64;
    let (a, b) = (sorted[lo], sorted[hi]);
    // numpy's _lerp: a + (b - a) * t, switched to b - (b - a) * (1 - t) for t >= 0.5.
    let diff = b - a;
    Ok(if frac >= 0.5 { b - diff * (1.0 - frac) } else { a + diff * frac })
}

fn sort_checked(values: &mut [f64]) -> Result<()> {
    if values.is_empty() {
        return Err(invalid("percentile of an empty array"));
    }
    check_finite("percentile input", values)?;
    values.sort_by(|a, b| a.total_cmp(b));
    Ok(())
}

/// Arithmetic mean; fails on empty input.
pub fn mean(values: &[f64]) -> Result<f64> {
    if values.is_empty() {
        return Err(invalid("mean of an empty array"));
    }
    Ok(values.iter().sum::<f64>() / values.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_numpy_linear() {
        // np.percentile([1, 2, 3, 4], [0, 25, 50, 70, 100]) = [1, 1.75, 2.5, 3.1, 4]
        let v = [4.0, 1.0, 3.0, 2.0];
        let got = percentiles(&v, &[0.0, 25.0, 50.0, 70.0, 100.0]).unwrap();
        let want = [1.0, 1.75, 2.5, 3.1, 4.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{got:?}");
        }
        assert_eq!(percentile(&[5.0], 99.0).unwrap(), 5.0);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(percentile(&[], 50.0).is_err());
        assert!(percentile(&[1.0, f64::NAN], 50.0).is_err());
        assert!(percentile(&[1.0], 101.0).is_err());
        assert!(mean(&[]).is_err());
    }
}
