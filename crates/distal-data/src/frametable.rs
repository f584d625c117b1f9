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
    // distal's one rule for outputs: missing parent directories are created
    // (after every input check has passed).
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    // Atomic: a temporary file beside `path` (removed on error), renamed
    // into place.
    let pending = crate::fsutil::pending_file(path)?;
    let file = std::fs::File::create(pending.path()).map_err(|e| Error::io(path, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props))
        .map_err(|e| Error::parquet(path, e))?;
    w.write(&batch).map_err(|e| Error::parquet(path, e))?;
    w.close().map_err(|e| Error::parquet(path, e))?;
    crate::fsutil::commit(pending)
}

/// A per-frame table read back: its key columns and its result columns,
/// in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameTable {
    path: std::path::PathBuf,
    /// `index`, one per row.
    pub index: Vec<i64>,
    /// `episode_index`, one per row.
    pub episode_index: Vec<i64>,
    /// `frame_index`, one per row.
    pub frame_index: Vec<i64>,
    /// The other columns (float32 read as float64), in schema order.
    pub columns: Vec<(String, TableColumn)>,
}

impl FrameTable {
    /// Rows.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether it has no rows.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The file it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Names of the result columns.
    pub fn column_names(&self) -> Vec<&str> {
        self.columns.iter().map(|(n, _)| n.as_str()).collect()
    }

    fn column(&self, name: &str) -> Result<&TableColumn> {
        self.columns
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, c)| c)
            .ok_or_else(|| {
                Error::format(
                    &self.path,
                    name,
                    format!(
                        "no such column (the table has: {})",
                        self.column_names().join(", ")
                    ),
                )
            })
    }

    /// The float column `name`; an error names the file, the column and
    /// the columns it does have.
    pub fn f64_column(&self, name: &str) -> Result<&[f64]> {
        match self.column(name)? {
            TableColumn::F64(v) => Ok(v),
            TableColumn::Bool(_) => Err(Error::format(
                &self.path,
                name,
                "is boolean, a float column is needed",
            )),
        }
    }

    /// The boolean column `name`.
    pub fn bool_column(&self, name: &str) -> Result<&[bool]> {
        match self.column(name)? {
            TableColumn::Bool(v) => Ok(v),
            TableColumn::F64(_) => Err(Error::format(
                &self.path,
                name,
                "is a float column, a boolean one is needed",
            )),
        }
    }

    /// Checks that the rows are exactly the frames of episodes with
    /// `lengths` (global indices from `first_index`), in order: the table
    /// was made for this dataset. The error names the first row that
    /// differs.
    pub fn check_frames(&self, lengths: &[usize], first_index: i64) -> Result<()> {
        let n: usize = lengths.iter().sum();
        if self.len() != n {
            return Err(Error::format(
                &self.path,
                "index",
                format!(
                    "{} rows, but the dataset has {n} frames in {} episodes: the table belongs to another dataset",
                    self.len(),
                    lengths.len()
                ),
            ));
        }
        let mut row = 0;
        for (e, &len) in lengths.iter().enumerate() {
            for t in 0..len {
                let want = (first_index + row as i64, e as i64, t as i64);
                let got = (
                    self.index[row],
                    self.episode_index[row],
                    self.frame_index[row],
                );
                if got != want {
                    return Err(Error::format(
                        &self.path,
                        "index/episode_index/frame_index",
                        format!(
                            "row {row} is (index {}, episode {}, frame {}), the dataset's frame there is (index {}, episode {e}, frame {t}): the table belongs to another dataset or is not in frame order",
                            got.0, got.1, got.2, want.0
                        ),
                    ));
                }
                row += 1;
            }
        }
        Ok(())
    }
}

/// Reads a per-frame table written by [`write_frame_table`] (or by pandas
/// with the same key columns): int64 (or int32) keys `index`,
/// `episode_index`, `frame_index`, and float64, float32 or boolean result
/// columns. Nulls and other column types are errors that name the file and
/// the column.
pub fn read_frame_table(path: &Path) -> Result<FrameTable> {
    use arrow_array::{Array, Float32Array, Int32Array};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| Error::parquet(path, e))?
        .build()
        .map_err(|e| Error::parquet(path, e))?;
    let mut keys: [Vec<i64>; 3] = Default::default();
    let key_names = ["index", "episode_index", "frame_index"];
    let mut columns: Vec<(String, TableColumn)> = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| Error::format(path, "data", e.to_string()))?;
        let schema = batch.schema();
        for (k, name) in key_names.iter().enumerate() {
            let i = schema.index_of(name).map_err(|_| {
                Error::format(path, *name, "missing key column (a per-frame table needs index, episode_index and frame_index)")
            })?;
            let col = batch.column(i);
            if col.null_count() > 0 {
                return Err(Error::format(path, *name, "has nulls"));
            }
            if let Some(a) = col.as_any().downcast_ref::<Int64Array>() {
                keys[k].extend_from_slice(a.values());
            } else if let Some(a) = col.as_any().downcast_ref::<Int32Array>() {
                keys[k].extend(a.values().iter().map(|&x| i64::from(x)));
            } else {
                return Err(Error::format(
                    path,
                    *name,
                    format!("has type {}, int64 is needed", col.data_type()),
                ));
            }
        }
        if columns.is_empty() {
            for f in schema.fields() {
                if key_names.contains(&f.name().as_str()) {
                    continue;
                }
                let c = match f.data_type() {
                    DataType::Float64 | DataType::Float32 => TableColumn::F64(Vec::new()),
                    DataType::Boolean => TableColumn::Bool(Vec::new()),
                    other => {
                        return Err(Error::format(
                            path,
                            f.name(),
                            format!(
                                "has type {other}; result columns are float64, float32 or bool"
                            ),
                        ));
                    }
                };
                columns.push((f.name().clone(), c));
            }
        }
        for (name, c) in &mut columns {
            let i = schema
                .index_of(name)
                .map_err(|_| Error::format(path, name.as_str(), "missing in a later row group"))?;
            let col = batch.column(i);
            if col.null_count() > 0 {
                return Err(Error::format(path, name.as_str(), "has nulls"));
            }
            let any = col.as_any();
            match c {
                TableColumn::F64(v) => {
                    if let Some(a) = any.downcast_ref::<Float64Array>() {
                        v.extend_from_slice(a.values());
                    } else if let Some(a) = any.downcast_ref::<Float32Array>() {
                        v.extend(a.values().iter().map(|&x| f64::from(x)));
                    } else {
                        return Err(Error::format(
                            path,
                            name.as_str(),
                            "changes type between row groups",
                        ));
                    }
                }
                TableColumn::Bool(v) => {
                    let a = any.downcast_ref::<BooleanArray>().ok_or_else(|| {
                        Error::format(path, name.as_str(), "changes type between row groups")
                    })?;
                    v.extend((0..a.len()).map(|j| a.value(j)));
                }
            }
        }
    }
    let [index, episode_index, frame_index] = keys;
    Ok(FrameTable {
        path: path.to_path_buf(),
        index,
        episode_index,
        frame_index,
        columns,
    })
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

    #[test]
    fn reads_back_what_it_wrote_and_checks_the_frames() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        write_frame_table(
            &p,
            &[2, 1],
            0,
            &[
                ("reward", TableColumn::F64(vec![-0.5, 0.25, -1.0])),
                ("label", TableColumn::Bool(vec![true, false, true])),
            ],
        )
        .unwrap();
        let t = read_frame_table(&p).unwrap();
        assert_eq!(t.len(), 3);
        assert_eq!(t.episode_index, vec![0, 0, 1]);
        assert_eq!(t.frame_index, vec![0, 1, 0]);
        assert_eq!(t.f64_column("reward").unwrap(), &[-0.5, 0.25, -1.0]);
        assert_eq!(t.bool_column("label").unwrap(), &[true, false, true]);
        t.check_frames(&[2, 1], 0).unwrap();
        let e = t.f64_column("value").unwrap_err().to_string();
        assert!(
            e.contains("t.parquet") && e.contains("value") && e.contains("reward, label"),
            "{e}"
        );
        assert!(
            t.f64_column("label")
                .unwrap_err()
                .to_string()
                .contains("boolean")
        );
        let e = t.check_frames(&[1, 2], 0).unwrap_err().to_string();
        assert!(e.contains("row 1"), "{e}");
        let e = t.check_frames(&[2, 2], 0).unwrap_err().to_string();
        assert!(e.contains("3 rows") && e.contains("4 frames"), "{e}");
        let e = read_frame_table(&dir.path().join("nope.parquet"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope.parquet"), "{e}");
    }
}
