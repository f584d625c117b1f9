//! Approximate kNN (the `ann` feature): an HNSW graph through USearch, over
//! f16 vectors, for 10⁶–10⁷+ training frames.
//!
//! Rows are centred (by the mean of a fit sample; distances are translation
//! invariant, and f16 then spends its precision on the spread, not on a
//! common offset) and, optionally, projected onto their top-r principal
//! directions (fitted on the same sample; distances then shrink by the
//! dropped residual, which the reported score error includes). They are
//! added chunk by chunk ([`AnnBuilder::add_chunk`]), so the source never has
//! to be in memory at f32; the index holds them at f16. Neighbours and
//! distances are approximate: check them with [`super::approx::compare`].
//! [`AnnIndex::search_reranked`] re-ranks each query's candidates by their
//! exact distance, read from the source rows ([`super::approx::RowSource`]),
//! so that only recall is approximate: the reduction's and f16's shrinkage
//! of the distances is gone.
//!
//! # File
//!
//! One file: USearch's own serialisation of the index, then the JSON of
//! [`AnnMeta`] (with the centring mean and the basis), then the JSON's
//! length (u64 LE), the index bytes' length (u64 LE) and the magic
//! `DSTLANN1`. [`AnnIndex::load`] memory-maps it and searches the mapped
//! bytes in place.

use std::io::Write;
use std::path::Path;

use memmap2::Mmap;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{Metric, Neighbors, SearchStats, column_mean, fmt_err, io_err, normalize_rows, pca};
use crate::error::{Error, Result, check_finite, invalid};

/// Format tag written into every approximate index file.
pub const ANN_FORMAT: &str = "distal-ann-index/1";
const MAGIC: &[u8; 8] = b"DSTLANN1";
/// Largest finite f16.
const F16_MAX: f32 = 65504.0;

/// How to build an [`AnnIndex`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnnOptions {
    /// Distance metric (cosine: L2 on normalised rows).
    pub metric: Metric,
    /// L2-normalise rows first (implied by cosine).
    pub normalize: bool,
    /// HNSW out-degree M (USearch's `connectivity`).
    pub connectivity: usize,
    /// Candidate list while inserting (`ef_construction`).
    pub expansion_add: usize,
    /// Candidate list while searching (`ef`); can be changed after loading.
    pub expansion_search: usize,
    /// Index the top-r principal components instead of all d dimensions.
    pub reduce_dim: Option<usize>,
    /// Seed of the PCA fit sample.
    pub seed: u64,
}

impl Default for AnnOptions {
    fn default() -> Self {
        Self {
            metric: Metric::L2,
            normalize: false,
            connectivity: 16,
            expansion_add: 128,
            expansion_search: 64,
            reduce_dim: None,
            seed: 0,
        }
    }
}

/// What an approximate index holds; stored in its file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnnMeta {
    /// [`ANN_FORMAT`].
    pub format: String,
    /// Dimension of the source rows (and of queries).
    pub dim: usize,
    /// Dimension of the indexed vectors (r with a reduction, else `dim`).
    pub index_dim: usize,
    /// Indexed rows (keys 0..count are the source rows).
    pub count: usize,
    /// Distance metric.
    pub metric: Metric,
    /// Whether rows were L2-normalised.
    pub normalized: bool,
    /// Storage scalar of the vectors.
    pub quantization: String,
    /// HNSW out-degree M.
    pub connectivity: usize,
    /// Build candidate list (ef_construction).
    pub expansion_add: usize,
    /// Search candidate list (ef).
    pub expansion_search: usize,
    /// Share of the fit sample's variance the kept directions hold (with a
    /// reduction).
    pub pca_explained: Option<f64>,
    /// Rows the mean (and basis) were fitted on.
    pub fit_rows: usize,
    /// Centring mean (f32, `dim`).
    pub mean: Vec<f32>,
    /// (index_dim, dim) row-major orthonormal basis, with a reduction.
    pub basis: Option<Vec<f64>>,
    /// SHA-256 of the USearch bytes, checked on load.
    pub index_sha256: String,
    /// distal version that wrote it.
    pub distal_version: String,
    /// USearch version that wrote it.
    pub usearch_version: String,
}

fn usearch_err(what: &str, e: impl std::fmt::Display) -> Error {
    invalid(format!("{what}: {e}"))
}

fn new_usearch(dim: usize, opts: &AnnOptions) -> Result<usearch::Index> {
    let o = usearch::IndexOptions {
        dimensions: dim,
        metric: usearch::MetricKind::L2sq,
        quantization: usearch::ScalarKind::F16,
        connectivity: opts.connectivity,
        expansion_add: opts.expansion_add,
        expansion_search: opts.expansion_search,
        multi: false,
    };
    usearch::Index::new(&o).map_err(|e| usearch_err("cannot create the HNSW index", e))
}

/// Centring (and the optional projection) applied to rows and queries.
fn transform(meta: &AnnMeta, rows: &[f32], n: usize) -> Vec<f32> {
    let d = meta.dim;
    match &meta.basis {
        Some(b) => pca::project(rows, &meta.mean, n, d, b, meta.index_dim).0,
        None => rows
            .par_chunks(d)
            .flat_map_iter(|r| r.iter().zip(&meta.mean).map(|(x, m)| x - m))
            .collect(),
    }
}

/// Builds an [`AnnIndex`] from rows added in chunks.
pub struct AnnBuilder {
    index: usearch::Index,
    meta: AnnMeta,
    capacity: usize,
}

impl AnnBuilder {
    /// Starts an index of at most `capacity` rows of dimension `d`. The
    /// centring mean (and the basis, with `reduce_dim`) is fitted on
    /// `sample` ((sample_n, d) row-major: e.g. the first chunk).
    pub fn new(
        d: usize,
        capacity: usize,
        opts: &AnnOptions,
        sample: &[f32],
        sample_n: usize,
    ) -> Result<Self> {
        if d == 0 || capacity == 0 || sample_n == 0 || sample_n.checked_mul(d) != Some(sample.len())
        {
            return Err(invalid(format!(
                "approximate index: {capacity} rows of dimension {d}, fit sample of {} values for {sample_n} rows",
                sample.len()
            )));
        }
        if opts.connectivity < 2 || opts.expansion_add == 0 || opts.expansion_search == 0 {
            return Err(invalid(
                "HNSW connectivity must be at least 2 and the expansions at least 1",
            ));
        }
        check_finite("index features", sample)?;
        let normalized = super::approx::normalized(opts.metric, opts.normalize);
        let mut s = sample.to_vec();
        if normalized {
            normalize_rows(&mut s, d, "index features", None)?;
        }
        let mean = column_mean(&s, sample_n, d);
        let (index_dim, basis, explained) = match opts.reduce_dim {
            None => (d, None, None),
            Some(r) if r == 0 || r > d => {
                return Err(invalid(format!("reduced dimension {r} must be in 1..={d}")));
            }
            Some(r) => {
                let centered: Vec<f32> = s
                    .chunks_exact(d)
                    .flat_map(|row| row.iter().zip(&mean).map(|(x, m)| x - m))
                    .collect();
                let (b, e) = pca::fit_basis(&centered, sample_n, d, r, opts.seed)?;
                (r, Some(b), Some(e))
            }
        };
        let index = new_usearch(index_dim, opts)?;
        index
            .reserve_capacity_and_threads(capacity, rayon::current_num_threads().max(1))
            .map_err(|e| usearch_err("cannot reserve the HNSW index", e))?;
        let meta = AnnMeta {
            format: ANN_FORMAT.to_string(),
            dim: d,
            index_dim,
            count: 0,
            metric: opts.metric,
            normalized,
            quantization: "f16".to_string(),
            connectivity: opts.connectivity,
            expansion_add: opts.expansion_add,
            expansion_search: opts.expansion_search,
            pca_explained: explained,
            fit_rows: sample_n,
            mean,
            basis,
            index_sha256: String::new(),
            distal_version: env!("CARGO_PKG_VERSION").to_string(),
            usearch_version: usearch::version().to_string(),
        };
        Ok(Self {
            index,
            meta,
            capacity,
        })
    }

    /// Rows added so far.
    pub fn len(&self) -> usize {
        self.meta.count
    }

    /// Whether no row was added yet.
    pub fn is_empty(&self) -> bool {
        self.meta.count == 0
    }

    /// Adds the next `n` rows ((n, d) row-major), in parallel over the
    /// current rayon pool; their keys (source rows) follow the rows before.
    pub fn add_chunk(&mut self, rows: &[f32], n: usize) -> Result<()> {
        let d = self.meta.dim;
        let first = self.meta.count;
        if n.checked_mul(d) != Some(rows.len()) {
            return Err(invalid(format!(
                "a chunk of {} values is not {n} rows × {d}",
                rows.len()
            )));
        }
        if first + n > self.capacity {
            return Err(invalid(format!(
                "{} rows exceed the {} reserved",
                first + n,
                self.capacity
            )));
        }
        check_finite("index features", rows)
            .map_err(|e| invalid(format!("{e} (rows {first}..{})", first + n)))?;
        let mut owned;
        let rows = if self.meta.normalized {
            owned = rows.to_vec();
            let at: Vec<usize> = (first..first + n).collect();
            normalize_rows(&mut owned, d, "index features", Some(&at))?;
            &owned[..]
        } else {
            rows
        };
        let v = transform(&self.meta, rows, n);
        let r = self.meta.index_dim;
        if let Some(i) = v.iter().position(|x| x.abs() > F16_MAX) {
            return Err(invalid(format!(
                "index features: row {} is {} from the mean in a direction, beyond f16's range",
                first + i / r,
                v[i]
            )));
        }
        let index = &self.index;
        v.par_chunks(r)
            .enumerate()
            .try_for_each(|(i, row)| index.add((first + i) as u64, row))
            .map_err(|e| usearch_err("adding to the HNSW index", e))?;
        self.meta.count += n;
        Ok(())
    }

    /// The finished index.
    pub fn finish(self) -> Result<AnnIndex> {
        if self.meta.count == 0 {
            return Err(invalid("the approximate index holds no rows"));
        }
        Ok(AnnIndex {
            index: self.index,
            meta: self.meta,
            _map: None,
        })
    }
}

/// How [`AnnIndex::search_blocks`] turns one query's HNSW candidates into
/// its k (squared distance, row) items: called with the (normalised) query,
/// the candidate rows and their stored squared distances.
type Answer<'a> = dyn Fn(&[f32], &[i64], &[f32]) -> Result<Vec<(f64, i64)>> + Sync + 'a;

/// An approximate kNN index (HNSW over f16 vectors).
pub struct AnnIndex {
    // Declared before `_map`, so dropped first: a viewed index reads the
    // mapped bytes until it is gone.
    index: usearch::Index,
    meta: AnnMeta,
    _map: Option<Mmap>,
}

impl AnnIndex {
    /// What the index holds.
    pub fn meta(&self) -> &AnnMeta {
        &self.meta
    }

    /// Indexed rows.
    pub fn len(&self) -> usize {
        self.meta.count
    }

    /// Never true for a built index.
    pub fn is_empty(&self) -> bool {
        self.meta.count == 0
    }

    /// Bytes USearch holds in memory for the index (graph and vectors).
    pub fn memory_usage(&self) -> usize {
        self.index.memory_usage()
    }

    /// Sets the search candidate list (`ef`): larger is slower and closer
    /// to exact.
    pub fn set_expansion_search(&mut self, ef: usize) {
        self.index.change_expansion_search(ef.max(1));
        self.meta.expansion_search = ef.max(1);
    }

    /// The approximate k nearest rows of each of the `m` queries ((m, d)
    /// row-major), in parallel over the current rayon pool; `progress(n)`
    /// is called with the number of queries done. Squared distances are
    /// those of the stored (centred, f16, projected) vectors, in f64.
    pub fn search(
        &self,
        queries: &[f32],
        m: usize,
        k: usize,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<Neighbors> {
        self.search_blocks(queries, m, k, k, progress, &|_, keys, dists| {
            Ok(dists
                .iter()
                .zip(keys)
                .take(k)
                .map(|(&s, &r)| (f64::from(s.max(0.0)), r))
                .collect())
        })
    }

    /// The approximate k nearest rows of each query, re-ranked exactly:
    /// the HNSW search returns `candidates` (≥ k) rows per query, each is
    /// read from `source` (the rows the index was built from, in the same
    /// order) and its exact squared distance computed in f64 as the exact
    /// index does, and the k nearest are kept.
    ///
    /// Distances are then exact, whatever the index's reduced dimension or
    /// f16 storage: the score errs only where a true neighbour is not among
    /// the candidates, and then only upwards. Check `source` against the
    /// index first with [`check_source`](Self::check_source).
    pub fn search_reranked(
        &self,
        queries: &[f32],
        m: usize,
        k: usize,
        candidates: usize,
        source: &dyn super::approx::RowSource,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<Neighbors> {
        if candidates < k {
            return Err(invalid(format!(
                "re-ranking {candidates} candidates per query cannot give k = {k} neighbours"
            )));
        }
        if source.len() != self.meta.count || source.dim() != self.meta.dim {
            return Err(invalid(format!(
                "the re-ranking source holds {} rows of dimension {}, the index {} of {}",
                source.len(),
                source.dim(),
                self.meta.count,
                self.meta.dim
            )));
        }
        let c = candidates.min(self.meta.count);
        self.search_blocks(queries, m, k, c, progress, &|q, found, _| {
            let mut buf = Vec::new();
            super::approx::rerank_query(q, found, k, self.meta.normalized, source, &mut buf)
        })
    }

    /// Checks that `source` holds the rows this index was built from: the
    /// same count and dimension, and at `probes` rows spread over the index
    /// the source row, transformed as the index transforms rows, equals the
    /// stored f16 vector to f16 precision. Catches the wrong shards, shards
    /// in another order, or other features, before they silently re-rank.
    pub fn check_source(&self, source: &dyn super::approx::RowSource, probes: usize) -> Result<()> {
        let meta = &self.meta;
        if source.len() != meta.count || source.dim() != meta.dim {
            return Err(invalid(format!(
                "the source rows do not match the index: {} rows of dimension {}, the index holds {} of {}",
                source.len(),
                source.dim(),
                meta.count,
                meta.dim
            )));
        }
        let (d, r, n) = (meta.dim, meta.index_dim, meta.count);
        let probes = probes.clamp(1, n);
        let mut row = vec![0f32; d];
        let mut stored = vec![0f32; r];
        for p in 0..probes {
            // Spread from the first row to the last.
            let i = if probes == 1 {
                0
            } else {
                p * (n - 1) / (probes - 1)
            };
            source.read_row(i, &mut row)?;
            if meta.normalized {
                normalize_rows(&mut row, d, "index features", Some(&[i]))?;
            }
            let want = transform(meta, &row, 1);
            let got = self
                .index
                .get(i as u64, &mut stored)
                .map_err(|e| usearch_err("reading a stored vector", e))?;
            if got != 1 {
                return Err(invalid(format!("the index holds no vector for row {i}")));
            }
            // f16 keeps 11 significant bits: a stored value is within
            // 2⁻¹¹ of the source value relative to it (plus the subnormal
            // step); allow twice that.
            let bad = want.iter().zip(&stored).position(|(&w, &s)| {
                (w - s).abs() > 2f32.powi(-10) * w.abs().max(s.abs()) + 1.2e-7
            });
            if let Some(j) = bad {
                return Err(invalid(format!(
                    "the source rows do not match the index: row {i}, indexed dimension {j}, \
                     is {} in the source and {} in the index (other features, or shards in another order)",
                    want[j], stored[j]
                )));
            }
        }
        Ok(())
    }

    /// Searches blocks of queries in parallel: each query (normalised when
    /// the index is) gets its `c` HNSW candidates, and `answer(query,
    /// candidate rows, their stored squared distances)` makes its k
    /// (distance, row) items, nearest first.
    fn search_blocks(
        &self,
        queries: &[f32],
        m: usize,
        k: usize,
        c: usize,
        progress: &(dyn Fn(usize) + Sync),
        answer: &Answer<'_>,
    ) -> Result<Neighbors> {
        let d = self.meta.dim;
        if m == 0 || m.checked_mul(d) != Some(queries.len()) {
            return Err(invalid(format!(
                "queries hold {} values, not {m} rows × dimension {d} of the index",
                queries.len()
            )));
        }
        if k == 0 || k > self.meta.count {
            return Err(invalid(format!(
                "k = {k} must be in 1..={} (the indexed rows)",
                self.meta.count
            )));
        }
        check_finite("queries", queries)?;
        let mut q = queries.to_vec();
        if self.meta.normalized {
            normalize_rows(&mut q, d, "queries", None)?;
        }
        let r = self.meta.index_dim;
        let done = std::sync::atomic::AtomicUsize::new(0);
        let per: Vec<(Vec<i64>, Vec<f64>)> = q
            .par_chunks(256 * d)
            .enumerate()
            .map(|(b, block)| -> Result<(Vec<i64>, Vec<f64>)> {
                let nb = block.len() / d;
                let v = transform(&self.meta, block, nb);
                let mut rows = Vec::with_capacity(nb * k);
                let mut sq = Vec::with_capacity(nb * k);
                for (i, qv) in v.chunks_exact(r).enumerate() {
                    let at = b * 256 + i;
                    let found = self
                        .index
                        .search(qv, c)
                        .map_err(|e| usearch_err("searching the HNSW index", e))?;
                    if found.keys.len() < k {
                        return Err(invalid(format!(
                            "query {at}: the HNSW search found {} of k = {k} neighbours; raise the search expansion",
                            found.keys.len()
                        )));
                    }
                    let keys: Vec<i64> = found.keys.iter().map(|&key| key as i64).collect();
                    let items = answer(&block[i * d..(i + 1) * d], &keys, &found.distances)
                        .map_err(|e| invalid(format!("query {at}: {e}")))?;
                    for (s, row) in items {
                        rows.push(row);
                        sq.push(s);
                    }
                }
                progress(done.fetch_add(nb, std::sync::atomic::Ordering::Relaxed) + nb);
                Ok((rows, sq))
            })
            .collect::<Result<_>>()?;
        let mut rows = Vec::with_capacity(m * k);
        let mut sq_dists = Vec::with_capacity(m * k);
        for (r, s) in per {
            rows.extend(r);
            sq_dists.extend(s);
        }
        Ok(Neighbors {
            k,
            metric: self.meta.metric,
            rows,
            sq_dists,
            stats: SearchStats::default(),
        })
    }

    /// Writes the index to one file, atomically (a temporary file beside it
    /// is renamed into place).
    pub fn save(&self, path: &Path) -> Result<()> {
        let pending = crate::atomic::PendingFile::new(path)?;
        let tmp = pending.path().to_path_buf();
        let tmp_str = tmp
            .to_str()
            .ok_or_else(|| fmt_err(path, "path", "is not valid UTF-8"))?;
        self.index
            .save(tmp_str)
            .map_err(|e| fmt_err(path, "file", format!("cannot write the HNSW index: {e}")))?;
        let blob_len = std::fs::metadata(&tmp).map_err(|e| pending.error(e))?.len();
        let sum = {
            use std::io::Read;
            let mut f = std::fs::File::open(&tmp).map_err(|e| pending.error(e))?;
            let mut h = Sha256::new();
            let mut buf = vec![0u8; 1 << 20];
            loop {
                let got = f.read(&mut buf).map_err(|e| pending.error(e))?;
                if got == 0 {
                    break;
                }
                h.update(&buf[..got]);
            }
            hex(&h.finalize())
        };
        let mut meta = self.meta.clone();
        meta.index_sha256 = sum;
        let json = serde_json::to_vec(&meta).map_err(|e| fmt_err(path, "meta", e.to_string()))?;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&tmp)
            .map_err(|e| pending.error(e))?;
        f.write_all(&json)
            .and_then(|_| f.write_all(&(json.len() as u64).to_le_bytes()))
            .and_then(|_| f.write_all(&blob_len.to_le_bytes()))
            .and_then(|_| f.write_all(MAGIC))
            .and_then(|_| f.sync_all())
            .map_err(|e| pending.error(e))?;
        drop(f);
        pending.commit()
    }

    /// Opens a file written by [`save`](Self::save), memory-mapped: the
    /// HNSW graph and vectors are searched in place, not read into memory.
    /// With `verify`, the index bytes are checked against their stored
    /// SHA-256 first (one pass), so a damaged file is an error.
    pub fn load(path: &Path, verify: bool) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
        // SAFETY: `Mmap::map` is unsafe because the bytes could change if
        // another process modified the file while it is mapped. distal never
        // writes an index file in place (`save` renames a new file over the
        // old name, leaving a mapped inode untouched); modifying index files
        // in place while distal runs is unsupported, as for the exact index.
        // The mapping is only read.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| io_err(path, e))?;
        let len = map.len();
        if len < 24 || &map[len - 8..] != MAGIC {
            return Err(fmt_err(
                path,
                "magic",
                "missing: not a distal approximate index file (from `distal knn --approx --save-index`)",
            ));
        }
        let word = |at: usize| u64::from_le_bytes(map[at..at + 8].try_into().expect("8 bytes"));
        let (json_len, blob_len) = (word(len - 24), word(len - 16));
        if json_len
            .checked_add(blob_len)
            .and_then(|s| s.checked_add(24))
            != Some(len as u64)
        {
            return Err(fmt_err(
                path,
                "trailer",
                format!(
                    "lengths {blob_len} + {json_len} + 24 do not add up to the file's {len} bytes (truncated or damaged)"
                ),
            ));
        }
        let blob_len = blob_len as usize;
        let meta: AnnMeta = serde_json::from_slice(&map[blob_len..len - 24])
            .map_err(|e| fmt_err(path, "meta", format!("unreadable: {e}")))?;
        if meta.format != ANN_FORMAT {
            return Err(fmt_err(
                path,
                "format",
                format!("is `{}`, this distal reads `{ANN_FORMAT}`", meta.format),
            ));
        }
        let basis_ok = match &meta.basis {
            Some(b) => b.len() == meta.index_dim * meta.dim,
            None => meta.index_dim == meta.dim,
        };
        if meta.dim == 0 || meta.count == 0 || meta.mean.len() != meta.dim || !basis_ok {
            return Err(fmt_err(
                path,
                "meta",
                format!(
                    "inconsistent: dim {}, index_dim {}, count {}, mean of {}",
                    meta.dim,
                    meta.index_dim,
                    meta.count,
                    meta.mean.len()
                ),
            ));
        }
        if verify {
            let got = hex(&Sha256::digest(&map[..blob_len]));
            if got != meta.index_sha256 {
                return Err(fmt_err(
                    path,
                    "index_sha256",
                    format!(
                        "the index bytes do not match their checksum (file edited or damaged): \
                         metadata says {}, the data hashes to {got}; rebuild the index",
                        meta.index_sha256
                    ),
                ));
            }
        }
        let opts = AnnOptions {
            metric: meta.metric,
            normalize: meta.normalized,
            connectivity: meta.connectivity,
            expansion_add: meta.expansion_add,
            expansion_search: meta.expansion_search,
            reduce_dim: None,
            seed: 0,
        };
        let index = new_usearch(meta.index_dim, &opts)?;
        // SAFETY: the view reads `map`'s bytes for as long as `index`
        // lives. Both move into the returned `AnnIndex`, whose field order
        // drops `index` before `_map`, and nothing else keeps a handle on
        // `index`, so the bytes outlive every read. The mapping is
        // read-only and is never modified by distal (see above).
        unsafe { index.view_from_buffer(&map[..blob_len]) }
            .map_err(|e| fmt_err(path, "index", format!("USearch cannot read it: {e}")))?;
        if index.size() != meta.count || index.dimensions() != meta.index_dim {
            return Err(fmt_err(
                path,
                "index",
                format!(
                    "holds {} vectors of dimension {}, the metadata says {} of {}",
                    index.size(),
                    index.dimensions(),
                    meta.count,
                    meta.index_dim
                ),
            ));
        }
        index.change_expansion_search(meta.expansion_search);
        Ok(Self {
            index,
            meta,
            _map: Some(map),
        })
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|b| format!("{b:02x}")).collect()
}
