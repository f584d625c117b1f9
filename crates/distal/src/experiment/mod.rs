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
//! unchanged. The modules: [`config`] (every knob), [`ablation`] (the
//! reward ablations' names), [`outputs`] (every result record),
//! `stages` (the run context, the stages' bodies and one arm of the
//! method), `studies` (the ablations and the rounds), [`report`].

pub mod ablation;
pub mod config;
pub mod manifest;
pub mod outputs;
pub mod pretrained;
pub mod report;
mod stages;
mod studies;

use std::path::Path;

use anyhow::Result;

use crate::json::{read_json, write_json};
use crate::pipeline::auroc::auroc_cells;
use crate::pipeline::detect::{DetectorId, score_detectors};
use crate::pipeline::policy_train::{PolicyFiles, TokenCache};
use crate::pipeline::rewards::RewardSource;
pub use config::ExperimentConfig;
use manifest::{RunDir, StageKey};
use outputs::{AurocCell, DetectorScores};
pub use outputs::{
    EvalEpisode, EvalFile, LabelFile, POLICIES, RunOutputs, StageTiming, TrainSummary, VariantCount,
};
pub use stages::Log;
use stages::{Arm, Base, Ctx, Labels, run_arm};

/// Runs (or resumes) every stage into `out` and returns their outputs.
pub fn run(cfg: &ExperimentConfig, out: &Path, resume: bool, log: Log<'_>) -> Result<RunOutputs> {
    cfg.validate()?;
    let mut ctx = Ctx {
        cfg,
        run: RunDir::open(out, resume)?,
        timings: Vec::new(),
        log,
    };
    write_json(&out.join("config.json"), cfg)?;
    distal_core::atomic::write(&out.join("config.toml"), cfg.to_toml().as_bytes())?;

    // 1–2a. Demonstrations and the base policy.
    let Front {
        demos,
        k_base,
        base_dir,
        ..
    } = demos_and_base(&mut ctx, &cfg.base_artifact)?;
    let base_train: TrainSummary = read_json(&base_dir.join("train.json"))?;
    let base_pretrained = pretrained::loaded(&base_dir)?;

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
        let counts = stages::deploy(
            c.cfg,
            &base_dir,
            &work.join("data"),
            None,
            c.cfg.deploy.rollout.guidance,
            stages::DEPLOY_SEEDS,
        )?;
        write_json(&work.join("counts.json"), &counts)
    })?;
    let deploy_counts: Vec<VariantCount> = read_json(&deploy_dir.join("counts.json"))?;
    let deploy = stages::load_store(cfg, &deploy_dir.join("data"))?;
    let (base_vm, base_policy, tok) = PolicyFiles::load(&base_dir)?;
    let base = Base {
        varmap: &base_vm,
        policy: &base_policy,
        tok: &tok,
    };

    // 3. Detectors.
    let k_detect = StageKey::new("detect", &cfg.detect, &[&k_deploy]);
    let detect_dir = ctx.stage("detect", &k_detect, |c, work| {
        let (d, seed) = (&c.cfg.detect, c.cfg.seed);
        let s = score_detectors(d, seed, base.policy, base.tok, &demos, &deploy)?;
        write_json(&work.join("scores.json"), &s)?;
        write_json(
            &work.join("auroc.json"),
            &auroc_cells(d, seed, &deploy, &s)?,
        )
    })?;
    let scores: DetectorScores = read_json(&detect_dir.join("scores.json"))?;
    let auroc: Vec<AurocCell> = read_json(&detect_dir.join("auroc.json"))?;

    // 4–6. The base policy's evaluation, then the three arms of Table III
    // (fine-tunes of the action expert from the base policy on the same
    // deployment set): success-filtered SFT, RECAP's binary reward and
    // DistAL's kNN reward.
    let (eval_base, _) = stages::eval_stage(
        &mut ctx,
        "eval_base",
        "base",
        std::slice::from_ref(&base_dir),
        false,
        &k_base,
    )?;
    let mut deploy_cache: Option<TokenCache> = None;
    let mut arm = |name: &str, labels: Option<Labels>| {
        let arm = Arm {
            name: name.into(),
            policy: name.into(),
            what: name.into(),
            store: &deploy,
            labels,
            inputs: vec![&k_deploy],
        };
        run_arm(&mut ctx, base, &arm, &mut deploy_cache)
    };
    let sft = arm("sft", None)?;
    let recap = arm(
        "recap",
        Some(Labels {
            key: StageKey::new(
                "labels_recap",
                &(&cfg.value, &cfg.recap_c_fail),
                &[&k_deploy],
            ),
            source: RewardSource::Binary {
                c_fail: cfg.recap_c_fail,
            },
        }),
    )?;
    let distal = arm(
        "distal",
        Some(Labels {
            key: StageKey::new("labels_distal", &(&cfg.value, &cfg.reward), &[&k_detect]),
            source: RewardSource::Distance {
                distances: scores.get(DetectorId::KNN)?,
                cfg: cfg.reward,
            },
        }),
    )?;
    let distal_file = distal.labels.clone().expect("DistAL has labels");

    // 7. Studies beyond the paper (each off unless configured).
    let mut main = studies::Main {
        demos: &demos,
        deploy: &deploy,
        deploy_cache: &mut deploy_cache,
        deploy_counts: &deploy_counts,
        scores: &scores,
        base,
        k_deploy: &k_deploy,
        k_detect: &k_detect,
        distal: &distal_file,
        distal_dir: distal.dir.clone(),
        k_distal_ft: &distal.key,
        distal_eval: &distal.eval,
        k_distal_eval: &distal.eval_key,
    };
    let ablations = studies::run_ablations(&mut ctx, &mut main)?;
    let rounds = studies::run_rounds(&mut ctx, &main)?;

    let mut outputs = RunOutputs {
        cfg: cfg.clone(),
        root: out.to_path_buf(),
        lock: ctx.run.lock(),
        timings: ctx.timings,
        base_train,
        base_pretrained,
        demo_frames: demos.len(),
        deploy_counts,
        deploy,
        scores,
        auroc,
        recap: recap.labels.expect("RECAP has labels"),
        distal: distal_file,
        finetunes: vec![
            ("sft".into(), sft.train),
            ("recap".into(), recap.train),
            ("distal".into(), distal.train),
        ],
        evals: vec![eval_base, sft.eval, recap.eval, distal.eval],
        ablations,
        rounds,
        sweep: Vec::new(),
    };
    outputs.sweep = run_sweep(cfg, out, &outputs, resume, log)?;
    Ok(outputs)
}

/// What the first two stages leave: the demonstrations and the base policy.
struct Front {
    demos: crate::pipeline::frames::FrameStore,
    demos_dir: std::path::PathBuf,
    k_base: StageKey,
    base_dir: std::path::PathBuf,
}

/// The key of the `demos` stage of `cfg`.
fn demos_key(cfg: &ExperimentConfig) -> StageKey {
    StageKey::new(
        "demos",
        &(&cfg.seed, &cfg.tasks, &cfg.image_size, &cfg.demos),
        &[],
    )
}

/// The key of the `base` stage of `cfg`: what a pretrained base's manifest
/// must hold to stand for it.
pub fn base_stage_key(cfg: &ExperimentConfig) -> Result<StageKey> {
    Ok(StageKey::new(
        "base",
        &base_settings(cfg)?,
        &[&demos_key(cfg)],
    ))
}

/// The settings the base stage's key hashes (besides the demonstrations').
fn base_settings(cfg: &ExperimentConfig) -> Result<serde_json::Value> {
    let perception = (cfg.policy.perception_dim > 0).then_some(&cfg.perception);
    Ok(serde_json::to_value((
        &cfg.policy,
        cfg.prompt_len()?,
        &cfg.bc,
        perception,
        cfg.privileged_layout,
    ))?)
}

/// Stages `demos` and `base`: the base policy is the pretrained artifact
/// that `base_artifact` selects when one matches (see [`pretrained`]), and
/// is trained otherwise.
fn demos_and_base(ctx: &mut stages::Ctx<'_>, base_artifact: &str) -> Result<Front> {
    let cfg = ctx.cfg;
    let k_demos = demos_key(cfg);
    let demos_dir = ctx.stage("demos", &k_demos, |c, work| {
        stages::demos(c.cfg, &work.join("data"))
    })?;
    let demos = stages::load_demos(cfg, &demos_dir.join("data"))?;
    let k_base = base_stage_key(cfg)?;
    let base_dir = ctx.stage("base", &k_base, |c, work| {
        let demo_hash = pretrained::demo_set_hash(&demos_dir.join("data"))?;
        let (found, why) = pretrained::select(base_artifact, &k_base, &demo_hash)?;
        match found {
            Some((dir, m)) => {
                (c.log)(&format!(
                    "base: the pretrained base policy {} ({} steps of behaviour cloning, {:.0} s on {}, commit {})",
                    dir.display(),
                    m.steps,
                    m.seconds,
                    m.machine,
                    m.git_commit.as_deref().unwrap_or("unknown")
                ));
                pretrained::install(&dir, work)
            }
            None => {
                (c.log)(&format!(
                    "base: training the base policy, {} steps at batch {} ({why}; the progress bar shows the time left)",
                    c.cfg.bc.train.steps, c.cfg.bc.train.batch_size
                ));
                stages::base(c.cfg, &demos, work)
            }
        }
    })?;
    Ok(Front {
        demos,
        demos_dir,
        k_base,
        base_dir,
    })
}

/// `distal experiment pretrain`: stages `demos` and `base` of `cfg` in the
/// run directory `run_dir` (always training; `resume` reuses finished
/// stages), then the base policy as an artifact in `out` (see
/// [`pretrained`]); returns its manifest.
pub fn pretrain(
    cfg: &ExperimentConfig,
    run_dir: &Path,
    out: &Path,
    resume: bool,
    log: Log<'_>,
) -> Result<pretrained::BaseManifest> {
    cfg.validate()?;
    let mut ctx = stages::Ctx {
        cfg,
        run: RunDir::open(run_dir, resume)?,
        timings: Vec::new(),
        log,
    };
    write_json(&run_dir.join("config.json"), cfg)?;
    let front = demos_and_base(&mut ctx, "none")?;
    let seconds = ctx
        .timings
        .iter()
        .find(|t| t.stage == "base")
        .map_or(0.0, |t| t.seconds);
    let demo_hash = pretrained::demo_set_hash(&front.demos_dir.join("data"))?;
    let mut settings = serde_json::Map::new();
    settings.insert("base".into(), base_settings(cfg)?);
    settings.insert(
        "demos".into(),
        serde_json::to_value((&cfg.seed, &cfg.tasks, &cfg.image_size, &cfg.demos))?,
    );
    let m = pretrained::manifest_of(
        &front.base_dir,
        &front.k_base,
        &demo_hash,
        &cfg.preset,
        serde_json::Value::Object(settings),
        seconds,
    )?;
    pretrained::export(&front.base_dir, &m, out)?;
    Ok(m)
}

/// The demonstration-count sweep: the paper's protocol (no studies) once
/// per count in `sweep/demos_<n>/`, each with its own report; a count
/// equal to this run's reuses this run's numbers.
fn run_sweep(
    cfg: &ExperimentConfig,
    root: &Path,
    this: &RunOutputs,
    resume: bool,
    log: Log<'_>,
) -> Result<Vec<outputs::SweepPoint>> {
    let mut counts = cfg.studies.sweep_demos.clone();
    counts.sort_unstable();
    counts.dedup();
    let mut out = Vec::new();
    for n in counts {
        if n == cfg.demos.per_task {
            out.push(studies::sweep_point(this, ".".into()));
            continue;
        }
        let mut sub = cfg.clone();
        sub.demos.per_task = n;
        sub.studies = config::StudiesConfig::default();
        let rel = format!("sweep/demos_{n}");
        let dir = root.join(&rel);
        log(&format!(
            "sweep: {n} demonstrations per task → {}",
            dir.display()
        ));
        let sub_log = |msg: &str| log(&format!("  [demos {n}] {msg}"));
        let o = run(&sub, &dir, resume, &sub_log)?;
        let r = report::build(&o);
        report::write(&o, &r)?;
        out.push(studies::sweep_point(&o, rel));
    }
    Ok(out)
}
