//! Benchmark episodes recorded as LeRobot v3.0 datasets: the scripted
//! experts' demonstrations and a policy's rollouts, each episode with its
//! summary (task, variant, success) in the dataset's sidecar.

use std::path::Path;

use anyhow::{Result, bail};
use distal_data::{DatasetWriter, PngCompression, WriterOptions};
use distal_nn::mini_pi05::MiniPi05;
use distal_nn::tokenizer::WordTokenizer;
use distal_sim::record::{self, EpisodeSummary};
use distal_sim::{Env, EnvConfig, TaskKind, Variant};

use super::rollout::{RolloutConfig, run_episodes};
use crate::progress;

/// A LeRobot v3.0 writer for benchmark episodes (PNG images, fast
/// compression).
pub fn benchmark_writer(out: &Path, env_cfg: &EnvConfig) -> Result<DatasetWriter> {
    let options = WriterOptions {
        png_compression: PngCompression::Fast,
        ..WriterOptions::default()
    };
    Ok(DatasetWriter::create_with(
        out,
        record::FPS,
        Some("distal_sim"),
        record::features(env_cfg),
        options,
    )?)
}

/// Records `per_task` successful expert demonstrations of each task into
/// the dataset `out`. Attempt `i` of task number `ti` runs episode seed
/// `seed × 10⁷ + ti × 10⁵ + i`; failed attempts are dropped.
pub fn record_demos(
    tasks: &[TaskKind],
    per_task: usize,
    seed: u64,
    env_cfg: EnvConfig,
    out: &Path,
) -> Result<()> {
    let mut w = benchmark_writer(out, &env_cfg)?;
    let pb = progress::bar((tasks.len() * per_task) as u64, "demos");
    for (ti, &t) in tasks.iter().enumerate() {
        let (mut kept, mut tried) = (0, 0u64);
        while kept < per_task {
            if tried as usize > 3 * per_task + 20 {
                bail!("the {} expert failed {tried} of {tried} attempts", t.name());
            }
            let seed = seed * 10_000_000 + ti as u64 * 100_000 + tried;
            tried += 1;
            let mut env = Env::new(Variant::clean(t), seed, env_cfg);
            let (_, ok) =
                record::record_episode(&mut w, &mut env, |_, e| e.expert_action(), |s| s.success)?;
            if ok {
                kept += 1;
                pb.inc(1);
            }
        }
    }
    pb.finish_and_clear();
    w.finish()?;
    Ok(())
}

/// Rolls `policy` out on every `(variant, episode seed)` of `episodes` and
/// records them into the dataset `out`; returns their summaries in
/// completion order.
pub fn record_rollouts(
    policy: &MiniPi05,
    tok: &WordTokenizer,
    episodes: &[(Variant, u64)],
    env_cfg: EnvConfig,
    rollout: &RolloutConfig,
    out: &Path,
) -> Result<Vec<EpisodeSummary>> {
    let mut w = benchmark_writer(out, &env_cfg)?;
    let pb = progress::bar(episodes.len() as u64, "deploy");
    let summaries = run_episodes(
        policy,
        tok,
        episodes,
        env_cfg,
        rollout,
        true,
        |r| {
            for f in r.frames {
                w.add_frame(f)?;
            }
            w.save_episode_with_extra(&r.summary.instruction, serde_json::to_value(&r.summary)?)?;
            Ok(())
        },
        &|n| pb.set_position(n as u64),
    )?;
    pb.finish_and_clear();
    w.finish()?;
    Ok(summaries)
}
