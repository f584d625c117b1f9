//! `distal advantage`: advantages and the per-task "Advantage:
//! positive/negative" labels of a deployment dataset, from its returns
//! (`distal reward`) and a value net's predictions (`distal value
//! predict`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use distal_core::advantage::{AdvantageKind, DEFAULT_PERCENTILE};
use distal_core::returns::Returns;
use distal_data::{
    ColumnNaming, Dataset, TableColumn, check_copy_with_columns, read_frame_table,
    write_copy_with_columns, write_frame_table,
};
use serde_json::json;

use distal::pipeline::rewards::{DatasetEpisodes, advantage_labels};

/// Label every frame "Advantage: positive" or "negative".
///
/// Monte-Carlo (the paper): A_t = G_t − V(o_t). N-step (`--n-step N`,
/// FlashRT and Evo-RL use 50): A_t = Σ_{k<N} r̃_{t+k} + V(o_{t+N}) − V(o_t),
/// falling back to Monte-Carlo within N frames of the episode's end. Each
/// task's threshold is its advantages' `--percentile`-th percentile (70 →
/// 30% positive), and a frame is positive when its advantage exceeds it.
///
/// The output table has `advantage`, `advantage_shifted` (advantage minus
/// its task's threshold) and `label` (bool) per frame. `--write-dataset`
/// also writes a copy of the dataset with those columns as features, for
/// LeRobot training scripts. A JSON summary (thresholds and positive
/// fractions per task) goes to stdout.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal advantage --dataset D_deploy --rewards rewards.parquet --values values.parquet --out labels.parquet\n  \
    distal advantage --dataset D_deploy --rewards rewards.parquet --values values.parquet --n-step 50 --out labels.parquet\n  \
    distal advantage --dataset D_deploy --rewards rewards.parquet --values values.parquet --out labels.parquet \\\n    \
      --write-dataset D_labeled --naming evo-rl --tag distal")]
pub struct AdvantageArgs {
    /// The LeRobot deployment dataset the tables were made for.
    #[arg(long, value_name = "DIR")]
    pub dataset: PathBuf,
    /// The rewards table from `distal reward` (columns `return`,
    /// `scaled_reward`, `return_scale`).
    #[arg(long, value_name = "R.parquet")]
    pub rewards: PathBuf,
    /// A per-frame table of value predictions.
    #[arg(long, value_name = "V.parquet")]
    pub values: PathBuf,
    /// The column of --values holding V(o_t).
    #[arg(long, default_value = "value")]
    pub value_column: String,
    /// N-step advantages with this N instead of Monte-Carlo.
    #[arg(long, value_name = "N")]
    pub n_step: Option<usize>,
    /// Per-task threshold percentile (70 → 30% positive).
    #[arg(long, default_value_t = DEFAULT_PERCENTILE)]
    pub percentile: f64,
    /// Output: the per-frame label table.
    #[arg(long, value_name = "L.parquet")]
    pub out: PathBuf,
    /// Also write a copy of the dataset with the columns added as features.
    #[arg(long, value_name = "DIR")]
    pub write_dataset: Option<PathBuf>,
    /// Feature names in the copy: plain (`advantage`, `label`, …) or
    /// Evo-RL's `complementary_info.<name>_<tag>`.
    #[arg(long, default_value = "evo-rl", value_parser = ["plain", "evo-rl"])]
    pub naming: String,
    /// The tag of Evo-RL naming.
    #[arg(long, default_value = "distal")]
    pub tag: String,
}

/// Whether `path` is `dir` or lies under it (compared after resolving the
/// parts that exist, so `./d/x` and `d/x` agree).
fn inside(path: &Path, dir: &Path) -> bool {
    let resolve = |p: &Path| -> PathBuf {
        // The longest existing ancestor, canonicalised, with the rest appended.
        let mut rest = Vec::new();
        let mut cur = p;
        loop {
            if let Ok(c) = cur.canonicalize() {
                let mut out = c;
                for part in rest.iter().rev() {
                    out.push(part);
                }
                return out;
            }
            match (cur.file_name(), cur.parent()) {
                (Some(name), Some(parent)) => {
                    rest.push(name.to_os_string());
                    cur = if parent.as_os_str().is_empty() {
                        Path::new(".")
                    } else {
                        parent
                    };
                }
                _ => return p.to_path_buf(),
            }
        }
    };
    resolve(path).starts_with(resolve(dir))
}

pub fn run(args: &AdvantageArgs) -> Result<()> {
    if args.n_step == Some(0) {
        bail!("--n-step must be at least 1");
    }
    let ds = Dataset::open(&args.dataset)
        .with_context(|| format!("opening the dataset {}", args.dataset.display()))?;
    // Success labels are not needed here; the layout and tasks are.
    let eps = DatasetEpisodes::read_layout(&ds)?;
    let lengths = eps.layout.lengths();
    let against = |p: &PathBuf| format!("{} against {}", p.display(), args.dataset.display());
    let rewards = read_frame_table(&args.rewards)?;
    rewards
        .check_frames(&lengths, eps.first_index)
        .with_context(|| against(&args.rewards))?;
    let values = read_frame_table(&args.values)?;
    values
        .check_frames(&lengths, eps.first_index)
        .with_context(|| against(&args.values))?;
    let returns = Returns {
        returns: rewards.f64_column("return")?.to_vec(),
        scaled_rewards: rewards.f64_column("scaled_reward")?.to_vec(),
        episode_scale: eps
            .layout
            .ranges()
            .map(|r| rewards.f64_column("return_scale").map(|s| s[r.start]))
            .collect::<distal_data::Result<Vec<f64>>>()?,
    };
    let v = values.f64_column(&args.value_column)?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!(
            "{}: column `{}` is not finite at row {i} ({})",
            args.values.display(),
            args.value_column,
            v[i]
        );
    }
    let kind = match args.n_step {
        Some(n) => AdvantageKind::NStep(n),
        None => AdvantageKind::MonteCarlo,
    };
    let (adv, labels) =
        advantage_labels(&returns, v, &eps.layout, &eps.tasks, kind, args.percentile)?;
    let columns = [
        ("advantage", TableColumn::F64(adv)),
        (
            "advantage_shifted",
            TableColumn::F64(labels.shifted.clone()),
        ),
        ("label", TableColumn::Bool(labels.labels.clone())),
    ];
    // Every output is validated before any is written; the copy (renamed
    // into place whole) goes first, and is removed again if the table then
    // cannot be written, so a failure leaves neither output behind.
    let copy = match &args.write_dataset {
        Some(dst) => {
            let naming = if args.naming == "plain" {
                ColumnNaming::Plain
            } else {
                ColumnNaming::EvoRl {
                    tag: args.tag.clone(),
                }
            };
            check_copy_with_columns(&ds, dst, &columns, &naming)
                .with_context(|| format!("--write-dataset {}", dst.display()))?;
            if inside(&args.out, dst) {
                bail!(
                    "--out {} is inside --write-dataset {}: write the table elsewhere",
                    args.out.display(),
                    dst.display()
                );
            }
            Some((dst, naming))
        }
        None => None,
    };
    if let Some((dst, naming)) = &copy {
        let existed = dst.is_dir();
        write_copy_with_columns(&ds, dst, &columns, naming)
            .with_context(|| format!("writing the labelled copy {}", dst.display()))?;
        if let Err(e) = write_frame_table(&args.out, &lengths, eps.first_index, &columns) {
            let _ = std::fs::remove_dir_all(dst);
            if existed {
                let _ = std::fs::create_dir(dst);
            }
            return Err(e.into());
        }
    } else {
        write_frame_table(&args.out, &lengths, eps.first_index, &columns)?;
    }
    let tasks: Vec<_> = labels
        .summary
        .tasks
        .iter()
        .map(|t| {
            json!({
                "task": eps.task_names.get(t.task),
                "frames": t.n_frames,
                "threshold": t.threshold,
                "positive": t.n_positive,
                "positive_fraction": t.positive_fraction,
            })
        })
        .collect();
    let summary = json!({
        "out": args.out,
        "dataset_copy": args.write_dataset,
        "estimator": match kind { AdvantageKind::MonteCarlo => "monte-carlo".to_string(), AdvantageKind::NStep(n) => format!("{n}-step") },
        "percentile": args.percentile,
        "frames": labels.summary.n_frames,
        "positive": labels.summary.n_positive,
        "positive_fraction": labels.summary.positive_fraction,
        "tasks": tasks,
    });
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
