//! The `distal` command line.

mod cmd;
mod npy;

use distal::progress;

use clap::{Parser, Subcommand};

/// DistAL: make robot VLA policies better from their own deployment data.
///
/// distal scores deployment frames by their kNN distance to the base policy's
/// training embeddings, turns the distance into a dense reward, fits a
/// distributional value function, labels advantages and fine-tunes an
/// advantage-conditioned flow policy (O'Mahoney & Havoutis, DistAL).
#[derive(Parser, Debug)]
#[command(name = "distal", version, propagate_version = true)]
struct Cli {
    /// Log level (error, warn, info, debug, trace), also via RUST_LOG.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
    /// Worker threads (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the paper's whole protocol on the embedded benchmark.
    Experiment(cmd::experiment::ExperimentArgs),
    /// kNN distance scores of query embeddings against an index (.npy in, .npy out).
    Knn(cmd::knn::KnnArgs),
    /// AUROC of per-frame scores as failure predictors (JSON out).
    Auroc(cmd::auroc::AurocArgs),
    /// The embedded tabletop benchmark: list, render, bench.
    #[command(subcommand)]
    Sim(cmd::sim::SimCommand),
    /// Benchmarks against the reference implementations.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&cli.log));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    if let Some(t) = cli.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
    {
        eprintln!("error: cannot start {t} threads: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let result = match &cli.command {
        Command::Experiment(a) => cmd::experiment::run(a),
        Command::Knn(a) => cmd::knn::run(a),
        Command::Auroc(a) => cmd::auroc::run(a),
        Command::Sim(c) => cmd::sim::run(c),
        Command::Bench(c) => cmd::bench::run(c),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
