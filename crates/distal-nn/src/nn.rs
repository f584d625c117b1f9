//! Trainable building blocks, written so that gradients flow through every
//! parameter: [`Linear`], [`LayerNorm`], [`rms`] and [`AdaRmsNorm`] (the
//! adaRMS of both flow policies), [`Mlp`], [`Block`], attention
//! ([`attention`], [`AttnProj`], [`key_mask`]), the sin-cos time embedding,
//! and the seeded parameter initialiser ([`seeded_var_builder`]).
//!
//! candle 0.11's fused `softmax_last_dim`, `rms_norm`, `layer_norm` (on a
//! contiguous input with a bias) and `sdpa` have no backward pass: gradients
//! silently stop there, so nothing here calls them. On `f32` CPU tensors the
//! softmax, the norms, quick-GELU and the bias add run through this crate's
//! own fused kernels with hand-written backward passes ([`crate::fused`]);
//! for any other dtype or device they fall back to differentiable
//! compositions (`candle_nn::ops::softmax`, explicit mean/variance norms).
//!
//! Parameter names follow Hugging Face's SigLIP / Gemma checkpoints
//! (`q_proj`, `layer_norm1`, `mlp.fc1`, …) so that loading a real checkpoint
//! is a prefix, not a mapping table.

use candle_core::{D, DType, Device, Module, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Normal};

/// Creates variables in a `VarMap` like `VarBuilder::from_varmap`, but draws
/// their initial values from a seeded generator: each variable from its own
/// ChaCha8 stream keyed by `(seed, full name)`. candle's CPU initialisers
/// cannot be seeded, and reproducible experiments need seeded models.
struct SeededBackend {
    varmap: VarMap,
    seed: u64,
}

fn name_hash(name: &str) -> u64 {
    // FNV-1a: stable across runs and platforms.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x1000_0000_01b3);
    }
    h
}

impl SimpleBackend for SeededBackend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .expect("the VarMap lock is never poisoned here");
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let n = s.elem_count();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ name_hash(name));
        let values: Vec<f32> = match h {
            Init::Const(c) => vec![c as f32; n],
            Init::Uniform { lo, up } if lo < up => {
                (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
            }
            Init::Uniform { lo, .. } => vec![lo as f32; n],
            Init::Randn { mean, stdev } => {
                let d = Normal::new(mean, stdev.max(0.0)).map_err(|e| {
                    candle_core::Error::Msg(format!("{name}: bad normal init: {e}"))
                })?;
                (0..n).map(|_| d.sample(&mut rng) as f32).collect()
            }
            Init::Kaiming { .. } => {
                candle_core::bail!(
                    "{name}: Kaiming init is not used by distal's models (use Uniform or Randn)"
                )
            }
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("{name}: parameters must be requested with a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .expect("the VarMap lock is never poisoned here")
            .contains_key(name)
    }
}

/// A `VarBuilder` over `varmap` with seeded initialisation (see above).
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededBackend {
            varmap: varmap.clone(),
            seed,
        }),
        dtype,
        device.clone(),
    )
}

/// A linear layer `y = x Wᵀ + b`, with `W` of shape `(out, in)`.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// A layer with LeCun-style uniform initialisation (as torch's
    /// `nn.Linear`), named `weight` and `bias` under `vb`.
    pub fn new(vb: &VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let bound = 1.0 / (in_dim as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", init)?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// A layer whose weights start at zero (adaptive-norm modulations, so
    /// that they start as the identity).
    pub fn zeros(vb: &VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Const(0.0))?;
        let bias = Some(vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?);
        Ok(Self { weight, bias })
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.weight.dim(0).unwrap_or(0)
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // (…, in) × (in, out): flatten the leading dims for one matmul.
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("at least 1-D input");
        let lead: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((lead, in_dim))?;
        if x.dtype() != self.weight.dtype() {
            // Mixed precision: f32 (master) weights under bf16 activations
            // compute in the activations' dtype, and their gradients flow
            // back through the cast to the f32 weights.
            let cast = Linear {
                weight: self.weight.to_dtype(x.dtype())?,
                bias: match &self.bias {
                    Some(b) => Some(b.to_dtype(x.dtype())?),
                    None => None,
                },
            };
            return cast.forward(x);
        }
        let y = match &self.bias {
            // A fused bias add whose backward is a plain column sum.
            Some(b) if crate::fused::fusable(&x2) => {
                crate::fused::add_bias(&x2.matmul(&self.weight.t()?)?, b)?
            }
            // The bias is folded into the matmul (`[x | 1]·[W | b]ᵀ`): its
            // gradient then comes from the GEMM, not from candle's reduction
            // over leading dimensions, which is several times slower.
            Some(b) => {
                let ones = Tensor::ones((lead, 1), x.dtype(), x.device())?;
                let xa = Tensor::cat(&[&x2, &ones], 1)?;
                let wa = Tensor::cat(&[&self.weight, &b.unsqueeze(1)?], 1)?;
                xa.matmul(&wa.t()?)?
            }
            None => x2.matmul(&self.weight.t()?)?,
        };
        let mut out = dims;
        *out.last_mut().expect("non-empty") = self.weight.dim(0)?;
        y.reshape(out)
    }
}

/// LayerNorm over the last dimension, with weight and bias, computed
/// explicitly (differentiable).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// A LayerNorm of width `dim` (weight 1, bias 0).
    pub fn new(vb: &VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() != DType::F32 {
            // bf16/f16 models (pi0.5 on a GPU): the statistics and the
            // affine part in f32, the result in x's dtype (as PyTorch's
            // LayerNorm computes half-precision inputs).
            let f32 = |t: &Tensor| t.to_dtype(DType::F32);
            let ln = LayerNorm {
                weight: f32(&self.weight)?,
                bias: f32(&self.bias)?,
                eps: self.eps,
            };
            return ln.forward(&f32(x)?)?.to_dtype(x.dtype());
        }
        if crate::fused::fusable(x) {
            return crate::fused::layer_norm(x, &self.weight, &self.bias, self.eps);
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        // The affine part with the weight and bias expanded by a matmul (see
        // `expand_rows`), for a fast gradient.
        let dims = x.dims();
        let d = dims[dims.len() - 1];
        let rows = x.elem_count() / d.max(1);
        let w = expand_rows(&self.weight, rows)?.reshape(dims)?;
        let b = expand_rows(&self.bias, rows)?.reshape(dims)?;
        (xn * w)? + b
    }
}

/// RMS normalisation without a learned scale: `x / sqrt(mean(x²) + eps)`.
pub fn rms(x: &Tensor, eps: f64) -> Result<Tensor> {
    if crate::fused::fusable(x) {
        return crate::fused::rms(x, eps);
    }
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)
}

/// Adaptive RMSNorm (pi0.5's time conditioning), of both flow policies:
/// from a conditioning vector `c`, a zero-initialised dense layer gives
/// `(scale, shift, gate)`; the output is `rms(x)·(1 + scale) + shift`, and
/// the gate multiplies the residual branch that follows. The norm is
/// computed in f32 and returned in `x`'s dtype (pi0.5 runs in bf16).
#[derive(Debug, Clone)]
pub struct AdaRmsNorm {
    dense: Linear,
    eps: f64,
}

impl AdaRmsNorm {
    /// A norm of width `dim` conditioned on a `cond_dim` vector (`dense`).
    pub fn new(vb: &VarBuilder, dim: usize, cond_dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            dense: Linear::zeros(&vb.pp("dense"), cond_dim, 3 * dim)?,
            eps,
        })
    }

    /// `(normed, gate)` for `x` (B, T, D) and `cond` (B, C).
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = x.dim(D::Minus1)?;
        let dtype = x.dtype();
        let m = self
            .dense
            .forward(cond)?
            .to_dtype(DType::F32)?
            .unsqueeze(1)?; // (B, 1, 3D)
        let scale = m.narrow(D::Minus1, 0, d)?;
        let shift = m.narrow(D::Minus1, d, d)?;
        let gate = m.narrow(D::Minus1, 2 * d, d)?;
        let y = rms(&x.to_dtype(DType::F32)?, self.eps)?
            .broadcast_mul(&(scale + 1.0)?)?
            .broadcast_add(&shift)?;
        Ok((y.to_dtype(dtype)?, gate.to_dtype(dtype)?))
    }
}

/// Hidden activations, by their Hugging Face `hidden_act` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Activation {
    /// `gelu_pytorch_tanh`: GELU with the tanh approximation (SigLIP, Gemma).
    #[serde(rename = "gelu_pytorch_tanh")]
    GeluTanh,
    /// `quick_gelu`: `x·σ(1.702x)` (CLIP). On candle's CPU backend it costs
    /// about a third of `gelu_pytorch_tanh` (one `exp` instead of `tanh` and
    /// `pow`), so the benchmark tier uses it.
    #[default]
    #[serde(rename = "quick_gelu")]
    QuickGelu,
    /// `relu`.
    #[serde(rename = "relu")]
    Relu,
}

impl Activation {
    /// Applies the activation (differentiably).
    pub fn forward(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::GeluTanh => x.gelu(),
            Activation::QuickGelu if crate::fused::fusable(x) => crate::fused::quick_gelu(x),
            Activation::QuickGelu => candle_nn::ops::silu(&(x * 1.702)?)? / 1.702,
            Activation::Relu => x.relu(),
        }
    }
}

/// Expands `v` (`K` values) to `n` identical rows `(n, K)` by a matmul with a
/// column of ones, so that the gradient of `v` is a GEMM rather than candle's
/// reduction over a leading dimension, which is several times slower.
pub fn expand_rows(v: &Tensor, n: usize) -> Result<Tensor> {
    let k = v.elem_count();
    Tensor::ones((n, 1), v.dtype(), v.device())?.matmul(&v.reshape((1, k))?)
}

/// `t` with its first dimension cut into `parts` equal blocks and each block
/// repeated `times` times in place: for `parts = 2`, rows `[c; u]` become
/// `[c; c; …; u; u; …]` (a guided prefix cache repeated sample-major).
pub fn repeat_blocks(t: &Tensor, parts: usize, times: usize) -> Result<Tensor> {
    let n = t.dim(0)?;
    if parts == 0 || !n.is_multiple_of(parts) {
        candle_core::bail!("a batch of {n} does not split into {parts} parts");
    }
    let b = n / parts;
    let mut blocks = Vec::with_capacity(parts * times);
    for p in 0..parts {
        let block = t.narrow(0, p * b, b)?;
        blocks.extend(std::iter::repeat_n(block, times));
    }
    Tensor::cat(&blocks, 0)
}

/// Per-layer attention keys and values of a prefix, computed once per
/// observation and read by every Euler step (both flow policies' prefix
/// caches).
#[derive(Debug, Clone)]
pub struct LayerKv(Vec<(Tensor, Tensor)>);

/// Zeros shaped like `t` but for its first (batch) dimension, `rows`.
pub fn zeros_with_batch(t: &Tensor, rows: usize) -> Result<Tensor> {
    let mut dims = t.dims().to_vec();
    dims[0] = rows;
    Tensor::zeros(dims, t.dtype(), t.device())
}

impl LayerKv {
    /// The keys and values `(k, v)` of every layer, in order.
    pub fn new(kv: Vec<(Tensor, Tensor)>) -> Self {
        Self(kv)
    }

    /// The layers' `(k, v)`.
    pub fn layers(&self) -> &[(Tensor, Tensor)] {
        &self.0
    }

    /// The same keys and values cut from the autograd graph.
    pub fn detach(&self) -> Self {
        Self(
            self.0
                .iter()
                .map(|(k, v)| (k.detach(), v.detach()))
                .collect(),
        )
    }

    /// The rows `idx` (u32, on the tensors' device) of every key and value.
    pub fn select(&self, idx: &Tensor) -> Result<Self> {
        let kv = self
            .0
            .iter()
            .map(|(k, v)| Ok((k.index_select(idx, 0)?, v.index_select(idx, 0)?)));
        Ok(Self(kv.collect::<Result<_>>()?))
    }

    /// Zero-filled contiguous keys and values of `rows` observations,
    /// shaped like these but for the batch (to fill with
    /// [`LayerKv::set_rows`]).
    pub fn alloc_rows(&self, rows: usize) -> Result<Self> {
        let z = |t: &Tensor| zeros_with_batch(t, rows);
        let kv = self.0.iter().map(|(k, v)| Ok((z(k)?, z(v)?)));
        Ok(Self(kv.collect::<Result<_>>()?))
    }

    /// Copies `src`'s observations into rows `offset..` of these (from
    /// [`LayerKv::alloc_rows`]), in place.
    pub fn set_rows(&self, offset: usize, src: &LayerKv) -> Result<()> {
        for ((k, v), (sk, sv)) in self.0.iter().zip(&src.0) {
            k.slice_set(&sk.contiguous()?, 0, offset)?;
            v.slice_set(&sv.contiguous()?, 0, offset)?;
        }
        Ok(())
    }

    /// Every key and value with its batch repeated as [`repeat_blocks`].
    pub fn repeat_blocks(&self, parts: usize, times: usize) -> Result<Self> {
        let rep = |t: &Tensor| repeat_blocks(t, parts, times);
        let kv = self.0.iter().map(|(k, v)| Ok((rep(k)?, rep(v)?)));
        Ok(Self(kv.collect::<Result<_>>()?))
    }
}

/// The two-layer MLP of SigLIP / ViT blocks: `fc2(act(fc1(x)))`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
    act: Activation,
}

impl Mlp {
    /// `dim → hidden → dim` with the activation `act`.
    pub fn new(vb: &VarBuilder, dim: usize, hidden: usize, act: Activation) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(&vb.pp("fc1"), dim, hidden, true)?,
            fc2: Linear::new(&vb.pp("fc2"), hidden, dim, true)?,
            act,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // candle's `gelu` is the tanh approximation (gelu_pytorch_tanh).
        self.fc2.forward(&self.act.forward(&self.fc1.forward(x)?)?)
    }
}

/// Query/key/value and output projections of one attention layer.
#[derive(Debug, Clone)]
pub struct AttnProj {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
    head_dim: usize,
}

impl AttnProj {
    /// Projections `dim → heads·head_dim` (and back), named
    /// `q_proj`, `k_proj`, `v_proj` and `out_name`.
    pub fn new(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        head_dim: usize,
        bias: bool,
        out_name: &str,
    ) -> Result<Self> {
        let inner = heads * head_dim;
        Ok(Self {
            q: Linear::new(&vb.pp("q_proj"), dim, inner, bias)?,
            k: Linear::new(&vb.pp("k_proj"), dim, inner, bias)?,
            v: Linear::new(&vb.pp("v_proj"), dim, inner, bias)?,
            o: Linear::new(&vb.pp(out_name), inner, dim, bias)?,
            heads,
            head_dim,
        })
    }

    fn split(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        x.reshape((b, t, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `(q, k, v)`, each (B, heads, T, head_dim).
    pub fn qkv(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        Ok((
            self.split(&self.q.forward(x)?)?,
            self.split(&self.k.forward(x)?)?,
            self.split(&self.v.forward(x)?)?,
        ))
    }

    /// Merges heads (B, heads, T, head_dim) and applies the output projection.
    pub fn out(&self, x: &Tensor) -> Result<Tensor> {
        let (b, _, t, _) = x.dims4()?;
        let merged =
            x.transpose(1, 2)?
                .contiguous()?
                .reshape((b, t, self.heads * self.head_dim))?;
        self.o.forward(&merged)
    }
}

/// Scaled dot-product attention with an additive mask, differentiable.
///
/// `q` (B, H, Tq, Dh), `k`/`v` (B, H, Tk, Dh); `mask` broadcastable to
/// (B, H, Tq, Tk) with 0 where attending is allowed and a large negative
/// value where not.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let dh = q.dim(D::Minus1)?;
    attention_scaled(q, k, v, mask, 1.0 / (dh as f64).sqrt())
}

/// [`attention`] with an explicit query scale (`softmax(scale·q·kᵀ + mask)·v`),
/// for models whose scale is not `1/√head_dim` (Gemma3's
/// `query_pre_attn_scalar`).
pub fn attention_scaled(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    // Scaling the queries costs `Tq·Dh` per head rather than `Tq·Tk`.
    let q = (q * scale)?;
    let dtype = q.dtype();
    // The softmax (and the mask it adds) in f32 whatever the model's dtype,
    // as transformers' eager attention does for bf16 models; the
    // probabilities go back to the model's dtype for the value product.
    let scores = q.matmul(&k.transpose(2, 3)?)?.to_dtype(DType::F32)?;
    let scores = match mask {
        Some(m) => scores.broadcast_add(&m.to_dtype(DType::F32)?)?,
        None => scores,
    };
    let p = if crate::fused::fusable(&scores) {
        crate::fused::softmax_last_dim(&scores)?
    } else {
        candle_nn::ops::softmax(&scores, D::Minus1)?
    };
    p.to_dtype(dtype)?.matmul(v)
}

/// The `(B, n_img + L + 1)` f32 validity of a `[image tokens, prompt,
/// state]` sequence (the flow policy's prefix, both value nets' trunks):
/// every image token and the state token are valid, the prompt's `L`
/// tokens as `token_mask` `(B, L)` says.
pub fn sequence_validity(
    b: usize,
    n_img: usize,
    token_mask: &Tensor,
    dev: &Device,
) -> Result<Tensor> {
    Tensor::cat(
        &[
            Tensor::ones((b, n_img), DType::F32, dev)?,
            token_mask.to_dtype(DType::F32)?,
            Tensor::ones((b, 1), DType::F32, dev)?,
        ],
        1,
    )
}

/// An additive key mask (B, 1, 1, T) from a (B, T) 0/1 validity tensor.
pub fn key_mask(valid: &Tensor) -> Result<Tensor> {
    let (b, t) = valid.dims2()?;
    ((valid.to_dtype(DType::F32)? - 1.0)? * 1e9)?.reshape((b, 1, 1, t))
}

/// A pre-norm transformer block (SigLIP's encoder layer):
/// `x += attn(ln1(x)); x += mlp(ln2(x))`.
#[derive(Debug, Clone)]
pub struct Block {
    layer_norm1: LayerNorm,
    self_attn: AttnProj,
    layer_norm2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    /// A block of width `dim`, `heads` heads, MLP width `mlp` and activation `act`.
    pub fn new(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        mlp: usize,
        eps: f64,
        act: Activation,
    ) -> Result<Self> {
        Ok(Self {
            layer_norm1: LayerNorm::new(&vb.pp("layer_norm1"), dim, eps)?,
            self_attn: AttnProj::new(
                &vb.pp("self_attn"),
                dim,
                heads,
                dim / heads,
                true,
                "out_proj",
            )?,
            layer_norm2: LayerNorm::new(&vb.pp("layer_norm2"), dim, eps)?,
            mlp: Mlp::new(&vb.pp("mlp"), dim, mlp, act)?,
        })
    }

    /// Applies the block; `mask` as in [`attention`].
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (q, k, v) = self.self_attn.qkv(&self.layer_norm1.forward(x)?)?;
        let x = (x + self.self_attn.out(&attention(&q, &k, &v, mask)?)?)?;
        &x + self.mlp.forward(&self.layer_norm2.forward(&x)?)?
    }
}

/// Sinusoidal embedding of flow times `t` (B,) into `dim` features, with
/// periods from `min_period` to `max_period` (pi0: 4e-3 to 4).
pub fn sincos_embedding(
    t: &Tensor,
    dim: usize,
    min_period: f64,
    max_period: f64,
) -> Result<Tensor> {
    let half = dim / 2;
    let dev = t.device();
    let frac: Vec<f32> = (0..half)
        .map(|i| i as f32 / (half.max(2) - 1) as f32)
        .collect();
    let frac = Tensor::new(frac.as_slice(), dev)?;
    // period = min · (max/min)^frac; angle = 2π t / period.
    let log_ratio = (max_period / min_period).ln();
    let period = ((frac * log_ratio)?.exp()? * min_period)?;
    let inv = (period.recip()? * std::f64::consts::TAU)?;
    let ang = t
        .to_dtype(DType::F32)?
        .unsqueeze(1)?
        .broadcast_mul(&inv.unsqueeze(0)?)?;
    Tensor::cat(&[ang.sin()?, ang.cos()?], D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    #[test]
    fn repeat_blocks_repeats_each_block_in_place() {
        let t = Tensor::new(&[1f32, 2., 3., 4.], &Device::Cpu).unwrap();
        let r = |parts, times| {
            repeat_blocks(&t, parts, times)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(r(1, 2), [1., 2., 3., 4., 1., 2., 3., 4.]);
        assert_eq!(r(2, 2), [1., 2., 1., 2., 3., 4., 3., 4.]);
        assert_eq!(r(4, 1), [1., 2., 3., 4.]);
        assert!(repeat_blocks(&t, 3, 2).is_err());
        assert!(repeat_blocks(&t, 0, 2).is_err());
    }

    #[test]
    fn layer_norm_normalises_and_attention_rows_sum_to_one() -> Result<()> {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let ln = LayerNorm::new(&vb.pp("ln"), 8, 1e-6)?;
        let x = Tensor::arange(0f32, 16.0, &Device::Cpu)?.reshape((2, 8))?;
        let y = ln.forward(&x)?;
        let m = y
            .mean_keepdim(D::Minus1)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(m < 1e-5);
        let q = Tensor::randn(0f32, 1.0, (1, 2, 3, 4), &Device::Cpu)?;
        let out = attention(
            &q,
            &q,
            &Tensor::ones((1, 2, 3, 4), DType::F32, &Device::Cpu)?,
            None,
        )?;
        let err = (out - 1.0)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-5, "softmax rows sum to one");
        Ok(())
    }

    #[test]
    fn sincos_matches_the_closed_form() -> Result<()> {
        let t = Tensor::new(&[0.25f32], &Device::Cpu)?;
        let e = sincos_embedding(&t, 4, 4e-3, 4.0)?.to_vec2::<f32>()?;
        // frac = [0, 1]: periods 4e-3 and 4.
        let a0 = std::f64::consts::TAU * 0.25 / 4e-3;
        let a1 = std::f64::consts::TAU * 0.25 / 4.0;
        let want = [a0.sin(), a1.sin(), a0.cos(), a1.cos()];
        for (g, w) in e[0].iter().zip(want) {
            assert!((f64::from(*g) - w).abs() < 1e-3, "{e:?}");
        }
        Ok(())
    }
}
