//! distal-core's scoring (rewards, returns, value bins and targets,
//! advantages and labels) against an independent numpy/scipy implementation:
//! the fixtures in `tests/fixtures/scoring/`, written by
//! `tools/fixtures/gen_scoring.py` (numpy 2.4.6, scipy 1.17.1).
//!
//! Tolerances. Everything is computed in f64 on both sides. A float `got` matches
//! its reference `want` when `|got - want| <= 1e-9 · max(|got|, |want|) + 1e-14`:
//! 1e-9 relative, plus an absolute floor of 1e-14 that only matters for values
//! below 1e-5 in magnitude — tail probabilities of HL-Gauss targets and
//! advantages that are differences of O(1) numbers, where the two sides sum
//! in different orders (numpy's pairwise `np.sum`, scipy's `log_softmax`). Bin
//! edges, centres and the linspace support must match bit for bit (bucketize
//! ties depend on them); bin indices, labels and counts must match exactly.
//! The worst errors seen are printed (`cargo test -- --nocapture`); the worst
//! relative error leaves out subnormal values (HL-Gauss cells ~1e-316 that
//! scipy rounds to 0).

use std::cell::RefCell;
use std::path::{Path, PathBuf};

use distal_core::EpisodeLayout;
use distal_core::advantage::{AdvantageKind, label_advantages, mc_advantages, nstep_advantages};
use distal_core::bins::{TargetKind, ValueBins, expected_values_over};
use distal_core::returns::{ReturnConfig, ReturnNorm, normalised_returns};
use distal_core::reward::{DistalRewardConfig, distal_rewards, recap_rewards};
use serde_json::Value;

const REL: f64 = 1e-9;
const ABS: f64 = 1e-14;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scoring")
}

fn manifest() -> Value {
    let path = dir().join("manifest.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("manifest.json parses")
}

fn npy_file(name: &Value) -> npyz::NpyFile<std::io::BufReader<std::fs::File>> {
    let path = dir().join(name.as_str().expect("a file name"));
    let f = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    npyz::NpyFile::new(std::io::BufReader::new(f)).expect("a .npy file")
}

fn f64s(name: &Value) -> Vec<f64> {
    npy_file(name).into_vec::<f64>().expect("float64 data")
}

fn i64s(name: &Value) -> Vec<i64> {
    npy_file(name).into_vec::<i64>().expect("int64 data")
}

fn bools(name: &Value) -> Vec<bool> {
    i64s(name).into_iter().map(|x| x != 0).collect()
}

fn num(v: &Value) -> f64 {
    v.as_f64().expect("a number")
}

fn uint(v: &Value) -> usize {
    v.as_u64().expect("an unsigned integer") as usize
}

thread_local! {
    /// The worst (relative, absolute) error seen by this thread's test.
    static WORST: RefCell<(f64, f64)> = const { RefCell::new((0.0, 0.0)) };
}

fn assert_close(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs();
        let scale = g.abs().max(w.abs());
        assert!(
            err <= REL * scale + ABS,
            "{what}[{i}]: got {g:e}, want {w:e} (error {err:e})"
        );
        WORST.with(|c| {
            let mut c = c.borrow_mut();
            // Subnormal tail probabilities (scipy flushes some to 0) aside.
            if scale >= f64::MIN_POSITIVE {
                c.0 = c.0.max(err / scale);
            }
            c.1 = c.1.max(err);
        });
    }
}

fn report(test: &str) {
    WORST.with(|c| {
        let (rel, abs) = *c.borrow();
        println!("{test}: worst relative error {rel:.2e}, worst absolute error {abs:.2e}");
    });
}

struct Episodes {
    layout: EpisodeLayout,
    task: Vec<usize>,
    success: Vec<bool>,
}

fn episodes(m: &Value) -> Episodes {
    let e = &m["episodes"];
    let lengths: Vec<usize> = e["lengths"].as_array().unwrap().iter().map(uint).collect();
    Episodes {
        layout: EpisodeLayout::from_lengths(&lengths).unwrap(),
        task: e["task"].as_array().unwrap().iter().map(uint).collect(),
        success: e["success"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_bool().unwrap())
            .collect(),
    }
}

fn norm(v: &Value) -> ReturnNorm {
    serde_json::from_value(v.clone()).expect("a ReturnNorm")
}

fn kind(v: &Value) -> AdvantageKind {
    serde_json::from_value(v.clone()).expect("an AdvantageKind")
}

/// Checks labels, shifted advantages and the per-task summary.
fn check_labels(what: &str, advantages: &[f64], ep: &Episodes, case: &Value) {
    let p = num(&case["percentile"]);
    let out = label_advantages(advantages, &ep.layout, &ep.task, p).unwrap();
    assert_eq!(out.labels, bools(&case["labels"]), "{what}: labels");
    assert_close(
        &format!("{what}: shifted"),
        &out.shifted,
        &f64s(&case["shifted"]),
    );
    let tasks = case["tasks"].as_array().unwrap();
    assert_eq!(out.summary.tasks.len(), tasks.len(), "{what}: tasks");
    for (got, want) in out.summary.tasks.iter().zip(tasks) {
        assert_eq!(got.task, uint(&want["task"]), "{what}: task id");
        assert_eq!(got.n_frames, uint(&want["n_frames"]), "{what}: n_frames");
        assert_eq!(
            got.n_positive,
            uint(&want["n_positive"]),
            "{what}: n_positive"
        );
        assert_close(
            &format!("{what}: threshold"),
            &[got.threshold],
            &[num(&want["threshold"])],
        );
        assert_close(
            &format!("{what}: positive fraction"),
            &[got.positive_fraction],
            &[num(&want["positive_fraction"])],
        );
    }
    assert_eq!(
        out.summary.n_positive,
        uint(&case["n_positive"]),
        "{what}: n_positive"
    );
    assert_eq!(
        out.summary.n_frames,
        uint(&case["n_frames"]),
        "{what}: n_frames"
    );
    for (s, l) in out.shifted.iter().zip(&out.labels) {
        assert_eq!(*s > 0.0, *l, "{what}: shifted > 0 iff label");
    }
}

#[test]
fn rewards_match_reference() {
    let m = manifest();
    let ep = episodes(&m);
    let d = f64s(&m["distances"]);
    let cases = m["rewards"].as_array().unwrap();
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let want = f64s(&case["rewards"]);
        if case["kind"] == "distal" {
            let cfg: DistalRewardConfig = serde_json::from_value(case["config"].clone()).unwrap();
            let out = distal_rewards(&d, &ep.layout, &ep.success, &cfg).unwrap();
            assert_close(name, &out.rewards, &want);
            assert_close(
                &format!("{name}: clip_lo, clip_hi, scale"),
                &[out.clip_lo, out.clip_hi, out.scale],
                &[
                    num(&case["clip_lo"]),
                    num(&case["clip_hi"]),
                    num(&case["scale"]),
                ],
            );
        } else {
            let got = recap_rewards(&ep.layout, &ep.success, num(&case["c_fail"])).unwrap();
            assert_eq!(got, want, "{name}");
        }
    }
    assert_eq!(cases.len(), 6);
    report("rewards");
}

#[test]
fn returns_match_reference() {
    let m = manifest();
    let ep = episodes(&m);
    let rewards: std::collections::HashMap<&str, Vec<f64>> = m["rewards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| (c["name"].as_str().unwrap(), f64s(&c["rewards"])))
        .collect();
    let cases = m["returns"].as_array().unwrap();
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let cfg = ReturnConfig {
            norm: norm(&case["norm"]),
            c_fail: num(&case["c_fail"]),
        };
        let r = &rewards[case["reward"].as_str().unwrap()];
        let got = normalised_returns(r, &ep.layout, &ep.task, &cfg).unwrap();
        assert_close(
            &format!("{name}: returns"),
            &got.returns,
            &f64s(&case["returns"]),
        );
        assert_close(
            &format!("{name}: scaled rewards"),
            &got.scaled_rewards,
            &f64s(&case["scaled_rewards"]),
        );
        let scale: Vec<f64> = case["episode_scale"]
            .as_array()
            .unwrap()
            .iter()
            .map(num)
            .collect();
        assert_eq!(got.episode_scale, scale, "{name}: episode scale");
        assert!(got.returns.iter().all(|g| (-1.0..=0.0).contains(g)));
    }
    assert_eq!(cases.len(), 12);
    report("returns");
}

#[test]
fn advantages_and_labels_match_reference() {
    let m = manifest();
    let ep = episodes(&m);
    let values = f64s(&m["values"]);
    let returns: std::collections::HashMap<&str, &Value> = m["returns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| (c["name"].as_str().unwrap(), c))
        .collect();
    let cases = m["advantages"].as_array().unwrap();
    let mut n_step_longer_than_an_episode = false;
    for case in cases {
        let g_case = returns[case["returns"].as_str().unwrap()];
        let g = f64s(&g_case["returns"]);
        let r = f64s(&g_case["scaled_rewards"]);
        let k = kind(&case["kind"]);
        let what = format!("{} {k:?}", case["returns"]);
        let got = match k {
            AdvantageKind::MonteCarlo => mc_advantages(&g, &values, &ep.layout).unwrap(),
            AdvantageKind::NStep(n) => {
                n_step_longer_than_an_episode |= ep.layout.lengths().iter().any(|&l| l <= n);
                nstep_advantages(n, &r, &g, &values, &ep.layout).unwrap()
            }
        };
        let want = f64s(&case["advantages"]);
        assert_close(&what, &got, &want);
        // Labels from the reference advantages, so that ties and the
        // threshold are exactly the reference's.
        check_labels(&what, &want, &ep, &case["labels"]);
    }
    assert!(n_step_longer_than_an_episode);
    assert_eq!(cases.len(), 12);
    report("advantages");
}

#[test]
fn thresholds_with_ties_match_reference() {
    let m = manifest();
    let ep = episodes(&m);
    let cases = m["thresholds"].as_array().unwrap();
    for case in cases {
        let a = f64s(&case["advantages"]);
        let mut sorted = a.clone();
        sorted.sort_by(f64::total_cmp);
        sorted.dedup();
        assert!(sorted.len() < a.len() / 4, "the fixture has many ties");
        check_labels(&format!("tied p{}", case["percentile"]), &a, &ep, case);
    }
    assert_eq!(cases.len(), 5);
    report("thresholds");
}

#[test]
fn bins_match_reference() {
    let m = manifest();
    let cases = m["bins"].as_array().unwrap();
    for case in cases {
        let b = uint(&case["n_bins"]);
        let bins = ValueBins::new(b).unwrap();
        assert_eq!(bins.edges(), f64s(&case["edges"]), "B={b}: edges");
        assert_eq!(bins.centres(), f64s(&case["centres"]), "B={b}: centres");
        let support = bins.linspace_support();
        assert_eq!(
            support,
            f64s(&case["linspace_support"]),
            "B={b}: linspace support"
        );

        let x = f64s(&case["values"]);
        let idx: Vec<usize> = i64s(&case["bin_indices"])
            .into_iter()
            .map(|i| i as usize)
            .collect();
        assert_eq!(bins.bin_indices(&x).unwrap(), idx, "B={b}: bucketize");

        let logits = f64s(&case["logits"]);
        assert_close(
            &format!("B={b}: expected values"),
            &bins.expected_values(&logits).unwrap(),
            &f64s(&case["expected_values"]),
        );
        assert_close(
            &format!("B={b}: expected values over linspace"),
            &expected_values_over(&logits, &support).unwrap(),
            &f64s(&case["expected_values_linspace"]),
        );
        for (name, kind) in [
            ("OneHot", TargetKind::OneHot),
            ("TwoHot", TargetKind::TwoHot),
            ("HlGauss", TargetKind::HlGauss),
        ] {
            let t = bins.targets(&x, kind).unwrap();
            assert_close(
                &format!("B={b}: {name} targets"),
                &t,
                &f64s(&case["targets"][name]),
            );
            let ce = bins.cross_entropy(&logits, &t).unwrap();
            assert_close(
                &format!("B={b}: {name} cross-entropy"),
                &ce,
                &f64s(&case["cross_entropy"][name]),
            );
            let mean = bins.mean_cross_entropy(&logits, &t).unwrap();
            assert_close(
                &format!("B={b}: {name} mean cross-entropy"),
                &[mean],
                &[num(&case["mean_cross_entropy"][name])],
            );
        }
    }
    assert_eq!(cases.len(), 3);
    report("bins");
}

/// The whole chain in Rust, from distances to labels, against the reference
/// chain (which starts from the same distances and values).
#[test]
fn pipeline_matches_reference() {
    let m = manifest();
    let ep = episodes(&m);
    let d = f64s(&m["distances"]);
    let values = f64s(&m["values"]);
    let rewards =
        distal_rewards(&d, &ep.layout, &ep.success, &DistalRewardConfig::default()).unwrap();
    let cfg = ReturnConfig {
        norm: ReturnNorm::MaxLenPlusFail,
        c_fail: 500.0,
    };
    let g = normalised_returns(&rewards.rewards, &ep.layout, &ep.task, &cfg).unwrap();
    for kind in [AdvantageKind::MonteCarlo, AdvantageKind::NStep(50)] {
        let case = m["advantages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| {
                c["returns"] == "distal_default.MaxLenPlusFail" && self::kind(&c["kind"]) == kind
            })
            .expect("a fixture for the pipeline");
        let a = distal_core::advantage::advantages(kind, &g, &values, &ep.layout).unwrap();
        assert_close(
            &format!("pipeline {kind:?}"),
            &a,
            &f64s(&case["advantages"]),
        );
        let labels = label_advantages(&a, &ep.layout, &ep.task, 70.0).unwrap();
        assert_eq!(
            labels.labels,
            bools(&case["labels"]["labels"]),
            "pipeline {kind:?}: labels"
        );
    }
    report("pipeline");
}
