//! Step 4 of DistAL: advantages, the per-task threshold and the binary
//! advantage labels the policy is conditioned on.
//!
//! * Monte-Carlo ([`AdvantageKind::MonteCarlo`], the paper's choice and the
//!   default): `A_t = G_t - V_t`, with `G_t` the normalised, clipped return
//!   of [`crate::returns`].
//! * N-step ([`AdvantageKind::NStep`], π*0.6 / FlashRT / Evo-RL, usually
//!   N = 50 = [`DEFAULT_N_STEP`]): `A_t = Σ_{k<N} r̃_{t+k} + V_{t+N} - V_t`
//!   when frame `t + N` lies in the same episode, where `r̃ = r / S` is the
//!   reward on the scale of `G` ([`crate::returns::Returns::scaled_rewards`],
//!   not clipped); otherwise (`t + N ≥` episode end, i.e. within N frames of
//!   the end) it falls back to the Monte-Carlo `G_t - V_t`. This is the
//!   authors' `compute_nstep_advantages` (γ = 1) in their earlier
//!   `distal/rewards.py`.
//! * Labels ([`label_advantages`]): per task `k`, the threshold `κ_k` is the
//!   `percentile`-th percentile (default 70, so ~30% positive) of the
//!   advantages of that task's frames, with numpy's / torch's linear
//!   interpolation (`np.percentile`, `torch.quantile`); the label is
//!   `A_t > κ_k` (strict, as the authors' `binarize_advantages` and
//!   `compute_advantage_threshold`), and the shifted advantage
//!   `A_t - κ_k` (the authors' `shift_advantages_by_task`) is positive exactly
//!   where the label is. For one global threshold, give every episode the
//!   same task id.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::episodes::EpisodeLayout;
use crate::error::{Result, check_finite, invalid};
use crate::returns::Returns;
use crate::stats;

/// The usual N of N-step advantages (FlashRT, Evo-RL, the authors' earlier
/// `compute_advantage_labels.py`).
pub const DEFAULT_N_STEP: usize = 50;

/// The default threshold percentile: 70, so 30% of the labels are positive.
pub const DEFAULT_PERCENTILE: f64 = 70.0;

/// Which advantage estimator to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum AdvantageKind {
    /// `A_t = G_t - V_t` (the paper's choice).
    #[default]
    MonteCarlo,
    /// N-step bootstrapped advantage with the Monte-Carlo fallback near the
    /// episode end; N must be at least 1 (see [`DEFAULT_N_STEP`]).
    NStep(usize),
}

/// Advantage and labelling settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AdvantageConfig {
    /// The estimator (default [`AdvantageKind::MonteCarlo`]).
    pub kind: AdvantageKind,
    /// The per-task threshold percentile in [0, 100] (default 70).
    pub percentile: f64,
}

impl Default for AdvantageConfig {
    fn default() -> Self {
        Self {
            kind: AdvantageKind::MonteCarlo,
            percentile: DEFAULT_PERCENTILE,
        }
    }
}

/// Monte-Carlo advantages `A_t = G_t - V_t`.
///
/// Errors: `returns` or `values` not one per frame, or a non-finite entry
/// (the error names the array).
pub fn mc_advantages(returns: &[f64], values: &[f64], layout: &EpisodeLayout) -> Result<Vec<f64>> {
    check_per_frame("returns", returns, layout)?;
    check_per_frame("values", values, layout)?;
    Ok(returns.iter().zip(values).map(|(g, v)| g - v).collect())
}

/// N-step advantages (see the module docs): `A_t = (Σ_{k<n} r̃_{t+k} +
/// V_{t+n}) - V_t` if `t + n` is inside the episode of `t`, else
/// `G_t - V_t`. `scaled_rewards` must be the rewards on the scale of
/// `returns` ([`Returns::scaled_rewards`]). With `n` ≥ an episode's length,
/// that whole episode is Monte-Carlo.
///
/// Errors: `n == 0` (use [`mc_advantages`]), arrays not one per frame, or a
/// non-finite entry.
pub fn nstep_advantages(
    n: usize,
    scaled_rewards: &[f64],
    returns: &[f64],
    values: &[f64],
    layout: &EpisodeLayout,
) -> Result<Vec<f64>> {
    if n == 0 {
        return Err(invalid(
            "N-step advantage needs N >= 1 (use the Monte-Carlo advantage for the full return)",
        ));
    }
    check_per_frame("scaled_rewards", scaled_rewards, layout)?;
    check_per_frame("returns", returns, layout)?;
    check_per_frame("values", values, layout)?;
    let mut out = vec![0.0; values.len()];
    for range in layout.ranges() {
        for t in range.clone() {
            // `t + n < end`, written so that a huge `n` cannot overflow.
            out[t] = if n < range.end - t {
                let sum: f64 = scaled_rewards[t..t + n].iter().sum();
                (sum + values[t + n]) - values[t]
            } else {
                returns[t] - values[t]
            };
        }
    }
    Ok(out)
}

/// Advantages of the given kind from normalised [`Returns`] and per-frame
/// values `V_t` (the value net's expected values).
///
/// Errors: as [`mc_advantages`] / [`nstep_advantages`].
pub fn advantages(
    kind: AdvantageKind,
    returns: &Returns,
    values: &[f64],
    layout: &EpisodeLayout,
) -> Result<Vec<f64>> {
    match kind {
        AdvantageKind::MonteCarlo => mc_advantages(&returns.returns, values, layout),
        AdvantageKind::NStep(n) => {
            nstep_advantages(n, &returns.scaled_rewards, &returns.returns, values, layout)
        }
    }
}

/// Label statistics of one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskLabelStats {
    /// The task id.
    pub task: usize,
    /// Frames of this task.
    pub n_frames: usize,
    /// The task's threshold `κ` (its advantages' percentile).
    pub threshold: f64,
    /// Frames labelled positive (`A > κ`).
    pub n_positive: usize,
    /// `n_positive / n_frames` (about `1 - percentile/100` without ties).
    pub positive_fraction: f64,
}

/// A small summary of the labelling, to log or save as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelSummary {
    /// The threshold percentile used.
    pub percentile: f64,
    /// All frames.
    pub n_frames: usize,
    /// All positive frames.
    pub n_positive: usize,
    /// `n_positive / n_frames`.
    pub positive_fraction: f64,
    /// One entry per task, in increasing task id.
    pub tasks: Vec<TaskLabelStats>,
}

/// Binary advantage labels with their shifted advantages and summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdvantageLabels {
    /// `A_t > κ_task`, one per frame.
    pub labels: Vec<bool>,
    /// `A_t - κ_task`, one per frame (positive exactly where the label is).
    pub shifted: Vec<f64>,
    /// Thresholds and positive fractions per task.
    pub summary: LabelSummary,
}

/// Thresholds the advantages per task and labels every frame (see the
/// module docs). `task` holds one task id per episode.
///
/// Errors: `advantages` not one per frame, `task` not one per episode, a
/// non-finite advantage, or `percentile` outside [0, 100].
pub fn label_advantages(
    advantages: &[f64],
    layout: &EpisodeLayout,
    task: &[usize],
    percentile: f64,
) -> Result<AdvantageLabels> {
    check_per_frame("advantages", advantages, layout)?;
    layout.check_episodes("task", task.len())?;
    if !(0.0..=100.0).contains(&percentile) {
        return Err(invalid(format!(
            "threshold percentile must lie in [0, 100], got {percentile}"
        )));
    }
    // Frames of each task, in frame order.
    let mut by_task: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (range, &k) in layout.ranges().zip(task) {
        by_task.entry(k).or_default().extend(range);
    }
    let mut labels = vec![false; advantages.len()];
    let mut shifted = vec![0.0; advantages.len()];
    let mut tasks = Vec::with_capacity(by_task.len());
    for (k, frames) in by_task {
        let a: Vec<f64> = frames.iter().map(|&t| advantages[t]).collect();
        let threshold = stats::percentile(&a, percentile)?;
        let mut n_positive = 0;
        for &t in &frames {
            labels[t] = advantages[t] > threshold;
            shifted[t] = advantages[t] - threshold;
            n_positive += usize::from(labels[t]);
        }
        tasks.push(TaskLabelStats {
            task: k,
            n_frames: frames.len(),
            threshold,
            n_positive,
            positive_fraction: n_positive as f64 / frames.len() as f64,
        });
    }
    let n_positive = tasks.iter().map(|s| s.n_positive).sum();
    let n_frames = advantages.len();
    Ok(AdvantageLabels {
        labels,
        shifted,
        summary: LabelSummary {
            percentile,
            n_frames,
            n_positive,
            positive_fraction: n_positive as f64 / n_frames as f64,
            tasks,
        },
    })
}

fn check_per_frame(what: &str, x: &[f64], layout: &EpisodeLayout) -> Result<()> {
    layout.check_frames(what, x.len())?;
    check_finite(what, x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::returns::{ReturnConfig, normalised_returns};
    use crate::reward::recap_rewards;
    use proptest::prelude::*;

    #[test]
    fn nstep_by_hand() {
        // One successful episode of 4 frames, RECAP reward, scale 4:
        // r~ = [-.25, -.25, -.25, 0], G = [-.75, -.5, -.25, 0].
        let l = EpisodeLayout::from_lengths(&[4]).unwrap();
        let r = recap_rewards(&l, &[true], 500.0).unwrap();
        let g = normalised_returns(&r, &l, &[0], &ReturnConfig::default()).unwrap();
        let v = [-0.5, -0.4, -0.3, -0.1];
        let a = advantages(AdvantageKind::NStep(2), &g, &v, &l).unwrap();
        // t=0: -.5 + V2 - V0 = -.5 - .3 + .5; t=1: -.5 + V3 - V1; t=2,3: MC.
        let want = [-0.3, -0.2, 0.05, 0.1];
        for (x, w) in a.iter().zip(want) {
            assert!((x - w).abs() < 1e-12, "{a:?}");
        }
        // N larger than the episode: all Monte-Carlo.
        let mc = advantages(AdvantageKind::MonteCarlo, &g, &v, &l).unwrap();
        assert_eq!(
            advantages(AdvantageKind::NStep(50), &g, &v, &l).unwrap(),
            mc
        );
        assert!(advantages(AdvantageKind::NStep(0), &g, &v, &l).is_err());
        assert_eq!(
            advantages(AdvantageKind::NStep(usize::MAX), &g, &v, &l).unwrap(),
            mc
        );
    }

    #[test]
    fn labels_by_hand() {
        // Task 7: 0..10 (p70 = 6.3 -> 7, 8, 9 positive); task 2: ties.
        let l = EpisodeLayout::from_lengths(&[4, 6, 3]).unwrap();
        let a = [
            0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 1.0, 1.0, 1.0,
        ];
        let out = label_advantages(&a, &l, &[7, 7, 2], 70.0).unwrap();
        let s = &out.summary;
        assert_eq!(s.tasks.len(), 2);
        assert_eq!(
            (s.tasks[0].task, s.tasks[0].threshold, s.tasks[0].n_positive),
            (2, 1.0, 0)
        );
        assert_eq!(
            (s.tasks[1].task, s.tasks[1].n_frames, s.tasks[1].n_positive),
            (7, 10, 3)
        );
        assert!((s.tasks[1].threshold - 6.3).abs() < 1e-12);
        assert_eq!((s.n_frames, s.n_positive), (13, 3));
        let pos: Vec<usize> = (0..13).filter(|&t| out.labels[t]).collect();
        assert_eq!(pos, vec![7, 8, 9]);
        for t in 0..13 {
            assert_eq!(out.shifted[t] > 0.0, out.labels[t]);
        }
        let json = serde_json::to_string(&out.summary).unwrap();
        assert!(json.contains("positive_fraction"), "{json}");
    }

    #[test]
    fn rejects_bad_input() {
        let l = EpisodeLayout::from_lengths(&[2]).unwrap();
        assert!(mc_advantages(&[0.0], &[0.0, 0.0], &l).is_err());
        let e = mc_advantages(&[0.0, 0.0], &[0.0, f64::NAN], &l).unwrap_err();
        assert!(e.to_string().contains("values"), "{e}");
        assert!(nstep_advantages(1, &[0.0], &[0.0, 0.0], &[0.0, 0.0], &l).is_err());
        assert!(label_advantages(&[0.0, 1.0], &l, &[0], 101.0).is_err());
        assert!(label_advantages(&[0.0, 1.0], &l, &[0, 1], 70.0).is_err());
        assert!(label_advantages(&[0.0, f64::NAN], &l, &[0], 70.0).is_err());
    }

    proptest! {
        /// Without ties, the 70th percentile makes 30% ± 1/n of every task's
        /// n frames positive.
        #[test]
        fn thirty_percent_positive_per_task(
            lengths in prop::collection::vec(1usize..40, 1..8),
            tasks in prop::collection::vec(0usize..3, 8),
            perm_seed in any::<u64>(),
        ) {
            let l = EpisodeLayout::from_lengths(&lengths).unwrap();
            let task = &tasks[..lengths.len()];
            let n = l.n_frames();
            // Distinct advantages in a scrambled order.
            let a: Vec<f64> = (0..n as u64)
                .map(|i| ((i.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ perm_seed) % 1_000_003) as f64 + i as f64 * 1e-3)
                .collect();
            let mut sorted = a.clone();
            sorted.sort_by(f64::total_cmp);
            sorted.dedup();
            prop_assume!(sorted.len() == n);
            let out = label_advantages(&a, &l, task, 70.0).unwrap();
            for s in &out.summary.tasks {
                let nf = s.n_frames as f64;
                prop_assert!((s.positive_fraction - 0.3).abs() <= 1.0 / nf + 1e-12,
                    "task {} n={} frac={}", s.task, s.n_frames, s.positive_fraction);
            }
        }
    }
}
