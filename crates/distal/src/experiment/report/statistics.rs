//! The report's statistics: success rates over training runs × test
//! episodes with two-way bootstrap intervals, each policy's Table III row, the paired comparisons of the
//! claims, the labels' summaries and the mean AUROCs.

use std::collections::BTreeMap;

use distal_core::compare::{
    self, BootstrapSpec, DEFAULT_ALPHA, DEFAULT_POWER, Outcomes, PairedDifference,
};
use serde::{Deserialize, Serialize};

use crate::experiment::config::ExperimentConfig;
use crate::experiment::outputs::{
    AurocCell, EvalEpisode, EvalFile, LabelBrief, LabelFile, PolicyResult, SuccessStat,
    head_tail_means,
};
use crate::pipeline::detect::DetectorId;
use crate::pipeline::frames::FrameStore;
use crate::pipeline::rollout::VariantRecord;

impl SuccessStat {
    /// The success of a grid of training runs × episodes (`None` when it
    /// has no episode): the grid mean with the two-way bootstrap's 95%
    /// percentile interval (`distal_core::compare::success`: runs and
    /// episodes resampled; episodes only with one training run).
    pub fn of_outcomes<K>(o: &Outcomes<K>, spec: &BootstrapSpec) -> Option<Self> {
        let e = compare::success(o, spec).ok()?;
        Some(Self {
            mean: e.mean,
            ci95: e.ci,
            per_seed: o.seed_means(),
            episodes: o.n_episodes(),
        })
    }

    /// The statistic of no episode at all.
    fn empty() -> Self {
        Self {
            mean: 0.0,
            ci95: [0.0, 0.0],
            per_seed: Vec::new(),
            episodes: 0,
        }
    }
}

/// The bootstrap of the report's success rates and comparisons.
fn spec(cfg: &ExperimentConfig) -> BootstrapSpec {
    BootstrapSpec {
        seed: cfg.seed,
        ..BootstrapSpec::default()
    }
}

/// Success of one policy on the test episodes that `keep` admits, over its
/// training runs × those episodes.
pub fn success_of(
    eval: &EvalFile,
    cfg: &ExperimentConfig,
    keep: impl Fn(&EvalEpisode) -> bool,
) -> SuccessStat {
    test_outcomes(&eval.episodes, keep)
        .ok()
        .and_then(|o| SuccessStat::of_outcomes(&o, &spec(cfg)))
        .unwrap_or_else(SuccessStat::empty)
}

/// One policy's row of Table III from its evaluation.
pub fn policy_result(eval: &EvalFile, cfg: &ExperimentConfig) -> PolicyResult {
    let per_task = cfg
        .tasks
        .iter()
        .map(|t| (t.clone(), success_of(eval, cfg, |e| e.variant == *t)))
        .collect();
    let per_perturbation = if cfg.eval.perturbed {
        cfg.perturbations
            .iter()
            .map(|k| (k.clone(), success_of(eval, cfg, |e| e.is_perturbed_with(k))))
            .collect()
    } else {
        BTreeMap::new()
    };
    PolicyResult {
        guidance: eval.guidance,
        sweep: eval.sweep.clone(),
        per_task,
        per_perturbation,
        clean: success_of(eval, cfg, |e| !e.is_perturbed()),
        perturbed: cfg
            .eval
            .perturbed
            .then(|| success_of(eval, cfg, |e| e.is_perturbed())),
        all: success_of(eval, cfg, |_| true),
    }
}

/// The summary of labels `f` of the frames of `store`.
pub fn label_brief(f: &LabelFile, store: &FrameStore) -> LabelBrief {
    // 0 for no frames (a float sum of nothing is -0).
    let mean = |s: &[f64]| {
        if s.is_empty() {
            0.0
        } else {
            s.iter().sum::<f64>() / s.len() as f64
        }
    };
    let ep = store.layout.episode_of_frames();
    let mut r = [Vec::new(), Vec::new()];
    let mut p = [Vec::new(), Vec::new()];
    for (t, &e) in ep.iter().enumerate() {
        let k = usize::from(!store.episodes[e].success);
        r[k].push(f.rewards[t]);
        p[k].push(if f.labels[t] { 1.0 } else { 0.0 });
    }
    let mae = f
        .values
        .iter()
        .zip(&f.returns)
        .map(|(v, g)| (v - g).abs())
        .sum::<f64>()
        / f.values.len().max(1) as f64;
    LabelBrief {
        summary: f.summary.clone(),
        value_loss: head_tail_means(&f.losses).into(),
        value_mae: mae,
        validation: f.validation.clone(),
        mean_reward: [mean(&r[0]), mean(&r[1])],
        positive_fraction: [mean(&p[0]), mean(&p[1])],
    }
}

/// The AUROC levels, in table order.
pub const LEVELS: [&str; 3] = ["trajectory_mean", "trajectory_max", "timestep"];

/// Mean AUROC over the columns, per detector and level (`None` where no
/// column has one).
pub fn mean_aurocs(cells: &[AurocCell]) -> BTreeMap<String, BTreeMap<String, Option<f64>>> {
    let mut out: BTreeMap<String, BTreeMap<String, Option<f64>>> = BTreeMap::new();
    for det in DetectorId::ALL {
        let det = det.to_string();
        for level in LEVELS {
            let v: Vec<f64> = cells
                .iter()
                .filter(|c| c.detector == det && c.level == level)
                .filter_map(|c| c.report.as_ref().ok().map(|r| r.auroc))
                .collect();
            let m = (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
            out.entry(det.clone())
                .or_default()
                .insert(level.to_string(), m);
        }
    }
    out
}

/// The paired comparisons behind the success claims, `A − B`.
pub const COMPARISONS: [(&str, &str); 4] = [
    ("distal", "base"),
    ("distal", "recap"),
    ("recap", "base"),
    ("distal", "sft"),
];

/// One paired comparison of two policies on the test episodes of a scope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// The first policy.
    pub a: String,
    /// The second policy.
    pub b: String,
    /// Which test episodes: `all`, `clean` or `perturbed`.
    pub scope: String,
    /// `A − B` with its paired bootstrap CI (one episode resample shared by
    /// both, as `distal_core::compare::paired_difference`), or None when it
    /// could not be computed (`error` says why).
    pub difference: Option<PairedDifference>,
    /// The smallest true difference these counts detect at α = 0.05 with
    /// 80% power (`(z_0.975 + z_0.8) · SE`); None when the SE is 0 (the
    /// outcomes agree on every shared episode).
    pub mde: Option<f64>,
    /// Why the comparison is missing.
    pub error: Option<String>,
}

/// The MDE of `d`, or None when its SE is 0 (the two grids agree on every
/// shared episode, so the bootstrap has nothing to say about differences).
fn mde_of(d: &PairedDifference) -> Option<f64> {
    if d.se > 0.0 {
        d.minimum_detectable_difference(DEFAULT_ALPHA, DEFAULT_POWER)
            .ok()
    } else {
        None
    }
}

/// The test-seed outcomes of `episodes` that `keep` admits, as a grid of
/// training runs (`train_seed`) × episodes keyed by (variant, episode
/// seed), the episodes in training run 0's order. Every run must have
/// played the same episodes (an error names the first that one did not).
fn test_outcomes(
    episodes: &[EvalEpisode],
    keep: impl Fn(&EvalEpisode) -> bool,
) -> distal_core::Result<Outcomes<(String, u64)>> {
    let eps: Vec<&EvalEpisode> = episodes.iter().filter(|e| e.seed >= 1 && keep(e)).collect();
    let runs = eps.iter().map(|e| e.train_seed + 1).max().unwrap_or(1);
    let key = |e: &EvalEpisode| (e.variant.clone(), e.episode_seed);
    let keys: Vec<(String, u64)> = eps
        .iter()
        .filter(|e| e.train_seed == 0)
        .map(|e| key(e))
        .collect();
    let at: std::collections::HashMap<&(String, u64), usize> =
        keys.iter().enumerate().map(|(i, k)| (k, i)).collect();
    let mut rows = vec![vec![None; keys.len()]; runs];
    for e in &eps {
        let k = key(e);
        let Some(&i) = at.get(&k) else {
            return Err(distal_core::Error::Invalid(format!(
                "training run {} played episode {k:?}, which run 0 did not",
                e.train_seed
            )));
        };
        rows[e.train_seed][i] = Some(e.success);
    }
    let rows = rows
        .into_iter()
        .enumerate()
        .map(|(j, row)| {
            row.into_iter()
                .zip(&keys)
                .map(|(v, k)| {
                    v.ok_or_else(|| {
                        distal_core::Error::Invalid(format!(
                            "training run {j} did not play episode {k:?}"
                        ))
                    })
                })
                .collect::<distal_core::Result<Vec<bool>>>()
        })
        .collect::<distal_core::Result<Vec<_>>>()?;
    Outcomes::from_bools(keys, &rows)
}

/// The paired comparison `A − B` of two evaluations' episodes: the test
/// episodes that `keep` admits.
fn paired(
    (a, ea): (&str, &[EvalEpisode]),
    (b, eb): (&str, &[EvalEpisode]),
    scope: &str,
    keep: EpisodeFilter,
    spec: &BootstrapSpec,
) -> Comparison {
    let d = test_outcomes(ea, keep)
        .and_then(|oa| Ok((oa, test_outcomes(eb, keep)?)))
        .and_then(|(oa, ob)| compare::paired_difference(&oa, &ob, spec));
    let (difference, mde, error) = match d {
        Ok(d) => {
            let mde = mde_of(&d);
            (Some(d), mde, None)
        }
        Err(e) => (None, None, Some(e.to_string())),
    };
    Comparison {
        a: a.into(),
        b: b.into(),
        scope: scope.into(),
        difference,
        mde,
        error,
    }
}

/// Which evaluation episodes a scope keeps.
type EpisodeFilter = fn(&EvalEpisode) -> bool;

/// Every comparison of [`COMPARISONS`] whose two policies were evaluated,
/// over all test episodes, the clean ones and (when evaluated) the
/// perturbed ones.
pub fn comparisons(evals: &[EvalFile], cfg: &ExperimentConfig) -> Vec<Comparison> {
    let spec = spec(cfg);
    let find = |name: &str| evals.iter().find(|e| e.policy == name);
    let mut scopes: Vec<(&str, EpisodeFilter)> = vec![
        ("all", |_| true),
        ("clean", |e: &EvalEpisode| !e.is_perturbed()),
    ];
    if cfg.eval.perturbed {
        scopes.push(("perturbed", |e: &EvalEpisode| e.is_perturbed()));
    }
    let mut out = Vec::new();
    for (a, b) in COMPARISONS {
        let (Some(ea), Some(eb)) = (find(a), find(b)) else {
            continue;
        };
        for &(scope, keep) in &scopes {
            out.push(paired(
                (a, &ea.episodes),
                (b, &eb.episodes),
                scope,
                keep,
                &spec,
            ));
        }
    }
    out
}

/// For each conditioned policy evaluated with the negative prompt too: its
/// test episodes prompted "Advantage: positive" − the same episodes
/// prompted "Advantage: negative" (`a` = `NAME:positive`, `b` =
/// `NAME:negative`, scope `all`).
pub fn conditioning_gaps(evals: &[EvalFile], cfg: &ExperimentConfig) -> Vec<Comparison> {
    let spec = spec(cfg);
    evals
        .iter()
        .filter(|e| e.conditioned && !e.negative.is_empty())
        .map(|e| {
            paired(
                (&format!("{}:positive", e.policy), &e.episodes),
                (&format!("{}:negative", e.policy), &e.negative),
                "all",
                |_| true,
                &spec,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(
        seed: usize,
        train_seed: usize,
        variant: &str,
        episode_seed: u64,
        success: bool,
    ) -> EvalEpisode {
        EvalEpisode {
            seed,
            train_seed,
            guidance: 1.0,
            variant: variant.into(),
            episode_seed,
            success,
        }
    }

    #[test]
    fn outcomes_are_runs_by_shared_episodes() {
        // Two runs, three test episodes (the held-out seed 0 is left out),
        // listed out of order.
        let eps = vec![
            ep(0, 0, "a", 9, true),
            ep(1, 1, "a", 2, true),
            ep(1, 0, "a", 1, true),
            ep(1, 0, "a", 2, false),
            ep(2, 0, "b", 3, false),
            ep(1, 1, "a", 1, false),
            ep(2, 1, "b", 3, true),
        ];
        let o = test_outcomes(&eps, |_| true).unwrap();
        assert_eq!(o.n_seeds(), 2);
        assert_eq!(o.n_episodes(), 3);
        assert_eq!(o.seed_means(), vec![1.0 / 3.0, 2.0 / 3.0]);
        let o = test_outcomes(&eps, |e| e.variant == "b").unwrap();
        assert_eq!(o.seed_means(), vec![0.0, 1.0]);
        // A run that misses an episode is an error naming it.
        let e = test_outcomes(&eps[..6], |_| true).unwrap_err().to_string();
        assert!(e.contains("training run 1 did not play episode"), "{e}");
        // The report's statistic: the grid mean with a bootstrap interval
        // around it, per-run rates, the episode count.
        let cfg = ExperimentConfig::tiny();
        let file = EvalFile {
            policy: "p".into(),
            conditioned: false,
            sweep: Vec::new(),
            guidance: 1.0,
            episodes: eps,
            negative: Vec::new(),
        };
        let s = success_of(&file, &cfg, |_| true);
        assert!((s.mean - 0.5).abs() < 1e-12);
        assert!(s.ci95[0] <= 0.5 && 0.5 <= s.ci95[1] && s.ci95[1] <= 1.0);
        assert_eq!(s.episodes, 3);
        assert_eq!(s.per_seed.len(), 2);
        let none = success_of(&file, &cfg, |e| e.variant == "c");
        assert_eq!((none.episodes, none.per_seed.len()), (0, 0));
    }
}
