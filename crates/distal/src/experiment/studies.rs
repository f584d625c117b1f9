//! Studies beyond the paper (the "beyond the paper" list): reward
//! ablations, several rounds of advantage conditioning, and the sweep of
//! the demonstration count that sets the base policy's success rate.
//!
//! Each study adds its own stages to the run directory and never changes
//! the paper's stages, so adding one to a finished run with `--resume`
//! computes only the new stages.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{Result, bail};
use candle_nn::VarMap;
use distal_core::reward::DistalRewardConfig;
use distal_nn::mini_pi05::MiniPi05;
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer};
use serde::{Deserialize, Serialize};

use super::config::StudiesConfig;
use super::manifest::{StageKey, read_json, write_json};
use super::report::{LabelBrief, SuccessStat, label_brief, policy_result};
use super::{
    Ctx, DETECTORS, DetectorScores, EvalFile, ExperimentConfig, LabelFile, Log, RunOutputs,
    VariantCount, deploy_cache, eval_stage, features, finetune_stage, label_stage, load_store,
    record_rollouts,
};
use crate::pipeline::detect::knn_scores;
use crate::pipeline::frames::FrameStore;
use crate::pipeline::labels::RewardSource;
use crate::pipeline::policy_train::TokenCache;
use crate::progress;

/// The ablations the paper lists as missing (§VI): the terminal penalty,
/// the reward normalisation, other detectors as the reward, and k.
pub const STANDARD: [&str; 8] = [
    "no_terminal_penalty",
    "minmax",
    "no_rescale",
    "reward=mahalanobis",
    "reward=vae",
    "k=1",
    "k=5",
    "k=50",
];

/// `standard` stands for [`STANDARD`]; anything else for itself.
pub fn expand(name: &str) -> Vec<String> {
    if name == "standard" {
        STANDARD.iter().map(|s| s.to_string()).collect()
    } else {
        vec![name.to_string()]
    }
}

/// One change to DistAL's reward, the rest of the method as in the paper.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ablation {
    /// No terminal failure penalty (`c_fail = 0`).
    NoTerminalPenalty,
    /// Min-max normalisation of the distances (percentiles 0 and 100
    /// instead of 1 and 99).
    MinMax,
    /// No rescale of the rewards to mean −1.
    NoRescale,
    /// The authors' relative mode: each episode's first-frame distance is
    /// subtracted.
    Relative,
    /// Another detector's score as the distance.
    Reward(String),
    /// kNN with this many neighbours.
    K(usize),
}

impl FromStr for Ablation {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "no_terminal_penalty" => Self::NoTerminalPenalty,
            "minmax" => Self::MinMax,
            "no_rescale" => Self::NoRescale,
            "relative" => Self::Relative,
            _ => {
                if let Some(d) = s.strip_prefix("reward=") {
                    if !DETECTORS.contains(&d) || d == "knn_pre_lm" {
                        bail!(
                            "`{s}`: the reward detector must be one of {} (knn_pre_lm is DistAL itself)",
                            DETECTORS[1..].join(", ")
                        );
                    }
                    Self::Reward(d.to_string())
                } else if let Some(k) = s.strip_prefix("k=") {
                    match k.parse::<usize>() {
                        Ok(k) if k > 0 => Self::K(k),
                        _ => bail!("`{s}`: k must be a positive integer"),
                    }
                } else {
                    bail!(
                        "unknown ablation `{s}` (choose from no_terminal_penalty, minmax, no_rescale, relative, reward=<detector>, k=<K>, or standard)"
                    )
                }
            }
        })
    }
}

impl fmt::Display for Ablation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NoTerminalPenalty => write!(f, "no_terminal_penalty"),
            Self::MinMax => write!(f, "minmax"),
            Self::NoRescale => write!(f, "no_rescale"),
            Self::Relative => write!(f, "relative"),
            Self::Reward(d) => write!(f, "reward={d}"),
            Self::K(k) => write!(f, "k={k}"),
        }
    }
}

impl Ablation {
    /// A name usable in a stage directory: `abl_k50`, `abl_reward_vae`.
    pub fn slug(&self) -> String {
        match self {
            Self::Reward(d) => format!("abl_reward_{d}"),
            Self::K(k) => format!("abl_k{k}"),
            other => format!("abl_{other}"),
        }
    }

    /// The reward configuration of this arm.
    pub fn reward(&self, base: DistalRewardConfig) -> DistalRewardConfig {
        match self {
            Self::NoTerminalPenalty => DistalRewardConfig {
                c_fail: 0.0,
                ..base
            },
            Self::MinMax => DistalRewardConfig {
                p_lo: 0.0,
                p_hi: 100.0,
                ..base
            },
            Self::NoRescale => DistalRewardConfig {
                rescale_to_mean: false,
                ..base
            },
            Self::Relative => DistalRewardConfig {
                relative: true,
                ..base
            },
            Self::Reward(_) | Self::K(_) => base,
        }
    }

    /// The detector scores the arm's reward is computed from.
    pub fn scores(&self) -> String {
        match self {
            Self::Reward(d) => d.clone(),
            Self::K(k) => format!("knn_pre_lm_k{k}"),
            _ => "knn_pre_lm".into(),
        }
    }

    /// What the arm changes, for the report.
    pub fn describe(&self) -> String {
        match self {
            Self::NoTerminalPenalty => "no terminal failure penalty (c_fail = 0)".into(),
            Self::MinMax => "min-max normalisation (p0/p100 instead of p1/p99)".into(),
            Self::NoRescale => "no rescale of the rewards to mean −1".into(),
            Self::Relative => "relative distances (minus each episode's first frame)".into(),
            Self::Reward(d) => format!("{d} score as the distance"),
            Self::K(k) => format!("kNN with k = {k}"),
        }
    }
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
    pub clean: std::collections::BTreeMap<String, SuccessStat>,
    /// The same on the perturbed variants, if evaluated.
    pub perturbed: std::collections::BTreeMap<String, SuccessStat>,
    /// Its run directory, relative to the main run.
    pub dir: String,
}

/// What the studies read from the paper's stages of the same run.
pub(super) struct Main<'a> {
    pub demos: &'a FrameStore,
    pub deploy: &'a FrameStore,
    pub deploy_counts: &'a [VariantCount],
    pub scores: &'a DetectorScores,
    pub base: (&'a VarMap, &'a MiniPi05, &'a WordTokenizer),
    pub k_deploy: &'a StageKey,
    pub k_detect: &'a StageKey,
    /// DistAL's labels, fine-tune and evaluation (round 1, the main arm).
    pub distal: &'a LabelFile,
    pub distal_dir: PathBuf,
    pub k_distal_ft: &'a StageKey,
    pub distal_eval: &'a EvalFile,
    pub k_distal_eval: &'a StageKey,
}

fn arm_result(
    cfg: &ExperimentConfig,
    arm: &str,
    change: String,
    labels: &LabelFile,
    store: &FrameStore,
    eval: &EvalFile,
) -> ArmResult {
    let r = policy_result(eval, cfg);
    ArmResult {
        arm: arm.into(),
        change,
        labels: label_brief(labels, store),
        guidance: r.guidance,
        clean: r.clean,
        perturbed: r.perturbed,
    }
}

/// The configured ablations, each a DistAL arm on the same deployment set:
/// `labels_<arm>`, `finetune_<arm>`, `eval_<arm>`. The first row is the
/// paper's arm (DistAL as configured).
pub(super) fn run_ablations(ctx: &mut Ctx<'_>, m: &Main<'_>) -> Result<Vec<ArmResult>> {
    let cfg = ctx.cfg;
    let mut names: Vec<String> = Vec::new();
    for a in &cfg.studies.ablations {
        for n in expand(a) {
            if !names.contains(&n) {
                names.push(n);
            }
        }
    }
    if names.is_empty() {
        return Ok(Vec::new());
    }
    let mut out = vec![arm_result(
        cfg,
        "distal",
        format!(
            "the paper's DistAL (kNN k = {}, p{}/p{}, rescale {}, c_fail = {})",
            cfg.detect.k,
            cfg.reward.p_lo,
            cfg.reward.p_hi,
            if cfg.reward.rescale_to_mean {
                "on"
            } else {
                "off"
            },
            cfg.reward.c_fail
        ),
        m.distal,
        m.deploy,
        m.distal_eval,
    )];
    for name in names {
        let arm: Ablation = name.parse()?;
        let slug = arm.slug();
        let reward = arm.reward(cfg.reward);
        let detector = arm.scores();
        let labels_stage = format!("labels_{slug}");
        let k_labels = StageKey::new(
            &labels_stage,
            &(&cfg.value, &reward, &detector),
            &[m.k_detect],
        );
        let (base_vm, base_policy, tok) = m.base;
        ctx.stage(&labels_stage, &k_labels, |c, work| {
            let source = RewardSource::Distance {
                distances: m.scores.get(&detector)?,
                cfg: reward,
            };
            let cfg = c.cfg;
            let cache = deploy_cache(c, base_policy, m.deploy)?;
            label_stage(cfg, work, m.deploy, cache, tok, base_policy, &source, &slug)
        })?;
        let labels: LabelFile = read_json(&ctx.run.dir(&labels_stage).join("labels.json"))?;
        let ft_stage = format!("finetune_{slug}");
        let k_ft = StageKey::new(&ft_stage, &cfg.finetune, &[m.k_deploy, &k_labels]);
        let ft_dir = ctx.stage(&ft_stage, &k_ft, |c, work| {
            let (cfg, log) = (c.cfg, c.log);
            let cache = deploy_cache(c, base_policy, m.deploy)?;
            finetune_stage(
                cfg,
                log,
                work,
                m.deploy,
                cache,
                Some(&labels.labels),
                (base_vm, base_policy, tok),
                &slug,
            )
        })?;
        let (eval, _) = eval_stage(ctx, &format!("eval_{slug}"), &slug, &ft_dir, true, &k_ft)?;
        out.push(arm_result(
            cfg,
            &arm.to_string(),
            arm.describe(),
            &labels,
            m.deploy,
            &eval,
        ));
    }
    Ok(out)
}

/// Episode seeds of round r's deployment (r ≥ 2), clear of the other
/// families (docs/EXPERIMENT.md).
const ROUND_SEEDS: u64 = 3_000_000;

fn deploy_success(counts: &[VariantCount]) -> f64 {
    let (s, n) = counts
        .iter()
        .fold((0, 0), |(s, n), c| (s + c.successes, n + c.episodes));
    s as f64 / n.max(1) as f64
}

/// Rounds 2..=`studies.rounds` of advantage conditioning. Round r deploys
/// round r − 1's DistAL policy (prompted "Advantage: positive", with the
/// CFG weight its evaluation chose), scores the new frames by kNN against
/// the demonstrations with the base tower, relabels the union of every
/// round's deployment episodes (one value net on all of them) and
/// fine-tunes the base policy's action expert on that union. The first row
/// is round 1 (the paper's DistAL).
pub(super) fn run_rounds(ctx: &mut Ctx<'_>, m: &Main<'_>) -> Result<Vec<RoundResult>> {
    let cfg = ctx.cfg;
    if cfg.studies.rounds <= 1 {
        return Ok(Vec::new());
    }
    let main = policy_result(m.distal_eval, cfg);
    let mut out = vec![RoundResult {
        round: 1,
        deploy_success: deploy_success(m.deploy_counts),
        episodes: m.deploy.episodes.len(),
        labels: label_brief(m.distal, m.deploy),
        guidance: main.guidance,
        clean: main.clean,
        perturbed: main.perturbed,
    }];
    let (base_vm, base_policy, tok) = m.base;
    let mut stores: Vec<FrameStore> = Vec::new();
    let mut distances = m.scores.get("knn_pre_lm")?;
    let mut keys: Vec<StageKey> = Vec::new();
    let mut prev = (
        m.distal_dir.clone(),
        m.k_distal_ft.clone(),
        m.distal_eval.guidance,
        m.k_distal_eval.clone(),
    );
    for r in 2..=cfg.studies.rounds {
        let stage = format!("deploy_r{r}");
        let k_dep = StageKey::new(
            &stage,
            &(&cfg.deploy, &cfg.detect.k, &cfg.detect.max_index_frames, r),
            &[m.k_deploy, &prev.1, &prev.3],
        );
        let (policy_dir, guidance) = (prev.0.clone(), prev.2);
        let dir = ctx.stage(&stage, &k_dep, |c, work| {
            let counts = record_rollouts(
                c.cfg,
                &policy_dir,
                &work.join("data"),
                Some(AdvantageLabel::Positive),
                guidance,
                ROUND_SEEDS + r as u64 * 100_000,
            )?;
            write_json(&work.join("counts.json"), &counts)?;
            // The new frames' kNN distances to the demonstrations, in the
            // base tower's features (the fine-tunes keep it frozen).
            let store = load_store(c.cfg, &work.join("data"))?;
            let (train, _) = features(base_policy, tok, m.demos, "features")?;
            let (query, _) = features(base_policy, tok, &store, "features")?;
            let d = base_policy.config().feature_dim();
            let dist = knn_scores(
                &train,
                &query,
                d,
                c.cfg.detect.k,
                c.cfg.detect.max_index_frames,
                c.cfg.seed,
            )?;
            write_json(&work.join("distances.json"), &dist)
        })?;
        let counts: Vec<VariantCount> = read_json(&dir.join("counts.json"))?;
        let new: Vec<f64> = read_json(&dir.join("distances.json"))?;
        distances.extend(new);
        stores.push(load_store(cfg, &dir.join("data"))?);
        keys.push(k_dep);
        let mut parts: Vec<&FrameStore> = vec![m.deploy];
        parts.extend(stores.iter());
        let union = FrameStore::concat(&parts)?;
        let mut cache: Option<TokenCache> = None;
        let union_cache = |cache: &mut Option<TokenCache>| -> Result<()> {
            if cache.is_none() {
                let pb = progress::bar(union.len() as u64, "tower cache");
                *cache = Some(TokenCache::build(base_policy, &union, &|n| {
                    pb.set_position(n as u64)
                })?);
                pb.finish_and_clear();
            }
            Ok(())
        };

        let labels_stage = format!("labels_r{r}");
        let mut upstream: Vec<&StageKey> = vec![m.k_detect];
        upstream.extend(keys.iter());
        let k_labels = StageKey::new(&labels_stage, &(&cfg.value, &cfg.reward), &upstream);
        let ldir = ctx.stage(&labels_stage, &k_labels, |c, work| {
            union_cache(&mut cache)?;
            let source = RewardSource::Distance {
                distances: distances.clone(),
                cfg: c.cfg.reward,
            };
            let cache = cache.as_ref().expect("just built");
            let what = format!("round {r}");
            label_stage(c.cfg, work, &union, cache, tok, base_policy, &source, &what)
        })?;
        let labels: LabelFile = read_json(&ldir.join("labels.json"))?;

        let ft_stage = format!("finetune_r{r}");
        let k_ft = StageKey::new(&ft_stage, &cfg.finetune, &[&k_labels]);
        let ft_dir = ctx.stage(&ft_stage, &k_ft, |c, work| {
            union_cache(&mut cache)?;
            let cache = cache.as_ref().expect("just built");
            finetune_stage(
                c.cfg,
                c.log,
                work,
                &union,
                cache,
                Some(&labels.labels),
                (base_vm, base_policy, tok),
                &format!("round {r}"),
            )
        })?;
        let name = format!("distal_r{r}");
        let (eval, k_eval) = eval_stage(ctx, &format!("eval_r{r}"), &name, &ft_dir, true, &k_ft)?;
        let res = policy_result(&eval, cfg);
        out.push(RoundResult {
            round: r,
            deploy_success: deploy_success(&counts),
            episodes: union.episodes.len(),
            labels: label_brief(&labels, &union),
            guidance: res.guidance,
            clean: res.clean,
            perturbed: res.perturbed,
        });
        prev = (ft_dir, k_ft, eval.guidance, k_eval);
    }
    Ok(out)
}

/// The demonstration-count sweep: the paper's protocol (no studies) once
/// per count in `sweep/demos_<n>/`, each with its own report; a count
/// equal to this run's reuses this run's numbers.
pub(super) fn run_sweep(
    cfg: &ExperimentConfig,
    root: &Path,
    this: &RunOutputs,
    resume: bool,
    log: Log<'_>,
) -> Result<Vec<SweepPoint>> {
    let mut counts = cfg.studies.sweep_demos.clone();
    counts.sort_unstable();
    counts.dedup();
    if counts.is_empty() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for n in counts {
        let point = |o: &RunOutputs, dir: String| {
            let mut clean = BTreeMap::new();
            let mut perturbed = BTreeMap::new();
            for e in &o.evals {
                let r = policy_result(e, &o.cfg);
                clean.insert(e.policy.clone(), r.clean);
                if let Some(p) = r.perturbed {
                    perturbed.insert(e.policy.clone(), p);
                }
            }
            let clean_counts: Vec<VariantCount> = o
                .deploy_counts
                .iter()
                .filter(|c| !c.variant.contains('/'))
                .cloned()
                .collect();
            SweepPoint {
                demos: o.cfg.demos.per_task,
                base_deploy_clean: deploy_success(&clean_counts),
                clean,
                perturbed,
                dir,
            }
        };
        if n == cfg.demos.per_task {
            out.push(point(this, ".".into()));
            continue;
        }
        let mut sub = cfg.clone();
        sub.demos.per_task = n;
        sub.studies = StudiesConfig::default();
        let rel = format!("sweep/demos_{n}");
        let dir = root.join(&rel);
        log(&format!(
            "sweep: {n} demonstrations per task → {}",
            dir.display()
        ));
        let sub_log = |msg: &str| log(&format!("  [demos {n}] {msg}"));
        let o = super::run(&sub, &dir, resume, &sub_log)?;
        let r = super::report::build(&o);
        super::report::write(&o, &r)?;
        out.push(point(&o, rel));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_ones_are_named() {
        for s in STANDARD.iter().chain(&["relative", "reward=variance"]) {
            let a: Ablation = s.parse().unwrap();
            assert_eq!(a.to_string(), *s);
        }
        assert_eq!("k=50".parse::<Ablation>().unwrap().slug(), "abl_k50");
        assert_eq!(
            "reward=vae".parse::<Ablation>().unwrap().slug(),
            "abl_reward_vae"
        );
        for bad in ["k=0", "k=x", "reward=knn_pre_lm", "reward=foo", "terminal"] {
            let e = bad.parse::<Ablation>().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
        assert_eq!(expand("standard").len(), STANDARD.len());
        assert_eq!(expand("minmax"), vec!["minmax".to_string()]);
    }

    #[test]
    fn each_arm_changes_one_thing() {
        let base = DistalRewardConfig::default();
        let a = |s: &str| s.parse::<Ablation>().unwrap();
        assert_eq!(a("no_terminal_penalty").reward(base).c_fail, 0.0);
        let m = a("minmax").reward(base);
        assert_eq!((m.p_lo, m.p_hi), (0.0, 100.0));
        assert!(!a("no_rescale").reward(base).rescale_to_mean);
        assert!(a("relative").reward(base).relative);
        assert_eq!(a("k=5").reward(base), base);
        assert_eq!(a("k=5").scores(), "knn_pre_lm_k5");
        assert_eq!(a("reward=vae").scores(), "vae");
        assert_eq!(a("minmax").scores(), "knn_pre_lm");
    }
}
