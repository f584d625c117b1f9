//! pi0.5 behind the server: the tiny checkpoint of distal-nn's fixtures
//! (LeRobot's own `save_pretrained` output, `tools/fixtures/gen_pi05.py`)
//! answers LIBERO-shaped requests through the Rust client with the chunk
//! the policy itself computes for the mapped observation.

use std::path::{Path, PathBuf};

use distal_nn::hf_tokenizer::HfTokenizer;
use distal_nn::image::Padding;
use distal_nn::pi05::normalize::Normalizer;
use distal_nn::pi05::prompt::{PromptBuilder, PromptFormat};
use distal_serve::codec::{Dtype, Map, NdArray, Value};
use distal_serve::mapping::{Conditioning, Mapping, MappingConfig};
use distal_serve::policy::{Pi05ServePolicy, ServePolicy};
use distal_serve::{Client, ServeConfig, spawn};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../distal-nn/tests/fixtures/pi05")
}

/// The checkpoint directory with its `sizes.json`, as a user has it.
fn checkpoint(dir: &Path) -> PathBuf {
    let dst = dir.join("ckpt");
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(fixtures().join("lerobot")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    std::fs::copy(fixtures().join("sizes.json"), dst.join("sizes.json")).unwrap();
    dst
}

fn policy(dir: &Path, seed: u64) -> Pi05ServePolicy {
    let model =
        distal_nn::pi05::load_dir(dir, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
    let cfg = model.config().clone();
    let tok = HfTokenizer::from_file(&fixtures().join("tokenizer.json")).unwrap();
    let prompts = PromptBuilder::new(
        tok,
        PromptFormat::LeRobotState,
        cfg.tokenizer_max_length,
        cfg.max_state_dim,
    );
    let norm = Normalizer::from_lerobot_dir(dir).unwrap();
    Pi05ServePolicy::new(model, prompts, norm, 2, Padding::LeRobot, 4, seed).unwrap()
}

fn mapping_cfg() -> MappingConfig {
    MappingConfig {
        images: vec!["observation/image".into(), "observation/wrist_image".into()],
        ..MappingConfig::default()
    }
}

fn obs(label: Option<&str>) -> Map {
    let img = |v: u8| {
        // 48×40 frames: not the checkpoint's 32×32, so they are resized.
        let data: Vec<u8> = (0..48 * 40 * 3)
            .map(|i| (i as u8).wrapping_mul(v))
            .collect();
        Value::Array(NdArray::from_u8(vec![40, 48, 3], data).unwrap())
    };
    let mut m = Map::new();
    m.insert("observation/image", img(3));
    m.insert("observation/wrist_image", img(7));
    m.insert(
        "observation/state",
        Value::Array(NdArray::from_f32(vec![6], &[0.1, -0.2, 0.3, 0.0, 0.5, -0.4]).unwrap()),
    );
    m.insert("prompt", Value::Str("pick the cube".into()));
    if let Some(l) = label {
        m.insert("distal/advantage", Value::Str(l.into()));
        m.insert("distal/cfg_weight", Value::Float(1.5));
    }
    m
}

#[test]
fn pi05_answers_with_its_own_chunk() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = checkpoint(tmp.path());
    let served = policy(&dir, 3);
    let (h, d) = served.action_shape();
    let spec = served.input_spec().unwrap();
    assert_eq!((spec.cameras, spec.image_size, spec.state_dim), (2, 32, 6));
    // The mapping pads non-square images as the policy's checkpoint says.
    assert_eq!(spec.padding, Padding::LeRobot);
    let cfg = ServeConfig {
        port: 0,
        mapping: mapping_cfg(),
        ..ServeConfig::default()
    };
    let server = spawn(cfg, Box::new(served), 2).unwrap();
    let mut client = Client::connect(&server.url(), None).unwrap();
    let replies: Vec<Vec<f32>> = [None, Some("positive")]
        .iter()
        .map(|l| {
            let r = client.infer(&obs(*l)).unwrap();
            let a = r.get("actions").and_then(Value::as_array).unwrap();
            assert_eq!(a.shape(), &[h, d]);
            assert_eq!(a.dtype(), Dtype::F32);
            a.to_f32().unwrap()
        })
        .collect();
    assert!(replies.iter().flatten().all(|x| x.is_finite()));

    // The same requests straight into a policy with the same seed.
    let mapping = Mapping::new(mapping_cfg(), Some(spec), Conditioning::default()).unwrap();
    let mut direct = policy(&dir, 3);
    for (l, reply) in [None, Some("positive")].iter().zip(&replies) {
        let input = mapping.apply(&obs(*l)).unwrap();
        let chunk = direct.infer(&[input]).unwrap().remove(0);
        assert_eq!((chunk.horizon, chunk.dim), (h, d));
        assert_eq!(&chunk.values, reply, "label {l:?}");
    }
}

#[test]
fn pi05_rejects_more_cameras_than_slots() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = checkpoint(tmp.path());
    let model = distal_nn::pi05::load_dir(&dir, candle_core::DType::F32, &candle_core::Device::Cpu)
        .unwrap();
    let cfg = model.config().clone();
    let tok = HfTokenizer::from_file(&fixtures().join("tokenizer.json")).unwrap();
    let prompts = PromptBuilder::new(
        tok,
        PromptFormat::OpenpiNoState,
        cfg.tokenizer_max_length,
        cfg.max_state_dim,
    );
    let norm = Normalizer::from_lerobot_dir(&dir).unwrap();
    let e = Pi05ServePolicy::new(model, prompts, norm, 4, Padding::LeRobot, 10, 0)
        .err()
        .unwrap();
    assert!(
        e.contains("4 cameras") && e.contains("3 image slots"),
        "{e}"
    );
}
