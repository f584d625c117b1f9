//! `distal reward`: per-frame rewards and normalised returns of a LeRobot
//! deployment dataset, from kNN distances (DistAL) or from success alone
//! (RECAP's binary reward), written as a per-frame parquet table.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use distal_core::returns::{ReturnConfig, ReturnNorm};
use distal_core::reward::{DEFAULT_C_FAIL, DistalRewardConfig};
use distal_data::{Dataset, TableColumn, read_frame_table, write_frame_table};
use serde_json::json;

use crate::npy;
use distal::pipeline::rewards::{DatasetEpisodes, RewardSource, frame_rewards};

/// Rewards and returns for every frame of a deployment dataset.
///
/// DistAL (`--kind distal`, the default) turns each frame's kNN distance to
/// the training embeddings into a dense reward in [-1, 0]: clip to the
/// dataset's [p1, p99], map linearly, rescale to mean -1, then replace the
/// last frame's reward by 0 on success and -c_fail on failure. RECAP
/// (`--kind recap`) uses -1 per step with the same terminal rule. Returns
/// are the undiscounted reverse sums divided by the task's longest episode
/// (or that plus c_fail), clipped to [-1, 0].
///
/// The output table has one row per frame, keyed by `index`,
/// `episode_index`, `frame_index`, with `reward`, `return`,
/// `scaled_reward` (reward / episode scale, for N-step advantages),
/// `return_scale` and, for DistAL, `distance`. A JSON summary goes to
/// stdout. The dataset is only read.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal knn --index-features train.npy --query deploy.npy --out dist.npy\n  \
    distal reward --dataset D_deploy --distances dist.npy --out rewards.parquet\n  \
    distal reward --dataset D_deploy --kind recap --out recap.parquet\n  \
    distal reward --dataset D_deploy --distances scores.parquet --column knn --success-file success.json --out rewards.parquet")]
pub struct RewardArgs {
    /// The LeRobot deployment dataset (v3.0 or v2.1), with success labels.
    #[arg(long, value_name = "DIR")]
    pub dataset: PathBuf,
    /// distal: the shaped distance reward (the paper); recap: -1 per step.
    #[arg(long, default_value = "distal", value_parser = ["distal", "recap"])]
    pub kind: String,
    /// Per-frame distances in dataset frame order: an (N,) float .npy
    /// (`distal knn --out`) or a per-frame parquet table (with --column).
    #[arg(long, value_name = "FILE")]
    pub distances: Option<PathBuf>,
    /// The column of a parquet --distances table.
    #[arg(long, default_value = "distance")]
    pub column: String,
    /// Success per episode, when the dataset has none (JSON or CSV; see
    /// docs/FORMATS.md).
    #[arg(long, value_name = "FILE")]
    pub success_file: Option<PathBuf>,
    /// The failure penalty of the terminal rule.
    #[arg(long, default_value_t = DEFAULT_C_FAIL)]
    pub c_fail: f64,
    /// Lower clipping percentile of the distances.
    #[arg(long, default_value_t = 1.0)]
    pub p_lo: f64,
    /// Upper clipping percentile of the distances.
    #[arg(long, default_value_t = 99.0)]
    pub p_hi: f64,
    /// Keep the [-1, 0] rewards as they are (no rescale to mean -1).
    #[arg(long)]
    pub no_rescale: bool,
    /// Subtract each episode's first-frame distance first (the authors'
    /// relative mode).
    #[arg(long)]
    pub relative: bool,
    /// Return normaliser: the task's longest episode (the paper), or that
    /// plus c_fail (FlashRT).
    #[arg(long, default_value = "max-len", value_parser = ["max-len", "max-len-plus-fail"])]
    pub return_norm: String,
    /// Output: the per-frame parquet table.
    #[arg(long, value_name = "R.parquet")]
    pub out: PathBuf,
}

pub fn run(args: &RewardArgs) -> Result<()> {
    let ds = Dataset::open(&args.dataset)
        .with_context(|| format!("opening the dataset {}", args.dataset.display()))?;
    let eps = DatasetEpisodes::read(&ds, args.success_file.as_deref())?;
    let n = eps.layout.n_frames();
    let source = match args.kind.as_str() {
        "recap" => {
            if args.distances.is_some() {
                bail!(
                    "--distances is not used by --kind recap (the binary reward needs only success)"
                );
            }
            RewardSource::Binary {
                c_fail: args.c_fail,
            }
        }
        _ => {
            let Some(path) = &args.distances else {
                bail!(
                    "--kind distal needs --distances (per-frame kNN distances, e.g. from `distal knn`)"
                );
            };
            let distances = if path.extension().is_some_and(|e| e == "parquet") {
                let t = read_frame_table(path)?;
                t.check_frames(&eps.layout.lengths(), eps.first_index)
                    .with_context(|| {
                        format!("{} against {}", path.display(), args.dataset.display())
                    })?;
                t.f64_column(&args.column)?.to_vec()
            } else {
                npy::read_f64_vector(path, "the per-frame distances")?
            };
            if distances.len() != n {
                bail!(
                    "{}: {} distances, but {} has {n} frames (one distance per frame, in frame order)",
                    path.display(),
                    distances.len(),
                    args.dataset.display()
                );
            }
            RewardSource::Distance {
                distances,
                cfg: DistalRewardConfig {
                    p_lo: args.p_lo,
                    p_hi: args.p_hi,
                    rescale_to_mean: !args.no_rescale,
                    relative: args.relative,
                    c_fail: args.c_fail,
                },
            }
        }
    };
    let returns_cfg = ReturnConfig {
        norm: if args.return_norm == "max-len-plus-fail" {
            ReturnNorm::MaxLenPlusFail
        } else {
            ReturnNorm::MaxLen
        },
        c_fail: args.c_fail,
    };
    let run = frame_rewards(&source, &eps.layout, &eps.success, &eps.tasks, &returns_cfg)?;
    let frame_scale: Vec<f64> = eps
        .layout
        .episode_of_frames()
        .iter()
        .map(|&e| run.returns.episode_scale[e])
        .collect();
    let mut columns = vec![
        ("reward", TableColumn::F64(run.rewards.clone())),
        ("return", TableColumn::F64(run.returns.returns.clone())),
        (
            "scaled_reward",
            TableColumn::F64(run.returns.scaled_rewards.clone()),
        ),
        ("return_scale", TableColumn::F64(frame_scale)),
    ];
    if let RewardSource::Distance { distances, .. } = &source {
        columns.insert(0, ("distance", TableColumn::F64(distances.clone())));
    }
    write_frame_table(&args.out, &eps.layout.lengths(), eps.first_index, &columns)?;
    let n_success = eps.success.iter().filter(|&&s| s).count();
    let summary = json!({
        "out": args.out,
        "kind": args.kind,
        "frames": n,
        "episodes": eps.layout.n_episodes(),
        "successes": n_success,
        "success_source": eps.success_source,
        "c_fail": args.c_fail,
        "return_norm": args.return_norm,
        "mean_reward": run.rewards.iter().sum::<f64>() / n as f64,
        "mean_return": run.returns.returns.iter().sum::<f64>() / n as f64,
        "distal": run.distal.as_ref().map(|d| json!({
            "clip_lo": d.clip_lo, "clip_hi": d.clip_hi, "scale": d.scale,
            "p_lo": args.p_lo, "p_hi": args.p_hi,
            "rescale_to_mean": !args.no_rescale, "relative": args.relative,
        })),
    });
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
