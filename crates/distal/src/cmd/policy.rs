//! `distal policy`: pi0.5 checkpoints: `sample` (debugging a checkpoint:
//! the action chunk for one dataset frame), `bench` (sample latency at a
//! given size with random weights) and `finetune` (the arguments of
//! `distal::pipeline::pi05_finetune`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{DType, Device};
use clap::{Args, Subcommand, ValueEnum};
use distal::pipeline::pi05_finetune::{self, FinetuneConfig};
use distal::pipeline::pi05_inputs::{
    FrameObservation, LoadedPi05, Pi05Checkpoint, frame_observation,
};
use distal_data::Dataset;
use distal_nn::device::DeviceSpec;
use distal_nn::flow::SampleOpts;
use distal_nn::image::Padding;
use distal_nn::pi05::normalize::Normalizer;
use distal_nn::pi05::prompt::PromptFormat;
use distal_nn::pi05::{self, Pi05, Pi05Config, Pi05Obs};
use rand::SeedableRng;

/// pi0.5 checkpoints: sample one observation, benchmark sampling.
#[derive(Subcommand, Debug)]
pub enum PolicyCommand {
    /// The action chunk of a pi0.5 checkpoint for one dataset frame.
    Sample(SampleArgs),
    /// Sample latency of pi0.5 at a given size, random weights.
    Bench(BenchArgs),
    /// Fine-tune a pi0.5 checkpoint on a dataset, advantage-conditioned.
    Finetune(FinetuneArgs),
}

/// Runs a `distal policy` subcommand.
pub fn run(c: &PolicyCommand) -> Result<()> {
    match c {
        PolicyCommand::Sample(a) => sample(a),
        PolicyCommand::Bench(a) => bench(a),
        PolicyCommand::Finetune(a) => finetune(a),
    }
}

/// The prompt format (`--prompt-format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// LeRobot's discrete-state prompt ("Task: …, State: …;\nAction: ").
    Lerobot,
    /// openpi's no-state prompt (pi05_libero).
    Openpi,
}

impl From<FormatArg> for PromptFormat {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Lerobot => PromptFormat::LeRobotState,
            FormatArg::Openpi => PromptFormat::OpenpiNoState,
        }
    }
}

/// How non-square camera images are padded to the model's square
/// (`--image-padding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PaddingArg {
    /// As the checkpoint's own stack pads them: LeRobot's for a checkpoint
    /// in LeRobot's naming (`model.` prefix), openpi's for openpi's.
    Auto,
    /// LeRobot's pi0.5: padded in [0, 1] with -1, so -3 in the model input.
    Lerobot,
    /// openpi's: black, -1 in the model input.
    Openpi,
}

impl PaddingArg {
    /// The override (None: the checkpoint's own).
    pub fn padding(self) -> Option<Padding> {
        match self {
            Self::Auto => None,
            Self::Lerobot => Some(Padding::LeRobot),
            Self::Openpi => Some(Padding::Openpi),
        }
    }
}

/// The advantage suffix (`--advantage`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AdvantageArg {
    /// "Advantage: positive".
    Positive,
    /// "Advantage: negative".
    Negative,
    /// Nothing appended (the unconditional prompt).
    None,
}

impl AdvantageArg {
    fn label(self) -> Option<bool> {
        match self {
            Self::Positive => Some(true),
            Self::Negative => Some(false),
            Self::None => None,
        }
    }
}

/// Where the checkpoint and its inputs are.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// A LeRobot pi0.5 checkpoint directory (config.json, model.safetensors,
    /// the policy_*processor files; sizes.json for non-standard sizes).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// The PaliGemma tokenizer.json [default: DIR/tokenizer.json].
    #[arg(long, value_name = "FILE")]
    pub tokenizer: Option<PathBuf>,
    /// The prompt the checkpoint was trained with.
    #[arg(long, value_enum, default_value = "lerobot")]
    pub prompt_format: FormatArg,
    /// Compute dtype: f32 or bf16 (norms always in f32).
    #[arg(long, default_value = "f32", value_parser = ["f32", "bf16"])]
    pub dtype: String,
    /// Where the model runs: cpu, cuda (GPU 0) or cuda:N (a build with the
    /// `cuda` feature).
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda[:N]")]
    pub device: DeviceSpec,
    /// Dataset camera → image slot, e.g. `observation.images.image=observation.images.base_0_rgb`
    /// (repeatable). Cameras named like a slot map to it; slots left without
    /// a camera are empty (masked out).
    #[arg(long = "camera", value_name = "KEY=SLOT")]
    pub cameras: Vec<String>,
    /// How non-square camera images are padded to the model's square
    /// resolution (the aspect ratio is kept): `auto` pads as the
    /// checkpoint's own stack did in training (LeRobot's -3 for a
    /// checkpoint in LeRobot's naming, openpi's -1 for openpi's naming).
    #[arg(long, value_enum, default_value = "auto")]
    pub image_padding: PaddingArg,
}

impl ModelArgs {
    /// The compute dtype.
    pub fn dtype(&self) -> DType {
        if self.dtype == "bf16" {
            DType::BF16
        } else {
            DType::F32
        }
    }

    /// Opens `--device`.
    pub fn device(&self) -> Result<Device> {
        Ok(self.device.open()?)
    }

    /// The checkpoint these arguments name.
    pub fn checkpoint(&self) -> Pi05Checkpoint {
        Pi05Checkpoint {
            model: self.model.clone(),
            tokenizer: self.tokenizer.clone(),
            prompt_format: self.prompt_format.into(),
            dtype: self.dtype(),
            cameras: self.cameras.clone(),
            padding: self.image_padding.padding(),
        }
    }
}

/// Sample one frame's action chunk.
///
/// Reads the frame's cameras, state and task from a LeRobot dataset,
/// normalises the state with the checkpoint's statistics, builds the prompt
/// (with the advantage suffix if asked), samples with CFG if asked, and
/// prints the unnormalised chunk (H × action_dim) as JSON.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal policy sample --model pi05_libero --dataset libero --frame 0\n  \
    distal policy sample --model ckpt --dataset d --frame 120 --advantage positive --cfg-weight 1.5 --out a.json")]
pub struct SampleArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The LeRobot dataset.
    #[arg(long, value_name = "PATH")]
    pub dataset: PathBuf,
    /// Global frame index.
    #[arg(long, default_value_t = 0)]
    pub frame: usize,
    /// The task prompt [default: the frame's task].
    #[arg(long)]
    pub task: Option<String>,
    /// The advantage suffix of the conditional prompt.
    #[arg(long, value_enum, default_value = "none")]
    pub advantage: AdvantageArg,
    /// CFG weight w: v = v_u + w·(v_c − v_u) against the prompt without the
    /// suffix (1: conditional only).
    #[arg(long, default_value_t = 1.0)]
    pub cfg_weight: f64,
    /// Euler steps [default: the checkpoint's num_inference_steps].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the JSON here (atomically) instead of stdout.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

fn sample(a: &SampleArgs) -> Result<()> {
    let device = a.model.device()?;
    let ckpt = a.model.checkpoint();
    let LoadedPi05 { model, padding, .. } = ckpt.load(&device)?;
    let cfg = model.config().clone();
    let norm = Normalizer::from_lerobot_dir(&a.model.model)?;
    let ds = Dataset::open(&a.dataset)?;
    let guided = a.cfg_weight != 1.0 && a.advantage != AdvantageArg::None;
    let FrameObservation { task, cond, uncond } = frame_observation(
        &ckpt,
        &cfg,
        &norm,
        &ds,
        a.frame,
        padding,
        a.task.as_deref(),
        a.advantage.label(),
        guided,
        &device,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let noise =
        distal_nn::flow::sample_noise(&mut rng, 1, cfg.chunk_size, cfg.max_action_dim, &device)?;
    let steps = a.steps.unwrap_or(cfg.num_inference_steps);
    let t0 = Instant::now();
    let opts = SampleOpts {
        uncond: uncond.as_ref(),
        guidance: a.cfg_weight,
        steps,
        times: 1,
    };
    let actions = model.sample_actions(&cond, &noise, &opts)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut flat = actions
        .narrow(2, 0, cfg.action_dim)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    norm.unnormalize_actions(&mut flat, cfg.action_dim);
    let chunk: Vec<&[f32]> = flat.chunks(cfg.action_dim).collect();
    let json = serde_json::json!({
        "task": task,
        "advantage": a.advantage.label(),
        "cfg_weight": a.cfg_weight,
        "steps": steps,
        "sample_ms": ms,
        "actions": chunk,
    });
    let text = serde_json::to_string_pretty(&json)? + "\n";
    match &a.out {
        Some(p) => distal_core::atomic::write(p, text.as_bytes())?,
        None => print!("{text}"),
    }
    Ok(())
}

/// Time `sample_actions` of a pi0.5 at the given sizes with random weights.
///
/// Builds the model from `--sizes` (a sizes.json) and `--config` (a LeRobot
/// config.json: chunk size, prompt length, cameras, resolution) with seeded
/// random weights, then samples `--runs` times after a warm-up, with and
/// without CFG (a batch of 2), and prints the median milliseconds as JSON.
#[derive(Args, Debug)]
pub struct BenchArgs {
    /// A LeRobot config.json.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The sizes (sizes.json); without it, the config's variants (full size).
    #[arg(long, value_name = "FILE")]
    pub sizes: Option<PathBuf>,
    /// Present image slots (the rest masked) [default: all].
    #[arg(long)]
    pub views: Option<usize>,
    /// Euler steps.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Timed runs (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Compute dtype.
    #[arg(long, default_value = "f32", value_parser = ["f32", "bf16"])]
    pub dtype: String,
    /// Where the model runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda[:N]")]
    pub device: DeviceSpec,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn bench(a: &BenchArgs) -> Result<()> {
    let device = a.device.open()?;
    let sizes = match &a.sizes {
        Some(p) => Some(
            serde_json::from_str::<pi05::Sizes>(
                &std::fs::read_to_string(p).with_context(|| p.display().to_string())?,
            )
            .with_context(|| format!("{}: not a sizes.json", p.display()))?,
        ),
        None => None,
    };
    let cfg = Pi05Config::from_lerobot_json(&a.config, sizes.as_ref())?;
    let dtype = if a.dtype == "bf16" {
        DType::BF16
    } else {
        DType::F32
    };
    let varmap = candle_nn::VarMap::new();
    let vb = distal_nn::nn::seeded_var_builder(&varmap, 0, dtype, &device);
    let model = Pi05::new(&vb, &cfg)?;
    let obs = Pi05Obs::synthetic(&cfg, 1, a.views.unwrap_or(cfg.image_keys.len()), &device)?;
    let uncond = obs.clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let noise =
        distal_nn::flow::sample_noise(&mut rng, 1, cfg.chunk_size, cfg.max_action_dim, &device)?;
    let time = |guided: bool| -> Result<f64> {
        let mut ms = Vec::new();
        for r in 0..=a.runs {
            let t0 = Instant::now();
            let opts = SampleOpts {
                uncond: guided.then_some(&uncond),
                guidance: 1.5,
                ..SampleOpts::conditional(a.steps)
            };
            let x = model.sample_actions(&obs, &noise, &opts)?;
            x.flatten_all()?.to_vec1::<f32>()?;
            if r > 0 {
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        Ok(median(ms))
    };
    let plain = time(false)?;
    let cfg_ms = time(true)?;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "?".into());
    println!(
        "{}",
        serde_json::json!({
            "median_ms_batch1": plain,
            "median_ms_cfg_batch2": cfg_ms,
            "steps": a.steps,
            "runs": a.runs,
            "dtype": a.dtype,
            "device": a.device.to_string(),
            "threads": threads,
            "prefix_len": cfg.prefix_len(),
            "chunk_size": cfg.chunk_size,
        })
    );
    Ok(())
}

/// Fine-tune a pi0.5 checkpoint on a LeRobot dataset (step 5 of DistAL;
/// `distal::pipeline::pi05_finetune`).
///
/// Every frame trains the flow-matching loss on its normalised action chunk
/// (the next `chunk_size` actions of its episode, the last one repeated past
/// the end). With `--labels` (a table from `distal advantage`), the prompt
/// ends with "Advantage: positive/negative" by the frame's `label`, dropped
/// with probability `--label-dropout` so that the unconditional branch
/// trains for CFG; without it this is plain fine-tuning (SFT on whatever
/// frames the dataset holds). By default only the action expert trains
/// (the vision tower and the LM are frozen and run without gradient).
///
/// `--out` becomes a pi0.5 checkpoint directory that `distal policy sample`,
/// `distal embed` and `distal serve --policy pi05:DIR` load: the weights in
/// the input's layout (its names, LeRobot's `model.` prefix and tied
/// `lm_head` included, its dtypes and shapes), the config, processor, sizes
/// and tokenizer files.
/// Training checkpoints go to `--out/checkpoints`; `--resume` continues.
/// Frames are held in memory (slots × 3 × S × S floats each).
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal policy finetune --model ckpt --dataset D_deploy --labels labels.parquet --out ckpt_distal\n  \
    distal policy finetune --model ckpt --dataset D_deploy --labels labels.parquet --steps 5000 --batch 128 --lr 5e-5 --warmup 1000 --ema 0.999 --out ckpt_distal\n  \
    distal policy finetune --model ckpt --dataset D_success --out ckpt_sft")]
pub struct FinetuneArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The LeRobot dataset (with `action` and the checkpoint's cameras).
    #[arg(long, value_name = "PATH")]
    pub dataset: PathBuf,
    /// Per-frame advantage labels (`distal advantage --out`, column `label`).
    #[arg(long, value_name = "L.parquet")]
    pub labels: Option<PathBuf>,
    /// Probability of dropping a frame's label (the paper: 0.3).
    #[arg(long, default_value_t = 0.3)]
    pub label_dropout: f64,
    /// Optimizer steps (the authors: 5000).
    #[arg(long, default_value_t = 5000)]
    pub steps: usize,
    /// Frames per step (the authors: 128).
    #[arg(long, default_value_t = 128)]
    pub batch: usize,
    /// Peak learning rate (the authors: 5e-5).
    #[arg(long, default_value_t = 5e-5)]
    pub lr: f64,
    /// Linear warmup steps (the authors: 1000).
    #[arg(long, default_value_t = 1000)]
    pub warmup: usize,
    /// EMA decay of the saved weights (none by default).
    #[arg(long)]
    pub ema: Option<f64>,
    /// Train every parameter, not only the action expert.
    #[arg(long)]
    pub full: bool,
    /// Save a training checkpoint every this many steps.
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: usize,
    /// Seed of the data order, times, noise and label dropout.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the newest checkpoint under `--out/checkpoints`.
    #[arg(long)]
    pub resume: bool,
    /// The output checkpoint directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

fn finetune(a: &FinetuneArgs) -> Result<()> {
    let cfg = FinetuneConfig {
        label_dropout: a.label_dropout,
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        warmup: a.warmup,
        ema: a.ema,
        full: a.full,
        checkpoint_every: a.checkpoint_every,
        seed: a.seed,
        resume: a.resume,
    };
    let log = |m: &str| eprintln!("{m}");
    let done = pi05_finetune::finetune(
        &a.model.checkpoint(),
        &a.model.device()?,
        &a.dataset,
        a.labels.as_deref(),
        &cfg,
        &a.out,
        &log,
    )?;
    eprintln!(
        "fine-tuned {} steps on {} frames; wrote {}",
        done.steps,
        done.frames,
        a.out.display()
    );
    Ok(())
}
