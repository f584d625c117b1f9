//! pi0.5 image slots in the checkpoint's order (issue #21, item 1) and
//! non-square cameras padded as LeRobot pads them (item 2), against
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
//! The slot-order test feeds the images LeRobot's own `_preprocess_images`
//! made, so it checks the order alone. The padding test starts from the
//! raw cameras (`raw.*`, the 84×126 one included) and runs distal's own
//! preprocessing (`distal_nn::image`, with the padding of the checkpoint's
//! stack), then checks the images, the SigLIP tokens and the post-LM
//! features against LeRobot's.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use distal_nn::image::{Padding, resize_with_pad};
use distal_nn::pi05::{self, Naming, Pi05, Pi05Config, Pi05Obs, Weights, load};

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

/// distal's preprocessing of a raw camera `(B, 3, H, W)` in [0, 1] (as the
/// fixture sends it): `distal_nn::image::resize_with_pad` to `s × s` with
/// `pad`, as `(B, 3, s, s)` in the model's range.
fn preprocess(raw: &Tensor, s: usize, pad: Padding) -> Tensor {
    let (b, c, h, w) = raw.dims4().unwrap();
    assert_eq!(c, 3);
    let v = raw.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut out = Vec::with_capacity(b * 3 * s * s);
    for i in 0..b {
        let px = |y: usize, x: usize, ch: usize| v[((i * 3 + ch) * h + y) * w + x] * 255.0;
        out.extend(resize_with_pad(px, h, w, s, pad));
    }
    Tensor::from_vec(out, (b, 3, s, s), &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn non_square_cameras_are_padded_as_the_checkpoints_stack_pads_them() {
    // The stack of a checkpoint is told by its naming: LeRobot's
    // checkpoints get LeRobot's padding, openpi's keep openpi's -1.
    let lerobot =
        Weights::read(&fixtures().join("lerobot/model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(lerobot.naming, Naming::LeRobot);
    assert_eq!(lerobot.naming.image_padding(), Padding::LeRobot);
    let openpi = Weights::read(&fixtures().join("openpi/model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(openpi.naming, Naming::Openpi);
    assert_eq!(openpi.naming.image_padding(), Padding::Openpi);
    assert_eq!(Padding::Openpi.value(), -1.0);
    drop(openpi);

    let cfg = config();
    let m = load::build(&lerobot, &cfg, DType::F32, &Device::Cpu).unwrap();
    let pad = lerobot.naming.image_padding();
    let inp = tensors("inputs.safetensors");
    let out = tensors("outputs.safetensors");
    let meta = meta();
    assert_eq!(
        meta["lerobot_pad_value"].as_f64(),
        Some(f64::from(pad.value()))
    );
    let s = cfg.vision.image_size;
    let images: Vec<Tensor> = cfg
        .image_keys
        .iter()
        .map(|k| preprocess(&inp[&format!("raw.{k}")], s, pad))
        .collect();
    for (k, img) in cfg.image_keys.iter().zip(&images) {
        // The model input LeRobot made, padding included.
        let d = max_abs_diff(img, &inp[&format!("image.{k}")]);
        eprintln!("image.{k}: max abs difference {d:.2e}");
        assert!(d <= 1e-5, "image.{k}: max abs difference {d:e}");
        let r = rel(
            &m.siglip_tokens(img).unwrap(),
            &out[&format!("siglip_tokens.{k}")],
        );
        eprintln!("siglip_tokens.{k}: relative error {r:.2e}");
        assert!(r <= 1e-4, "siglip_tokens.{k}: relative error {r:e}");
    }
    // The non-square camera's padded rows are LeRobot's, at -3.
    let wrist = &images[0];
    let rows: Vec<u64> = meta["lerobot_padded_rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_u64().unwrap())
        .collect();
    assert_eq!(rows.len(), 11);
    for r in rows {
        let row = wrist.narrow(2, r as usize, 1).unwrap();
        let v = row.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|&x| x == -3.0), "row {r}");
    }
    // The post-LM features of distal's own preprocessing.
    let b = images[0].dim(0).unwrap();
    let obs = Pi05Obs {
        images: Tensor::stack(&images, 1).unwrap(),
        image_masks: Tensor::ones((b, images.len()), DType::U8, &Device::Cpu).unwrap(),
        tokens: inp["tokens"].to_dtype(DType::U32).unwrap(),
        token_mask: inp["mask"].clone(),
    };
    let pe = m.embed_prefix(&obs).unwrap();
    let want_pad = out["prefix_pad_masks"].to_dtype(DType::F32).unwrap();
    let cache = m.prefix_from_embeddings(&pe).unwrap();
    let valid = want_pad.unsqueeze(2).unwrap();
    let got = cache.hidden.broadcast_mul(&valid).unwrap();
    let want = out["post_lm_hidden"].broadcast_mul(&valid).unwrap();
    let r = rel(&got, &want);
    eprintln!("post_lm_hidden (distal's preprocessing): relative error {r:.2e}");
    assert!(r <= 1e-4, "post_lm_hidden: relative error {r:e} > 1e-4");

    // openpi's rule on the same camera is what a LeRobot checkpoint did not
    // see in training: its SigLIP tokens are far from LeRobot's.
    let k = &cfg.image_keys[0];
    let openpi_img = preprocess(&inp[&format!("raw.{k}")], s, Padding::Openpi);
    let r = rel(
        &m.siglip_tokens(&openpi_img).unwrap(),
        &out[&format!("siglip_tokens.{k}")],
    );
    eprintln!("siglip_tokens.{k} with openpi's padding: relative error {r:.2e}");
    assert!(r > 1e-2, "openpi's padding should differ: {r:e}");
}
