//! The paper's value net (`value_vlm.rs`): parity with a PyTorch
//! reimplementation built from transformers' `SiglipVisionModel` and
//! `Gemma3TextModel` (fixture: `tools/fixtures/gen_gemma3_value.py`), the
//! targets and losses of distal-core, gradients under every freezing
//! option, an overfit of a handful of episodes' returns, and bad input.

mod common;
use common::assert_close;
use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use distal_core::bins::TargetKind;
use distal_core::episodes::EpisodeLayout;
use distal_core::returns::{ReturnConfig, normalised_returns};
use distal_core::reward::recap_rewards;
use distal_nn::obs::ObsBatch;
use distal_nn::train::{TrainConfig, Trainer, gradient_report};
use distal_nn::traits::ValueModel;
use distal_nn::value_head::cross_entropy;
use distal_nn::value_vlm::{Trainable, VlmValueConfig, VlmValueNet, assign_pretrained};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/gemma3")
        .join(name)
}

fn load(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &Device::Cpu).unwrap()
}

fn config() -> VlmValueConfig {
    let text = std::fs::read_to_string(fixture("value_config.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn fixture_obs(io: &HashMap<String, Tensor>) -> ObsBatch {
    ObsBatch {
        images: Some(io["images"].clone()),
        image_tokens: None,
        state: io["state"].clone(),
        tokens: io["tokens"].clone(),
        token_mask: io["token_mask"].clone(),
    }
}

#[test]
fn value_net_matches_the_pytorch_reference() -> Result<()> {
    let cfg = config();
    assert_eq!(
        (cfg.cameras, cfg.num_bins, cfg.trainable),
        (2, 201, Trainable::All)
    );
    let vb = VarBuilder::from_tensors(load("value_model.safetensors"), DType::F32, &Device::Cpu);
    let net = VlmValueNet::from_vb(&vb, &cfg)?;
    let io = load("value_io.safetensors");
    let obs = fixture_obs(&io);
    let logits = net.logits(&obs)?;
    assert_close(&logits, &io["logits"], 1e-4, "value logits");
    assert_close(
        &net.expected_values_of(&logits)?,
        &io["expected"],
        1e-4,
        "expected values",
    );
    assert_eq!(ValueModel::num_bins(&net), 201);

    // distal-core's targets are the reference's, and so are the losses.
    let returns = io["returns"].to_vec1::<f64>()?;
    for (kind, name) in [
        (TargetKind::OneHot, "onehot"),
        (TargetKind::TwoHot, "twohot"),
        (TargetKind::HlGauss, "hlgauss"),
    ] {
        let t = net.targets(&returns, kind)?;
        let want = &io[&format!("targets_{name}")];
        let d = (&t - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-6, "{name} targets differ by {d}");
        let loss = net.loss(&obs, &t)?;
        assert_close(
            &loss,
            &io[&format!("loss_{name}")],
            1e-4,
            &format!("{name} loss"),
        );
        assert_close(
            &cross_entropy(&io["logits"], want)?,
            &io[&format!("loss_{name}")],
            1e-5,
            &format!("{name} cross-entropy of the reference logits"),
        );
    }

    // Cached tower outputs give the same logits.
    let cached = ObsBatch {
        images: None,
        image_tokens: Some(net.image_tokens(&io["images"])?),
        ..fixture_obs(&io)
    };
    assert_close(
        &net.logits(&cached)?,
        &io["logits"],
        1e-4,
        "logits from cached tokens",
    );
    Ok(())
}

#[test]
fn padding_does_not_change_the_value() -> Result<()> {
    // Positions are cumsum(valid) − 1, so a padded prompt is the same
    // observation: a prompt slot's content under mask 0 is ignored.
    let cfg = config();
    let vb = VarBuilder::from_tensors(load("value_model.safetensors"), DType::F32, &Device::Cpu);
    let net = VlmValueNet::from_vb(&vb, &cfg)?;
    let io = load("value_io.safetensors");
    let obs = fixture_obs(&io);
    let other = (io["tokens"].to_dtype(DType::F32)? + 7.0)?;
    let keep = io["token_mask"].to_dtype(DType::F32)?;
    let mixed = ((io["tokens"].to_dtype(DType::F32)? * &keep)? + (other * (1.0 - &keep)?)?)?
        .to_dtype(DType::I64)?;
    let changed = ObsBatch {
        tokens: mixed,
        ..fixture_obs(&io)
    };
    assert_close(
        &net.logits(&changed)?,
        &net.logits(&obs)?,
        1e-5,
        "padded slots",
    );
    Ok(())
}

fn fresh(trainable: Trainable) -> (VarMap, VlmValueNet) {
    fresh_with(trainable, false)
}

fn fresh_with(trainable: Trainable, freeze_embeddings: bool) -> (VarMap, VlmValueNet) {
    let cfg = VlmValueConfig {
        trainable,
        freeze_embeddings,
        ..config()
    };
    let varmap = VarMap::new();
    let net = VlmValueNet::new(&varmap, &cfg, 7, &Device::Cpu).unwrap();
    (varmap, net)
}

#[test]
fn gradients_reach_the_trainable_parts_only() -> Result<()> {
    let io = load("value_io.safetensors");
    let returns = io["returns"].to_vec1::<f64>()?;
    for trainable in [Trainable::All, Trainable::FreezeVision, Trainable::HeadOnly] {
        let (varmap, net) = fresh(trainable);
        let loss = net.loss(
            &fixture_obs(&io),
            &net.targets(&returns, TargetKind::OneHot)?,
        )?;
        let frozen = net.freeze_prefixes();
        let report = gradient_report(&varmap, &frozen, &loss).unwrap();
        assert!(report.is_ok(), "{trainable:?}:\n{report}");
        let n_frozen = report.frozen_ok.len();
        match trainable {
            Trainable::All => assert_eq!(n_frozen, 0),
            Trainable::FreezeVision => assert_eq!(n_frozen, 5 + 2 * 16),
            Trainable::HeadOnly => assert_eq!(report.trainable_ok.len(), 4),
        }
    }
    // Frozen token embeddings get no gradient; the rest of the LM does.
    let (varmap, net) = fresh_with(Trainable::FreezeVision, true);
    let loss = net.loss(
        &fixture_obs(&io),
        &net.targets(&returns, TargetKind::OneHot)?,
    )?;
    let frozen = net.freeze_prefixes();
    assert_eq!(frozen, ["vision", "lm.embed_tokens"]);
    let report = gradient_report(&varmap, &frozen, &loss).unwrap();
    assert!(report.is_ok(), "freeze_embeddings:\n{report}");
    assert_eq!(report.frozen_ok.len(), 5 + 2 * 16 + 1);
    Ok(())
}

/// A handful of episodes: 4 episodes of 5–8 frames, RECAP rewards with a
/// small failure penalty, normalised returns; each frame has its own random
/// images and a state encoding its episode and time.
fn episodes() -> (Vec<f64>, ObsBatch) {
    let lengths = [5usize, 6, 7, 8];
    let layout = EpisodeLayout::from_lengths(&lengths).unwrap();
    let success = [true, false, true, false];
    let rewards = recap_rewards(&layout, &success, 3.0).unwrap();
    let returns = normalised_returns(&rewards, &layout, &[0; 4], &ReturnConfig::default())
        .unwrap()
        .returns;
    let n = layout.n_frames();
    let dev = Device::Cpu;
    let cfg = config();
    // Deterministic "random" pixels in [-1, 1].
    let px = n * cfg.cameras * 3 * 16 * 16;
    let images = (Tensor::arange(0f32, px as f32, &dev).unwrap() * 0.61)
        .unwrap()
        .sin()
        .unwrap()
        .reshape((n, cfg.cameras, 3, 16, 16))
        .unwrap();
    let mut state = Vec::new();
    for (e, &len) in lengths.iter().enumerate() {
        for t in 0..len {
            state.extend([e as f32 / 3.0, t as f32 / len as f32, (t as f32).sin(), 1.0]);
        }
    }
    let tokens = Tensor::new(&[5i64, 9, 3, 0, 0], &dev)
        .unwrap()
        .unsqueeze(0)
        .unwrap()
        .broadcast_as((n, 5))
        .unwrap()
        .contiguous()
        .unwrap();
    let mask = Tensor::new(&[1i64, 1, 1, 0, 0], &dev)
        .unwrap()
        .unsqueeze(0)
        .unwrap()
        .broadcast_as((n, 5))
        .unwrap()
        .contiguous()
        .unwrap();
    let obs = ObsBatch {
        images: Some(images),
        image_tokens: None,
        state: Tensor::from_vec(state, (n, 4), &dev).unwrap(),
        tokens,
        token_mask: mask,
    };
    (returns, obs)
}

fn select(obs: &ObsBatch, idx: &[usize]) -> Result<ObsBatch> {
    let i = Tensor::from_vec(
        idx.iter().map(|&x| x as u32).collect::<Vec<_>>(),
        idx.len(),
        &Device::Cpu,
    )?;
    Ok(ObsBatch {
        images: Some(obs.images.as_ref().unwrap().index_select(&i, 0)?),
        image_tokens: None,
        state: obs.state.index_select(&i, 0)?,
        tokens: obs.tokens.index_select(&i, 0)?,
        token_mask: obs.token_mask.index_select(&i, 0)?,
    })
}

#[test]
fn value_net_fits_a_handful_of_episodes() -> Result<()> {
    let (returns, obs) = episodes();
    let n = returns.len();
    assert!(returns.iter().any(|&g| g < -0.5) && returns.iter().any(|&g| g > -0.2));
    let (varmap, net) = fresh(Trainable::All);
    let targets = net.targets(&returns, TargetKind::OneHot)?;
    let cfg = TrainConfig {
        steps: 300,
        batch_size: n,
        lr: 3e-3,
        warmup_steps: 20,
        weight_decay: 0.0,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(&varmap, cfg, &net.freeze_prefixes(), n).unwrap();
    let loss_fn = |batch: &[usize], _: &mut rand_chacha::ChaCha8Rng| {
        let i = Tensor::from_vec(
            batch.iter().map(|&x| x as u32).collect::<Vec<_>>(),
            batch.len(),
            &Device::Cpu,
        )?;
        net.loss(&select(&obs, batch)?, &targets.index_select(&i, 0)?)
    };
    trainer.run(300, loss_fn, &mut |_| {}).unwrap();
    let losses = trainer.losses();
    let v = net.expected_values(&obs)?;
    let worst = v
        .iter()
        .zip(&returns)
        .map(|(&p, &g)| (f64::from(p) - g).abs())
        .fold(0f64, f64::max);
    eprintln!(
        "overfit: worst |V − G| = {worst:.4} over {n} frames, loss {:.3} → {:.3}",
        losses[0],
        losses[losses.len() - 1]
    );
    assert!(
        worst <= 0.02,
        "worst |V − G| = {worst:.4} (loss {:.3} → {:.3})",
        losses[0],
        losses[losses.len() - 1]
    );
    Ok(())
}

#[test]
fn bad_input_is_refused_with_a_clear_error() {
    let (_, net) = fresh(Trainable::All);
    let io = load("value_io.safetensors");
    let obs = fixture_obs(&io);
    let err = |o: ObsBatch| net.logits(&o).expect_err("an error").to_string();
    let e = err(ObsBatch {
        images: Some(io["images"].narrow(1, 0, 1).unwrap()),
        ..fixture_obs(&io)
    });
    assert!(e.contains("cameras"), "{e}");
    let e = err(ObsBatch {
        state: io["state"].narrow(1, 0, 3).unwrap(),
        ..fixture_obs(&io)
    });
    assert!(e.contains("state"), "{e}");
    let e = err(ObsBatch {
        images: None,
        ..fixture_obs(&io)
    });
    assert!(e.contains("images"), "{e}");
    drop(obs);

    // A checkpoint without the head names the missing tensor.
    let mut t = load("value_model.safetensors");
    t.remove("head.fc2.bias");
    let vb = VarBuilder::from_tensors(t, DType::F32, &Device::Cpu);
    let e = VlmValueNet::from_vb(&vb, &config())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("head.fc2.bias"), "{e}");
    let bad: Result<VlmValueConfig> =
        serde_json::from_str(r#"{"cameras": 2, "camras": 3}"#).map_err(candle_core::Error::wrap);
    assert!(bad.unwrap_err().to_string().contains("camras"));
}

#[test]
fn pretrained_weights_are_assigned_by_prefix() -> Result<()> {
    let (varmap, net) = fresh(Trainable::All);
    let io = load("value_io.safetensors");
    let before = net.logits(&fixture_obs(&io))?;
    let text = load("text_model.safetensors");
    // The fixture's Gemma3 has the value net's text config.
    let n = assign_pretrained(&varmap, "lm", &text)?;
    assert_eq!(n, text.len());
    let after = net.logits(&fixture_obs(&io))?;
    let d = (after - before)?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(d > 0.0, "assigning changed nothing");
    let got = varmap.data().lock().unwrap()["lm.norm.weight"]
        .as_tensor()
        .clone();
    assert_close(&got, &text["norm.weight"], 0.0, "lm.norm.weight");

    let mut partial = text.clone();
    partial.remove("layers.1.mlp.up_proj.weight");
    let e = assign_pretrained(&varmap, "lm", &partial)
        .unwrap_err()
        .to_string();
    assert!(e.contains("layers.1.mlp.up_proj.weight"), "{e}");
    let mut wrong = text;
    wrong.insert(
        "norm.weight".into(),
        Tensor::zeros(31, DType::F32, &Device::Cpu)?,
    );
    let e = assign_pretrained(&varmap, "lm", &wrong)
        .unwrap_err()
        .to_string();
    assert!(e.contains("lm.norm.weight"), "{e}");
    Ok(())
}

#[test]
fn the_siglip_tower_matches_transformers() -> Result<()> {
    // The tower of the value net on its own (HF config.json → VitConfig).
    let text = std::fs::read_to_string(fixture("vision_config.json")).unwrap();
    let cfg: distal_nn::vit::VitConfig = serde_json::from_str(&text).unwrap();
    let vb = VarBuilder::from_tensors(load("vision_model.safetensors"), DType::F32, &Device::Cpu);
    let tower = distal_nn::vit::Vit::new(&vb.pp("vision_model"), &cfg)?;
    let io = load("vision_io.safetensors");
    let h = tower.forward(&io["pixel_values"])?;
    assert_close(
        &h,
        &io["last_hidden_state"],
        1e-4,
        "SigLIP last_hidden_state",
    );
    Ok(())
}

/// `--dtype bf16` (issue 19): the net computes in bf16 over its f32
/// parameters (mixed precision), with f32 norms, softmax and head. Its
/// logits follow the f32 net's to bf16's precision, and every parameter
/// still gets an f32 gradient through the casts.
#[test]
fn bf16_mixed_precision_follows_f32_and_trains_f32_parameters() -> Result<()> {
    let cfg = config();
    let vb = VarBuilder::from_tensors(load("value_model.safetensors"), DType::F32, &Device::Cpu);
    let f32_net = VlmValueNet::from_vb(&vb, &cfg)?;
    let bf16_net = VlmValueNet::from_vb(&vb, &cfg)?.with_dtype(DType::BF16);
    assert_eq!(bf16_net.dtype(), DType::BF16);
    let io = load("value_io.safetensors");
    let obs = fixture_obs(&io);
    let want = f32_net.logits(&obs)?;
    let got = bf16_net.logits(&obs)?;
    assert_eq!(got.dtype(), DType::F32, "the head's logits are f32");
    let rel = |a: &Tensor, b: &Tensor| -> Result<f32> {
        let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        Ok(d / b.abs()?.max_all()?.to_scalar::<f32>()?)
    };
    let r = rel(&got, &want)?;
    eprintln!("value logits, bf16 against f32: relative error {r:.2e}");
    assert!(
        r < 3e-2 && r > 1e-6,
        "bf16 logits off by {r:e} (or not bf16 at all)"
    );
    let e32 = f32_net.expected_values(&obs)?;
    let e16 = bf16_net.expected_values(&obs)?;
    for (a, b) in e16.iter().zip(&e32) {
        assert!((a - b).abs() < 1e-2, "expected values {a} against {b}");
    }

    let (varmap, net) = fresh(Trainable::All);
    let net = net.with_dtype(DType::BF16);
    let returns = io["returns"].to_vec1::<f64>()?;
    let loss = net.loss(&obs, &net.targets(&returns, TargetKind::OneHot)?)?;
    assert_eq!(loss.dtype(), DType::F32);
    let report = gradient_report(&varmap, &[], &loss).unwrap();
    assert!(report.is_ok(), "bf16 compute:\n{report}");
    for (name, var) in varmap.data().lock().unwrap().iter() {
        assert_eq!(var.dtype(), DType::F32, "{name} stays an f32 parameter");
    }
    Ok(())
}
