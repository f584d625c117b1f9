//! Every SIMD kernel of the exact search (`DISTAL_KNN_KERNEL`) against the
//! scalar reference: the same neighbour rows, bit-identical distances and
//! the same counters, on both candidate paths (full GEMM and PCA bound),
//! with exclusion groups, ties, and sizes that are not multiples of the
//! vector widths. A kernel this CPU cannot run is reported as skipped.

use distal_core::knn::{
    BuildOptions, Kernel, KnnIndex, Metric, Neighbors, Pruning, SearchOptions, brute, kernel_info,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The kernels to compare with scalar: each one this CPU runs, resolved
/// through the parser of `DISTAL_KNN_KERNEL`. The others print a line.
fn kernels() -> Vec<Kernel> {
    let mut out = Vec::new();
    for k in Kernel::ALL {
        if k == Kernel::Scalar {
            continue;
        }
        match Kernel::from_request(k.name()) {
            Ok(got) => {
                assert_eq!(got, k);
                out.push(k);
            }
            Err(e) => {
                assert!(!k.is_supported());
                println!("skipped: kernel {k} ({e})");
            }
        }
    }
    out
}

fn search(
    index: &KnnIndex,
    q: &[f32],
    k: usize,
    groups: Option<&[i64]>,
    kernel: Kernel,
) -> Neighbors {
    let m = q.len() / index.dim();
    let opts = SearchOptions {
        kernel: Some(kernel),
        profile: false,
    };
    let (nn, prof) = index
        .search_with(q, m, k, groups, &opts, &|_| {})
        .unwrap_or_else(|e| panic!("kernel {kernel}: {e}"));
    assert!(prof.is_none());
    nn
}

/// Same rows, same distances to the bit, same counters.
fn assert_same(want: &Neighbors, got: &Neighbors, what: &str) {
    assert_eq!(want.rows, got.rows, "{what}: neighbour rows");
    let wb: Vec<u64> = want.sq_dists.iter().map(|v| v.to_bits()).collect();
    let gb: Vec<u64> = got.sq_dists.iter().map(|v| v.to_bits()).collect();
    assert_eq!(wb, gb, "{what}: distances (bits)");
    assert_eq!(want.stats, got.stats, "{what}: search counters");
}

/// Compares every kernel with scalar on one index and query set; returns
/// the scalar answer.
fn check_all(
    kernels: &[Kernel],
    index: &KnnIndex,
    q: &[f32],
    k: usize,
    groups: Option<&[i64]>,
    what: &str,
) -> Neighbors {
    let want = search(index, q, k, groups, Kernel::Scalar);
    for &kernel in kernels {
        let got = search(index, q, k, groups, kernel);
        assert_same(&want, &got, &format!("{what}, kernel {kernel}"));
    }
    want
}

fn uniform(rng: &mut ChaCha8Rng, len: usize) -> Vec<f32> {
    (0..len).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// Rows near a `rank`-dimensional subspace (so the PCA bound prunes).
fn structured(rng: &mut ChaCha8Rng, n: usize, d: usize, rank: usize, noise: f32) -> Vec<f32> {
    let basis = uniform(rng, rank * d);
    let mut x = Vec::with_capacity(n * d);
    for _ in 0..n {
        let z = uniform(rng, rank);
        for c in 0..d {
            let mut v = 5.0;
            for (l, zl) in z.iter().enumerate() {
                v += 3.0 * zl * basis[l * d + c];
            }
            x.push(v + noise * rng.random_range(-1.0f32..1.0));
        }
    }
    x
}

#[test]
fn kernels_match_scalar_on_the_full_path() {
    let ks = kernels();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // d and N around and off the vector widths (8 and 16 f32, 8 f64) and
    // the 32-row scan.
    for &d in &[1usize, 3, 7, 8, 9, 16, 31, 33, 67, 130] {
        for &n in &[1usize, 5, 31, 32, 33, 100, 257] {
            let mut x = uniform(&mut rng, n * d);
            if n > 4 {
                // Duplicate rows: equal distances, broken by the lower row.
                let (a, b) = x.split_at_mut(3 * d);
                b[..d].copy_from_slice(&a[..d]);
            }
            let q = uniform(&mut rng, 9 * d);
            let opts = BuildOptions {
                pruning: Pruning::Off,
                ..BuildOptions::default()
            };
            let index = KnnIndex::build(&x, n, d, None, &opts).unwrap();
            for k in [1, 3.min(n), 10.min(n), n] {
                let want = check_all(&ks, &index, &q, k, None, &format!("full d={d} n={n} k={k}"));
                assert_eq!(want.stats.full_queries, 9, "the full path ran");
                // And the reference itself is the float64 brute force.
                let (rows, _) = brute::knn_f64(&x, &q, d, k, None);
                assert_eq!(want.rows, rows, "d={d} n={n} k={k}: brute force");
            }
        }
    }
}

#[test]
fn kernels_match_scalar_on_the_pca_path() {
    let ks = kernels();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for &(n, d, r) in &[
        (3000usize, 67usize, 8usize),
        (2500, 128, 5),
        (1999, 203, 12),
    ] {
        let x = structured(&mut rng, n, d, 4, 0.05);
        // Queries near the data, plus a few far off (which the bound may
        // not settle: those fall back to the full path).
        let mut q = structured(&mut rng, 300, d, 4, 0.05);
        q.extend(uniform(&mut rng, 3 * d).iter().map(|v| 40.0 * v));
        let opts = BuildOptions {
            pruning: Pruning::Dims(r),
            ..BuildOptions::default()
        };
        let index = KnnIndex::build(&x, n, d, None, &opts).unwrap();
        for k in [1, 10, 40] {
            let want = check_all(
                &ks,
                &index,
                &q,
                k,
                None,
                &format!("pca n={n} d={d} r={r} k={k}"),
            );
            assert!(
                want.stats.pruned_queries > 250,
                "the PCA path answered only {} of 303 queries",
                want.stats.pruned_queries
            );
            for i in (0..303).step_by(37) {
                let (rows, _) = brute::knn_f64(&x, &q[i * d..(i + 1) * d], d, k, None);
                assert_eq!(&want.rows[i * k..(i + 1) * k], &rows[..], "query {i}");
            }
        }
    }
}

#[test]
fn kernels_match_scalar_with_exclusion_groups() {
    let ks = kernels();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (n, d) = (2100, 70);
    let x = structured(&mut rng, n, d, 3, 0.1);
    // Episodes of 50 frames; the queries are frames of the index itself, so
    // their own episode (their nearest rows) must be skipped.
    let groups: Vec<i64> = (0..n as i64).map(|i| i / 50).collect();
    let picks: Vec<usize> = (0..n).step_by(13).collect();
    let mut q = Vec::new();
    let mut qg = Vec::new();
    for &i in &picks {
        q.extend_from_slice(&x[i * d..(i + 1) * d]);
        qg.push(groups[i]);
    }
    for pruning in [Pruning::Off, Pruning::Dims(6)] {
        let opts = BuildOptions {
            pruning,
            ..BuildOptions::default()
        };
        let index = KnnIndex::build(&x, n, d, Some(&groups), &opts).unwrap();
        for k in [1, 7, 50] {
            let want = check_all(
                &ks,
                &index,
                &q,
                k,
                Some(&qg),
                &format!("groups {pruning:?} k={k}"),
            );
            for (t, &i) in picks.iter().enumerate() {
                for &row in &want.rows[t * k..(t + 1) * k] {
                    assert_ne!(groups[row as usize], groups[i], "own episode returned");
                }
            }
            let (rows, _) = brute::knn_f64(&x, &q, d, k, Some((&groups, &qg)));
            assert_eq!(want.rows, rows, "{pruning:?} k={k}: brute force");
        }
    }
}

#[test]
fn kernels_match_scalar_on_ties_and_cosine() {
    let ks = kernels();
    // Small integers: many rows at exactly the same distance (and lower
    // bounds that tie), where the heap's strict `<` and the row order decide.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (n, d) = (1500, 41);
    let x: Vec<f32> = (0..n * d).map(|_| rng.random_range(0..3) as f32).collect();
    let q: Vec<f32> = (0..40 * d).map(|_| rng.random_range(0..3) as f32).collect();
    for pruning in [Pruning::Off, Pruning::Dims(4)] {
        let opts = BuildOptions {
            pruning,
            ..BuildOptions::default()
        };
        let index = KnnIndex::build(&x, n, d, None, &opts).unwrap();
        for k in [1, 16, 33] {
            let want = check_all(&ks, &index, &q, k, None, &format!("ties {pruning:?} k={k}"));
            let (rows, _) = brute::knn_f64(&x, &q, d, k, None);
            assert_eq!(want.rows, rows, "ties {pruning:?} k={k}: brute force");
        }
    }
    let x = uniform(&mut rng, 900 * 24);
    let q = uniform(&mut rng, 20 * 24);
    let opts = BuildOptions {
        metric: Metric::Cosine,
        ..BuildOptions::default()
    };
    let index = KnnIndex::build(&x, 900, 24, None, &opts).unwrap();
    check_all(&ks, &index, &q, 5, None, "cosine");
}

#[test]
fn a_kernel_the_cpu_lacks_is_an_error_not_a_fallback() {
    let x: Vec<f32> = (0..64).map(|i| i as f32).collect();
    let index = KnnIndex::build(&x, 16, 4, None, &BuildOptions::default()).unwrap();
    let mut any = false;
    for k in Kernel::ALL.into_iter().filter(|k| !k.is_supported()) {
        any = true;
        let opts = SearchOptions {
            kernel: Some(k),
            profile: false,
        };
        let e = index
            .search_with(&x[..4], 1, 1, None, &opts, &|_| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cannot run") && e.contains("scalar"),
            "kernel {k}: {e}"
        );
        let e = Kernel::from_request(k.name()).unwrap_err().to_string();
        assert!(
            e.contains("DISTAL_KNN_KERNEL") && e.contains("scalar"),
            "{e}"
        );
    }
    if !any {
        println!("skipped: this CPU runs every kernel, none to refuse");
    }
    let e = Kernel::from_request("avx9000").unwrap_err().to_string();
    assert!(
        e.contains("DISTAL_KNN_KERNEL") && e.contains("unknown") && e.contains("scalar"),
        "{e}"
    );
}

#[test]
fn kernel_info_and_profile_report_the_selection() {
    let info = kernel_info().unwrap();
    assert!(info.supported.contains(&Kernel::Scalar));
    assert!(info.supported.contains(&info.selected));
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = info.cpu_flags.contains(&"avx2") && info.cpu_flags.contains(&"fma");
        assert_eq!(avx2, Kernel::V3.is_supported(), "{info}");
        if Kernel::V4.is_supported() {
            assert!(info.cpu_flags.contains(&"avx512f"), "{info}");
        }
    }
    let text = info.to_string();
    assert!(text.contains(info.selected.name()) && text.contains("DISTAL_KNN_KERNEL"));

    // The profile: every phase that ran is counted, and nothing else.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (n, d) = (2000, 64);
    let x = structured(&mut rng, n, d, 3, 0.05);
    let q = structured(&mut rng, 64, d, 3, 0.05);
    let opts = BuildOptions {
        pruning: Pruning::Dims(6),
        ..BuildOptions::default()
    };
    let index = KnnIndex::build(&x, n, d, None, &opts).unwrap();
    for kernel in std::iter::once(Kernel::Scalar).chain(kernels()) {
        let o = SearchOptions {
            kernel: Some(kernel),
            profile: true,
        };
        let (nn, prof) = index.search_with(&q, 64, 5, None, &o, &|_| {}).unwrap();
        let p = prof.expect("a profile was asked for");
        assert_eq!(p.kernel, Some(kernel));
        assert!(nn.stats.pruned_queries > 0);
        assert!(p.pca_gemm_s > 0.0 && p.pca_rescore_s > 0.0 && p.pca_select_s >= 0.0);
        assert!(p.wall_s > 0.0 && p.total_s() > 0.0);
        if nn.stats.full_queries == 0 {
            assert_eq!(p.full_gemm_s, 0.0);
            assert_eq!(p.full_rescore_s, 0.0);
        }
        assert_same(
            &search(&index, &q, 5, None, Kernel::Scalar),
            &nn,
            "profiled",
        );
    }
}
