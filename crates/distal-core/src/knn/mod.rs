//! Exact k-nearest-neighbour index: the DistAL score (the paper's eq. 1).
//!
//! `s_k(o) = (1/k) Σ_{j ∈ N_k(f(o))} ‖f(o) − z_j‖₂` — the mean L2 distance
//! from a deployment embedding to its k nearest training embeddings (k = 10
//! in the paper). Options: cosine distance, the k-th distance instead of the
//! mean (Sun et al. 2022, "KNN-OOD"), L2-normalised features, seeded
//! subsampling of the indexed set, and excluding a query's own episode when
//! the index scores its own frames.
//!
//! # Exactness
//!
//! The returned neighbours are the exact k nearest under distances computed
//! in f64 directly as Σ(q − x)², ties broken by the lower row, and the
//! returned distances are those f64 values (so duplicates have distance 0 and
//! a large common offset costs no accuracy). The speed comes from bounded
//! candidate generation — an f32 GEMM on centred vectors, and, on
//! embedding-like data, a PCA lower bound — whose rigorous error bounds make
//! the exact rescoring provably complete (see `kernel`).
//!
//! ```
//! use distal_core::knn::{BuildOptions, KnnIndex, Reduce};
//! // Four 2-d training embeddings and one query.
//! let train = [0.0f32, 0.0, 1.0, 0.0, 0.0, 1.0, 5.0, 5.0];
//! let index = KnnIndex::build(&train, 4, 2, None, &BuildOptions::default()).unwrap();
//! let nn = index.search(&[0.1, 0.0], 1, 2, None).unwrap();
//! assert_eq!(nn.rows, vec![0, 1]);
//! let score = nn.score(Reduce::Mean); // (0.1 + 0.9) / 2
//! assert!((score[0] - 0.5).abs() < 1e-7);
//! ```

#[cfg(feature = "ann")]
pub mod ann;
pub mod approx;
pub mod brute;
mod kernel;
mod pca;
pub mod simd;
mod store;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Result, check_finite, invalid};
use kernel::{Exclusion, Refined};
use pca::Pca;
use simd::Arch;

pub use simd::{KERNEL_ENV, Kernel, KernelInfo, cpu_flags, cpu_model, kernel_info};
pub use store::INDEX_FORMAT;

/// Distance between embeddings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// Euclidean distance ‖q − x‖₂ (the paper).
    #[default]
    L2,
    /// Cosine distance 1 − cos(q, x). Features are L2-normalised on the way in.
    Cosine,
}

impl std::str::FromStr for Metric {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "l2" => Ok(Self::L2),
            "cosine" => Ok(Self::Cosine),
            _ => Err(invalid(format!(
                "unknown metric `{s}` (expected l2 or cosine)"
            ))),
        }
    }
}

/// How the k neighbour distances become one score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reduce {
    /// Mean of the k distances (the paper's eq. 1).
    #[default]
    Mean,
    /// The k-th distance (Sun et al. 2022).
    Kth,
}

impl std::str::FromStr for Reduce {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "mean" => Ok(Self::Mean),
            "kth" => Ok(Self::Kth),
            _ => Err(invalid(format!(
                "unknown reduction `{s}` (expected mean or kth)"
            ))),
        }
    }
}

/// Whether to build the PCA pruning bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pruning {
    /// Build it for large, high-dimensional indexes (d ≥ 256, N ≥ 8192), with
    /// 64 directions, and keep it if they capture ≥ 30% of the variance.
    #[default]
    Auto,
    /// Never: every query runs the full-dimensional GEMM path.
    Off,
    /// Always, with this many principal directions.
    Dims(usize),
}

/// How to build a [`KnnIndex`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BuildOptions {
    /// Distance metric. Default L2.
    pub metric: Metric,
    /// L2-normalise features before indexing and searching (implied by cosine).
    pub normalize: bool,
    /// Keep at most this many rows, chosen uniformly without replacement
    /// (the authors' code uses 50 000). `None` keeps all.
    pub max_frames: Option<usize>,
    /// Seed of the subsample (the authors use 0).
    pub seed: u64,
    /// The PCA pruning bound (speed only; results are identical).
    pub pruning: Pruning,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            metric: Metric::L2,
            normalize: false,
            max_frames: None,
            seed: 0,
            pruning: Pruning::Auto,
        }
    }
}

/// What an index was built from and how; stored with it on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexMeta {
    /// File format tag, [`INDEX_FORMAT`].
    pub format: String,
    /// Embedding dimension.
    pub dim: usize,
    /// Indexed rows (after subsampling).
    pub count: usize,
    /// Rows of the source before subsampling.
    pub source_count: usize,
    /// SHA-256 of the source features (shape, bytes and groups).
    pub source_hash: String,
    /// Distance metric.
    pub metric: Metric,
    /// Whether rows were L2-normalised.
    pub normalized: bool,
    /// Subsample cap that was applied.
    pub max_frames: Option<usize>,
    /// Subsample seed.
    pub seed: u64,
    /// Principal directions of the pruning bound (0 = none).
    pub pca_dim: usize,
    /// Fraction of the variance those directions capture (on the fit sample).
    pub pca_explained: Option<f64>,
    /// distal version that wrote it.
    pub distal_version: String,
}

/// Rows of f32 features, owned or memory-mapped.
enum Rows {
    Owned(Vec<f32>),
    Mapped(store::MappedF32),
}

impl Rows {
    fn as_slice(&self) -> &[f32] {
        match self {
            Rows::Owned(v) => v,
            Rows::Mapped(m) => m.as_slice(),
        }
    }
}

/// An exact kNN index over (N, d) f32 embeddings.
pub struct KnnIndex {
    meta: IndexMeta,
    /// (N, d) rows exactly as indexed (normalised if the metric says so).
    rows: Rows,
    /// Source row of each indexed row.
    source_rows: Vec<i64>,
    /// Group (episode) of each indexed row, for exclusion.
    groups: Option<Vec<i64>>,
    /// Rows per group.
    group_counts: HashMap<i64, usize>,
    /// The f32 mean used for centring (any fixed vector is exact: distances
    /// are translation invariant).
    mean: Vec<f32>,
    /// (N, d) f32(x − mean), for the full-dimensional candidate GEMM.
    centered: Vec<f32>,
    /// ‖centred row‖² in f32.
    c_norm2: Vec<f32>,
    /// ‖centred row‖, rounded up, for the error bounds.
    c_scale: Vec<f32>,
    pca: Option<Pca>,
}

/// Neighbours of a batch of queries.
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbors {
    /// Neighbours per query.
    pub k: usize,
    /// Metric the distances are in.
    pub metric: Metric,
    /// (M, k) row-major: source rows (rows of the features the index was
    /// built from, before subsampling), nearest first.
    pub rows: Vec<i64>,
    /// (M, k) row-major exact squared L2 distances between the (normalised,
    /// if applicable) features, in f64.
    pub sq_dists: Vec<f64>,
    /// How the work was done.
    pub stats: SearchStats,
}

/// Counters of one search (for benchmarks and diagnostics).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SearchStats {
    /// Queries answered through the PCA bound.
    pub pruned_queries: usize,
    /// Queries answered through the full-dimensional GEMM bound.
    pub full_queries: usize,
    /// Rows rescored exactly, over all queries.
    pub rescored: usize,
}

/// How to run one search (speed and diagnostics only: the result is the
/// same whatever is chosen here).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SearchOptions {
    /// The SIMD kernels of distal's own loops; `None` takes the process-wide
    /// choice ([`Kernel::from_env`]: `DISTAL_KNN_KERNEL`, else the best this
    /// CPU has). A kernel the CPU lacks is an error.
    pub kernel: Option<Kernel>,
    /// Time the phases of the search ([`SearchProfile`]). Off, no clock is
    /// read.
    pub profile: bool,
}

/// Where one search's time went, in seconds summed over the worker threads
/// (so the phases add up to about `threads × wall`). Rescoring is timed
/// row by row, which adds two clock reads per rescored row.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SearchProfile {
    /// The kernel that ran.
    pub kernel: Option<Kernel>,
    /// Wall time of the search.
    pub wall_s: f64,
    /// Centring the queries and, where the PCA bound is tried, projecting
    /// them onto its basis.
    pub prepare_s: f64,
    /// The PCA path: the reduced GEMM (queries × indexed rows, r dims).
    pub pca_gemm_s: f64,
    /// The PCA path: dot products into lower bounds.
    pub pca_bounds_s: f64,
    /// The PCA path: the filter scans and top-k selection of `refine`.
    pub pca_select_s: f64,
    /// The PCA path: exact f64 rescoring of the surviving rows.
    pub pca_rescore_s: f64,
    /// The full path: the f32 GEMM (queries × indexed rows, d dims).
    pub full_gemm_s: f64,
    /// The full path: dot products into lower bounds.
    pub full_bounds_s: f64,
    /// The full path: the filter scans and top-k selection of `refine`.
    pub full_select_s: f64,
    /// The full path: exact f64 rescoring.
    pub full_rescore_s: f64,
    /// Everything else inside the blocks (gathering, result assembly).
    pub other_s: f64,
}

impl SearchProfile {
    fn add(&mut self, o: &SearchProfile) {
        self.prepare_s += o.prepare_s;
        self.pca_gemm_s += o.pca_gemm_s;
        self.pca_bounds_s += o.pca_bounds_s;
        self.pca_select_s += o.pca_select_s;
        self.pca_rescore_s += o.pca_rescore_s;
        self.full_gemm_s += o.full_gemm_s;
        self.full_bounds_s += o.full_bounds_s;
        self.full_select_s += o.full_select_s;
        self.full_rescore_s += o.full_rescore_s;
        self.other_s += o.other_s;
    }

    /// The phases as (name, seconds), in the order of the fields.
    pub fn phases(&self) -> [(&'static str, f64); 10] {
        [
            ("prepare queries", self.prepare_s),
            ("PCA GEMM", self.pca_gemm_s),
            ("PCA bounds", self.pca_bounds_s),
            ("PCA select/filter", self.pca_select_s),
            ("PCA rescoring", self.pca_rescore_s),
            ("full GEMM", self.full_gemm_s),
            ("full bounds", self.full_bounds_s),
            ("full select/filter", self.full_select_s),
            ("full rescoring", self.full_rescore_s),
            ("other", self.other_s),
        ]
    }

    /// Sum of the phases (thread-seconds).
    pub fn total_s(&self) -> f64 {
        self.phases().iter().map(|p| p.1).sum()
    }
}

/// The phase clock of one block: reads the time only when profiling.
struct Laps(Option<Instant>);

impl Laps {
    fn new(on: bool) -> Self {
        Self(on.then(Instant::now))
    }

    /// Adds the time since the previous lap to `slot`.
    #[inline]
    fn lap(&mut self, slot: &mut f64) {
        if let Some(t) = self.0 {
            let now = Instant::now();
            *slot += (now - t).as_secs_f64();
            self.0 = Some(now);
        }
    }

    /// The rescoring timer handed to `refine`, when profiling.
    fn rescore_timer<'a>(&self, d: &'a mut Duration) -> Option<&'a mut Duration> {
        self.0.map(|_| d)
    }
}

impl Neighbors {
    /// Number of queries.
    pub fn n_queries(&self) -> usize {
        self.rows.len() / self.k.max(1)
    }

    /// (M, k) distances in the index's metric: ‖q − x‖ for L2, 1 − cos for cosine.
    pub fn distances(&self) -> Vec<f64> {
        self.sq_dists
            .iter()
            .map(|&s| match self.metric {
                Metric::L2 => s.sqrt(),
                // ‖q̂ − x̂‖² = 2 − 2cos for unit vectors.
                Metric::Cosine => s / 2.0,
            })
            .collect()
    }

    /// One score per query: the mean of its k distances, or the k-th.
    pub fn score(&self, reduce: Reduce) -> Vec<f64> {
        let d = self.distances();
        d.chunks_exact(self.k)
            .map(|row| match reduce {
                Reduce::Mean => row.iter().sum::<f64>() / self.k as f64,
                Reduce::Kth => row[self.k - 1],
            })
            .collect()
    }
}

impl KnnIndex {
    /// Builds an index over `features`, (n, d) row-major.
    ///
    /// `groups` optionally gives an episode id per source row; queries that
    /// pass their own group to [`search`](Self::search) then never match rows
    /// of it (a frame is not its own neighbour).
    pub fn build(
        features: &[f32],
        n: usize,
        d: usize,
        groups: Option<&[i64]>,
        opts: &BuildOptions,
    ) -> Result<Self> {
        if n == 0 || d == 0 {
            return Err(invalid(format!(
                "index features are empty ({n} rows of dimension {d})"
            )));
        }
        if n.checked_mul(d) != Some(features.len()) {
            return Err(invalid(format!(
                "index features hold {} values, not {n} rows × {d}",
                features.len()
            )));
        }
        check_finite("index features", features)?;
        if let Some(g) = groups
            && g.len() != n
        {
            return Err(invalid(format!(
                "index groups hold {} entries for {n} rows",
                g.len()
            )));
        }
        if opts.max_frames == Some(0) {
            return Err(invalid("max_frames must be at least 1"));
        }
        let source_hash = source_hash(features, n, d, groups);

        let keep: Vec<usize> = match opts.max_frames {
            Some(m) if m < n => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
                let mut v = rand::seq::index::sample(&mut rng, n, m).into_vec();
                v.sort_unstable();
                v
            }
            _ => (0..n).collect(),
        };
        let normalized = opts.normalize || opts.metric == Metric::Cosine;
        let mut rows = Vec::with_capacity(keep.len() * d);
        for &i in &keep {
            rows.extend_from_slice(&features[i * d..(i + 1) * d]);
        }
        if normalized {
            normalize_rows(&mut rows, d, "index features", Some(&keep))?;
        }
        let count = keep.len();
        let pca_dim = match opts.pruning {
            Pruning::Off => 0,
            Pruning::Auto if d >= 256 && count >= 8192 => 64,
            Pruning::Auto => 0,
            Pruning::Dims(r) if r == 0 || r > d => {
                return Err(invalid(format!(
                    "PCA pruning dimension {r} must be in 1..={d}"
                )));
            }
            Pruning::Dims(r) => r,
        };
        let meta = IndexMeta {
            format: INDEX_FORMAT.to_string(),
            dim: d,
            count,
            source_count: n,
            source_hash,
            metric: opts.metric,
            normalized,
            max_frames: opts.max_frames,
            seed: opts.seed,
            pca_dim,
            pca_explained: None,
            distal_version: env!("CARGO_PKG_VERSION").to_string(),
        };
        let groups = groups.map(|g| keep.iter().map(|&i| g[i]).collect());
        let source_rows = keep.iter().map(|&i| i as i64).collect();
        let basis = BasisSource::Fit {
            min_explained: if opts.pruning == Pruning::Auto {
                AUTO_MIN_EXPLAINED
            } else {
                0.0
            },
        };
        Self::assemble(meta, Rows::Owned(rows), source_rows, groups, basis)
    }

    /// Finishes an index from its stored parts: centring, norms, and the PCA
    /// projection.
    fn assemble(
        mut meta: IndexMeta,
        rows: Rows,
        source_rows: Vec<i64>,
        groups: Option<Vec<i64>>,
        basis: BasisSource,
    ) -> Result<Self> {
        let (n, d) = (meta.count, meta.dim);
        let x = rows.as_slice();
        let mean = column_mean(x, n, d);
        let mut centered = vec![0f32; n * d];
        let mut c_norm2 = vec![0f32; n];
        let mut c_scale = vec![0f32; n];
        center_rows(x, &mean, d, &mut centered, &mut c_norm2, &mut c_scale);
        let basis = match (meta.pca_dim, basis) {
            (0, _) => None,
            (_, BasisSource::Stored(b)) => Some(b),
            (r, BasisSource::Fit { min_explained }) => {
                let (b, explained) = pca::fit_basis(&centered, n, d, r, meta.seed)?;
                meta.pca_explained = Some(explained);
                if explained < min_explained {
                    // Unstructured data: the bound would prune nothing.
                    meta.pca_dim = 0;
                    None
                } else {
                    Some(b)
                }
            }
        };
        let pca = if let Some(basis) = basis {
            let r = meta.pca_dim;
            let (proj, proj_norm2, resid) = pca::project(x, &mean, n, d, &basis, r);
            Some(Pca {
                r,
                basis,
                proj,
                proj_norm2,
                resid,
            })
        } else {
            None
        };
        let mut group_counts = HashMap::new();
        if let Some(g) = &groups {
            for &v in g {
                *group_counts.entry(v).or_insert(0) += 1;
            }
        }
        Ok(Self {
            meta,
            rows,
            source_rows,
            groups,
            group_counts,
            mean,
            centered,
            c_norm2,
            c_scale,
            pca,
        })
    }

    /// What the index was built from and how.
    pub fn meta(&self) -> &IndexMeta {
        &self.meta
    }

    /// Embedding dimension.
    pub fn dim(&self) -> usize {
        self.meta.dim
    }

    /// Number of indexed rows.
    pub fn len(&self) -> usize {
        self.meta.count
    }

    /// Whether the index holds no rows (never true for a built index).
    pub fn is_empty(&self) -> bool {
        self.meta.count == 0
    }

    /// Source row of each indexed row (the subsample, sorted).
    pub fn source_rows(&self) -> &[i64] {
        &self.source_rows
    }

    /// The indexed rows, (N, d) row-major (normalised if the metric says so).
    pub fn rows(&self) -> &[f32] {
        self.rows.as_slice()
    }

    /// Group of each indexed row, if groups were given.
    pub fn groups(&self) -> Option<&[i64]> {
        self.groups.as_deref()
    }

    /// The exact k nearest indexed rows of each of the `m` queries ((m, d)
    /// row-major), in parallel over the current rayon pool.
    ///
    /// With `query_groups` (one per query), rows of the query's own group are
    /// excluded; the index must have been built with groups.
    pub fn search(
        &self,
        queries: &[f32],
        m: usize,
        k: usize,
        query_groups: Option<&[i64]>,
    ) -> Result<Neighbors> {
        self.search_with_progress(queries, m, k, query_groups, &|_| {})
    }

    /// [`search`](Self::search), calling `progress(n)` after each block with
    /// the number of queries finished so far.
    pub fn search_with_progress(
        &self,
        queries: &[f32],
        m: usize,
        k: usize,
        query_groups: Option<&[i64]>,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<Neighbors> {
        let (nn, _) = self.search_with(
            queries,
            m,
            k,
            query_groups,
            &SearchOptions::default(),
            progress,
        )?;
        Ok(nn)
    }

    /// [`search_with_progress`](Self::search_with_progress) with a choice of
    /// kernel and an optional profile of where the time went (returned when
    /// `opts.profile` is set). The neighbours and distances are the same for
    /// every kernel.
    pub fn search_with(
        &self,
        queries: &[f32],
        m: usize,
        k: usize,
        query_groups: Option<&[i64]>,
        opts: &SearchOptions,
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<(Neighbors, Option<SearchProfile>)> {
        let t_start = Instant::now();
        let kernel = match opts.kernel {
            Some(k) => k,
            None => Kernel::from_env()?,
        };
        let arch = Arch::new(kernel).ok_or_else(|| {
            invalid(format!(
                "the {kernel} kNN kernel cannot run on this CPU (it needs {}); this CPU supports: {}",
                kernel.requires(),
                simd::supported_list()
            ))
        })?;
        let (n, d) = (self.meta.count, self.meta.dim);
        if m == 0 {
            return Err(invalid("no queries"));
        }
        if m.checked_mul(d) != Some(queries.len()) {
            return Err(invalid(format!(
                "queries hold {} values, not {m} rows × dimension {d} of the index",
                queries.len()
            )));
        }
        if k == 0 {
            return Err(invalid("k must be at least 1"));
        }
        if k > n {
            return Err(invalid(format!("k = {k} exceeds the {n} indexed rows")));
        }
        check_finite("queries", queries)?;
        let exclusion_groups = match (query_groups, &self.groups) {
            (None, _) => None,
            (Some(_), None) => {
                return Err(invalid(
                    "query groups were given but the index was built without groups",
                ));
            }
            (Some(qg), Some(g)) => {
                if qg.len() != m {
                    return Err(invalid(format!(
                        "query groups hold {} entries for {m} queries",
                        qg.len()
                    )));
                }
                for (i, gq) in qg.iter().enumerate() {
                    let usable = n - self.group_counts.get(gq).copied().unwrap_or(0);
                    if usable < k {
                        return Err(invalid(format!(
                            "query {i} (group {gq}) has only {usable} indexed rows outside its group, fewer than k = {k}"
                        )));
                    }
                }
                Some((qg, g.as_slice()))
            }
        };
        let mut q = queries.to_vec();
        if self.meta.normalized {
            normalize_rows(&mut q, d, "queries", None)?;
        }

        let mb = block_queries(n, m, rayon::current_num_threads(), self.pca.is_some());
        let done = AtomicUsize::new(0);
        let tracker = PruneTracker::default();
        let buffers = BufferPool::default();
        let blocks: Vec<BlockAnswer> = q
            .par_chunks(mb * d)
            .enumerate()
            .map_init(
                || buffers.take(),
                |buf, (b, block)| {
                    let first = b * mb;
                    let rows_in = block.len() / d;
                    let groups = exclusion_groups.map(|(qg, g)| (&qg[first..first + rows_in], g));
                    let out = self.search_block(
                        arch,
                        block,
                        rows_in,
                        k,
                        groups,
                        &mut buf.buf,
                        &tracker,
                        opts.profile,
                    );
                    progress(done.fetch_add(rows_in, Ordering::Relaxed) + rows_in);
                    out
                },
            )
            .collect();
        drop(buffers);

        let mut rows = Vec::with_capacity(m * k);
        let mut sq_dists = Vec::with_capacity(m * k);
        let mut stats = SearchStats::default();
        let mut profile = opts.profile.then(|| SearchProfile {
            kernel: Some(kernel),
            ..SearchProfile::default()
        });
        for (items, s, p) in blocks {
            for (dist, j) in items {
                rows.push(self.source_rows[j as usize]);
                sq_dists.push(dist);
            }
            stats.pruned_queries += s.pruned_queries;
            stats.full_queries += s.full_queries;
            stats.rescored += s.rescored;
            if let (Some(total), Some(p)) = (&mut profile, p) {
                total.add(&p);
            }
        }
        if let Some(p) = &mut profile {
            p.wall_s = t_start.elapsed().as_secs_f64();
        }
        let nn = Neighbors {
            k,
            metric: self.meta.metric,
            rows,
            sq_dists,
            stats,
        };
        Ok((nn, profile))
    }

    /// Answers one block of `mb` (already normalised) queries with the
    /// kernel of `arch`, timing its phases when `profile` is set.
    #[allow(clippy::too_many_arguments)]
    fn search_block(
        &self,
        arch: Arch,
        q: &[f32],
        mb: usize,
        k: usize,
        groups: Option<(&[i64], &[i64])>,
        buf: &mut Vec<f32>,
        tracker: &PruneTracker,
        profile: bool,
    ) -> BlockAnswer {
        let mut prof = SearchProfile::default();
        let mut laps = Laps::new(profile);
        let (n, d) = (self.meta.count, self.meta.dim);
        let rows = self.rows.as_slice();
        let excl = |i: usize| {
            groups.map(|(qg, g)| Exclusion {
                groups: g,
                query_group: qg[i],
            })
        };
        let mut results: Vec<Option<Vec<(f64, u32)>>> = vec![None; mb];
        let mut stats = SearchStats::default();
        buf.resize(mb * n, 0.0);

        // Centred queries, their norms and error scales.
        let mut qc = vec![0f32; mb * d];
        let mut q_norm2 = vec![0f32; mb];
        let mut q_scale = vec![0f32; mb];
        center_rows(q, &self.mean, d, &mut qc, &mut q_norm2, &mut q_scale);
        laps.lap(&mut prof.prepare_s);
        let mut rescore = Duration::ZERO;

        let mut hard: Vec<usize> = (0..mb).collect();
        if let Some(p) = self.pca.as_ref().filter(|_| tracker.worth_trying()) {
            let (yq, yq_norm2, q_resid) = pca::project(q, &self.mean, mb, d, &p.basis, p.r);
            laps.lap(&mut prof.prepare_s);
            let lb = &mut buf[..mb * n];
            kernel::gemm_abt(lb, &yq, &p.proj, mb, n, p.r);
            laps.lap(&mut prof.pca_gemm_s);
            kernel::dots_to_lower_bounds(
                arch,
                lb,
                n,
                &yq_norm2,
                &p.proj_norm2,
                &q_scale,
                &self.c_scale,
                kernel::pca_bound_coeff(p.r),
                Some((&q_resid, &p.resid)),
            );
            laps.lap(&mut prof.pca_bounds_s);
            // Rescoring a survivor gathers a whole row (~0.5 µs at d = 1152) where
            // the full GEMM spends ~2d/37 GFLOP/s ≈ 60 ns per row: past ~N/8
            // survivors the full path is cheaper.
            let limit = (n / 10).max(4 * k);
            hard.clear();
            for i in 0..mb {
                match kernel::refine(
                    arch,
                    &lb[i * n..(i + 1) * n],
                    &q[i * d..(i + 1) * d],
                    rows,
                    d,
                    k,
                    excl(i),
                    Some(limit),
                    laps.rescore_timer(&mut rescore),
                ) {
                    Refined::Done(items, rescored) => {
                        results[i] = Some(items);
                        stats.pruned_queries += 1;
                        stats.rescored += rescored;
                    }
                    Refined::TooManyCandidates => hard.push(i),
                }
            }
            tracker.record(mb, hard.len());
            laps.lap(&mut prof.pca_select_s);
            prof.pca_select_s -= rescore.as_secs_f64();
            prof.pca_rescore_s = rescore.as_secs_f64();
            rescore = Duration::ZERO;
        }

        if !hard.is_empty() {
            let h = hard.len();
            let mut hq = Vec::with_capacity(h * d);
            let (mut hn, mut hs) = (Vec::with_capacity(h), Vec::with_capacity(h));
            for &i in &hard {
                hq.extend_from_slice(&qc[i * d..(i + 1) * d]);
                hn.push(q_norm2[i]);
                hs.push(q_scale[i]);
            }
            laps.lap(&mut prof.other_s);
            let lb = &mut buf[..h * n];
            kernel::gemm_abt(lb, &hq, &self.centered, h, n, d);
            laps.lap(&mut prof.full_gemm_s);
            kernel::dots_to_lower_bounds(
                arch,
                lb,
                n,
                &hn,
                &self.c_norm2,
                &hs,
                &self.c_scale,
                kernel::full_bound_coeff(d),
                None,
            );
            laps.lap(&mut prof.full_bounds_s);
            for (t, &i) in hard.iter().enumerate() {
                match kernel::refine(
                    arch,
                    &lb[t * n..(t + 1) * n],
                    &q[i * d..(i + 1) * d],
                    rows,
                    d,
                    k,
                    excl(i),
                    None,
                    laps.rescore_timer(&mut rescore),
                ) {
                    Refined::Done(items, rescored) => {
                        results[i] = Some(items);
                        stats.full_queries += 1;
                        stats.rescored += rescored;
                    }
                    Refined::TooManyCandidates => {
                        unreachable!("refine without a limit always finishes")
                    }
                }
            }
            laps.lap(&mut prof.full_select_s);
            prof.full_select_s -= rescore.as_secs_f64();
            prof.full_rescore_s = rescore.as_secs_f64();
        }
        let items = results
            .into_iter()
            .flat_map(|r| r.expect("every query of the block is answered"))
            .collect();
        laps.lap(&mut prof.other_s);
        (items, stats, profile.then_some(prof))
    }

    /// Writes the index to a safetensors file (atomically: a temporary file
    /// in the same directory is renamed into place).
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        store::save(self, path)
    }

    /// Opens an index file written by [`save`](Self::save); the feature rows
    /// are memory-mapped, not read into memory. The stored tensors must match
    /// the checksum in the metadata (one pass over the data): an edited or
    /// damaged file is an error, not silently different distances.
    pub fn load(path: &std::path::Path) -> Result<Self> {
        store::load(path, true)
    }

    /// [`load`](Self::load) without the checksum pass (for a trusted file
    /// too large to read twice); the shape, finiteness and basis checks still
    /// run.
    pub fn load_unverified(path: &std::path::Path) -> Result<Self> {
        store::load(path, false)
    }
}

/// Queries per search block, the blocks as equal as they can be and in a
/// multiple of the pool's threads (so that no thread runs a round alone),
/// at most 256, with the block's lower bounds (mb × N f32) within a budget
/// that depends on the path:
///
/// - with a PCA bound (`pruned`), [`PRUNED_BLOCK_FLOATS`] (32 MiB), as
///   before: that path passes over the block three times (the
///   r-dimensional GEMM's output, the bounds, the scans), and taller blocks
///   were not shown to help it (docs/PERFORMANCE.md "The GEMM's shape");
/// - without, [`FULL_BLOCK_FLOATS`] per thread (128 MiB, and 1 GiB over all
///   threads): the search is then the full-dimensional GEMM, which is faster
///   on taller blocks (one thread of AMD EPYC Zen 3, d = 1152, N = 100k, in
///   1024-row slices: 69 GFLOP/s for 83 queries, 75 for 158, 81 for 256;
///   docs/PERFORMANCE.md "The GEMM's shape").
fn block_queries(n: usize, m: usize, threads: usize, pruned: bool) -> usize {
    let threads = threads.max(1);
    let cap = (block_budget(threads, pruned) / n.max(1)).clamp(8, 256);
    let blocks = m.div_ceil(cap).next_multiple_of(threads).max(1);
    m.div_ceil(blocks).max(1)
}

/// Lower-bound floats one block may hold, per [`block_queries`].
fn block_budget(threads: usize, pruned: bool) -> usize {
    if pruned {
        PRUNED_BLOCK_FLOATS
    } else {
        FULL_BLOCK_FLOATS.min(ALL_BLOCKS_FLOATS / threads.max(1))
    }
}

/// The search's lower-bound buffers, handed from one rayon job to the next
/// (`map_init` may start more jobs than there are threads), so that each
/// is allocated and zero-filled once per search rather than once per job:
/// at 256 queries × N = 100k, a fill is 102 MB.
#[derive(Default)]
struct BufferPool(std::sync::Mutex<Vec<Vec<f32>>>);

impl BufferPool {
    fn take(&self) -> PooledBuffer<'_> {
        let buf = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .pop()
            .unwrap_or_default();
        PooledBuffer { buf, pool: self }
    }
}

/// A buffer of a [`BufferPool`], given back when dropped.
struct PooledBuffer<'a> {
    buf: Vec<f32>,
    pool: &'a BufferPool,
}

impl Drop for PooledBuffer<'_> {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        self.pool
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .push(buf);
    }
}

/// Lower-bound floats per search block with a PCA bound (32 MiB).
const PRUNED_BLOCK_FLOATS: usize = 1 << 23;
/// Lower-bound floats per search block of the full-dimensional path
/// (128 MiB), per thread.
const FULL_BLOCK_FLOATS: usize = 1 << 25;
/// The full path's blocks over all threads together (1 GiB).
const ALL_BLOCKS_FLOATS: usize = 1 << 28;

/// One block's answer: (distance, row) items, k per query in order, its
/// counters, and its phase times when profiling.
type BlockAnswer = (Vec<(f64, u32)>, SearchStats, Option<SearchProfile>);

/// Where [`KnnIndex::assemble`] gets its pruning basis.
enum BasisSource {
    /// Read from an index file.
    Stored(Vec<f64>),
    /// Fitted now; dropped if it captures less than this variance share.
    Fit { min_explained: f64 },
}

/// [`Pruning::Auto`] keeps the PCA bound only if its directions capture at
/// least this share of the variance. Isotropic data (where 64 of 1152
/// directions capture ~6%) is pruned by nothing and skips the cost.
const AUTO_MIN_EXPLAINED: f64 = 0.3;

/// Decides whether the PCA bound is paying off, across the blocks of one
/// search. Results are exact either way; this only avoids wasted work on
/// data (e.g. isotropic noise) where the bound prunes nothing.
#[derive(Default)]
struct PruneTracker {
    tried: AtomicUsize,
    failed: AtomicUsize,
    off: AtomicBool,
}

impl PruneTracker {
    fn worth_trying(&self) -> bool {
        !self.off.load(Ordering::Relaxed)
    }

    fn record(&self, tried: usize, failed: usize) {
        let t = self.tried.fetch_add(tried, Ordering::Relaxed) + tried;
        let f = self.failed.fetch_add(failed, Ordering::Relaxed) + failed;
        if t >= 64 && 4 * f > 3 * t {
            self.off.store(true, Ordering::Relaxed);
        }
    }
}

/// SHA-256 over the shape, the raw feature bytes and the groups.
fn source_hash(features: &[f32], n: usize, d: usize, groups: Option<&[i64]>) -> String {
    let mut h = Sha256::new();
    h.update(b"distal-knn-source-v1");
    h.update((n as u64).to_le_bytes());
    h.update((d as u64).to_le_bytes());
    h.update(bytemuck::cast_slice::<f32, u8>(features));
    if let Some(g) = groups {
        h.update(b"groups");
        h.update(bytemuck::cast_slice::<i64, u8>(g));
    }
    let digest = h.finalize();
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Column mean in f64, rounded to f32.
fn column_mean(x: &[f32], n: usize, d: usize) -> Vec<f32> {
    let sums = x
        .par_chunks(4096 * d)
        .map(|chunk| {
            let mut s = vec![0f64; d];
            for row in chunk.chunks_exact(d) {
                for (a, &v) in s.iter_mut().zip(row) {
                    *a += f64::from(v);
                }
            }
            s
        })
        .reduce(
            || vec![0f64; d],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        );
    sums.into_iter().map(|s| (s / n as f64) as f32).collect()
}

/// Centres rows by `mean` in f32 and records ‖c‖² (f32) and ‖c‖ rounded up.
fn center_rows(
    x: &[f32],
    mean: &[f32],
    d: usize,
    out: &mut [f32],
    norm2: &mut [f32],
    scale: &mut [f32],
) {
    out.par_chunks_mut(d)
        .zip(norm2.par_iter_mut())
        .zip(scale.par_iter_mut())
        .enumerate()
        .for_each(|(i, ((c, n2), s))| {
            let row = &x[i * d..(i + 1) * d];
            let mut acc = 0f64;
            for ((ci, &xi), &mi) in c.iter_mut().zip(row).zip(mean) {
                *ci = xi - mi;
                acc += f64::from(*ci) * f64::from(*ci);
            }
            *n2 = acc as f32;
            // Rounded up by a margin far above f32's relative error.
            *s = (acc.sqrt() * (1.0 + 1e-6)) as f32;
        });
}

/// L2-normalises each row in place (norm computed in f64).
fn normalize_rows(
    x: &mut [f32],
    d: usize,
    what: &str,
    source_rows: Option<&[usize]>,
) -> Result<()> {
    for (i, row) in x.chunks_exact_mut(d).enumerate() {
        let norm = row
            .iter()
            .map(|&v| f64::from(v) * f64::from(v))
            .sum::<f64>()
            .sqrt();
        if norm == 0.0 {
            let at = source_rows.map_or(i, |s| s[i]);
            return Err(invalid(format!(
                "{what}: row {at} is all zeros and cannot be L2-normalised (cosine metric / --normalize)"
            )));
        }
        for v in row.iter_mut() {
            *v = (f64::from(*v) / norm) as f32;
        }
    }
    Ok(())
}

/// A format error in a saved index file, naming the file and the field.
pub(crate) fn fmt_err(
    path: &std::path::Path,
    field: &str,
    msg: impl Into<String>,
) -> crate::error::Error {
    crate::error::Error::Format {
        path: path.to_path_buf(),
        field: field.to_string(),
        msg: msg.into(),
    }
}

/// An I/O error on an index file, naming the file.
pub(crate) fn io_err(path: &std::path::Path, source: std::io::Error) -> crate::error::Error {
    crate::error::Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn search_blocks_cover_the_queries_evenly_within_the_budget() {
        for (n, m, threads) in [
            (100_000, 4096, 2),
            (50_000, 4096, 16),
            (1000, 10, 2),
            (1000, 1, 4),
            (3_000_000, 700, 3),
            (100_000, 1, 1),
            (10, 100_000, 8),
            (100_000, 4096, 64),
        ] {
            for pruned in [false, true] {
                let mb = block_queries(n, m, threads, pruned);
                let blocks = m.div_ceil(mb);
                let cap = (block_budget(threads, pruned) / n).clamp(8, 256);
                assert!(mb >= 1 && mb <= cap, "{n} {m} {threads} {pruned}: {mb}");
                assert!(mb * blocks >= m);
                // No block is much shorter than the others.
                assert!(
                    m - (blocks - 1) * mb + blocks > mb,
                    "{n} {m} {threads}: {mb}"
                );
            }
        }
        // The benchmark's anchor on two threads: 16 blocks of 256 on the
        // full path, 50 of 82 (not 49 and a lone one) with the PCA bound.
        assert_eq!(block_queries(100_000, 4096, 2, false), 256);
        assert_eq!(block_queries(100_000, 4096, 2, true), 82);
        assert_eq!(4096usize.div_ceil(82), 50);
        // Many threads share the full path's 1 GiB: at most 41 queries a
        // block, here 128 blocks of 32 (two full rounds).
        assert_eq!(block_queries(100_000, 4096, 64, false), 32);
    }
}
