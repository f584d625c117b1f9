//! The on-disk index: one safetensors file.
//!
//! | tensor | dtype | shape | what |
//! |---|---|---|---|
//! | `features` | F32 | (N, d) | the indexed rows (normalised if the metric says so) |
//! | `source_rows` | I64 | (N,) | row of the source features each indexed row came from |
//! | `groups` | I64 | (N,) | optional: episode id per row, for exclusion |
//! | `pca_basis` | F64 | (r, d) | optional: orthonormal pruning basis |
//!
//! The safetensors metadata holds `distal_index`, whose value is the JSON
//! of [`IndexMeta`](super::IndexMeta) (format tag, dim, count, metric,
//! source hash, …), and `distal_tensors_sha256`, the SHA-256 of the stored
//! tensors, verified on load (one pass) unless the caller opts out. On
//! load, `features` is memory-mapped; the centred copy and the projections
//! are recomputed.

use super::{fmt_err, io_err};
use std::collections::HashMap;
use std::path::Path;

use memmap2::Mmap;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use sha2::{Digest, Sha256};

use super::{IndexMeta, KnnIndex, Rows};
use crate::error::Result;

/// Format tag written into every index file.
pub const INDEX_FORMAT: &str = "distal-knn-index/1";

const META_KEY: &str = "distal_index";

/// The metadata key of the stored tensors' checksum (see `tensors_sha256`).
const SUM_KEY: &str = "distal_tensors_sha256";

/// A read-only f32 matrix inside a memory-mapped file.
pub(crate) struct MappedF32 {
    map: Mmap,
    start: usize,
    len: usize,
}

impl MappedF32 {
    pub(crate) fn as_slice(&self) -> &[f32] {
        // Alignment and length were checked when the mapping was created.
        bytemuck::cast_slice(&self.map[self.start..self.start + self.len * 4])
    }
}

pub(super) fn save(index: &KnnIndex, path: &Path) -> Result<()> {
    let (n, d) = (index.meta.count, index.meta.dim);
    let features = bytemuck::cast_slice::<f32, u8>(index.rows.as_slice());
    let source_rows = bytemuck::cast_slice::<i64, u8>(&index.source_rows);
    let view = |dtype, shape: Vec<usize>, data| {
        TensorView::new(dtype, shape, data).map_err(|e| fmt_err(path, "tensors", e.to_string()))
    };
    let mut tensors = vec![
        (
            "features".to_string(),
            view(Dtype::F32, vec![n, d], features)?,
        ),
        (
            "source_rows".to_string(),
            view(Dtype::I64, vec![n], source_rows)?,
        ),
    ];
    if let Some(g) = &index.groups {
        tensors.push((
            "groups".to_string(),
            view(Dtype::I64, vec![n], bytemuck::cast_slice(g))?,
        ));
    }
    if let Some(p) = &index.pca {
        tensors.push((
            "pca_basis".to_string(),
            view(Dtype::F64, vec![p.r, d], bytemuck::cast_slice(&p.basis))?,
        ));
    }
    let meta_json =
        serde_json::to_string(&index.meta).map_err(|e| fmt_err(path, META_KEY, e.to_string()))?;
    let sum = tensors_sha256(tensors.iter().map(|(k, v)| (k.as_str(), v)));
    let info = HashMap::from([
        (META_KEY.to_string(), meta_json),
        (SUM_KEY.to_string(), sum),
    ]);

    let pending = crate::atomic::PendingFile::new(path)?;
    safetensors::serialize_to_file(tensors, Some(info), pending.path())
        .map_err(|e| fmt_err(path, "file", e.to_string()))?;
    pending.commit()
}

/// SHA-256 over the stored tensors in file order of the table above: for
/// each, its name, dtype, shape and raw little-endian bytes.
fn tensors_sha256<'a>(tensors: impl Iterator<Item = (&'a str, &'a TensorView<'a>)>) -> String {
    let mut h = Sha256::new();
    h.update(b"distal-knn-tensors-v1");
    for (name, t) in tensors {
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update(format!("{:?}", t.dtype()).as_bytes());
        h.update((t.shape().len() as u64).to_le_bytes());
        for &s in t.shape() {
            h.update((s as u64).to_le_bytes());
        }
        h.update((t.data().len() as u64).to_le_bytes());
        h.update(t.data());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The tensor names of an index, in the order the checksum covers them.
const TENSOR_ORDER: [&str; 4] = ["features", "source_rows", "groups", "pca_basis"];

pub(super) fn load(path: &Path, verify: bool) -> Result<KnnIndex> {
    let file = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    // SAFETY: `Mmap::map` is unsafe because the mapped bytes could change if
    // another process modified the file while it is mapped. distal never
    // writes an index file in place: `save` writes a new file and renames it
    // over the old name, which leaves the mapped inode untouched. Modifying
    // index files in place by other means while distal runs is unsupported
    // (documented in docs/FORMATS.md). The mapping is only ever read.
    let map = unsafe { Mmap::map(&file) }.map_err(|e| io_err(path, e))?;
    let st = SafeTensors::deserialize(&map).map_err(|e| fmt_err(path, "header", e.to_string()))?;
    let (_, header) =
        SafeTensors::read_metadata(&map).map_err(|e| fmt_err(path, "header", e.to_string()))?;
    let meta_json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| fmt_err(path, META_KEY, "missing: not a distal index file"))?;
    let meta: IndexMeta = serde_json::from_str(meta_json)
        .map_err(|e| fmt_err(path, META_KEY, format!("unreadable: {e}")))?;
    if meta.format != INDEX_FORMAT {
        return Err(fmt_err(
            path,
            "format",
            format!("is `{}`, this distal reads `{INDEX_FORMAT}`", meta.format),
        ));
    }
    let (n, d) = (meta.count, meta.dim);
    if n == 0 || d == 0 {
        return Err(fmt_err(
            path,
            "count",
            format!("empty index ({n} rows of dimension {d})"),
        ));
    }
    if verify {
        let Some(want) = header.metadata().as_ref().and_then(|m| m.get(SUM_KEY)) else {
            return Err(fmt_err(
                path,
                SUM_KEY,
                "missing: the index was written before distal checksummed its tensors; \
                 rebuild it, or load it unchecked (`distal knn --no-verify`)",
            ));
        };
        let mut present = Vec::new();
        for name in TENSOR_ORDER {
            if let Ok(t) = st.tensor(name) {
                present.push((name, t));
            }
        }
        let got = tensors_sha256(present.iter().map(|(k, v)| (*k, v)));
        if &got != want {
            return Err(fmt_err(
                path,
                SUM_KEY,
                format!(
                    "the stored tensors do not match their checksum (file edited or damaged): \
                     metadata says {want}, the data hashes to {got}; rebuild the index"
                ),
            ));
        }
    }

    let tensor = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<TensorView<'_>> {
        let t = st
            .tensor(name)
            .map_err(|_| fmt_err(path, name, "missing tensor"))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(fmt_err(
                path,
                name,
                format!(
                    "is {:?} {:?}, expected {:?} {:?}",
                    t.dtype(),
                    t.shape(),
                    dtype,
                    shape
                ),
            ));
        }
        Ok(t)
    };

    let feat = tensor("features", Dtype::F32, &[n, d])?;
    let start = feat.data().as_ptr() as usize - map.as_ptr() as usize;
    let aligned = bytemuck::try_cast_slice::<u8, f32>(feat.data()).is_ok();
    let rows_vec: Option<Vec<f32>> = if aligned {
        None
    } else {
        // Files from other writers may not align the data; copy then.
        Some(
            feat.data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        )
    };
    let features_slice: &[f32] = match &rows_vec {
        Some(v) => v,
        None => bytemuck::cast_slice(feat.data()),
    };
    crate::error::check_finite("features", features_slice)
        .map_err(|e| fmt_err(path, "features", e.to_string()))?;

    let read_i64 = |name: &str| -> Result<Vec<i64>> {
        let t = tensor(name, Dtype::I64, &[n])?;
        Ok(t.data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect())
    };
    let source_rows = read_i64("source_rows")?;
    if let Some((i, r)) = source_rows
        .iter()
        .enumerate()
        .find(|(_, r)| **r < 0 || **r as usize >= meta.source_count)
    {
        return Err(fmt_err(
            path,
            "source_rows",
            format!("entry {i} = {r} is outside 0..{}", meta.source_count),
        ));
    }
    let groups = if st.tensor("groups").is_ok() {
        Some(read_i64("groups")?)
    } else {
        None
    };
    let basis = if meta.pca_dim > 0 {
        let r = meta.pca_dim;
        let t = tensor("pca_basis", Dtype::F64, &[r, d])?;
        let b: Vec<f64> = t
            .data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        check_orthonormal(&b, r, d).map_err(|msg| fmt_err(path, "pca_basis", msg))?;
        Some(b)
    } else {
        None
    };
    drop(st);
    let rows = match rows_vec {
        Some(v) => Rows::Owned(v),
        None => Rows::Mapped(MappedF32 {
            map,
            start,
            len: n * d,
        }),
    };
    let basis = match basis {
        Some(b) => super::BasisSource::Stored(b),
        None => super::BasisSource::Fit { min_explained: 0.0 },
    };
    KnnIndex::assemble(meta, rows, source_rows, groups, basis)
}

/// The pruning bound is only valid for an orthonormal basis; a damaged file
/// must not silently change results.
fn check_orthonormal(b: &[f64], r: usize, d: usize) -> std::result::Result<(), String> {
    if let Some(i) = b.iter().position(|v| !v.is_finite()) {
        return Err(format!("non-finite value at position {i}"));
    }
    for i in 0..r {
        for j in 0..=i {
            let dot: f64 = (0..d).map(|t| b[i * d + t] * b[j * d + t]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-9 {
                return Err(format!(
                    "rows {i} and {j} are not orthonormal (dot = {dot})"
                ));
            }
        }
    }
    Ok(())
}
