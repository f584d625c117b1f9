//! `distal value`: the paper's value net trained on a LeRobot dataset's
//! per-frame returns, and its predictions; the arguments of
//! [`distal::pipeline::value_vlm`]'s `train` and `predict` (see
//! docs/VALUE.md).

use std::path::PathBuf;

use anyhow::Result;
use candle_core::DType;
use clap::{Args, Subcommand};
use distal_nn::device::{Compute, DeviceSpec};

use distal::pipeline::value_vlm;

/// The value net: train on returns, predict values.
#[derive(Subcommand, Debug)]
pub enum ValueCommand {
    /// Train the value net on a dataset's per-frame returns.
    #[command(after_help = "Examples:\n  \
        distal value train --dataset runs/x/deploy --rewards runs/x/labels_distal/labels.parquet --config value.toml --out runs/x/value\n  \
        distal value train --dataset D --rewards R.parquet --config value.toml --out runs/x/value --resume")]
    Train(TrainArgs),
    /// Predict values (expected returns) for every frame of a dataset.
    #[command(after_help = "Examples:\n  \
        distal value predict --model runs/x/value --dataset runs/x/deploy --out values.parquet")]
    Predict(PredictArgs),
}

/// `distal value train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The LeRobot dataset (v3.0 or v2.1).
    #[arg(long, value_name = "D")]
    pub dataset: PathBuf,
    /// Per-frame table (parquet) keyed by the dataset's `index`, with a
    /// `return` column in [-1, 0] (or a `reward` column, turned into
    /// normalised returns), e.g. a `labels.parquet` of `distal experiment`.
    #[arg(long, value_name = "R.parquet")]
    pub rewards: PathBuf,
    /// The run's TOML config (see docs/VALUE.md); defaults when absent.
    #[arg(long, value_name = "value.toml")]
    pub config: Option<PathBuf>,
    /// Output directory (model, config, checkpoints).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Continue from the newest checkpoint under DIR/checkpoints.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub compute: ComputeArgs,
}

/// `distal value predict`.
#[derive(Args, Debug)]
pub struct PredictArgs {
    /// A directory written by `distal value train`.
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// The LeRobot dataset to score.
    #[arg(long, value_name = "D")]
    pub dataset: PathBuf,
    /// Output parquet: index, episode_index, frame_index, value.
    #[arg(long, value_name = "V.parquet")]
    pub out: PathBuf,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Continue an interrupted run from `<out>.partial.json`.
    #[arg(long)]
    pub resume: bool,
    #[command(flatten)]
    pub compute: ComputeArgs,
}

/// Where the value net runs (`--device`, `--dtype`).
#[derive(Args, Debug)]
pub struct ComputeArgs {
    /// Where the net runs: cpu, cuda (GPU 0) or cuda:N (a build with the
    /// `cuda` feature).
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda[:N]")]
    pub device: DeviceSpec,
    /// Compute dtype: f32, or bf16 (mixed precision: f32 weights and
    /// optimiser state, bf16 matmuls; norms, softmax and the value head in
    /// f32).
    #[arg(long, default_value = "f32", value_parser = distal_nn::device::parse_dtype)]
    pub dtype: DType,
}

impl ComputeArgs {
    /// Opens the device.
    pub fn open(&self) -> Result<Compute> {
        Ok(Compute::open(self.device, self.dtype)?)
    }
}

pub fn run(cmd: &ValueCommand) -> Result<()> {
    let log = |m: &str| eprintln!("{m}");
    match cmd {
        ValueCommand::Train(a) => {
            let cfg = value_vlm::read_config(a.config.as_deref())?;
            let compute = a.compute.open()?;
            let done = value_vlm::train(
                &a.dataset, &a.rewards, cfg, &a.out, a.resume, &compute, &log,
            )?;
            eprintln!(
                "trained {} steps on {} frames; wrote {}",
                done.steps,
                done.frames,
                a.out.display()
            );
        }
        ValueCommand::Predict(a) => {
            let compute = a.compute.open()?;
            let n = value_vlm::predict(
                &a.model, &a.dataset, &a.out, a.batch, a.resume, &compute, &log,
            )?;
            eprintln!("wrote {n} values to {}", a.out.display());
        }
    }
    Ok(())
}
