//! `distal experiment`: the paper's protocol (§V-A, §V-B) end to end on the
//! embedded benchmark, as an orchestration of the pipeline's stages.
//!
//! | stage | what | output |
//! |---|---|---|
//! | `demos` | scripted expert demonstrations per task | LeRobot v3.0 dataset |
//! | `base` | behaviour cloning of the base flow policy (its tower becomes "the VLA's SigLIP") | weights, tokenizer |
//! | `deploy` | rollouts of the base policy on clean and perturbed variants, with success labels | LeRobot v3.0 dataset |
//! | `detect` | five OOD detectors scored on every deployment frame; AUROC tables | scores, AUROCs |
//! | `labels_distal`, `labels_recap` | rewards → returns → value net → MC advantages → 30%-positive labels | per-frame arrays |
//! | `finetune_sft`, `finetune_recap`, `finetune_distal` | action-expert fine-tunes from the base policy | weights |
//! | `eval_base`, `eval_sft`, `eval_recap`, `eval_distal` | success per task and perturbation over seeds; CFG weight chosen on a held-out seed | episodes |
//! | report | tables, figures, `report.json` | `report.md` |
//!
//! Every stage seals its directory with a manifest (see [`manifest`]);
//! `--resume` reuses each stage whose configuration and inputs are
//! unchanged.

pub mod config;
pub mod manifest;
pub mod plots;
pub mod report;
pub mod studies;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use distal_data::{
    Dataset, DatasetWriter, PngCompression, TableColumn, WriterOptions, write_frame_table,
};
use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer};
use distal_nn::train::{StepStats, Trainer, load_varmap, save_varmap};
use distal_nn::vae::{Standardizer, Vae};
use distal_nn::variance::ChunkVariance;
use distal_sim::record::{self, EpisodeSummary};
use distal_sim::tasks::FailureVisibility;
use distal_sim::{Env, EnvConfig, TaskKind, Variant};
use serde::{Deserialize, Serialize};

use crate::pipeline::detect::{
    AurocCell, Column, auroc_table, knn_scores, knn_scores_multi, mahalanobis_scores,
};
use crate::pipeline::frames::FrameStore;
use crate::pipeline::labels::{LabelRun, RewardSource, episode_tasks, label_frames};
use crate::pipeline::policy_train::{
    Conditioning, PolicyTrainConfig, TokenCache, frame_batch, train_policy,
};
use crate::pipeline::rollout::{RolloutConfig, run_episodes};
use crate::progress;
pub use config::ExperimentConfig;
use manifest::{RunDir, StageKey, read_json, write_json};

/// Seeds of the episode families, offset from the master seed so that
/// demonstrations, deployment and evaluation never share an episode.
const DEPLOY_SEEDS: u64 = 1_000_000;
const EVAL_SEEDS: u64 = 2_000_000;

/// The detectors, in table order.
pub const DETECTORS: [&str; 5] = [
    "knn_pre_lm",
    "knn_post_lm",
    "mahalanobis",
    "vae",
    "variance",
];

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

/// A stage-level message sink (the CLI prints them to stderr).
pub type Log<'a> = &'a dyn Fn(&str);

struct Ctx<'a> {
    cfg: &'a ExperimentConfig,
    run: RunDir,
    timings: Vec<StageTiming>,
    log: Log<'a>,
    deploy_cache: Option<TokenCache>,
}

impl Ctx<'_> {
    /// Runs `body` for `stage` unless resuming finds it done with `key`.
    fn stage(
        &mut self,
        stage: &str,
        key: &StageKey,
        body: impl FnOnce(&mut Self, &Path) -> Result<()>,
    ) -> Result<PathBuf> {
        if let Some(m) = self.run.cached(stage, key) {
            (self.log)(&format!("{stage}: reused ({:.1} s when it ran)", m.seconds));
            self.timings.push(StageTiming {
                stage: stage.into(),
                seconds: m.seconds,
                reused: true,
            });
            return Ok(self.run.dir(stage));
        }
        (self.log)(&format!("{stage}: running"));
        let t0 = Instant::now();
        let work = self.run.begin(stage)?;
        body(self, &work).with_context(|| format!("stage `{stage}`"))?;
        let secs = t0.elapsed().as_secs_f64();
        self.run.finish(stage, key, secs)?;
        (self.log)(&format!("{stage}: done in {secs:.1} s"));
        self.timings.push(StageTiming {
            stage: stage.into(),
            seconds: secs,
            reused: false,
        });
        Ok(self.run.dir(stage))
    }
}

fn env_config(cfg: &ExperimentConfig) -> EnvConfig {
    record::recording_config(cfg.image_size, cfg.image_size)
}

/// A LeRobot v3.0 writer for benchmark episodes (PNG images, fast
/// compression).
fn benchmark_writer(out: &Path, env_cfg: &EnvConfig) -> Result<DatasetWriter> {
    let options = WriterOptions {
        png_compression: PngCompression::Fast,
        ..WriterOptions::default()
    };
    Ok(DatasetWriter::create_with(
        out,
        record::FPS,
        Some("distal_sim"),
        record::features(env_cfg),
        options,
    )?)
}

fn train_bar(steps: usize, what: &str) -> indicatif::ProgressBar {
    progress::bar(steps as u64, what)
}

fn on_step(pb: &indicatif::ProgressBar) -> impl FnMut(&StepStats) + '_ {
    move |s: &StepStats| {
        pb.set_position(s.step as u64);
        if s.step.is_multiple_of(10) {
            pb.set_message(format!("loss {:.4}", s.loss));
        }
    }
}

/// Record `per_task` successful expert demonstrations of each task.
pub fn record_demos(cfg: &ExperimentConfig, out: &Path) -> Result<()> {
    let tasks = cfg.task_kinds()?;
    let env_cfg = env_config(cfg);
    let mut w = benchmark_writer(out, &env_cfg)?;
    let pb = progress::bar((tasks.len() * cfg.demos.per_task) as u64, "demos");
    for (ti, &t) in tasks.iter().enumerate() {
        let (mut kept, mut tried) = (0, 0u64);
        while kept < cfg.demos.per_task {
            if tried as usize > 3 * cfg.demos.per_task + 20 {
                bail!("the {} expert failed {tried} of {tried} attempts", t.name());
            }
            let seed = cfg.seed * 10_000_000 + ti as u64 * 100_000 + tried;
            tried += 1;
            let mut env = Env::new(Variant::clean(t), seed, env_cfg);
            let (_, ok) =
                record::record_episode(&mut w, &mut env, |_, e| e.expert_action(), |s| s.success)?;
            if ok {
                kept += 1;
                pb.inc(1);
            }
        }
    }
    pb.finish_and_clear();
    w.finish()?;
    Ok(())
}

/// A policy's files in a stage directory.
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
}

/// Mean of the first and of the last 10% (at least one) of `v`.
pub fn head_tail_means(v: &[f64]) -> (f64, f64) {
    let n = v.len();
    let w = (n / 10).max(1).min(n);
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len().max(1) as f64;
    (mean(&v[..w]), mean(&v[n - w..]))
}

impl TrainSummary {
    fn new(frames: usize, losses: Vec<f64>, seconds: f64) -> Self {
        let (loss_start, loss_end) = head_tail_means(&losses);
        Self {
            frames,
            steps: losses.len(),
            seconds,
            steps_per_second: losses.len() as f64 / seconds.max(1e-9),
            loss_start,
            loss_end,
            losses,
        }
    }

    /// The same summary without the per-step losses (for the report).
    pub fn without_losses(&self) -> Self {
        Self {
            losses: Vec::new(),
            ..self.clone()
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn train_and_save(
    store: &FrameStore,
    frames: &[usize],
    tok: &WordTokenizer,
    policy_cfg: &PolicyConfig,
    train: &PolicyTrainConfig,
    init: Option<&VarMap>,
    cond: &Conditioning,
    cache: Option<&TokenCache>,
    out: &Path,
    what: &str,
) -> Result<()> {
    let pb = train_bar(train.train.steps, what);
    let t0 = Instant::now();
    let (vm, losses) = train_policy(
        store,
        frames,
        tok,
        policy_cfg,
        train,
        init,
        cond,
        cache,
        &mut on_step(&pb),
    )?;
    pb.finish_and_clear();
    let summary = TrainSummary::new(frames.len(), losses, t0.elapsed().as_secs_f64());
    PolicyFiles::save(out, &vm, policy_cfg, tok)?;
    write_json(&out.join("train.json"), &summary)?;
    Ok(())
}

/// Every deployment variant: each task clean, then each perturbation of it.
pub fn variants(cfg: &ExperimentConfig, perturbed: bool) -> Result<Vec<Variant>> {
    let mut out = Vec::new();
    let kinds = cfg.perturb_kinds()?;
    for t in cfg.task_kinds()? {
        out.push(Variant::clean(t));
        if perturbed {
            for &k in &kinds {
                out.push(
                    Variant::perturbed(t, k, cfg.perturbation_level)
                        .map_err(|e| anyhow::anyhow!("{e}"))?,
                );
            }
        }
    }
    Ok(out)
}

/// Which episodes to run: `(variant index, episode index within the
/// variant)`, `per_variant` of every variant, or, when `per_task` > 0,
/// `per_task` per task dealt round-robin over the task's variants (clean
/// first, in `vars` order).
pub fn episode_plan(vars: &[Variant], per_variant: usize, per_task: usize) -> Vec<(usize, usize)> {
    if per_task == 0 {
        return (0..vars.len())
            .flat_map(|vi| (0..per_variant).map(move |i| (vi, i)))
            .collect();
    }
    let mut out = Vec::new();
    let mut seen: Vec<TaskKind> = Vec::new();
    for v in vars {
        if seen.contains(&v.task) {
            continue;
        }
        seen.push(v.task);
        let of: Vec<usize> = (0..vars.len())
            .filter(|&i| vars[i].task == v.task)
            .collect();
        for j in 0..per_task {
            out.push((of[j % of.len()], j / of.len()));
        }
    }
    out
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

fn count_by_variant(summaries: &[EpisodeSummary], order: &[Variant]) -> Vec<VariantCount> {
    order
        .iter()
        .map(|v| {
            let name = v.to_string();
            let of: Vec<&EpisodeSummary> = summaries.iter().filter(|s| s.variant == name).collect();
            VariantCount {
                episodes: of.len(),
                successes: of.iter().filter(|s| s.success).count(),
                variant: name,
            }
        })
        .collect()
}

/// Rolls the base policy out on every variant and records the episodes.
pub fn record_deployment(
    cfg: &ExperimentConfig,
    base: &Path,
    out: &Path,
) -> Result<Vec<VariantCount>> {
    record_rollouts(
        cfg,
        base,
        out,
        None,
        cfg.deploy.rollout.guidance,
        DEPLOY_SEEDS,
    )
}

/// Rolls the policy in `policy_dir` out `deploy.episodes_per_variant`
/// times on every variant (prompted with `label` and CFG weight
/// `guidance`) from the episode-seed block `block`, and records them.
pub fn record_rollouts(
    cfg: &ExperimentConfig,
    policy_dir: &Path,
    out: &Path,
    label: Option<AdvantageLabel>,
    guidance: f64,
    block: u64,
) -> Result<Vec<VariantCount>> {
    let (_, policy, tok) = PolicyFiles::load(policy_dir)?;
    let vars = variants(cfg, true)?;
    let eps: Vec<(Variant, u64)> = episode_plan(
        &vars,
        cfg.deploy.episodes_per_variant,
        cfg.deploy.episodes_per_task,
    )
    .into_iter()
    .map(|(vi, i)| {
        (
            vars[vi],
            cfg.seed * 10_000_000 + block + vi as u64 * 1000 + i as u64,
        )
    })
    .collect();
    let env_cfg = env_config(cfg);
    let mut w = benchmark_writer(out, &env_cfg)?;
    let pb = progress::bar(eps.len() as u64, "deploy");
    let rollout = RolloutConfig {
        seed: cfg.seed,
        privileged_layout: cfg.privileged_layout,
        label,
        guidance,
        ..cfg.deploy.rollout.clone()
    };
    let summaries = run_episodes(
        &policy,
        &tok,
        &eps,
        env_cfg,
        &rollout,
        true,
        |r| {
            for f in r.frames {
                w.add_frame(f)?;
            }
            w.save_episode_with_extra(&r.summary.instruction, serde_json::to_value(&r.summary)?)?;
            Ok(())
        },
        &|n| pb.set_position(n as u64),
    )?;
    pb.finish_and_clear();
    w.finish()?;
    Ok(count_by_variant(&summaries, &vars))
}

/// Per-frame scores of every detector on the deployment set (`None`: not
/// scored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorScores {
    /// Detector → one score per deployment frame.
    pub scores: std::collections::BTreeMap<String, Vec<Option<f64>>>,
    /// Seconds each detector took (fit and score).
    pub seconds: std::collections::BTreeMap<String, f64>,
}

impl DetectorScores {
    /// The scores of `detector`, NaN where unscored.
    pub fn get(&self, detector: &str) -> Result<Vec<f64>> {
        Ok(self
            .scores
            .get(detector)
            .with_context(|| format!("no scores of detector `{detector}`"))?
            .iter()
            .map(|s| s.unwrap_or(f64::NAN))
            .collect())
    }
}

fn prompts_of(store: &FrameStore) -> Vec<String> {
    store
        .layout
        .episode_of_frames()
        .iter()
        .map(|&e| store.episodes[e].instruction.clone())
        .collect()
}

/// Pre-LM (encoder) and post-LM (prefix) features of every frame, row-major.
fn features(
    policy: &MiniPi05,
    tok: &WordTokenizer,
    store: &FrameStore,
    what: &str,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let prompts = prompts_of(store);
    let cams = policy.config().cameras;
    let n = store.len();
    let pb = progress::bar(n as u64, what);
    let parts = crate::pipeline::par::map_chunks(
        n,
        64,
        |r| {
            let idx: Vec<usize> = r.collect();
            let p: Vec<String> = idx.iter().map(|&f| prompts[f].clone()).collect();
            let obs = frame_batch(store, &idx, cams, &p, tok, None)?;
            let images = obs
                .images
                .as_ref()
                .expect("frame_batch gives images without a cache");
            let pre = policy.encoder_features(images)?.flatten_all()?;
            let post = policy.post_lm_features(&obs)?.flatten_all()?;
            Ok((pre.to_vec1::<f32>()?, post.to_vec1::<f32>()?))
        },
        &|d| pb.set_position(d as u64),
    )?;
    pb.finish_and_clear();
    let (pre, post): (Vec<Vec<f32>>, Vec<Vec<f32>>) = parts.into_iter().unzip();
    Ok((pre.concat(), post.concat()))
}

fn task_ids(store: &FrameStore) -> Vec<i64> {
    episode_tasks(store).into_iter().map(|t| t as i64).collect()
}

fn frame_classes(store: &FrameStore) -> Vec<i64> {
    let tasks = task_ids(store);
    store
        .layout
        .episode_of_frames()
        .iter()
        .map(|&e| tasks[e])
        .collect()
}

fn train_vae(cfg: &ExperimentConfig, train: &[f32], d: usize) -> Result<Vae> {
    let n = train.len() / d;
    let mut vcfg = cfg.detect.vae.clone();
    vcfg.input_dim = d;
    let stats = Standardizer::fit(train, n, vcfg.min_std)?;
    let varmap = VarMap::new();
    let vae = Vae::new(&varmap, &vcfg, stats, cfg.seed, &Device::Cpu)?;
    let x = Tensor::from_slice(train, (n, d), &Device::Cpu)?;
    let mut trainer = Trainer::new(&varmap, cfg.detect.vae_train.clone(), &[], n)?;
    let pb = train_bar(cfg.detect.vae_train.steps, "vae");
    let loss = |batch: &[usize], rng: &mut rand_chacha::ChaCha8Rng| {
        let idx = Tensor::from_vec(
            batch.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            batch.len(),
            &Device::Cpu,
        )?;
        vae.loss(&x.index_select(&idx, 0)?, rng)
    };
    trainer.run(cfg.detect.vae_train.steps, loss, &mut on_step(&pb))?;
    pb.finish_and_clear();
    if trainer.ema().is_some() {
        trainer.swap_ema()?;
    }
    Ok(vae)
}

fn variance_scores(
    cfg: &ExperimentConfig,
    policy: &MiniPi05,
    tok: &WordTokenizer,
    store: &FrameStore,
) -> Result<Vec<Option<f64>>> {
    let det = ChunkVariance::new(distal_nn::variance::VarianceConfig {
        seed: cfg.seed,
        ..cfg.detect.variance.clone()
    })?;
    let stride = cfg.detect.variance_stride;
    let sel: Vec<usize> = store
        .layout
        .ranges()
        .flat_map(|r| {
            let start = r.start;
            r.filter(move |t| (t - start).is_multiple_of(stride))
        })
        .collect();
    let prompts = prompts_of(store);
    let pb = progress::bar(sel.len() as u64, "variance");
    let group = (cfg.detect.variance.max_batch / cfg.detect.variance.samples.max(1)).max(1);
    let scores = crate::pipeline::par::map_chunks(
        sel.len(),
        group,
        |r| {
            let chunk = &sel[r];
            let p: Vec<String> = chunk.iter().map(|&f| prompts[f].clone()).collect();
            let obs = frame_batch(store, chunk, policy.config().cameras, &p, tok, None)?;
            Ok(det.score(policy, &obs, None)?)
        },
        &|d| pb.set_position(d as u64),
    )?;
    pb.finish_and_clear();
    let mut out = vec![None; store.len()];
    for (&f, s) in sel.iter().zip(scores.into_iter().flatten()) {
        out[f] = Some(s);
    }
    Ok(out)
}

/// Scores the deployment frames with the five detectors, fitted on the
/// base policy's training frames (the demonstrations).
pub fn score_detectors(
    cfg: &ExperimentConfig,
    policy: &MiniPi05,
    tok: &WordTokenizer,
    demos: &FrameStore,
    deploy: &FrameStore,
) -> Result<DetectorScores> {
    let mut scores = std::collections::BTreeMap::new();
    let mut seconds = std::collections::BTreeMap::new();
    let t0 = Instant::now();
    let (train_pre, train_post) = features(policy, tok, demos, "features")?;
    let (q_pre, q_post) = features(policy, tok, deploy, "features")?;
    let feat_s = t0.elapsed().as_secs_f64();
    let d_pre = policy.config().feature_dim();
    let d_post = q_post.len() / deploy.len();
    let wrap = |v: Vec<f64>| v.into_iter().map(Some).collect::<Vec<_>>();

    let mut timed = |name: &str, f: &mut dyn FnMut() -> Result<Vec<Option<f64>>>| -> Result<()> {
        let t = Instant::now();
        let s = f()?;
        seconds.insert(name.to_string(), t.elapsed().as_secs_f64());
        scores.insert(name.to_string(), s);
        Ok(())
    };
    let k = cfg.detect.k;
    let max = cfg.detect.max_index_frames;
    // The paper's k and the ablations' extra ones, from one search.
    let ks: Vec<usize> = std::iter::once(k)
        .chain(cfg.detect.extra_k.iter().copied())
        .collect();
    let mut extra = Vec::new();
    timed("knn_pre_lm", &mut || {
        let mut all = knn_scores_multi(&train_pre, &q_pre, d_pre, &ks, max, cfg.seed)?;
        extra = all.split_off(1);
        Ok(wrap(all.remove(0)))
    })?;
    timed("knn_post_lm", &mut || {
        Ok(wrap(knn_scores(
            &train_post,
            &q_post,
            d_post,
            k,
            max,
            cfg.seed,
        )?))
    })?;
    let (train_cls, query_cls) = (frame_classes(demos), frame_classes(deploy));
    timed("mahalanobis", &mut || {
        Ok(wrap(mahalanobis_scores(
            &train_pre, &train_cls, &q_pre, &query_cls, d_pre,
        )?))
    })?;
    timed("vae", &mut || {
        let vae = train_vae(cfg, &train_pre, d_pre)?;
        Ok(wrap(distal_nn::traits::Detector::score(
            &vae,
            &q_pre,
            deploy.len(),
        )?))
    })?;
    timed("variance", &mut || {
        variance_scores(cfg, policy, tok, deploy)
    })?;
    for (k, s) in cfg.detect.extra_k.iter().zip(extra) {
        scores.insert(format!("knn_pre_lm_k{k}"), wrap(s));
    }
    seconds.insert("features".into(), feat_s);
    Ok(DetectorScores { scores, seconds })
}

/// The benchmark's AUROC columns over deployment episodes.
pub fn columns(store: &FrameStore) -> Vec<Column> {
    let mut visual = Vec::new();
    let mut hidden = Vec::new();
    let mut perturbed = Vec::new();
    for (e, s) in store.episodes.iter().enumerate() {
        if s.variant.contains('/') {
            perturbed.push(e);
        } else if s.visibility == FailureVisibility::Hidden {
            hidden.push(e);
        } else {
            visual.push(e);
        }
    }
    vec![
        Column {
            name: "visual".into(),
            episodes: visual,
        },
        Column {
            name: "hidden".into(),
            episodes: hidden,
        },
        Column {
            name: "perturbed".into(),
            episodes: perturbed,
        },
    ]
}

/// AUROC cells of every detector (NaN-free: a cell whose CI is not finite
/// becomes an error).
pub fn auroc_cells(
    cfg: &ExperimentConfig,
    store: &FrameStore,
    scores: &DetectorScores,
) -> Result<Vec<AurocCell>> {
    let failed: Vec<bool> = store.episodes.iter().map(|e| !e.success).collect();
    let mut names: Vec<String> = store.episodes.iter().map(|e| e.variant.clone()).collect();
    names.sort();
    names.dedup();
    let strata: Vec<i64> = store
        .episodes
        .iter()
        .map(|e| names.binary_search(&e.variant).expect("listed") as i64)
        .collect();
    let cols = columns(store);
    let mut cells = Vec::new();
    for det in DETECTORS {
        let s = scores.get(det)?;
        for mut c in auroc_table(
            det,
            &s,
            &store.layout,
            &failed,
            &strata,
            &cols,
            cfg.detect.per_class,
            cfg.detect.bootstrap,
            cfg.seed,
        ) {
            if let Ok(r) = &c.report
                && !(r.auroc.is_finite() && r.ci95.iter().all(|v| v.is_finite()))
            {
                c.report = Err("not finite (too few episodes of one class)".into());
            }
            cells.push(c);
        }
    }
    Ok(cells)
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
        }
    }
}

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalEpisode {
    /// Seed index (0 is the held-out seed that picks the CFG weight).
    pub seed: usize,
    /// CFG weight.
    pub guidance: f64,
    /// Variant name.
    pub variant: String,
    /// Success.
    pub success: bool,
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
}

/// The episodes of evaluation seed `seed` (0: the held-out seed, which runs
/// `eval.sweep_episodes_per_task` per task when that is set).
fn eval_episodes(cfg: &ExperimentConfig, seed: usize) -> Result<Vec<(Variant, u64)>> {
    let vars = variants(cfg, cfg.eval.perturbed)?;
    let (per_variant, per_task) = if seed == 0 && cfg.eval.sweep_episodes_per_task > 0 {
        (0, cfg.eval.sweep_episodes_per_task)
    } else {
        (cfg.eval.episodes_per_variant, cfg.eval.episodes_per_task)
    };
    Ok(episode_plan(&vars, per_variant, per_task)
        .into_iter()
        .map(|(vi, i)| {
            (
                vars[vi],
                cfg.seed * 10_000_000
                    + EVAL_SEEDS
                    + seed as u64 * 100_000
                    + vi as u64 * 1000
                    + i as u64,
            )
        })
        .collect())
}

/// Runs the evaluation episodes of `seeds` (seed indices) in one batch of
/// lockstep environments, with CFG weight `guidance` and prompt `label`.
fn run_eval(
    cfg: &ExperimentConfig,
    policy: &MiniPi05,
    tok: &WordTokenizer,
    seeds: &[usize],
    guidance: f64,
    label: Option<AdvantageLabel>,
    pb: &indicatif::ProgressBar,
) -> Result<Vec<EvalEpisode>> {
    let mut eps = Vec::new();
    let mut seed_of = std::collections::HashMap::new();
    for &seed in seeds {
        for e in eval_episodes(cfg, seed)? {
            seed_of.insert(e.1, seed);
            eps.push(e);
        }
    }
    // Every episode draws its noise from its own (variant, episode seed)
    // stream, so batching the seeds together changes nothing per episode.
    let rc = RolloutConfig {
        guidance,
        label,
        seed: cfg.seed,
        privileged_layout: cfg.privileged_layout,
        ..cfg.eval.rollout.clone()
    };
    let cams = policy.config().cameras;
    let env_cfg = EnvConfig {
        image_size: cfg.image_size,
        wrist_size: cfg.image_size,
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
            guidance,
            variant: s.variant,
            success: s.success,
        })
        .collect();
    // Completion order depends on episode lengths; keep a stable order.
    out.sort_by_key(|e| e.seed);
    Ok(out)
}

/// Evaluates one policy: for a conditioned policy, sweeps the CFG weights
/// on the held-out seed 0 and uses the best on the test seeds 1..=seeds.
pub fn evaluate(
    cfg: &ExperimentConfig,
    name: &str,
    dir: &Path,
    conditioned: bool,
) -> Result<EvalFile> {
    let (_, policy, tok) = PolicyFiles::load(dir)?;
    let per_seed = eval_episodes(cfg, 1)?.len();
    let sweeps = if conditioned {
        cfg.eval.guidance.len() * eval_episodes(cfg, 0)?.len()
    } else {
        0
    };
    let pb = progress::bar(
        (sweeps + cfg.eval.seeds * per_seed) as u64,
        &format!("eval {name}"),
    );
    let label = conditioned.then_some(AdvantageLabel::Positive);
    let mut episodes = Vec::new();
    let mut sweep = Vec::new();
    let mut guidance = 1.0;
    if conditioned {
        let mut best = f64::NEG_INFINITY;
        for &w in &cfg.eval.guidance {
            let e = run_eval(cfg, &policy, &tok, &[0], w, label, &pb)?;
            let rate = e.iter().filter(|e| e.success).count() as f64 / e.len().max(1) as f64;
            sweep.push((w, rate));
            if rate > best {
                best = rate;
                guidance = w;
            }
            episodes.extend(e);
        }
    }
    let test: Vec<usize> = (1..=cfg.eval.seeds).collect();
    episodes.extend(run_eval(cfg, &policy, &tok, &test, guidance, label, &pb)?);
    pb.finish_and_clear();
    Ok(EvalFile {
        policy: name.into(),
        conditioned,
        sweep,
        guidance,
        episodes,
    })
}

/// Everything a run produced, read back from its stage directories.
pub struct RunOutputs {
    /// The configuration.
    pub cfg: ExperimentConfig,
    /// The run directory.
    pub root: PathBuf,
    /// Stage timings of this invocation.
    pub timings: Vec<StageTiming>,
    /// Base training.
    pub base_train: TrainSummary,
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
    pub ablations: Vec<studies::ArmResult>,
    /// The rounds study (empty when off; the first row is round 1).
    pub rounds: Vec<studies::RoundResult>,
    /// The demonstration-count sweep (empty when off).
    pub sweep: Vec<studies::SweepPoint>,
}

/// Runs (or resumes) every stage into `out` and returns their outputs.
pub fn run(cfg: &ExperimentConfig, out: &Path, resume: bool, log: Log<'_>) -> Result<RunOutputs> {
    cfg.validate()?;
    let mut ctx = Ctx {
        cfg,
        run: RunDir::open(out, resume)?,
        timings: Vec::new(),
        log,
        deploy_cache: None,
    };
    write_json(&out.join("config.json"), cfg)?;
    distal_core::atomic::write(&out.join("config.toml"), cfg.to_toml().as_bytes())?;

    // 1. Demonstrations.
    let k_demos = StageKey::new(
        "demos",
        &(&cfg.seed, &cfg.tasks, &cfg.image_size, &cfg.demos),
        &[],
    );
    let demos_dir = ctx.stage("demos", &k_demos, |c, work| {
        record_demos(c.cfg, &work.join("data"))
    })?;
    let mut demos =
        FrameStore::load_cameras(&Dataset::open(demos_dir.join("data"))?, cfg.policy.cameras)?;
    if cfg.policy.perception_dim > 0 || cfg.privileged_layout {
        // Ground truth for the tower's perception loss (see
        // `MiniPi05::loss_with_perception`) or the privileged state, by
        // replaying the demonstrations.
        demos.replay_layouts()?;
        demos.privileged = cfg.privileged_layout;
    }

    // 2a. Base policy.
    let perception = (cfg.policy.perception_dim > 0).then_some(&cfg.perception);
    let k_base = StageKey::new(
        "base",
        &(&cfg.policy, &cfg.bc, perception, cfg.privileged_layout),
        &[&k_demos],
    );
    let base_dir = ctx.stage("base", &k_base, |c, work| {
        let tok = WordTokenizer::build(
            demos.episodes.iter().map(|e| e.instruction.as_str()),
            c.cfg.policy.max_prompt_len,
        );
        let pcfg = c.cfg.policy_config(tok.len());
        let frames: Vec<usize> = (0..demos.len()).collect();
        let train = PolicyTrainConfig {
            train: distal_nn::train::TrainConfig {
                seed: c.cfg.seed,
                ..c.cfg.bc.train.clone()
            },
            expert_only: c.cfg.bc.expert_only,
            flow_samples: c.cfg.bc.flow_samples,
        };
        // The tower's perception pretraining (SigLIP's stand-in), if any.
        let init = match perception {
            Some(pc) => {
                let pc = crate::pipeline::perception::PerceptionConfig {
                    seed: pc.seed + c.cfg.seed * 10_000_000,
                    train: distal_nn::train::TrainConfig {
                        seed: c.cfg.seed,
                        ..pc.train.clone()
                    },
                    ..pc.clone()
                };
                let tasks = c.cfg.task_kinds()?;
                let pb = progress::bar(
                    (tasks.len() * pc.episodes_per_task) as u64,
                    "perception data",
                );
                let data = crate::pipeline::perception::render_data(
                    &tasks,
                    c.cfg.image_size,
                    &pc,
                    &|n| pb.set_position(n as u64),
                )?;
                pb.finish_and_clear();
                let pb = train_bar(pc.train.steps, "perception");
                let t0 = Instant::now();
                let (vm, losses) = crate::pipeline::perception::pretrain_tower(
                    &data,
                    &pcfg,
                    &pc,
                    &mut on_step(&pb),
                )?;
                pb.finish_and_clear();
                write_json(
                    &work.join("perception.json"),
                    &TrainSummary::new(data.len(), losses, t0.elapsed().as_secs_f64()),
                )?;
                Some(vm)
            }
            None => None,
        };
        train_and_save(
            &demos,
            &frames,
            &tok,
            &pcfg,
            &train,
            init.as_ref(),
            &Conditioning::None,
            None,
            work,
            "base BC",
        )
    })?;
    let base_train: TrainSummary = read_json(&base_dir.join("train.json"))?;

    // 2b. Deployment set.
    let k_deploy = StageKey::new(
        "deploy",
        &(
            &cfg.perturbations,
            &cfg.perturbation_level,
            &cfg.deploy,
            &cfg.seed,
        ),
        &[&k_base],
    );
    let deploy_dir = ctx.stage("deploy", &k_deploy, |c, work| {
        let counts = record_deployment(c.cfg, &base_dir, &work.join("data"))?;
        write_json(&work.join("counts.json"), &counts)
    })?;
    let deploy_counts: Vec<VariantCount> = read_json(&deploy_dir.join("counts.json"))?;
    let deploy = load_store(cfg, &deploy_dir.join("data"))?;
    let (base_vm, base_policy, tok) = PolicyFiles::load(&base_dir)?;

    // 3. Detectors.
    let k_detect = StageKey::new("detect", &cfg.detect, &[&k_deploy]);
    let detect_dir = ctx.stage("detect", &k_detect, |c, work| {
        let s = score_detectors(c.cfg, &base_policy, &tok, &demos, &deploy)?;
        write_json(&work.join("scores.json"), &s)?;
        write_json(&work.join("auroc.json"), &auroc_cells(c.cfg, &deploy, &s)?)
    })?;
    let scores: DetectorScores = read_json(&detect_dir.join("scores.json"))?;
    let auroc: Vec<AurocCell> = read_json(&detect_dir.join("auroc.json"))?;

    // 4. Rewards → value nets → advantages → labels.
    let mut label_keys = Vec::new();
    for method in ["distal", "recap"] {
        let stage = format!("labels_{method}");
        let key = match method {
            "distal" => StageKey::new(&stage, &(&cfg.value, &cfg.reward), &[&k_detect]),
            _ => StageKey::new(&stage, &(&cfg.value, &cfg.recap_c_fail), &[&k_deploy]),
        };
        ctx.stage(&stage, &key, |c, work| {
            let source = match method {
                "distal" => RewardSource::Distance {
                    distances: scores.get("knn_pre_lm")?,
                    cfg: c.cfg.reward,
                },
                _ => RewardSource::Binary {
                    c_fail: c.cfg.recap_c_fail,
                },
            };
            let cfg = c.cfg;
            let cache = deploy_cache(c, &base_policy, &deploy)?;
            label_stage(
                cfg,
                work,
                &deploy,
                cache,
                &tok,
                &base_policy,
                &source,
                method,
            )
        })?;
        label_keys.push(key);
    }
    let distal: LabelFile = read_json(&ctx.run.dir("labels_distal").join("labels.json"))?;
    let recap: LabelFile = read_json(&ctx.run.dir("labels_recap").join("labels.json"))?;

    // 5. Fine-tunes of the action expert from the base policy.
    let mut ft_keys = Vec::new();
    let mut finetunes = Vec::new();
    for method in ["sft", "recap", "distal"] {
        let stage = format!("finetune_{method}");
        let upstream: Vec<&StageKey> = match method {
            "sft" => vec![&k_deploy],
            "recap" => vec![&k_deploy, &label_keys[1]],
            _ => vec![&k_deploy, &label_keys[0]],
        };
        let key = StageKey::new(&stage, &cfg.finetune, &upstream);
        let dir = ctx.stage(&stage, &key, |c, work| {
            let labels = match method {
                "sft" => None,
                "recap" => Some(&recap.labels),
                _ => Some(&distal.labels),
            };
            let cfg = c.cfg;
            let log = c.log;
            let cache = deploy_cache(c, &base_policy, &deploy)?;
            finetune_stage(
                cfg,
                log,
                work,
                &deploy,
                cache,
                labels,
                (&base_vm, &base_policy, &tok),
                method,
            )
        })?;
        finetunes.push((method.to_string(), read_json(&dir.join("train.json"))?));
        ft_keys.push(key);
    }

    // 6. Evaluation.
    let mut evals = Vec::new();
    let mut eval_keys = Vec::new();
    for (i, name) in POLICIES.iter().enumerate() {
        let stage = format!("eval_{name}");
        let (src, upstream) = if i == 0 {
            (base_dir.clone(), &k_base)
        } else {
            (ctx.run.dir(&format!("finetune_{name}")), &ft_keys[i - 1])
        };
        let conditioned = matches!(*name, "recap" | "distal");
        let (eval, key) = eval_stage(&mut ctx, &stage, name, &src, conditioned, upstream)?;
        evals.push(eval);
        eval_keys.push(key);
    }

    // 7. Studies beyond the paper (each off unless configured).
    let main = studies::Main {
        demos: &demos,
        deploy: &deploy,
        deploy_counts: &deploy_counts,
        scores: &scores,
        base: (&base_vm, &base_policy, &tok),
        k_deploy: &k_deploy,
        k_detect: &k_detect,
        distal: &distal,
        distal_dir: ctx.run.dir("finetune_distal"),
        k_distal_ft: &ft_keys[2],
        distal_eval: &evals[3],
        k_distal_eval: &eval_keys[3],
    };
    let ablations = studies::run_ablations(&mut ctx, &main)?;
    let rounds = studies::run_rounds(&mut ctx, &main)?;

    let mut outputs = RunOutputs {
        cfg: cfg.clone(),
        root: out.to_path_buf(),
        timings: ctx.timings,
        base_train,
        demo_frames: demos.len(),
        deploy_counts,
        deploy,
        scores,
        auroc,
        distal,
        recap,
        finetunes,
        evals,
        ablations,
        rounds,
        sweep: Vec::new(),
    };
    outputs.sweep = studies::run_sweep(cfg, out, &outputs, resume, log)?;
    Ok(outputs)
}

/// A benchmark dataset of this run as a frame store with the policy's
/// cameras, with scene layouts replayed when the policy needs them.
fn load_store(cfg: &ExperimentConfig, data: &Path) -> Result<FrameStore> {
    let mut s = FrameStore::load_cameras(&Dataset::open(data)?, cfg.policy.cameras)?;
    if cfg.privileged_layout {
        s.replay_layouts()?;
        s.privileged = true;
    }
    Ok(s)
}

/// A labels stage's body: rewards from `source` → returns → value net on
/// the frozen tower's tokens → advantages → labels, written to `work` as
/// `labels.json` and `labels.parquet` (keyed by the dataset's `index`).
#[allow(clippy::too_many_arguments)]
fn label_stage(
    cfg: &ExperimentConfig,
    work: &Path,
    store: &FrameStore,
    cache: &TokenCache,
    tok: &WordTokenizer,
    base_policy: &MiniPi05,
    source: &RewardSource,
    what: &str,
) -> Result<()> {
    let mut vcfg = cfg.value.clone();
    vcfg.net = distal_nn::value::ValueConfig {
        layers: cfg.value.net.layers,
        width: cfg.value.net.width,
        heads: cfg.value.net.heads,
        mlp: cfg.value.net.mlp,
        head_hidden: cfg.value.net.head_hidden,
        num_bins: cfg.value.net.num_bins,
        ..distal_nn::value::ValueConfig::for_policy(base_policy.config())
    };
    vcfg.train.seed = cfg.seed;
    let pb = train_bar(vcfg.train.steps, &format!("value {what}"));
    let run = label_frames(store, cache, tok, source, &vcfg, &mut on_step(&pb))?;
    pb.finish_and_clear();
    let file = LabelFile::from(run);
    // The same per-frame arrays as a parquet table keyed by the deployment
    // dataset's `index` (joinable by LeRobot scripts).
    let mut cols = vec![
        ("reward", TableColumn::F64(file.rewards.clone())),
        ("return", TableColumn::F64(file.returns.clone())),
        ("value", TableColumn::F64(file.values.clone())),
        ("advantage", TableColumn::F64(file.advantages.clone())),
        ("label", TableColumn::Bool(file.labels.clone())),
    ];
    if let RewardSource::Distance { distances, .. } = source {
        cols.insert(0, ("distance", TableColumn::F64(distances.clone())));
    }
    write_frame_table(
        &work.join("labels.parquet"),
        &store.layout.lengths(),
        0,
        &cols,
    )?;
    write_json(&work.join("labels.json"), &file)
}

/// A fine-tune stage's body: the action expert from the base policy on
/// `store`, success-filtered without conditioning (`labels` = None, SFT) or
/// on every frame with its advantage label (RECAP, DistAL).
#[allow(clippy::too_many_arguments)]
fn finetune_stage(
    cfg: &ExperimentConfig,
    log: Log<'_>,
    work: &Path,
    store: &FrameStore,
    cache: &TokenCache,
    labels: Option<&Vec<bool>>,
    (base_vm, base_policy, tok): (&VarMap, &MiniPi05, &WordTokenizer),
    what: &str,
) -> Result<()> {
    let train = PolicyTrainConfig {
        train: distal_nn::train::TrainConfig {
            seed: cfg.seed,
            ..cfg.finetune.train.clone()
        },
        expert_only: true,
        flow_samples: cfg.finetune.flow_samples,
    };
    let (frames, cond) = match labels {
        None => {
            let ep = store.layout.episode_of_frames();
            (
                (0..store.len())
                    .filter(|&f| store.episodes[ep[f]].success)
                    .collect::<Vec<_>>(),
                Conditioning::None,
            )
        }
        Some(l) => (
            (0..store.len()).collect(),
            Conditioning::Advantage {
                labels: l.clone(),
                dropout: cfg.finetune.label_dropout,
            },
        ),
    };
    let pcfg = base_policy.config().clone();
    if frames.is_empty() {
        // Nothing to imitate: success-filtered SFT is the base policy.
        log(&format!(
            "finetune {what}: no successful deployment episode; it is the base policy"
        ));
        PolicyFiles::save(work, base_vm, &pcfg, tok)?;
        return write_json(
            &work.join("train.json"),
            &TrainSummary::new(0, Vec::new(), 0.0),
        );
    }
    train_and_save(
        store,
        &frames,
        tok,
        &pcfg,
        &train,
        Some(base_vm),
        &cond,
        Some(cache),
        work,
        &format!("finetune {what}"),
    )
}

/// An evaluation stage of the policy in `src` (a stage directory), keyed
/// on the evaluation settings and `upstream`; returns its file and key.
fn eval_stage(
    ctx: &mut Ctx<'_>,
    stage: &str,
    name: &str,
    src: &Path,
    conditioned: bool,
    upstream: &StageKey,
) -> Result<(EvalFile, StageKey)> {
    let cfg = ctx.cfg;
    // The CFG sweep matters only to the conditioned policies.
    let mut eval_cfg = cfg.eval.clone();
    if !conditioned {
        eval_cfg.guidance.clear();
    }
    let key = StageKey::new(
        stage,
        &(
            &eval_cfg,
            &cfg.perturbations,
            &cfg.perturbation_level,
            &cfg.seed,
        ),
        &[upstream],
    );
    let dir = ctx.stage(stage, &key, |c, work| {
        write_json(
            &work.join("eval.json"),
            &evaluate(c.cfg, name, src, conditioned)?,
        )
    })?;
    Ok((read_json(&dir.join("eval.json"))?, key))
}

fn deploy_cache<'c>(
    c: &'c mut Ctx<'_>,
    policy: &MiniPi05,
    store: &FrameStore,
) -> Result<&'c TokenCache> {
    if c.deploy_cache.is_none() {
        let pb = progress::bar(store.len() as u64, "tower cache");
        let cache = TokenCache::build(policy, store, &|n| pb.set_position(n as u64))?;
        pb.finish_and_clear();
        c.deploy_cache = Some(cache);
    }
    Ok(c.deploy_cache.as_ref().expect("just built"))
}

/// Per-task tasks of the configuration (for tables), in order.
pub fn task_list(cfg: &ExperimentConfig) -> Vec<TaskKind> {
    cfg.task_kinds().unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_plans_per_variant_and_per_task() {
        let cfg = ExperimentConfig::quick();
        let vars = variants(&cfg, true).unwrap();
        assert_eq!(vars.len(), 8);
        let pv = episode_plan(&vars, 3, 0);
        assert_eq!(pv.len(), 24);
        assert_eq!(&pv[..4], &[(0, 0), (0, 1), (0, 2), (1, 0)]);
        // 10 per task over 4 variants each: 3, 3, 2, 2, in variant order.
        let pt = episode_plan(&vars, 3, 10);
        assert_eq!(pt.len(), 20);
        for task in 0..2 {
            let counts: Vec<usize> = (0..4)
                .map(|k| pt.iter().filter(|(vi, _)| *vi == task * 4 + k).count())
                .collect();
            assert_eq!(counts, [3, 3, 2, 2]);
        }
        // Every (variant, index) pair is distinct: distinct episode seeds.
        let mut sorted = pt.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), pt.len());
        // The paper preset: 50 rollouts per task of 6 tasks.
        let paper = ExperimentConfig::paper();
        let pvars = variants(&paper, true).unwrap();
        let plan = episode_plan(
            &pvars,
            paper.deploy.episodes_per_variant,
            paper.deploy.episodes_per_task,
        );
        assert_eq!(plan.len(), 6 * 50);
    }
}
