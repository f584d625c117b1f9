//! Steps 2 and 4 of DistAL on any recorded dataset: per-frame rewards and
//! normalised returns ([`frame_rewards`]), and, once a value net has
//! predicted `V(o_t)`, advantages and the per-task labels
//! ([`advantage_labels`]). The experiment's labels stage and the `distal
//! reward` / `distal advantage` commands run these same functions; the
//! dataset-facing part ([`DatasetEpisodes`]) reads a LeRobot dataset's
//! episode layout, tasks and success labels.

use std::path::Path;

use anyhow::{Context, Result, bail};
use distal_core::advantage::{AdvantageKind, AdvantageLabels, advantages, label_advantages};
use distal_core::episodes::EpisodeLayout;
use distal_core::returns::{ReturnConfig, Returns, normalised_returns};
use distal_core::reward::{DistalRewardConfig, DistalRewards, distal_rewards, recap_rewards};
use distal_data::Dataset;

/// Where the per-frame reward comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum RewardSource {
    /// DistAL: a per-frame distance (higher = further from the training
    /// data), shaped by `cfg`.
    Distance {
        /// One distance per frame.
        distances: Vec<f64>,
        /// The shaping: clip percentiles, rescale, terminal penalty.
        cfg: DistalRewardConfig,
    },
    /// RECAP: -1 per step and the terminal rule with `c_fail`.
    Binary {
        /// The terminal failure penalty.
        c_fail: f64,
    },
}

/// Rewards and the returns made from them, per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardRun {
    /// Rewards after shaping and the terminal rule.
    pub rewards: Vec<f64>,
    /// Normalised returns in [-1, 0].
    pub returns: Returns,
    /// DistAL's shaping constants (clip percentiles, rescale factor);
    /// `None` for the binary reward.
    pub distal: Option<DistalRewards>,
}

/// Rewards (DistAL's shaped distance or RECAP's binary reward, both with
/// the terminal rule) and normalised returns. `success` and `tasks` hold
/// one entry per episode of `layout`.
pub fn frame_rewards(
    source: &RewardSource,
    layout: &EpisodeLayout,
    success: &[bool],
    tasks: &[usize],
    returns: &ReturnConfig,
) -> Result<RewardRun> {
    let (rewards, distal) = match source {
        RewardSource::Distance { distances, cfg } => {
            let d = distal_rewards(distances, layout, success, cfg)?;
            (d.rewards.clone(), Some(d))
        }
        RewardSource::Binary { c_fail } => (recap_rewards(layout, success, *c_fail)?, None),
    };
    let returns = normalised_returns(&rewards, layout, tasks, returns)?;
    Ok(RewardRun {
        rewards,
        returns,
        distal,
    })
}

/// Advantages of `kind` and the labels thresholded per task at
/// `percentile` (70 → 30% positive).
pub fn advantage_labels(
    returns: &Returns,
    values: &[f64],
    layout: &EpisodeLayout,
    tasks: &[usize],
    kind: AdvantageKind,
    percentile: f64,
) -> Result<(Vec<f64>, AdvantageLabels)> {
    let adv = advantages(kind, returns, values, layout)?;
    let labels = label_advantages(&adv, layout, tasks, percentile)?;
    Ok((adv, labels))
}

/// A dataset's episodes as the reward, return and label functions need
/// them.
#[derive(Debug, Clone)]
pub struct DatasetEpisodes {
    /// Frames per episode, in episode order.
    pub layout: EpisodeLayout,
    /// Global index of the first frame (0 for a whole dataset).
    pub first_index: i64,
    /// Success per episode.
    pub success: Vec<bool>,
    /// Where the success labels came from.
    pub success_source: String,
    /// Task id per episode (its position in `task_names`).
    pub tasks: Vec<usize>,
    /// The dataset's tasks.
    pub task_names: Vec<String>,
}

impl DatasetEpisodes {
    /// Reads `ds`'s episodes, tasks and success labels (`success_file`: a
    /// JSON/CSV mapping, see `distal_data::labels`). An episode's task is
    /// its first task (LeRobot episodes have one).
    pub fn read(ds: &Dataset, success_file: Option<&Path>) -> Result<Self> {
        let mut eps = Self::read_layout(ds)?;
        let labels = ds
            .success_labels(success_file)
            .with_context(|| format!("{}: success labels", ds.root().display()))?;
        eps.success = labels.success;
        eps.success_source = labels.source;
        Ok(eps)
    }

    /// The layout and tasks only (`success` empty): for steps that do not
    /// need the outcome.
    pub fn read_layout(ds: &Dataset) -> Result<Self> {
        let root = ds.root().display().to_string();
        let lengths: Vec<usize> = ds.episodes().iter().map(|e| e.length).collect();
        if lengths.is_empty() {
            bail!("{root}: the dataset has no episodes");
        }
        if let Some(e) = ds.episodes().iter().find(|e| e.length == 0) {
            bail!("{root}: episode {} has no frames", e.episode_index);
        }
        let layout = EpisodeLayout::from_lengths(&lengths)?;
        let first_index = ds.episodes()[0].dataset_from_index as i64;
        let task_names: Vec<String> = ds.tasks().to_vec();
        let mut tasks = Vec::with_capacity(lengths.len());
        for e in ds.episodes() {
            let Some(name) = e.tasks.first() else {
                bail!(
                    "{root}: episode {} names no task (meta/episodes: tasks)",
                    e.episode_index
                );
            };
            let id = task_names.iter().position(|t| t == name).with_context(|| {
                format!(
                    "{root}: episode {}'s task {name:?} is not in meta/tasks",
                    e.episode_index
                )
            })?;
            tasks.push(id);
        }
        Ok(Self {
            layout,
            first_index,
            success: Vec::new(),
            success_source: String::new(),
            tasks,
            task_names,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distal_rewards_keep_the_terminal_rule_and_returns_lie_in_range() {
        let layout = EpisodeLayout::from_lengths(&[3, 4]).unwrap();
        let source = RewardSource::Distance {
            distances: vec![0.1, 0.5, 0.9, 0.2, 0.3, 0.4, 2.0],
            cfg: DistalRewardConfig::default(),
        };
        let run = frame_rewards(
            &source,
            &layout,
            &[true, false],
            &[0, 0],
            &ReturnConfig::default(),
        )
        .unwrap();
        assert_eq!(run.rewards[2], 0.0);
        assert_eq!(run.rewards[6], -500.0);
        assert!(run.returns.returns.iter().all(|g| (-1.0..=0.0).contains(g)));
        assert!(run.distal.is_some());
        let binary = frame_rewards(
            &RewardSource::Binary { c_fail: 500.0 },
            &layout,
            &[true, false],
            &[0, 1],
            &ReturnConfig::default(),
        )
        .unwrap();
        assert_eq!(
            binary.rewards,
            vec![-1.0, -1.0, 0.0, -1.0, -1.0, -1.0, -500.0]
        );
        // Each task's normaliser is its own longest episode.
        assert_eq!(binary.returns.episode_scale, vec![3.0, 4.0]);
        let (adv, labels) = advantage_labels(
            &binary.returns,
            &[0.0; 7],
            &layout,
            &[0, 0],
            AdvantageKind::MonteCarlo,
            70.0,
        )
        .unwrap();
        assert_eq!(adv, binary.returns.returns);
        assert_eq!(labels.labels.len(), 7);
    }
}
