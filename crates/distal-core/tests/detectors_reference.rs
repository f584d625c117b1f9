//! distal-core's AUROC and Mahalanobis statistics against references from
//! sklearn 1.9.1 / numpy 2.4.6 (`tools/fixtures/gen_detectors.py`), plus
//! property tests.
//!
//! Tolerances:
//! * AUROC (plain, per trajectory, per timestep): absolute 1e-12 against
//!   `roc_auc_score` (the rank statistic is exact up to one division).
//! * Ledoit-Wolf `covariance_`, `location_`, `shrinkage_` and Mahalanobis
//!   distances: relative 1e-5 (features are `f32`; the computation is `f64`),
//!   measured as `|a − b| ≤ 1e-5 · max(|b|, scale)` with `scale` the largest
//!   reference magnitude of the array, so that near-zero off-diagonal entries
//!   are judged against the matrix's scale.

use std::fs::File;
use std::path::PathBuf;

use distal_core::EpisodeLayout;
use distal_core::auroc::{
    Aggregation, AurocConfig, BalanceConfig, BootstrapConfig, FrameData, Level, Shortfall, auroc,
    auroc_per_timestep, auroc_per_trajectory, auroc_report, balanced_sample, bootstrap_ci,
};
use distal_core::mahalanobis::{
    CovarianceEstimator, Mahalanobis, MahalanobisConfig, MahalanobisMode, ScoreTarget, ledoit_wolf,
};
use proptest::prelude::*;
use serde_json::Value;

const AUROC_TOL: f64 = 1e-12;
const REL_TOL: f64 = 1e-5;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/detectors")
}

fn json(name: &str) -> Value {
    let text = std::fs::read_to_string(fixtures().join(name)).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn npy<T: npyz::Deserialize>(name: &str) -> (Vec<T>, Vec<u64>) {
    let file = File::open(fixtures().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    let npy = npyz::NpyFile::new(std::io::BufReader::new(file)).unwrap();
    assert_eq!(npy.order(), npyz::Order::C, "{name}");
    let shape = npy.shape().to_vec();
    (npy.into_vec().unwrap(), shape)
}

/// Scores and failure flags (labels are 1 for failure, 0 for success).
fn auroc_arrays(name: &str) -> (Vec<f64>, Vec<bool>) {
    let scores = npy::<f64>(&format!("auroc_{name}.scores.npy")).0;
    let labels = npy::<i64>(&format!("auroc_{name}.labels.npy")).0;
    assert!(labels.iter().all(|&l| l == 0 || l == 1), "{name}");
    (scores, labels.iter().map(|&l| l == 1).collect())
}

fn assert_rel(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = REL_TOL * w.abs().max(scale);
        assert!(
            (g - w).abs() <= tol,
            "{what}[{i}]: got {g}, want {w} (tol {tol:e})"
        );
    }
}

// ---------------------------------------------------------------- AUROC

#[test]
fn auroc_matches_sklearn() {
    let cases = json("auroc.json");
    let cases = cases.as_array().unwrap();
    assert!(cases.len() >= 10);
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let (scores, failure) = auroc_arrays(name);
        assert_eq!(scores.len() as u64, case["n"].as_u64().unwrap());
        let want = case["auroc"].as_f64().unwrap();
        let got = auroc(&scores, &failure).unwrap();
        assert!(
            (got - want).abs() <= AUROC_TOL,
            "{name}: got {got}, sklearn {want}"
        );

        // The convenience function without episodes is the same number.
        let cfg = AurocConfig {
            bootstrap: BootstrapConfig { n_resamples: 50 },
            ..Default::default()
        };
        let report = auroc_report(&FrameData::new(&scores, &failure), &cfg).unwrap();
        assert_eq!(report.auroc, got, "{name}");
        assert_eq!(report.n_pos + report.n_neg, scores.len(), "{name}");

        if case["has_episodes"].as_bool().unwrap() {
            let ids = npy::<i64>(&format!("auroc_{name}.episode_ids.npy")).0;
            let layout = EpisodeLayout::from_episode_ids(&ids).unwrap();
            for (agg, key) in [
                (Aggregation::Mean, "per_trajectory_mean"),
                (Aggregation::Max, "per_trajectory_max"),
            ] {
                let want = case[key].as_f64().unwrap();
                let got = auroc_per_trajectory(&scores, &failure, &layout, agg).unwrap();
                assert!(
                    (got - want).abs() <= AUROC_TOL,
                    "{name} {key}: got {got}, want {want}"
                );
                let cfg = AurocConfig {
                    aggregate: agg,
                    bootstrap: BootstrapConfig { n_resamples: 50 },
                    ..Default::default()
                };
                let data = FrameData::new(&scores, &failure).with_episodes(Some(&ids));
                let report = auroc_report(&data, &cfg).unwrap();
                assert_eq!(report.auroc, got, "{name} {key}");
                assert_eq!(report.n_pos + report.n_neg, layout.n_episodes(), "{name}");
            }
            let want = case["per_timestep"].as_f64().unwrap();
            let got = auroc_per_timestep(&scores, &failure, &layout).unwrap();
            assert!(
                (got - want).abs() <= AUROC_TOL,
                "{name} per_timestep: got {got}, want {want}"
            );
            let cfg = AurocConfig {
                level: Level::Timestep,
                bootstrap: BootstrapConfig { n_resamples: 50 },
                ..Default::default()
            };
            let data = FrameData::new(&scores, &failure).with_episodes(Some(&ids));
            let report = auroc_report(&data, &cfg).unwrap();
            assert_eq!(report.auroc, got, "{name} per_timestep");
            assert_eq!(report.n_pos + report.n_neg, scores.len());
        }
    }
}

#[test]
fn report_is_reproducible_and_sane() {
    let cases = json("auroc.json");
    let case = cases
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "episodes_continuous")
        .unwrap();
    let (scores, failure) = auroc_arrays(case["name"].as_str().unwrap());
    let ids = npy::<i64>("auroc_episodes_continuous.episode_ids.npy").0;
    for level in [Level::Trajectory, Level::Timestep] {
        let cfg = AurocConfig {
            level,
            ..Default::default()
        };
        let data = FrameData::new(&scores, &failure).with_episodes(Some(&ids));
        let a = auroc_report(&data, &cfg).unwrap();
        let b = auroc_report(&data, &cfg).unwrap();
        assert_eq!(a, b, "same seed, same report");
        assert!(
            a.ci95[0] <= a.auroc && a.auroc <= a.ci95[1],
            "{level}: {a:?}"
        );
        assert!(a.ci95[0] < a.ci95[1], "{a:?}");
        let other = auroc_report(&data, &AurocConfig { seed: 7, ..cfg }).unwrap();
        assert_eq!(other.auroc, a.auroc);
        assert_ne!(other.ci95, a.ci95);
        // The JSON the CLI prints.
        let json = serde_json::to_string(&a).unwrap();
        assert!(
            json.starts_with("{\"auroc\":")
                && json.contains("\"ci95\":[")
                && json.contains("\"n_neg\":"),
            "{json}"
        );
    }
}

#[test]
fn balanced_report_counts() {
    // 3 groups: group 0 has 30 failures + 40 successes, group 1 has 5 + 50,
    // group 2 has 26 + 2; every episode is 3 frames long.
    let mut failure = Vec::new();
    let mut groups = Vec::new();
    let mut ids = Vec::new();
    let mut scores = Vec::new();
    let mut ep = 0i64;
    for (g, n_f, n_s) in [(0i64, 30usize, 40usize), (1, 5, 50), (2, 26, 2)] {
        for k in 0..(n_f + n_s) {
            let f = k < n_f;
            for t in 0..3 {
                failure.push(f);
                groups.push(g);
                ids.push(ep);
                scores.push(if f { 1.0 } else { 0.0 } + 0.1 * t as f64 + 0.01 * (k % 7) as f64);
            }
            ep += 1;
        }
    }
    let data = FrameData::new(&scores, &failure)
        .with_episodes(Some(&ids))
        .with_groups(Some(&groups));
    let cfg = AurocConfig {
        balance: Some(BalanceConfig::default()),
        bootstrap: BootstrapConfig { n_resamples: 100 },
        ..Default::default()
    };
    let r = auroc_report(&data, &cfg).unwrap();
    let counts = r.balance.clone().unwrap();
    let got: Vec<_> = counts
        .iter()
        .map(|c| (c.group, c.available_pos, c.available_neg, c.n_pos, c.n_neg))
        .collect();
    assert_eq!(
        got,
        vec![(0, 30, 40, 25, 25), (1, 5, 50, 5, 25), (2, 26, 2, 25, 2)]
    );
    assert_eq!((r.n_pos, r.n_neg), (55, 52));
    assert_eq!(r.auroc, 1.0);
    let json = serde_json::to_value(&r).unwrap();
    assert!(json["balance"].is_array());

    // The authors' rule tops up the short class from the other.
    let cfg = AurocConfig {
        balance: Some(BalanceConfig {
            per_class: 25,
            shortfall: Shortfall::FillFromOther,
        }),
        ..cfg
    };
    let r = auroc_report(&data, &cfg).unwrap();
    let got: Vec<_> = r
        .balance
        .unwrap()
        .iter()
        .map(|c| (c.n_pos, c.n_neg))
        .collect();
    assert_eq!(got, vec![(25, 25), (5, 45), (26, 2)]);
}

#[test]
fn auroc_report_rejects_bad_input() {
    let s = [0.1, 0.2, 0.3];
    let f = [true, false, true];
    let cfg = AurocConfig::default();
    let err = |data: FrameData<'_>| auroc_report(&data, &cfg).unwrap_err().to_string();
    assert!(err(FrameData::new(&s, &f[..2])).contains("failure labels has 2"));
    assert!(err(FrameData::new(&s, &[false; 3])).contains("no failures"));
    assert!(err(FrameData::new(&s, &[true; 3])).contains("no successes"));
    assert!(err(FrameData::new(&[0.1, f64::INFINITY, 0.3], &f)).contains("non-finite"));
    assert!(err(FrameData::new(&s, &f).with_episodes(Some(&[1, 1]))).contains("episode ids has 2"));
    // Labels differ within episode 0.
    assert!(
        err(FrameData::new(&s, &f).with_episodes(Some(&[4, 4, 5]))).contains("within episode 0")
    );
    // Per trajectory, both frames' episodes fail: no successes among episodes.
    let e = err(FrameData::new(&s, &[true, true, false]).with_episodes(Some(&[1, 1, 1])));
    assert!(e.contains("within episode"), "{e}");
    let e = auroc_report(
        &FrameData::new(&s, &[true, true, true]).with_episodes(Some(&[1, 2, 3])),
        &cfg,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("no successes") && e.contains("3 episodes"),
        "{e}"
    );
    let zero = AurocConfig {
        bootstrap: BootstrapConfig { n_resamples: 0 },
        ..cfg
    };
    assert!(auroc_report(&FrameData::new(&s, &f), &zero).is_err());
}

// ---------------------------------------------------------- Ledoit-Wolf

#[test]
fn ledoit_wolf_matches_sklearn() {
    let meta = json("ledoit_wolf.json");
    for case in meta.as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (n, d) = (
            case["n"].as_u64().unwrap() as usize,
            case["d"].as_u64().unwrap() as usize,
        );
        let (x, shape) = npy::<f32>(&format!("lw_{name}.x.npy"));
        assert_eq!(shape, vec![n as u64, d as u64]);
        let (location, _) = npy::<f64>(&format!("lw_{name}.location.npy"));
        let (covariance, _) = npy::<f64>(&format!("lw_{name}.covariance.npy"));
        let fit = ledoit_wolf(&x, n, d, case["assume_centered"].as_bool().unwrap()).unwrap();
        let want_s = case["shrinkage"].as_f64().unwrap();
        assert!(
            (fit.shrinkage - want_s).abs() <= REL_TOL * want_s.abs().max(1e-12),
            "{name}: shrinkage {} vs {want_s}",
            fit.shrinkage
        );
        assert_rel(&format!("{name} location"), &fit.location, &location);
        assert_rel(&format!("{name} covariance"), &fit.covariance, &covariance);
    }
}

// ---------------------------------------------------------- Mahalanobis

#[test]
fn mahalanobis_matches_numpy() {
    let meta = json("mahalanobis.json");
    for case in meta.as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (n, d, m) = (
            case["n"].as_u64().unwrap() as usize,
            case["d"].as_u64().unwrap() as usize,
            case["m"].as_u64().unwrap() as usize,
        );
        let files: Vec<&str> = case["files"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let f = |key: &str| format!("maha_{name}.{key}.npy");
        let (x, _) = npy::<f32>(&f("x"));
        let (y, _) = npy::<i64>(&f("y"));
        let (q, _) = npy::<f32>(&f("q"));
        let (qy, _) = npy::<i64>(&f("qy"));
        let classes: Vec<i64> = case["classes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect();

        // Tied Ledoit-Wolf, own class and min over classes.
        let cfg = MahalanobisConfig::default();
        let model = Mahalanobis::fit(&x, n, d, Some(&y), &cfg).unwrap();
        assert_eq!(model.classes(), classes.as_slice());
        let want_s = case["tied_lw_shrinkage"].as_f64().unwrap();
        let got_s = model.shrinkage().unwrap();
        assert!(
            (got_s - want_s).abs() <= REL_TOL * want_s,
            "{name}: shrinkage {got_s} vs {want_s}"
        );
        assert_rel(
            &format!("{name} tied_lw_cov"),
            model.covariance(),
            &npy::<f64>(&f("tied_lw_cov")).0,
        );
        let own = model.distances(&q, m, Some(&qy)).unwrap();
        assert_rel(
            &format!("{name} tied_lw_own"),
            &own,
            &npy::<f64>(&f("tied_lw_own")).0,
        );
        let sq = model.squared_distances(&q, m, Some(&qy)).unwrap();
        for (s, o) in sq.iter().zip(&own) {
            assert!((s.sqrt() - o).abs() <= 1e-12 * o.max(1.0));
        }
        let min_cfg = MahalanobisConfig {
            score: ScoreTarget::MinOverClasses,
            ..cfg
        };
        let min_model = Mahalanobis::fit(&x, n, d, Some(&y), &min_cfg).unwrap();
        let got = min_model.distances(&q, m, None).unwrap();
        assert_rel(
            &format!("{name} tied_lw_min"),
            &got,
            &npy::<f64>(&f("tied_lw_min")).0,
        );
        assert!(got.iter().zip(&own).all(|(a, b)| a <= &(b + 1e-9)));

        // Tied empirical (where positive definite).
        let emp_cfg = MahalanobisConfig {
            covariance: CovarianceEstimator::Empirical,
            ..cfg
        };
        let emp = Mahalanobis::fit(&x, n, d, Some(&y), &emp_cfg);
        if files.contains(&"tied_emp_own") {
            let emp = emp.unwrap();
            assert_eq!(emp.shrinkage(), None);
            assert_rel(
                &format!("{name} tied_emp_cov"),
                emp.covariance(),
                &npy::<f64>(&f("tied_emp_cov")).0,
            );
            let got = emp.distances(&q, m, Some(&qy)).unwrap();
            assert_rel(
                &format!("{name} tied_emp_own"),
                &got,
                &npy::<f64>(&f("tied_emp_own")).0,
            );
        } else {
            let e = emp.unwrap_err().to_string();
            assert!(e.contains("not positive definite"), "{name}: {e}");
        }

        // The authors' single Gaussian (np.cov + inv), and its Ledoit-Wolf version.
        let single = MahalanobisConfig {
            mode: MahalanobisMode::SingleGaussian,
            covariance: CovarianceEstimator::Empirical,
            ..cfg
        };
        let fit = Mahalanobis::fit(&x, n, d, Some(&y), &single);
        if files.contains(&"single_emp_own") {
            // Class ids are ignored in single-Gaussian mode.
            let got = fit.unwrap().distances(&q, m, None).unwrap();
            assert_rel(
                &format!("{name} single_emp_own"),
                &got,
                &npy::<f64>(&f("single_emp_own")).0,
            );
        } else {
            assert!(fit.is_err(), "{name}: n < d must not be positive definite");
        }
        let single_lw = MahalanobisConfig {
            covariance: CovarianceEstimator::LedoitWolf,
            ..single
        };
        let fit = Mahalanobis::fit(&x, n, d, None, &single_lw).unwrap();
        let want_s = case["single_lw_shrinkage"].as_f64().unwrap();
        assert!((fit.shrinkage().unwrap() - want_s).abs() <= REL_TOL * want_s);
        let got = fit.distances(&q, m, Some(&qy)).unwrap();
        assert_rel(
            &format!("{name} single_lw_own"),
            &got,
            &npy::<f64>(&f("single_lw_own")).0,
        );
    }
}

#[test]
fn precision_inverts_covariance() {
    let meta = json("mahalanobis.json");
    let case = &meta[0];
    let name = case["name"].as_str().unwrap();
    let (n, d) = (
        case["n"].as_u64().unwrap() as usize,
        case["d"].as_u64().unwrap() as usize,
    );
    let (x, _) = npy::<f32>(&format!("maha_{name}.x.npy"));
    let (y, _) = npy::<i64>(&format!("maha_{name}.y.npy"));
    let model = Mahalanobis::fit(&x, n, d, Some(&y), &MahalanobisConfig::default()).unwrap();
    let (p, c) = (model.precision(), model.covariance());
    for i in 0..d {
        for j in 0..d {
            let v: f64 = (0..d).map(|k| p[i * d + k] * c[k * d + j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((v - want).abs() < 1e-9, "({i},{j}) {v}");
        }
    }
}

// ------------------------------------------------------------ properties

/// The O(n²) definition: P(failure score > success score) + ½ P(tie).
fn pairwise(scores: &[f64], failure: &[bool]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (i, &fi) in failure.iter().enumerate() {
        if !fi {
            continue;
        }
        for (j, &fj) in failure.iter().enumerate() {
            if fj {
                continue;
            }
            den += 1.0;
            if scores[i] > scores[j] {
                num += 1.0;
            } else if scores[i] == scores[j] {
                num += 0.5;
            }
        }
    }
    num / den
}

/// Scores with many ties (a few distinct values) and labels with both classes.
fn scored_items() -> impl Strategy<Value = (Vec<f64>, Vec<bool>)> {
    (2usize..60).prop_flat_map(|n| {
        (
            prop::collection::vec(
                prop_oneof![(-4i32..5).prop_map(f64::from), -100.0..100.0f64],
                n,
            ),
            prop::collection::vec(any::<bool>(), n),
        )
            .prop_map(|(s, mut f)| {
                f[0] = true;
                let last = f.len() - 1;
                f[last] = false;
                (s, f)
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn auroc_equals_pairwise((s, f) in scored_items()) {
        let got = auroc(&s, &f).unwrap();
        prop_assert!((got - pairwise(&s, &f)).abs() <= 1e-12);
    }

    #[test]
    fn negated_scores_complement((s, f) in scored_items()) {
        let neg: Vec<f64> = s.iter().map(|v| -v).collect();
        let a = auroc(&s, &f).unwrap();
        let b = auroc(&neg, &f).unwrap();
        prop_assert!((a + b - 1.0).abs() <= 1e-12, "{} + {}", a, b);
    }

    #[test]
    fn invariant_to_increasing_transforms((s, f) in scored_items()) {
        let a = auroc(&s, &f).unwrap();
        for t in [|v: f64| v.atan(), |v: f64| 3.0 * v - 7.0, |v: f64| v.abs().cbrt().copysign(v)] {
            let ts: Vec<f64> = s.iter().map(|&v| t(v)).collect();
            prop_assert_eq!(auroc(&ts, &f).unwrap(), a);
        }
    }

    #[test]
    fn bootstrap_ci_contains_point_estimate(
        n_ep in 8usize..30,
        shift in 0.0..2.0f64,
        seed in any::<u64>(),
        lens in prop::collection::vec(1usize..8, 30),
    ) {
        // Reasonable data: at least 4 episodes of each class, continuous scores.
        let lengths = &lens[..n_ep];
        let layout = EpisodeLayout::from_lengths(lengths).unwrap();
        let mut scores = Vec::new();
        let mut failure = Vec::new();
        for (e, &len) in lengths.iter().enumerate() {
            let f = e % 2 == 0;
            for t in 0..len {
                let noise = ((e * 37 + t * 11) % 17) as f64 / 17.0;
                scores.push(noise + if f { shift } else { 0.0 });
                failure.push(f);
            }
        }
        let cfg = BootstrapConfig { n_resamples: 400 };
        let point = auroc_per_timestep(&scores, &failure, &layout).unwrap();
        let ci = bootstrap_ci(&scores, &failure, Some(&layout), &cfg, seed).unwrap();
        prop_assert!(ci[0] <= point && point <= ci[1], "{:?} vs {}", ci, point);
        let ep_point = auroc_per_trajectory(&scores, &failure, &layout, Aggregation::Mean).unwrap();
        let ep_scores = distal_core::auroc::aggregate_episodes(&scores, &layout, Aggregation::Mean).unwrap();
        let ep_fail = distal_core::auroc::episode_labels(&failure, &layout).unwrap();
        let ci = bootstrap_ci(&ep_scores, &ep_fail, None, &cfg, seed).unwrap();
        prop_assert!(ci[0] <= ep_point && ep_point <= ci[1], "{:?} vs {}", ci, ep_point);
    }

    #[test]
    fn balanced_sampling_gives_requested_counts(
        per_class in 1usize..10,
        pools in prop::collection::vec((0usize..15, 0usize..15), 1..5),
        seed in any::<u64>(),
        fill in any::<bool>(),
    ) {
        let mut failure = Vec::new();
        let mut groups = Vec::new();
        for (g, &(n_f, n_s)) in pools.iter().enumerate() {
            for k in 0..(n_f + n_s) {
                failure.push(k < n_f);
                groups.push(10 * g as i64);
            }
        }
        prop_assume!(!failure.is_empty());
        let cfg = BalanceConfig {
            per_class,
            shortfall: if fill { Shortfall::FillFromOther } else { Shortfall::TakeAvailable },
        };
        let s = balanced_sample(&failure, Some(&groups), &cfg, seed).unwrap();
        let again = balanced_sample(&failure, Some(&groups), &cfg, seed).unwrap();
        prop_assert_eq!(&s, &again);
        let mut dedup = s.episodes.clone();
        dedup.dedup();
        prop_assert_eq!(dedup.len(), s.episodes.len(), "episodes drawn twice");
        for c in &s.counts {
            let g = (c.group / 10) as usize;
            let (n_f, n_s) = pools[g];
            prop_assert_eq!((c.available_pos, c.available_neg), (n_f, n_s));
            if fill {
                prop_assert_eq!(c.n_pos + c.n_neg, (2 * per_class).min(n_f + n_s));
                prop_assert!(c.n_pos <= n_f && c.n_neg <= n_s);
            } else {
                prop_assert_eq!((c.n_pos, c.n_neg), (per_class.min(n_f), per_class.min(n_s)));
            }
            let drawn_pos = s.episodes.iter().filter(|&&e| groups[e] == c.group && failure[e]).count();
            let drawn_neg = s.episodes.iter().filter(|&&e| groups[e] == c.group && !failure[e]).count();
            prop_assert_eq!((drawn_pos, drawn_neg), (c.n_pos, c.n_neg));
        }
    }
}

// ------------------------------------------------------------------ scale

/// Timing smoke test at realistic sizes (SigLIP d = 1152, 20k fit frames,
/// 10 tasks, 20k queries; 100k frames × 1000 bootstrap resamples). Run with
/// `cargo test -p distal-core --release --test detectors_reference -- --ignored --nocapture`.
#[test]
#[ignore]
fn scale_smoke() {
    use std::time::Instant;
    let (n, d, k) = (20_000usize, 1152usize, 10i64);
    // Cheap deterministic pseudo-random features with a per-class offset.
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    let classes: Vec<i64> = (0..n as i64).map(|i| i % k).collect();
    let x: Vec<f32> = (0..n * d)
        .map(|i| next() + 0.1 * ((i / d) as i64 % k) as f32 + 0.01 * (i % d) as f32)
        .collect();
    let t = Instant::now();
    let model = Mahalanobis::fit(&x, n, d, Some(&classes), &MahalanobisConfig::default()).unwrap();
    eprintln!(
        "fit n={n} d={d}: {:?} (shrinkage {:?})",
        t.elapsed(),
        model.shrinkage()
    );
    let t = Instant::now();
    let dist = model.distances(&x, n, Some(&classes)).unwrap();
    eprintln!("score m={n}: {:?}", t.elapsed());
    assert!(dist.iter().all(|v| v.is_finite() && *v > 0.0));

    let n_frames = 100_000usize;
    let lengths = vec![200usize; n_frames / 200];
    let layout = EpisodeLayout::from_lengths(&lengths).unwrap();
    let failure: Vec<bool> = layout
        .episode_of_frames()
        .iter()
        .map(|e| e % 3 == 0)
        .collect();
    let scores: Vec<f64> = (0..n_frames)
        .map(|i| f64::from(next()) + if failure[i] { 0.2 } else { 0.0 })
        .collect();
    let t = Instant::now();
    let ci = bootstrap_ci(
        &scores,
        &failure,
        Some(&layout),
        &BootstrapConfig::default(),
        0,
    )
    .unwrap();
    eprintln!(
        "per-timestep bootstrap, {n_frames} frames x 1000: {:?} {ci:?}",
        t.elapsed()
    );
}
