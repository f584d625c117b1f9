//! The paper's five OOD detectors as failure predictors (§V-A), and their
//! AUROC tables: per trajectory (mean and max aggregation) and per
//! timestep, with balanced sampling and bootstrap CIs, per benchmark column
//! (visual-failure tasks, hidden-failure tasks, perturbed variants).

use anyhow::Result;
use distal_core::EpisodeLayout;
use distal_core::auroc::{
    Aggregation, AurocConfig, AurocReport, BalanceConfig, FrameData, Level, auroc_report,
};
use distal_core::knn::{BuildOptions, KnnIndex};
use distal_core::mahalanobis::{Mahalanobis, MahalanobisConfig};
use serde::{Deserialize, Serialize};

/// kNN distance scores (the paper's eq. 1) of `query` rows against `train`.
pub fn knn_scores(
    train: &[f32],
    query: &[f32],
    d: usize,
    k: usize,
    max_frames: Option<usize>,
    seed: u64,
) -> Result<Vec<f64>> {
    let mut s = knn_scores_multi(train, query, d, &[k], max_frames, seed)?;
    Ok(s.remove(0))
}

/// [`knn_scores`] for several neighbour counts from one search at the
/// largest: the mean over the nearest `k` of each (the index returns
/// neighbours nearest first, so each equals its own search's score).
pub fn knn_scores_multi(
    train: &[f32],
    query: &[f32],
    d: usize,
    ks: &[usize],
    max_frames: Option<usize>,
    seed: u64,
) -> Result<Vec<Vec<f64>>> {
    let opts = BuildOptions {
        max_frames,
        seed,
        ..BuildOptions::default()
    };
    let index = KnnIndex::build(train, train.len() / d, d, None, &opts)?;
    let kmax = ks
        .iter()
        .copied()
        .max()
        .unwrap_or(1)
        .min(index.len())
        .max(1);
    let nb = index.search(query, query.len() / d, kmax, None)?;
    let dist = nb.distances();
    Ok(ks
        .iter()
        .map(|&k| {
            let k = k.clamp(1, kmax);
            dist.chunks_exact(kmax)
                .map(|row| row[..k].iter().sum::<f64>() / k as f64)
                .collect()
        })
        .collect())
}

/// Mahalanobis distances of `query` rows to their own class (task) mean,
/// with a tied Ledoit-Wolf covariance fitted on `train`.
pub fn mahalanobis_scores(
    train: &[f32],
    train_classes: &[i64],
    query: &[f32],
    query_classes: &[i64],
    d: usize,
) -> Result<Vec<f64>> {
    let m = Mahalanobis::fit(
        train,
        train.len() / d,
        d,
        Some(train_classes),
        &MahalanobisConfig::default(),
    )?;
    Ok(m.distances(query, query.len() / d, Some(query_classes))?)
}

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

/// Which episodes make up a column.
pub struct Column {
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
    columns: &[Column],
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_search_serves_every_k() {
        let d = 3;
        let train: Vec<f32> = (0..40 * d).map(|i| ((i * 37 % 101) as f32).sin()).collect();
        let query: Vec<f32> = (0..7 * d).map(|i| ((i * 53 % 89) as f32).cos()).collect();
        let ks = [1, 5, 10, 50];
        let multi = knn_scores_multi(&train, &query, d, &ks, None, 0).unwrap();
        for (&k, m) in ks.iter().zip(&multi) {
            let one = knn_scores(&train, &query, d, k, None, 0).unwrap();
            assert_eq!(&one, m, "k = {k}");
        }
        // k beyond the index size is capped at it (40 rows).
        assert_eq!(
            multi[3],
            knn_scores(&train, &query, d, 40, None, 0).unwrap()
        );
        assert!(multi[0].iter().zip(&multi[2]).all(|(a, b)| a <= b));
    }
}
