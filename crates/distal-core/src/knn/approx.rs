//! Checking an approximate kNN search against the exact one.
//!
//! The approximate index itself (HNSW through USearch) is [`super::ann`],
//! behind the `ann` cargo feature. What is here needs no feature: the exact
//! reference over rows that arrive in chunks (each chunk gets an exact
//! [`KnnIndex`]; the per-chunk top-k lists are merged, which is also how an
//! index sharded across machines is queried), and the comparison that gives
//! recall@k and the relative error of the score.

use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::{BuildOptions, KnnIndex, Metric, Neighbors, Pruning, Reduce, SearchStats};
use crate::error::{Result, invalid};

/// How far an approximate search is from the exact one, on sampled queries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ApproxCheck {
    /// Queries compared.
    pub queries: usize,
    /// Neighbours per query.
    pub k: usize,
    /// How the k distances became the score.
    pub reduce: Reduce,
    /// recall@k: the mean over queries of |approx top-k ∩ exact top-k| / k
    /// (by source row).
    pub recall: f64,
    /// Queries whose approximate top-k set equals the exact one.
    pub exact_sets: usize,
    /// Mean of |s_approx − s_exact| / s_exact over the queries (a query
    /// whose exact score is 0 counts 0 if its approximate score is 0 too,
    /// and +inf otherwise).
    pub score_rel_err_mean: f64,
    /// Median of the same.
    pub score_rel_err_median: f64,
    /// 99th percentile of the same (nearest rank).
    pub score_rel_err_p99: f64,
    /// Maximum of the same.
    pub score_rel_err_max: f64,
    /// Mean of (s_approx − s_exact) / s_exact: the bias (missed neighbours
    /// make the score larger; a PCA-reduced dimension makes it smaller).
    pub score_rel_bias: f64,
}

/// Compares approximate neighbours with exact ones for the same queries.
///
/// Both must have the same k and number of queries, and the same metric.
pub fn compare(approx: &Neighbors, exact: &Neighbors, reduce: Reduce) -> Result<ApproxCheck> {
    let k = exact.k;
    if k == 0 || approx.k != k {
        return Err(invalid(format!(
            "cannot compare {} approximate with {k} exact neighbours per query",
            approx.k
        )));
    }
    let m = exact.n_queries();
    if m == 0 || approx.n_queries() != m || approx.rows.len() != m * k {
        return Err(invalid(format!(
            "cannot compare {} approximate with {m} exact queries",
            approx.n_queries()
        )));
    }
    if approx.metric != exact.metric {
        return Err(invalid("the approximate and exact metrics differ"));
    }
    let sa = approx.score(reduce);
    let se = exact.score(reduce);
    let mut hits = 0usize;
    let mut exact_sets = 0usize;
    let mut rel = Vec::with_capacity(m);
    let mut bias = 0f64;
    for i in 0..m {
        let e = &exact.rows[i * k..(i + 1) * k];
        let a = &approx.rows[i * k..(i + 1) * k];
        let h = a.iter().filter(|r| e.contains(r)).count();
        hits += h;
        if h == k {
            exact_sets += 1;
        }
        let signed = if se[i] == 0.0 {
            if sa[i] == 0.0 { 0.0 } else { f64::INFINITY }
        } else {
            (sa[i] - se[i]) / se[i]
        };
        bias += signed;
        rel.push(signed.abs());
    }
    let mean = rel.iter().sum::<f64>() / m as f64;
    rel.sort_by(f64::total_cmp);
    let rank = |p: f64| rel[((p * m as f64).ceil() as usize).clamp(1, m) - 1];
    Ok(ApproxCheck {
        queries: m,
        k,
        reduce,
        recall: hits as f64 / (m * k) as f64,
        exact_sets,
        score_rel_err_mean: mean,
        score_rel_err_median: rank(0.5),
        score_rel_err_p99: rank(0.99),
        score_rel_err_max: rel[m - 1],
        score_rel_bias: bias / m as f64,
    })
}

/// `count` distinct query rows out of `m`, seeded, sorted (all of them when
/// `count >= m`).
pub fn sample_queries(m: usize, count: usize, seed: u64) -> Vec<usize> {
    if count >= m {
        return (0..m).collect();
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_a11c_e5ca_1e00);
    let mut v = rand::seq::index::sample(&mut rng, m, count).into_vec();
    v.sort_unstable();
    v
}

/// The exact k nearest neighbours of fixed queries over rows that arrive in
/// chunks (shards): each chunk is indexed exactly and searched, and the
/// per-chunk lists are merged. The union of the chunks' top-k lists holds
/// the global top-k, so the result equals one exact search over all rows
/// (ties broken by the lower global row, as [`KnnIndex`] does).
pub struct ChunkedExact {
    queries: Vec<f32>,
    m: usize,
    d: usize,
    k: usize,
    opts: BuildOptions,
    rows_seen: usize,
    /// Per query, its best (squared distance, global row) so far, sorted.
    best: Vec<Vec<(f64, i64)>>,
    stats: SearchStats,
}

impl ChunkedExact {
    /// Reference search for `m` queries ((m, d) row-major). Only `metric`
    /// and `normalize` of `opts` matter (no subsampling).
    pub fn new(queries: &[f32], m: usize, d: usize, k: usize, opts: &BuildOptions) -> Result<Self> {
        if m == 0 || d == 0 || k == 0 || m.checked_mul(d) != Some(queries.len()) {
            return Err(invalid(format!(
                "exact reference: {} query values are not {m} rows × {d}, or k = {k} is 0",
                queries.len()
            )));
        }
        Ok(Self {
            queries: queries.to_vec(),
            m,
            d,
            k,
            opts: BuildOptions {
                metric: opts.metric,
                normalize: opts.normalize,
                max_frames: None,
                seed: opts.seed,
                pruning: Pruning::Auto,
            },
            rows_seen: 0,
            best: vec![Vec::new(); m],
            stats: SearchStats::default(),
        })
    }

    /// Adds the next `n` rows ((n, d) row-major); their global rows follow
    /// those of the chunks before.
    pub fn add_chunk(&mut self, rows: &[f32], n: usize) -> Result<()> {
        let index = KnnIndex::build(rows, n, self.d, None, &self.opts)?;
        let kk = self.k.min(n);
        let nn = index.search(&self.queries, self.m, kk, None)?;
        let first = self.rows_seen as i64;
        for (i, best) in self.best.iter_mut().enumerate() {
            for t in 0..kk {
                best.push((nn.sq_dists[i * kk + t], first + nn.rows[i * kk + t]));
            }
            best.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            best.truncate(self.k);
        }
        self.stats.pruned_queries += nn.stats.pruned_queries;
        self.stats.full_queries += nn.stats.full_queries;
        self.stats.rescored += nn.stats.rescored;
        self.rows_seen += n;
        Ok(())
    }

    /// Rows added so far.
    pub fn rows_seen(&self) -> usize {
        self.rows_seen
    }

    /// The exact neighbours over every row added.
    pub fn finish(self) -> Result<Neighbors> {
        if self.rows_seen < self.k {
            return Err(invalid(format!(
                "k = {} exceeds the {} indexed rows",
                self.k, self.rows_seen
            )));
        }
        let mut rows = Vec::with_capacity(self.m * self.k);
        let mut sq_dists = Vec::with_capacity(self.m * self.k);
        for b in self.best {
            for (s, r) in b {
                sq_dists.push(s);
                rows.push(r);
            }
        }
        Ok(Neighbors {
            k: self.k,
            metric: self.opts.metric,
            rows,
            sq_dists,
            stats: self.stats,
        })
    }
}

/// The metric an approximate index of these options searches in (cosine is
/// L2 on normalised rows, reported as 1 − cos).
pub fn normalized(metric: Metric, normalize: bool) -> bool {
    normalize || metric == Metric::Cosine
}

/// Rows of the indexed (training) features, read by row number: what exact
/// re-ranking of approximate candidates reads.
pub trait RowSource: Sync {
    /// Rows held.
    fn len(&self) -> usize;
    /// Whether no row is held.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Values per row.
    fn dim(&self) -> usize;
    /// Copies row `i` into `out` (`dim` values). An error names where the
    /// row lives (file, row, column) and what is wrong with it.
    fn read_row(&self, i: usize, out: &mut [f32]) -> Result<()>;
}

/// A row-major (n, d) slice in memory as a [`RowSource`].
pub struct SliceRows<'a> {
    data: &'a [f32],
    d: usize,
}

impl<'a> SliceRows<'a> {
    /// The rows of `data`, `d` values each.
    pub fn new(data: &'a [f32], d: usize) -> Result<Self> {
        if d == 0 || !data.len().is_multiple_of(d) {
            return Err(invalid(format!(
                "{} values are not whole rows of dimension {d}",
                data.len()
            )));
        }
        Ok(Self { data, d })
    }
}

impl RowSource for SliceRows<'_> {
    fn len(&self) -> usize {
        self.data.len() / self.d
    }
    fn dim(&self) -> usize {
        self.d
    }
    fn read_row(&self, i: usize, out: &mut [f32]) -> Result<()> {
        let row = self
            .data
            .get(i * self.d..(i + 1) * self.d)
            .ok_or_else(|| invalid(format!("row {i} is past the {} rows", self.len())))?;
        out.copy_from_slice(row);
        Ok(())
    }
}

/// The exact squared distance from a query (already normalised when
/// `normalized`) to a source row, as the exact index computes it: the row
/// normalised the same way, then the f64 sum of [`KnnIndex`]'s rescoring,
/// so a re-ranked neighbour's distance has the exact search's bits.
fn exact_sq_dist(query: &[f32], row: &mut [f32], at: usize, normalized: bool) -> Result<f64> {
    if let Some(c) = row.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!(
            "index features: non-finite value ({}) at row {at}, column {c}",
            row[c]
        )));
    }
    if normalized {
        super::normalize_rows(row, row.len(), "index features", Some(&[at]))?;
    }
    Ok(super::kernel::sq_dist_f64(query, row))
}

/// The k nearest of `(squared distance, row)` items, nearest first, ties by
/// the lower row (as [`KnnIndex`] breaks them); a row listed twice counts once.
fn top_k(mut items: Vec<(f64, i64)>, k: usize) -> Vec<(f64, i64)> {
    items.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut seen = std::collections::HashSet::with_capacity(items.len());
    items.retain(|&(_, r)| seen.insert(r));
    items.truncate(k);
    items
}

/// Re-ranks one query's approximate candidates exactly: reads each
/// candidate's source row, computes its exact squared distance, and keeps
/// the k nearest (nearest first). `query` must already be normalised when
/// `normalized`; `buf` is scratch space.
///
/// The distances are then exact, so the score of a query whose k true
/// neighbours are among its candidates is exact, whatever the index's
/// reduced dimension or storage precision; a missed neighbour is replaced by
/// the next-nearest candidate, which can only make the score larger.
pub fn rerank_query(
    query: &[f32],
    candidates: &[i64],
    k: usize,
    normalized: bool,
    source: &dyn RowSource,
    buf: &mut Vec<f32>,
) -> Result<Vec<(f64, i64)>> {
    let d = source.dim();
    if query.len() != d {
        return Err(invalid(format!(
            "a query of dimension {} against source rows of dimension {d}",
            query.len()
        )));
    }
    if candidates.len() < k {
        return Err(invalid(format!(
            "{} candidates cannot give k = {k} neighbours",
            candidates.len()
        )));
    }
    buf.resize(d, 0.0);
    let mut items = Vec::with_capacity(candidates.len());
    for &r in candidates {
        let at = usize::try_from(r)
            .ok()
            .filter(|&i| i < source.len())
            .ok_or_else(|| {
                invalid(format!(
                    "candidate row {r} is not one of the {} source rows",
                    source.len()
                ))
            })?;
        source.read_row(at, buf)?;
        items.push((exact_sq_dist(query, buf, at, normalized)?, r));
    }
    let best = top_k(items, k);
    if best.len() < k {
        return Err(invalid(format!(
            "{} distinct candidates cannot give k = {k} neighbours",
            best.len()
        )));
    }
    Ok(best)
}

/// Exact re-ranking of fixed queries' candidates over rows that arrive in
/// chunks, as [`ChunkedExact`] reads them: each candidate's distance is
/// computed when its row streams by. The result equals [`rerank_query`]'s
/// for the same candidates (it is how a benchmark whose rows are generated,
/// not stored, re-ranks).
pub struct StreamedRerank {
    queries: Vec<f32>,
    d: usize,
    normalized: bool,
    metric: Metric,
    candidates: Vec<Vec<i64>>,
    dists: Vec<Vec<f64>>,
    /// (row, query, slot) of every candidate, by row.
    order: Vec<(i64, u32, u32)>,
    next: usize,
    rows_seen: usize,
}

impl StreamedRerank {
    /// Re-ranking of `candidates[i]` for query `i` of `queries` ((m, d)
    /// row-major, raw: normalised here when `normalized`).
    pub fn new(
        queries: &[f32],
        d: usize,
        metric: Metric,
        normalized: bool,
        candidates: Vec<Vec<i64>>,
    ) -> Result<Self> {
        let m = candidates.len();
        if d == 0 || m == 0 || m.checked_mul(d) != Some(queries.len()) {
            return Err(invalid(format!(
                "re-ranking: {} query values are not {m} rows × {d}",
                queries.len()
            )));
        }
        let mut q = queries.to_vec();
        if normalized {
            super::normalize_rows(&mut q, d, "queries", None)?;
        }
        let mut order = Vec::new();
        for (i, c) in candidates.iter().enumerate() {
            for (t, &r) in c.iter().enumerate() {
                if r < 0 {
                    return Err(invalid(format!("query {i}: candidate row {r}")));
                }
                order.push((r, i as u32, t as u32));
            }
        }
        order.sort_unstable();
        let dists = candidates.iter().map(|c| vec![f64::NAN; c.len()]).collect();
        Ok(Self {
            queries: q,
            d,
            normalized,
            metric,
            candidates,
            dists,
            order,
            next: 0,
            rows_seen: 0,
        })
    }

    /// Adds the next `n` rows ((n, d) row-major); their global rows follow
    /// those of the chunks before.
    pub fn add_chunk(&mut self, rows: &[f32], n: usize) -> Result<()> {
        let d = self.d;
        if n.checked_mul(d) != Some(rows.len()) {
            return Err(invalid(format!(
                "a chunk of {} values is not {n} rows × {d}",
                rows.len()
            )));
        }
        let end = (self.rows_seen + n) as i64;
        let mut buf = vec![0f32; d];
        while let Some(&(r, i, t)) = self.order.get(self.next) {
            if r >= end {
                break;
            }
            let local = r as usize - self.rows_seen;
            buf.copy_from_slice(&rows[local * d..(local + 1) * d]);
            let q = &self.queries[i as usize * d..(i as usize + 1) * d];
            self.dists[i as usize][t as usize] =
                exact_sq_dist(q, &mut buf, r as usize, self.normalized)?;
            self.next += 1;
        }
        self.rows_seen += n;
        Ok(())
    }

    /// The k nearest candidates of every query, exactly, once every
    /// candidate's row was seen.
    pub fn finish(self, k: usize) -> Result<Neighbors> {
        if let Some(&(r, i, _)) = self.order.get(self.next) {
            return Err(invalid(format!(
                "query {i}: candidate row {r} is past the {} rows added",
                self.rows_seen
            )));
        }
        let m = self.candidates.len();
        let mut rows = Vec::with_capacity(m * k);
        let mut sq_dists = Vec::with_capacity(m * k);
        for (i, (c, s)) in self.candidates.into_iter().zip(self.dists).enumerate() {
            let best = top_k(s.into_iter().zip(c).collect(), k);
            if best.len() < k {
                return Err(invalid(format!(
                    "query {i}: {} distinct candidates cannot give k = {k} neighbours",
                    best.len()
                )));
            }
            for (dist, r) in best {
                sq_dists.push(dist);
                rows.push(r);
            }
        }
        Ok(Neighbors {
            k,
            metric: self.metric,
            rows,
            sq_dists,
            stats: SearchStats::default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::knn::brute;

    fn data(n: usize, d: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n * d)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    }

    fn l2_neighbors(k: usize, rows: Vec<i64>, sq_dists: Vec<f64>) -> Neighbors {
        Neighbors {
            k,
            metric: Metric::L2,
            rows,
            sq_dists,
            stats: SearchStats::default(),
        }
    }

    fn brute_neighbors(x: &[f32], q: &[f32], d: usize, k: usize) -> Neighbors {
        let (rows, sq_dists) = brute::knn_f64(x, q, d, k, None);
        l2_neighbors(k, rows, sq_dists)
    }

    #[test]
    fn chunked_exact_equals_brute_force() {
        let (n, m, d, k) = (1000, 40, 12, 10);
        let x = data(n, d, 1);
        let q = data(m, d, 2);
        let want = brute_neighbors(&x, &q, d, k);
        for chunk in [7usize, 100, 333, 1000] {
            let mut ex = ChunkedExact::new(&q, m, d, k, &BuildOptions::default()).unwrap();
            for c in x.chunks(chunk * d) {
                ex.add_chunk(c, c.len() / d).unwrap();
            }
            assert_eq!(ex.rows_seen(), n);
            let got = ex.finish().unwrap();
            assert_eq!(got.rows, want.rows, "chunk {chunk}");
            assert_eq!(got.sq_dists, want.sq_dists, "chunk {chunk}");
        }
    }

    #[test]
    fn compare_of_exact_with_itself_is_perfect() {
        let (n, m, d, k) = (300, 20, 8, 10);
        let x = data(n, d, 3);
        let q = data(m, d, 4);
        let e = brute_neighbors(&x, &q, d, k);
        let c = compare(&e, &e, Reduce::Mean).unwrap();
        assert_eq!(c.recall, 1.0);
        assert_eq!(c.exact_sets, m);
        assert_eq!(c.score_rel_err_max, 0.0);
        assert_eq!(c.score_rel_bias, 0.0);
    }

    /// An "approximate" answer made by hand from brute force: each query
    /// loses its j-th nearest neighbour (j = query % 3, 0 = none lost) to
    /// the (k+1)-th. Recall and score error are then known in closed form.
    #[test]
    fn compare_counts_recall_and_score_error_against_brute_force() {
        let (n, m, d, k) = (500, 30, 6, 10);
        let x = data(n, d, 5);
        let q = data(m, d, 6);
        let exact = brute_neighbors(&x, &q, d, k);
        let wide = brute_neighbors(&x, &q, d, k + 1);
        let mut approx = exact.clone();
        let mut want_hits = 0usize;
        let mut want_rel = Vec::new();
        for i in 0..m {
            let lose = i % 3;
            let row = &mut approx.rows[i * k..(i + 1) * k];
            let sq = &mut approx.sq_dists[i * k..(i + 1) * k];
            let exact_mean: f64 = (0..k)
                .map(|t| exact.sq_dists[i * k + t].sqrt())
                .sum::<f64>()
                / k as f64;
            if lose == 0 {
                want_hits += k;
                want_rel.push(0.0);
                continue;
            }
            // Drop neighbour k - lose, append the (k+1)-th.
            let drop = k - lose;
            let mut r: Vec<i64> = row.to_vec();
            let mut s: Vec<f64> = sq.to_vec();
            r.remove(drop);
            s.remove(drop);
            r.push(wide.rows[i * (k + 1) + k]);
            s.push(wide.sq_dists[i * (k + 1) + k]);
            row.copy_from_slice(&r);
            sq.copy_from_slice(&s);
            want_hits += k - 1;
            let approx_mean: f64 = s.iter().map(|v| v.sqrt()).sum::<f64>() / k as f64;
            want_rel.push((approx_mean - exact_mean) / exact_mean);
        }
        let c = compare(&approx, &exact, Reduce::Mean).unwrap();
        assert_eq!(c.queries, m);
        assert_eq!(c.exact_sets, m.div_ceil(3));
        assert!((c.recall - want_hits as f64 / (m * k) as f64).abs() < 1e-15);
        let mean = want_rel.iter().sum::<f64>() / m as f64;
        assert!((c.score_rel_err_mean - mean).abs() < 1e-12);
        // Missing a neighbour can only make the mean larger.
        assert!((c.score_rel_bias - mean).abs() < 1e-12);
        let max = want_rel.iter().cloned().fold(0.0, f64::max);
        assert!((c.score_rel_err_max - max).abs() < 1e-15);
        assert!(c.score_rel_err_max > 0.0);
    }

    #[test]
    fn compare_refuses_mismatched_shapes() {
        let x = data(100, 4, 7);
        let q = data(5, 4, 8);
        let a = brute_neighbors(&x, &q, 4, 10);
        let b = brute_neighbors(&x, &q, 4, 5);
        assert!(compare(&a, &b, Reduce::Mean).is_err());
        let q2 = data(6, 4, 9);
        let c = brute_neighbors(&x, &q2, 4, 10);
        assert!(compare(&a, &c, Reduce::Mean).is_err());
    }

    fn exact_of(x: &[f32], q: &[f32], d: usize, k: usize, normalize: bool) -> Neighbors {
        let opts = BuildOptions {
            normalize,
            ..BuildOptions::default()
        };
        let mut ex = ChunkedExact::new(q, q.len() / d, d, k, &opts).unwrap();
        ex.add_chunk(x, x.len() / d).unwrap();
        ex.finish().unwrap()
    }

    fn rerank_all(
        x: &[f32],
        q: &[f32],
        d: usize,
        k: usize,
        normalized: bool,
        cands: &[Vec<i64>],
    ) -> Neighbors {
        let src = SliceRows::new(x, d).unwrap();
        let mut qn = q.to_vec();
        if normalized {
            crate::knn::normalize_rows(&mut qn, d, "queries", None).unwrap();
        }
        let mut buf = Vec::new();
        let mut rows = Vec::new();
        let mut sq_dists = Vec::new();
        for (i, c) in cands.iter().enumerate() {
            for (s, r) in
                rerank_query(&qn[i * d..(i + 1) * d], c, k, normalized, &src, &mut buf).unwrap()
            {
                rows.push(r);
                sq_dists.push(s);
            }
        }
        l2_neighbors(k, rows, sq_dists)
    }

    /// Candidates holding the true top-k (shuffled among others) re-rank
    /// to exactly the exact search's rows and distance bits, on raw and on
    /// normalised rows.
    #[test]
    fn rerank_of_a_superset_is_the_exact_search() {
        let (n, m, d, k) = (800, 25, 16, 10);
        let x = data(n, d, 11);
        let q = data(m, d, 12);
        for normalized in [false, true] {
            let exact = exact_of(&x, &q, d, k, normalized);
            let wide = exact_of(&x, &q, d, 3 * k, normalized);
            let cands: Vec<Vec<i64>> = (0..m)
                .map(|i| {
                    let mut c = wide.rows[i * 3 * k..(i + 1) * 3 * k].to_vec();
                    c.reverse();
                    c.push(c[0]); // a duplicate counts once
                    c
                })
                .collect();
            let got = rerank_all(&x, &q, d, k, normalized, &cands);
            assert_eq!(got.rows, exact.rows, "normalized {normalized}");
            assert_eq!(got.sq_dists, exact.sq_dists, "normalized {normalized}");
            let c = compare(&got, &exact, Reduce::Mean).unwrap();
            assert_eq!((c.recall, c.score_rel_err_max), (1.0, 0.0));
        }
    }

    /// A candidate list missing the j-th true neighbour re-ranks to the
    /// other k − 1 and the (k+1)-th: the score can only grow.
    #[test]
    fn rerank_missing_a_neighbour_takes_the_next_one() {
        let (n, m, d, k) = (600, 20, 10, 10);
        let x = data(n, d, 13);
        let q = data(m, d, 14);
        let exact = exact_of(&x, &q, d, k, false);
        let wide = exact_of(&x, &q, d, k + 5, false);
        let cands: Vec<Vec<i64>> = (0..m)
            .map(|i| {
                let mut c = wide.rows[i * (k + 5)..(i + 1) * (k + 5)].to_vec();
                c.remove(i % k);
                c
            })
            .collect();
        let got = rerank_all(&x, &q, d, k, false, &cands);
        for i in 0..m {
            let mut want: Vec<i64> = exact.rows[i * k..(i + 1) * k].to_vec();
            want.remove(i % k);
            want.push(wide.rows[i * (k + 5) + k]);
            assert_eq!(&got.rows[i * k..(i + 1) * k], &want[..], "query {i}");
        }
        let c = compare(&got, &exact, Reduce::Mean).unwrap();
        assert!((c.recall - (k - 1) as f64 / k as f64).abs() < 1e-12);
        assert!(c.score_rel_bias > 0.0);
        assert!((c.score_rel_bias - c.score_rel_err_mean).abs() < 1e-15);
    }

    #[test]
    fn streamed_rerank_equals_random_access_rerank() {
        let (n, m, d, k) = (700, 15, 9, 10);
        let x = data(n, d, 15);
        let q = data(m, d, 16);
        let mut s = 99u64;
        let cands: Vec<Vec<i64>> = (0..m)
            .map(|_| {
                (0..40)
                    .map(|_| {
                        s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                        ((s >> 33) % n as u64) as i64
                    })
                    .collect()
            })
            .collect();
        for normalized in [false, true] {
            let want = rerank_all(&x, &q, d, k, normalized, &cands);
            for chunk in [1usize, 64, 700] {
                let mut sr =
                    StreamedRerank::new(&q, d, Metric::L2, normalized, cands.clone()).unwrap();
                for c in x.chunks(chunk * d) {
                    sr.add_chunk(c, c.len() / d).unwrap();
                }
                let got = sr.finish(k).unwrap();
                assert_eq!(got.rows, want.rows, "chunk {chunk}");
                assert_eq!(got.sq_dists, want.sq_dists, "chunk {chunk}");
            }
        }
        // Rows that never arrive are an error, not a silent gap.
        let mut sr = StreamedRerank::new(&q, d, Metric::L2, false, cands).unwrap();
        sr.add_chunk(&x[..100 * d], 100).unwrap();
        let e = sr.finish(k).unwrap_err().to_string();
        assert!(e.contains("past the 100 rows added"), "{e}");
    }

    #[test]
    fn rerank_refuses_bad_candidates_and_rows() {
        let (d, k) = (4, 3);
        let mut x = data(20, d, 17);
        let q = data(1, d, 18);
        let src = SliceRows::new(&x, d).unwrap();
        let mut buf = Vec::new();
        let e = rerank_query(&q, &[0, 1, 20], k, false, &src, &mut buf)
            .unwrap_err()
            .to_string();
        assert!(e.contains("candidate row 20 is not one of the 20"), "{e}");
        let e = rerank_query(&q, &[0, 1], k, false, &src, &mut buf)
            .unwrap_err()
            .to_string();
        assert!(e.contains("2 candidates cannot give k = 3"), "{e}");
        let e = rerank_query(&q, &[0, 1, 1], k, false, &src, &mut buf)
            .unwrap_err()
            .to_string();
        assert!(e.contains("2 distinct candidates"), "{e}");
        x[5 * d + 2] = f32::NAN;
        let src = SliceRows::new(&x, d).unwrap();
        let e = rerank_query(&q, &[0, 5, 6], k, false, &src, &mut buf)
            .unwrap_err()
            .to_string();
        assert!(e.contains("row 5, column 2"), "{e}");
        assert!(SliceRows::new(&x[..7], d).is_err());
    }

    #[test]
    fn sample_is_distinct_sorted_and_seeded() {
        let s = sample_queries(1000, 50, 3);
        assert_eq!(s.len(), 50);
        assert!(s.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(s, sample_queries(1000, 50, 3));
        assert_eq!(sample_queries(10, 50, 3), (0..10).collect::<Vec<_>>());
    }
}
