//! Training the flow policy: behaviour cloning of the base policy (everything
//! trains), and the fine-tunes of the paper (the action expert only, the
//! backbone frozen, optionally conditioned on advantage labels that are
//! dropped with probability `p` so that classifier-free guidance works),
//! and the files a trained policy is saved as ([`PolicyFiles`]).

use std::path::Path;

use anyhow::{Result, bail};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use distal_nn::flow::flow_inputs;
use distal_nn::mini_pi05::{BACKBONE_PREFIXES, MiniPi05, PolicyConfig};
use distal_nn::obs::ObsBatch;
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer, prompt};
use distal_nn::train::{StepStats, TrainConfig, Trainer, load_varmap, save_varmap};
use rand::RngExt;
use serde::{Deserialize, Serialize};

use super::frames::FrameStore;
use super::rollout::tokens;
use crate::json::{read_json, write_json};

/// A policy's files in a directory: `policy.safetensors` (weights),
/// `policy.json` (sizes) and `tokenizer.json` (the prompt vocabulary).
pub struct PolicyFiles;

impl PolicyFiles {
    /// Writes weights, sizes and tokenizer to `dir`.
    pub fn save(
        dir: &Path,
        varmap: &VarMap,
        cfg: &PolicyConfig,
        tok: &WordTokenizer,
    ) -> Result<()> {
        save_varmap(varmap, &dir.join("policy.safetensors"))?;
        write_json(&dir.join("policy.json"), cfg)?;
        write_json(&dir.join("tokenizer.json"), tok)?;
        Ok(())
    }

    /// Loads what [`PolicyFiles::save`] wrote.
    pub fn load(dir: &Path) -> Result<(VarMap, MiniPi05, WordTokenizer)> {
        let cfg: PolicyConfig = read_json(&dir.join("policy.json"))?;
        let tok: WordTokenizer = read_json(&dir.join("tokenizer.json"))?;
        let varmap = VarMap::new();
        let policy = MiniPi05::new(&varmap, &cfg, 0, &Device::Cpu)?;
        load_varmap(&varmap, &dir.join("policy.safetensors"))?;
        Ok((varmap, policy, tok))
    }
}

/// What the fine-tune conditions on.
#[derive(Debug, Clone, PartialEq)]
pub enum Conditioning {
    /// The plain instruction (behaviour cloning, success-filtered SFT).
    None,
    /// "Advantage: positive/negative" per frame, dropped with probability
    /// `dropout`.
    Advantage {
        /// One label per frame of the store (`true` = positive).
        labels: Vec<bool>,
        /// Probability of training a frame on the bare instruction.
        dropout: f64,
    },
}

/// Training settings of one policy run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PolicyTrainConfig {
    /// Optimiser, schedule, steps and batch.
    pub train: TrainConfig,
    /// Train the action expert only (the paper's fine-tunes).
    pub expert_only: bool,
    /// Flow-matching draws of (noise, t) per frame and step, all from one
    /// prefix pass (1 = one draw, the plain objective; 0 counts as 1).
    pub flow_samples: usize,
    /// Expert-only training: whether to compute the frozen prefix (its
    /// keys, values and masks) of every training frame once, for each prompt
    /// the frame can get (with its label and, for label dropout, without),
    /// and gather it per step, so that only the action expert runs
    /// ([`PrefixCacheMode`]).
    pub prefix_cache: PrefixCacheMode,
}

impl Default for PolicyTrainConfig {
    fn default() -> Self {
        Self {
            train: TrainConfig::default(),
            expert_only: false,
            flow_samples: 1,
            prefix_cache: PrefixCacheMode::Auto,
        }
    }
}

/// Whether expert-only training caches the frozen prefix of every training
/// frame and prompt ([`PolicyTrainConfig::prefix_cache`]). Cached or not,
/// the losses are the same to float rounding; the table holds
/// `2 · layers · prefix tokens · width` floats per frame and prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefixCacheMode {
    /// Cache where it pays: when the run draws at least
    /// [`PREFIX_CACHE_MIN_REUSE`] times as many (frame, prompt) rows as the
    /// table holds (building a row costs about one prefix pass).
    #[default]
    Auto,
    /// Always cache.
    Always,
    /// Recompute the prefix every step.
    Never,
}

/// How many times over a run must draw the prefix table's rows for
/// [`PolicyTrainConfig::prefix_cache`] to build it. Measured on the quick
/// preset (2 cores): a table of 13k rows took 3–12 s to build, against
/// 3.3 s for a whole 200 × 64 run without it (12.8k rows drawn), and the
/// cached steps ran 1.85× faster; 5000 × 128 steps (640k rows drawn) took
/// about 100 s with it.
pub const PREFIX_CACHE_MIN_REUSE: usize = 4;

/// The frozen prefix of every training frame under each prompt it can be
/// trained with (see [`PolicyTrainConfig::prefix_cache`]): row `v · n + i`
/// is training frame `i` (of `n`) with prompt variant `v` (0: the frame's
/// prompt with its label, or the plain instruction; 1: the instruction
/// with the label dropped).
struct PrefixTable {
    cache: distal_nn::mini_pi05::PrefixCache,
    n: usize,
}

impl PrefixTable {
    /// Builds the table of `frames` of `store` (their tower tokens from
    /// `cache`) with `policy`'s frozen prefix.
    fn build(
        policy: &MiniPi05,
        store: &FrameStore,
        frames: &[usize],
        tok: &WordTokenizer,
        conditioning: &Conditioning,
        cache: &TokenCache,
    ) -> Result<Self> {
        let ep = store.layout.episode_of_frames();
        let task = |f: usize| store.episodes[ep[f]].instruction.as_str();
        let mut variants: Vec<Box<dyn Fn(usize) -> String + Sync + '_>> = Vec::new();
        match conditioning {
            Conditioning::None => variants.push(Box::new(|f| prompt(task(f), None))),
            Conditioning::Advantage { labels, .. } => {
                variants.push(Box::new(move |f| {
                    let label = if labels[f] {
                        AdvantageLabel::Positive
                    } else {
                        AdvantageLabel::Negative
                    };
                    prompt(task(f), Some(label))
                }));
                variants.push(Box::new(|f| prompt(task(f), None)));
            }
        }
        let cams = policy.config().cameras;
        let n = frames.len();
        let rows = variants.len() * n;
        // Chunk by chunk into one preallocated table, a few chunks in
        // flight (one per thread), so that memory peaks at the table plus
        // those chunks.
        const CHUNK: usize = 256;
        let block = CHUNK * rayon::current_num_threads().max(1);
        let mut table: Option<distal_nn::mini_pi05::PrefixCache> = None;
        for (vi, v) in variants.iter().enumerate() {
            for start in (0..n).step_by(block) {
                let len = block.min(n - start);
                let parts = super::par::map_chunks(
                    len,
                    CHUNK,
                    |r| {
                        let idx: Vec<usize> = r.map(|i| frames[start + i]).collect();
                        let prompts: Vec<String> = idx.iter().map(|&f| v(f)).collect();
                        let obs = frame_batch(store, &idx, cams, &prompts, tok, Some(cache))?;
                        Ok(policy.prefix(&obs)?.expert_only()?)
                    },
                    &|_| {},
                )?;
                let mut at = vi * n + start;
                for p in &parts {
                    let t = match &table {
                        Some(t) => t,
                        None => table.insert(p.alloc_rows(rows)?),
                    };
                    t.set_rows(at, p)?;
                    at += p.rows()?;
                }
            }
        }
        let Some(cache) = table else {
            bail!("no frames to build the prefix table of");
        };
        Ok(Self { cache, n })
    }

    /// The prefix of training frames `batch` (positions in the frame
    /// list), each with prompt variant `dropped[k]` (1) or 0.
    fn get(
        &self,
        batch: &[usize],
        dropped: &[bool],
    ) -> candle_core::Result<distal_nn::mini_pi05::PrefixCache> {
        let rows: Vec<u32> = batch
            .iter()
            .zip(dropped)
            .map(|(&i, &d)| (if d { self.n + i } else { i }) as u32)
            .collect();
        let idx = Tensor::from_vec(rows, batch.len(), &Device::Cpu)?;
        self.cache.select(&idx)
    }
}

/// Vision-tower tokens of frames, computed once for a frozen tower.
pub struct TokenCache {
    tokens: Tensor,
}

impl TokenCache {
    /// Embeds every frame of `store` with the policy's (frozen) tower.
    pub fn build(policy: &MiniPi05, store: &FrameStore, progress: &dyn Fn(usize)) -> Result<Self> {
        let dev = Device::Cpu;
        let parts = super::par::map_chunks(
            store.len(),
            64,
            |r| {
                let idx: Vec<usize> = r.collect();
                let images = store.images_tensor(&idx, policy.config().cameras, &dev)?;
                Ok(policy.image_tokens(&images)?.detach())
            },
            progress,
        )?;
        Ok(Self {
            tokens: Tensor::cat(&parts, 0)?,
        })
    }

    /// Tokens of `frames`, `(B, tokens, width)`.
    pub fn get(&self, frames: &[usize]) -> Result<Tensor> {
        let idx = Tensor::from_vec(
            frames.iter().map(|&f| f as u32).collect::<Vec<_>>(),
            frames.len(),
            self.tokens.device(),
        )?;
        Ok(self.tokens.index_select(&idx, 0)?)
    }

    /// Pooled tokens (the encoder features) of every frame, `(N, width)` row-major.
    pub fn pooled(&self) -> Result<Vec<f32>> {
        Ok(self.tokens.mean(1)?.flatten_all()?.to_vec1::<f32>()?)
    }
}

/// The training prompt of a frame with advantage label `positive`: the
/// instruction plus "Advantage: positive/negative", or, with probability
/// `dropout`, the bare instruction (the unconditional branch of CFG).
pub fn advantage_prompt(
    task: &str,
    positive: bool,
    dropout: f64,
    rng: &mut impl rand::Rng,
) -> String {
    let keep = rng.random::<f64>() >= dropout;
    let label = if positive {
        AdvantageLabel::Positive
    } else {
        AdvantageLabel::Negative
    };
    prompt(task, keep.then_some(label))
}

/// An observation batch of `frames` of `store`, with the given prompts.
pub fn frame_batch(
    store: &FrameStore,
    frames: &[usize],
    cams: usize,
    prompts: &[String],
    tok: &WordTokenizer,
    cache: Option<&TokenCache>,
) -> Result<ObsBatch> {
    let dev = Device::Cpu;
    let (ids, mask) = tokens(prompts, tok)?;
    let b = frames.len();
    let (images, image_tokens) = match cache {
        Some(c) => (None, Some(c.get(frames)?)),
        None => (Some(store.images_tensor(frames, cams, &dev)?), None),
    };
    Ok(ObsBatch {
        images,
        image_tokens,
        state: store.state_tensor(frames, &dev)?,
        tokens: Tensor::from_vec(ids, (b, tok.max_len), &dev)?,
        token_mask: Tensor::from_vec(mask, (b, tok.max_len), &dev)?,
    })
}

/// Trains a policy on `frames` of `store` (indices into the store), starting
/// from `init` weights if given. Returns the weights (EMA if configured) and
/// the per-step losses.
#[allow(clippy::too_many_arguments)]
pub fn train_policy(
    store: &FrameStore,
    frames: &[usize],
    tok: &WordTokenizer,
    policy_cfg: &PolicyConfig,
    cfg: &PolicyTrainConfig,
    init: Option<&VarMap>,
    conditioning: &Conditioning,
    cache: Option<&TokenCache>,
    on_step: &mut dyn FnMut(&StepStats),
) -> Result<(VarMap, Vec<f64>)> {
    if frames.is_empty() {
        bail!("no frames to train on");
    }
    if let Conditioning::Advantage { labels, dropout } = conditioning {
        if labels.len() != store.len() {
            bail!(
                "{} advantage labels for {} frames",
                labels.len(),
                store.len()
            );
        }
        if !(0.0..=1.0).contains(dropout) {
            bail!("label dropout {dropout} is not a probability");
        }
    }
    if !cfg.expert_only && policy_cfg.perception_dim > 0 {
        if store.layouts.is_none() {
            bail!("the policy has a perception head but the frames have no scene layouts");
        }
        if policy_cfg.perception_dim != distal_sim::LAYOUT_DIM {
            bail!(
                "perception_dim {} must be the scene layout's {}",
                policy_cfg.perception_dim,
                distal_sim::LAYOUT_DIM
            );
        }
    }
    if cfg.expert_only && cache.is_none() {
        bail!("expert-only training needs the frozen tower's token cache");
    }
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let policy = MiniPi05::new(&varmap, policy_cfg, cfg.train.seed, &dev)?;
    if let Some(src) = init {
        copy_varmap(src, &varmap)?;
    }
    let freeze: Vec<&str> = if cfg.expert_only {
        // The backbone prefixes this policy has (the perception head is
        // optional).
        let names: Vec<String> = varmap
            .data()
            .lock()
            .expect("VarMap lock")
            .keys()
            .cloned()
            .collect();
        BACKBONE_PREFIXES
            .iter()
            .filter(|p| names.iter().any(|n| n.starts_with(*p)))
            .map(|p| p.trim_end_matches('.'))
            .collect()
    } else {
        Vec::new()
    };
    let mut trainer = Trainer::new(&varmap, cfg.train.clone(), &freeze, frames.len())?;
    let h = policy_cfg.action_horizon;
    let a = policy_cfg.action_dim;
    let task_of: Vec<usize> = store.layout.episode_of_frames();
    let variants = match conditioning {
        Conditioning::None => 1,
        Conditioning::Advantage { .. } => 2,
    };
    let drawn = cfg.train.steps * cfg.train.batch_size * cfg.train.grad_accum.max(1);
    let pays = drawn >= PREFIX_CACHE_MIN_REUSE * variants * frames.len();
    let table = match cache {
        Some(c)
            if cfg.expert_only
                && match cfg.prefix_cache {
                    PrefixCacheMode::Auto => pays,
                    PrefixCacheMode::Always => true,
                    PrefixCacheMode::Never => false,
                } =>
        {
            Some(PrefixTable::build(
                &policy,
                store,
                frames,
                tok,
                conditioning,
                c,
            )?)
        }
        _ => None,
    };
    let loss_fn =
        |batch: &[usize], rng: &mut rand_chacha::ChaCha8Rng| -> candle_core::Result<Tensor> {
            let idx: Vec<usize> = batch.iter().map(|&i| frames[i]).collect();
            let err = |e: anyhow::Error| candle_core::Error::Msg(format!("{e:#}"));
            if let Some(table) = &table {
                // The same draws, in the same order, as the uncached path
                // below: the label dropout per frame, then (noise, t).
                let dropped: Vec<bool> = match conditioning {
                    Conditioning::None => vec![false; idx.len()],
                    Conditioning::Advantage { dropout, .. } => {
                        idx.iter().map(|_| rng.random::<f64>() < *dropout).collect()
                    }
                };
                let prefix = table.get(batch, &dropped)?;
                let actions = store.chunk_tensor(&idx, h, &dev).map_err(err)?;
                let k = cfg.flow_samples.max(1);
                let (noise, t) = flow_inputs(rng, k * idx.len(), h, a, &dev)?;
                return if k > 1 {
                    let reps = Tensor::cat(&vec![&actions; k], 0)?;
                    policy.loss_with_cache(&prefix.repeat(1, k)?, &reps, &noise, &t)
                } else {
                    policy.loss_with_cache(&prefix, &actions, &noise, &t)
                };
            }
            let prompts: Vec<String> = idx
                .iter()
                .map(|&f| {
                    let task = &store.episodes[task_of[f]].instruction;
                    match conditioning {
                        Conditioning::None => prompt(task, None),
                        Conditioning::Advantage { labels, dropout } => {
                            advantage_prompt(task, labels[f], *dropout, rng)
                        }
                    }
                })
                .collect();
            let obs = frame_batch(
                store,
                &idx,
                policy_cfg.cameras,
                &prompts,
                tok,
                if cfg.expert_only { cache } else { None },
            )
            .map_err(err)?;
            let actions = store.chunk_tensor(&idx, h, &dev).map_err(err)?;
            let k = cfg.flow_samples.max(1);
            let (noise, t) = flow_inputs(rng, k * idx.len(), h, a, &dev)?;
            if cfg.expert_only {
                let prefix = policy.prefix(&obs)?.detach();
                if k > 1 {
                    let reps = Tensor::cat(&vec![&actions; k], 0)?;
                    policy.loss_with_cache(&prefix.repeat(1, k)?, &reps, &noise, &t)
                } else {
                    policy.loss_with_cache(&prefix, &actions, &noise, &t)
                }
            } else {
                let targets = if policy_cfg.perception_dim > 0 {
                    Some(store.layout_tensor(&idx, &dev).map_err(err)?)
                } else {
                    None
                };
                policy.loss_flow_samples(&obs, &actions, &noise, &t, targets.as_ref(), k)
            }
        };
    let steps = cfg.train.steps;
    trainer.run(steps, loss_fn, on_step)?;
    let losses = trainer.losses().to_vec();
    if trainer.ema().is_some() {
        trainer.swap_ema()?;
    }
    let out = VarMap::new();
    MiniPi05::new(&out, policy_cfg, 0, &dev)?;
    copy_varmap(&varmap, &out)?;
    Ok((out, losses))
}

/// The flow-matching loss of `policy` on `frames` of `store`, averaged over
/// the frames, with noise and flow times drawn from `seed` (the same draws
/// for any policy, so two policies' numbers compare on equal terms). With
/// `labels`, each frame's prompt carries its advantage label (no dropout);
/// without, the plain instruction. Reads the frozen tower's tokens from
/// `cache` when given.
pub fn validation_loss(
    store: &FrameStore,
    frames: &[usize],
    tok: &WordTokenizer,
    policy: &MiniPi05,
    labels: Option<&[bool]>,
    cache: Option<&TokenCache>,
    seed: u64,
) -> Result<f64> {
    use rand::SeedableRng;
    if frames.is_empty() {
        bail!("no frames to validate on");
    }
    let dev = Device::Cpu;
    let cfg = policy.config();
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let ep = store.layout.episode_of_frames();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut sum = 0.0;
    for chunk in frames.chunks(256) {
        let prompts: Vec<String> = chunk
            .iter()
            .map(|&f| {
                let task = &store.episodes[ep[f]].instruction;
                let label = labels.map(|l| {
                    if l[f] {
                        AdvantageLabel::Positive
                    } else {
                        AdvantageLabel::Negative
                    }
                });
                prompt(task, label)
            })
            .collect();
        let obs = frame_batch(store, chunk, cfg.cameras, &prompts, tok, cache)?;
        let actions = store.chunk_tensor(chunk, h, &dev)?;
        let (noise, t) = flow_inputs(&mut rng, chunk.len(), h, a, &dev)?;
        let prefix = policy.prefix(&obs)?;
        let loss = policy.loss_with_cache(&prefix, &actions, &noise, &t)?;
        sum += f64::from(loss.to_scalar::<f32>()?) * chunk.len() as f64;
    }
    Ok(sum / frames.len() as f64)
}

/// Copies every variable of `src` into the same-named variable of `dst`.
pub fn copy_varmap(src: &VarMap, dst: &VarMap) -> Result<()> {
    let s = src.data().lock().expect("VarMap lock");
    let d = dst.data().lock().expect("VarMap lock");
    for (name, var) in d.iter() {
        let Some(v) = s.get(name) else {
            bail!("weights: `{name}` is missing from the source");
        };
        var.set(v.as_tensor())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn label_dropout_rate_is_within_tolerance() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let n = 20_000;
        let mut dropped = 0;
        for i in 0..n {
            let p = advantage_prompt("push the block", i % 2 == 0, 0.3, &mut rng);
            if p == "push the block" {
                dropped += 1;
            } else if i % 2 == 0 {
                assert_eq!(p, "push the block Advantage: positive");
            } else {
                assert_eq!(p, "push the block Advantage: negative");
            }
        }
        // Binomial(20000, 0.3): sd = 65, so ±4 sd is ±0.013.
        let rate = dropped as f64 / n as f64;
        assert!((rate - 0.3).abs() < 0.013, "dropout rate {rate}");
        for (p, want) in [(0.0, 0), (1.0, 100)] {
            let d = (0..100)
                .filter(|_| advantage_prompt("t", true, p, &mut rng) == "t")
                .count();
            assert_eq!(d, want, "dropout {p}");
        }
    }
}
