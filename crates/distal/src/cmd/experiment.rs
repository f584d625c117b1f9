//! `distal experiment`: the paper's whole protocol on the embedded benchmark.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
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
    distal experiment --sweep-demos 10,20,40            # base success vs the gain")]
pub struct ExperimentArgs {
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

pub fn run(args: &ExperimentArgs) -> Result<()> {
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
