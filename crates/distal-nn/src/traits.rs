//! The seams between the pipeline and the models. The benchmark tier (this
//! crate's small models) and the real tier (pi0.5, the paper's value net)
//! implement the same traits, so the pipeline stages never care which tier
//! runs.

use candle_core::{Result, Tensor};
use distal_core::bins::{TargetKind, ValueBins};

use crate::flow::SampleOpts;
use crate::obs::ObsBatch;
use crate::value_head::BinHead;

/// Maps camera images to one feature vector per observation (the paper's
/// "SigLIP features (pre-LM)" for kNN, Mahalanobis and the VAE).
pub trait Encoder {
    /// Feature dimension.
    fn feature_dim(&self) -> usize;
    /// Images `(B, cameras, 3, H, W)` in [-1, 1] → features `(B, dim)`.
    fn encode(&self, images: &Tensor) -> Result<Tensor>;
}

/// A flow-matching action policy with advantage conditioning and CFG.
pub trait FlowPolicy {
    /// Actions per chunk.
    fn action_horizon(&self) -> usize;
    /// Action dimension.
    fn action_dim(&self) -> usize;
    /// Samples `opts.times` chunks per observation of `cond`,
    /// `(times·B, H, A)` from noise of that shape, as [`SampleOpts`]
    /// describes (Euler steps, CFG with its unconditional batch, the
    /// sample-major layout). A policy without a prefix cache can sample
    /// [`crate::obs::repeat_obs`] of its batches.
    fn sample_actions(&self, cond: &ObsBatch, noise: &Tensor, opts: &SampleOpts) -> Result<Tensor>;
}

/// A distributional value function: logits over return bins over [-1, 0]
/// from a [`BinHead`] on a last hidden state. Both tiers (the benchmark's
/// [`crate::value::ValueNet`] and the paper's
/// [`crate::value_vlm::VlmValueNet`]) implement it; the loss, the
/// prediction and the targets follow from the head.
pub trait ValueModel {
    /// The hidden state the head reads, `(B, width)`.
    fn last_hidden(&self, obs: &ObsBatch) -> Result<Tensor>;
    /// The bin head.
    fn head(&self) -> &BinHead;

    /// Logits `(B, bins)`.
    fn logits(&self, obs: &ObsBatch) -> Result<Tensor> {
        self.head().logits(&self.last_hidden(obs)?)
    }

    /// The return bins.
    fn bins(&self) -> &ValueBins {
        self.head().bins()
    }

    /// The bin centres as an `f32` tensor `(bins,)` on the model's device.
    fn centres(&self) -> &Tensor {
        self.head().centres()
    }

    /// Number of bins.
    fn num_bins(&self) -> usize {
        self.bins().n_bins()
    }

    /// Mean cross-entropy of the predicted bin distribution against soft
    /// `targets` `(B, bins)` (see [`crate::value_head::cross_entropy`]);
    /// differentiable.
    fn loss(&self, obs: &ObsBatch, targets: &Tensor) -> Result<Tensor> {
        crate::value_head::cross_entropy(&self.logits(obs)?, targets)
    }

    /// The expected bin centre of every row of `logits` `(B, bins)`, `(B,)`,
    /// differentiable.
    fn expected_values_of(&self, logits: &Tensor) -> Result<Tensor> {
        self.head().expected_values(logits)
    }

    /// The value predictions: the expected bin centre under
    /// `softmax(logits)`, one per observation.
    fn expected_values(&self, obs: &ObsBatch) -> Result<Vec<f32>> {
        self.expected_values_of(&self.logits(obs)?)?
            .to_vec1::<f32>()
    }

    /// Training targets for normalised `returns` in [-1, 0] over these bins
    /// (see [`crate::value_head::targets_tensor`]).
    fn targets(&self, returns: &[f64], kind: TargetKind) -> Result<Tensor> {
        self.head().targets(returns, kind)
    }
}

/// An OOD detector over feature vectors: fit on reference features, then a
/// per-frame score where higher means more likely to fail.
pub trait Detector {
    /// Scores `(M,)` for query features `(M, d)` (row-major `f32`).
    fn score(&self, features: &[f32], m: usize) -> Result<Vec<f64>>;
}
