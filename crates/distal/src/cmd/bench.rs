//! `distal bench`: measured speed against the reference implementations,
//! reported as ratios from one run on the same data and threads.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use distal_core::knn::{BuildOptions, KnnIndex, SearchOptions, SearchProfile, brute, cpu_model};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::{npy, progress};

/// The faiss anchor script, embedded so the bench runs from any directory.
const FAISS_SCRIPT: &str = include_str!("../../../../tools/bench/knn_faiss.py");

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Exact kNN queries/s against faiss-cpu IndexFlatL2 (same data, same threads).
    Knn(BenchKnnArgs),
    /// Approximate kNN (`--approx`, the `ann` feature) at 10^6+ generated
    /// frames: build time and memory, queries/s, recall@10 and score error.
    KnnApprox(BenchKnnApproxArgs),
}

/// Measure the approximate kNN index on generated embedding-like frames.
///
/// Frames are generated in chunks (never all in memory at f32), added to
/// the HNSW index, then regenerated for the exact reference search of the
/// checked queries (chunked exact indexes, top-k merged). Needs distal built
/// with `--features ann`.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal bench knn-approx --n 1000000 --dim 1152\n  \
    distal bench knn-approx --n 10000000 --dim 1152 --reduce-dim 64 --ef 64 --ef 128")]
pub struct BenchKnnApproxArgs {
    /// Indexed (generated) frames.
    #[arg(long, default_value_t = 1_000_000)]
    pub n: usize,
    /// Embedding dimension.
    #[arg(long, default_value_t = 1152)]
    pub dim: usize,
    /// Index the top-R principal components instead of all dimensions.
    #[arg(long, value_name = "R")]
    pub reduce_dim: Option<usize>,
    /// Queries timed (new episodes, half drifting out of distribution).
    #[arg(long, default_value_t = 4096)]
    pub queries: usize,
    /// Of them, checked against the exact search.
    #[arg(long, default_value_t = 1000)]
    pub check: usize,
    /// Neighbours.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Search candidate lists to measure (repeat for several).
    #[arg(long, default_values_t = [64usize])]
    pub ef: Vec<usize>,
    /// Build candidate list.
    #[arg(long, default_value_t = 128)]
    pub ef_construction: usize,
    /// HNSW out-degree.
    #[arg(long, default_value_t = 16)]
    pub connectivity: usize,
    /// Per-dimension noise of the embedding-like data.
    #[arg(long, default_value_t = 0.3)]
    pub noise: f32,
    /// Seed of the generated data.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Candidates per checked query re-ranked by their exact distance, as
    /// `distal knn --approx --rerank` does (here during the exact check's
    /// pass over the regenerated frames); both the plain and the re-ranked
    /// errors are reported. 0 skips it.
    #[arg(long, default_value_t = 40)]
    pub rerank: usize,
    /// Build only the first this many frames of --n and report the build
    /// rate (for an extrapolated estimate); skips search and check.
    #[arg(long, value_name = "ROWS")]
    pub build_only: Option<usize>,
    /// Also write the results as JSON here.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// Rows generated per chunk (each chunk: 16 parallel pieces with their own seeds).
#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
pub const GEN_CHUNK: usize = 65_536;
#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
const GEN_PIECE: usize = GEN_CHUNK / 16;

/// Generated embedding-like frames, reproducible chunk by chunk: the index
/// rows `start..start + n` are the same whichever chunks they are read in,
/// as long as `start` is a multiple of [`GEN_CHUNK`].
#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
pub struct ChunkedFrames {
    generator: EmbeddingGen,
    seed: u64,
}

#[cfg_attr(not(feature = "ann"), allow(dead_code))] // used by the `ann` feature's paths
impl ChunkedFrames {
    pub fn new(d: usize, noise: f32, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Self {
            generator: EmbeddingGen::new(&mut rng, d, noise),
            seed,
        }
    }

    /// Rows `start..start + n` of the index, `start` a multiple of GEN_PIECE.
    pub fn rows(&self, start: usize, n: usize) -> Vec<f32> {
        use rayon::prelude::*;
        let pieces: Vec<usize> = (start..start + n).step_by(GEN_PIECE).collect();
        pieces
            .par_iter()
            .flat_map_iter(|&p| {
                let mut rng = ChaCha8Rng::seed_from_u64(
                    self.seed ^ (0xa24b_aed4_963e_e407u64.wrapping_mul(1 + (p / GEN_PIECE) as u64)),
                );
                self.generator
                    .emit(&mut rng, GEN_PIECE.min(start + n - p), false)
            })
            .collect()
    }

    /// `m` query frames (new episodes, half drifting).
    pub fn queries(&self, m: usize) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x0123_4567_89ab_cdef);
        self.generator.emit(&mut rng, m, true)
    }
}

/// Benchmark data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BenchData {
    /// i.i.d. standard normal: no structure, the worst case for pruning.
    Gaussian,
    /// Smooth trajectories of a 32-d latent, mapped linearly to d dims with a
    /// decaying spectrum, a large common offset and isotropic noise; queries
    /// are new episodes, half of them drifting out of distribution.
    Embedding,
}

/// Compare distal's exact kNN with faiss-cpu IndexFlatL2.
///
/// Generates the data (or reads yours), times distal's index build and search,
/// runs tools/bench/knn_faiss.py on the same files and threads, and checks
/// that both return the same neighbours and that distal's equal a float64
/// brute force. The anchor for docs/PERFORMANCE.md is N=100000, d=1152, k=10,
/// 4096 queries, 2 threads.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal bench knn                          # both data kinds, paper-sized\n  \
    distal bench knn --data gaussian --n 20000 --queries 1024\n  \
    distal bench knn --index-features train.npy --query deploy.npy")]
pub struct BenchKnnArgs {
    /// Indexed rows.
    #[arg(long, default_value_t = 100_000)]
    pub n: usize,
    /// Embedding dimension.
    #[arg(long, default_value_t = 1152)]
    pub dim: usize,
    /// Query rows.
    #[arg(long, default_value_t = 4096)]
    pub queries: usize,
    /// Neighbours.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Threads for both distal and faiss.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Data kinds to run (repeat the flag for several).
    #[arg(long, value_enum, default_values_t = [BenchData::Gaussian, BenchData::Embedding])]
    pub data: Vec<BenchData>,
    /// Your own (N, d) float32 index embeddings instead of generated data.
    #[arg(long, value_name = "T.npy", requires = "query")]
    pub index_features: Option<PathBuf>,
    /// Your own (M, d) float32 queries.
    #[arg(long, value_name = "Q.npy", requires = "index_features")]
    pub query: Option<PathBuf>,
    /// Seed of the generated data.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Per-dimension noise of the embedding-like data (its top-64 PCA
    /// variance share is reported; compare it with your embeddings').
    #[arg(long, default_value_t = 0.3)]
    pub noise: f32,
    /// Timed searches per side; the fastest counts.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Queries checked against a float64 brute force.
    #[arg(long, default_value_t = 64)]
    pub verify: usize,
    /// Python with faiss-cpu and numpy.
    #[arg(long, env = "DISTAL_PYTHON", default_value = "python3")]
    pub python: String,
    /// Skip faiss (report distal alone).
    #[arg(long)]
    pub no_faiss: bool,
    /// Also write the results as JSON here.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// After the timed searches, run one more with phase timers (projection,
    /// GEMM, bounds, selection, rescoring) and print where the time went.
    /// Off by default: the timed searches never read the phase clock.
    #[arg(long)]
    pub profile: bool,
}

#[derive(Serialize)]
struct KnnRun {
    /// distal's kNN kernel (`DISTAL_KNN_KERNEL`, else the best supported).
    kernel: String,
    /// The kernels this CPU can run.
    kernels_supported: Vec<String>,
    /// The CPU's model name (/proc/cpuinfo) and the SIMD features detected.
    cpu_model: Option<String>,
    cpu_flags: Vec<&'static str>,
    data: String,
    n: usize,
    dim: usize,
    queries: usize,
    k: usize,
    threads: usize,
    distal_build_s: f64,
    distal_search_s: f64,
    distal_qps: f64,
    pca_dim: usize,
    pca_explained: Option<f64>,
    pruned_queries: usize,
    full_queries: usize,
    rescored_per_query: f64,
    verified_queries: usize,
    verified_exact: bool,
    faiss: Option<FaissRun>,
    /// Phase times of one extra profiled search (`--profile`).
    profile: Option<SearchProfile>,
}

#[derive(Serialize)]
struct FaissRun {
    version: String,
    search_s: f64,
    qps: f64,
    speedup: f64,
    identical_lists: usize,
    identical_sets: usize,
    /// Queries where faiss differs and distal's answer is the exact one.
    differ_distal_exact: usize,
}

pub fn run(cmd: &BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Knn(a) => knn(a),
        BenchCommand::KnnApprox(a) => knn_approx::run(a),
    }
}

fn knn(a: &BenchKnnArgs) -> Result<()> {
    if a.threads == 0 || a.repeat == 0 || a.k == 0 {
        bail!("--threads, --repeat and --k must be at least 1");
    }
    let info = distal_core::knn::kernel_info()?;
    let model = cpu_model();
    println!("CPU: {}", model.as_deref().unwrap_or("unknown model"));
    println!("{info}");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build()
        .context("cannot start the thread pool")?;
    let mut runs = Vec::new();
    if let (Some(t), Some(q)) = (&a.index_features, &a.query) {
        let x = npy::read_f32_matrix(t, "the index embeddings")?;
        let qa = npy::read_f32_matrix(q, "the queries")?;
        if x.shape[1] != qa.shape[1] {
            bail!(
                "dimension mismatch: {} has {}, {} has {}",
                t.display(),
                x.shape[1],
                q.display(),
                qa.shape[1]
            );
        }
        runs.push(pool.install(|| knn_one(a, "file", &x.data, &qa.data, x.shape[1]))?);
    } else {
        for &kind in &a.data {
            let sp = progress::spinner("generating data");
            let (x, q) = generate(kind, a.n, a.queries, a.dim, a.noise, a.seed);
            sp.finish_and_clear();
            let name = match kind {
                BenchData::Gaussian => "gaussian".to_string(),
                BenchData::Embedding => format!("embedding σ={}", a.noise),
            };
            runs.push(pool.install(|| knn_one(a, &name, &x, &q, a.dim))?);
        }
    }
    println!(
        "| data | N | d | M | k | threads | kernel | distal q/s | faiss q/s | ratio | identical top-k | PCA-64 var. | pruned | build s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &runs {
        let (fq, ratio, same) = match &r.faiss {
            Some(f) => (
                format!("{:.0}", f.qps),
                format!("{:.2}×", f.speedup),
                format!("{}/{}", f.identical_lists, r.queries),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {:.0} | {fq} | {ratio} | {same} | {} | {}/{} | {:.2} |",
            r.data,
            r.n,
            r.dim,
            r.queries,
            r.k,
            r.threads,
            r.kernel,
            r.distal_qps,
            r.pca_explained
                .map_or("-".to_string(), |e| format!("{:.0}%", 100.0 * e)),
            r.pruned_queries,
            r.queries,
            r.distal_build_s
        );
    }
    for r in &runs {
        if let Some(p) = &r.profile {
            print_profile(r, p);
        }
    }
    for r in &runs {
        if !r.verified_exact {
            bail!(
                "distal's answer differs from the float64 brute force on {} data",
                r.data
            );
        }
    }
    if let Some(p) = &a.json {
        distal_core::atomic::write(p, &serde_json::to_vec_pretty(&runs)?)?;
    }
    Ok(())
}

/// The `--profile` split of one run, as a markdown table.
fn print_profile(r: &KnnRun, p: &SearchProfile) {
    let total = p.total_s();
    println!();
    println!(
        "Profile, {} data (kernel {}; one extra search with phase timers: {:.2} s wall, \
         {:.2} thread-s in the phases; the timed best was {:.2} s):",
        r.data, r.kernel, p.wall_s, total, r.distal_search_s
    );
    println!("| phase | thread-s | share |");
    println!("|---|---|---|");
    for (name, s) in p.phases() {
        if s > 0.0 {
            println!(
                "| {name} | {s:.3} | {:.1}% |",
                100.0 * s / total.max(f64::MIN_POSITIVE)
            );
        }
    }
}

fn knn_one(a: &BenchKnnArgs, data: &str, x: &[f32], q: &[f32], d: usize) -> Result<KnnRun> {
    let (n, m, k) = (x.len() / d, q.len() / d, a.k);
    if k > n {
        bail!("--k {k} exceeds the {n} indexed rows");
    }
    let t0 = Instant::now();
    let index = KnnIndex::build(x, n, d, None, &BuildOptions::default())?;
    let build_s = t0.elapsed().as_secs_f64();
    let mut best = f64::INFINITY;
    let mut nn = None;
    let pb = progress::bar((a.repeat * m) as u64, &format!("distal {data}"));
    for rep in 0..a.repeat {
        let t0 = Instant::now();
        let res = index.search_with_progress(q, m, k, None, &|done| {
            pb.set_position((rep * m + done) as u64)
        })?;
        best = best.min(t0.elapsed().as_secs_f64());
        nn = Some(res);
    }
    pb.finish_and_clear();
    let nn = nn.expect("repeat ≥ 1");
    let info = distal_core::knn::kernel_info()?;
    let profile = if a.profile {
        let opts = SearchOptions {
            kernel: None,
            profile: true,
        };
        let (prof_nn, p) = index.search_with(q, m, k, None, &opts, &|_| {})?;
        if prof_nn.rows != nn.rows {
            bail!("the profiled search returned different neighbours (a bug)");
        }
        p
    } else {
        None
    };

    // Exactness against the float64 brute force on a spread of queries.
    let step = (m / a.verify.max(1)).max(1);
    let picks: Vec<usize> = (0..m).step_by(step).take(a.verify).collect();
    let mut verified_exact = true;
    let mut exact_rows = std::collections::HashMap::new();
    for &i in &picks {
        let (rows, _) = brute::knn_f64(x, &q[i * d..(i + 1) * d], d, k, None);
        verified_exact &= rows[..] == nn.rows[i * k..(i + 1) * k];
        exact_rows.insert(i, rows);
    }

    let faiss = if a.no_faiss {
        None
    } else {
        Some(run_faiss(a, x, q, n, m, d, &nn.rows, best)?)
    };
    Ok(KnnRun {
        kernel: info.selected.to_string(),
        kernels_supported: info.supported.iter().map(|k| k.to_string()).collect(),
        cpu_model: cpu_model(),
        cpu_flags: info.cpu_flags,
        data: data.to_string(),
        n,
        dim: d,
        queries: m,
        k,
        threads: a.threads,
        distal_build_s: build_s,
        distal_search_s: best,
        distal_qps: m as f64 / best,
        pca_dim: index.meta().pca_dim,
        pca_explained: index.meta().pca_explained,
        pruned_queries: nn.stats.pruned_queries,
        full_queries: nn.stats.full_queries,
        rescored_per_query: nn.stats.rescored as f64 / m as f64,
        verified_queries: picks.len(),
        verified_exact,
        faiss,
        profile,
    })
}

#[allow(clippy::too_many_arguments)]
fn run_faiss(
    a: &BenchKnnArgs,
    x: &[f32],
    q: &[f32],
    n: usize,
    m: usize,
    d: usize,
    ours: &[i64],
    our_s: f64,
) -> Result<FaissRun> {
    let k = a.k;
    let dir = tempfile::tempdir().context("cannot create a temporary directory")?;
    npy::write_pending(&dir.path().join("x.npy"), x, &[n, d])?.commit()?;
    npy::write_pending(&dir.path().join("q.npy"), q, &[m, d])?.commit()?;
    let script = dir.path().join("knn_faiss.py");
    std::fs::write(&script, FAISS_SCRIPT)?;
    let sp = progress::spinner("faiss IndexFlatL2");
    let out = std::process::Command::new(&a.python)
        .arg(&script)
        .args(["--dir", &dir.path().to_string_lossy()])
        .args([
            "--k",
            &k.to_string(),
            "--threads",
            &a.threads.to_string(),
            "--repeat",
            &a.repeat.to_string(),
        ])
        .env("OMP_NUM_THREADS", a.threads.to_string())
        .output()
        .with_context(|| {
            format!(
                "cannot run `{}` (set --python or DISTAL_PYTHON, or pass --no-faiss)",
                a.python
            )
        })?;
    sp.finish_and_clear();
    if !out.status.success() {
        bail!(
            "the faiss anchor failed (needs numpy and faiss-cpu in `{}`; or pass --no-faiss):\n{}",
            a.python,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    #[derive(serde::Deserialize)]
    struct Report {
        faiss_version: String,
        search_s: Vec<f64>,
    }
    let rep: Report =
        serde_json::from_slice(&out.stdout).context("unreadable output of the faiss anchor")?;
    let fi = npy::read_i64_vector_2d(&dir.path().join("faiss_i.npy"))?;
    let best = rep.search_s.iter().copied().fold(f64::INFINITY, f64::min);
    let (mut lists, mut sets, mut differ_exact) = (0, 0, 0);
    for i in 0..m {
        let a_row = &ours[i * k..(i + 1) * k];
        let b_row = &fi[i * k..(i + 1) * k];
        if a_row == b_row {
            lists += 1;
            sets += 1;
            continue;
        }
        let mut sa = a_row.to_vec();
        let mut sb = b_row.to_vec();
        sa.sort_unstable();
        sb.sort_unstable();
        if sa == sb {
            sets += 1;
        }
        let (exact, _) = brute::knn_f64(x, &q[i * d..(i + 1) * d], d, k, None);
        if exact == a_row {
            differ_exact += 1;
        }
    }
    Ok(FaissRun {
        version: rep.faiss_version,
        search_s: best,
        qps: m as f64 / best,
        speedup: best / our_s,
        identical_lists: lists,
        identical_sets: sets,
        differ_distal_exact: differ_exact,
    })
}

/// Deterministic benchmark data: `(x (n, d), q (m, d))`.
pub fn generate(
    kind: BenchData,
    n: usize,
    m: usize,
    d: usize,
    noise: f32,
    seed: u64,
) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    match kind {
        BenchData::Gaussian => {
            let x = (0..n * d).map(|_| normal(&mut rng)).collect();
            let q = (0..m * d).map(|_| normal(&mut rng)).collect();
            (x, q)
        }
        BenchData::Embedding => {
            let g = EmbeddingGen::new(&mut rng, d, noise);
            let x = g.emit(&mut rng, n, false);
            let q = g.emit(&mut rng, m, true);
            (x, q)
        }
    }
}

const LATENT: usize = 32;
const TASKS: usize = 10;
const EPISODE: usize = 100;

/// The embedding-like data's fixed parts (see [`BenchData::Embedding`]),
/// drawn once; [`emit`](Self::emit) draws episodes from them.
pub struct EmbeddingGen {
    d: usize,
    noise: f32,
    a: Vec<f32>,
    offset: Vec<f32>,
    centers: Vec<Vec<f32>>,
}

impl EmbeddingGen {
    pub fn new(rng: &mut ChaCha8Rng, d: usize, noise: f32) -> Self {
        // Linear map with a decaying spectrum, and a large common offset.
        let scale: Vec<f32> = (0..LATENT).map(|l| 1.0 / ((1 + l) as f32).sqrt()).collect();
        let a: Vec<f32> = (0..d * LATENT)
            .map(|i| normal(rng) * scale[i % LATENT] / (LATENT as f32).sqrt())
            .collect();
        let offset: Vec<f32> = (0..d).map(|_| 3.0 * normal(rng)).collect();
        let centers: Vec<Vec<f32>> = (0..TASKS)
            .map(|_| (0..LATENT).map(|_| 2.0 * normal(rng)).collect())
            .collect();
        Self {
            d,
            noise,
            a,
            offset,
            centers,
        }
    }

    /// `count` frames (episodes of 100); with `drift`, half the episodes
    /// drift out of distribution.
    pub fn emit(&self, rng: &mut ChaCha8Rng, count: usize, drift: bool) -> Vec<f32> {
        let (d, noise, a, offset, centers) =
            (self.d, self.noise, &self.a, &self.offset, &self.centers);
        let mut out = Vec::with_capacity(count * d);
        let mut z = [0f32; LATENT];
        let mut v = [0f32; LATENT];
        let mut dir = [0f32; LATENT];
        let mut ood = false;
        for i in 0..count {
            let t = i % EPISODE;
            if t == 0 {
                let c = &centers[rng.random_range(0..TASKS)];
                for l in 0..LATENT {
                    z[l] = c[l] + normal(rng);
                    v[l] = 0.0;
                    dir[l] = normal(rng);
                }
                ood = drift && rng.random_bool(0.5);
            }
            for l in 0..LATENT {
                v[l] = 0.9 * v[l] + 0.05 * normal(rng);
                z[l] += v[l] + if ood { 0.01 * dir[l] } else { 0.0 };
            }
            for c in 0..d {
                let row = &a[c * LATENT..(c + 1) * LATENT];
                let s: f32 = row.iter().zip(&z).map(|(p, q)| p * q).sum();
                out.push(offset[c] + s + noise * normal(rng));
            }
        }
        out
    }
}

/// A standard normal sample.
fn normal(rng: &mut ChaCha8Rng) -> f32 {
    rng.sample(rand_distr::StandardNormal)
}

#[cfg(not(feature = "ann"))]
mod knn_approx {
    use anyhow::{Result, bail};

    pub fn run(_: &super::BenchKnnApproxArgs) -> Result<()> {
        bail!(
            "`bench knn-approx` needs distal built with the `ann` feature: \
             cargo build --release --features ann (at the workspace root)"
        )
    }
}

#[cfg(feature = "ann")]
mod knn_approx {
    use std::time::Instant;

    use anyhow::{Context, Result, bail};
    use distal_core::knn::ann::{AnnBuilder, AnnOptions};
    use distal_core::knn::approx::{ChunkedExact, StreamedRerank, compare, sample_queries};
    use distal_core::knn::{BuildOptions, Reduce};
    use serde_json::json;

    use super::{BenchKnnApproxArgs, ChunkedFrames, GEN_CHUNK};
    use crate::progress;

    /// Peak resident memory of this process (VmHWM), in bytes.
    fn peak_rss() -> Option<u64> {
        let s = std::fs::read_to_string("/proc/self/status").ok()?;
        let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
        let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kb * 1024)
    }

    pub fn run(a: &BenchKnnApproxArgs) -> Result<()> {
        if a.threads == 0 || a.k == 0 || a.n < a.k || a.queries == 0 || a.ef.is_empty() {
            bail!("--threads, --k, --queries and --ef must be at least 1, and --n at least --k");
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads)
            .build()
            .context("cannot start the thread pool")?;
        pool.install(|| run_in_pool(a))
    }

    fn run_in_pool(a: &BenchKnnApproxArgs) -> Result<()> {
        let (n, d, k) = (a.n, a.dim, a.k);
        let frames = ChunkedFrames::new(d, a.noise, a.seed);
        let opts = AnnOptions {
            connectivity: a.connectivity,
            expansion_add: a.ef_construction,
            expansion_search: a.ef[0],
            reduce_dim: a.reduce_dim,
            seed: a.seed,
            ..AnnOptions::default()
        };
        let build_rows = a.build_only.unwrap_or(n).min(n);
        let pb = progress::bar(build_rows as u64, "ANN build");
        let mut gen_s = 0.0;
        let t0 = Instant::now();
        let first = frames.rows(0, GEN_CHUNK.min(build_rows));
        let mut builder = AnnBuilder::new(d, n, &opts, &first, first.len() / d)?;
        drop(first);
        let mut start = 0;
        while start < build_rows {
            let c = GEN_CHUNK.min(build_rows - start);
            let tg = Instant::now();
            let rows = frames.rows(start, c);
            gen_s += tg.elapsed().as_secs_f64();
            builder.add_chunk(&rows, c)?;
            start += c;
            pb.set_position(start as u64);
            if start % (16 * GEN_CHUNK) == 0 {
                let el = t0.elapsed().as_secs_f64() - gen_s;
                eprintln!(
                    "built {start}/{build_rows} rows, {:.0} rows/s (generation excluded), peak RSS {:.2} GB",
                    start as f64 / el,
                    peak_rss().unwrap_or(0) as f64 / 1e9
                );
            }
        }
        pb.finish_and_clear();
        let build_s = t0.elapsed().as_secs_f64() - gen_s;
        let mut index = builder.finish()?;
        let mem = index.memory_usage();
        let rss = peak_rss();
        let meta = index.meta().clone();
        let mut out = json!({
            "n": n, "dim": d, "index_dim": meta.index_dim, "pca_explained": meta.pca_explained,
            "k": k, "threads": a.threads, "connectivity": a.connectivity,
            "ef_construction": a.ef_construction, "noise": a.noise,
            "built_rows": build_rows, "build_s": build_s, "generate_s": gen_s,
            "build_rows_per_s": build_rows as f64 / build_s,
            "index_memory_bytes": mem, "peak_rss_bytes": rss,
        });
        if build_rows < n {
            out["partial"] = json!(true);
            return finish(a, out);
        }

        let q = frames.queries(a.queries);
        let m = a.queries;
        let pick = sample_queries(m, a.check, a.seed);
        let mut qc = Vec::with_capacity(pick.len() * d);
        for &i in &pick {
            qc.extend_from_slice(&q[i * d..(i + 1) * d]);
        }
        if a.rerank > 0 && a.rerank < k {
            bail!(
                "--rerank {} is below --k {k} (0 skips re-ranking)",
                a.rerank
            );
        }
        let mut runs = Vec::new();
        let mut approx_checked = Vec::new();
        let mut reranks = Vec::new();
        for &ef in &a.ef {
            index.set_expansion_search(ef);
            let t = Instant::now();
            let nn = index.search(&q, m, k, &|_| {})?;
            let s = t.elapsed().as_secs_f64();
            let sub = index.search(&qc, pick.len(), k, &|_| {})?;
            approx_checked.push(sub);
            if a.rerank > 0 {
                let c = a.rerank.min(n);
                let t = Instant::now();
                let cand = index.search(&qc, pick.len(), c, &|_| {})?;
                let cand_s = t.elapsed().as_secs_f64();
                let lists = cand.rows.chunks(c).map(<[i64]>::to_vec).collect();
                let sr = StreamedRerank::new(&qc, d, cand.metric, false, lists)?;
                reranks.push((sr, cand_s));
            }
            runs.push(json!({"ef": ef, "search_s": s, "queries_per_s": m as f64 / s, "n_queries": nn.n_queries()}));
        }
        // The exact reference over regenerated chunks; the re-ranking reads
        // its candidates' rows in the same pass.
        let t = Instant::now();
        let mut exact = ChunkedExact::new(&qc, pick.len(), d, k, &BuildOptions::default())?;
        let pb = progress::bar(n as u64, "exact check");
        let mut start = 0;
        while start < n {
            let c = (2 * GEN_CHUNK).min(n - start);
            let rows = frames.rows(start, c);
            exact.add_chunk(&rows, c)?;
            for (sr, _) in &mut reranks {
                sr.add_chunk(&rows, c)?;
            }
            start += c;
            pb.set_position(start as u64);
        }
        pb.finish_and_clear();
        let exact = exact.finish()?;
        out["exact_check_s"] = json!(t.elapsed().as_secs_f64());
        for (r, sub) in runs.iter_mut().zip(&approx_checked) {
            r["check"] = serde_json::to_value(compare(sub, &exact, Reduce::Mean)?)?;
        }
        for (r, (sr, cand_s)) in runs.iter_mut().zip(reranks) {
            let re = sr.finish(k)?;
            r["rerank"] = json!(a.rerank.min(n));
            r["rerank_candidates_s"] = json!(cand_s);
            r["check_rerank"] = serde_json::to_value(compare(&re, &exact, Reduce::Mean)?)?;
        }
        out["runs"] = json!(runs);
        out["peak_rss_bytes_end"] = json!(peak_rss());
        finish(a, out)
    }

    fn finish(a: &BenchKnnApproxArgs, out: serde_json::Value) -> Result<()> {
        println!("{}", serde_json::to_string_pretty(&out)?);
        if let Some(p) = &a.json {
            crate::npy::create_parent(p)?;
            distal_core::atomic::write(p, serde_json::to_string_pretty(&out)?.as_bytes())?;
        }
        Ok(())
    }
}
