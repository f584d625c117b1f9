//! The command line end to end: `distal knn` and `distal auroc` against the
//! numpy / scikit-learn fixtures of distal-core, and their errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use npyz::WriterBuilder;

fn distal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(args)
        .output()
        .expect("the distal binary runs")
}

fn core_fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../distal-core/tests/fixtures")
        .join(rel)
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn read<T: npyz::Deserialize>(path: &Path) -> Vec<T> {
    let bytes = std::fs::read(path).unwrap();
    npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap()
}

fn write<T: npyz::AutoSerialize>(path: &Path, data: &[T], shape: &[u64]) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(f)
        .begin_nd()
        .unwrap();
    w.extend(data.iter()).unwrap();
    w.finish().unwrap();
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn json(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "distal failed: {}", stderr(o));
    serde_json::from_slice(&o.stdout).expect("JSON on stdout")
}

fn fixture_auroc(name: &str, key: &str) -> f64 {
    let all: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(core_fixture("detectors/auroc.json")).unwrap(),
    )
    .unwrap();
    all.as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap()[key]
        .as_f64()
        .unwrap()
}

#[test]
fn auroc_equals_sklearn() {
    let s = core_fixture("detectors/auroc_many_ties_int.scores.npy");
    let l = core_fixture("detectors/auroc_many_ties_int.labels.npy");
    let out = json(&distal(&["auroc", "--scores", p(&s), "--labels", p(&l)]));
    let want = fixture_auroc("many_ties_int", "auroc");
    assert!(
        (out["auroc"].as_f64().unwrap() - want).abs() < 1e-12,
        "{out}"
    );
    let ci = out["ci95"].as_array().unwrap();
    assert!(
        ci[0].as_f64().unwrap() <= want && want <= ci[1].as_f64().unwrap(),
        "{out}"
    );
    assert_eq!(
        out["n_pos"].as_u64().unwrap() + out["n_neg"].as_u64().unwrap(),
        300
    );
}

#[test]
fn auroc_per_trajectory_and_per_timestep() {
    let f = |s: &str| core_fixture(&format!("detectors/auroc_episodes_continuous.{s}.npy"));
    let (s, l, g) = (f("scores"), f("labels"), f("episode_ids"));
    for (extra, key) in [
        (vec!["--aggregate", "mean"], "per_trajectory_mean"),
        (vec!["--aggregate", "max"], "per_trajectory_max"),
        (vec!["--level", "timestep"], "per_timestep"),
    ] {
        let mut args = vec![
            "auroc",
            "--scores",
            p(&s),
            "--labels",
            p(&l),
            "--groups",
            p(&g),
        ];
        args.extend(extra);
        let out = json(&distal(&args));
        let want = fixture_auroc("episodes_continuous", key);
        assert!(
            (out["auroc"].as_f64().unwrap() - want).abs() < 1e-12,
            "{key}: {out}"
        );
    }
}

#[test]
fn knn_matches_numpy_and_writes_both_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let (d_out, i_out) = (dir.path().join("d.npy"), dir.path().join("i.npy"));
    let x = core_fixture("knn/offset.x.npy");
    let q = core_fixture("knn/offset.q.npy");
    let o = distal(&[
        "knn",
        "--index-features",
        p(&x),
        "--query",
        p(&q),
        "--k",
        "10",
        "--out",
        p(&d_out),
        "--out-indices",
        p(&i_out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let d: Vec<f32> = read(&d_out);
    let i: Vec<i64> = read(&i_out);
    let want_d2: Vec<f64> = read(&core_fixture("knn/offset.exact_d2.npy"));
    let want_i: Vec<i64> = read(&core_fixture("knn/offset.exact_i.npy"));
    assert_eq!(i, want_i);
    for (row, got) in d.iter().enumerate() {
        let want = want_d2[row * 10..(row + 1) * 10]
            .iter()
            .map(|v| v.sqrt())
            .sum::<f64>()
            / 10.0;
        let rel = (f64::from(*got) - want).abs() / want;
        assert!(rel < 1e-6, "query {row}: {got} vs {want} (float32 output)");
    }
}

#[test]
fn knn_saved_index_gives_identical_scores() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, idx) = (
        dir.path().join("a.npy"),
        dir.path().join("b.npy"),
        dir.path().join("t.index"),
    );
    let x = core_fixture("knn/gauss.x.npy");
    let q = core_fixture("knn/gauss.q.npy");
    let o = distal(&[
        "knn",
        "--index-features",
        p(&x),
        "--query",
        p(&q),
        "--save-index",
        p(&idx),
        "--out",
        p(&a),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = distal(&["knn", "--index", p(&idx), "--query", p(&q), "--out", p(&b)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn knn_reads_the_safetensors_of_distal_embed() {
    use candle_core::{Device, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let x = core_fixture("knn/gauss.x.npy");
    let q = core_fixture("knn/gauss.q.npy");
    let as_safetensors = |npy: &Path, out: &Path, name: &str, extra: bool| {
        let bytes = std::fs::read(npy).unwrap();
        let f = npyz::NpyFile::new(&bytes[..]).unwrap();
        let shape: Vec<usize> = f.shape().iter().map(|&s| s as usize).collect();
        let data: Vec<f32> = f.into_vec().unwrap();
        let mut map = std::collections::HashMap::new();
        map.insert(
            name.to_string(),
            Tensor::from_vec(data, shape.clone(), &Device::Cpu).unwrap(),
        );
        if extra {
            map.insert(
                "other".to_string(),
                Tensor::zeros((2, 2), candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
        }
        let idx: Vec<i64> = (0..shape[0] as i64).collect();
        map.insert(
            "index".to_string(),
            Tensor::from_vec(idx, shape[0], &Device::Cpu).unwrap(),
        );
        candle_core::safetensors::save(&map, out).unwrap();
    };
    let (xs, qs) = (
        dir.path().join("x.safetensors"),
        dir.path().join("q.safetensors"),
    );
    as_safetensors(&x, &xs, "features", false);
    as_safetensors(&q, &qs, "anything", false);
    let run = |t: &Path, qq: &Path, out: &Path| {
        distal(&[
            "knn",
            "--index-features",
            p(t),
            "--query",
            p(qq),
            "--out",
            p(out),
        ])
    };
    let (a, b) = (dir.path().join("a.npy"), dir.path().join("b.npy"));
    let o = run(&x, &q, &a);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&xs, &qs, &b);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read::<f32>(&a), read::<f32>(&b));
    // Two 2-D tensors and none named `features`: the error lists them.
    let bad = dir.path().join("bad.safetensors");
    as_safetensors(&q, &bad, "emb", true);
    let o = run(&xs, &bad, &dir.path().join("c.npy"));
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("bad.safetensors") && e.contains("emb, index, other"),
        "{e}"
    );
    assert!(!dir.path().join("c.npy").exists());
}

#[test]
fn knn_bad_input_fails_cleanly_without_output() {
    let dir = tempfile::tempdir().unwrap();
    let path = |n: &str| dir.path().join(n);
    write(&path("t.npy"), &[0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0], &[3, 2]);
    write(&path("q.npy"), &[0.5f32, 0.5], &[1, 2]);
    write(&path("q64.npy"), &[0.5f64, 0.5], &[1, 2]);
    write(&path("q3.npy"), &[0.5f32, 0.5, 0.5], &[1, 3]);
    write(&path("qnan.npy"), &[f32::NAN, 0.5], &[1, 2]);
    write(&path("q1d.npy"), &[0.5f32, 0.5], &[2]);
    write(&path("empty.npy"), &[] as &[f32], &[0, 2]);
    std::fs::write(path("junk.npy"), b"not an npy file").unwrap();
    let out = path("d.npy");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--query", "q64.npy"], "dtype is <f8"),
        (vec!["--query", "q3.npy"], "dimension mismatch"),
        (vec!["--query", "qnan.npy"], "non-finite"),
        (vec!["--query", "q1d.npy"], "expected 2-D"),
        (vec!["--query", "empty.npy"], "empty"),
        (vec!["--query", "junk.npy"], "not a valid .npy"),
        (vec!["--query", "missing.npy"], "cannot open"),
        (
            vec!["--query", "q.npy", "--k", "4"],
            "exceeds the 3 indexed rows",
        ),
    ];
    for (extra, want) in cases {
        let mut args = vec![
            "knn".to_string(),
            "--index-features".into(),
            p(&path("t.npy")).into(),
        ];
        for (i, a) in extra.iter().enumerate() {
            // File arguments live in the temporary directory.
            if i == 1 && extra[0] == "--query" {
                args.push(p(&path(a)).into());
            } else {
                args.push((*a).into());
            }
        }
        args.extend(["--out".into(), p(&out).into()]);
        let o = Command::new(env!("CARGO_BIN_EXE_distal"))
            .args(&args)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
        assert!(!out.exists(), "{args:?} left an output file");
    }
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

#[test]
fn auroc_bad_input_fails_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let path = |n: &str| dir.path().join(n);
    write(&path("s.npy"), &[0.1f64, 0.2, 0.3], &[3]);
    write(&path("l.npy"), &[0i64, 1, 1], &[3]);
    write(&path("l2.npy"), &[0i64, 1], &[2]);
    write(&path("lbad.npy"), &[0i64, 2, 1], &[3]);
    write(&path("lpos.npy"), &[1i64, 1, 1], &[3]);
    write(&path("snan.npy"), &[0.1f64, f64::NAN, 0.3], &[3]);
    let cases = [
        ("s.npy", "l2.npy", "holds 2 labels"),
        ("s.npy", "lbad.npy", "must be 0 or 1"),
        ("s.npy", "lpos.npy", "no successes"),
        ("snan.npy", "l.npy", "non-finite"),
        ("s.npy", "missing.npy", "cannot open"),
    ];
    for (s, l, want) in cases {
        let o = distal(&["auroc", "--scores", p(&path(s)), "--labels", p(&path(l))]);
        assert!(!o.status.success(), "{s} {l} should fail");
        assert!(stderr(&o).contains(want), "{s} {l}: {}", stderr(&o));
    }
}

#[test]
fn every_command_has_help_and_the_main_job_runs() {
    for cmd in [
        vec!["--help"],
        vec!["knn", "--help"],
        vec!["auroc", "--help"],
        vec!["bench", "knn", "--help"],
        vec!["experiment", "--help"],
        vec!["sim", "--help"],
        vec!["sim", "demos", "--help"],
        vec!["reward", "--help"],
        vec!["advantage", "--help"],
        vec!["embed", "--help"],
        vec!["policy", "sample", "--help"],
        vec!["policy", "bench", "--help"],
        vec!["value", "train", "--help"],
        vec!["value", "predict", "--help"],
        vec!["serve", "--help"],
        vec!["dataset", "info", "--help"],
    ] {
        let o = distal(&cmd);
        assert!(o.status.success(), "{cmd:?}: {}", stderr(&o));
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("Usage"),
            "{cmd:?}"
        );
    }
    // The main job end to end on the seconds-long preset (the quick preset
    // itself runs in CI through .ci/run).
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = distal(&["experiment", "--preset", "tiny", "--out", p(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("report:"));
    assert!(out.join("report.md").is_file());
    // A second run without --resume refuses to overwrite it.
    let o = distal(&["experiment", "--preset", "tiny", "--out", p(&out)]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
    let o = distal(&["experiment", "--preset", "nope"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("unknown preset"), "{}", stderr(&o));
}

#[test]
fn bench_knn_small_run_is_exact() {
    // Tiny sizes, no faiss: checks the harness and distal's exactness check.
    let o = distal(&[
        "bench",
        "knn",
        "--n",
        "3000",
        "--dim",
        "64",
        "--queries",
        "128",
        "--repeat",
        "1",
        "--no-faiss",
        "--verify",
        "16",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("| gaussian |") && table.contains("| embedding σ=0.3 |"),
        "{table}"
    );
}

/// `distal` with `DISTAL_KNN_KERNEL` set to `kernel` (or removed).
fn distal_kernel(kernel: Option<&str>, args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_distal"));
    c.args(args);
    match kernel {
        Some(k) => c.env("DISTAL_KNN_KERNEL", k),
        None => c.env_remove("DISTAL_KNN_KERNEL"),
    };
    c.output().expect("the distal binary runs")
}

#[test]
fn bench_knn_reports_forces_and_profiles_the_kernel() {
    use distal_core::knn::Kernel;
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("bench.json");
    // Large enough for the PCA bound (d ≥ 256, N ≥ 8192), so both the
    // profile's pruned phases and the kernel matter.
    let args = [
        "bench",
        "knn",
        "--n",
        "8192",
        "--dim",
        "256",
        "--queries",
        "64",
        "--repeat",
        "1",
        "--no-faiss",
        "--verify",
        "8",
        "--data",
        "embedding",
    ];
    let mut with = args.to_vec();
    with.extend(["--profile", "--json", p(&json)]);
    let o = distal_kernel(None, &with);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    let best = Kernel::best().name();
    assert!(
        out.contains(&format!("kNN kernel {best} (DISTAL_KNN_KERNEL=auto")),
        "{out}"
    );
    assert!(out.contains(&format!("| {best} |")), "{out}");
    assert!(out.contains("| PCA rescoring |"), "{out}");
    let runs: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let run = &runs[0];
    assert_eq!(run["kernel"], best);
    assert!(
        run["kernels_supported"]
            .as_array()
            .unwrap()
            .contains(&"scalar".into())
    );
    assert!(run["cpu_flags"].is_array());
    assert!(
        run["profile"]["pca_rescore_s"].as_f64().unwrap() > 0.0,
        "{run}"
    );
    assert_eq!(run["profile"]["kernel"], best);

    // Forced: the scalar reference, and every kernel the CPU has.
    for k in Kernel::supported() {
        let o = distal_kernel(Some(k.name()), &args);
        assert!(o.status.success(), "{k}: {}", stderr(&o));
        assert!(
            String::from_utf8_lossy(&o.stdout).contains(&format!("| {k} |")),
            "{k}"
        );
    }
    // Unknown, or not on this CPU: a clear error before any work, no panic.
    let mut refused = vec!["avx9000".to_string()];
    refused.extend(
        Kernel::ALL
            .iter()
            .filter(|k| !k.is_supported())
            .map(|k| k.name().to_string()),
    );
    for bad in &refused {
        let o = distal_kernel(Some(bad), &args);
        assert!(!o.status.success(), "{bad} was accepted");
        let e = stderr(&o);
        assert!(
            e.contains("DISTAL_KNN_KERNEL")
                && e.contains("supports: scalar")
                && !e.contains("panicked"),
            "{bad}: {e}"
        );
    }
}

#[test]
fn knn_logs_the_kernel_and_refuses_a_bad_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (t, q, d) = (
        tmp.path().join("t.npy"),
        tmp.path().join("q.npy"),
        tmp.path().join("d.npy"),
    );
    let x: Vec<f32> = (0..40 * 3).map(|i| ((i * 7) % 11) as f32).collect();
    write(&t, &x, &[40, 3]);
    write(&q, &x[..5 * 3], &[5, 3]);
    let args = [
        "--log",
        "info",
        "knn",
        "--index-features",
        p(&t),
        "--query",
        p(&q),
        "--k",
        "3",
        "--out",
        p(&d),
    ];
    let o = distal_kernel(Some("scalar"), &args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("kNN kernel scalar (DISTAL_KNN_KERNEL=scalar"),
        "{}",
        stderr(&o)
    );
    let scalar: Vec<f32> = read(&d);
    let o = distal_kernel(None, &args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read::<f32>(&d), scalar, "auto and scalar disagree");
    std::fs::remove_file(&d).unwrap();
    let o = distal_kernel(Some("sse9"), &args);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("DISTAL_KNN_KERNEL"), "{}", stderr(&o));
    assert!(!d.exists(), "no output on a refused kernel");
}

#[test]
fn sim_commands_work_and_reject_bad_variants() {
    let dir = tempfile::tempdir().unwrap();
    let o = distal(&["sim", "list"]);
    assert!(o.status.success());
    let list = String::from_utf8_lossy(&o.stdout);
    for name in [
        "push_block",
        "push_t",
        "pick_place",
        "peg_insert",
        "cap_pull",
        "sort_blocks",
        "robot_init",
        "texture",
    ] {
        assert!(list.contains(name), "{name} missing from `sim list`");
    }
    let png = dir.path().join("r.png");
    let o = distal(&[
        "sim",
        "render",
        "--variant",
        "cap_pull/light/2",
        "--seed",
        "1",
        "--size",
        "32",
        "--out",
        p(&png),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let demos = dir.path().join("demos");
    let o = distal(&[
        "sim",
        "demos",
        "--task",
        "push_block",
        "--task",
        "sort_blocks/language/3",
        "--episodes",
        "2",
        "--image-size",
        "16",
        "--wrist-size",
        "16",
        "--out",
        p(&demos),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demos.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["total_episodes"], 4);
    for bad in ["push_blok", "push_block/camera/7", "push_block/wind/1"] {
        let o = distal(&["sim", "render", "--variant", bad, "--out", p(&png)]);
        assert!(
            !o.status.success() && stderr(&o).contains("--variant"),
            "{bad}: {}",
            stderr(&o)
        );
    }
    // A second recording into the same directory is refused, and leaves it intact.
    let o = distal(&[
        "sim",
        "demos",
        "--task",
        "push_block",
        "--episodes",
        "1",
        "--out",
        p(&demos),
    ]);
    assert!(!o.status.success());
    assert!(demos.join("meta/info.json").exists());
}

/// Issue 19: `--device` on the heavy commands. A CPU-only build asked for a
/// GPU says which feature is missing and how to build it (no panic), a bad
/// device name is refused by the parser, and `--device cpu` is the default
/// path.
#[test]
fn device_option_errors_are_clear() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let cfg = root.join("tools/bench/pi05_tiny/config.json");
    let sizes = root.join("tools/bench/pi05_tiny/sizes.json");
    let bench = |device: &str| {
        distal(&[
            "policy",
            "bench",
            "--config",
            p(&cfg),
            "--sizes",
            p(&sizes),
            "--runs",
            "1",
            "--steps",
            "1",
            "--device",
            device,
        ])
    };
    let refused = |o: Output, needle: &str| {
        let e = stderr(&o);
        assert!(!o.status.success(), "succeeded: {e}");
        assert!(e.contains(needle) && !e.contains("panicked"), "{e}");
        e
    };
    let o = bench("cpu");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(json(&o)["device"], "cpu");
    refused(bench("gpu"), "expected cpu, cuda or cuda:N");
    if cfg!(feature = "cuda") {
        return;
    }
    let e = refused(bench("cuda:0"), "without the `cuda` feature");
    assert!(e.contains("tools/cuda/setup.sh"), "{e}");
    let tmp = tempfile::tempdir().unwrap();
    let t = p(tmp.path());
    let out = tmp.path().join("v.parquet");
    let predict = [
        "value",
        "predict",
        "--model",
        t,
        "--dataset",
        t,
        "--out",
        p(&out),
    ];
    refused(
        distal(&[&predict[..], &["--device", "cuda"]].concat()),
        "without the `cuda` feature",
    );
    refused(
        distal(&[
            "serve",
            "--policy",
            "constant:2,3",
            "--device",
            "cuda",
            "--port",
            "0",
        ]),
        "only pi05:DIR policies run on a GPU",
    );
}
