//! Failure prediction as a ranking problem: sklearn-exact AUROC, per
//! trajectory and per timestep, balanced sampling and a bootstrap CI.
//!
//! # Conventions
//!
//! These follow the paper (§V-A, "OOD detection as a failure predictor") and
//! its authors' evaluation code (`reeceomahoney/distal`, `distal/auroc.py` and
//! `distal/maha_auroc.py`):
//!
//! * **Failure is the positive class**, and **a higher score means more
//!   likely to fail** (a larger distance, variance or negative ELBO). The
//!   authors build `labels = not success` and call
//!   `sklearn.metrics.roc_auc_score(labels, scores)`.
//! * **AUROC** is exactly sklearn's `roc_auc_score` for binary labels: the
//!   Mann-Whitney U statistic of the failures against the successes, ties
//!   counted as ½, divided by `n_pos · n_neg`. It is computed from average
//!   ranks in `O(n log n)`; `2U` is accumulated in integers, so the only
//!   rounding is the final division (the result is the correctly rounded
//!   quotient, which sklearn's trapezoid reaches to within ~1e-16).
//! * **Per-trajectory AUROC** first aggregates each episode's frame scores into
//!   one score ([`Aggregation::Mean`], the paper's headline, or
//!   [`Aggregation::Max`], which the paper found worse); the episode's label is
//!   its frames' label.
//! * **Per-timestep AUROC** scores every frame and gives it its episode's label
//!   (`frame_labels = not ep_success[ep]` in `auroc.py`).
//! * **Balanced sampling** ([`balanced_sample`]) draws `per_class` failures and
//!   `per_class` successes per group (the paper: 25 + 25; `auroc.py` uses
//!   `episodes_per_kind = 50`, split half and half, per perturbation kind).
//!   Sampling is over *episodes*, and the AUROC is then computed once over the
//!   union of all groups' selections, as in `auroc.py`.
//! * **Bootstrap CI** ([`bootstrap_ci`]) resamples *episodes* with replacement
//!   (a per-timestep AUROC resamples whole episodes, never single frames, so
//!   that the frames of one rollout stay together) and reports the 2.5th and
//!   97.5th percentiles (numpy's default `linear` interpolation) of the
//!   resampled AUROCs. This is an addition of distal: the authors' code reports
//!   point estimates only.
//!
//! Every function fails with [`Error::Invalid`] on
//! length mismatches and when one class is empty (the message names the
//! class), and with [`Error::NonFinite`] on NaN/inf
//! scores; nothing here panics on bad input.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::episodes::EpisodeLayout;
use crate::error::{Error, Result, check_finite, invalid};
use crate::stats::percentiles;

/// How the frame scores of one episode become the episode's score for the
/// per-trajectory AUROC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Aggregation {
    /// Arithmetic mean of the episode's frame scores (the paper's choice).
    #[default]
    Mean,
    /// Largest frame score of the episode (tested in the paper, worse).
    Max,
}

impl Aggregation {
    /// The aggregated score of one episode's (non-empty, finite) frame scores.
    ///
    /// The mean is a left-to-right `f64` sum divided by the length; numpy's
    /// pairwise summation can differ from it in the last bit.
    fn apply(self, frames: &[f64]) -> f64 {
        match self {
            Aggregation::Mean => frames.iter().sum::<f64>() / frames.len() as f64,
            Aggregation::Max => frames.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

impl FromStr for Aggregation {
    type Err = Error;

    /// Parses `mean` or `max` (as the CLI's `--aggregate`).
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "mean" => Ok(Aggregation::Mean),
            "max" => Ok(Aggregation::Max),
            other => Err(invalid(format!(
                "aggregate: unknown aggregation `{other}` (expected `mean` or `max`)"
            ))),
        }
    }
}

impl fmt::Display for Aggregation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Aggregation::Mean => "mean",
            Aggregation::Max => "max",
        })
    }
}

/// Which AUROC [`auroc_report`] computes when frames are grouped into
/// episodes. Without episode ids every item is scored on its own and the
/// level does not matter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    /// One aggregated score and one label per episode (the paper's Table I).
    #[default]
    Trajectory,
    /// One score per frame, every frame labelled with its episode's outcome
    /// (the paper's Table II).
    Timestep,
}

impl FromStr for Level {
    type Err = Error;

    /// Parses `trajectory` or `timestep`.
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "trajectory" => Ok(Level::Trajectory),
            "timestep" => Ok(Level::Timestep),
            other => Err(invalid(format!(
                "level: unknown AUROC level `{other}` (expected `trajectory` or `timestep`)"
            ))),
        }
    }
}

impl fmt::Display for Level {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Level::Trajectory => "trajectory",
            Level::Timestep => "timestep",
        })
    }
}

/// Settings of the percentile bootstrap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct BootstrapConfig {
    /// Number of valid resamples (default 1000). A resample in which one
    /// class is empty has no AUROC; it is redrawn (from the same seeded
    /// stream), so exactly this many values enter the percentiles.
    pub n_resamples: usize,
}

impl Default for BootstrapConfig {
    fn default() -> Self {
        Self { n_resamples: 1000 }
    }
}

impl BootstrapConfig {
    /// The most resamples accepted: a 95% CI is stable to ~1e-3 at a few
    /// thousand; beyond this a run takes hours and gains nothing.
    pub const MAX_RESAMPLES: usize = 100_000;
}

/// What [`balanced_sample`] does when a group holds fewer than `per_class`
/// episodes of a class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shortfall {
    /// Take `min(per_class, available)` of each class independently; the
    /// group then contributes fewer than `2 · per_class` episodes.
    #[default]
    TakeAvailable,
    /// Keep the group's total at `2 · per_class` where possible by filling a
    /// class's shortfall with extra episodes of the other class. This is the
    /// rule of the authors' `auroc.py`: `n_s = min(n, S)`,
    /// `n_f = min(2n − n_s, F)`, then `n_s = min(2n − n_f, S)`.
    FillFromOther,
}

/// Balanced sampling of episodes: `per_class` failures and `per_class`
/// successes per group.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct BalanceConfig {
    /// Episodes of each class drawn per group (default 25, the paper's
    /// 25 successes + 25 failures).
    pub per_class: usize,
    /// The rule for groups with too few episodes of a class.
    pub shortfall: Shortfall,
}

impl Default for BalanceConfig {
    fn default() -> Self {
        Self {
            per_class: 25,
            shortfall: Shortfall::TakeAvailable,
        }
    }
}

/// Everything [`auroc_report`] needs besides the data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct AurocConfig {
    /// Per-trajectory (default) or per-timestep AUROC; used only when episode
    /// ids are given.
    pub level: Level,
    /// Frame → episode aggregation for the per-trajectory AUROC (default mean).
    pub aggregate: Aggregation,
    /// The bootstrap CI.
    pub bootstrap: BootstrapConfig,
    /// Balanced sampling of episodes before the AUROC. `None` (the default)
    /// uses every episode, so that `auroc_report` on plain items is exactly
    /// `roc_auc_score`; the paper's protocol is `Some(BalanceConfig::default())`.
    pub balance: Option<BalanceConfig>,
    /// Seed of the balanced sampling and of the bootstrap (default 42, the
    /// seed of the authors' `auroc.py`; their numpy stream is not reproduced).
    pub seed: u64,
}

impl Default for AurocConfig {
    fn default() -> Self {
        Self {
            level: Level::Trajectory,
            aggregate: Aggregation::Mean,
            bootstrap: BootstrapConfig::default(),
            balance: None,
            seed: 42,
        }
    }
}

/// How many episodes of one group were available and drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct GroupCount {
    /// The group id (all episodes form group 0 when no groups are given).
    pub group: i64,
    /// Failure episodes in the group.
    pub available_pos: usize,
    /// Success episodes in the group.
    pub available_neg: usize,
    /// Failure episodes drawn.
    pub n_pos: usize,
    /// Success episodes drawn.
    pub n_neg: usize,
}

/// The result of [`balanced_sample`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BalancedSample {
    /// The selected episodes (indices into the per-episode arrays), ascending.
    pub episodes: Vec<usize>,
    /// One entry per group, in ascending group id.
    pub counts: Vec<GroupCount>,
}

/// The AUROC with its bootstrap CI, as printed by `distal auroc`:
/// `{"auroc": …, "ci95": [lo, hi], "n_pos": …, "n_neg": …}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AurocReport {
    /// The point estimate on all (selected) items.
    pub auroc: f64,
    /// The 2.5th and 97.5th percentiles of the bootstrap AUROCs.
    pub ci95: [f64; 2],
    /// Positive (failure) items: episodes for a per-trajectory AUROC, frames
    /// for a per-timestep or per-item AUROC.
    pub n_pos: usize,
    /// Negative (success) items, counted like `n_pos`.
    pub n_neg: usize,
    /// Per-group counts of the balanced sampling; absent (and not serialised)
    /// without balancing.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub balance: Option<Vec<GroupCount>>,
}

/// Per-frame inputs of [`auroc_report`].
#[derive(Debug, Clone, Copy)]
pub struct FrameData<'a> {
    /// One score per frame (or item); higher means more likely to fail.
    pub scores: &'a [f64],
    /// One label per frame; `true` marks a failure (the positive class).
    pub failure: &'a [bool],
    /// Optional episode id per frame (contiguous runs, as LeRobot's
    /// `episode_index`). Without it every frame is its own item.
    pub episode_ids: Option<&'a [i64]>,
    /// Optional group id per frame (for example the task or benchmark
    /// column), constant within an episode; used by balanced sampling only.
    pub group_ids: Option<&'a [i64]>,
}

impl<'a> FrameData<'a> {
    /// Plain items: scores and failure labels, no episodes, no groups.
    pub fn new(scores: &'a [f64], failure: &'a [bool]) -> Self {
        Self {
            scores,
            failure,
            episode_ids: None,
            group_ids: None,
        }
    }

    /// Sets (or clears) the per-frame episode ids.
    pub fn with_episodes(mut self, episode_ids: Option<&'a [i64]>) -> Self {
        self.episode_ids = episode_ids;
        self
    }

    /// Sets (or clears) the per-frame group ids for balanced sampling.
    pub fn with_groups(mut self, group_ids: Option<&'a [i64]>) -> Self {
        self.group_ids = group_ids;
        self
    }
}

/// A label value as read from a `.npy` (bool, any integer or float type):
/// 1 is a failure, 0 a success, anything else is invalid.
pub trait FailureLabel: Copy + fmt::Display {
    /// `Some(true)` for 1, `Some(false)` for 0, `None` otherwise.
    fn to_failure(self) -> Option<bool>;
}

impl FailureLabel for bool {
    fn to_failure(self) -> Option<bool> {
        Some(self)
    }
}

macro_rules! failure_label_int {
    ($($t:ty),*) => {$(
        impl FailureLabel for $t {
            fn to_failure(self) -> Option<bool> {
                match self {
                    0 => Some(false),
                    1 => Some(true),
                    _ => None,
                }
            }
        }
    )*};
}
failure_label_int!(u8, u16, u32, u64, i8, i16, i32, i64, usize, isize);

macro_rules! failure_label_float {
    ($($t:ty),*) => {$(
        impl FailureLabel for $t {
            fn to_failure(self) -> Option<bool> {
                if self == 1.0 {
                    Some(true)
                } else if self == 0.0 {
                    Some(false)
                } else {
                    None
                }
            }
        }
    )*};
}
failure_label_float!(f32, f64);

/// Turns numeric labels (as read from a `.npy`) into failure flags: 1 is a
/// failure, 0 a success; anything else (2, 0.5, NaN, …) is an error naming
/// `what` and the position.
pub fn labels_from_numeric<T: FailureLabel>(what: &str, values: &[T]) -> Result<Vec<bool>> {
    values
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            v.to_failure().ok_or_else(|| {
                invalid(format!(
                    "{what}: label {v} at position {i} is neither 0 (success) nor 1 (failure)"
                ))
            })
        })
        .collect()
}

// ---------------------------------------------------------------------------
// The rank statistic.
// ---------------------------------------------------------------------------

/// Scores sorted once, with the boundaries of their tie groups, so that the
/// AUROC of any integer re-weighting of the items costs `O(n)`.
struct Ranked {
    /// Item indices in ascending score order.
    order: Vec<usize>,
    /// `order[ends[g - 1]..ends[g]]` (with `ends[-1] = 0`) hold equal scores.
    ends: Vec<usize>,
}

impl Ranked {
    /// Sorts finite scores.
    fn new(scores: &[f64]) -> Self {
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_unstable_by(|&a, &b| scores[a].total_cmp(&scores[b]));
        let mut ends = Vec::new();
        for k in 1..order.len() {
            // Finite values: `!=` is the tie test (-0.0 == 0.0, as in numpy).
            if scores[order[k]] != scores[order[k - 1]] {
                ends.push(k);
            }
        }
        if !order.is_empty() {
            ends.push(order.len());
        }
        Self { order, ends }
    }

    /// `(2U, W_pos, W_neg)` where item `i` counts `weight(i)` times.
    ///
    /// Within a tie group holding `p` positive and `q` negative weight, with
    /// `b` negative weight below it: `2U += 2·p·b + p·q`.
    fn twice_u(&self, failure: &[bool], weight: impl Fn(usize) -> u64) -> (u128, u64, u64) {
        let (mut twice_u, mut below_neg, mut w_pos) = (0u128, 0u64, 0u64);
        let mut start = 0;
        for &end in &self.ends {
            let (mut p, mut q) = (0u64, 0u64);
            for &i in &self.order[start..end] {
                let w = weight(i);
                if failure[i] {
                    p += w;
                } else {
                    q += w;
                }
            }
            twice_u += 2 * u128::from(p) * u128::from(below_neg) + u128::from(p) * u128::from(q);
            below_neg += q;
            w_pos += p;
            start = end;
        }
        (twice_u, w_pos, below_neg)
    }
}

/// `2U / (2 · W_pos · W_neg)`; `None` when a class is empty.
fn auc_from(twice_u: u128, w_pos: u64, w_neg: u64) -> Option<f64> {
    if w_pos == 0 || w_neg == 0 {
        return None;
    }
    let denom = 2 * u128::from(w_pos) * u128::from(w_neg);
    Some(twice_u as f64 / denom as f64)
}

fn check_same_len(what: &str, len: usize, scores_len: usize) -> Result<()> {
    if len != scores_len {
        return Err(invalid(format!(
            "{what} has {len} entries but scores has {scores_len}"
        )));
    }
    Ok(())
}

fn check_classes(what: &str, failure: &[bool]) -> Result<(usize, usize)> {
    let n_pos = failure.iter().filter(|&&f| f).count();
    let n_neg = failure.len() - n_pos;
    if n_pos == 0 {
        return Err(invalid(format!(
            "auroc: no failures (the positive class) among the {} {what}; AUROC needs both failures and successes",
            failure.len()
        )));
    }
    if n_neg == 0 {
        return Err(invalid(format!(
            "auroc: no successes (the negative class) among the {} {what}; AUROC needs both failures and successes",
            failure.len()
        )));
    }
    Ok((n_pos, n_neg))
}

fn check_scores(scores: &[f64], failure: &[bool]) -> Result<()> {
    check_same_len("failure labels", failure.len(), scores.len())?;
    if scores.is_empty() {
        return Err(invalid("auroc: scores is empty"));
    }
    check_finite("scores", scores)
}

/// AUROC of `scores` against `failure` labels, exactly as
/// `sklearn.metrics.roc_auc_score(failure, scores)`: the probability that a
/// random failure scores higher than a random success, ties counting ½.
///
/// Fails on length mismatch, empty input, NaN/inf, or when one class is empty.
pub fn auroc(scores: &[f64], failure: &[bool]) -> Result<f64> {
    check_scores(scores, failure)?;
    check_classes("items", failure)?;
    let (twice_u, p, q) = Ranked::new(scores).twice_u(failure, |_| 1);
    Ok(auc_from(twice_u, p, q).expect("both classes are present"))
}

/// One score per episode from its frame scores (`scores` laid out episode
/// after episode, as `layout`).
pub fn aggregate_episodes(
    scores: &[f64],
    layout: &EpisodeLayout,
    aggregate: Aggregation,
) -> Result<Vec<f64>> {
    layout.check_frames("scores", scores.len())?;
    check_finite("scores", scores)?;
    Ok(layout
        .ranges()
        .map(|r| aggregate.apply(&scores[r]))
        .collect())
}

/// One label per episode from per-frame labels, which must be constant
/// within each episode (an episode has one outcome).
pub fn episode_labels(failure: &[bool], layout: &EpisodeLayout) -> Result<Vec<bool>> {
    layout.check_frames("failure labels", failure.len())?;
    constant_per_episode("failure labels", failure, layout)
}

fn constant_per_episode<T: Copy + PartialEq + fmt::Debug>(
    what: &str,
    values: &[T],
    layout: &EpisodeLayout,
) -> Result<Vec<T>> {
    layout
        .ranges()
        .enumerate()
        .map(|(e, r)| {
            let first = values[r.start];
            match values[r.clone()].iter().position(|v| *v != first) {
                None => Ok(first),
                Some(k) => Err(invalid(format!(
                    "{what} differ within episode {e} (frames {}..{}): {:?} at frame {} but {:?} at frame {}",
                    r.start,
                    r.end,
                    first,
                    r.start,
                    values[r.start + k],
                    r.start + k
                ))),
            }
        })
        .collect()
}

/// Per-trajectory AUROC: frame scores aggregated per episode (mean or max),
/// each episode labelled with its (constant) frame label.
pub fn auroc_per_trajectory(
    scores: &[f64],
    failure: &[bool],
    layout: &EpisodeLayout,
    aggregate: Aggregation,
) -> Result<f64> {
    let ep_scores = aggregate_episodes(scores, layout, aggregate)?;
    let ep_failure = episode_labels(failure, layout)?;
    check_classes("episodes", &ep_failure)?;
    auroc(&ep_scores, &ep_failure)
}

/// Per-timestep AUROC: every frame scored on its own and labelled with its
/// episode's outcome. The labels must be constant within each episode.
pub fn auroc_per_timestep(scores: &[f64], failure: &[bool], layout: &EpisodeLayout) -> Result<f64> {
    layout.check_frames("scores", scores.len())?;
    episode_labels(failure, layout)?;
    auroc(scores, failure)
}

// ---------------------------------------------------------------------------
// Balanced sampling.
// ---------------------------------------------------------------------------

/// Draws `config.per_class` failure and `config.per_class` success episodes
/// from every group, seeded.
///
/// `episode_failure` holds one label per episode; `episode_groups` (one id
/// per episode) defines the groups, all episodes forming group 0 without it.
/// Groups are visited in ascending id; within a group and class the episodes
/// are shuffled (Fisher-Yates, ChaCha8 seeded with `seed`, one stream per
/// group and class) and the first `k` kept, where `k` follows
/// `config.shortfall`. The counts drawn and available are reported per group;
/// a group short of a class also logs a `tracing` warning.
pub fn balanced_sample(
    episode_failure: &[bool],
    episode_groups: Option<&[i64]>,
    config: &BalanceConfig,
    seed: u64,
) -> Result<BalancedSample> {
    if episode_failure.is_empty() {
        return Err(invalid("balanced sampling: no episodes"));
    }
    if config.per_class == 0 {
        return Err(invalid("balance.per_class must be at least 1"));
    }
    if let Some(g) = episode_groups
        && g.len() != episode_failure.len()
    {
        return Err(invalid(format!(
            "episode groups has {} entries but there are {} episodes",
            g.len(),
            episode_failure.len()
        )));
    }
    // group id -> (failure episodes, success episodes), in episode order.
    let mut pools: BTreeMap<i64, (Vec<usize>, Vec<usize>)> = BTreeMap::new();
    for (e, &f) in episode_failure.iter().enumerate() {
        let g = episode_groups.map_or(0, |g| g[e]);
        let entry = pools.entry(g).or_default();
        if f {
            entry.0.push(e);
        } else {
            entry.1.push(e);
        }
    }
    let n = config.per_class;
    let mut episodes = Vec::new();
    let mut counts = Vec::with_capacity(pools.len());
    for (gi, (group, (mut pos, mut neg))) in pools.into_iter().enumerate() {
        let (n_pos, n_neg) = match config.shortfall {
            Shortfall::TakeAvailable => (n.min(pos.len()), n.min(neg.len())),
            Shortfall::FillFromOther => {
                // The authors' rule, with successes first.
                let target = 2 * n;
                let mut s = n.min(neg.len());
                let f = (target - s).min(pos.len());
                s = (target - f).min(neg.len());
                (f, s)
            }
        };
        if n_pos < n || n_neg < n {
            tracing::debug!(
                group,
                available_failures = pos.len(),
                available_successes = neg.len(),
                drawn_failures = n_pos,
                drawn_successes = n_neg,
                "balanced sampling: group has fewer than {n} episodes of a class"
            );
        }
        for (stream, pool, k) in [
            (2 * gi as u64, &mut pos, n_pos),
            (2 * gi as u64 + 1, &mut neg, n_neg),
        ] {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(stream);
            // Partial Fisher-Yates: the first k entries are a uniform sample.
            for i in 0..k {
                let j = rng.random_range(i..pool.len());
                pool.swap(i, j);
            }
            episodes.extend_from_slice(&pool[..k]);
        }
        counts.push(GroupCount {
            group,
            available_pos: pos.len(),
            available_neg: neg.len(),
            n_pos,
            n_neg,
        });
    }
    episodes.sort_unstable();
    Ok(BalancedSample { episodes, counts })
}

// ---------------------------------------------------------------------------
// Bootstrap.
// ---------------------------------------------------------------------------

/// Most draws tried for one valid resample before giving up. A draw lacks a
/// class with probability at most about ½, so this is never reached in
/// practice.
const MAX_DRAWS_PER_RESAMPLE: usize = 1000;

/// Percentile-bootstrap 95% CI of [`auroc`] on `scores` and `failure`.
///
/// `units` groups the items into resampling units (episodes); every item of
/// a drawn unit enters the resample, so a per-timestep AUROC resamples whole
/// episodes. With `units = None` every item is its own unit. Each resample
/// draws as many units as there are, uniformly with replacement; a resample
/// that lacks a class is redrawn. Resample `b` uses ChaCha8 seeded with `seed`
/// on stream `b`, so the result does not depend on the thread count. Returns
/// `[p2.5, p97.5]` of the resampled AUROCs (numpy `linear` percentiles).
pub fn bootstrap_ci(
    scores: &[f64],
    failure: &[bool],
    units: Option<&EpisodeLayout>,
    config: &BootstrapConfig,
    seed: u64,
) -> Result<[f64; 2]> {
    check_scores(scores, failure)?;
    check_classes("items", failure)?;
    if !(1..=BootstrapConfig::MAX_RESAMPLES).contains(&config.n_resamples) {
        return Err(invalid(format!(
            "bootstrap.n_resamples must be in 1..={}, got {}",
            BootstrapConfig::MAX_RESAMPLES,
            config.n_resamples
        )));
    }
    let unit_of: Vec<usize> = match units {
        Some(layout) => {
            layout.check_frames("scores", scores.len())?;
            layout.episode_of_frames()
        }
        None => (0..scores.len()).collect(),
    };
    let n_units = units.map_or(scores.len(), EpisodeLayout::n_episodes);
    // Which classes each unit holds, to reject a resample before ranking it.
    let mut has = vec![(false, false); n_units];
    for (i, &u) in unit_of.iter().enumerate() {
        if failure[i] {
            has[u].0 = true;
        } else {
            has[u].1 = true;
        }
    }
    let ranked = Ranked::new(scores);
    let values: Vec<f64> = (0..config.n_resamples)
        .into_par_iter()
        .map(|b| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(b as u64);
            let mut counts = vec![0u64; n_units];
            for _ in 0..MAX_DRAWS_PER_RESAMPLE {
                counts.iter_mut().for_each(|c| *c = 0);
                let (mut pos, mut neg) = (false, false);
                for _ in 0..n_units {
                    let u = rng.random_range(0..n_units);
                    counts[u] += 1;
                    pos |= has[u].0;
                    neg |= has[u].1;
                }
                if pos && neg {
                    let (twice_u, p, q) = ranked.twice_u(failure, |i| counts[unit_of[i]]);
                    return auc_from(twice_u, p, q)
                        .ok_or_else(|| invalid("bootstrap: empty class"));
                }
            }
            Err(invalid(format!(
                "bootstrap: {MAX_DRAWS_PER_RESAMPLE} draws of resample {b} all lacked a class"
            )))
        })
        .collect::<Result<_>>()?;
    let p = percentiles(&values, &[2.5, 97.5])?;
    Ok([p[0], p[1]])
}

// ---------------------------------------------------------------------------
// The convenience entry point.
// ---------------------------------------------------------------------------

/// AUROC, bootstrap CI and class counts in one call, as `distal auroc
/// --scores S.npy --labels L.npy [--groups G.npy] [--aggregate mean|max]`.
///
/// * Without `data.episode_ids` every frame is an item: the plain
///   `roc_auc_score(failure, scores)`, bootstrapped over items.
/// * With episode ids and [`Level::Trajectory`], frames are aggregated per
///   episode with `config.aggregate` and the AUROC is over episodes.
/// * With episode ids and [`Level::Timestep`], the AUROC is over frames and
///   the bootstrap resamples whole episodes.
///
/// Labels (and group ids) must be constant within an episode. With
/// `config.balance`, episodes (or items, without episode ids) are first
/// drawn by [`balanced_sample`] per group of `data.group_ids`, and the
/// report carries the per-group counts. `n_pos`/`n_neg` count the items the
/// AUROC ranks (episodes or frames).
pub fn auroc_report(data: &FrameData<'_>, config: &AurocConfig) -> Result<AurocReport> {
    let FrameData {
        scores,
        failure,
        episode_ids,
        group_ids,
    } = *data;
    check_scores(scores, failure)?;
    if let Some(ids) = episode_ids {
        check_same_len("episode ids", ids.len(), scores.len())?;
    }
    if let Some(ids) = group_ids {
        check_same_len("group ids", ids.len(), scores.len())?;
    }
    let layout = match episode_ids {
        Some(ids) => EpisodeLayout::from_episode_ids(ids)?,
        None => EpisodeLayout::from_lengths(&vec![1; scores.len()])?,
    };
    let ep_failure = episode_labels(failure, &layout)?;
    let ep_groups = group_ids
        .map(|g| constant_per_episode("group ids", g, &layout))
        .transpose()?;

    // Balanced sampling selects whole episodes.
    let (layout, scores, failure, balance) = match &config.balance {
        None => (layout, scores.to_vec(), failure.to_vec(), None),
        Some(bal) => {
            let sample = balanced_sample(&ep_failure, ep_groups.as_deref(), bal, config.seed)?;
            let lengths: Vec<usize> = sample.episodes.iter().map(|&e| layout.len_of(e)).collect();
            let (mut s, mut f) = (Vec::new(), Vec::new());
            for &e in &sample.episodes {
                s.extend_from_slice(&scores[layout.range(e)]);
                f.extend_from_slice(&failure[layout.range(e)]);
            }
            if lengths.is_empty() {
                return Err(invalid("balanced sampling selected no episodes"));
            }
            (
                EpisodeLayout::from_lengths(&lengths)?,
                s,
                f,
                Some(sample.counts),
            )
        }
    };

    let per_item = episode_ids.is_none();
    let (items, labels, units) = if per_item || config.level == Level::Timestep {
        (scores, failure, if per_item { None } else { Some(&layout) })
    } else {
        let ep_scores = aggregate_episodes(&scores, &layout, config.aggregate)?;
        (ep_scores, episode_labels(&failure, &layout)?, None)
    };
    let what = if per_item || config.level == Level::Timestep {
        "frames"
    } else {
        "episodes"
    };
    let (n_pos, n_neg) = check_classes(what, &labels)?;
    let value = auroc(&items, &labels)?;
    let ci95 = bootstrap_ci(&items, &labels, units, &config.bootstrap, config.seed)?;
    Ok(AurocReport {
        auroc: value,
        ci95,
        n_pos,
        n_neg,
        balance,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_values() {
        // sklearn: roc_auc_score([0, 0, 1, 1], [0.1, 0.4, 0.35, 0.8]) = 0.75
        let a = auroc(&[0.1, 0.4, 0.35, 0.8], &[false, false, true, true]).unwrap();
        assert_eq!(a, 0.75);
        // All ties: 0.5.
        assert_eq!(
            auroc(&[1.0; 5], &[true, false, true, false, false]).unwrap(),
            0.5
        );
    }

    #[test]
    fn errors_name_the_problem() {
        let e = auroc(&[1.0, 2.0], &[false, false]).unwrap_err().to_string();
        assert!(e.contains("no failures"), "{e}");
        let e = auroc(&[1.0, 2.0], &[true, true]).unwrap_err().to_string();
        assert!(e.contains("no successes"), "{e}");
        let e = auroc(&[1.0, 2.0], &[true]).unwrap_err().to_string();
        assert!(e.contains("failure labels"), "{e}");
        assert!(matches!(
            auroc(&[1.0, f64::NAN], &[true, false]),
            Err(Error::NonFinite { .. })
        ));
        assert!(auroc(&[], &[]).is_err());
        let layout = EpisodeLayout::from_lengths(&[2, 1]).unwrap();
        let e = episode_labels(&[true, false, true], &layout)
            .unwrap_err()
            .to_string();
        assert!(e.contains("episode 0"), "{e}");
        assert!("median".parse::<Aggregation>().is_err());
        assert!(labels_from_numeric("labels", &[0.0, 2.0]).is_err());
        assert!(labels_from_numeric("labels", &[f64::NAN]).is_err());
        assert_eq!(
            labels_from_numeric("labels", &[1i64, 0, 1]).unwrap(),
            vec![true, false, true]
        );
        assert_eq!(
            labels_from_numeric("labels", &[1u8, 0]).unwrap(),
            vec![true, false]
        );
    }

    #[test]
    fn report_json_shape() {
        let scores = [0.1, 0.2, 0.9, 0.8, 0.5, 0.3];
        let failure = [false, false, true, true, true, false];
        let r = auroc_report(&FrameData::new(&scores, &failure), &AurocConfig::default()).unwrap();
        let json = serde_json::to_value(&r).unwrap();
        let keys: Vec<_> = json.as_object().unwrap().keys().cloned().collect();
        assert_eq!(keys.len(), 4, "{json}");
        for k in ["auroc", "ci95", "n_pos", "n_neg"] {
            assert!(json.get(k).is_some(), "{json}");
        }
        assert_eq!(r.auroc, 1.0);
        assert_eq!((r.n_pos, r.n_neg), (3, 3));
    }

    #[test]
    fn fill_from_other_matches_authors_rule() {
        // 3 failures, 40 successes, per_class 25: the authors' rule tops up to 3 + 40.
        let mut f = vec![true; 3];
        f.extend(vec![false; 40]);
        let cfg = BalanceConfig {
            per_class: 25,
            shortfall: Shortfall::FillFromOther,
        };
        let s = balanced_sample(&f, None, &cfg, 0).unwrap();
        assert_eq!((s.counts[0].n_pos, s.counts[0].n_neg), (3, 40));
        let s = balanced_sample(&f, None, &BalanceConfig::default(), 0).unwrap();
        assert_eq!((s.counts[0].n_pos, s.counts[0].n_neg), (3, 25));
    }
}
