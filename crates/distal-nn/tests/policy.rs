//! The flow policy: gradients reach every trainable parameter (and none
//! reaches a frozen one), it can memorise a handful of chunks, CFG has the
//! right limits, and save → load gives identical outputs.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{Optimizer, VarMap};
use distal_nn::cnn::CnnConfig;
use distal_nn::flow::{SampleOpts, flow_inputs, sample_noise};
use distal_nn::mini_pi05::{BACKBONE_PREFIXES, EncoderKind, MiniPi05, PolicyConfig};
use distal_nn::obs::{ObsBatch, repeat_obs};
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer, prompt};
use distal_nn::vit::VitConfig;
use rand::SeedableRng;

fn tiny() -> PolicyConfig {
    PolicyConfig {
        encoder: EncoderKind::Vit,
        cnn: CnnConfig {
            image_size: 16,
            channels: [8, 8],
            keypoints: 4,
            token_width: 32,
            temperature: 1.0,
        },
        vision: VitConfig {
            image_size: 16,
            patch_size: 8,
            hidden_size: 32,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            intermediate_size: 64,
            ..VitConfig::default()
        },
        cameras: 2,
        width: 32,
        expert_width: 24,
        layers: 2,
        heads: 2,
        head_dim: 8,
        mlp: 64,
        expert_mlp: 48,
        vocab_size: 32,
        max_prompt_len: 7,
        state_dim: 2,
        action_dim: 3,
        action_horizon: 4,
        eps: 1e-6,
        aux_weight: 0.5,
        hidden_act: distal_nn::nn::Activation::QuickGelu,
        perception_dim: 0,
        perception_weight: 1.0,
    }
}

fn batch(
    cfg: &PolicyConfig,
    tok: &WordTokenizer,
    prompts: &[String],
    seed: u64,
) -> Result<ObsBatch> {
    let dev = Device::Cpu;
    let b = prompts.len();
    let s = cfg.image_size();
    let images = Tensor::rand(-1f32, 1.0, (b, cfg.cameras, 3, s, s), &dev)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let state = sample_noise(&mut rng, b, 1, cfg.state_dim, &dev)?.reshape((b, cfg.state_dim))?;
    let (mut ids, mut mask) = (Vec::new(), Vec::new());
    for p in prompts {
        let (i, m) = tok.encode(p).unwrap();
        ids.extend(i);
        mask.extend(m);
    }
    Ok(ObsBatch {
        images: Some(images),
        image_tokens: None,
        state,
        tokens: Tensor::from_vec(ids, (b, cfg.max_prompt_len), &dev)?,
        token_mask: Tensor::from_vec(mask, (b, cfg.max_prompt_len), &dev)?,
    })
}

fn tokenizer() -> WordTokenizer {
    WordTokenizer::build(["push the red block", "pick the cube"], 7)
}

fn grads_by_name(vm: &VarMap, loss: &Tensor) -> Result<Vec<(String, Option<f32>)>> {
    let g = loss.backward()?;
    let data = vm.data().lock().unwrap();
    let mut out: Vec<(String, Option<f32>)> = data
        .iter()
        .map(|(name, var): (&String, &Var)| {
            let n = g.get(var.as_tensor()).map(|t| {
                t.abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            });
            (name.clone(), n)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Target chunks, flow noise and times for `b` observations.
fn chunk_inputs(
    cfg: &PolicyConfig,
    b: usize,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let actions = sample_noise(rng, b, h, a, &Device::Cpu)?;
    let (noise, t) = flow_inputs(rng, b, h, a, &Device::Cpu)?;
    Ok((actions, noise, t))
}

/// One optimiser step on `obs` (so that the zero-initialised adaRMS
/// modulations and gates are live).
fn warm_up(
    policy: &MiniPi05,
    vm: &VarMap,
    cfg: &PolicyConfig,
    obs: &ObsBatch,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<()> {
    let (actions, noise, t) = chunk_inputs(cfg, obs.state.dim(0)?, rng)?;
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-2)?;
    opt.backward_step(&policy.loss(obs, &actions, &noise, &t)?)
}

/// `cond` with the bare instructions `tasks` as its prompts: the
/// unconditional branch of CFG.
fn unconditional(
    cond: &ObsBatch,
    tasks: &[&str],
    tok: &WordTokenizer,
    cfg: &PolicyConfig,
) -> Result<ObsBatch> {
    let prompts: Vec<String> = tasks.iter().map(|t| prompt(t, None)).collect();
    let (mut ids, mut mask) = (Vec::new(), Vec::new());
    for p in &prompts {
        let (i, m) = tok.encode(p).unwrap();
        ids.extend(i);
        mask.extend(m);
    }
    let b = tasks.len();
    let mut u = cond.clone();
    u.tokens = Tensor::from_vec(ids, (b, cfg.max_prompt_len), &Device::Cpu)?;
    u.token_mask = Tensor::from_vec(mask, (b, cfg.max_prompt_len), &Device::Cpu)?;
    Ok(u)
}

#[test]
fn every_parameter_gets_a_gradient() -> Result<()> {
    every_parameter_gets_a_gradient_with(EncoderKind::Vit)?;
    every_parameter_gets_a_gradient_with(EncoderKind::Cnn)
}

fn every_parameter_gets_a_gradient_with(encoder: EncoderKind) -> Result<()> {
    let cfg = PolicyConfig {
        encoder,
        perception_dim: 5,
        ..tiny()
    };
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let tok = tokenizer();
    let obs = batch(
        &cfg,
        &tok,
        &[
            "push the red block".into(),
            prompt("pick the cube", Some(AdvantageLabel::Positive)),
        ],
        1,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let (actions, noise, t) = chunk_inputs(&cfg, 2, &mut rng)?;
    // The adaRMS modulations start at zero, so their own gradient is
    // non-zero but everything behind a zero gate gets none on step 0: take
    // one optimizer step first, as training does.
    let targets = Tensor::rand(-1f32, 1.0, (2, 5), &Device::Cpu)?;
    let loss = || policy.loss_with_perception(&obs, &actions, &noise, &t, Some(&targets));
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-2)?;
    opt.backward_step(&loss()?)?;
    let report = grads_by_name(&vm, &loss()?)?;
    assert!(
        report
            .iter()
            .any(|(n, g)| n.starts_with("perception_head") && g.is_some_and(|g| g > 0.0)),
        "the perception head trains"
    );
    let dead: Vec<_> = report
        .iter()
        .filter(|(_, g)| g.is_none_or(|g| g == 0.0))
        .map(|(n, _)| n.clone())
        .collect();
    // Embedding rows of words the batch does not use get no gradient; the
    // table as a whole must.
    assert!(dead.is_empty(), "parameters without gradient: {dead:?}");
    assert!(report.len() > 20, "{} parameters", report.len());
    Ok(())
}

#[test]
fn frozen_backbone_gets_no_gradient() -> Result<()> {
    frozen_backbone_gets_no_gradient_with(EncoderKind::Vit)?;
    frozen_backbone_gets_no_gradient_with(EncoderKind::Cnn)
}

fn frozen_backbone_gets_no_gradient_with(encoder: EncoderKind) -> Result<()> {
    let cfg = PolicyConfig {
        encoder,
        perception_dim: 5,
        ..tiny()
    };
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let tok = tokenizer();
    let obs = batch(
        &cfg,
        &tok,
        &["push the red block".into(), "pick the cube".into()],
        3,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let (actions, noise, t) = chunk_inputs(&cfg, 2, &mut rng)?;
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-2)?;
    opt.backward_step(&policy.loss(&obs, &actions, &noise, &t)?)?;
    let cache = policy.prefix(&obs)?.detach();
    let report = grads_by_name(&vm, &policy.loss_with_cache(&cache, &actions, &noise, &t)?)?;
    for (name, g) in report {
        let frozen = BACKBONE_PREFIXES.iter().any(|p| name.starts_with(p));
        if frozen {
            assert!(g.is_none(), "frozen {name} got a gradient");
        } else {
            assert!(
                g.is_some_and(|g| g > 0.0),
                "trainable {name} got no gradient"
            );
        }
    }
    Ok(())
}

#[test]
fn memorises_a_handful_of_chunks() -> Result<()> {
    let cfg = tiny();
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let tok = tokenizer();
    let prompts: Vec<String> = vec![
        "push the red block".into(),
        "pick the cube".into(),
        "push the cube".into(),
        "pick the red block".into(),
    ];
    let obs = batch(&cfg, &tok, &prompts, 5)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
    let actions = sample_noise(
        &mut rng,
        4,
        cfg.action_horizon,
        cfg.action_dim,
        &Device::Cpu,
    )?;
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    for _ in 0..600 {
        // Repeat the 4 chunks 8 times with different noise and times.
        let reps = 8;
        let obs_r = repeat_obs(&obs, reps)?;
        let act_r = Tensor::cat(&vec![&actions; reps], 0)?;
        let (noise, t) = flow_inputs(
            &mut rng,
            4 * reps,
            cfg.action_horizon,
            cfg.action_dim,
            &Device::Cpu,
        )?;
        opt.backward_step(&policy.loss(&obs_r, &act_r, &noise, &t)?)?;
    }
    let noise = sample_noise(
        &mut rng,
        4,
        cfg.action_horizon,
        cfg.action_dim,
        &Device::Cpu,
    )?;
    let sampled = policy.sample(&obs, &noise, &SampleOpts::conditional(10))?;
    let mse = (sampled - &actions)?
        .sqr()?
        .mean_all()?
        .to_scalar::<f32>()?;
    let var = actions.sqr()?.mean_all()?.to_scalar::<f32>()?;
    assert!(
        mse < 0.05 * var,
        "sampled chunks MSE {mse} vs action variance {var}"
    );
    Ok(())
}

#[test]
fn cfg_limits_are_exact() -> Result<()> {
    let cfg = tiny();
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let tok = tokenizer();
    let task = "push the red block";
    let cond = batch(
        &cfg,
        &tok,
        &[prompt(task, Some(AdvantageLabel::Positive))],
        7,
    )?;
    let uncond = unconditional(&cond, &[task], &tok, &cfg)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
    warm_up(&policy, &vm, &cfg, &cond, &mut rng)?;

    let noise = sample_noise(
        &mut rng,
        1,
        cfg.action_horizon,
        cfg.action_dim,
        &Device::Cpu,
    )?;
    let c = policy
        .sample(&cond, &noise, &SampleOpts::conditional(10))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let u = policy
        .sample(&uncond, &noise, &SampleOpts::conditional(10))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let guided = |w| SampleOpts {
        uncond: Some(&uncond),
        guidance: w,
        ..SampleOpts::conditional(10)
    };
    let w1 = policy
        .sample(&cond, &noise, &guided(1.0))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let w0 = policy
        .sample(&cond, &noise, &guided(0.0))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let w2 = policy
        .sample(&cond, &noise, &guided(2.0))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    assert_eq!(w1, c, "w = 1 is the conditional sample");
    // w = 0 runs the batched two-branch pass: equal up to batching round-off.
    let close = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .all(|(a, b)| (a - b).abs() <= 1e-5 * (1.0 + b.abs()))
    };
    assert!(
        close(&w0, &u),
        "w = 0 is the unconditional sample: {w0:?} vs {u:?}"
    );
    assert!(
        c != u && !close(&w2, &c),
        "the label changes the sample and guidance changes it further"
    );
    Ok(())
}

#[test]
fn repeated_sampling_equals_sampling_repeated_observations() -> Result<()> {
    let cfg = tiny();
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let tok = tokenizer();
    let tasks = ["push the red block", "pick the cube"];
    let cond_prompts: Vec<String> = tasks
        .iter()
        .map(|t| prompt(t, Some(AdvantageLabel::Positive)))
        .collect();
    let cond = batch(&cfg, &tok, &cond_prompts, 11)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    warm_up(&policy, &vm, &cfg, &cond, &mut rng)?;
    let uncond = unconditional(&cond, &tasks, &tok, &cfg)?;
    let times = 3;
    let noise = sample_noise(
        &mut rng,
        2 * times,
        cfg.action_horizon,
        cfg.action_dim,
        &Device::Cpu,
    )?;
    for (w, u) in [(1.0, None), (2.0, Some(&uncond))] {
        let opts = SampleOpts {
            uncond: u,
            guidance: w,
            steps: 5,
            times,
        };
        let once = policy
            .sample(&cond, &noise, &opts)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let ur = u.map(|u| repeat_obs(u, times)).transpose()?;
        let each = policy
            .sample(
                &repeat_obs(&cond, times)?,
                &noise,
                &SampleOpts {
                    times: 1,
                    ..opts.with_uncond(ur.as_ref())
                },
            )?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(once.len(), each.len());
        for (x, y) in once.iter().zip(&each) {
            assert!(
                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                "w = {w}: {x} vs {y}"
            );
        }
        // The samples of one observation differ (different noise).
        let row = cfg.action_horizon * cfg.action_dim;
        assert_ne!(once[..row], once[2 * row..3 * row]);
    }
    Ok(())
}

#[test]
fn flow_samples_loss_equals_the_loss_of_repeated_observations() -> Result<()> {
    let cfg = tiny();
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let tok = tokenizer();
    let obs = batch(
        &cfg,
        &tok,
        &["push the red block".into(), "pick the cube".into()],
        13,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(14);
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let (actions, noise1, t1) = chunk_inputs(&cfg, 2, &mut rng)?;
    let one = policy.loss_flow_samples(&obs, &actions, &noise1, &t1, None, 1)?;
    let plain = policy.loss(&obs, &actions, &noise1, &t1)?;
    assert_eq!(one.to_scalar::<f32>()?, plain.to_scalar::<f32>()?);
    let k = 3;
    let (noise, t) = flow_inputs(&mut rng, k * 2, h, a, &Device::Cpu)?;
    let many = policy
        .loss_flow_samples(&obs, &actions, &noise, &t, None, k)?
        .to_scalar::<f32>()?;
    // The same draws on the observations and actions repeated k times (the
    // auxiliary term is a mean, unchanged by repetition).
    let reps = Tensor::cat(&vec![&actions; k], 0)?;
    let each = policy
        .loss(&repeat_obs(&obs, k)?, &reps, &noise, &t)?
        .to_scalar::<f32>()?;
    assert!((many - each).abs() <= 1e-5 * each.abs(), "{many} vs {each}");
    // Every parameter still gets a gradient through the repeated cache
    // (after one step, so that the zero-initialised gates are open).
    let loss = || policy.loss_flow_samples(&obs, &actions, &noise, &t, None, k);
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-2)?;
    opt.backward_step(&loss()?)?;
    let grads = grads_by_name(&vm, &loss()?)?;
    let dead: Vec<&String> = grads
        .iter()
        .filter(|(_, g)| !g.is_some_and(|g| g > 0.0))
        .map(|(n, _)| n)
        .collect();
    assert!(dead.is_empty(), "no gradient: {dead:?}");
    Ok(())
}

#[test]
fn save_load_gives_identical_outputs() -> Result<()> {
    let cfg = tiny();
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &Device::Cpu)?;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    vm.save(&path)?;
    let mut vm2 = VarMap::new();
    let policy2 = MiniPi05::new(&vm2, &cfg, 1, &Device::Cpu)?;
    vm2.load(&path)?;
    let tok = tokenizer();
    let obs = batch(&cfg, &tok, &["pick the cube".into()], 9)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10);
    let noise = sample_noise(
        &mut rng,
        1,
        cfg.action_horizon,
        cfg.action_dim,
        &Device::Cpu,
    )?;
    let a = policy
        .sample(&obs, &noise, &SampleOpts::conditional(10))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let b = policy2
        .sample(&obs, &noise, &SampleOpts::conditional(10))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    assert_eq!(a, b);
    assert_eq!(
        policy
            .encoder_features(obs.images.as_ref().unwrap())?
            .dims(),
        &[1, 32]
    );
    assert_eq!(policy.post_lm_features(&obs)?.dims(), &[1, 32]);
    let _ = DType::F32;
    Ok(())
}

#[test]
fn initialisation_is_seeded() -> Result<()> {
    let cfg = tiny();
    let params = |seed: u64| -> Result<Vec<(String, Vec<f32>)>> {
        let vm = VarMap::new();
        MiniPi05::new(&vm, &cfg, seed, &Device::Cpu)?;
        let data = vm.data().lock().unwrap();
        let mut v: Vec<(String, Vec<f32>)> = data
            .iter()
            .map(|(k, var)| {
                (
                    k.clone(),
                    var.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                )
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(v)
    };
    assert_eq!(params(3)?, params(3)?);
    assert_ne!(params(3)?, params(4)?);
    Ok(())
}
