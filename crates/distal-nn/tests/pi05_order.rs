//! pi0.5 image slots in the checkpoint's order (issue #21, item 1), against
//! LeRobot 0.4.4's `PI05Policy` at the tiny random config of
//! `tests/fixtures/pi05` (fixtures from `tools/fixtures/gen_pi05_order.py`).
//!
//! `fixtures/pi05/order/config.json` lists `left_wrist_0_rgb` before
//! `base_0_rgb` (not alphabetical), and the left wrist camera is 84×126
//! (not square). The weights are those of `fixtures/pi05/lerobot`.
//! LeRobot feeds the slots in `config.json`'s order; the image positions
//! change the prefix's RoPE positions, so a sorted order changes the
//! post-LM features.
//!
//! The images fed here are the ones LeRobot's own `_preprocess_images`
//! made, so these tests check the slot order alone; the fixture's raw
//! 84×126 camera (`raw.*`) is the reference for the padding rule.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use distal_nn::pi05::{self, Pi05, Pi05Config, Pi05Obs, Weights, load};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pi05")
}

fn tensors(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join("order").join(name), &Device::Cpu).unwrap()
}

fn config() -> Pi05Config {
    let sizes = pi05::read_sizes(&fixtures()).unwrap().expect("sizes.json");
    Pi05Config::from_lerobot_json(&fixtures().join("order/config.json"), Some(&sizes)).unwrap()
}

fn model(cfg: &Pi05Config) -> Pi05 {
    let w = Weights::read(&fixtures().join("lerobot/model.safetensors"), &Device::Cpu).unwrap();
    load::build(&w, cfg, DType::F32, &Device::Cpu).unwrap()
}

fn meta() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixtures().join("order/meta.json")).unwrap())
        .unwrap()
}

/// `max|a − b| / max|b|`.
fn rel(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let s = b.abs().unwrap().max_all().unwrap();
    d.to_scalar::<f32>().unwrap() / s.to_scalar::<f32>().unwrap().max(1e-12)
}

#[test]
fn image_keys_keep_the_config_order() {
    let cfg = config();
    let want: Vec<String> = meta()["order"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        want,
        [
            "observation.images.left_wrist_0_rgb",
            "observation.images.base_0_rgb"
        ]
    );
    assert_eq!(cfg.image_keys, want);
}

#[test]
fn post_lm_features_match_lerobot_with_a_non_alphabetical_camera_order() {
    let cfg = config();
    let m = model(&cfg);
    let inp = tensors("inputs.safetensors");
    let out = tensors("outputs.safetensors");
    // Each slot gets the image LeRobot fed under that camera's name.
    let images: Vec<Tensor> = cfg
        .image_keys
        .iter()
        .map(|k| inp[&format!("image.{k}")].clone())
        .collect();
    let b = images[0].dim(0).unwrap();
    let obs = Pi05Obs {
        images: Tensor::stack(&images, 1).unwrap(),
        image_masks: Tensor::ones((b, images.len()), DType::U8, &Device::Cpu).unwrap(),
        tokens: inp["tokens"].to_dtype(DType::U32).unwrap(),
        token_mask: inp["mask"].clone(),
    };
    for (k, img) in cfg.image_keys.iter().zip(&images) {
        let r = rel(
            &m.siglip_tokens(img).unwrap(),
            &out[&format!("siglip_tokens.{k}")],
        );
        assert!(r <= 1e-4, "siglip_tokens.{k}: relative error {r:e}");
    }
    let pe = m.embed_prefix(&obs).unwrap();
    let want_pad = out["prefix_pad_masks"].to_dtype(DType::F32).unwrap();
    assert_eq!(
        pe.pad.to_vec2::<f32>().unwrap(),
        want_pad.to_vec2::<f32>().unwrap()
    );
    let cache = m.prefix_from_embeddings(&pe).unwrap();
    let pad = want_pad.unsqueeze(2).unwrap();
    let got = cache.hidden.broadcast_mul(&pad).unwrap();
    let want = out["post_lm_hidden"].broadcast_mul(&pad).unwrap();
    let r = rel(&got, &want);
    eprintln!("post_lm_hidden: relative error {r:.2e}");
    assert!(r <= 1e-4, "post_lm_hidden: relative error {r:e} > 1e-4");
}
