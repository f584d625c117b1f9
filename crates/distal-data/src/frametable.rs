//! Per-frame result tables keyed like LeRobot's frames: `index` (the
//! dataset's global frame index), `episode_index`, `frame_index`, then one
//! column per result (distance, reward, return, value, advantage, label…).
//!
//! A plain parquet file (snappy), written atomically, that pandas,
//! `datasets` or a LeRobot training script joins on `index`. It never
//! touches the dataset it describes.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

use crate::error::{Error, Result};

/// One result column.
#[derive(Debug, Clone, PartialEq)]
pub enum TableColumn {
    /// float64 values (NaN allowed, e.g. for unscored frames).
    F64(Vec<f64>),
    /// Booleans (e.g. the advantage label).
    Bool(Vec<bool>),
}

impl TableColumn {
    fn len(&self) -> usize {
        match self {
            TableColumn::F64(v) => v.len(),
            TableColumn::Bool(v) => v.len(),
        }
    }
}

/// Writes `columns` for frames whose episodes have `lengths` (in order,
/// global indices from `first_index`) to the parquet file `path`.
pub fn write_frame_table(
    path: &Path,
    lengths: &[usize],
    first_index: i64,
    columns: &[(&str, TableColumn)],
) -> Result<()> {
    let n: usize = lengths.iter().sum();
    for (name, c) in columns {
        if c.len() != n {
            return Err(Error::Usage(format!(
                "{}: column `{name}` has {} values for {n} frames",
                path.display(),
                c.len()
            )));
        }
        if ["index", "episode_index", "frame_index"].contains(name) {
            return Err(Error::Usage(format!(
                "{}: `{name}` is a key column",
                path.display()
            )));
        }
    }
    let (mut index, mut episode, mut frame) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for (e, &len) in lengths.iter().enumerate() {
        for t in 0..len {
            index.push(first_index + index.len() as i64);
            episode.push(e as i64);
            frame.push(t as i64);
        }
    }
    let mut fields = vec![
        Field::new("index", DataType::Int64, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("frame_index", DataType::Int64, false),
    ];
    let mut arrays: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from(index)),
        Arc::new(Int64Array::from(episode)),
        Arc::new(Int64Array::from(frame)),
    ];
    for (name, c) in columns {
        match c {
            TableColumn::F64(v) => {
                fields.push(Field::new(*name, DataType::Float64, false));
                arrays.push(Arc::new(Float64Array::from(v.clone())));
            }
            TableColumn::Bool(v) => {
                fields.push(Field::new(*name, DataType::Boolean, false));
                arrays.push(Arc::new(BooleanArray::from(v.clone())));
            }
        }
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays)
        .map_err(|e| Error::Usage(format!("internal: building {}: {e}", path.display())))?;
    // Atomic: a temporary file beside `path`, renamed into place.
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.partial"));
    let write = || -> Result<()> {
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props))
            .map_err(|e| Error::parquet(path, e))?;
        w.write(&batch).map_err(|e| Error::parquet(path, e))?;
        w.close().map_err(|e| Error::parquet(path, e))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    };
    let r = write();
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    #[test]
    fn writes_keys_and_columns_and_rejects_bad_lengths() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        write_frame_table(
            &p,
            &[2, 1],
            10,
            &[
                ("reward", TableColumn::F64(vec![-0.5, f64::NAN, -1.0])),
                ("label", TableColumn::Bool(vec![true, false, true])),
            ],
        )
        .unwrap();
        let f = std::fs::File::open(&p).unwrap();
        let mut r = ParquetRecordBatchReaderBuilder::try_new(f)
            .unwrap()
            .build()
            .unwrap();
        let b = r.next().unwrap().unwrap();
        let col = |n: &str| b.column(b.schema().index_of(n).unwrap()).clone();
        let i64s = |n: &str| {
            col(n)
                .as_any()
                .downcast_ref::<Int64Array>()
                .unwrap()
                .values()
                .to_vec()
        };
        assert_eq!(i64s("index"), vec![10, 11, 12]);
        assert_eq!(i64s("episode_index"), vec![0, 0, 1]);
        assert_eq!(i64s("frame_index"), vec![0, 1, 0]);
        let rw = col("reward");
        let rw = rw.as_any().downcast_ref::<Float64Array>().unwrap();
        assert_eq!(rw.value(0), -0.5);
        assert!(rw.value(1).is_nan());
        let lb = col("label");
        let lb = lb.as_any().downcast_ref::<BooleanArray>().unwrap();
        assert!(lb.value(0) && !lb.value(1) && lb.value(2));
        let bad = dir.path().join("bad.parquet");
        let e = write_frame_table(&bad, &[2], 0, &[("x", TableColumn::F64(vec![1.0]))]);
        assert!(e.unwrap_err().to_string().contains("`x` has 1 values"));
        assert!(!bad.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no partial file left"
        );
    }
}
