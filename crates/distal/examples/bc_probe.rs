//! Probe: demos → BC → success per task. `cargo run --release -p distal --example bc_probe -- DEMOS STEPS EVAL`
use distal::pipeline::{frames::FrameStore, policy_train::*, rollout::*};
use distal_nn::policy::{MiniPi05, PolicyConfig};
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::TrainConfig;
use distal_sim::{Env, TaskKind, Variant, record};

fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> anyhow::Result<()> {
    // candle 0.11's matmul sizes its thread pool from RAYON_NUM_THREADS (or
    // the physical cores, re-reading /proc/cpuinfo on every call), not from
    // CANDLE_NUM_THREADS: make them agree before any pool starts.
    if let (Ok(n), Err(_)) = (
        std::env::var("CANDLE_NUM_THREADS"),
        std::env::var("RAYON_NUM_THREADS"),
    ) {
        // SAFETY: no other thread runs yet.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n) };
    }
    let args: Vec<String> = std::env::args().skip(1).collect();
    let a: Vec<usize> = args[..5].iter().map(|s| s.parse().unwrap()).collect();
    let (demos, steps, eval, cams, batch) = (a[0], a[1], a[2], a[3], a[4]);
    let lr: f64 = args[5].parse().unwrap();
    let tasks: Vec<TaskKind> = if args.len() > 6 {
        args[6..].iter().map(|s| s.parse().unwrap()).collect()
    } else {
        TaskKind::ALL.to_vec()
    };
    let dir = tempfile::tempdir()?;
    let root = dir.path().join("demos");
    let size: u32 = std::env::var("SIZE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let cfg = record::recording_config(size, size);
    let mut w = distal_data::DatasetWriter::create(
        &root,
        record::FPS,
        Some("sim"),
        record::features(&cfg),
    )?;
    let t0 = std::time::Instant::now();
    for &t in &tasks {
        let mut kept = 0;
        let mut seed = 0;
        while kept < demos {
            let mut env = Env::new(Variant::clean(t), 1000 + seed, cfg);
            seed += 1;
            let (_, ok) =
                record::record_episode(&mut w, &mut env, |_, e| e.expert_action(), |s| s.success)?;
            if ok {
                kept += 1;
            }
        }
    }
    w.finish()?;
    let store = FrameStore::load(&distal_data::Dataset::open(&root)?)?;
    println!(
        "demos: {} frames in {:.1}s",
        store.len(),
        t0.elapsed().as_secs_f64()
    );
    let tok = WordTokenizer::build(
        store.episodes.iter().map(|e| e.instruction.as_str()),
        env_or("PROMPT_LEN", 16),
    );
    let enc = if std::env::var("ENC").as_deref() == Ok("vit") {
        distal_nn::policy::EncoderKind::Vit
    } else {
        distal_nn::policy::EncoderKind::Cnn
    };
    let patch: usize = std::env::var("PATCH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(16);
    let mut pcfg = PolicyConfig {
        vocab_size: tok.len(),
        max_prompt_len: tok.max_len,
        cameras: cams,
        encoder: enc,
        ..PolicyConfig::default()
    };
    pcfg.aux_weight = env_or("AUX", pcfg.aux_weight);
    pcfg.vision.patch_size = patch;
    pcfg.vision.sincos_init = env_or("SINCOS", 0) == 1;
    pcfg.vision.image_size = size as usize;
    pcfg.cnn.image_size = size as usize;
    let tcfg = PolicyTrainConfig {
        train: TrainConfig {
            steps,
            batch_size: batch,
            lr,
            warmup_steps: env_or("WARMUP", steps / 20),
            weight_decay: env_or("WD", TrainConfig::default().weight_decay),
            min_lr_ratio: env_or("MINLR", TrainConfig::default().min_lr_ratio),
            ema_decay: std::env::var("EMA").ok().and_then(|v| v.parse().ok()),
            ..TrainConfig::default()
        },
        expert_only: false,
    };
    let limit: usize = std::env::var("FRAMES_LIMIT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(usize::MAX);
    let frames: Vec<usize> = (0..store.len().min(limit)).collect();
    let t0 = std::time::Instant::now();
    let (vm, losses) = train_policy(
        &store,
        &frames,
        &tok,
        &pcfg,
        &tcfg,
        None,
        &Conditioning::None,
        None,
        &mut |s| {
            if s.step % 50 == 0 {
                eprintln!(
                    "step {} loss {:.4} gnorm {:.3} lr {:.5} ({:.0} ms/step)",
                    s.step,
                    s.loss,
                    s.grad_norm,
                    s.lr,
                    s.seconds * 1000.0
                );
            }
        },
    )?;
    println!(
        "BC {} steps in {:.1}s, final loss {:.4}",
        steps,
        t0.elapsed().as_secs_f64(),
        losses.iter().rev().take(20).sum::<f64>() / 20.0
    );
    let policy = MiniPi05::new(&vm, &pcfg, 0, &candle_core::Device::Cpu)?;
    // Open-loop check on training frames.
    {
        let dev = candle_core::Device::Cpu;
        let n_eval = store.len().min(limit);
        let idx: Vec<usize> = (0..n_eval)
            .step_by((n_eval / 128).max(1))
            .take(128)
            .collect();
        let ep = store.layout.episode_of_frames();
        let prompts: Vec<String> = idx
            .iter()
            .map(|&f| store.episodes[ep[f]].instruction.clone())
            .collect();
        let obs = frame_batch(&store, &idx, cams, &prompts, &tok, None)?;
        let target = store.chunk_tensor(&idx, 8, &dev)?;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
        let noise = distal_nn::policy::sample_noise(&mut rng, idx.len(), 8, 8, &dev)?;
        let pred = policy.sample(&obs, None, 1.0, &noise, 10)?;
        let mse = (pred.clone() - &target)?
            .sqr()?
            .mean_all()?
            .to_scalar::<f32>()?;
        let base = target.sqr()?.mean_all()?.to_scalar::<f32>()?;
        let p0 = pred.narrow(1, 0, 1)?.flatten_all()?.to_vec1::<f32>()?;
        let t0 = target.narrow(1, 0, 1)?.flatten_all()?.to_vec1::<f32>()?;
        println!("open-loop chunk MSE {mse:.4} vs E[a^2] {base:.4}");
        let pd = pred.narrow(2, 0, 2)?;
        let td = target.narrow(2, 0, 2)?;
        let m2 = (pd.clone() - &td)?.sqr()?.mean_all()?.to_scalar::<f32>()?;
        let mean = td.mean_keepdim(0)?.mean_keepdim(1)?;
        let var = td
            .broadcast_sub(&mean)?
            .sqr()?
            .mean_all()?
            .to_scalar::<f32>()?;
        let m2_first = (pd.narrow(1, 0, 1)? - td.narrow(1, 0, 1)?)?
            .sqr()?
            .mean_all()?
            .to_scalar::<f32>()?;
        println!("left dx,dy: MSE {m2:.4} (first step {m2_first:.4}) vs variance {var:.4}");
        let r = policy.regress(&obs)?.narrow(2, 0, 2)?;
        let mr = (r - &td)?.sqr()?.mean_all()?.to_scalar::<f32>()?;
        println!("aux regression left dx,dy MSE {mr:.4}");
        println!("first pred {:?}\nfirst true {:?}", &p0[..8], &t0[..8]);
    }
    // Consistency check: the live observations of training episode 0,
    // replayed with the expert, against the stored frames the policy trained on.
    {
        let dev = candle_core::Device::Cpu;
        let mut env = Env::new(Variant::clean(tasks[0]), 1000, cfg);
        let instr = env.instruction().to_string();
        let (mut di, mut ds) = (0f32, 0f32);
        for k in 0..10.min(store.len()) {
            let o = env.observe();
            let live = obs_batch(&[&o], cams, std::slice::from_ref(&instr), &tok, &dev)?;
            let img = store.images_tensor(&[k], cams, &dev)?;
            let st = store.state_tensor(&[k], &dev)?;
            let li = live.images.as_ref().expect("images");
            di = di.max((li - &img)?.abs()?.max_all()?.to_scalar::<f32>()?);
            ds = ds.max((&live.state - &st)?.abs()?.max_all()?.to_scalar::<f32>()?);
            let act = env.expert_action();
            env.step(&act);
        }
        println!("live vs stored (10 frames): max |image diff| {di:.4}, max |state diff| {ds:.4}");
    }
    let t0 = std::time::Instant::now();
    let mut eps = Vec::new();
    for &t in &tasks {
        for s in 0..eval as u64 {
            eps.push((Variant::clean(t), env_or("EVAL_SEED", 50_000u64) + s));
        }
    }
    let res = run_episodes(
        &policy,
        &tok,
        &eps,
        cfg,
        &RolloutConfig::default(),
        false,
        |_| Ok(()),
        &|_| {},
    )?;
    println!("config: {}", serde_json::to_string(&pcfg)?);
    println!("train: {}", serde_json::to_string(&tcfg)?);
    println!(
        "eval {} episodes in {:.1}s",
        res.len(),
        t0.elapsed().as_secs_f64()
    );
    for &t in &tasks {
        let ok = res
            .iter()
            .filter(|r| r.task_kind == t.name() && r.success)
            .count();
        println!("  {:<12} {ok}/{eval}", t.name());
    }
    Ok(())
}
