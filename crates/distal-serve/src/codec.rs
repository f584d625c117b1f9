//! openpi's msgpack-numpy encoding (`openpi_client/msgpack_numpy.py`).
//!
//! A message is a msgpack map. numpy arrays travel as maps
//! `{__ndarray__: true, data: <bin>, dtype: "<f4", shape: [..]}` and numpy
//! scalars as `{__npgeneric__: true, data: <number>, dtype: ".."}`; those
//! five keys are msgpack **bin** (Python `bytes`), every other key is a str.
//!
//! [`decode`] turns a frame into a [`Value`] tree with arrays recognised (the
//! keys are accepted as bin or str); [`encode`] writes the keys as bin, as the
//! Python packer does, so the Python client decodes what distal sends.
//!
//! ```
//! use distal_serve::codec::{self, Map, NdArray, Value};
//! let mut m = Map::new();
//! m.insert("actions", Value::Array(NdArray::from_f32(vec![2, 3], &[0.5; 6]).unwrap()));
//! let bytes = codec::encode(&Value::Map(m));
//! let back = codec::decode(&bytes, &codec::Limits::default()).unwrap();
//! let a = back.as_map().unwrap().get("actions").unwrap().as_array().unwrap();
//! assert_eq!(a.shape(), &[2, 3]);
//! assert_eq!(a.to_f32().unwrap(), vec![0.5; 6]);
//! ```

use std::fmt;

pub use bytes::Bytes;
use rmpv::{ValueRef, decode::read_value_ref_with_max_depth, encode::write_value_ref};
use thiserror::Error;

/// Why a frame could not be decoded.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CodecError {
    /// Not valid msgpack (truncated, bad marker, nesting too deep…).
    #[error("malformed msgpack: {0}")]
    Msgpack(String),
    /// Bytes left over after the first value.
    #[error("malformed msgpack: {0} trailing bytes after the message")]
    Trailing(usize),
    /// A map key that is neither a str nor UTF-8 bin.
    #[error("map keys must be strings, got {0}")]
    Key(String),
    /// A string that is not UTF-8.
    #[error("a msgpack str is not valid UTF-8")]
    Utf8,
    /// A msgpack ext type (openpi never sends them).
    #[error("msgpack ext types are not supported")]
    Ext,
    /// Maps and lists nested deeper than [`Limits::max_depth`].
    #[error("maps and lists nest deeper than {max} levels")]
    TooDeep {
        /// The limit.
        max: usize,
    },
    /// A bad `__ndarray__` / `__npgeneric__` map.
    #[error("bad array {0}")]
    Array(String),
    /// An array over the configured size.
    #[error("array of {bytes} bytes exceeds the limit of {max} bytes")]
    TooLarge {
        /// The array's size.
        bytes: usize,
        /// The limit.
        max: usize,
    },
}

/// Decoder limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Maximum nesting of maps and lists.
    pub max_depth: usize,
    /// Maximum bytes of one array's data.
    pub max_array_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_depth: 32,
            max_array_bytes: 64 << 20,
        }
    }
}

/// numpy element types that openpi's client can send (every numeric kind
/// and bool; numpy's `V`, `O` and `c` kinds are refused by the client too).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dtype {
    /// `|b1`.
    Bool,
    /// `|u1`.
    U8,
    /// `|i1`.
    I8,
    /// `u2`.
    U16,
    /// `i2`.
    I16,
    /// `u4`.
    U32,
    /// `i4`.
    I32,
    /// `u8`.
    U64,
    /// `i8`.
    I64,
    /// `f2` (IEEE half).
    F16,
    /// `f4`.
    F32,
    /// `f8`.
    F64,
}

impl Dtype {
    /// Every dtype.
    pub const ALL: [Dtype; 12] = [
        Dtype::Bool,
        Dtype::U8,
        Dtype::I8,
        Dtype::U16,
        Dtype::I16,
        Dtype::U32,
        Dtype::I32,
        Dtype::U64,
        Dtype::I64,
        Dtype::F16,
        Dtype::F32,
        Dtype::F64,
    ];

    /// Bytes per element.
    pub fn itemsize(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }

    fn code(self) -> &'static str {
        match self {
            Dtype::Bool => "b1",
            Dtype::U8 => "u1",
            Dtype::I8 => "i1",
            Dtype::U16 => "u2",
            Dtype::I16 => "i2",
            Dtype::U32 => "u4",
            Dtype::I32 => "i4",
            Dtype::U64 => "u8",
            Dtype::I64 => "i8",
            Dtype::F16 => "f2",
            Dtype::F32 => "f4",
            Dtype::F64 => "f8",
        }
    }

    /// numpy's `dtype.str` on a little-endian machine: `|u1`, `<f4`, ….
    pub fn numpy_str(self) -> &'static str {
        match self {
            Dtype::Bool => "|b1",
            Dtype::U8 => "|u1",
            Dtype::I8 => "|i1",
            Dtype::U16 => "<u2",
            Dtype::I16 => "<i2",
            Dtype::U32 => "<u4",
            Dtype::I32 => "<i4",
            Dtype::U64 => "<u8",
            Dtype::I64 => "<i8",
            Dtype::F16 => "<f2",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
        }
    }

    /// Parses a numpy dtype string (`<f4`, `>i2`, `|u1`, `=f8`, `f4`);
    /// returns the type and whether its bytes are big-endian.
    pub fn parse(s: &str) -> Result<(Dtype, bool), CodecError> {
        let (order, code) = match s.as_bytes().first() {
            Some(b'<' | b'>' | b'|' | b'=') => s.split_at(1),
            _ => ("", s),
        };
        let dt = Dtype::ALL
            .into_iter()
            .find(|d| d.code() == code)
            .ok_or_else(|| {
                CodecError::Array(format!(
                    "dtype {s:?}: supported are bool, u1-u8, i1-i8, f2, f4, f8"
                ))
            })?;
        let big = order == ">" && dt.itemsize() > 1;
        Ok((dt, big))
    }
}

impl fmt::Display for Dtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.numpy_str())
    }
}

/// A numpy array: element type, byte order, shape and raw bytes (C order).
///
/// The bytes are a shared [`Bytes`] buffer: an array decoded by
/// [`decode_bytes`] points into the received frame instead of copying it.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    dtype: Dtype,
    big_endian: bool,
    shape: Vec<usize>,
    data: Bytes,
}

fn checked_len(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
}

impl NdArray {
    /// An array of little-endian bytes; checks that they fill `shape`.
    pub fn new(
        dtype: Dtype,
        shape: Vec<usize>,
        data: impl Into<Bytes>,
    ) -> Result<Self, CodecError> {
        Self::with_order(dtype, false, shape, data.into())
    }

    fn with_order(
        dtype: Dtype,
        big_endian: bool,
        shape: Vec<usize>,
        data: Bytes,
    ) -> Result<Self, CodecError> {
        let want = checked_len(&shape)
            .and_then(|n| n.checked_mul(dtype.itemsize()))
            .ok_or_else(|| CodecError::Array(format!("shape {shape:?} overflows")))?;
        if want != data.len() {
            return Err(CodecError::Array(format!(
                "data has {} bytes, shape {shape:?} of {dtype} needs {want}",
                data.len()
            )));
        }
        Ok(Self {
            dtype,
            big_endian,
            shape,
            data,
        })
    }

    /// A float32 array.
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Result<Self, CodecError> {
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::new(Dtype::F32, shape, data)
    }

    /// A uint8 array.
    pub fn from_u8(shape: Vec<usize>, values: Vec<u8>) -> Result<Self, CodecError> {
        Self::new(Dtype::U8, shape, values)
    }

    /// The element type.
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }

    /// Whether the bytes are big-endian.
    pub fn big_endian(&self) -> bool {
        self.big_endian
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.itemsize()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The raw bytes.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// The dtype string as numpy writes it for this array.
    pub fn dtype_str(&self) -> String {
        if self.big_endian {
            format!(">{}", self.dtype.code())
        } else {
            self.dtype.numpy_str().to_string()
        }
    }

    fn elem<const N: usize>(&self, i: usize) -> [u8; N] {
        let mut b = [0u8; N];
        b.copy_from_slice(&self.data[i * N..(i + 1) * N]);
        if self.big_endian {
            b.reverse();
        }
        b
    }

    /// Every element as f64 (exact for all but 64-bit integers beyond 2^53).
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.len();
        (0..n)
            .map(|i| match self.dtype {
                Dtype::Bool => f64::from(u8::from(self.data[i] != 0)),
                Dtype::U8 => f64::from(self.data[i]),
                Dtype::I8 => f64::from(self.data[i] as i8),
                Dtype::U16 => f64::from(u16::from_le_bytes(self.elem(i))),
                Dtype::I16 => f64::from(i16::from_le_bytes(self.elem(i))),
                Dtype::U32 => f64::from(u32::from_le_bytes(self.elem(i))),
                Dtype::I32 => f64::from(i32::from_le_bytes(self.elem(i))),
                Dtype::U64 => u64::from_le_bytes(self.elem(i)) as f64,
                Dtype::I64 => i64::from_le_bytes(self.elem(i)) as f64,
                Dtype::F16 => half::f16::from_le_bytes(self.elem(i)).to_f64(),
                Dtype::F32 => f64::from(f32::from_le_bytes(self.elem(i))),
                Dtype::F64 => f64::from_le_bytes(self.elem(i)),
            })
            .collect()
    }

    /// Every element as f32, for numeric and bool arrays.
    pub fn to_f32(&self) -> Result<Vec<f32>, CodecError> {
        if self.dtype == Dtype::F32 && !self.big_endian {
            return Ok(self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect());
        }
        Ok(self.to_f64().into_iter().map(|v| v as f32).collect())
    }
}

/// The number inside a numpy scalar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Number {
    /// A bool.
    Bool(bool),
    /// A signed integer.
    Int(i64),
    /// An unsigned integer beyond `i64`.
    UInt(u64),
    /// A float.
    Float(f64),
}

impl Number {
    /// The value as f64.
    pub fn as_f64(self) -> f64 {
        match self {
            Number::Bool(b) => f64::from(u8::from(b)),
            Number::Int(i) => i as f64,
            Number::UInt(u) => u as f64,
            Number::Float(f) => f,
        }
    }
}

/// A numpy scalar (`np.float32(1.5)`, `np.int64(3)`, …).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scalar {
    /// Its dtype.
    pub dtype: Dtype,
    /// Its value.
    pub value: Number,
}

/// A string-keyed map, in wire order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Map(Vec<(String, Value)>);

impl Map {
    /// An empty map.
    pub fn new() -> Self {
        Self(Vec::new())
    }

    /// The value of `key`.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    /// Sets `key` (replacing an earlier value).
    pub fn insert(&mut self, key: impl Into<String>, value: Value) {
        let key = key.into();
        match self.0.iter_mut().find(|(k, _)| *k == key) {
            Some(slot) => slot.1 = value,
            None => self.0.push((key, value)),
        }
    }

    /// Removes and returns `key`.
    pub fn remove(&mut self, key: &str) -> Option<Value> {
        let i = self.0.iter().position(|(k, _)| k == key)?;
        Some(self.0.remove(i).1)
    }

    /// Entries in order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Value)> {
        self.0.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether the map is empty.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Keys in order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.0.iter().map(|(k, _)| k.as_str())
    }
}

/// A decoded message.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// nil (Python `None`).
    Nil,
    /// A bool.
    Bool(bool),
    /// An integer that fits `i64`.
    Int(i64),
    /// An integer beyond `i64::MAX`.
    UInt(u64),
    /// A float (f32 on the wire is widened).
    Float(f64),
    /// A str.
    Str(String),
    /// bin (Python `bytes`).
    Bin(Vec<u8>),
    /// A list (Python list or tuple).
    List(Vec<Value>),
    /// A map.
    Map(Map),
    /// A numpy array.
    Array(NdArray),
    /// A numpy scalar.
    Scalar(Scalar),
}

impl Value {
    /// The map, if this is one.
    pub fn as_map(&self) -> Option<&Map> {
        match self {
            Value::Map(m) => Some(m),
            _ => None,
        }
    }

    /// The array, if this is one.
    pub fn as_array(&self) -> Option<&NdArray> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    /// The str, if this is one.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A number: int, float, bool, numpy scalar or one-element array.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::UInt(u) => Some(*u as f64),
            Value::Float(f) => Some(*f),
            Value::Bool(b) => Some(f64::from(u8::from(*b))),
            Value::Scalar(s) => Some(s.value.as_f64()),
            Value::Array(a) if a.len() == 1 => a.to_f64().first().copied(),
            _ => None,
        }
    }

    /// A short name of the kind, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::UInt(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bin(_) => "bytes",
            Value::List(_) => "list",
            Value::Map(_) => "map",
            Value::Array(_) => "ndarray",
            Value::Scalar(_) => "numpy scalar",
        }
    }
}

const NDARRAY: &str = "__ndarray__";
const NPGENERIC: &str = "__npgeneric__";

/// Decodes one msgpack frame, copying it once (its arrays share that copy;
/// [`decode_bytes`] avoids the copy).
pub fn decode(bytes: &[u8], limits: &Limits) -> Result<Value, CodecError> {
    decode_bytes(&Bytes::copy_from_slice(bytes), limits)
}

/// Decodes one msgpack frame whose arrays share `frame`'s buffer: no array
/// data is copied (the server decodes every observation this way).
pub fn decode_bytes(frame: &Bytes, limits: &Limits) -> Result<Value, CodecError> {
    let mut rd: &[u8] = frame;
    // rmpv's own depth budget counts 2 per map or list level and up to 3
    // for a leaf (a str key costs one more than a bin key), so anything
    // within `max_depth` levels fits in 2 * max_depth + 3. The levels are
    // checked by `convert`, the same for str and bin keys, so a message
    // that decodes still decodes once re-encoded (keys as str).
    let budget = limits.max_depth.saturating_mul(2).saturating_add(3);
    let v = read_value_ref_with_max_depth(&mut rd, budget).map_err(|e| match e {
        rmpv::decode::Error::DepthLimitExceeded => CodecError::TooDeep {
            max: limits.max_depth,
        },
        e => CodecError::Msgpack(e.to_string()),
    })?;
    if !rd.is_empty() {
        return Err(CodecError::Trailing(rd.len()));
    }
    convert(&v, &Ctx { limits, frame }, 0)
}

/// What [`convert`] needs besides the value: the limits, and the frame the
/// value's byte slices point into.
struct Ctx<'a> {
    limits: &'a Limits,
    frame: &'a Bytes,
}

fn key_str<'a>(k: &'a ValueRef<'a>) -> Result<&'a str, CodecError> {
    match k {
        ValueRef::String(s) => s.as_str().ok_or(CodecError::Utf8),
        ValueRef::Binary(b) => {
            std::str::from_utf8(b).map_err(|_| CodecError::Key("bytes that are not UTF-8".into()))
        }
        other => Err(CodecError::Key(kind_ref(other).into())),
    }
}

fn kind_ref(v: &ValueRef<'_>) -> &'static str {
    match v {
        ValueRef::Nil => "nil",
        ValueRef::Boolean(_) => "bool",
        ValueRef::Integer(_) => "int",
        ValueRef::F32(_) | ValueRef::F64(_) => "float",
        ValueRef::String(_) => "str",
        ValueRef::Binary(_) => "bytes",
        ValueRef::Array(_) => "list",
        ValueRef::Map(_) => "map",
        ValueRef::Ext(..) => "ext",
    }
}

fn field<'a>(m: &'a [(ValueRef<'a>, ValueRef<'a>)], name: &str) -> Option<&'a ValueRef<'a>> {
    m.iter()
        .find(|(k, _)| key_str(k).is_ok_and(|k| k == name))
        .map(|(_, v)| v)
}

fn dtype_of(m: &[(ValueRef<'_>, ValueRef<'_>)], what: &str) -> Result<(Dtype, bool), CodecError> {
    let s = match field(m, "dtype") {
        Some(ValueRef::String(s)) => s.as_str().ok_or(CodecError::Utf8)?,
        Some(ValueRef::Binary(b)) => {
            std::str::from_utf8(b).map_err(|_| CodecError::Array(format!("{what}: bad dtype")))?
        }
        Some(o) => {
            return Err(CodecError::Array(format!(
                "{what}: dtype must be a str, got {}",
                kind_ref(o)
            )));
        }
        None => return Err(CodecError::Array(format!("{what}: missing dtype"))),
    };
    Dtype::parse(s)
}

fn convert_ndarray(
    m: &[(ValueRef<'_>, ValueRef<'_>)],
    cx: &Ctx<'_>,
) -> Result<NdArray, CodecError> {
    let limits = cx.limits;
    let (dtype, big) = dtype_of(m, "__ndarray__")?;
    let data = match field(m, "data") {
        Some(ValueRef::Binary(b)) => *b,
        Some(o) => {
            return Err(CodecError::Array(format!(
                "__ndarray__: data must be bytes, got {}",
                kind_ref(o)
            )));
        }
        None => return Err(CodecError::Array("__ndarray__: missing data".into())),
    };
    if data.len() > limits.max_array_bytes {
        return Err(CodecError::TooLarge {
            bytes: data.len(),
            max: limits.max_array_bytes,
        });
    }
    let shape = match field(m, "shape") {
        Some(ValueRef::Array(dims)) => dims
            .iter()
            .map(|d| match d {
                ValueRef::Integer(i) => i
                    .as_u64()
                    .and_then(|u| usize::try_from(u).ok())
                    .ok_or_else(|| CodecError::Array(format!("__ndarray__: bad dimension {i}"))),
                o => Err(CodecError::Array(format!(
                    "__ndarray__: shape entries must be ints, got {}",
                    kind_ref(o)
                ))),
            })
            .collect::<Result<Vec<_>, _>>()?,
        Some(o) => {
            return Err(CodecError::Array(format!(
                "__ndarray__: shape must be a list, got {}",
                kind_ref(o)
            )));
        }
        None => return Err(CodecError::Array("__ndarray__: missing shape".into())),
    };
    // `data` was read out of `cx.frame`, so it is a sub-slice of it.
    NdArray::with_order(dtype, big, shape, cx.frame.slice_ref(data))
}

fn convert_scalar(m: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<Scalar, CodecError> {
    let (dtype, _) = dtype_of(m, "__npgeneric__")?;
    let value = match field(m, "data") {
        Some(ValueRef::Boolean(b)) => Number::Bool(*b),
        Some(ValueRef::Integer(i)) => match (i.as_i64(), i.as_u64()) {
            (Some(v), _) => Number::Int(v),
            (None, Some(u)) => Number::UInt(u),
            _ => return Err(CodecError::Array("__npgeneric__: bad integer".into())),
        },
        Some(ValueRef::F32(f)) => Number::Float(f64::from(*f)),
        Some(ValueRef::F64(f)) => Number::Float(*f),
        Some(o) => {
            return Err(CodecError::Array(format!(
                "__npgeneric__: data must be a number, got {}",
                kind_ref(o)
            )));
        }
        None => return Err(CodecError::Array("__npgeneric__: missing data".into())),
    };
    Ok(Scalar { dtype, value })
}

/// `v`, found inside `depth` maps and lists.
fn convert(v: &ValueRef<'_>, cx: &Ctx<'_>, depth: usize) -> Result<Value, CodecError> {
    if matches!(v, ValueRef::Array(_) | ValueRef::Map(_)) && depth >= cx.limits.max_depth {
        return Err(CodecError::TooDeep {
            max: cx.limits.max_depth,
        });
    }
    Ok(match v {
        ValueRef::Nil => Value::Nil,
        ValueRef::Boolean(b) => Value::Bool(*b),
        ValueRef::Integer(i) => match (i.as_i64(), i.as_u64()) {
            (Some(v), _) => Value::Int(v),
            (None, Some(u)) => Value::UInt(u),
            _ => return Err(CodecError::Msgpack("bad integer".into())),
        },
        ValueRef::F32(f) => Value::Float(f64::from(*f)),
        ValueRef::F64(f) => Value::Float(*f),
        ValueRef::String(s) => Value::Str(s.as_str().ok_or(CodecError::Utf8)?.to_string()),
        ValueRef::Binary(b) => Value::Bin(b.to_vec()),
        ValueRef::Array(items) => Value::List(
            items
                .iter()
                .map(|x| convert(x, cx, depth + 1))
                .collect::<Result<_, _>>()?,
        ),
        ValueRef::Map(entries) => {
            let flag = |name| field(entries, name).is_some_and(|v| !matches!(v, ValueRef::Nil));
            if flag(NDARRAY) {
                Value::Array(convert_ndarray(entries, cx)?)
            } else if flag(NPGENERIC) {
                Value::Scalar(convert_scalar(entries)?)
            } else {
                let mut out = Vec::with_capacity(entries.len());
                for (k, v) in entries {
                    out.push((key_str(k)?.to_string(), convert(v, cx, depth + 1)?));
                }
                Value::Map(Map(out))
            }
        }
        ValueRef::Ext(..) => return Err(CodecError::Ext),
    })
}

fn to_ref(v: &Value) -> ValueRef<'_> {
    match v {
        Value::Nil => ValueRef::Nil,
        Value::Bool(b) => ValueRef::Boolean(*b),
        Value::Int(i) => ValueRef::from(*i),
        Value::UInt(u) => ValueRef::from(*u),
        Value::Float(f) => ValueRef::F64(*f),
        Value::Str(s) => ValueRef::from(s.as_str()),
        Value::Bin(b) => ValueRef::Binary(b),
        Value::List(items) => ValueRef::Array(items.iter().map(to_ref).collect()),
        Value::Map(m) => ValueRef::Map(
            m.0.iter()
                .map(|(k, v)| (ValueRef::from(k.as_str()), to_ref(v)))
                .collect(),
        ),
        Value::Array(a) => ValueRef::Map(vec![
            (
                ValueRef::Binary(NDARRAY.as_bytes()),
                ValueRef::Boolean(true),
            ),
            (ValueRef::Binary(b"data"), ValueRef::Binary(&a.data)),
            (
                ValueRef::Binary(b"dtype"),
                if a.big_endian {
                    // Big-endian arrays only come from decoding `>` dtypes.
                    ValueRef::from(match a.dtype {
                        Dtype::U16 => ">u2",
                        Dtype::I16 => ">i2",
                        Dtype::U32 => ">u4",
                        Dtype::I32 => ">i4",
                        Dtype::U64 => ">u8",
                        Dtype::I64 => ">i8",
                        Dtype::F16 => ">f2",
                        Dtype::F32 => ">f4",
                        Dtype::F64 => ">f8",
                        d => d.numpy_str(),
                    })
                } else {
                    ValueRef::from(a.dtype.numpy_str())
                },
            ),
            (
                ValueRef::Binary(b"shape"),
                ValueRef::Array(a.shape.iter().map(|&d| ValueRef::from(d as u64)).collect()),
            ),
        ]),
        Value::Scalar(s) => ValueRef::Map(vec![
            (
                ValueRef::Binary(NPGENERIC.as_bytes()),
                ValueRef::Boolean(true),
            ),
            (
                ValueRef::Binary(b"data"),
                match s.value {
                    Number::Bool(b) => ValueRef::Boolean(b),
                    Number::Int(i) => ValueRef::from(i),
                    Number::UInt(u) => ValueRef::from(u),
                    Number::Float(f) => ValueRef::F64(f),
                },
            ),
            (
                ValueRef::Binary(b"dtype"),
                ValueRef::from(s.dtype.numpy_str()),
            ),
        ]),
    }
}

/// Encodes a map (see [`encode`]) without copying it into a [`Value`].
pub fn encode_map(m: &Map) -> Vec<u8> {
    let v = ValueRef::Map(
        m.0.iter()
            .map(|(k, v)| (ValueRef::from(k.as_str()), to_ref(v)))
            .collect(),
    );
    let mut out = Vec::new();
    let _ = write_value_ref(&mut out, &v);
    out
}

/// Encodes a value as openpi's Python packer does (array keys as bin,
/// floats as float64, ints in their smallest msgpack form).
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing to a Vec cannot fail.
    let _ = write_value_ref(&mut out, &to_ref(v));
    out
}
