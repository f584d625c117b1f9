//! distal's per-frame results next to a dataset, never in it:
//!
//! - [`write_copy_with_sidecar`]: a copy of the dataset with
//!   `meta/distal_{tag}.parquet`, a table keyed by `index`,
//!   `episode_index`, `frame_index` (see [`crate::frametable`]) that
//!   LeRobot ignores and pandas joins on `index`;
//! - [`write_copy_with_columns`]: a copy whose data parquet files carry the
//!   results as extra per-frame features (declared in `info.json`, with
//!   `meta/stats.json` entries on v3.0), so LeRobot training scripts get
//!   them in every item. [`ColumnNaming::EvoRl`] names them as Evo-RL does
//!   (`complementary_info.{name}_{tag}`).
//!
//! Both write the whole copy into a hidden sibling directory and rename it
//! into place: the input is only read, and a failed copy leaves nothing at
//! the destination. Files are copied (not linked), so editing the copy
//! can never touch the input.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, BooleanArray, Float32Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::Value as Json;

use crate::arrowutil::hf_features_json;
use crate::error::{Error, Result};
use crate::feature::{Dtype, FeatureSpec};
use crate::frametable::{TableColumn, write_frame_table};
use crate::info::{INFO_PATH, STATS_PATH};
use crate::reader::Dataset;
use crate::stats::{MinMaxKind, numeric_stats, stats_json};

/// How [`write_copy_with_columns`] names the added features.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ColumnNaming {
    /// As given (e.g. `distal.value`).
    Plain,
    /// Evo-RL's `complementary_info.{name}_{tag}`, e.g.
    /// `complementary_info.advantage_distal`.
    EvoRl {
        /// The run tag.
        tag: String,
    },
}

impl ColumnNaming {
    /// The feature name for result column `name`.
    pub fn name(&self, name: &str) -> String {
        match self {
            ColumnNaming::Plain => name.to_string(),
            ColumnNaming::EvoRl { tag } => format!("complementary_info.{name}_{tag}"),
        }
    }
}

/// The sidecar table's path inside a dataset copy.
pub fn sidecar_table_path(tag: &str) -> String {
    format!("meta/distal_{tag}.parquet")
}

fn check_tag(tag: &str) -> Result<()> {
    if tag.is_empty()
        || !tag
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(Error::Usage(format!(
            "tag {tag:?}: use letters, digits, '_' and '-' only"
        )));
    }
    Ok(())
}

fn check_columns(ds: &Dataset, columns: &[(&str, TableColumn)]) -> Result<()> {
    let n = ds.num_frames();
    for (name, c) in columns {
        let len = match c {
            TableColumn::F64(v) => v.len(),
            TableColumn::Bool(v) => v.len(),
        };
        if len != n {
            return Err(Error::Usage(format!(
                "column `{name}` has {len} values, the dataset has {n} frames"
            )));
        }
    }
    Ok(())
}

/// Prepare `dst` (absent or an empty directory) and a temp dir beside it.
fn start(ds: &Dataset, dst: &Path) -> Result<PathBuf> {
    check_destination(ds, dst)?;
    crate::writer::make_temp_dir(dst)
}

/// `dst` may receive a copy of `ds`: it is absent or an empty directory, and
/// neither the input dataset nor inside it.
fn check_destination(ds: &Dataset, dst: &Path) -> Result<()> {
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    };
    if same(ds.root(), dst) || dst.starts_with(ds.root()) {
        return Err(Error::Usage(format!(
            "{}: the copy must not be the input dataset or inside it",
            dst.display()
        )));
    }
    match std::fs::read_dir(dst) {
        Ok(mut it) => {
            if it.next().is_some() {
                return Err(Error::Exists {
                    path: dst.to_path_buf(),
                });
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(_) => {
            return Err(Error::Exists {
                path: dst.to_path_buf(),
            });
        }
    }
    Ok(())
}

fn finish(tmp: &Path, dst: &Path) -> Result<PathBuf> {
    crate::fsutil::move_into_place(tmp, dst)?;
    Ok(dst.to_path_buf())
}

/// Copy every file under `from` to `to`, except the relative paths in
/// `skip`.
fn copy_tree(from: &Path, to: &Path, rel: &Path, skip: &[String]) -> Result<()> {
    let here = from.join(rel);
    for e in std::fs::read_dir(&here).map_err(|e| Error::io(&here, e))? {
        let e = e.map_err(|e| Error::io(&here, e))?;
        let r = rel.join(e.file_name());
        let ft = e.file_type().map_err(|x| Error::io(e.path(), x))?;
        if ft.is_dir() {
            let d = to.join(&r);
            std::fs::create_dir_all(&d).map_err(|x| Error::io(&d, x))?;
            copy_tree(from, to, &r, skip)?;
        } else if !skip.iter().any(|s| Path::new(s) == r) {
            let t = to.join(&r);
            std::fs::copy(e.path(), &t).map_err(|x| Error::io(&t, x))?;
        }
    }
    Ok(())
}

fn guarded<T>(tmp: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    let r = f();
    if r.is_err() {
        let _ = std::fs::remove_dir_all(tmp);
    }
    r
}

/// Copy `ds` to `dst` and add `meta/distal_{tag}.parquet` holding
/// `columns` (one value per frame, in global `index` order) keyed by
/// `index`, `episode_index`, `frame_index`. Returns `dst`.
pub fn write_copy_with_sidecar(
    ds: &Dataset,
    dst: &Path,
    tag: &str,
    columns: &[(&str, TableColumn)],
) -> Result<PathBuf> {
    check_tag(tag)?;
    check_columns(ds, columns)?;
    let tmp = start(ds, dst)?;
    guarded(&tmp, || {
        copy_tree(ds.root(), &tmp, Path::new(""), &[])?;
        let lengths: Vec<usize> = ds.episodes().iter().map(|e| e.length).collect();
        write_frame_table(&tmp.join(sidecar_table_path(tag)), &lengths, 0, columns)?;
        finish(&tmp, dst)
    })
}

/// Copy `ds` to `dst` with `columns` added to every data file as
/// per-frame features named by `naming`: float64 results become `float32`
/// features (LeRobot's dtype for scalars; NaN kept), bools `bool`, both of
/// shape `[1]`. `info.json` declares them; on v3.0 `meta/stats.json` gets
/// their stats. Returns `dst`.
pub fn write_copy_with_columns(
    ds: &Dataset,
    dst: &Path,
    columns: &[(&str, TableColumn)],
    naming: &ColumnNaming,
) -> Result<PathBuf> {
    let names = check_columns_copy(ds, columns, naming)?;
    let specs: Vec<FeatureSpec> = columns
        .iter()
        .zip(&names)
        .map(|((_, c), n)| match c {
            TableColumn::F64(_) => FeatureSpec::new(n, Dtype::Float32, vec![1]),
            TableColumn::Bool(_) => FeatureSpec::new(n, Dtype::Bool, vec![1]),
        })
        .collect();
    let tmp = start(ds, dst)?;
    guarded(&tmp, || {
        let files = ds.data_file_ranges();
        let mut skip: Vec<String> = files.iter().map(|(r, _, _)| r.clone()).collect();
        skip.push(INFO_PATH.into());
        skip.push(STATS_PATH.into());
        copy_tree(ds.root(), &tmp, Path::new(""), &skip)?;

        // info.json: the new features before LeRobot's defaults.
        let mut info = ds.info().clone();
        let at = info
            .features
            .iter()
            .position(|f| f.is_default())
            .unwrap_or(info.features.len());
        for (k, s) in specs.iter().enumerate() {
            info.features.insert(at + k, s.clone());
        }
        let in_parquet: Vec<FeatureSpec> = info
            .features
            .iter()
            .filter(|f| f.dtype != Dtype::Video)
            .cloned()
            .collect();
        let hf = hf_features_json(&in_parquet);

        for (rel, first, rows) in &files {
            let src = ds.root().join(rel);
            let out = tmp.join(rel);
            add_columns_to_file(&src, &out, *first, *rows, columns, &specs, &hf)?;
        }
        let info_path = tmp.join(INFO_PATH);
        std::fs::write(&info_path, info.to_json()).map_err(|e| Error::io(&info_path, e))?;

        // stats.json (v3.0; v2.1 keeps per-episode stats, left as they are).
        let src_stats = ds.root().join(STATS_PATH);
        if src_stats.is_file() {
            let text = std::fs::read_to_string(&src_stats).map_err(|e| Error::io(&src_stats, e))?;
            let mut v: Json = serde_json::from_str(&text).map_err(|e| Error::Json {
                path: src_stats.clone(),
                line: None,
                source: e,
            })?;
            let add: Vec<_> = columns
                .iter()
                .zip(&names)
                .map(|((_, c), n)| match c {
                    TableColumn::F64(x) => {
                        let finite: Vec<f64> = x
                            .iter()
                            .map(|&y| y as f32 as f64)
                            .filter(|y| y.is_finite())
                            .collect();
                        (
                            n.clone(),
                            numeric_stats(&finite, 1, true),
                            MinMaxKind::Float,
                        )
                    }
                    TableColumn::Bool(x) => {
                        let f: Vec<f64> = x.iter().map(|&b| b as u8 as f64).collect();
                        (n.clone(), numeric_stats(&f, 1, false), MinMaxKind::Bool)
                    }
                })
                .filter(|(_, s, _)| s.count > 0)
                .collect();
            if let (Json::Object(m), Json::Object(extra)) = (&mut v, stats_json(&add)) {
                m.extend(extra);
            }
            let dst_stats = tmp.join(STATS_PATH);
            std::fs::write(&dst_stats, crate::info::to_json_4(&v))
                .map_err(|e| Error::io(&dst_stats, e))?;
        }
        finish(&tmp, dst)
    })
}

/// Every check [`write_copy_with_columns`] makes before it writes anything
/// (the tag, the column lengths and names, and the destination: absent or
/// an empty directory, not the input nor inside it), so that a command with
/// several outputs can validate them all before writing any.
pub fn check_copy_with_columns(
    ds: &Dataset,
    dst: &Path,
    columns: &[(&str, TableColumn)],
    naming: &ColumnNaming,
) -> Result<()> {
    check_columns_copy(ds, columns, naming)?;
    check_destination(ds, dst)
}

/// The added features' names, checked.
fn check_columns_copy(
    ds: &Dataset,
    columns: &[(&str, TableColumn)],
    naming: &ColumnNaming,
) -> Result<Vec<String>> {
    if let ColumnNaming::EvoRl { tag } = naming {
        check_tag(tag)?;
    }
    check_columns(ds, columns)?;
    let names: Vec<String> = columns.iter().map(|(n, _)| naming.name(n)).collect();
    for (i, n) in names.iter().enumerate() {
        if ds.feature(n).is_some() || names[..i].contains(n) {
            return Err(Error::Usage(format!(
                "column `{n}` already exists in the dataset (or is given twice)"
            )));
        }
        if n.is_empty() || n.contains('/') {
            return Err(Error::Usage(format!(
                "column name {n:?}: non-empty, no '/'"
            )));
        }
    }
    Ok(names)
}

fn add_columns_to_file(
    src: &Path,
    out: &Path,
    first: usize,
    rows: usize,
    columns: &[(&str, TableColumn)],
    specs: &[FeatureSpec],
    hf: &str,
) -> Result<()> {
    let f = File::open(src).map_err(|e| Error::io(src, e))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| Error::parquet(src, e))?;
    let schema = b.schema().clone();
    let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    for s in specs {
        let t = if s.dtype == Dtype::Bool {
            DataType::Boolean
        } else {
            DataType::Float32
        };
        fields.push(Field::new(&s.name, t, true));
    }
    let mut md = schema.metadata().clone();
    md.insert("huggingface".to_string(), hf.to_string());
    let new_schema = Arc::new(Schema::new_with_metadata(fields, md));
    let reader = b.build().map_err(|e| Error::parquet(src, e))?;
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let file = File::create(out).map_err(|e| Error::io(out, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by(format!("distal-data {}", env!("CARGO_PKG_VERSION")))
        .build();
    let mut w = ArrowWriter::try_new(file, new_schema.clone(), Some(props))
        .map_err(|e| Error::parquet(out, e))?;
    let mut at = first;
    for batch in reader {
        let batch = batch.map_err(|e| Error::parquet(src, e.into()))?;
        let n = batch.num_rows();
        let mut cols: Vec<ArrayRef> = batch.columns().to_vec();
        for (_, c) in columns {
            cols.push(match c {
                TableColumn::F64(v) => Arc::new(Float32Array::from(
                    v[at..at + n].iter().map(|&x| x as f32).collect::<Vec<_>>(),
                )),
                TableColumn::Bool(v) => Arc::new(BooleanArray::from(v[at..at + n].to_vec())),
            });
        }
        let nb = RecordBatch::try_new(new_schema.clone(), cols).map_err(|e| {
            Error::Usage(format!(
                "internal: adding columns to {}: {e}",
                out.display()
            ))
        })?;
        w.write(&nb).map_err(|e| Error::parquet(out, e))?;
        // One row group per input batch keeps the input's layout roughly.
        w.flush().map_err(|e| Error::parquet(out, e))?;
        at += n;
    }
    w.close().map_err(|e| Error::parquet(out, e))?;
    if at != first + rows {
        return Err(Error::format(
            src,
            "index",
            format!("read {} rows, the episode metadata says {rows}", at - first),
        ));
    }
    Ok(())
}
