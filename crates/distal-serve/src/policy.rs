//! What the server serves: a [`ServePolicy`] takes a batch of mapped
//! observations and returns one action chunk per observation. Any
//! [`FlowPolicy`] is one through [`FlowServePolicy`]; [`ConstantPolicy`]
//! serves zeros (wiring checks and protocol benchmarks).

use std::time::Duration;

use candle_core::{Device, Tensor};
use distal_nn::flow::SampleOpts;
use distal_nn::image::Padding;
use distal_nn::obs::ObsBatch;
use distal_nn::pi05::normalize::Normalizer;
use distal_nn::pi05::prompt::PromptBuilder;
use distal_nn::pi05::{Pi05, Pi05Obs};
use distal_nn::tokenizer::{AdvantageLabel, WordTokenizer, prompt};
use distal_nn::traits::FlowPolicy;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::mapping::{InputSpec, PolicyInput, StateRange};

/// One action chunk `(horizon, dim)`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// Actions per chunk.
    pub horizon: usize,
    /// Action dimension.
    pub dim: usize,
    /// `horizon × dim` values.
    pub values: Vec<f32>,
}

/// A policy behind the server. It is owned by the inference thread, so it
/// needs to be `Send` but not `Sync`.
pub trait ServePolicy: Send + 'static {
    /// What each observation must carry (None: nothing is read).
    fn input_spec(&self) -> Option<InputSpec>;
    /// `(horizon, dim)` of the chunks.
    fn action_shape(&self) -> (usize, usize);
    /// One chunk per input, in order.
    fn infer(&mut self, batch: &[PolicyInput]) -> Result<Vec<Chunk>, String>;
    /// The band of states the policy's own normalisation statistics
    /// describe, if it has any: the server rejects a request whose state is
    /// far outside it (see [`crate::mapping::STATE_LIMIT`]) before it
    /// reaches the policy.
    fn state_range(&self) -> Option<StateRange> {
        None
    }
}

/// Zeros of shape `(H, D)`, optionally costing a fixed time per call plus a
/// time per item (a stand-in for a GPU policy in throughput benchmarks).
#[derive(Debug, Clone)]
pub struct ConstantPolicy {
    horizon: usize,
    dim: usize,
    /// Time of a call at batch 1.
    pub cost: Duration,
    /// Extra time per item beyond the first.
    pub cost_per_item: Duration,
}

impl ConstantPolicy {
    /// Zeros `(horizon, dim)` at no cost.
    pub fn new(horizon: usize, dim: usize) -> Self {
        Self {
            horizon,
            dim,
            cost: Duration::ZERO,
            cost_per_item: Duration::ZERO,
        }
    }

    /// Parses `constant:H,D`.
    pub fn parse(spec: &str) -> Result<Self, String> {
        let rest = spec
            .strip_prefix("constant:")
            .ok_or_else(|| format!("{spec:?}: expected constant:H,D"))?;
        let (h, d) = rest
            .split_once(',')
            .ok_or_else(|| format!("{spec:?}: expected constant:H,D"))?;
        let parse = |s: &str| {
            s.trim()
                .parse::<usize>()
                .ok()
                .filter(|&n| n > 0 && n <= 65_536)
                .ok_or_else(|| format!("{spec:?}: H and D must be integers in 1..=65536"))
        };
        Ok(Self::new(parse(h)?, parse(d)?))
    }
}

impl ServePolicy for ConstantPolicy {
    fn input_spec(&self) -> Option<InputSpec> {
        None
    }

    fn action_shape(&self) -> (usize, usize) {
        (self.horizon, self.dim)
    }

    fn infer(&mut self, batch: &[PolicyInput]) -> Result<Vec<Chunk>, String> {
        let n = batch.len() as u32;
        let cost = self.cost + self.cost_per_item * n.saturating_sub(1);
        if !cost.is_zero() {
            std::thread::sleep(cost);
        }
        Ok(batch
            .iter()
            .map(|_| Chunk {
                horizon: self.horizon,
                dim: self.dim,
                values: vec![0.0; self.horizon * self.dim],
            })
            .collect())
    }
}

/// A [`FlowPolicy`] with the benchmark's word tokenizer: builds the
/// [`ObsBatch`], draws the noise, and samples with the request's CFG weight
/// and advantage label (requests of a batch with different conditioning
/// are sampled in separate calls).
pub struct FlowServePolicy<P> {
    policy: P,
    tok: WordTokenizer,
    spec: InputSpec,
    steps: usize,
    rng: ChaCha8Rng,
}

impl<P: FlowPolicy + Send + 'static> FlowServePolicy<P> {
    /// Serves `policy`, whose inputs are `spec`, with `steps` Euler steps
    /// and noise seeded by `seed`.
    pub fn new(policy: P, tok: WordTokenizer, spec: InputSpec, steps: usize, seed: u64) -> Self {
        Self {
            policy,
            tok,
            spec,
            steps: steps.max(1),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn obs_batch(&self, items: &[&PolicyInput], labelled: bool) -> candle_core::Result<ObsBatch> {
        let dev = Device::Cpu;
        let (b, s, c) = (items.len(), self.spec.image_size, self.spec.cameras);
        let mut images = Vec::with_capacity(b * c * 3 * s * s);
        let mut state = Vec::with_capacity(b * self.spec.state_dim);
        let (mut ids, mut mask) = (Vec::new(), Vec::new());
        for it in items {
            images.extend_from_slice(&it.images);
            state.extend_from_slice(&it.state);
            let text = if labelled {
                prompt(&it.prompt, it.cond.label)
            } else {
                it.prompt.clone()
            };
            let (i, m) = self
                .tok
                .encode(&text)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            ids.extend(i);
            mask.extend(m);
        }
        let l = self.tok.max_len;
        Ok(ObsBatch {
            images: Some(Tensor::from_vec(images, (b, c, 3, s, s), &dev)?),
            image_tokens: None,
            state: Tensor::from_vec(state, (b, self.spec.state_dim), &dev)?,
            tokens: Tensor::from_vec(ids, (b, l), &dev)?,
            token_mask: Tensor::from_vec(mask, (b, l), &dev)?,
        })
    }

    fn sample_group(&mut self, items: &[&PolicyInput]) -> candle_core::Result<Vec<Vec<f32>>> {
        let (h, a) = (self.policy.action_horizon(), self.policy.action_dim());
        let c = items[0].cond;
        let cond = self.obs_batch(items, true)?;
        let uncond = if c.label.is_some() && c.cfg_weight != 1.0 {
            Some(self.obs_batch(items, false)?)
        } else {
            None
        };
        let noise = distal_nn::flow::sample_noise(&mut self.rng, items.len(), h, a, &Device::Cpu)?;
        let opts = SampleOpts {
            uncond: uncond.as_ref(),
            guidance: c.cfg_weight,
            ..SampleOpts::conditional(self.steps)
        };
        let out = self.policy.sample_actions(&cond, &noise, &opts)?;
        out.to_vec3::<f32>()
            .map(|v| v.into_iter().map(|r| r.concat()).collect())
    }
}

impl<P: FlowPolicy + Send + 'static> ServePolicy for FlowServePolicy<P> {
    fn input_spec(&self) -> Option<InputSpec> {
        Some(self.spec)
    }

    fn action_shape(&self) -> (usize, usize) {
        (self.policy.action_horizon(), self.policy.action_dim())
    }

    fn infer(&mut self, batch: &[PolicyInput]) -> Result<Vec<Chunk>, String> {
        let (h, a) = self.action_shape();
        let spec = self.spec;
        infer_by_conditioning(batch, &spec, (h, a), |items| self.sample_group(items))
    }
}

/// Samples `batch` one conditioning group at a time (requests with the same
/// CFG weight and label share a policy call; arrival order is kept within a
/// group) and puts the chunks back in request order. `sample` returns one
/// row-major `(h, a)` chunk per item of its group.
fn infer_by_conditioning(
    batch: &[PolicyInput],
    spec: &InputSpec,
    (h, a): (usize, usize),
    mut sample: impl FnMut(&[&PolicyInput]) -> candle_core::Result<Vec<Vec<f32>>>,
) -> Result<Vec<Chunk>, String> {
    let mut out: Vec<Option<Chunk>> = vec![None; batch.len()];
    let mut groups: Vec<(crate::mapping::Conditioning, Vec<usize>)> = Vec::new();
    for (i, it) in batch.iter().enumerate() {
        if it.images.len() != spec.cameras * 3 * spec.image_size.pow(2)
            || it.state.len() != spec.state_dim
        {
            return Err("input does not match the policy's spec".into());
        }
        match groups.iter_mut().find(|(c, _)| *c == it.cond) {
            Some((_, v)) => v.push(i),
            None => groups.push((it.cond, vec![i])),
        }
    }
    for (_, idx) in groups {
        let items: Vec<&PolicyInput> = idx.iter().map(|&i| &batch[i]).collect();
        let chunks = sample(&items).map_err(|e| format!("policy: {e}"))?;
        for (&i, values) in idx.iter().zip(chunks) {
            out[i] = Some(Chunk {
                horizon: h,
                dim: a,
                values,
            });
        }
    }
    out.into_iter()
        .map(|c| c.ok_or_else(|| "policy returned too few chunks".to_string()))
        .collect()
}

/// pi0.5 behind the server: the request's cameras fill the checkpoint's
/// first image slots in order (the rest are masked out), the state is
/// normalised with the checkpoint's statistics for the discrete-state
/// prompt, the prompt goes through the PaliGemma tokenizer with the
/// request's advantage label, CFG runs both branches as one batch, and the
/// chunk is cut to the real action dimension and unnormalised.
pub struct Pi05ServePolicy {
    model: Pi05,
    prompts: PromptBuilder,
    norm: Normalizer,
    spec: InputSpec,
    steps: usize,
    rng: ChaCha8Rng,
}

impl Pi05ServePolicy {
    /// Serves `model` with `cameras` of its image slots fed (non-square
    /// images padded as `padding` says: the rule of the checkpoint's stack,
    /// [`distal_nn::pi05::Naming::image_padding`]), `steps` Euler steps and
    /// noise seeded by `seed`. The state width is the checkpoint's state
    /// statistics' (an error without them).
    pub fn new(
        model: Pi05,
        prompts: PromptBuilder,
        norm: Normalizer,
        cameras: usize,
        padding: Padding,
        steps: usize,
        seed: u64,
    ) -> Result<Self, String> {
        let cfg = model.config();
        let slots = cfg.image_keys.len();
        if cameras == 0 || cameras > slots {
            return Err(format!(
                "{cameras} cameras requested; the checkpoint has {slots} image slots ({:?})",
                cfg.image_keys
            ));
        }
        let Some(state) = &norm.state else {
            return Err(format!(
                "{}: no observation.state statistics, so the state width the server expects is unknown",
                norm.source.display()
            ));
        };
        let spec = InputSpec {
            cameras,
            image_size: cfg.vision.image_size,
            padding,
            state_dim: state.a.len(),
        };
        Ok(Self {
            model,
            prompts,
            norm,
            spec,
            steps: steps.max(1),
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    fn obs(&self, items: &[&PolicyInput], labelled: bool) -> candle_core::Result<Pi05Obs> {
        let dev = self.model.device().clone();
        let slots = self.model.config().image_keys.len();
        let (b, s, c) = (items.len(), self.spec.image_size, self.spec.cameras);
        let per = 3 * s * s;
        let mut images = vec![distal_nn::image::ABSENT; b * slots * per];
        let mut masks = vec![0u8; b * slots];
        let mut rows = Vec::with_capacity(b);
        for (i, it) in items.iter().enumerate() {
            let at = i * slots * per;
            images[at..at + c * per].copy_from_slice(&it.images);
            masks[i * slots..i * slots + c].fill(1);
            let state = self.norm.normalize_state(&it.state);
            let adv = if labelled {
                it.cond.label.map(|l| l == AdvantageLabel::Positive)
            } else {
                None
            };
            rows.push(
                self.prompts
                    .build(&it.prompt, Some(&state), adv)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))?,
            );
        }
        let (tokens, token_mask) = distal_nn::hf_tokenizer::to_tensors(&rows, &dev)?;
        Ok(Pi05Obs {
            images: Tensor::from_vec(images, (b, slots, 3, s, s), &dev)?
                .to_dtype(self.model.dtype())?,
            image_masks: Tensor::from_vec(masks, (b, slots), &dev)?,
            tokens,
            token_mask,
        })
    }

    fn sample_group(&mut self, items: &[&PolicyInput]) -> candle_core::Result<Vec<Vec<f32>>> {
        let cfg = self.model.config().clone();
        let c = items[0].cond;
        let cond = self.obs(items, true)?;
        let uncond = if c.label.is_some() && c.cfg_weight != 1.0 {
            Some(self.obs(items, false)?)
        } else {
            None
        };
        let noise = distal_nn::flow::sample_noise(
            &mut self.rng,
            items.len(),
            cfg.chunk_size,
            cfg.max_action_dim,
            self.model.device(),
        )?;
        let opts = SampleOpts {
            uncond: uncond.as_ref(),
            guidance: c.cfg_weight,
            ..SampleOpts::conditional(self.steps)
        };
        let out = self.model.sample_actions(&cond, &noise, &opts)?;
        let out = out.narrow(2, 0, cfg.action_dim)?.to_vec3::<f32>()?;
        Ok(out
            .into_iter()
            .map(|rows| {
                let mut flat = rows.concat();
                self.norm.unnormalize_actions(&mut flat, cfg.action_dim);
                flat
            })
            .collect())
    }
}

impl ServePolicy for Pi05ServePolicy {
    fn input_spec(&self) -> Option<InputSpec> {
        Some(self.spec)
    }

    fn action_shape(&self) -> (usize, usize) {
        let cfg = self.model.config();
        (cfg.chunk_size, cfg.action_dim)
    }

    fn infer(&mut self, batch: &[PolicyInput]) -> Result<Vec<Chunk>, String> {
        let shape = self.action_shape();
        let spec = self.spec;
        infer_by_conditioning(batch, &spec, shape, |items| self.sample_group(items))
    }

    /// The checkpoint's `observation.state` statistics: q01..q99 (or the
    /// mode's pair), or mean ± std.
    fn state_range(&self) -> Option<StateRange> {
        use distal_nn::pi05::normalize::NormMode;
        let n = self.norm.state.as_ref()?;
        let (lo, hi, what) = match n.mode {
            NormMode::Identity => return None,
            NormMode::MeanStd => (
                n.a.iter().zip(&n.b).map(|(m, s)| m - s).collect(),
                n.a.iter().zip(&n.b).map(|(m, s)| m + s).collect(),
                "mean ± std",
            ),
            NormMode::MinMax => (n.a.clone(), n.b.clone(), "min..max"),
            NormMode::Quantiles => (n.a.clone(), n.b.clone(), "q01..q99"),
            NormMode::Quantile10 => (n.a.clone(), n.b.clone(), "q10..q90"),
        };
        Some(StateRange {
            source: format!("{what} of {}", self.norm.source.display()),
            lo,
            hi,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_spec_parses() {
        let p = ConstantPolicy::parse("constant:10,7").unwrap();
        assert_eq!(p.action_shape(), (10, 7));
        for bad in ["constant:10", "constant:0,7", "constant:a,7", "zeros:1,1"] {
            assert!(ConstantPolicy::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn constant_cost_grows_less_than_linearly() {
        let mut p = ConstantPolicy::new(2, 3);
        p.cost = Duration::from_millis(5);
        p.cost_per_item = Duration::from_millis(1);
        let one = PolicyInput {
            images: vec![],
            state: vec![],
            prompt: String::new(),
            cond: Default::default(),
        };
        let t = std::time::Instant::now();
        let out = p.infer(&vec![one; 4]).unwrap();
        let el = t.elapsed();
        assert_eq!(out.len(), 4);
        assert!(out.iter().all(|c| c.values == vec![0.0; 6]));
        assert!(el >= Duration::from_millis(8), "{el:?}");
    }
}
