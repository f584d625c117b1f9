//! The trainer's configuration and its learning-rate schedule.

use serde::{Deserialize, Serialize};

use super::{Result, config_err};

/// Hyperparameters of a training run. Every field has a default, so a TOML
/// or JSON config names only what it changes; unknown fields are an error
/// (a typo must not silently fall back to a default).
///
/// The defaults suit the small benchmark models trained from scratch on CPU.
/// The paper's policy fine-tune (REFERENCE.md) is `steps = 5000`,
/// `batch_size = 128`, `lr = 5e-5`, `warmup_steps = 1000` with EMA; its value
/// net is `steps = 20000`, `batch_size = 64`, `lr = 2.5e-5`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Total optimizer steps; the cosine decay reaches its floor at the last.
    pub steps: usize,
    /// Samples per micro-batch (indices handed to the loss closure).
    pub batch_size: usize,
    /// Micro-batches per optimizer step; their gradients are averaged, so the
    /// effective batch is `batch_size * grad_accum`.
    pub grad_accum: usize,
    /// Splits each micro-batch into this many shards whose forward and
    /// backward passes run in parallel on the current rayon pool (candle's
    /// CPU kernels use one thread each); their gradients are combined
    /// weighted by shard size. Each shard gets its own noise stream drawn
    /// from the trainer's, so the result depends on `shards` but not on how
    /// many threads run them. 1 = no split (the noise RNG is passed as is).
    pub shards: usize,
    /// Peak learning rate, reached at the end of the warmup.
    pub lr: f64,
    /// Linear warmup steps from `lr / warmup_steps` to `lr`.
    pub warmup_steps: usize,
    /// The cosine decays to `min_lr_ratio * lr` at step `steps`.
    pub min_lr_ratio: f64,
    /// AdamW's decoupled weight decay (applied to every trainable var, as
    /// candle-nn and torch do by default).
    pub weight_decay: f64,
    /// AdamW's first-moment decay.
    pub beta1: f64,
    /// AdamW's second-moment decay.
    pub beta2: f64,
    /// AdamW's denominator epsilon.
    pub eps: f64,
    /// Clip the gradients' global L2 norm (over all trainable vars) to this.
    pub grad_clip: Option<f64>,
    /// Keep an exponential moving average of the trainable weights with this
    /// decay (e.g. 0.999), updated after every optimizer step.
    pub ema_decay: Option<f64>,
    /// Seed of the data order and of the noise RNG handed to the loss.
    pub seed: u64,
    /// In [`Trainer::run`](super::Trainer::run), write a checkpoint every
    /// this many steps (and at the end of the run), when a checkpoint root is
    /// set.
    pub checkpoint_every: Option<usize>,
    /// Keep only this many of the newest checkpoints under the root
    /// (0 keeps all).
    pub keep_checkpoints: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 1000,
            batch_size: 32,
            grad_accum: 1,
            shards: 1,
            lr: 3e-4,
            warmup_steps: 100,
            min_lr_ratio: 0.1,
            weight_decay: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            grad_clip: Some(1.0),
            ema_decay: None,
            seed: 0,
            checkpoint_every: None,
            keep_checkpoints: 2,
        }
    }
}

impl TrainConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(config_err(format!("`{field}` {why}")));
        let finite_pos = |x: f64| x.is_finite() && x > 0.0;
        if self.steps == 0 {
            return bad("steps", "must be at least 1");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1");
        }
        if self.grad_accum == 0 {
            return bad("grad_accum", "must be at least 1");
        }
        if self.shards == 0 {
            return bad("shards", "must be at least 1");
        }
        if self.shards > self.batch_size {
            return bad("shards", "must not exceed `batch_size`");
        }
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return bad("lr", "must be finite and non-negative");
        }
        if self.warmup_steps > self.steps {
            return bad("warmup_steps", "must not exceed `steps`");
        }
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return bad("min_lr_ratio", "must lie in [0, 1]");
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", "must be finite and non-negative");
        }
        if !(0.0..1.0).contains(&self.beta1) {
            return bad("beta1", "must lie in [0, 1)");
        }
        if !(0.0..1.0).contains(&self.beta2) {
            return bad("beta2", "must lie in [0, 1)");
        }
        if !finite_pos(self.eps) {
            return bad("eps", "must be finite and positive");
        }
        if let Some(c) = self.grad_clip
            && !finite_pos(c)
        {
            return bad("grad_clip", "must be finite and positive");
        }
        if let Some(d) = self.ema_decay
            && !(0.0..1.0).contains(&d)
        {
            return bad("ema_decay", "must lie in [0, 1)");
        }
        if self.checkpoint_every == Some(0) {
            return bad("checkpoint_every", "must be at least 1");
        }
        Ok(())
    }

    /// The learning rate of optimizer step `t` (1-based); see [`lr_at`].
    pub fn lr_at(&self, t: usize) -> f64 {
        lr_at(self.lr, self.warmup_steps, self.steps, self.min_lr_ratio, t)
    }
}

/// Linear warmup then cosine decay, for optimizer step `t` (1-based) of
/// `steps`:
///
/// - `t <= warmup`: `lr · t / warmup` (so step `warmup` runs at the peak);
/// - after: with `p = min(1, (t - warmup) / (steps - warmup))`,
///   `lr_min + (lr - lr_min) · (1 + cos(π p)) / 2`, `lr_min = min_lr_ratio · lr`
///   (so the last step runs at `lr_min`, and later steps stay there).
///
/// With `warmup == steps` the rate stays at `lr` after the warmup.
pub fn lr_at(lr: f64, warmup: usize, steps: usize, min_lr_ratio: f64, t: usize) -> f64 {
    if t <= warmup {
        return if warmup == 0 {
            lr
        } else {
            lr * t as f64 / warmup as f64
        };
    }
    if steps <= warmup {
        return lr;
    }
    let p = ((t - warmup) as f64 / (steps - warmup) as f64).min(1.0);
    let lr_min = min_lr_ratio * lr;
    lr_min + (lr - lr_min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}
