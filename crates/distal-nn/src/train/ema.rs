//! Exponential moving average of the trainable weights.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;

use super::{Result, ckpt_err, config_err};

/// A shadow copy of some vars, moved towards them after every optimizer
/// step: `e ← d·e + (1-d)·θ`, starting from `e = θ` at creation (no bias
/// correction, so with `n` updates `e = dⁿθ₀ + (1-d) Σᵢ dⁿ⁻¹⁻ⁱ θᵢ`).
///
/// Shadows of half-precision vars are kept in f32 (a bf16 shadow would
/// round most updates of a 0.999 average away); others keep the var's dtype.
#[derive(Debug)]
pub struct Ema {
    decay: f64,
    names: Vec<String>,
    shadow: Vec<Tensor>,
}

fn shadow_dtype(dt: DType) -> DType {
    match dt {
        DType::BF16 | DType::F16 => DType::F32,
        other => other,
    }
}

impl Ema {
    /// A shadow of `vars`, equal to their current values.
    pub fn new(vars: &[(String, Var)], decay: f64) -> Result<Self> {
        if !(0.0..1.0).contains(&decay) {
            return Err(config_err(format!("EMA decay {decay} is not in [0, 1)")));
        }
        let mut names = Vec::with_capacity(vars.len());
        let mut shadow = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            names.push(name.clone());
            // A deep copy (a clone of the var's tensor would share storage),
            // detached: the shadow never takes part in autograd.
            shadow.push(
                var.as_tensor()
                    .to_dtype(shadow_dtype(var.dtype()))?
                    .copy()?
                    .detach(),
            );
        }
        Ok(Self {
            decay,
            names,
            shadow,
        })
    }

    /// The decay `d`.
    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// One update towards the current values of `vars` (the same vars, in
    /// the same order, as given to [`new`](Self::new)).
    pub fn update(&mut self, vars: &[(String, Var)]) -> Result<()> {
        if vars.len() != self.shadow.len() {
            return Err(config_err("EMA::update: not the vars it was made for"));
        }
        let d = self.decay;
        for (e, (_, var)) in self.shadow.iter_mut().zip(vars) {
            // Detached: an op on the var's tensor would record a backprop
            // node holding this step's operands, and each new shadow would
            // hold the previous one, so every step would keep three copies
            // of the weights alive (a leak of ~3x the model per step).
            let theta = var.as_tensor().detach().to_dtype(e.dtype())?;
            *e = ((&*e * d)? + (theta * (1.0 - d))?)?.detach();
        }
        Ok(())
    }

    /// The shadow weights by var name.
    pub fn tensors(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.names.iter().map(String::as_str).zip(&self.shadow)
    }

    /// The shadow weight of one var.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|i| &self.shadow[i])
    }

    /// Writes the shadow weights into the same-named vars of `varmap` (for
    /// evaluating or saving an EMA model); vars without a shadow (frozen
    /// ones) are left as they are. Every shadow must find its var, with the
    /// same shape.
    pub fn copy_into(&self, varmap: &VarMap) -> Result<()> {
        let data = varmap.data().lock().expect("VarMap lock poisoned");
        for (name, e) in self.tensors() {
            let var = data
                .get(name)
                .ok_or_else(|| config_err(format!("EMA::copy_into: the VarMap has no `{name}`")))?;
            if var.dims() != e.dims() {
                return Err(config_err(format!(
                    "EMA::copy_into: `{name}` has shape {:?}, the shadow {:?}",
                    var.dims(),
                    e.dims()
                )));
            }
            var.set(&e.to_dtype(var.dtype())?)?;
        }
        Ok(())
    }

    /// Exchanges the shadow and the live weights of `vars` (the vars it was
    /// made for): call once to evaluate with EMA weights, and once more to
    /// get the training weights back.
    ///
    /// With half-precision vars a round trip rounds the training weights
    /// through f32 and back, which is exact.
    pub fn swap(&mut self, vars: &[(String, Var)]) -> Result<()> {
        if vars.len() != self.shadow.len() {
            return Err(config_err("EMA::swap: not the vars it was made for"));
        }
        for (e, (_, var)) in self.shadow.iter_mut().zip(vars) {
            let live = var.as_tensor().to_dtype(e.dtype())?.copy()?.detach();
            var.set(&e.to_dtype(var.dtype())?)?;
            *e = live;
        }
        Ok(())
    }

    /// The shadow as tensors to save, by var name.
    pub(crate) fn state_tensors(&self) -> Vec<(String, Tensor)> {
        self.tensors()
            .map(|(n, t)| (n.to_string(), t.clone()))
            .collect()
    }

    /// Restores a shadow saved by [`state_tensors`](Self::state_tensors);
    /// strict on names, shapes and dtypes. `path` only names the source.
    pub(crate) fn load_state(
        &mut self,
        mut tensors: HashMap<String, Tensor>,
        path: &Path,
    ) -> Result<()> {
        let mut next = Vec::with_capacity(self.shadow.len());
        for (name, e) in self.names.iter().zip(&self.shadow) {
            let t = tensors
                .remove(name)
                .ok_or_else(|| ckpt_err(path, name, "missing EMA weight"))?;
            if t.dims() != e.dims() || t.dtype() != e.dtype() {
                return Err(ckpt_err(
                    path,
                    name,
                    format!(
                        "has shape {:?} {:?}, expected {:?} {:?}",
                        t.dims(),
                        t.dtype(),
                        e.dims(),
                        e.dtype()
                    ),
                ));
            }
            next.push(t.to_device(e.device())?);
        }
        if let Some(extra) = tensors.keys().min() {
            return Err(ckpt_err(
                path,
                extra,
                format!(
                    "{} EMA tensor(s) for vars that are not trained (e.g. this one)",
                    tensors.len()
                ),
            ));
        }
        self.shadow = next;
        Ok(())
    }
}
