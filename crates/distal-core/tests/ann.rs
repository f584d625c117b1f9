//! The approximate index (`ann` feature) against brute force, on small data:
//! its neighbours are close to exact, the check's recall and score error
//! are computed correctly, and its file round-trips and refuses damage.
#![cfg(feature = "ann")]

use distal_core::knn::ann::{AnnBuilder, AnnIndex, AnnOptions};
use distal_core::knn::approx::{ChunkedExact, SliceRows, compare};
use distal_core::knn::{BuildOptions, Metric, Neighbors, Reduce, SearchStats, brute};

/// Clustered data: 20 centres in d dims, rows scattered around them.
fn data(n: usize, d: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut u = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f32 / (1u64 << 53) as f32 - 0.5
    };
    let centres: Vec<f32> = (0..20 * d).map(|_| 4.0 * u()).collect();
    let mut out = Vec::with_capacity(n * d);
    for i in 0..n {
        let c = (i * 7) % 20;
        for j in 0..d {
            out.push(10.0 + centres[c * d + j] + u());
        }
    }
    out
}

fn exact(x: &[f32], q: &[f32], d: usize, k: usize) -> Neighbors {
    let (rows, sq_dists) = brute::knn_f64(x, q, d, k, None);
    Neighbors {
        k,
        metric: Metric::L2,
        rows,
        sq_dists,
        stats: SearchStats::default(),
    }
}

fn build(x: &[f32], n: usize, d: usize, chunk: usize, opts: &AnnOptions) -> AnnIndex {
    let mut b = AnnBuilder::new(d, n, opts, &x[..chunk.min(n) * d], chunk.min(n)).unwrap();
    for c in x.chunks(chunk * d) {
        b.add_chunk(c, c.len() / d).unwrap();
    }
    assert_eq!(b.len(), n);
    b.finish().unwrap()
}

#[test]
fn approximate_neighbours_are_close_to_brute_force_and_the_check_is_right() {
    let (n, m, d, k) = (3000, 60, 24, 10);
    // Queries from the same clusters (held-out rows).
    let all = data(n + m, d, 1);
    let (x, q) = all.split_at(n * d);
    let index = build(x, n, d, 700, &AnnOptions::default());
    let nn = index.search(q, m, k, &|_| {}).unwrap();
    let want = exact(x, q, d, k);

    // The check, recomputed here from its definition.
    let mut hits = 0;
    let mut rel = Vec::new();
    let (sa, se) = (nn.score(Reduce::Mean), want.score(Reduce::Mean));
    for i in 0..m {
        let e = &want.rows[i * k..(i + 1) * k];
        hits += nn.rows[i * k..(i + 1) * k]
            .iter()
            .filter(|r| e.contains(r))
            .count();
        rel.push((sa[i] - se[i]).abs() / se[i]);
    }
    let c = compare(&nn, &want, Reduce::Mean).unwrap();
    assert_eq!(c.queries, m);
    assert!((c.recall - hits as f64 / (m * k) as f64).abs() < 1e-15);
    let mean = rel.iter().sum::<f64>() / m as f64;
    assert!((c.score_rel_err_mean - mean).abs() < 1e-12);
    assert_eq!(c.score_rel_err_max, rel.iter().cloned().fold(0.0, f64::max));

    // HNSW on 3000 clustered rows with ef = 64 is close to exact (the
    // misses are near-ties, reordered by f16 rounding: the score barely
    // moves), and f16 storage of centred rows costs well under 1% of it.
    // (The graph is built by parallel inserts, so the exact figures vary
    // from run to run.)
    assert!(c.recall > 0.85, "recall {}", c.recall);
    assert!(
        c.score_rel_err_mean < 0.01,
        "error {}",
        c.score_rel_err_mean
    );

    // The chunked exact reference equals brute force.
    let mut ce = ChunkedExact::new(q, m, d, k, &BuildOptions::default()).unwrap();
    for chunk in x.chunks(1024 * d) {
        ce.add_chunk(chunk, chunk.len() / d).unwrap();
    }
    let ce = ce.finish().unwrap();
    assert_eq!(ce.rows, want.rows);
    assert_eq!(ce.sq_dists, want.sq_dists);
}

/// A PCA-reduced index underestimates distances (a projection only shrinks
/// them, up to f16 rounding). Re-ranking reads the true rows: every
/// returned distance is the exact search's for that row, the reduction's
/// underestimate is gone, and the score can only err upwards.
#[test]
fn reranked_search_has_exact_distances_and_no_reduction_bias() {
    let (n, m, d, k) = (2000, 30, 32, 10);
    let x = data(n, d, 3);
    let q = data(m, d, 4);
    let opts = AnnOptions {
        reduce_dim: Some(8),
        ..AnnOptions::default()
    };
    let index = build(&x, n, d, 2000, &opts);
    assert_eq!(index.meta().index_dim, 8);
    assert!(index.meta().pca_explained.unwrap() > 0.0);
    let src = SliceRows::new(&x, d).unwrap();
    index.check_source(&src, 16).unwrap();
    let want = exact(&x, &q, d, k);
    let plain = compare(
        &index.search(&q, m, k, &|_| {}).unwrap(),
        &want,
        Reduce::Mean,
    )
    .unwrap();
    let nn = index.search_reranked(&q, m, k, 40, &src, &|_| {}).unwrap();
    let c = compare(&nn, &want, Reduce::Mean).unwrap();
    // The exact index's distance of each returned row.
    let full = exact(&x, &q, d, n);
    for i in 0..m {
        for t in 0..k {
            let r = nn.rows[i * k + t];
            let at = full.rows[i * n..(i + 1) * n]
                .iter()
                .position(|&x| x == r)
                .unwrap();
            let e = full.sq_dists[i * n + at];
            assert!(
                (nn.sq_dists[i * k + t] - e).abs() <= 1e-12 * e,
                "query {i} row {r}"
            );
        }
        assert!(
            nn.sq_dists[i * k..(i + 1) * k]
                .windows(2)
                .all(|w| w[0] <= w[1])
        );
    }
    assert!(
        plain.score_rel_bias < 0.0,
        "plain bias {}",
        plain.score_rel_bias
    );
    assert!(
        c.score_rel_bias >= 0.0,
        "reranked bias {}",
        c.score_rel_bias
    );
    assert!(
        c.score_rel_err_mean < plain.score_rel_err_mean,
        "reranked {} plain {}",
        c.score_rel_err_mean,
        plain.score_rel_err_mean
    );
    assert!(c.recall >= plain.recall);
    // Fewer candidates than k cannot work.
    let e = index
        .search_reranked(&q, m, k, k - 1, &src, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("cannot give k = 10"), "{e}");
}

/// The re-ranking source must be the rows the index was built from.
#[test]
fn check_source_refuses_other_rows() {
    let (n, d) = (500, 16);
    let x = data(n, d, 5);
    for reduce_dim in [None, Some(4)] {
        let opts = AnnOptions {
            reduce_dim,
            ..AnnOptions::default()
        };
        let index = build(&x, n, d, 500, &opts);
        index
            .check_source(&SliceRows::new(&x, d).unwrap(), 16)
            .unwrap();
        // Other features of the same shape.
        let other = data(n, d, 6);
        let e = index
            .check_source(&SliceRows::new(&other, d).unwrap(), 16)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not match the index: row 0"), "{e}");
        // The same rows in another order (two shards swapped).
        let mut swapped = x[250 * d..].to_vec();
        swapped.extend_from_slice(&x[..250 * d]);
        let e = index
            .check_source(&SliceRows::new(&swapped, d).unwrap(), 16)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not match the index"), "{e}");
        // Fewer rows.
        let e = index
            .check_source(&SliceRows::new(&x[..100 * d], d).unwrap(), 16)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("100 rows of dimension 16, the index holds 500"),
            "{e}"
        );
        let e = index
            .search_reranked(
                &x[..d],
                1,
                10,
                40,
                &SliceRows::new(&x[..100 * d], d).unwrap(),
                &|_| {},
            )
            .unwrap_err()
            .to_string();
        assert!(e.contains("holds 100 rows"), "{e}");
    }
}

#[test]
fn saved_index_searches_identically_and_refuses_damage() {
    let (n, m, d, k) = (1500, 20, 16, 10);
    let x = data(n, d, 5);
    let q = data(m, d, 6);
    let index = build(&x, n, d, 500, &AnnOptions::default());
    let a = index.search(&q, m, k, &|_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.ann");
    index.save(&path).unwrap();
    // Only the file itself: no temporary left beside it.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let loaded = AnnIndex::load(&path, true).unwrap();
    assert_eq!(loaded.len(), n);
    let b = loaded.search(&q, m, k, &|_| {}).unwrap();
    assert_eq!(a.rows, b.rows);
    assert_eq!(a.sq_dists, b.sq_dists);
    drop(loaded);

    // A flipped byte in the HNSW bytes: the checksum catches it.
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[200] ^= 0xff;
    let bad = dir.path().join("bad.ann");
    std::fs::write(&bad, &bytes).unwrap();
    let e = AnnIndex::load(&bad, true)
        .err()
        .expect("damaged")
        .to_string();
    assert!(e.contains("bad.ann") && e.contains("checksum"), "{e}");

    // Truncated, and not an index at all.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() - 3]).unwrap();
    let e = AnnIndex::load(&bad, true)
        .err()
        .expect("truncated")
        .to_string();
    assert!(e.contains("magic"), "{e}");
    std::fs::write(&bad, b"not an index at all, just some bytes here").unwrap();
    assert!(AnnIndex::load(&bad, false).is_err());
}

#[test]
fn bad_input_is_an_error() {
    let d = 8;
    let x = data(100, d, 7);
    let opts = AnnOptions::default();
    let mut b = AnnBuilder::new(d, 100, &opts, &x, 100).unwrap();
    let mut nan = x[..10 * d].to_vec();
    nan[3] = f32::NAN;
    assert!(b.add_chunk(&nan, 10).is_err());
    assert!(b.add_chunk(&x[..5], 1).is_err());
    b.add_chunk(&x, 100).unwrap();
    assert!(b.add_chunk(&x[..d], 1).is_err(), "over capacity");
    let index = b.finish().unwrap();
    assert!(index.search(&x[..d], 1, 101, &|_| {}).is_err());
    assert!(index.search(&x[..d - 1], 1, 5, &|_| {}).is_err());
    let bad_r = AnnOptions {
        reduce_dim: Some(9),
        ..AnnOptions::default()
    };
    assert!(AnnBuilder::new(d, 100, &bad_r, &x, 100).is_err());
}
