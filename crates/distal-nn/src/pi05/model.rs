//! The pi0.5 network: SigLIP + projector, PaliGemma's Gemma LM over the
//! prefix, and the Gemma action expert over the action tokens, sharing
//! attention with the LM layer by layer.
//!
//! Parameter names are openpi-pytorch's (LeRobot's without the `model.`
//! prefix), so a checkpoint loads by name.

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::config::{GemmaSizes, Pi05Config};
use crate::flow::{RepeatRows, SampleOpts, sample_cached};
use crate::gemma::{GemmaMlp, GqaProj, RmsNorm, apply_rope, gqa_attention, rope_cos_sin};
use crate::nn::{AdaRmsNorm, LayerKv, Linear};
use crate::vit::Vit;

/// The name prefix of the vision tower.
pub const VISION_PREFIX: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
/// The name prefix of the projector.
pub const PROJECTOR_PREFIX: &str =
    "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
/// The name prefix of the PaliGemma LM.
pub const LM_PREFIX: &str = "paligemma_with_expert.paligemma.model.language_model";
/// The name prefix of the action expert.
pub const EXPERT_PREFIX: &str = "paligemma_with_expert.gemma_expert.model";
/// Everything frozen by `train_expert_only` (vision tower, projector, LM).
pub const BACKBONE_PREFIX: &str = "paligemma_with_expert.paligemma.";

/// The additive mask value for keys a query must not see.
const MASKED: f64 = -1e30;

/// One batch of pi0.5 observations.
#[derive(Debug, Clone)]
pub struct Pi05Obs {
    /// Images `(B, slots, 3, H, W)` in [-1, 1] (a missing slot: any image,
    /// LeRobot uses −1, with its mask 0).
    pub images: Tensor,
    /// Slot validity `(B, slots)` (1 = present).
    pub image_masks: Tensor,
    /// Prompt token ids `(B, L)` (u32).
    pub tokens: Tensor,
    /// Prompt validity `(B, L)` (1 = token, 0 = padding).
    pub token_mask: Tensor,
}

impl Pi05Obs {
    /// Batch size.
    pub fn batch(&self) -> Result<usize> {
        self.tokens.dim(0)
    }

    /// A synthetic batch for timing (`distal policy bench`, the GPU check):
    /// `b` observations of random images in [-1, 1] with the first `views`
    /// slots present, and a fixed prompt filling half of
    /// `tokenizer_max_length`.
    pub fn synthetic(cfg: &Pi05Config, b: usize, views: usize, dev: &Device) -> Result<Self> {
        let s = cfg.image_keys.len();
        let size = cfg.vision.image_size;
        let images = Tensor::rand(-1f32, 1.0, (b, s, 3, size, size), dev)?;
        let mask: Vec<u8> = (0..b * s).map(|i| u8::from(i % s < views)).collect();
        let l = cfg.tokenizer_max_length;
        let ids: Vec<u32> = (0..b * l)
            .map(|i| ((i % l) as u32 * 7 + 2) % cfg.vocab_size as u32)
            .collect();
        let tm: Vec<u8> = (0..b * l).map(|i| u8::from(i % l < l / 2)).collect();
        Ok(Self {
            images,
            image_masks: Tensor::from_vec(mask, (b, s), dev)?,
            tokens: Tensor::from_vec(ids, (b, l), dev)?,
            token_mask: Tensor::from_vec(tm, (b, l), dev)?,
        })
    }
}

/// The prefix embeddings and their validity, before the LM.
#[derive(Debug, Clone)]
pub struct PrefixEmbeddings {
    /// `(B, T, width)`: projected image tokens of every slot, then the
    /// language embeddings scaled by √width.
    pub embs: Tensor,
    /// `(B, T)` f32 validity (1 = attended).
    pub pad: Tensor,
}

/// The LM's per-layer keys (after RoPE) and values over the prefix, computed
/// once per observation and reused by every Euler step.
#[derive(Debug, Clone)]
pub struct Pi05Cache {
    kv: LayerKv,
    /// `(B, T)` f32 prefix validity.
    pub pad: Tensor,
    /// `(B,)` valid prefix tokens (the first action token's position).
    offsets: Tensor,
    /// LM output after the final norm `(B, T, width)`.
    pub hidden: Tensor,
}

impl Pi05Cache {
    /// The same cache cut from the autograd graph (a frozen backbone).
    pub fn detach(&self) -> Self {
        Self {
            kv: self.kv.detach(),
            pad: self.pad.clone(),
            offsets: self.offsets.clone(),
            hidden: self.hidden.detach(),
        }
    }

    /// The cache cut into `parts` equal blocks (2 for a guided cache:
    /// conditional rows, then unconditional), each repeated `times` times in
    /// place (see [`crate::nn::repeat_blocks`]).
    pub fn repeat(&self, parts: usize, times: usize) -> Result<Self> {
        let rep = |t: &Tensor| crate::nn::repeat_blocks(t, parts, times);
        Ok(Self {
            kv: self.kv.repeat_blocks(parts, times)?,
            pad: rep(&self.pad)?,
            offsets: rep(&self.offsets)?,
            hidden: rep(&self.hidden)?,
        })
    }

    /// Batch size.
    pub fn batch(&self) -> Result<usize> {
        self.pad.dim(0)
    }

    /// Mean of the LM outputs over the valid prefix tokens `(B, width)`: the
    /// paper's "post-LM" features.
    pub fn pooled(&self) -> Result<Tensor> {
        // In f32 (the hidden states are bf16 in a bf16 model).
        let m = self.pad.to_dtype(DType::F32)?.unsqueeze(D::Minus1)?;
        self.hidden
            .to_dtype(DType::F32)?
            .broadcast_mul(&m)?
            .sum(1)?
            .broadcast_div(&m.sum(1)?)
    }
}

impl RepeatRows for Pi05Cache {
    fn repeat_rows(&self, parts: usize, times: usize) -> Result<Self> {
        self.repeat(parts, times)
    }
}

#[derive(Debug, Clone)]
struct LmLayer {
    input_layernorm: RmsNorm,
    self_attn: GqaProj,
    post_attention_layernorm: RmsNorm,
    mlp: GemmaMlp,
}

#[derive(Debug, Clone)]
struct ExpertLayer {
    input_layernorm: AdaRmsNorm,
    self_attn: GqaProj,
    post_attention_layernorm: AdaRmsNorm,
    mlp: GemmaMlp,
}

fn gqa(vb: &VarBuilder, s: &GemmaSizes) -> Result<GqaProj> {
    GqaProj::new(vb, s.width, s.num_heads, s.num_kv_heads, s.head_dim, false)
}

/// The pi0.5 network.
#[derive(Debug, Clone)]
pub struct Pi05 {
    cfg: Pi05Config,
    vision: Vit,
    projector: Linear,
    embed_tokens: Tensor,
    lm_layers: Vec<LmLayer>,
    lm_norm: RmsNorm,
    expert_layers: Vec<ExpertLayer>,
    expert_norm: AdaRmsNorm,
    action_in_proj: Linear,
    action_out_proj: Linear,
    time_mlp_in: Linear,
    time_mlp_out: Linear,
    dtype: DType,
}

impl Pi05 {
    /// A network reading (or creating) its parameters through `vb` under the
    /// openpi-pytorch names; it computes in `vb`'s dtype (norms in f32).
    pub fn new(vb: &VarBuilder, cfg: &Pi05Config) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let (p, e) = (&cfg.paligemma, &cfg.action_expert);
        let vision = Vit::new(&vb.pp(VISION_PREFIX), &cfg.vision)?;
        let projector = Linear::new(
            &vb.pp(PROJECTOR_PREFIX),
            cfg.vision.hidden_size,
            p.width,
            true,
        )?;
        let lm = vb.pp(LM_PREFIX);
        let embed_tokens = lm.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, p.width),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 1.0 / (p.width as f64).sqrt(),
            },
        )?;
        let eps = cfg.rms_norm_eps;
        let lm_layers = (0..p.depth)
            .map(|i| {
                let l = lm.pp("layers").pp(i.to_string());
                Ok(LmLayer {
                    input_layernorm: RmsNorm::new(&l.pp("input_layernorm"), p.width, eps)?,
                    self_attn: gqa(&l.pp("self_attn"), p)?,
                    post_attention_layernorm: RmsNorm::new(
                        &l.pp("post_attention_layernorm"),
                        p.width,
                        eps,
                    )?,
                    mlp: GemmaMlp::new(&l.pp("mlp"), p.width, p.mlp_dim)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let lm_norm = RmsNorm::new(&lm.pp("norm"), p.width, eps)?;
        let ex = vb.pp(EXPERT_PREFIX);
        let expert_layers = (0..e.depth)
            .map(|i| {
                let l = ex.pp("layers").pp(i.to_string());
                Ok(ExpertLayer {
                    input_layernorm: AdaRmsNorm::new(
                        &l.pp("input_layernorm"),
                        e.width,
                        e.width,
                        eps,
                    )?,
                    self_attn: gqa(&l.pp("self_attn"), e)?,
                    post_attention_layernorm: AdaRmsNorm::new(
                        &l.pp("post_attention_layernorm"),
                        e.width,
                        e.width,
                        eps,
                    )?,
                    mlp: GemmaMlp::new(&l.pp("mlp"), e.width, e.mlp_dim)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let expert_norm = AdaRmsNorm::new(&ex.pp("norm"), e.width, e.width, eps)?;
        Ok(Self {
            cfg: cfg.clone(),
            vision,
            projector,
            embed_tokens,
            lm_layers,
            lm_norm,
            expert_layers,
            expert_norm,
            action_in_proj: Linear::new(
                &vb.pp("action_in_proj"),
                cfg.max_action_dim,
                e.width,
                true,
            )?,
            action_out_proj: Linear::new(
                &vb.pp("action_out_proj"),
                e.width,
                cfg.max_action_dim,
                true,
            )?,
            time_mlp_in: Linear::new(&vb.pp("time_mlp_in"), e.width, e.width, true)?,
            time_mlp_out: Linear::new(&vb.pp("time_mlp_out"), e.width, e.width, true)?,
            dtype: vb.dtype(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Pi05Config {
        &self.cfg
    }

    /// The network computing in `dtype` over its parameters as they are:
    /// bf16 compute over f32 (master) parameters is mixed-precision
    /// training, as `torch.autocast` does it: the matmuls in bf16
    /// ([`crate::nn::Linear`] casts the weights, and the casts pass the
    /// gradients back to the f32 parameters), the norms, the softmax and
    /// the output in f32.
    pub fn with_dtype(mut self, dtype: DType) -> Self {
        self.dtype = dtype;
        self
    }

    /// The compute dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device of the parameters.
    pub fn device(&self) -> &Device {
        self.embed_tokens.device()
    }

    /// SigLIP final-LayerNorm tokens of images `(N, 3, H, W)` →
    /// `(N, patches, vision width)`.
    pub fn siglip_tokens(&self, images: &Tensor) -> Result<Tensor> {
        self.vision.forward(&images.to_dtype(self.dtype)?)
    }

    /// The paper's pre-LM features: SigLIP tokens mean-pooled over all
    /// patches of the present slots, `(B, vision width)`, for images
    /// `(B, slots, 3, H, W)` and slot masks `(B, slots)` (`None`: all present).
    pub fn siglip_features(&self, images: &Tensor, masks: Option<&Tensor>) -> Result<Tensor> {
        let (b, s, c, h, w) = images.dims5()?;
        let tok = self.siglip_tokens(&images.reshape((b * s, c, h, w))?)?;
        let (_, p, d) = tok.dims3()?;
        let per_slot = tok.to_dtype(DType::F32)?.reshape((b, s, p, d))?.mean(2)?; // (B, S, D)
        match masks {
            None => per_slot.mean(1),
            Some(m) => {
                let m = m.to_dtype(DType::F32)?.unsqueeze(D::Minus1)?; // (B, S, 1)
                let n = m.sum(1)?;
                if n.flatten_all()?.min(0)?.to_scalar::<f32>()? <= 0.0 {
                    candle_core::bail!("siglip features: a sample has no present image slot");
                }
                per_slot.broadcast_mul(&m)?.sum(1)?.broadcast_div(&n)
            }
        }
    }

    /// Token embeddings `(B, L, width)`, scaled by √width as pi0.5 does.
    fn embed_language(&self, tokens: &Tensor) -> Result<Tensor> {
        let (b, l) = tokens.dims2()?;
        let ids = tokens.to_dtype(DType::U32)?.flatten_all()?;
        let max = ids.max(0)?.to_scalar::<u32>()? as usize;
        if max >= self.cfg.vocab_size {
            candle_core::bail!(
                "token id {max} is outside the vocabulary of {} (wrong tokenizer for this checkpoint?)",
                self.cfg.vocab_size
            );
        }
        let w = self.cfg.paligemma.width;
        let e = self
            .embed_tokens
            .index_select(&ids, 0)?
            .reshape((b, l, w))?;
        // In the table's dtype, then the compute dtype (they differ only
        // for f32 master weights under bf16 compute, see `with_dtype`).
        (e * (w as f64).sqrt())?.to_dtype(self.dtype)
    }

    /// The prefix embeddings (image tokens of every slot, then the prompt)
    /// and their validity.
    pub fn embed_prefix(&self, obs: &Pi05Obs) -> Result<PrefixEmbeddings> {
        let (img, img_pad) = self.embed_images(obs)?;
        self.join_language(&img, &img_pad, &obs.tokens, &obs.token_mask)
    }

    /// The prefix embeddings of a guided batch of 2B: `cond`'s rows, then
    /// `uncond`'s. Both branches see the same images (only `uncond`'s
    /// tokens and token mask are read), so the vision tower runs once.
    pub fn embed_prefix_guided(
        &self,
        cond: &Pi05Obs,
        uncond: &Pi05Obs,
    ) -> Result<PrefixEmbeddings> {
        let (img, img_pad) = self.embed_images(cond)?;
        self.join_language(
            &Tensor::cat(&[&img, &img], 0)?,
            &Tensor::cat(&[&img_pad, &img_pad], 0)?,
            &Tensor::cat(&[&cond.tokens, &uncond.tokens], 0)?,
            &Tensor::cat(&[&cond.token_mask, &uncond.token_mask], 0)?,
        )
    }

    /// Projected image tokens of every slot `(B, S·P, width)` and their
    /// validity `(B, S·P)`.
    fn embed_images(&self, obs: &Pi05Obs) -> Result<(Tensor, Tensor)> {
        let (b, s, c, h, w) = obs.images.dims5()?;
        if s != self.cfg.image_keys.len() {
            candle_core::bail!(
                "pi0.5 was configured for {} image slots ({:?}), the batch has {s}",
                self.cfg.image_keys.len(),
                self.cfg.image_keys
            );
        }
        let tok = self.siglip_tokens(&obs.images.reshape((b * s, c, h, w))?)?;
        let img = self.projector.forward(&tok)?; // (B·S, P, width)
        let (_, p, width) = img.dims3()?;
        let img = img.reshape((b, s * p, width))?;
        let img_pad = obs
            .image_masks
            .to_dtype(DType::F32)?
            .unsqueeze(D::Minus1)?
            .broadcast_as((b, s, p))?
            .reshape((b, s * p))?;
        Ok((img, img_pad))
    }

    /// Image embeddings followed by the language embeddings of `tokens`.
    fn join_language(
        &self,
        img: &Tensor,
        img_pad: &Tensor,
        tokens: &Tensor,
        token_mask: &Tensor,
    ) -> Result<PrefixEmbeddings> {
        let lang = self.embed_language(tokens)?;
        let embs = Tensor::cat(&[img, &lang], 1)?;
        let pad = Tensor::cat(&[img_pad, &token_mask.to_dtype(DType::F32)?], 1)?;
        Ok(PrefixEmbeddings { embs, pad })
    }

    /// Additive key mask `(B, 1, 1, T)` from validity `(B, T)`.
    fn key_mask(&self, valid: &Tensor) -> Result<Tensor> {
        let (b, t) = valid.dims2()?;
        ((valid - 1.0)? * -MASKED)?
            .to_dtype(self.dtype)?
            .reshape((b, 1, 1, t))
    }

    fn scale(&self) -> f64 {
        1.0 / (self.cfg.paligemma.head_dim as f64).sqrt()
    }

    /// Runs the LM over the prefix: per-layer keys/values and the final
    /// hidden states.
    pub fn prefix(&self, obs: &Pi05Obs) -> Result<Pi05Cache> {
        let pe = self.embed_prefix(obs)?;
        self.prefix_from_embeddings(&pe)
    }

    /// [`Self::prefix`] from embeddings already computed.
    pub fn prefix_from_embeddings(&self, pe: &PrefixEmbeddings) -> Result<Pi05Cache> {
        let pad = &pe.pad;
        // Positions: cumsum(pad) − 1.
        let pos = (pad.cumsum(1)? - 1.0)?;
        let (cos, sin) = rope_cos_sin(&pos, self.cfg.paligemma.head_dim, self.cfg.rope_theta)?;
        let mask = self.key_mask(pad)?;
        let mut x = pe.embs.to_dtype(self.dtype)?;
        let mut kv = Vec::with_capacity(self.lm_layers.len());
        for layer in &self.lm_layers {
            let xn = layer.input_layernorm.forward(&x)?;
            let q = apply_rope(&layer.self_attn.q(&xn)?, &cos, &sin)?;
            let k = apply_rope(&layer.self_attn.k(&xn)?, &cos, &sin)?;
            let v = layer.self_attn.v(&xn)?;
            let a = gqa_attention(&q, &k, &v, Some(&mask), self.scale())?;
            x = (x + layer.self_attn.out(&a)?)?;
            x = (&x
                + layer
                    .mlp
                    .forward(&layer.post_attention_layernorm.forward(&x)?)?)?;
            kv.push((k, v));
        }
        let hidden = self.lm_norm.forward(&x)?;
        Ok(Pi05Cache {
            kv: LayerKv::new(kv),
            pad: pad.clone(),
            offsets: pad.sum(1)?,
            hidden,
        })
    }

    /// The time conditioning `(B, expert width)`: the sin-cos embedding of
    /// `t` (computed in f64, as LeRobot does on CPU), `time_mlp_in`, swish,
    /// `time_mlp_out`, swish.
    pub fn time_cond(&self, t: &Tensor) -> Result<Tensor> {
        let tv = t.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let dim = self.cfg.action_expert.width;
        let half = dim / 2;
        let (lo, hi) = (self.cfg.min_period, self.cfg.max_period);
        let mut emb = vec![0f32; tv.len() * dim];
        for (row, &ti) in emb.chunks_exact_mut(dim).zip(&tv) {
            for i in 0..half {
                let frac = if half > 1 {
                    i as f64 / (half - 1) as f64
                } else {
                    0.0
                };
                let period = lo * (hi / lo).powf(frac);
                let a = ti * (std::f64::consts::TAU / period);
                row[i] = a.sin() as f32;
                row[half + i] = a.cos() as f32;
            }
        }
        let e = Tensor::from_vec(emb, (tv.len(), dim), t.device())?.to_dtype(self.dtype)?;
        let e = candle_nn::ops::silu(&self.time_mlp_in.forward(&e)?)?;
        candle_nn::ops::silu(&self.time_mlp_out.forward(&e)?)
    }

    /// The velocity `v(x_t, t | prefix)` `(B, H, max_action_dim)` for
    /// `x_t` `(B, H, max_action_dim)` and `t` `(B,)`.
    pub fn velocity(&self, cache: &Pi05Cache, x_t: &Tensor, t: &Tensor) -> Result<Tensor> {
        let (b, h, a) = x_t.dims3()?;
        if b != cache.batch()? {
            candle_core::bail!(
                "prefix batch {} differs from the action batch {b}",
                cache.batch()?
            );
        }
        if a != self.cfg.max_action_dim {
            candle_core::bail!(
                "actions have {a} dims, the model takes max_action_dim = {}",
                self.cfg.max_action_dim
            );
        }
        let dev = x_t.device();
        let cond = self.time_cond(t)?;
        let mut x = self.action_in_proj.forward(&x_t.to_dtype(self.dtype)?)?;
        let steps = Tensor::arange(0f32, h as f32, dev)?.unsqueeze(0)?;
        let pos = cache.offsets.unsqueeze(1)?.broadcast_add(&steps)?; // (B, H)
        let (cos, sin) = rope_cos_sin(&pos, self.cfg.paligemma.head_dim, self.cfg.rope_theta)?;
        let valid = Tensor::cat(&[&cache.pad, &Tensor::ones((b, h), DType::F32, dev)?], 1)?;
        let mask = self.key_mask(&valid)?;
        for (layer, (pk, pv)) in self.expert_layers.iter().zip(cache.kv.layers()) {
            let (xn, gate) = layer.input_layernorm.forward(&x, &cond)?;
            let q = apply_rope(&layer.self_attn.q(&xn)?, &cos, &sin)?;
            let k = apply_rope(&layer.self_attn.k(&xn)?, &cos, &sin)?;
            let v = layer.self_attn.v(&xn)?;
            let k = Tensor::cat(&[pk, &k], 2)?;
            let v = Tensor::cat(&[pv, &v], 2)?;
            let o = gqa_attention(&q, &k, &v, Some(&mask), self.scale())?;
            x = (x + layer.self_attn.out(&o)?.broadcast_mul(&gate)?)?;
            let (xn, gate) = layer.post_attention_layernorm.forward(&x, &cond)?;
            x = (&x + layer.mlp.forward(&xn)?.broadcast_mul(&gate)?)?;
        }
        let (xn, _) = self.expert_norm.forward(&x, &cond)?;
        self.action_out_proj.forward(&xn)?.to_dtype(DType::F32)
    }

    /// Samples chunks `(times·B, H, max_action_dim)` from `noise` as `opts`
    /// describes (see [`SampleOpts`]), with the prefix computed once per
    /// observation. With `uncond` and `w ≠ 1`, both branches run as one
    /// batch of 2B sharing `x_t`, and every step uses `v_u + w·(v_c − v_u)`.
    pub fn sample_actions(
        &self,
        cond: &Pi05Obs,
        noise: &Tensor,
        opts: &SampleOpts<'_, Pi05Obs>,
    ) -> Result<Tensor> {
        let cache = match opts.guided_uncond() {
            Some(u) => self.prefix_from_embeddings(&self.embed_prefix_guided(cond, u)?)?,
            None => self.prefix(cond)?,
        };
        let noise = noise.to_dtype(DType::F32)?;
        sample_cached(cache, &noise, opts, |c, x, t| self.velocity(c, x, t))
    }

    /// The flow-matching loss for `actions` `(B, H, max_action_dim)` (padded
    /// with zeros), `noise` of the same shape and times `t` `(B,)`:
    /// `x_t = t·noise + (1 − t)·a`, target `noise − a`, the MSE over the
    /// first `action_dim` dims (`None`: all padded dims, `PI05Pytorch`'s raw
    /// loss; LeRobot's policy loss uses the real action dims). With
    /// `train_expert_only` in the config, the prefix runs without gradient.
    pub fn loss(
        &self,
        obs: &Pi05Obs,
        actions: &Tensor,
        noise: &Tensor,
        t: &Tensor,
        action_dim: Option<usize>,
    ) -> Result<Tensor> {
        let cache = self.prefix(obs)?;
        let cache = if self.cfg.train_expert_only {
            cache.detach()
        } else {
            cache
        };
        self.loss_with_cache(&cache, actions, noise, t, action_dim)
    }

    /// [`Self::loss`] from a prefix already computed.
    pub fn loss_with_cache(
        &self,
        cache: &Pi05Cache,
        actions: &Tensor,
        noise: &Tensor,
        t: &Tensor,
        action_dim: Option<usize>,
    ) -> Result<Tensor> {
        let tb = t.to_dtype(DType::F32)?.unsqueeze(1)?.unsqueeze(2)?;
        let x_t = (noise.broadcast_mul(&tb)? + actions.broadcast_mul(&(1.0 - &tb)?)?)?;
        let target = (noise - actions)?;
        let v = self.velocity(cache, &x_t, t)?;
        let err = (v - target)?.sqr()?;
        let err = match action_dim {
            Some(d) if d < self.cfg.max_action_dim => err.narrow(D::Minus1, 0, d)?,
            _ => err,
        };
        err.mean_all()
    }

    /// The paper's post-LM features `(B, width)`: LM outputs mean-pooled over
    /// the valid prefix tokens (images and prompt).
    pub fn post_lm_features(&self, obs: &Pi05Obs) -> Result<Tensor> {
        self.prefix(obs)?.pooled()?.to_dtype(DType::F32)
    }
}
