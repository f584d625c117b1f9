//! Per-episode and aggregated feature statistics, as LeRobot computes them.
//!
//! For every feature but strings, LeRobot stores `min`, `max`, `mean`,
//! `std`, `count` and the quantiles `q01 q10 q50 q90 q99`:
//! - numeric features: over the episode's frames, per dimension (shape
//!   `[d]`); `count` is the number of frames;
//! - images: per channel over the pixels of a sample of the episode's
//!   frames (all frames up to 100, then `len^0.75`; frames at least 300 px
//!   wide are subsampled), scaled to `[0, 1]`, shape `[3, 1, 1]`; `count`
//!   is the number of sampled frames.
//!
//! The quantiles use LeRobot's estimator (a 5000-bin histogram over
//! `[min - 1e-10, max + 1e-10]`, with numpy's edges in the data's
//! precision, linear inside the bin; for an episode of one frame every
//! quantile is the mean), so they agree with LeRobot's (to ~1e-7 of the
//! range for float32 features, exactly for images). `mean` and `std` are
//! computed in f64 (two-pass, population std). LeRobot 0.4.4 computes
//! `std` as `sqrt(E[x²] − E[x]²)` in the data's dtype, which cancels for
//! float32 features and large int64 values, and squares uint8 pixels
//! without widening, so its image `std` is wrong (often 0); this crate's
//! are the true ones.
//!
//! Aggregation over episodes (`meta/stats.json`) follows LeRobot: min of
//! mins, max of maxes, count-weighted mean, pooled variance, and
//! count-weighted averages of the quantiles.

use std::collections::BTreeMap;

use serde_json::Value as Json;

use crate::value::RgbImage;

/// The quantiles LeRobot stores, with their keys.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

const NUM_BINS: usize = 5000;

/// Statistics of one feature (one episode, or aggregated).
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureStats {
    /// Shape of each statistic: `[d]` for a vector of `d`, `[3, 1, 1]` for
    /// images. The vectors below are flat, of `shape.product()` values.
    pub shape: Vec<usize>,
    /// Minimum.
    pub min: Vec<f64>,
    /// Maximum.
    pub max: Vec<f64>,
    /// Mean.
    pub mean: Vec<f64>,
    /// Population standard deviation.
    pub std: Vec<f64>,
    /// Frames (numeric) or sampled frames (images) it was computed from.
    pub count: u64,
    /// `("q01", values)`, … in the order they were found.
    pub quantiles: Vec<(String, Vec<f64>)>,
}

impl FeatureStats {
    /// The quantile called `key` (`"q01"`, …).
    pub fn quantile(&self, key: &str) -> Option<&[f64]> {
        self.quantiles
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_slice())
    }
}

/// Stats of `n` rows of `d` values (row-major); `f32_edges` for float32
/// features (see [`hist_quantiles`]).
pub(crate) fn numeric_stats(values: &[f64], d: usize, f32_edges: bool) -> FeatureStats {
    let n = values.len() / d;
    let mut min = vec![f64::INFINITY; d];
    let mut max = vec![f64::NEG_INFINITY; d];
    let mut sum = vec![0.0f64; d];
    for row in values.chunks_exact(d) {
        for j in 0..d {
            min[j] = min[j].min(row[j]);
            max[j] = max[j].max(row[j]);
            sum[j] += row[j];
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
    let mut ss = vec![0.0f64; d];
    for row in values.chunks_exact(d) {
        for j in 0..d {
            let e = row[j] - mean[j];
            ss[j] += e * e;
        }
    }
    let std: Vec<f64> = ss.iter().map(|s| (s / n as f64).sqrt()).collect();
    let quantiles = if n < 2 {
        QUANTILES
            .iter()
            .map(|(k, _)| (k.to_string(), mean.clone()))
            .collect()
    } else {
        let mut qs: Vec<Vec<f64>> = vec![Vec::with_capacity(d); QUANTILES.len()];
        let mut col = Vec::with_capacity(n);
        for j in 0..d {
            col.clear();
            col.extend(values.chunks_exact(d).map(|r| (r[j], 1u64)));
            let q = hist_quantiles(&col, min[j], max[j], n as u64, f32_edges);
            for (k, v) in q.into_iter().enumerate() {
                qs[k].push(v);
            }
        }
        QUANTILES
            .iter()
            .zip(qs)
            .map(|((k, _), v)| (k.to_string(), v))
            .collect()
    };
    FeatureStats {
        shape: vec![d],
        min,
        max,
        mean,
        std,
        count: n as u64,
        quantiles,
    }
}

/// Which frames of an episode of `len` frames LeRobot samples for image
/// stats.
pub(crate) fn image_sample_indices(len: usize) -> Vec<usize> {
    if len == 0 {
        return Vec::new();
    }
    let min_samples = 100.min(len);
    let num = min_samples.max(((len as f64).powf(0.75) as usize).min(10_000));
    if num == 1 {
        return vec![0];
    }
    let step = (len - 1) as f64 / (num - 1) as f64;
    (0..num)
        .map(|i| {
            if i == num - 1 {
                len - 1
            } else {
                (i as f64 * step).round_ties_even() as usize
            }
        })
        .collect()
}

/// Per-channel stats of the (already sampled) images, scaled to [0, 1].
pub(crate) fn image_stats(images: &[RgbImage]) -> FeatureStats {
    // Per channel: a count for every byte value.
    let mut counts = [[0u64; 256]; 3];
    for img in images {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let f = if w.max(h) < 300 {
            1
        } else if w > h {
            (w / 150).max(1)
        } else {
            (h / 150).max(1)
        };
        let px = img.as_bytes();
        for y in (0..h).step_by(f) {
            for x in (0..w).step_by(f) {
                let o = (y * w + x) * 3;
                counts[0][px[o] as usize] += 1;
                counts[1][px[o + 1] as usize] += 1;
                counts[2][px[o + 2] as usize] += 1;
            }
        }
    }
    let mut st = FeatureStats {
        shape: vec![3, 1, 1],
        min: Vec::new(),
        max: Vec::new(),
        mean: Vec::new(),
        std: Vec::new(),
        count: images.len() as u64,
        quantiles: QUANTILES
            .iter()
            .map(|(k, _)| (k.to_string(), Vec::new()))
            .collect(),
    };
    for c in counts.iter() {
        let n: u64 = c.iter().sum();
        let lo = c.iter().position(|&k| k > 0).unwrap_or(0) as f64;
        let hi = c.iter().rposition(|&k| k > 0).unwrap_or(0) as f64;
        let s: u128 = c
            .iter()
            .enumerate()
            .map(|(v, &k)| v as u128 * k as u128)
            .sum();
        let s2: u128 = c
            .iter()
            .enumerate()
            .map(|(v, &k)| (v * v) as u128 * k as u128)
            .sum();
        let nn = n.max(1) as f64;
        let mean = s as f64 / nn;
        // Exact integer sums: E[x^2] - E[x]^2 has no cancellation problem
        // at these magnitudes.
        let var = (s2 as f64 / nn - mean * mean).max(0.0);
        st.min.push(lo / 255.0);
        st.max.push(hi / 255.0);
        st.mean.push(mean / 255.0);
        st.std.push(var.sqrt() / 255.0);
        let weighted: Vec<(f64, u64)> = c
            .iter()
            .enumerate()
            .filter(|(_, k)| **k > 0)
            .map(|(v, &k)| (v as f64, k))
            .collect();
        let q = if n < 2 {
            vec![mean; QUANTILES.len()]
        } else {
            hist_quantiles(&weighted, lo, hi, n, false)
        };
        for (k, v) in q.into_iter().enumerate() {
            st.quantiles[k].1.push(v / 255.0);
        }
    }
    st
}

/// LeRobot's histogram quantile estimator for one dimension: `values` are
/// `(value, multiplicity)`, all within `[lo, hi]`, `count` their total.
///
/// numpy computes the bin edges in the data's dtype: float32 for float32
/// features (`f32_edges`), float64 otherwise (ints, bools and uint8
/// pixels are promoted). Reproducing that makes the quantiles agree with
/// LeRobot's exactly, also for values that sit on an edge.
fn hist_quantiles(
    values: &[(f64, u64)],
    lo: f64,
    hi: f64,
    count: u64,
    f32_edges: bool,
) -> Vec<f64> {
    // np.linspace(lo - 1e-10, hi + 1e-10, NUM_BINS + 1): i * step + start,
    // the last edge set to stop.
    let edges: Vec<f64> = if f32_edges {
        let start = lo as f32 - 1e-10f64 as f32;
        let stop = hi as f32 + 1e-10f64 as f32;
        let step = (stop - start) / NUM_BINS as f32;
        (0..=NUM_BINS)
            .map(|i| if i == NUM_BINS { stop } else { i as f32 * step + start } as f64)
            .collect()
    } else {
        let start = lo - 1e-10;
        let stop = hi + 1e-10;
        let step = (stop - start) / NUM_BINS as f64;
        (0..=NUM_BINS)
            .map(|i| {
                if i == NUM_BINS {
                    stop
                } else {
                    i as f64 * step + start
                }
            })
            .collect()
    };
    // np.histogram with explicit edges: bin i holds edges[i] <= x <
    // edges[i+1], the last bin also x == edges[last].
    let mut hist = vec![0u64; NUM_BINS];
    for &(x, k) in values {
        if !(x >= edges[0] && x <= edges[NUM_BINS]) {
            continue;
        }
        let i = edges
            .partition_point(|&e| e <= x)
            .saturating_sub(1)
            .min(NUM_BINS - 1);
        hist[i] += k;
    }
    let mut cum = Vec::with_capacity(NUM_BINS);
    let mut acc = 0.0f64;
    for &h in &hist {
        acc += h as f64;
        cum.push(acc);
    }
    QUANTILES
        .iter()
        .map(|&(_, q)| {
            let target = q * count as f64;
            let idx = cum.partition_point(|&c| c < target);
            if idx == 0 {
                return edges[0];
            }
            if idx >= cum.len() {
                return edges[NUM_BINS];
            }
            let before = cum[idx - 1];
            let in_bin = cum[idx] - before;
            if in_bin == 0.0 {
                return edges[idx];
            }
            let fraction = (target - before) / in_bin;
            let width = if f32_edges {
                (edges[idx + 1] as f32 - edges[idx] as f32) as f64
            } else {
                edges[idx + 1] - edges[idx]
            };
            edges[idx] + fraction * width
        })
        .collect()
}

/// Aggregate one feature's stats over episodes (LeRobot's rule).
pub fn aggregate(parts: &[&FeatureStats]) -> Option<FeatureStats> {
    let first = parts.first()?;
    let d = first.mean.len();
    if parts.iter().any(|p| p.mean.len() != d) {
        return None;
    }
    let total: u64 = parts.iter().map(|p| p.count).sum();
    let tot = total.max(1) as f64;
    let mut out = FeatureStats {
        shape: first.shape.clone(),
        min: vec![f64::INFINITY; d],
        max: vec![f64::NEG_INFINITY; d],
        mean: vec![0.0; d],
        std: vec![0.0; d],
        count: total,
        quantiles: Vec::new(),
    };
    for p in parts {
        for j in 0..d {
            out.min[j] = out.min[j].min(p.min[j]);
            out.max[j] = out.max[j].max(p.max[j]);
            out.mean[j] += p.mean[j] * p.count as f64;
        }
    }
    for m in &mut out.mean {
        *m /= tot;
    }
    for p in parts {
        for j in 0..d {
            let dm = p.mean[j] - out.mean[j];
            out.std[j] += (p.std[j] * p.std[j] + dm * dm) * p.count as f64;
        }
    }
    for s in &mut out.std {
        *s = (*s / tot).sqrt();
    }
    for (key, _) in &first.quantiles {
        if parts
            .iter()
            .all(|p| p.quantile(key).is_some_and(|q| q.len() == d))
        {
            let mut v = vec![0.0; d];
            for p in parts {
                let q = p.quantile(key).unwrap_or_default();
                for j in 0..d {
                    v[j] += q[j] * p.count as f64;
                }
            }
            for x in &mut v {
                *x /= tot;
            }
            out.quantiles.push((key.clone(), v));
        }
    }
    Some(out)
}

/// How min/max are typed in LeRobot's files: like the feature's values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum MinMaxKind {
    Float,
    Int,
    Bool,
}

/// Nest a flat vector into `shape` as JSON.
pub(crate) fn nest_json(flat: &[f64], shape: &[usize], kind: MinMaxKind) -> Json {
    fn rec(flat: &[f64], shape: &[usize], kind: MinMaxKind) -> Json {
        if shape.len() <= 1 {
            return Json::Array(flat.iter().map(|&x| scalar_json(x, kind)).collect());
        }
        let inner: usize = shape[1..].iter().product();
        Json::Array(
            flat.chunks(inner.max(1))
                .map(|c| rec(c, &shape[1..], kind))
                .collect(),
        )
    }
    rec(flat, shape, kind)
}

fn scalar_json(x: f64, kind: MinMaxKind) -> Json {
    match kind {
        MinMaxKind::Float => serde_json::Number::from_f64(x)
            .map(Json::Number)
            .unwrap_or(Json::Null),
        MinMaxKind::Int => Json::from(x as i64),
        MinMaxKind::Bool => Json::from(x != 0.0),
    }
}

/// `stats.json` content for these features.
pub(crate) fn stats_json(stats: &[(String, FeatureStats, MinMaxKind)]) -> Json {
    let mut top = serde_json::Map::new();
    for (name, s, kind) in stats {
        let mut m = serde_json::Map::new();
        m.insert("min".into(), nest_json(&s.min, &s.shape, *kind));
        m.insert("max".into(), nest_json(&s.max, &s.shape, *kind));
        m.insert(
            "mean".into(),
            nest_json(&s.mean, &s.shape, MinMaxKind::Float),
        );
        m.insert("std".into(), nest_json(&s.std, &s.shape, MinMaxKind::Float));
        m.insert("count".into(), Json::from(vec![s.count]));
        for (k, v) in &s.quantiles {
            m.insert(k.clone(), nest_json(v, &s.shape, MinMaxKind::Float));
        }
        top.insert(name.clone(), Json::Object(m));
    }
    Json::Object(top)
}

/// Flatten nested JSON numbers (bools as 0/1) and find their shape.
fn flatten_json(
    v: &Json,
    out: &mut Vec<f64>,
    shape: &mut Vec<usize>,
    depth: usize,
) -> Result<(), String> {
    match v {
        Json::Array(a) => {
            if shape.len() == depth {
                shape.push(a.len());
            } else if shape[depth] != a.len() {
                return Err("ragged nested list".into());
            }
            for x in a {
                flatten_json(x, out, shape, depth + 1)?;
            }
            Ok(())
        }
        Json::Number(n) => {
            out.push(n.as_f64().ok_or("not a number")?);
            Ok(())
        }
        Json::Bool(b) => {
            out.push(if *b { 1.0 } else { 0.0 });
            Ok(())
        }
        Json::Null => {
            out.push(f64::NAN);
            Ok(())
        }
        other => Err(format!("unexpected {other}")),
    }
}

/// Parse one feature's entry of `stats.json`.
pub(crate) fn parse_feature_stats(v: &Json) -> Result<FeatureStats, String> {
    let Json::Object(m) = v else {
        return Err("expected an object".into());
    };
    let get = |k: &str| -> Result<(Vec<f64>, Vec<usize>), String> {
        let x = m.get(k).ok_or_else(|| format!("`{k}` missing"))?;
        let mut out = Vec::new();
        let mut shape = Vec::new();
        match x {
            Json::Array(_) => {
                flatten_json(x, &mut out, &mut shape, 0).map_err(|e| format!("`{k}`: {e}"))?
            }
            _ => {
                flatten_json(x, &mut out, &mut shape, 0).map_err(|e| format!("`{k}`: {e}"))?;
                shape = vec![1];
            }
        }
        Ok((out, shape))
    };
    let (min, shape) = get("min")?;
    let (max, _) = get("max")?;
    let (mean, _) = get("mean")?;
    let (std, _) = get("std")?;
    let count = match m.get("count") {
        Some(c) => {
            let mut out = Vec::new();
            let mut sh = Vec::new();
            flatten_json(c, &mut out, &mut sh, 0).map_err(|e| format!("`count`: {e}"))?;
            out.first().copied().unwrap_or(0.0) as u64
        }
        None => 0,
    };
    for (k, v) in [("max", &max), ("mean", &mean), ("std", &std)] {
        if v.len() != min.len() {
            return Err(format!("`{k}` has {} values, `min` {}", v.len(), min.len()));
        }
    }
    let mut keys: Vec<&String> = m
        .keys()
        .filter(|k| k.len() > 1 && k.starts_with('q') && k[1..].bytes().all(|b| b.is_ascii_digit()))
        .collect();
    keys.sort();
    let mut quantiles = Vec::new();
    for k in keys {
        let (q, _) = get(k)?;
        quantiles.push((k.clone(), q));
    }
    Ok(FeatureStats {
        shape,
        min,
        max,
        mean,
        std,
        count,
        quantiles,
    })
}

/// Parse a whole `stats.json`.
pub(crate) fn parse_stats_json(
    v: &Json,
) -> Result<BTreeMap<String, FeatureStats>, (String, String)> {
    let Json::Object(m) = v else {
        return Err((String::new(), "expected an object".into()));
    };
    m.iter()
        .map(|(k, v)| {
            parse_feature_stats(v)
                .map(|s| (k.clone(), s))
                .map_err(|e| (k.clone(), e))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_indices_match_lerobot() {
        // estimate_num_samples / np.round(np.linspace(...)) by hand
        assert_eq!(image_sample_indices(1), vec![0]);
        assert_eq!(image_sample_indices(5), vec![0, 1, 2, 3, 4]);
        let s = image_sample_indices(1000);
        assert_eq!(s.len(), 177);
        assert_eq!((s[0], s[176]), (0, 999));
        // np.round(np.linspace(0, 999, 177))[1] = round(5.6761...) = 6
        assert_eq!(s[1], 6);
        let s = image_sample_indices(150);
        assert_eq!(s.len(), 100);
        // linspace(0,149,100)[1] = 1.50505.. -> 2; [2] = 3.0101 -> 3
        assert_eq!(&s[..3], &[0, 2, 3]);
    }

    #[test]
    fn quantiles_follow_lerobot_estimator() {
        // One dimension 0..=9: LeRobot gives q50 = edge + fraction * width.
        let v: Vec<f64> = (0..10).map(|x| x as f64).collect();
        let s = numeric_stats(&v, 1, false);
        assert_eq!(s.min, vec![0.0]);
        assert_eq!(s.max, vec![9.0]);
        assert!((s.mean[0] - 4.5).abs() < 1e-12);
        assert!((s.std[0] - 8.25f64.sqrt()).abs() < 1e-12);
        // q01: target 0.1 < first bin's count (1) -> idx 0 -> first edge
        assert!((s.quantile("q01").unwrap()[0] - (-1e-10)).abs() < 1e-15);
        // q50: target 5; value 4 sits in bin floor((4+1e-10)/(9+2e-10)*5000)
        let q50 = s.quantile("q50").unwrap()[0];
        assert!(q50 > 4.0 && q50 < 4.01, "{q50}");
        // one frame: quantiles are the mean
        let s = numeric_stats(&[3.0, 4.0], 2, false);
        assert_eq!(s.quantile("q99").unwrap(), &[3.0, 4.0]);
        assert_eq!(s.std, vec![0.0, 0.0]);
    }

    #[test]
    fn aggregate_pools_variance() {
        let a: Vec<f64> = vec![1.0, 2.0, 3.0];
        let b: Vec<f64> = vec![10.0, 20.0];
        let all: Vec<f64> = a.iter().chain(&b).copied().collect();
        let (sa, sb, sall) = (
            numeric_stats(&a, 1, false),
            numeric_stats(&b, 1, false),
            numeric_stats(&all, 1, false),
        );
        let agg = aggregate(&[&sa, &sb]).unwrap();
        assert_eq!(agg.count, 5);
        assert_eq!(agg.min, sall.min);
        assert_eq!(agg.max, sall.max);
        assert!((agg.mean[0] - sall.mean[0]).abs() < 1e-12);
        assert!((agg.std[0] - sall.std[0]).abs() < 1e-12);
    }
}
