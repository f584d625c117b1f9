//! The training loop.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

type GradStoreOf = candle_core::backprop::GradStore;

use super::adamw::{AdamW, AdamWParams};
use super::checkpoint::{
    DataCursor, EMA_FILE, MODEL_FILE, OPTIMIZER_FILE, TRAINER_FILE, TrainerState, prune,
    read_checkpoint, step_dir, write_checkpoint,
};
use super::data::{DataOrder, RngState, noise_rng};
use super::ema::Ema;
use super::grads::{clip_by_global_norm, global_norm, scalar_value, split_trainable};
use super::io::{assign, check_matches, parse_safetensors, sorted_vars, to_safetensors_bytes};
use super::{Error, Result, TrainConfig, ckpt_err, config_err};

/// What one optimizer step did, for logs and progress bars.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStats {
    /// Optimizer steps done, this one included (1-based).
    pub step: usize,
    /// The run's total steps (`TrainConfig::steps`), for progress and ETA.
    pub steps: usize,
    /// The mean loss over the step's micro-batches.
    pub loss: f64,
    /// The learning rate used.
    pub lr: f64,
    /// The global gradient norm before clipping.
    pub grad_norm: f64,
    /// The data epoch after this step.
    pub epoch: u64,
    /// Wall time of the step.
    pub seconds: f64,
}

/// Trains the vars of a [`VarMap`] with AdamW on a loss closure; see the
/// [module docs](super).
///
/// Trainable vars are those matching none of the freeze prefixes (see
/// [`matches_prefix`](super::matches_prefix)); frozen vars are never
/// updated, but are saved in checkpoints. Frozen vars are not cut out of the
/// backward pass: the model should `detach` frozen branches (check with
/// [`gradient_report`](super::gradient_report)).
pub struct Trainer {
    cfg: TrainConfig,
    varmap: VarMap,
    freeze: Vec<String>,
    dataset_len: usize,
    trainable: Vec<(String, Var)>,
    frozen: Vec<(String, Var)>,
    opt: AdamW,
    ema: Option<Ema>,
    ema_swapped: bool,
    data: DataOrder,
    noise: ChaCha8Rng,
    step: usize,
    losses: Vec<f64>,
    checkpoint_root: Option<PathBuf>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("step", &self.step)
            .field("cfg", &self.cfg)
            .field("freeze", &self.freeze)
            .field("trainable", &self.trainable.len())
            .field("frozen", &self.frozen.len())
            .field("dataset_len", &self.dataset_len)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// A trainer at step 0 over `varmap`'s vars, with the vars under
    /// `freeze_prefixes` frozen, drawing batches from `0..dataset_len`.
    ///
    /// Fails on an invalid config, a prefix that matches no var, or nothing
    /// left to train.
    pub fn new(
        varmap: &VarMap,
        cfg: TrainConfig,
        freeze_prefixes: &[&str],
        dataset_len: usize,
    ) -> Result<Self> {
        cfg.validate()?;
        let (trainable, frozen) = split_trainable(varmap, freeze_prefixes)?;
        if trainable.is_empty() {
            return Err(config_err(format!(
                "nothing to train: the freeze prefixes {freeze_prefixes:?} cover all {} vars",
                frozen.len()
            )));
        }
        let opt = AdamW::new(
            trainable.clone(),
            AdamWParams {
                beta1: cfg.beta1,
                beta2: cfg.beta2,
                eps: cfg.eps,
                weight_decay: cfg.weight_decay,
            },
        )?;
        let ema = cfg.ema_decay.map(|d| Ema::new(&trainable, d)).transpose()?;
        Ok(Self {
            data: DataOrder::new(cfg.seed, dataset_len)?,
            noise: noise_rng(cfg.seed),
            cfg,
            varmap: varmap.clone(),
            freeze: freeze_prefixes.iter().map(|s| s.to_string()).collect(),
            dataset_len,
            trainable,
            frozen,
            opt,
            ema,
            ema_swapped: false,
            step: 0,
            losses: Vec::new(),
            checkpoint_root: None,
        })
    }

    /// Restores the trainer saved in the checkpoint directory `dir`
    /// (weights into `varmap`, moments, EMA, data position, noise RNG,
    /// losses, config and freeze prefixes), so that training continues
    /// bitwise as the uninterrupted run would have.
    ///
    /// `varmap` must hold exactly the checkpoint's vars (names, shapes,
    /// dtypes), and `dataset_len` must be the one the run started with.
    /// Everything is read and checked before anything is changed; errors name
    /// the file and the field or var.
    pub fn resume(dir: &Path, varmap: &VarMap, dataset_len: usize) -> Result<Self> {
        let ck = read_checkpoint(dir)?;
        let st = ck.state;
        let json_path = dir.join(TRAINER_FILE);
        let bad = |field: &str, msg: String| ckpt_err(&json_path, field, msg);
        st.config
            .validate()
            .map_err(|e| bad("config", e.to_string()))?;
        if st.dataset_len != dataset_len {
            return Err(bad(
                "dataset_len",
                format!(
                    "the checkpoint was trained on {} samples, the dataset now has {dataset_len}",
                    st.dataset_len
                ),
            ));
        }
        let freeze: Vec<&str> = st.freeze_prefixes.iter().map(String::as_str).collect();
        let mut t = Self::new(varmap, st.config.clone(), &freeze, dataset_len)
            .map_err(|e| bad("freeze_prefixes", e.to_string()))?;
        let names: Vec<&str> = t.trainable.iter().map(|(n, _)| n.as_str()).collect();
        if names != st.trainable {
            let only_model: Vec<&str> = names
                .iter()
                .copied()
                .filter(|n| !st.trainable.iter().any(|s| s == n))
                .collect();
            let only_ckpt: Vec<&str> = st
                .trainable
                .iter()
                .map(String::as_str)
                .filter(|s| !names.contains(s))
                .collect();
            return Err(bad(
                "trainable",
                format!(
                    "the checkpoint trained {} vars, this model has {} trainable under the same \
                     freeze prefixes (only in the model: {:?}; only in the checkpoint: {:?})",
                    st.trainable.len(),
                    names.len(),
                    &only_model[..only_model.len().min(8)],
                    &only_ckpt[..only_ckpt.len().min(8)],
                ),
            ));
        }
        if st.losses.len() != st.step {
            return Err(bad(
                "losses",
                format!("holds {} losses for {} steps", st.losses.len(), st.step),
            ));
        }
        let data = DataOrder::at(st.config.seed, dataset_len, st.data.epoch, st.data.position)
            .map_err(|e| bad("data", e.to_string()))?;
        let noise = st.noise_rng.restore().map_err(|e| bad("noise_rng", e))?;

        let device = t
            .trainable
            .first()
            .map(|(_, v)| v.device().clone())
            .unwrap_or(Device::Cpu);
        let load = |fname: &str| -> Result<(PathBuf, HashMap<String, Tensor>)> {
            let (path, bytes) = ck
                .files
                .get(fname)
                .ok_or_else(|| bad("files", format!("does not list `{fname}`")))?;
            Ok((path.clone(), parse_safetensors(bytes, path, &device)?))
        };
        let (model_path, model) = load(MODEL_FILE)?;
        let all = sorted_vars(varmap);
        check_matches(&all, &model, &model_path)?;
        let (opt_path, opt) = load(OPTIMIZER_FILE)?;
        let ema = match t.ema {
            Some(_) => Some(load(EMA_FILE)?),
            None => {
                if ck.files.contains_key(EMA_FILE) {
                    return Err(bad(
                        "files",
                        format!("lists `{EMA_FILE}` but the config has no ema_decay"),
                    ));
                }
                None
            }
        };
        // Check the moments and the EMA on scratch objects before changing
        // anything.
        let mut scratch = AdamW::new(t.trainable.clone(), *t.opt.params())?;
        scratch.load_state(st.optimizer_step, opt, &opt_path)?;
        if let (Some(e), Some((path, tensors))) = (t.ema.as_mut(), ema) {
            e.load_state(tensors, &path)?;
        }
        assign(&all, &model)?;
        t.opt = scratch;
        t.data = data;
        t.noise = noise;
        t.step = st.step;
        t.losses = st.losses;
        Ok(t)
    }

    /// Where [`run`](Self::run) writes its periodic checkpoints
    /// (`root/step-00000100`, …; see `TrainConfig::checkpoint_every` and
    /// `keep_checkpoints`). Find the newest with
    /// [`latest_checkpoint`](super::latest_checkpoint).
    pub fn set_checkpoint_root(&mut self, root: impl Into<PathBuf>) {
        self.checkpoint_root = Some(root.into());
    }

    /// The checkpoint root, if set.
    pub fn checkpoint_root(&self) -> Option<&Path> {
        self.checkpoint_root.as_deref()
    }

    /// One optimizer step: `grad_accum` micro-batches, each of `batch_size`
    /// indices from the seeded data order, passed with the noise RNG to
    /// `loss_fn`, which returns a scalar (mean) loss; their gradients are
    /// averaged, clipped to the global norm, and applied by AdamW at the
    /// scheduled rate; then the EMA is updated.
    ///
    /// On an error before the update (in the closure, a non-scalar or
    /// non-finite loss, a non-finite gradient norm) the trainer is left as it
    /// was.
    pub fn step<F>(&mut self, loss_fn: F) -> Result<StepStats>
    where
        F: Fn(&[usize], &mut ChaCha8Rng) -> candle_core::Result<Tensor> + Sync,
    {
        if self.ema_swapped {
            return Err(config_err(
                "the EMA weights are swapped in; call swap_ema() again before training",
            ));
        }
        let t0 = Instant::now();
        let (epoch, position, noise) =
            (self.data.epoch(), self.data.position(), self.noise.clone());
        match self.accumulate(&loss_fn) {
            Ok((loss, grad_norm, grads)) => {
                let t = self.step + 1;
                let lr = self.cfg.lr_at(t);
                self.opt.step(lr, &grads)?;
                if let Some(e) = &mut self.ema {
                    e.update(&self.trainable)?;
                }
                self.step = t;
                self.losses.push(loss);
                Ok(StepStats {
                    step: t,
                    steps: self.cfg.steps,
                    loss,
                    lr,
                    grad_norm,
                    epoch: self.data.epoch(),
                    seconds: t0.elapsed().as_secs_f64(),
                })
            }
            Err(e) => {
                self.data = DataOrder::at(self.cfg.seed, self.dataset_len, epoch, position)?;
                self.noise = noise;
                Err(e)
            }
        }
    }

    /// The averaged, clipped gradients of one step: (mean loss, norm before
    /// clipping, gradients aligned with `trainable`).
    fn accumulate<F>(&mut self, loss_fn: &F) -> Result<(f64, f64, Vec<Option<Tensor>>)>
    where
        F: Fn(&[usize], &mut ChaCha8Rng) -> candle_core::Result<Tensor> + Sync,
    {
        let k = self.cfg.grad_accum;
        let mut acc: Vec<Option<Tensor>> = vec![None; self.trainable.len()];
        let mut loss_sum = 0f64;
        for _ in 0..k {
            let batch = self.data.next_batch(self.cfg.batch_size);
            for (weight, value, grads) in self.micro_batch(&batch, loss_fn)? {
                loss_sum += weight * value;
                for ((_, var), a) in self.trainable.iter().zip(acc.iter_mut()) {
                    if let Some(g) = grads.get(var.as_tensor()) {
                        let g = if weight == 1.0 {
                            g.clone()
                        } else {
                            (g * weight)?
                        };
                        *a = Some(match a.take() {
                            None => g,
                            Some(prev) => (prev + g)?,
                        });
                    }
                }
            }
        }
        if k > 1 {
            let inv = 1.0 / k as f64;
            for g in acc.iter_mut().flatten() {
                *g = (&*g * inv)?;
            }
        }
        let norm = match self.cfg.grad_clip {
            Some(c) => clip_by_global_norm(&mut acc, c)?,
            None => global_norm(&acc)?,
        };
        if !norm.is_finite() {
            return Err(Error::NonFinite {
                what: "gradient norm",
                step: self.step + 1,
                value: norm,
            });
        }
        Ok((loss_sum / k as f64, norm, acc))
    }

    /// The losses and gradients of one micro-batch, as (weight, mean loss,
    /// gradients) per shard; the weights (shard share of the micro-batch)
    /// sum to 1. Shards run in parallel on the current rayon pool and are
    /// combined in shard order, so the result does not depend on the pool.
    fn micro_batch<F>(
        &mut self,
        batch: &[usize],
        loss_fn: &F,
    ) -> Result<Vec<(f64, f64, GradStoreOf)>>
    where
        F: Fn(&[usize], &mut ChaCha8Rng) -> candle_core::Result<Tensor> + Sync,
    {
        let t = self.step + 1;
        let one = |piece: &[usize], rng: &mut ChaCha8Rng| -> Result<(f64, GradStoreOf)> {
            let loss = loss_fn(piece, rng)?;
            let value = scalar_value(&loss)?;
            if !value.is_finite() {
                return Err(Error::NonFinite {
                    what: "loss",
                    step: t,
                    value,
                });
            }
            Ok((value, loss.backward()?))
        };
        let shards = self.cfg.shards.clamp(1, batch.len().max(1));
        if shards == 1 {
            let (value, grads) = one(batch, &mut self.noise)?;
            return Ok(vec![(1.0, value, grads)]);
        }
        let seeds: Vec<u64> = (0..shards).map(|_| self.noise.random()).collect();
        let n = batch.len();
        let mut pieces = Vec::with_capacity(shards);
        let mut start = 0;
        for i in 0..shards {
            let len = n / shards + usize::from(i < n % shards);
            pieces.push(&batch[start..start + len]);
            start += len;
        }
        pieces
            .into_par_iter()
            .zip(seeds)
            .map(|(piece, seed)| {
                let (value, grads) = one(piece, &mut ChaCha8Rng::seed_from_u64(seed))?;
                Ok((piece.len() as f64 / n as f64, value, grads))
            })
            .collect()
    }

    /// Steps until `until_step` steps are done (normally
    /// `config().steps`; beyond it the rate stays at the cosine floor),
    /// calling `on_step` after each (the CLI draws its progress bar there).
    /// With `checkpoint_every` and a [checkpoint root](Self::set_checkpoint_root),
    /// saves every that many steps and at `until_step`, keeping the newest
    /// `keep_checkpoints`.
    pub fn run<F>(
        &mut self,
        until_step: usize,
        loss_fn: F,
        on_step: &mut dyn FnMut(&StepStats),
    ) -> Result<()>
    where
        F: Fn(&[usize], &mut ChaCha8Rng) -> candle_core::Result<Tensor> + Sync,
    {
        while self.step < until_step {
            let stats = self.step(&loss_fn)?;
            on_step(&stats);
            if let (Some(every), Some(root)) = (self.cfg.checkpoint_every, &self.checkpoint_root)
                && (self.step.is_multiple_of(every) || self.step == until_step)
            {
                let root = root.clone();
                let dir = step_dir(&root, self.step);
                self.save_checkpoint(&dir)?;
                prune(&root, self.cfg.keep_checkpoints)?;
                tracing::info!(step = self.step, dir = %dir.display(), "checkpoint saved");
            }
        }
        Ok(())
    }

    /// Writes a complete checkpoint to the directory `dir` atomically
    /// (replacing one already there); see [`checkpoint`](super::checkpoint).
    pub fn save_checkpoint(&self, dir: &Path) -> Result<()> {
        if self.ema_swapped {
            return Err(config_err(
                "the EMA weights are swapped in; call swap_ema() again before saving",
            ));
        }
        let model: Vec<(String, Tensor)> = sorted_vars(&self.varmap)
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect();
        let mut files = vec![
            (
                MODEL_FILE,
                to_safetensors_bytes(&model, &dir.join(MODEL_FILE))?,
            ),
            (
                OPTIMIZER_FILE,
                to_safetensors_bytes(&self.opt.state_tensors(), &dir.join(OPTIMIZER_FILE))?,
            ),
        ];
        if let Some(e) = &self.ema {
            files.push((
                EMA_FILE,
                to_safetensors_bytes(&e.state_tensors(), &dir.join(EMA_FILE))?,
            ));
        }
        let state = TrainerState::new(
            self.cfg.clone(),
            self.freeze.clone(),
            self.dataset_len,
            self.step,
            self.opt.step_count(),
            DataCursor {
                epoch: self.data.epoch(),
                position: self.data.position(),
            },
            RngState::capture(&self.noise),
            self.trainable.iter().map(|(n, _)| n.clone()).collect(),
            self.losses.clone(),
        );
        write_checkpoint(dir, &files, state)
    }

    /// Exchanges the live weights of the trainable vars with their EMA (a
    /// second call swaps back). While swapped, the model evaluates with EMA
    /// weights, and [`step`](Self::step) and
    /// [`save_checkpoint`](Self::save_checkpoint) refuse to run.
    pub fn swap_ema(&mut self) -> Result<()> {
        let e = self
            .ema
            .as_mut()
            .ok_or_else(|| config_err("swap_ema: the config has no ema_decay"))?;
        e.swap(&self.trainable)?;
        self.ema_swapped = !self.ema_swapped;
        Ok(())
    }

    /// Whether the EMA weights are swapped in.
    pub fn ema_swapped(&self) -> bool {
        self.ema_swapped
    }

    /// The EMA of the trainable weights, when configured (copy it into
    /// another model's VarMap with [`Ema::copy_into`]).
    pub fn ema(&self) -> Option<&Ema> {
        self.ema.as_ref()
    }

    /// The optimizer (its step count and moments).
    pub fn optimizer(&self) -> &AdamW {
        &self.opt
    }

    /// The config.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Optimizer steps done.
    pub fn step_count(&self) -> usize {
        self.step
    }

    /// The mean loss of every step so far.
    pub fn losses(&self) -> &[f64] {
        &self.losses
    }

    /// The freeze prefixes.
    pub fn freeze_prefixes(&self) -> &[String] {
        &self.freeze
    }

    /// The dataset length batches are drawn from.
    pub fn dataset_len(&self) -> usize {
        self.dataset_len
    }

    /// The data order (epoch and position).
    pub fn data_order(&self) -> &DataOrder {
        &self.data
    }

    /// The trainable vars' names, sorted.
    pub fn trainable_names(&self) -> Vec<&str> {
        self.trainable.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// The frozen vars' names, sorted.
    pub fn frozen_names(&self) -> Vec<&str> {
        self.frozen.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// The model's VarMap.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }
}
