//! State and action normalisation with a checkpoint's statistics.
//!
//! LeRobot saves them with the processor pipelines:
//! `policy_preprocessor.json` names a `normalizer_processor` step whose
//! `state_file` (`.safetensors`) holds `"{feature}.{stat}"` tensors, and
//! whose `norm_map` gives the mode per feature type (pi0.5: QUANTILES for
//! STATE and ACTION). openpi saves `assets/<id>/norm_stats.json`
//! (`{"norm_stats": {"state": {...}, "actions": {...}}}`).
//!
//! LeRobot's maps (eps = its config's `eps`, 1e-8 by default):
//! MEAN_STD `(x − mean)/(std + eps)`, inverse `x·std + mean`;
//! MIN_MAX `2(x − min)/(max − min) − 1`; QUANTILES `2(x − q01)/(q99 − q01) − 1`
//! (QUANTILE10 with q10/q90); a zero range is replaced by eps. openpi's
//! quantile map is `2(x − q01)/(q99 − q01 + 1e-6) − 1`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Device;

use super::{Result, format_err, io_err};

/// A normalisation mode (LeRobot's `NormalizationMode` names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    /// No change.
    Identity,
    /// `(x − mean)/(std + eps)`.
    MeanStd,
    /// `[min, max] → [-1, 1]`.
    MinMax,
    /// `[q01, q99] → [-1, 1]`.
    Quantiles,
    /// `[q10, q90] → [-1, 1]`.
    Quantile10,
}

impl NormMode {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "IDENTITY" => Self::Identity,
            "MEAN_STD" => Self::MeanStd,
            "MIN_MAX" => Self::MinMax,
            "QUANTILES" => Self::Quantiles,
            "QUANTILE10" => Self::Quantile10,
            _ => return None,
        })
    }

    fn stats(self) -> (&'static str, &'static str) {
        match self {
            Self::Identity => ("", ""),
            Self::MeanStd => ("mean", "std"),
            Self::MinMax => ("min", "max"),
            Self::Quantiles => ("q01", "q99"),
            Self::Quantile10 => ("q10", "q90"),
        }
    }
}

/// One feature's map.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureNorm {
    /// The mode.
    pub mode: NormMode,
    /// The first statistic (mean, min, q01 or q10) per dimension.
    pub a: Vec<f32>,
    /// The second statistic (std, max, q99 or q90) per dimension.
    pub b: Vec<f32>,
    /// The epsilon.
    pub eps: f32,
    /// openpi's quantile variant (`+1e-6` in the range, no zero check).
    pub openpi: bool,
}

impl FeatureNorm {
    /// Normalises `x` in place (its first `a.len()` dims; more are left alone).
    pub fn normalize(&self, x: &mut [f32]) {
        for (i, v) in x.iter_mut().enumerate().take(self.a.len()) {
            let (a, b) = (self.a[i], self.b[i]);
            *v = match self.mode {
                NormMode::Identity => *v,
                NormMode::MeanStd => (*v - a) / (b + self.eps),
                _ if self.openpi => 2.0 * (*v - a) / (b - a + 1e-6) - 1.0,
                _ => {
                    let d = if b - a == 0.0 { self.eps } else { b - a };
                    2.0 * (*v - a) / d - 1.0
                }
            };
        }
    }

    /// The inverse of [`Self::normalize`], in place.
    pub fn unnormalize(&self, x: &mut [f32]) {
        for (i, v) in x.iter_mut().enumerate().take(self.a.len()) {
            let (a, b) = (self.a[i], self.b[i]);
            *v = match self.mode {
                NormMode::Identity => *v,
                NormMode::MeanStd => *v * b + a,
                _ if self.openpi => (*v + 1.0) / 2.0 * (b - a + 1e-6) + a,
                _ => {
                    let d = if b - a == 0.0 { self.eps } else { b - a };
                    (*v + 1.0) * d / 2.0 + a
                }
            };
        }
    }
}

/// The state and action maps of a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    /// Where they came from.
    pub source: PathBuf,
    /// `observation.state`.
    pub state: Option<FeatureNorm>,
    /// `action`.
    pub action: FeatureNorm,
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    serde_json::from_str(&text).map_err(|e| format_err(path, "json", e.to_string()))
}

/// What a LeRobot (un)normalizer step holds.
struct LeRobotStep {
    eps: f32,
    modes: HashMap<String, NormMode>,
    stats: HashMap<String, Vec<f32>>,
    stats_path: PathBuf,
}

/// The `normalizer_processor` / `unnormalizer_processor` step of a LeRobot
/// pipeline file: its eps, norm map and stats file.
fn lerobot_step(dir: &Path, file: &str, registry: &str) -> Result<LeRobotStep> {
    let path = dir.join(file);
    if !path.is_file() {
        return Err(format_err(
            &path,
            "file",
            "not found: pi0.5 needs the checkpoint's normalisation statistics (LeRobot's \
             policy_preprocessor.json / policy_postprocessor.json and their .safetensors)",
        ));
    }
    let v = read_json(&path)?;
    let steps = v
        .get("steps")
        .and_then(|s| s.as_array())
        .ok_or_else(|| format_err(&path, "steps", "missing"))?;
    let step = steps
        .iter()
        .find(|s| s.get("registry_name").and_then(|r| r.as_str()) == Some(registry))
        .ok_or_else(|| format_err(&path, "steps", format!("no `{registry}` step")))?;
    let cfg = step
        .get("config")
        .ok_or_else(|| format_err(&path, "config", "missing"))?;
    let eps = cfg.get("eps").and_then(|e| e.as_f64()).unwrap_or(1e-8) as f32;
    let norm_map = cfg
        .get("norm_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| format_err(&path, "norm_map", "missing"))?;
    let mut modes = HashMap::new();
    for (k, m) in norm_map {
        let mode = m.as_str().and_then(NormMode::parse).ok_or_else(|| {
            format_err(&path, format!("norm_map.{k}"), format!("unknown mode {m}"))
        })?;
        modes.insert(k.clone(), mode);
    }
    let state_file = step
        .get("state_file")
        .and_then(|s| s.as_str())
        .ok_or_else(|| format_err(&path, "state_file", "missing: the step has no statistics"))?;
    let stats_path = dir.join(state_file);
    if !stats_path.is_file() {
        return Err(format_err(
            &stats_path,
            "file",
            "not found (named by the pipeline's state_file)",
        ));
    }
    let tensors = candle_core::safetensors::load(&stats_path, &Device::Cpu)
        .map_err(|e| format_err(&stats_path, "safetensors", e.to_string()))?;
    let mut stats = HashMap::new();
    for (k, t) in tensors {
        let v = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| format_err(&stats_path, &k, e.to_string()))?;
        stats.insert(k, v);
    }
    Ok(LeRobotStep {
        eps,
        modes,
        stats,
        stats_path,
    })
}

fn feature(
    key: &str,
    mode: NormMode,
    eps: f32,
    stats: &HashMap<String, Vec<f32>>,
    path: &Path,
) -> Result<FeatureNorm> {
    if mode == NormMode::Identity {
        return Ok(FeatureNorm {
            mode,
            a: Vec::new(),
            b: Vec::new(),
            eps,
            openpi: false,
        });
    }
    let (sa, sb) = mode.stats();
    let get = |s: &str| {
        stats.get(&format!("{key}.{s}")).cloned().ok_or_else(|| {
            format_err(
                path,
                format!("{key}.{s}"),
                format!("missing ({mode:?} needs it)"),
            )
        })
    };
    let (a, b) = (get(sa)?, get(sb)?);
    if a.len() != b.len() {
        return Err(format_err(
            path,
            key,
            format!("{sa} has {} dims, {sb} {}", a.len(), b.len()),
        ));
    }
    Ok(FeatureNorm {
        mode,
        a,
        b,
        eps,
        openpi: false,
    })
}

impl Normalizer {
    /// From a LeRobot checkpoint directory: the state map from
    /// `policy_preprocessor.json`, the action map from
    /// `policy_postprocessor.json` (its unnormalizer).
    pub fn from_lerobot_dir(dir: &Path) -> Result<Self> {
        let pre = lerobot_step(dir, "policy_preprocessor.json", "normalizer_processor")?;
        let state = match pre.modes.get("STATE") {
            Some(&m)
                if pre
                    .stats
                    .keys()
                    .any(|k| k.starts_with("observation.state.")) =>
            {
                Some(feature(
                    "observation.state",
                    m,
                    pre.eps,
                    &pre.stats,
                    &pre.stats_path,
                )?)
            }
            _ => None,
        };
        let post = lerobot_step(dir, "policy_postprocessor.json", "unnormalizer_processor")?;
        let amode = *post.modes.get("ACTION").ok_or_else(|| {
            format_err(
                dir.join("policy_postprocessor.json"),
                "norm_map.ACTION",
                "missing",
            )
        })?;
        let action = feature("action", amode, post.eps, &post.stats, &post.stats_path)?;
        Ok(Self {
            source: dir.to_path_buf(),
            state,
            action,
        })
    }

    /// From openpi's `norm_stats.json` with quantile (`use_quantiles`) or
    /// mean/std maps.
    pub fn from_openpi_json(path: &Path, use_quantiles: bool) -> Result<Self> {
        if !path.is_file() {
            return Err(format_err(
                path,
                "file",
                "not found: pi0.5 needs the checkpoint's norm_stats.json",
            ));
        }
        let v = read_json(path)?;
        let ns = v
            .get("norm_stats")
            .ok_or_else(|| format_err(path, "norm_stats", "missing"))?;
        let vec = |key: &str, stat: &str| -> Result<Vec<f32>> {
            ns.get(key)
                .and_then(|k| k.get(stat))
                .and_then(|a| a.as_array())
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_f64())
                        .map(|x| x as f32)
                        .collect()
                })
                .ok_or_else(|| format_err(path, format!("norm_stats.{key}.{stat}"), "missing"))
        };
        let one = |key: &str| -> Result<FeatureNorm> {
            let (mode, sa, sb) = if use_quantiles {
                (NormMode::Quantiles, "q01", "q99")
            } else {
                (NormMode::MeanStd, "mean", "std")
            };
            Ok(FeatureNorm {
                mode,
                a: vec(key, sa)?,
                b: vec(key, sb)?,
                eps: 1e-6,
                openpi: true,
            })
        };
        Ok(Self {
            source: path.to_path_buf(),
            state: ns.get("state").map(|_| one("state")).transpose()?,
            action: one("actions")?,
        })
    }

    /// The normalised state (unchanged without a state map).
    pub fn normalize_state(&self, state: &[f32]) -> Vec<f32> {
        let mut s = state.to_vec();
        if let Some(n) = &self.state {
            n.normalize(&mut s);
        }
        s
    }

    /// Unnormalises action rows of width `dim` in place.
    pub fn unnormalize_actions(&self, actions: &mut [f32], dim: usize) {
        for row in actions.chunks_exact_mut(dim.max(1)) {
            self.action.unnormalize(row);
        }
    }
}
