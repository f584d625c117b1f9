//! [`ObsBatch`], the observation batch every model of the crate reads (both
//! flow policies, both value nets, the detectors' encoders), and the two
//! ways of reshaping one: a run of its rows ([`narrow_obs`]) and the whole
//! batch repeated sample-major ([`repeat_obs`]).

use candle_core::{Result, Tensor};

/// One batch of observations.
#[derive(Debug, Clone)]
pub struct ObsBatch {
    /// Images `(B, cameras, 3, H, W)` in [-1, 1], or `None` when
    /// `image_tokens` are given (cached features of a frozen tower).
    pub images: Option<Tensor>,
    /// Vision-tower patch tokens `(B, cameras·patches, vision width)`.
    pub image_tokens: Option<Tensor>,
    /// State `(B, state_dim)`.
    pub state: Tensor,
    /// Prompt token ids `(B, max_prompt_len)` (u32).
    pub tokens: Tensor,
    /// Prompt validity `(B, max_prompt_len)` (1 = token, 0 = padding).
    pub token_mask: Tensor,
}

impl ObsBatch {
    /// Every tensor of the batch mapped by `f` (the absent ones stay absent).
    fn map(&self, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<ObsBatch> {
        Ok(ObsBatch {
            images: self.images.as_ref().map(&f).transpose()?,
            image_tokens: self.image_tokens.as_ref().map(&f).transpose()?,
            state: f(&self.state)?,
            tokens: f(&self.tokens)?,
            token_mask: f(&self.token_mask)?,
        })
    }
}

/// Observations `start..start + len` of a batch.
pub fn narrow_obs(o: &ObsBatch, start: usize, len: usize) -> Result<ObsBatch> {
    o.map(|t| t.narrow(0, start, len))
}

/// The batch repeated `times` times along the batch dimension, sample-major:
/// row `s·B + b` is observation `b`.
pub fn repeat_obs(o: &ObsBatch, times: usize) -> Result<ObsBatch> {
    o.map(|t| Tensor::cat(&vec![t; times], 0))
}
