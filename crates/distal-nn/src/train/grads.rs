//! Freezing by prefix, gradient norms and clipping, and the gradient check
//! the model tests run.

use std::fmt;

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;

use super::{Result, config_err};

/// Whether the var `name` lies under `prefix`, component-wise: `encoder`
/// (or `encoder.`) matches `encoder` and `encoder.blocks.0.weight`, not
/// `encoder2.weight`. An empty prefix matches nothing.
pub fn matches_prefix(name: &str, prefix: &str) -> bool {
    if prefix.is_empty() {
        return false;
    }
    if let Some(stem) = prefix.strip_suffix('.') {
        return name.starts_with(prefix) || name == stem;
    }
    match name.strip_prefix(prefix) {
        Some(rest) => rest.is_empty() || rest.starts_with('.'),
        None => false,
    }
}

/// Splits the vars of `varmap` into (trainable, frozen), each sorted by
/// name. Frozen: the name matches one of `frozen_prefixes`, or the var is
/// not a float (an integer buffer cannot be trained).
///
/// Fails when a prefix matches no var (a typo would otherwise silently
/// train everything).
#[allow(clippy::type_complexity)]
pub fn split_trainable(
    varmap: &VarMap,
    frozen_prefixes: &[&str],
) -> Result<(Vec<(String, Var)>, Vec<(String, Var)>)> {
    let mut all: Vec<(String, Var)> = {
        let data = varmap.data().lock().expect("VarMap lock poisoned");
        data.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
    };
    all.sort_by(|a, b| a.0.cmp(&b.0));
    for p in frozen_prefixes {
        if !all.iter().any(|(n, _)| matches_prefix(n, p)) {
            let mut roots: Vec<&str> = all
                .iter()
                .map(|(n, _)| n.split('.').next().unwrap_or(n))
                .collect();
            roots.dedup();
            return Err(config_err(format!(
                "the freeze prefix `{p}` matches no parameter (top-level names: {})",
                roots.join(", ")
            )));
        }
    }
    let (frozen, trainable): (Vec<_>, Vec<_>) = all.into_iter().partition(|(n, v)| {
        !v.dtype().is_float() || frozen_prefixes.iter().any(|p| matches_prefix(n, p))
    });
    Ok((trainable, frozen))
}

/// The squared L2 norm of one tensor, accumulated in f32 (f64 for f64).
fn sq_norm(t: &Tensor) -> Result<f64> {
    let t = match t.dtype() {
        DType::F64 => t.clone(),
        _ => t.to_dtype(DType::F32)?,
    };
    let s = t
        .sqr()?
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?;
    Ok(s)
}

/// The global L2 norm `√(Σ ‖g‖²)` over all given gradients (`None`s count as
/// zero), summed in the given order.
pub fn global_norm(grads: &[Option<Tensor>]) -> Result<f64> {
    let mut s = 0f64;
    for g in grads.iter().flatten() {
        s += sq_norm(g)?;
    }
    Ok(s.sqrt())
}

/// Scales the gradients so that their global norm is at most `max_norm`
/// (by `max_norm / (norm + 1e-6)`, as torch's `clip_grad_norm_`; left alone
/// when already within). Returns the norm before clipping.
pub fn clip_by_global_norm(grads: &mut [Option<Tensor>], max_norm: f64) -> Result<f64> {
    let norm = global_norm(grads)?;
    let coef = max_norm / (norm + 1e-6);
    if norm.is_finite() && coef < 1.0 {
        for g in grads.iter_mut().flatten() {
            *g = (&*g * coef)?;
        }
    }
    Ok(norm)
}

/// What backpropagation of one loss reached, var by var (names sorted).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GradientReport {
    /// Trainable vars with a finite, non-zero gradient (as it should be).
    pub trainable_ok: Vec<String>,
    /// Trainable vars the gradient never reached (a `detach`, a non-float
    /// op, or an op without a backward pass cut them off).
    pub missing: Vec<String>,
    /// Trainable vars whose gradient is exactly zero everywhere.
    pub zero: Vec<String>,
    /// Trainable vars whose gradient holds NaN or infinity.
    pub non_finite: Vec<String>,
    /// Frozen vars the gradient reached (the model should `detach` the
    /// frozen branch, so that no backward work is spent on it).
    pub frozen_with_grad: Vec<String>,
    /// Frozen vars correctly left without a gradient.
    pub frozen_ok: Vec<String>,
}

impl GradientReport {
    /// Whether every trainable var got a finite non-zero gradient and no
    /// frozen var got any.
    pub fn is_ok(&self) -> bool {
        self.missing.is_empty()
            && self.zero.is_empty()
            && self.non_finite.is_empty()
            && self.frozen_with_grad.is_empty()
    }

    /// Panics with the full report unless [`is_ok`](Self::is_ok).
    #[track_caller]
    pub fn assert_ok(&self) {
        if !self.is_ok() {
            panic!("gradient check failed:\n{self}");
        }
    }
}

impl fmt::Display for GradientReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n_train =
            self.trainable_ok.len() + self.missing.len() + self.zero.len() + self.non_finite.len();
        writeln!(
            f,
            "{} of {} trainable vars got a non-zero gradient; {} of {} frozen vars got none",
            self.trainable_ok.len(),
            n_train,
            self.frozen_ok.len(),
            self.frozen_ok.len() + self.frozen_with_grad.len()
        )?;
        let mut list = |what: &str, names: &[String]| -> fmt::Result {
            if !names.is_empty() {
                writeln!(f, "  {what} ({}):", names.len())?;
                for n in names {
                    writeln!(f, "    {n}")?;
                }
            }
            Ok(())
        };
        list("trainable, no gradient", &self.missing)?;
        list("trainable, all-zero gradient", &self.zero)?;
        list("trainable, non-finite gradient", &self.non_finite)?;
        list("frozen, but got a gradient", &self.frozen_with_grad)
    }
}

/// Backpropagates `loss` and sorts every var of `varmap` into a
/// [`GradientReport`], with the vars under `frozen_prefixes` (see
/// [`matches_prefix`]) counted as frozen. Fails when a prefix matches no var.
pub fn gradient_report(
    varmap: &VarMap,
    frozen_prefixes: &[&str],
    loss: &Tensor,
) -> Result<GradientReport> {
    let (trainable, frozen) = split_trainable(varmap, frozen_prefixes)?;
    let grads = loss.backward()?;
    let mut r = GradientReport::default();
    for (name, var) in trainable {
        match grads.get(var.as_tensor()) {
            None => r.missing.push(name),
            Some(g) => {
                let g = g.to_dtype(DType::F64)?;
                let finite = g.abs()?.max_all()?.to_scalar::<f64>()?;
                let sq = g.sqr()?.sum_all()?.to_scalar::<f64>()?;
                if !finite.is_finite() || !sq.is_finite() {
                    r.non_finite.push(name)
                } else if finite == 0.0 {
                    r.zero.push(name)
                } else {
                    r.trainable_ok.push(name)
                }
            }
        }
    }
    for (name, var) in frozen {
        if grads.get(var.as_tensor()).is_some() {
            r.frozen_with_grad.push(name)
        } else {
            r.frozen_ok.push(name)
        }
    }
    Ok(r)
}

/// Fails unless `loss` is a single finite-or-not element; returns it as f64.
pub(crate) fn scalar_value(loss: &Tensor) -> Result<f64> {
    if loss.elem_count() != 1 {
        return Err(config_err(format!(
            "the loss must be a scalar, got shape {:?}",
            loss.dims()
        )));
    }
    Ok(loss
        .flatten_all()?
        .to_dtype(DType::F64)?
        .get(0)?
        .to_scalar::<f64>()?)
}
