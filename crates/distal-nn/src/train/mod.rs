//! The trainer: AdamW, warmup + cosine schedule, gradient clipping, EMA
//! weights, gradient accumulation, seeded data order, freezing by parameter
//! prefix, and atomic checkpoints that resume bitwise.
//!
//! A model keeps its parameters in a [`candle_nn::VarMap`] under dotted names
//! (`encoder.blocks.0.attn.qkv.weight`). A [`Trainer`] takes that map, a
//! [`TrainConfig`] and the prefixes to freeze, and runs optimizer steps on a
//! loss closure:
//!
//! ```no_run
//! # use candle_core::{Result, Tensor};
//! # use candle_nn::VarMap;
//! # use distal_nn::train::{TrainConfig, Trainer};
//! # fn loss_of(b: &[usize], _: &mut rand_chacha::ChaCha8Rng) -> Result<Tensor> {
//! #     Tensor::new(b.len() as f32, &candle_core::Device::Cpu) // the model's loss
//! # }
//! # fn main() -> distal_nn::train::Result<()> {
//! let varmap = VarMap::new(); // … built by the model
//! let cfg = TrainConfig { steps: 5000, lr: 5e-5, warmup_steps: 1000, ..Default::default() };
//! // Fine-tuning as in the paper: the action head only.
//! let mut trainer = Trainer::new(&varmap, cfg, &["encoder", "trunk"], 10_000)?;
//! trainer.set_checkpoint_root("runs/x/checkpoints");
//! trainer.run(5000, |batch, rng| loss_of(batch, rng), &mut |s| println!("{s:?}"))?;
//! # Ok(()) }
//! ```
//!
//! # Determinism
//! On one machine and thread count, a run is a pure function of the initial
//! weights, the config and the loss closure: the data order and the noise RNG
//! are seeded, vars are always visited in name order, and a checkpoint holds
//! every piece of state (weights, moments, EMA, both RNG positions, losses).
//! [`Trainer::resume`] after any crash, `kill -9` included, continues the run
//! bitwise as if it had never stopped.
//!
//! # Checkpoints
//! A checkpoint is a directory (see [`checkpoint`]) written beside its final
//! name and renamed into place, so a crash never leaves a partial one under a
//! valid name; `trainer.json` also records the SHA-256 of every tensor file,
//! so files mixed from two checkpoints fail to load.

mod adamw;
pub mod checkpoint;
mod config;
mod data;
mod ema;
mod grads;
mod io;
mod trainer;

pub use adamw::{AdamW, AdamWParams};
pub use checkpoint::{
    EMA_FILE, MODEL_FILE, OPTIMIZER_FILE, TRAINER_FILE, latest_checkpoint, list_checkpoints,
};
pub use config::{TrainConfig, lr_at};
pub use data::{DataOrder, RngState, epoch_permutation, noise_rng};
pub use ema::Ema;
pub use grads::{
    GradientReport, clip_by_global_norm, global_norm, gradient_report, matches_prefix,
    split_trainable,
};
pub use io::{load_varmap, save_varmap};
pub use trainer::{StepStats, Trainer};

use std::path::PathBuf;

/// Everything the trainer can fail with. Messages name the offending file,
/// field or variable.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor operation failed (including inside the loss closure).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    /// A file or directory could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// A checkpoint or weights file exists but does not fit: corrupt, from
    /// another checkpoint, or for another model.
    #[error("{}: {field}: {msg}", path.display())]
    Checkpoint {
        /// The offending file.
        path: PathBuf,
        /// The field, tensor or variable concerned.
        field: String,
        /// What is wrong.
        msg: String,
    },

    /// An invalid configuration or argument.
    #[error("invalid trainer setup: {0}")]
    Config(String),

    /// The loss or the gradient norm became NaN or infinite.
    #[error("non-finite {what} ({value}) at step {step}")]
    NonFinite {
        /// `loss` or `gradient norm`.
        what: &'static str,
        /// The optimizer step (1-based) being taken.
        step: usize,
        /// The offending value.
        value: f64,
    },
}

impl From<distal_core::Error> for Error {
    fn from(e: distal_core::Error) -> Self {
        match e {
            distal_core::Error::Io { path, source } => Error::Io { path, source },
            distal_core::Error::Format { path, field, msg } => {
                Error::Checkpoint { path, field, msg }
            }
            other => Error::Config(other.to_string()),
        }
    }
}

/// `Result` with the trainer's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// Shorthand for an [`Error::Config`].
pub(crate) fn config_err(msg: impl Into<String>) -> Error {
    Error::Config(msg.into())
}

/// Shorthand for an [`Error::Checkpoint`].
pub(crate) fn ckpt_err(
    path: impl Into<PathBuf>,
    field: impl Into<String>,
    msg: impl Into<String>,
) -> Error {
    Error::Checkpoint {
        path: path.into(),
        field: field.into(),
        msg: msg.into(),
    }
}

/// Shorthand for an [`Error::Io`].
pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.into();
    move |source| Error::Io { path, source }
}
