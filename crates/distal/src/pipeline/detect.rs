//! The paper's five OOD detectors as failure predictors (§V-A): which they
//! are ([`DetectorId`]), their settings ([`DetectConfig`]), and
//! [`score_detectors`], which fits them on the base policy's training frames
//! and scores every deployment frame. Their AUROC tables are in
//! [`super::auroc`].

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use distal_core::knn::{BuildOptions, KnnIndex};
use distal_core::mahalanobis::{Mahalanobis, MahalanobisConfig};
use distal_nn::mini_pi05::MiniPi05;
use distal_nn::tokenizer::WordTokenizer;
use distal_nn::train::{TrainConfig, Trainer};
use distal_nn::vae::{Standardizer, Vae, VaeConfig};
use distal_nn::variance::{ChunkVariance, VarianceConfig};
use serde::{Deserialize, Serialize};

use super::frames::FrameStore;
use super::labels::episode_tasks;
use super::par::map_chunks;
use super::policy_train::frame_batch;
use crate::progress;

/// One of the detectors, by the name its scores carry on disk and in the
/// report (`knn_pre_lm`, `knn_pre_lm_k5`, `knn_post_lm`, `mahalanobis`,
/// `vae`, `variance`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DetectorId {
    /// kNN distance on the encoder (pre-LM) features: with `k: None` the
    /// configured `detect.k` (the paper's detector, `knn_pre_lm`), with
    /// `Some(k)` one of `detect.extra_k` (`knn_pre_lm_k{k}`).
    KnnPreLm {
        /// The extra neighbour count, or `None` for `detect.k`.
        k: Option<usize>,
    },
    /// kNN distance on the prefix stream's (post-LM) features.
    KnnPostLm,
    /// Mahalanobis distance to the task's mean, encoder features.
    Mahalanobis,
    /// VAE reconstruction error, encoder features.
    Vae,
    /// Variance of sampled action chunks.
    Variance,
}

impl DetectorId {
    /// The paper's kNN detector (pre-LM features, `detect.k` neighbours).
    pub const KNN: Self = Self::KnnPreLm { k: None };

    /// The five detectors of the tables, in table order.
    pub const ALL: [Self; 5] = [
        Self::KNN,
        Self::KnnPostLm,
        Self::Mahalanobis,
        Self::Vae,
        Self::Variance,
    ];
}

impl fmt::Display for DetectorId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::KnnPreLm { k: None } => write!(f, "knn_pre_lm"),
            Self::KnnPreLm { k: Some(k) } => write!(f, "knn_pre_lm_k{k}"),
            Self::KnnPostLm => write!(f, "knn_post_lm"),
            Self::Mahalanobis => write!(f, "mahalanobis"),
            Self::Vae => write!(f, "vae"),
            Self::Variance => write!(f, "variance"),
        }
    }
}

impl FromStr for DetectorId {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        if let Some(k) = s.strip_prefix("knn_pre_lm_k") {
            return match k.parse::<usize>() {
                Ok(k) if k > 0 => Ok(Self::KnnPreLm { k: Some(k) }),
                _ => bail!("`{s}`: the neighbour count must be a positive integer"),
            };
        }
        Self::ALL
            .into_iter()
            .find(|d| d.to_string() == s)
            .with_context(|| {
                let names: Vec<String> = Self::ALL.iter().map(Self::to_string).collect();
                format!(
                    "unknown detector `{s}` (choose from {}, or knn_pre_lm_k<K>)",
                    names.join(", ")
                )
            })
    }
}

/// The failure detectors and their AUROC.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DetectConfig {
    /// Neighbours of the kNN score (the paper: 10).
    pub k: usize,
    /// Subsample the index to at most this many training frames.
    pub max_index_frames: Option<usize>,
    /// The VAE detector.
    pub vae: VaeConfig,
    /// Its training.
    pub vae_train: TrainConfig,
    /// The action-chunk variance detector.
    pub variance: VarianceConfig,
    /// Score the variance detector on every `variance_stride`-th frame of
    /// each episode (it samples `variance.samples` chunks per frame).
    pub variance_stride: usize,
    /// Bootstrap resamples of each AUROC's CI.
    pub bootstrap: usize,
    /// Balanced sampling: at most this many failed and as many successful
    /// episodes per variant.
    pub per_class: usize,
    /// More neighbour counts for the pre-LM kNN score, each saved as
    /// `knn_pre_lm_k{K}` (one search at the largest k serves all; the
    /// `k=K` ablations read them).
    pub extra_k: Vec<usize>,
}

impl Default for DetectConfig {
    fn default() -> Self {
        Self {
            k: 10,
            max_index_frames: None,
            vae: VaeConfig::benchmark(),
            vae_train: TrainConfig {
                steps: 400,
                batch_size: 128,
                lr: 1e-3,
                warmup_steps: 20,
                ..TrainConfig::default()
            },
            variance: VarianceConfig::default(),
            variance_stride: 1,
            bootstrap: 1000,
            per_class: 25,
            extra_k: vec![1, 5, 50],
        }
    }
}

/// Per-frame scores of every detector on the deployment set (`None`: not
/// scored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorScores {
    /// Detector name ([`DetectorId`]'s) → one score per deployment frame.
    pub scores: BTreeMap<String, Vec<Option<f64>>>,
    /// Seconds each detector took (fit and score), and `features`: the
    /// feature extraction they share.
    pub seconds: BTreeMap<String, f64>,
}

impl DetectorScores {
    /// The scores of `detector`, NaN where unscored.
    pub fn get(&self, detector: DetectorId) -> Result<Vec<f64>> {
        Ok(self
            .scores
            .get(&detector.to_string())
            .with_context(|| format!("no scores of detector `{detector}`"))?
            .iter()
            .map(|s| s.unwrap_or(f64::NAN))
            .collect())
    }
}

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

/// Pre-LM (encoder) and post-LM (prefix) features of every frame of
/// `store` under `policy`, row-major.
pub fn policy_features(
    policy: &MiniPi05,
    tok: &WordTokenizer,
    store: &FrameStore,
    what: &str,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let prompts = store.frame_prompts();
    let cams = policy.config().cameras;
    let n = store.len();
    let pb = progress::bar(n as u64, what);
    let parts = map_chunks(
        n,
        64,
        |r| {
            let idx: Vec<usize> = r.collect();
            let p: Vec<String> = idx.iter().map(|&f| prompts[f].clone()).collect();
            let obs = frame_batch(store, &idx, cams, &p, tok, None)?;
            let images = obs
                .images
                .as_ref()
                .expect("frame_batch gives images without a cache");
            let pre = policy.encoder_features(images)?.flatten_all()?;
            let post = policy.post_lm_features(&obs)?.flatten_all()?;
            Ok((pre.to_vec1::<f32>()?, post.to_vec1::<f32>()?))
        },
        &|d| pb.set_position(d as u64),
    )?;
    pb.finish_and_clear();
    let (pre, post): (Vec<Vec<f32>>, Vec<Vec<f32>>) = parts.into_iter().unzip();
    Ok((pre.concat(), post.concat()))
}

/// The task id of every frame (for the per-class Mahalanobis fit).
fn frame_classes(store: &FrameStore) -> Vec<i64> {
    let tasks: Vec<i64> = episode_tasks(store).into_iter().map(|t| t as i64).collect();
    store
        .layout
        .episode_of_frames()
        .iter()
        .map(|&e| tasks[e])
        .collect()
}

fn train_vae(cfg: &DetectConfig, seed: u64, train: &[f32], d: usize) -> Result<Vae> {
    let n = train.len() / d;
    let mut vcfg = cfg.vae.clone();
    vcfg.input_dim = d;
    let stats = Standardizer::fit(train, n, vcfg.min_std)?;
    let varmap = VarMap::new();
    let vae = Vae::new(&varmap, &vcfg, stats, seed, &Device::Cpu)?;
    let x = Tensor::from_slice(train, (n, d), &Device::Cpu)?;
    let mut trainer = Trainer::new(&varmap, cfg.vae_train.clone(), &[], n)?;
    let pb = progress::bar(cfg.vae_train.steps as u64, "vae");
    let loss = |batch: &[usize], rng: &mut rand_chacha::ChaCha8Rng| {
        let idx = Tensor::from_vec(
            batch.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            batch.len(),
            &Device::Cpu,
        )?;
        vae.loss(&x.index_select(&idx, 0)?, rng)
    };
    trainer.run(cfg.vae_train.steps, loss, &mut progress::on_step(&pb))?;
    pb.finish_and_clear();
    if trainer.ema().is_some() {
        trainer.swap_ema()?;
    }
    Ok(vae)
}

fn variance_scores(
    cfg: &DetectConfig,
    seed: u64,
    policy: &MiniPi05,
    tok: &WordTokenizer,
    store: &FrameStore,
) -> Result<Vec<Option<f64>>> {
    let det = ChunkVariance::new(VarianceConfig {
        seed,
        ..cfg.variance.clone()
    })?;
    let stride = cfg.variance_stride;
    let sel: Vec<usize> = store
        .layout
        .ranges()
        .flat_map(|r| {
            let start = r.start;
            r.filter(move |t| (t - start).is_multiple_of(stride))
        })
        .collect();
    let prompts = store.frame_prompts();
    let pb = progress::bar(sel.len() as u64, "variance");
    let group = (cfg.variance.max_batch / cfg.variance.samples.max(1)).max(1);
    let scores = map_chunks(
        sel.len(),
        group,
        |r| {
            let chunk = &sel[r];
            let p: Vec<String> = chunk.iter().map(|&f| prompts[f].clone()).collect();
            let obs = frame_batch(store, chunk, policy.config().cameras, &p, tok, None)?;
            Ok(det.score(policy, &obs, None)?)
        },
        &|d| pb.set_position(d as u64),
    )?;
    pb.finish_and_clear();
    let mut out = vec![None; store.len()];
    for (&f, s) in sel.iter().zip(scores.into_iter().flatten()) {
        out[f] = Some(s);
    }
    Ok(out)
}

/// Scores the deployment frames with the five detectors, fitted on the
/// base policy's training frames (the demonstrations); `seed` seeds the
/// index subsample, the VAE and the variance detector's noise.
pub fn score_detectors(
    cfg: &DetectConfig,
    seed: u64,
    policy: &MiniPi05,
    tok: &WordTokenizer,
    demos: &FrameStore,
    deploy: &FrameStore,
) -> Result<DetectorScores> {
    let mut scores = BTreeMap::new();
    let mut seconds = BTreeMap::new();
    let t0 = Instant::now();
    let (train_pre, train_post) = policy_features(policy, tok, demos, "features")?;
    let (q_pre, q_post) = policy_features(policy, tok, deploy, "features")?;
    let feat_s = t0.elapsed().as_secs_f64();
    let d_pre = policy.config().feature_dim();
    let d_post = q_post.len() / deploy.len();
    let wrap = |v: Vec<f64>| v.into_iter().map(Some).collect::<Vec<_>>();

    let mut timed =
        |d: DetectorId, f: &mut dyn FnMut() -> Result<Vec<Option<f64>>>| -> Result<()> {
            let t = Instant::now();
            let s = f()?;
            seconds.insert(d.to_string(), t.elapsed().as_secs_f64());
            scores.insert(d.to_string(), s);
            Ok(())
        };
    let k = cfg.k;
    let max = cfg.max_index_frames;
    // The paper's k and the ablations' extra ones, from one search.
    let ks: Vec<usize> = std::iter::once(k)
        .chain(cfg.extra_k.iter().copied())
        .collect();
    let mut extra = Vec::new();
    timed(DetectorId::KNN, &mut || {
        let mut all = knn_scores_multi(&train_pre, &q_pre, d_pre, &ks, max, seed)?;
        extra = all.split_off(1);
        Ok(wrap(all.remove(0)))
    })?;
    timed(DetectorId::KnnPostLm, &mut || {
        Ok(wrap(knn_scores(
            &train_post,
            &q_post,
            d_post,
            k,
            max,
            seed,
        )?))
    })?;
    let (train_cls, query_cls) = (frame_classes(demos), frame_classes(deploy));
    timed(DetectorId::Mahalanobis, &mut || {
        Ok(wrap(mahalanobis_scores(
            &train_pre, &train_cls, &q_pre, &query_cls, d_pre,
        )?))
    })?;
    timed(DetectorId::Vae, &mut || {
        let vae = train_vae(cfg, seed, &train_pre, d_pre)?;
        Ok(wrap(distal_nn::traits::Detector::score(
            &vae,
            &q_pre,
            deploy.len(),
        )?))
    })?;
    timed(DetectorId::Variance, &mut || {
        variance_scores(cfg, seed, policy, tok, deploy)
    })?;
    for (&k, s) in cfg.extra_k.iter().zip(extra) {
        scores.insert(DetectorId::KnnPreLm { k: Some(k) }.to_string(), wrap(s));
    }
    seconds.insert("features".into(), feat_s);
    Ok(DetectorScores { scores, seconds })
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

    #[test]
    fn detector_names_round_trip() {
        for d in DetectorId::ALL
            .into_iter()
            .chain([DetectorId::KnnPreLm { k: Some(5) }])
        {
            assert_eq!(d.to_string().parse::<DetectorId>().unwrap(), d);
        }
        assert_eq!(DetectorId::KNN.to_string(), "knn_pre_lm");
        assert_eq!(
            DetectorId::KnnPreLm { k: Some(50) }.to_string(),
            "knn_pre_lm_k50"
        );
        for bad in ["knn", "knn_pre_lm_k0", "knn_pre_lm_kx"] {
            let e = bad.parse::<DetectorId>().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
    }
}
