//! `distal sim`: the embedded tabletop benchmark.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use distal_sim::{Env, EnvConfig, Image, PerturbKind, TaskKind, Variant};

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// List the tasks and the perturbation axes.
    List,
    /// Render a variant's cameras over an expert rollout into one PNG.
    Render(RenderArgs),
    /// Measure environment steps per second with rendering, on one thread.
    Bench(SimBenchArgs),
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
        SimCommand::Render(a) => render(a),
        SimCommand::Bench(a) => bench(a),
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
