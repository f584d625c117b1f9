//! `distal sim eval --server`: benchmark episodes through a policy server.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use distal::pipeline::remote::RemotePolicy;
use distal::pipeline::rollout::{RolloutConfig, run_episodes_with, variants_named};
use distal::progress;
use distal_sim::{EnvConfig, Variant};

/// Run benchmark episodes through an openpi-protocol policy server.
///
/// Each environment sends LIBERO's keys (observation/image,
/// observation/wrist_image, observation/state, prompt; plus
/// observation/wrist_image_right for the second wrist camera) and executes
/// the first --replan actions of each reply. Episodes of all variants run in
/// lockstep, --parallel at a time, each over its own connection, so a
/// batching server sees concurrent requests. Prints the success rate per
/// variant and the request round trips.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal serve --policy runs/experiment/base &\n  \
    distal sim eval --server ws://127.0.0.1:8000 --task pick_place --episodes 10\n  \
    distal sim eval --server ws://127.0.0.1:8000 --task all --episodes 5 --label positive --cfg-weight 1.5")]
pub struct EvalArgs {
    /// The server, ws://host:port.
    #[arg(long)]
    pub server: String,
    /// API key sent as `Authorization: Api-Key <KEY>`.
    #[arg(long, env = "DISTAL_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Task or variant (repeat for several; `all` for every task).
    #[arg(long, default_value = "all")]
    pub task: Vec<String>,
    /// Episodes per task or variant.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// First episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environments in lockstep (= connections).
    #[arg(long, default_value_t = 8)]
    pub parallel: usize,
    /// Actions executed from each chunk.
    #[arg(long, default_value_t = 2)]
    pub replan: usize,
    /// Camera side, pixels (the server resizes if its policy differs).
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// Wrist cameras to send: 0, 1 or 2.
    #[arg(long, default_value_t = 2)]
    pub wrist_cameras: usize,
    /// Append the ground-truth scene layout to the state (for policies
    /// trained with the experiment's privileged diagnostic,
    /// `privileged_layout = true`; off in every preset).
    #[arg(long)]
    pub privileged_layout: bool,
    /// Per-request CFG weight (default: the server's).
    #[arg(long)]
    pub cfg_weight: Option<f64>,
    /// Per-request advantage label: positive, negative or none (default: the
    /// server's).
    #[arg(long)]
    pub label: Option<String>,
    /// Also write every episode's summary as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

pub fn run(a: &EvalArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.wrist_cameras > 2 {
        bail!("--wrist-cameras must be 0, 1 or 2");
    }
    if !(8..=512).contains(&a.image_size) {
        bail!("--image-size must be between 8 and 512 pixels");
    }
    let variants = variants_named(&a.task).map_err(|e| anyhow::anyhow!("--task: {e}"))?;
    let episodes: Vec<(Variant, u64)> = variants
        .iter()
        .flat_map(|&v| (0..a.episodes as u64).map(move |i| (v, a.seed + i)))
        .collect();
    let mut remote = RemotePolicy::connect(&a.server, a.api_key.as_deref(), a.parallel)?;
    remote.cfg_weight = a.cfg_weight;
    remote.label = a.label.clone();
    let env_cfg = EnvConfig {
        image_size: a.image_size,
        wrist_size: a.image_size,
        wrist_cameras: a.wrist_cameras,
    };
    let rc = RolloutConfig {
        parallel: a.parallel.max(1),
        replan: a.replan,
        seed: a.seed,
        privileged_layout: a.privileged_layout,
        ..RolloutConfig::default()
    };
    let pb = progress::bar(episodes.len() as u64, "eval");
    let summaries = run_episodes_with(
        &mut remote,
        &episodes,
        env_cfg,
        &rc,
        false,
        |_| Ok(()),
        &|n| pb.set_position(n as u64),
    )?;
    pb.finish_and_clear();
    println!("| variant | episodes | successes | success rate |");
    println!("|---|---|---|---|");
    let mut total = 0;
    for v in &variants {
        let name = v.to_string();
        let mine: Vec<_> = summaries.iter().filter(|s| s.variant == name).collect();
        let ok = mine.iter().filter(|s| s.success).count();
        total += ok;
        println!(
            "| {name} | {} | {ok} | {:.0}% |",
            mine.len(),
            100.0 * ok as f64 / mine.len().max(1) as f64
        );
    }
    let mut lat = remote.latencies_ms.clone();
    lat.sort_by(f64::total_cmp);
    println!(
        "\n{total}/{} episodes succeeded; {} requests, round trip p50 {:.2} ms, p99 {:.2} ms",
        summaries.len(),
        lat.len(),
        percentile(&lat, 0.5),
        percentile(&lat, 0.99)
    );
    if let Some(p) = &a.json {
        distal_core::atomic::write(p, serde_json::to_string_pretty(&summaries)?.as_bytes())?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
