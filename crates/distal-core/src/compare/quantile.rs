//! Quantiles of the standard normal and Student-t distributions, in pure
//! Rust, checked against `scipy.stats.norm.ppf` and `scipy.stats.t.ppf`
//! (`tests/compare.rs`, fixtures from `tools/fixtures/gen_compare.py`).
//!
//! * [`normal_quantile`] is Wichura's algorithm AS 241 (`PPND16`, Applied
//!   Statistics 37(3), 1988): three rational approximations, relative error
//!   about 1e-16 over the whole open interval (0, 1).
//! * [`student_t_quantile`] solves `P(T ≤ t) = p` for any real `df > 0`:
//!   closed forms for `df = 1` (Cauchy) and `df = 2`; for
//!   `df ≥ 1000·max(1, z)²` (`z` the normal quantile) the Cornish-Fisher
//!   expansion around `z` (Abramowitz & Stegun 26.7.5, terms to `df⁻⁴`,
//!   truncation error below 1e-17 relative there); otherwise a safeguarded
//!   Newton iteration
//!   on the t distribution's tail `P(T > t) = ½·I_{df/(df+t²)}(df/2, ½)`
//!   (the regularized incomplete beta function by its continued fraction,
//!   with `ln B` from Stirling's series so that large `df` loses nothing).
//!   Deep tails are solved for `ln t` against `ln P(T > t)`, the centre
//!   (`|p − ½| ≤ ¼`) against the central mass `P(|T| < t)`, so both keep full
//!   relative precision. `df = +∞` is the normal quantile.
//! * [`student_t_two_sided`] is the two-sided critical value
//!   `t.ppf((1 + level)/2, df)` (e.g. 12.706 for `level = 0.95, df = 1`),
//!   which replaces a table of `t_{0.975}` values.
//!
//! Why not a crate: `statrs` 0.19.1's `StudentsT::inverse_cdf` (AS 109 on
//! the inverse incomplete beta) panics for `p = 1e-300` and `df ≥ 100` and
//! did not return within a minute for some ordinary `(p, df)` of the grid
//! this module is tested on (measured on this project's machine).
//!
//! Every function returns [`Error::Invalid`](crate::Error::Invalid) (never a
//! panic) for a probability outside (0, 1), a level outside (0, 1), or a
//! `df` that is not `> 0`, and for the rare quantile beyond `f64::MAX`
//! (`df < 1` at extreme `p`).

use crate::error::{Result, invalid};

/// The standard normal quantile Φ⁻¹(p) (`scipy.stats.norm.ppf(p)`), for
/// `p` in the open interval (0, 1).
pub fn normal_quantile(p: f64) -> Result<f64> {
    check_open_unit("normal_quantile: p", p)?;
    Ok(as241(p))
}

/// The Student-t quantile `F⁻¹(p; df)` (`scipy.stats.t.ppf(p, df)`), for `p`
/// in (0, 1) and real `df > 0` (`f64::INFINITY` gives the normal quantile).
pub fn student_t_quantile(p: f64, df: f64) -> Result<f64> {
    check_open_unit("student_t_quantile: p", p)?;
    check_df("student_t_quantile", df)?;
    if p == 0.5 {
        return Ok(0.0);
    }
    // `1 - p` is exact for p ≥ ½ (Sterbenz), so the upper tail keeps its bits.
    let (tail, sign) = if p < 0.5 { (p, -1.0) } else { (1.0 - p, 1.0) };
    Ok(sign * upper_t(tail, df)?)
}

/// The two-sided Student-t critical value for a confidence `level` in (0, 1):
/// the `t > 0` with `P(|T| < t) = level`, i.e. `t.ppf((1 + level)/2, df)`.
/// A `mean ± t·s/√n` interval over `n` values uses `df = n − 1`.
pub fn student_t_two_sided(level: f64, df: f64) -> Result<f64> {
    check_open_unit("student_t_two_sided: level", level)?;
    check_df("student_t_two_sided", df)?;
    // For a small level, (1 − level)/2 rounds (to ½ below level ≈ 1e-16), so
    // the central mass is passed as given, and the normal quantile is taken
    // from its half (AS 241's central branch reads q = p − ½ = level/2).
    let tail = (1.0 - level) / 2.0;
    let z = if level <= 0.85 {
        as241_central(0.5 * level)
    } else {
        -as241(tail)
    };
    upper_t_at(
        Target {
            tail,
            central: level,
            z,
        },
        df,
    )
}

fn check_open_unit(what: &str, p: f64) -> Result<()> {
    if p > 0.0 && p < 1.0 {
        Ok(())
    } else {
        Err(invalid(format!(
            "{what} = {p} is outside the open interval (0, 1)"
        )))
    }
}

fn check_df(what: &str, df: f64) -> Result<()> {
    if df > 0.0 {
        Ok(())
    } else {
        Err(invalid(format!(
            "{what}: degrees of freedom df = {df} must be > 0 (or +inf)"
        )))
    }
}

// ---------------------------------------------------------------------------
// The normal quantile: AS 241.
// ---------------------------------------------------------------------------

/// Horner evaluation of `c[0] + c[1]·x + … + c[7]·x⁷`.
fn poly(c: &[f64; 8], x: f64) -> f64 {
    c.iter().rev().fold(0.0, |acc, &ci| acc * x + ci)
}

// The AS 241 coefficients are Wichura's published 20-digit values, kept
// verbatim so that they can be checked against the paper; each literal rounds
// to the nearest f64, which is what truncating them by hand would give.
/// AS 241, central region `|p − ½| ≤ 0.425`: numerator coefficients.
#[allow(clippy::excessive_precision)]
const A: [f64; 8] = [
    3.387_132_872_796_366_608_0,
    1.331_416_678_917_843_774_5e2,
    1.971_590_950_306_551_442_7e3,
    1.373_169_376_550_946_112_5e4,
    4.592_195_393_154_987_145_7e4,
    6.726_577_092_700_870_085_3e4,
    3.343_057_558_358_812_810_5e4,
    2.509_080_928_730_122_672_7e3,
];
/// AS 241, central region: denominator coefficients.
#[allow(clippy::excessive_precision)]
const B: [f64; 8] = [
    1.0,
    4.231_333_070_160_091_125_2e1,
    6.871_870_074_920_579_083_0e2,
    5.394_196_021_424_751_107_7e3,
    2.121_379_430_158_659_586_7e4,
    3.930_789_580_009_271_061_0e4,
    2.872_908_573_572_194_267_4e4,
    5.226_495_278_852_854_561_0e3,
];

/// AS 241 in its central region, from `q = p − ½` (`|q| ≤ 0.425`) given
/// exactly rather than through `p`.
fn as241_central(q: f64) -> f64 {
    debug_assert!(q.abs() <= 0.425);
    let r = 0.180625 - q * q;
    q * poly(&A, r) / poly(&B, r)
}

/// Wichura's PPND16 (AS 241) for `0 < p < 1`.
#[allow(clippy::excessive_precision)]
fn as241(p: f64) -> f64 {
    const C: [f64; 8] = [
        1.423_437_110_749_683_577_34,
        4.630_337_846_156_545_295_90,
        5.769_497_221_460_691_405_50,
        3.647_848_324_763_204_605_04,
        1.270_458_252_452_368_382_58,
        2.417_807_251_774_506_117_70e-1,
        2.272_384_498_926_918_458_33e-2,
        7.745_450_142_783_414_076_40e-4,
    ];
    const D: [f64; 8] = [
        1.0,
        2.053_191_626_637_758_821_87,
        1.676_384_830_183_803_849_40,
        6.897_673_349_851_000_045_50e-1,
        1.481_039_764_274_800_745_90e-1,
        1.519_866_656_361_645_719_66e-2,
        5.475_938_084_995_344_946_00e-4,
        1.050_750_071_644_416_843_24e-9,
    ];
    const E: [f64; 8] = [
        6.657_904_643_501_103_777_20,
        5.463_784_911_164_114_369_90,
        1.784_826_539_917_291_335_80,
        2.965_605_718_285_048_912_30e-1,
        2.653_218_952_657_612_309_30e-2,
        1.242_660_947_388_078_438_60e-3,
        2.711_555_568_743_487_578_15e-5,
        2.010_334_399_292_288_132_65e-7,
    ];
    const F: [f64; 8] = [
        1.0,
        5.998_322_065_558_879_376_90e-1,
        1.369_298_809_227_358_053_10e-1,
        1.487_536_129_085_061_485_25e-2,
        7.868_691_311_456_132_591_00e-4,
        1.846_318_317_510_054_681_80e-5,
        1.421_511_758_316_445_888_70e-7,
        2.044_263_103_389_939_785_64e-15,
    ];
    let q = p - 0.5;
    if q.abs() <= 0.425 {
        return as241_central(q);
    }
    let tail = if q < 0.0 { p } else { 1.0 - p };
    let r = (-tail.ln()).sqrt();
    let x = if r <= 5.0 {
        let r = r - 1.6;
        poly(&C, r) / poly(&D, r)
    } else {
        let r = r - 5.0;
        poly(&E, r) / poly(&F, r)
    };
    if q < 0.0 { -x } else { x }
}

// ---------------------------------------------------------------------------
// The Student-t quantile.
// ---------------------------------------------------------------------------

/// Newton iterations before giving up (convergence takes < 10 in practice).
const MAX_NEWTON: usize = 400;
/// Continued-fraction terms before giving up (O(√df) are needed).
const MAX_CF_TERMS: usize = 200_000;

/// The `t > 0` with `P(T > t) = tail`, for `0 < tail < ½`.
fn upper_t(tail: f64, df: f64) -> Result<f64> {
    debug_assert!(tail > 0.0 && tail < 0.5);
    upper_t_at(
        Target {
            tail,
            // Exact for tail ≥ ¼ (Sterbenz), where the centre solver reads it.
            central: 1.0 - 2.0 * tail,
            z: -as241(tail),
        },
        df,
    )
}

/// A quantile `t > 0` to find, described three ways: its upper tail
/// `P(T > t)`, its central mass `P(|T| < t) = 1 − 2·tail` and the normal
/// quantile `z` with the same tail. Each is read only where the caller has
/// it to full relative precision: `tail` below ¼, `central` from ¼ on (where
/// the tail may have been rounded, e.g. to ½), `z` everywhere.
#[derive(Clone, Copy)]
struct Target {
    tail: f64,
    central: f64,
    z: f64,
}

fn upper_t_at(target: Target, df: f64) -> Result<f64> {
    let Target { tail, central, z } = target;
    debug_assert!(tail > 0.0 && tail <= 0.5 && (0.0..1.0).contains(&central));
    if df == f64::INFINITY {
        return Ok(z);
    }
    if df == 1.0 {
        // Cauchy: t = cot(π·tail); near the centre tan(π·central/2) keeps
        // the relative precision.
        let pi = std::f64::consts::PI;
        return Ok(if tail < 0.25 {
            1.0 / (pi * tail).tan()
        } else {
            (0.5 * pi * central).tan()
        });
    }
    if df == 2.0 {
        // t = (1 − 2·tail)/√(2·tail·(1 − tail)); the root is well conditioned
        // at tail ≈ ½, the numerator is the central mass.
        return Ok(central / (2.0 * tail * (1.0 - tail)).sqrt());
    }
    if cornish_fisher_is_exact(z, df) {
        return Ok(cornish_fisher(z, df, 4));
    }
    let t = if tail < 0.25 {
        solve_tail(tail, z, df)?
    } else {
        solve_centre(central, z, df)?
    };
    if t.is_finite() {
        Ok(t)
    } else {
        Err(invalid(format!(
            "student_t_quantile: the quantile for tail probability {tail:e} at df = {df} exceeds f64::MAX"
        )))
    }
}

/// Whether the four-term Cornish-Fisher expansion is exact to f64 at the
/// normal quantile `z`: its truncation error, relative, is below
/// `1e-2 · max(1, |z|)^10 / df^5` (fitted with margin against the
/// iteration at df = 50…400 and |z| = 1.3…3.7, where it is
/// `0.05 / df^5` and `70 / df^5`), and this asks for it to be ≤ 1e-17,
/// i.e. `df ≥ 1000 · max(1, |z|)²` (df ≥ 10⁴ at z = 3, ≥ 1.4·10⁶ at
/// p = 1e-300).
fn cornish_fisher_is_exact(z: f64, df: f64) -> bool {
    df >= 1000.0 * z.abs().max(1.0).powi(2)
}

/// Cornish-Fisher expansion of the t quantile around the normal quantile `z`
/// (Abramowitz & Stegun 26.7.5), with `terms` (1 to 4) powers of `1/df`.
fn cornish_fisher(z: f64, df: f64, terms: usize) -> f64 {
    let z2 = z * z;
    let g = [
        z * (z2 + 1.0) / 4.0,
        z * ((5.0 * z2 + 16.0) * z2 + 3.0) / 96.0,
        z * (((3.0 * z2 + 19.0) * z2 + 17.0) * z2 - 15.0) / 384.0,
        z * ((((79.0 * z2 + 776.0) * z2 + 1482.0) * z2 - 1920.0) * z2 - 945.0) / 92160.0,
    ];
    let mut t = z;
    let mut scale = 1.0;
    for gi in g.iter().take(terms) {
        scale /= df;
        t += gi * scale;
    }
    t
}

/// What the solvers need at one `t > 0`: the upper tail `Q = P(T > t)`, its
/// log, the central mass `C = P(|T| < t) = 1 − 2Q`, and `ln f(t)`.
struct TPoint {
    ln_q: f64,
    central: f64,
    ln_density: f64,
}

fn t_point(t: f64, df: f64) -> Result<TPoint> {
    let a = 0.5 * df;
    let b = 0.5;
    // x = df/(df+t²) and y = t²/(df+t²) (and their logs) without cancellation,
    // overflow or underflow: through w = t/√df, u = w², in logs at the extremes.
    let ln_w = t.ln() - 0.5 * df.ln();
    let (x, y, ln_x, ln_y) = if ln_w.abs() <= 345.0 {
        // |ln w| ≤ 345: u = w² is a normal float.
        let w = t / df.sqrt();
        let u = w * w;
        let ln_x = -u.ln_1p();
        (1.0 / (1.0 + u), u / (1.0 + u), ln_x, 2.0 * ln_w + ln_x)
    } else if ln_w > 0.0 {
        // u > 1e300: x = 1/(1+u) ≈ 1/u, y = 1 − x.
        let ln_y = -(-2.0 * ln_w).exp().ln_1p();
        ((-2.0 * ln_w).exp(), 1.0, -2.0 * ln_w + ln_y, ln_y)
    } else {
        // u < 1e-300: y = u/(1+u) ≈ u, x = 1 − y.
        let ln_x = -(2.0 * ln_w).exp().ln_1p();
        (1.0, (2.0 * ln_w).exp(), ln_x, 2.0 * ln_w + ln_x)
    };
    let lbeta = ln_beta(a, b);
    let ib = inc_beta(a, b, x, y, ln_x, ln_y, lbeta)?;
    let ln_density = (a + b) * ln_x - 0.5 * df.ln() - lbeta;
    Ok(TPoint {
        ln_q: ib.ln_value - std::f64::consts::LN_2,
        central: ib.complement,
        ln_density,
    })
}

/// Deep tail (`tail < ¼`): solve `ln Q(eˢ) = ln tail` for `s = ln t`
/// (`z`, the normal quantile of the same tail, seeds the start).
fn solve_tail(tail: f64, z: f64, df: f64) -> Result<f64> {
    let ln_tail = tail.ln();
    // g(s) = ln Q(e^s) − ln tail is decreasing; g'(s) = −t·f(t)/Q(t).
    let eval = |s: f64| -> Result<(f64, f64)> {
        let pt = t_point(s.exp(), df)?;
        Ok((pt.ln_q - ln_tail, -(s + pt.ln_density - pt.ln_q).exp()))
    };
    // Starting points: the normal-based expansion and the power-law tail
    // Q(t) ≈ df^(df/2 − 1) t^(−df) / B(df/2, ½); the better one starts.
    let s_cf = cornish_fisher(z, df, 2).max(1e-3).ln();
    let s_pow = 0.5 * df.ln() - (df.ln() + ln_beta(0.5 * df, 0.5) + ln_tail) / df;
    let s_pow = s_pow.min(S_MAX);
    let (g_cf, _) = eval(s_cf)?;
    let (g_pow, _) = eval(s_pow)?;
    let s0 = if g_cf.abs() <= g_pow.abs() {
        s_cf
    } else {
        s_pow
    };
    let s = newton_decreasing(eval, s0, 1.0, S_MAX)?;
    Ok(s.exp())
}

/// `ln(f64::MAX)`: no quantile beyond `e^S_MAX` is representable.
const S_MAX: f64 = 709.78;

/// Centre (`tail ≥ ¼`): solve `C(t) = P(|T| < t) = central` for `t`
/// (`z`, the normal quantile of the same tail, seeds the start).
fn solve_centre(central: f64, z: f64, df: f64) -> Result<f64> {
    // h(t) = central − C(t) is decreasing; h'(t) = −2 f(t).
    let eval = |t: f64| -> Result<(f64, f64)> {
        let pt = t_point(t, df)?;
        Ok((central - pt.central, -2.0 * pt.ln_density.exp()))
    };
    let t0 = cornish_fisher(z, df, 2).clamp(f64::MIN_POSITIVE, 1e300);
    newton_decreasing(eval, t0, t0, f64::MAX)
}

/// Root of a decreasing function `g` by Newton's method kept inside a
/// bracket (bisection when a step leaves it). `step` is the initial
/// bracket-search stride in the variable's units (doubling each time);
/// `max` bounds the search upwards. For `solve_centre`, where the variable is
/// `t > 0`, the lower end of the search stops at 0 (where `g > 0`).
fn newton_decreasing<F>(eval: F, x0: f64, step: f64, max: f64) -> Result<f64>
where
    F: Fn(f64) -> Result<(f64, f64)>,
{
    let (g0, d0) = eval(x0)?;
    if g0 == 0.0 {
        return Ok(x0);
    }
    // Find a bracket lo < root < hi with g(lo) > 0 > g(hi).
    let (mut lo, mut hi) = (f64::NAN, f64::NAN);
    let mut stride = step;
    if g0 > 0.0 {
        lo = x0;
        let mut x = x0;
        for _ in 0..2000 {
            if x >= max {
                return Err(invalid(format!(
                    "student_t_quantile: the quantile lies beyond {max:e} (exceeds f64::MAX)"
                )));
            }
            x = (x + stride).min(max);
            stride *= 2.0;
            let (g, _) = eval(x)?;
            if g <= 0.0 {
                hi = x;
                break;
            }
            lo = x;
        }
    } else {
        hi = x0;
        let mut x = x0;
        for _ in 0..2000 {
            // For the centre's t > 0, halve towards 0 rather than step below it.
            x = if max == f64::MAX { x * 0.5 } else { x - stride };
            stride *= 2.0;
            let (g, _) = eval(x)?;
            if g >= 0.0 {
                lo = x;
                break;
            }
            hi = x;
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return Err(invalid("student_t_quantile: no bracket found for the root"));
    }
    let (mut x, mut g, mut d) = (x0.clamp(lo, hi), g0, d0);
    if x != x0 {
        (g, d) = eval(x)?;
    }
    for _ in 0..MAX_NEWTON {
        let newton = x - g / d;
        let next = if newton > lo && newton < hi && newton.is_finite() {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if (next - x).abs() <= 4.0 * f64::EPSILON * x.abs() || next == lo || next == hi {
            return Ok(next);
        }
        x = next;
        (g, d) = eval(x)?;
        if g == 0.0 {
            return Ok(x);
        }
        if g > 0.0 {
            lo = x;
        } else {
            hi = x;
        }
        if hi - lo <= 2.0 * f64::EPSILON * x.abs() {
            return Ok(x);
        }
    }
    Err(invalid(format!(
        "student_t_quantile: Newton iteration did not converge (bracket [{lo:e}, {hi:e}])"
    )))
}

// ---------------------------------------------------------------------------
// Special functions: ln Γ, ln B, the regularized incomplete beta function.
// ---------------------------------------------------------------------------

/// ln √(2π).
const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

/// The remainder of Stirling's series, `ln Γ(x) − [(x − ½) ln x − x + ln √(2π)]`,
/// for `x ≥ 10` (eight terms; the first omitted one is below 2e-18 there).
fn stirling_correction(x: f64) -> f64 {
    // B_{2k} / (2k (2k − 1)), k = 1..=8.
    const C: [f64; 8] = [
        1.0 / 12.0,
        -1.0 / 360.0,
        1.0 / 1260.0,
        -1.0 / 1680.0,
        1.0 / 1188.0,
        -691.0 / 360_360.0,
        1.0 / 156.0,
        -3617.0 / 122_400.0,
    ];
    let inv = 1.0 / x;
    let inv2 = inv * inv;
    C.iter().rev().fold(0.0, |acc, &c| acc * inv2 + c) * inv
}

/// ln Γ(x) for `x > 0`: Stirling's series from 10 on, below that shifted up
/// by the recurrence Γ(x + n) = x(x+1)…(x+n−1) Γ(x) (absolute error ≲ 2e-15).
fn ln_gamma(x: f64) -> f64 {
    if x >= 10.0 {
        return (x - 0.5) * x.ln() - x + LN_SQRT_2PI + stirling_correction(x);
    }
    let mut prod = 1.0;
    let mut y = x;
    while y < 10.0 {
        prod *= y;
        y += 1.0;
    }
    ln_gamma(y) - prod.ln()
}

/// ln B(a, b) for `a, b > 0`, without the cancellation of
/// `ln Γ(a) + ln Γ(b) − ln Γ(a + b)` when an argument is large: the Stirling
/// terms are combined analytically (as in R's `lbeta`).
fn ln_beta(a: f64, b: f64) -> f64 {
    let (p, q) = if a < b { (a, b) } else { (b, a) };
    if p >= 10.0 {
        let corr = stirling_correction(p) + stirling_correction(q) - stirling_correction(p + q);
        -0.5 * q.ln()
            + LN_SQRT_2PI
            + corr
            + (p - 0.5) * (p / (p + q)).ln()
            + q * (-p / (p + q)).ln_1p()
    } else if q >= 10.0 {
        let corr = stirling_correction(q) - stirling_correction(p + q);
        ln_gamma(p) + corr + p - p * (p + q).ln() + (q - 0.5) * (-p / (p + q)).ln_1p()
    } else {
        ln_gamma(p) + ln_gamma(q) - ln_gamma(p + q)
    }
}

/// `I_x(a, b)`, its complement `I_y(b, a) = 1 − I_x(a, b)` (each accurate to
/// full relative precision where it is the small one) and `ln I_x(a, b)`.
struct IncBeta {
    ln_value: f64,
    complement: f64,
}

/// The regularized incomplete beta function at `x` (with `y = 1 − x` and both
/// logs given by the caller, computed without cancellation), by the continued
/// fraction of Numerical Recipes §6.4 (modified Lentz) on whichever side
/// converges: `I_x(a,b) = x^a y^b / (a B(a,b)) · cf(a, b, x)` when
/// `x < (a+1)/(a+b+2)`, else through `1 − I_y(b, a)`.
fn inc_beta(a: f64, b: f64, x: f64, y: f64, ln_x: f64, ln_y: f64, lbeta: f64) -> Result<IncBeta> {
    let ln_front = a * ln_x + b * ln_y - lbeta;
    if x < (a + 1.0) / (a + b + 2.0) {
        let ln_value = ln_front + beta_cf(a, b, x)?.ln() - a.ln();
        Ok(IncBeta {
            ln_value,
            complement: -ln_value.exp_m1(),
        })
    } else {
        let complement = (ln_front - b.ln()).exp() * beta_cf(b, a, y)?;
        Ok(IncBeta {
            ln_value: (-complement).ln_1p(),
            complement,
        })
    }
}

/// The continued fraction of `I_x(a, b)` (modified Lentz).
fn beta_cf(a: f64, b: f64, x: f64) -> Result<f64> {
    const TINY: f64 = 1e-300;
    let fix = |v: f64| if v.abs() < TINY { TINY } else { v };
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 / fix(1.0 - qab * x / qap);
    let mut h = d;
    for m in 1..=MAX_CF_TERMS {
        let m = m as f64;
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 / fix(1.0 + aa * d);
        c = fix(1.0 + aa / c);
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 / fix(1.0 + aa * d);
        c = fix(1.0 + aa / c);
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() <= f64::EPSILON {
            return Ok(h);
        }
    }
    Err(invalid(format!(
        "incomplete beta: continued fraction for a = {a}, b = {b}, x = {x} did not converge"
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_gamma_matches_known_values() {
        // (x, ln Γ(x)) from mpmath 1.3.0 (40 digits), rounded to f64.
        let refs = [
            (0.05, 2.968_879_201_051_730_6),
            (0.5, 0.572_364_942_924_700_1),
            (1.0, 0.0),
            (2.5, 0.284_682_870_472_919_2),
            (9.99, 12.779_315_214_350_193),
            (10.0, 12.801_827_480_081_469),
            (123.4, 469.336_097_442_190_6),
            (1e6, 12_815_504.569_147_611),
        ];
        for (x, want) in refs {
            let got = ln_gamma(x);
            assert!(
                (got - want).abs() <= 4e-15 * want.abs().max(1.0),
                "lgamma({x}) = {got}, want {want}"
            );
        }
    }

    #[test]
    fn ln_beta_large_arguments_keep_precision() {
        // ln B(a, ½) from mpmath 1.3.0 (scipy.special.betaln is off by 1e-9
        // at a = 1e6, which this function must not be).
        for (a, want) in [
            (1e4, -4.032_792_743_063_396),
            (1e6, -6.335_390_211_057_437),
            (1e9, -9.789_267_975_423_506),
        ] {
            let got = ln_beta(a, 0.5);
            assert!(
                (got - want).abs() < 4e-15 * want.abs(),
                "ln B({a}, 0.5) = {got}, want {want}"
            );
        }
        // Symmetric, and the small branch agrees with the large ones at 10.
        assert_eq!(ln_beta(3.0, 40.0), ln_beta(40.0, 3.0));
        let direct = ln_gamma(9.5) + ln_gamma(0.5) - ln_gamma(10.0);
        assert!((ln_beta(9.5, 0.5) - direct).abs() < 1e-14);
    }

    #[test]
    fn cornish_fisher_error_shrinks_like_df_to_the_minus_five() {
        // The expansion against the iteration: doubling df divides the error by
        // ~32 (a wrong coefficient would leave a df⁻⁴ or df⁻³ error).
        let z = -as241(1e-4);
        let err = |df: f64| {
            let exact = solve_tail(1e-4, z, df).unwrap();
            (cornish_fisher(z, df, 4) - exact).abs() / exact
        };
        let (e1, e2) = (err(100.0), err(200.0));
        assert!(e1 > 1e-10 && e1 < 1e-8, "{e1:e}");
        assert!((e1 / e2) > 25.0 && (e1 / e2) < 40.0, "{e1:e} / {e2:e}");
    }

    #[test]
    fn closed_forms_agree_with_the_iteration() {
        // df = 1 and 2 have closed forms; the general solver must agree.
        for tail in [1e-12, 1e-3, 0.1, 0.3, 0.49] {
            for df in [1.0, 2.0] {
                let closed = upper_t(tail, df).unwrap();
                let solved = if tail < 0.25 {
                    solve_tail(tail, -as241(tail), df).unwrap()
                } else {
                    solve_centre(1.0 - 2.0 * tail, -as241(tail), df).unwrap()
                };
                assert!(
                    (closed - solved).abs() <= 1e-13 * closed,
                    "tail {tail} df {df}: {closed} vs {solved}"
                );
            }
        }
    }

    #[test]
    fn two_sided_keeps_precision_at_small_levels() {
        // P(|T| < t) = level ≈ 2 f(0) t for t → 0, f(0) = 1/(√df B(df/2, ½)),
        // with relative corrections O(t²) (≤ 1e-19 here). (1 − level)/2
        // rounds to ½ below level ≈ 1e-16, so the tail alone cannot give t.
        for level in [1e-300, 1e-17, 1e-10] {
            for df in [0.5, 1.0, 2.0, 3.0, 7.5, 30.0, 1e4, 1e7, f64::INFINITY] {
                let want = if df == f64::INFINITY {
                    level * (0.5 * std::f64::consts::PI).sqrt()
                } else {
                    0.5 * level * df.sqrt() * ln_beta(0.5 * df, 0.5).exp()
                };
                let got = student_t_two_sided(level, df).unwrap();
                assert!(
                    (got - want).abs() <= 1e-13 * want,
                    "level {level:e} df {df}: {got:e}, want {want:e}"
                );
            }
        }
        // It meets the one-sided quantile at levels k/2ⁿ, where (1 + level)/2
        // and (1 − level)/2 are exact, through either path (central or tail).
        for (level, df) in [
            (0.25, 3.0),
            (0.25, 1.0),
            (0.5, 7.5),
            (0.5, f64::INFINITY),
            (0.75, 2.0),
            (0.875, 40.0),
            (0.998_046_875, 1.0),
            (0.998_046_875, 5.5),
        ] {
            let one = student_t_quantile(0.5 + 0.5 * level, df).unwrap();
            let two = student_t_two_sided(level, df).unwrap();
            assert!(
                (one - two).abs() <= 1e-14 * one,
                "{level} {df}: {one} vs {two}"
            );
        }
    }

    #[test]
    fn rejects_bad_arguments() {
        for p in [0.0, 1.0, -0.1, 1.5, f64::NAN] {
            assert!(normal_quantile(p).is_err());
            assert!(student_t_quantile(p, 3.0).is_err());
            assert!(student_t_two_sided(p, 3.0).is_err());
        }
        for df in [0.0, -1.0, f64::NAN, f64::NEG_INFINITY] {
            let e = student_t_quantile(0.9, df).unwrap_err().to_string();
            assert!(e.contains("df"), "{e}");
        }
        // A quantile beyond f64::MAX is an error, not inf.
        let e = student_t_quantile(1e-300, 0.1).unwrap_err().to_string();
        assert!(e.contains("f64::MAX"), "{e}");
    }
}
