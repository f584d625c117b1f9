//! The benchmark tier's flow-matching policy: pi0.5's architecture at small
//! size ("mini pi0.5").
//!
//! * **Prefix:** a SigLIP-style tower embeds each camera into patch tokens,
//!   a linear projector maps them to the prefix width; the prompt's word
//!   tokens (scaled by √width, as pi0.5) and one state token follow. The
//!   prefix attends to itself bidirectionally through pre-norm blocks.
//! * **Action expert:** `action_horizon` action tokens (`action_in_proj`).
//!   In every layer each stream applies its own norms, projections and MLP,
//!   and one attention runs over the concatenated tokens: prefix queries see
//!   the prefix only, action queries see the prefix and every action token
//!   (the prefix never sees the actions). The flow time conditions every
//!   expert norm through adaRMS (scale, shift, gate).
//! * **Flow matching:** `t ~ Beta(1.5, 1)·0.999 + 0.001`,
//!   `x_t = t·noise + (1 − t)·a`, target `noise − a`, MSE. Sampling integrates
//!   10 Euler steps from t = 1 to 0, reusing the prefix keys and values.
//! * **Advantage conditioning and CFG:** the prompt ends with "Advantage:
//!   positive/negative" or nothing (see [`crate::tokenizer::prompt`]); at
//!   inference `v = v_u + w·(v_c − v_u)` at every Euler step, both branches
//!   at the same `x` and batched together.
//!
//! The state enters as a token through a linear layer (openpi's `pi05_libero`
//! drops the state; LeRobot writes it into the prompt as discretised text);
//! that is the one deliberate difference from pi0.5, made because the
//! benchmark's word tokenizer has no number tokens.
//!
//! [`MiniPi05`] implements [`FlowPolicy`] (sampling through the shared
//! [`crate::flow`] sampler) and [`Encoder`] (the detectors' pre-LM
//! features); it reads the crate's [`ObsBatch`].

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, Init, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::cnn::{CnnConfig, KeypointCnn};
use crate::flow::{RepeatRows, SampleOpts, sample_cached};
use crate::nn::{
    Activation, AdaRmsNorm, AttnProj, LayerKv, LayerNorm, Linear, Mlp, attention, expand_rows,
    key_mask, seeded_var_builder, sequence_validity, sincos_embedding,
};
use crate::obs::ObsBatch;
use crate::traits::{Encoder, FlowPolicy};
use crate::vit::{Vit, VitConfig};

/// Which image encoder the policy uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    /// The SigLIP-style ViT (the real tier's architecture, and the
    /// benchmark tier's default).
    #[default]
    Vit,
    /// The keypoint CNN (see [`crate::cnn`]).
    Cnn,
}

/// Sizes of the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PolicyConfig {
    /// Which image encoder.
    pub encoder: EncoderKind,
    /// The ViT (used when `encoder` is `vit`; shared by all cameras).
    pub vision: VitConfig,
    /// The keypoint CNN (used when `encoder` is `cnn`).
    pub cnn: CnnConfig,
    /// Cameras per observation.
    pub cameras: usize,
    /// Prefix width.
    pub width: usize,
    /// Action-expert width.
    pub expert_width: usize,
    /// Layers (the prefix and the expert have the same number).
    pub layers: usize,
    /// Attention heads (shared by both streams).
    pub heads: usize,
    /// Width of one head (shared by both streams).
    pub head_dim: usize,
    /// Prefix MLP width.
    pub mlp: usize,
    /// Expert MLP width.
    pub expert_mlp: usize,
    /// Word vocabulary size.
    pub vocab_size: usize,
    /// Prompt length in tokens.
    pub max_prompt_len: usize,
    /// Proprioceptive state dimension.
    pub state_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Actions per chunk.
    pub action_horizon: usize,
    /// Norm epsilon.
    pub eps: f64,
    /// Weight of the backbone's auxiliary action loss (see [`MiniPi05::loss`]).
    pub aux_weight: f64,
    /// MLP activation of both streams.
    pub hidden_act: Activation,
    /// Width of the perception targets (0: no perception head). See
    /// [`MiniPi05::loss_with_perception`].
    pub perception_dim: usize,
    /// Weight of the perception loss.
    pub perception_weight: f64,
}

impl Default for PolicyConfig {
    /// The benchmark tier: three 64×64 cameras, width 64, 2 layers, H = 8.
    fn default() -> Self {
        Self {
            encoder: EncoderKind::Vit,
            vision: VitConfig::default(),
            cnn: CnnConfig::default(),
            cameras: 3,
            width: 64,
            expert_width: 64,
            layers: 2,
            heads: 4,
            head_dim: 16,
            mlp: 128,
            expert_mlp: 128,
            vocab_size: 64,
            max_prompt_len: 16,
            state_dim: 8,
            action_dim: 8,
            action_horizon: 8,
            eps: 1e-6,
            aux_weight: 0.5,
            hidden_act: Activation::QuickGelu,
            perception_dim: 0,
            perception_weight: 1.0,
        }
    }
}

impl PolicyConfig {
    /// Image tokens per camera.
    pub fn tokens_per_camera(&self) -> usize {
        match self.encoder {
            EncoderKind::Vit => self.vision.num_patches(),
            EncoderKind::Cnn => self.cnn.keypoints,
        }
    }

    /// Width of the encoder's image tokens.
    pub fn vision_width(&self) -> usize {
        match self.encoder {
            EncoderKind::Vit => self.vision.hidden_size,
            EncoderKind::Cnn => self.cnn.token_width,
        }
    }

    /// Input image side.
    pub fn image_size(&self) -> usize {
        match self.encoder {
            EncoderKind::Vit => self.vision.image_size,
            EncoderKind::Cnn => self.cnn.image_size,
        }
    }

    /// Dimension of the encoder features (the detectors' "pre-LM" features):
    /// the ViT's pooled width, or the CNN's flattened keypoints of all cameras.
    pub fn feature_dim(&self) -> usize {
        match self.encoder {
            EncoderKind::Vit => self.vision.hidden_size,
            EncoderKind::Cnn => self.cameras * self.cnn.keypoints * 2,
        }
    }

    /// Prefix tokens: image tokens, prompt, state.
    pub fn prefix_len(&self) -> usize {
        self.cameras * self.tokens_per_camera() + self.max_prompt_len + 1
    }
}

/// Parameter name prefixes of the backbone (vision tower, projector and
/// prefix stream), frozen when fine-tuning the action expert only.
pub const BACKBONE_PREFIXES: [&str; 4] = ["vision.", "projector.", "prefix.", "perception_head."];

/// Per-layer keys and values of the prefix, computed once per observation
/// and reused by every Euler step.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    kv: LayerKv,
    /// The action queries' additive key mask over [prefix, action] keys
    /// `(B, 1, 1, T + H)`, the same at every Euler step.
    expert_mask: Tensor,
    /// Final prefix hidden states `(B, T, width)` after the final norm.
    pub hidden: Tensor,
    valid: Tensor,
}

impl PrefixCache {
    /// The final prefix hidden states mean-pooled over the valid prefix
    /// tokens, `(B, width)` (the "post-LM" features).
    pub fn pooled(&self) -> Result<Tensor> {
        let v = self.valid.unsqueeze(D::Minus1)?;
        let sum = self.hidden.broadcast_mul(&v)?.sum(1)?;
        sum.broadcast_div(&v.sum(1)?)
    }

    /// The same cache cut from the autograd graph: training the action
    /// expert with a frozen backbone sends no gradient into the prefix.
    pub fn detach(&self) -> Self {
        Self {
            kv: self.kv.detach(),
            expert_mask: self.expert_mask.clone(),
            hidden: self.hidden.detach(),
            valid: self.valid.clone(),
        }
    }

    /// The cache of the observations `idx` (u32 row indices).
    pub fn select(&self, idx: &Tensor) -> Result<Self> {
        Ok(Self {
            kv: self.kv.select(idx)?,
            expert_mask: self.expert_mask.index_select(idx, 0)?,
            hidden: self.hidden.index_select(idx, 0)?,
            valid: self.valid.index_select(idx, 0)?,
        })
    }

    /// Observations in the cache (its batch).
    pub fn rows(&self) -> Result<usize> {
        self.valid.dim(0)
    }

    /// A zero-filled table of `rows` observations shaped like this cache's
    /// expert-only view ([`PrefixCache::expert_only`]), to fill with
    /// [`PrefixCache::set_rows`]: building a large table chunk by chunk
    /// holds the table and one chunk, not every chunk and their
    /// concatenation.
    pub fn alloc_rows(&self, rows: usize) -> Result<Self> {
        let z = |t: &Tensor| crate::nn::zeros_with_batch(t, rows);
        let mut hidden = self.hidden.dims().to_vec();
        hidden[0] = rows;
        hidden[1] = 0;
        Ok(Self {
            kv: self.kv.alloc_rows(rows)?,
            expert_mask: z(&self.expert_mask)?,
            hidden: Tensor::zeros(hidden, self.hidden.dtype(), self.hidden.device())?,
            valid: z(&self.valid)?,
        })
    }

    /// Copies `src`'s observations (keys, values, masks) into rows
    /// `offset..` of this table (from [`PrefixCache::alloc_rows`]), in
    /// place.
    pub fn set_rows(&self, offset: usize, src: &PrefixCache) -> Result<()> {
        self.kv.set_rows(offset, &src.kv)?;
        self.expert_mask
            .slice_set(&src.expert_mask.contiguous()?, 0, offset)?;
        self.valid.slice_set(&src.valid.contiguous()?, 0, offset)?;
        Ok(())
    }

    /// What the action expert reads of the cache (the keys, values and
    /// masks), without the final prefix hidden states: `hidden` becomes
    /// `(B, 0, width)`, so [`PrefixCache::pooled`] of the result is
    /// meaningless. For caches held for many frames (expert-only training).
    pub fn expert_only(&self) -> Result<Self> {
        Ok(Self {
            hidden: self.hidden.narrow(1, 0, 0)?.contiguous()?,
            ..self.detach()
        })
    }

    /// The cache with its batch cut into `parts` equal blocks and each block
    /// repeated `times` times in place: for `parts = 2` (a guided cache,
    /// conditional rows then unconditional ones) the rows become
    /// `[c; c; …; u; u; …]`, so row `s·B + b` of each half is observation
    /// `b` (sample-major, as [`SampleOpts::times`] lays out noise).
    pub fn repeat(&self, parts: usize, times: usize) -> Result<Self> {
        let rep = |t: &Tensor| crate::nn::repeat_blocks(t, parts, times);
        Ok(Self {
            kv: self.kv.repeat_blocks(parts, times)?,
            expert_mask: rep(&self.expert_mask)?,
            hidden: rep(&self.hidden)?,
            valid: rep(&self.valid)?,
        })
    }
}

struct PrefixLayer {
    input_layernorm: LayerNorm,
    self_attn: AttnProj,
    post_attention_layernorm: LayerNorm,
    mlp: Mlp,
}

struct ExpertLayer {
    input_layernorm: AdaRmsNorm,
    self_attn: AttnProj,
    post_attention_layernorm: AdaRmsNorm,
    mlp: Mlp,
}

enum Vision {
    Vit(Vit),
    Cnn(KeypointCnn),
}

/// The policy.
pub struct MiniPi05 {
    cfg: PolicyConfig,
    vision: Vision,
    projector: Linear,
    embed_tokens: Embedding,
    state_proj: Linear,
    prefix_pos: Tensor,
    prefix_layers: Vec<PrefixLayer>,
    prefix_norm: LayerNorm,
    expert_pos: Tensor,
    expert_layers: Vec<ExpertLayer>,
    expert_norm: AdaRmsNorm,
    action_in_proj: Linear,
    action_out_proj: Linear,
    time_mlp_in: Linear,
    time_mlp_out: Linear,
    aux_head: Linear,
    perception_head: Option<Linear>,
    perception_proj: Option<Linear>,
}

impl MiniPi05 {
    /// A policy with fresh parameters in `varmap`, initialised from `seed`
    /// (each parameter from its own stream keyed by its name, so the
    /// initialisation does not depend on construction order). Parameters
    /// already in `varmap` are reused as they are.
    pub fn new(varmap: &VarMap, cfg: &PolicyConfig, seed: u64, device: &Device) -> Result<Self> {
        let vb = seeded_var_builder(varmap, seed, DType::F32, device);
        Self::from_vb(&vb, cfg)
    }

    /// A policy reading (or creating) its parameters through `vb`.
    pub fn from_vb(vb: &VarBuilder, cfg: &PolicyConfig) -> Result<Self> {
        let inner = cfg.heads * cfg.head_dim;
        if inner == 0 || cfg.layers == 0 {
            candle_core::bail!("policy config: heads, head_dim and layers must be positive");
        }
        let vision = match cfg.encoder {
            EncoderKind::Vit => Vision::Vit(Vit::new(&vb.pp("vision"), &cfg.vision)?),
            EncoderKind::Cnn => Vision::Cnn(KeypointCnn::new(&vb.pp("vision"), &cfg.cnn)?),
        };
        let projector = Linear::new(&vb.pp("projector"), cfg.vision_width(), cfg.width, true)?;
        let pre = vb.pp("prefix");
        let embed = pre.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, cfg.width),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 1.0 / (cfg.width as f64).sqrt(),
            },
        )?;
        let embed_tokens = Embedding::new(embed, cfg.width);
        let state_proj = Linear::new(&pre.pp("state_proj"), cfg.state_dim, cfg.width, true)?;
        let prefix_pos = pre.pp("position_embedding").get_with_hints(
            (cfg.prefix_len(), cfg.width),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let mut prefix_layers = Vec::new();
        let mut expert_layers = Vec::new();
        let ex = vb.pp("expert");
        // The expert is conditioned on the time embedding of its own width.
        let cond = cfg.expert_width;
        for i in 0..cfg.layers {
            let p = pre.pp("layers").pp(i.to_string());
            prefix_layers.push(PrefixLayer {
                input_layernorm: LayerNorm::new(&p.pp("input_layernorm"), cfg.width, cfg.eps)?,
                self_attn: AttnProj::new(
                    &p.pp("self_attn"),
                    cfg.width,
                    cfg.heads,
                    cfg.head_dim,
                    false,
                    "o_proj",
                )?,
                post_attention_layernorm: LayerNorm::new(
                    &p.pp("post_attention_layernorm"),
                    cfg.width,
                    cfg.eps,
                )?,
                mlp: Mlp::new(&p.pp("mlp"), cfg.width, cfg.mlp, cfg.hidden_act)?,
            });
            let e = ex.pp("layers").pp(i.to_string());
            expert_layers.push(ExpertLayer {
                input_layernorm: AdaRmsNorm::new(
                    &e.pp("input_layernorm"),
                    cfg.expert_width,
                    cond,
                    cfg.eps,
                )?,
                self_attn: AttnProj::new(
                    &e.pp("self_attn"),
                    cfg.expert_width,
                    cfg.heads,
                    cfg.head_dim,
                    false,
                    "o_proj",
                )?,
                post_attention_layernorm: AdaRmsNorm::new(
                    &e.pp("post_attention_layernorm"),
                    cfg.expert_width,
                    cond,
                    cfg.eps,
                )?,
                mlp: Mlp::new(
                    &e.pp("mlp"),
                    cfg.expert_width,
                    cfg.expert_mlp,
                    cfg.hidden_act,
                )?,
            });
        }
        let prefix_norm = LayerNorm::new(&pre.pp("norm"), cfg.width, cfg.eps)?;
        let expert_pos = ex.pp("position_embedding").get_with_hints(
            (cfg.action_horizon, cfg.expert_width),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let expert_norm = AdaRmsNorm::new(&ex.pp("norm"), cfg.expert_width, cond, cfg.eps)?;
        Ok(Self {
            cfg: cfg.clone(),
            vision,
            projector,
            embed_tokens,
            state_proj,
            prefix_pos,
            prefix_layers,
            prefix_norm,
            expert_pos,
            expert_layers,
            expert_norm,
            action_in_proj: Linear::new(
                &vb.pp("action_in_proj"),
                cfg.action_dim,
                cfg.expert_width,
                true,
            )?,
            action_out_proj: Linear::new(
                &vb.pp("action_out_proj"),
                cfg.expert_width,
                cfg.action_dim,
                true,
            )?,
            time_mlp_in: Linear::new(
                &vb.pp("time_mlp_in"),
                cfg.expert_width,
                cfg.expert_width,
                true,
            )?,
            time_mlp_out: Linear::new(
                &vb.pp("time_mlp_out"),
                cfg.expert_width,
                cfg.expert_width,
                true,
            )?,
            aux_head: Linear::new(
                &pre.pp("action_head"),
                cfg.width,
                cfg.action_horizon * cfg.action_dim,
                true,
            )?,
            perception_head: (cfg.perception_dim > 0)
                .then(|| {
                    Linear::new(
                        &vb.pp("perception_head"),
                        cfg.tokens_per_camera() * cfg.vision_width(),
                        cfg.perception_dim,
                        true,
                    )
                })
                .transpose()?,
            perception_proj: (cfg.perception_dim > 0)
                .then(|| {
                    Linear::new(
                        &pre.pp("perception_proj"),
                        cfg.perception_dim,
                        cfg.width,
                        true,
                    )
                })
                .transpose()?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// Image tokens of every camera: images `(B, cameras, 3, H, W)` →
    /// `(B, cameras·tokens per camera, vision width)`.
    pub fn image_tokens(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, ch, h, w) = images.dims5()?;
        if c != self.cfg.cameras {
            candle_core::bail!("policy expects {} cameras, got {c}", self.cfg.cameras);
        }
        let flat = images.reshape((b * c, ch, h, w))?;
        let tokens = match &self.vision {
            Vision::Vit(v) => v.forward(&flat)?,
            Vision::Cnn(cnn) => cnn.tokens(&flat)?,
        };
        let (_, p, d) = tokens.dims3()?;
        tokens.reshape((b, c * p, d))
    }

    /// The detectors' "pre-LM" encoder features `(B, feature_dim)`: the
    /// ViT's tokens mean-pooled over all patches of all cameras (the paper's
    /// SigLIP features), or the CNN's keypoints of all cameras, flattened.
    pub fn encoder_features(&self, images: &Tensor) -> Result<Tensor> {
        match &self.vision {
            Vision::Vit(_) => self.image_tokens(images)?.mean(1),
            Vision::Cnn(cnn) => {
                let (b, c, ch, h, w) = images.dims5()?;
                let kp = cnn.keypoints(&images.reshape((b * c, ch, h, w))?)?;
                kp.reshape((b, c * self.cfg.cnn.keypoints * 2))
            }
        }
    }

    /// The "post-LM" features: prefix outputs mean-pooled over the valid
    /// prefix tokens, `(B, width)`.
    pub fn post_lm_features(&self, obs: &ObsBatch) -> Result<Tensor> {
        self.prefix(obs)?.pooled()
    }

    /// Runs the prefix stream once: its per-layer keys and values and its
    /// final hidden states.
    pub fn prefix(&self, obs: &ObsBatch) -> Result<PrefixCache> {
        let img = self.obs_image_tokens(obs)?;
        self.prefix_with_tokens(obs, &img)
    }

    /// The batch's image tokens: given, or computed from its images.
    fn obs_image_tokens(&self, obs: &ObsBatch) -> Result<Tensor> {
        match (&obs.image_tokens, &obs.images) {
            (Some(t), _) => Ok(t.clone()),
            (None, Some(images)) => self.image_tokens(images),
            (None, None) => candle_core::bail!("an observation batch needs images or image tokens"),
        }
    }

    /// The perception head's reading (a linear map of the flattened tokens)
    /// of the first camera's image tokens `(B, perception_dim)`, or `None`
    /// without a head.
    pub fn perceive(&self, image_tokens: &Tensor) -> Result<Option<Tensor>> {
        let Some(head) = &self.perception_head else {
            return Ok(None);
        };
        let b = image_tokens.dim(0)?;
        let n = self.cfg.tokens_per_camera();
        let first = image_tokens
            .narrow(1, 0, n)?
            .contiguous()?
            .reshape((b, n * self.cfg.vision_width()))?;
        Ok(Some(head.forward(&first)?))
    }

    /// The perception loss alone, from single-camera images `(B, 3, H, W)`
    /// of the first camera and their targets `(B, perception_dim)`: the
    /// objective of the tower's perception pretraining.
    pub fn perception_loss(&self, images: &Tensor, targets: &Tensor) -> Result<Tensor> {
        let tokens = match &self.vision {
            Vision::Vit(v) => v.forward(images)?,
            Vision::Cnn(cnn) => cnn.tokens(images)?,
        };
        let Some(pred) = self.perceive(&tokens)? else {
            candle_core::bail!("perception pretraining needs a policy with a perception head");
        };
        (pred - targets)?.sqr()?.mean_all()
    }

    fn prefix_with_tokens(&self, obs: &ObsBatch, img_tokens: &Tensor) -> Result<PrefixCache> {
        let b = img_tokens.dim(0)?;
        let dev = img_tokens.device().clone();
        let img = self.projector.forward(img_tokens)?;
        let lang = (self.embed_tokens.forward(&obs.tokens)? * (self.cfg.width as f64).sqrt())?;
        let mut state = self.state_proj.forward(&obs.state)?;
        // The tower's own reading of the scene layout joins the state token.
        if let (Some(p), Some(proj)) = (self.perceive(img_tokens)?, &self.perception_proj) {
            state = (state + proj.forward(&p)?)?;
        }
        let state = state.unsqueeze(1)?;
        let x = Tensor::cat(&[&img, &lang, &state], 1)?;
        let t = x.dim(1)?;
        if t != self.cfg.prefix_len() {
            candle_core::bail!(
                "prefix has {t} tokens, the policy was built for {}",
                self.cfg.prefix_len()
            );
        }
        let mut x = (x + expand_rows(&self.prefix_pos, b)?.reshape((b, t, self.cfg.width))?)?;
        let n_img = img.dim(1)?;
        let valid = sequence_validity(b, n_img, &obs.token_mask, &dev)?;
        let mask = key_mask(&valid)?;
        let mut kv = Vec::with_capacity(self.prefix_layers.len());
        for layer in &self.prefix_layers {
            let (q, k, v) = layer.self_attn.qkv(&layer.input_layernorm.forward(&x)?)?;
            let a = attention(&q, &k, &v, Some(&mask))?;
            x = (x + layer.self_attn.out(&a)?)?;
            x = (&x
                + layer
                    .mlp
                    .forward(&layer.post_attention_layernorm.forward(&x)?)?)?;
            kv.push((k, v));
        }
        let hidden = self.prefix_norm.forward(&x)?;
        let expert_valid = Tensor::ones((b, self.cfg.action_horizon), DType::F32, &dev)?;
        let expert_mask = key_mask(&Tensor::cat(&[&valid, &expert_valid], 1)?)?;
        Ok(PrefixCache {
            kv: LayerKv::new(kv),
            expert_mask,
            hidden,
            valid,
        })
    }

    /// Time conditioning vector `(B, expert width)` for flow times `t` (B,).
    fn time_cond(&self, t: &Tensor) -> Result<Tensor> {
        let e = sincos_embedding(t, self.cfg.expert_width, 4e-3, 4.0)?;
        let e = candle_nn::ops::silu(&self.time_mlp_in.forward(&e)?)?;
        candle_nn::ops::silu(&self.time_mlp_out.forward(&e)?)
    }

    /// The velocity field `v(x_t, t | prefix)`: `x_t` (B, H, A), `t` (B,).
    pub fn velocity(&self, cache: &PrefixCache, x_t: &Tensor, t: &Tensor) -> Result<Tensor> {
        let (b, h, _) = x_t.dims3()?;
        let cond = self.time_cond(t)?;
        let pos = expand_rows(&self.expert_pos, b)?.reshape((b, h, self.cfg.expert_width))?;
        let mut x = (self.action_in_proj.forward(x_t)? + pos)?;
        // Action queries see every prefix key (masked by validity) and every
        // action key.
        let (pb, pt) = cache.valid.dims2()?;
        if pb != b {
            candle_core::bail!("prefix batch {pb} differs from the action batch {b}");
        }
        if cache.expert_mask.dim(3)? != pt + h {
            candle_core::bail!(
                "the prefix cache was built for chunks of {}, not {h}",
                cache.expert_mask.dim(3)? - pt
            );
        }
        let mask = &cache.expert_mask;
        for (layer, (pk, pv)) in self.expert_layers.iter().zip(cache.kv.layers()) {
            let (xn, gate) = layer.input_layernorm.forward(&x, &cond)?;
            let (q, k, v) = layer.self_attn.qkv(&xn)?;
            let k = Tensor::cat(&[pk, &k], 2)?;
            let v = Tensor::cat(&[pv, &v], 2)?;
            let a = layer.self_attn.out(&attention(&q, &k, &v, Some(mask))?)?;
            x = (x + a.broadcast_mul(&gate)?)?;
            let (xn, gate) = layer.post_attention_layernorm.forward(&x, &cond)?;
            x = (&x + layer.mlp.forward(&xn)?.broadcast_mul(&gate)?)?;
        }
        let (xn, _) = self.expert_norm.forward(&x, &cond)?;
        self.action_out_proj.forward(&xn)
    }

    /// The training loss for actions `(B, H, A)` with given noise and times
    /// (draw them with [`crate::flow::flow_inputs`]): the flow-matching MSE plus
    /// `aux_weight` times an auxiliary MSE of a linear head on the pooled
    /// prefix output that regresses the chunk.
    ///
    /// Why the auxiliary term: as in pi0, the action expert reads the prefix's
    /// per-layer keys and values, so the last prefix layer's output (its
    /// attention output, MLP and the final norm) never reaches the flow loss
    /// and would stay at its random initialisation. pi0.5 trains the backbone
    /// with an action-token objective of its own; this head is the benchmark
    /// tier's stand-in, and it makes the "post-LM" features trained ones.
    pub fn loss(
        &self,
        obs: &ObsBatch,
        actions: &Tensor,
        noise: &Tensor,
        t: &Tensor,
    ) -> Result<Tensor> {
        self.loss_with_perception(obs, actions, noise, t, None)
    }

    /// [`MiniPi05::loss`] plus, with `targets` `(B, perception_dim)`,
    /// `perception_weight` times the MSE of the perception head (a linear
    /// read-out of the first camera's image tokens) against them.
    ///
    /// Why: pi0.5's SigLIP arrives pretrained and already localises objects;
    /// a tower trained from scratch on a few thousand benchmark frames does
    /// not learn to within the CPU budget (behaviour cloning then ignores the
    /// image). Supervising the tower with the simulator's ground-truth scene
    /// layout stands in for that pretraining. The head reads the tower's
    /// tokens, and its reading (never the targets) joins the state token
    /// through `prefix.perception_proj`: at inference the policy sees pixels,
    /// state and prompt only.
    pub fn loss_with_perception(
        &self,
        obs: &ObsBatch,
        actions: &Tensor,
        noise: &Tensor,
        t: &Tensor,
        targets: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.loss_flow_samples(obs, actions, noise, t, targets, 1)
    }

    /// [`MiniPi05::loss_with_perception`] with `times` flow samples per
    /// observation: `noise` `(times·B, H, A)` and `t` `(times·B,)` are
    /// sample-major (row `s·B + b` belongs to observation `b`). The prefix
    /// runs once per observation and its cache serves every sample, so the
    /// flow term averages `times` draws of (noise, t) for little more than
    /// the cost of one; `times = 1` is `loss_with_perception` exactly.
    pub fn loss_flow_samples(
        &self,
        obs: &ObsBatch,
        actions: &Tensor,
        noise: &Tensor,
        t: &Tensor,
        targets: Option<&Tensor>,
        times: usize,
    ) -> Result<Tensor> {
        let img = self.obs_image_tokens(obs)?;
        let cache = self.prefix_with_tokens(obs, &img)?;
        let mut flow = if times > 1 {
            let reps = Tensor::cat(&vec![actions; times], 0)?;
            self.loss_with_cache(&cache.repeat(1, times)?, &reps, noise, t)?
        } else {
            self.loss_with_cache(&cache, actions, noise, t)?
        };
        if let Some(targets) = targets {
            let Some(pred) = self.perceive(&img)? else {
                candle_core::bail!(
                    "perception targets given to a policy without a perception head"
                );
            };
            let p = (pred - targets)?.sqr()?.mean_all()?;
            flow = (flow + (p * self.cfg.perception_weight)?)?;
        }
        if self.cfg.aux_weight == 0.0 {
            return Ok(flow);
        }
        let pred = self
            .aux_head
            .forward(&cache.pooled()?)?
            .reshape(actions.shape())?;
        let aux = (pred - actions)?.sqr()?.mean_all()?;
        flow + (aux * self.cfg.aux_weight)?
    }

    /// The auxiliary head's chunk regression `(B, H, A)` (a diagnostic of
    /// what the backbone has learnt).
    pub fn regress(&self, obs: &ObsBatch) -> Result<Tensor> {
        let pooled = self.prefix(obs)?.pooled()?;
        let b = pooled.dim(0)?;
        self.aux_head
            .forward(&pooled)?
            .reshape((b, self.cfg.action_horizon, self.cfg.action_dim))
    }

    /// The flow-matching loss alone, from a prefix already computed (e.g.
    /// detached, when the backbone is frozen and only the expert trains).
    pub fn loss_with_cache(
        &self,
        cache: &PrefixCache,
        actions: &Tensor,
        noise: &Tensor,
        t: &Tensor,
    ) -> Result<Tensor> {
        let tb = t.unsqueeze(1)?.unsqueeze(2)?;
        let x_t = (noise.broadcast_mul(&tb)? + actions.broadcast_mul(&(1.0 - &tb)?)?)?;
        let target = (noise - actions)?;
        let v = self.velocity(cache, &x_t, t)?;
        (v - target)?.sqr()?.mean_all()
    }

    /// Samples action chunks `(times·B, H, A)` from `noise` as `opts`
    /// describes (see [`SampleOpts`]), with the prefix computed once per
    /// observation. The unconditional batch's images are not read: both
    /// branches see `cond`'s.
    pub fn sample(&self, cond: &ObsBatch, noise: &Tensor, opts: &SampleOpts) -> Result<Tensor> {
        let cache = match opts.guided_uncond() {
            Some(u) => {
                // Both branches see the same images: the tower runs once and
                // its tokens serve the conditional and unconditional rows.
                let img = self.obs_image_tokens(cond)?;
                let both = ObsBatch {
                    images: None,
                    image_tokens: None,
                    state: Tensor::cat(&[&cond.state, &u.state], 0)?,
                    tokens: Tensor::cat(&[&cond.tokens, &u.tokens], 0)?,
                    token_mask: Tensor::cat(&[&cond.token_mask, &u.token_mask], 0)?,
                };
                self.prefix_with_tokens(&both, &Tensor::cat(&[&img, &img], 0)?)?
            }
            None => self.prefix(cond)?,
        };
        sample_cached(cache, noise, opts, |c, x, t| self.velocity(c, x, t))
    }
}

impl RepeatRows for PrefixCache {
    fn repeat_rows(&self, parts: usize, times: usize) -> Result<Self> {
        self.repeat(parts, times)
    }
}

impl FlowPolicy for MiniPi05 {
    fn action_horizon(&self) -> usize {
        self.cfg.action_horizon
    }

    fn action_dim(&self) -> usize {
        self.cfg.action_dim
    }

    fn sample_actions(&self, cond: &ObsBatch, noise: &Tensor, opts: &SampleOpts) -> Result<Tensor> {
        self.sample(cond, noise, opts)
    }
}

impl Encoder for MiniPi05 {
    fn feature_dim(&self) -> usize {
        self.cfg.feature_dim()
    }

    fn encode(&self, images: &Tensor) -> Result<Tensor> {
        self.encoder_features(images)
    }
}
