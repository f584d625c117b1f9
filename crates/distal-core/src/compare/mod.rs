//! Statistics that can tell policies apart: success rates and paired
//! differences over a crossed design of training seeds × evaluation
//! episodes, with two-way bootstrap CIs and minimum detectable differences.
//! `docs/METHOD.md` ("Comparing policies") states the same for users.
//!
//! # The design
//!
//! A policy `P` is trained `S_P` times (training seeds; a base policy may have
//! one), and **every training seed of every policy is evaluated on the same
//! list of `E` episodes** (same task variant and episode seed). The outcomes
//! form a grid `y_P[s][e]` (1 = success), held by [`Outcomes`], which also
//! carries the episode keys (e.g. `(variant, episode_seed)`) so that two
//! policies can be checked to share their episodes. A statistic for a
//! subset of episodes (one task, the clean variants, one perturbation kind)
//! is the same statistic on [`Outcomes::select`].
//!
//! Seeds and episodes are *crossed* (each seed sees each episode), and both
//! are random samples: a new training run and a new episode would each give
//! another number. So the bootstrap resamples both levels.
//!
//! # Success of one policy ([`success`])
//!
//! * Point estimate: the grid mean `ȳ = (1 / (S·E)) Σ_s Σ_e y[s][e]`.
//! * Two-way (crossed, "pigeonhole") bootstrap: replicate `b` draws `S` seed
//!   indices with replacement and, independently, `E` episode indices with
//!   replacement, and takes the mean over the resampled grid,
//!   `ȳ*_b = (1 / (S·E)) Σ_i Σ_j y[s*_i][e*_j]` ([`replicate_mean`]).
//! * CI: the percentile interval of the `B` replicates at `level` — the
//!   numpy-`linear` percentiles `100·(1 − level)/2` and `100·(1 + level)/2`
//!   ([`summarize_replicates`]). SE: the replicates' standard deviation
//!   (`ddof = 1`).
//! * With `S = 1` the seed level is degenerate (every resample is the same
//!   seed): the CI then covers episode-to-episode variation only, not
//!   training-seed variation, and [`SuccessEstimate::seed_level_degenerate`]
//!   says so.
//!
//! # Paired difference of two policies ([`paired_difference`])
//!
//! * Point estimate: `D = ȳ_A − ȳ_B` (each policy's grid mean).
//! * Replicate `b` draws **one** episode resample `e*`, shared by A and B
//!   (the pairing: an episode that is hard for A is hard for B, and that
//!   common part cancels), and **independent** seed resamples `s*_A` (of
//!   `S_A`) and `s*_B` (of `S_B`), since training runs of different methods
//!   are independent: `D*_b = ȳ_A[s*_A, e*] − ȳ_B[s*_B, e*]`
//!   ([`replicate_difference`]).
//! * CI and SE as for [`success`]. A and B must hold the same set of episode
//!   keys (B is re-ordered to A's order; any key in one but not the other
//!   is an error naming it).
//! * `p_value` (two-sided, [`percentile_p_value`]): the achieved significance
//!   level of the percentile interval, `p = min(1, 2·min(#{D* ≤ 0},
//!   #{D* ≥ 0}) / B)`: the interval at level `1 − α` excludes 0 exactly when
//!   `p < α` (up to the interpolation between two order statistics). It is
//!   the test dual to the percentile CI, as well founded as that interval and
//!   no better: it is not a permutation test, and its resolution is `2/B`
//!   (`p = 0` means "below `2/B`").
//!
//! # Minimum detectable difference
//!
//! At the comparison's own counts ([`PairedDifference::minimum_detectable_difference`]):
//!
//! ```text
//! MDE = (z_{1−α/2} + z_{power}) · SE_diff        (α = 0.05, power = 0.8: 2.8016 · SE_diff)
//! ```
//!
//! with `SE_diff` the paired bootstrap SE and `z` the normal quantile
//! ([`normal_quantile`]): a true difference of `MDE` is found significant at
//! level α (two-sided) with probability `power`, under a normal
//! approximation with that SE.
//!
//! For planning, before any run ([`planned_difference_se`],
//! [`planned_minimum_detectable_difference`]), the SE comes from a
//! random-effects model of the grid ([`PlanningAssumptions`]): both policies
//! succeed with probability `p` (so an outcome's variance is `v = p(1 − p)`);
//! a training seed's own success rate varies around `p` with variance `τ²`
//! (`seed_variance`); two evaluations of the same episode by different
//! training runs (of the same or of the other policy) have correlation `ρ`
//! (`episode_correlation`), and different episodes are independent. Then
//!
//! ```text
//! Var(D) = (1/S_A + 1/S_B) · [ τ²·(1 − 1/E) + v·(1 − ρ)/E ]
//! ```
//!
//! (exact under that model; the derivation sums the covariances
//! `Cov(y[s][e], y[s][e']) = τ²`, `Cov(y[s][e], y[s'][e]) = ρv` and
//! `Var y = v` over both grids, and the cross-policy `Cov = ρv` on shared
//! episodes; `tools/fixtures/gen_compare.py` checks it against the brute-force
//! sum). Consistency requires `0 ≤ ρ ≤ 1` and `τ² ≤ v·(1 − ρ)`. Two limits
//! show what it says: with one seed each and `τ² = ρ = 0` it is `2v/E`, two
//! independent binomial proportions; as `E → ∞` it is `τ²(1/S_A + 1/S_B)`,
//! the training-seed noise that no number of episodes removes.
//!
//! # Caveats
//!
//! * The two-way bootstrap is slightly conservative for crossed designs (its
//!   variance counts the seed × episode interaction at both levels; Owen,
//!   "The pigeonhole bootstrap", Ann. Appl. Stat. 2007). With few seeds
//!   (3) the percentile interval of the seed level is itself coarse (three
//!   values can be resampled in only 10 distinct ways). Both are stated in
//!   the tests' coverage check (`tests/compare.rs`).
//! * A policy with one training seed contributes no seed variance to a
//!   difference: the CI of `DistAL − base` covers DistAL's seeds and the
//!   episodes, not what another base training run would have done.
//!
//! # Determinism
//!
//! Replicate `b` uses `ChaCha8Rng::seed_from_u64(seed)` on stream `b`
//! (as [`crate::auroc::bootstrap_ci`]); [`success`] draws the `S` seed
//! indices, then the `E` episode indices; [`paired_difference`] draws the
//! `E` episode indices, then `S_A`, then `S_B` seed indices. Results are
//! identical for a given seed whatever the thread count.
//!
//! # Bad input
//!
//! Empty grids, a seed row whose length is not the number of episode keys,
//! duplicate episode keys, non-finite values, a `level` outside (0, 1), `B`
//! outside [[`MIN_RESAMPLES`], [`MAX_RESAMPLES`]], `α` or `power` outside
//! (0, 1) and inconsistent planning assumptions are
//! [`Error::Invalid`](crate::Error::Invalid)
//! errors naming the argument; nothing here panics.

mod quantile;

use std::collections::{HashMap, HashSet};
use std::fmt::Debug;
use std::hash::Hash;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, check_finite, invalid};
use crate::stats::percentiles;

pub use quantile::{normal_quantile, student_t_quantile, student_t_two_sided};

/// Default confidence level of the intervals.
pub const DEFAULT_LEVEL: f64 = 0.95;
/// Default number of bootstrap replicates.
pub const DEFAULT_RESAMPLES: usize = 2000;
/// Fewest replicates accepted (the SE needs two).
pub const MIN_RESAMPLES: usize = 2;
/// Most replicates accepted (50 × the default; more buys nothing measurable).
pub const MAX_RESAMPLES: usize = 100_000;
/// Default two-sided significance level of the minimum detectable difference.
pub const DEFAULT_ALPHA: f64 = 0.05;
/// Default power of the minimum detectable difference.
pub const DEFAULT_POWER: f64 = 0.8;

/// How to bootstrap: confidence level, number of replicates, RNG seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BootstrapSpec {
    /// Confidence level of the percentile interval, in (0, 1) (default 0.95).
    pub level: f64,
    /// Number of replicates `B`, in [`MIN_RESAMPLES`]..=[`MAX_RESAMPLES`]
    /// (default 2000).
    pub n_resamples: usize,
    /// Seed of the ChaCha8 streams (default 0).
    pub seed: u64,
}

impl Default for BootstrapSpec {
    fn default() -> Self {
        Self {
            level: DEFAULT_LEVEL,
            n_resamples: DEFAULT_RESAMPLES,
            seed: 0,
        }
    }
}

impl BootstrapSpec {
    /// Fails unless `level` is in (0, 1) and `n_resamples` in range.
    pub fn check(&self) -> Result<()> {
        check_level(self.level)?;
        if !(MIN_RESAMPLES..=MAX_RESAMPLES).contains(&self.n_resamples) {
            return Err(invalid(format!(
                "bootstrap.n_resamples = {} is outside [{MIN_RESAMPLES}, {MAX_RESAMPLES}]",
                self.n_resamples
            )));
        }
        Ok(())
    }
}

fn check_level(level: f64) -> Result<()> {
    if level > 0.0 && level < 1.0 {
        Ok(())
    } else {
        Err(invalid(format!(
            "bootstrap.level = {level} is outside the open interval (0, 1)"
        )))
    }
}

// ---------------------------------------------------------------------------
// The outcome grid.
// ---------------------------------------------------------------------------

/// One policy's outcomes: `n_seeds` training seeds × the episodes named by
/// `episodes` (distinct keys), stored seed after seed.
///
/// `K` is whatever identifies an evaluation episode for the caller, e.g.
/// `(String, u64)` for (variant, episode seed).
#[derive(Debug, Clone, PartialEq)]
pub struct Outcomes<K> {
    episodes: Vec<K>,
    n_seeds: usize,
    values: Vec<f64>,
}

impl<K: Clone + Eq + Hash + Debug> Outcomes<K> {
    /// Success/failure outcomes: `per_seed[s][e]` is training seed `s` on
    /// episode `episodes[e]`.
    ///
    /// Fails on no seeds, no episodes, duplicate keys, or a seed row whose
    /// length differs from `episodes.len()` (the message names the seed).
    pub fn from_bools<R: AsRef<[bool]>>(episodes: Vec<K>, per_seed: &[R]) -> Result<Self> {
        let rows: Vec<Vec<f64>> = per_seed
            .iter()
            .map(|r| r.as_ref().iter().map(|&b| f64::from(u8::from(b))).collect())
            .collect();
        Self::from_values(episodes, &rows)
    }

    /// Real-valued outcomes (e.g. a per-episode score); as
    /// [`from_bools`](Self::from_bools), and every value must be finite.
    pub fn from_values<R: AsRef<[f64]>>(episodes: Vec<K>, per_seed: &[R]) -> Result<Self> {
        if per_seed.is_empty() {
            return Err(invalid(
                "outcomes: no training seeds (need at least one row)",
            ));
        }
        if episodes.is_empty() {
            return Err(invalid(
                "outcomes: no episodes (the episode key list is empty)",
            ));
        }
        let mut seen = HashSet::with_capacity(episodes.len());
        if let Some(dup) = episodes.iter().find(|k| !seen.insert(*k)) {
            return Err(invalid(format!(
                "outcomes: episode key {dup:?} appears twice"
            )));
        }
        let n = episodes.len();
        let mut values = Vec::with_capacity(n * per_seed.len());
        for (s, row) in per_seed.iter().enumerate() {
            let row = row.as_ref();
            if row.len() != n {
                return Err(invalid(format!(
                    "outcomes: training seed {s} has {} outcomes, expected {n} (one per episode key)",
                    row.len()
                )));
            }
            check_finite(&format!("outcomes of training seed {s}"), row)?;
            values.extend_from_slice(row);
        }
        Ok(Self {
            episodes,
            n_seeds: per_seed.len(),
            values,
        })
    }

    /// The episodes for which `keep` is true, in their order (for a task, a
    /// perturbation kind, the clean variants…). Fails if none is kept.
    pub fn select(&self, mut keep: impl FnMut(&K) -> bool) -> Result<Self> {
        let cols: Vec<usize> = (0..self.episodes.len())
            .filter(|&e| keep(&self.episodes[e]))
            .collect();
        if cols.is_empty() {
            return Err(invalid("outcomes: the selection keeps no episode"));
        }
        Ok(self.with_columns(&cols))
    }

    /// Re-ordered to the given episode order (`order` must be exactly this
    /// grid's keys, in any order).
    fn aligned_to(&self, order: &[K]) -> Result<Self> {
        if order == self.episodes.as_slice() {
            return Ok(self.clone());
        }
        let index: HashMap<&K, usize> = self
            .episodes
            .iter()
            .enumerate()
            .map(|(i, k)| (k, i))
            .collect();
        let wanted: HashSet<&K> = order.iter().collect();
        let only_mine = self
            .episodes
            .iter()
            .find(|k| !wanted.contains(k))
            .map(|k| format!("; first only in B: {k:?}"))
            .unwrap_or_default();
        let mut cols = Vec::with_capacity(order.len());
        for k in order {
            match index.get(k) {
                Some(&i) => cols.push(i),
                None => {
                    return Err(invalid(format!(
                        "paired_difference: A and B were not evaluated on the same episodes \
                         (A has {}, B has {}; first only in A: {k:?}{only_mine})",
                        order.len(),
                        self.episodes.len()
                    )));
                }
            }
        }
        if cols.len() != self.episodes.len() {
            return Err(invalid(format!(
                "paired_difference: A and B were not evaluated on the same episodes \
                 (A has {}, B has {}{only_mine})",
                order.len(),
                self.episodes.len()
            )));
        }
        Ok(self.with_columns(&cols))
    }
}

impl<K: Clone> Outcomes<K> {
    fn with_columns(&self, cols: &[usize]) -> Self {
        let n = self.episodes.len();
        let mut values = Vec::with_capacity(cols.len() * self.n_seeds);
        for s in 0..self.n_seeds {
            values.extend(cols.iter().map(|&e| self.values[s * n + e]));
        }
        Self {
            episodes: cols.iter().map(|&e| self.episodes[e].clone()).collect(),
            n_seeds: self.n_seeds,
            values,
        }
    }
}

impl<K> Outcomes<K> {
    /// Number of training seeds `S`.
    pub fn n_seeds(&self) -> usize {
        self.n_seeds
    }

    /// Number of episodes `E`.
    pub fn n_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// The episode keys, in column order.
    pub fn episodes(&self) -> &[K] {
        &self.episodes
    }

    /// Outcome of training seed `seed` on episode column `episode`, if both
    /// are in range.
    pub fn get(&self, seed: usize, episode: usize) -> Option<f64> {
        (seed < self.n_seeds && episode < self.episodes.len())
            .then(|| self.values[seed * self.episodes.len() + episode])
    }

    /// The grid mean over all seeds and episodes.
    pub fn mean(&self) -> f64 {
        self.values.iter().sum::<f64>() / self.values.len() as f64
    }

    /// Mean over the episodes of each training seed (its success rate).
    pub fn seed_means(&self) -> Vec<f64> {
        self.values
            .chunks(self.episodes.len())
            .map(|row| row.iter().sum::<f64>() / row.len() as f64)
            .collect()
    }

    /// The key-free grid the bootstrap works on.
    fn grid(&self) -> Grid<'_> {
        Grid {
            values: &self.values,
            n_episodes: self.episodes.len(),
        }
    }
}

/// A seed-major grid of values (no keys, so it is `Sync` whatever `K` is).
#[derive(Clone, Copy)]
struct Grid<'a> {
    values: &'a [f64],
    n_episodes: usize,
}

impl Grid<'_> {
    /// `Σ_s c_s Σ_e d_e y[s][e] / (Σc · Σd)` for resample counts `c` (seeds)
    /// and `d` (episodes).
    fn weighted_mean(&self, seed_counts: &[u32], episode_counts: &[u32]) -> f64 {
        let n = self.n_episodes;
        let mut total = 0.0;
        for (s, &c) in seed_counts.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let row = &self.values[s * n..(s + 1) * n];
            let dot: f64 = row
                .iter()
                .zip(episode_counts)
                .map(|(y, &d)| y * f64::from(d))
                .sum();
            total += f64::from(c) * dot;
        }
        let n_s: u32 = seed_counts.iter().sum();
        let n_e: u32 = episode_counts.iter().sum();
        total / (f64::from(n_s) * f64::from(n_e))
    }
}

// ---------------------------------------------------------------------------
// Replicates from given index sets (the arithmetic the bootstrap runs).
// ---------------------------------------------------------------------------

fn counts_of(what: &str, indices: &[usize], n: usize) -> Result<Vec<u32>> {
    if indices.is_empty() {
        return Err(invalid(format!("{what}: no indices")));
    }
    let mut counts = vec![0u32; n];
    for &i in indices {
        let slot = counts
            .get_mut(i)
            .ok_or_else(|| invalid(format!("{what}: index {i} is out of range (there are {n})")))?;
        *slot += 1;
    }
    Ok(counts)
}

/// The mean of the grid resampled at seed rows `seeds` and episode columns
/// `episodes` (indices with repetition): `(1/(|s|·|e|)) Σ_i Σ_j y[s_i][e_j]`.
/// One bootstrap replicate of [`success`], for a caller (or a test) that
/// supplies its own resample. Fails on an empty or out-of-range index list.
pub fn replicate_mean<K>(y: &Outcomes<K>, seeds: &[usize], episodes: &[usize]) -> Result<f64> {
    let c = counts_of("replicate_mean: seed indices", seeds, y.n_seeds())?;
    let d = counts_of("replicate_mean: episode indices", episodes, y.n_episodes())?;
    Ok(y.grid().weighted_mean(&c, &d))
}

/// `replicate_mean(a, seeds_a, episodes) − replicate_mean(b, seeds_b,
/// episodes)`: one bootstrap replicate of [`paired_difference`], with the
/// episode resample shared. `a` and `b` must have their episodes in the same
/// column order (same count).
pub fn replicate_difference<K>(
    a: &Outcomes<K>,
    b: &Outcomes<K>,
    episodes: &[usize],
    seeds_a: &[usize],
    seeds_b: &[usize],
) -> Result<f64> {
    if a.n_episodes() != b.n_episodes() {
        return Err(invalid(format!(
            "replicate_difference: A has {} episodes, B has {}",
            a.n_episodes(),
            b.n_episodes()
        )));
    }
    let d = counts_of(
        "replicate_difference: episode indices",
        episodes,
        a.n_episodes(),
    )?;
    let ca = counts_of(
        "replicate_difference: seed indices of A",
        seeds_a,
        a.n_seeds(),
    )?;
    let cb = counts_of(
        "replicate_difference: seed indices of B",
        seeds_b,
        b.n_seeds(),
    )?;
    Ok(a.grid().weighted_mean(&ca, &d) - b.grid().weighted_mean(&cb, &d))
}

/// The percentile interval and standard error of a set of replicates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReplicateSummary {
    /// numpy-`linear` percentiles `100(1 − level)/2` and `100(1 + level)/2`.
    pub ci: [f64; 2],
    /// Standard deviation of the replicates, `ddof = 1`.
    pub se: f64,
}

/// [`ReplicateSummary`] of `replicates` (at least two, finite) at `level`.
pub fn summarize_replicates(replicates: &[f64], level: f64) -> Result<ReplicateSummary> {
    check_level(level)?;
    if replicates.len() < 2 {
        return Err(invalid(format!(
            "summarize_replicates: {} replicates, need at least 2",
            replicates.len()
        )));
    }
    check_finite("bootstrap replicates", replicates)?;
    let q = percentiles(
        replicates,
        &[100.0 * (1.0 - level) / 2.0, 100.0 * (1.0 + level) / 2.0],
    )?;
    let n = replicates.len() as f64;
    let mean = replicates.iter().sum::<f64>() / n;
    let ss: f64 = replicates.iter().map(|r| (r - mean) * (r - mean)).sum();
    Ok(ReplicateSummary {
        ci: [q[0], q[1]],
        se: (ss / (n - 1.0)).sqrt(),
    })
}

/// The two-sided achieved significance level of the percentile interval
/// for "the difference is 0": `min(1, 2·min(#{r ≤ 0}, #{r ≥ 0}) / B)`.
/// See the module docs for what it is and is not.
pub fn percentile_p_value(replicates: &[f64]) -> Result<f64> {
    if replicates.is_empty() {
        return Err(invalid("percentile_p_value: no replicates"));
    }
    check_finite("bootstrap replicates", replicates)?;
    let le = replicates.iter().filter(|&&r| r <= 0.0).count();
    let ge = replicates.iter().filter(|&&r| r >= 0.0).count();
    Ok((2.0 * le.min(ge) as f64 / replicates.len() as f64).min(1.0))
}

// ---------------------------------------------------------------------------
// The bootstrap.
// ---------------------------------------------------------------------------

/// Draws `n` indices in `0..n` and returns their counts.
fn draw_counts(rng: &mut ChaCha8Rng, n: usize) -> Vec<u32> {
    let mut counts = vec![0u32; n];
    for _ in 0..n {
        counts[rng.random_range(0..n)] += 1;
    }
    counts
}

/// The `spec.n_resamples` replicates `statistic(rng_b)`, replicate `b` on
/// stream `b` of `ChaCha8Rng::seed_from_u64(spec.seed)` (so the result does
/// not depend on the thread count).
fn bootstrap(spec: &BootstrapSpec, statistic: impl Fn(&mut ChaCha8Rng) -> f64 + Sync) -> Vec<f64> {
    (0..spec.n_resamples)
        .into_par_iter()
        .map(|b| {
            let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
            rng.set_stream(b as u64);
            statistic(&mut rng)
        })
        .collect()
}

/// One policy's success rate with its two-way bootstrap CI.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuccessEstimate {
    /// Grid mean over all seeds × episodes.
    pub mean: f64,
    /// Percentile interval at `level`.
    pub ci: [f64; 2],
    /// Bootstrap standard error.
    pub se: f64,
    /// Confidence level of `ci`.
    pub level: f64,
    /// Replicates behind `ci` and `se`.
    pub n_resamples: usize,
    /// Training seeds `S`.
    pub n_seeds: usize,
    /// Episodes `E`.
    pub n_episodes: usize,
    /// `S = 1`: the CI covers episodes only, not training seeds.
    pub seed_level_degenerate: bool,
}

/// The success rate of one policy with a crossed (seeds × episodes)
/// bootstrap CI and SE; see the module docs.
pub fn success<K>(outcomes: &Outcomes<K>, spec: &BootstrapSpec) -> Result<SuccessEstimate> {
    spec.check()?;
    let (n_s, n_e) = (outcomes.n_seeds(), outcomes.n_episodes());
    let grid = outcomes.grid();
    let replicates = bootstrap(spec, |rng| {
        let c = draw_counts(rng, n_s);
        let d = draw_counts(rng, n_e);
        grid.weighted_mean(&c, &d)
    });
    let summary = summarize_replicates(&replicates, spec.level)?;
    Ok(SuccessEstimate {
        mean: outcomes.mean(),
        ci: summary.ci,
        se: summary.se,
        level: spec.level,
        n_resamples: spec.n_resamples,
        n_seeds: n_s,
        n_episodes: n_e,
        seed_level_degenerate: n_s == 1,
    })
}

/// The paired difference `A − B` of two policies with its bootstrap CI, SE
/// and percentile p-value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedDifference {
    /// `mean_a − mean_b`.
    pub difference: f64,
    /// A's grid mean.
    pub mean_a: f64,
    /// B's grid mean.
    pub mean_b: f64,
    /// Percentile interval of the difference at `level`.
    pub ci: [f64; 2],
    /// Bootstrap standard error of the difference (`SE_diff`).
    pub se: f64,
    /// Two-sided achieved significance level of the percentile interval
    /// ([`percentile_p_value`]); resolution `2 / n_resamples`.
    pub p_value: f64,
    /// Confidence level of `ci`.
    pub level: f64,
    /// Replicates behind `ci`, `se` and `p_value`.
    pub n_resamples: usize,
    /// Training seeds of A.
    pub n_seeds_a: usize,
    /// Training seeds of B.
    pub n_seeds_b: usize,
    /// Shared episodes `E`.
    pub n_episodes: usize,
    /// A has one training seed: its seed variance is not in the CI.
    pub seed_level_degenerate_a: bool,
    /// B has one training seed: its seed variance is not in the CI.
    pub seed_level_degenerate_b: bool,
}

impl PairedDifference {
    /// `(z_{1−α/2} + z_power) · se`: the smallest true difference this
    /// comparison detects at two-sided level `alpha` with probability `power`
    /// ([`DEFAULT_ALPHA`], [`DEFAULT_POWER`] are the usual 0.05 and 0.8).
    pub fn minimum_detectable_difference(&self, alpha: f64, power: f64) -> Result<f64> {
        minimum_detectable_difference(self.se, alpha, power)
    }

    /// Whether the interval excludes 0 (the difference is "significant" at
    /// `1 − level`).
    pub fn excludes_zero(&self) -> bool {
        self.ci[0] > 0.0 || self.ci[1] < 0.0
    }
}

/// The paired difference `A − B`: one episode resample shared by both,
/// independent seed resamples; see the module docs. A and B must hold the
/// same episode keys (B may list them in another order; it is aligned to
/// A's). Fails, naming a key, when they differ.
pub fn paired_difference<K: Clone + Eq + Hash + Debug>(
    a: &Outcomes<K>,
    b: &Outcomes<K>,
    spec: &BootstrapSpec,
) -> Result<PairedDifference> {
    spec.check()?;
    let b = b.aligned_to(a.episodes())?;
    let (n_e, s_a, s_b) = (a.n_episodes(), a.n_seeds(), b.n_seeds());
    let (grid_a, grid_b) = (a.grid(), b.grid());
    let replicates = bootstrap(spec, |rng| {
        let d = draw_counts(rng, n_e);
        let ca = draw_counts(rng, s_a);
        let cb = draw_counts(rng, s_b);
        grid_a.weighted_mean(&ca, &d) - grid_b.weighted_mean(&cb, &d)
    });
    let summary = summarize_replicates(&replicates, spec.level)?;
    let (mean_a, mean_b) = (a.mean(), b.mean());
    Ok(PairedDifference {
        difference: mean_a - mean_b,
        mean_a,
        mean_b,
        ci: summary.ci,
        se: summary.se,
        p_value: percentile_p_value(&replicates)?,
        level: spec.level,
        n_resamples: spec.n_resamples,
        n_seeds_a: s_a,
        n_seeds_b: s_b,
        n_episodes: n_e,
        seed_level_degenerate_a: s_a == 1,
        seed_level_degenerate_b: s_b == 1,
    })
}

// ---------------------------------------------------------------------------
// Minimum detectable differences.
// ---------------------------------------------------------------------------

/// `z_{1−α/2} + z_power`, the multiplier of the SE in the MDE (2.8016 for
/// α = 0.05, power = 0.8).
pub fn mde_multiplier(alpha: f64, power: f64) -> Result<f64> {
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(invalid(format!(
            "minimum detectable difference: alpha = {alpha} is outside (0, 1)"
        )));
    }
    if !(power > 0.0 && power < 1.0) {
        return Err(invalid(format!(
            "minimum detectable difference: power = {power} is outside (0, 1)"
        )));
    }
    Ok(normal_quantile(1.0 - alpha / 2.0)? + normal_quantile(power)?)
}

/// `(z_{1−α/2} + z_power) · se` for a given standard error `se ≥ 0`.
pub fn minimum_detectable_difference(se: f64, alpha: f64, power: f64) -> Result<f64> {
    if !(se >= 0.0 && se.is_finite()) {
        return Err(invalid(format!(
            "minimum detectable difference: se = {se} must be finite and ≥ 0"
        )));
    }
    Ok(mde_multiplier(alpha, power)? * se)
}

/// What a plan assumes about a comparison `A − B` before it is run; see the
/// module docs for the model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlanningAssumptions {
    /// Success probability of both policies, in [0, 1] (e.g. the base's).
    pub p: f64,
    /// Shared evaluation episodes `E` (≥ 1).
    pub n_episodes: usize,
    /// Training seeds of A (≥ 1).
    pub n_seeds_a: usize,
    /// Training seeds of B (≥ 1).
    pub n_seeds_b: usize,
    /// `τ²`: variance of a training seed's own success rate around `p`
    /// (e.g. 0.05² when seeds differ by about ±5 points); in
    /// [0, p(1 − p)(1 − ρ)].
    pub seed_variance: f64,
    /// `ρ`: correlation of two training runs' outcomes on the same episode
    /// (how much episode difficulty is shared), in [0, 1].
    pub episode_correlation: f64,
}

/// The SE of `D = ȳ_A − ȳ_B` under [`PlanningAssumptions`]:
/// `√((1/S_A + 1/S_B)·[τ²(1 − 1/E) + p(1 − p)(1 − ρ)/E])`.
pub fn planned_difference_se(plan: &PlanningAssumptions) -> Result<f64> {
    let PlanningAssumptions {
        p,
        n_episodes,
        n_seeds_a,
        n_seeds_b,
        seed_variance: tau2,
        episode_correlation: rho,
    } = *plan;
    if !(0.0..=1.0).contains(&p) {
        return Err(invalid(format!("planning: p = {p} is outside [0, 1]")));
    }
    for (name, n) in [
        ("n_episodes", n_episodes),
        ("n_seeds_a", n_seeds_a),
        ("n_seeds_b", n_seeds_b),
    ] {
        if n == 0 {
            return Err(invalid(format!("planning: {name} must be at least 1")));
        }
    }
    if !(0.0..=1.0).contains(&rho) {
        return Err(invalid(format!(
            "planning: episode_correlation = {rho} is outside [0, 1]"
        )));
    }
    let v = p * (1.0 - p);
    let tau_max = v * (1.0 - rho);
    // A little slack so that a τ² computed as exactly v(1 − ρ) elsewhere passes.
    if !(tau2 >= 0.0 && tau2 <= tau_max * (1.0 + 1e-12)) {
        return Err(invalid(format!(
            "planning: seed_variance = {tau2} is outside [0, p(1 − p)(1 − ρ)] = [0, {tau_max}] \
             (an outcome's variance p(1 − p) must cover the seed and episode parts)"
        )));
    }
    let e = n_episodes as f64;
    let seeds = 1.0 / n_seeds_a as f64 + 1.0 / n_seeds_b as f64;
    let var = seeds * (tau2 * (1.0 - 1.0 / e) + v * (1.0 - rho) / e);
    Ok(var.max(0.0).sqrt())
}

/// `(z_{1−α/2} + z_power) · planned_difference_se(plan)`: the difference a
/// preset with these counts can be expected to detect.
pub fn planned_minimum_detectable_difference(
    plan: &PlanningAssumptions,
    alpha: f64,
    power: f64,
) -> Result<f64> {
    minimum_detectable_difference(planned_difference_se(plan)?, alpha, power)
}
