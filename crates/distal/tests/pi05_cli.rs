//! `distal embed` and `distal policy sample` end to end with the tiny
//! pi0.5 checkpoint of distal-nn's fixtures (written by LeRobot's own
//! `save_pretrained`, see `tools/fixtures/gen_pi05.py`) on distal-data's
//! v2.1 image dataset (3 episodes, 16 frames, one 32×32 camera).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use candle_core::Device;
use distal::pipeline::pi05_inputs::{Pi05Checkpoint, frame_images};
use distal_nn::image::Padding;

fn distal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("the distal binary runs")
}

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "distal failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The fixture checkpoint with its `sizes.json` beside it, as a user's
/// checkpoint directory of a non-standard size looks.
fn checkpoint(dir: &Path) -> PathBuf {
    let src = repo("distal-nn/tests/fixtures/pi05");
    let dst = dir.join("ckpt");
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(src.join("lerobot")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    std::fs::copy(src.join("sizes.json"), dst.join("sizes.json")).unwrap();
    dst
}

fn tokenizer() -> PathBuf {
    repo("distal-nn/tests/fixtures/pi05/tokenizer.json")
}

fn dataset() -> PathBuf {
    repo("distal-data/tests/fixtures/lerobot_v21_image")
}

const CAMERA: &str = "observation.images.top=observation.images.base_0_rgb";

fn embed(ckpt: &Path, out: &Path, extra: &[&str]) -> Output {
    let (tok, ds) = (tokenizer(), dataset());
    let mut args = vec![
        "embed",
        "--model",
        p(ckpt),
        "--tokenizer",
        p(&tok),
        "--dataset",
        p(&ds),
        "--camera",
        CAMERA,
        "--out",
        p(out),
    ];
    args.extend_from_slice(extra);
    distal(&args)
}

#[test]
fn embed_writes_features_per_frame_and_caches_them() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = checkpoint(tmp.path());
    let full = tmp.path().join("siglip.safetensors");
    ok(&embed(
        &ckpt,
        &full,
        &["--features", "siglip", "--batch", "5"],
    ));
    let t = candle_core::safetensors::load(&full, &Device::Cpu).unwrap();
    // 16 frames × the tower's width (32 in the tiny config).
    assert_eq!(t["features"].dims(), &[16, 32]);
    let index = t["index"].to_vec1::<i64>().unwrap();
    assert_eq!(index, (0..16).collect::<Vec<i64>>());
    let episodes = t["episode_index"].to_vec1::<i64>().unwrap();
    assert_eq!(episodes.first(), Some(&0));
    assert_eq!(episodes.last(), Some(&2));
    let features = t["features"].to_vec2::<f32>().unwrap();
    assert!(features.iter().flatten().all(|x| x.is_finite()));
    // Different frames embed differently.
    assert_ne!(features[0], features[15]);

    // The batch size does not change the features (rows are independent).
    let b1 = tmp.path().join("b1.safetensors");
    ok(&embed(
        &ckpt,
        &b1,
        &["--features", "siglip", "--batch", "1", "--no-cache"],
    ));
    let f1 = candle_core::safetensors::load(&b1, &Device::Cpu).unwrap()["features"]
        .to_vec2::<f32>()
        .unwrap();
    for (a, b) in features.iter().flatten().zip(f1.iter().flatten()) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
    }

    // A second run is a cache hit with the same bytes.
    let again = tmp.path().join("again.safetensors");
    ok(&embed(
        &ckpt,
        &again,
        &["--features", "siglip", "--batch", "5"],
    ));
    assert_eq!(
        std::fs::read(&full).unwrap(),
        std::fs::read(&again).unwrap()
    );

    // A subsample keeps frame order and equals the full run's rows.
    let sub = tmp.path().join("sub.safetensors");
    ok(&embed(
        &ckpt,
        &sub,
        &["--features", "siglip", "--max-frames", "6", "--seed", "0"],
    ));
    let s = candle_core::safetensors::load(&sub, &Device::Cpu).unwrap();
    let si = s["index"].to_vec1::<i64>().unwrap();
    assert_eq!(si.len(), 6);
    assert!(si.windows(2).all(|w| w[0] < w[1]));
    let sf = s["features"].to_vec2::<f32>().unwrap();
    for (row, &i) in sf.iter().zip(&si) {
        for (a, b) in row.iter().zip(&features[i as usize]) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()));
        }
    }

    // Post-LM features have the LM's width (64) and feed `distal knn`.
    let post = tmp.path().join("post.safetensors");
    ok(&embed(&ckpt, &post, &["--features", "post-lm"]));
    let pt = candle_core::safetensors::load(&post, &Device::Cpu).unwrap();
    assert_eq!(pt["features"].dims(), &[16, 64]);
    let d = tmp.path().join("d.npy");
    ok(&distal(&[
        "knn",
        "--index-features",
        p(&full),
        "--query",
        p(&sub),
        "--k",
        "1",
        "--out",
        p(&d),
    ]));
    // Each subsampled frame is in the index: its nearest distance is 0.
    let bytes = std::fs::read(&d).unwrap();
    let dist: Vec<f32> = npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap();
    assert!(dist.iter().all(|&x| x.abs() < 1e-4), "{dist:?}");
}

#[test]
fn embed_errors_name_what_is_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = checkpoint(tmp.path());
    let (tok, ds) = (tokenizer(), dataset());
    let out = tmp.path().join("e.safetensors");
    // No camera maps to a slot of the checkpoint.
    let o = distal(&[
        "embed",
        "--model",
        p(&ckpt),
        "--tokenizer",
        p(&tok),
        "--dataset",
        p(&ds),
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--camera") && e.contains("observation.images.top"),
        "{e}"
    );
    assert!(!out.exists());
    // A checkpoint without its weights.
    std::fs::remove_file(ckpt.join("model.safetensors")).unwrap();
    let o = embed(&ckpt, &out, &[]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("model.safetensors"), "{e}");
    assert!(!out.exists());
}

#[test]
fn policy_sample_gives_one_seeded_chunk_that_guidance_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = checkpoint(tmp.path());
    let (tok, ds) = (tokenizer(), dataset());
    let sample = |w: &str, out: &Path| {
        ok(&distal(&[
            "policy",
            "sample",
            "--model",
            p(&ckpt),
            "--tokenizer",
            p(&tok),
            "--dataset",
            p(&ds),
            "--camera",
            CAMERA,
            "--frame",
            "3",
            "--advantage",
            "positive",
            "--cfg-weight",
            w,
            "--seed",
            "7",
            "--out",
            p(out),
        ]));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
        v["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|row| {
                row.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect::<Vec<f64>>()
            })
            .collect::<Vec<_>>()
    };
    let a = sample("1.0", &tmp.path().join("a.json"));
    let b = sample("1.0", &tmp.path().join("b.json"));
    let c = sample("2.5", &tmp.path().join("c.json"));
    assert!(!a.is_empty());
    assert!(
        a.iter()
            .all(|row| !row.is_empty() && row.len() == a[0].len())
    );
    assert_eq!(a, b, "the same seed gives the same chunk");
    assert_ne!(a, c, "guidance changes the chunk");
}

/// A LeRobot v3.0 dataset shaped for the fixture checkpoint: one 32×32
/// camera on the base slot, 6-d state and 6-d actions, 3 episodes of two
/// tasks.
fn pi05_dataset(root: &Path) -> PathBuf {
    pi05_dataset_sized(root, "d", 32, 32)
}

/// [`pi05_dataset`] with an `h × w` camera, at `root/name`.
fn pi05_dataset_sized(root: &Path, name: &str, height: u32, width: u32) -> PathBuf {
    use distal_data::{DatasetWriter, FeatureSpec, Frame, RgbImage};
    let path = root.join(name);
    let (hs, ws) = (height as usize, width as usize);
    let features = vec![
        FeatureSpec::image("observation.images.base_0_rgb", hs, ws),
        FeatureSpec::float32("observation.state", 6),
        FeatureSpec::float32("action", 6),
    ];
    let mut w = DatasetWriter::create(&path, 10, Some("distal_test"), features).unwrap();
    for (e, (len, task)) in [
        (5usize, "pick the cube"),
        (4, "push the block"),
        (6, "pick the cube"),
    ]
    .into_iter()
    .enumerate()
    {
        for t in 0..len {
            let px: Vec<u8> = (0..hs * ws * 3)
                .map(|i| ((i + 17 * t + 31 * e) % 251) as u8)
                .collect();
            let s: Vec<f32> = (0..6).map(|k| (k as f32 - t as f32) * 0.1).collect();
            let a: Vec<f32> = (0..6).map(|k| ((k + t + e) as f32 * 0.37).sin()).collect();
            w.add_frame(
                Frame::new()
                    .with_task(task)
                    .with(
                        "observation.images.base_0_rgb",
                        RgbImage::new(width, height, px).unwrap(),
                    )
                    .with("observation.state", s)
                    .with("action", a),
            )
            .unwrap();
        }
        w.save_episode(task).unwrap();
    }
    w.finish().unwrap();
    path
}

#[test]
fn finetune_writes_a_checkpoint_that_loads_samples_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = checkpoint(tmp.path());
    let ds = pi05_dataset(tmp.path());
    let tok = tokenizer();
    let n = 15;
    // Labels: every third frame positive.
    let labels = tmp.path().join("l.parquet");
    distal_data::write_frame_table(
        &labels,
        &[5, 4, 6],
        0,
        &[(
            "label",
            distal_data::TableColumn::Bool((0..n).map(|i| i % 3 == 0).collect()),
        )],
    )
    .unwrap();
    let out = tmp.path().join("tuned");
    let run = |steps: &str, resume: bool| {
        let mut args = vec![
            "policy",
            "finetune",
            "--model",
            p(&ckpt),
            "--tokenizer",
            p(&tok),
            "--dataset",
            p(&ds),
            "--labels",
            p(&labels),
            "--steps",
            steps,
            "--batch",
            "4",
            "--lr",
            "1e-3",
            "--warmup",
            "1",
            "--checkpoint-every",
            "2",
            "--out",
            p(&out),
        ];
        if resume {
            args.push("--resume");
        }
        distal(&args)
    };
    ok(&run("3", false));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("finetune.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], n);
    assert_eq!(summary["steps"], 3);
    assert_eq!(summary["expert_only"], true);
    // Only the action expert changed.
    let before =
        candle_core::safetensors::load(ckpt.join("model.safetensors"), &Device::Cpu).unwrap();
    let after =
        candle_core::safetensors::load(out.join("model.safetensors"), &Device::Cpu).unwrap();
    let find = |m: &std::collections::HashMap<String, candle_core::Tensor>, suffix: &str| {
        m.iter()
            .find(|(k, _)| k.ends_with(suffix))
            .map(|(_, v)| {
                v.to_dtype(candle_core::DType::F32)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .unwrap_or_else(|| panic!("no tensor *{suffix}"))
    };
    let vision = "vision_model.post_layernorm.weight";
    assert_eq!(
        find(&before, vision),
        find(&after, vision),
        "the vision tower is frozen"
    );
    let expert = "action_out_proj.weight";
    assert_ne!(
        find(&before, expert),
        find(&after, expert),
        "the expert trains"
    );
    // Without --resume a second run refuses; with it, it continues to 4.
    let o = run("4", false);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    ok(&run("4", true));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("finetune.json")).unwrap()).unwrap();
    assert_eq!(summary["steps"], 4);
    // The output is a checkpoint the other commands load.
    let a = tmp.path().join("a.json");
    ok(&distal(&[
        "policy",
        "sample",
        "--model",
        p(&out),
        "--dataset",
        p(&ds),
        "--frame",
        "2",
        "--advantage",
        "positive",
        "--cfg-weight",
        "1.5",
        "--out",
        p(&a),
    ]));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&a).unwrap()).unwrap();
    assert_eq!(v["actions"].as_array().unwrap().len(), 5);
    // Mismatched labels are named.
    let bad = tmp.path().join("bad.parquet");
    distal_data::write_frame_table(
        &bad,
        &[n],
        0,
        &[("label", distal_data::TableColumn::Bool(vec![true; n]))],
    )
    .unwrap();
    let o = distal(&[
        "policy",
        "finetune",
        "--model",
        p(&ckpt),
        "--tokenizer",
        p(&tok),
        "--dataset",
        p(&ds),
        "--labels",
        p(&bad),
        "--out",
        p(&tmp.path().join("x")),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("bad.parquet") && e.contains("another dataset"),
        "{e}"
    );
}

/// The README's chain on one dataset: pi0.5 features → kNN distances →
/// DistAL rewards → the paper's value net (tiny) → advantages and labels.
#[test]
fn the_whole_chain_composes() {
    let tmp = tempfile::tempdir().unwrap();
    let t = |name: &str| tmp.path().join(name);
    let ckpt = checkpoint(tmp.path());
    let ds = dataset();
    // A reference set (a subsample) and every frame as queries.
    ok(&embed(
        &ckpt,
        &t("train.safetensors"),
        &["--max-frames", "8"],
    ));
    ok(&embed(&ckpt, &t("deploy.safetensors"), &[]));
    ok(&distal(&[
        "knn",
        "--index-features",
        p(&t("train.safetensors")),
        "--query",
        p(&t("deploy.safetensors")),
        "--k",
        "3",
        "--out",
        p(&t("dist.npy")),
    ]));
    ok(&distal(&[
        "reward",
        "--dataset",
        p(&ds),
        "--distances",
        p(&t("dist.npy")),
        "--out",
        p(&t("rewards.parquet")),
    ]));
    std::fs::write(
        t("value.toml"),
        r#"
cameras = ["observation.images.top"]
[net]
max_prompt_len = 4
head_hidden = 16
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
[net.vision]
image_size = 16
patch_size = 8
hidden_size = 16
num_hidden_layers = 1
num_attention_heads = 2
intermediate_size = 32
[train]
steps = 4
batch_size = 8
lr = 1e-3
warmup_steps = 1
"#,
    )
    .unwrap();
    ok(&distal(&[
        "value",
        "train",
        "--dataset",
        p(&ds),
        "--rewards",
        p(&t("rewards.parquet")),
        "--config",
        p(&t("value.toml")),
        "--out",
        p(&t("value")),
    ]));
    ok(&distal(&[
        "value",
        "predict",
        "--model",
        p(&t("value")),
        "--dataset",
        p(&ds),
        "--out",
        p(&t("values.parquet")),
    ]));
    let o = distal(&[
        "advantage",
        "--dataset",
        p(&ds),
        "--rewards",
        p(&t("rewards.parquet")),
        "--values",
        p(&t("values.parquet")),
        "--out",
        p(&t("labels.parquet")),
    ]);
    ok(&o);
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["frames"], 16);
    let labels = distal_data::read_frame_table(&t("labels.parquet")).unwrap();
    assert_eq!(labels.bool_column("label").unwrap().len(), 16);
    let v = distal_data::read_frame_table(&t("values.parquet")).unwrap();
    assert!(
        v.f64_column("value")
            .unwrap()
            .iter()
            .all(|x| (-1.0..=0.0).contains(x))
    );
}

/// The fixture checkpoint with the weights of `fixtures/pi05/{weights}`
/// (`lerobot`, `openpi` naming, or LeRobot's `bf16`) at `dir/name`.
fn checkpoint_with(dir: &Path, name: &str, weights: &str) -> PathBuf {
    let ckpt = checkpoint(dir);
    let dst = dir.join(name);
    std::fs::rename(&ckpt, &dst).unwrap();
    std::fs::copy(
        repo("distal-nn/tests/fixtures/pi05")
            .join(weights)
            .join("model.safetensors"),
        dst.join("model.safetensors"),
    )
    .unwrap();
    dst
}

fn library_checkpoint(model: &Path, padding: Option<distal_nn::image::Padding>) -> Pi05Checkpoint {
    Pi05Checkpoint {
        model: model.to_path_buf(),
        tokenizer: Some(tokenizer()),
        prompt_format: distal_nn::pi05::prompt::PromptFormat::LeRobotState,
        dtype: candle_core::DType::F32,
        cameras: Vec::new(),
        padding,
    }
}

/// Issue #21, item 2: a non-square camera is padded as the checkpoint's own
/// stack pads it (LeRobot's -3 for a LeRobot checkpoint, openpi's -1 for an
/// openpi one), unless `--image-padding` says otherwise; `distal embed` and
/// `distal policy sample` follow it.
#[test]
fn non_square_cameras_get_the_padding_of_the_checkpoints_stack() {
    let tmp = tempfile::tempdir().unwrap();
    let lerobot = checkpoint_with(tmp.path(), "lerobot", "lerobot");
    let openpi = checkpoint_with(tmp.path(), "openpi", "openpi");
    // 84 high × 126 wide: 21 image rows at 32 px, 5 padded rows above.
    let ds = pi05_dataset_sized(tmp.path(), "wide", 84, 126);
    let dataset = distal_data::Dataset::open(&ds).unwrap();
    let cam = "observation.images.base_0_rgb";
    let frames = dataset.read_frames(0..1, Some(&[cam])).unwrap();
    for (dir, over, want) in [
        (&lerobot, None, Padding::LeRobot),
        (&openpi, None, Padding::Openpi),
        (&lerobot, Some(Padding::Openpi), Padding::Openpi),
        (&openpi, Some(Padding::LeRobot), Padding::LeRobot),
    ] {
        let ck = library_checkpoint(dir, over);
        let loaded = ck.load(&Device::Cpu).unwrap();
        assert_eq!(loaded.padding, want, "{} {over:?}", dir.display());
        let cfg = loaded.model.config().clone();
        let slots = ck.slot_cameras(&dataset, &cfg).unwrap();
        let (images, masks) = frame_images(
            &frames,
            &slots,
            cfg.vision.image_size,
            loaded.padding,
            &Device::Cpu,
        )
        .unwrap();
        let slot = cfg.image_keys.iter().position(|k| k == cam).unwrap();
        assert_eq!(masks.to_vec2::<u8>().unwrap()[0][slot], 1);
        let img = images.get(0).unwrap().get(slot).unwrap();
        let top_row = img.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
        let top_row = top_row.to_vec1::<f32>().unwrap();
        assert!(
            top_row.iter().all(|&v| v == want.value()),
            "{want:?}: {top_row:?}"
        );
        let middle = img.narrow(1, 16, 1).unwrap().flatten_all().unwrap();
        assert!(middle.to_vec1::<f32>().unwrap().iter().all(|&v| v >= -1.0));
        // An empty slot is -1 (black) whatever the padding, and masked out.
        let empty = (0..cfg.image_keys.len()).find(|&j| j != slot).unwrap();
        assert_eq!(masks.to_vec2::<u8>().unwrap()[0][empty], 0);
        let e = images
            .get(0)
            .unwrap()
            .get(empty)
            .unwrap()
            .flatten_all()
            .unwrap();
        assert!(e.to_vec1::<f32>().unwrap().iter().all(|&v| v == -1.0));
    }
    // The CLI: `auto` on a LeRobot checkpoint is `lerobot`, not `openpi`.
    let (tok, dsp) = (tokenizer(), ds.clone());
    let embed_with = |pad: &str, out: &str| {
        let out = tmp.path().join(out);
        ok(&distal(&[
            "embed",
            "--model",
            p(&lerobot),
            "--tokenizer",
            p(&tok),
            "--dataset",
            p(&dsp),
            "--image-padding",
            pad,
            "--no-cache",
            "--out",
            p(&out),
        ]));
        candle_core::safetensors::load(&out, &Device::Cpu).unwrap()["features"]
            .to_vec2::<f32>()
            .unwrap()
    };
    let auto = embed_with("auto", "auto.safetensors");
    assert_eq!(auto, embed_with("lerobot", "lerobot.safetensors"));
    assert_ne!(auto, embed_with("openpi", "openpi.safetensors"));
    let sample_with = |pad: &str| {
        let out = tmp.path().join(format!("sample_{pad}.json"));
        ok(&distal(&[
            "policy",
            "sample",
            "--model",
            p(&lerobot),
            "--tokenizer",
            p(&tok),
            "--dataset",
            p(&dsp),
            "--frame",
            "1",
            "--image-padding",
            pad,
            "--out",
            p(&out),
        ]));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        v["actions"].clone()
    };
    assert_eq!(sample_with("auto"), sample_with("lerobot"));
    assert_ne!(sample_with("auto"), sample_with("openpi"));
}

/// Issue #21, item 2b: `distal policy finetune` (the library's
/// `pi05_finetune::finetune`) writes the checkpoint in the layout it read:
/// for LeRobot-written checkpoints (f32, and bf16 with f32 norms), the same
/// tensor names (`model.` prefix, both tied `lm_head`s), dtypes, shapes and
/// file metadata, and likewise openpi's names for an openpi checkpoint;
/// the expert's tensors change, the frozen ones do not.
/// With `DISTAL_FINETUNE_OUT=DIR` set, the f32 output is also copied to
/// DIR (`tools/fixtures/check_finetune_lerobot.py` loads it with LeRobot).
#[test]
fn finetune_writes_the_checkpoint_in_the_layout_it_read() {
    use distal::pipeline::pi05_finetune::{FinetuneConfig, finetune};
    use distal_nn::pi05::Weights;
    let tmp = tempfile::tempdir().unwrap();
    let ds = pi05_dataset(tmp.path());
    let cfg = FinetuneConfig {
        label_dropout: 0.3,
        steps: 2,
        batch: 4,
        lr: 1e-2,
        warmup: 0,
        ema: None,
        full: false,
        checkpoint_every: 100,
        seed: 0,
        resume: false,
    };
    for weights in ["lerobot", "bf16", "openpi"] {
        let ckpt = checkpoint_with(tmp.path(), &format!("in_{weights}"), weights);
        let out = tmp.path().join(format!("out_{weights}"));
        let done = finetune(
            &library_checkpoint(&ckpt, None),
            &Device::Cpu,
            &ds,
            None,
            &cfg,
            &out,
            &|_| {},
        )
        .unwrap();
        assert_eq!(done.steps, 2);
        let before = Weights::read(&ckpt.join("model.safetensors"), &Device::Cpu).unwrap();
        let after = Weights::read(&out.join("model.safetensors"), &Device::Cpu).unwrap();
        // The same names, dtypes, shapes and metadata as the input file.
        assert_eq!(after.layout, before.layout, "{weights}");
        let names: Vec<&str> = after
            .layout
            .tensors
            .iter()
            .map(|t| t.name.as_str())
            .collect();
        let prefix = if weights == "openpi" { "" } else { "model." };
        assert!(names.iter().all(|n| n.starts_with(prefix)), "{weights}");
        for tied in [
            "paligemma_with_expert.paligemma.lm_head.weight",
            "paligemma_with_expert.gemma_expert.lm_head.weight",
        ] {
            let tied = format!("{prefix}{tied}");
            assert!(names.contains(&tied.as_str()), "{weights}: {tied} dropped");
        }
        if weights == "bf16" {
            assert!(after.dtypes.contains_key("BF16") && after.dtypes.contains_key("F32"));
        }
        // Only the action expert's side trained; the backbone and the
        // unused expert `lm_head` are as they were, bit for bit.
        let raw = |p: &Path| candle_core::safetensors::load(p, &Device::Cpu).unwrap();
        let (b, a) = (
            raw(&ckpt.join("model.safetensors")),
            raw(&out.join("model.safetensors")),
        );
        let mut changed = Vec::new();
        for t in &after.layout.tensors {
            let bits = |m: &std::collections::HashMap<String, candle_core::Tensor>| {
                m[&t.name]
                    .to_dtype(candle_core::DType::F32)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            let frozen = t.key.starts_with("paligemma_with_expert.paligemma.")
                || t.key == "paligemma_with_expert.gemma_expert.lm_head.weight";
            if bits(&b) != bits(&a) {
                assert!(!frozen, "{weights}: frozen {} changed", t.name);
                changed.push(t.name.clone());
            }
        }
        assert!(
            changed
                .iter()
                .any(|n| n.contains("gemma_expert.model.layers")),
            "{weights}: {changed:?}"
        );
        assert!(
            changed.iter().any(|n| n.contains("action_out_proj")),
            "{changed:?}"
        );
        // It loads as a checkpoint again.
        distal_nn::pi05::load_dir(&out, candle_core::DType::F32, &Device::Cpu).unwrap();
        if weights == "lerobot"
            && let Some(keep) = std::env::var_os("DISTAL_FINETUNE_OUT")
        {
            let keep = PathBuf::from(keep);
            std::fs::create_dir_all(&keep).unwrap();
            for e in std::fs::read_dir(&out).unwrap() {
                let e = e.unwrap();
                if e.file_type().unwrap().is_file() {
                    std::fs::copy(e.path(), keep.join(e.file_name())).unwrap();
                }
            }
        }
    }
}
