//! The report's figures: detector scores along matched successful and
//! failed rollouts, the value nets against the returns, and Table III's
//! success rates as bars.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;

use super::Report;
use super::plots::{self, Line, TracePanel};
use crate::experiment::outputs::{POLICIES, RunOutputs};
use crate::pipeline::detect::DetectorId;

/// Up to `n` successful and `n` failed episodes, drawn in pairs from the
/// same variants (round robin over the variants that have both outcomes), so
/// that the two curves compare like with like; without such a variant, the
/// first `n` of each.
pub fn matched_episodes(
    episodes: &[distal_sim::record::EpisodeSummary],
    n: usize,
) -> (Vec<usize>, Vec<usize>) {
    let mut by_variant: BTreeMap<&str, (Vec<usize>, Vec<usize>)> = BTreeMap::new();
    for (e, ep) in episodes.iter().enumerate() {
        let slot = by_variant.entry(ep.variant.as_str()).or_default();
        if ep.success {
            slot.0.push(e);
        } else {
            slot.1.push(e);
        }
    }
    let mixed: Vec<&(Vec<usize>, Vec<usize>)> = by_variant
        .values()
        .filter(|(s, f)| !s.is_empty() && !f.is_empty())
        .collect();
    let (mut succ, mut fail) = (Vec::new(), Vec::new());
    let mut round = 0;
    while succ.len() < n && !mixed.is_empty() {
        let mut added = false;
        for (s, f) in &mixed {
            if succ.len() < n && round < s.len() && round < f.len() {
                succ.push(s[round]);
                fail.push(f[round]);
                added = true;
            }
        }
        if !added {
            break;
        }
        round += 1;
    }
    if succ.is_empty() {
        succ = (0..episodes.len())
            .filter(|&e| episodes[e].success)
            .take(n)
            .collect();
        fail = (0..episodes.len())
            .filter(|&e| !episodes[e].success)
            .take(n)
            .collect();
    }
    (succ, fail)
}

/// Writes `detectors.png`, `values.png` and `success.png` into the run
/// directory.
pub fn figures(o: &RunOutputs, r: &Report) -> Result<()> {
    let root: &Path = &o.root;
    let layout = &o.deploy.layout;
    let (succ, fail) = matched_episodes(&o.deploy.episodes, 10);
    let mut panels = Vec::new();
    for det in DetectorId::ALL {
        let s = o.scores.get(det)?;
        let mut a = plots::mean_curve(&s, layout, &succ, 40);
        let mut b = plots::mean_curve(&s, layout, &fail, 40);
        plots::min_max(&mut a, &mut b);
        panels.push(TracePanel {
            title: det.to_string(),
            success: a,
            failed: b,
        });
    }
    plots::detector_traces(
        &root.join("detectors.png"),
        &panels,
        &format!(
            "detector scores along deployment rollouts ({} successful, {} failed, matched by variant)",
            succ.len(),
            fail.len()
        ),
    )?;
    let mut vpanels = Vec::new();
    for &e in succ.iter().take(2).chain(fail.iter().take(2)) {
        let range = layout.range(e);
        let pts = |v: &[f64]| {
            range
                .clone()
                .map(|t| ((t - range.start) as f64, v[t]))
                .collect::<Vec<_>>()
        };
        let ep = &o.deploy.episodes[e];
        vpanels.push((
            format!(
                "{} seed {} ({})",
                ep.variant,
                ep.seed,
                if ep.success { "success" } else { "failure" }
            ),
            [("DistAL", &o.distal, 0), ("RECAP", &o.recap, 1)]
                .into_iter()
                .flat_map(|(method, labels, color)| {
                    [("V", &labels.values, false), ("G", &labels.returns, true)].map(
                        |(what, v, dashed)| Line {
                            name: format!("{method} {what}"),
                            points: pts(v),
                            dashed,
                            color,
                        },
                    )
                })
                .collect(),
        ));
    }
    plots::line_panels(
        &root.join("values.png"),
        &vpanels,
        (-1.05, 0.05),
        "step",
        "value / return",
    )?;
    let mut groups: Vec<String> = r.config.tasks.clone();
    if r.config.eval.perturbed {
        groups.push("perturbed".into());
    }
    let values: Vec<Vec<(f64, f64, f64)>> = groups
        .iter()
        .map(|g| {
            POLICIES
                .iter()
                .map(|p| {
                    let res = &r.evaluation[*p];
                    let s = if g == "perturbed" {
                        res.perturbed.clone()
                    } else {
                        res.per_task.get(g).cloned()
                    };
                    s.map_or((f64::NAN, f64::NAN, f64::NAN), |s| {
                        (s.mean, s.ci95[0], s.ci95[1])
                    })
                })
                .collect()
        })
        .collect();
    plots::grouped_bars(
        &root.join("success.png"),
        &groups,
        &POLICIES,
        &values,
        "success rate (mean over runs × test episodes, 95% CI)",
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matched_episodes_pair_within_variants() {
        let ep = |variant: &str, success: bool| distal_sim::record::EpisodeSummary {
            success,
            variant: variant.into(),
            task_kind: "push_block".into(),
            visibility: distal_sim::tasks::FailureVisibility::Visual,
            seed: 0,
            steps: 1,
            instruction: String::new(),
            canonical_instruction: String::new(),
            hidden: serde_json::Value::Null,
        };
        // `a` fails only, `b` and `c` have both outcomes.
        let eps = vec![
            ep("a", false),
            ep("b", true),
            ep("b", false),
            ep("c", false),
            ep("c", true),
            ep("b", true),
            ep("b", false),
        ];
        let (s, f) = matched_episodes(&eps, 10);
        assert_eq!(s, vec![1, 4, 5]);
        assert_eq!(f, vec![2, 3, 6]);
        let (s, f) = matched_episodes(&eps, 1);
        assert_eq!((s, f), (vec![1], vec![2]));
        let (s, f) = matched_episodes(&eps[..1], 5);
        assert_eq!((s, f), (vec![], vec![0]));
    }
}
