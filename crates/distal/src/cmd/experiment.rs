//! `distal experiment`: the paper's whole protocol on the embedded benchmark.

use anyhow::Result;
use clap::Args;

/// Run the paper's protocol end to end on the embedded benchmark.
///
/// Stages: scripted demonstrations → base policy → deployment rollouts →
/// failure prediction (AUROC of five detectors) → rewards, value nets,
/// advantages → SFT / RECAP / DistAL fine-tunes → evaluation → report.
#[derive(Args, Debug)]
pub struct ExperimentArgs {}

/// The stages and whether this build has them yet.
const STAGES: &[(&str, bool)] = &[
    (
        "kNN distance score (eq. 1), rewards, returns, bins, advantages, AUROC, Mahalanobis",
        true,
    ),
    (
        "embedded tabletop benchmark and scripted demonstrations (issue #3)",
        false,
    ),
    (
        "encoder, flow policy with advantage conditioning and CFG, value net, VAE (issue #4)",
        false,
    ),
    ("end-to-end orchestration and report (issue #5)", false),
];

pub fn run(_args: &ExperimentArgs) -> Result<()> {
    println!("distal experiment: the end-to-end protocol needs every stage below.\n");
    for (stage, ready) in STAGES {
        println!("  [{}] {stage}", if *ready { "ready" } else { "to come" });
    }
    println!(
        "\nUsable today: `distal knn` and `distal auroc` on your own embeddings, and\n\
         `distal sim list | render | demos | bench` for the benchmark (see README.md).\n\
         Nothing was run and no files were written."
    );
    Ok(())
}
