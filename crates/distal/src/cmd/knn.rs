//! `distal knn`: the DistAL distance score of query embeddings against an
//! index of training embeddings, from and to `.npy` files.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use distal_core::knn::{BuildOptions, KnnIndex, Metric, Pruning, Reduce};

use crate::{npy, progress};

/// Score queries by their k-nearest-neighbour distance to an index.
///
/// Reads T (N, d) and Q (M, d) float32 .npy files and writes D (M,) float32:
/// the mean L2 distance of each query to its k nearest rows of T (the
/// paper's eq. 1), or the k-th distance with `--reduce kth`. Neighbours are
/// exact (verified against float64 brute force); distances are exact float64
/// values rounded to float32.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal knn --index-features train.npy --query deploy.npy --out dist.npy\n  \
    distal knn --index-features train.npy --query deploy.npy --k 10 --metric cosine --out dist.npy --out-indices nn.npy\n  \
    distal knn --index-features train.npy --max-frames 50000 --save-index train.index --query deploy.npy --out dist.npy\n  \
    distal knn --index train.index --query deploy.npy --out dist.npy")]
pub struct KnnArgs {
    /// (N, d) float32 .npy, or the .safetensors of `distal embed`, of the
    /// indexed (training) embeddings.
    #[arg(
        long,
        value_name = "T.npy",
        required_unless_present = "index",
        conflicts_with = "index"
    )]
    pub index_features: Option<PathBuf>,
    /// A saved index (from --save-index) to use instead of --index-features.
    /// Its stored tensors are checked against the checksum in its metadata.
    #[arg(long, value_name = "FILE")]
    pub index: Option<PathBuf>,
    /// Skip the checksum pass over a saved --index (one read of the data; for
    /// a trusted, large index). Shape and finiteness checks still run.
    #[arg(long, requires = "index")]
    pub no_verify: bool,
    /// (M, d) float32 .npy, or the .safetensors of `distal embed`, of the
    /// query (deployment) embeddings.
    #[arg(long, value_name = "Q.npy")]
    pub query: PathBuf,
    /// Number of neighbours.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Distance: l2 (the paper) or cosine (1 − cos).
    #[arg(long, default_value = "l2", value_parser = ["l2", "cosine"])]
    pub metric: String,
    /// Score: mean of the k distances (the paper) or the k-th (Sun et al. 2022).
    #[arg(long, default_value = "mean", value_parser = ["mean", "kth"])]
    pub reduce: String,
    /// L2-normalise features first (Sun et al. 2022 use this with --reduce kth).
    #[arg(long)]
    pub normalize: bool,
    /// Index at most this many rows, a seeded uniform subsample (the paper's code: 50000).
    #[arg(long, value_name = "N")]
    pub max_frames: Option<usize>,
    /// Seed of the subsample.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// (N,) integer .npy: episode id of each index row (enables exclusion).
    #[arg(long, value_name = "G.npy", requires = "query_groups")]
    pub index_groups: Option<PathBuf>,
    /// (M,) integer .npy: episode id of each query; index rows of the same
    /// episode are never neighbours (use when scoring the indexed set itself).
    #[arg(long, value_name = "G.npy")]
    pub query_groups: Option<PathBuf>,
    /// Save the built index (safetensors) for later --index runs.
    #[arg(long, value_name = "FILE", conflicts_with = "index")]
    pub save_index: Option<PathBuf>,
    /// Output: (M,) float32 .npy of scores.
    #[arg(long, value_name = "D.npy")]
    pub out: PathBuf,
    /// Output: (M, k) int64 .npy of neighbour rows of T, nearest first.
    #[arg(long, value_name = "I.npy")]
    pub out_indices: Option<PathBuf>,
    /// Disable the PCA pruning bound (speed only; results are identical).
    #[arg(long)]
    pub no_pruning: bool,
}

pub fn run(args: &KnnArgs) -> Result<()> {
    let metric: Metric = args.metric.parse()?;
    let reduce: Reduce = args.reduce.parse()?;
    if args.k == 0 {
        bail!("--k must be at least 1");
    }
    let query = npy::read_embeddings(&args.query, "the query embeddings")?;
    let (m, qd) = (query.shape[0], query.shape[1]);
    let query_groups = match &args.query_groups {
        Some(p) => {
            let g = npy::read_i64_vector(p, "the query groups")?;
            if g.len() != m {
                bail!(
                    "{}: {} query groups for {m} queries in {}",
                    p.display(),
                    g.len(),
                    args.query.display()
                );
            }
            Some(g)
        }
        None => None,
    };

    let index = match (&args.index, &args.index_features) {
        (Some(path), _) => {
            let index = if args.no_verify {
                KnnIndex::load_unverified(path)?
            } else {
                KnnIndex::load(path)?
            };
            if index.meta().metric != metric || (args.normalize && !index.meta().normalized) {
                bail!(
                    "{}: the index was built with metric {:?}{}; rebuild it to use --metric {}{}",
                    path.display(),
                    index.meta().metric,
                    if index.meta().normalized {
                        " on normalised features"
                    } else {
                        ""
                    },
                    args.metric,
                    if args.normalize { " --normalize" } else { "" }
                );
            }
            index
        }
        (None, Some(path)) => {
            let t = npy::read_embeddings(path, "the index embeddings")?;
            let (n, d) = (t.shape[0], t.shape[1]);
            if d != qd {
                bail!(
                    "dimension mismatch: {} has dimension {d}, {} has {qd}",
                    path.display(),
                    args.query.display()
                );
            }
            let groups = match &args.index_groups {
                Some(p) => {
                    let g = npy::read_i64_vector(p, "the index groups")?;
                    if g.len() != n {
                        bail!(
                            "{}: {} index groups for {n} rows in {}",
                            p.display(),
                            g.len(),
                            path.display()
                        );
                    }
                    Some(g)
                }
                None => None,
            };
            if let Some(cap) = args.max_frames
                && cap == 0
            {
                bail!("--max-frames must be at least 1");
            }
            let opts = BuildOptions {
                metric,
                normalize: args.normalize,
                max_frames: args.max_frames,
                seed: args.seed,
                pruning: if args.no_pruning {
                    Pruning::Off
                } else {
                    Pruning::Auto
                },
            };
            let sp = progress::spinner("building index");
            let index = KnnIndex::build(&t.data, n, d, groups.as_deref(), &opts)
                .with_context(|| format!("building the index from {}", path.display()))?;
            sp.finish_and_clear();
            index
        }
        (None, None) => bail!("give --index-features T.npy or --index FILE"),
    };
    if index.dim() != qd {
        bail!(
            "dimension mismatch: the index has dimension {}, {} has {qd}",
            index.dim(),
            args.query.display()
        );
    }
    if args.k > index.len() {
        bail!("--k {} exceeds the {} indexed rows", args.k, index.len());
    }

    let pb = progress::bar(m as u64, "kNN queries");
    let nn = index
        .search_with_progress(&query.data, m, args.k, query_groups.as_deref(), &|done| {
            pb.set_position(done as u64)
        })
        .with_context(|| format!("scoring {}", args.query.display()))?;
    pb.finish_and_clear();

    let scores: Vec<f32> = nn.score(reduce).into_iter().map(|s| s as f32).collect();
    // Every output goes to a temporary file first; all are renamed at the end.
    let mut pending = vec![npy::write_pending(&args.out, &scores, &[m])?];
    if let Some(p) = &args.out_indices {
        pending.push(npy::write_pending(p, &nn.rows, &[m, args.k])?);
    }
    if let Some(p) = &args.save_index {
        npy::create_parent(p)?;
        index.save(p)?;
    }
    for p in pending {
        p.commit()?;
    }
    tracing::info!(
        queries = m,
        indexed = index.len(),
        pruned = nn.stats.pruned_queries,
        full = nn.stats.full_queries,
        pca_explained = ?index.meta().pca_explained,
        "kNN scores written to {}",
        args.out.display()
    );
    Ok(())
}
