//! The `distal` command line.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "distal", version, about = "DistAL: distance-based advantage learning for VLA fine-tuning")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the paper's whole protocol on the embedded benchmark.
    Experiment,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Experiment => Ok(()),
    }
}
