//! Fused CPU kernels with hand-written backward passes, for the small
//! models' hot paths.
//!
//! candle 0.11's own fused `softmax_last_dim`, `rms_norm` and `layer_norm`
//! have no backward pass, and their differentiable compositions cost a dozen
//! elementwise ops forward and two dozen backward (each backward op also
//! allocates and adds into a zeroed gradient). For a policy this small that
//! elementwise traffic, not the matmuls, dominated a training step. The ops
//! here do each of those in one pass forward and one pass backward, as
//! candle custom ops, so gradients flow through them.
//!
//! They run on `f32` CPU tensors only (the benchmark tier; check with
//! [`fusable`]); the callers in [`crate::nn`] fall back to the explicit
//! compositions for any other dtype or device.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor,
};

static ENABLED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns the fused kernels on (the default) or off process-wide; off, every
/// caller uses the explicit candle compositions (the benchmark's anchor).
pub fn set_enabled(on: bool) {
    ENABLED.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Whether `t` can take the fused kernels (and they are enabled).
pub fn fusable(t: &Tensor) -> bool {
    ENABLED.load(std::sync::atomic::Ordering::Relaxed)
        && t.dtype() == DType::F32
        && t.device().is_cpu()
        && t.rank() >= 1
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: the input must be contiguous"),
    }
}

/// Runs `f` on the contiguous `f32` data of `t`.
fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(c) => f(slice(c, l, "fused backward")?),
        _ => candle_core::bail!("fused ops run on the CPU only"),
    }
}

fn last_dim(l: &Layout) -> Result<usize> {
    let d = *l.dims().last().unwrap_or(&1);
    if d == 0 {
        candle_core::bail!("fused op: empty last dimension");
    }
    Ok(d)
}

fn output(t: &Tensor, v: Vec<f32>, shape: &Shape) -> Result<Tensor> {
    Tensor::from_vec(v, shape.clone(), t.device())
}

// ---------------------------------------------------------------- softmax

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "distal-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let d = last_dim(l)?;
        let mut out = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            let m = xr.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            let mut sum = 0f32;
            for (y, &v) in yr.iter_mut().zip(xr) {
                *y = (v - m).exp();
                sum += *y;
            }
            let inv = 1.0 / sum;
            yr.iter_mut().for_each(|y| *y *= inv);
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        // dx = p · (g − Σ g·p)
        let d = res.dim(candle_core::D::Minus1)?;
        let dx = with_data(res, |p| {
            with_data(g, |g| {
                let mut out = vec![0f32; p.len()];
                for ((pr, gr), or) in p
                    .chunks_exact(d)
                    .zip(g.chunks_exact(d))
                    .zip(out.chunks_exact_mut(d))
                {
                    let dot: f32 = pr.iter().zip(gr).map(|(a, b)| a * b).sum();
                    for ((o, &pi), &gi) in or.iter_mut().zip(pr).zip(gr) {
                        *o = pi * (gi - dot);
                    }
                }
                Ok(out)
            })
        })?;
        Ok(Some(output(res, dx, res.shape())?))
    }
}

/// Softmax over the last dimension, differentiable.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

// ------------------------------------------------------------------ norms

/// Row statistics: `(mean, 1/σ)` with `σ = sqrt(var + eps)`; the mean is 0
/// and the variance the mean square when not centring (RMS).
fn row_stats(xr: &[f32], centre: bool, eps: f64) -> (f32, f32) {
    let d = xr.len() as f32;
    let mu = if centre {
        xr.iter().sum::<f32>() / d
    } else {
        0.0
    };
    let var = xr.iter().map(|&v| (v - mu) * (v - mu)).sum::<f32>() / d;
    (mu, 1.0 / (f64::from(var) + eps).sqrt() as f32)
}

/// `dx` of `y = (x − μ)/σ` (or `x/rms` without centring) for the
/// upstream gradient `gy` of `y`, one row.
fn norm_row_bwd(xr: &[f32], gy: &[f32], centre: bool, eps: f64, out: &mut [f32]) {
    let d = xr.len() as f32;
    let (mu, inv) = row_stats(xr, centre, eps);
    let mut mg = 0f32;
    let mut mgy = 0f32;
    for (&x, &g) in xr.iter().zip(gy) {
        mg += g;
        mgy += g * (x - mu) * inv;
    }
    mg = if centre { mg / d } else { 0.0 };
    mgy /= d;
    for ((o, &x), &g) in out.iter_mut().zip(xr).zip(gy) {
        *o = inv * (g - mg - (x - mu) * inv * mgy);
    }
}

struct Rms {
    eps: f64,
}

impl CustomOp1 for Rms {
    fn name(&self) -> &'static str {
        "distal-rms"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let d = last_dim(l)?;
        let mut out = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            let (_, inv) = row_stats(xr, false, self.eps);
            for (y, &v) in yr.iter_mut().zip(xr) {
                *y = v * inv;
            }
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let d = arg.dim(candle_core::D::Minus1)?;
        let dx = with_data(arg, |x| {
            with_data(g, |g| {
                let mut out = vec![0f32; x.len()];
                for ((xr, gr), or) in x
                    .chunks_exact(d)
                    .zip(g.chunks_exact(d))
                    .zip(out.chunks_exact_mut(d))
                {
                    norm_row_bwd(xr, gr, false, self.eps, or);
                }
                Ok(out)
            })
        })?;
        Ok(Some(output(arg, dx, arg.shape())?))
    }
}

/// `x / sqrt(mean(x²) + eps)` over the last dimension, differentiable.
pub fn rms(x: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Rms { eps })
}

struct LayerNormOp {
    eps: f64,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "distal-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let b = slice(s3, l3, self.name())?;
        let d = last_dim(l1)?;
        if w.len() != d || b.len() != d {
            candle_core::bail!("layer norm: weight and bias must have the input's width {d}");
        }
        let mut out = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            let (mu, inv) = row_stats(xr, true, self.eps);
            for (((y, &v), &wi), &bi) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                *y = (v - mu) * inv * wi + bi;
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = x.dim(candle_core::D::Minus1)?;
        let (dx, dw, db) = with_data(x, |x| {
            with_data(w, |w| {
                with_data(g, |g| {
                    let mut dx = vec![0f32; x.len()];
                    let mut dw = vec![0f32; d];
                    let mut db = vec![0f32; d];
                    let mut gy = vec![0f32; d];
                    for ((xr, gr), or) in x
                        .chunks_exact(d)
                        .zip(g.chunks_exact(d))
                        .zip(dx.chunks_exact_mut(d))
                    {
                        let (mu, inv) = row_stats(xr, true, self.eps);
                        for i in 0..d {
                            let y = (xr[i] - mu) * inv;
                            dw[i] += gr[i] * y;
                            db[i] += gr[i];
                            gy[i] = gr[i] * w[i];
                        }
                        norm_row_bwd(xr, &gy, true, self.eps, or);
                    }
                    Ok((dx, dw, db))
                })
            })
        })?;
        Ok((
            Some(output(x, dx, x.shape())?),
            Some(output(w, dw, w.shape())?),
            Some(output(b, db, b.shape())?),
        ))
    }
}

/// LayerNorm over the last dimension with weight and bias `(D,)`,
/// differentiable in all three.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps },
    )
}

// ------------------------------------------------------------- quick GELU

const QG: f32 = 1.702;

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

struct QuickGelu;

impl CustomOp1 for QuickGelu {
    fn name(&self) -> &'static str {
        "distal-quick-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let out = x.iter().map(|&v| v * sigmoid(QG * v)).collect();
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        // d/dx x·σ(ax) = σ(ax) + a·x·σ(ax)·(1 − σ(ax))
        let dx = with_data(arg, |x| {
            with_data(g, |g| {
                Ok(x.iter()
                    .zip(g)
                    .map(|(&v, &gi)| {
                        let s = sigmoid(QG * v);
                        gi * (s + QG * v * s * (1.0 - s))
                    })
                    .collect::<Vec<f32>>())
            })
        })?;
        Ok(Some(output(arg, dx, arg.shape())?))
    }
}

/// `x·σ(1.702x)`, differentiable.
pub fn quick_gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(QuickGelu)
}

// --------------------------------------------------------------- bias add

struct AddBias;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "distal-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let b = slice(s2, l2, self.name())?;
        let d = last_dim(l1)?;
        if b.len() != d {
            candle_core::bail!("bias of {} for rows of {d}", b.len());
        }
        let mut out = x.to_vec();
        for r in out.chunks_exact_mut(d) {
            r.iter_mut().zip(b).for_each(|(y, &bi)| *y += bi);
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let d = b.elem_count();
        let db = with_data(g, |g| {
            let mut db = vec![0f32; d];
            for r in g.chunks_exact(d) {
                db.iter_mut().zip(r).for_each(|(s, &v)| *s += v);
            }
            Ok(db)
        })?;
        Ok((Some(g.clone()), Some(output(b, db, b.shape())?)))
    }
}

/// `x + b` with `b` `(D,)` added to every row of `x` `(…, D)`; the gradient
/// of `b` is a plain column sum.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};

    fn close(a: &Tensor, b: &Tensor, tol: f32) -> Result<()> {
        let e = (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(e < tol, "max abs error {e}");
        Ok(())
    }

    /// Every fused op matches the explicit composition, forward and backward.
    #[test]
    fn fused_ops_match_the_compositions() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (3, 5, 7), &dev)? + 0.3)?)?;
        let w = Var::from_tensor(&Tensor::randn(1f32, 0.5, 7, &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.5, 7, &dev)?)?;
        let up = Tensor::randn(0f32, 1.0, (3, 5, 7), &dev)?;
        let eps = 1e-5;
        let check = |fused: Tensor, plain: Tensor, vars: &[&Var]| -> Result<()> {
            close(&fused, &plain, 1e-4)?;
            let gf = (fused * &up)?.sum_all()?.backward()?;
            let gp = (plain * &up)?.sum_all()?.backward()?;
            for v in vars {
                close(
                    gf.get(v.as_tensor()).expect("fused grad"),
                    gp.get(v.as_tensor()).expect("plain grad"),
                    1e-3,
                )?;
            }
            Ok(())
        };
        let xt = x.as_tensor();
        check(
            softmax_last_dim(xt)?,
            candle_nn::ops::softmax(xt, D::Minus1)?,
            &[&x],
        )?;
        let ms = xt.sqr()?.mean_keepdim(D::Minus1)?;
        check(
            rms(xt, eps)?,
            xt.broadcast_div(&(ms + eps)?.sqrt()?)?,
            &[&x],
        )?;
        let mean = xt.mean_keepdim(D::Minus1)?;
        let xc = xt.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let ln = xc
            .broadcast_div(&(var + eps)?.sqrt()?)?
            .broadcast_mul(w.as_tensor())?
            .broadcast_add(b.as_tensor())?;
        check(
            layer_norm(xt, w.as_tensor(), b.as_tensor(), eps)?,
            ln,
            &[&x, &w, &b],
        )?;
        check(
            quick_gelu(xt)?,
            (candle_nn::ops::silu(&(xt * 1.702)?)? / 1.702)?,
            &[&x],
        )?;
        check(
            add_bias(xt, b.as_tensor())?,
            xt.broadcast_add(b.as_tensor())?,
            &[&x, &b],
        )?;
        Ok(())
    }
}
