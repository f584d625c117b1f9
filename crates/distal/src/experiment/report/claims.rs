//! The paper's claims (§V-A, §V-B), each beside what this run measured and
//! a verdict.

use serde::{Deserialize, Serialize};

use super::Report;
use super::markdown::pct;
use super::premises::{FOR_DETECTORS, FOR_SUCCESS, failing};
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
    /// For success-rate comparisons: whether the paired difference's 95% CI
    /// includes 0 (the ordering is then not established by this run).
    pub ci_includes_zero: Option<bool>,
    /// For success-rate comparisons: the minimum detectable difference at
    /// this run's counts (α = 0.05, power 0.8), as a fraction.
    pub mde: Option<f64>,
    /// Whether every premise the claim rests on passes (the report's
    /// "Can this run test the paper?"); the verdict says which do not.
    pub conclusive: bool,
    /// The verdict in words.
    pub verdict: String,
}

/// `claim` marked conclusive or not by the premises `needs` of `r`.
fn gated(r: &Report, mut claim: Claim, needs: &[&str]) -> Claim {
    let missing = failing(&r.premises, needs);
    claim.conclusive = missing.is_empty();
    if !claim.conclusive && claim.holds.is_some() {
        claim.verdict = format!(
            "inconclusive ({} not met); measured: {}",
            missing.join(", "),
            claim.verdict
        );
    }
    claim
}

fn verdict(holds: Option<bool>, ci_includes_zero: Option<bool>, tie: bool) -> String {
    match (holds, ci_includes_zero) {
        (None, _) => "not measurable here",
        _ if tie => "no difference",
        (Some(true), Some(true)) => "same direction, paired 95% CI includes 0",
        (Some(false), Some(true)) => "opposite direction, paired 95% CI includes 0",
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
        ci_includes_zero: None,
        mde: None,
        conclusive: false,
        verdict: verdict(holds, None, false),
    }
}

fn success_claim(r: &Report, claim: &str, paper: &str, better: &str, worse: &str) -> Claim {
    let paired = r
        .comparisons
        .iter()
        .find(|c| c.a == better && c.b == worse && c.scope == "all");
    let rows = (r.evaluation.get(better), r.evaluation.get(worse));
    match (
        rows,
        paired.and_then(|c| c.difference.as_ref().map(|d| (c, d))),
    ) {
        ((Some(b), Some(w)), Some((c, d))) => {
            let holds = Some(d.difference > 0.0);
            let includes_zero = Some(!d.excludes_zero());
            let mde = c
                .mde
                .map_or("n/a".to_string(), |m| format!("{:.1}", 100.0 * m));
            Claim {
                claim: claim.into(),
                paper: paper.into(),
                measured: format!(
                    "success over everything evaluated: {better} {}, {worse} {}; paired difference {:+.1} pts [{:+.1}, {:+.1}] over {} shared episodes (MDE {mde} pts)",
                    pct(&b.all),
                    pct(&w.all),
                    100.0 * d.difference,
                    100.0 * d.ci[0],
                    100.0 * d.ci[1],
                    d.n_episodes,
                ),
                holds,
                ci_includes_zero: includes_zero,
                mde: c.mde,
                conclusive: false,
                verdict: verdict(holds, includes_zero, d.difference == 0.0),
            }
        }
        _ => Claim {
            claim: claim.into(),
            paper: paper.into(),
            measured: match paired.and_then(|c| c.error.as_ref()) {
                Some(e) => format!("not compared: {e}"),
                None => "not evaluated".into(),
            },
            holds: None,
            ci_includes_zero: None,
            mde: None,
            conclusive: false,
            verdict: verdict(None, None, false),
        },
    }
}

/// The paper's claims (§V-A, §V-B) checked against this run's numbers,
/// each marked conclusive only where the premises it rests on pass.
pub fn claims(r: &Report) -> Vec<Claim> {
    let others = &DetectorId::ALL[1..];
    let detectors = [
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
    ];
    let success = [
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
    ];
    detectors
        .into_iter()
        .map(|c| gated(r, c, &FOR_DETECTORS))
        .chain(success.into_iter().map(|c| gated(r, c, &FOR_SUCCESS)))
        .collect()
}
