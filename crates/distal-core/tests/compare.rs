//! distal-core's `compare` module: quantiles against scipy (and mpmath), the
//! bootstrap arithmetic against numpy on given resample index sets, the
//! planning variance against a brute-force covariance sum (fixtures in
//! `tests/fixtures/compare/`, written by `tools/fixtures/gen_compare.py`,
//! numpy 2.4.6, scipy 1.17.1, mpmath 1.3.0), and the statistics' invariants,
//! coverage and errors.
//!
//! Tolerances: quantiles within 1e-9 relative of scipy (where scipy agrees
//! with mpmath to 1e-12; the manifest lists the points where it does not,
//! which are checked against mpmath only) and within 2e-13 relative of
//! mpmath everywhere; the bootstrap arithmetic within 1e-12 of numpy; the
//! planning SE within 1e-12 relative of the brute-force sum.

use std::path::{Path, PathBuf};

use distal_core::compare::{
    BootstrapSpec, DEFAULT_ALPHA, DEFAULT_POWER, MAX_RESAMPLES, Outcomes, PlanningAssumptions,
    mde_multiplier, minimum_detectable_difference, normal_quantile, paired_difference,
    percentile_p_value, planned_difference_se, planned_minimum_detectable_difference,
    replicate_difference, replicate_mean, student_t_quantile, student_t_two_sided, success,
    summarize_replicates,
};
use proptest::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/compare")
}

fn manifest() -> Value {
    let path = dir().join("manifest.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("manifest.json parses")
}

fn npy(name: &Value) -> npyz::NpyFile<std::io::BufReader<std::fs::File>> {
    let path = dir().join(name.as_str().expect("a file name"));
    let f = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    npyz::NpyFile::new(std::io::BufReader::new(f)).expect("a .npy file")
}

/// A 2-D float64 array as rows.
fn f64_rows(name: &Value) -> Vec<Vec<f64>> {
    let file = npy(name);
    let shape = file.shape().to_vec();
    let data = file.into_vec::<f64>().expect("float64 data");
    match shape.as_slice() {
        [_, cols] => data.chunks(*cols as usize).map(<[f64]>::to_vec).collect(),
        [_] => vec![data],
        other => panic!("unexpected shape {other:?}"),
    }
}

fn f64s(name: &Value) -> Vec<f64> {
    npy(name).into_vec::<f64>().expect("float64 data")
}

/// A 2-D int64 array as rows of indices.
fn index_rows(name: &Value) -> Vec<Vec<usize>> {
    let file = npy(name);
    let cols = file.shape()[1] as usize;
    let data = file.into_vec::<i64>().expect("int64 data");
    data.chunks(cols)
        .map(|r| r.iter().map(|&i| i as usize).collect())
        .collect()
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("a number, got {v}"))
}

fn rel_err(got: f64, want: f64) -> f64 {
    if got == want {
        0.0
    } else {
        (got - want).abs() / want.abs().max(f64::MIN_POSITIVE)
    }
}

fn keys(n: usize) -> Vec<usize> {
    (0..n).collect()
}

// ---------------------------------------------------------------------------
// Quantiles.
// ---------------------------------------------------------------------------

#[test]
fn normal_quantile_matches_scipy_and_mpmath() {
    let m = manifest();
    let (mut worst_scipy, mut worst_mp) = (0.0f64, 0.0f64);
    for case in m["normal"].as_array().unwrap() {
        let p = num(&case["p"]);
        let got = normal_quantile(p).unwrap();
        let (e_sp, e_mp) = (
            rel_err(got, num(&case["scipy"])),
            rel_err(got, num(&case["mpmath"])),
        );
        assert!(
            e_sp <= 1e-9,
            "norm.ppf({p}): {got} vs scipy {}",
            case["scipy"]
        );
        assert!(
            e_mp <= 2e-13,
            "norm.ppf({p}): {got} vs mpmath {}",
            case["mpmath"]
        );
        worst_scipy = worst_scipy.max(e_sp);
        worst_mp = worst_mp.max(e_mp);
    }
    println!(
        "normal quantile: worst relative error {worst_scipy:.1e} vs scipy, {worst_mp:.1e} vs mpmath"
    );
}

#[test]
fn student_t_quantile_matches_scipy_and_mpmath() {
    let m = manifest();
    let (mut worst_scipy, mut worst_mp, mut n_scipy, mut n_overflow) = (0.0f64, 0.0f64, 0, 0);
    for case in m["student_t"].as_array().unwrap() {
        let p = num(&case["p"]);
        let df = match &case["df"] {
            Value::String(s) if s == "inf" => f64::INFINITY,
            v => num(v),
        };
        let got = student_t_quantile(p, df);
        if case["overflow"].as_bool().unwrap() {
            let e = got
                .expect_err("a quantile beyond f64::MAX is an error")
                .to_string();
            assert!(e.contains("f64::MAX"), "{e}");
            n_overflow += 1;
            continue;
        }
        let got = got.unwrap_or_else(|e| panic!("t.ppf({p}, {df}): {e}"));
        let e_mp = rel_err(got, num(&case["mpmath"]));
        if e_mp > 1e-14 {
            println!("  t.ppf({p:e}, {df}): relative error {e_mp:.1e} vs mpmath");
        }
        assert!(
            e_mp <= 2e-13,
            "t.ppf({p}, {df}) = {got}, mpmath {}",
            case["mpmath"]
        );
        worst_mp = worst_mp.max(e_mp);
        if case["scipy_reliable"].as_bool().unwrap() {
            let e_sp = rel_err(got, num(&case["scipy"]));
            assert!(
                e_sp <= 1e-9,
                "t.ppf({p}, {df}) = {got}, scipy {}",
                case["scipy"]
            );
            worst_scipy = worst_scipy.max(e_sp);
            n_scipy += 1;
        }
    }
    let n_unreliable = m["student_t_scipy_unreliable"].as_array().unwrap().len();
    println!(
        "t quantile: worst relative error {worst_scipy:.1e} vs scipy ({n_scipy} points), \
         {worst_mp:.1e} vs mpmath; {n_overflow} overflow errors; {n_unreliable} points where scipy is off"
    );
    assert!(n_scipy > 500, "{n_scipy}");
}

#[test]
fn student_t_two_sided_matches_scipy_and_the_reports_table() {
    let m = manifest();
    for case in m["student_t_two_sided"].as_array().unwrap() {
        let (level, df) = (num(&case["level"]), num(&case["df"]));
        let got = student_t_two_sided(level, df).unwrap();
        assert!(
            rel_err(got, num(&case["scipy"])) <= 1e-9,
            "level {level} df {df}: {got}"
        );
    }
    // The report's 30-entry T975 table (three decimals) for 1..=30 df.
    const T975: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    for (i, want) in T975.iter().enumerate() {
        let got = student_t_two_sided(0.95, (i + 1) as f64).unwrap();
        assert_eq!((got * 1000.0).round() / 1000.0, *want, "df {}", i + 1);
    }
    // Symmetry and the definition.
    for df in [1.0, 3.0, 7.5, 40.0] {
        let t = student_t_two_sided(0.9, df).unwrap();
        // (1 − 0.9)/2 and 1 − 0.95 differ in the last bits, hence 1e-14.
        assert!(rel_err(t, student_t_quantile(0.95, df).unwrap()) < 1e-14);
        assert!(rel_err(-t, student_t_quantile(0.05, df).unwrap()) < 1e-14);
    }
}

// ---------------------------------------------------------------------------
// The bootstrap arithmetic against numpy.
// ---------------------------------------------------------------------------

#[test]
fn bootstrap_arithmetic_matches_numpy() {
    let m = manifest();
    for case in m["bootstrap"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (a_rows, b_rows) = (f64_rows(&case["a"]), f64_rows(&case["b"]));
        let e = a_rows[0].len();
        let a = Outcomes::from_values(keys(e), &a_rows).unwrap();
        let b = Outcomes::from_values(keys(e), &b_rows).unwrap();
        assert!(
            (a.mean() - num(&case["grid_mean_a"])).abs() <= 1e-12,
            "{name}"
        );
        assert!(
            (b.mean() - num(&case["grid_mean_b"])).abs() <= 1e-12,
            "{name}"
        );
        let (eps, sa, sb) = (
            index_rows(&case["episodes"]),
            index_rows(&case["seeds_a"]),
            index_rows(&case["seeds_b"]),
        );
        let (want_a, want_b, want_d) = (
            f64s(&case["mean_a"]),
            f64s(&case["mean_b"]),
            f64s(&case["difference"]),
        );
        let mut reps_a = Vec::new();
        let mut reps_d = Vec::new();
        for r in 0..eps.len() {
            let ra = replicate_mean(&a, &sa[r], &eps[r]).unwrap();
            let rb = replicate_mean(&b, &sb[r], &eps[r]).unwrap();
            let rd = replicate_difference(&a, &b, &eps[r], &sa[r], &sb[r]).unwrap();
            assert!(
                (ra - want_a[r]).abs() <= 1e-12,
                "{name} rep {r}: {ra} vs {}",
                want_a[r]
            );
            assert!(
                (rb - want_b[r]).abs() <= 1e-12,
                "{name} rep {r}: {rb} vs {}",
                want_b[r]
            );
            assert!(
                (rd - want_d[r]).abs() <= 1e-12,
                "{name} rep {r}: {rd} vs {}",
                want_d[r]
            );
            reps_a.push(ra);
            reps_d.push(rd);
        }
        for s in case["summaries"].as_array().unwrap() {
            let level = num(&s["level"]);
            let sum_a = summarize_replicates(&reps_a, level).unwrap();
            let sum_d = summarize_replicates(&reps_d, level).unwrap();
            for i in 0..2 {
                assert!(
                    (sum_a.ci[i] - num(&s["ci_a"][i])).abs() <= 1e-12,
                    "{name} {level}"
                );
                assert!(
                    (sum_d.ci[i] - num(&s["ci_difference"][i])).abs() <= 1e-12,
                    "{name} {level}"
                );
            }
            assert!(
                (sum_a.se - num(&s["se_a"])).abs() <= 1e-12,
                "{name} {level}"
            );
            assert!(
                (sum_d.se - num(&s["se_difference"])).abs() <= 1e-12,
                "{name} {level}"
            );
        }
        assert_eq!(
            percentile_p_value(&reps_d).unwrap(),
            num(&case["p_value"]),
            "{name}"
        );
    }
}

// ---------------------------------------------------------------------------
// Minimum detectable differences.
// ---------------------------------------------------------------------------

#[test]
fn planning_se_matches_the_brute_force_covariance_sum() {
    let m = manifest();
    for case in m["planning"].as_array().unwrap() {
        let plan = PlanningAssumptions {
            p: num(&case["p"]),
            n_episodes: case["n_episodes"].as_u64().unwrap() as usize,
            n_seeds_a: case["n_seeds_a"].as_u64().unwrap() as usize,
            n_seeds_b: case["n_seeds_b"].as_u64().unwrap() as usize,
            seed_variance: num(&case["seed_variance"]),
            episode_correlation: num(&case["episode_correlation"]),
        };
        let se = planned_difference_se(&plan).unwrap();
        assert!(
            rel_err(se, num(&case["se"])) <= 1e-12,
            "{plan:?}: {se} vs {}",
            case["se"]
        );
        let mde = planned_minimum_detectable_difference(&plan, 0.05, 0.8).unwrap();
        assert!(rel_err(mde, se * mde_multiplier(0.05, 0.8).unwrap()) <= 1e-15);
    }
    for case in m["mde"].as_array().unwrap() {
        let (alpha, power) = (num(&case["alpha"]), num(&case["power"]));
        let got = mde_multiplier(alpha, power).unwrap();
        assert!(
            rel_err(got, num(&case["multiplier"])) <= 1e-9,
            "{alpha} {power}: {got}"
        );
        assert_eq!(
            minimum_detectable_difference(0.5, alpha, power).unwrap(),
            0.5 * got
        );
    }
    assert_eq!((DEFAULT_ALPHA, DEFAULT_POWER), (0.05, 0.8));
}

/// The data-generating model of the planning formula, with two-point effects
/// so that success probabilities stay in [0, 1]: `π = p + a_P(s) + b(e)`,
/// `a = ±√τ²` per policy seed, `b = ±√(ρv)` per episode (shared by every
/// training run), `y ~ Bernoulli(π)`.
struct Model {
    p_a: f64,
    p_b: f64,
    seed_sd: f64,
    episode_sd: f64,
    n_seeds_a: usize,
    n_seeds_b: usize,
    n_episodes: usize,
}

impl Model {
    fn draw(&self, rng: &mut ChaCha8Rng) -> (Outcomes<usize>, Outcomes<usize>) {
        let sign = |rng: &mut ChaCha8Rng| if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let b: Vec<f64> = (0..self.n_episodes)
            .map(|_| sign(rng) * self.episode_sd)
            .collect();
        let mut grid = |p: f64, n_seeds: usize| {
            let rows: Vec<Vec<bool>> = (0..n_seeds)
                .map(|_| {
                    let a = sign(rng) * self.seed_sd;
                    b.iter().map(|be| rng.random_bool(p + a + be)).collect()
                })
                .collect();
            Outcomes::from_bools(keys(self.n_episodes), &rows).unwrap()
        };
        let ga = grid(self.p_a, self.n_seeds_a);
        let gb = grid(self.p_b, self.n_seeds_b);
        (ga, gb)
    }
}

/// Coverage of the 95% CI of `A − B` (and of A's success) over `n` datasets,
/// the SD of the point estimates and the mean bootstrap SE.
fn coverage(model: &Model, n: usize, seed: u64) -> (f64, f64, f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let spec = BootstrapSpec {
        n_resamples: 1000,
        ..BootstrapSpec::default()
    };
    let truth = model.p_a - model.p_b;
    let (mut hit_d, mut hit_a, mut ds, mut ses) = (0, 0, Vec::new(), Vec::new());
    for i in 0..n {
        let (a, b) = model.draw(&mut rng);
        let spec = BootstrapSpec {
            seed: i as u64,
            ..spec
        };
        let d = paired_difference(&a, &b, &spec).unwrap();
        let s = success(&a, &spec).unwrap();
        hit_d += usize::from(d.ci[0] <= truth && truth <= d.ci[1]);
        hit_a += usize::from(s.ci[0] <= model.p_a && model.p_a <= s.ci[1]);
        ds.push(d.difference);
        ses.push(d.se);
    }
    let mean = ds.iter().sum::<f64>() / n as f64;
    let sd = (ds.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    let mean_se = ses.iter().sum::<f64>() / n as f64;
    (
        hit_d as f64 / n as f64,
        hit_a as f64 / n as f64,
        sd,
        mean_se,
    )
}

#[test]
fn coverage_on_synthetic_data() {
    // DistAL-like (3 seeds) against a base (1 seed) and against another
    // 3-seed method, episode effects shared, modest seed spread (±3 points),
    // true differences 0.15 and 0.
    let settings = [
        ("3 vs 1 seeds, diff 0.15", 0.60, 0.45, 0.03, 0.3, 3, 1, 120),
        ("3 vs 3 seeds, diff 0", 0.50, 0.50, 0.03, 0.3, 3, 3, 120),
        (
            "5 vs 5 seeds, diff 0.1, seed sd 0.1",
            0.55,
            0.45,
            0.10,
            0.25,
            5,
            5,
            60,
        ),
    ];
    for (name, p_a, p_b, seed_sd, episode_sd, s_a, s_b, e) in settings {
        let model = Model {
            p_a,
            p_b,
            seed_sd,
            episode_sd,
            n_seeds_a: s_a,
            n_seeds_b: s_b,
            n_episodes: e,
        };
        let (cov_d, cov_a, sd, mean_se) = coverage(&model, 200, 7);
        println!(
            "{name}: coverage of A − B {cov_d:.3}, of A {cov_a:.3}; SD of D {sd:.4}, mean bootstrap SE {mean_se:.4}"
        );
        assert!(cov_d >= 0.90, "{name}: difference coverage {cov_d}");
        assert!(cov_a >= 0.90, "{name}: success coverage {cov_a}");
    }
}

#[test]
fn planned_se_matches_simulation() {
    // Under the null (p_A = p_B = ½) the SD of D over simulated datasets is
    // the planning formula's SE, within Monte Carlo error (2000 datasets:
    // the SD's relative standard error is ~1.6%).
    let (seed_sd, episode_sd) = (0.1f64, 0.3f64);
    let model = Model {
        p_a: 0.5,
        p_b: 0.5,
        seed_sd,
        episode_sd,
        n_seeds_a: 3,
        n_seeds_b: 2,
        n_episodes: 40,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let ds: Vec<f64> = (0..2000)
        .map(|_| {
            let (a, b) = model.draw(&mut rng);
            a.mean() - b.mean()
        })
        .collect();
    let mean = ds.iter().sum::<f64>() / ds.len() as f64;
    let sd = (ds.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (ds.len() - 1) as f64).sqrt();
    let v = 0.25;
    let plan = PlanningAssumptions {
        p: 0.5,
        n_episodes: 40,
        n_seeds_a: 3,
        n_seeds_b: 2,
        seed_variance: seed_sd * seed_sd,
        episode_correlation: episode_sd * episode_sd / v,
    };
    let se = planned_difference_se(&plan).unwrap();
    println!("planned SE {se:.5}, simulated SD {sd:.5}");
    assert!((sd / se - 1.0).abs() < 0.05, "planned {se}, simulated {sd}");
}

// ---------------------------------------------------------------------------
// Invariants and closed forms.
// ---------------------------------------------------------------------------

fn random_grid(rng: &mut ChaCha8Rng, n_seeds: usize, n_eps: usize, p: f64) -> Vec<Vec<bool>> {
    (0..n_seeds)
        .map(|_| (0..n_eps).map(|_| rng.random_bool(p)).collect())
        .collect()
}

#[test]
fn identical_policies_differ_by_zero() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let rows = random_grid(&mut rng, 3, 50, 0.4);
    let a = Outcomes::from_bools(keys(50), &rows).unwrap();
    let d = paired_difference(&a, &a, &BootstrapSpec::default()).unwrap();
    assert_eq!(d.difference, 0.0);
    assert!(d.ci[0] <= 0.0 && 0.0 <= d.ci[1], "{:?}", d.ci);
    assert!(!d.excludes_zero());
    // One seed each: the shared episode resample cancels exactly.
    let one = Outcomes::from_bools(keys(50), &rows[..1]).unwrap();
    let d = paired_difference(&one, &one, &BootstrapSpec::default()).unwrap();
    assert_eq!(
        (d.difference, d.ci, d.se, d.p_value),
        (0.0, [0.0, 0.0], 0.0, 1.0)
    );
}

#[test]
fn a_constant_shift_is_recovered_exactly_by_the_pairing() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let y: Vec<f64> = (0..80).map(|_| rng.random::<f64>()).collect();
    let shifted: Vec<f64> = y.iter().map(|v| v - 0.25).collect();
    let a = Outcomes::from_values(keys(80), std::slice::from_ref(&y)).unwrap();
    let b = Outcomes::from_values(keys(80), &[shifted]).unwrap();
    let d = paired_difference(&a, &b, &BootstrapSpec::default()).unwrap();
    assert!((d.difference - 0.25).abs() < 1e-12);
    assert!(
        (d.ci[0] - 0.25).abs() < 1e-12 && (d.ci[1] - 0.25).abs() < 1e-12,
        "{:?}",
        d.ci
    );
    assert!(d.se < 1e-12 && d.p_value == 0.0);
    // Success is shift-equivariant: the draws depend only on the grid's shape.
    let spec = BootstrapSpec::default();
    let s = success(&a, &spec).unwrap();
    let up =
        Outcomes::from_values(keys(80), &[y.iter().map(|v| v + 1.0).collect::<Vec<_>>()]).unwrap();
    let s_up = success(&up, &spec).unwrap();
    assert!((s_up.mean - s.mean - 1.0).abs() < 1e-12);
    assert!(
        (s_up.ci[0] - s.ci[0] - 1.0).abs() < 1e-12 && (s_up.ci[1] - s.ci[1] - 1.0).abs() < 1e-12
    );
    assert!((s_up.se - s.se).abs() < 1e-12);
    // Unpaired, the same shift would carry the episode noise.
    let unpaired_se = (2.0f64).sqrt() * s.se;
    assert!(unpaired_se > 0.02, "{unpaired_se}");
}

#[test]
fn results_for_a_seed_are_pinned() {
    // The draw order and streams are part of the contract (the report's
    // numbers must not move): these values were recorded from this code.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let a = Outcomes::from_bools(keys(20), &random_grid(&mut rng, 3, 20, 0.6)).unwrap();
    let b = Outcomes::from_bools(keys(20), &random_grid(&mut rng, 2, 20, 0.4)).unwrap();
    let spec = BootstrapSpec {
        n_resamples: 500,
        seed: 42,
        ..BootstrapSpec::default()
    };
    let s = success(&a, &spec).unwrap();
    let d = paired_difference(&a, &b, &spec).unwrap();
    let got = [
        s.mean,
        s.ci[0],
        s.ci[1],
        s.se,
        d.difference,
        d.ci[0],
        d.ci[1],
        d.se,
        d.p_value,
    ];
    let want = [
        0.616_666_666_666_666_7,
        0.3,
        0.85,
        0.141_150_799_528_469_5,
        0.216_666_666_666_666_67,
        -0.125,
        0.529_374_999_999_999_8,
        0.165_408_823_128_176_73,
        0.244,
    ];
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= 1e-12, "value {i}: {g} vs pinned {w}");
    }
}

#[test]
fn one_seed_flags_a_degenerate_seed_level() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let base = Outcomes::from_bools(keys(30), &random_grid(&mut rng, 1, 30, 0.5)).unwrap();
    let tuned = Outcomes::from_bools(keys(30), &random_grid(&mut rng, 3, 30, 0.6)).unwrap();
    let spec = BootstrapSpec::default();
    let s = success(&base, &spec).unwrap();
    assert!(s.seed_level_degenerate && s.n_seeds == 1 && s.n_episodes == 30);
    assert!(!success(&tuned, &spec).unwrap().seed_level_degenerate);
    let d = paired_difference(&tuned, &base, &spec).unwrap();
    assert!(!d.seed_level_degenerate_a && d.seed_level_degenerate_b);
    assert_eq!((d.n_seeds_a, d.n_seeds_b, d.n_episodes), (3, 1, 30));
    assert_eq!(d.difference, tuned.mean() - base.mean());
    // The MDE is the multiplier times the SE.
    let mde = d.minimum_detectable_difference(0.05, 0.8).unwrap();
    assert!((mde - 2.801_585_218_112_968 * d.se).abs() < 1e-12);
}

#[test]
fn episode_lists_must_match() {
    let rows = vec![vec![true, false, true]];
    let a = Outcomes::from_bools(vec!["x", "y", "z"], &rows).unwrap();
    let b = Outcomes::from_bools(vec!["x", "y", "w"], &rows).unwrap();
    let e = paired_difference(&a, &b, &BootstrapSpec::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("not evaluated on the same episodes")
            && e.contains("\"z\"")
            && e.contains("\"w\""),
        "{e}"
    );
    let short = Outcomes::from_bools(vec!["x", "y"], &[vec![true, false]]).unwrap();
    let e = paired_difference(&a, &short, &BootstrapSpec::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("A has 3, B has 2"), "{e}");
    let e = paired_difference(&short, &a, &BootstrapSpec::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("A has 2, B has 3") && e.contains("\"z\""), "{e}");
    // The same keys in another order are aligned, not rejected.
    let b = Outcomes::from_bools(vec!["z", "x", "y"], &[vec![true, true, false]]).unwrap();
    let d = paired_difference(&a, &b, &BootstrapSpec::default()).unwrap();
    let b_in_order = Outcomes::from_bools(vec!["x", "y", "z"], &[vec![true, false, true]]).unwrap();
    assert_eq!(
        d,
        paired_difference(&a, &b_in_order, &BootstrapSpec::default()).unwrap()
    );
}

#[test]
fn subsets_of_episodes() {
    let keys: Vec<(String, u64)> = ["clean", "light", "clean", "camera"]
        .iter()
        .enumerate()
        .map(|(i, v)| (v.to_string(), i as u64))
        .collect();
    let y = Outcomes::from_bools(
        keys,
        &[
            vec![true, false, true, false],
            vec![false, false, true, true],
        ],
    )
    .unwrap();
    let clean = y.select(|(v, _)| v == "clean").unwrap();
    assert_eq!((clean.n_seeds(), clean.n_episodes()), (2, 2));
    assert_eq!(clean.mean(), 0.75);
    assert_eq!(clean.seed_means(), vec![1.0, 0.5]);
    assert_eq!(clean.get(1, 0), Some(0.0));
    assert_eq!(clean.get(2, 0), None);
    assert!(y.select(|(v, _)| v == "texture").is_err());
}

// ---------------------------------------------------------------------------
// Bad input: clear errors, never a panic.
// ---------------------------------------------------------------------------

#[test]
fn bad_input_is_a_clear_error() {
    let err = |r: distal_core::Result<Outcomes<usize>>| r.unwrap_err().to_string();
    assert!(
        err(Outcomes::from_bools(keys(3), &Vec::<Vec<bool>>::new())).contains("no training seeds")
    );
    assert!(err(Outcomes::from_bools(vec![], &[Vec::<bool>::new()])).contains("no episodes"));
    let e = err(Outcomes::from_bools(
        keys(3),
        &[vec![true; 3], vec![true; 2]],
    ));
    assert!(
        e.contains("training seed 1 has 2 outcomes, expected 3"),
        "{e}"
    );
    assert!(err(Outcomes::from_bools(vec![1, 2, 1], &[vec![true; 3]])).contains("appears twice"));
    let e = err(Outcomes::from_values(keys(2), &[vec![0.5, f64::NAN]]));
    assert!(e.contains("training seed 0") && e.contains("NaN"), "{e}");

    let y = Outcomes::from_bools(keys(4), &[vec![true, false, true, true]]).unwrap();
    for level in [0.0, 1.0, -0.5, 1.5, f64::NAN] {
        let spec = BootstrapSpec {
            level,
            ..BootstrapSpec::default()
        };
        let e = success(&y, &spec).unwrap_err().to_string();
        assert!(e.contains("bootstrap.level") && e.contains("(0, 1)"), "{e}");
        assert!(paired_difference(&y, &y, &spec).is_err());
        assert!(summarize_replicates(&[0.1, 0.2], level).is_err());
    }
    for n_resamples in [0, 1, MAX_RESAMPLES + 1, usize::MAX] {
        let spec = BootstrapSpec {
            n_resamples,
            ..BootstrapSpec::default()
        };
        let e = success(&y, &spec).unwrap_err().to_string();
        assert!(
            e.contains("bootstrap.n_resamples") && e.contains("[2, 100000]"),
            "{e}"
        );
        assert!(paired_difference(&y, &y, &spec).is_err());
    }
    assert!(
        replicate_mean(&y, &[], &[0])
            .unwrap_err()
            .to_string()
            .contains("no indices")
    );
    let e = replicate_mean(&y, &[0], &[4]).unwrap_err().to_string();
    assert!(e.contains("index 4 is out of range (there are 4)"), "{e}");
    let two = Outcomes::from_bools(keys(2), &[vec![true, false]]).unwrap();
    assert!(replicate_difference(&y, &two, &[0], &[0], &[0]).is_err());
    assert!(summarize_replicates(&[0.1], 0.9).is_err());
    assert!(summarize_replicates(&[0.1, f64::INFINITY], 0.9).is_err());
    assert!(percentile_p_value(&[]).is_err());

    for (alpha, power) in [
        (0.0, 0.8),
        (1.0, 0.8),
        (0.05, 0.0),
        (0.05, 1.0),
        (f64::NAN, 0.8),
    ] {
        assert!(mde_multiplier(alpha, power).is_err());
    }
    assert!(minimum_detectable_difference(-0.1, 0.05, 0.8).is_err());
    assert!(minimum_detectable_difference(f64::NAN, 0.05, 0.8).is_err());
    let ok = PlanningAssumptions {
        p: 0.5,
        n_episodes: 100,
        n_seeds_a: 3,
        n_seeds_b: 1,
        seed_variance: 0.002,
        episode_correlation: 0.3,
    };
    assert!(planned_difference_se(&ok).is_ok());
    let bad = [
        PlanningAssumptions { p: 1.2, ..ok },
        PlanningAssumptions {
            n_episodes: 0,
            ..ok
        },
        PlanningAssumptions { n_seeds_a: 0, ..ok },
        PlanningAssumptions { n_seeds_b: 0, ..ok },
        PlanningAssumptions {
            episode_correlation: 1.1,
            ..ok
        },
        PlanningAssumptions {
            episode_correlation: -0.1,
            ..ok
        },
        PlanningAssumptions {
            seed_variance: -0.001,
            ..ok
        },
        PlanningAssumptions {
            seed_variance: 0.2,
            ..ok
        },
    ];
    for plan in bad {
        let e = planned_difference_se(&plan).unwrap_err().to_string();
        assert!(e.starts_with("planning:"), "{e}");
    }
}

#[test]
fn planning_limits() {
    // One seed each, no seed or episode effects: two independent binomials.
    let plan = PlanningAssumptions {
        p: 0.3,
        n_episodes: 200,
        n_seeds_a: 1,
        n_seeds_b: 1,
        seed_variance: 0.0,
        episode_correlation: 0.0,
    };
    let se = planned_difference_se(&plan).unwrap();
    assert!((se - (2.0 * 0.21 / 200.0f64).sqrt()).abs() < 1e-15);
    // Many episodes: only the seed noise is left.
    let plan = PlanningAssumptions {
        n_episodes: 1_000_000_000,
        n_seeds_a: 3,
        n_seeds_b: 3,
        seed_variance: 0.0025,
        ..plan
    };
    let se = planned_difference_se(&plan).unwrap();
    assert!((se - (0.0025f64 * 2.0 / 3.0).sqrt()).abs() < 1e-6);
    // The example of docs/METHOD.md (values from Python's float arithmetic).
    let plan = PlanningAssumptions {
        p: 0.5,
        n_episodes: 240,
        n_seeds_a: 3,
        n_seeds_b: 3,
        seed_variance: 0.05 * 0.05,
        episode_correlation: 0.3,
    };
    let se = planned_difference_se(&plan).unwrap();
    let mde = planned_minimum_detectable_difference(&plan, DEFAULT_ALPHA, DEFAULT_POWER).unwrap();
    assert!((se - 0.046_323_140_365_624_32).abs() < 1e-12, "{se}");
    assert!((mde - 0.129_778_225_304_905_24).abs() < 1e-12, "{mde}");
}

// ---------------------------------------------------------------------------
// Properties.
// ---------------------------------------------------------------------------

fn grid_strategy() -> impl Strategy<Value = (usize, Vec<Vec<bool>>, Vec<Vec<bool>>)> {
    (1usize..25, 1usize..5, 1usize..5).prop_flat_map(|(e, s_a, s_b)| {
        (
            Just(e),
            prop::collection::vec(prop::collection::vec(any::<bool>(), e), s_a),
            prop::collection::vec(prop::collection::vec(any::<bool>(), e), s_b),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn estimates_are_bounded_and_deterministic((e, ra, rb) in grid_strategy(), seed in any::<u64>()) {
        let a = Outcomes::from_bools(keys(e), &ra).unwrap();
        let b = Outcomes::from_bools(keys(e), &rb).unwrap();
        let spec = BootstrapSpec { n_resamples: 200, seed, ..BootstrapSpec::default() };
        let s = success(&a, &spec).unwrap();
        prop_assert!(0.0 <= s.ci[0] && s.ci[0] <= s.ci[1] && s.ci[1] <= 1.0);
        prop_assert!(s.se >= 0.0 && (0.0..=1.0).contains(&s.mean));
        prop_assert_eq!(&s, &success(&a, &spec).unwrap());
        let d = paired_difference(&a, &b, &spec).unwrap();
        prop_assert!(-1.0 <= d.ci[0] && d.ci[0] <= d.ci[1] && d.ci[1] <= 1.0);
        prop_assert!((0.0..=1.0).contains(&d.p_value) && d.se >= 0.0);
        prop_assert_eq!(d.difference, a.mean() - b.mean());
        prop_assert_eq!(&d, &paired_difference(&a, &b, &spec).unwrap());
    }

    #[test]
    fn swapping_single_seed_policies_negates((e, ra, rb) in grid_strategy(), seed in any::<u64>()) {
        // With one seed each the seed draws are trivial, so swapping A and B
        // negates every replicate exactly.
        let a = Outcomes::from_bools(keys(e), &ra[..1]).unwrap();
        let b = Outcomes::from_bools(keys(e), &rb[..1]).unwrap();
        let spec = BootstrapSpec { n_resamples: 200, seed, ..BootstrapSpec::default() };
        let ab = paired_difference(&a, &b, &spec).unwrap();
        let ba = paired_difference(&b, &a, &spec).unwrap();
        prop_assert_eq!(ab.difference, -ba.difference);
        prop_assert!((ab.ci[0] + ba.ci[1]).abs() < 1e-12 && (ab.ci[1] + ba.ci[0]).abs() < 1e-12);
        prop_assert_eq!(ab.se, ba.se);
        prop_assert_eq!(ab.p_value, ba.p_value);
    }

    #[test]
    fn b_in_any_episode_order_is_aligned((e, ra, rb) in grid_strategy(), seed in any::<u64>(), shift in 0usize..25) {
        let a = Outcomes::from_bools(keys(e), &ra).unwrap();
        let b = Outcomes::from_bools(keys(e), &rb).unwrap();
        // Rotate B's columns and keys together.
        let k = shift % e;
        let rot_keys: Vec<usize> = (0..e).map(|i| (i + k) % e).collect();
        let rot_rows: Vec<Vec<bool>> = rb.iter().map(|r| rot_keys.iter().map(|&i| r[i]).collect()).collect();
        let b_rot = Outcomes::from_bools(rot_keys, &rot_rows).unwrap();
        let spec = BootstrapSpec { n_resamples: 100, seed, ..BootstrapSpec::default() };
        prop_assert_eq!(paired_difference(&a, &b, &spec).unwrap(), paired_difference(&a, &b_rot, &spec).unwrap());
    }
}
