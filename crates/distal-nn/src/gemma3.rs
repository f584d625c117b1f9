//! The Gemma3 text model (Hugging Face `Gemma3TextModel`) with an
//! "embeddings in, hidden states out" interface, trainable and
//! differentiable: the trunk of the paper's value net (Gemma3-270M).
//!
//! * **Layers.** Every decoder layer is
//!   `x += post_attention_layernorm(attn(input_layernorm(x)))`, then
//!   `x += post_feedforward_layernorm(mlp(pre_feedforward_layernorm(x)))`,
//!   with Gemma's `(1 + w)` RMSNorms ([`RmsNorm`]), grouped-query attention
//!   ([`GqaProj`], `num_key_value_heads` < `num_attention_heads`), RMS
//!   q/k norms over each head (`q_norm`, `k_norm`), and the GeGLU MLP
//!   ([`GemmaMlp`]). A final `norm` follows the last layer.
//! * **Attention.** Causal, with the padding keys of an optional validity
//!   mask masked out. Layers of type `sliding_attention` see only the
//!   `sliding_window` most recent keys (`q − k < sliding_window`) and use the
//!   local rope base `rope_local_base_freq`; `full_attention` layers see the
//!   whole causal past and use `rope_theta` (with `rope_scaling` of type
//!   `linear` if set). Scores are scaled by `query_pre_attn_scalar^-½`.
//!   The layer types come from `layer_types`, or when absent from
//!   `sliding_window_pattern` (every `pattern`-th layer is full; default 6),
//!   as transformers does.
//! * **Embeddings.** [`Gemma3::embed`] looks ids up in `embed_tokens` and
//!   scales them by `√hidden_size` (cast to the weight dtype, as the
//!   reference); [`Gemma3::forward_embeds`] takes any embeddings (already
//!   scaled as the caller wants: image tokens are not scaled) and returns the
//!   final-norm hidden states. [`Gemma3::lm_logits`] applies the tied LM head.
//!
//! Parameter names are those of `Gemma3TextModel.state_dict()`:
//! `embed_tokens.weight`, `layers.N.{input_layernorm, post_attention_layernorm,
//! pre_feedforward_layernorm, post_feedforward_layernorm}.weight`,
//! `layers.N.self_attn.{q,k,v,o}_proj.weight`,
//! `layers.N.self_attn.{q,k}_norm.weight`,
//! `layers.N.mlp.{gate,up,down}_proj.weight`, `norm.weight`.
//! A causal-LM checkpoint stores them under `model.` (see
//! [`Gemma3::new`]'s `vb`); GGUF files load through [`crate::gguf`].
//!
//! Everything here composes differentiable ops (see [`crate::gemma`]):
//! `backward` reaches every parameter.

use std::path::Path;

use candle_core::{D, DType, Device, Module, Result, Tensor, bail};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::gemma::{GemmaMlp, GqaProj, RmsNorm, apply_rope, gqa_attention, rope_cos_sin};

/// The additive mask value for keys a query may not see.
const MASKED: f64 = -1e9;

/// Attention type of one layer (`layer_types` in the HF config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LayerType {
    /// A sliding-window layer with the local rope base.
    #[serde(rename = "sliding_attention")]
    Sliding,
    /// A global layer with `rope_theta`.
    #[serde(rename = "full_attention")]
    Full,
}

/// Rope scaling of the global layers (`rope_scaling` in the HF config);
/// Gemma3 uses none (270M, 1B) or `linear` (4B and larger).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeScaling {
    /// `default` or `linear` (other types are refused).
    #[serde(alias = "type")]
    pub rope_type: String,
    /// Positions are divided by this (linear scaling).
    #[serde(default = "one")]
    pub factor: f64,
}

fn one() -> f64 {
    1.0
}

/// Gemma3's text configuration, read from a Hugging Face `config.json`
/// (`Gemma3TextConfig` names; fields it does not use are ignored, absent
/// ones take transformers' defaults). A multimodal `Gemma3Config` file is
/// read through its `text_config`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Gemma3Config {
    /// Vocabulary size.
    pub vocab_size: usize,
    /// Width.
    pub hidden_size: usize,
    /// MLP width.
    pub intermediate_size: usize,
    /// Decoder layers.
    pub num_hidden_layers: usize,
    /// Query heads.
    pub num_attention_heads: usize,
    /// Key/value heads.
    pub num_key_value_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
    /// MLP activation; only `gelu_pytorch_tanh` is supported.
    pub hidden_activation: String,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f64,
    /// Rope base of the global (`full_attention`) layers.
    pub rope_theta: f64,
    /// Rope base of the sliding layers.
    pub rope_local_base_freq: f64,
    /// Rope scaling of the global layers.
    pub rope_scaling: Option<RopeScaling>,
    /// Attention scores are scaled by `query_pre_attn_scalar^-½`.
    pub query_pre_attn_scalar: f64,
    /// Keys a sliding layer sees (the query's own included).
    pub sliding_window: usize,
    /// Per-layer attention types; when absent, from `sliding_window_pattern`.
    pub layer_types: Option<Vec<LayerType>>,
    /// Every this-many-th layer is global when `layer_types` is absent
    /// (HF's `sliding_window_pattern`, stored as `_sliding_window_pattern`).
    #[serde(alias = "_sliding_window_pattern")]
    pub sliding_window_pattern: Option<usize>,
    /// Biases on the attention projections.
    pub attention_bias: bool,
    /// Soft-capping of the attention scores (unused by Gemma3; refused).
    pub attn_logit_softcapping: Option<f64>,
    /// Soft-capping of the LM logits, `c·tanh(l/c)`.
    pub final_logit_softcapping: Option<f64>,
    /// Padding token id.
    pub pad_token_id: Option<u32>,
}

impl Default for Gemma3Config {
    /// transformers' `Gemma3TextConfig()` defaults.
    fn default() -> Self {
        Self {
            vocab_size: 262_208,
            hidden_size: 2304,
            intermediate_size: 9216,
            num_hidden_layers: 26,
            num_attention_heads: 8,
            num_key_value_heads: 4,
            head_dim: 256,
            hidden_activation: "gelu_pytorch_tanh".into(),
            rms_norm_eps: 1e-6,
            rope_theta: 1_000_000.0,
            rope_local_base_freq: 10_000.0,
            rope_scaling: None,
            query_pre_attn_scalar: 256.0,
            sliding_window: 4096,
            layer_types: None,
            sliding_window_pattern: None,
            attention_bias: false,
            attn_logit_softcapping: None,
            final_logit_softcapping: None,
            pad_token_id: Some(0),
        }
    }
}

impl Gemma3Config {
    /// Gemma 3 270M (`google/gemma-3-270m`'s config): width 640, 18 layers
    /// (5 sliding, then 1 global, ×3), 4 query heads, 1 kv head, head_dim
    /// 256, MLP 2048, vocabulary 262144, window 512.
    pub fn gemma3_270m() -> Self {
        Self {
            vocab_size: 262_144,
            hidden_size: 640,
            intermediate_size: 2048,
            num_hidden_layers: 18,
            num_attention_heads: 4,
            num_key_value_heads: 1,
            head_dim: 256,
            query_pre_attn_scalar: 256.0,
            sliding_window: 512,
            sliding_window_pattern: Some(6),
            ..Self::default()
        }
    }

    /// Reads a Hugging Face `config.json` (a `Gemma3TextConfig`, or a
    /// `Gemma3Config` with a `text_config`) and checks it; errors name the
    /// file and the field.
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
        Self::from_json_str(&text)
            .map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))
    }

    /// [`Gemma3Config::from_json_file`] on a string.
    pub fn from_json_str(text: &str) -> Result<Self> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| candle_core::Error::Msg(format!("not JSON: {e}")))?;
        Self::from_json_value(v)
    }

    /// [`Gemma3Config::from_json_file`] on a parsed value.
    pub fn from_json_value(mut v: serde_json::Value) -> Result<Self> {
        if let Some(t) = v.get_mut("text_config") {
            v = t.take();
        }
        let cfg: Self = serde_json::from_value(v)
            .map_err(|e| candle_core::Error::Msg(format!("Gemma3 config: {e}")))?;
        cfg.check()?;
        Ok(cfg)
    }

    /// The attention type of every layer (see the module docs).
    pub fn resolved_layer_types(&self) -> Vec<LayerType> {
        match &self.layer_types {
            Some(t) => t.clone(),
            None => {
                let p = self.sliding_window_pattern.unwrap_or(6).max(1);
                (0..self.num_hidden_layers)
                    .map(|i| {
                        if (i + 1) % p == 0 {
                            LayerType::Full
                        } else {
                            LayerType::Sliding
                        }
                    })
                    .collect()
            }
        }
    }

    /// Checks the sizes and the supported options; errors name the field.
    pub fn check(&self) -> Result<()> {
        let positive = [
            ("vocab_size", self.vocab_size),
            ("hidden_size", self.hidden_size),
            ("intermediate_size", self.intermediate_size),
            ("num_hidden_layers", self.num_hidden_layers),
            ("num_attention_heads", self.num_attention_heads),
            ("num_key_value_heads", self.num_key_value_heads),
            ("head_dim", self.head_dim),
            ("sliding_window", self.sliding_window),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            bail!("Gemma3 config: {name} must be positive");
        }
        if !self
            .num_attention_heads
            .is_multiple_of(self.num_key_value_heads)
        {
            bail!(
                "Gemma3 config: num_attention_heads {} is not a multiple of num_key_value_heads {}",
                self.num_attention_heads,
                self.num_key_value_heads
            );
        }
        if !self.head_dim.is_multiple_of(2) {
            bail!(
                "Gemma3 config: head_dim {} must be even (rope)",
                self.head_dim
            );
        }
        if self.hidden_activation != "gelu_pytorch_tanh" {
            bail!(
                "Gemma3 config: hidden_activation {:?} is not supported (only gelu_pytorch_tanh)",
                self.hidden_activation
            );
        }
        if self.query_pre_attn_scalar.is_nan() || self.query_pre_attn_scalar <= 0.0 {
            bail!(
                "Gemma3 config: query_pre_attn_scalar must be positive, got {}",
                self.query_pre_attn_scalar
            );
        }
        for (name, base) in [
            ("rope_theta", self.rope_theta),
            ("rope_local_base_freq", self.rope_local_base_freq),
        ] {
            if base.is_nan() || base <= 1.0 {
                bail!("Gemma3 config: {name} must be > 1, got {base}");
            }
        }
        if let Some(s) = &self.rope_scaling {
            match s.rope_type.as_str() {
                "default" => {}
                "linear" if s.factor > 0.0 => {}
                "linear" => bail!(
                    "Gemma3 config: rope_scaling.factor must be positive, got {}",
                    s.factor
                ),
                other => bail!(
                    "Gemma3 config: rope_scaling.rope_type {other:?} is not supported (default, linear)"
                ),
            }
        }
        if self.attn_logit_softcapping.is_some() {
            bail!("Gemma3 config: attn_logit_softcapping is not supported (Gemma3 has none)");
        }
        if let Some(t) = &self.layer_types
            && t.len() != self.num_hidden_layers
        {
            bail!(
                "Gemma3 config: layer_types has {} entries for {} layers",
                t.len(),
                self.num_hidden_layers
            );
        }
        if self.sliding_window_pattern == Some(0) {
            bail!("Gemma3 config: sliding_window_pattern must be positive");
        }
        Ok(())
    }

    fn global_position_scale(&self) -> f64 {
        match &self.rope_scaling {
            Some(s) if s.rope_type == "linear" => 1.0 / s.factor,
            _ => 1.0,
        }
    }
}

/// One decoder layer.
#[derive(Debug, Clone)]
struct Gemma3Layer {
    kind: LayerType,
    input_layernorm: RmsNorm,
    self_attn: GqaProj,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    post_attention_layernorm: RmsNorm,
    pre_feedforward_layernorm: RmsNorm,
    mlp: GemmaMlp,
    post_feedforward_layernorm: RmsNorm,
}

impl Gemma3Layer {
    fn new(vb: &VarBuilder, cfg: &Gemma3Config, kind: LayerType) -> Result<Self> {
        let d = cfg.hidden_size;
        let eps = cfg.rms_norm_eps;
        let attn = vb.pp("self_attn");
        Ok(Self {
            kind,
            input_layernorm: RmsNorm::new(&vb.pp("input_layernorm"), d, eps)?,
            self_attn: GqaProj::new(
                &attn,
                d,
                cfg.num_attention_heads,
                cfg.num_key_value_heads,
                cfg.head_dim,
                cfg.attention_bias,
            )?,
            q_norm: RmsNorm::new(&attn.pp("q_norm"), cfg.head_dim, eps)?,
            k_norm: RmsNorm::new(&attn.pp("k_norm"), cfg.head_dim, eps)?,
            post_attention_layernorm: RmsNorm::new(&vb.pp("post_attention_layernorm"), d, eps)?,
            pre_feedforward_layernorm: RmsNorm::new(&vb.pp("pre_feedforward_layernorm"), d, eps)?,
            mlp: GemmaMlp::new(&vb.pp("mlp"), d, cfg.intermediate_size)?,
            post_feedforward_layernorm: RmsNorm::new(&vb.pp("post_feedforward_layernorm"), d, eps)?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        rope: &(Tensor, Tensor),
        mask: &Tensor,
        scale: f64,
    ) -> Result<Tensor> {
        let h = self.input_layernorm.forward(x)?;
        let q = self.q_norm.forward(&self.self_attn.q(&h)?)?;
        let k = self.k_norm.forward(&self.self_attn.k(&h)?)?;
        let v = self.self_attn.v(&h)?;
        let q = apply_rope(&q, &rope.0, &rope.1)?;
        let k = apply_rope(&k, &rope.0, &rope.1)?;
        let o = gqa_attention(&q, &k, &v, Some(&mask.to_dtype(q.dtype())?), scale)?;
        let a = self
            .post_attention_layernorm
            .forward(&self.self_attn.out(&o)?)?;
        let x = (x + a)?;
        let m = self
            .mlp
            .forward(&self.pre_feedforward_layernorm.forward(&x)?)?;
        &x + self.post_feedforward_layernorm.forward(&m)?
    }
}

/// The Gemma3 text model (see the module docs).
#[derive(Debug, Clone)]
pub struct Gemma3 {
    cfg: Gemma3Config,
    layer_types: Vec<LayerType>,
    embed_tokens: Tensor,
    layers: Vec<Gemma3Layer>,
    norm: RmsNorm,
}

impl Gemma3 {
    /// A model reading (or, from a `VarMap`, creating) its parameters under
    /// `vb` (e.g. `model` for a `Gemma3ForCausalLM` checkpoint). A missing
    /// or misshapen tensor fails with its name.
    pub fn new(vb: &VarBuilder, cfg: &Gemma3Config) -> Result<Self> {
        cfg.check()?;
        let layer_types = cfg.resolved_layer_types();
        let embed_tokens = vb.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, cfg.hidden_size),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let lv = vb.pp("layers");
        let layers = layer_types
            .iter()
            .enumerate()
            .map(|(i, &kind)| Gemma3Layer::new(&lv.pp(i.to_string()), cfg, kind))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            norm: RmsNorm::new(&vb.pp("norm"), cfg.hidden_size, cfg.rms_norm_eps)?,
            cfg: cfg.clone(),
            layer_types,
            embed_tokens,
            layers,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Gemma3Config {
        &self.cfg
    }

    /// The attention type of every layer.
    pub fn layer_types(&self) -> &[LayerType] {
        &self.layer_types
    }

    /// The token embedding table `(vocab, hidden)` (also the tied LM head).
    pub fn embed_tokens(&self) -> &Tensor {
        &self.embed_tokens
    }

    /// Scaled token embeddings: ids `(B, T)` (integer) → `(B, T, hidden)`,
    /// `embed_tokens[ids]·√hidden` with the scale cast to the weight dtype.
    /// Ids outside the vocabulary are an error.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let (b, t) = ids.dims2()?;
        if !ids.dtype().is_int() {
            bail!("Gemma3: token ids must be integers, got {:?}", ids.dtype());
        }
        let all = ids.to_dtype(DType::I64)?.flatten_all()?.to_vec1::<i64>()?;
        if let Some(bad) = all
            .iter()
            .find(|&&i| i < 0 || i as u64 >= self.cfg.vocab_size as u64)
        {
            bail!(
                "Gemma3: token id {bad} is outside the vocabulary of {}",
                self.cfg.vocab_size
            );
        }
        let flat = ids.flatten_all()?.to_dtype(DType::U32)?;
        let e = self.embed_tokens.index_select(&flat, 0)?;
        let scale = Tensor::new((self.cfg.hidden_size as f64).sqrt() as f32, ids.device())?
            .to_dtype(self.embed_tokens.dtype())?;
        e.broadcast_mul(&scale)?
            .reshape((b, t, self.cfg.hidden_size))
    }

    /// Final-norm hidden states `(B, T, hidden)` of embeddings `x`
    /// `(B, T, hidden)`; `valid` `(B, T)` (1 = token, 0 = padding; default
    /// all valid) masks padding keys; `positions` `(B, T)` (default
    /// `0..T` per row, as transformers) drive the rope.
    pub fn forward_embeds(
        &self,
        x: &Tensor,
        valid: Option<&Tensor>,
        positions: Option<&Tensor>,
    ) -> Result<Tensor> {
        Ok(self.forward_all(x, valid, positions, false)?.0)
    }

    /// [`Gemma3::forward_embeds`] that also returns, when `all_layers`, the
    /// input of every layer (transformers' `hidden_states[..layers]`).
    pub fn forward_all(
        &self,
        x: &Tensor,
        valid: Option<&Tensor>,
        positions: Option<&Tensor>,
        all_layers: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let (b, t, d) = x.dims3()?;
        if d != self.cfg.hidden_size {
            bail!(
                "Gemma3: embeddings have width {d}, the model has hidden_size {}",
                self.cfg.hidden_size
            );
        }
        let dev = x.device();
        let check2 = |what: &str, m: &Tensor| -> Result<()> {
            if m.dims() != [b, t] {
                bail!("Gemma3: {what} must be ({b}, {t}), got {:?}", m.dims());
            }
            Ok(())
        };
        let positions = match positions {
            Some(p) => {
                check2("positions", p)?;
                p.to_dtype(DType::F32)?
            }
            None => Tensor::arange(0f32, t as f32, dev)?
                .unsqueeze(0)?
                .broadcast_as((b, t))?
                .contiguous()?,
        };
        if let Some(v) = valid {
            check2("the validity mask", v)?;
        }
        let (full_mask, sliding_mask) = self.masks(b, t, valid, dev)?;
        let hd = self.cfg.head_dim;
        let global = rope_cos_sin(
            &(&positions * self.cfg.global_position_scale())?,
            hd,
            self.cfg.rope_theta,
        )?;
        let local = rope_cos_sin(&positions, hd, self.cfg.rope_local_base_freq)?;
        let scale = self.cfg.query_pre_attn_scalar.powf(-0.5);
        let mut h = x.clone();
        let mut inputs = Vec::new();
        for layer in &self.layers {
            if all_layers {
                inputs.push(h.clone());
            }
            let (rope, mask) = match layer.kind {
                LayerType::Full => (&global, &full_mask),
                LayerType::Sliding => (&local, &sliding_mask),
            };
            h = layer.forward(&h, rope, mask, scale)?;
        }
        Ok((self.norm.forward(&h)?, inputs))
    }

    /// Additive masks `(B, 1, T, T)` for the global and the sliding layers.
    fn masks(
        &self,
        b: usize,
        t: usize,
        valid: Option<&Tensor>,
        dev: &Device,
    ) -> Result<(Tensor, Tensor)> {
        let w = self.cfg.sliding_window;
        let mut causal = vec![0f32; t * t];
        let mut sliding = vec![0f32; t * t];
        for q in 0..t {
            for k in 0..t {
                if k > q {
                    causal[q * t + k] = MASKED as f32;
                    sliding[q * t + k] = MASKED as f32;
                } else if q - k >= w {
                    sliding[q * t + k] = MASKED as f32;
                }
            }
        }
        let causal = Tensor::from_vec(causal, (1, 1, t, t), dev)?;
        let sliding = Tensor::from_vec(sliding, (1, 1, t, t), dev)?;
        match valid {
            Some(v) => {
                let keys = ((v.to_dtype(DType::F32)? - 1.0)? * -MASKED)?.reshape((b, 1, 1, t))?;
                Ok((causal.broadcast_add(&keys)?, sliding.broadcast_add(&keys)?))
            }
            None => Ok((causal, sliding)),
        }
    }

    /// Logits over the vocabulary `(…, vocab)` of hidden states `(…, hidden)`
    /// through the tied LM head (`embed_tokens`), soft-capped when the
    /// config says so.
    pub fn lm_logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let dims = hidden.dims().to_vec();
        let d = *dims.last().unwrap_or(&0);
        if d != self.cfg.hidden_size {
            bail!(
                "Gemma3: hidden states have width {d}, expected {}",
                self.cfg.hidden_size
            );
        }
        let rows = hidden.elem_count() / d;
        let l = hidden.reshape((rows, d))?.matmul(&self.embed_tokens.t()?)?;
        let l = match self.cfg.final_logit_softcapping {
            Some(c) => ((l / c)?.tanh()? * c)?,
            None => l,
        };
        let mut out = dims;
        *out.last_mut().expect("non-empty") = self.cfg.vocab_size;
        l.reshape(out)
    }

    /// The last position's logits `(B, vocab)` for token ids `(B, T)`
    /// (no padding), for quick checks of pretrained weights.
    pub fn next_token_logits(&self, ids: &Tensor) -> Result<Tensor> {
        let h = self.forward_embeds(&self.embed(ids)?, None, None)?;
        let t = h.dim(1)?;
        self.lm_logits(&h.narrow(1, t - 1, 1)?.squeeze(1)?)?
            .to_dtype(DType::F32)
    }
}

/// `(index, logit)` of the `k` largest entries of `row`, largest first.
pub fn top_k(row: &Tensor, k: usize) -> Result<Vec<(usize, f32)>> {
    let v = row.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[b].total_cmp(&v[a]));
    Ok(idx.into_iter().take(k).map(|i| (i, v[i])).collect())
}

/// The hidden state of the last position: `(B, T, D)` → `(B, D)`.
pub fn last_position(h: &Tensor) -> Result<Tensor> {
    let t = h.dim(D::Minus2)?;
    h.narrow(D::Minus2, t - 1, 1)?.squeeze(D::Minus2)
}
