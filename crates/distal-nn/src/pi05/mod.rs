//! pi0.5, the real VLA: loaded from LeRobot or openpi-pytorch checkpoints,
//! with advantage conditioning, classifier-free guidance and action-expert
//! fine-tuning.
//!
//! * [`config`]: [`Pi05Config`] from LeRobot's `config.json`, with the sizes
//!   as parameters (`gemma_2b` / `gemma_300m` / So400m/14, or a `sizes.json`).
//! * [`model`]: the network ([`Pi05`]): SigLIP and the projector, PaliGemma's
//!   Gemma LM over the prefix (image tokens, then the prompt), the Gemma
//!   action expert over the action tokens sharing attention with the LM layer
//!   by layer (the prefix attends to itself, the actions to the prefix and to
//!   each other, positions `cumsum(mask) − 1`), adaRMS time conditioning,
//!   flow-matching loss, Euler sampling from a prefix KV cache, and CFG with
//!   both branches in one batch.
//! * [`load`]: both checkpoint namings, f32 or bf16, with errors that list
//!   missing and unexpected tensors.
//! * [`prompt`]: LeRobot's discrete-state prompt and openpi's no-state
//!   prompt through the PaliGemma tokenizer (`tokenizer.json`), with the
//!   advantage suffix.
//! * [`normalize`]: quantile / mean-std statistics from LeRobot's processor
//!   files or openpi's `norm_stats.json`.
//! * [`train`]: label dropout, the expert-only freeze, and the glue to the
//!   crate's trainer.
//!
//! Parity with LeRobot's `PI05Pytorch` is tested on a tiny random config
//! (`tools/fixtures/gen_pi05.py`, `tests/pi05.rs`).

pub mod config;
pub mod load;
pub mod model;
pub mod normalize;
pub mod prompt;
pub mod train;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Result as CResult, Tensor};

use crate::flow::SampleOpts;
use crate::obs::ObsBatch;
use crate::traits::{Encoder, FlowPolicy};

pub use config::{GemmaSizes, Pi05Config, Sizes, VisionSizes};
pub use load::{Naming, Weights};
pub use model::{Pi05, Pi05Cache, Pi05Obs, PrefixEmbeddings};

/// Everything pi0.5 loading and preprocessing can fail with; messages name
/// the file and the field or tensor.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file exists but does not fit: a bad field, tensor or value.
    #[error("{}: {field}: {msg}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// The field or tensor concerned.
        field: String,
        /// What is wrong.
        msg: String,
    },
}

/// `Result` with pi0.5's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn format_err(
    path: impl AsRef<Path>,
    field: impl Into<String>,
    msg: impl Into<String>,
) -> Error {
    Error::Format {
        path: path.as_ref().to_path_buf(),
        field: field.into(),
        msg: msg.into(),
    }
}

pub(crate) fn io_err(path: impl AsRef<Path>) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.as_ref().to_path_buf();
    move |source| Error::Io { path, source }
}

/// The file names of a checkpoint directory.
pub const CONFIG_FILE: &str = "config.json";
/// The weights.
pub const MODEL_FILE: &str = "model.safetensors";
/// Optional explicit sizes (see [`Sizes`]).
pub const SIZES_FILE: &str = "sizes.json";

/// Reads `dir/sizes.json` if it exists.
pub fn read_sizes(dir: &Path) -> Result<Option<Sizes>> {
    let path = dir.join(SIZES_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| format_err(&path, "json", e.to_string()))
}

/// Reads the config of a LeRobot checkpoint directory: `config.json`, with
/// `sizes.json` (when present, or `sizes`) overriding the variants' sizes.
pub fn read_config(dir: &Path, sizes: Option<&Sizes>) -> Result<Pi05Config> {
    let from_dir = match sizes {
        Some(_) => None,
        None => read_sizes(dir)?,
    };
    Pi05Config::from_lerobot_json(&dir.join(CONFIG_FILE), sizes.or(from_dir.as_ref()))
}

/// Loads a checkpoint directory (`config.json`, `model.safetensors`,
/// optionally `sizes.json`) for inference in `dtype`.
pub fn load_dir(dir: &Path, dtype: DType, device: &Device) -> Result<Pi05> {
    let cfg = read_config(dir, None)?;
    let weights = Weights::read(&dir.join(MODEL_FILE), device)?;
    load::build(&weights, &cfg, dtype, device)
}

/// A batch of observations from the crate's [`ObsBatch`]: every camera
/// present, the prompt ids as given (they must be PaliGemma ids), the state
/// unused (pi0.5 reads it from the prompt, if at all).
pub fn obs_from_batch(obs: &ObsBatch) -> candle_core::Result<Pi05Obs> {
    let Some(images) = &obs.images else {
        candle_core::bail!(
            "pi0.5 needs images in the observation batch (cached tokens are not supported)"
        );
    };
    let (b, s, _, _, _) = images.dims5()?;
    Ok(Pi05Obs {
        images: images.clone(),
        image_masks: Tensor::ones((b, s), DType::F32, images.device())?,
        tokens: obs.tokens.clone(),
        token_mask: obs.token_mask.clone(),
    })
}

impl FlowPolicy for Pi05 {
    fn action_horizon(&self) -> usize {
        self.config().chunk_size
    }

    /// The padded action width the model samples (`max_action_dim`); the
    /// real dimensions are the first `config().action_dim`.
    #[allow(clippy::misnamed_getters)]
    fn action_dim(&self) -> usize {
        self.config().max_action_dim
    }

    fn sample_actions(
        &self,
        cond: &ObsBatch,
        noise: &Tensor,
        opts: &SampleOpts,
    ) -> CResult<Tensor> {
        let c = obs_from_batch(cond)?;
        let u = opts.uncond.map(obs_from_batch).transpose()?;
        Pi05::sample_actions(self, &c, noise, &opts.with_uncond(u.as_ref()))
    }
}

impl Encoder for Pi05 {
    fn feature_dim(&self) -> usize {
        self.config().vision.hidden_size
    }

    /// SigLIP tokens mean-pooled over all patches of all cameras.
    fn encode(&self, images: &Tensor) -> CResult<Tensor> {
        self.siglip_features(images, None)
    }
}
