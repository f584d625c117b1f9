//! Shared by the BC diagnostics (`bc_eval`, `bc_priv`).

use distal::pipeline::frames::FrameStore;
use distal::pipeline::policy_train::{Conditioning, PolicyTrainConfig, train_policy};
use distal_nn::mini_pi05::PolicyConfig;
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::TrainConfig;

/// Behaviour cloning on every frame of `store`: batch 32, lr 3e-3, 5% warmup.
pub fn train_bc(
    store: &FrameStore,
    tok: &WordTokenizer,
    pcfg: &PolicyConfig,
    steps: usize,
    init: Option<&candle_nn::VarMap>,
) -> anyhow::Result<candle_nn::VarMap> {
    let tcfg = PolicyTrainConfig {
        train: TrainConfig {
            steps,
            batch_size: 32,
            lr: 3e-3,
            warmup_steps: steps / 20,
            ..TrainConfig::default()
        },
        ..PolicyTrainConfig::default()
    };
    let frames: Vec<usize> = (0..store.len()).collect();
    let t0 = std::time::Instant::now();
    let (vm, _) = train_policy(
        store,
        &frames,
        tok,
        pcfg,
        &tcfg,
        init,
        &Conditioning::None,
        None,
        &mut |s| {
            if s.step % 250 == 0 {
                eprintln!("step {} loss {:.4}", s.step, s.loss);
            }
        },
    )?;
    println!(
        "trained {} frames, {steps} steps in {:.0} s",
        store.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(vm)
}
