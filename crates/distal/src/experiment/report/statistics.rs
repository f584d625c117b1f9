//! The report's statistics: Student-t intervals of success rates over
//! seeds, each policy's Table III row, the labels' summaries and the mean
//! AUROCs.

use std::collections::BTreeMap;

use crate::experiment::config::ExperimentConfig;
use crate::experiment::outputs::{
    AurocCell, EvalEpisode, EvalFile, LabelBrief, LabelFile, PolicyResult, SuccessStat,
    head_tail_means,
};
use crate::pipeline::detect::DetectorId;
use crate::pipeline::frames::FrameStore;
use crate::pipeline::rollout::VariantRecord;

/// Two-sided 95% Student-t quantiles for 1..=30 degrees of freedom.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

impl SuccessStat {
    /// From per-seed rates (and the episode count).
    pub fn from_rates(rates: Vec<f64>, episodes: usize) -> Self {
        let n = rates.len();
        let mean = rates.iter().sum::<f64>() / n.max(1) as f64;
        let half = if n >= 2 {
            let var = rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let t = T975.get(n - 2).copied().unwrap_or(1.96);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_interval_matches_closed_form() {
        let s = SuccessStat::from_rates(vec![0.2, 0.4, 0.6], 30);
        assert!((s.mean - 0.4).abs() < 1e-12);
        // sd = 0.2, half = 4.303 · 0.2 / √3.
        let half = 4.303 * 0.2 / 3f64.sqrt();
        assert!((s.ci95[1] - (0.4 + half).min(1.0)).abs() < 1e-9);
        assert_eq!(s.ci95[0], 0.0, "clipped at 0");
        let one = SuccessStat::from_rates(vec![0.5], 10);
        assert_eq!(one.ci95, [0.5, 0.5]);
    }
}
