//! `.npy` input and output for the low-level commands, with errors that
//! name the file and what is wrong, and atomic writes.

use std::io::{BufReader, Seek};
use std::path::Path;

use distal_core::atomic::PendingFile;

use anyhow::{Context, Result, bail};
use npyz::{DType, Order, TypeChar, WriterBuilder};

/// An array read from a `.npy` file: data in C order and its shape.
pub struct Array<T> {
    pub data: Vec<T>,
    pub shape: Vec<usize>,
}

fn open(path: &Path) -> Result<npyz::NpyFile<BufReader<std::fs::File>>> {
    let f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let file_len = f
        .metadata()
        .with_context(|| format!("{}: cannot open", path.display()))?
        .len();
    let mut reader = BufReader::new(f);
    let header = npyz::NpyHeader::from_reader(&mut reader)
        .with_context(|| format!("{}: not a valid .npy file", path.display()))?;
    let data_start = reader
        .stream_position()
        .with_context(|| format!("{}: cannot read", path.display()))?;
    if header.order() == Order::Fortran {
        bail!(
            "{}: the array is in Fortran order; save it with np.save(path, np.ascontiguousarray(a))",
            path.display()
        );
    }
    check_data_size(path, &header, file_len.saturating_sub(data_start))?;
    Ok(npyz::NpyFile::with_header(header, reader))
}

/// The header's shape, multiplied out with checked arithmetic, must give
/// exactly the bytes that follow the header: a shape whose element count
/// overflows, a truncated file and trailing bytes are all errors (npyz
/// itself multiplies the shape out with wrapping arithmetic in release).
fn check_data_size(path: &Path, header: &npyz::NpyHeader, data_len: u64) -> Result<()> {
    let Some(item) = header.dtype().num_bytes() else {
        // Variable-size items (pickled objects) are refused with their own
        // error later.
        return Ok(());
    };
    let shape = header.shape();
    let bytes = shape
        .iter()
        .try_fold(1u64, |acc, &s| acc.checked_mul(s))
        .and_then(|n| n.checked_mul(item as u64));
    match bytes {
        None => bail!(
            "{}: the header's shape {shape:?} has more elements than any file can hold",
            path.display()
        ),
        Some(b) if b > data_len => bail!(
            "{}: truncated: shape {shape:?} needs {b} data bytes, the file has {data_len}",
            path.display()
        ),
        Some(b) if b < data_len => bail!(
            "{}: {} trailing bytes after the {b} data bytes of shape {shape:?}",
            path.display(),
            data_len - b
        ),
        Some(_) => Ok(()),
    }
}

fn type_of(
    path: &Path,
    npy: &npyz::NpyFile<BufReader<std::fs::File>>,
) -> Result<(TypeChar, u64, String)> {
    match npy.dtype() {
        DType::Plain(ts) => Ok((ts.type_char(), ts.size_field(), ts.to_string())),
        other => bail!(
            "{}: dtype {other:?} is a structured dtype; a plain numeric array is needed",
            path.display()
        ),
    }
}

fn shape(npy: &npyz::NpyFile<BufReader<std::fs::File>>) -> Vec<usize> {
    npy.shape().iter().map(|&s| s as usize).collect()
}

fn read_all<T: npyz::Deserialize>(
    path: &Path,
    npy: npyz::NpyFile<BufReader<std::fs::File>>,
) -> Result<Vec<T>> {
    npy.into_vec::<T>()
        .with_context(|| format!("{}: truncated or unreadable data", path.display()))
}

/// Embeddings `(N, d)` from a float32 `.npy` file or from a `.safetensors`
/// file as `distal embed` writes it (the tensor `features`; a file with a
/// single 2-D tensor may name it anything). `what` names it in errors.
pub fn read_embeddings(path: &Path, what: &str) -> Result<Array<f32>> {
    if path.extension().is_none_or(|e| e != "safetensors") {
        return read_f32_matrix(path, what);
    }
    let tensors =
        candle_core::safetensors::load(path, &candle_core::Device::Cpu).with_context(|| {
            format!(
                "{} ({what}): not a readable safetensors file",
                path.display()
            )
        })?;
    let ranks: Vec<(&str, usize)> = tensors
        .iter()
        .map(|(k, t)| (k.as_str(), t.rank()))
        .collect();
    let t = &tensors[features_tensor(path, what, &ranks)?];
    if t.dtype() != candle_core::DType::F32 {
        bail!(
            "{} ({what}): dtype is {:?}, expected F32",
            path.display(),
            t.dtype()
        );
    }
    let (n, d) = t.dims2().with_context(|| {
        format!(
            "{} ({what}): expected a 2-D (rows, dim) tensor",
            path.display()
        )
    })?;
    if n == 0 || d == 0 {
        bail!("{} ({what}): empty (shape [{n}, {d}])", path.display());
    }
    let data = t.flatten_all()?.to_vec1::<f32>()?;
    check_finite_matrix(path, what, &data, d)?;
    Ok(Array {
        data,
        shape: vec![n, d],
    })
}

/// Which tensor of a safetensors file holds the embeddings: `features`, or
/// the only 2-D tensor; otherwise an error listing the tensors.
fn features_tensor<'a>(path: &Path, what: &str, ranks: &[(&'a str, usize)]) -> Result<&'a str> {
    if let Some((name, _)) = ranks.iter().find(|(n, _)| *n == "features") {
        return Ok(name);
    }
    let two_d: Vec<&str> = ranks
        .iter()
        .filter(|(_, r)| *r == 2)
        .map(|(n, _)| *n)
        .collect();
    match two_d.as_slice() {
        [only] => Ok(only),
        _ => {
            let mut names: Vec<&str> = ranks.iter().map(|(n, _)| *n).collect();
            names.sort_unstable();
            bail!(
                "{} ({what}): no tensor `features` (tensors: {})",
                path.display(),
                names.join(", ")
            );
        }
    }
}

fn check_finite_matrix(path: &Path, what: &str, data: &[f32], cols: usize) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        bail!(
            "{} ({what}): non-finite value ({}) at row {}, column {}",
            path.display(),
            data[i],
            i / cols,
            i % cols
        );
    }
    Ok(())
}

/// The shape of a `.npy` header that must hold a non-empty 2-D float32
/// matrix; otherwise an error naming the file, `what`, and the fix.
fn f32_matrix_shape(
    path: &Path,
    what: &str,
    npy: &npyz::NpyFile<BufReader<std::fs::File>>,
) -> Result<Vec<usize>> {
    let (tc, size, descr) = type_of(path, npy)?;
    let shape = shape(npy);
    if tc != TypeChar::Float || size != 4 {
        bail!(
            "{} ({what}): dtype is {descr}, expected float32 (<f4); convert with a.astype(np.float32)",
            path.display()
        );
    }
    if shape.len() != 2 {
        bail!(
            "{} ({what}): shape is {shape:?}, expected 2-D (rows, dim)",
            path.display()
        );
    }
    if shape[0] == 0 || shape[1] == 0 {
        bail!("{} ({what}): empty (shape {shape:?})", path.display());
    }
    Ok(shape)
}

/// A 2-D float32 matrix, e.g. (N, d) embeddings. `what` names it in errors.
pub fn read_f32_matrix(path: &Path, what: &str) -> Result<Array<f32>> {
    let npy = open(path)?;
    let shape = f32_matrix_shape(path, what, &npy)?;
    let data = read_all::<f32>(path, npy)?;
    check_finite_matrix(path, what, &data, shape[1])?;
    Ok(Array { data, shape })
}

fn check_vector(path: &Path, what: &str, shape: &[usize]) -> Result<usize> {
    let n = match shape {
        [n] => *n,
        [n, 1] => *n,
        _ => bail!(
            "{} ({what}): shape is {shape:?}, expected 1-D (n,)",
            path.display()
        ),
    };
    if n == 0 {
        bail!("{} ({what}): empty", path.display());
    }
    Ok(n)
}

/// A 1-D float32 or float64 vector, as f64.
pub fn read_f64_vector(path: &Path, what: &str) -> Result<Vec<f64>> {
    let npy = open(path)?;
    let (tc, size, descr) = type_of(path, &npy)?;
    let shape = shape(&npy);
    check_vector(path, what, &shape)?;
    let data: Vec<f64> = match (tc, size) {
        (TypeChar::Float, 4) => read_all::<f32>(path, npy)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Float, 8) => read_all::<f64>(path, npy)?,
        _ => bail!(
            "{} ({what}): dtype is {descr}, expected float32 or float64",
            path.display()
        ),
    };
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        bail!(
            "{} ({what}): non-finite value ({}) at position {i}",
            path.display(),
            data[i]
        );
    }
    Ok(data)
}

/// A 1-D integer (or bool) vector, as i64.
pub fn read_i64_vector(path: &Path, what: &str) -> Result<Vec<i64>> {
    let npy = open(path)?;
    let (tc, size, descr) = type_of(path, &npy)?;
    let shape = shape(&npy);
    check_vector(path, what, &shape)?;
    Ok(match (tc, size) {
        (TypeChar::Bool, 1) => read_all::<bool>(path, npy)?
            .into_iter()
            .map(i64::from)
            .collect(),
        (TypeChar::Int, 1) => read_all::<i8>(path, npy)?
            .into_iter()
            .map(i64::from)
            .collect(),
        (TypeChar::Int, 2) => read_all::<i16>(path, npy)?
            .into_iter()
            .map(i64::from)
            .collect(),
        (TypeChar::Int, 4) => read_all::<i32>(path, npy)?
            .into_iter()
            .map(i64::from)
            .collect(),
        (TypeChar::Int, 8) => read_all::<i64>(path, npy)?,
        (TypeChar::Uint, 1) => read_all::<u8>(path, npy)?
            .into_iter()
            .map(i64::from)
            .collect(),
        (TypeChar::Uint, 2) => read_all::<u16>(path, npy)?
            .into_iter()
            .map(i64::from)
            .collect(),
        (TypeChar::Uint, 4) => read_all::<u32>(path, npy)?
            .into_iter()
            .map(i64::from)
            .collect(),
        _ => bail!(
            "{} ({what}): dtype is {descr}, expected an integer or bool array",
            path.display()
        ),
    })
}

/// 0/1 labels (any integer or bool dtype); anything else is an error.
pub fn read_binary_labels(path: &Path, what: &str) -> Result<Vec<bool>> {
    let v = read_i64_vector(path, what)?;
    v.iter()
        .enumerate()
        .map(|(i, &x)| match x {
            0 => Ok(false),
            1 => Ok(true),
            _ => bail!(
                "{} ({what}): values must be 0 or 1, found {x} at position {i}",
                path.display()
            ),
        })
        .collect()
}

/// distal's one rule for outputs: a missing parent directory of an output
/// is created (as `mkdir -p` would), once every input has been checked.
pub fn create_parent(dest: &Path) -> Result<()> {
    if let Some(dir) = dest.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create the directory", dir.display()))?;
    }
    Ok(())
}

/// Writes an array to a temporary file beside `dest` (creating `dest`'s
/// directory if needed); call [`PendingFile::commit`] once every output of
/// the command is written.
pub fn write_pending<T: npyz::AutoSerialize>(
    dest: &Path,
    data: &[T],
    shape: &[usize],
) -> Result<PendingFile> {
    create_parent(dest)?;
    let pending = PendingFile::new(dest)?;
    let file = pending.create()?;
    let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(std::io::BufWriter::new(file))
        .begin_nd()
        .with_context(|| format!("{}: cannot write", dest.display()))?;
    w.extend(data.iter())
        .with_context(|| format!("{}: cannot write", dest.display()))?;
    w.finish()
        .with_context(|| format!("{}: cannot write", dest.display()))?;
    Ok(pending)
}

/// Any-shape int64 array, flattened (for files distal itself asked for).
pub fn read_i64_vector_2d(path: &Path) -> Result<Vec<i64>> {
    let npy = open(path)?;
    read_all::<i64>(path, npy)
}

/// A float32 (rows, dim) matrix read a chunk of rows at a time: a `.npy`
/// file is streamed from disk; a `.safetensors` file (as `distal embed`
/// writes it) is read whole on the first chunk. For building an index over
/// shards that do not fit in memory together.
#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
pub struct F32Shard {
    path: std::path::PathBuf,
    what: String,
    pub rows: usize,
    pub cols: usize,
    next_row: usize,
    source: ShardSource,
}

#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
enum ShardSource {
    Npy(Box<npyz::NpyFile<BufReader<std::fs::File>>>),
    Whole(Option<Vec<f32>>),
}

#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
impl F32Shard {
    /// Opens a shard and checks its header (dtype, rank, size); the data is
    /// checked (finite values) as it is read.
    pub fn open(path: &Path, what: &str) -> Result<Self> {
        if path.extension().is_some_and(|e| e == "safetensors") {
            let a = read_embeddings(path, what)?;
            return Ok(Self {
                path: path.to_path_buf(),
                what: what.to_string(),
                rows: a.shape[0],
                cols: a.shape[1],
                next_row: 0,
                source: ShardSource::Whole(Some(a.data)),
            });
        }
        let npy = open(path)?;
        let shape = f32_matrix_shape(path, what, &npy)?;
        Ok(Self {
            path: path.to_path_buf(),
            what: what.to_string(),
            rows: shape[0],
            cols: shape[1],
            next_row: 0,
            source: ShardSource::Npy(Box::new(npy)),
        })
    }

    /// Calls `f(rows, n, first_row)` on successive chunks of at most
    /// `chunk_rows` rows until the shard is read.
    pub fn for_each_chunk(
        mut self,
        chunk_rows: usize,
        mut f: impl FnMut(&[f32], usize, usize) -> Result<()>,
    ) -> Result<()> {
        let d = self.cols;
        let chunk_rows = chunk_rows.max(1);
        match std::mem::replace(&mut self.source, ShardSource::Whole(None)) {
            ShardSource::Whole(data) => {
                let data = data.unwrap_or_default();
                for (c, part) in data.chunks(chunk_rows * d).enumerate() {
                    f(part, part.len() / d, c * chunk_rows)?;
                }
            }
            ShardSource::Npy(npy) => {
                let mut it = npy
                    .data::<f32>()
                    .with_context(|| format!("{}: unreadable data", self.path.display()))?;
                let mut buf = Vec::with_capacity(chunk_rows.min(self.rows) * d);
                while self.next_row < self.rows {
                    let n = chunk_rows.min(self.rows - self.next_row);
                    buf.clear();
                    for _ in 0..n * d {
                        let v = it.next().transpose().with_context(|| {
                            format!("{}: truncated or unreadable data", self.path.display())
                        })?;
                        let Some(v) = v else {
                            bail!("{}: truncated data", self.path.display());
                        };
                        buf.push(v);
                    }
                    if let Some(i) = buf.iter().position(|v| !v.is_finite()) {
                        bail!(
                            "{} ({}): non-finite value ({}) at row {}, column {}",
                            self.path.display(),
                            self.what,
                            buf[i],
                            self.next_row + i / d,
                            i % d
                        );
                    }
                    f(&buf, n, self.next_row)?;
                    self.next_row += n;
                }
            }
        }
        Ok(())
    }
}

/// Index embeddings, one or several float32 shards, memory-mapped and read
/// by row number: what `distal knn --approx` re-ranks its candidates
/// against. Shards are `.npy` (little-endian `<f4`, C order) or
/// `.safetensors` (an F32 tensor as [`read_embeddings`] picks it); rows
/// number on across shards in the order given. Only the rows read are
/// paged in; nothing is written.
#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
pub struct MappedRows {
    shards: Vec<MappedShard>,
    /// First global row of each shard.
    starts: Vec<usize>,
    rows: usize,
    cols: usize,
    what: String,
}

struct MappedShard {
    path: std::path::PathBuf,
    map: memmap2::Mmap,
    /// Byte offset of the first value.
    offset: usize,
    rows: usize,
}

#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
impl MappedRows {
    /// Maps every shard and checks its header: dtype, byte order, rank,
    /// size, and one dimension across all. `what` names them in errors.
    pub fn open(paths: &[std::path::PathBuf], what: &str) -> Result<Self> {
        if paths.is_empty() {
            bail!("{what}: no shard given");
        }
        let mut shards = Vec::with_capacity(paths.len());
        let mut starts = Vec::with_capacity(paths.len());
        let (mut rows, mut cols) = (0usize, None);
        for p in paths {
            let (shard, c) = map_shard(p, what)?;
            if let Some(d) = cols.filter(|&d| d != c) {
                bail!(
                    "{} ({what}): dimension {c}, the shards before it have {d}",
                    p.display()
                );
            }
            cols = Some(c);
            starts.push(rows);
            rows += shard.rows;
            shards.push(shard);
        }
        Ok(Self {
            shards,
            starts,
            rows,
            cols: cols.expect("at least one shard"),
            what: what.to_string(),
        })
    }
}

fn map_shard(path: &Path, what: &str) -> Result<(MappedShard, usize)> {
    let file =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    // SAFETY: `Mmap::map` is unsafe because the mapped bytes could change
    // (or vanish, if the file is truncated) while mapped, if another process
    // modified the file. distal never writes its inputs; modifying embedding
    // files while distal reads them is unsupported (docs/FORMATS.md), as for
    // the index files. The mapping is only read, through bounds-checked
    // slices.
    let map = unsafe { memmap2::Mmap::map(&file) }
        .with_context(|| format!("{}: cannot map", path.display()))?;
    let (offset, rows, cols) = if path.extension().is_some_and(|e| e == "safetensors") {
        let st = safetensors::SafeTensors::deserialize(&map).with_context(|| {
            format!(
                "{} ({what}): not a readable safetensors file",
                path.display()
            )
        })?;
        let ranks: Vec<(&str, usize)> = st.iter().map(|(n, v)| (n, v.shape().len())).collect();
        let name = features_tensor(path, what, &ranks)?;
        let v = st.tensor(name)?;
        if v.dtype() != safetensors::Dtype::F32 {
            bail!(
                "{} ({what}): dtype is {:?}, expected F32",
                path.display(),
                v.dtype()
            );
        }
        let [n, d] = v.shape() else {
            bail!(
                "{} ({what}): shape is {:?}, expected 2-D (rows, dim)",
                path.display(),
                v.shape()
            );
        };
        let offset = v.data().as_ptr() as usize - map.as_ptr() as usize;
        (offset, *n, *d)
    } else {
        let npy = open(path)?;
        let shape = f32_matrix_shape(path, what, &npy)?;
        let (_, _, descr) = type_of(path, &npy)?;
        if !descr.starts_with('<') {
            bail!(
                "{} ({what}): dtype is {descr}, big-endian; re-ranking maps little-endian <f4 \
                 (convert with a.astype('<f4'))",
                path.display()
            );
        }
        // `open` checked that the data is exactly the shape's bytes, to the end.
        let bytes = shape[0] * shape[1] * 4;
        (map.len() - bytes, shape[0], shape[1])
    };
    if rows == 0 || cols == 0 {
        bail!(
            "{} ({what}): empty (shape [{rows}, {cols}])",
            path.display()
        );
    }
    Ok((
        MappedShard {
            path: path.to_path_buf(),
            map,
            offset,
            rows,
        },
        cols,
    ))
}

impl distal_core::knn::approx::RowSource for MappedRows {
    fn len(&self) -> usize {
        self.rows
    }

    fn dim(&self) -> usize {
        self.cols
    }

    fn read_row(&self, i: usize, out: &mut [f32]) -> distal_core::Result<()> {
        let bad = |msg: String| distal_core::Error::Invalid(msg);
        if i >= self.rows || out.len() != self.cols {
            return Err(bad(format!(
                "{}: row {i} of {} rows, dimension {} (asked for {})",
                self.what,
                self.rows,
                self.cols,
                out.len()
            )));
        }
        let s = self.starts.partition_point(|&st| st <= i) - 1;
        let (shard, local) = (&self.shards[s], i - self.starts[s]);
        let at = shard.offset + local * self.cols * 4;
        let bytes = shard.map.get(at..at + self.cols * 4).ok_or_else(|| {
            bad(format!(
                "{} ({}): row {local} is past the end of the file",
                shard.path.display(),
                self.what
            ))
        })?;
        for (o, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
            *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        if let Some(c) = out.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "{} ({}): non-finite value ({}) at row {local}, column {c}",
                shard.path.display(),
                self.what,
                out[c]
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use distal_core::knn::approx::RowSource;

    fn rows(n: usize, d: usize, seed: f32) -> Vec<f32> {
        (0..n * d).map(|i| seed + i as f32 * 0.25).collect()
    }

    fn save(path: &Path, data: &[f32], shape: &[usize]) {
        write_pending(path, data, shape).unwrap().commit().unwrap();
    }

    /// A `.npy` file written byte by byte, with any dtype descriptor.
    fn raw_npy(path: &Path, descr: &str, shape: (usize, usize), data: &[u8]) {
        let mut h = format!(
            "{{'descr': '{descr}', 'fortran_order': False, 'shape': ({}, {}), }}",
            shape.0, shape.1
        );
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(h.len() as u16).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        b.extend_from_slice(data);
        std::fs::write(path, b).unwrap();
    }

    #[test]
    fn mapped_rows_number_on_across_npy_and_safetensors_shards() {
        let dir = tempfile::tempdir().unwrap();
        let d = 5;
        let (a, b, c) = (rows(3, d, 0.0), rows(4, d, 100.0), rows(2, d, -50.0));
        let (pa, pb, pc) = (
            dir.path().join("a.npy"),
            dir.path().join("b.safetensors"),
            dir.path().join("c.npy"),
        );
        save(&pa, &a, &[3, d]);
        let bytes: Vec<u8> = b.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view =
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![4, d], &bytes)
                .unwrap();
        // Another F32 tensor that sorts before `features` (safetensors lays
        // tensors out by dtype, then name), so the features do not start at
        // the data's start.
        let other: Vec<u8> = [7f32, 8., 9.]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let extra =
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![3], &other).unwrap();
        safetensors::serialize_to_file([("aaa", extra), ("features", view)], None, &pb).unwrap();
        save(&pc, &c, &[2, d]);
        let st_bytes = std::fs::read(&pb).unwrap();
        let header = u64::from_le_bytes(st_bytes[..8].try_into().unwrap()) as usize;
        let (shard, _) = map_shard(&pb, "test rows").unwrap();
        assert_eq!(shard.offset, 8 + header + 12, "features follow `aaa`");
        let m = MappedRows::open(&[pa, pb, pc], "test rows").unwrap();
        assert_eq!((m.len(), m.dim()), (9, d));
        let all: Vec<f32> = [a, b, c].concat();
        let mut out = vec![0f32; d];
        for i in 0..9 {
            m.read_row(i, &mut out).unwrap();
            assert_eq!(out, all[i * d..(i + 1) * d], "row {i}");
        }
        let e = m.read_row(9, &mut out).unwrap_err().to_string();
        assert!(e.contains("row 9 of 9 rows"), "{e}");
    }

    #[test]
    fn mapped_rows_refuse_what_they_cannot_map_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let d = 3;
        let good = dir.path().join("good.npy");
        save(&good, &rows(2, d, 0.0), &[2, d]);
        let wide = dir.path().join("wide.npy");
        save(&wide, &rows(2, d + 1, 0.0), &[2, d + 1]);
        let e = MappedRows::open(&[good.clone(), wide], "t")
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("wide.npy") && e.contains("dimension 4"), "{e}");

        let be = dir.path().join("be.npy");
        let data: Vec<u8> = rows(2, d, 0.0)
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        raw_npy(&be, ">f4", (2, d), &data);
        let e = format!("{:#}", MappedRows::open(&[be], "t").err().unwrap());
        assert!(e.contains("be.npy") && e.contains("big-endian"), "{e}");

        let f64s = dir.path().join("f64.npy");
        write_pending(&f64s, &[0f64; 6], &[2, d])
            .unwrap()
            .commit()
            .unwrap();
        let e = format!("{:#}", MappedRows::open(&[f64s], "t").err().unwrap());
        assert!(
            e.contains("f64.npy") && e.contains("expected float32"),
            "{e}"
        );

        let mut v = rows(2, d, 0.0);
        v[d + 2] = f32::INFINITY;
        let nan = dir.path().join("inf.npy");
        save(&nan, &v, &[2, d]);
        let m = MappedRows::open(&[good, nan], "t").unwrap();
        let mut out = vec![0f32; d];
        m.read_row(2, &mut out).unwrap();
        let e = m.read_row(3, &mut out).unwrap_err().to_string();
        assert!(
            e.contains("inf.npy") && e.contains("row 1, column 2"),
            "{e}"
        );
        assert!(MappedRows::open(&[], "t").is_err());
    }
}
