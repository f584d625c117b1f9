//! Feature declarations: the `features` entries of `meta/info.json`.

use crate::error::{Error, Result};

/// A feature's `dtype` as LeRobot spells it in `info.json`.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Dtype {
    /// `"float32"`.
    Float32,
    /// `"float64"`.
    Float64,
    /// `"int64"`.
    Int64,
    /// `"bool"`.
    Bool,
    /// `"string"`: one UTF-8 string per frame (no stats).
    String,
    /// `"image"`: a PNG per frame in the data parquet, as the struct
    /// `{bytes: binary, path: string}`; shape `[height, width, 3]`.
    Image,
    /// `"video"`: frames in mp4 files under `videos/`. The reader knows
    /// the metadata; decoding is issue #6.
    Video,
    /// Any other numpy dtype string (`"int32"`, `"uint8"`, …): kept so
    /// that such datasets open, but their columns cannot be read yet.
    Other(String),
}

impl Dtype {
    /// The `info.json` spelling.
    pub fn as_str(&self) -> &str {
        match self {
            Dtype::Float32 => "float32",
            Dtype::Float64 => "float64",
            Dtype::Int64 => "int64",
            Dtype::Bool => "bool",
            Dtype::String => "string",
            Dtype::Image => "image",
            Dtype::Video => "video",
            Dtype::Other(s) => s,
        }
    }

    /// Parse the `info.json` spelling (never fails: unknown ones are `Other`).
    pub fn parse(s: &str) -> Dtype {
        match s {
            "float32" => Dtype::Float32,
            "float64" => Dtype::Float64,
            "int64" => Dtype::Int64,
            "bool" => Dtype::Bool,
            "string" => Dtype::String,
            "image" => Dtype::Image,
            "video" => Dtype::Video,
            other => Dtype::Other(other.to_string()),
        }
    }

    /// Whether the feature is a camera (image or video).
    pub fn is_visual(&self) -> bool {
        matches!(self, Dtype::Image | Dtype::Video)
    }

    /// Whether LeRobot computes stats for it (all but strings; videos get
    /// stats too, but this crate never writes videos).
    pub(crate) fn has_stats(&self) -> bool {
        !matches!(self, Dtype::String | Dtype::Other(_))
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The per-frame columns LeRobot adds to every dataset, in its order.
pub const DEFAULT_FEATURES: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// One feature: its name (the parquet column), dtype, shape and the
/// optional `names` of its dimensions.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureSpec {
    /// Column name, e.g. `observation.state`, `next.success`.
    pub name: String,
    /// The dtype.
    pub dtype: Dtype,
    /// Shape of one frame's value: `[1]` for scalars, `[d]` for vectors,
    /// `[height, width, 3]` for images.
    pub shape: Vec<usize>,
    /// `names` as written in `info.json` (a list, a dict or null).
    pub names: Option<serde_json::Value>,
    /// Other keys of the feature's entry (e.g. a video's `info`), kept as
    /// they are.
    pub extra: Vec<(String, serde_json::Value)>,
}

impl FeatureSpec {
    /// A feature with the given dtype and shape and no names.
    pub fn new(name: impl Into<String>, dtype: Dtype, shape: Vec<usize>) -> Self {
        FeatureSpec {
            name: name.into(),
            dtype,
            shape,
            names: None,
            extra: Vec::new(),
        }
    }

    /// A float32 vector of `dim` values (`dim == 1`: a scalar column).
    pub fn float32(name: impl Into<String>, dim: usize) -> Self {
        Self::new(name, Dtype::Float32, vec![dim])
    }

    /// A float64 vector of `dim` values.
    pub fn float64(name: impl Into<String>, dim: usize) -> Self {
        Self::new(name, Dtype::Float64, vec![dim])
    }

    /// An int64 vector of `dim` values.
    pub fn int64(name: impl Into<String>, dim: usize) -> Self {
        Self::new(name, Dtype::Int64, vec![dim])
    }

    /// A bool vector of `dim` values (`next.done`, `next.success`: 1).
    pub fn bool(name: impl Into<String>, dim: usize) -> Self {
        Self::new(name, Dtype::Bool, vec![dim])
    }

    /// A string per frame.
    pub fn string(name: impl Into<String>) -> Self {
        Self::new(name, Dtype::String, vec![1])
    }

    /// An RGB camera stored as PNG in the parquet (LeRobot's `image`),
    /// shape `[height, width, 3]`, names `["height", "width", "channels"]`.
    pub fn image(name: impl Into<String>, height: usize, width: usize) -> Self {
        let mut f = Self::new(name, Dtype::Image, vec![height, width, 3]);
        f.names = Some(serde_json::json!(["height", "width", "channels"]));
        f
    }

    /// Set the names of a vector's dimensions.
    pub fn with_names<S: AsRef<str>>(mut self, names: &[S]) -> Self {
        self.names = Some(serde_json::Value::Array(
            names
                .iter()
                .map(|s| serde_json::Value::String(s.as_ref().to_string()))
                .collect(),
        ));
        self
    }

    /// Number of scalar values per frame (the product of the shape).
    pub fn num_values(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it is one of LeRobot's [`DEFAULT_FEATURES`].
    pub fn is_default(&self) -> bool {
        DEFAULT_FEATURES.contains(&self.name.as_str())
    }

    /// `(height, width)` of an image feature.
    pub(crate) fn image_hw(&self) -> Option<(usize, usize)> {
        match (&self.dtype, self.shape.as_slice()) {
            (Dtype::Image | Dtype::Video, [h, w, 3]) => Some((*h, *w)),
            _ => None,
        }
    }

    /// Check a declaration the writer is asked to use.
    pub(crate) fn validate_for_writing(&self) -> Result<()> {
        let bad = |m: String| Err(Error::input(&self.name, m));
        if self.name.is_empty() {
            return bad("empty feature name".into());
        }
        if self.name.contains('/') {
            return bad(
                "feature names must not contain '/' (LeRobot flattens stats keys with it)".into(),
            );
        }
        if self.is_default() {
            return bad("is one of LeRobot's default features, which the writer fills in".into());
        }
        match &self.dtype {
            Dtype::Float32 | Dtype::Float64 | Dtype::Int64 | Dtype::Bool => {
                if self.shape.len() != 1 || self.shape[0] == 0 {
                    return bad(format!(
                        "numeric features must have a 1-D non-empty shape, got {:?}",
                        self.shape
                    ));
                }
            }
            Dtype::String => {
                if self.shape != [1] {
                    return bad(format!(
                        "string features have shape [1], got {:?}",
                        self.shape
                    ));
                }
            }
            Dtype::Image => {
                if self.image_hw().is_none() || self.shape[0] == 0 || self.shape[1] == 0 {
                    return bad(format!(
                        "image features have shape [height, width, 3], got {:?}",
                        self.shape
                    ));
                }
            }
            Dtype::Video => {
                return Err(Error::unsupported(
                    "",
                    &self.name,
                    "declare cameras as image features; WriterOptions::video stores them as mp4",
                ));
            }
            Dtype::Other(s) => {
                return Err(Error::unsupported(
                    "",
                    &self.name,
                    format!("writing dtype {s:?}"),
                ));
            }
        }
        Ok(())
    }
}

/// LeRobot's default features with their declarations.
pub(crate) fn default_feature_specs() -> Vec<FeatureSpec> {
    vec![
        FeatureSpec::new("timestamp", Dtype::Float32, vec![1]),
        FeatureSpec::new("frame_index", Dtype::Int64, vec![1]),
        FeatureSpec::new("episode_index", Dtype::Int64, vec![1]),
        FeatureSpec::new("index", Dtype::Int64, vec![1]),
        FeatureSpec::new("task_index", Dtype::Int64, vec![1]),
    ]
}
