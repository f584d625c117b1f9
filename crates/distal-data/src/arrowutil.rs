//! Arrow schema and array helpers shared by the writer and the reader.

use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type, UInt8Type};
use arrow_array::{Array, ArrayRef, BooleanArray, Float64Array, Int64Array, ListArray};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields};

use crate::feature::{Dtype, FeatureSpec};
use crate::info::{Ordered, OrderedOrJson};
use crate::stats::MinMaxKind;

/// The child field of list types, named as pyarrow names it.
pub(crate) fn element(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("element", dt, true))
}

pub(crate) fn primitive_type(dtype: &Dtype) -> Option<DataType> {
    Some(match dtype {
        Dtype::Float32 => DataType::Float32,
        Dtype::Float64 => DataType::Float64,
        Dtype::Int64 => DataType::Int64,
        Dtype::Bool => DataType::Boolean,
        Dtype::String => DataType::Utf8,
        _ => return None,
    })
}

pub(crate) fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// The Arrow type LeRobot (via HF `datasets`) uses for a feature's column.
pub(crate) fn column_type(f: &FeatureSpec) -> Option<DataType> {
    match f.dtype {
        Dtype::Image => Some(DataType::Struct(image_fields())),
        Dtype::Video | Dtype::Other(_) => None,
        _ => {
            let p = primitive_type(&f.dtype)?;
            if f.shape == [1] {
                Some(p)
            } else {
                Some(DataType::FixedSizeList(element(p), f.shape[0] as i32))
            }
        }
    }
}

/// The `huggingface` schema metadata `datasets` writes for these features.
pub(crate) fn hf_features_json(features: &[FeatureSpec]) -> String {
    let mut feats = Ordered::default();
    for f in features {
        let mut o = Ordered::default();
        match f.dtype {
            Dtype::Image => {
                o.push("_type", serde_json::json!("Image"));
            }
            _ => {
                let mut v = Ordered::default();
                v.push("dtype", serde_json::json!(f.dtype.as_str()));
                v.push("_type", serde_json::json!("Value"));
                if f.shape == [1] {
                    o = v;
                } else {
                    o.push("feature", v);
                    o.push("length", serde_json::json!(f.shape[0]));
                    o.push("_type", serde_json::json!("List"));
                }
            }
        }
        feats.push(&f.name, o);
    }
    let mut info = Ordered::default();
    info.push("features", feats);
    let mut top = Ordered::default();
    top.push("info", OrderedOrJson::Ordered(info));
    serde_json::to_string(&top).expect("JSON to memory")
}

/// A list column where every row is a flat vector nested into `shape`
/// (`[d]` → `list<x>`, `[3,1,1]` → `list<list<list<x>>>`).
pub(crate) fn nested_list(rows: &[&[f64]], shape: &[usize], kind: MinMaxKind) -> ArrayRef {
    let values: Vec<f64> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    let mut arr: ArrayRef = match kind {
        MinMaxKind::Float => Arc::new(Float64Array::from(values)),
        MinMaxKind::Int => Arc::new(Int64Array::from(
            values.iter().map(|&x| x as i64).collect::<Vec<_>>(),
        )),
        MinMaxKind::Bool => Arc::new(BooleanArray::from(
            values.iter().map(|&x| x != 0.0).collect::<Vec<_>>(),
        )),
    };
    let n = rows.len();
    for k in (0..shape.len()).rev() {
        let lists: usize = n * shape[..k].iter().product::<usize>();
        let len = shape[k];
        let offsets = OffsetBuffer::from_lengths(std::iter::repeat_n(len, lists));
        let field = element(arr.data_type().clone());
        arr = Arc::new(ListArray::new(field, offsets, arr, None));
    }
    arr
}

/// Row `row` of a (possibly nested) numeric list column, flattened to f64,
/// with its shape. Bools become 0/1.
pub(crate) fn flatten_row(arr: &dyn Array, row: usize) -> Result<(Vec<f64>, Vec<usize>), String> {
    let mut out = Vec::new();
    let mut shape = Vec::new();
    match arr.data_type() {
        DataType::List(_) | DataType::LargeList(_) | DataType::FixedSizeList(_, _) => {
            let child = list_value(arr, row)?;
            flatten_into(child.as_ref(), &mut out, &mut shape, 0)?;
        }
        _ => {
            push_scalar(arr, row, &mut out)?;
            shape.push(1);
        }
    }
    Ok((out, shape))
}

fn list_value(arr: &dyn Array, row: usize) -> Result<ArrayRef, String> {
    if arr.is_null(row) {
        return Err(format!("row {row} is null"));
    }
    Ok(match arr.data_type() {
        DataType::List(_) => arr.as_list::<i32>().value(row),
        DataType::LargeList(_) => arr.as_list::<i64>().value(row),
        DataType::FixedSizeList(_, _) => arr.as_fixed_size_list().value(row),
        other => return Err(format!("expected a list, got {other}")),
    })
}

fn flatten_into(
    arr: &dyn Array,
    out: &mut Vec<f64>,
    shape: &mut Vec<usize>,
    depth: usize,
) -> Result<(), String> {
    if shape.len() == depth {
        shape.push(arr.len());
    } else if shape[depth] != arr.len() {
        return Err("ragged nested list".into());
    }
    match arr.data_type() {
        DataType::List(_) | DataType::LargeList(_) | DataType::FixedSizeList(_, _) => {
            for i in 0..arr.len() {
                let c = list_value(arr, i)?;
                flatten_into(c.as_ref(), out, shape, depth + 1)?;
            }
            Ok(())
        }
        _ => {
            for i in 0..arr.len() {
                push_scalar(arr, i, out)?;
            }
            Ok(())
        }
    }
}

fn push_scalar(arr: &dyn Array, i: usize, out: &mut Vec<f64>) -> Result<(), String> {
    if arr.is_null(i) {
        out.push(f64::NAN);
        return Ok(());
    }
    let v = match arr.data_type() {
        DataType::Float64 => arr.as_primitive::<Float64Type>().value(i),
        DataType::Float32 => arr.as_primitive::<Float32Type>().value(i) as f64,
        DataType::Int64 => arr.as_primitive::<Int64Type>().value(i) as f64,
        DataType::Int32 => arr.as_primitive::<Int32Type>().value(i) as f64,
        DataType::UInt8 => arr.as_primitive::<UInt8Type>().value(i) as f64,
        DataType::Boolean => {
            if arr.as_boolean().value(i) {
                1.0
            } else {
                0.0
            }
        }
        other => return Err(format!("expected numbers, got {other}")),
    };
    out.push(v);
    Ok(())
}

/// Row `row` of an integer column as usize.
pub(crate) fn int_at(arr: &dyn Array, row: usize) -> Result<i64, String> {
    if arr.is_null(row) {
        return Err(format!("row {row} is null"));
    }
    Ok(match arr.data_type() {
        DataType::Int64 => arr.as_primitive::<Int64Type>().value(row),
        DataType::Int32 => arr.as_primitive::<Int32Type>().value(row) as i64,
        other => return Err(format!("expected an integer column, got {other}")),
    })
}

/// Row `row` of a float column as f64.
pub(crate) fn float_at(arr: &dyn Array, row: usize) -> Result<f64, String> {
    if arr.is_null(row) {
        return Err(format!("row {row} is null"));
    }
    Ok(match arr.data_type() {
        DataType::Float64 => arr.as_primitive::<Float64Type>().value(row),
        DataType::Float32 => arr.as_primitive::<Float32Type>().value(row) as f64,
        DataType::Int64 => arr.as_primitive::<Int64Type>().value(row) as f64,
        other => return Err(format!("expected a float column, got {other}")),
    })
}

/// Row `row` of a string (or binary) column; binary must be UTF-8.
pub(crate) fn str_at(arr: &dyn Array, row: usize) -> Result<String, String> {
    if arr.is_null(row) {
        return Err(format!("row {row} is null"));
    }
    match arr.data_type() {
        DataType::Utf8 => Ok(arr.as_string::<i32>().value(row).to_string()),
        DataType::LargeUtf8 => Ok(arr.as_string::<i64>().value(row).to_string()),
        DataType::Utf8View => Ok(arr.as_string_view().value(row).to_string()),
        DataType::Binary => utf8(arr.as_binary::<i32>().value(row), row),
        DataType::LargeBinary => utf8(arr.as_binary::<i64>().value(row), row),
        other => Err(format!("expected strings, got {other}")),
    }
}

fn utf8(b: &[u8], row: usize) -> Result<String, String> {
    String::from_utf8(b.to_vec()).map_err(|e| format!("row {row} is not valid UTF-8 ({e})"))
}

/// Row `row` of a list-of-strings column.
pub(crate) fn str_list_at(arr: &dyn Array, row: usize) -> Result<Vec<String>, String> {
    let child = list_value(arr, row)?;
    (0..child.len())
        .map(|i| str_at(child.as_ref(), i).map_err(|e| format!("row {row}: item {i}: {e}")))
        .collect()
}
