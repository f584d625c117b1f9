//! The seams between the pipeline and the models. The benchmark tier (this
//! crate's small models) and the real tier (pi0.5, the paper's value net)
//! implement the same traits, so the pipeline stages never care which tier
//! runs.

use candle_core::{Result, Tensor};
use distal_core::bins::{TargetKind, ValueBins};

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

    /// `times` chunks per observation, `(times·B, H, A)` from noise of that
    /// shape, sample-major (row `s·B + b` is sample `s` of observation `b`).
    /// The default samples the observations repeated `times` times; a
    /// policy with a prefix cache overrides it to run the prefix once.
    fn sample_actions_repeated(
        &self,
        cond: &ObsBatch,
        uncond: Option<&ObsBatch>,
        w: f64,
        noise: &Tensor,
        steps: usize,
        times: usize,
    ) -> Result<Tensor> {
        let c = crate::variance::repeat_obs(cond, times)?;
        let u = uncond
            .map(|u| crate::variance::repeat_obs(u, times))
            .transpose()?;
        self.sample_actions(&c, u.as_ref(), w, noise, steps)
    }
}

/// A distributional value function: logits over return bins over [-1, 0].
/// Both tiers (the benchmark's [`crate::value::ValueNet`] and the paper's
/// [`crate::value_vlm::VlmValueNet`]) implement it; the loss, the
/// prediction and the targets follow from the logits and the bins.
pub trait ValueModel {
    /// Logits `(B, bins)`.
    fn logits(&self, obs: &ObsBatch) -> Result<Tensor>;
    /// The return bins.
    fn bins(&self) -> &ValueBins;
    /// The bin centres as an `f32` tensor `(bins,)` on the model's device.
    fn centres(&self) -> &Tensor;

    /// Number of bins.
    fn num_bins(&self) -> usize {
        self.bins().centres().len()
    }

    /// Mean cross-entropy of the predicted bin distribution against soft
    /// `targets` `(B, bins)` (see [`crate::value::cross_entropy`]);
    /// differentiable.
    fn loss(&self, obs: &ObsBatch, targets: &Tensor) -> Result<Tensor> {
        crate::value::cross_entropy(&self.logits(obs)?, targets)
    }

    /// The expected bin centre of every row of `logits` `(B, bins)`, `(B,)`,
    /// differentiable.
    fn expected_values_of(&self, logits: &Tensor) -> Result<Tensor> {
        let (_, k) = logits.dims2()?;
        if k != self.num_bins() {
            candle_core::bail!(
                "logits have {k} bins, the value net has {}",
                self.num_bins()
            );
        }
        let p = candle_nn::ops::softmax(
            &logits.to_dtype(candle_core::DType::F32)?,
            candle_core::D::Minus1,
        )?;
        p.broadcast_mul(&self.centres().unsqueeze(0)?)?.sum(1)
    }

    /// The value predictions: the expected bin centre under
    /// `softmax(logits)`, one per observation.
    fn expected_values(&self, obs: &ObsBatch) -> Result<Vec<f32>> {
        self.expected_values_of(&self.logits(obs)?)?
            .to_vec1::<f32>()
    }

    /// Training targets for normalised `returns` in [-1, 0] over these bins
    /// (see [`crate::value::targets_tensor`]).
    fn targets(&self, returns: &[f64], kind: TargetKind) -> Result<Tensor> {
        crate::value::targets_tensor(self.bins(), returns, kind, self.centres().device())
    }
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

    fn sample_actions_repeated(
        &self,
        cond: &ObsBatch,
        uncond: Option<&ObsBatch>,
        w: f64,
        noise: &Tensor,
        steps: usize,
        times: usize,
    ) -> Result<Tensor> {
        self.sample_repeated(cond, uncond, w, noise, steps, times)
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
