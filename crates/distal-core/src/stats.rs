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
    qs.iter()
        .map(|&q| percentile_of_sorted(&sorted, q))
        .collect()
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
    Ok(if frac >= 0.5 {
        b - diff * (1.0 - frac)
    } else {
        a + diff * frac
    })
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

/// The error function erf(x) = 2/√π ∫₀ˣ e^(−t²) dt, in pure Rust (std's
/// `f64::erf` is still unstable).
///
/// For |x| ≤ 3 it sums the all-positive series
/// erf(x) = 2/√π · e^(−x²) · Σₙ 2ⁿ x^(2n+1) / (1·3·…·(2n+1)); beyond that it is
/// 1 − [`erfc`]. Relative error is below 1e-15 on the checked points (against
/// `scipy.special.erf`). NaN gives NaN; ±∞ gives ±1.
pub fn erf(x: f64) -> f64 {
    if x.is_nan() {
        f64::NAN
    } else if x < 0.0 {
        -erf(-x)
    } else if x <= ERF_SERIES_MAX {
        erf_series(x)
    } else {
        1.0 - erfc_continued_fraction(x)
    }
}

/// The complementary error function erfc(x) = 1 − erf(x), accurate in the
/// upper tail (it does not compute 1 − erf for large x).
///
/// For 0 ≤ x < 2 it is 1 − the series of [`erf`] (relative error ≲ 1e-13);
/// for x ≥ 2 the continued fraction
/// erfc(x) = e^(−x²)/√π · 1/(x + ½/(x + 1/(x + 3/2/(x + …)))), evaluated with
/// the modified Lentz method (relative error ≲ 1e-15, and no underflow until
/// e^(−x²) itself underflows, near x ≈ 27). erfc(−x) = 2 − erfc(x). NaN gives
/// NaN; +∞ gives 0 and −∞ gives 2.
pub fn erfc(x: f64) -> f64 {
    if x.is_nan() {
        f64::NAN
    } else if x < 0.0 {
        2.0 - erfc(-x)
    } else if x < ERFC_FRACTION_MIN {
        1.0 - erf_series(x)
    } else {
        erfc_continued_fraction(x)
    }
}

/// Above this |x|, [`erf`] switches from its series to 1 − erfc.
const ERF_SERIES_MAX: f64 = 3.0;
/// From this x on, [`erfc`] uses its continued fraction (≤ ~60 terms).
const ERFC_FRACTION_MIN: f64 = 2.0;
/// Safety cap on the terms of either expansion (never reached for finite x).
const MAX_TERMS: usize = 1000;

/// erf(x) for 0 ≤ x ≤ 3 by the all-positive series (no cancellation).
fn erf_series(x: f64) -> f64 {
    let x2 = x * x;
    let (mut term, mut sum) = (x, x);
    for n in 0..MAX_TERMS {
        term *= 2.0 * x2 / (2 * n + 3) as f64;
        sum += term;
        if term <= sum * 1e-17 {
            break;
        }
    }
    std::f64::consts::FRAC_2_SQRT_PI * (-x2).exp() * sum
}

/// erfc(x) for x ≥ 2 by its continued fraction (modified Lentz).
fn erfc_continued_fraction(x: f64) -> f64 {
    if x.is_infinite() {
        return 0.0;
    }
    const TINY: f64 = 1e-300;
    // f = x + a1/(x + a2/(x + ...)) with a_n = n/2.
    let (mut f, mut c, mut d) = (x, x, 0.0_f64);
    for n in 1..=MAX_TERMS {
        let a = n as f64 * 0.5;
        d = x + a * d;
        if d == 0.0 {
            d = TINY;
        }
        d = 1.0 / d;
        c = x + a / c;
        if c == 0.0 {
            c = TINY;
        }
        let delta = c * d;
        f *= delta;
        if (delta - 1.0).abs() < 1e-16 {
            break;
        }
    }
    (-x * x).exp() / (f * std::f64::consts::PI.sqrt())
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

    #[test]
    fn erf_matches_scipy() {
        // (x, scipy.special.erf(x), scipy.special.erfc(x)), scipy 1.17.1.
        let refs = [
            (0.0, 0.0, 1.0),
            (1e-10, 1.1283791670955126e-10, 0.999999999887162),
            (0.1, 0.1124629160182849, 0.8875370839817152),
            (0.5, 0.5204998778130465, 0.4795001221869535),
            (1.0, 0.8427007929497148, 0.15729920705028516),
            (1.5, 0.9661051464753108, 0.03389485352468927),
            (2.0, 0.9953222650189527, 0.004677734981047266),
            (2.9, 0.9999589021219005, 4.109787809945884e-05),
            (3.0, 0.9999779095030014, 2.2090496998585445e-05),
            (3.1, 0.9999883513426328, 1.1648657367199584e-05),
            (4.0, 0.9999999845827421, 1.541725790028002e-08),
            (5.0, 0.9999999999984626, 1.5374597944280347e-12),
            (6.0, 1.0, 2.1519736712498913e-17),
            (10.0, 1.0, 2.0884875837625446e-45),
            (26.0, 1.0, 5.663192408856145e-296),
        ];
        for (x, e, ec) in refs {
            let (a, b) = (erf(x), erfc(x));
            assert!((a - e).abs() <= 1e-15 * e.abs(), "erf({x}) = {a}, want {e}");
            assert!((b - ec).abs() <= 1e-13 * ec, "erfc({x}) = {b}, want {ec}");
            assert_eq!(erf(-x), -a);
            assert!((erfc(-x) - (2.0 - ec)).abs() <= 1e-15);
        }
        assert!(erf(f64::NAN).is_nan() && erfc(f64::NAN).is_nan());
        assert_eq!(erf(f64::INFINITY), 1.0);
        assert_eq!(erf(f64::NEG_INFINITY), -1.0);
        assert_eq!(erfc(f64::INFINITY), 0.0);
        assert_eq!(erfc(f64::NEG_INFINITY), 2.0);
    }
}
