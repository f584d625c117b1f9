//! The value net: gradients reach every parameter, its cross-entropy and
//! expected value agree with `distal-core`'s f64 reference, it fits the
//! returns of a handful of episodes, and bad input is an error, not a panic.

use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{Optimizer, VarMap};
use distal_core::bins::{TargetKind, ValueBins};
use distal_core::episodes::EpisodeLayout;
use distal_core::returns::{ReturnConfig, normalised_returns};
use distal_core::reward::recap_rewards;
use distal_nn::mini_pi05::PolicyConfig;
use distal_nn::obs::ObsBatch;
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer, prompt};
use distal_nn::traits::ValueModel;
use distal_nn::value::{ValueConfig, ValueNet};
use distal_nn::value_head::{cross_entropy, targets_tensor};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn small() -> ValueConfig {
    ValueConfig {
        image_dim: 16,
        image_tokens: 8,
        width: 32,
        layers: 2,
        heads: 4,
        mlp: 64,
        head_hidden: 32,
        vocab_size: 32,
        max_prompt_len: 6,
        state_dim: 3,
        ..ValueConfig::default()
    }
}

fn tokenizer() -> WordTokenizer {
    WordTokenizer::build(["push the red block", "pick the cube"], 6)
}

fn randn(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

/// A batch with random image tokens and states, and the given prompts.
fn batch(cfg: &ValueConfig, prompts: &[String], seed: u64) -> Result<ObsBatch> {
    let dev = Device::Cpu;
    let b = prompts.len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let tok = tokenizer();
    let (mut ids, mut mask) = (Vec::new(), Vec::new());
    for p in prompts {
        let (i, m) = tok.encode(p).unwrap();
        ids.extend(i);
        mask.extend(m);
    }
    Ok(ObsBatch {
        images: None,
        image_tokens: Some(Tensor::from_vec(
            randn(&mut rng, b * cfg.image_tokens * cfg.image_dim),
            (b, cfg.image_tokens, cfg.image_dim),
            &dev,
        )?),
        state: Tensor::from_vec(randn(&mut rng, b * cfg.state_dim), (b, cfg.state_dim), &dev)?,
        tokens: Tensor::from_vec(ids, (b, cfg.max_prompt_len), &dev)?,
        token_mask: Tensor::from_vec(mask, (b, cfg.max_prompt_len), &dev)?,
    })
}

fn to_f64(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
}

#[test]
fn every_parameter_gets_a_gradient() -> Result<()> {
    let cfg = small();
    let vm = VarMap::new();
    let net = ValueNet::new(&vm, &cfg, 0, &Device::Cpu)?;
    let prompts = vec![
        "push the red block".to_string(),
        prompt("pick the cube", Some(AdvantageLabel::Positive)),
        "pick the red cube".to_string(),
    ];
    let obs = batch(&cfg, &prompts, 1)?;
    let targets = net.targets(&[-0.9, -0.35, 0.0], TargetKind::TwoHot)?;
    // No layer of the value net starts at zero: the first backward pass
    // already reaches every parameter.
    let grads = net.loss(&obs, &targets)?.backward()?;
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut dead = Vec::new();
    for name in &names {
        let var: &Var = &data[*name];
        let g = grads
            .get(var.as_tensor())
            .map(|g| g.abs()?.max_all()?.to_scalar::<f32>())
            .transpose()?;
        if g.is_none_or(|g| g == 0.0 || !g.is_finite()) {
            dead.push((*name).clone());
        }
    }
    assert!(dead.is_empty(), "parameters without gradient: {dead:?}");
    // projector (2), embed, state_proj (2), positions, 2 blocks × 16, final
    // norm (2), head (4).
    assert_eq!(names.len(), 2 + 1 + 2 + 1 + 2 * 16 + 2 + 4, "{names:?}");
    for prefix in [
        "projector.",
        "trunk.embed_tokens.",
        "trunk.layers.1.self_attn.q_proj.",
        "trunk.norm.",
        "head.fc1.",
        "head.fc2.",
    ] {
        assert!(
            names.iter().any(|n| n.starts_with(prefix)),
            "no var under {prefix}: {names:?}"
        );
    }
    Ok(())
}

#[test]
fn cross_entropy_and_expected_values_match_distal_core() -> Result<()> {
    let cfg = small();
    let vm = VarMap::new();
    let net = ValueNet::new(&vm, &cfg, 0, &Device::Cpu)?;
    let bins = ValueBins::default();
    assert_eq!(net.num_bins(), 201);
    let prompts: Vec<String> = [
        "push the red block",
        "pick the cube",
        "push the cube",
        "pick",
    ]
    .map(String::from)
    .to_vec();
    let obs = batch(&cfg, &prompts, 2)?;
    let returns = [-1.0, -0.61803, -0.0042, 0.0];
    // The net's logits at init are small; also check sharp logits (×40).
    for scale in [1.0, 40.0] {
        let logits = (net.logits(&obs)? * scale)?;
        let l64 = to_f64(&logits)?;
        for kind in [TargetKind::OneHot, TargetKind::TwoHot, TargetKind::HlGauss] {
            let t = targets_tensor(&bins, &returns, kind, &Device::Cpu)?;
            let t64 = bins.targets(&returns, kind).unwrap();
            assert_eq!(to_f64(&t)?.len(), t64.len());
            let ours = f64::from(cross_entropy(&logits, &t)?.to_scalar::<f32>()?);
            let reference = bins.mean_cross_entropy(&l64, &t64).unwrap();
            let rel = (ours - reference).abs() / reference.abs();
            assert!(
                rel < 1e-5,
                "{kind:?} ×{scale}: CE {ours} vs distal-core {reference} (rel {rel:e})"
            );
        }
        let ev: Vec<f32> = net.expected_values_of(&logits)?.to_vec1()?;
        let reference = bins.expected_values(&l64).unwrap();
        for (e, r) in ev.iter().zip(&reference) {
            assert!(
                (f64::from(*e) - r).abs() < 1e-5,
                "×{scale}: expected value {e} vs distal-core {r}"
            );
        }
    }
    // The net's own loss and prediction are the same functions.
    let t = net.targets(&returns, TargetKind::HlGauss)?;
    let a = net.loss(&obs, &t)?.to_scalar::<f32>()?;
    let b = cross_entropy(&net.logits(&obs)?, &t)?.to_scalar::<f32>()?;
    assert_eq!(a, b);
    let ev = net.expected_values(&obs)?;
    let reference = bins.expected_values(&to_f64(&net.logits(&obs)?)?).unwrap();
    assert!(
        ev.iter()
            .zip(&reference)
            .all(|(e, r)| (f64::from(*e) - r).abs() < 1e-5)
    );
    Ok(())
}

/// 4 short episodes (two tasks, one success and one failure each) with
/// distinct synthetic image tokens, prompts and states; RECAP rewards with
/// `c_fail = 3`, returns normalised by the task's longest episode.
struct Episodes {
    obs: ObsBatch,
    returns: Vec<f64>,
}

fn episodes(cfg: &ValueConfig) -> Result<Episodes> {
    let dev = Device::Cpu;
    let lengths = [5usize, 7, 6, 8];
    let success = [true, false, false, true];
    let task = [0usize, 0, 1, 1];
    let layout = EpisodeLayout::from_lengths(&lengths).unwrap();
    let rewards = recap_rewards(&layout, &success, 3.0).unwrap();
    let returns = normalised_returns(&rewards, &layout, &task, &ReturnConfig::default())
        .unwrap()
        .returns;
    let tok = tokenizer();
    let texts = ["push the red block", "pick the cube"];
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let n = layout.n_frames();
    let per = cfg.image_tokens * cfg.image_dim;
    let (mut img, mut state) = (Vec::new(), Vec::new());
    let (mut ids, mut mask): (Vec<u32>, Vec<u8>) = (Vec::new(), Vec::new());
    for (e, len) in lengths.iter().enumerate() {
        // Each episode has its own scene; frames drift smoothly from it.
        let base = randn(&mut rng, per);
        let drift = randn(&mut rng, per);
        let (i, m) = tok.encode(texts[task[e]]).unwrap();
        for t in 0..*len {
            let p = t as f32 / *len as f32;
            img.extend(base.iter().zip(&drift).map(|(b, d)| b + p * d));
            state.extend([p, (3.0 * p).sin(), e as f32 / 4.0]);
            ids.extend(&i);
            mask.extend(&m);
        }
    }
    assert_eq!(cfg.state_dim, 3);
    Ok(Episodes {
        obs: ObsBatch {
            images: None,
            image_tokens: Some(Tensor::from_vec(
                img,
                (n, cfg.image_tokens, cfg.image_dim),
                &dev,
            )?),
            state: Tensor::from_vec(state, (n, 3), &dev)?,
            tokens: Tensor::from_vec(ids, (n, cfg.max_prompt_len), &dev)?,
            token_mask: Tensor::from_vec(mask, (n, cfg.max_prompt_len), &dev)?,
        },
        returns,
    })
}

#[test]
fn fits_the_returns_of_a_handful_of_episodes() -> Result<()> {
    let cfg = small();
    let vm = VarMap::new();
    let net = ValueNet::new(&vm, &cfg, 0, &Device::Cpu)?;
    let ep = episodes(&cfg)?;
    assert!(ep.returns.iter().all(|g| (-1.0..=0.0).contains(g)));
    let distinct = {
        let mut g = ep.returns.clone();
        g.sort_by(f64::total_cmp);
        g.dedup();
        g.len()
    };
    assert!(distinct >= 15, "returns should be varied: {:?}", ep.returns);
    // Two-hot targets: their expected value is the return itself.
    let targets = net.targets(&ep.returns, TargetKind::TwoHot)?;
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let start = Instant::now();
    let steps = 150;
    let mut last = f32::NAN;
    for _ in 0..steps {
        let loss = net.loss(&ep.obs, &targets)?;
        last = loss.to_scalar::<f32>()?;
        opt.backward_step(&loss)?;
    }
    let secs = start.elapsed().as_secs_f64();
    let ev = net.expected_values(&ep.obs)?;
    let err = ev
        .iter()
        .zip(&ep.returns)
        .map(|(v, g)| (f64::from(*v) - g).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "value fit: {} frames, {steps} full-batch steps in {secs:.2} s, final CE {last:.4}, max |V - G| = {err:.4}",
        ep.returns.len()
    );
    assert!(
        err < 0.02,
        "max |V - G| = {err}: {ev:?} vs {:?}",
        ep.returns
    );
    Ok(())
}

#[test]
fn bad_input_is_an_error_not_a_panic() -> Result<()> {
    let cfg = small();
    let vm = VarMap::new();
    let net = ValueNet::new(&vm, &cfg, 0, &Device::Cpu)?;
    let good = batch(&cfg, &["pick the cube".to_string(), "push".to_string()], 3)?;
    assert!(net.logits(&good).is_ok());
    let dev = Device::Cpu;

    let mut o = good.clone();
    o.image_tokens = Some(Tensor::zeros(
        (2, cfg.image_tokens + 1, cfg.image_dim),
        DType::F32,
        &dev,
    )?);
    assert!(
        net.logits(&o)
            .unwrap_err()
            .to_string()
            .contains("image tokens")
    );
    let mut o = good.clone();
    o.image_tokens = None;
    o.images = Some(Tensor::zeros((2, 3, 3, 16, 16), DType::F32, &dev)?);
    assert!(
        net.logits(&o)
            .unwrap_err()
            .to_string()
            .contains("cached image tokens")
    );
    let mut o = good.clone();
    o.state = Tensor::zeros((2, cfg.state_dim + 1), DType::F32, &dev)?;
    assert!(net.logits(&o).unwrap_err().to_string().contains("state"));
    let mut o = good.clone();
    o.tokens = Tensor::full(cfg.vocab_size as u32, (2, cfg.max_prompt_len), &dev)?;
    assert!(
        net.logits(&o)
            .unwrap_err()
            .to_string()
            .contains("vocabulary")
    );
    let mut o = good.clone();
    o.token_mask = Tensor::ones((1, cfg.max_prompt_len), DType::U8, &dev)?;
    assert!(net.logits(&o).is_err());

    let logits = net.logits(&good)?;
    assert!(cross_entropy(&logits, &Tensor::zeros((2, 200), DType::F32, &dev)?).is_err());
    assert!(
        net.targets(&[0.5], TargetKind::OneHot).is_err(),
        "returns outside [-1, 0]"
    );
    assert!(net.targets(&[f64::NAN], TargetKind::TwoHot).is_err());
    assert!(
        net.expected_values_of(&Tensor::zeros((2, 5), DType::F32, &dev)?)
            .is_err()
    );
    let bad = ValueConfig {
        width: 30,
        heads: 4,
        ..small()
    };
    assert!(
        ValueNet::new(&VarMap::new(), &bad, 0, &dev).is_err(),
        "width not a multiple of heads"
    );
    let bad = ValueConfig {
        num_bins: 1,
        ..small()
    };
    assert!(ValueNet::new(&VarMap::new(), &bad, 0, &dev).is_err());
    Ok(())
}

#[test]
fn pooled_features_and_config_serde() -> Result<()> {
    // Pooled (B, dim) features are one image token.
    let cfg = ValueConfig {
        image_tokens: 1,
        ..small()
    };
    let net = ValueNet::new(&VarMap::new(), &cfg, 0, &Device::Cpu)?;
    let mut obs = batch(&cfg, &["pick the cube".to_string()], 4)?;
    obs.image_tokens = Some(obs.image_tokens.unwrap().squeeze(1)?);
    assert_eq!(net.logits(&obs)?.dims(), &[1, 201]);

    let parsed: ValueConfig = serde_json::from_str(r#"{"width": 32, "num_bins": 51}"#).unwrap();
    assert_eq!(
        parsed,
        ValueConfig {
            width: 32,
            num_bins: 51,
            ..ValueConfig::default()
        }
    );
    let round: ValueConfig =
        serde_json::from_str(&serde_json::to_string(&small()).unwrap()).unwrap();
    assert_eq!(round, small());
    let from_policy = ValueConfig::for_policy(&PolicyConfig::default());
    assert_eq!(
        from_policy,
        ValueConfig::default(),
        "the default matches the default policy's inputs"
    );
    Ok(())
}

/// The net with its own tower: a 16-px, patch-8 ViT of width 16 over two
/// cameras (2 · 4 patches = 8 image tokens, as `small()`).
fn with_tower() -> ValueConfig {
    let vision = distal_nn::vit::VitConfig {
        hidden_size: 16,
        intermediate_size: 32,
        num_hidden_layers: 1,
        num_attention_heads: 2,
        image_size: 16,
        patch_size: 8,
        ..distal_nn::vit::VitConfig::default()
    };
    small().with_tower(vision, 2)
}

/// `batch` with raw images `(B, 2, 3, 16, 16)` instead of tokens.
fn image_batch(cfg: &ValueConfig, prompts: &[String], seed: u64) -> Result<ObsBatch> {
    let mut obs = batch(&small(), prompts, seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
    let b = prompts.len();
    let n = b * cfg.cameras * 3 * 16 * 16;
    let px: Vec<f32> = randn(&mut rng, n).into_iter().map(|x| x.tanh()).collect();
    obs.images = Some(Tensor::from_vec(
        px,
        (b, cfg.cameras, 3, 16, 16),
        &Device::Cpu,
    )?);
    obs.image_tokens = None;
    Ok(obs)
}

#[test]
fn its_own_tower_trains_with_it_and_reads_raw_images_only() -> Result<()> {
    let cfg = with_tower();
    assert_eq!((cfg.image_dim, cfg.image_tokens), (16, 8));
    let vm = VarMap::new();
    let net = ValueNet::new(&vm, &cfg, 0, &Device::Cpu)?;
    assert!(net.has_tower());
    let prompts = vec![
        "push the red block".to_string(),
        "pick the cube".to_string(),
    ];
    let obs = image_batch(&cfg, &prompts, 3)?;
    let targets = net.targets(&[-0.7, -0.1], TargetKind::OneHot)?;
    let grads = net.loss(&obs, &targets)?.backward()?;
    let data = vm.data().lock().unwrap();
    let tower: Vec<&String> = data.keys().filter(|k| k.starts_with("vision.")).collect();
    assert!(tower.len() > 10, "{tower:?}");
    let mut dead = Vec::new();
    for (name, var) in data.iter() {
        let g = grads
            .get(var.as_tensor())
            .map(|g| g.abs()?.max_all()?.to_scalar::<f32>())
            .transpose()?;
        if g.is_none_or(|g| g == 0.0 || !g.is_finite()) {
            dead.push(name.clone());
        }
    }
    assert!(dead.is_empty(), "parameters without gradient: {dead:?}");
    drop(data);
    // The prediction depends on the pixels.
    let v = net.expected_values(&obs)?;
    let other = net.expected_values(&image_batch(&cfg, &prompts, 4)?)?;
    assert_ne!(v, other);
    // Cached tokens are refused, saying what the net reads.
    let cached = batch(&small(), &prompts, 3)?;
    let e = net.expected_values(&cached).unwrap_err().to_string();
    assert!(
        e.contains("its own vision tower and reads raw images"),
        "{e}"
    );
    // A camera count other than the tower's is an error.
    let mut one = with_tower();
    one.cameras = 1;
    let e = ValueNet::new(&VarMap::new(), &one, 0, &Device::Cpu)
        .err()
        .expect("inconsistent sizes")
        .to_string();
    assert!(e.contains("with its own tower the image tokens are"), "{e}");
    // And the tokens-only net refuses raw images, as before.
    let plain = ValueNet::new(&VarMap::new(), &small(), 0, &Device::Cpu)?;
    let e = plain.expected_values(&obs).unwrap_err().to_string();
    assert!(e.contains("reads cached image tokens"), "{e}");
    Ok(())
}
