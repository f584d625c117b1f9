//! The whole protocol end to end on the `tiny` preset, and `--resume`.

use std::io::Write as _;

use distal::experiment::{self, ExperimentConfig, report};
use serde_json::Value;

fn finite(v: &serde_json::Value, path: &str) {
    match v {
        serde_json::Value::Number(n) => {
            assert!(
                n.as_f64().is_some_and(f64::is_finite),
                "{path} is not finite"
            )
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                finite(x, &format!("{path}[{i}]"));
            }
        }
        serde_json::Value::Object(o) => {
            for (k, x) in o {
                finite(x, &format!("{path}.{k}"));
            }
        }
        _ => {}
    }
}

/// The SIMD class of this CPU: float results of training depend on which
/// vector kernels candle's gemm and its other CPU code dispatch to, so a
/// fixture's floats hold only on a machine of the class that made it.
fn kernel_class() -> String {
    #[cfg(target_arch = "x86_64")]
    let class = if std::is_x86_feature_detected!("avx512f") {
        "avx512"
    } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        "avx2"
    } else {
        "baseline"
    };
    #[cfg(not(target_arch = "x86_64"))]
    let class = "default";
    format!("{}-{class}", std::env::consts::ARCH)
}

/// `report.json` without what depends on the machine or the moment (the
/// same list as tools/fixtures/gen_tiny_report.py): the version, the commit,
/// the configuration, the timings and every `seconds` / `steps_per_second`
/// (a fine-tune's other training runs' too).
fn strip(mut report: Value) -> Value {
    let o = report.as_object_mut().expect("report.json is an object");
    for k in [
        "version",
        "git_commit",
        "config",
        "timings",
        "seconds_run",
        "detector_seconds",
    ] {
        o.remove(k);
    }
    fn timed(mut t: Value) -> Value {
        let m = t.as_object_mut().unwrap();
        m.remove("seconds");
        m.remove("steps_per_second");
        // A fine-tune's other training runs.
        if let Some(Value::Array(runs)) = m.remove("seeds") {
            m.insert(
                "seeds".into(),
                Value::Array(runs.into_iter().map(timed).collect()),
            );
        }
        t
    }
    o.insert("base_training".into(), timed(o["base_training"].clone()));
    let finetunes: serde_json::Map<String, Value> = o["finetunes"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, t)| (k.clone(), timed(t.clone())))
        .collect();
    o.insert("finetunes".into(), Value::Object(finetunes));
    report
}

/// What of a report holds on any CPU: the keys and array lengths
/// everywhere, the names (variants, detectors, columns, levels, claims) and
/// the counts the episode plans fix (`episodes`, `demo_frames`); every
/// measured value (numbers, booleans, the verdicts, the premises' statuses,
/// the AUROC cells' results) is blanked.
fn plan_only(v: &Value, key: &str) -> Value {
    match v {
        Value::Object(o) => Value::Object(
            o.iter()
                .map(|(k, x)| {
                    let x = match k.as_str() {
                        "episodes" | "demo_frames" if x.is_u64() => x.clone(),
                        "report" => Value::Null,
                        _ => plan_only(x, k),
                    };
                    (k.clone(), x)
                })
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.iter().map(|x| plan_only(x, key)).collect()),
        Value::String(_) if matches!(key, "measured" | "verdict" | "status" | "error") => {
            Value::Null
        }
        Value::String(s) => Value::String(s.clone()),
        _ => Value::Null,
    }
}

/// The tiny preset's numbers against the fixture made from the same run of
/// the code before the restructure (tools/fixtures/gen_tiny_report.py): all
/// of them on a CPU of the fixture's kernel class, the plan-fixed part
/// elsewhere (with a visible SKIPPED line for the rest).
fn compare_with_fixture(report_json: &Value) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/tiny_report.json"
    );
    let fixture: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let want = &fixture["report"];
    let got = strip(report_json.clone());
    let class = kernel_class();
    if fixture["kernel_class"] == class.as_str() {
        if &got != want {
            let diff = first_difference(want, &got, "report").unwrap_or_default();
            panic!("the tiny preset's report.json differs from {path} at {diff}");
        }
    } else {
        assert_eq!(
            plan_only(&got, ""),
            plan_only(want, ""),
            "the tiny preset's report.json differs in structure or plan from {path}"
        );
        // Straight to the process's stderr, so that `cargo test` shows it.
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED the float comparison with {path}: it was made on {}, this CPU is {class}",
            fixture["kernel_class"]
        );
    }
}

/// Where two JSON values first differ, as a path and the two values.
fn first_difference(want: &Value, got: &Value, at: &str) -> Option<String> {
    match (want, got) {
        (Value::Object(a), Value::Object(b)) => {
            for (k, x) in a {
                let Some(y) = b.get(k) else {
                    return Some(format!("{at}.{k}: missing"));
                };
                if let Some(d) = first_difference(x, y, &format!("{at}.{k}")) {
                    return Some(d);
                }
            }
            b.keys()
                .find(|k| !a.contains_key(*k))
                .map(|k| format!("{at}.{k}: not in the fixture"))
        }
        (Value::Array(a), Value::Array(b)) if a.len() == b.len() => a
            .iter()
            .zip(b)
            .enumerate()
            .find_map(|(i, (x, y))| first_difference(x, y, &format!("{at}[{i}]"))),
        _ if want == got => None,
        _ => Some(format!("{at}: fixture {want}, this run {got}")),
    }
}

#[test]
fn tiny_preset_runs_end_to_end_and_resumes_without_work() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let cfg = ExperimentConfig::tiny();
    let t0 = std::time::Instant::now();
    let o = experiment::run(&cfg, &out, false, &|_| {}).unwrap();
    let r = report::build(&o);
    report::write(&o, &r).unwrap();
    eprintln!("tiny preset: {:.1} s", t0.elapsed().as_secs_f64());

    let text = std::fs::read_to_string(out.join("report.json")).unwrap();
    let json: Value = serde_json::from_str(&text).unwrap();
    for key in [
        "config",
        "seeds",
        "timings",
        "git_commit",
        "base_training",
        "deployment",
        "failure_prediction",
        "failure_prediction_mean",
        "labels",
        "finetunes",
        "evaluation",
        "claims",
    ] {
        assert!(json.get(key).is_some(), "report.json lacks `{key}`");
    }
    finite(&json, "report");
    compare_with_fixture(&json);
    // Every detector × column × level has a cell; every policy an evaluation.
    assert_eq!(r.failure_prediction.len(), 5 * 3 * 3);
    assert_eq!(r.claims.len(), 8);
    assert!(r.claims[4..].iter().all(|c| c.holds.is_some()));
    // Every fine-tune trains `finetune.seeds` runs (the tiny preset: 2),
    // and every run of every policy plays the same test episodes.
    assert_eq!(cfg.finetune.seeds, 2);
    let runs = |p: &str| if p == "base" { 1 } else { cfg.finetune.seeds };
    let test_episodes = |p: &str| {
        let e = o.evals.iter().find(|e| e.policy == p).unwrap();
        let mut by_run = vec![Vec::new(); runs(p)];
        for x in e.episodes.iter().filter(|x| x.seed >= 1) {
            by_run[x.train_seed].push((x.variant.clone(), x.episode_seed));
        }
        by_run.iter_mut().for_each(|r| r.sort());
        by_run
    };
    let shared = test_episodes("base").remove(0);
    for p in experiment::POLICIES {
        let e = &r.evaluation[p];
        for t in &cfg.tasks {
            let s = &e.per_task[t];
            assert!((0.0..=1.0).contains(&s.mean));
            assert!(s.ci95[0] <= s.mean && s.mean <= s.ci95[1], "{p} {t}: {s:?}");
            assert_eq!(s.per_seed.len(), runs(p), "{p}");
        }
        assert!(e.perturbed.is_some());
        for (j, eps) in test_episodes(p).into_iter().enumerate() {
            assert_eq!(eps, shared, "{p}: training run {j} played other episodes");
        }
        if p != "base" {
            let t = &r.finetunes[p];
            assert_eq!(t.seeds.len(), cfg.finetune.seeds - 1, "{p}");
            assert!(
                out.join(format!("finetune_{p}/seed_1/policy.safetensors"))
                    .is_file()
            );
        }
    }
    // The value nets ran their own towers and report held-out errors.
    for k in ["recap", "distal"] {
        let v = r.labels[k].validation.as_ref().expect("a held-out split");
        assert!(v.train_loss > 0.0 && v.val_loss > 0.0, "{k}: {v:?}");
    }
    for k in ["recap", "distal"] {
        assert_eq!(r.evaluation[k].sweep.len(), cfg.eval.guidance.len());
        let l = &r.labels[k].summary;
        assert!(
            (l.positive_fraction - 0.3).abs() < 0.1,
            "{k}: {}",
            l.positive_fraction
        );
    }
    for f in [
        "report.md",
        "detectors.png",
        "values.png",
        "success.png",
        "config.toml",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }

    // A second run with --resume reuses every stage and reproduces the report
    // (once the first run's outputs, which hold the run's lock, are dropped).
    drop(o);
    let again = experiment::run(&cfg, &out, true, &|_| {}).unwrap();
    assert!(
        again.timings.iter().all(|t| t.reused),
        "{:?}",
        again.timings
    );
    let r2 = report::build(&again);
    assert_eq!(r2.evaluation, r.evaluation);
    assert_eq!(r2.failure_prediction, r.failure_prediction);

    // A changed downstream knob redoes only the stages below it.
    drop(again);
    let mut changed = cfg.clone();
    changed.eval.guidance = vec![1.0, 3.0];
    let third = experiment::run(&changed, &out, true, &|_| {}).unwrap();
    let ran: Vec<&str> = third
        .timings
        .iter()
        .filter(|t| !t.reused)
        .map(|t| t.stage.as_str())
        .collect();
    assert_eq!(ran, ["eval_recap", "eval_distal"]);

    // Without --resume an earlier run is never overwritten.
    drop(third);
    let e = experiment::run(&cfg, &out, false, &|_| {}).err().unwrap();
    assert!(e.to_string().contains("holds an earlier run"), "{e}");

    // The same configuration in a fresh directory gives the same numbers:
    // every stage is deterministic given the seeds.
    let fresh = experiment::run(&cfg, &tmp.path().join("again"), false, &|_| {}).unwrap();
    let r3 = report::build(&fresh);
    assert_eq!(r3.deployment, r.deployment);
    assert_eq!(r3.failure_prediction, r.failure_prediction);
    assert_eq!(r3.labels, r.labels);
    assert_eq!(r3.evaluation, r.evaluation);
    let base =
        |root: &std::path::Path| std::fs::read(root.join("base/policy.safetensors")).unwrap();
    assert_eq!(
        base(&out),
        base(&tmp.path().join("again")),
        "base weights differ"
    );
}

#[test]
fn pixel_only_protocol_with_perception_pretraining_runs() {
    // The faithful pixel-only mode, with the tower's perception pretraining.
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = ExperimentConfig::tiny();
    cfg.privileged_layout = false;
    cfg.policy.perception_dim = distal_sim::LAYOUT_DIM;
    cfg.perception.episodes_per_task = 2;
    cfg.perception.stride = 10;
    cfg.perception.train.steps = 3;
    cfg.perception.train.warmup_steps = 1;
    cfg.perception.train.batch_size = 4;
    let o = experiment::run(&cfg, &tmp.path().join("run"), false, &|_| {}).unwrap();
    let base = tmp.path().join("run/base");
    let p: distal::experiment::TrainSummary =
        serde_json::from_str(&std::fs::read_to_string(base.join("perception.json")).unwrap())
            .unwrap();
    assert_eq!(p.steps, 3);
    let policy: distal_nn::mini_pi05::PolicyConfig =
        serde_json::from_str(&std::fs::read_to_string(base.join("policy.json")).unwrap()).unwrap();
    assert_eq!(
        policy.state_dim,
        distal_sim::STATE_DIM,
        "no privileged state"
    );
    assert_eq!(policy.perception_dim, distal_sim::LAYOUT_DIM);
    let r = report::build(&o);
    assert_eq!(r.evaluation.len(), 4);
}

#[test]
fn studies_add_only_their_stages_and_resume_without_work() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut cfg = ExperimentConfig::tiny();
    experiment::run(&cfg, &out, false, &|_| {}).unwrap();

    // Adding the studies to the finished run computes only their stages.
    cfg.studies.ablations = vec!["minmax".into(), "k=1".into(), "reward=vae".into()];
    cfg.studies.rounds = 2;
    cfg.studies.sweep_demos = vec![1, cfg.demos.per_task];
    let log = std::sync::Mutex::new(Vec::<String>::new());
    let o = experiment::run(&cfg, &out, true, &|m| {
        log.lock().unwrap().push(m.to_string())
    })
    .unwrap();
    let ran: Vec<&str> = o
        .timings
        .iter()
        .filter(|t| !t.reused)
        .map(|t| t.stage.as_str())
        .collect();
    let study = |s: &str| s.contains("_abl_") || s.ends_with("_r2");
    assert!(ran.iter().all(|s| study(s)), "{ran:?}");
    assert_eq!(ran.len(), 3 * 3 + 4, "{ran:?}");
    let r = report::build(&o);
    report::write(&o, &r).unwrap();
    assert_eq!(r.ablations.len(), 4);
    assert_eq!(r.ablations[0].arm, "distal");
    assert_eq!(r.rounds.len(), 2);
    assert_eq!(r.rounds[1].episodes, 2 * r.rounds[0].episodes);
    assert_eq!(r.sweep.len(), 2);
    assert_eq!(r.sweep[0].demos, 1);
    assert_eq!(r.sweep[1].dir, ".");
    assert!(out.join("sweep/demos_1/report.json").is_file());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    finite(&json, "report");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for section in [
        "reward ablations",
        "rounds of advantage",
        "base success sweep",
    ] {
        assert!(md.contains(section), "report.md lacks `{section}`");
    }
    // The arms really change the reward: k = 1 and the VAE give other
    // rewards than k = 10 (in the tiny preset every episode fails, so the
    // clipped returns, and with them the advantages, can coincide).
    let rewards = |stage: &str| {
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(stage).join("labels.json")).unwrap(),
        )
        .unwrap();
        v["rewards"].clone()
    };
    for arm in ["labels_abl_k1", "labels_abl_reward_vae"] {
        assert!(rewards(arm) != rewards("labels_distal"), "{arm}");
    }

    // Once more with --resume: nothing runs, the sweep's run included.
    drop(o);
    log.lock().unwrap().clear();
    let again = experiment::run(&cfg, &out, true, &|m| {
        log.lock().unwrap().push(m.to_string())
    })
    .unwrap();
    assert!(again.timings.iter().all(|t| t.reused));
    let log = log.into_inner().unwrap();
    assert!(!log.iter().any(|m| m.ends_with("running")), "{log:?}");
    assert_eq!(report::build(&again).ablations, r.ablations);
}

#[test]
fn the_paper_value_net_tier_runs_the_labels_stages() {
    // The labels stages with the paper's value-net architecture (SigLIP →
    // Gemma3 → MLP head over the bins) at a tiny size, on the raw images.
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = ExperimentConfig::tiny();
    let vision = distal_nn::vit::VitConfig {
        hidden_size: 32,
        num_hidden_layers: 1,
        num_attention_heads: 2,
        intermediate_size: 64,
        patch_size: 16,
        ..distal_nn::vit::VitConfig::so400m_224()
    };
    let vlm = distal_nn::value_vlm::VlmValueConfig {
        text: distal_nn::gemma3::Gemma3Config {
            vocab_size: 128,
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            head_dim: 16,
            query_pre_attn_scalar: 16.0,
            sliding_window: 8,
            ..distal_nn::gemma3::Gemma3Config::gemma3_270m()
        },
        vision,
        cameras: 1,
        head_hidden: 16,
        ..Default::default()
    };
    cfg.value.vlm = Some(vlm);
    let o = experiment::run(&cfg, &tmp.path().join("run"), false, &|_| {}).unwrap();
    let r = report::build(&o);
    for method in ["distal", "recap"] {
        let l = &r.labels[method];
        assert!(l.value_loss.iter().all(|x| x.is_finite()), "{method}");
        assert!(l.value_mae.is_finite() && l.value_mae <= 1.0, "{method}");
        assert!(l.summary.n_frames > 0);
    }
}

#[test]
fn a_pretrained_base_is_loaded_when_it_matches_and_refused_when_not() {
    use distal::experiment::pretrained;
    let tmp = tempfile::tempdir().unwrap();
    let cfg = ExperimentConfig::tiny();
    // `distal experiment pretrain`: the base stage as an artifact.
    let art = tmp.path().join("base_tiny");
    let m = experiment::pretrain(&cfg, &tmp.path().join("pre"), &art, false, &|_| {}).unwrap();
    assert_eq!(m.stage_key, experiment::base_stage_key(&cfg).unwrap());
    assert_eq!(m.steps, cfg.bc.train.steps);
    assert_eq!(pretrained::read(&art).unwrap(), m);
    for f in pretrained::FILES {
        assert!(art.join(f).is_file(), "{f}");
    }
    assert!(!tmp.path().join("base_tiny.partial").exists());

    // A run naming it loads it: the same weights as training, and the log
    // says so.
    let mut with = cfg.clone();
    with.base_artifact = art.display().to_string();
    let lines = std::sync::Mutex::new(Vec::<String>::new());
    let log = |m: &str| lines.lock().unwrap().push(m.to_string());
    let o = experiment::run(&with, &tmp.path().join("loaded"), false, &log).unwrap();
    assert_eq!(o.base_pretrained.as_ref(), Some(&m));
    let r = report::build(&o);
    assert_eq!(r.base_pretrained.as_ref(), Some(&m));
    assert!(
        report::markdown::report_markdown(&r).contains("(the pretrained base, loaded: trained on"),
    );
    drop(o);
    let lines = lines.into_inner().unwrap();
    assert!(
        lines
            .iter()
            .any(|l| l.contains("the pretrained base policy")),
        "{lines:?}"
    );
    let weights = |d: &std::path::Path| std::fs::read(d.join("policy.safetensors")).unwrap();
    assert_eq!(
        weights(&tmp.path().join("loaded/base")),
        weights(&tmp.path().join("pre/base"))
    );

    // Other settings: an error that names the key and what differs.
    let mut other = with.clone();
    other.bc.train.steps += 1;
    let e = experiment::run(&other, &tmp.path().join("other"), false, &|_| {})
        .err()
        .unwrap();
    let e = format!("{e:#}");
    assert!(
        e.contains("base_artifact") && e.contains("other settings"),
        "{e}"
    );
    // Other demonstrations: refused too.
    let e = pretrained::mismatch(&m, &m.stage_key, "0123").unwrap();
    assert!(e.contains("other demonstrations"), "{e}");
    // A broken artifact: an error naming the missing file.
    std::fs::remove_file(art.join("tokenizer.json")).unwrap();
    let e = pretrained::read(&art).unwrap_err().to_string();
    assert!(e.contains("tokenizer.json"), "{e}");
}

#[test]
fn every_shipped_pretrained_base_loads_and_matches_its_preset() {
    use distal::experiment::pretrained;
    use distal::pipeline::policy_train::PolicyFiles;
    let root = pretrained::assets_dir();
    let Ok(entries) = std::fs::read_dir(&root) else {
        return;
    };
    for e in entries {
        let dir = e.unwrap().path();
        // An artifact has a manifest (`distal experiment pretrain`'s own
        // run directory, `<out>.run/`, has none).
        if !dir.join("manifest.json").is_file() {
            continue;
        }
        let m = pretrained::read(&dir).unwrap_or_else(|e| panic!("{}: {e:#}", dir.display()));
        let cfg = ExperimentConfig::preset(&m.preset).unwrap();
        assert_eq!(
            m.stage_key,
            experiment::base_stage_key(&cfg).unwrap(),
            "{}: made with other settings than the `{}` preset has now; regenerate it with `distal experiment pretrain --preset {} --out {}`",
            dir.display(),
            m.preset,
            m.preset,
            dir.display()
        );
        let (_, policy, tok) = PolicyFiles::load(&dir).unwrap();
        assert_eq!(
            policy.config(),
            &cfg.policy_config(tok.len(), tok.max_len),
            "{}",
            dir.display()
        );
        let size = std::fs::metadata(dir.join("policy.safetensors"))
            .unwrap()
            .len();
        assert!(size <= 25 << 20, "{}: {size} bytes", dir.display());
    }
}
