//! Studies beyond the paper (the "beyond the paper" list): reward
//! ablations and several rounds of advantage conditioning, each a series
//! of [`run_arm`]s; and the records of the demonstration-count sweep, which
//! the orchestration runs as whole protocols.
//!
//! Each study adds its own stages to the run directory and never changes
//! the paper's stages, so adding one to a finished run with `--resume`
//! computes only the new stages.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Result;
use distal_nn::tokenizer::AdvantageLabel;

use super::ablation::{Ablation, expand};
use super::config::ExperimentConfig;
use super::manifest::StageKey;
use super::outputs::{
    ArmResult, DetectorScores, EvalFile, LabelFile, RoundResult, RunOutputs, SweepPoint,
    VariantCount,
};
use super::report::statistics::{label_brief, policy_result};
use super::stages::{Arm, Base, Ctx, Labels, deploy, load_store, run_arm};
use crate::json::{read_json, write_json};
use crate::pipeline::detect::{DetectorId, knn_scores, policy_features};
use crate::pipeline::frames::FrameStore;
use crate::pipeline::policy_train::TokenCache;
use crate::pipeline::rewards::RewardSource;
use crate::pipeline::rollout::VariantRecord;

/// Episode seeds of round r's deployment (r ≥ 2), clear of the other
/// families (docs/EXPERIMENT.md).
const ROUND_SEEDS: u64 = 3_000_000;

/// What the studies read from the paper's stages of the same run.
pub(super) struct Main<'a> {
    pub demos: &'a FrameStore,
    pub deploy: &'a FrameStore,
    /// The frozen tower's tokens of `deploy` (built on first use).
    pub deploy_cache: &'a mut Option<TokenCache>,
    pub deploy_counts: &'a [VariantCount],
    pub scores: &'a DetectorScores,
    pub base: Base<'a>,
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
pub(super) fn run_ablations(ctx: &mut Ctx<'_>, m: &mut Main<'_>) -> Result<Vec<ArmResult>> {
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
        let k_labels = StageKey::new(
            &format!("labels_{slug}"),
            &(&cfg.value, &reward, &detector.to_string()),
            &[m.k_detect],
        );
        let run = run_arm(
            ctx,
            m.base,
            &Arm {
                name: slug.clone(),
                policy: slug.clone(),
                what: slug,
                store: m.deploy,
                labels: Some(Labels {
                    key: k_labels,
                    source: RewardSource::Distance {
                        distances: m.scores.get(detector)?,
                        cfg: reward,
                    },
                }),
                inputs: vec![m.k_deploy],
            },
            m.deploy_cache,
        )?;
        let labels = run.labels.as_ref().expect("an ablation arm has labels");
        out.push(arm_result(
            cfg,
            &arm.to_string(),
            arm.describe(),
            labels,
            m.deploy,
            &run.eval,
        ));
    }
    Ok(out)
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
        deploy_success: VariantCount::success_rate(m.deploy_counts),
        episodes: m.deploy.episodes.len(),
        labels: label_brief(m.distal, m.deploy),
        guidance: main.guidance,
        clean: main.clean,
        perturbed: main.perturbed,
    }];
    let base = m.base;
    let mut stores: Vec<FrameStore> = Vec::new();
    let mut distances = m.scores.get(DetectorId::KNN)?;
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
            let counts = deploy(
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
            let (train, _) = policy_features(base.policy, base.tok, m.demos, "features")?;
            let (query, _) = policy_features(base.policy, base.tok, &store, "features")?;
            let d = base.policy.config().feature_dim();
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

        let mut upstream: Vec<&StageKey> = vec![m.k_detect];
        upstream.extend(keys.iter());
        let k_labels = StageKey::new(
            &format!("labels_r{r}"),
            &(&cfg.value, &cfg.reward),
            &upstream,
        );
        let mut cache: Option<TokenCache> = None;
        let run = run_arm(
            ctx,
            base,
            &Arm {
                name: format!("r{r}"),
                policy: format!("distal_r{r}"),
                what: format!("round {r}"),
                store: &union,
                labels: Some(Labels {
                    key: k_labels,
                    source: RewardSource::Distance {
                        distances: distances.clone(),
                        cfg: cfg.reward,
                    },
                }),
                inputs: Vec::new(),
            },
            &mut cache,
        )?;
        let labels = run.labels.as_ref().expect("a round has labels");
        let res = policy_result(&run.eval, cfg);
        out.push(RoundResult {
            round: r,
            deploy_success: VariantCount::success_rate(&counts),
            episodes: union.episodes.len(),
            labels: label_brief(labels, &union),
            guidance: res.guidance,
            clean: res.clean,
            perturbed: res.perturbed,
        });
        prev = (run.dir, run.key, run.eval.guidance, run.eval_key);
    }
    Ok(out)
}

/// The sweep's record of one whole run `o` in `dir` (relative to the main
/// run): base success in deployment and every policy's test success.
pub(super) fn sweep_point(o: &RunOutputs, dir: String) -> SweepPoint {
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
        .filter(|c| !c.is_perturbed())
        .cloned()
        .collect();
    SweepPoint {
        demos: o.cfg.demos.per_task,
        base_deploy_clean: VariantCount::success_rate(&clean_counts),
        clean,
        perturbed,
        dir,
    }
}
