//! The seams between the pipeline and the models. The benchmark tier (this
//! crate's small models) and the real tier (pi0.5, the paper's value net)
//! implement the same traits, so the pipeline stages never care which tier
//! runs.

use candle_core::{Result, Tensor};

use crate::policy::ObsBatch;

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
    /// Samples chunks `(B, H, A)` from `noise` by `steps` Euler steps; with
    /// `uncond` and guidance `w`, every step uses `v_u + w·(v_c − v_u)`.
    fn sample_actions(
        &self,
        cond: &ObsBatch,
        uncond: Option<&ObsBatch>,
        w: f64,
        noise: &Tensor,
        steps: usize,
    ) -> Result<Tensor>;
}

/// A distributional value function: logits over return bins.
pub trait ValueModel {
    /// Number of bins.
    fn num_bins(&self) -> usize;
    /// Logits `(B, bins)`.
    fn logits(&self, obs: &ObsBatch) -> Result<Tensor>;
}

/// An OOD detector over feature vectors: fit on reference features, then a
/// per-frame score where higher means more likely to fail.
pub trait Detector {
    /// Scores `(M,)` for query features `(M, d)` (row-major `f32`).
    fn score(&self, features: &[f32], m: usize) -> Result<Vec<f64>>;
}

impl FlowPolicy for crate::policy::MiniPi05 {
    fn action_horizon(&self) -> usize {
        self.config().action_horizon
    }

    fn action_dim(&self) -> usize {
        self.config().action_dim
    }

    fn sample_actions(
        &self,
        cond: &ObsBatch,
        uncond: Option<&ObsBatch>,
        w: f64,
        noise: &Tensor,
        steps: usize,
    ) -> Result<Tensor> {
        self.sample(cond, uncond, w, noise, steps)
    }
}

impl Encoder for crate::policy::MiniPi05 {
    fn feature_dim(&self) -> usize {
        self.config().feature_dim()
    }

    fn encode(&self, images: &Tensor) -> Result<Tensor> {
        self.encoder_features(images)
    }
}
