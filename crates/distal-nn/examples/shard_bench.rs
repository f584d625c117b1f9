//! Training-step time of the benchmark policy with the batch split into
//! gradient shards run side by side on the rayon pool, against the unsplit
//! step (the anchor), in one process on the same data, interleaved.
//!
//! `shard_bench [BATCH] [ITERS] [SHARDS] [CAMS]`. Run with
//! `RAYON_NUM_THREADS=1` (candle's kernels single-threaded, as the `distal`
//! binary runs them); the pool for the shards has `THREADS` (default: all
//! cores) threads.
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use distal_nn::flow::flow_inputs;
use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
use distal_nn::obs::ObsBatch;
use distal_nn::train::{TrainConfig, Trainer};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("a number"))
        .collect();
    let b = args.first().copied().unwrap_or(32);
    let iters = args.get(1).copied().unwrap_or(20);
    let shards = args.get(2).copied().unwrap_or(2);
    let cams = args.get(3).copied().unwrap_or(1);
    let threads = std::env::var("THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let size = 64;
    let mut cfg = PolicyConfig {
        cameras: cams,
        vocab_size: 32,
        ..PolicyConfig::default()
    };
    cfg.vision.patch_size = 16;
    cfg.vision.image_size = size;
    let dev = Device::Cpu;
    let n = 4 * b;
    let images = Tensor::rand(-1f32, 1.0, (n, cams, 3, size, size), &dev)?;
    let state = Tensor::rand(-1f32, 1.0, (n, 8), &dev)?;
    let actions = Tensor::rand(-1f32, 1.0, (n, 8, 8), &dev)?;
    let batch = |idx: &[usize]| -> candle_core::Result<(ObsBatch, Tensor)> {
        let ids = Tensor::from_vec(
            idx.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            idx.len(),
            &dev,
        )?;
        let k = idx.len();
        Ok((
            ObsBatch {
                images: Some(images.index_select(&ids, 0)?),
                image_tokens: None,
                state: state.index_select(&ids, 0)?,
                tokens: Tensor::zeros((k, cfg.max_prompt_len), DType::U32, &dev)?,
                token_mask: Tensor::ones((k, cfg.max_prompt_len), DType::U8, &dev)?,
            },
            actions.index_select(&ids, 0)?,
        ))
    };
    let make = |s: usize| -> Result<
        (VarMap, MiniPi05, Trainer),
        Box<dyn std::error::Error + Send + Sync>,
    > {
        let vm = VarMap::new();
        let policy = MiniPi05::new(&vm, &cfg, 0, &dev)?;
        let tc = TrainConfig {
            batch_size: b,
            shards: s,
            steps: iters + 1,
            warmup_steps: 0,
            ..TrainConfig::default()
        };
        let t = Trainer::new(&vm, tc, &[], n)?;
        Ok((vm, policy, t))
    };
    let (_va, pa, mut ta) = make(1)?;
    let (_vb, pb, mut tb) = make(shards)?;
    let (mut one, mut split) = (Vec::new(), Vec::new());
    pool.install(|| -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        for i in 0..iters + 1 {
            for (policy, trainer, out) in [(&pa, &mut ta, &mut one), (&pb, &mut tb, &mut split)] {
                let s = trainer.step(|idx, rng| {
                    let (obs, act) = batch(idx)?;
                    let (noise, t) = flow_inputs(rng, idx.len(), 8, 8, &dev)?;
                    policy.loss(&obs, &act, &noise, &t)
                })?;
                if i > 0 {
                    out.push(s.seconds * 1e3);
                }
            }
        }
        Ok(())
    })?;
    let (m1, m2) = (median(one), median(split));
    println!("| optimizer step, b={b}, {cams} camera(s), {threads} threads | ms |");
    println!("|---|---|");
    println!("| unsplit (anchor) | {m1:.1} |");
    println!("| {shards} shards in parallel | {m2:.1} |");
    println!("| speed-up | {:.2}× |", m1 / m2);
    Ok(())
}
