//! The reference: brute-force kNN in f64, one query at a time.
//!
//! O(N·M·d) with no cleverness at all. Tests and `distal bench knn` compare
//! the index against it; it is also a fallback for tiny inputs.

use super::kernel::sq_dist_f64;

/// The exact k nearest rows of `x` ((n, d) row-major) for each query row of
/// `q` ((m, d)), by squared L2 distance in f64, ties broken by the lower row.
/// Rows whose group equals the query's group are skipped when both group
/// arrays are given. Returns `(rows (m, k), squared distances (m, k))`; a
/// query with fewer than k usable rows gets fewer entries, padded with -1 and
/// +inf.
pub fn knn_f64(
    x: &[f32],
    q: &[f32],
    d: usize,
    k: usize,
    groups: Option<(&[i64], &[i64])>,
) -> (Vec<i64>, Vec<f64>) {
    let n = x.len() / d;
    let m = q.len() / d;
    let mut rows = Vec::with_capacity(m * k);
    let mut dists = Vec::with_capacity(m * k);
    for i in 0..m {
        let qi = &q[i * d..(i + 1) * d];
        let mut all: Vec<(f64, usize)> = (0..n)
            .filter(|&j| groups.is_none_or(|(g, qg)| g[j] != qg[i]))
            .map(|j| (sq_dist_f64(qi, &x[j * d..(j + 1) * d]), j))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for t in 0..k {
            match all.get(t) {
                Some(&(dist, j)) => {
                    rows.push(j as i64);
                    dists.push(dist);
                }
                None => {
                    rows.push(-1);
                    dists.push(f64::INFINITY);
                }
            }
        }
    }
    (rows, dists)
}
