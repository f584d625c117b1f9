//! The run's report: `report.json` (every number, machine-readable),
//! `report.md` (the paper's tables with this run's measurements) and the
//! figures.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::manifest::write_json;
use super::plots::{self, Line, TracePanel};
use super::{
    DETECTORS, EvalFile, POLICIES, RunOutputs, StageTiming, TrainSummary, VariantCount,
    head_tail_means,
};
use crate::pipeline::detect::AurocCell;

/// Two-sided 95% Student-t quantiles for 1..=30 degrees of freedom.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// Mean and 95% CI (Student t over seeds) of per-seed success rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuccessStat {
    /// Mean over seeds.
    pub mean: f64,
    /// `mean ± t·s/√n`, clipped to [0, 1]; `[mean, mean]` with one seed.
    pub ci95: [f64; 2],
    /// Success rate of each test seed.
    pub per_seed: Vec<f64>,
    /// Episodes behind the numbers.
    pub episodes: usize,
}

impl SuccessStat {
    /// From per-seed rates (and the episode count).
    pub fn from_rates(rates: Vec<f64>, episodes: usize) -> Self {
        let n = rates.len();
        let mean = rates.iter().sum::<f64>() / n.max(1) as f64;
        let half = if n >= 2 {
            let var = rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let t = T975.get(n - 2).copied().unwrap_or(1.96);
            t * (var / n as f64).sqrt()
        } else {
            0.0
        };
        Self {
            mean,
            ci95: [(mean - half).max(0.0), (mean + half).min(1.0)],
            per_seed: rates,
            episodes,
        }
    }
}

/// Success of one policy over the test seeds for the variants `keep` admits.
pub fn success_of(eval: &EvalFile, seeds: usize, keep: impl Fn(&str) -> bool) -> SuccessStat {
    let mut rates = Vec::new();
    let mut total = 0;
    for s in 1..=seeds {
        let eps: Vec<_> = eval
            .episodes
            .iter()
            .filter(|e| e.seed == s && keep(&e.variant))
            .collect();
        if eps.is_empty() {
            continue;
        }
        total += eps.len();
        rates.push(eps.iter().filter(|e| e.success).count() as f64 / eps.len() as f64);
    }
    SuccessStat::from_rates(rates, total)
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

/// One policy's row of Table III from its evaluation.
pub fn policy_result(eval: &EvalFile, cfg: &super::ExperimentConfig) -> PolicyResult {
    let seeds = cfg.eval.seeds;
    let per_task = cfg
        .tasks
        .iter()
        .map(|t| (t.clone(), success_of(eval, seeds, |v| v == t)))
        .collect();
    let per_perturbation = if cfg.eval.perturbed {
        cfg.perturbations
            .iter()
            .map(|k| {
                let pat = format!("/{k}/");
                (k.clone(), success_of(eval, seeds, |v| v.contains(&pat)))
            })
            .collect()
    } else {
        BTreeMap::new()
    };
    PolicyResult {
        guidance: eval.guidance,
        sweep: eval.sweep.clone(),
        per_task,
        per_perturbation,
        clean: success_of(eval, seeds, |v| !v.contains('/')),
        perturbed: cfg
            .eval
            .perturbed
            .then(|| success_of(eval, seeds, |v| v.contains('/'))),
        all: success_of(eval, seeds, |_| true),
    }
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
    /// Mean reward per frame of successful and of failed episodes.
    pub mean_reward: [f64; 2],
    /// Positive-label fraction in successful and in failed episodes.
    pub positive_fraction: [f64; 2],
}

/// `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// distal's version.
    pub version: String,
    /// `git rev-parse HEAD` where the run started, if it is a git checkout.
    pub git_commit: Option<String>,
    /// The full configuration.
    pub config: super::ExperimentConfig,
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
    /// The paper's claims beside what this run measured.
    #[serde(default)]
    pub claims: Vec<Claim>,
    /// Beyond the paper: the reward ablations (first row: DistAL).
    #[serde(default)]
    pub ablations: Vec<super::studies::ArmResult>,
    /// Beyond the paper: rounds of advantage conditioning (first row:
    /// round 1).
    #[serde(default)]
    pub rounds: Vec<super::studies::RoundResult>,
    /// Beyond the paper: the demonstration-count sweep.
    #[serde(default)]
    pub sweep: Vec<super::studies::SweepPoint>,
}

fn git_commit() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// The summary of labels `f` of the frames of `store`.
pub fn label_brief(
    f: &super::LabelFile,
    store: &crate::pipeline::frames::FrameStore,
) -> LabelBrief {
    // 0 for no frames (a float sum of nothing is -0).
    let mean = |s: &[f64]| {
        if s.is_empty() {
            0.0
        } else {
            s.iter().sum::<f64>() / s.len() as f64
        }
    };
    let ep = store.layout.episode_of_frames();
    let mut r = [Vec::new(), Vec::new()];
    let mut p = [Vec::new(), Vec::new()];
    for (t, &e) in ep.iter().enumerate() {
        let k = usize::from(!store.episodes[e].success);
        r[k].push(f.rewards[t]);
        p[k].push(if f.labels[t] { 1.0 } else { 0.0 });
    }
    let mae = f
        .values
        .iter()
        .zip(&f.returns)
        .map(|(v, g)| (v - g).abs())
        .sum::<f64>()
        / f.values.len().max(1) as f64;
    LabelBrief {
        summary: f.summary.clone(),
        value_loss: head_tail_means(&f.losses).into(),
        value_mae: mae,
        mean_reward: [mean(&r[0]), mean(&r[1])],
        positive_fraction: [mean(&p[0]), mean(&p[1])],
    }
}

fn mean_aurocs(cells: &[AurocCell]) -> BTreeMap<String, BTreeMap<String, Option<f64>>> {
    let mut out: BTreeMap<String, BTreeMap<String, Option<f64>>> = BTreeMap::new();
    for det in DETECTORS {
        for level in LEVELS {
            let v: Vec<f64> = cells
                .iter()
                .filter(|c| c.detector == det && c.level == level)
                .filter_map(|c| c.report.as_ref().ok().map(|r| r.auroc))
                .collect();
            let m = (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
            out.entry(det.to_string())
                .or_default()
                .insert(level.to_string(), m);
        }
    }
    out
}

const LEVELS: [&str; 3] = ["trajectory_mean", "trajectory_max", "timestep"];
const COLUMNS: [&str; 3] = ["visual", "hidden", "perturbed"];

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
        .filter(|c| !c.variant.contains('/'))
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
        claims: Vec::new(),
    };
    report.claims = claims(&report);
    report
}

/// One of the paper's claims and this run's verdict on it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Claim {
    /// What the paper claims.
    pub claim: String,
    /// The paper's own numbers.
    pub paper: String,
    /// What this run measured.
    pub measured: String,
    /// Whether the measured ordering agrees (None: not measurable here).
    pub holds: Option<bool>,
    /// For success-rate comparisons: whether the two 95% CIs overlap (the
    /// difference is then within seed-to-seed noise).
    pub ci_overlap: Option<bool>,
    /// The verdict in words.
    pub verdict: String,
}

fn verdict(holds: Option<bool>, ci_overlap: Option<bool>, tie: bool) -> String {
    match (holds, ci_overlap) {
        (None, _) => "not measurable here",
        _ if tie => "no difference",
        (Some(true), Some(true)) => "same direction, within the 95% CIs",
        (Some(false), Some(true)) => "opposite direction, within the 95% CIs",
        (Some(true), _) => "holds",
        (Some(false), _) => "does not hold",
    }
    .to_string()
}

fn rank_claim(
    r: &Report,
    level: &str,
    claim: &str,
    paper: &str,
    winner: &str,
    against: &[&str],
) -> Claim {
    let m = |d: &str| {
        r.failure_prediction_mean
            .get(d)
            .and_then(|x| x.get(level))
            .copied()
            .flatten()
    };
    let shown: Vec<String> = std::iter::once(winner)
        .chain(against.iter().copied())
        .map(|d| match m(d) {
            Some(v) => format!("{d} {v:.2}"),
            None => format!("{d} n/a"),
        })
        .collect();
    let holds = m(winner).and_then(|w| {
        let others: Vec<f64> = against.iter().filter_map(|d| m(d)).collect();
        (others.len() == against.len()).then(|| others.iter().all(|&o| w > o))
    });
    Claim {
        claim: claim.into(),
        paper: paper.into(),
        measured: format!("mean AUROC ({level}): {}", shown.join(", ")),
        holds,
        ci_overlap: None,
        verdict: verdict(holds, None, false),
    }
}

fn success_claim(r: &Report, claim: &str, paper: &str, better: &str, worse: &str) -> Claim {
    match (r.evaluation.get(better), r.evaluation.get(worse)) {
        (Some(b), Some(w)) => {
            let holds = Some(b.all.mean > w.all.mean);
            let overlap = Some(b.all.ci95[0] <= w.all.ci95[1] && w.all.ci95[0] <= b.all.ci95[1]);
            Claim {
                claim: claim.into(),
                paper: paper.into(),
                measured: format!(
                    "success over everything evaluated: {better} {}, {worse} {} ({:+.1} pts)",
                    pct(&b.all),
                    pct(&w.all),
                    100.0 * (b.all.mean - w.all.mean)
                ),
                holds,
                ci_overlap: overlap,
                verdict: verdict(holds, overlap, b.all.mean == w.all.mean),
            }
        }
        _ => Claim {
            claim: claim.into(),
            paper: paper.into(),
            measured: "not evaluated".into(),
            holds: None,
            ci_overlap: None,
            verdict: verdict(None, None, false),
        },
    }
}

/// The paper's claims (§V-A, §V-B) checked against this run's numbers.
pub fn claims(r: &Report) -> Vec<Claim> {
    let others = ["knn_post_lm", "mahalanobis", "vae", "variance"];
    vec![
        rank_claim(
            r,
            "trajectory_mean",
            "kNN on the pre-LM (encoder) features is the best failure predictor per trajectory",
            "0.82, ahead of the VAE (0.79), Mahalanobis (0.71) and post-LM kNN (0.57)",
            "knn_pre_lm",
            &others,
        ),
        rank_claim(
            r,
            "timestep",
            "kNN on the pre-LM features is the best failure predictor per timestep",
            "0.67, ahead of the VAE (0.65)",
            "knn_pre_lm",
            &others,
        ),
        rank_claim(
            r,
            "trajectory_mean",
            "post-LM features are far less reliable for kNN than pre-LM features",
            "0.57 vs 0.82",
            "knn_pre_lm",
            &["knn_post_lm"],
        ),
        rank_claim(
            r,
            "trajectory_mean",
            "kNN uses the encoder space better than a Mahalanobis fit",
            "0.82 vs 0.71",
            "knn_pre_lm",
            &["mahalanobis"],
        ),
        success_claim(
            r,
            "DistAL improves on the base policy",
            "78.4% vs 75.1% overall (+3.3)",
            "distal",
            "base",
        ),
        success_claim(
            r,
            "DistAL's dense reward beats RECAP's binary reward",
            "+1.2 points on both aggregates",
            "distal",
            "recap",
        ),
        success_claim(
            r,
            "DistAL beats success-filtered SFT",
            "DistAL is the strongest method on every aggregate",
            "distal",
            "sft",
        ),
        success_claim(
            r,
            "advantage conditioning itself (RECAP's binary reward) improves on the base policy",
            "most of DistAL's gain is shared by the binary-reward baseline",
            "recap",
            "base",
        ),
    ]
}

/// The claims as a markdown table.
pub fn claims_markdown(r: &Report) -> String {
    let mut md =
        String::from("| the paper claims | paper | this run | verdict |\n|---|---|---|---|\n");
    for c in &r.claims {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            c.claim, c.paper, c.measured, c.verdict
        );
    }
    md
}

fn opt_pct(s: Option<&SuccessStat>) -> String {
    s.map_or("–".into(), pct)
}

/// The label and success cells of a study row: positive fractions in
/// successes / failures, w, clean and perturbed success.
fn arm_cells(
    labels: &LabelBrief,
    guidance: f64,
    clean: &SuccessStat,
    perturbed: Option<&SuccessStat>,
) -> String {
    format!(
        "{:.1}% / {:.1}% | {guidance} | {} | {}",
        100.0 * labels.positive_fraction[0],
        100.0 * labels.positive_fraction[1],
        pct(clean),
        opt_pct(perturbed)
    )
}

/// The studies beyond the paper, as markdown sections (empty when none ran).
pub fn studies_markdown(r: &Report) -> String {
    let mut md = String::new();
    if !r.ablations.is_empty() {
        let _ = writeln!(md, "## Beyond the paper: reward ablations\n");
        let _ = writeln!(
            md,
            "Each arm changes one thing in DistAL's reward; labels, value net, fine-tune and evaluation are as in the DistAL row (same deployment set, same seeds). Success on the test seeds, mean with a 95% CI, in %.\n"
        );
        let _ = writeln!(
            md,
            "| arm | change | positive in successes / failures | w | clean | perturbed |\n|---|---|---|---|---|---|"
        );
        for a in &r.ablations {
            let cells = arm_cells(&a.labels, a.guidance, &a.clean, a.perturbed.as_ref());
            let _ = writeln!(md, "| {} | {} | {cells} |", a.arm, a.change);
        }
        md.push('\n');
    }
    if !r.rounds.is_empty() {
        let _ = writeln!(
            md,
            "## Beyond the paper: rounds of advantage conditioning\n"
        );
        let _ = writeln!(
            md,
            "Round r ≥ 2 deploys round r − 1's DistAL policy (\"Advantage: positive\", its chosen w), scores the new frames against the demonstrations, relabels every deployment episode so far with one value net and fine-tunes the base policy's action expert on all of them.\n"
        );
        let _ = writeln!(
            md,
            "| round | deployment success | episodes labelled | positive in successes / failures | w | clean | perturbed |\n|---|---|---|---|---|---|---|"
        );
        for x in &r.rounds {
            let cells = arm_cells(&x.labels, x.guidance, &x.clean, x.perturbed.as_ref());
            let _ = writeln!(
                md,
                "| {} | {:.0}% | {} | {cells} |",
                x.round,
                100.0 * x.deploy_success,
                x.episodes
            );
        }
        md.push('\n');
    }
    if !r.sweep.is_empty() {
        let _ = writeln!(md, "## Beyond the paper: base success sweep\n");
        let _ = writeln!(
            md,
            "The whole protocol once per demonstration count (each run's own report is in its directory). Clean-task success on the test seeds, in %; the gain is DistAL's mean minus the base policy's.\n"
        );
        let _ = writeln!(
            md,
            "| demos per task | base in deployment | base | SFT | RECAP | DistAL | DistAL − base | run |\n|---|---|---|---|---|---|---|---|"
        );
        for p in &r.sweep {
            let g = |k: &str| p.clean.get(k);
            let gain = match (g("distal"), g("base")) {
                (Some(d), Some(b)) => format!("{:+.0} pts", 100.0 * (d.mean - b.mean)),
                _ => "–".into(),
            };
            let _ = writeln!(
                md,
                "| {} | {:.0}% | {} | {} | {} | {} | {} | `{}` |",
                p.demos,
                100.0 * p.base_deploy_clean,
                opt_pct(g("base")),
                opt_pct(g("sft")),
                opt_pct(g("recap")),
                opt_pct(g("distal")),
                gain,
                p.dir
            );
        }
        md.push('\n');
    }
    md
}

fn pct(s: &SuccessStat) -> String {
    format!(
        "{:.0}% [{:.0}, {:.0}]",
        100.0 * s.mean,
        100.0 * s.ci95[0],
        100.0 * s.ci95[1]
    )
}

fn cell_text(c: Option<&AurocCell>) -> String {
    match c.map(|c| &c.report) {
        Some(Ok(r)) => format!(
            "{:.2} [{:.2}, {:.2}] ({}/{})",
            r.auroc, r.ci95[0], r.ci95[1], r.n_pos, r.n_neg
        ),
        Some(Err(e)) if e.contains("needs both") => "n/a (one class only)".into(),
        Some(Err(e)) => format!("n/a ({e})"),
        None => "n/a".into(),
    }
}

/// The AUROC tables as markdown.
pub fn auroc_markdown(r: &Report) -> String {
    let mut s = String::new();
    for (level, title) in [
        ("trajectory_mean", "per trajectory, mean over steps"),
        ("trajectory_max", "per trajectory, max over steps"),
        ("timestep", "per timestep"),
    ] {
        let _ = writeln!(
            s,
            "\n**AUROC {title}** (failure = positive; [95% bootstrap CI] (failed/successful items))\n"
        );
        let _ = writeln!(s, "| detector | visual | hidden | perturbed | mean |");
        let _ = writeln!(s, "|---|---|---|---|---|");
        for det in DETECTORS {
            let mut row = format!("| {det} |");
            for col in COLUMNS {
                let c = r
                    .failure_prediction
                    .iter()
                    .find(|c| c.detector == det && c.level == level && c.column == col);
                let _ = write!(row, " {} |", cell_text(c));
            }
            let m = r.failure_prediction_mean[det][level];
            let _ = write!(row, " {} |", m.map_or("n/a".into(), |m| format!("{m:.2}")));
            let _ = writeln!(s, "{row}");
        }
    }
    s
}

/// Table III as markdown.
pub fn success_markdown(r: &Report) -> String {
    let cfg = &r.config;
    let mut s = String::new();
    let mut head = "| policy | w |".to_string();
    let mut rule = "|---|---|".to_string();
    for t in &cfg.tasks {
        let _ = write!(head, " {t} |");
        rule.push_str("---|");
    }
    if cfg.eval.perturbed {
        for k in &cfg.perturbations {
            let _ = write!(head, " {k} |");
            rule.push_str("---|");
        }
    }
    head.push_str(" clean | all |");
    rule.push_str("---|---|");
    let _ = writeln!(s, "{head}\n{rule}");
    for p in POLICIES {
        let Some(res) = r.evaluation.get(p) else {
            continue;
        };
        let w = if res.sweep.is_empty() {
            "–".to_string()
        } else {
            format!("{}", res.guidance)
        };
        let mut row = format!("| {p} | {w} |");
        for t in &cfg.tasks {
            let _ = write!(row, " {} |", pct(&res.per_task[t]));
        }
        if cfg.eval.perturbed {
            for k in &cfg.perturbations {
                let _ = write!(row, " {} |", pct(&res.per_perturbation[k]));
            }
        }
        let _ = write!(row, " {} | {} |", pct(&res.clean), pct(&res.all));
        let _ = writeln!(s, "{row}");
    }
    s
}

/// Writes report.json, report.md and the figures into the run directory.
pub fn write(o: &RunOutputs, r: &Report) -> Result<()> {
    let root = &o.root;
    write_json(&root.join("report.json"), r)?;
    figures(o, r)?;
    let cfg = &r.config;
    let mut md = String::new();
    let _ = writeln!(md, "# distal experiment — preset `{}`\n", cfg.preset);
    let _ = writeln!(
        md,
        "distal {} · commit {} · master seed {} · {:.0} s of stages run in this invocation\n",
        r.version,
        r.git_commit.as_deref().unwrap_or("unknown"),
        cfg.seed,
        r.seconds_run
    );
    let _ = writeln!(
        md,
        "Everything below was measured in this run; `report.json` holds every number and `config.toml` every setting.\n"
    );
    let _ = writeln!(md, "## Protocol and counts\n");
    let _ = writeln!(
        md,
        "* tasks: {}; perturbations (level {}): {}",
        cfg.tasks.join(", "),
        cfg.perturbation_level,
        cfg.perturbations.join(", ")
    );
    let _ = writeln!(
        md,
        "* demonstrations: {} successful expert episodes per task ({} frames)",
        cfg.demos.per_task, r.demo_frames
    );
    let b = &r.base_training;
    let _ = writeln!(
        md,
        "* base policy: behaviour cloning, {} steps × batch {} in {:.0} s ({:.1} steps/s), loss {:.3} → {:.3}",
        b.steps, cfg.bc.train.batch_size, b.seconds, b.steps_per_second, b.loss_start, b.loss_end
    );
    let count = |per_variant: usize, per_task: usize, what: &str| {
        if per_task > 0 {
            format!("{per_task} {what} per task, spread over its variants")
        } else {
            format!("{per_variant} {what} per variant")
        }
    };
    let _ = writeln!(
        md,
        "* deployment: {} of the base policy ({} variants, {} episodes)",
        count(
            cfg.deploy.episodes_per_variant,
            cfg.deploy.episodes_per_task,
            "rollouts"
        ),
        r.deployment.len(),
        r.deployment.iter().map(|c| c.episodes).sum::<usize>()
    );
    let _ = writeln!(
        md,
        "* evaluation: {} test seeds × {}{}; the CFG weight of RECAP and DistAL is chosen from {:?} on a held-out seed ({} per weight)",
        cfg.eval.seeds,
        count(
            cfg.eval.episodes_per_variant,
            cfg.eval.episodes_per_task,
            "episodes"
        ),
        if cfg.eval.perturbed {
            " (clean and perturbed)"
        } else {
            " (clean tasks)"
        },
        cfg.eval.guidance,
        if cfg.eval.sweep_episodes_per_task > 0 {
            count(0, cfg.eval.sweep_episodes_per_task, "episodes")
        } else {
            "as many episodes as a test seed".to_string()
        }
    );
    let _ = writeln!(md, "\n## Base policy in deployment\n");
    let _ = writeln!(md, "| variant | success |\n|---|---|");
    for c in &r.deployment {
        let _ = writeln!(md, "| {} | {}/{} |", c.variant, c.successes, c.episodes);
    }
    let off: Vec<String> = r
        .base_success_clean
        .iter()
        .filter(|(_, (_, ok))| !ok)
        .map(|(t, (s, _))| format!("{t} ({:.0}%)", 100.0 * s))
        .collect();
    if off.is_empty() {
        let _ = writeln!(
            md,
            "\nThe base policy's clean success lies in the intended 40–80% on every task."
        );
    } else {
        let _ = writeln!(
            md,
            "\nOutside the intended 40–80% base success: {}.",
            off.join(", ")
        );
    }
    let _ = writeln!(md, "\n## Failure prediction (Tables I and II)\n");
    let _ = writeln!(
        md,
        "Detectors fitted on the base policy's training frames (the demonstrations) and scored on every deployment frame{}. Columns: clean episodes of visual-failure tasks, clean episodes of hidden-failure tasks, perturbed episodes. Balanced sampling of up to {} failed and {} successful episodes per variant.",
        if cfg.detect.variance_stride > 1 {
            format!(
                " (the variance detector on every {}-th frame)",
                cfg.detect.variance_stride
            )
        } else {
            String::new()
        },
        cfg.detect.per_class,
        cfg.detect.per_class
    );
    md.push_str(&auroc_markdown(r));
    let _ = writeln!(md, "\n![detector scores](detectors.png)\n");
    let _ = writeln!(md, "## Rewards, values and labels\n");
    let _ = writeln!(
        md,
        "| method | positive | positive in successes | positive in failures | mean reward (success / failure) | value loss | mean abs(V − G) |\n|---|---|---|---|---|---|---|"
    );
    for (m, l) in &r.labels {
        let _ = writeln!(
            md,
            "| {m} | {:.1}% | {:.1}% | {:.1}% | {:.3} / {:.3} | {:.3} → {:.3} | {:.3} |",
            100.0 * l.summary.positive_fraction,
            100.0 * l.positive_fraction[0],
            100.0 * l.positive_fraction[1],
            l.mean_reward[0],
            l.mean_reward[1],
            l.value_loss[0],
            l.value_loss[1],
            l.value_mae
        );
    }
    let _ = writeln!(md, "\n![value function](values.png)\n");
    let _ = writeln!(md, "## Success rates (Table III)\n");
    let _ = writeln!(
        md,
        "Mean over {} test seeds with a 95% Student-t CI, in %. Fine-tunes train the action expert only, from the base policy, on the same deployment set.\n",
        cfg.eval.seeds
    );
    md.push_str(&success_markdown(r));
    for p in ["recap", "distal"] {
        if let Some(res) = r.evaluation.get(p) {
            let sw: Vec<String> = res
                .sweep
                .iter()
                .map(|(w, s)| format!("w={w}: {:.0}%", 100.0 * s))
                .collect();
            let _ = writeln!(
                md,
                "\n{p}: held-out sweep {} → w = {}",
                sw.join(", "),
                res.guidance
            );
        }
    }
    let _ = writeln!(md, "\n![success](success.png)\n");
    let _ = writeln!(md, "## The paper's claims and this run\n");
    let _ = writeln!(
        md,
        "Each claim beside what this run measured, whichever way it goes. The benchmark and its hyperparameters were not tuned to favour any method. Success comparisons whose 95% CIs overlap are within seed-to-seed noise.\n"
    );
    md.push_str(&claims_markdown(r));
    md.push('\n');
    md.push_str(&studies_markdown(r));
    let _ = writeln!(
        md,
        "## Timings\n\n| stage | seconds | reused |\n|---|---|---|"
    );
    for t in &r.timings {
        let _ = writeln!(
            md,
            "| {} | {:.1} | {} |",
            t.stage,
            t.seconds,
            if t.reused { "yes" } else { "" }
        );
    }
    distal_core::atomic::write(&root.join("report.md"), md.as_bytes())?;
    Ok(())
}

/// Up to `n` successful and `n` failed episodes, drawn in pairs from the
/// same variants (round robin over the variants that have both outcomes), so
/// that the two curves compare like with like; without such a variant, the
/// first `n` of each.
pub fn matched_episodes(
    episodes: &[distal_sim::record::EpisodeSummary],
    n: usize,
) -> (Vec<usize>, Vec<usize>) {
    let mut by_variant: BTreeMap<&str, (Vec<usize>, Vec<usize>)> = BTreeMap::new();
    for (e, ep) in episodes.iter().enumerate() {
        let slot = by_variant.entry(ep.variant.as_str()).or_default();
        if ep.success {
            slot.0.push(e);
        } else {
            slot.1.push(e);
        }
    }
    let mixed: Vec<&(Vec<usize>, Vec<usize>)> = by_variant
        .values()
        .filter(|(s, f)| !s.is_empty() && !f.is_empty())
        .collect();
    let (mut succ, mut fail) = (Vec::new(), Vec::new());
    let mut round = 0;
    while succ.len() < n && !mixed.is_empty() {
        let mut added = false;
        for (s, f) in &mixed {
            if succ.len() < n && round < s.len() && round < f.len() {
                succ.push(s[round]);
                fail.push(f[round]);
                added = true;
            }
        }
        if !added {
            break;
        }
        round += 1;
    }
    if succ.is_empty() {
        succ = (0..episodes.len())
            .filter(|&e| episodes[e].success)
            .take(n)
            .collect();
        fail = (0..episodes.len())
            .filter(|&e| !episodes[e].success)
            .take(n)
            .collect();
    }
    (succ, fail)
}

fn figures(o: &RunOutputs, r: &Report) -> Result<()> {
    let root: &Path = &o.root;
    let layout = &o.deploy.layout;
    let (succ, fail) = matched_episodes(&o.deploy.episodes, 10);
    let mut panels = Vec::new();
    for det in DETECTORS {
        let s = o.scores.get(det)?;
        let mut a = plots::mean_curve(&s, layout, &succ, 40);
        let mut b = plots::mean_curve(&s, layout, &fail, 40);
        plots::min_max(&mut a, &mut b);
        panels.push(TracePanel {
            title: det.to_string(),
            success: a,
            failed: b,
        });
    }
    plots::detector_traces(
        &root.join("detectors.png"),
        &panels,
        &format!(
            "detector scores along deployment rollouts ({} successful, {} failed, matched by variant)",
            succ.len(),
            fail.len()
        ),
    )?;
    let mut vpanels = Vec::new();
    for &e in succ.iter().take(2).chain(fail.iter().take(2)) {
        let range = layout.range(e);
        let pts = |v: &[f64]| {
            range
                .clone()
                .map(|t| ((t - range.start) as f64, v[t]))
                .collect::<Vec<_>>()
        };
        let ep = &o.deploy.episodes[e];
        vpanels.push((
            format!(
                "{} seed {} ({})",
                ep.variant,
                ep.seed,
                if ep.success { "success" } else { "failure" }
            ),
            vec![
                Line {
                    name: "DistAL V".into(),
                    points: pts(&o.distal.values),
                    dashed: false,
                    color: 0,
                },
                Line {
                    name: "DistAL G".into(),
                    points: pts(&o.distal.returns),
                    dashed: true,
                    color: 0,
                },
                Line {
                    name: "RECAP V".into(),
                    points: pts(&o.recap.values),
                    dashed: false,
                    color: 1,
                },
                Line {
                    name: "RECAP G".into(),
                    points: pts(&o.recap.returns),
                    dashed: true,
                    color: 1,
                },
            ],
        ));
    }
    plots::line_panels(
        &root.join("values.png"),
        &vpanels,
        (-1.05, 0.05),
        "step",
        "value / return",
    )?;
    let mut groups: Vec<String> = r.config.tasks.clone();
    if r.config.eval.perturbed {
        groups.push("perturbed".into());
    }
    let values: Vec<Vec<(f64, f64, f64)>> = groups
        .iter()
        .map(|g| {
            POLICIES
                .iter()
                .map(|p| {
                    let res = &r.evaluation[*p];
                    let s = if g == "perturbed" {
                        res.perturbed.clone()
                    } else {
                        res.per_task.get(g).cloned()
                    };
                    s.map_or((f64::NAN, f64::NAN, f64::NAN), |s| {
                        (s.mean, s.ci95[0], s.ci95[1])
                    })
                })
                .collect()
        })
        .collect();
    plots::grouped_bars(
        &root.join("success.png"),
        &groups,
        &POLICIES,
        &values,
        "success rate (mean over test seeds, 95% CI)",
    )?;
    Ok(())
}

/// The terminal summary: Table III and the mean AUROCs.
pub fn terminal_summary(r: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "failure prediction, mean AUROC over columns (trajectory mean / max / timestep):"
    );
    for det in DETECTORS {
        let m = &r.failure_prediction_mean[det];
        let f = |l: &str| m[l].map_or("  n/a".to_string(), |v| format!("{v:.2}"));
        let _ = writeln!(
            s,
            "  {det:<12} {} / {} / {}",
            f("trajectory_mean"),
            f("trajectory_max"),
            f("timestep")
        );
    }
    let _ = writeln!(
        s,
        "success rate over {} test seeds (mean [95% CI]):",
        r.config.eval.seeds
    );
    for p in POLICIES {
        if let Some(res) = r.evaluation.get(p) {
            let _ = writeln!(
                s,
                "  {p:<7} clean {:<18} all {}",
                pct(&res.clean),
                pct(&res.all)
            );
        }
    }
    let held = r.claims.iter().filter(|c| c.holds == Some(true)).count();
    let measurable = r.claims.iter().filter(|c| c.holds.is_some()).count();
    let _ = writeln!(
        s,
        "the paper's claims: {held} of {measurable} measurable ones hold in this run (report.md lists each)"
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matched_episodes_pair_within_variants() {
        let ep = |variant: &str, success: bool| distal_sim::record::EpisodeSummary {
            success,
            variant: variant.into(),
            task_kind: "push_block".into(),
            visibility: distal_sim::tasks::FailureVisibility::Visual,
            seed: 0,
            steps: 1,
            instruction: String::new(),
            canonical_instruction: String::new(),
            hidden: serde_json::Value::Null,
        };
        // `a` fails only, `b` and `c` have both outcomes.
        let eps = vec![
            ep("a", false),
            ep("b", true),
            ep("b", false),
            ep("c", false),
            ep("c", true),
            ep("b", true),
            ep("b", false),
        ];
        let (s, f) = matched_episodes(&eps, 10);
        assert_eq!(s, vec![1, 4, 5]);
        assert_eq!(f, vec![2, 3, 6]);
        let (s, f) = matched_episodes(&eps, 1);
        assert_eq!((s, f), (vec![1], vec![2]));
        let (s, f) = matched_episodes(&eps[..1], 5);
        assert_eq!((s, f), (vec![], vec![0]));
    }

    #[test]
    fn t_interval_matches_closed_form() {
        let s = SuccessStat::from_rates(vec![0.2, 0.4, 0.6], 30);
        assert!((s.mean - 0.4).abs() < 1e-12);
        // sd = 0.2, half = 4.303 · 0.2 / √3.
        let half = 4.303 * 0.2 / 3f64.sqrt();
        assert!((s.ci95[1] - (0.4 + half).min(1.0)).abs() < 1e-9);
        assert_eq!(s.ci95[0], 0.0, "clipped at 0");
        let one = SuccessStat::from_rates(vec![0.5], 10);
        assert_eq!(one.ci95, [0.5, 0.5]);
    }
}
