//! The exact kNN index against references: numpy float64 and faiss fixtures
//! (tools/fixtures/gen_knn.py), and the brute-force f64 search on random data.

use std::path::PathBuf;

use distal_core::knn::{BuildOptions, KnnIndex, Metric, Pruning, Reduce, brute};
use proptest::prelude::*;
use rand::{RngExt, SeedableRng};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/knn")
        .join(name)
}

fn npy<T: npyz::Deserialize>(name: &str) -> (Vec<T>, Vec<u64>) {
    let f = std::fs::File::open(fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    let npy = npyz::NpyFile::new(std::io::BufReader::new(f)).unwrap();
    let shape = npy.shape().to_vec();
    (npy.into_vec().unwrap(), shape)
}

fn opts(pruning: Pruning) -> BuildOptions {
    BuildOptions {
        pruning,
        ..BuildOptions::default()
    }
}

/// Relative difference, with exact zeros required to stay exact zeros.
fn rel(a: f64, b: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).abs() / a.abs().max(b.abs())
    }
}

#[test]
fn matches_numpy_float64_on_every_fixture() {
    for case in ["gauss", "dups", "offset", "k_eq_n", "d1"] {
        let (x, xs) = npy::<f32>(&format!("{case}.x.npy"));
        let (q, qs) = npy::<f32>(&format!("{case}.q.npy"));
        let (k, _) = npy::<i64>(&format!("{case}.k.npy"));
        let (want_d2, _) = npy::<f64>(&format!("{case}.exact_d2.npy"));
        let (want_i, _) = npy::<i64>(&format!("{case}.exact_i.npy"));
        let (faiss_d2, _) = npy::<f32>(&format!("{case}.faiss_d2.npy"));
        let (n, d, m, k) = (
            xs[0] as usize,
            xs[1] as usize,
            qs[0] as usize,
            k[0] as usize,
        );
        for pruning in [Pruning::Off, Pruning::Dims(d.div_ceil(3))] {
            let index = KnnIndex::build(&x, n, d, None, &opts(pruning)).unwrap();
            let nn = index.search(&q, m, k, None).unwrap();
            assert_eq!(nn.rows, want_i, "{case} {pruning:?}: neighbour rows");
            let mut worst = 0f64;
            let mut faiss_worst = 0f64;
            for t in 0..m * k {
                worst = worst.max(rel(nn.sq_dists[t], want_d2[t]));
                faiss_worst = faiss_worst.max(rel(f64::from(faiss_d2[t]), want_d2[t]));
            }
            // Both are f64 sums of the same exact terms in different orders.
            assert!(worst <= 1e-12, "{case}: max relative error {worst:e}");
            if case == "offset" {
                // What the tolerance buys over faiss's float32 expansion.
                assert!(
                    faiss_worst > 1e-3,
                    "faiss fixture should show cancellation: {faiss_worst:e}"
                );
            }
        }
    }
}

#[test]
fn duplicates_have_distance_exactly_zero() {
    let (x, xs) = npy::<f32>("dups.x.npy");
    let (q, qs) = npy::<f32>("dups.q.npy");
    let index = KnnIndex::build(
        &x,
        xs[0] as usize,
        xs[1] as usize,
        None,
        &BuildOptions::default(),
    )
    .unwrap();
    let nn = index.search(&q, qs[0] as usize, 10, None).unwrap();
    // Queries 0..14 are copies of index rows; rows 60..70 duplicate rows 0..10.
    for i in 0..14 {
        assert_eq!(nn.sq_dists[i * 10], 0.0, "query {i}");
    }
    assert_eq!(
        &nn.rows[4 * 10..4 * 10 + 2],
        &[0, 60],
        "tie broken by the lower row"
    );
}

/// Embedding-like data: a few latent directions, a large common offset, noise.
fn structured(
    rng: &mut rand_chacha::ChaCha8Rng,
    n: usize,
    d: usize,
    latent: usize,
    offset: f32,
    noise: f32,
) -> Vec<f32> {
    let basis: Vec<f32> = (0..latent * d)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let mut out = Vec::with_capacity(n * d);
    let mut z = vec![0f32; latent];
    for i in 0..n {
        if i % 50 == 0 {
            z.iter_mut()
                .for_each(|v| *v = rng.random_range(-3.0f32..3.0));
        }
        z.iter_mut()
            .for_each(|v| *v += rng.random_range(-0.1f32..0.1));
        for c in 0..d {
            let mut s = offset;
            for (l, zl) in z.iter().enumerate() {
                s += zl * basis[l * d + c] / (1.0 + l as f32);
            }
            out.push(s + noise * rng.random_range(-1.0f32..1.0));
        }
    }
    out
}

#[test]
fn pca_bound_prunes_structured_data_and_stays_exact() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (n, d, m, k) = (9000, 288, 60, 10);
    let x = structured(&mut rng, n, d, 12, 40.0, 0.05);
    let q = structured(&mut rng, m, d, 12, 40.0, 0.05);
    let index = KnnIndex::build(&x, n, d, None, &opts(Pruning::Auto)).unwrap();
    assert_eq!(index.meta().pca_dim, 64);
    let nn = index.search(&q, m, k, None).unwrap();
    let (want_rows, want_d2) = brute::knn_f64(index.rows(), &q, d, k, None);
    assert_eq!(nn.rows, want_rows);
    assert_eq!(
        nn.sq_dists, want_d2,
        "same f64 rescoring as the brute force"
    );
    assert!(nn.stats.pruned_queries > m / 2, "{:?}", nn.stats);
    assert!(nn.stats.rescored < m * n / 20, "{:?}", nn.stats);
}

#[test]
fn isotropic_noise_falls_back_to_the_full_path_and_stays_exact() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (n, d, m, k) = (3000, 64, 40, 10);
    let x: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let q: Vec<f32> = (0..m * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let index = KnnIndex::build(&x, n, d, None, &opts(Pruning::Dims(8))).unwrap();
    let nn = index.search(&q, m, k, None).unwrap();
    let (want_rows, want_d2) = brute::knn_f64(&x, &q, d, k, None);
    assert_eq!(nn.rows, want_rows);
    assert_eq!(nn.sq_dists, want_d2);
    assert!(nn.stats.full_queries > 0, "{:?}", nn.stats);
}

#[test]
fn huge_offset_tiny_spread_is_exact() {
    // ‖x‖² ≈ 1e10 while neighbour distances are ~1e-4: a float32
    // ‖q‖² + ‖x‖² − 2q·x would be pure rounding noise here.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (n, d, m, k) = (500, 100, 30, 5);
    let x: Vec<f32> = (0..n * d)
        .map(|_| 1e4 + rng.random_range(-0.01f32..0.01))
        .collect();
    let q: Vec<f32> = (0..m * d)
        .map(|_| 1e4 + rng.random_range(-0.01f32..0.01))
        .collect();
    for pruning in [Pruning::Off, Pruning::Dims(10)] {
        let index = KnnIndex::build(&x, n, d, None, &opts(pruning)).unwrap();
        let nn = index.search(&q, m, k, None).unwrap();
        let (want_rows, want_d2) = brute::knn_f64(&x, &q, d, k, None);
        assert_eq!(nn.rows, want_rows, "{pruning:?}");
        assert_eq!(nn.sq_dists, want_d2, "{pruning:?}");
    }
}

#[test]
fn excludes_the_query_episode() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (n, d, k) = (400, 8, 10);
    let x: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let groups: Vec<i64> = (0..n as i64).map(|i| i / 40).collect();
    let index = KnnIndex::build(&x, n, d, Some(&groups), &BuildOptions::default()).unwrap();
    // Score the indexed set itself: no frame may find its own episode.
    let nn = index.search(&x, n, k, Some(&groups)).unwrap();
    for i in 0..n {
        for &r in &nn.rows[i * k..(i + 1) * k] {
            assert_ne!(
                groups[r as usize], groups[i],
                "frame {i} matched its own episode"
            );
        }
    }
    let (want_rows, want_d2) = brute::knn_f64(&x, &x, d, k, Some((&groups, &groups)));
    assert_eq!(nn.rows, want_rows);
    assert_eq!(nn.sq_dists, want_d2);
}

#[test]
fn subsampling_is_seeded_and_reports_source_rows() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let (n, d) = (1000, 4);
    let x: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let o = |seed| BuildOptions {
        max_frames: Some(100),
        seed,
        ..BuildOptions::default()
    };
    let a = KnnIndex::build(&x, n, d, None, &o(0)).unwrap();
    let b = KnnIndex::build(&x, n, d, None, &o(0)).unwrap();
    let c = KnnIndex::build(&x, n, d, None, &o(1)).unwrap();
    assert_eq!(a.len(), 100);
    assert_eq!(a.source_rows(), b.source_rows());
    assert_ne!(a.source_rows(), c.source_rows());
    assert!(a.source_rows().windows(2).all(|w| w[0] < w[1]));
    // A query equal to a kept source row finds that source row at distance 0.
    let r = a.source_rows()[17] as usize;
    let nn = a.search(&x[r * d..(r + 1) * d], 1, 1, None).unwrap();
    assert_eq!(nn.rows, vec![r as i64]);
    assert_eq!(nn.sq_dists, vec![0.0]);
    assert_eq!(a.meta().source_count, n);
}

#[test]
fn cosine_and_kth_reductions() {
    let x = [1.0f32, 0.0, 0.0, 2.0, 1.0, 1.0, -1.0, 0.0];
    let index = KnnIndex::build(
        &x,
        4,
        2,
        None,
        &BuildOptions {
            metric: Metric::Cosine,
            ..BuildOptions::default()
        },
    )
    .unwrap();
    let nn = index.search(&[3.0, 0.0], 1, 3, None).unwrap();
    assert_eq!(nn.rows, vec![0, 2, 1]);
    let want = [0.0, 1.0 - 1.0 / 2f64.sqrt(), 1.0];
    for (g, w) in nn.distances().iter().zip(want) {
        assert!((g - w).abs() < 1e-7, "{:?}", nn.distances());
    }
    let kth = nn.score(Reduce::Kth)[0];
    let mean = nn.score(Reduce::Mean)[0];
    assert!((kth - 1.0).abs() < 1e-7);
    assert!((mean - want.iter().sum::<f64>() / 3.0).abs() < 1e-7);
}

#[test]
fn save_load_round_trip_is_identical() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    let (n, d, m, k) = (600, 40, 25, 7);
    let x = structured(&mut rng, n, d, 5, 3.0, 0.1);
    let q = structured(&mut rng, m, d, 5, 3.0, 0.1);
    let groups: Vec<i64> = (0..n as i64).map(|i| i / 50).collect();
    let index = KnnIndex::build(&x, n, d, Some(&groups), &opts(Pruning::Dims(6))).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("train.index.safetensors");
    index.save(&path).unwrap();
    let loaded = KnnIndex::load(&path).unwrap();
    assert_eq!(loaded.meta(), index.meta());
    assert_eq!(loaded.groups(), index.groups());
    let qg: Vec<i64> = (0..m as i64).collect();
    assert_eq!(
        loaded.search(&q, m, k, Some(&qg)).unwrap(),
        index.search(&q, m, k, Some(&qg)).unwrap()
    );
    // No temporary files left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn load_rejects_bad_files_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.safetensors");
    let e = KnnIndex::load(&missing).err().unwrap().to_string();
    assert!(e.contains("nope.safetensors"), "{e}");
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"definitely not safetensors").unwrap();
    let e = KnnIndex::load(&junk).err().unwrap().to_string();
    assert!(
        e.contains("junk.safetensors") && e.contains("header"),
        "{e}"
    );
    // A valid safetensors file that is not an index.
    let other = dir.path().join("other.safetensors");
    let data = [0u8; 8];
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2], &data).unwrap();
    safetensors::serialize_to_file([("w", view)], None, &other).unwrap();
    let e = KnnIndex::load(&other).err().unwrap().to_string();
    assert!(e.contains("distal_index"), "{e}");
}

fn err<T>(r: Result<T, distal_core::Error>) -> String {
    r.err().map(|e| e.to_string()).unwrap_or_default()
}

#[test]
fn clear_errors_on_bad_input() {
    let x = [0.0f32, 1.0, 2.0, 3.0];
    let o = BuildOptions::default();
    assert!(err(KnnIndex::build(&x, 0, 2, None, &o)).contains("empty"));
    assert!(err(KnnIndex::build(&x, 3, 2, None, &o)).contains("not 3 rows"));
    assert!(err(KnnIndex::build(&[0.0, f32::NAN], 1, 2, None, &o)).contains("non-finite"));
    let zero = BuildOptions {
        metric: Metric::Cosine,
        ..BuildOptions::default()
    };
    assert!(
        err(KnnIndex::build(&[0.0, 0.0, 1.0, 0.0], 2, 2, None, &zero))
            .contains("row 0 is all zeros")
    );
    let index = KnnIndex::build(&x, 2, 2, None, &o).unwrap();
    assert!(err(index.search(&[0.0, 0.0], 1, 3, None)).contains("k = 3 exceeds"));
    assert!(err(index.search(&[0.0, 0.0], 1, 0, None)).contains("k must be"));
    assert!(err(index.search(&[0.0, 0.0, 0.0], 1, 1, None)).contains("dimension 2"));
    assert!(err(index.search(&[f32::INFINITY, 0.0], 1, 1, None)).contains("non-finite"));
    assert!(err(index.search(&[], 0, 1, None)).contains("no queries"));
    assert!(err(index.search(&[0.0, 0.0], 1, 1, Some(&[0]))).contains("without groups"));
    let g = KnnIndex::build(&x, 2, 2, Some(&[4, 5]), &o).unwrap();
    assert!(err(g.search(&[0.0, 0.0], 1, 2, Some(&[4]))).contains("outside its group"));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// The index equals the brute-force f64 search: the same rows in the same
    /// order and bitwise the same distances, with duplicates, offsets, k = N
    /// and pruning forced on.
    #[test]
    fn equals_brute_force(
        n in 1usize..120,
        d in 1usize..40,
        m in 1usize..20,
        k_frac in 0.0f64..1.0,
        offset in prop_oneof![Just(0.0f32), Just(100.0f32), Just(-3e3f32)],
        dup_every in 0usize..5,
        prune in any::<bool>(),
        seed in any::<u64>(),
    ) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut x: Vec<f32> = (0..n * d).map(|_| offset + rng.random_range(-1.0f32..1.0)).collect();
        if dup_every > 0 {
            for i in (dup_every..n).step_by(dup_every + 1) {
                let (src, dst) = (i - dup_every, i);
                for c in 0..d { x[dst * d + c] = x[src * d + c]; }
            }
        }
        let mut q: Vec<f32> = (0..m * d).map(|_| offset + rng.random_range(-1.0f32..1.0)).collect();
        if n > 0 { q[..d].copy_from_slice(&x[..d]); }
        let k = 1 + ((n - 1) as f64 * k_frac) as usize;
        let pruning = if prune { Pruning::Dims(d.div_ceil(2)) } else { Pruning::Off };
        let index = KnnIndex::build(&x, n, d, None, &opts(pruning)).unwrap();
        let nn = index.search(&q, m, k, None).unwrap();
        let (want_rows, want_d2) = brute::knn_f64(&x, &q, d, k, None);
        prop_assert_eq!(nn.rows, want_rows);
        prop_assert_eq!(nn.sq_dists, want_d2);
    }
}
