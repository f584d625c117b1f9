//! Fine-tuning glue: flow times from Beta(α, β), advantage-label dropout,
//! the expert-only freeze, and one batch's loss for the crate's
//! [`Trainer`](crate::train::Trainer).
//!
//! ```no_run
//! # use distal_nn::pi05::{self, train::*};
//! # use distal_nn::train::{TrainConfig, Trainer};
//! # fn fine_tune(
//! #     dir: &std::path::Path,
//! #     samples: Vec<TrainSample>,
//! #     prompts: pi05::prompt::PromptBuilder,
//! # ) -> Result<(), Box<dyn std::error::Error>> {
//! # let device = candle_core::Device::Cpu;
//! let mut cfg = pi05::read_config(dir, None)?;
//! cfg.train_expert_only = true;
//! let weights = pi05::Weights::read(&dir.join(pi05::MODEL_FILE), &device)?;
//! let (model, varmap) = pi05::load::build_trainable(&weights, &cfg, &device)?;
//! let tc = TrainConfig { steps: 5000, lr: 5e-5, warmup_steps: 1000, ..Default::default() };
//! let mut trainer = Trainer::new(&varmap, tc, &freeze_prefixes(&cfg), samples.len())?;
//! trainer.run(5000, |idx, rng| {
//!     let batch: Vec<&TrainSample> = idx.iter().map(|&i| &samples[i]).collect();
//!     batch_loss(&model, &prompts, &batch, 0.3, rng)
//! }, &mut |_| {})?;
//! # Ok(()) }
//! ```

use candle_core::{DType, Device, Result, Tensor};
use rand::{Rng, RngExt};
use rand_distr::{Beta, Distribution, StandardNormal};

use super::config::Pi05Config;
use super::model::{BACKBONE_PREFIX, Pi05, Pi05Obs};
use super::prompt::PromptBuilder;
use crate::hf_tokenizer::to_tensors;

/// The prefixes the trainer freezes: the vision tower, projector and LM
/// with `train_expert_only`, nothing otherwise.
pub fn freeze_prefixes(cfg: &Pi05Config) -> Vec<&'static str> {
    if cfg.train_expert_only {
        vec![BACKBONE_PREFIX]
    } else {
        Vec::new()
    }
}

/// Flow times `t ~ Beta(α, β)·scale + offset` (pi0.5: Beta(1.5, 1)·0.999 +
/// 0.001) and standard-normal noise `(B, H, max_action_dim)`.
pub fn flow_inputs<R: Rng>(
    rng: &mut R,
    b: usize,
    cfg: &Pi05Config,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let beta = Beta::new(cfg.time_sampling_beta_alpha, cfg.time_sampling_beta_beta)
        .map_err(|e| candle_core::Error::Msg(format!("time sampling Beta: {e}")))?;
    let t: Vec<f32> = (0..b)
        .map(|_| (beta.sample(rng) * cfg.time_sampling_scale + cfg.time_sampling_offset) as f32)
        .collect();
    let n = b * cfg.chunk_size * cfg.max_action_dim;
    let noise: Vec<f32> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
    Ok((
        Tensor::from_vec(noise, (b, cfg.chunk_size, cfg.max_action_dim), device)?,
        Tensor::from_vec(t, b, device)?,
    ))
}

/// Drops each advantage label with probability `p` (the unconditional
/// prompt then trains the CFG branch).
pub fn drop_labels<R: Rng>(labels: &[Option<bool>], p: f64, rng: &mut R) -> Vec<Option<bool>> {
    labels
        .iter()
        .map(|&l| match l {
            Some(_) if p > 0.0 && rng.random::<f64>() < p => None,
            other => other,
        })
        .collect()
}

/// One training frame.
#[derive(Debug, Clone)]
pub struct TrainSample {
    /// Images `(slots, 3, H, W)` in [-1, 1].
    pub images: Tensor,
    /// Slot validity, one per slot.
    pub image_mask: Vec<u8>,
    /// The task prompt.
    pub task: String,
    /// The normalised state (for the discrete-state prompt).
    pub state: Option<Vec<f32>>,
    /// The advantage label (`None`: unlabelled).
    pub advantage: Option<bool>,
    /// The normalised action chunk `(H, A)` with `A ≤ max_action_dim`.
    pub actions: Tensor,
}

/// The flow-matching loss of one batch: prompts built with the labels
/// dropped with probability `label_dropout`, actions zero-padded to
/// `max_action_dim`, times and noise from `rng`; the MSE over the real
/// action dims (as LeRobot's policy loss).
pub fn batch_loss<R: Rng>(
    model: &Pi05,
    prompts: &PromptBuilder,
    batch: &[&TrainSample],
    label_dropout: f64,
    rng: &mut R,
) -> Result<Tensor> {
    let cfg = model.config();
    let dev = model.device().clone();
    let b = batch.len();
    if b == 0 {
        candle_core::bail!("an empty training batch");
    }
    let labels: Vec<Option<bool>> = batch.iter().map(|s| s.advantage).collect();
    let labels = drop_labels(&labels, label_dropout, rng);
    let rows = batch
        .iter()
        .zip(&labels)
        .map(|(s, &l)| prompts.build(&s.task, s.state.as_deref(), l))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let (tokens, token_mask) = to_tensors(&rows, &dev)?;
    let images = Tensor::stack(&batch.iter().map(|s| &s.images).collect::<Vec<_>>(), 0)?;
    let masks: Vec<u8> = batch
        .iter()
        .flat_map(|s| s.image_mask.iter().copied())
        .collect();
    let slots = images.dim(1)?;
    let image_masks = Tensor::from_vec(masks, (b, slots), &dev)?.to_dtype(DType::F32)?;
    let a = batch[0].actions.dim(1)?;
    let actions = Tensor::stack(&batch.iter().map(|s| &s.actions).collect::<Vec<_>>(), 0)?;
    let actions = if a < cfg.max_action_dim {
        actions.pad_with_zeros(2, 0, cfg.max_action_dim - a)?
    } else {
        actions
    };
    let (noise, t) = flow_inputs(rng, b, cfg, &dev)?;
    let obs = Pi05Obs {
        images,
        image_masks,
        tokens,
        token_mask,
    };
    model.loss(&obs, &actions, &noise, &t, Some(a))
}
