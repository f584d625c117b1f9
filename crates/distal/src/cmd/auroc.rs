//! `distal auroc`: how well a per-frame score predicts failure.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use distal_core::auroc::{AurocConfig, BalanceConfig, BootstrapConfig, FrameData, auroc_report};

use crate::npy;

/// AUROC of a score as a failure predictor (failure = positive class).
///
/// Equal to sklearn's roc_auc_score (Mann-Whitney, ties count ½), with a
/// seeded bootstrap 95% CI. Without --groups every entry is one item. With
/// --groups (an episode id per frame), frames are aggregated per episode
/// (--aggregate mean|max) for the per-trajectory AUROC, or kept as frames
/// with their episode's label for --level timestep; the bootstrap then
/// resamples whole episodes. Prints JSON:
/// {"auroc": …, "ci95": [lo, hi], "n_pos": …, "n_neg": …}.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal auroc --scores dist.npy --labels failed.npy\n  \
    distal auroc --scores dist.npy --labels failed.npy --groups episode.npy --aggregate mean\n  \
    distal auroc --scores dist.npy --labels failed.npy --groups episode.npy --level timestep\n  \
    distal auroc --scores dist.npy --labels failed.npy --groups episode.npy --balance 25 --strata task.npy")]
pub struct AurocArgs {
    /// (n,) float32/float64 .npy: one score per frame, higher = more likely to fail.
    #[arg(long, value_name = "S.npy")]
    pub scores: PathBuf,
    /// (n,) integer/bool .npy: 1 for failure, 0 for success.
    #[arg(long, value_name = "L.npy")]
    pub labels: PathBuf,
    /// (n,) integer .npy: episode id per frame (contiguous), for per-trajectory AUROC.
    #[arg(long, value_name = "G.npy")]
    pub groups: Option<PathBuf>,
    /// Frame → episode aggregation for the per-trajectory AUROC.
    #[arg(long, default_value = "mean", value_parser = ["mean", "max"])]
    pub aggregate: String,
    /// With --groups: per-trajectory (episodes) or per-timestep (frames) AUROC.
    #[arg(long, default_value = "trajectory", value_parser = ["trajectory", "timestep"], requires = "groups")]
    pub level: String,
    /// Balanced sampling: this many failure and success episodes per stratum (the paper: 25).
    #[arg(long, value_name = "N", requires = "groups")]
    pub balance: Option<usize>,
    /// (n,) integer .npy: stratum per frame (e.g. task) for --balance.
    #[arg(long, value_name = "T.npy", requires = "balance")]
    pub strata: Option<PathBuf>,
    /// Bootstrap resamples for the CI (1 to 100000).
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: usize,
    /// Seed of the sampling and the bootstrap.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
}

pub fn run(args: &AurocArgs) -> Result<()> {
    let scores = npy::read_f64_vector(&args.scores, "the scores")?;
    let labels = npy::read_binary_labels(&args.labels, "the labels")?;
    if labels.len() != scores.len() {
        bail!(
            "{} holds {} labels but {} holds {} scores",
            args.labels.display(),
            labels.len(),
            args.scores.display(),
            scores.len()
        );
    }
    let read_ids = |path: &Option<PathBuf>, what: &str| -> Result<Option<Vec<i64>>> {
        let Some(p) = path else { return Ok(None) };
        let v = npy::read_i64_vector(p, what)?;
        if v.len() != scores.len() {
            bail!(
                "{} holds {} {what} for {} scores",
                p.display(),
                v.len(),
                scores.len()
            );
        }
        Ok(Some(v))
    };
    let episodes = read_ids(&args.groups, "episode ids")?;
    let strata = read_ids(&args.strata, "strata")?;
    if !(1..=BootstrapConfig::MAX_RESAMPLES).contains(&args.bootstrap) {
        bail!(
            "--bootstrap {} is out of range: it must be in 1..={}",
            args.bootstrap,
            BootstrapConfig::MAX_RESAMPLES
        );
    }
    let config = AurocConfig {
        level: args.level.parse()?,
        aggregate: args.aggregate.parse()?,
        bootstrap: BootstrapConfig {
            n_resamples: args.bootstrap,
        },
        balance: args.balance.map(|per_class| BalanceConfig {
            per_class,
            ..BalanceConfig::default()
        }),
        seed: args.seed,
    };
    let data = FrameData::new(&scores, &labels)
        .with_episodes(episodes.as_deref())
        .with_groups(strata.as_deref());
    let report = auroc_report(&data, &config)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
