//! Strict safetensors I/O for VarMaps and named tensors.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use distal_core::atomic::PendingFile;
use sha2::{Digest, Sha256};

use super::{Result, ckpt_err, io_err};

/// How many names an error lists before "…".
const LIST_MAX: usize = 8;

/// All vars of `varmap`, sorted by name.
pub(crate) fn sorted_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().expect("VarMap lock poisoned");
    let mut all: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    all
}

/// Serializes named tensors to safetensors bytes (tensors sorted by name).
pub(crate) fn to_safetensors_bytes(tensors: &[(String, Tensor)], path: &Path) -> Result<Vec<u8>> {
    let mut sorted: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    safetensors::tensor::serialize(sorted, None)
        .map_err(|e| ckpt_err(path, "safetensors", format!("cannot serialize: {e}")))
}

/// Writes `bytes` to `path` and flushes them to disk.
pub(crate) fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))?;
    Ok(())
}

/// The SHA-256 of `bytes`, in hex.
pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Parses safetensors bytes read from `path` into tensors on `device`.
pub(crate) fn parse_safetensors(
    bytes: &[u8],
    path: &Path,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load_buffer(bytes, device).map_err(|e| {
        ckpt_err(
            path,
            "safetensors",
            format!("not a valid safetensors file: {e}"),
        )
    })
}

fn list(names: &[String]) -> String {
    let mut s = names
        .iter()
        .take(LIST_MAX)
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > LIST_MAX {
        s.push_str(&format!(", … ({} in all)", names.len()));
    }
    s
}

/// Checks that `tensors` holds exactly the vars' names, with their shapes
/// and dtypes; the error lists what is missing, unexpected or mismatched.
pub(crate) fn check_matches(
    vars: &[(String, Var)],
    tensors: &HashMap<String, Tensor>,
    path: &Path,
) -> Result<()> {
    let mut missing = Vec::new();
    let mut mismatched = Vec::new();
    for (name, var) in vars {
        match tensors.get(name) {
            None => missing.push(name.clone()),
            Some(t) if t.dims() != var.dims() || t.dtype() != var.dtype() => {
                mismatched.push(format!(
                    "{name}: file {:?} {:?}, model {:?} {:?}",
                    t.dims(),
                    t.dtype(),
                    var.dims(),
                    var.dtype()
                ))
            }
            Some(_) => {}
        }
    }
    let mut unexpected: Vec<String> = tensors
        .keys()
        .filter(|k| !vars.iter().any(|(n, _)| n == *k))
        .cloned()
        .collect();
    unexpected.sort();
    if let Some(first) = mismatched.first() {
        let field = first.split(':').next().unwrap_or("").to_string();
        return Err(ckpt_err(
            path,
            field,
            format!("shape/dtype mismatch: {}", mismatched.join("; ")),
        ));
    }
    if !missing.is_empty() {
        return Err(ckpt_err(
            path,
            missing[0].clone(),
            format!(
                "{} var(s) of the model are missing from the file: {}",
                missing.len(),
                list(&missing)
            ),
        ));
    }
    if !unexpected.is_empty() {
        return Err(ckpt_err(
            path,
            unexpected[0].clone(),
            format!(
                "{} tensor(s) in the file are not vars of the model: {}",
                unexpected.len(),
                list(&unexpected)
            ),
        ));
    }
    Ok(())
}

/// Sets each var to its tensor (already checked by [`check_matches`]).
pub(crate) fn assign(vars: &[(String, Var)], tensors: &HashMap<String, Tensor>) -> Result<()> {
    for (name, var) in vars {
        var.set(&tensors[name].to_device(var.device())?)?;
    }
    Ok(())
}

/// Saves every var of `varmap` to the safetensors file `path`, atomically
/// (a temporary file beside it, renamed into place).
pub fn save_varmap(varmap: &VarMap, path: &Path) -> Result<()> {
    let tensors: Vec<(String, Tensor)> = sorted_vars(varmap)
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    let bytes = to_safetensors_bytes(&tensors, path)?;
    write_file_atomic(path, &bytes)
}

/// Writes `bytes` to `path` atomically and synced (a temporary file beside
/// it, renamed into place); an error names `path`.
pub(crate) fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let pending = PendingFile::new(path)?;
    let mut f = pending.create()?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))?;
    drop(f);
    pending.commit()?;
    Ok(())
}

/// Loads the safetensors file `path` into the vars of `varmap`, strictly:
/// the file must hold exactly the map's var names, each with the var's
/// shape and dtype, or nothing is changed and the error lists the missing,
/// unexpected or mismatched names. (candle's `VarMap::load` ignores extra
/// tensors and reports only the first problem.)
pub fn load_varmap(varmap: &VarMap, path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let vars = sorted_vars(varmap);
    let device = vars
        .first()
        .map(|(_, v)| v.device().clone())
        .unwrap_or(Device::Cpu);
    let tensors = parse_safetensors(&bytes, path, &device)?;
    check_matches(&vars, &tensors, path)?;
    assign(&vars, &tensors)
}
