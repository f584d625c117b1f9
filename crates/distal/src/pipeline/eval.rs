//! Evaluation of a policy on the benchmark (the paper's Table III
//! protocol): episodes on every variant over several test seeds, run in
//! lockstep; a conditioned policy first sweeps its CFG weight on a held-out
//! seed and uses the best one on the test seeds.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Result, bail};
use distal_nn::mini_pi05::MiniPi05;
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer};
use distal_sim::{EnvConfig, Variant};
use serde::{Deserialize, Serialize};

use super::policy_train::PolicyFiles;
use super::rollout::{RolloutConfig, VariantRecord, episode_plan, run_episodes};
use crate::progress;

/// Episode seeds of the evaluation, offset from `master seed × 10⁷` so that
/// they never meet the demonstrations' or the deployment's
/// (docs/EXPERIMENT.md).
pub const EVAL_SEEDS: u64 = 2_000_000;

/// How policies are evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EvalConfig {
    /// Test seeds (each runs `episodes_per_variant` episodes per variant).
    pub seeds: usize,
    /// Episodes per variant and seed.
    pub episodes_per_variant: usize,
    /// When positive, replaces `episodes_per_variant`: this many episodes
    /// per task and seed, spread round-robin over the task's variants (the
    /// paper's "50 episodes per task").
    pub episodes_per_task: usize,
    /// CFG weights swept on the held-out seed for RECAP and DistAL.
    pub guidance: Vec<f64>,
    /// When positive, the held-out seed runs this many episodes per task
    /// (dealt round-robin over the task's variants) for each swept weight,
    /// instead of the test seeds' count; 0 = the same count as a test seed.
    /// The sweep only picks w, so it can be smaller than a test seed.
    pub sweep_episodes_per_task: usize,
    /// Evaluate the perturbed variants too (not only the clean tasks).
    pub perturbed: bool,
    /// Also run a conditioned policy's test seeds prompted "Advantage:
    /// negative" (same episodes, same CFG weight): conditioning that works
    /// shows a gap between the two.
    pub negative_prompt: bool,
    /// How policies are run (its `guidance`, `label` and `seed` are set
    /// per policy and seed).
    pub rollout: RolloutConfig,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            seeds: 3,
            episodes_per_variant: 50,
            episodes_per_task: 0,
            guidance: vec![1.0, 1.5, 2.0, 2.5],
            sweep_episodes_per_task: 0,
            perturbed: true,
            negative_prompt: true,
            rollout: RolloutConfig::default(),
        }
    }
}

/// Where policies are evaluated: the settings and the benchmark run's
/// variants, master seed and cameras.
pub struct EvalSetup<'a> {
    /// The evaluation settings.
    pub cfg: &'a EvalConfig,
    /// The variants, in table order (clean only unless `cfg.perturbed`).
    pub variants: Vec<Variant>,
    /// The master seed (episode seeds, sampling noise).
    pub seed: u64,
    /// Camera image side, pixels.
    pub image_size: u32,
    /// The benchmark's privileged observation mode (see
    /// [`RolloutConfig::privileged_layout`]).
    pub privileged_layout: bool,
}

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalEpisode {
    /// Seed index (0 is the held-out seed that picks the CFG weight).
    pub seed: usize,
    /// Which training run of the policy played it (0 for a policy trained
    /// once; every training run plays the same episodes).
    #[serde(default)]
    pub train_seed: usize,
    /// CFG weight.
    pub guidance: f64,
    /// Variant name.
    pub variant: String,
    /// The episode's environment seed: with the variant, the episode's key,
    /// shared by every policy evaluated with the same configuration (what
    /// pairs their outcomes).
    #[serde(default)]
    pub episode_seed: u64,
    /// Success.
    pub success: bool,
}

impl VariantRecord for EvalEpisode {
    fn variant_name(&self) -> &str {
        &self.variant
    }
}

/// A policy's evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalFile {
    /// Policy name.
    pub policy: String,
    /// Whether the prompt carried "Advantage: positive".
    pub conditioned: bool,
    /// Held-out success rate per swept CFG weight (conditioned policies).
    pub sweep: Vec<(f64, f64)>,
    /// The weight used on the test seeds.
    pub guidance: f64,
    /// Every episode (held-out and test).
    pub episodes: Vec<EvalEpisode>,
    /// A conditioned policy's test episodes prompted "Advantage: negative"
    /// at the same weight (with `negative_prompt`; empty otherwise).
    #[serde(default)]
    pub negative: Vec<EvalEpisode>,
}

impl EvalSetup<'_> {
    /// The episodes of evaluation seed `seed` (0: the held-out seed, which
    /// runs `sweep_episodes_per_task` per task when that is set).
    fn episodes(&self, seed: usize) -> Vec<(Variant, u64)> {
        let cfg = self.cfg;
        let vars = &self.variants;
        let (per_variant, per_task) = if seed == 0 && cfg.sweep_episodes_per_task > 0 {
            (0, cfg.sweep_episodes_per_task)
        } else {
            (cfg.episodes_per_variant, cfg.episodes_per_task)
        };
        episode_plan(vars, per_variant, per_task)
            .into_iter()
            .map(|(vi, i)| {
                (
                    vars[vi],
                    self.seed * 10_000_000
                        + EVAL_SEEDS
                        + seed as u64 * 100_000
                        + vi as u64 * 1000
                        + i as u64,
                )
            })
            .collect()
    }

    /// Runs the evaluation episodes of `seeds` (seed indices) in one batch
    /// of lockstep environments, with CFG weight `guidance` and prompt
    /// `label`.
    fn run(
        &self,
        policy: &MiniPi05,
        tok: &WordTokenizer,
        seeds: &[usize],
        guidance: f64,
        label: Option<AdvantageLabel>,
        pb: &indicatif::ProgressBar,
    ) -> Result<Vec<EvalEpisode>> {
        let mut eps = Vec::new();
        let mut seed_of = HashMap::new();
        for &seed in seeds {
            for e in self.episodes(seed) {
                seed_of.insert(e.1, seed);
                eps.push(e);
            }
        }
        // Every episode draws its noise from its own (variant, episode seed)
        // stream, so batching the seeds together changes nothing per episode.
        let rc = RolloutConfig {
            guidance,
            label,
            seed: self.seed,
            privileged_layout: self.privileged_layout,
            ..self.cfg.rollout.clone()
        };
        let cams = policy.config().cameras;
        let env_cfg = EnvConfig {
            image_size: self.image_size,
            wrist_size: self.image_size,
            wrist_cameras: cams - 1,
        };
        let start = pb.position();
        let s = run_episodes(policy, tok, &eps, env_cfg, &rc, false, |_| Ok(()), &|n| {
            pb.set_position(start + n as u64)
        })?;
        let mut out: Vec<EvalEpisode> = s
            .into_iter()
            .map(|s| EvalEpisode {
                seed: seed_of[&s.seed],
                train_seed: 0,
                guidance,
                variant: s.variant,
                episode_seed: s.seed,
                success: s.success,
            })
            .collect();
        // Completion order depends on episode lengths; keep a stable order.
        out.sort_by_key(|e| (e.seed, e.episode_seed));
        Ok(out)
    }
}

/// Evaluates the policy trained in `dirs` (one directory per training
/// run, see [`PolicyFiles`]) as `name`. Every training run plays the same
/// episodes (a crossed design: runs × episodes). A conditioned policy
/// ("Advantage: positive") sweeps the CFG weights on the held-out seed 0,
/// pooling its training runs' successes, and uses the best weight on the
/// test seeds 1..=seeds.
pub fn evaluate(
    setup: &EvalSetup<'_>,
    name: &str,
    dirs: &[PathBuf],
    conditioned: bool,
) -> Result<EvalFile> {
    if dirs.is_empty() {
        bail!("evaluating {name}: no trained policy");
    }
    let cfg = setup.cfg;
    let policies = dirs
        .iter()
        .map(|d| PolicyFiles::load(d).map(|(_, p, t)| (p, t)))
        .collect::<Result<Vec<_>>>()?;
    let runs = policies.len();
    let per_seed = setup.episodes(1).len();
    let sweeps = if conditioned {
        cfg.guidance.len() * setup.episodes(0).len()
    } else {
        0
    };
    let negative = conditioned && cfg.negative_prompt;
    let passes = if negative { 2 } else { 1 };
    let pb = progress::bar(
        (runs * (sweeps + passes * cfg.seeds * per_seed)) as u64,
        &format!("eval {name}"),
    );
    let label = conditioned.then_some(AdvantageLabel::Positive);
    // `seeds` played by every training run, each episode tagged with its run.
    let play =
        |seeds: &[usize], w: f64, label: Option<AdvantageLabel>| -> Result<Vec<EvalEpisode>> {
            let mut out = Vec::new();
            for (j, (policy, tok)) in policies.iter().enumerate() {
                let mut e = setup.run(policy, tok, seeds, w, label, &pb)?;
                e.iter_mut().for_each(|e| e.train_seed = j);
                out.extend(e);
            }
            Ok(out)
        };
    let mut episodes = Vec::new();
    let mut sweep = Vec::new();
    let mut guidance = 1.0;
    if conditioned {
        let mut best = f64::NEG_INFINITY;
        for &w in &cfg.guidance {
            let e = play(&[0], w, label)?;
            let rate = e.iter().filter(|e| e.success).count() as f64 / e.len().max(1) as f64;
            sweep.push((w, rate));
            if rate > best {
                best = rate;
                guidance = w;
            }
            episodes.extend(e);
        }
    }
    let test: Vec<usize> = (1..=cfg.seeds).collect();
    episodes.extend(play(&test, guidance, label)?);
    let negative = if negative {
        play(&test, guidance, Some(AdvantageLabel::Negative))?
    } else {
        Vec::new()
    };
    pb.finish_and_clear();
    Ok(EvalFile {
        policy: name.into(),
        conditioned,
        sweep,
        guidance,
        episodes,
        negative,
    })
}
