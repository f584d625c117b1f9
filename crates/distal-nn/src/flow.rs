//! The flow-matching sampler of both flow policies (the benchmark's
//! [`crate::mini_pi05::MiniPi05`] and [`crate::pi05::Pi05`]): how to sample
//! ([`SampleOpts`]), the Euler integration with classifier-free guidance
//! ([`euler_sample`], [`guide`], [`sample_cached`]), and the noise draws
//! ([`sample_noise`], [`flow_inputs`]).
//!
//! A chunk is integrated from `noise` at t = 1 to t = 0 in `steps` Euler
//! steps. With an unconditional batch (the same observations with the
//! unconditional prompt) and guidance `w ≠ 1`, both branches run as one
//! batch of 2B sharing `x_t`, and every step uses `v_u + w·(v_c − v_u)`.

use candle_core::{Device, Result, Tensor};
use rand::{Rng, RngExt};
use rand_distr::{Beta, Distribution, StandardNormal};

use crate::obs::ObsBatch;

/// How to sample action chunks, over an observation type `O` (the crate's
/// [`ObsBatch`] by default; pi0.5's own [`crate::pi05::Pi05Obs`]).
#[derive(Debug)]
pub struct SampleOpts<'a, O = ObsBatch> {
    /// The same observations with the unconditional prompt (only its state,
    /// tokens and token mask are read; the images are the conditional
    /// batch's), or `None` for the conditional policy alone.
    pub uncond: Option<&'a O>,
    /// The CFG weight `w`: every step uses `v_u + w·(v_c − v_u)`; `w = 1`
    /// is the conditional velocity alone and `w = 0` the unconditional one,
    /// exactly. Without `uncond` it is not used.
    pub guidance: f64,
    /// Euler steps from t = 1 to 0 (at least one is taken).
    pub steps: usize,
    /// Chunks per observation: the noise is `(times·B, H, A)`, sample-major
    /// (row `s·B + b` is sample `s` of observation `b`), and so is the
    /// result. A policy with a prefix cache runs the prefix once per
    /// observation; the result equals sampling the observations repeated
    /// `times` times ([`crate::obs::repeat_obs`]).
    pub times: usize,
}

impl<O> Clone for SampleOpts<'_, O> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<O> Copy for SampleOpts<'_, O> {}

impl<O> Default for SampleOpts<'_, O> {
    /// Conditional only, 10 Euler steps (pi0.5's default), one chunk per
    /// observation.
    fn default() -> Self {
        Self {
            uncond: None,
            guidance: 1.0,
            steps: 10,
            times: 1,
        }
    }
}

impl<'a, O> SampleOpts<'a, O> {
    /// One conditional chunk per observation in `steps` Euler steps.
    pub fn conditional(steps: usize) -> Self {
        Self {
            steps,
            ..Self::default()
        }
    }

    /// The unconditional batch when both CFG branches must run (one is
    /// given and `guidance ≠ 1`), else `None`.
    pub fn guided_uncond(&self) -> Option<&'a O> {
        self.uncond.filter(|_| self.guidance != 1.0)
    }

    /// Whether both CFG branches run (see [`Self::guided_uncond`]).
    pub fn guided(&self) -> bool {
        self.guided_uncond().is_some()
    }

    /// The same options over another observation type, with `uncond` (e.g.
    /// this one's unconditional batch converted to a model's own type).
    pub fn with_uncond<'b, P>(&self, uncond: Option<&'b P>) -> SampleOpts<'b, P> {
        SampleOpts {
            uncond,
            guidance: self.guidance,
            steps: self.steps,
            times: self.times,
        }
    }
}

/// A prefix cache whose batch can be cut into `parts` equal blocks, each
/// repeated `times` times in place (see [`crate::nn::repeat_blocks`]), for
/// several samples per observation.
pub trait RepeatRows: Sized {
    /// The repeated cache.
    fn repeat_rows(&self, parts: usize, times: usize) -> Result<Self>;
}

/// Samples chunks from a prefix `cache` already built for `opts` (of 2B
/// rows, conditional ones first, when [`SampleOpts::guided`]): the cache is
/// repeated for `opts.times` samples per observation, then
/// [`euler_sample`] integrates `velocity(cache, x_t, t)` from `noise`.
pub fn sample_cached<C: RepeatRows, O>(
    cache: C,
    noise: &Tensor,
    opts: &SampleOpts<'_, O>,
    velocity: impl Fn(&C, &Tensor, &Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let guided = opts.guided();
    let cache = if opts.times > 1 {
        cache.repeat_rows(if guided { 2 } else { 1 }, opts.times)?
    } else {
        cache
    };
    let guidance = guided.then_some(opts.guidance);
    euler_sample(noise, opts.steps, guidance, |x, t| velocity(&cache, x, t))
}

/// Integrates a flow from `noise` (B, H, A) at t = 1 to t = 0 in `steps`
/// Euler steps, `velocity(x_t, t)` taking `t` as `(rows,)`. With
/// `guidance = Some(w)`, both CFG branches run as one batch of 2B sharing
/// `x_t` (the velocity's cache holds the conditional rows, then the
/// unconditional ones) and every step uses [`guide`] with weight `w`.
pub fn euler_sample(
    noise: &Tensor,
    steps: usize,
    guidance: Option<f64>,
    velocity: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let steps = steps.max(1);
    let b = noise.dim(0)?;
    let dt = -1.0 / steps as f64;
    let mut x = noise.clone();
    for s in 0..steps {
        let t = 1.0 + s as f64 * dt;
        let v = if let Some(w) = guidance {
            let xx = Tensor::cat(&[&x, &x], 0)?;
            let vv = velocity(&xx, &Tensor::full(t as f32, 2 * b, x.device())?)?;
            guide(&vv.narrow(0, 0, b)?, &vv.narrow(0, b, b)?, w)?
        } else {
            velocity(&x, &Tensor::full(t as f32, b, x.device())?)?
        };
        x = (x + (v * dt)?)?;
    }
    Ok(x)
}

/// `v_u + w·(v_c − v_u)`, exactly `v_c` for w = 1 and `v_u` for w = 0.
pub fn guide(vc: &Tensor, vu: &Tensor, w: f64) -> Result<Tensor> {
    if w == 1.0 {
        Ok(vc.clone())
    } else if w == 0.0 {
        Ok(vu.clone())
    } else {
        vu + ((vc - vu)? * w)?
    }
}

/// Noise `(B, H, A)` and flow times `(B,)` with
/// `t ~ Beta(1.5, 1)·0.999 + 0.001`, drawn from `rng` (the benchmark
/// policy's training inputs).
pub fn flow_inputs<R: Rng>(
    rng: &mut R,
    b: usize,
    h: usize,
    a: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let noise = sample_noise(rng, b, h, a, device)?;
    let beta = Beta::new(1.5f32, 1.0).expect("valid Beta parameters");
    let t: Vec<f32> = (0..b).map(|_| beta.sample(rng) * 0.999 + 0.001).collect();
    Ok((noise, Tensor::from_vec(t, b, device)?))
}

/// Standard normal noise `(B, H, A)` for sampling.
pub fn sample_noise<R: Rng>(
    rng: &mut R,
    b: usize,
    h: usize,
    a: usize,
    device: &Device,
) -> Result<Tensor> {
    let noise: Vec<f32> = (0..b * h * a).map(|_| rng.sample(StandardNormal)).collect();
    Tensor::from_vec(noise, (b, h, a), device)
}
