//! The distributional value head shared by both value nets (the
//! benchmark's [`crate::value::ValueNet`] and the paper's
//! [`crate::value_vlm::VlmValueNet`]): a `Linear–GELU–Linear` map from the
//! last token's hidden state to logits over return bins over [-1, 0]
//! ([`BinHead`]), the cross-entropy against soft targets
//! ([`cross_entropy`]) and the targets themselves ([`targets_tensor`]).
//!
//! * **Head:** `fc1` → GELU (erf, torch's `nn.GELU()`) → `fc2`, parameters
//!   `fc1.{weight,bias}` and `fc2.{weight,bias}` under the builder's prefix
//!   (both nets put it under `head`).
//! * **Loss:** cross-entropy against one-hot (the paper), two-hot or
//!   HL-Gauss targets over the bins of [`ValueBins`] (from `distal-core`),
//!   computed with `log_softmax` (differentiable).
//! * **Prediction:** the expected bin centre under `softmax(logits)`.

use candle_core::{D, DType, Device, Module, Result, Tensor, bail};
use candle_nn::VarBuilder;
use distal_core::bins::{TargetKind, ValueBins};

use crate::nn::Linear;

/// The bin head: its two layers, the bins and their centres (see the module
/// docs).
pub struct BinHead {
    fc1: Linear,
    fc2: Linear,
    bins: ValueBins,
    centres: Tensor,
}

impl BinHead {
    /// A head from `width` hidden states through `hidden` to `num_bins`
    /// logits, reading (or creating) `fc1.*` and `fc2.*` through `vb`.
    /// Errors on fewer than 2 bins.
    pub fn new(vb: &VarBuilder, width: usize, hidden: usize, num_bins: usize) -> Result<Self> {
        let bins = ValueBins::new(num_bins).map_err(candle_core::Error::wrap)?;
        let centres: Vec<f32> = bins.centres().iter().map(|&c| c as f32).collect();
        Ok(Self {
            fc1: Linear::new(&vb.pp("fc1"), width, hidden, true)?,
            fc2: Linear::new(&vb.pp("fc2"), hidden, num_bins, true)?,
            centres: Tensor::from_vec(centres, num_bins, vb.device())?,
            bins,
        })
    }

    /// Logits `(B, bins)` of hidden states `(B, width)`.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(hidden)?.gelu_erf()?)
    }

    /// The return bins.
    pub fn bins(&self) -> &ValueBins {
        &self.bins
    }

    /// The bin centres as an `f32` tensor `(bins,)` (the support of the
    /// expected value).
    pub fn centres(&self) -> &Tensor {
        &self.centres
    }

    /// The expected bin centre of every row of `logits` `(B, bins)`, `(B,)`,
    /// differentiable.
    pub fn expected_values(&self, logits: &Tensor) -> Result<Tensor> {
        let (_, k) = logits.dims2()?;
        let n = self.bins.n_bins();
        if k != n {
            bail!("logits have {k} bins, the value net has {n}");
        }
        let p = candle_nn::ops::softmax(&logits.to_dtype(DType::F32)?, D::Minus1)?;
        p.broadcast_mul(&self.centres.unsqueeze(0)?)?.sum(1)
    }

    /// Training targets for normalised `returns` in [-1, 0] over these bins
    /// (see [`targets_tensor`]), on the head's device.
    pub fn targets(&self, returns: &[f64], kind: TargetKind) -> Result<Tensor> {
        targets_tensor(&self.bins, returns, kind, self.centres.device())
    }
}

/// Mean over rows of the cross-entropy `-Σ_i t_i log softmax(l)_i` of
/// `logits` against soft `targets` (both `(B, bins)`), as
/// `torch.nn.functional.cross_entropy` with probability targets and
/// `reduction="mean"`. Uses `candle_nn::ops::log_softmax` (a composition of
/// differentiable ops). Target rows are used as given.
pub fn cross_entropy(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let (b, k) = logits.dims2()?;
    if targets.dims() != [b, k] {
        bail!(
            "targets must match the logits' shape ({b}, {k}), got {:?}",
            targets.dims()
        );
    }
    if b == 0 {
        bail!("cross-entropy of zero rows");
    }
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let t = targets.to_dtype(logp.dtype())?;
    (t * logp)?.sum(1)?.mean(0)?.neg()
}

/// Target distributions for normalised `returns` in [-1, 0], `(n, bins)`
/// `f32`: [`ValueBins::targets`] (one-hot, two-hot or HL-Gauss) converted to
/// a tensor on `device`. Errors on a return that is not finite or outside
/// [-1, 0].
pub fn targets_tensor(
    bins: &ValueBins,
    returns: &[f64],
    kind: TargetKind,
    device: &Device,
) -> Result<Tensor> {
    let rows = bins
        .targets(returns, kind)
        .map_err(candle_core::Error::wrap)?;
    let rows: Vec<f32> = rows.into_iter().map(|x| x as f32).collect();
    Tensor::from_vec(rows, (returns.len(), bins.n_bins()), device)
}
