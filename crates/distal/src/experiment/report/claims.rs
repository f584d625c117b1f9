//! The paper's claims (§V-A, §V-B), each beside what this run measured and
//! a verdict.

use serde::{Deserialize, Serialize};

use super::Report;
use super::markdown::pct;
use crate::pipeline::detect::DetectorId;

/// One of the paper's claims and this run's verdict on it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Claim {
    /// What the paper claims.
    pub claim: String,
    /// The paper's own numbers.
    pub paper: String,
    /// What this run measured.
    pub measured: String,
    /// Whether the measured ordering agrees (None: not measurable here).
    pub holds: Option<bool>,
    /// For success-rate comparisons: whether the two 95% CIs overlap (the
    /// difference is then within seed-to-seed noise).
    pub ci_overlap: Option<bool>,
    /// The verdict in words.
    pub verdict: String,
}

fn verdict(holds: Option<bool>, ci_overlap: Option<bool>, tie: bool) -> String {
    match (holds, ci_overlap) {
        (None, _) => "not measurable here",
        _ if tie => "no difference",
        (Some(true), Some(true)) => "same direction, within the 95% CIs",
        (Some(false), Some(true)) => "opposite direction, within the 95% CIs",
        (Some(true), _) => "holds",
        (Some(false), _) => "does not hold",
    }
    .to_string()
}

fn rank_claim(
    r: &Report,
    level: &str,
    claim: &str,
    paper: &str,
    winner: DetectorId,
    against: &[DetectorId],
) -> Claim {
    let m = |d: DetectorId| {
        r.failure_prediction_mean
            .get(&d.to_string())
            .and_then(|x| x.get(level))
            .copied()
            .flatten()
    };
    let shown: Vec<String> = std::iter::once(winner)
        .chain(against.iter().copied())
        .map(|d| match m(d) {
            Some(v) => format!("{d} {v:.2}"),
            None => format!("{d} n/a"),
        })
        .collect();
    let holds = m(winner).and_then(|w| {
        let others: Vec<f64> = against.iter().filter_map(|&d| m(d)).collect();
        (others.len() == against.len()).then(|| others.iter().all(|&o| w > o))
    });
    Claim {
        claim: claim.into(),
        paper: paper.into(),
        measured: format!("mean AUROC ({level}): {}", shown.join(", ")),
        holds,
        ci_overlap: None,
        verdict: verdict(holds, None, false),
    }
}

fn success_claim(r: &Report, claim: &str, paper: &str, better: &str, worse: &str) -> Claim {
    match (r.evaluation.get(better), r.evaluation.get(worse)) {
        (Some(b), Some(w)) => {
            let holds = Some(b.all.mean > w.all.mean);
            let overlap = Some(b.all.ci95[0] <= w.all.ci95[1] && w.all.ci95[0] <= b.all.ci95[1]);
            Claim {
                claim: claim.into(),
                paper: paper.into(),
                measured: format!(
                    "success over everything evaluated: {better} {}, {worse} {} ({:+.1} pts)",
                    pct(&b.all),
                    pct(&w.all),
                    100.0 * (b.all.mean - w.all.mean)
                ),
                holds,
                ci_overlap: overlap,
                verdict: verdict(holds, overlap, b.all.mean == w.all.mean),
            }
        }
        _ => Claim {
            claim: claim.into(),
            paper: paper.into(),
            measured: "not evaluated".into(),
            holds: None,
            ci_overlap: None,
            verdict: verdict(None, None, false),
        },
    }
}

/// The paper's claims (§V-A, §V-B) checked against this run's numbers.
pub fn claims(r: &Report) -> Vec<Claim> {
    let others = &DetectorId::ALL[1..];
    vec![
        rank_claim(
            r,
            "trajectory_mean",
            "kNN on the pre-LM (encoder) features is the best failure predictor per trajectory",
            "0.82, ahead of the VAE (0.79), Mahalanobis (0.71) and post-LM kNN (0.57)",
            DetectorId::KNN,
            others,
        ),
        rank_claim(
            r,
            "timestep",
            "kNN on the pre-LM features is the best failure predictor per timestep",
            "0.67, ahead of the VAE (0.65)",
            DetectorId::KNN,
            others,
        ),
        rank_claim(
            r,
            "trajectory_mean",
            "post-LM features are far less reliable for kNN than pre-LM features",
            "0.57 vs 0.82",
            DetectorId::KNN,
            &[DetectorId::KnnPostLm],
        ),
        rank_claim(
            r,
            "trajectory_mean",
            "kNN uses the encoder space better than a Mahalanobis fit",
            "0.82 vs 0.71",
            DetectorId::KNN,
            &[DetectorId::Mahalanobis],
        ),
        success_claim(
            r,
            "DistAL improves on the base policy",
            "78.4% vs 75.1% overall (+3.3)",
            "distal",
            "base",
        ),
        success_claim(
            r,
            "DistAL's dense reward beats RECAP's binary reward",
            "+1.2 points on both aggregates",
            "distal",
            "recap",
        ),
        success_claim(
            r,
            "DistAL beats success-filtered SFT",
            "DistAL is the strongest method on every aggregate",
            "distal",
            "sft",
        ),
        success_claim(
            r,
            "advantage conditioning itself (RECAP's binary reward) improves on the base policy",
            "most of DistAL's gain is shared by the binary-reward baseline",
            "recap",
            "base",
        ),
    ]
}
