//! Training-step and sampling latency of the benchmark policy, with the
//! fused CPU kernels against candle's explicit compositions (the anchor), in
//! one process on the same data, interleaved.
//!
//! `step_bench [BATCH] [ITERS] [CAMS]` (env: ENC=vit|cnn, PATCH, SIZE).
//! Run with `RAYON_NUM_THREADS=1` (as the `distal` binary does).
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use distal_nn::flow::{SampleOpts, flow_inputs, sample_noise};
use distal_nn::mini_pi05::{EncoderKind, MiniPi05, PolicyConfig};
use distal_nn::obs::ObsBatch;
use rand::SeedableRng;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> candle_core::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("a number"))
        .collect();
    let b = args.first().copied().unwrap_or(32);
    let iters = args.get(1).copied().unwrap_or(20);
    let cams = args.get(2).copied().unwrap_or(1);
    let env = |k: &str, d: usize| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let size = env("SIZE", 64);
    let mut cfg = PolicyConfig {
        cameras: cams,
        vocab_size: 32,
        encoder: if std::env::var("ENC").as_deref() == Ok("cnn") {
            EncoderKind::Cnn
        } else {
            EncoderKind::Vit
        },
        ..PolicyConfig::default()
    };
    cfg.vision.patch_size = env("PATCH", 16);
    cfg.vision.image_size = size;
    cfg.cnn.image_size = size;
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let policy = MiniPi05::new(&vm, &cfg, 0, &dev)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let obs = |n: usize| -> candle_core::Result<ObsBatch> {
        Ok(ObsBatch {
            images: Some(Tensor::rand(-1f32, 1.0, (n, cams, 3, size, size), &dev)?),
            image_tokens: None,
            state: Tensor::rand(-1f32, 1.0, (n, 8), &dev)?,
            tokens: Tensor::zeros((n, cfg.max_prompt_len), DType::U32, &dev)?,
            token_mask: Tensor::ones((n, cfg.max_prompt_len), DType::U8, &dev)?,
        })
    };
    let train_obs = obs(b)?;
    let one = obs(1)?;
    let actions = Tensor::rand(-1f32, 1.0, (b, 8, 8), &dev)?;
    // [fused, anchor] × (train step, sample b=1, sample b=B) in ms.
    let mut t: [[Vec<f64>; 3]; 2] = Default::default();
    for i in 0..iters + 1 {
        for (m, fused) in [true, false].into_iter().enumerate() {
            distal_nn::fused::set_enabled(fused);
            let (noise, tt) = flow_inputs(&mut rng, b, 8, 8, &dev)?;
            let t0 = Instant::now();
            let loss = policy.loss(&train_obs, &actions, &noise, &tt)?;
            let _grads = loss.backward()?;
            let step = t0.elapsed().as_secs_f64() * 1e3;
            let n1 = sample_noise(&mut rng, 1, 8, 8, &dev)?;
            let t1 = Instant::now();
            policy.sample(&one, &n1, &SampleOpts::conditional(10))?;
            let s1 = t1.elapsed().as_secs_f64() * 1e3;
            let nb = sample_noise(&mut rng, b, 8, 8, &dev)?;
            let t2 = Instant::now();
            policy.sample(&train_obs, &nb, &SampleOpts::conditional(10))?;
            let sb = t2.elapsed().as_secs_f64() * 1e3;
            if i > 0 {
                t[m][0].push(step);
                t[m][1].push(s1);
                t[m][2].push(sb);
            }
        }
    }
    distal_nn::fused::set_enabled(true);
    let med: Vec<[f64; 3]> = t.into_iter().map(|m| m.map(median)).collect();
    println!(
        "| what (b={b}, {cams} camera(s), {size} px) | fused ms | candle compositions ms | speed-up |"
    );
    println!("|---|---|---|---|");
    for (k, name) in [
        "train step (forward + backward)".to_string(),
        "sample 1 chunk, 10 Euler steps".to_string(),
        format!("sample {b} chunks, 10 Euler steps"),
    ]
    .iter()
    .enumerate()
    {
        println!(
            "| {name} | {:.1} | {:.1} | {:.2}× |",
            med[0][k],
            med[1][k],
            med[1][k] / med[0][k]
        );
    }
    Ok(())
}
