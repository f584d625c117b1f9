//! Times one BC training step (forward + backward) of `MiniPi05` on random
//! data: `step_bench BATCH ITERS [CAMS]` (env: ENC, PATCH, SIZE).
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use distal_nn::policy::{EncoderKind, MiniPi05, ObsBatch, PolicyConfig, flow_inputs};
use rand::SeedableRng;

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
    let vars = vm.all_vars();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let obs = ObsBatch {
        images: Some(Tensor::rand(-1f32, 1.0, (b, cams, 3, size, size), &dev)?),
        image_tokens: None,
        state: Tensor::rand(-1f32, 1.0, (b, 8), &dev)?,
        tokens: Tensor::zeros((b, cfg.max_prompt_len), DType::U32, &dev)?,
        token_mask: Tensor::ones((b, cfg.max_prompt_len), DType::U8, &dev)?,
    };
    let actions = Tensor::rand(-1f32, 1.0, (b, 8, 8), &dev)?;
    let (mut fwd, mut bwd) = (0.0, 0.0);
    for i in 0..iters + 2 {
        let (noise, t) = flow_inputs(&mut rng, b, 8, 8, &dev)?;
        let t0 = std::time::Instant::now();
        let loss = policy.loss(&obs, &actions, &noise, &t)?;
        let t1 = std::time::Instant::now();
        let grads = loss.backward()?;
        let t2 = std::time::Instant::now();
        let mut nz = 0;
        for v in &vars {
            if grads.get(v.as_tensor()).is_some() {
                nz += 1;
            }
        }
        if i == 0 {
            eprintln!("{} of {} vars have gradients", nz, vars.len());
        }
        if i >= 2 {
            fwd += (t1 - t0).as_secs_f64();
            bwd += (t2 - t1).as_secs_f64();
        }
    }
    let n = iters as f64;
    println!(
        "b={b}: forward {:.1} ms, backward {:.1} ms, step {:.1} ms ({:.2} ms/sample)",
        fwd / n * 1e3,
        bwd / n * 1e3,
        (fwd + bwd) / n * 1e3,
        (fwd + bwd) / n * 1e3 / b as f64
    );
    Ok(())
}
