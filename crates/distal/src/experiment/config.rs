//! The experiment's configuration: presets and TOML overrides.
//!
//! Every knob of every stage lives in [`ExperimentConfig`]. A run starts
//! from a preset (`quick`, `paper` or `tiny`) and a `--config FILE.toml`
//! overrides any subset of it, e.g.
//!
//! ```toml
//! preset = "paper"   # the base (else --preset, else quick)
//! tasks = ["push_block", "pick_place"]
//! [demos]
//! per_task = 40
//! [bc.train]
//! steps = 2000
//! ```
//!
//! The file's `preset` is the base its other keys override; a `--preset`
//! that names another one is an error, as is an unknown preset name in
//! either place. So `--print-config` output, which starts with its preset,
//! loads back to the same configuration. A key that is not a knob is an
//! error naming the key, so a typo never silently runs the default; so is
//! a size outside its range ([`ExperimentConfig::validate`]), before
//! anything is written.

use std::path::Path;

use anyhow::{Context, Result, bail};
use distal_core::reward::DistalRewardConfig;
use distal_nn::mini_pi05::PolicyConfig;
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::TrainConfig;
use distal_sim::{PerturbKind, TaskKind, Variant};
use serde::{Deserialize, Serialize};

use super::ablation::{Ablation, expand};
pub use crate::pipeline::detect::DetectConfig;
use crate::pipeline::detect::DetectorId;
pub use crate::pipeline::eval::EvalConfig;
use crate::pipeline::labels::ValueStageConfig;
use crate::pipeline::perception::PerceptionConfig;
use crate::pipeline::policy_train::{PolicyTrainConfig, PrefixCacheMode};
use crate::pipeline::rollout::RolloutConfig;

/// Stage 1: scripted demonstrations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DemoConfig {
    /// Successful expert episodes per task.
    pub per_task: usize,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self { per_task: 30 }
    }
}

/// Stage 2: the deployment set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DeployConfig {
    /// Rollouts of the base policy per variant (each clean task and each
    /// perturbation of it).
    pub episodes_per_variant: usize,
    /// When positive, replaces `episodes_per_variant`: this many rollouts
    /// per task, spread round-robin over the task's clean and perturbed
    /// variants (the paper's "50 rollouts per task").
    pub episodes_per_task: usize,
    /// How the base policy is run.
    pub rollout: RolloutConfig,
}

impl Default for DeployConfig {
    fn default() -> Self {
        Self {
            episodes_per_variant: 50,
            episodes_per_task: 0,
            rollout: RolloutConfig::default(),
        }
    }
}

/// Stage 5: the three fine-tunes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FinetuneConfig {
    /// Training of each fine-tune (the action expert only).
    pub train: TrainConfig,
    /// Probability of dropping the advantage label (RECAP, DistAL).
    pub label_dropout: f64,
    /// Flow-matching draws per frame and step (see
    /// `PolicyTrainConfig::flow_samples`).
    pub flow_samples: usize,
    /// Fraction of the deployment episodes of each outcome held out of
    /// every fine-tune (the same episodes for all), on which the report
    /// compares each fine-tune's flow-matching loss with the base's (the
    /// authors hold out 10%); 0 trains on every episode.
    pub validation_fraction: f64,
    /// Training runs of each fine-tune, with different training seeds
    /// (run 0 uses the master seed). Every run plays the same evaluation
    /// episodes, and Table III's CIs and the paired comparisons resample
    /// both the runs and the episodes.
    pub seeds: usize,
    /// Compute each training frame's frozen prefix once instead of every
    /// step: `auto` (where it pays), `always` or `never` (see
    /// `PolicyTrainConfig::prefix_cache`; the same losses to float
    /// rounding).
    pub prefix_cache: PrefixCacheMode,
}

impl Default for FinetuneConfig {
    /// The authors' recipe (`train_pi_star.py`): 5000 steps at batch 128,
    /// lr 5e-5 after 1000 warmup steps, cosine decay to 5e-7, an EMA of the
    /// weights with decay 0.999 (docs/EXPERIMENT.md has the measurements
    /// against the earlier 200–500 steps at lr 1e-3).
    fn default() -> Self {
        Self {
            train: TrainConfig {
                steps: 5000,
                batch_size: 128,
                lr: 5e-5,
                warmup_steps: 1000,
                min_lr_ratio: 0.01,
                ema_decay: Some(0.999),
                ..TrainConfig::default()
            },
            label_dropout: 0.3,
            flow_samples: 1,
            validation_fraction: 0.1,
            seeds: 1,
            prefix_cache: PrefixCacheMode::Auto,
        }
    }
}

/// Studies beyond the paper's protocol. Each is off by default, adds its
/// own stages and a report section, and leaves the paper's stages as they
/// are (so `--resume` reuses them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StudiesConfig {
    /// Ablations of DistAL's reward, one extra DistAL arm (labels,
    /// fine-tune, evaluation) each: `no_terminal_penalty`, `minmax`,
    /// `no_rescale`, `relative`, `reward=<detector>` (`mahalanobis`, `vae`,
    /// `knn_post_lm`, `variance`), `k=<K>` (K in `detect.extra_k`).
    /// `["standard"]` is the paper's list of missing ablations.
    pub ablations: Vec<String>,
    /// Rounds of advantage conditioning: round r ≥ 2 deploys round r − 1's
    /// DistAL policy, scores the new episodes, relabels every deployment
    /// episode so far and fine-tunes the base policy on all of them
    /// (1 = the paper's single round).
    pub rounds: usize,
    /// Demonstrations per task for the minimum-base-success sweep: the whole
    /// protocol once per count, in `sweep/demos_<n>/` (empty = off).
    pub sweep_demos: Vec<usize>,
}

impl Default for StudiesConfig {
    fn default() -> Self {
        Self {
            ablations: Vec::new(),
            rounds: 1,
            sweep_demos: Vec::new(),
        }
    }
}

/// Every knob of `distal experiment`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ExperimentConfig {
    /// The preset this configuration starts from. In a `--config` file it
    /// is the base that the file's other keys override (it must agree with
    /// `--preset`, if that is given).
    pub preset: String,
    /// Master seed (episode seeds, initialisations, data order).
    pub seed: u64,
    /// Benchmark tasks (`distal sim list`).
    pub tasks: Vec<String>,
    /// Perturbation kinds applied to every task in deployment and evaluation.
    pub perturbations: Vec<String>,
    /// Level (1–3) of every perturbation.
    pub perturbation_level: u8,
    /// Camera image side, pixels (the policy's input size follows it).
    pub image_size: u32,
    /// A diagnostic, off in every preset: the policy's state carries the
    /// ground-truth scene layout (object and goal positions, object angles)
    /// after the proprioception, besides the images and the prompt. It
    /// cuts the causal path the paper relies on (visual OOD states lead to
    /// failures): the policy, the value nets' state input and the post-LM
    /// features then see the true layout whatever the images show. Use it
    /// only to separate perception from control (docs/EXPERIMENT.md).
    pub privileged_layout: bool,
    /// Stage 1.
    pub demos: DemoConfig,
    /// The policy's sizes (`vocab_size`, `max_prompt_len` and the image size
    /// are set from the data: [`ExperimentConfig::prompt_len`]).
    pub policy: PolicyConfig,
    /// Perception pretraining of the tower before behaviour cloning (used
    /// when `policy.perception_dim` > 0; see `distal::pipeline::perception`).
    pub perception: PerceptionConfig,
    /// Behaviour cloning of the base policy.
    pub bc: PolicyTrainConfig,
    /// The pretrained base policy: `"auto"` loads the artifact shipped
    /// under the crate's `assets/base/` (or `$DISTAL_ASSETS/base/`) that was
    /// made from this configuration's base settings and demonstrations, and
    /// trains when none was; `"none"` always trains; a directory loads that
    /// artifact (an error if it was made otherwise). `distal experiment
    /// pretrain` makes one.
    pub base_artifact: String,
    /// Stage 2.
    pub deploy: DeployConfig,
    /// Stage 3: the failure detectors and their AUROC.
    pub detect: DetectConfig,
    /// DistAL's reward shaping (the kNN distance → [-1, 0]).
    pub reward: DistalRewardConfig,
    /// RECAP's terminal failure penalty.
    pub recap_c_fail: f64,
    /// Stage 4: the value nets, advantages and labels (both methods).
    pub value: ValueStageConfig,
    /// Stage 5.
    pub finetune: FinetuneConfig,
    /// Stage 6: evaluation.
    pub eval: EvalConfig,
    /// Studies beyond the paper (ablations, rounds, the demo sweep).
    pub studies: StudiesConfig,
}

/// One size of the configuration and its range ([`ExperimentConfig::sizes`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SizeRange {
    /// The TOML key; `key[]` is the number of entries of the list `key`.
    pub key: String,
    /// Its value.
    pub value: usize,
    /// The values allowed.
    pub range: std::ops::RangeInclusive<usize>,
}

impl std::fmt::Display for SizeRange {
    /// The error when the value is out of range.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (lo, hi) = (self.range.start(), self.range.end());
        match self.key.strip_suffix("[]") {
            Some(list) => write!(
                f,
                "config `{list}`: {} entries, not in {lo}..={hi}",
                self.value
            ),
            None => write!(
                f,
                "config `{}`: {} is not in {lo}..={hi}",
                self.key, self.value
            ),
        }
    }
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        Self::paper()
    }
}

fn all_perturbations() -> Vec<String> {
    PerturbKind::ALL
        .iter()
        .map(|k| k.name().to_string())
        .collect()
}

impl ExperimentConfig {
    /// The names of the presets.
    pub const PRESETS: [&str; 3] = ["quick", "paper", "tiny"];

    /// The preset of a run that names none.
    pub const DEFAULT_PRESET: &str = "quick";

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "quick" => Ok(Self::quick()),
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            other => bail!(
                "unknown preset `{other}` (choose one of {})",
                Self::PRESETS.join(", ")
            ),
        }
    }

    /// The paper's counts: every task, all seven perturbations at level 2,
    /// 50 deployment rollouts per task and 3 test seeds × 50 episodes per
    /// task, each spread over the task's clean and perturbed variants.
    pub fn paper() -> Self {
        // Scene and left-wrist cameras: the wrist view roughly halved the
        // open-loop error of BC on push_block (docs/EXPERIMENT.md).
        let policy = PolicyConfig {
            cameras: 2,
            ..PolicyConfig::default()
        };
        let mut c = Self {
            preset: "paper".into(),
            seed: 0,
            tasks: TaskKind::ALL.iter().map(|t| t.name().to_string()).collect(),
            perturbations: all_perturbations(),
            perturbation_level: 2,
            image_size: 64,
            // Pixel-only, as the paper's VLA: no simulator state but the
            // proprioception reaches the policy (issue 18).
            privileged_layout: false,
            demos: DemoConfig { per_task: 100 },
            policy,
            perception: PerceptionConfig::default(),
            bc: PolicyTrainConfig {
                // About 15 epochs of the 100 × 6 demonstrations: the base is
                // pretrained once and shipped (crates/distal/assets/base),
                // so a run does not pay for it.
                train: TrainConfig {
                    steps: 12_000,
                    batch_size: 32,
                    lr: 3e-3,
                    warmup_steps: 600,
                    ..TrainConfig::default()
                },
                expert_only: false,
                flow_samples: 1,
                prefix_cache: PrefixCacheMode::Auto,
            },
            base_artifact: "auto".into(),
            deploy: DeployConfig::default(),
            detect: DetectConfig::default(),
            reward: DistalRewardConfig::default(),
            recap_c_fail: distal_core::reward::DEFAULT_C_FAIL,
            value: ValueStageConfig::default(),
            finetune: FinetuneConfig::default(),
            eval: EvalConfig::default(),
            studies: StudiesConfig::default(),
        };
        // Two gradient shards per batch: the trainings use both cores of a
        // 2-core machine (candle's kernels run on one thread each). The
        // weights depend on the shard count, not on `--threads`; raise it
        // on machines with more cores.
        for t in [&mut c.bc.train, &mut c.value.train, &mut c.finetune.train] {
            t.shards = 2;
        }
        c.deploy.episodes_per_task = 50;
        c.eval.episodes_per_task = 50;
        // Three training runs of every fine-tune (issue 18: the CIs cover
        // training seeds as well as episodes).
        c.finetune.seeds = 3;
        // The held-out seed only picks the CFG weight: 16 episodes per task
        // (2 per variant) for each of the four weights, a third of a test
        // seed, instead of four more test seeds' worth of rollouts.
        c.eval.sweep_episodes_per_task = 16;
        // Chunk variance samples 8 chunks on every 4th frame: at 16 chunks
        // on every frame it alone would take longer than the whole run.
        c.detect.variance.samples = 8;
        c.detect.variance_stride = 4;
        // 5 Euler steps per chunk in every rollout and in the variance
        // detector (pi0.5 uses 10): on a base policy with 24% clean success
        // the same 180 episodes succeeded 40 times at 5 steps and 44 at 10,
        // and the rollouts are most of the run's time (docs/EXPERIMENT.md).
        c.deploy.rollout.euler_steps = 5;
        c.eval.rollout.euler_steps = 5;
        c.detect.variance.steps = 5;
        c
    }

    /// A few minutes on two cores: one visual-failure and one
    /// hidden-failure task, fewer rollouts and episodes (the report states
    /// every count).
    pub fn quick() -> Self {
        let mut c = Self::paper();
        c.preset = "quick".into();
        c.tasks = vec!["push_block".into(), "pick_place".into()];
        c.perturbations = vec!["camera".into(), "light".into(), "language".into()];
        c.demos.per_task = 40;
        // About 80 epochs; shipped pretrained like the paper preset's.
        c.bc.train.steps = 6000;
        c.bc.train.warmup_steps = 300;
        c.deploy.episodes_per_variant = 12;
        c.deploy.episodes_per_task = 0;
        c.eval.episodes_per_task = 0;
        c.eval.sweep_episodes_per_task = 0;
        c.detect.variance.samples = 8;
        c.detect.variance_stride = 8;
        c.detect.bootstrap = 200;
        c.detect.per_class = 10;
        c.detect.vae_train.steps = 200;
        c.value.train.steps = 200;
        // The 3-minute budget cannot hold the authors' fine-tune recipe
        // (5000 steps: about 100 s per fine-tune here), and its schedule
        // shortened to 1000 steps measured worse than either
        // (docs/EXPERIMENT.md, "The fine-tune recipe"): the quick preset
        // keeps the short recipe of the earlier presets, 200 steps at
        // batch 64, lr 1e-3, no EMA.
        c.finetune.train = TrainConfig {
            steps: 200,
            batch_size: 64,
            lr: 1e-3,
            warmup_steps: 25,
            shards: 2,
            ..TrainConfig::default()
        };
        // One training run per fine-tune: the CIs then cover episodes only
        // (the report says so); the paper preset runs three.
        c.finetune.seeds = 1;
        c.eval.seeds = 3;
        c.eval.episodes_per_variant = 6;
        c.eval.guidance = vec![1.0, 2.0];
        c
    }

    /// A seconds-long smoke test of the whole pipeline (the integration
    /// test): its numbers mean nothing.
    pub fn tiny() -> Self {
        let mut c = Self::quick();
        c.preset = "tiny".into();
        c.tasks = vec!["push_block".into(), "pick_place".into()];
        c.perturbations = vec!["camera".into()];
        c.image_size = 32;
        c.policy.vision.patch_size = 16;
        c.policy.layers = 1;
        c.policy.vision.num_hidden_layers = 1;
        c.demos.per_task = 2;
        c.bc.train.steps = 10;
        c.bc.train.batch_size = 8;
        c.bc.train.warmup_steps = 2;
        c.deploy.episodes_per_variant = 3;
        c.deploy.rollout.euler_steps = 2;
        c.detect.variance.samples = 2;
        c.detect.variance.steps = 2;
        c.detect.variance_stride = 20;
        c.detect.bootstrap = 20;
        c.detect.per_class = 3;
        c.detect.vae_train.steps = 5;
        c.detect.vae_train.warmup_steps = 1;
        c.value.net.layers = 1;
        c.value.train.steps = 5;
        c.value.train.warmup_steps = 1;
        c.finetune.train.steps = 5;
        c.finetune.seeds = 2;
        c.finetune.train.batch_size = 8;
        c.finetune.train.warmup_steps = 1;
        c.eval.seeds = 2;
        c.eval.episodes_per_variant = 1;
        c.eval.guidance = vec![1.0, 2.0];
        c.eval.rollout.euler_steps = 2;
        c
    }

    /// `base` with the keys of the TOML document `text` (from `path`, for
    /// errors) replacing its values. A `preset` key in `text` must name
    /// `base`'s preset ([`Self::load`] picks the base from it).
    pub fn with_overrides(base: &Self, text: &str, path: &Path) -> Result<Self> {
        let file = parse_file(text, path)?;
        if let Some(name) = file_preset(&file, path)?
            && name != base.preset
        {
            bail!(
                "{}: `preset = \"{name}\"`, but these overrides apply to the preset `{}`",
                path.display(),
                base.preset
            );
        }
        Self::apply(base, &file, path)
    }

    /// `base` with the keys of `file` replacing its values.
    fn apply(base: &Self, file: &toml::Table, path: &Path) -> Result<Self> {
        let mut merged = toml::Table::try_from(base).context("serialising the preset")?;
        merge(&mut merged, file);
        let cfg: Self = toml::Value::Table(merged)
            .try_into()
            .with_context(|| format!("{}: invalid setting", path.display()))?;
        // Keys serde ignored are typos: every key of the file must survive
        // a round trip.
        let back = toml::Table::try_from(&cfg).context("serialising the configuration")?;
        if let Some(key) = unknown_key(file, &back, "") {
            bail!(
                "{}: `{key}` is not a setting of `distal experiment` (see `distal experiment --print-config`)",
                path.display()
            );
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// The configuration of `--preset` (`preset`, None when not given) and
    /// `--config` (`path`): the file's keys over its own `preset`, else
    /// over `preset`, else over [`Self::DEFAULT_PRESET`]. A `preset` and a
    /// file that name different presets are an error, as is an unknown
    /// name in either.
    pub fn load(preset: Option<&str>, path: Option<&Path>) -> Result<Self> {
        if let Some(p) = preset {
            Self::preset(p).context("--preset")?;
        }
        let Some(path) = path else {
            let base = Self::preset(preset.unwrap_or(Self::DEFAULT_PRESET))?;
            base.validate()?;
            return Ok(base);
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let file = parse_file(&text, path)?;
        let name = match (preset, file_preset(&file, path)?) {
            (Some(flag), Some(own)) if flag != own => bail!(
                "--preset {flag} conflicts with `preset = \"{own}\"` in {}: the file's preset is the base its settings override; drop --preset or change the file",
                path.display()
            ),
            (flag, own) => own.or(flag.map(str::to_string)),
        };
        let base = Self::preset(name.as_deref().unwrap_or(Self::DEFAULT_PRESET))?;
        Self::apply(&base, &file, path)
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the configuration serialises")
    }

    /// The tasks, parsed.
    pub fn task_kinds(&self) -> Result<Vec<TaskKind>> {
        self.tasks
            .iter()
            .map(|t| {
                t.parse::<TaskKind>()
                    .map_err(|e| anyhow::anyhow!("config `tasks`: {e}"))
            })
            .collect()
    }

    /// The perturbation kinds, parsed.
    pub fn perturb_kinds(&self) -> Result<Vec<PerturbKind>> {
        self.perturbations
            .iter()
            .map(|k| {
                k.parse::<PerturbKind>()
                    .map_err(|e| anyhow::anyhow!("config `perturbations`: {e}"))
            })
            .collect()
    }

    /// Every deployment variant: each task clean, then (with `perturbed`)
    /// each perturbation of it at `perturbation_level`.
    pub fn variants(&self, perturbed: bool) -> Result<Vec<Variant>> {
        let mut out = Vec::new();
        let kinds = self.perturb_kinds()?;
        for t in self.task_kinds()? {
            out.push(Variant::clean(t));
            if perturbed {
                for &k in &kinds {
                    out.push(
                        Variant::perturbed(t, k, self.perturbation_level)
                            .map_err(|e| anyhow::anyhow!("{e}"))?,
                    );
                }
            }
        }
        Ok(out)
    }

    /// Every training configuration, by its key.
    fn train_configs(&self) -> [(&'static str, &TrainConfig); 5] {
        [
            ("bc.train", &self.bc.train),
            ("finetune.train", &self.finetune.train),
            ("value.train", &self.value.train),
            ("detect.vae_train", &self.detect.vae_train),
            ("perception.train", &self.perception.train),
        ]
    }

    /// Every size of the configuration that drives an allocation or a loop,
    /// with its range: `(key, value, lo, hi)`. The ranges are sane bounds,
    /// generous beside the presets, so that a typo (`image_size = 100000`)
    /// is an error that states the range instead of a 40 GB allocation
    /// half way through a run. Sizes the run sets from the data
    /// (`policy.vocab_size`, `policy.max_prompt_len`, `policy.vision.image_size`,
    /// `policy.cnn.image_size`, `detect.vae.input_dim`, the value net's
    /// input sizes) are not listed.
    pub fn sizes(&self) -> Vec<SizeRange> {
        const WIDTH: usize = 8192;
        const MLP: usize = 65_536;
        const DEPTH: usize = 128;
        const HEADS: usize = 128;
        const STEPS: usize = 10_000_000;
        const BATCH: usize = 65_536;
        let mut s: Vec<SizeRange> = Vec::new();
        let mut add = |key: &str, value: usize, lo: usize, hi: usize| {
            s.push(SizeRange {
                key: key.to_string(),
                value,
                range: lo..=hi,
            })
        };
        add("image_size", self.image_size as usize, 16, 256);
        add("demos.per_task", self.demos.per_task, 1, 20_000);
        let p = &self.policy;
        add("policy.width", p.width, 1, WIDTH);
        add("policy.expert_width", p.expert_width, 1, WIDTH);
        add("policy.layers", p.layers, 1, DEPTH);
        add("policy.heads", p.heads, 1, HEADS);
        add("policy.head_dim", p.head_dim, 1, 1024);
        add("policy.mlp", p.mlp, 1, MLP);
        add("policy.expert_mlp", p.expert_mlp, 1, MLP);
        add("policy.state_dim", p.state_dim, 1, 4096);
        add("policy.action_dim", p.action_dim, 1, 4096);
        add("policy.action_horizon", p.action_horizon, 1, 1024);
        add("policy.perception_dim", p.perception_dim, 0, WIDTH);
        let image = self.image_size as usize;
        vit_sizes(
            &mut add,
            "policy.vision",
            &p.vision,
            image,
            [WIDTH, DEPTH, HEADS, MLP],
        );
        let c = &p.cnn;
        for (i, &ch) in c.channels.iter().enumerate() {
            add(&format!("policy.cnn.channels[{i}]"), ch, 1, 4096);
        }
        add("policy.cnn.keypoints", c.keypoints, 1, 4096);
        add("policy.cnn.token_width", c.token_width, 1, WIDTH);
        add("perception.stride", self.perception.stride, 1, 100_000);
        for (name, t) in self.train_configs() {
            add(&format!("{name}.steps"), t.steps, 1, STEPS);
            add(&format!("{name}.batch_size"), t.batch_size, 1, BATCH);
            add(&format!("{name}.grad_accum"), t.grad_accum, 1, 1024);
            add(&format!("{name}.shards"), t.shards, 1, 1024);
        }
        add("bc.flow_samples", self.bc.flow_samples, 1, 64);
        add("finetune.flow_samples", self.finetune.flow_samples, 1, 64);
        add("finetune.seeds", self.finetune.seeds, 1, 32);
        for (name, r) in [
            ("deploy.rollout", &self.deploy.rollout),
            ("eval.rollout", &self.eval.rollout),
        ] {
            add(&format!("{name}.parallel"), r.parallel, 1, 4096);
            add(&format!("{name}.replan"), r.replan, 1, 1024);
            add(&format!("{name}.euler_steps"), r.euler_steps, 1, 1000);
        }
        let d = &self.detect;
        add("detect.k", d.k, 1, 10_000);
        for (i, &k) in d.extra_k.iter().enumerate() {
            add(&format!("detect.extra_k[{i}]"), k, 1, 10_000);
        }
        add("detect.extra_k[]", d.extra_k.len(), 0, 16);
        add("detect.variance_stride", d.variance_stride, 1, 100_000);
        add("detect.bootstrap", d.bootstrap, 0, 100_000);
        add("detect.per_class", d.per_class, 1, 100_000);
        add("detect.vae.hidden[]", d.vae.hidden.len(), 0, 8);
        for (i, &h) in d.vae.hidden.iter().enumerate() {
            add(&format!("detect.vae.hidden[{i}]"), h, 1, MLP);
        }
        add("detect.vae.latent_dim", d.vae.latent_dim, 1, WIDTH);
        add("detect.vae.score_samples", d.vae.score_samples, 1, 10_000);
        add("detect.variance.samples", d.variance.samples, 2, 1024);
        add("detect.variance.steps", d.variance.steps, 1, 1000);
        add("detect.variance.max_batch", d.variance.max_batch, 1, BATCH);
        let n = &self.value.net;
        add("value.net.width", n.width, 1, WIDTH);
        add("value.net.layers", n.layers, 1, DEPTH);
        add("value.net.heads", n.heads, 1, HEADS);
        add("value.net.mlp", n.mlp, 1, MLP);
        add("value.net.head_hidden", n.head_hidden, 1, MLP);
        add("value.net.num_bins", n.num_bins, 2, 100_001);
        if let Some(m) = &self.value.vlm {
            let t = &m.text;
            add("value.vlm.text.vocab_size", t.vocab_size, 1, 1 << 20);
            add("value.vlm.text.hidden_size", t.hidden_size, 1, 16_384);
            add(
                "value.vlm.text.intermediate_size",
                t.intermediate_size,
                1,
                131_072,
            );
            add(
                "value.vlm.text.num_hidden_layers",
                t.num_hidden_layers,
                1,
                256,
            );
            add(
                "value.vlm.text.num_attention_heads",
                t.num_attention_heads,
                1,
                256,
            );
            add(
                "value.vlm.text.num_key_value_heads",
                t.num_key_value_heads,
                1,
                256,
            );
            add("value.vlm.text.head_dim", t.head_dim, 1, 1024);
            add(
                "value.vlm.text.sliding_window",
                t.sliding_window,
                1,
                1 << 20,
            );
            vit_sizes(
                &mut add,
                "value.vlm.vision",
                &m.vision,
                image,
                [16_384, 256, 256, 131_072],
            );
            add("value.vlm.cameras", m.cameras, 1, 3);
            add("value.vlm.head_hidden", m.head_hidden, 1, MLP);
        }
        add("eval.guidance[]", self.eval.guidance.len(), 1, 16);
        add("studies.ablations[]", self.studies.ablations.len(), 0, 64);
        add(
            "studies.sweep_demos[]",
            self.studies.sweep_demos.len(),
            0,
            16,
        );
        for (i, &n) in self.studies.sweep_demos.iter().enumerate() {
            add(&format!("studies.sweep_demos[{i}]"), n, 1, 20_000);
        }
        s
    }

    /// Checks the settings that would otherwise fail deep inside a stage,
    /// the sizes ([`Self::sizes`]) against their ranges first.
    pub fn validate(&self) -> Result<()> {
        for s in self.sizes() {
            if !s.range.contains(&s.value) {
                bail!("{s}");
            }
        }
        if self.tasks.is_empty() {
            bail!("config `tasks`: at least one task is needed");
        }
        if self.base_artifact.is_empty() {
            bail!(
                "config `base_artifact`: give \"auto\", \"none\" or the directory of a pretrained base"
            );
        }
        self.task_kinds()?;
        self.perturb_kinds()?;
        if !(1..=3).contains(&self.perturbation_level) {
            bail!(
                "config `perturbation_level`: {} is not in 1..=3",
                self.perturbation_level
            );
        }
        let positive = [
            ("demos.per_task", self.demos.per_task),
            (
                "deploy.episodes_per_variant",
                self.deploy
                    .episodes_per_variant
                    .max(self.deploy.episodes_per_task),
            ),
            ("eval.seeds", self.eval.seeds),
            (
                "eval.episodes_per_variant",
                self.eval
                    .episodes_per_variant
                    .max(self.eval.episodes_per_task),
            ),
            ("detect.k", self.detect.k),
            ("detect.variance_stride", self.detect.variance_stride),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            bail!("config `{name}` must be positive");
        }
        // Episode seeds are laid out in blocks (docs/EXPERIMENT.md); these
        // limits keep the families from overlapping.
        let variants = self.tasks.len() * (1 + self.perturbations.len());
        for (name, v, max) in [
            (
                "deploy.episodes_per_variant",
                self.deploy.episodes_per_variant,
                1000,
            ),
            (
                "deploy.episodes_per_task",
                self.deploy.episodes_per_task,
                1000,
            ),
            (
                "eval.episodes_per_variant",
                self.eval.episodes_per_variant,
                1000,
            ),
            ("eval.episodes_per_task", self.eval.episodes_per_task, 1000),
            (
                "eval.sweep_episodes_per_task",
                self.eval.sweep_episodes_per_task,
                1000,
            ),
            ("eval.seeds", self.eval.seeds, 9),
            ("demos.per_task", self.demos.per_task, 20_000),
            (
                "perception.episodes_per_task",
                self.perception.episodes_per_task,
                100_000,
            ),
        ] {
            if v > max {
                bail!("config `{name}`: {v} is more than the {max} the seed layout allows");
            }
        }
        if variants > 100 {
            bail!(
                "config: {variants} variants (tasks × (1 + perturbations)) is more than the 100 the seed layout allows"
            );
        }
        if !(1..=9).contains(&self.studies.rounds) {
            bail!(
                "config `studies.rounds`: {} is not in 1..=9 (the seed layout's limit)",
                self.studies.rounds
            );
        }
        for a in &self.studies.ablations {
            for arm in expand(a) {
                let arm: Ablation = arm
                    .parse()
                    .with_context(|| format!("config `studies.ablations`: `{a}`"))?;
                if arm == Ablation::Reward(DetectorId::Variance) && self.detect.variance_stride > 1
                {
                    bail!(
                        "config `studies.ablations`: `reward=variance` needs a score on every frame; set `detect.variance_stride = 1` (it is {})",
                        self.detect.variance_stride
                    );
                }
                if let Ablation::K(k) = arm
                    && !self.detect.extra_k.contains(&k)
                {
                    bail!(
                        "config `studies.ablations`: `k={k}` needs {k} in `detect.extra_k` ({:?})",
                        self.detect.extra_k
                    );
                }
            }
        }
        if self.studies.sweep_demos.contains(&0) {
            bail!("config `studies.sweep_demos`: demonstration counts must be positive");
        }
        if self.detect.extra_k.contains(&0) {
            bail!("config `detect.extra_k`: neighbour counts must be positive");
        }
        if self.eval.guidance.is_empty() || self.eval.guidance.iter().any(|w| !w.is_finite()) {
            bail!("config `eval.guidance`: give at least one finite CFG weight");
        }
        if !(0.0..=1.0).contains(&self.finetune.label_dropout) {
            bail!(
                "config `finetune.label_dropout`: {} is not a probability",
                self.finetune.label_dropout
            );
        }
        if self.policy.cameras == 0 || self.policy.cameras > 3 {
            bail!(
                "config `policy.cameras`: {} (the benchmark renders 1 scene and 2 wrist cameras)",
                self.policy.cameras
            );
        }
        let p = self.policy.vision.patch_size;
        if p == 0 || !(self.image_size as usize).is_multiple_of(p) {
            bail!(
                "config `policy.vision.patch_size` {p} must divide `image_size` {}",
                self.image_size
            );
        }
        for (name, t) in self.train_configs() {
            t.validate()
                .map_err(|e| anyhow::anyhow!("config `{name}`: {e}"))?;
        }
        Ok(())
    }

    /// The policy's prompt length, from the data: the longest instruction
    /// that any seed and language level of the configured tasks gives, plus
    /// the advantage label, in tokens. `policy.max_prompt_len` is replaced by
    /// it, so that no prompt, and no label at a prompt's end, is ever cut.
    pub fn prompt_len(&self) -> Result<usize> {
        let all: Vec<String> = self
            .task_kinds()?
            .into_iter()
            .flat_map(distal_sim::tasks::all_instructions)
            .collect();
        Ok(WordTokenizer::prompt_len_for(
            all.iter().map(String::as_str),
        ))
    }

    /// The policy configuration for a tokenizer of `vocab` words and
    /// prompts of `prompt_len` tokens ([`Self::prompt_len`]).
    pub fn policy_config(&self, vocab: usize, prompt_len: usize) -> PolicyConfig {
        let mut p = self.policy.clone();
        p.max_prompt_len = prompt_len;
        if self.privileged_layout {
            p.state_dim = distal_sim::STATE_DIM + distal_sim::LAYOUT_DIM;
        }
        p.vocab_size = vocab;
        p.vision.image_size = self.image_size as usize;
        p.cnn.image_size = self.image_size as usize;
        p
    }
}

/// The sizes of a ViT tower under `prefix`, in [`ExperimentConfig::sizes`]
/// order: the patch within the image, three channels, and `max` bounding
/// the width, depth, heads and MLP width.
fn vit_sizes(
    add: &mut impl FnMut(&str, usize, usize, usize),
    prefix: &str,
    v: &distal_nn::vit::VitConfig,
    image_size: usize,
    [width, depth, heads, mlp]: [usize; 4],
) {
    add(&format!("{prefix}.patch_size"), v.patch_size, 1, image_size);
    add(&format!("{prefix}.num_channels"), v.num_channels, 3, 3);
    add(&format!("{prefix}.hidden_size"), v.hidden_size, 1, width);
    add(
        &format!("{prefix}.num_hidden_layers"),
        v.num_hidden_layers,
        1,
        depth,
    );
    add(
        &format!("{prefix}.num_attention_heads"),
        v.num_attention_heads,
        1,
        heads,
    );
    add(
        &format!("{prefix}.intermediate_size"),
        v.intermediate_size,
        1,
        mlp,
    );
}

/// The TOML document `text` of the file `path`.
fn parse_file(text: &str, path: &Path) -> Result<toml::Table> {
    toml::from_str(text).with_context(|| format!("{}: not a valid TOML document", path.display()))
}

/// The `preset` a configuration file names, checked to be a preset.
fn file_preset(file: &toml::Table, path: &Path) -> Result<Option<String>> {
    match file.get("preset") {
        None => Ok(None),
        Some(toml::Value::String(name)) => {
            ExperimentConfig::preset(name)
                .with_context(|| format!("{}: `preset`", path.display()))?;
            Ok(Some(name.clone()))
        }
        Some(other) => bail!(
            "{}: `preset` must be a string naming a preset ({}), not {}",
            path.display(),
            ExperimentConfig::PRESETS.join(", "),
            other.type_str()
        ),
    }
}

fn merge(dst: &mut toml::Table, src: &toml::Table) {
    for (k, v) in src {
        match (dst.get_mut(k), v) {
            (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge(d, s),
            _ => {
                dst.insert(k.clone(), v.clone());
            }
        }
    }
}

fn unknown_key(file: &toml::Table, back: &toml::Table, prefix: &str) -> Option<String> {
    for (k, v) in file {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (back.get(k), v) {
            (None, _) => return Some(path),
            (Some(toml::Value::Table(b)), toml::Value::Table(f)) => {
                if let Some(p) = unknown_key(f, b, &path) {
                    return Some(p);
                }
            }
            _ => {}
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for name in ExperimentConfig::PRESETS {
            let c = ExperimentConfig::preset(name).unwrap();
            c.validate().unwrap();
            let back =
                ExperimentConfig::with_overrides(&c, &c.to_toml(), Path::new("x.toml")).unwrap();
            assert_eq!(back, c, "{name}");
        }
    }

    #[test]
    fn no_preset_gives_the_policy_the_ground_truth_layout() {
        // Issue 18: pixel-only in every preset; the layout is a diagnostic.
        for name in ExperimentConfig::PRESETS {
            let c = ExperimentConfig::preset(name).unwrap();
            assert!(!c.privileged_layout, "{name}: privileged_layout is on");
            assert!(!c.deploy.rollout.privileged_layout, "{name}: deploy");
            assert!(!c.eval.rollout.privileged_layout, "{name}: eval");
            let p = c.policy_config(10, 16);
            assert_eq!(p.state_dim, distal_sim::STATE_DIM, "{name}: policy state");
            assert_eq!(
                c.value.net.state_dim,
                distal_sim::STATE_DIM,
                "{name}: value-net state"
            );
        }
        // The diagnostic still widens the state when asked for.
        let mut c = ExperimentConfig::tiny();
        c.privileged_layout = true;
        assert_eq!(
            c.policy_config(10, 16).state_dim,
            distal_sim::STATE_DIM + distal_sim::LAYOUT_DIM
        );
    }

    #[test]
    fn every_prompt_of_every_preset_keeps_its_whole_advantage_label() {
        // Issue 18: with 16 tokens, sort_blocks lost "positive"/"negative"
        // in every variant and a peg_insert paraphrase kept only
        // "advantage". The prompt length now comes from the data.
        use distal_nn::tokenizer::{AdvantageLabel, UNK, prompt};
        use distal_sim::{Env, EnvConfig};
        let env_cfg = EnvConfig {
            wrist_cameras: 0,
            ..EnvConfig::default()
        };
        for name in ExperimentConfig::PRESETS {
            let c = ExperimentConfig::preset(name).unwrap();
            let len = c.prompt_len().unwrap();
            let demos: Vec<String> = c
                .task_kinds()
                .unwrap()
                .into_iter()
                .flat_map(|t| (0..8).map(move |s| Env::new(Variant::clean(t), s, env_cfg)))
                .map(|e| e.instruction().to_string())
                .collect();
            let tok = WordTokenizer::build(demos.iter().map(String::as_str), len);
            let mut variants = c.variants(true).unwrap();
            for t in c.task_kinds().unwrap() {
                variants.extend(
                    (1..=3).map(|l| Variant::perturbed(t, PerturbKind::Language, l).unwrap()),
                );
            }
            for v in variants {
                for seed in 0..8 {
                    let instruction = Env::new(v, seed, env_cfg).instruction().to_string();
                    let n = WordTokenizer::token_count(&instruction);
                    for label in [AdvantageLabel::Positive, AdvantageLabel::Negative] {
                        let text = prompt(&instruction, Some(label));
                        let (ids, mask) = tok
                            .encode(&text)
                            .unwrap_or_else(|e| panic!("{name} {v} seed {seed}: {e}"));
                        let valid = mask.iter().filter(|&&m| m == 1).count();
                        assert_eq!(valid, n + 3, "{name} {v} seed {seed}: {text:?}");
                        let (want, _) = tok.encode(label.suffix()).unwrap();
                        assert_eq!(&ids[n..n + 3], &want[..3], "{name} {v}: {text:?}");
                        assert!(ids[n..n + 3].iter().all(|&i| i != UNK));
                    }
                }
            }
        }
    }

    /// Writes `text` to a file in `dir` and loads it with `--preset`.
    fn load_text(dir: &Path, text: &str, preset: Option<&str>) -> Result<ExperimentConfig> {
        let path = dir.join("c.toml");
        std::fs::write(&path, text).unwrap();
        ExperimentConfig::load(preset, Some(&path))
    }

    #[test]
    fn the_files_preset_is_the_base_and_print_config_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        // The file's preset decides the settings (issue #21, item 6: it
        // used to be ignored, the settings coming from --preset's default).
        let c = load_text(dir.path(), "preset = \"tiny\"\nseed = 3\n", None).unwrap();
        let want = ExperimentConfig {
            seed: 3,
            ..ExperimentConfig::tiny()
        };
        assert_eq!(c, want);
        // The same preset on the command line agrees; another conflicts.
        assert_eq!(
            load_text(dir.path(), "preset = \"tiny\"\nseed = 3\n", Some("tiny")).unwrap(),
            want
        );
        let e = format!(
            "{:#}",
            load_text(dir.path(), "preset = \"tiny\"\n", Some("paper")).unwrap_err()
        );
        assert!(
            e.contains("--preset paper conflicts") && e.contains("c.toml"),
            "{e}"
        );
        // Without a preset in the file, --preset (else quick) is the base.
        assert_eq!(
            load_text(dir.path(), "seed = 3\n", Some("paper"))
                .unwrap()
                .image_size,
            ExperimentConfig::paper().image_size
        );
        assert_eq!(
            load_text(dir.path(), "seed = 3\n", None).unwrap().preset,
            "quick"
        );
        // Unknown names are errors in both places.
        let e = format!(
            "{:#}",
            load_text(dir.path(), "preset = \"tinny\"\n", None).unwrap_err()
        );
        assert!(
            e.contains("c.toml") && e.contains("unknown preset `tinny`"),
            "{e}"
        );
        let e = format!(
            "{:#}",
            ExperimentConfig::load(Some("tinny"), None).unwrap_err()
        );
        assert!(
            e.contains("--preset") && e.contains("unknown preset `tinny`"),
            "{e}"
        );
        let e = format!(
            "{:#}",
            load_text(dir.path(), "seed = 1\n", Some("tinny")).unwrap_err()
        );
        assert!(e.contains("unknown preset `tinny`"), "{e}");
        let e = format!(
            "{:#}",
            load_text(dir.path(), "preset = 3\n", None).unwrap_err()
        );
        assert!(e.contains("`preset` must be a string"), "{e}");
        // `--print-config` output loads back to the same configuration,
        // with its own preset as the base, with or without --preset.
        for name in ExperimentConfig::PRESETS {
            let mut c = ExperimentConfig::preset(name).unwrap();
            c.seed = 11;
            c.studies.rounds = 2;
            assert_eq!(
                load_text(dir.path(), &c.to_toml(), None).unwrap(),
                c,
                "{name}"
            );
            assert_eq!(
                load_text(dir.path(), &c.to_toml(), Some(name)).unwrap(),
                c,
                "{name}"
            );
        }
        // Overrides for another preset than the base's are refused.
        let e = ExperimentConfig::with_overrides(
            &ExperimentConfig::quick(),
            "preset = \"paper\"\n",
            Path::new("o.toml"),
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("o.toml"), "{e:#}");
    }

    #[test]
    fn sizes_have_ranges_that_the_presets_meet_and_errors_state() {
        // Every key names a setting of the file users edit.
        let mut paper = ExperimentConfig::paper();
        paper.value.vlm = Some(Default::default());
        let table = toml::Table::try_from(&paper).unwrap();
        for s in paper.sizes() {
            let key = s.key.trim_end_matches("[]");
            let key = key.split('[').next().unwrap();
            let mut at = &table;
            let parts: Vec<&str> = key.split('.').collect();
            for (i, part) in parts.iter().enumerate() {
                let v = at
                    .get(*part)
                    .unwrap_or_else(|| panic!("`{}` is not a key", s.key));
                if i + 1 < parts.len() {
                    at = v.as_table().unwrap_or_else(|| panic!("`{}`", s.key));
                }
            }
        }
        for name in ExperimentConfig::PRESETS {
            let c = ExperimentConfig::preset(name).unwrap();
            for s in c.sizes() {
                assert!(s.range.contains(&s.value), "{name}: {s}");
            }
        }
        // Out of range, the error states the key and the range.
        let base = ExperimentConfig::tiny();
        for (text, want) in [
            (
                "image_size = 100000",
                "config `image_size`: 100000 is not in 16..=256",
            ),
            (
                "image_size = 0",
                "config `image_size`: 0 is not in 16..=256",
            ),
            (
                "[policy]\nwidth = 1000000000",
                "config `policy.width`: 1000000000 is not in 1..=8192",
            ),
            (
                "[bc.train]\nbatch_size = 10000000",
                "config `bc.train.batch_size`: 10000000 is not in 1..=65536",
            ),
            (
                "[detect.variance]\nsamples = 1",
                "config `detect.variance.samples`: 1 is not in 2..=1024",
            ),
            (
                "[eval]\nguidance = []",
                "config `eval.guidance`: 0 entries, not in 1..=16",
            ),
        ] {
            let e = ExperimentConfig::with_overrides(&base, text, Path::new("o.toml")).unwrap_err();
            assert_eq!(format!("{e}"), want, "{text}");
        }
    }

    #[test]
    fn episode_plans_per_variant_and_per_task() {
        use crate::pipeline::rollout::episode_plan;
        let cfg = ExperimentConfig::quick();
        let vars = cfg.variants(true).unwrap();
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
        let pvars = paper.variants(true).unwrap();
        let plan = episode_plan(
            &pvars,
            paper.deploy.episodes_per_variant,
            paper.deploy.episodes_per_task,
        );
        assert_eq!(plan.len(), 6 * 50);
    }

    #[test]
    fn overrides_apply_and_typos_are_named() {
        let base = ExperimentConfig::quick();
        let c = ExperimentConfig::with_overrides(
            &base,
            "seed = 7\n[bc.train]\nsteps = 420\n",
            Path::new("o.toml"),
        )
        .unwrap();
        assert_eq!(c.seed, 7);
        assert_eq!(c.bc.train.steps, 420);
        assert_eq!(c.bc.train.lr, base.bc.train.lr);
        let err = ExperimentConfig::with_overrides(
            &base,
            "[bc.train]\nstepz = 12\n",
            Path::new("o.toml"),
        )
        .unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("stepz") && msg.contains("bc.train"), "{msg}");
        let err = ExperimentConfig::with_overrides(&base, "tasks = [\"fly\"]", Path::new("o.toml"))
            .unwrap_err();
        assert!(format!("{err:#}").contains("tasks"), "{err:#}");
        let err = ExperimentConfig::with_overrides(&base, "seed = \"x\"", Path::new("o.toml"))
            .unwrap_err();
        assert!(format!("{err:#}").contains("o.toml"), "{err:#}");
    }
}
