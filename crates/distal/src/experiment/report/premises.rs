//! "Can this run test the paper?": the premises a run must meet before its
//! claims verdicts mean anything (issue 18, §5). Each premise says what it
//! requires, what this run measured, and whether it passes; the claims are
//! printed as conclusive only where the premises they rest on pass.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::Report;
use crate::experiment::outputs::VariantCount;
use crate::pipeline::rollout::VariantRecord;

/// Whether a premise holds in this run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// It holds.
    Pass,
    /// It does not.
    Fail,
    /// This run does not measure it (the claims resting on it are then
    /// inconclusive too).
    NotMeasured,
    /// Reported for reading the claims, with no pass mark.
    Info,
}

impl Status {
    fn of(pass: bool) -> Self {
        if pass { Self::Pass } else { Self::Fail }
    }

    /// The word in the report.
    pub fn word(self) -> &'static str {
        match self {
            Self::Pass => "pass",
            Self::Fail => "FAIL",
            Self::NotMeasured => "not measured",
            Self::Info => "info",
        }
    }
}

/// One premise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Premise {
    /// Short name (`base_band`, `visual_drop`, …).
    pub name: String,
    /// What it requires.
    pub requirement: String,
    /// What this run measured.
    pub measured: String,
    /// Whether it holds.
    pub status: Status,
}

/// The premise names the detector claims rest on.
pub const FOR_DETECTORS: [&str; 2] = [BASE_BAND, VISUAL_DROP];
/// The premise names the success claims rest on.
pub const FOR_SUCCESS: [&str; 5] = [BASE_BAND, VISUAL_DROP, LABEL_VISIBLE, CONDITIONING, VALUE];

const BASE_BAND: &str = "base_band";
const VISUAL_DROP: &str = "visual_drop";
const LABEL_VISIBLE: &str = "label_visible";
const CONDITIONING: &str = "conditioning_gap";
const VALUE: &str = "value_validation";

/// Perturbation kinds that change what the cameras see.
pub const VISUAL_KINDS: [&str; 4] = ["camera", "light", "texture", "noise"];

/// Fewest clean deployment episodes per task behind the base band.
pub const MIN_BAND_EPISODES: usize = 30;

/// The paper's success differences (Table III means, in points), which a
/// comparison's minimum detectable difference is set against.
pub const PAPER_DIFFERENCES: [(&str, &str, f64); 4] = [
    ("distal", "base", 3.3),
    ("distal", "recap", 1.2),
    ("recap", "base", 2.1),
    ("distal", "sft", 3.6),
];

fn rate(c: &VariantCount) -> f64 {
    c.successes as f64 / c.episodes.max(1) as f64
}

fn base_band(r: &Report) -> Premise {
    let clean: Vec<&VariantCount> = r.deployment.iter().filter(|c| !c.is_perturbed()).collect();
    let n = clean.len();
    let in_band = clean
        .iter()
        .filter(|c| (0.4..=0.8).contains(&rate(c)))
        .count();
    let need = (2 * n).div_ceil(3);
    let below = clean.iter().filter(|c| rate(c) < 0.2).count();
    let few = clean
        .iter()
        .filter(|c| c.episodes < MIN_BAND_EPISODES)
        .count();
    let per_task: Vec<String> = clean
        .iter()
        .map(|c| {
            format!(
                "{} {:.0}% ({}/{})",
                c.variant,
                100.0 * rate(c),
                c.successes,
                c.episodes
            )
        })
        .collect();
    let mut measured = format!(
        "{}; {in_band} of {n} in the band, {below} below 20%",
        per_task.join(", ")
    );
    if few > 0 {
        measured.push_str(&format!(
            "; {few} task(s) with fewer than {MIN_BAND_EPISODES} episodes"
        ));
    }
    Premise {
        name: BASE_BAND.into(),
        requirement: format!(
            "clean base success (deployment) in 40–80% on at least {need} of the {n} tasks (4 of 6), none below 20%, on ≥ {MIN_BAND_EPISODES} episodes per task"
        ),
        measured,
        status: Status::of(n > 0 && in_band >= need && below == 0 && few == 0),
    }
}

fn visual_drop(r: &Report) -> Premise {
    let clean: Vec<&VariantCount> = r.deployment.iter().filter(|c| !c.is_perturbed()).collect();
    let visual: Vec<&VariantCount> = r
        .deployment
        .iter()
        .filter(|c| VISUAL_KINDS.iter().any(|k| c.is_perturbed_with(k)))
        .collect();
    let mean = |v: &[&VariantCount]| v.iter().map(|c| rate(c)).sum::<f64>() / v.len() as f64;
    let requirement = format!(
        "base success under the visual perturbations ({}) at least 15 points below clean",
        VISUAL_KINDS.join(", ")
    );
    if clean.is_empty() || visual.is_empty() {
        return Premise {
            name: VISUAL_DROP.into(),
            requirement,
            measured: "no visual perturbation was deployed in this run".into(),
            status: Status::NotMeasured,
        };
    }
    let (c, v) = (mean(&clean), mean(&visual));
    Premise {
        name: VISUAL_DROP.into(),
        requirement,
        measured: format!(
            "clean {:.0}%, visual perturbations {:.0}% (level {}, {} variants): {:+.0} points",
            100.0 * c,
            100.0 * v,
            r.config.perturbation_level,
            visual.len(),
            100.0 * (v - c)
        ),
        status: Status::of(c - v >= 0.15),
    }
}

fn conditioning(r: &Report) -> Premise {
    let requirement = "each conditioned policy succeeds more when prompted \"Advantage: positive\" than \"Advantage: negative\" on the same test episodes (paired 95% CI above 0)".to_string();
    if r.conditioning_gaps.is_empty() {
        return Premise {
            name: CONDITIONING.into(),
            requirement,
            measured: "not evaluated (`eval.negative_prompt = false`, or no conditioned policy)"
                .into(),
            status: Status::NotMeasured,
        };
    }
    let mut all = true;
    let parts: Vec<String> = r
        .conditioning_gaps
        .iter()
        .map(|c| {
            let name = c.a.trim_end_matches(":positive");
            match &c.difference {
                Some(d) => {
                    all &= d.ci[0] > 0.0;
                    format!(
                        "{name} {:+.1} points [{:+.1}, {:+.1}] ({:.0}% vs {:.0}%)",
                        100.0 * d.difference,
                        100.0 * d.ci[0],
                        100.0 * d.ci[1],
                        100.0 * d.mean_a,
                        100.0 * d.mean_b
                    )
                }
                None => {
                    all = false;
                    format!(
                        "{name}: not computed ({})",
                        c.error.as_deref().unwrap_or("unknown")
                    )
                }
            }
        })
        .collect();
    Premise {
        name: CONDITIONING.into(),
        requirement,
        measured: parts.join("; "),
        status: Status::of(all),
    }
}

fn value_validation(r: &Report) -> Premise {
    let requirement = "each value net, selected on held-out episodes, predicts their returns better (lower MAE) than the mean training return does".to_string();
    let mut parts = Vec::new();
    let mut all = !r.labels.is_empty();
    let mut measured_all = true;
    for (k, l) in &r.labels {
        match &l.validation {
            Some(v) => {
                all &= v.val_mae < v.mean_baseline_mae;
                parts.push(format!(
                    "{k}: validation MAE {:.3} (step {}; train {:.3}) against {:.3} for the mean, on {} held-out episode(s)",
                    v.val_mae, v.best_step, v.train_mae, v.mean_baseline_mae, v.val_episodes
                ));
            }
            None => {
                measured_all = false;
                parts.push(format!(
                    "{k}: no held-out split (value.validation.fraction = 0); in-sample MAE {:.3}",
                    l.value_mae
                ));
            }
        }
    }
    Premise {
        name: VALUE.into(),
        requirement,
        measured: parts.join("; "),
        status: if measured_all {
            Status::of(all)
        } else {
            Status::NotMeasured
        },
    }
}

/// The premises of `r` (its comparisons and label agreement filled in).
pub fn premises(r: &Report) -> Vec<Premise> {
    let mut out = vec![base_band(r), visual_drop(r)];
    out.push(Premise {
        name: LABEL_VISIBLE.into(),
        requirement: "every prompt holds its whole advantage label (none is cut)".into(),
        measured: format!(
            "prompts of {} tokens: the longest instruction of any variant plus the label; a longer prompt is an error",
            r.prompt_len
        ),
        status: Status::Pass,
    });
    let agreement: Vec<String> = r
        .label_agreement
        .iter()
        .map(|(t, a)| format!("{t} {:.0}%", 100.0 * a))
        .collect();
    out.push(Premise {
        name: "label_agreement".into(),
        requirement: "how often DistAL's and RECAP's labels agree, per task (the closer to 100%, the less the two methods can differ)".into(),
        measured: if agreement.is_empty() {
            "no labels".into()
        } else {
            agreement.join(", ")
        },
        status: Status::Info,
    });
    out.push(conditioning(r));
    out.push(value_validation(r));
    for (a, b, paper) in PAPER_DIFFERENCES {
        let Some(c) = r
            .comparisons
            .iter()
            .find(|c| c.a == a && c.b == b && c.scope == "all")
        else {
            continue;
        };
        let (measured, status) = match c.mde {
            Some(m) => (
                format!(
                    "MDE {:.1} points over {} shared episodes; the paper's difference is {paper:+.1}",
                    100.0 * m,
                    c.difference.as_ref().map_or(0, |d| d.n_episodes)
                ),
                Status::of(100.0 * m <= paper),
            ),
            None => (
                match &c.difference {
                    Some(d) => format!(
                        "no MDE: the paired bootstrap SE is 0 (the two policies' outcomes agree on every one of the {} shared episodes, {:.0}% success)",
                        d.n_episodes,
                        100.0 * d.mean_a
                    ),
                    None => format!("not computed: {}", c.error.as_deref().unwrap_or("unknown")),
                },
                Status::NotMeasured,
            ),
        };
        out.push(Premise {
            name: format!("mde_{a}_{b}"),
            requirement: format!(
                "the comparison {a} − {b} detects the paper's difference ({paper:+.1} points) at α = 0.05, power 0.8"
            ),
            measured,
            status,
        });
    }
    out
}

/// The premises among `names` that do not pass, by name.
pub fn failing<'a>(premises: &'a [Premise], names: &[&str]) -> Vec<&'a str> {
    premises
        .iter()
        .filter(|p| names.contains(&p.name.as_str()) && p.status != Status::Pass)
        .map(|p| p.name.as_str())
        .collect()
}

/// How often two label vectors agree, per task of the frames' episodes.
pub fn label_agreement(
    a: &[bool],
    b: &[bool],
    episode_of_frame: &[usize],
    task_of_episode: impl Fn(usize) -> String,
) -> BTreeMap<String, f64> {
    let mut n: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for ((&x, &y), &e) in a.iter().zip(b).zip(episode_of_frame) {
        let c = n.entry(task_of_episode(e)).or_default();
        c.0 += usize::from(x == y);
        c.1 += 1;
    }
    n.into_iter()
        .map(|(t, (same, all))| (t, same as f64 / all.max(1) as f64))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_agreement_counts_per_task() {
        let a = [true, true, false, false, true];
        let b = [true, false, false, true, true];
        let ep = [0, 0, 1, 1, 2];
        let g = label_agreement(&a, &b, &ep, |e| if e < 2 { "x".into() } else { "y".into() });
        assert_eq!(g["x"], 0.5);
        assert_eq!(g["y"], 1.0);
    }

    #[test]
    fn failing_lists_what_does_not_pass() {
        let p = |name: &str, status| Premise {
            name: name.into(),
            requirement: String::new(),
            measured: String::new(),
            status,
        };
        let all = [
            p(BASE_BAND, Status::Pass),
            p(VISUAL_DROP, Status::Fail),
            p(VALUE, Status::NotMeasured),
        ];
        assert_eq!(failing(&all, &FOR_DETECTORS), vec![VISUAL_DROP]);
        assert_eq!(failing(&all, &FOR_SUCCESS), vec![VISUAL_DROP, VALUE]);
    }
}
