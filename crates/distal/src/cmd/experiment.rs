//! `distal experiment`: the paper's whole protocol on the embedded benchmark.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::{Args, Subcommand};
use distal::experiment::{self, ExperimentConfig, report};

/// Arguments of `distal experiment` (its help text is on the subcommand).
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal experiment                               # the quick preset into runs/quick\n  \
    distal experiment --preset paper --out runs/paper\n  \
    distal experiment --print-config > my.toml      # every knob, to edit\n  \
    distal experiment --config my.toml --out runs/mine\n  \
    distal experiment --out runs/mine --config my.toml --resume   # redo only what changed\n  \
    distal experiment --resume --ablations --rounds 3   # add studies to a finished run\n  \
    distal experiment --sweep-demos 10,20,40            # base success vs the gain\n  \
    distal experiment pretrain --preset quick --out crates/distal/assets/base/quick")]
#[command(args_conflicts_with_subcommands = true)]
pub struct ExperimentArgs {
    /// `pretrain`: make a pretrained base policy artifact instead of
    /// running the protocol.
    #[command(subcommand)]
    pub action: Option<ExperimentAction>,
    /// Preset to start from: quick (minutes), paper (the paper's counts),
    /// tiny (a seconds-long smoke test whose numbers mean nothing)
    /// [default: the `preset` of the --config file, else quick].
    #[arg(long)]
    pub preset: Option<String>,
    /// TOML file overriding any knob of the preset. Its own `preset` key,
    /// if any, is the base (a different --preset is an error).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (default: runs/<preset>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Reuse the finished stages of an earlier run in --out whose settings
    /// and inputs are unchanged.
    #[arg(long)]
    pub resume: bool,
    /// Print the resolved configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Beyond the paper: reward ablations, comma-separated, each a DistAL
    /// arm (no_terminal_penalty, minmax, no_rescale, relative,
    /// reward=<detector>, k=<K>); with no value, the standard set.
    #[arg(long, num_args = 0..=1, default_missing_value = "standard", value_delimiter = ',')]
    pub ablations: Option<Vec<String>>,
    /// Beyond the paper: rounds of advantage conditioning (1 = the paper's).
    #[arg(long)]
    pub rounds: Option<usize>,
    /// Beyond the paper: demonstration counts per task to sweep the base
    /// success rate over, comma-separated (e.g. 10,20,40).
    #[arg(long, value_delimiter = ',')]
    pub sweep_demos: Option<Vec<usize>>,
}

/// What `distal experiment` does besides running the protocol.
#[derive(Subcommand, Debug)]
pub enum ExperimentAction {
    /// Train the base policy of a configuration (stages `demos` and `base`,
    /// always training) and save it as a pretrained-base artifact: the
    /// policy files and a manifest with the settings' key, the
    /// demonstrations' SHA-256, the steps, the wall time, the machine and
    /// the commit. `distal experiment` loads it instead of training when
    /// the artifact sits under the crate's `assets/base/` (or
    /// `$DISTAL_ASSETS/base/`) and matches (`base_artifact = "auto"`), or
    /// when `base_artifact` names its directory. Deterministic for a given
    /// configuration and seed on a given machine class.
    #[command(after_help = "Examples:\n  \
        distal experiment pretrain --preset quick --out crates/distal/assets/base/quick\n  \
        distal experiment pretrain --config my.toml --out bases/mine --resume   # continue an interrupted run")]
    Pretrain(PretrainArgs),
}

/// Arguments of `distal experiment pretrain`.
#[derive(Args, Debug)]
pub struct PretrainArgs {
    /// Preset to start from [default: the `preset` of the --config file,
    /// else quick].
    #[arg(long)]
    pub preset: Option<String>,
    /// TOML file overriding any knob of the preset (as `distal experiment`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The artifact's directory (written complete or not at all; an earlier
    /// one there is replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Where the two stages run [default: <out>.run].
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Reuse finished stages in the run directory.
    #[arg(long)]
    pub resume: bool,
}

fn pretrain(args: &PretrainArgs) -> Result<()> {
    let cfg = ExperimentConfig::load(args.preset.as_deref(), args.config.as_deref())?;
    cfg.validate()?;
    let run_dir = args.run_dir.clone().unwrap_or_else(|| {
        let mut p = args.out.clone().into_os_string();
        p.push(".run");
        PathBuf::from(p)
    });
    let t0 = Instant::now();
    eprintln!(
        "distal experiment pretrain: preset `{}`, the base policy ({} BC steps at batch {}) → {}",
        cfg.preset,
        cfg.bc.train.steps,
        cfg.bc.train.batch_size,
        args.out.display()
    );
    let log = |m: &str| eprintln!("  [{:>6.1} s] {m}", t0.elapsed().as_secs_f64());
    let m = experiment::pretrain(&cfg, &run_dir, &args.out, args.resume, &log)?;
    println!(
        "pretrained base: {} ({} steps on {} frames, loss {:.4} → {:.4}, {:.0} s; key {})",
        args.out.display(),
        m.steps,
        m.frames,
        m.loss[0],
        m.loss[1],
        m.seconds,
        &m.stage_key.0[..12]
    );
    Ok(())
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    if let Some(ExperimentAction::Pretrain(p)) = &args.action {
        return pretrain(p);
    }
    let mut cfg = ExperimentConfig::load(args.preset.as_deref(), args.config.as_deref())?;
    if let Some(a) = &args.ablations {
        cfg.studies.ablations = a.clone();
    }
    if let Some(r) = args.rounds {
        cfg.studies.rounds = r;
    }
    if let Some(d) = &args.sweep_demos {
        cfg.studies.sweep_demos = d.clone();
    }
    cfg.validate()?;
    if args.print_config {
        print!("{}", cfg.to_toml());
        return Ok(());
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(&cfg.preset));
    let t0 = Instant::now();
    eprintln!(
        "distal experiment: preset `{}`, {} task(s), {} perturbation kind(s) → {}",
        cfg.preset,
        cfg.tasks.len(),
        cfg.perturbations.len(),
        out.display()
    );
    let log = |m: &str| eprintln!("  [{:>6.1} s] {m}", t0.elapsed().as_secs_f64());
    let outputs = experiment::run(&cfg, &out, args.resume, &log)?;
    let r = report::build(&outputs);
    report::write(&outputs, &r)?;
    println!("{}", report::terminal_summary(&r));
    println!(
        "report: {} ({:.0} s)",
        out.join("report.md").display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
