//! `distal value train` and `distal value predict` on a LeRobot-written
//! fixture of distal-data (2 video cameras, 3 episodes, 16 frames), with a
//! tiny random SigLIP + Gemma3 value net: train, refuse to overwrite,
//! resume, predict, and clear errors for mismatched inputs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use distal_data::{TableColumn, write_frame_table};

fn distal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(args)
        .output()
        .expect("the distal binary runs")
}

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../distal-data/tests/fixtures")
        .join(rel)
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

const LENGTHS: [usize; 3] = [5, 5, 6];

fn config(steps: usize) -> String {
    format!(
        r#"
cameras = ["observation.images.top", "observation.images.wrist"]
targets = "HlGauss"
[net]
max_prompt_len = 4
head_hidden = 16
num_bins = 21
[net.text]
vocab_size = 32
hidden_size = 16
intermediate_size = 32
num_hidden_layers = 2
num_attention_heads = 2
num_key_value_heads = 1
head_dim = 8
query_pre_attn_scalar = 8
sliding_window = 4
layer_types = ["sliding_attention", "full_attention"]
[net.vision]
image_size = 16
patch_size = 8
hidden_size = 16
num_hidden_layers = 1
num_attention_heads = 2
intermediate_size = 32
hidden_act = "gelu_pytorch_tanh"
[train]
steps = {steps}
batch_size = 8
lr = 1e-3
warmup_steps = 2
checkpoint_every = 10
"#
    )
}

fn returns() -> Vec<f64> {
    LENGTHS
        .iter()
        .flat_map(|&l| (0..l).map(move |t| -((l - 1 - t) as f64) / 6.0))
        .collect()
}

fn read_values(path: &Path) -> Vec<f64> {
    distal_data::read_frame_table(path)
        .unwrap()
        .f64_column("value")
        .unwrap()
        .to_vec()
}

#[test]
fn value_train_resume_and_predict() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = fixture("lerobot_v30_h264");
    let rewards = tmp.path().join("R.parquet");
    write_frame_table(
        &rewards,
        &LENGTHS,
        0,
        &[("return", TableColumn::F64(returns()))],
    )
    .unwrap();
    let cfg = tmp.path().join("value.toml");
    std::fs::write(&cfg, config(20)).unwrap();
    let out = tmp.path().join("value");
    let train = |cfg: &Path, extra: &[&str]| {
        let mut a = vec![
            "value",
            "train",
            "--dataset",
            p(&ds),
            "--rewards",
            p(&rewards),
            "--config",
            p(cfg),
            "--out",
            p(&out),
        ];
        a.extend(extra);
        distal(&a)
    };
    let o = train(&cfg, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "model.safetensors",
        "value.json",
        "train.json",
        "checkpoints/step-00000020",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // A second run does not silently overwrite the first.
    let o = train(&cfg, &[]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
    // Resume to 30 steps.
    std::fs::write(&cfg, config(30)).unwrap();
    let o = train(&cfg, &["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resuming from"), "{}", stderr(&o));
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("train.json")).unwrap()).unwrap();
    assert_eq!(meta["steps"], 30);
    assert_eq!(meta["frames"], 16);

    let v = tmp.path().join("V.parquet");
    let o = distal(&[
        "value",
        "predict",
        "--model",
        p(&out),
        "--dataset",
        p(&ds),
        "--out",
        p(&v),
        "--batch",
        "5",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let values = read_values(&v);
    assert_eq!(values.len(), 16);
    assert!(
        values.iter().all(|x| (-1.0..=0.0).contains(x)),
        "{values:?}"
    );
    assert!(!tmp.path().join("V.parquet.partial.json").exists());
}

#[test]
fn mismatched_rewards_and_datasets_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = fixture("lerobot_v30_h264");
    let cfg = tmp.path().join("value.toml");
    std::fs::write(&cfg, config(2)).unwrap();
    let out = tmp.path().join("value");
    let run = |rewards: &Path| {
        distal(&[
            "value",
            "train",
            "--dataset",
            p(&ds),
            "--rewards",
            p(rewards),
            "--config",
            p(&cfg),
            "--out",
            p(&out),
        ])
    };
    // Too few rows: a table for another dataset.
    let short = tmp.path().join("short.parquet");
    let r = returns();
    write_frame_table(
        &short,
        &[5, 5, 5],
        0,
        &[("return", TableColumn::F64(r[..15].to_vec()))],
    )
    .unwrap();
    let o = run(&short);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("has 15 rows") && stderr(&o).contains("16 frames"),
        "{}",
        stderr(&o)
    );
    // Shifted index.
    let shifted = tmp.path().join("shifted.parquet");
    write_frame_table(
        &shifted,
        &LENGTHS,
        100,
        &[("return", TableColumn::F64(r.clone()))],
    )
    .unwrap();
    let o = run(&shifted);
    assert!(stderr(&o).contains("row 0 has index 100"), "{}", stderr(&o));
    // Not normalised.
    let big = tmp.path().join("big.parquet");
    let mut bad = r.clone();
    bad[3] = -4.0;
    write_frame_table(&big, &LENGTHS, 0, &[("return", TableColumn::F64(bad))]).unwrap();
    let o = run(&big);
    assert!(stderr(&o).contains("outside [-1, 0]"), "{}", stderr(&o));
    // No return or reward column.
    let other = tmp.path().join("other.parquet");
    write_frame_table(&other, &LENGTHS, 0, &[("value", TableColumn::F64(r))]).unwrap();
    let o = run(&other);
    assert!(
        stderr(&o).contains("`return` or a `reward`"),
        "{}",
        stderr(&o)
    );
    // A camera the dataset lacks.
    std::fs::write(&cfg, config(2).replace("images.wrist", "images.side")).unwrap();
    let good = tmp.path().join("good.parquet");
    write_frame_table(
        &good,
        &LENGTHS,
        0,
        &[("return", TableColumn::F64(returns()))],
    )
    .unwrap();
    let o = run(&good);
    assert!(
        stderr(&o).contains("no camera `observation.images.side`"),
        "{}",
        stderr(&o)
    );
    // A typo in the config.
    std::fs::write(&cfg, config(2).replace("targets", "target")).unwrap();
    let o = run(&good);
    assert!(stderr(&o).contains("target"), "{}", stderr(&o));
    // Predicting on a dataset without the model's cameras.
    std::fs::write(&cfg, config(2)).unwrap();
    let o = run(&good);
    assert!(o.status.success(), "{}", stderr(&o));
    // A `reward` column (RECAP's -1 per step) is turned into returns.
    let rew = tmp.path().join("rew.parquet");
    let r: Vec<f64> = LENGTHS.iter().flat_map(|&l| (0..l).map(|_| -1.0)).collect();
    write_frame_table(&rew, &LENGTHS, 0, &[("reward", TableColumn::F64(r))]).unwrap();
    let o = distal(&[
        "value",
        "train",
        "--dataset",
        p(&ds),
        "--rewards",
        p(&rew),
        "--config",
        p(&cfg),
        "--out",
        p(&tmp.path().join("from_rewards")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = distal(&[
        "value",
        "predict",
        "--model",
        p(&out),
        "--dataset",
        p(&fixture("lerobot_v21_image")),
        "--out",
        p(&tmp.path().join("v.parquet")),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no camera"), "{}", stderr(&o));
}
