//! Gemma building blocks shared by PaliGemma's language model, pi0.5's
//! action expert and Gemma3: the `(1 + w)` RMSNorm, rotary position
//! embeddings in Hugging Face's rotate-half layout, the GeGLU MLP, and
//! grouped-query attention.
//!
//! Everything here is differentiable (explicit compositions or this crate's
//! fused kernels with hand-written backward passes) and computes in the
//! input's dtype, except the norm, which like the reference computes in
//! `f32` and casts back.

use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::nn::{Activation, Linear, attention_scaled, rms};

/// Gemma's RMSNorm: `x / √(mean(x²) + eps) · (1 + w)`, with `w` named
/// `weight` and initialised to 0 (so a fresh norm is the plain RMS norm).
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    /// A norm of width `dim` under `vb`.
    pub fn new(vb: &VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(0.0))?,
            eps,
        })
    }

    /// The stored `w` (the scale is `1 + w`).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = x.dtype();
        let xf = x.to_dtype(DType::F32)?;
        let scale = (self.weight.to_dtype(DType::F32)? + 1.0)?;
        rms(&xf, self.eps)?.broadcast_mul(&scale)?.to_dtype(dtype)
    }
}

/// Rotary tables for `positions` `(B, T)` (any integer or float dtype):
/// `(cos, sin)`, each `(B, 1, T, head_dim)` in `f32`, with inverse
/// frequencies `base^(−2i/head_dim)` for `i < head_dim/2`, the two halves of
/// the last dimension repeating the same frequencies (Hugging Face layout).
///
/// Positions are exact in `f32` up to 2²⁴.
pub fn rope_cos_sin(positions: &Tensor, head_dim: usize, base: f64) -> Result<(Tensor, Tensor)> {
    if head_dim == 0 || !head_dim.is_multiple_of(2) {
        candle_core::bail!("rope: head_dim must be even and positive, got {head_dim}");
    }
    let (b, t) = positions.dims2()?;
    let half = head_dim / 2;
    let inv: Vec<f32> = (0..half)
        .map(|i| (1.0 / base.powf(2.0 * i as f64 / head_dim as f64)) as f32)
        .collect();
    let inv = Tensor::from_vec(inv, (1, 1, half), positions.device())?;
    let pos = positions.to_dtype(DType::F32)?.reshape((b, t, 1))?;
    let freqs = pos.broadcast_mul(&inv)?; // (B, T, half)
    let emb = Tensor::cat(&[&freqs, &freqs], D::Minus1)?.unsqueeze(1)?;
    Ok((emb.cos()?, emb.sin()?))
}

/// Applies rotary embeddings to `x` `(B, H, T, Dh)`: `x·cos + rot(x)·sin`,
/// where `rot([x₁, x₂]) = [−x₂, x₁]` over the two halves of the last
/// dimension. `cos`/`sin` come from [`rope_cos_sin`] and are cast to `x`'s
/// dtype.
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let dh = x.dim(D::Minus1)?;
    let half = dh / 2;
    let x1 = x.narrow(D::Minus1, 0, half)?;
    let x2 = x.narrow(D::Minus1, half, half)?;
    let rotated = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
    let cos = cos.to_dtype(x.dtype())?;
    let sin = sin.to_dtype(x.dtype())?;
    x.broadcast_mul(&cos)? + rotated.broadcast_mul(&sin)?
}

/// Gemma's gated MLP: `down(gelu_tanh(gate(x)) · up(x))`, without biases.
#[derive(Debug, Clone)]
pub struct GemmaMlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl GemmaMlp {
    /// `dim → hidden → dim`, named `gate_proj`, `up_proj`, `down_proj`.
    pub fn new(vb: &VarBuilder, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            gate_proj: Linear::new(&vb.pp("gate_proj"), dim, hidden, false)?,
            up_proj: Linear::new(&vb.pp("up_proj"), dim, hidden, false)?,
            down_proj: Linear::new(&vb.pp("down_proj"), hidden, dim, false)?,
        })
    }
}

impl Module for GemmaMlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let gate = Activation::GeluTanh.forward(&self.gate_proj.forward(x)?)?;
        self.down_proj.forward(&(gate * self.up_proj.forward(x)?)?)
    }
}

/// The query/key/value/output projections of grouped-query attention:
/// `heads` query heads share `kv_heads` key/value heads.
#[derive(Debug, Clone)]
pub struct GqaProj {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl GqaProj {
    /// Projections `dim → heads·head_dim` (queries), `dim → kv_heads·head_dim`
    /// (keys, values) and back, named `q_proj`, `k_proj`, `v_proj`,
    /// `o_proj`; `bias` on all four or none.
    pub fn new(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
        bias: bool,
    ) -> Result<Self> {
        if kv_heads == 0 || heads == 0 || !heads.is_multiple_of(kv_heads) {
            candle_core::bail!(
                "attention: the query heads ({heads}) must be a positive multiple of the key/value heads ({kv_heads})"
            );
        }
        Ok(Self {
            q_proj: Linear::new(&vb.pp("q_proj"), dim, heads * head_dim, bias)?,
            k_proj: Linear::new(&vb.pp("k_proj"), dim, kv_heads * head_dim, bias)?,
            v_proj: Linear::new(&vb.pp("v_proj"), dim, kv_heads * head_dim, bias)?,
            o_proj: Linear::new(&vb.pp("o_proj"), heads * head_dim, dim, bias)?,
            heads,
            kv_heads,
            head_dim,
        })
    }

    /// Query heads.
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// Key/value heads.
    pub fn kv_heads(&self) -> usize {
        self.kv_heads
    }

    /// Width of one head.
    pub fn head_dim(&self) -> usize {
        self.head_dim
    }

    fn split(&self, x: &Tensor, heads: usize) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        x.reshape((b, t, heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// Queries `(B, heads, T, head_dim)` of `x` `(B, T, dim)`.
    pub fn q(&self, x: &Tensor) -> Result<Tensor> {
        self.split(&self.q_proj.forward(x)?, self.heads)
    }

    /// Keys `(B, kv_heads, T, head_dim)`.
    pub fn k(&self, x: &Tensor) -> Result<Tensor> {
        self.split(&self.k_proj.forward(x)?, self.kv_heads)
    }

    /// Values `(B, kv_heads, T, head_dim)`.
    pub fn v(&self, x: &Tensor) -> Result<Tensor> {
        self.split(&self.v_proj.forward(x)?, self.kv_heads)
    }

    /// Merges the heads of `o` `(B, heads, T, head_dim)` and applies the
    /// output projection → `(B, T, dim)`.
    pub fn out(&self, o: &Tensor) -> Result<Tensor> {
        let (b, h, t, dh) = o.dims4()?;
        let merged = o.transpose(1, 2)?.contiguous()?.reshape((b, t, h * dh))?;
        self.o_proj.forward(&merged)
    }
}

/// Repeats each key/value head `n_rep` times, consecutively:
/// `(B, KV, T, Dh)` → `(B, KV·n_rep, T, Dh)`, where query head `h` reads
/// key/value head `h / n_rep` (Hugging Face's `repeat_kv`).
pub fn repeat_kv(x: &Tensor, n_rep: usize) -> Result<Tensor> {
    if n_rep == 1 {
        return Ok(x.clone());
    }
    let (b, kv, t, dh) = x.dims4()?;
    x.unsqueeze(2)?
        .broadcast_as((b, kv, n_rep, t, dh))?
        .contiguous()?
        .reshape((b, kv * n_rep, t, dh))
}

/// Grouped-query attention: `q` `(B, H, Tq, Dh)`, `k`/`v` `(B, KV, Tk, Dh)`
/// with `H` a multiple of `KV`; `mask` additive and broadcastable to
/// `(B, H, Tq, Tk)` (0 where allowed, a large negative value where not);
/// `softmax(scale·q·kᵀ + mask)·v` → `(B, H, Tq, Dh)`.
pub fn gqa_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let h = q.dim(1)?;
    let kv = k.dim(1)?;
    if kv == 0 || !h.is_multiple_of(kv) || v.dim(1)? != kv {
        candle_core::bail!(
            "attention: {h} query heads cannot share {kv} key and {} value heads",
            v.dim(1)?
        );
    }
    let k = repeat_kv(k, h / kv)?;
    let v = repeat_kv(v, h / kv)?;
    attention_scaled(q, &k, &v, mask, scale)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    fn vb(map: &VarMap) -> VarBuilder<'static> {
        VarBuilder::from_varmap(map, DType::F32, &Device::Cpu)
    }

    fn close(a: &[f32], b: &[f32], tol: f32) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
        }
    }

    #[test]
    fn rms_norm_matches_the_closed_form() -> Result<()> {
        let map = VarMap::new();
        let norm = RmsNorm::new(&vb(&map).pp("n"), 4, 1e-6)?;
        assert_eq!(norm.weight().dims(), &[4]);
        let w = Tensor::new(&[0.5f32, -0.5, 0.0, 1.0], &Device::Cpu)?;
        map.data()
            .lock()
            .unwrap()
            .get("n.weight")
            .unwrap()
            .set(&w)?;
        let x = Tensor::new(&[[1f32, 2.0, 3.0, 4.0]], &Device::Cpu)?;
        let got = norm.forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
        let r = ((1.0 + 4.0 + 9.0 + 16.0) / 4.0f32 + 1e-6).sqrt();
        let want = [1.5 / r, 2.0 * 0.5 / r, 3.0 / r, 4.0 * 2.0 / r];
        close(&got, &want, 1e-6);
        Ok(())
    }

    #[test]
    fn rope_rotates_pairs_and_depends_on_relative_position() -> Result<()> {
        let dev = Device::Cpu;
        let dh = 8;
        let q = Tensor::randn(0f32, 1.0, (1, 1, 1, dh), &dev)?;
        let k = Tensor::randn(0f32, 1.0, (1, 1, 1, dh), &dev)?;
        let dot = |m: u32, n: u32| -> Result<f32> {
            let (cm, sm) = rope_cos_sin(&Tensor::new(&[[m]], &dev)?, dh, 100.0)?;
            let (cn, sn) = rope_cos_sin(&Tensor::new(&[[n]], &dev)?, dh, 100.0)?;
            let a = apply_rope(&q, &cm, &sm)?;
            let b = apply_rope(&k, &cn, &sn)?;
            // Rotation keeps the norm.
            let na = a.sqr()?.sum_all()?.to_scalar::<f32>()?;
            let nq = q.sqr()?.sum_all()?.to_scalar::<f32>()?;
            assert!((na - nq).abs() < 1e-4 * nq.max(1.0));
            (a * b)?.sum_all()?.to_scalar::<f32>()
        };
        // ⟨R(m)q, R(n)k⟩ depends on m − n only.
        let d1 = dot(7, 3)?;
        let d2 = dot(14, 10)?;
        assert!((d1 - d2).abs() < 1e-4, "{d1} vs {d2}");
        // Position 0 is the identity; frequency 0 of position 1 rotates the
        // first pair (x₀, x₄) by exactly one radian.
        let (c0, s0) = rope_cos_sin(&Tensor::new(&[[0u32]], &dev)?, dh, 100.0)?;
        close(
            &apply_rope(&q, &c0, &s0)?.flatten_all()?.to_vec1()?,
            &q.flatten_all()?.to_vec1()?,
            1e-6,
        );
        let (c1, s1) = rope_cos_sin(&Tensor::new(&[[1u32]], &dev)?, dh, 100.0)?;
        let r = apply_rope(&q, &c1, &s1)?.flatten_all()?.to_vec1::<f32>()?;
        let qv = q.flatten_all()?.to_vec1::<f32>()?;
        let (c, s) = (1f32.cos(), 1f32.sin());
        close(
            &[r[0], r[4]],
            &[qv[0] * c - qv[4] * s, qv[4] * c + qv[0] * s],
            1e-5,
        );
        Ok(())
    }

    #[test]
    fn repeat_kv_puts_each_group_on_consecutive_heads() -> Result<()> {
        let x = Tensor::arange(0f32, 2.0, &Device::Cpu)?.reshape((1, 2, 1, 1))?;
        let r = repeat_kv(&x, 3)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(r, vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        Ok(())
    }

    #[test]
    fn gqa_equals_attention_over_repeated_heads_and_passes_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let q = Var::randn(0f32, 1.0, (2, 4, 3, 8), &dev)?;
        let k = Var::randn(0f32, 1.0, (2, 2, 5, 8), &dev)?;
        let v = Var::randn(0f32, 1.0, (2, 2, 5, 8), &dev)?;
        let out = gqa_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), None, 0.3)?;
        let kr = repeat_kv(k.as_tensor(), 2)?;
        let vr = repeat_kv(v.as_tensor(), 2)?;
        let want = attention_scaled(q.as_tensor(), &kr, &vr, None, 0.3)?;
        close(
            &out.flatten_all()?.to_vec1()?,
            &want.flatten_all()?.to_vec1()?,
            1e-6,
        );
        // Head 1 reads kv head 0; head 2 reads kv head 1.
        let h1 = attention_scaled(
            &q.as_tensor().narrow(1, 1, 1)?,
            &k.as_tensor().narrow(1, 0, 1)?,
            &v.as_tensor().narrow(1, 0, 1)?,
            None,
            0.3,
        )?;
        close(
            &out.narrow(1, 1, 1)?.flatten_all()?.to_vec1()?,
            &h1.flatten_all()?.to_vec1()?,
            1e-6,
        );
        let grads = out.sqr()?.sum_all()?.backward()?;
        for var in [&q, &k, &v] {
            let g = grads.get(var.as_tensor()).expect("gradient");
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        }
        Ok(())
    }

    #[test]
    fn mlp_and_projections_have_the_reference_names_and_shapes() -> Result<()> {
        let map = VarMap::new();
        let v = vb(&map);
        let mlp = GemmaMlp::new(&v.pp("mlp"), 6, 10)?;
        let proj = GqaProj::new(&v.pp("self_attn"), 6, 4, 2, 3, false)?;
        let x = Tensor::randn(0f32, 1.0, (2, 5, 6), &Device::Cpu)?;
        assert_eq!(mlp.forward(&x)?.dims(), &[2, 5, 6]);
        assert_eq!(proj.q(&x)?.dims(), &[2, 4, 5, 3]);
        assert_eq!(proj.k(&x)?.dims(), &[2, 2, 5, 3]);
        let o = gqa_attention(&proj.q(&x)?, &proj.k(&x)?, &proj.v(&x)?, None, 0.5)?;
        assert_eq!(proj.out(&o)?.dims(), &[2, 5, 6]);
        let mut names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "mlp.down_proj.weight",
                "mlp.gate_proj.weight",
                "mlp.up_proj.weight",
                "self_attn.k_proj.weight",
                "self_attn.o_proj.weight",
                "self_attn.q_proj.weight",
                "self_attn.v_proj.weight",
            ]
        );
        assert!(GqaProj::new(&v.pp("bad"), 6, 3, 2, 3, false).is_err());
        Ok(())
    }
}
