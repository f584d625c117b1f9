//! Undiscounted returns, normalised per task and clipped to [-1, 0] — the
//! value function's regression target `G_t` (eq. 2 of the paper).
//!
//! For episode `e` of task `k` with rewards `r` (terminal rule included, see
//! [`crate::reward`]):
//!
//! * raw return: `R_t = Σ_{s=t}^{end-1} r_s`, the reverse cumulative sum
//!   within the episode (γ = 1; summed from the last frame backwards);
//! * scale: `S_k = max_len_k` ([`ReturnNorm::MaxLen`], the authors') or
//!   `S_k = max_len_k + c_fail` ([`ReturnNorm::MaxLenPlusFail`], FlashRT's),
//!   where `max_len_k` is the longest episode of task `k` in the layout;
//! * normalised return: `G_t = clip(R_t / S_k, -1, 0)`.
//!
//! The authors' `build_frame_targets` (`distal/train_value.py`) computes
//! `clamp(returns / task_max_episode_len, -1, 0)` this way. The per-frame
//! `r_t / S_k` (not clipped) is returned too: it is the reward on the scale of
//! `G`, which the N-step advantage sums (see [`crate::advantage`]).

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::episodes::EpisodeLayout;
use crate::error::{Result, check_finite};
use crate::reward::{DEFAULT_C_FAIL, check_c_fail};

/// What a task's returns are divided by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum ReturnNorm {
    /// The task's maximum episode length (the paper's and the authors'
    /// default).
    #[default]
    MaxLen,
    /// The task's maximum episode length plus `c_fail` (FlashRT's choice): a
    /// failure's penalty then no longer saturates the clip at -1.
    MaxLenPlusFail,
}

/// Return normalisation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ReturnConfig {
    /// The normaliser (default [`ReturnNorm::MaxLen`]).
    pub norm: ReturnNorm,
    /// The failure penalty added to the normaliser by
    /// [`ReturnNorm::MaxLenPlusFail`] (default 500; ignored by `MaxLen`). Use
    /// the same value as the reward's `c_fail`.
    pub c_fail: f64,
}

impl Default for ReturnConfig {
    fn default() -> Self {
        Self {
            norm: ReturnNorm::MaxLen,
            c_fail: DEFAULT_C_FAIL,
        }
    }
}

/// Normalised returns, with the reward on the same scale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Returns {
    /// `G_t = clip(R_t / S, -1, 0)`, one per frame.
    pub returns: Vec<f64>,
    /// `r_t / S`, one per frame, not clipped (the N-step advantage sums it).
    pub scaled_rewards: Vec<f64>,
    /// The scale `S` of each episode (its task's normaliser), one per episode.
    pub episode_scale: Vec<f64>,
}

/// The raw undiscounted return `R_t = Σ_{s ≥ t} r_s` within each episode
/// (reverse cumulative sum, accumulated from the episode's last frame).
///
/// Errors: `rewards` not one per frame, or a non-finite reward.
pub fn raw_returns(rewards: &[f64], layout: &EpisodeLayout) -> Result<Vec<f64>> {
    layout.check_frames("rewards", rewards.len())?;
    check_finite("rewards", rewards)?;
    let mut out = vec![0.0; rewards.len()];
    for r in layout.ranges() {
        let mut acc = 0.0;
        for t in r.rev() {
            acc += rewards[t];
            out[t] = acc;
        }
    }
    Ok(out)
}

/// The scale `S` of every episode: its task's maximum episode length, plus
/// `c_fail` for [`ReturnNorm::MaxLenPlusFail`]. `task` holds one task id per
/// episode (ids need not be dense or sorted).
///
/// Errors: `task` not one per episode, or a bad `c_fail` (with
/// `MaxLenPlusFail`).
pub fn episode_scales(
    layout: &EpisodeLayout,
    task: &[usize],
    cfg: &ReturnConfig,
) -> Result<Vec<f64>> {
    layout.check_episodes("task", task.len())?;
    let extra = match cfg.norm {
        ReturnNorm::MaxLen => 0.0,
        ReturnNorm::MaxLenPlusFail => {
            check_c_fail(cfg.c_fail)?;
            cfg.c_fail
        }
    };
    let mut max_len: HashMap<usize, usize> = HashMap::new();
    for (e, &k) in task.iter().enumerate() {
        let m = max_len.entry(k).or_insert(0);
        *m = (*m).max(layout.len_of(e));
    }
    Ok(task.iter().map(|k| max_len[k] as f64 + extra).collect())
}

/// Normalised returns `G_t = clip(R_t / S, -1, 0)` (see the module docs).
///
/// `rewards` is per frame (terminal rule already applied, e.g. by
/// [`crate::reward::distal_rewards`] or [`crate::reward::recap_rewards`]);
/// `task` is one task id per episode.
///
/// Errors: wrong lengths, a non-finite reward, or a bad `c_fail`.
pub fn normalised_returns(
    rewards: &[f64],
    layout: &EpisodeLayout,
    task: &[usize],
    cfg: &ReturnConfig,
) -> Result<Returns> {
    let raw = raw_returns(rewards, layout)?;
    let episode_scale = episode_scales(layout, task, cfg)?;
    let mut out = vec![0.0; raw.len()];
    let mut scaled_rewards = vec![0.0; raw.len()];
    for (r, &s) in layout.ranges().zip(&episode_scale) {
        for t in r {
            out[t] = (raw[t] / s).clamp(-1.0, 0.0);
            scaled_rewards[t] = rewards[t] / s;
        }
    }
    Ok(Returns {
        returns: out,
        scaled_rewards,
        episode_scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::recap_rewards;
    use proptest::prelude::*;

    #[test]
    fn recap_returns_by_hand() {
        // Task 0: episodes of 4 (success) and 2 (failure); task 3: one of 3.
        let l = EpisodeLayout::from_lengths(&[4, 2, 3]).unwrap();
        let r = recap_rewards(&l, &[true, false, true], 10.0).unwrap();
        assert_eq!(
            raw_returns(&r, &l).unwrap(),
            vec![-3.0, -2.0, -1.0, 0.0, -11.0, -10.0, -2.0, -1.0, 0.0]
        );
        let g = normalised_returns(&r, &l, &[0, 0, 3], &ReturnConfig::default()).unwrap();
        assert_eq!(g.episode_scale, vec![4.0, 4.0, 3.0]);
        assert_eq!(
            g.returns,
            vec![
                -0.75,
                -0.5,
                -0.25,
                0.0,
                -1.0,
                -1.0,
                -2.0 / 3.0,
                -1.0 / 3.0,
                0.0
            ]
        );
        assert_eq!(g.scaled_rewards[4..6], [-0.25, -2.5]);
        let cfg = ReturnConfig {
            norm: ReturnNorm::MaxLenPlusFail,
            c_fail: 10.0,
        };
        let g = normalised_returns(&r, &l, &[0, 0, 3], &cfg).unwrap();
        assert_eq!(g.episode_scale, vec![14.0, 14.0, 13.0]);
        assert_eq!(g.returns[4], -11.0 / 14.0);
    }

    #[test]
    fn rejects_bad_input() {
        let l = EpisodeLayout::from_lengths(&[2, 1]).unwrap();
        let cfg = ReturnConfig::default();
        assert!(normalised_returns(&[-1.0, 0.0], &l, &[0, 0], &cfg).is_err());
        assert!(normalised_returns(&[-1.0, 0.0, 0.0], &l, &[0], &cfg).is_err());
        let e = normalised_returns(&[-1.0, f64::INFINITY, 0.0], &l, &[0, 0], &cfg).unwrap_err();
        assert!(e.to_string().contains("rewards"), "{e}");
        let bad = ReturnConfig {
            norm: ReturnNorm::MaxLenPlusFail,
            c_fail: -5.0,
        };
        assert!(normalised_returns(&[-1.0, 0.0, 0.0], &l, &[0, 0], &bad).is_err());
    }

    proptest! {
        /// With a constant -1 reward and a successful ending (terminal reward
        /// 0), `G_t = -(T - 1 - t) / S` is a straight line in t with slope
        /// 1/S, ending at 0.
        #[test]
        fn constant_reward_returns_are_a_line(
            lengths in prop::collection::vec(1usize..60, 1..6),
            tasks in prop::collection::vec(0usize..3, 6),
            plus_fail in any::<bool>(),
        ) {
            let l = EpisodeLayout::from_lengths(&lengths).unwrap();
            let task = &tasks[..lengths.len()];
            let r = recap_rewards(&l, &vec![true; lengths.len()], 500.0).unwrap();
            let norm = if plus_fail { ReturnNorm::MaxLenPlusFail } else { ReturnNorm::MaxLen };
            let g = normalised_returns(&r, &l, task, &ReturnConfig { norm, c_fail: 500.0 }).unwrap();
            for (e, range) in l.ranges().enumerate() {
                let s = g.episode_scale[e];
                let end = range.end;
                for t in range {
                    let want = -((end - 1 - t) as f64) / s;
                    prop_assert!((g.returns[t] - want).abs() <= 1e-12, "{} vs {}", g.returns[t], want);
                    if t + 1 < end {
                        let slope = g.returns[t + 1] - g.returns[t];
                        prop_assert!((slope - 1.0 / s).abs() <= 1e-12);
                    }
                }
                prop_assert_eq!(g.returns[end - 1], 0.0);
            }
        }
    }
}
