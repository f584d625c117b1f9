//! `distal bench`: measured speed against the reference implementations,
//! reported as ratios from one run on the same data and threads.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use distal_core::knn::{BuildOptions, KnnIndex, brute};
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
}

#[derive(Serialize)]
struct KnnRun {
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
    }
}

fn knn(a: &BenchKnnArgs) -> Result<()> {
    if a.threads == 0 || a.repeat == 0 || a.k == 0 {
        bail!("--threads, --repeat and --k must be at least 1");
    }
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
        "| data | N | d | M | k | threads | distal q/s | faiss q/s | ratio | identical top-k | PCA-64 var. | pruned | build s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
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
            "| {} | {} | {} | {} | {} | {} | {:.0} | {fq} | {ratio} | {same} | {} | {}/{} | {:.2} |",
            r.data,
            r.n,
            r.dim,
            r.queries,
            r.k,
            r.threads,
            r.distal_qps,
            r.pca_explained
                .map_or("-".to_string(), |e| format!("{:.0}%", 100.0 * e)),
            r.pruned_queries,
            r.queries,
            r.distal_build_s
        );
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
            const LATENT: usize = 32;
            const TASKS: usize = 10;
            const EPISODE: usize = 100;
            // Linear map with a decaying spectrum, and a large common offset.
            let scale: Vec<f32> = (0..LATENT).map(|l| 1.0 / ((1 + l) as f32).sqrt()).collect();
            let a: Vec<f32> = (0..d * LATENT)
                .map(|i| normal(&mut rng) * scale[i % LATENT] / (LATENT as f32).sqrt())
                .collect();
            let offset: Vec<f32> = (0..d).map(|_| 3.0 * normal(&mut rng)).collect();
            let centers: Vec<Vec<f32>> = (0..TASKS)
                .map(|_| (0..LATENT).map(|_| 2.0 * normal(&mut rng)).collect())
                .collect();
            let emit = |rng: &mut ChaCha8Rng, count: usize, drift: bool| -> Vec<f32> {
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
            };
            let x = emit(&mut rng, n, false);
            let q = emit(&mut rng, m, true);
            (x, q)
        }
    }
}

/// A standard normal sample.
fn normal(rng: &mut ChaCha8Rng) -> f32 {
    rng.sample(rand_distr::StandardNormal)
}
