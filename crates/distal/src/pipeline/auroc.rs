//! The detectors' AUROC tables as failure predictors (Tables I and II): per
//! trajectory (mean and max aggregation) and per timestep, with balanced
//! sampling and bootstrap CIs, per benchmark column (visual-failure tasks,
//! hidden-failure tasks, perturbed variants).

use distal_core::EpisodeLayout;
use distal_core::auroc::{
    Aggregation, AurocConfig, AurocReport, BalanceConfig, FrameData, Level, auroc_report,
};
use distal_sim::tasks::FailureVisibility;
use serde::{Deserialize, Serialize};

use super::detect::{DetectConfig, DetectorId, DetectorScores};
use super::frames::FrameStore;
use super::rollout::VariantRecord;

/// One AUROC cell: the report of one detector on one column at one level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AurocCell {
    /// Detector.
    pub detector: String,
    /// Column (`visual`, `hidden`, `perturbed`).
    pub column: String,
    /// `trajectory_mean`, `trajectory_max` or `timestep`.
    pub level: String,
    /// The AUROC with its CI and counts, or why it could not be computed.
    pub report: Result<AurocReport, String>,
}

/// Which episodes make up a column of the AUROC tables.
pub struct AurocColumn {
    /// Name.
    pub name: String,
    /// Episodes (indices into the layout).
    pub episodes: Vec<usize>,
}

/// AUROC cells of per-frame `scores` (NaN marks frames a detector did not
/// score) for every column and level. `failed` is per episode; `strata` (per
/// episode, e.g. the task) drives the balanced sampling of `per_class`
/// failures and successes per stratum.
#[allow(clippy::too_many_arguments)]
pub fn auroc_table(
    detector: &str,
    scores: &[f64],
    layout: &EpisodeLayout,
    failed: &[bool],
    strata: &[i64],
    columns: &[AurocColumn],
    per_class: usize,
    bootstrap: usize,
    seed: u64,
) -> Vec<AurocCell> {
    let mut cells = Vec::new();
    for col in columns {
        // The column's scored frames, episode by episode.
        let (mut s, mut f, mut ep, mut st) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &e in &col.episodes {
            for t in layout.range(e) {
                if scores[t].is_finite() {
                    s.push(scores[t]);
                    f.push(failed[e]);
                    ep.push(e as i64);
                    st.push(strata[e]);
                }
            }
        }
        for (level, lvl, agg) in [
            ("trajectory_mean", Level::Trajectory, Aggregation::Mean),
            ("trajectory_max", Level::Trajectory, Aggregation::Max),
            ("timestep", Level::Timestep, Aggregation::Mean),
        ] {
            let cfg = AurocConfig {
                level: lvl,
                aggregate: agg,
                bootstrap: distal_core::auroc::BootstrapConfig {
                    n_resamples: bootstrap,
                },
                balance: Some(BalanceConfig {
                    per_class,
                    ..BalanceConfig::default()
                }),
                seed,
            };
            let data = FrameData::new(&s, &f)
                .with_episodes(Some(&ep))
                .with_groups(Some(&st));
            let report = if s.is_empty() {
                Err("no scored frames".to_string())
            } else {
                auroc_report(&data, &cfg).map_err(|e| e.to_string())
            };
            cells.push(AurocCell {
                detector: detector.to_string(),
                column: col.name.clone(),
                level: level.to_string(),
                report,
            });
        }
    }
    cells
}

/// The benchmark's AUROC columns over deployment episodes: clean episodes of
/// visual-failure tasks, clean episodes of hidden-failure tasks, perturbed
/// episodes.
pub fn benchmark_columns(store: &FrameStore) -> Vec<AurocColumn> {
    let mut visual = Vec::new();
    let mut hidden = Vec::new();
    let mut perturbed = Vec::new();
    for (e, s) in store.episodes.iter().enumerate() {
        if s.is_perturbed() {
            perturbed.push(e);
        } else if s.visibility == FailureVisibility::Hidden {
            hidden.push(e);
        } else {
            visual.push(e);
        }
    }
    vec![
        AurocColumn {
            name: "visual".into(),
            episodes: visual,
        },
        AurocColumn {
            name: "hidden".into(),
            episodes: hidden,
        },
        AurocColumn {
            name: "perturbed".into(),
            episodes: perturbed,
        },
    ]
}

/// AUROC cells of every detector of the tables on the deployment set
/// `store` (NaN-free: a cell whose CI is not finite becomes an error).
pub fn auroc_cells(
    cfg: &DetectConfig,
    seed: u64,
    store: &FrameStore,
    scores: &DetectorScores,
) -> anyhow::Result<Vec<AurocCell>> {
    let failed: Vec<bool> = store.episodes.iter().map(|e| !e.success).collect();
    let mut names: Vec<String> = store.episodes.iter().map(|e| e.variant.clone()).collect();
    names.sort();
    names.dedup();
    let strata: Vec<i64> = store
        .episodes
        .iter()
        .map(|e| names.binary_search(&e.variant).expect("listed") as i64)
        .collect();
    let cols = benchmark_columns(store);
    let mut cells = Vec::new();
    for det in DetectorId::ALL {
        let s = scores.get(det)?;
        for mut c in auroc_table(
            &det.to_string(),
            &s,
            &store.layout,
            &failed,
            &strata,
            &cols,
            cfg.per_class,
            cfg.bootstrap,
            seed,
        ) {
            if let Ok(r) = &c.report
                && !(r.auroc.is_finite() && r.ci95.iter().all(|v| v.is_finite()))
            {
                c.report = Err("not finite (too few episodes of one class)".into());
            }
            cells.push(c);
        }
    }
    Ok(cells)
}
