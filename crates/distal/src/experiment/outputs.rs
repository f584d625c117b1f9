//! Every result record of a run: what the stages write into their
//! directories (`train.json`, `counts.json`, `labels.json`, `eval.json`, …),
//! what the studies and the report derive from them, and [`RunOutputs`],
//! all of a run read back.
//!
//! This module runs no stage: it holds plain records and their small
//! constructors, so that the stages, the studies and the report all read
//! it and none of them reads another. The records a pipeline function
//! returns are defined beside it (the pipeline sits below the experiment)
//! and re-exported here: [`DetectorScores`], [`AurocCell`], [`EvalFile`],
//! [`EvalEpisode`].

use std::collections::BTreeMap;
use std::path::PathBuf;

use distal_sim::Variant;
use distal_sim::record::EpisodeSummary;
use serde::{Deserialize, Serialize};

use super::config::ExperimentConfig;
pub use crate::pipeline::auroc::AurocCell;
pub use crate::pipeline::detect::DetectorScores;
pub use crate::pipeline::eval::{EvalEpisode, EvalFile};
use crate::pipeline::frames::FrameStore;
use crate::pipeline::labels::{LabelRun, ValidationRun};
use crate::pipeline::rollout::VariantRecord;

/// The four policies of Table III, in order.
pub const POLICIES: [&str; 4] = ["base", "sft", "recap", "distal"];

/// How one stage went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTiming {
    /// Stage name.
    pub stage: String,
    /// Seconds it took when it ran.
    pub seconds: f64,
    /// Whether this invocation reused it (`--resume`).
    pub reused: bool,
}

/// What a policy training recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    /// Frames trained on.
    pub frames: usize,
    /// Optimiser steps.
    pub steps: usize,
    /// Wall-clock seconds of training.
    pub seconds: f64,
    /// Steps per second.
    pub steps_per_second: f64,
    /// Mean loss of the first and the last 10% of steps.
    pub loss_start: f64,
    /// See `loss_start`.
    pub loss_end: f64,
    /// Loss per step (left out of the report).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub losses: Vec<f64>,
    /// A fine-tune's loss on the held-out deployment episodes, beside the
    /// base policy's on the same frames and draws.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<HeldOutLoss>,
    /// A fine-tune's other training runs (`finetune.seeds` > 1), run 1
    /// onwards; this summary is run 0's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub seeds: Vec<TrainSummary>,
}

/// A fine-tune's flow-matching loss on held-out deployment episodes and the
/// base policy's on the same frames, noise and flow times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldOutLoss {
    /// Held-out episodes (those of them the fine-tune would have trained on:
    /// SFT's are the successful ones).
    pub episodes: usize,
    /// Their frames.
    pub frames: usize,
    /// The fine-tune's loss (with each frame's advantage label in the
    /// prompt for RECAP and DistAL).
    pub loss: f64,
    /// The base policy's loss (plain prompt).
    pub base_loss: f64,
}

/// Mean of the first and of the last 10% (at least one) of `v`.
pub fn head_tail_means(v: &[f64]) -> (f64, f64) {
    let n = v.len();
    if n == 0 {
        // Not -0, the sum of nothing.
        return (0.0, 0.0);
    }
    let w = (n / 10).max(1).min(n);
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len().max(1) as f64;
    (mean(&v[..w]), mean(&v[n - w..]))
}

impl TrainSummary {
    /// The summary of a training on `frames` frames with these per-step
    /// `losses`, which took `seconds`.
    pub fn new(frames: usize, losses: Vec<f64>, seconds: f64) -> Self {
        let (loss_start, loss_end) = head_tail_means(&losses);
        Self {
            frames,
            steps: losses.len(),
            seconds,
            steps_per_second: losses.len() as f64 / seconds.max(1e-9),
            loss_start,
            loss_end,
            losses,
            validation: None,
            seeds: Vec::new(),
        }
    }

    /// The same summary without the per-step losses (for the report).
    pub fn without_losses(&self) -> Self {
        Self {
            losses: Vec::new(),
            seeds: self.seeds.iter().map(Self::without_losses).collect(),
            ..self.clone()
        }
    }
}

/// Per-variant success counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VariantCount {
    /// Variant name.
    pub variant: String,
    /// Episodes.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
}

impl VariantRecord for VariantCount {
    fn variant_name(&self) -> &str {
        &self.variant
    }
}

impl VariantCount {
    /// The counts of `summaries` for each variant of `order`, in that order.
    pub fn tally(summaries: &[EpisodeSummary], order: &[Variant]) -> Vec<Self> {
        order
            .iter()
            .map(|v| {
                let name = v.to_string();
                let of: Vec<&EpisodeSummary> =
                    summaries.iter().filter(|s| s.variant == name).collect();
                Self {
                    episodes: of.len(),
                    successes: of.iter().filter(|s| s.success).count(),
                    variant: name,
                }
            })
            .collect()
    }

    /// The success rate over all of `counts`.
    pub fn success_rate(counts: &[Self]) -> f64 {
        let (s, n) = counts
            .iter()
            .fold((0, 0), |(s, n), c| (s + c.successes, n + c.episodes));
        s as f64 / n.max(1) as f64
    }
}

/// What a labels stage saves: every per-frame array and the summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelFile {
    /// Rewards.
    pub rewards: Vec<f64>,
    /// Normalised returns in [-1, 0].
    pub returns: Vec<f64>,
    /// Value-net predictions.
    pub values: Vec<f64>,
    /// Advantages.
    pub advantages: Vec<f64>,
    /// Labels (true = positive).
    pub labels: Vec<bool>,
    /// Thresholds and positive fractions.
    pub summary: distal_core::advantage::LabelSummary,
    /// Value-net training losses.
    pub losses: Vec<f64>,
    /// The value net's held-out split and early stopping.
    #[serde(default)]
    pub validation: Option<ValidationRun>,
}

impl From<LabelRun> for LabelFile {
    fn from(r: LabelRun) -> Self {
        Self {
            rewards: r.rewards,
            returns: r.returns.returns,
            values: r.values,
            advantages: r.advantages,
            labels: r.labels.labels,
            summary: r.labels.summary,
            losses: r.losses,
            validation: r.validation,
        }
    }
}

/// A policy's success on a set of test episodes, played by each of its
/// training runs (made by `SuccessStat::of_outcomes`, in the report's
/// statistics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuccessStat {
    /// Mean over training runs × episodes.
    pub mean: f64,
    /// The 95% percentile interval of the two-way bootstrap (training runs
    /// and episodes resampled; with one training run, episodes only).
    pub ci95: [f64; 2],
    /// Success rate of each training run.
    pub per_seed: Vec<f64>,
    /// Episodes behind the numbers (each played by every training run).
    pub episodes: usize,
}

/// One policy's row of Table III.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyResult {
    /// CFG weight used on the test seeds.
    pub guidance: f64,
    /// Held-out success per swept weight.
    pub sweep: Vec<(f64, f64)>,
    /// Clean tasks, one by one.
    pub per_task: BTreeMap<String, SuccessStat>,
    /// Perturbation kinds, over all tasks.
    pub per_perturbation: BTreeMap<String, SuccessStat>,
    /// Every clean task.
    pub clean: SuccessStat,
    /// Every perturbed variant.
    pub perturbed: Option<SuccessStat>,
    /// Everything evaluated.
    pub all: SuccessStat,
}

/// The labels of one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelBrief {
    /// Thresholds and positive fractions.
    pub summary: distal_core::advantage::LabelSummary,
    /// Value-net loss, first and last 10% of steps.
    pub value_loss: [f64; 2],
    /// Mean |V − G| over frames.
    pub value_mae: f64,
    /// The value net's held-out split: validation MAE and loss of the kept
    /// weights, the constant baseline's MAE, the curve.
    #[serde(default)]
    pub validation: Option<ValidationRun>,
    /// Mean reward per frame of successful and of failed episodes.
    pub mean_reward: [f64; 2],
    /// Positive-label fraction in successful and in failed episodes.
    pub positive_fraction: [f64; 2],
}

/// One DistAL arm of the ablation study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmResult {
    /// The ablation (`distal` for the paper's arm).
    pub arm: String,
    /// What it changes.
    pub change: String,
    /// Its labels.
    pub labels: LabelBrief,
    /// CFG weight chosen on the held-out seed.
    pub guidance: f64,
    /// Test success on the clean tasks.
    pub clean: SuccessStat,
    /// Test success on the perturbed variants, if evaluated.
    pub perturbed: Option<SuccessStat>,
}

/// One round of advantage conditioning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundResult {
    /// 1 = the paper's round (deployment of the base policy).
    pub round: usize,
    /// Success of this round's deployment rollouts (of the previous round's
    /// policy; the base policy in round 1), over every variant.
    pub deploy_success: f64,
    /// Deployment episodes the round's labels and fine-tune used (all
    /// rounds so far).
    pub episodes: usize,
    /// Its labels.
    pub labels: LabelBrief,
    /// CFG weight chosen on the held-out seed.
    pub guidance: f64,
    /// Test success on the clean tasks.
    pub clean: SuccessStat,
    /// Test success on the perturbed variants, if evaluated.
    pub perturbed: Option<SuccessStat>,
}

/// One point of the demonstration-count sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepPoint {
    /// Demonstrations per task.
    pub demos: usize,
    /// Base success in deployment on the clean tasks.
    pub base_deploy_clean: f64,
    /// Test success on the clean tasks of each policy (base, sft, recap,
    /// distal).
    pub clean: BTreeMap<String, SuccessStat>,
    /// The same on the perturbed variants, if evaluated.
    pub perturbed: BTreeMap<String, SuccessStat>,
    /// Its run directory, relative to the main run.
    pub dir: String,
}

/// Everything a run produced, read back from its stage directories. The
/// run directory stays locked while this value lives (so that its report
/// is written under the lock); drop it before running on the same
/// directory again.
pub struct RunOutputs {
    /// The configuration.
    pub cfg: ExperimentConfig,
    /// The run directory.
    pub root: PathBuf,
    /// The run directory's lock.
    pub lock: std::sync::Arc<super::manifest::RunLock>,
    /// Stage timings of this invocation.
    pub timings: Vec<StageTiming>,
    /// Base training.
    pub base_train: TrainSummary,
    /// The pretrained artifact the base was loaded from (None: trained in
    /// this run).
    pub base_pretrained: Option<super::pretrained::BaseManifest>,
    /// Demonstration dataset (frames, episodes).
    pub demo_frames: usize,
    /// Deployment success per variant.
    pub deploy_counts: Vec<VariantCount>,
    /// The deployment set.
    pub deploy: FrameStore,
    /// Detector scores.
    pub scores: DetectorScores,
    /// AUROC cells.
    pub auroc: Vec<AurocCell>,
    /// DistAL labels.
    pub distal: LabelFile,
    /// RECAP labels.
    pub recap: LabelFile,
    /// Fine-tune trainings.
    pub finetunes: Vec<(String, TrainSummary)>,
    /// Evaluations in [`POLICIES`] order.
    pub evals: Vec<EvalFile>,
    /// The ablation study (empty when off; the first row is DistAL).
    pub ablations: Vec<ArmResult>,
    /// The rounds study (empty when off; the first row is round 1).
    pub rounds: Vec<RoundResult>,
    /// The demonstration-count sweep (empty when off).
    pub sweep: Vec<SweepPoint>,
}
