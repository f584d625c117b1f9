//! `distal knn --approx` end to end: shards streamed into the index, the
//! reported recall and score error checked against a brute force computed
//! here, the saved index, and bad input. Without the `ann` feature, a clear
//! error.

use std::path::Path;
use std::process::{Command, Output};

use npyz::WriterBuilder;

fn distal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(args)
        .output()
        .expect("the distal binary runs")
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[allow(dead_code)]
fn write_f32(path: &Path, data: &[f32], shape: &[u64]) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(f)
        .begin_nd()
        .unwrap();
    w.extend(data.iter()).unwrap();
    w.finish().unwrap();
}

#[allow(dead_code)]
fn data(n: usize, d: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut u = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f32 / (1u64 << 53) as f32 - 0.5
    };
    let centres: Vec<f32> = (0..10 * d).map(|_| 4.0 * u()).collect();
    (0..n)
        .flat_map(|i| (0..d).map(move |j| (i, j)))
        .map(|(i, j)| centres[(i % 10) * d + j] + u())
        .collect()
}

#[cfg(not(feature = "ann"))]
#[test]
fn approx_without_the_feature_says_how_to_enable_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d.npy");
    let o = distal(&[
        "knn",
        "--approx",
        "--index-features",
        "t.npy",
        "--query",
        "q.npy",
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--features ann"), "{e}");
    assert!(!out.exists());
}

#[cfg(feature = "ann")]
#[test]
fn approx_reports_recall_and_score_error_as_brute_force_gives_them() {
    let (d, k) = (16, 10);
    let (n0, n1, m) = (1200, 800, 50);
    let x = data(n0 + n1, d, 1);
    let q = data(m, d, 2);
    let dir = tempfile::tempdir().unwrap();
    let (t0, t1, qf) = (
        dir.path().join("t0.npy"),
        dir.path().join("t1.npy"),
        dir.path().join("q.npy"),
    );
    write_f32(&t0, &x[..n0 * d], &[n0 as u64, d as u64]);
    write_f32(&t1, &x[n0 * d..], &[n1 as u64, d as u64]);
    write_f32(&qf, &q, &[m as u64, d as u64]);
    let (out, idx, nn, ann) = (
        dir.path().join("d.npy"),
        dir.path().join("i.npy"),
        dir.path().join("x/t.ann"),
        dir.path().join("nn.npy"),
    );
    let o = distal(&[
        "knn",
        "--approx",
        "--index-features",
        p(&t0),
        "--index-features",
        p(&t1),
        "--query",
        p(&qf),
        "--out",
        p(&out),
        "--out-indices",
        p(&ann),
        "--save-index",
        p(&nn),
        "--check",
        "50",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["indexed"], n0 + n1);
    let check = &report["check"];
    assert_eq!(check["queries"], m);

    // Brute force here, over both shards as one matrix.
    let (rows, sq) = distal_core::knn::brute::knn_f64(&x, &q, d, k, None);
    let got_rows: Vec<i64> = npyz::NpyFile::new(&std::fs::read(&ann).unwrap()[..])
        .unwrap()
        .into_vec()
        .unwrap();
    let got_d: Vec<f32> = npyz::NpyFile::new(&std::fs::read(&out).unwrap()[..])
        .unwrap()
        .into_vec()
        .unwrap();
    assert_eq!(report["rerank"], 4 * k, "re-ranking is on by default");
    let mut hits = 0;
    let mut rel = 0.0;
    let mut whole = 0;
    for i in 0..m {
        let e = &rows[i * k..(i + 1) * k];
        let h = got_rows[i * k..(i + 1) * k]
            .iter()
            .filter(|r| e.contains(r))
            .count();
        hits += h;
        let se: f64 = sq[i * k..(i + 1) * k].iter().map(|s| s.sqrt()).sum::<f64>() / k as f64;
        rel += (f64::from(got_d[i]) - se).abs() / se;
        // Re-ranked distances are exact: a query whose k neighbours were all
        // found has the exact score, and a miss can only raise it.
        if h == k {
            whole += 1;
            assert!((f64::from(got_d[i]) - se).abs() <= 1e-6 * se, "query {i}");
        } else {
            assert!(f64::from(got_d[i]) >= se * (1.0 - 1e-6), "query {i}");
        }
    }
    assert!(whole > 0);
    assert!(check["score_rel_bias"].as_f64().unwrap() >= 0.0);
    let recall = hits as f64 / (m * k) as f64;
    assert!((check["recall"].as_f64().unwrap() - recall).abs() < 1e-12);
    // The reported error is of the f64 scores; the file holds them as f32.
    assert!((check["score_rel_err_mean"].as_f64().unwrap() - rel / m as f64).abs() < 1e-6);
    assert!(recall > 0.5, "recall {recall}");

    // The saved index, re-ranked against the same shards, gives the same
    // scores.
    // Searches of the saved index, with `extra` arguments, into `out`.
    let saved = |extra: &[&str], out: &Path| {
        let mut a = vec!["knn", "--approx", "--index", p(&nn), "--query", p(&qf)];
        a.extend_from_slice(extra);
        a.extend_from_slice(&["--out", p(out)]);
        distal(&a)
    };
    let out2 = dir.path().join("d2.npy");
    let o = saved(&["--rerank-from", p(&t0), "--rerank-from", p(&t1)], &out2);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&out2).unwrap());

    // Without the shards it searches the stored vectors only.
    let out3 = dir.path().join("d3.npy");
    let o = saved(&[], &out3);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(report["rerank"].is_null());

    // Asking to re-rank a saved index without its shards is an error.
    let o = saved(&["--rerank", "40"], &out3);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("add --rerank-from"), "{err}");

    // Shards in the wrong order are refused, naming them, and nothing is
    // written.
    let out4 = dir.path().join("d4.npy");
    let o = saved(&["--rerank-from", p(&t1), "--rerank-from", p(&t0)], &out4);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("do not match the index"), "{err}");
    assert!(err.contains("t1.npy"), "{err}");
    assert!(!out4.exists());
    let _ = idx;
}

#[cfg(feature = "ann")]
#[test]
fn approx_bad_input_names_the_file_and_writes_nothing() {
    let d = 8;
    let dir = tempfile::tempdir().unwrap();
    let t = dir.path().join("t.npy");
    let wrong = dir.path().join("wrong_dim.npy");
    let nan = dir.path().join("nan.npy");
    let q = dir.path().join("q.npy");
    write_f32(&t, &data(300, d, 1), &[300, d as u64]);
    write_f32(&wrong, &data(300, d + 1, 1), &[300, d as u64 + 1]);
    let mut bad = data(300, d, 1);
    bad[250 * d + 3] = f32::NAN;
    write_f32(&nan, &bad, &[300, d as u64]);
    write_f32(&q, &data(10, d, 2), &[10, d as u64]);
    let out = dir.path().join("d.npy");
    let saved = dir.path().join("t.ann");
    for (shard, needle) in [(&wrong, "wrong_dim.npy"), (&nan, "row 250")] {
        let o = distal(&[
            "knn",
            "--approx",
            "--index-features",
            p(&t),
            "--index-features",
            p(shard),
            "--query",
            p(&q),
            "--out",
            p(&out),
            "--save-index",
            p(&saved),
        ]);
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(needle), "{e}");
        assert!(!out.exists() && !saved.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            4,
            "no temporary left"
        );
    }
    // Not an approximate index.
    let o = distal(&[
        "knn",
        "--approx",
        "--index",
        p(&t),
        "--query",
        p(&q),
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("t.npy"));
    // Several shards without --approx.
    let o = distal(&[
        "knn",
        "--index-features",
        p(&t),
        "--index-features",
        p(&t),
        "--query",
        p(&q),
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--approx"));
}
