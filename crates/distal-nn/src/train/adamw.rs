//! AdamW with inspectable, restorable state.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use super::{Result, ckpt_err, config_err};

/// AdamW's constant hyperparameters (the learning rate is passed per step,
/// since the schedule changes it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWParams {
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl Default for AdamWParams {
    /// candle-nn's (and torch's) defaults.
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// AdamW (Loshchilov & Hutter) with decoupled weight decay and bias
/// correction, computing exactly what `candle_nn::AdamW` computes, operation
/// for operation, so the two agree bitwise (a test checks it).
///
/// Why not candle-nn's: its moments and step counter are private, so its
/// state can be neither saved nor restored, and a resumed run would restart
/// the moments at zero — not the uninterrupted run. Here the state is the
/// step counter plus, per var, the moments `m` and `v`
/// ([`state_tensors`](Self::state_tensors) / [`load_state`](Self::load_state)).
///
/// Per step `t` (counted over all steps), for a var θ with gradient g:
/// `m ← β₁m + (1-β₁)g`, `v ← β₂v + (1-β₂)g²`,
/// `θ ← θ(1 - lr·λ) - lr · (m/(1-β₁ᵗ)) / (√(v/(1-β₂ᵗ)) + ε)`.
/// A var without a gradient in a step is left untouched (no decay either),
/// as in candle-nn. Moments have the var's dtype.
#[derive(Debug)]
pub struct AdamW {
    params: AdamWParams,
    step_t: usize,
    slots: Vec<Slot>,
}

impl AdamW {
    /// An optimizer over `vars` (named, in the order gradients will be
    /// given), with zero moments.
    pub fn new(vars: Vec<(String, Var)>, params: AdamWParams) -> Result<Self> {
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                if !var.dtype().is_float() {
                    return Err(config_err(format!(
                        "AdamW: var `{name}` has the non-float dtype {:?}",
                        var.dtype()
                    )));
                }
                let m = var.as_tensor().zeros_like()?;
                let v = var.as_tensor().zeros_like()?;
                Ok(Slot { name, var, m, v })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            params,
            step_t: 0,
            slots,
        })
    }

    /// The hyperparameters.
    pub fn params(&self) -> &AdamWParams {
        &self.params
    }

    /// Steps taken so far (the `t` of the bias correction).
    pub fn step_count(&self) -> usize {
        self.step_t
    }

    /// The names of the optimized vars, in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.slots.iter().map(|s| s.name.as_str())
    }

    /// One update with learning rate `lr`; `grads[i]` belongs to the `i`-th
    /// var given to [`new`](Self::new) (`None`: the var is skipped).
    pub fn step(&mut self, lr: f64, grads: &[Option<Tensor>]) -> Result<()> {
        if grads.len() != self.slots.len() {
            return Err(config_err(format!(
                "AdamW::step: {} gradients for {} vars",
                grads.len(),
                self.slots.len()
            )));
        }
        self.step_t += 1;
        let AdamWParams {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.params;
        let lr_lambda = lr * weight_decay;
        let scale_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for (slot, g) in self.slots.iter_mut().zip(grads) {
            let Some(g) = g else { continue };
            // The same expressions, in the same order, as candle-nn 0.11.
            let next_m = ((&slot.m * beta1)? + (g * (1.0 - beta1))?)?;
            let next_v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let next_theta = (slot.var.as_tensor() * (1f64 - lr_lambda))?;
            let adjusted_grad = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let next_theta = (next_theta - (adjusted_grad * lr)?)?;
            slot.var.set(&next_theta)?;
            slot.m = next_m;
            slot.v = next_v;
        }
        Ok(())
    }

    /// [`step`](Self::step) with the gradients looked up in a candle
    /// [`GradStore`] (as `candle_nn::Optimizer::step` takes them).
    pub fn step_store(&mut self, lr: f64, grads: &GradStore) -> Result<()> {
        let g: Vec<Option<Tensor>> = self
            .slots
            .iter()
            .map(|s| grads.get(s.var.as_tensor()).cloned())
            .collect();
        self.step(lr, &g)
    }

    /// The moments as named tensors, `m.<var>` and `v.<var>`.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.push((format!("m.{}", s.name), s.m.clone()));
            out.push((format!("v.{}", s.name), s.v.clone()));
        }
        out
    }

    /// Restores the state saved by [`state_tensors`](Self::state_tensors)
    /// and [`step_count`](Self::step_count). Strict: every moment must be
    /// there with its var's shape and dtype, and nothing else; `path` only
    /// names the source in errors.
    pub fn load_state(
        &mut self,
        step_t: usize,
        mut tensors: HashMap<String, Tensor>,
        path: &Path,
    ) -> Result<()> {
        let mut next = Vec::with_capacity(self.slots.len());
        for s in &self.slots {
            let mut take = |key: String| -> Result<Tensor> {
                let t = tensors
                    .remove(&key)
                    .ok_or_else(|| ckpt_err(path, &key, "missing optimizer moment"))?;
                if t.dims() != s.var.dims() || t.dtype() != s.var.dtype() {
                    return Err(ckpt_err(
                        path,
                        &key,
                        format!(
                            "has shape {:?} {:?}, the var has {:?} {:?}",
                            t.dims(),
                            t.dtype(),
                            s.var.dims(),
                            s.var.dtype()
                        ),
                    ));
                }
                Ok(t.to_device(s.var.device())?)
            };
            let m = take(format!("m.{}", s.name))?;
            let v = take(format!("v.{}", s.name))?;
            next.push((m, v));
        }
        if let Some(extra) = tensors.keys().min() {
            return Err(ckpt_err(
                path,
                extra,
                format!(
                    "{} tensor(s) for vars that are not trained (e.g. this one)",
                    tensors.len()
                ),
            ));
        }
        for (s, (m, v)) in self.slots.iter_mut().zip(next) {
            s.m = m;
            s.v = v;
        }
        self.step_t = step_t;
        Ok(())
    }
}
