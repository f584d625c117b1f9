//! Perception pretraining of the policy's vision tower on the benchmark's
//! ground truth: the stand-in for SigLIP's internet pretraining.
//!
//! pi0.5's tower arrives able to see where things are; a tower trained from
//! scratch by behaviour cloning on a few thousand frames does not learn that
//! within a CPU budget, and the cloned policy then ignores the image. Here the
//! tower (and the policy's perception head) first learns to read the scene
//! layout ([`distal_sim::Env::scene_layout`]: object and goal positions,
//! object angles) from scene-camera images of many expert episodes on seeds
//! that the demonstrations, deployment and evaluation never use. The policy
//! never sees the layout itself: at inference the head's reading of the
//! image joins its state token.

use anyhow::{Result, bail};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use distal_nn::image::rgb8_to_chw;
use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
use distal_nn::train::{StepStats, TrainConfig, Trainer};
use distal_sim::{Env, EnvConfig, LAYOUT_DIM, TaskKind, Variant};
use serde::{Deserialize, Serialize};

/// Settings of the perception pretraining.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PerceptionConfig {
    /// Expert episodes rendered per task.
    pub episodes_per_task: usize,
    /// Keep every `stride`-th frame of each episode.
    pub stride: usize,
    /// First episode seed (keep it apart from every other seed family).
    pub seed: u64,
    /// The training of the tower and head.
    pub train: TrainConfig,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            episodes_per_task: 200,
            stride: 3,
            seed: 9_000_000,
            train: TrainConfig {
                steps: 2000,
                batch_size: 64,
                lr: 3e-3,
                warmup_steps: 100,
                ..TrainConfig::default()
            },
        }
    }
}

/// Scene-camera images `(N·3·S·S, in [-1, 1])` and layouts `(N·LAYOUT_DIM)`
/// of expert episodes.
pub struct PerceptionData {
    /// Images, CHW per frame.
    pub images: Vec<f32>,
    /// Layouts per frame.
    pub layouts: Vec<f32>,
    /// Image side.
    pub size: usize,
}

impl PerceptionData {
    /// Frames.
    pub fn len(&self) -> usize {
        self.layouts.len() / LAYOUT_DIM
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.layouts.is_empty()
    }
}

/// Renders every `stride`-th frame of `episodes_per_task` expert episodes of
/// each task (clean variants).
pub fn render_data(
    tasks: &[TaskKind],
    image_size: u32,
    cfg: &PerceptionConfig,
    progress: &dyn Fn(usize),
) -> Result<PerceptionData> {
    if cfg.stride == 0 || cfg.episodes_per_task == 0 {
        bail!("perception: `stride` and `episodes_per_task` must be positive");
    }
    let env_cfg = EnvConfig {
        image_size,
        wrist_size: image_size,
        wrist_cameras: 0,
    };
    let s = image_size as usize;
    let (mut images, mut layouts) = (Vec::new(), Vec::new());
    let mut done = 0;
    for (ti, &t) in tasks.iter().enumerate() {
        for i in 0..cfg.episodes_per_task {
            let seed = cfg.seed + ti as u64 * 100_000 + i as u64;
            let mut env = Env::new(Variant::clean(t), seed, env_cfg);
            while !env.done() {
                if env.steps().is_multiple_of(cfg.stride) {
                    let o = env.observe();
                    images.extend(rgb8_to_chw(&o.scene.rgb, 1, s));
                    layouts.extend(env.scene_layout());
                }
                let a = env.expert_action();
                env.step(&a);
            }
            done += 1;
            progress(done);
        }
    }
    Ok(PerceptionData {
        images,
        layouts,
        size: s,
    })
}

/// Trains the tower and perception head of a fresh policy with `policy_cfg`
/// on `data`; returns the whole policy's variables (the rest untouched at
/// their seeded initialisation) and the losses.
pub fn pretrain_tower(
    data: &PerceptionData,
    policy_cfg: &PolicyConfig,
    cfg: &PerceptionConfig,
    on_step: &mut dyn FnMut(&StepStats),
) -> Result<(VarMap, Vec<f64>)> {
    if policy_cfg.perception_dim != LAYOUT_DIM {
        bail!(
            "perception pretraining needs policy.perception_dim = {LAYOUT_DIM}, got {}",
            policy_cfg.perception_dim
        );
    }
    if data.is_empty() {
        bail!("perception pretraining: no frames");
    }
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let policy = MiniPi05::new(&varmap, policy_cfg, cfg.train.seed, &dev)?;
    let trained = ["vision", "perception_head"];
    let mut top: Vec<String> = varmap
        .data()
        .lock()
        .expect("VarMap lock")
        .keys()
        .map(|k| k.split('.').next().unwrap_or("").to_string())
        .filter(|k| !trained.contains(&k.as_str()))
        .collect();
    top.sort();
    top.dedup();
    let freeze: Vec<&str> = top.iter().map(String::as_str).collect();
    let n = data.len();
    let s = data.size;
    let images = Tensor::from_slice(&data.images, (n, 3, s, s), &dev)?;
    let layouts = Tensor::from_slice(&data.layouts, (n, LAYOUT_DIM), &dev)?;
    let mut trainer = Trainer::new(&varmap, cfg.train.clone(), &freeze, n)?;
    let loss = |batch: &[usize], _rng: &mut rand_chacha::ChaCha8Rng| {
        let idx = Tensor::from_vec(
            batch.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            batch.len(),
            &dev,
        )?;
        policy.perception_loss(
            &images.index_select(&idx, 0)?,
            &layouts.index_select(&idx, 0)?,
        )
    };
    trainer.run(cfg.train.steps, loss, on_step)?;
    let losses = trainer.losses().to_vec();
    if trainer.ema().is_some() {
        trainer.swap_ema()?;
    }
    Ok((varmap, losses))
}
