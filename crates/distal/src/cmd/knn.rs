//! `distal knn`: the DistAL distance score of query embeddings against an
//! index of training embeddings, from and to `.npy` files.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use distal_core::knn::{BuildOptions, KnnIndex, Metric, Neighbors, Pruning, Reduce};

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
    distal knn --index train.index --query deploy.npy --out dist.npy\n\n\
Approximate mode (10^6+ training frames; needs a build with `--features ann`):\n  \
    distal knn --approx --index-features shard0.npy --index-features shard1.npy --save-index train.ann --query deploy.npy --out dist.npy\n  \
    distal knn --approx --reduce-dim 128 --index-features train.npy --query deploy.npy --out dist.npy --check 1000\n  \
    distal knn --approx --index train.ann --query deploy.npy --out dist.npy --ef 128\n  \
    distal knn --approx --index train.ann --rerank-from shard0.npy --rerank-from shard1.npy --query deploy.npy --out dist.npy")]
pub struct KnnArgs {
    /// (N, d) float32 .npy, or the .safetensors of `distal embed`, of the
    /// indexed (training) embeddings. With --approx, repeat it for shards
    /// (indexed in order; rows are numbered across them).
    #[arg(
        long,
        value_name = "T.npy",
        required_unless_present = "index",
        conflicts_with = "index"
    )]
    pub index_features: Vec<PathBuf>,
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
    /// Approximate search (HNSW over f16 vectors, through USearch) for
    /// 10^6+ training frames: --index-features shards are streamed into the
    /// index, and --index opens a saved approximate index memory-mapped.
    /// Neighbours are approximate (distances exact when re-ranked, see
    /// --rerank): after building, the command checks --check sampled
    /// queries against the exact search and reports recall@k and the
    /// score's relative error (JSON on stdout). Needs distal built with
    /// `cargo build --release --features ann`.
    #[arg(long)]
    pub approx: bool,
    /// With --approx: index the top-R principal components (fitted on the
    /// first 65536 rows) instead of all d dimensions: less memory and time,
    /// lower recall (reported by the check). Re-ranking (--rerank, on by
    /// default) keeps the distances exact; without it they shrink by the
    /// dropped residual.
    #[arg(long, value_name = "R", requires = "approx")]
    pub reduce_dim: Option<usize>,
    /// With --approx: HNSW search candidate list (ef; larger = closer to exact, slower).
    #[arg(long, default_value_t = 64, requires = "approx")]
    pub ef: usize,
    /// With --approx: HNSW build candidate list (ef_construction).
    #[arg(long, default_value_t = 128, requires = "approx")]
    pub ef_construction: usize,
    /// With --approx: HNSW out-degree (M).
    #[arg(long, default_value_t = 16, requires = "approx")]
    pub connectivity: usize,
    /// With --approx: queries (sampled, seeded by --seed) to check against
    /// the exact search after building; 0 skips the check (it re-reads the
    /// index features once).
    #[arg(long, default_value_t = 1000, requires = "approx")]
    pub check: usize,
    /// With --approx: candidates per query that are re-ranked by their exact
    /// distance, computed from the index features (memory-mapped, only the
    /// candidates' rows are read); the k nearest are kept. Distances are
    /// then exact, and the score errs only where a true neighbour is not a
    /// candidate (and then upwards). Default 4·k. 0 turns it off: distances
    /// are then those of the stored f16 (and --reduce-dim projected)
    /// vectors, which underestimate the score by the dropped residual. A
    /// saved --index re-ranks only with --rerank-from.
    #[arg(long, value_name = "C", requires = "approx")]
    pub rerank: Option<usize>,
    /// With --approx --index: the shards the index was built from, in the
    /// same order (repeat it), to re-rank against. They are checked against
    /// the index's stored vectors first.
    #[arg(long, value_name = "T.npy", requires = "index")]
    pub rerank_from: Vec<PathBuf>,
}

pub fn run(args: &KnnArgs) -> Result<()> {
    if args.approx {
        return approx::run(args);
    }
    if !args.rerank_from.is_empty() {
        bail!("--rerank-from applies to --approx only (the exact index needs no re-ranking)");
    }
    if args.index_features.len() > 1 {
        bail!("several --index-features shards need --approx (the exact index reads one file)");
    }
    let metric: Metric = args.metric.parse()?;
    let reduce: Reduce = args.reduce.parse()?;
    if args.k == 0 {
        bail!("--k must be at least 1");
    }
    // A bad DISTAL_KNN_KERNEL is an error before any work.
    let kernel = distal_core::knn::kernel_info()?;
    tracing::info!("{kernel}");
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

    let index = match (&args.index, args.index_features.first()) {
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
        (None, Some(path)) if args.index_features.len() == 1 => {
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
        (None, _) => bail!("give --index-features T.npy or --index FILE"),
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

    write_outputs(args, &nn, reduce, |p| Ok(index.save(p)?))?;
    tracing::info!(
        queries = m,
        indexed = index.len(),
        pruned = nn.stats.pruned_queries,
        full = nn.stats.full_queries,
        pca_explained = ?index.meta().pca_explained,
        kernel = %kernel.selected,
        "kNN scores written to {}",
        args.out.display()
    );
    Ok(())
}

#[cfg(not(feature = "ann"))]
mod approx {
    use super::KnnArgs;
    use anyhow::{Result, bail};

    pub fn run(_: &KnnArgs) -> Result<()> {
        bail!(
            "--approx needs distal built with the `ann` feature: \
             cargo build --release --features ann (at the workspace root)"
        )
    }
}

/// Writes the scores (`--out`) and, when asked, the neighbours' rows
/// (`--out-indices`) and the index (`--save-index`, through `save`), for
/// the exact and the approximate search alike: every output goes to a
/// temporary file first, and all are renamed at the end.
fn write_outputs(
    args: &KnnArgs,
    nn: &Neighbors,
    reduce: Reduce,
    save: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    let m = nn.n_queries();
    let scores: Vec<f32> = nn.score(reduce).into_iter().map(|s| s as f32).collect();
    let mut pending = vec![npy::write_pending(&args.out, &scores, &[m])?];
    if let Some(p) = &args.out_indices {
        pending.push(npy::write_pending(p, &nn.rows, &[m, args.k])?);
    }
    if let Some(p) = &args.save_index {
        npy::create_parent(p)?;
        save(p)?;
    }
    for p in pending {
        p.commit()?;
    }
    Ok(())
}

#[cfg(feature = "ann")]
mod approx {
    //! `distal knn --approx`: build (streamed from shards) or open an HNSW
    //! index, search it, and check it against the exact search.

    use std::path::PathBuf;

    use anyhow::{Context, Result, bail};
    use distal_core::knn::ann::{AnnBuilder, AnnIndex, AnnOptions};
    use distal_core::knn::approx::{ChunkedExact, compare, sample_queries};
    use distal_core::knn::{BuildOptions, Metric, Reduce};

    use super::KnnArgs;
    use crate::npy::MappedRows;
    use crate::{npy, progress};

    /// Rows of the re-ranking source compared with the index's stored
    /// vectors before re-ranking.
    const SOURCE_PROBES: usize = 16;

    /// Rows per chunk added to the HNSW index (and the PCA fit sample).
    const BUILD_CHUNK: usize = 65_536;
    /// Rows per exact index of the check's reference search.
    const CHECK_CHUNK: usize = 131_072;

    pub fn run(args: &KnnArgs) -> Result<()> {
        let metric: Metric = args.metric.parse()?;
        let reduce: Reduce = args.reduce.parse()?;
        if args.k == 0 {
            bail!("--k must be at least 1");
        }
        if args.query_groups.is_some() || args.index_groups.is_some() {
            bail!(
                "--query-groups/--index-groups (episode exclusion) are not supported with --approx"
            );
        }
        if args.max_frames.is_some() {
            bail!(
                "--max-frames is not supported with --approx (the approximate index keeps every row)"
            );
        }
        if args.no_pruning {
            bail!("--no-pruning applies to the exact index only, not with --approx");
        }
        let query = npy::read_embeddings(&args.query, "the query embeddings")?;
        let (m, qd) = (query.shape[0], query.shape[1]);

        let mut index = match &args.index {
            Some(path) => {
                let index = AnnIndex::load(path, !args.no_verify)?;
                let meta = index.meta();
                if meta.metric != metric || (args.normalize && !meta.normalized) {
                    bail!(
                        "{}: the approximate index was built with metric {:?}{}; rebuild it to use --metric {}{}",
                        path.display(),
                        meta.metric,
                        if meta.normalized {
                            " on normalised features"
                        } else {
                            ""
                        },
                        args.metric,
                        if args.normalize { " --normalize" } else { "" }
                    );
                }
                if meta.dim != qd {
                    bail!(
                        "dimension mismatch: {} has dimension {}, {} has {qd}",
                        path.display(),
                        meta.dim,
                        args.query.display()
                    );
                }
                index
            }
            None => build(args, metric, qd)?,
        };
        index.set_expansion_search(args.ef);
        if args.k > index.len() {
            bail!("--k {} exceeds the {} indexed rows", args.k, index.len());
        }
        let candidates = args.rerank.unwrap_or(4 * args.k);
        if candidates > 0 && candidates < args.k {
            bail!(
                "--rerank {candidates} is below --k {}: re-ranking needs at least k candidates (0 turns it off)",
                args.k
            );
        }
        let source_paths: &[PathBuf] = if args.index.is_some() {
            &args.rerank_from
        } else {
            &args.index_features
        };
        if args.rerank.is_some_and(|c| c > 0) && source_paths.is_empty() {
            bail!(
                "--rerank with a saved --index needs the shards it was built from: add --rerank-from (once per shard, in order)"
            );
        }
        let source = if candidates == 0 || source_paths.is_empty() {
            if candidates > 0 {
                tracing::info!(
                    "no --rerank-from: distances are those of the index's stored vectors, not re-ranked"
                );
            }
            None
        } else {
            let src = MappedRows::open(source_paths, "the re-ranking features")?;
            let names = || {
                source_paths
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            index
                .check_source(&src, SOURCE_PROBES)
                .with_context(|| format!("re-ranking against {}", names()))?;
            Some(src)
        };

        let pb = progress::bar(m as u64, "ANN queries");
        let t = std::time::Instant::now();
        let at = |done: usize| pb.set_position(done as u64);
        let nn = match &source {
            Some(src) => index.search_reranked(&query.data, m, args.k, candidates, src, &at),
            None => index.search(&query.data, m, args.k, &at),
        }
        .with_context(|| format!("scoring {}", args.query.display()))?;
        let search_s = t.elapsed().as_secs_f64();
        pb.finish_and_clear();

        let check = if args.check > 0 && args.index.is_none() {
            Some(check(args, metric, reduce, &query.data, m, qd, &nn)?)
        } else {
            None
        };

        super::write_outputs(args, &nn, reduce, |p| Ok(index.save(p)?))?;
        let report = serde_json::json!({
            "approx": true,
            "indexed": index.len(),
            "dim": index.meta().dim,
            "index_dim": index.meta().index_dim,
            "pca_explained": index.meta().pca_explained,
            "ef": index.meta().expansion_search,
            "rerank": source.as_ref().map(|_| candidates),
            "queries": m,
            "search_s": search_s,
            "queries_per_s": m as f64 / search_s.max(1e-9),
            "check": check,
        });
        println!("{report}");
        tracing::info!(
            queries = m,
            indexed = index.len(),
            "approximate kNN scores written to {}",
            args.out.display()
        );
        Ok(())
    }

    fn shards(args: &KnnArgs, qd: usize) -> Result<Vec<npy::F32Shard>> {
        let mut out = Vec::new();
        for p in &args.index_features {
            let s = npy::F32Shard::open(p, "the index embeddings")?;
            if s.cols != qd {
                bail!(
                    "dimension mismatch: {} has dimension {}, {} has {qd}",
                    p.display(),
                    s.cols,
                    args.query.display()
                );
            }
            out.push(s);
        }
        Ok(out)
    }

    fn build(args: &KnnArgs, metric: Metric, d: usize) -> Result<AnnIndex> {
        let opts = AnnOptions {
            metric,
            normalize: args.normalize,
            connectivity: args.connectivity,
            expansion_add: args.ef_construction,
            expansion_search: args.ef,
            reduce_dim: args.reduce_dim,
            seed: args.seed,
        };
        // Every shard's header is checked before any work.
        let shards = shards(args, d)?;
        let total: usize = shards.iter().map(|s| s.rows).sum();
        let pb = progress::bar(total as u64, "ANN build");
        let mut builder: Option<AnnBuilder> = None;
        let mut offset = 0usize;
        for (shard, path) in shards.into_iter().zip(&args.index_features) {
            let rows = shard.rows;
            shard
                .for_each_chunk(BUILD_CHUNK, |chunk, n, _| {
                    let b = match &mut builder {
                        Some(b) => b,
                        None => builder.insert(AnnBuilder::new(d, total, &opts, chunk, n)?),
                    };
                    b.add_chunk(chunk, n)?;
                    pb.set_position(b.len() as u64);
                    Ok(())
                })
                .with_context(|| {
                    format!("building the approximate index from {}", path.display())
                })?;
            offset += rows;
        }
        pb.finish_and_clear();
        debug_assert_eq!(offset, total);
        let b = builder.expect("shards are non-empty");
        Ok(b.finish()?)
    }

    fn check(
        args: &KnnArgs,
        metric: Metric,
        reduce: Reduce,
        queries: &[f32],
        m: usize,
        d: usize,
        nn: &distal_core::knn::Neighbors,
    ) -> Result<distal_core::knn::approx::ApproxCheck> {
        let pick = sample_queries(m, args.check, args.seed);
        let k = args.k;
        let mut q = Vec::with_capacity(pick.len() * d);
        let mut approx = nn.clone();
        approx.rows.clear();
        approx.sq_dists.clear();
        for &i in &pick {
            q.extend_from_slice(&queries[i * d..(i + 1) * d]);
            approx.rows.extend_from_slice(&nn.rows[i * k..(i + 1) * k]);
            approx
                .sq_dists
                .extend_from_slice(&nn.sq_dists[i * k..(i + 1) * k]);
        }
        let opts = BuildOptions {
            metric,
            normalize: args.normalize,
            ..BuildOptions::default()
        };
        let mut exact = ChunkedExact::new(&q, pick.len(), d, k, &opts)?;
        let shards = shards(args, d)?;
        let total: usize = shards.iter().map(|s| s.rows).sum();
        let pb = progress::bar(total as u64, "exact check");
        let paths: Vec<&PathBuf> = args.index_features.iter().collect();
        for (shard, path) in shards.into_iter().zip(paths) {
            shard
                .for_each_chunk(CHECK_CHUNK, |chunk, n, _| {
                    exact.add_chunk(chunk, n)?;
                    pb.set_position(exact.rows_seen() as u64);
                    Ok(())
                })
                .with_context(|| format!("exact check over {}", path.display()))?;
        }
        pb.finish_and_clear();
        let exact = exact.finish()?;
        Ok(compare(&approx, &exact, reduce)?)
    }
}
