//! The SigLIP vision tower (`vit.rs`) against Hugging Face's
//! `SiglipVisionModel` on a tiny random config
//! (fixture: `tools/fixtures/gen_siglip.py`).

mod common;
use common::assert_close;
use std::path::PathBuf;

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use distal_nn::vit::{Vit, VitConfig};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/siglip")
        .join(name)
}

#[test]
fn siglip_matches_transformers() -> candle_core::Result<()> {
    let cfg: VitConfig =
        serde_json::from_str(&std::fs::read_to_string(fixture("config.json")).unwrap()).unwrap();
    assert_eq!(
        (cfg.hidden_size, cfg.patch_size, cfg.image_size),
        (32, 7, 28)
    );
    let path = fixture("siglip_tiny.safetensors");
    let vb = memory_vb(&path)?;
    let tower = Vit::new(&vb.pp("vision_model"), &cfg)?;
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu)?;
    let pixels = &tensors["input.pixel_values"];
    let hidden = tower.forward(pixels)?;
    assert_close(
        &hidden,
        &tensors["output.last_hidden_state"],
        1e-4,
        "last_hidden_state",
    );
    assert_close(
        &tower.pooled(pixels)?,
        &tensors["output.pooled_mean"],
        1e-4,
        "pooled",
    );
    // The explicit (non-fused) compositions agree too.
    distal_nn::fused::set_enabled(false);
    let plain = tower.forward(pixels);
    distal_nn::fused::set_enabled(true);
    assert_close(
        &plain?,
        &tensors["output.last_hidden_state"],
        1e-4,
        "last_hidden_state (explicit ops)",
    );
    Ok(())
}

#[test]
fn a_missing_tensor_is_named() {
    let cfg: VitConfig =
        serde_json::from_str(&std::fs::read_to_string(fixture("config.json")).unwrap()).unwrap();
    let deeper = VitConfig {
        num_hidden_layers: 3,
        ..cfg
    };
    let vb = memory_vb(&fixture("siglip_tiny.safetensors")).unwrap();
    let err = Vit::new(&vb.pp("vision_model"), &deeper)
        .unwrap_err()
        .to_string();
    assert!(err.contains("encoder.layers.2"), "{err}");
}

/// A VarBuilder over the fixture's tensors, read into memory (no mmap).
fn memory_vb(path: &std::path::Path) -> candle_core::Result<VarBuilder<'static>> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
    Ok(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu))
}
