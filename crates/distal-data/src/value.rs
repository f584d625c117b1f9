//! Per-frame values the writer takes and the typed columns the reader gives.

use std::collections::BTreeMap;

use crate::error::{Error, Result};

/// An 8-bit RGB image, rows top to bottom, `data.len() == width*height*3`.
#[derive(Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl std::fmt::Debug for RgbImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RgbImage({}x{})", self.width, self.height)
    }
}

impl RgbImage {
    /// Wrap interleaved RGB bytes; fails if the length is not `w*h*3`.
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self> {
        let want = width as usize * height as usize * 3;
        if data.len() != want || width == 0 || height == 0 {
            return Err(Error::Usage(format!(
                "RgbImage {width}x{height} needs {want} bytes (non-empty), got {}",
                data.len()
            )));
        }
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The interleaved RGB bytes (HWC order).
    pub fn as_bytes(&self) -> &[u8] {
        &self.data
    }

    /// Take the bytes.
    pub fn into_bytes(self) -> Vec<u8> {
        self.data
    }
}

/// One feature's value in one frame, given to [`crate::DatasetWriter::add_frame`].
///
/// Scalars are vectors of length 1 (`From<f32>` etc. make them).
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// For `float32` features.
    Float32(Vec<f32>),
    /// For `float64` features.
    Float64(Vec<f64>),
    /// For `int64` features.
    Int64(Vec<i64>),
    /// For `bool` features.
    Bool(Vec<bool>),
    /// For `string` features.
    String(String),
    /// For `image` features.
    Image(RgbImage),
}

impl Value {
    pub(crate) fn kind(&self) -> &'static str {
        match self {
            Value::Float32(_) => "float32",
            Value::Float64(_) => "float64",
            Value::Int64(_) => "int64",
            Value::Bool(_) => "bool",
            Value::String(_) => "string",
            Value::Image(_) => "image",
        }
    }
}

macro_rules! value_from {
    ($t:ty, $v:ident) => {
        impl From<$t> for Value {
            fn from(x: $t) -> Self {
                Value::$v(vec![x])
            }
        }
        impl From<Vec<$t>> for Value {
            fn from(x: Vec<$t>) -> Self {
                Value::$v(x)
            }
        }
        impl From<&[$t]> for Value {
            fn from(x: &[$t]) -> Self {
                Value::$v(x.to_vec())
            }
        }
        impl<const N: usize> From<[$t; N]> for Value {
            fn from(x: [$t; N]) -> Self {
                Value::$v(x.to_vec())
            }
        }
    };
}
value_from!(f32, Float32);
value_from!(f64, Float64);
value_from!(i64, Int64);
value_from!(bool, Bool);

impl From<RgbImage> for Value {
    fn from(x: RgbImage) -> Self {
        Value::Image(x)
    }
}
impl From<&str> for Value {
    fn from(x: &str) -> Self {
        Value::String(x.to_string())
    }
}
impl From<String> for Value {
    fn from(x: String) -> Self {
        Value::String(x)
    }
}

/// One frame for the writer: a value for every declared feature, and
/// optionally its own task and timestamp.
///
/// ```
/// use distal_data::{Frame, RgbImage};
/// let img = RgbImage::new(2, 1, vec![0, 0, 0, 255, 255, 255]).unwrap();
/// let frame = Frame::new()
///     .with("observation.state", [0.1f32, 0.2])
///     .with("observation.images.cam", img)
///     .with("next.done", false);
/// # let _ = frame;
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame {
    pub(crate) values: BTreeMap<String, Value>,
    pub(crate) task: Option<String>,
    pub(crate) timestamp: Option<f32>,
}

impl Frame {
    /// An empty frame.
    pub fn new() -> Self {
        Self::default()
    }

    /// Set a feature's value (builder style).
    pub fn with(mut self, feature: impl Into<String>, value: impl Into<Value>) -> Self {
        self.values.insert(feature.into(), value.into());
        self
    }

    /// Set a feature's value.
    pub fn set(&mut self, feature: impl Into<String>, value: impl Into<Value>) -> &mut Self {
        self.values.insert(feature.into(), value.into());
        self
    }

    /// This frame's task, overriding the one given to `save_episode`
    /// (LeRobot allows several tasks in one episode).
    pub fn with_task(mut self, task: impl Into<String>) -> Self {
        self.task = Some(task.into());
        self
    }

    /// This frame's timestamp in seconds; by default `frame_index / fps`.
    pub fn with_timestamp(mut self, t: f32) -> Self {
        self.timestamp = Some(t);
        self
    }

    /// The value given for `feature`.
    pub fn get(&self, feature: &str) -> Option<&Value> {
        self.values.get(feature)
    }
}

/// One feature's values over a run of frames, as the reader returns them.
///
/// Numeric columns are flat, row-major: frame `i` is
/// `data[i*width..(i+1)*width]` (`width` is the feature's length, 1 for
/// scalars).
#[derive(Clone, Debug, PartialEq)]
pub enum Column {
    /// A `float32` feature.
    Float32 {
        /// Values per frame.
        width: usize,
        /// `len * width` values.
        data: Vec<f32>,
    },
    /// A `float64` feature.
    Float64 {
        /// Values per frame.
        width: usize,
        /// `len * width` values.
        data: Vec<f64>,
    },
    /// An `int64` feature.
    Int64 {
        /// Values per frame.
        width: usize,
        /// `len * width` values.
        data: Vec<i64>,
    },
    /// A `bool` feature.
    Bool {
        /// Values per frame.
        width: usize,
        /// `len * width` values.
        data: Vec<bool>,
    },
    /// A `string` feature.
    String(Vec<String>),
    /// An `image` feature, decoded to RGB8.
    Image(Vec<RgbImage>),
}

impl Column {
    /// Number of frames.
    pub fn len(&self) -> usize {
        match self {
            Column::Float32 { width, data } => data.len() / (*width).max(1),
            Column::Float64 { width, data } => data.len() / (*width).max(1),
            Column::Int64 { width, data } => data.len() / (*width).max(1),
            Column::Bool { width, data } => data.len() / (*width).max(1),
            Column::String(v) => v.len(),
            Column::Image(v) => v.len(),
        }
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The flat `f32` values, if it is a `float32` column.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match self {
            Column::Float32 { data, .. } => Some(data),
            _ => None,
        }
    }

    /// The flat `f64` values, if it is a `float64` column.
    pub fn as_f64(&self) -> Option<&[f64]> {
        match self {
            Column::Float64 { data, .. } => Some(data),
            _ => None,
        }
    }

    /// The flat `i64` values, if it is an `int64` column.
    pub fn as_i64(&self) -> Option<&[i64]> {
        match self {
            Column::Int64 { data, .. } => Some(data),
            _ => None,
        }
    }

    /// The flat `bool` values, if it is a `bool` column.
    pub fn as_bool(&self) -> Option<&[bool]> {
        match self {
            Column::Bool { data, .. } => Some(data),
            _ => None,
        }
    }

    /// The images, if it is an `image` column.
    pub fn as_images(&self) -> Option<&[RgbImage]> {
        match self {
            Column::Image(v) => Some(v),
            _ => None,
        }
    }

    /// The strings, if it is a `string` column.
    pub fn as_strings(&self) -> Option<&[String]> {
        match self {
            Column::String(v) => Some(v),
            _ => None,
        }
    }

    /// Values per frame (1 for strings and images).
    pub fn width(&self) -> usize {
        match self {
            Column::Float32 { width, .. }
            | Column::Float64 { width, .. }
            | Column::Int64 { width, .. }
            | Column::Bool { width, .. } => *width,
            Column::String(_) | Column::Image(_) => 1,
        }
    }

    /// Frame `i`'s value as a [`Value`] (what the writer would take).
    pub fn value(&self, i: usize) -> Option<Value> {
        if i >= self.len() {
            return None;
        }
        let w = self.width();
        Some(match self {
            Column::Float32 { data, .. } => Value::Float32(data[i * w..(i + 1) * w].to_vec()),
            Column::Float64 { data, .. } => Value::Float64(data[i * w..(i + 1) * w].to_vec()),
            Column::Int64 { data, .. } => Value::Int64(data[i * w..(i + 1) * w].to_vec()),
            Column::Bool { data, .. } => Value::Bool(data[i * w..(i + 1) * w].to_vec()),
            Column::String(v) => Value::String(v[i].clone()),
            Column::Image(v) => Value::Image(v[i].clone()),
        })
    }
}
