//! Step 2 of DistAL: per-frame rewards.
//!
//! * [`distal_rewards`]: the kNN distance (eq. 1 of the paper) turned into a
//!   dense reward in [-1, 0] (optionally rescaled to mean -1), with the
//!   terminal failure penalty.
//! * [`recap_rewards`]: RECAP's (π*0.6) binary reward, -1 per step, with the
//!   same terminal rule.
//!
//! Per-frame arrays are laid out episode after episode (see
//! [`EpisodeLayout`]); `success` has one entry per episode.
//!
//! ## The terminal rule
//! The last frame's reward of every episode is **replaced** (not added to):
//! it becomes `0` on success and `-c_fail` on failure. This is what the
//! authors' `build_frame_targets` (`distal/train_value.py`) does
//! (`rewards[-1] = 0.0 if success else -c_fail`) for both reward sources. The
//! paper's default penalty is `c_fail = 500`.

use serde::{Deserialize, Serialize};

use crate::episodes::EpisodeLayout;
use crate::error::{Result, check_finite, invalid};
use crate::stats;

/// The authors' default failure penalty (`c_fail: float = 500.0` in
/// `distal/train_value.py`).
pub const DEFAULT_C_FAIL: f64 = 500.0;

/// How distances become DistAL rewards. The defaults are the paper's and the
/// authors' (`normalize_distances_to_rewards` in `distal/rewards/maha.py`,
/// `relative_mode: bool = False` in `distal/rewards/configs.py`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DistalRewardConfig {
    /// Lower clipping percentile, in [0, 100) (default 1).
    pub p_lo: f64,
    /// Upper clipping percentile, in (p_lo, 100] (default 99).
    pub p_hi: f64,
    /// Rescale the rewards so that their mean over all frames is -1, which
    /// keeps returns on the step-count scale (default true).
    pub rescale_to_mean: bool,
    /// Subtract each episode's first-frame distance from all its frames
    /// before anything else (the authors' `relative_mode`; default false).
    pub relative: bool,
    /// Failure penalty: the last frame of a failed episode gets `-c_fail`
    /// (default 500). Must be finite and ≥ 0.
    pub c_fail: f64,
}

impl Default for DistalRewardConfig {
    fn default() -> Self {
        Self {
            p_lo: 1.0,
            p_hi: 99.0,
            rescale_to_mean: true,
            relative: false,
            c_fail: DEFAULT_C_FAIL,
        }
    }
}

/// DistAL rewards and the constants that produced them (worth logging).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistalRewards {
    /// One reward per frame, episode after episode. Before the terminal rule
    /// and the rescale these lie in [-1, 0].
    pub rewards: Vec<f64>,
    /// The distance at percentile `p_lo` (after the relative shift, if any).
    pub clip_lo: f64,
    /// The distance at percentile `p_hi` (after the relative shift, if any).
    pub clip_hi: f64,
    /// The factor the [-1, 0] rewards were multiplied by: `-1 / mean` when
    /// rescaling, else 1.
    pub scale: f64,
}

/// Turns per-frame kNN distances into DistAL rewards.
///
/// With `d` the distances (each episode's first-frame distance subtracted
/// first when `cfg.relative`):
/// 1. `lo`, `hi` = the `p_lo`-th and `p_hi`-th percentiles of `d` over **all
///    frames of the deployment set** (numpy's default linear interpolation,
///    as the authors' `np.percentile`);
/// 2. `r = -(clip(d, lo, hi) - lo) / (hi - lo)`, in [-1, 0];
/// 3. if `rescale_to_mean`, `r *= -1 / mean(r)` where the mean runs over all
///    frames **before** the terminal rule (the authors rescale in
///    `normalize_distances_to_rewards` and apply the terminal rule later, in
///    `build_frame_targets`);
/// 4. the terminal rule (see the module docs): the last frame of each episode
///    becomes `0` on success, `-c_fail` on failure.
///
/// Errors ([`crate::Error`]): `distances` not one per frame, `success` not
/// one per episode, a non-finite distance (the error names `distances` and
/// the frame), percentiles outside `0 ≤ p_lo < p_hi ≤ 100`, a negative or
/// non-finite `c_fail`, and degenerate distances (`hi == lo`, e.g. constant
/// distances). The authors' code returns all-zero rewards in that last case;
/// here it is an error, since such a reward carries no information: use
/// [`recap_rewards`] instead.
pub fn distal_rewards(
    distances: &[f64],
    layout: &EpisodeLayout,
    success: &[bool],
    cfg: &DistalRewardConfig,
) -> Result<DistalRewards> {
    layout.check_frames("distances", distances.len())?;
    layout.check_episodes("success", success.len())?;
    check_finite("distances", distances)?;
    check_c_fail(cfg.c_fail)?;
    if !(cfg.p_lo.is_finite()
        && cfg.p_hi.is_finite()
        && 0.0 <= cfg.p_lo
        && cfg.p_lo < cfg.p_hi
        && cfg.p_hi <= 100.0)
    {
        return Err(invalid(format!(
            "distal reward config: need 0 <= p_lo < p_hi <= 100, got p_lo = {}, p_hi = {}",
            cfg.p_lo, cfg.p_hi
        )));
    }

    let d = if cfg.relative {
        relative_distances(distances, layout)?
    } else {
        distances.to_vec()
    };
    let q = stats::percentiles(&d, &[cfg.p_lo, cfg.p_hi])?;
    let (lo, hi) = (q[0], q[1]);
    if hi <= lo {
        return Err(invalid(format!(
            "distances are degenerate: percentile {} and percentile {} are both {lo}, \
             so no reward can be made from them (constant distances?); use the RECAP binary reward instead",
            cfg.p_lo, cfg.p_hi
        )));
    }
    let span = hi - lo;
    let mut rewards: Vec<f64> = d.iter().map(|&x| -(x.clamp(lo, hi) - lo) / span).collect();

    let mut scale = 1.0;
    if cfg.rescale_to_mean {
        let m = stats::mean(&rewards)?;
        // m < 0 whenever hi > lo; the guard mirrors the authors' `if mean < 0`.
        if m < 0.0 {
            scale = -1.0 / m;
            for r in &mut rewards {
                *r *= scale;
            }
        }
    }
    apply_terminal_rewards(&mut rewards, layout, success, cfg.c_fail)?;
    Ok(DistalRewards {
        rewards,
        clip_lo: lo,
        clip_hi: hi,
        scale,
    })
}

/// Each frame's distance minus its episode's first-frame distance (the
/// authors' `episode_relative_distances` in `distal/rewards/knn.py`). The
/// first frame of every episode becomes 0.
///
/// Errors: `distances` not one per frame, or a non-finite distance.
pub fn relative_distances(distances: &[f64], layout: &EpisodeLayout) -> Result<Vec<f64>> {
    layout.check_frames("distances", distances.len())?;
    check_finite("distances", distances)?;
    let mut out = Vec::with_capacity(distances.len());
    for r in layout.ranges() {
        let first = distances[r.start];
        out.extend(distances[r].iter().map(|&x| x - first));
    }
    Ok(out)
}

/// RECAP's binary reward: `-1` on every frame, then the terminal rule (the
/// last frame of an episode is `0` on success, `-c_fail` on failure). An
/// episode of one frame gets only its terminal reward.
///
/// Errors: `success` not one per episode, or a negative / non-finite `c_fail`.
pub fn recap_rewards(layout: &EpisodeLayout, success: &[bool], c_fail: f64) -> Result<Vec<f64>> {
    let mut rewards = vec![-1.0; layout.n_frames()];
    apply_terminal_rewards(&mut rewards, layout, success, c_fail)?;
    Ok(rewards)
}

/// Applies the terminal rule in place: the last frame of episode `e` is set
/// to `0` if `success[e]`, else to `-c_fail`. Other frames are untouched.
///
/// Errors: `rewards` not one per frame, `success` not one per episode, or a
/// negative / non-finite `c_fail`.
pub fn apply_terminal_rewards(
    rewards: &mut [f64],
    layout: &EpisodeLayout,
    success: &[bool],
    c_fail: f64,
) -> Result<()> {
    layout.check_frames("rewards", rewards.len())?;
    layout.check_episodes("success", success.len())?;
    check_c_fail(c_fail)?;
    for (r, &ok) in layout.ranges().zip(success) {
        rewards[r.end - 1] = if ok { 0.0 } else { -c_fail };
    }
    Ok(())
}

/// `c_fail` must be a finite, non-negative penalty.
pub(crate) fn check_c_fail(c_fail: f64) -> Result<()> {
    if !(c_fail.is_finite() && c_fail >= 0.0) {
        return Err(invalid(format!(
            "c_fail must be finite and >= 0, got {c_fail}"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn layout(lengths: &[usize]) -> EpisodeLayout {
        EpisodeLayout::from_lengths(lengths).unwrap()
    }

    #[test]
    fn small_example_by_hand() {
        // 11 distances 0..=10 in one failed and one successful episode; with
        // p0/p100 the map is r = -d/10, mean -0.5, so the rescale doubles it.
        let d: Vec<f64> = (0..=10).map(f64::from).collect();
        let l = layout(&[5, 6]);
        let cfg = DistalRewardConfig {
            p_lo: 0.0,
            p_hi: 100.0,
            ..Default::default()
        };
        let out = distal_rewards(&d, &l, &[false, true], &cfg).unwrap();
        assert_eq!((out.clip_lo, out.clip_hi, out.scale), (0.0, 10.0, 2.0));
        let want = [
            0.0, -0.2, -0.4, -0.6, -500.0, -1.0, -1.2, -1.4, -1.6, -1.8, 0.0,
        ];
        for (g, w) in out.rewards.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{:?}", out.rewards);
        }
    }

    #[test]
    fn relative_mode_subtracts_first_frame() {
        let l = layout(&[2, 3]);
        let rel = relative_distances(&[5.0, 7.0, 1.0, 0.5, 4.0], &l).unwrap();
        assert_eq!(rel, vec![0.0, 2.0, 0.0, -0.5, 3.0]);
    }

    #[test]
    fn recap_reward_and_terminal_rule() {
        let l = layout(&[3, 1, 2]);
        let r = recap_rewards(&l, &[true, false, false], 500.0).unwrap();
        assert_eq!(r, vec![-1.0, -1.0, 0.0, -500.0, -1.0, -500.0]);
    }

    #[test]
    fn rejects_bad_input() {
        let l = layout(&[2, 2]);
        let cfg = DistalRewardConfig::default();
        let ok = [1.0, 2.0, 3.0, 4.0];
        let e = distal_rewards(&[1.0, f64::NAN, 3.0, 4.0], &l, &[true, false], &cfg).unwrap_err();
        assert!(e.to_string().contains("distances"), "{e}");
        assert!(distal_rewards(&ok[..3], &l, &[true, false], &cfg).is_err());
        assert!(distal_rewards(&ok, &l, &[true], &cfg).is_err());
        let e = distal_rewards(&[2.0; 4], &l, &[true, false], &cfg).unwrap_err();
        assert!(e.to_string().contains("degenerate"), "{e}");
        for (p_lo, p_hi) in [(50.0, 50.0), (-1.0, 99.0), (1.0, 101.0), (f64::NAN, 99.0)] {
            let bad = DistalRewardConfig { p_lo, p_hi, ..cfg };
            assert!(distal_rewards(&ok, &l, &[true, false], &bad).is_err());
        }
        for c_fail in [-1.0, f64::INFINITY, f64::NAN] {
            let bad = DistalRewardConfig { c_fail, ..cfg };
            assert!(distal_rewards(&ok, &l, &[true, false], &bad).is_err());
            assert!(recap_rewards(&l, &[true, false], c_fail).is_err());
        }
        assert!(recap_rewards(&l, &[true], 500.0).is_err());
    }

    #[test]
    fn config_serde_defaults() {
        let cfg: DistalRewardConfig = serde_json::from_str(r#"{"relative": true}"#).unwrap();
        assert_eq!(
            cfg,
            DistalRewardConfig {
                relative: true,
                ..Default::default()
            }
        );
    }

    proptest! {
        /// Before the rescale and the terminal rule, rewards lie in [-1, 0]
        /// (checked with c_fail = 0 and all episodes successful, so the
        /// terminal frames are 0, which is inside [-1, 0] too).
        #[test]
        fn rewards_in_unit_interval_before_rescaling(
            lengths in prop::collection::vec(1usize..20, 1..6),
            seed in prop::collection::vec(0.0f64..100.0, 120),
            relative in any::<bool>(),
            p_lo in 0.0f64..40.0,
            p_gap in 1.0f64..60.0,
        ) {
            let l = layout(&lengths);
            let n = l.n_frames();
            // Make sure the distances are not all equal.
            let mut d: Vec<f64> = seed.iter().cycle().take(n).copied().collect();
            if n >= 2 { d[0] = -1.0; d[n - 1] = 200.0; }
            let cfg = DistalRewardConfig {
                p_lo, p_hi: p_lo + p_gap, rescale_to_mean: false, relative, c_fail: 0.0,
            };
            match distal_rewards(&d, &l, &vec![true; lengths.len()], &cfg) {
                Ok(out) => {
                    prop_assert_eq!(out.scale, 1.0);
                    for &r in &out.rewards {
                        prop_assert!((-1.0..=0.0).contains(&r), "{}", r);
                    }
                }
                Err(e) => prop_assert!(e.to_string().contains("degenerate"), "{}", e),
            }
        }
    }
}
