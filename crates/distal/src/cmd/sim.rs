//! `distal sim`: the embedded tabletop benchmark.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use distal_sim::{Env, EnvConfig, Image, PerturbKind, TaskKind, Variant, record};

use distal::pipeline::recording::benchmark_writer;
use distal::pipeline::rollout::variants_named;
use distal::progress;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// List the tasks and the perturbation axes.
    List,
    /// Record scripted-expert demonstrations as a LeRobot v3.0 dataset.
    Demos(DemosArgs),
    /// Render a variant's cameras over an expert rollout into one PNG.
    Render(RenderArgs),
    /// Measure environment steps per second with rendering, on one thread.
    Bench(SimBenchArgs),
    /// Run benchmark episodes through an openpi-protocol policy server.
    Eval(super::sim_eval::EvalArgs),
}

/// Record demonstrations of the scripted experts as a LeRobot v3.0 dataset.
///
/// For each task (or variant), runs the expert on consecutive seeds and keeps
/// the successful episodes until `--episodes` are recorded (or, with
/// `--keep-failures`, records every attempt). Images are stored as PNG in the
/// parquet files; success, variant and hidden parameters go to the episode
/// sidecar meta/distal_episodes.jsonl.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal sim demos --task push_block --episodes 50 --out demos/push_block\n  \
    distal sim demos --task all --episodes 20 --out demos/all\n  \
    distal sim demos --task pick_place --task cap_pull/light/2 --episodes 10 --keep-failures --out demos/mix")]
pub struct DemosArgs {
    /// Task or variant to record (repeat for several; `all` for every task).
    #[arg(long, required = true)]
    pub task: Vec<String>,
    /// Episodes to record per task (successful ones, unless --keep-failures).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Output dataset directory (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// First episode seed; seeds count up from here per task.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Record failed attempts too (by default they are filtered out).
    #[arg(long)]
    pub keep_failures: bool,
    /// Scene camera side, pixels.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// Wrist camera side, pixels.
    #[arg(long, default_value_t = 64)]
    pub wrist_size: u32,
}

/// Render the scene camera and the wrist cameras of one episode.
///
/// Rows are moments of a scripted-expert rollout (start, middle, end);
/// columns are the scene, left-wrist and right-wrist cameras.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal sim render --variant push_block --seed 0 --out push_block.png\n  \
    distal sim render --variant pick_place/light/3 --seed 4 --size 128 --out pick_place_light3.png")]
pub struct RenderArgs {
    /// Variant: `task` or `task/kind/level` (see `distal sim list`).
    #[arg(long, default_value = "push_block")]
    pub variant: String,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image side, pixels.
    #[arg(long, default_value_t = 128)]
    pub size: u32,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

/// Environment steps per second, with two 64×64 views rendered per step.
#[derive(Args, Debug)]
pub struct SimBenchArgs {
    /// Steps per task.
    #[arg(long, default_value_t = 5000)]
    pub steps: usize,
    /// Image side, pixels.
    #[arg(long, default_value_t = 64)]
    pub size: u32,
}

pub fn run(cmd: &SimCommand) -> Result<()> {
    match cmd {
        SimCommand::List => {
            list();
            Ok(())
        }
        SimCommand::Demos(a) => demos(a),
        SimCommand::Render(a) => render(a),
        SimCommand::Bench(a) => bench(a),
        SimCommand::Eval(a) => super::sim_eval::run(a),
    }
}

fn parse_variant(s: &str) -> Result<Variant> {
    s.parse::<Variant>()
        .map_err(|e| anyhow::anyhow!("--variant: {e}"))
}

fn list() {
    println!("Tasks (control at 10 Hz; actions [dx, dy, dθ, grip] × 2 effectors):\n");
    println!(
        "  {:<12} {:>4} {:>9} {:>6}  description",
        "task", "arms", "failures", "steps"
    );
    for t in TaskKind::ALL {
        let vis = match t.visibility() {
            distal_sim::FailureVisibility::Visual => "visual",
            distal_sim::FailureVisibility::Hidden => "hidden",
        };
        println!(
            "  {:<12} {:>4} {:>9} {:>6}  {}",
            t.name(),
            t.arms(),
            vis,
            t.max_steps(),
            t.describe()
        );
    }
    println!(
        "\nPerturbations (levels 1-3; variant names are task/kind/level, e.g. push_block/camera/2):\n"
    );
    for k in PerturbKind::ALL {
        println!("  {:<11} {}", k.name(), k.describe());
    }
}

fn demos(a: &DemosArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    for (flag, v) in [
        ("--image-size", a.image_size),
        ("--wrist-size", a.wrist_size),
    ] {
        if !(8..=512).contains(&v) {
            bail!("{flag} must be between 8 and 512 pixels");
        }
    }
    let variants = variants_named(&a.task).map_err(|e| anyhow::anyhow!("--task: {e}"))?;
    let cfg = record::recording_config(a.image_size, a.wrist_size);
    let mut writer = benchmark_writer(&a.out, &cfg)?;
    let pb = progress::bar((variants.len() * a.episodes) as u64, "demos");
    let mut rows = Vec::new();
    for v in &variants {
        let (mut kept, mut attempts) = (0usize, 0usize);
        let max_attempts = 3 * a.episodes + 10;
        while kept < a.episodes {
            if attempts >= max_attempts {
                bail!(
                    "{v}: only {kept} successful expert episodes in {attempts} attempts; \
                     pass --keep-failures to record failures too"
                );
            }
            let mut env = Env::new(*v, a.seed + attempts as u64, cfg);
            attempts += 1;
            let keep_failures = a.keep_failures;
            let (_, saved) = record::record_episode(
                &mut writer,
                &mut env,
                |_, env| env.expert_action(),
                |s| s.success || keep_failures,
            )?;
            if saved {
                kept += 1;
                pb.inc(1);
            }
        }
        rows.push((v.to_string(), kept, attempts));
    }
    pb.finish_and_clear();
    let (episodes, frames) = (writer.num_episodes(), writer.num_frames());
    let root = writer.finish()?;
    println!("| variant | episodes | attempts | expert success |");
    println!("|---|---|---|---|");
    for (v, kept, attempts) in rows {
        println!(
            "| {v} | {kept} | {attempts} | {:.0}% |",
            100.0 * kept as f64 / attempts as f64
        );
    }
    println!(
        "\nwrote {episodes} episodes, {frames} frames to {}",
        root.display()
    );
    Ok(())
}

fn render(a: &RenderArgs) -> Result<()> {
    let v = parse_variant(&a.variant)?;
    if !(16..=1024).contains(&a.size) {
        bail!("--size must be between 16 and 1024 pixels");
    }
    let cfg = EnvConfig {
        image_size: a.size,
        wrist_size: a.size,
        wrist_cameras: 2,
    };
    // Two passes over the same seed: the first finds the rollout's length.
    let mut env = Env::new(v, a.seed, cfg);
    while !env.done() {
        let act = env.expert_action();
        env.step(&act);
    }
    let total = env.steps();
    let moments = [0, total / 2, total];
    let mut env = Env::new(v, a.seed, cfg);
    let mut tiles: Vec<Image> = Vec::new();
    for (i, &m) in moments.iter().enumerate() {
        while env.steps() < m {
            let act = env.expert_action();
            env.step(&act);
        }
        if i > 0 && m == moments[i - 1] {
            continue;
        }
        let obs = env.observe();
        tiles.push(obs.scene);
        tiles.extend(obs.wrists);
    }
    let sheet = Image::grid(&tiles, 3, 2);
    distal_core::atomic::write(&a.out, &sheet.to_png())?;
    println!(
        "{v} seed {}: \"{}\"; expert {} after {total} steps; wrote {}",
        a.seed,
        env.instruction(),
        if env.success() { "succeeded" } else { "failed" },
        a.out.display()
    );
    println!(
        "hidden parameters (never shown to policies): {}",
        env.hidden()
    );
    Ok(())
}

fn bench(a: &SimBenchArgs) -> Result<()> {
    if a.steps == 0 {
        bail!("--steps must be at least 1");
    }
    println!(
        "| task | steps/s, physics + scene + 1 wrist view {0}×{0} | steps/s, physics only |",
        a.size
    );
    println!("|---|---|---|");
    let mut worst = f64::INFINITY;
    for t in TaskKind::ALL {
        let mut rates = [0f64; 2];
        for (k, render) in [true, false].into_iter().enumerate() {
            let cfg = EnvConfig {
                image_size: a.size,
                wrist_size: a.size,
                wrist_cameras: 1,
            };
            let mut done = 0usize;
            let mut seed = 0;
            let t0 = Instant::now();
            while done < a.steps {
                let mut env = Env::new(Variant::clean(t), seed, cfg);
                seed += 1;
                while !env.done() && done < a.steps {
                    if render {
                        std::hint::black_box(env.observe());
                    }
                    let act = env.expert_action();
                    env.step(&act);
                    done += 1;
                }
            }
            rates[k] = done as f64 / t0.elapsed().as_secs_f64();
        }
        worst = worst.min(rates[0]);
        println!("| {} | {:.0} | {:.0} |", t.name(), rates[0], rates[1]);
    }
    println!("\nslowest task with rendering: {worst:.0} steps/s on one thread (target ≥ 5000)");
    Ok(())
}
