//! From a client's observation map to a policy's inputs: key renames, image
//! resize with padding, state normalisation, the prompt, and per-request
//! conditioning overrides; and from a policy's actions back to the reply.
//!
//! The defaults fit openpi's LIBERO client (`observation/image`,
//! `observation/wrist_image`, `observation/state`, `prompt`) and distal's
//! own `distal sim eval` client (which adds `observation/wrist_image_right`
//! for the benchmark's second wrist camera).

use distal_nn::image::{Padding, resize_with_pad};
use distal_nn::tokenizer::AdvantageLabel;
use serde::{Deserialize, Serialize};

use crate::codec::{Dtype, Map, NdArray, Value};

/// What a policy needs from each observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputSpec {
    /// Cameras, in the policy's order.
    pub cameras: usize,
    /// Square image side the policy takes.
    pub image_size: usize,
    /// How a non-square image is padded to that square (the rule of the
    /// stack the policy was trained with).
    pub padding: Padding,
    /// State dimension.
    pub state_dim: usize,
}

/// Normalisation statistics, as openpi's `norm_stats.json` holds them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NormStats {
    /// `z`: `(x − mean) / (std + 1e-6)`; `quantile`: `(x − q01) / (q99 − q01 + 1e-6)·2 − 1`.
    pub mode: NormMode,
    /// Means (z mode).
    pub mean: Vec<f32>,
    /// Standard deviations (z mode).
    pub std: Vec<f32>,
    /// 1% quantiles (quantile mode).
    pub q01: Vec<f32>,
    /// 99% quantiles (quantile mode).
    pub q99: Vec<f32>,
}

/// How [`NormStats`] are applied.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// Mean and standard deviation (openpi's default).
    #[default]
    Z,
    /// The 1% and 99% quantiles (openpi's pi0.5 configs).
    Quantile,
}

impl NormStats {
    fn dims(&self) -> usize {
        match self.mode {
            NormMode::Z => self.mean.len(),
            NormMode::Quantile => self.q01.len(),
        }
    }

    fn check(&self, what: &str) -> Result<(), String> {
        let ok = match self.mode {
            NormMode::Z => self.mean.len() == self.std.len(),
            NormMode::Quantile => self.q01.len() == self.q99.len(),
        };
        if !ok || self.dims() == 0 {
            return Err(format!(
                "{what}: the statistics must be non-empty and of equal length"
            ));
        }
        let all = [&self.mean, &self.std, &self.q01, &self.q99];
        if all.iter().any(|v| v.iter().any(|x| !x.is_finite())) {
            return Err(format!("{what}: every statistic must be finite"));
        }
        Ok(())
    }

    /// Normalises the first `dims()` entries of `x` in place (the rest pass).
    pub fn normalize(&self, x: &mut [f32]) {
        for (i, v) in x.iter_mut().enumerate().take(self.dims()) {
            *v = match self.mode {
                NormMode::Z => (*v - self.mean[i]) / (self.std[i] + 1e-6),
                NormMode::Quantile => {
                    (*v - self.q01[i]) / (self.q99[i] - self.q01[i] + 1e-6) * 2.0 - 1.0
                }
            };
        }
    }

    /// The inverse of [`NormStats::normalize`], per row of width `dim`.
    pub fn unnormalize(&self, x: &mut [f32], dim: usize) {
        for row in x.chunks_mut(dim.max(1)) {
            for (i, v) in row.iter_mut().enumerate().take(self.dims()) {
                *v = match self.mode {
                    NormMode::Z => *v * (self.std[i] + 1e-6) + self.mean[i],
                    NormMode::Quantile => {
                        (*v + 1.0) / 2.0 * (self.q99[i] - self.q01[i] + 1e-6) + self.q01[i]
                    }
                };
            }
        }
    }
}

/// The observation mapping (the `[mapping]` table of the serve config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MappingConfig {
    /// Renames applied first: client key → the key used below.
    pub rename: std::collections::BTreeMap<String, String>,
    /// One key per policy camera, in the policy's order (cut to the policy's
    /// camera count). Images are `(H, W, 3)` (or `(3, H, W)`) uint8, or
    /// floats in [0, 1] or [-1, 1] (see `float_images`).
    pub images: Vec<String>,
    /// What to do when a camera's key is absent: `error`, or `zeros` (a
    /// black image, as openpi's LIBERO transform does for missing views).
    pub missing_image: MissingImage,
    /// Range of float images: `unit` ([0, 1]) or `signed` ([-1, 1]).
    pub float_images: FloatRange,
    /// The state key.
    pub state: String,
    /// The prompt key (a str). Absent: `default_prompt`.
    pub prompt: String,
    /// The prompt when the request carries none (None: the key is required).
    pub default_prompt: Option<String>,
    /// State normalisation (None: the state is passed as sent).
    pub state_norm: Option<NormStats>,
    /// Action unnormalisation (None: actions as the policy gives them).
    pub action_norm: Option<NormStats>,
    /// Keep the first `action_dim` action dimensions (openpi's LIBERO
    /// output keeps 7). None: all.
    pub action_dim: Option<usize>,
    /// Per-request override of the CFG weight (a number).
    pub cfg_weight_key: String,
    /// Per-request override of the advantage label (`positive`,
    /// `negative` or `none`).
    pub label_key: String,
}

/// See [`MappingConfig::missing_image`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissingImage {
    /// A missing camera key is an error.
    #[default]
    Error,
    /// A missing camera is a black image.
    Zeros,
}

/// See [`MappingConfig::float_images`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FloatRange {
    /// Floats in [0, 1].
    #[default]
    Unit,
    /// Floats in [-1, 1].
    Signed,
}

impl Default for MappingConfig {
    fn default() -> Self {
        Self {
            rename: Default::default(),
            images: vec![
                "observation/image".into(),
                "observation/wrist_image".into(),
                "observation/wrist_image_right".into(),
            ],
            missing_image: MissingImage::Error,
            float_images: FloatRange::Unit,
            state: "observation/state".into(),
            prompt: "prompt".into(),
            default_prompt: None,
            state_norm: None,
            action_norm: None,
            action_dim: None,
            cfg_weight_key: "distal/cfg_weight".into(),
            label_key: "distal/advantage".into(),
        }
    }
}

/// Advantage conditioning and guidance of one request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditioning {
    /// CFG weight (1 = conditional only).
    pub cfg_weight: f64,
    /// Label appended to the prompt (None: the plain instruction).
    pub label: Option<AdvantageLabel>,
}

impl Default for Conditioning {
    fn default() -> Self {
        Self {
            cfg_weight: 1.0,
            label: None,
        }
    }
}

/// Parses `positive`, `negative` or `none`.
pub fn parse_label(s: &str) -> Result<Option<AdvantageLabel>, String> {
    match s.to_ascii_lowercase().as_str() {
        "positive" | "pos" => Ok(Some(AdvantageLabel::Positive)),
        "negative" | "neg" => Ok(Some(AdvantageLabel::Negative)),
        "none" | "" => Ok(None),
        _ => Err(format!(
            "advantage label {s:?}: expected positive, negative or none"
        )),
    }
}

/// One observation, ready for the policy.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyInput {
    /// Images `(cameras, 3, S, S)` in [-1, 1], row-major (empty when the
    /// policy takes none).
    pub images: Vec<f32>,
    /// The state, normalised.
    pub state: Vec<f32>,
    /// The task instruction (without the advantage label).
    pub prompt: String,
    /// Conditioning.
    pub cond: Conditioning,
}

/// Why an observation was not mapped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MapError {
    /// Not what the mapping expects (a missing key, a wrong type, dtype or
    /// shape): the server sends the error frame and closes, as openpi does.
    #[error("{0}")]
    Malformed(String),
    /// Well-formed, but with values no policy should act on (NaN, ±inf, or
    /// a state far outside the range its statistics describe): the server
    /// sends the error frame and keeps the connection open.
    #[error("{0}")]
    Rejected(String),
}

impl From<String> for MapError {
    fn from(msg: String) -> Self {
        MapError::Malformed(msg)
    }
}

/// How far outside its statistics' band a state value may lie: normalised
/// so that the band (q01..q99, min..max, or mean ± std) is [-1, 1], a value
/// must be within ±`STATE_LIMIT`. Real readings stay far inside it; a
/// sensor fault (1e38) or a unit mix-up does not.
pub const STATE_LIMIT: f64 = 100.0;

/// The band of state values a policy's normalisation statistics describe:
/// per dimension, the values that normalise to -1 (`lo`) and +1 (`hi`).
#[derive(Debug, Clone, PartialEq)]
pub struct StateRange {
    /// Which statistics, for error messages (e.g. "q01..q99 of
    /// policy_preprocessor_step_0_normalizer_processor.safetensors").
    pub source: String,
    /// Per dimension, the value normalised to -1.
    pub lo: Vec<f32>,
    /// Per dimension, the value normalised to +1.
    pub hi: Vec<f32>,
}

impl StateRange {
    /// The band of [`NormStats`]: q01..q99, or mean ± std.
    pub fn from_stats(n: &NormStats, source: &str) -> Self {
        let (lo, hi, what) = match n.mode {
            NormMode::Z => (
                n.mean.iter().zip(&n.std).map(|(m, s)| m - s).collect(),
                n.mean.iter().zip(&n.std).map(|(m, s)| m + s).collect(),
                "mean ± std",
            ),
            NormMode::Quantile => (n.q01.clone(), n.q99.clone(), "q01..q99"),
        };
        Self {
            source: format!("{what} of {source}"),
            lo,
            hi,
        }
    }

    /// Checks the first `lo.len()` values of `x` (the state under `key`).
    pub fn check(&self, key: &str, x: &[f32]) -> Result<(), MapError> {
        for (i, &v) in x.iter().enumerate().take(self.lo.len()) {
            let (lo, hi) = (f64::from(self.lo[i]), f64::from(self.hi[i]));
            let mid = (lo + hi) / 2.0;
            // A zero-width band (a constant dimension) still allows ±1e-6.
            let half = ((hi - lo) / 2.0).abs().max(1e-6);
            let (min, max) = (mid - STATE_LIMIT * half, mid + STATE_LIMIT * half);
            if !(min..=max).contains(&f64::from(v)) {
                return Err(MapError::Rejected(format!(
                    "{key:?}[{i}] = {v:e} is out of range: it must lie in [{min:.6e}, {max:.6e}], \
                     within {STATE_LIMIT} half-widths of the centre of the band [{}, {}] \
                     ({})",
                    self.lo[i], self.hi[i], self.source
                )));
            }
        }
        Ok(())
    }
}

/// `Ok` when every value is finite; else a rejection naming `key` and the
/// first bad element.
fn check_finite(key: &str, what: &str, x: &[f32]) -> Result<(), MapError> {
    match x.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(MapError::Rejected(format!(
            "{key:?}: {what} element {i} is {} (every value must be finite)",
            x[i]
        ))),
    }
}

/// A validated mapping for one policy.
#[derive(Debug, Clone)]
pub struct Mapping {
    cfg: MappingConfig,
    spec: Option<InputSpec>,
    defaults: Conditioning,
    /// The band of the mapping's own `state_norm` (checked on the raw state).
    raw_state_range: Option<StateRange>,
    /// The band of the policy's own statistics (checked on the state the
    /// policy gets, after `state_norm`).
    policy_state_range: Option<StateRange>,
}

impl Mapping {
    /// Checks `cfg` against the policy's inputs (`None`: a policy that reads
    /// nothing, such as the constant one, for which only the overrides are
    /// parsed).
    pub fn new(
        cfg: MappingConfig,
        spec: Option<InputSpec>,
        defaults: Conditioning,
    ) -> Result<Self, String> {
        if let Some(s) = spec {
            if cfg.images.len() < s.cameras {
                return Err(format!(
                    "mapping: the policy has {} cameras but mapping.images names {}",
                    s.cameras,
                    cfg.images.len()
                ));
            }
            if s.image_size == 0 {
                return Err("mapping: the policy's image size is 0".into());
            }
        }
        if let Some(n) = &cfg.state_norm {
            n.check("mapping.state_norm")?;
        }
        if let Some(n) = &cfg.action_norm {
            n.check("mapping.action_norm")?;
        }
        if cfg.action_dim == Some(0) {
            return Err("mapping.action_dim must be at least 1".into());
        }
        let raw_state_range = cfg
            .state_norm
            .as_ref()
            .map(|n| StateRange::from_stats(n, "mapping.state_norm"));
        Ok(Self {
            cfg,
            spec,
            defaults,
            raw_state_range,
            policy_state_range: None,
        })
    }

    /// Also checks the state the policy gets against the band of the
    /// policy's own statistics (see [`STATE_LIMIT`]).
    pub fn with_policy_state_range(mut self, range: Option<StateRange>) -> Self {
        self.policy_state_range = range;
        self
    }

    /// The configuration.
    pub fn config(&self) -> &MappingConfig {
        &self.cfg
    }

    /// The server-wide conditioning.
    pub fn defaults(&self) -> Conditioning {
        self.defaults
    }

    fn lookup<'a>(&self, obs: &'a Map, key: &str) -> Option<&'a Value> {
        // A client key renamed to `key` wins over a literal `key`.
        self.cfg
            .rename
            .iter()
            .filter(|(_, to)| to.as_str() == key)
            .find_map(|(from, _)| obs.get(from))
            .or_else(|| obs.get(key))
    }

    /// The request's conditioning: the server's, unless overridden.
    pub fn conditioning(&self, obs: &Map) -> Result<Conditioning, String> {
        let mut c = self.defaults;
        if let Some(v) = self.lookup(obs, &self.cfg.cfg_weight_key) {
            let w = v.as_f64().ok_or_else(|| {
                format!(
                    "{:?} must be a number, got {}",
                    self.cfg.cfg_weight_key,
                    v.kind()
                )
            })?;
            if !w.is_finite() {
                return Err(format!("{:?} must be finite", self.cfg.cfg_weight_key));
            }
            c.cfg_weight = w;
        }
        if let Some(v) = self.lookup(obs, &self.cfg.label_key) {
            let s = match v {
                Value::Str(s) => s.as_str(),
                Value::Nil => "none",
                o => {
                    return Err(format!(
                        "{:?} must be a str, got {}",
                        self.cfg.label_key,
                        o.kind()
                    ));
                }
            };
            c.label = parse_label(s)?;
        }
        Ok(c)
    }

    /// Maps one observation. Float arrays must be finite, float images in
    /// their declared range and the state within [`STATE_LIMIT`] of its
    /// statistics' band ([`MapError::Rejected`] otherwise).
    pub fn apply(&self, obs: &Map) -> Result<PolicyInput, MapError> {
        let cond = self.conditioning(obs)?;
        let Some(spec) = self.spec else {
            return Ok(PolicyInput {
                images: Vec::new(),
                state: Vec::new(),
                prompt: String::new(),
                cond,
            });
        };
        let s = spec.image_size;
        let mut images = Vec::with_capacity(spec.cameras * 3 * s * s);
        for key in self.cfg.images.iter().take(spec.cameras) {
            match self.lookup(obs, key) {
                Some(Value::Array(a)) => {
                    check_float_image(key, a, self.cfg.float_images)?;
                    images.extend(
                        image_chw(a, s, spec.padding, self.cfg.float_images)
                            .map_err(|e| format!("{key:?}: {e}"))?,
                    )
                }
                Some(o) => {
                    return Err(format!("{key:?} must be an image array, got {}", o.kind()).into());
                }
                None if self.cfg.missing_image == MissingImage::Zeros => {
                    // Black in [-1, 1].
                    images.extend(std::iter::repeat_n(-1.0f32, 3 * s * s));
                }
                None => return Err(missing(obs, key).into()),
            }
        }
        let key = &self.cfg.state;
        let mut state = match self.lookup(obs, key) {
            Some(Value::Array(a)) => {
                if a.dtype() == Dtype::Bool {
                    return Err(format!("{key:?}: state must be numeric, got bool").into());
                }
                a.to_f32().map_err(|e| format!("{key:?}: {e}"))?
            }
            Some(Value::List(items)) => items
                .iter()
                .map(|v| v.as_f64().map(|x| x as f32))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| format!("{key:?}: a list of numbers expected"))?,
            Some(o) => {
                return Err(format!("{key:?} must be a float array, got {}", o.kind()).into());
            }
            None => return Err(missing(obs, key).into()),
        };
        if state.len() != spec.state_dim {
            return Err(format!(
                "{key:?} has {} values, the policy takes {}",
                state.len(),
                spec.state_dim
            )
            .into());
        }
        check_finite(key, "state", &state)?;
        if let Some(r) = &self.raw_state_range {
            r.check(key, &state)?;
        }
        if let Some(n) = &self.cfg.state_norm {
            n.normalize(&mut state);
        }
        if let Some(r) = &self.policy_state_range {
            r.check(key, &state)?;
        }
        let prompt = match (self.lookup(obs, &self.cfg.prompt), &self.cfg.default_prompt) {
            (Some(Value::Str(p)), _) => p.clone(),
            (Some(Value::Bin(b)), _) => String::from_utf8(b.clone())
                .map_err(|_| format!("{:?} is not UTF-8", self.cfg.prompt))?,
            (Some(o), _) => {
                return Err(
                    format!("{:?} must be a str, got {}", self.cfg.prompt, o.kind()).into(),
                );
            }
            (None, Some(d)) => d.clone(),
            (None, None) => return Err(missing(obs, &self.cfg.prompt).into()),
        };
        Ok(PolicyInput {
            images,
            state,
            prompt,
            cond,
        })
    }

    /// A policy's chunk `(H, D)` → the reply's `actions` array: cut to
    /// `action_dim` and unnormalised. Every action sent must be finite
    /// ([`MapError::Rejected`] otherwise: a robot would execute it).
    pub fn actions(&self, h: usize, d: usize, mut values: Vec<f32>) -> Result<NdArray, MapError> {
        if h.checked_mul(d) != Some(values.len()) || d == 0 {
            return Err(format!(
                "the policy returned {} values for a ({h}, {d}) chunk",
                values.len()
            )
            .into());
        }
        if let Some(n) = &self.cfg.action_norm {
            n.unnormalize(&mut values, d);
        }
        let keep = self.cfg.action_dim.unwrap_or(d).min(d);
        if keep != d {
            values = values
                .chunks(d.max(1))
                .flat_map(|r| r[..keep].to_vec())
                .collect();
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(MapError::Rejected(format!(
                "the policy's action chunk is not finite ({} at step {}, dimension {}); \
                 nothing was sent to execute",
                values[i],
                i / keep,
                i % keep
            )));
        }
        NdArray::from_f32(vec![h, keep], &values).map_err(|e| MapError::Malformed(e.to_string()))
    }
}

fn missing(obs: &Map, key: &str) -> String {
    let keys: Vec<&str> = obs.keys().collect();
    format!("missing key {key:?} (the observation has {keys:?})")
}

/// A float image must be finite and in its declared range (with a margin
/// of 1% of the range for rounding); integer images always are.
fn check_float_image(key: &str, a: &NdArray, range: FloatRange) -> Result<(), MapError> {
    if !matches!(a.dtype(), Dtype::F16 | Dtype::F32 | Dtype::F64) {
        return Ok(());
    }
    let v = a.to_f32().map_err(|e| format!("{key:?}: {e}"))?;
    check_finite(key, "image", &v)?;
    let (lo, hi, name) = match range {
        FloatRange::Unit => (0.0f32, 1.0f32, "unit"),
        FloatRange::Signed => (-1.0, 1.0, "signed"),
    };
    let margin = (hi - lo) * 0.01;
    if let Some(i) = v.iter().position(|&x| x < lo - margin || x > hi + margin) {
        return Err(MapError::Rejected(format!(
            "{key:?}: image element {i} is {}, outside [{lo}, {hi}] \
             (mapping.float_images = \"{name}\"; send uint8 images, or floats in that range)",
            v[i]
        )));
    }
    Ok(())
}

/// An image array → `3 × S × S` floats in [-1, 1]: HWC or CHW, uint8 or
/// float, resized with padding to a square of side `s` (keep the aspect
/// ratio, bilinear, the border as `pad` says; see [`distal_nn::image`]).
pub fn image_chw(
    a: &NdArray,
    s: usize,
    pad: Padding,
    range: FloatRange,
) -> Result<Vec<f32>, String> {
    let shape = a.shape();
    let (h, w, hwc) = match shape {
        [h, w, 3] => (*h, *w, true),
        [3, h, w] => (*h, *w, false),
        _ => {
            return Err(format!(
                "image shape {shape:?}: expected (H, W, 3) or (3, H, W)"
            ));
        }
    };
    if h == 0 || w == 0 {
        return Err(format!("image shape {shape:?} is empty"));
    }
    // Pixel values in [0, 255] (floats scaled), read at (y, x, c).
    let vals: Vec<f32> = match a.dtype() {
        Dtype::U8 => a.data().iter().map(|&b| f32::from(b)).collect(),
        Dtype::F16 | Dtype::F32 | Dtype::F64 => {
            let v = a.to_f32().map_err(|e| e.to_string())?;
            match range {
                FloatRange::Unit => v.into_iter().map(|x| x * 255.0).collect(),
                FloatRange::Signed => v.into_iter().map(|x| (x + 1.0) * 127.5).collect(),
            }
        }
        d => return Err(format!("image dtype {d}: expected uint8 or float")),
    };
    let px = |y: usize, x: usize, c: usize| -> f32 {
        if hwc {
            vals[(y * w + x) * 3 + c]
        } else {
            vals[(c * h + y) * w + x]
        }
    };
    Ok(resize_with_pad(px, h, w, s, pad))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> InputSpec {
        InputSpec {
            cameras: 2,
            image_size: 4,
            padding: Padding::Openpi,
            state_dim: 3,
        }
    }

    fn obs(img: NdArray) -> Map {
        let mut m = Map::new();
        m.insert("observation/image", Value::Array(img.clone()));
        m.insert("observation/wrist_image", Value::Array(img));
        m.insert(
            "observation/state",
            Value::Array(NdArray::from_f32(vec![3], &[1.0, 2.0, 3.0]).unwrap()),
        );
        m.insert("prompt", Value::Str("pick up the block".into()));
        m
    }

    #[test]
    fn libero_keys_map_to_inputs() {
        let m = Mapping::new(
            MappingConfig::default(),
            Some(spec()),
            Conditioning::default(),
        )
        .unwrap();
        let img = NdArray::from_u8(vec![4, 4, 3], vec![255; 48]).unwrap();
        let p = m.apply(&obs(img)).unwrap();
        assert_eq!(p.images.len(), 2 * 3 * 16);
        assert!(p.images.iter().all(|&v| (v - 1.0).abs() < 1e-6));
        assert_eq!(p.state, vec![1.0, 2.0, 3.0]);
        assert_eq!(p.prompt, "pick up the block");
        assert_eq!(p.cond, Conditioning::default());
    }

    #[test]
    fn images_of_every_layout_and_dtype_resize_as_the_image_module() {
        // An 8 high × 4 wide image as HWC bytes and as CHW floats in [0, 1]:
        // both become what `distal_nn::image` makes of its bytes.
        let (h, w) = (8, 4);
        let hwc: Vec<u8> = (0..h * w * 3).map(|i| (i * 37 % 256) as u8).collect();
        let want = distal_nn::image::rgb8_to_chw_padded(&hwc, w, h, 4, Padding::Openpi);
        let bytes = NdArray::from_u8(vec![h, w, 3], hwc.clone()).unwrap();
        assert_eq!(
            image_chw(&bytes, 4, Padding::Openpi, FloatRange::Unit).unwrap(),
            want
        );
        // LeRobot's rule: the same pixels, a border of -3.
        let lerobot = distal_nn::image::rgb8_to_chw_padded(&hwc, w, h, 4, Padding::LeRobot);
        assert_ne!(lerobot, want);
        assert_eq!(
            image_chw(&bytes, 4, Padding::LeRobot, FloatRange::Unit).unwrap(),
            lerobot
        );
        let chw: Vec<f32> = (0..3)
            .flat_map(|c| (0..h * w).map(move |p| (c, p)))
            .map(|(c, p)| f32::from(hwc[p * 3 + c]) / 255.0)
            .collect();
        let floats = NdArray::from_f32(vec![3, h, w], &chw).unwrap();
        let got = image_chw(&floats, 4, Padding::Openpi, FloatRange::Unit).unwrap();
        assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5));
    }

    #[test]
    fn errors_name_the_key() {
        let m = Mapping::new(
            MappingConfig::default(),
            Some(spec()),
            Conditioning::default(),
        )
        .unwrap();
        let img = NdArray::from_u8(vec![4, 4, 3], vec![0; 48]).unwrap();
        let mut o = obs(img.clone());
        o.remove("observation/state");
        let e = m.apply(&o).unwrap_err().to_string();
        assert!(e.contains("missing key \"observation/state\""), "{e}");
        let mut o = obs(img.clone());
        o.insert(
            "observation/state",
            Value::Array(NdArray::from_f32(vec![2], &[1.0, 2.0]).unwrap()),
        );
        assert!(
            m.apply(&o)
                .unwrap_err()
                .to_string()
                .contains("has 2 values")
        );
        let mut o = obs(img);
        o.insert(
            "observation/image",
            Value::Array(NdArray::new(Dtype::I32, vec![2, 2], vec![0; 16]).unwrap()),
        );
        assert!(m.apply(&o).unwrap_err().to_string().contains("image shape"));
    }

    #[test]
    fn non_finite_and_out_of_range_values_are_rejected_naming_the_key() {
        let cfg = MappingConfig {
            state_norm: Some(NormStats {
                mode: NormMode::Quantile,
                q01: vec![-1.0, 0.0, 10.0],
                q99: vec![1.0, 2.0, 20.0],
                ..Default::default()
            }),
            ..Default::default()
        };
        let m = Mapping::new(cfg, Some(spec()), Conditioning::default()).unwrap();
        let img = NdArray::from_u8(vec![4, 4, 3], vec![9; 48]).unwrap();
        let with_state = |x: [f32; 3]| {
            let mut o = obs(img.clone());
            o.insert(
                "observation/state",
                Value::Array(NdArray::from_f32(vec![3], &x).unwrap()),
            );
            o
        };
        assert!(m.apply(&with_state([0.5, 1.0, 15.0])).is_ok());
        // Far outside the band but within 100 half-widths: still served.
        assert!(m.apply(&with_state([90.0, 1.0, 15.0])).is_ok());
        for (x, want) in [
            ([f32::NAN, 1.0, 15.0], "element 0 is NaN"),
            ([0.0, f32::INFINITY, 15.0], "element 1 is inf"),
            ([0.0, 1.0, 1e38], "[2] = 1e38 is out of range"),
            ([0.0, -150.0, 15.0], "[1] = -1.5e2 is out of range"),
        ] {
            match m.apply(&with_state(x)) {
                Err(MapError::Rejected(e)) => {
                    assert!(e.contains("\"observation/state\""), "{e}");
                    assert!(e.contains(want), "{want:?} not in {e}");
                }
                other => panic!("{x:?}: {other:?}"),
            }
        }
        // A float image: NaN, or outside [0, 1], is rejected; in range passes.
        let float_img = |v: f32| {
            let mut o = with_state([0.0, 1.0, 15.0]);
            o.insert(
                "observation/wrist_image",
                Value::Array(NdArray::from_f32(vec![4, 4, 3], &[v; 48]).unwrap()),
            );
            o
        };
        assert!(m.apply(&float_img(0.5)).is_ok());
        for v in [f32::NAN, 255.0, -0.5] {
            match m.apply(&float_img(v)) {
                Err(MapError::Rejected(e)) => {
                    assert!(e.contains("\"observation/wrist_image\""), "{e}")
                }
                other => panic!("{v}: {other:?}"),
            }
        }
        // A structural error stays Malformed (the connection is closed).
        let mut o = with_state([0.5, 1.0, 15.0]);
        o.remove("prompt");
        assert!(matches!(m.apply(&o), Err(MapError::Malformed(_))));
        // The policy's own band is checked on the state it gets (after
        // state_norm: here [0.5, 1.0, 15.0] → about [0.5, 0.0, 0.0]).
        let m = m.with_policy_state_range(Some(StateRange {
            source: "test".into(),
            lo: vec![0.0, 0.0, 0.0],
            hi: vec![0.001, 0.001, 0.001],
        }));
        match m.apply(&with_state([0.5, 1.0, 15.0])) {
            Err(MapError::Rejected(e)) => {
                assert!(e.contains("[0] = 4.99") && e.contains("[0, 0.001]"), "{e}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn non_finite_actions_are_rejected() {
        let m = Mapping::new(MappingConfig::default(), None, Conditioning::default()).unwrap();
        assert!(m.actions(2, 2, vec![0.0, 1.0, 2.0, 3.0]).is_ok());
        match m.actions(2, 2, vec![0.0, 1.0, f32::NAN, 3.0]) {
            Err(MapError::Rejected(e)) => {
                assert!(e.contains("NaN at step 1, dimension 0"), "{e}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn overrides_and_renames() {
        let mut cfg = MappingConfig::default();
        cfg.rename
            .insert("observation/images/top".into(), "observation/image".into());
        let defaults = Conditioning {
            cfg_weight: 2.0,
            label: Some(AdvantageLabel::Positive),
        };
        let m = Mapping::new(cfg, Some(spec()), defaults).unwrap();
        let img = NdArray::from_u8(vec![4, 4, 3], vec![0; 48]).unwrap();
        let mut o = obs(img.clone());
        let top = o.remove("observation/image").unwrap();
        o.insert("observation/images/top", top);
        assert_eq!(m.apply(&o).unwrap().cond, defaults);
        o.insert("distal/cfg_weight", Value::Float(1.5));
        o.insert("distal/advantage", Value::Str("none".into()));
        let c = m.apply(&o).unwrap().cond;
        assert_eq!(c.cfg_weight, 1.5);
        assert_eq!(c.label, None);
        o.insert("distal/cfg_weight", Value::Str("x".into()));
        assert!(
            m.apply(&o)
                .unwrap_err()
                .to_string()
                .contains("must be a number")
        );
    }

    #[test]
    fn norm_stats_round_trip_and_action_cut() {
        let n = NormStats {
            mode: NormMode::Z,
            mean: vec![1.0, -1.0],
            std: vec![2.0, 0.5],
            ..Default::default()
        };
        let mut x = vec![3.0, 0.0, 7.0];
        n.normalize(&mut x);
        assert!((x[0] - 1.0).abs() < 1e-5 && (x[1] - 2.0).abs() < 1e-4);
        assert_eq!(x[2], 7.0);
        let cfg = MappingConfig {
            action_norm: Some(n),
            action_dim: Some(1),
            ..Default::default()
        };
        let m = Mapping::new(cfg, None, Conditioning::default()).unwrap();
        let a = m.actions(2, 2, vec![1.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(a.shape(), &[2, 1]);
        let v = a.to_f32().unwrap();
        assert!((v[0] - 3.0).abs() < 1e-5 && (v[1] - 1.0).abs() < 1e-5);
        // A chunk of the wrong size is an error, not a panic.
        assert!(
            m.actions(2, 2, vec![0.0; 3])
                .unwrap_err()
                .to_string()
                .contains("3 values")
        );
    }
}
