//! The run context ([`Ctx`]: the run directory, the timings, the log) and
//! the stages' bodies, each a call of the pipeline with this run's
//! settings: the base policy's training, the deployment rollouts, and one
//! arm of the method ([`run_arm`]: labels → fine-tune → evaluation), which
//! the paper's protocol, the ablations and the rounds all run.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use candle_nn::VarMap;
use distal_data::{Dataset, TableColumn, write_frame_table};
use distal_nn::mini_pi05::MiniPi05;
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer};
use distal_nn::train::TrainConfig;
use distal_sim::EnvConfig;
use distal_sim::record;

use super::config::ExperimentConfig;
use super::manifest::{RunDir, StageKey};
use super::outputs::{EvalFile, HeldOutLoss, LabelFile, StageTiming, TrainSummary, VariantCount};
use crate::json::{read_json, write_json};
use crate::pipeline::eval::{EvalSetup, evaluate};
use crate::pipeline::frames::FrameStore;
use crate::pipeline::labels::{ValueInputs, label_deployment, stratified_split};
use crate::pipeline::perception::{PerceptionConfig, pretrain_tower, render_data};
use crate::pipeline::policy_train::{
    Conditioning, PolicyFiles, PolicyTrainConfig, TokenCache, train_policy, validation_loss,
};
use crate::pipeline::recording::{record_demos, record_rollouts};
use crate::pipeline::rewards::RewardSource;
use crate::pipeline::rollout::{RolloutConfig, episode_plan};
use crate::progress;

/// Episode seeds of the deployment, offset from `master seed × 10⁷` so that
/// demonstrations, deployment and evaluation never share an episode.
pub(super) const DEPLOY_SEEDS: u64 = 1_000_000;

/// A stage-level message sink (the CLI prints them to stderr).
pub type Log<'a> = &'a dyn Fn(&str);

/// The run context: the configuration, the run directory, the timings of
/// this invocation and the log.
pub(super) struct Ctx<'a> {
    pub cfg: &'a ExperimentConfig,
    pub run: RunDir,
    pub timings: Vec<StageTiming>,
    pub log: Log<'a>,
}

impl Ctx<'_> {
    /// Runs `body` for `stage` unless resuming finds it done with `key`;
    /// returns the stage's directory.
    pub fn stage(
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

/// The base policy, loaded: the weights, the policy and its tokenizer.
#[derive(Clone, Copy)]
pub(super) struct Base<'a> {
    pub varmap: &'a VarMap,
    pub policy: &'a MiniPi05,
    pub tok: &'a WordTokenizer,
}

/// The cameras a run records.
fn env_config(cfg: &ExperimentConfig) -> EnvConfig {
    record::recording_config(cfg.image_size, cfg.image_size)
}

/// Stage `demos`: `demos.per_task` expert demonstrations of each task.
pub(super) fn demos(cfg: &ExperimentConfig, out: &Path) -> Result<()> {
    record_demos(
        &cfg.task_kinds()?,
        cfg.demos.per_task,
        cfg.seed,
        env_config(cfg),
        out,
    )
}

/// A benchmark dataset of this run as a frame store with the policy's
/// cameras, with scene layouts replayed when the policy needs them.
pub(super) fn load_store(cfg: &ExperimentConfig, data: &Path) -> Result<FrameStore> {
    let mut s = FrameStore::load_cameras(&Dataset::open(data)?, cfg.policy.cameras)?;
    if cfg.privileged_layout {
        s.replay_layouts()?;
        s.privileged = true;
    }
    Ok(s)
}

/// The demonstrations as a frame store: with scene layouts when the tower's
/// perception loss (see `MiniPi05::loss_with_perception`) or the privileged
/// state needs them.
pub(super) fn load_demos(cfg: &ExperimentConfig, data: &Path) -> Result<FrameStore> {
    let mut demos = FrameStore::load_cameras(&Dataset::open(data)?, cfg.policy.cameras)?;
    if cfg.policy.perception_dim > 0 || cfg.privileged_layout {
        demos.replay_layouts()?;
        demos.privileged = cfg.privileged_layout;
    }
    Ok(demos)
}

/// `cfg.train` with the run's master seed.
fn seeded(cfg: &ExperimentConfig, train: &TrainConfig) -> TrainConfig {
    TrainConfig {
        seed: cfg.seed,
        ..train.clone()
    }
}

/// Trains a policy on `frames` of `store` and saves it, with its
/// `train.json`, to `out`.
#[allow(clippy::too_many_arguments)]
fn train_and_save(
    store: &FrameStore,
    frames: &[usize],
    tok: &WordTokenizer,
    policy_cfg: &distal_nn::mini_pi05::PolicyConfig,
    train: &PolicyTrainConfig,
    init: Option<&VarMap>,
    cond: &Conditioning,
    cache: Option<&TokenCache>,
    out: &Path,
    what: &str,
) -> Result<()> {
    let pb = progress::bar(train.train.steps as u64, what);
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
        &mut progress::on_step(&pb),
    )?;
    pb.finish_and_clear();
    let summary = TrainSummary::new(frames.len(), losses, t0.elapsed().as_secs_f64());
    PolicyFiles::save(out, &vm, policy_cfg, tok)?;
    write_json(&out.join("train.json"), &summary)?;
    Ok(())
}

/// Stage `base`: the tokenizer of the demonstrations' instructions, the
/// tower's perception pretraining when configured, and behaviour cloning.
pub(super) fn base(cfg: &ExperimentConfig, demos: &FrameStore, work: &Path) -> Result<()> {
    let tok = WordTokenizer::build(
        demos.episodes.iter().map(|e| e.instruction.as_str()),
        cfg.prompt_len()?,
    );
    let pcfg = cfg.policy_config(tok.len(), tok.max_len);
    let frames: Vec<usize> = (0..demos.len()).collect();
    let train = PolicyTrainConfig {
        train: seeded(cfg, &cfg.bc.train),
        ..cfg.bc.clone()
    };
    // The tower's perception pretraining (SigLIP's stand-in), if any.
    let init = if cfg.policy.perception_dim > 0 {
        let pc = &cfg.perception;
        let pc = PerceptionConfig {
            seed: pc.seed + cfg.seed * 10_000_000,
            train: seeded(cfg, &pc.train),
            ..pc.clone()
        };
        let tasks = cfg.task_kinds()?;
        let pb = progress::bar(
            (tasks.len() * pc.episodes_per_task) as u64,
            "perception data",
        );
        let data = render_data(&tasks, cfg.image_size, &pc, &|n| pb.set_position(n as u64))?;
        pb.finish_and_clear();
        let pb = progress::bar(pc.train.steps as u64, "perception");
        let t0 = Instant::now();
        let (vm, losses) = pretrain_tower(&data, &pcfg, &pc, &mut progress::on_step(&pb))?;
        pb.finish_and_clear();
        write_json(
            &work.join("perception.json"),
            &TrainSummary::new(data.len(), losses, t0.elapsed().as_secs_f64()),
        )?;
        Some(vm)
    } else {
        None
    };
    train_and_save(
        demos,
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
}

/// Rolls the policy in `policy_dir` out `deploy.episodes_per_variant`
/// times on every variant (prompted with `label` and CFG weight
/// `guidance`) from the episode-seed block `block`, records them into
/// `out` and counts the successes per variant.
pub(super) fn deploy(
    cfg: &ExperimentConfig,
    policy_dir: &Path,
    out: &Path,
    label: Option<AdvantageLabel>,
    guidance: f64,
    block: u64,
) -> Result<Vec<VariantCount>> {
    let (_, policy, tok) = PolicyFiles::load(policy_dir)?;
    let vars = cfg.variants(true)?;
    let eps: Vec<_> = episode_plan(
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
    let rollout = RolloutConfig {
        seed: cfg.seed,
        privileged_layout: cfg.privileged_layout,
        label,
        guidance,
        ..cfg.deploy.rollout.clone()
    };
    let summaries = record_rollouts(&policy, &tok, &eps, env_config(cfg), &rollout, out)?;
    Ok(VariantCount::tally(&summaries, &vars))
}

/// The frozen tower's tokens of `store`, built into `slot` on first use.
pub(super) fn tower_cache<'c>(
    slot: &'c mut Option<TokenCache>,
    policy: &MiniPi05,
    store: &FrameStore,
) -> Result<&'c TokenCache> {
    if slot.is_none() {
        let pb = progress::bar(store.len() as u64, "tower cache");
        let cache = TokenCache::build(policy, store, &|n| pb.set_position(n as u64))?;
        pb.finish_and_clear();
        *slot = Some(cache);
    }
    Ok(slot.as_ref().expect("just built"))
}

/// A labels stage's body: rewards from `source` → returns → value net
/// (`value.encoder`: its own tower by default) → advantages → labels, written to `work` as
/// `labels.json` and `labels.parquet` (keyed by the dataset's `index`).
fn label_stage(
    cfg: &ExperimentConfig,
    work: &Path,
    store: &FrameStore,
    cache: &TokenCache,
    base: Base<'_>,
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
        ..distal_nn::value::ValueConfig::for_policy(base.policy.config())
    };
    vcfg.train.seed = cfg.seed;
    let pb = progress::bar(vcfg.train.steps as u64, &format!("value {what}"));
    let inputs = ValueInputs {
        policy: base.policy.config(),
        varmap: base.varmap,
        cache,
    };
    let run = label_deployment(
        store,
        inputs,
        base.tok,
        source,
        &vcfg,
        &mut progress::on_step(&pb),
    )?;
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

/// The training seed of a fine-tune's training run `j` (0 is the run's
/// master seed, so one training run is what it always was).
pub(super) fn finetune_seed(cfg: &ExperimentConfig, j: usize) -> u64 {
    cfg.seed
        .wrapping_add((j as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The directories of a fine-tune stage's `n` training runs: run 0 is the
/// stage directory itself, run `j ≥ 1` its `seed_<j>/`.
pub(super) fn seed_dirs(stage_dir: &Path, n: usize) -> Vec<PathBuf> {
    (0..n.max(1))
        .map(|j| {
            if j == 0 {
                stage_dir.to_path_buf()
            } else {
                stage_dir.join(format!("seed_{j}"))
            }
        })
        .collect()
}

/// A fine-tune stage's body: `finetune.seeds` training runs (see
/// [`seed_dirs`]) of [`finetune_run`]; the stage's `train.json` is run 0's,
/// with the others' summaries in its `seeds`.
#[allow(clippy::too_many_arguments)]
fn finetune_stage(
    cfg: &ExperimentConfig,
    log: Log<'_>,
    work: &Path,
    store: &FrameStore,
    cache: &TokenCache,
    labels: Option<&Vec<bool>>,
    base: Base<'_>,
    what: &str,
) -> Result<()> {
    let n = cfg.finetune.seeds.max(1);
    let dirs = seed_dirs(work, n);
    for (j, dir) in dirs.iter().enumerate() {
        let what = if n > 1 {
            format!("{what} (training seed {}/{n})", j + 1)
        } else {
            what.to_string()
        };
        finetune_run(cfg, log, dir, j, store, cache, labels, base, &what)?;
    }
    if n > 1 {
        let mut first: TrainSummary = read_json(&work.join("train.json"))?;
        for dir in &dirs[1..] {
            first.seeds.push(read_json(&dir.join("train.json"))?);
        }
        write_json(&work.join("train.json"), &first)?;
    }
    Ok(())
}

/// One training run `j` of a fine-tune, into `work`: the action expert
/// from the base policy on `store`, success-filtered without conditioning
/// (`labels` = None, SFT) or on every frame with its advantage label
/// (RECAP, DistAL).
#[allow(clippy::too_many_arguments)]
fn finetune_run(
    cfg: &ExperimentConfig,
    log: Log<'_>,
    work: &Path,
    j: usize,
    store: &FrameStore,
    cache: &TokenCache,
    labels: Option<&Vec<bool>>,
    base: Base<'_>,
    what: &str,
) -> Result<()> {
    let train = PolicyTrainConfig {
        train: TrainConfig {
            seed: finetune_seed(cfg, j),
            ..cfg.finetune.train.clone()
        },
        expert_only: true,
        flow_samples: cfg.finetune.flow_samples,
        prefix_cache: cfg.finetune.prefix_cache,
    };
    std::fs::create_dir_all(work).with_context(|| format!("creating {}", work.display()))?;
    // The held-out episodes: the same for every fine-tune of the run.
    let success: Vec<bool> = store.episodes.iter().map(|e| e.success).collect();
    let held = stratified_split(&success, cfg.finetune.validation_fraction, cfg.seed);
    let mut is_held = vec![false; success.len()];
    for &e in &held {
        is_held[e] = true;
    }
    let ep = store.layout.episode_of_frames();
    // SFT imitates (and is validated on) successful episodes only.
    let wanted = |f: usize| labels.is_some() || success[ep[f]];
    let (val, frames): (Vec<usize>, Vec<usize>) = (0..store.len())
        .filter(|&f| wanted(f))
        .partition(|&f| is_held[ep[f]]);
    let cond = match labels {
        None => Conditioning::None,
        Some(l) => Conditioning::Advantage {
            labels: l.clone(),
            dropout: cfg.finetune.label_dropout,
        },
    };
    let pcfg = base.policy.config().clone();
    if frames.is_empty() {
        // Nothing to imitate: success-filtered SFT is the base policy.
        log(&format!(
            "finetune {what}: no successful deployment episode to train on; it is the base policy"
        ));
        PolicyFiles::save(work, base.varmap, &pcfg, base.tok)?;
        return write_json(
            &work.join("train.json"),
            &TrainSummary::new(0, Vec::new(), 0.0),
        );
    }
    train_and_save(
        store,
        &frames,
        base.tok,
        &pcfg,
        &train,
        Some(base.varmap),
        &cond,
        Some(cache),
        work,
        &format!("finetune {what}"),
    )?;
    if val.is_empty() {
        return Ok(());
    }
    let (_, tuned, _) = PolicyFiles::load(work)?;
    let l = labels.map(Vec::as_slice);
    let loss = validation_loss(store, &val, base.tok, &tuned, l, Some(cache), cfg.seed)?;
    let base_loss = validation_loss(
        store,
        &val,
        base.tok,
        base.policy,
        None,
        Some(cache),
        cfg.seed,
    )?;
    let mut summary: TrainSummary = read_json(&work.join("train.json"))?;
    let mut episodes: Vec<usize> = val.iter().map(|&f| ep[f]).collect();
    episodes.dedup();
    summary.validation = Some(HeldOutLoss {
        episodes: episodes.len(),
        frames: val.len(),
        loss,
        base_loss,
    });
    write_json(&work.join("train.json"), &summary)
}

/// An evaluation stage of the policy trained in `srcs` (its training runs'
/// directories, see [`seed_dirs`]), keyed on the evaluation settings and
/// `upstream`; returns its file and key.
pub(super) fn eval_stage(
    ctx: &mut Ctx<'_>,
    stage: &str,
    name: &str,
    srcs: &[PathBuf],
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
        let setup = EvalSetup {
            cfg: &c.cfg.eval,
            variants: c.cfg.variants(c.cfg.eval.perturbed)?,
            seed: c.cfg.seed,
            image_size: c.cfg.image_size,
            privileged_layout: c.cfg.privileged_layout,
        };
        write_json(
            &work.join("eval.json"),
            &evaluate(&setup, name, srcs, conditioned)?,
        )
    })?;
    Ok((read_json(&dir.join("eval.json"))?, key))
}

/// How an arm's labels are made: the labels stage's key and the reward.
pub(super) struct Labels {
    /// The key of the stage `labels_<arm>`.
    pub key: StageKey,
    /// The per-frame reward.
    pub source: RewardSource,
}

/// One arm of the method, fine-tuned from the base policy: its stages are
/// `labels_<name>` (when it has labels), `finetune_<name>` and
/// `eval_<name>`.
pub(super) struct Arm<'a> {
    /// The stages' suffix (`distal`, `abl_k50`, `r2`).
    pub name: String,
    /// The evaluated policy's name (`distal`, `abl_k50`, `distal_r2`).
    pub policy: String,
    /// What the progress bars and the log call it.
    pub what: String,
    /// The frames it labels and trains on.
    pub store: &'a FrameStore,
    /// Its labels; `None` trains on the successful episodes without
    /// conditioning (SFT), evaluated unconditioned.
    pub labels: Option<Labels>,
    /// The keys the fine-tune depends on besides the labels'.
    pub inputs: Vec<&'a StageKey>,
}

/// What an arm produced.
pub(super) struct ArmRun {
    /// Its labels, if it has any.
    pub labels: Option<LabelFile>,
    /// Its fine-tune's training.
    pub train: TrainSummary,
    /// Its fine-tune's directory (the policy of training run 0) and key.
    pub dir: PathBuf,
    /// The fine-tune's key.
    pub key: StageKey,
    /// Its evaluation.
    pub eval: EvalFile,
    /// The evaluation's key.
    pub eval_key: StageKey,
}

/// Runs (or resumes) one arm: labels → fine-tune → evaluation. `cache`
/// holds the frozen tower's tokens of `arm.store`, built on first use.
pub(super) fn run_arm(
    ctx: &mut Ctx<'_>,
    base: Base<'_>,
    arm: &Arm<'_>,
    cache: &mut Option<TokenCache>,
) -> Result<ArmRun> {
    let labels = match &arm.labels {
        Some(l) => {
            let stage = format!("labels_{}", arm.name);
            let dir = ctx.stage(&stage, &l.key, |c, work| {
                let cache = tower_cache(cache, base.policy, arm.store)?;
                label_stage(c.cfg, work, arm.store, cache, base, &l.source, &arm.what)
            })?;
            Some(read_json::<LabelFile>(&dir.join("labels.json"))?)
        }
        None => None,
    };
    let stage = format!("finetune_{}", arm.name);
    let mut upstream = arm.inputs.clone();
    if let Some(l) = &arm.labels {
        upstream.push(&l.key);
    }
    let key = StageKey::new(&stage, &ctx.cfg.finetune, &upstream);
    let dir = ctx.stage(&stage, &key, |c, work| {
        let cache = tower_cache(cache, base.policy, arm.store)?;
        let l = labels.as_ref().map(|l| &l.labels);
        finetune_stage(c.cfg, c.log, work, arm.store, cache, l, base, &arm.what)
    })?;
    let train: TrainSummary = read_json(&dir.join("train.json"))?;
    let conditioned = labels.is_some();
    let dirs = seed_dirs(&dir, ctx.cfg.finetune.seeds);
    let (eval, eval_key) = eval_stage(
        ctx,
        &format!("eval_{}", arm.name),
        &arm.policy,
        &dirs,
        conditioned,
        &key,
    )?;
    Ok(ArmRun {
        labels,
        train,
        dir,
        key,
        eval,
        eval_key,
    })
}
