//! Trainable building blocks, written so that gradients flow through every
//! parameter.
//!
//! candle 0.11's fused `softmax_last_dim`, `rms_norm`, `layer_norm` (on a
//! contiguous input with a bias) and `sdpa` have no backward pass: gradients
//! silently stop there. Everything here uses `candle_nn::ops::softmax` and
//! explicit mean/variance norms instead.
//!
//! Parameter names follow Hugging Face's SigLIP / Gemma checkpoints
//! (`q_proj`, `layer_norm1`, `mlp.fc1`, …) so that loading a real checkpoint
//! is a prefix, not a mapping table.

use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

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
        let y = x.reshape((lead, in_dim))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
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
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        xn.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// RMS normalisation without a learned scale: `x / sqrt(mean(x²) + eps)`.
pub fn rms(x: &Tensor, eps: f64) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)
}

/// Adaptive RMSNorm (pi0.5's time conditioning): from a conditioning
/// vector `c`, a zero-initialised dense layer gives `(scale, shift, gate)`;
/// the output is `rms(x)·(1 + scale) + shift`, and the gate multiplies the
/// residual branch that follows.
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
        let m = self.dense.forward(cond)?.unsqueeze(1)?; // (B, 1, 3D)
        let scale = m.narrow(D::Minus1, 0, d)?;
        let shift = m.narrow(D::Minus1, d, d)?;
        let gate = m.narrow(D::Minus1, 2 * d, d)?;
        let y = rms(x, self.eps)?
            .broadcast_mul(&(scale + 1.0)?)?
            .broadcast_add(&shift)?;
        Ok((y, gate))
    }
}

/// The two-layer MLP of SigLIP / ViT blocks: `fc2(gelu_tanh(fc1(x)))`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    /// `dim → hidden → dim`.
    pub fn new(vb: &VarBuilder, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(&vb.pp("fc1"), dim, hidden, true)?,
            fc2: Linear::new(&vb.pp("fc2"), hidden, dim, true)?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // candle's `gelu` is the tanh approximation (gelu_pytorch_tanh).
        self.fc2.forward(&self.fc1.forward(x)?.gelu()?)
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
    let scores = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (dh as f64).sqrt())?;
    let scores = match mask {
        Some(m) => scores.broadcast_add(m)?,
        None => scores,
    };
    let p = candle_nn::ops::softmax(&scores, D::Minus1)?;
    p.matmul(v)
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
    /// A block of width `dim`, `heads` heads and MLP width `mlp`.
    pub fn new(vb: &VarBuilder, dim: usize, heads: usize, mlp: usize, eps: f64) -> Result<Self> {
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
            mlp: Mlp::new(&vb.pp("mlp"), dim, mlp)?,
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
