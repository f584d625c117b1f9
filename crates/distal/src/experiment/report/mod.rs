//! The run's report: `report.json` (every number, machine-readable),
//! `report.md` (the paper's tables with this run's measurements) and the
//! figures, built from a run's [`RunOutputs`]:
//!
//! * [`statistics`]: success rates over training runs × test episodes with two-way bootstrap CIs, Table III
//!   rows, label summaries, mean AUROCs;
//! * [`claims`]: the paper's claims beside this run's numbers;
//! * [`markdown`]: `report.md` and the terminal summary;
//! * [`figures`] (drawn with [`plots`]): the PNG figures.

pub mod claims;
pub mod figures;
pub mod markdown;
pub mod plots;
pub mod premises;
pub mod statistics;

use std::collections::BTreeMap;

use anyhow::Result;
use serde::{Deserialize, Serialize};

pub use claims::{Claim, claims};
pub use figures::matched_episodes;
pub use markdown::terminal_summary;
pub use premises::{Premise, Status};
pub use statistics::Comparison;
use statistics::{comparisons, conditioning_gaps, label_brief, mean_aurocs, policy_result};

use super::config::ExperimentConfig;
use super::outputs::{
    ArmResult, AurocCell, LabelBrief, PolicyResult, RoundResult, RunOutputs, StageTiming,
    SweepPoint, TrainSummary, VariantCount,
};
use crate::json::write_json;
use crate::pipeline::rollout::VariantRecord;

/// `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// distal's version.
    pub version: String,
    /// `git rev-parse HEAD` where the run started, if it is a git checkout.
    pub git_commit: Option<String>,
    /// The full configuration.
    pub config: ExperimentConfig,
    /// Seeds: the master seed, the held-out seed index that picks the CFG
    /// weight, and the test seed indices.
    pub seeds: BTreeMap<String, serde_json::Value>,
    /// Stage timings of the invocation that wrote this report.
    pub timings: Vec<StageTiming>,
    /// Seconds of the stages that ran (not reused).
    pub seconds_run: f64,
    /// Demonstrations: frames.
    pub demo_frames: usize,
    /// Base behaviour cloning.
    pub base_training: TrainSummary,
    /// The pretrained artifact the base was loaded from, if it was (its
    /// manifest: key, demonstrations' hash, machine, commit).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_pretrained: Option<crate::experiment::pretrained::BaseManifest>,
    /// Base success per deployment variant.
    pub deployment: Vec<VariantCount>,
    /// Base success on each clean task in deployment, and whether it lies in
    /// the 40–80% the protocol aims for.
    pub base_success_clean: BTreeMap<String, (f64, bool)>,
    /// Tables I and II: every AUROC cell.
    pub failure_prediction: Vec<AurocCell>,
    /// Mean AUROC over the three columns, per detector and level.
    pub failure_prediction_mean: BTreeMap<String, BTreeMap<String, Option<f64>>>,
    /// Seconds each detector took.
    pub detector_seconds: BTreeMap<String, f64>,
    /// Labels of DistAL and RECAP.
    pub labels: BTreeMap<String, LabelBrief>,
    /// Fine-tune trainings.
    pub finetunes: BTreeMap<String, TrainSummary>,
    /// Table III.
    pub evaluation: BTreeMap<String, PolicyResult>,
    /// The policy's prompt length in tokens (from the data: the longest
    /// instruction plus the advantage label).
    #[serde(default)]
    pub prompt_len: usize,
    /// How often DistAL's and RECAP's labels agree, per task.
    #[serde(default)]
    pub label_agreement: BTreeMap<String, f64>,
    /// "Can this run test the paper?": the premises the claims rest on.
    #[serde(default)]
    pub premises: Vec<Premise>,
    /// Each conditioned policy prompted "Advantage: positive" against the
    /// same episodes prompted "Advantage: negative".
    #[serde(default)]
    pub conditioning_gaps: Vec<Comparison>,
    /// Paired comparisons of the policies on the same test episodes
    /// (DistAL − base, DistAL − RECAP, RECAP − base, DistAL − SFT).
    #[serde(default)]
    pub comparisons: Vec<Comparison>,
    /// The paper's claims beside what this run measured.
    #[serde(default)]
    pub claims: Vec<Claim>,
    /// Beyond the paper: the reward ablations (first row: DistAL).
    #[serde(default)]
    pub ablations: Vec<ArmResult>,
    /// Beyond the paper: rounds of advantage conditioning (first row:
    /// round 1).
    #[serde(default)]
    pub rounds: Vec<RoundResult>,
    /// Beyond the paper: the demonstration-count sweep.
    #[serde(default)]
    pub sweep: Vec<SweepPoint>,
}

pub(crate) fn git_commit() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Builds the report of a finished run.
pub fn build(o: &RunOutputs) -> Report {
    let cfg = &o.cfg;
    let mut seeds = BTreeMap::new();
    seeds.insert("master".into(), serde_json::json!(cfg.seed));
    seeds.insert("held_out".into(), serde_json::json!(0));
    seeds.insert(
        "test".into(),
        serde_json::json!((1..=cfg.eval.seeds).collect::<Vec<_>>()),
    );
    let base_success_clean = o
        .deploy_counts
        .iter()
        .filter(|c| !c.is_perturbed())
        .map(|c| {
            let r = c.successes as f64 / c.episodes.max(1) as f64;
            (c.variant.clone(), (r, (0.4..=0.8).contains(&r)))
        })
        .collect();
    let mut labels = BTreeMap::new();
    labels.insert("distal".into(), label_brief(&o.distal, &o.deploy));
    labels.insert("recap".into(), label_brief(&o.recap, &o.deploy));
    let mut report = Report {
        version: env!("CARGO_PKG_VERSION").into(),
        git_commit: git_commit(),
        config: cfg.clone(),
        seeds,
        timings: o.timings.clone(),
        seconds_run: o
            .timings
            .iter()
            .filter(|t| !t.reused)
            .fold(0.0, |a, t| a + t.seconds),
        demo_frames: o.demo_frames,
        base_training: o.base_train.without_losses(),
        base_pretrained: o.base_pretrained.clone(),
        deployment: o.deploy_counts.clone(),
        base_success_clean,
        failure_prediction: o.auroc.clone(),
        failure_prediction_mean: mean_aurocs(&o.auroc),
        detector_seconds: o.scores.seconds.clone(),
        labels,
        finetunes: o
            .finetunes
            .iter()
            .map(|(n, t)| (n.clone(), t.without_losses()))
            .collect(),
        evaluation: o
            .evals
            .iter()
            .map(|e| (e.policy.clone(), policy_result(e, cfg)))
            .collect(),
        ablations: o.ablations.clone(),
        rounds: o.rounds.clone(),
        sweep: o.sweep.clone(),
        prompt_len: cfg.prompt_len().unwrap_or_default(),
        label_agreement: premises::label_agreement(
            &o.distal.labels,
            &o.recap.labels,
            &o.deploy.layout.episode_of_frames(),
            |e| o.deploy.episodes[e].task_kind.clone(),
        ),
        premises: Vec::new(),
        conditioning_gaps: conditioning_gaps(&o.evals, cfg),
        comparisons: comparisons(&o.evals, cfg),
        claims: Vec::new(),
    };
    report.premises = premises::premises(&report);
    report.claims = claims(&report);
    report
}

/// Writes report.json, report.md and the figures into the run directory.
pub fn write(o: &RunOutputs, r: &Report) -> Result<()> {
    let root = &o.root;
    write_json(&root.join("report.json"), r)?;
    figures::figures(o, r)?;
    let md = markdown::report_markdown(r);
    distal_core::atomic::write(&root.join("report.md"), md.as_bytes())?;
    Ok(())
}
