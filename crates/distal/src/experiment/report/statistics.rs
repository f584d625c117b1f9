//! The report's statistics: Student-t intervals of success rates over
//! seeds, each policy's Table III row, the paired comparisons of the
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
    /// From per-seed rates (and the episode count).
    pub fn from_rates(rates: Vec<f64>, episodes: usize) -> Self {
        let n = rates.len();
        let mean = rates.iter().sum::<f64>() / n.max(1) as f64;
        let half = if n >= 2 {
            let var = rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            // n ≥ 2 and the level is in (0, 1): the quantile exists.
            let t = compare::student_t_two_sided(0.95, (n - 1) as f64).unwrap_or(f64::NAN);
            t * (var / n as f64).sqrt()
        } else {
            0.0
        };
        Self {
            mean,
            ci95: [(mean - half).max(0.0), (mean + half).min(1.0)],
            per_seed: rates,
            episodes,
        }
    }
}

/// Success of one policy over the test seeds for the episodes `keep` admits.
pub fn success_of(
    eval: &EvalFile,
    seeds: usize,
    keep: impl Fn(&EvalEpisode) -> bool,
) -> SuccessStat {
    let mut rates = Vec::new();
    let mut total = 0;
    for s in 1..=seeds {
        let eps: Vec<_> = eval
            .episodes
            .iter()
            .filter(|e| e.seed == s && keep(e))
            .collect();
        if eps.is_empty() {
            continue;
        }
        total += eps.len();
        rates.push(eps.iter().filter(|e| e.success).count() as f64 / eps.len() as f64);
    }
    SuccessStat::from_rates(rates, total)
}

/// One policy's row of Table III from its evaluation.
pub fn policy_result(eval: &EvalFile, cfg: &ExperimentConfig) -> PolicyResult {
    let seeds = cfg.eval.seeds;
    let per_task = cfg
        .tasks
        .iter()
        .map(|t| (t.clone(), success_of(eval, seeds, |e| e.variant == *t)))
        .collect();
    let per_perturbation = if cfg.eval.perturbed {
        cfg.perturbations
            .iter()
            .map(|k| {
                (
                    k.clone(),
                    success_of(eval, seeds, |e| e.is_perturbed_with(k)),
                )
            })
            .collect()
    } else {
        BTreeMap::new()
    };
    PolicyResult {
        guidance: eval.guidance,
        sweep: eval.sweep.clone(),
        per_task,
        per_perturbation,
        clean: success_of(eval, seeds, |e| !e.is_perturbed()),
        perturbed: cfg
            .eval
            .perturbed
            .then(|| success_of(eval, seeds, |e| e.is_perturbed())),
        all: success_of(eval, seeds, |_| true),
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

/// The test-seed outcomes of `eval` whose episodes `keep` admits, keyed
/// by (variant, episode seed): one row (the policy's one training run).
fn test_outcomes(
    episodes: &[EvalEpisode],
    keep: impl Fn(&EvalEpisode) -> bool,
) -> distal_core::Result<Outcomes<(String, u64)>> {
    let eps: Vec<&EvalEpisode> = episodes.iter().filter(|e| e.seed >= 1 && keep(e)).collect();
    let keys = eps
        .iter()
        .map(|e| (e.variant.clone(), e.episode_seed))
        .collect();
    let row: Vec<bool> = eps.iter().map(|e| e.success).collect();
    Outcomes::from_bools(keys, &[row])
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
    let spec = BootstrapSpec {
        seed: cfg.seed,
        ..BootstrapSpec::default()
    };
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
    let spec = BootstrapSpec {
        seed: cfg.seed,
        ..BootstrapSpec::default()
    };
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

    #[test]
    fn t_interval_matches_closed_form() {
        let s = SuccessStat::from_rates(vec![0.2, 0.4, 0.6], 30);
        assert!((s.mean - 0.4).abs() < 1e-12);
        // sd = 0.2, half = t · 0.2 / √3 with t = scipy.stats.t.ppf(0.975, 2).
        let half = 4.302_652_729_911_275 * 0.2 / 3f64.sqrt();
        assert!((s.ci95[1] - (0.4 + half).min(1.0)).abs() < 1e-9);
        assert_eq!(s.ci95[0], 0.0, "clipped at 0");
        let one = SuccessStat::from_rates(vec![0.5], 10);
        assert_eq!(one.ci95, [0.5, 0.5]);
    }
}
