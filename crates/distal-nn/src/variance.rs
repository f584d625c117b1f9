//! The action-chunk variance OOD detector (the paper's row 5): draw `N`
//! action chunks for the same context with different noise and measure how
//! much they disagree.
//!
//! For every observation: repeat it `N` times, sample `N` chunks `(H, A)`
//! from `N` seeded noises through one [`FlowPolicy::sample_actions`] call
//! with `times = N` (and the given guidance), take the spread across the `N` samples of every
//! (step, action-dimension) entry, and average over steps and dimensions.
//!
//! * [`Reduction::Std`] (the default, the paper's "per-step standard
//!   deviation across 16 samples"): the mean over entries of the standard
//!   deviation across samples.
//! * [`Reduction::Var`] (the authors' code): the mean over entries of the
//!   variance across samples. It is always ≥ the square of the `Std` score.
//!
//! The spread uses the unbiased (`N − 1`) estimator by default, as torch's
//! `std`/`var`; `unbiased: false` divides by `N`. The paper draws N = 16, the
//! authors' code 8.
//!
//! The `N` noises are drawn once per call from the seed and shared by every
//! observation (common random numbers): an observation's score depends only
//! on the observation, the policy and the seed, not on the batch it is
//! scored in.

use candle_core::{Result, bail};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::flow::{SampleOpts, sample_noise};
use crate::obs::{ObsBatch, narrow_obs};
use crate::traits::FlowPolicy;

/// How the spread across samples is reduced to one score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Reduction {
    /// Mean over steps and dimensions of the standard deviation across
    /// samples (the paper).
    #[default]
    Std,
    /// Mean over steps and dimensions of the variance across samples (the
    /// authors' code).
    Var,
}

/// Settings of the action-chunk variance detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VarianceConfig {
    /// Chunks drawn per observation (the paper: 16; the authors' code: 8).
    pub samples: usize,
    /// Euler steps per chunk.
    pub steps: usize,
    /// CFG weight `w` (used when an unconditional batch is given; 1 is the
    /// conditional policy alone).
    pub guidance: f64,
    /// Seed of the noises.
    pub seed: u64,
    /// The reduction (default [`Reduction::Std`]).
    pub reduction: Reduction,
    /// Divide by `N − 1` (default) rather than `N`.
    pub unbiased: bool,
    /// At most this many policy rows (observations × samples) per forward
    /// pass; observations are processed in groups that fit.
    pub max_batch: usize,
}

impl Default for VarianceConfig {
    /// 16 samples, 10 Euler steps, w = 1, seed 0, `Std`, unbiased.
    fn default() -> Self {
        Self {
            samples: 16,
            steps: 10,
            guidance: 1.0,
            seed: 0,
            reduction: Reduction::Std,
            unbiased: true,
            max_batch: 512,
        }
    }
}

/// The action-chunk variance detector (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkVariance {
    cfg: VarianceConfig,
}

impl ChunkVariance {
    /// A detector with these settings. Errors on fewer than 2 samples (no
    /// spread) or zero steps.
    pub fn new(cfg: VarianceConfig) -> Result<Self> {
        if cfg.samples < 2 {
            bail!(
                "chunk variance: need at least 2 samples, got {}",
                cfg.samples
            );
        }
        if cfg.steps == 0 {
            bail!("chunk variance: need at least one Euler step");
        }
        if !cfg.guidance.is_finite() {
            bail!("chunk variance: guidance must be finite");
        }
        Ok(Self { cfg })
    }

    /// The settings.
    pub fn config(&self) -> &VarianceConfig {
        &self.cfg
    }

    /// One score per observation of `cond`. With `uncond` (the same
    /// observations with the unconditional prompt) every Euler step uses
    /// `v_u + w·(v_c − v_u)` with `w = guidance`.
    pub fn score<P: FlowPolicy + ?Sized>(
        &self,
        policy: &P,
        cond: &ObsBatch,
        uncond: Option<&ObsBatch>,
    ) -> Result<Vec<f64>> {
        let b = cond.state.dim(0)?;
        if let Some(u) = uncond
            && u.state.dim(0)? != b
        {
            bail!(
                "unconditional batch has {} observations, the conditional one {b}",
                u.state.dim(0)?
            );
        }
        let n = self.cfg.samples;
        let (h, a) = (policy.action_horizon(), policy.action_dim());
        let dev = cond.state.device().clone();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.cfg.seed);
        // (N, 1, H, A): one noise per sample, shared by all observations.
        let noise = sample_noise(&mut rng, n, h, a, &dev)?.unsqueeze(1)?;
        let group = (self.cfg.max_batch / n).max(1);
        let mut scores = Vec::with_capacity(b);
        let mut start = 0;
        while start < b {
            let g = group.min(b - start);
            let c = narrow_obs(cond, start, g)?;
            let u = uncond.map(|u| narrow_obs(u, start, g)).transpose()?;
            let nz = noise.broadcast_as((n, g, h, a))?.reshape((n * g, h, a))?;
            let opts = SampleOpts {
                uncond: u.as_ref(),
                guidance: self.cfg.guidance,
                steps: self.cfg.steps,
                times: n,
            };
            let chunks = policy.sample_actions(&c, &nz, &opts)?;
            if chunks.dims() != [n * g, h, a] {
                bail!(
                    "policy returned chunks {:?}, expected ({}, {h}, {a})",
                    chunks.dims(),
                    n * g
                );
            }
            let v = chunks
                .detach()
                .to_dtype(candle_core::DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?;
            for j in 0..g {
                scores.push(self.reduce(&v, n, g, j, h * a));
            }
            start += g;
        }
        Ok(scores)
    }

    /// The score of observation `j` from samples laid out `(N, G, H·A)`.
    fn reduce(&self, v: &[f64], n: usize, g: usize, j: usize, ha: usize) -> f64 {
        let denom = if self.cfg.unbiased { n - 1 } else { n } as f64;
        let at = |s: usize, e: usize| v[(s * g + j) * ha + e];
        let mut total = 0.0;
        for e in 0..ha {
            let mean = (0..n).map(|s| at(s, e)).sum::<f64>() / n as f64;
            let var = (0..n).map(|s| (at(s, e) - mean).powi(2)).sum::<f64>() / denom;
            total += match self.cfg.reduction {
                Reduction::Std => var.sqrt(),
                Reduction::Var => var,
            };
        }
        total / ha as f64
    }
}
