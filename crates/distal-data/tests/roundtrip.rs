//! Write → read round trips through distal-data's own writer and reader.

mod common;

use common::*;
use distal_data::{
    Column, Dataset, DatasetWriter, Error, FeatureSpec, Frame, Value, WriterOptions,
};

fn siblings(dir: &std::path::Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

#[test]
fn round_trip_values_images_tasks_extras() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    write(&root, WriterOptions::default()).unwrap();
    // Nothing but the dataset beside it: the temporary directory is gone.
    assert_eq!(siblings(tmp.path()), vec!["ds".to_string()]);

    let ds = Dataset::open(&root).unwrap();
    let lens: Vec<usize> = plan().iter().map(|p| p.0).collect();
    let total: usize = lens.iter().sum();
    assert_eq!(ds.num_episodes(), 4);
    assert_eq!(ds.num_frames(), total);
    assert_eq!(ds.fps(), 15);
    let info = ds.info();
    assert_eq!(info.codebase_version, "v3.0");
    assert_eq!(info.robot_type.as_deref(), Some("distal_test"));
    assert_eq!(info.total_tasks, 3);
    assert_eq!(info.splits.get("train").map(String::as_str), Some("0:4"));
    assert_eq!(info.video_path, None);
    assert_eq!(info.chunks_size, 1000);
    // User features in order, then LeRobot's defaults.
    let names: Vec<&str> = ds.features().iter().map(|f| f.name.as_str()).collect();
    let mut want: Vec<String> = features().iter().map(|f| f.name.clone()).collect();
    want.extend(distal_data::DEFAULT_FEATURES.iter().map(|s| s.to_string()));
    assert_eq!(names, want);
    assert_eq!(
        ds.feature("observation.images.cam").unwrap().shape,
        vec![H as usize, W as usize, 3]
    );
    assert_eq!(
        ds.feature("observation.state").unwrap().names,
        Some(serde_json::json!(["x", "y", "z", "w"]))
    );
    assert_eq!(
        ds.tasks(),
        &["push the block", "pick the cube", "stack the cups"]
    );

    let mut from = 0;
    for (ep, (len, overrides)) in plan().into_iter().enumerate() {
        let e = ds.episode(ep).unwrap();
        assert_eq!((e.episode_index, e.length), (ep, len));
        assert_eq!(
            (e.dataset_from_index, e.dataset_to_index),
            (from, from + len)
        );
        let mut want_tasks = vec![TASKS[ep].to_string()];
        if ep == 2 {
            want_tasks.push("stack the cups".into());
        }
        assert_eq!(e.tasks, want_tasks);

        let fr = ds.read_episode(ep, None).unwrap();
        assert_eq!(fr.len(), len);
        for (i, over) in overrides.iter().enumerate().take(len) {
            assert_eq!(fr.index[i], (from + i) as i64);
            assert_eq!(fr.episode_index[i], ep as i64);
            assert_eq!(fr.frame_index[i], i as i64);
            assert_eq!(fr.timestamp[i], (i as f64 / 15.0) as f32);
            let task = over.unwrap_or(TASKS[ep]);
            assert_eq!(ds.task(fr.task_index[i]), Some(task));
            let f = frame(ep, i, len);
            for (name, col) in &fr.columns {
                assert_eq!(
                    col.value(i).as_ref(),
                    f.get(name),
                    "{name} ep {ep} frame {i}"
                );
            }
        }
        assert_eq!(fr.columns.len(), features().len());
        from += len;
    }

    assert_eq!(ds.episode_of(0), Some(0));
    assert_eq!(ds.episode_of(5), Some(1));
    assert_eq!(ds.episode_of(6), Some(2));
    assert_eq!(ds.episode_of(total - 1), Some(3));
    assert_eq!(ds.episode_of(total), None);

    // The sidecar: extras where given, the bare index elsewhere.
    assert_eq!(
        ds.episode_extra(0).unwrap()["variant"],
        "push_block/camera/0"
    );
    assert_eq!(ds.episode_extra(0).unwrap()["hidden"]["friction"], 0.4);
    assert_eq!(
        ds.episode_extra(1).unwrap(),
        &serde_json::json!({"episode_index": 1})
    );
    assert_eq!(ds.episode_extra(2).unwrap()["episode_index"], 2);
    assert!(ds.episode_extra(4).is_none());

    // A column subset across episodes.
    let part = ds
        .read_frames(3..9, Some(&["action", "next.done"]))
        .unwrap();
    assert_eq!(part.len(), 6);
    assert_eq!(part.columns.len(), 2);
    assert_eq!(part.index, (3..9).collect::<Vec<i64>>());
    assert_eq!(
        part.column("next.done").unwrap().as_bool().unwrap(),
        &[false, true, true, false, false, false]
    );
    assert!(ds.read_frames(0..total + 1, None).is_err());
    assert!(ds.read_episode(4, None).is_err());
    assert!(matches!(
        ds.read_frames(0..1, Some(&["nope"])),
        Err(Error::Format { .. })
    ));
}

/// Stats written by the writer agree with a direct computation.
#[test]
fn stats_match_direct_computation() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    write(&root, WriterOptions::default()).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let all = ds.read_frames(0..ds.num_frames(), None).unwrap();

    let check = |got: &distal_data::FeatureStats, rows: &[Vec<f64>], what: &str| {
        let n = rows.len() as f64;
        let d = rows[0].len();
        assert_eq!(got.count as usize, rows.len(), "{what} count");
        assert_eq!(got.mean.len(), d, "{what} dims");
        for j in 0..d {
            let col: Vec<f64> = rows.iter().map(|r| r[j]).collect();
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
            let min = col.iter().copied().fold(f64::INFINITY, f64::min);
            let max = col.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let tol = 1e-9 * (1.0 + max.abs().max(min.abs()));
            assert!(
                (got.mean[j] - mean).abs() < tol,
                "{what} mean[{j}] {} vs {mean}",
                got.mean[j]
            );
            assert!(
                (got.std[j] - var.sqrt()).abs() < tol,
                "{what} std[{j}] {} vs {}",
                got.std[j],
                var.sqrt()
            );
            assert_eq!(got.min[j], min, "{what} min[{j}]");
            assert_eq!(got.max[j], max, "{what} max[{j}]");
            for (k, _) in distal_data::stats::QUANTILES {
                let q = got.quantile(k).unwrap()[j];
                assert!(
                    q >= min - 1e-9 && q <= max + 1e-9,
                    "{what} {k}[{j}] = {q} outside [{min}, {max}]"
                );
            }
        }
    };
    let rows_of = |name: &str, range: std::ops::Range<usize>| -> Vec<Vec<f64>> {
        let c = all.column(name).unwrap();
        range
            .map(|i| match c.value(i).unwrap() {
                Value::Float32(v) => v.iter().map(|&x| x as f64).collect(),
                Value::Float64(v) => v,
                Value::Int64(v) => v.iter().map(|&x| x as f64).collect(),
                Value::Bool(v) => v.iter().map(|&x| x as u8 as f64).collect(),
                other => panic!("{other:?}"),
            })
            .collect()
    };
    let img_rows = |range: std::ops::Range<usize>| -> Vec<Vec<f64>> {
        let imgs = all
            .column("observation.images.cam")
            .unwrap()
            .as_images()
            .unwrap();
        let mut rows = Vec::new();
        for img in &imgs[range] {
            for px in img.as_bytes().chunks(3) {
                rows.push(px.iter().map(|&b| b as f64 / 255.0).collect());
            }
        }
        rows
    };
    let numeric = [
        "observation.state",
        "action",
        "observation.f64",
        "observation.counter",
        "next.reward",
        "next.done",
        "next.success",
    ];
    for e in ds.episodes() {
        for name in numeric {
            check(
                &e.stats[name],
                &rows_of(name, e.frames()),
                &format!("ep {} {name}", e.episode_index),
            );
        }
        // Image stats are per channel over the pixels of all frames (< 100).
        let s = &e.stats["observation.images.cam"];
        assert_eq!(s.shape, vec![3, 1, 1]);
        let mut s_px = s.clone();
        s_px.count = img_rows(e.frames()).len() as u64;
        check(
            &s_px,
            &img_rows(e.frames()),
            &format!("ep {} image", e.episode_index),
        );
        assert_eq!(s.count as usize, e.length);
        assert!(
            !e.stats.contains_key("observation.note"),
            "no stats for strings"
        );
        // Default features get stats too, as in LeRobot.
        assert_eq!(e.stats["index"].min, vec![e.dataset_from_index as f64]);
        assert_eq!(e.stats["frame_index"].max, vec![(e.length - 1) as f64]);
    }
    // meta/stats.json: the aggregate equals the direct computation over all frames.
    let agg = ds.stats().unwrap();
    for name in numeric {
        check(
            &agg[name],
            &rows_of(name, 0..ds.num_frames()),
            &format!("all {name}"),
        );
    }
    let mut s = agg["observation.images.cam"].clone();
    assert_eq!(s.count as usize, ds.num_frames());
    s.count = img_rows(0..ds.num_frames()).len() as u64;
    check(&s, &img_rows(0..ds.num_frames()), "all image");
    // A single-frame episode: quantiles are the mean (LeRobot's rule).
    let one = &ds.episode(1).unwrap().stats["observation.state"];
    assert_eq!(one.quantile("q50").unwrap(), one.mean.as_slice());
}

/// Tiny size limit and chunks of 2 files: many files, several chunks,
/// same content.
#[test]
fn file_and_chunk_rollover() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    let opts = WriterOptions {
        data_files_size_in_mb: 0.001, // 1 KB: one episode per file
        chunks_size: 2,
        ..Default::default()
    };
    write(&root, opts).unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.info().data_files_size_in_mb, 0.001);
    assert_eq!(ds.info().chunks_size, 2);
    let files: Vec<&str> = (0..4).map(|e| ds.episode_data_file(e).unwrap()).collect();
    let mut distinct = files.clone();
    distinct.dedup();
    assert!(distinct.len() >= 3, "expected rollover, got {files:?}");
    assert!(
        files.iter().any(|f| f.starts_with("data/chunk-001/")),
        "{files:?}"
    );
    for e in ds.episodes() {
        let p = root.join(ds.episode_data_file(e.episode_index).unwrap());
        assert!(p.is_file(), "{}", p.display());
        assert_eq!(
            ds.info().data_file(e.data_chunk_index, e.data_file_index),
            ds.episode_data_file(e.episode_index).unwrap()
        );
    }
    // Chunk/file indices advance as LeRobot's update_chunk_file_indices.
    let idx: Vec<(usize, usize)> = ds
        .episodes()
        .iter()
        .map(|e| (e.data_chunk_index, e.data_file_index))
        .collect();
    for w in idx.windows(2) {
        let (a, b) = (w[0], w[1]);
        assert!(
            b == a || b == (a.0, a.1 + 1) || (a.1 == 1 && b == (a.0 + 1, 0)),
            "{idx:?}"
        );
    }

    // Same frames as a dataset written in one file.
    let one = tmp.path().join("one");
    write(&one, WriterOptions::default()).unwrap();
    let ds1 = Dataset::open(&one).unwrap();
    assert_eq!(
        ds1.episode_data_file(3).unwrap(),
        "data/chunk-000/file-000.parquet"
    );
    let a = ds.read_frames(0..ds.num_frames(), None).unwrap();
    let b = ds1.read_frames(0..ds1.num_frames(), None).unwrap();
    assert_eq!(a, b);
    // A range that crosses files.
    let mid = ds.read_frames(3..8, None).unwrap();
    assert_eq!(mid.index, (3..8).collect::<Vec<i64>>());
    let ep_meta_files = std::fs::read_dir(root.join("meta/episodes"))
        .unwrap()
        .count();
    assert!(ep_meta_files >= 1);
}

#[test]
fn many_episodes_episode_metadata_rollover() {
    // 25 one-frame episodes with a tiny limit: several meta/episodes files.
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    let opts = WriterOptions {
        data_files_size_in_mb: 0.002,
        chunks_size: 1000,
        ..Default::default()
    };
    let mut w =
        DatasetWriter::create_with(&root, 30, None, vec![FeatureSpec::float32("x", 1)], opts)
            .unwrap();
    for ep in 0..25 {
        for fr in 0..2 {
            w.add_frame(Frame::new().with("x", (ep * 10 + fr) as f32))
                .unwrap();
        }
        w.save_episode(&format!("task {}", ep % 4)).unwrap();
    }
    w.finish().unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.num_episodes(), 25);
    assert_eq!(ds.tasks().len(), 4);
    assert_eq!(ds.info().robot_type, None);
    let n_meta: usize = std::fs::read_dir(root.join("meta/episodes/chunk-000"))
        .unwrap()
        .count();
    assert!(
        n_meta >= 2,
        "episode metadata should roll over, got {n_meta} file(s)"
    );
    for ep in [0usize, 9, 10, 24] {
        let f = ds.read_episode(ep, None).unwrap();
        assert_eq!(
            f.column("x").unwrap().as_f32().unwrap(),
            &[(ep * 10) as f32, (ep * 10 + 1) as f32]
        );
        assert_eq!(
            ds.task(f.task_index[0]),
            Some(format!("task {}", ep % 4).as_str())
        );
    }
}

#[test]
fn writer_rejects_bad_input_without_side_effects() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    let feats = || {
        vec![
            FeatureSpec::float32("s", 2),
            FeatureSpec::image("cam", 2, 3),
            FeatureSpec::bool("done", 1),
        ]
    };
    let good = || {
        Frame::new()
            .with("s", [1.0f32, 2.0])
            .with(
                "cam",
                distal_data::RgbImage::new(3, 2, vec![7; 18]).unwrap(),
            )
            .with("done", false)
    };
    // Declarations.
    for bad in [
        vec![FeatureSpec::float32("a/b", 1)],
        vec![FeatureSpec::float32("index", 1)],
        vec![FeatureSpec::float32("x", 1), FeatureSpec::float32("x", 2)],
        vec![FeatureSpec::float32("x", 0)],
        vec![FeatureSpec::new("x", distal_data::Dtype::Image, vec![2, 2])],
    ] {
        let e = DatasetWriter::create(&root, 10, None, bad).unwrap_err();
        assert!(matches!(e, Error::Input { .. }), "{e}");
    }
    let e = DatasetWriter::create(
        &root,
        10,
        None,
        vec![FeatureSpec::new(
            "v",
            distal_data::Dtype::Video,
            vec![2, 2, 3],
        )],
    )
    .unwrap_err();
    assert!(matches!(e, Error::Unsupported { .. }), "{e}");
    assert!(!root.exists());

    let mut w = DatasetWriter::create(&root, 10, None, feats()).unwrap();
    let cases: Vec<(Frame, &str)> = vec![
        (
            Frame::new().with("s", [1.0f32, 2.0]).with("done", false),
            "cam",
        ),
        (good().with("extra", 1.0f32), "extra"),
        (good().with("index", 3i64), "index"),
        (good().with("s", [1.0f32]), "s"),
        (good().with("s", [1.0f64, 2.0]), "s"),
        (good().with("done", 1i64), "done"),
        (
            good().with(
                "cam",
                distal_data::RgbImage::new(2, 3, vec![0; 18]).unwrap(),
            ),
            "cam",
        ),
    ];
    for (f, feature) in cases {
        match w.add_frame(f) {
            Err(Error::Input {
                feature: got,
                message,
            }) => assert_eq!(got, feature, "{message}"),
            other => panic!("expected an input error for {feature}, got {other:?}"),
        }
        assert_eq!(w.pending_frames(), 0);
    }
    assert!(matches!(w.save_episode("t"), Err(Error::Usage(_))));
    w.add_frame(good()).unwrap();
    w.add_frame(good().with_timestamp(0.5)).unwrap();
    assert!(
        w.save_episode_with_extra("t", serde_json::json!([1]))
            .is_err()
    );
    assert!(
        w.save_episode_with_extra("t", serde_json::json!({"episode_index": 7}))
            .is_err()
    );
    assert_eq!(w.pending_frames(), 2, "a refused save keeps the frames");
    assert_eq!(w.save_episode("t").unwrap(), 0);
    w.add_frame(good()).unwrap();
    // Unsaved frames: finish refuses, and nothing is left behind.
    assert!(matches!(w.finish(), Err(Error::Usage(_))));
    assert!(!root.exists());
    assert!(
        siblings(tmp.path()).is_empty(),
        "{:?}",
        siblings(tmp.path())
    );
}

#[test]
fn no_partial_output_after_failure_or_drop() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    // Dropped before finish.
    {
        let mut w =
            DatasetWriter::create(&root, 10, None, vec![FeatureSpec::float32("x", 1)]).unwrap();
        w.add_frame(Frame::new().with("x", 1.0f32)).unwrap();
        w.save_episode("t").unwrap();
        assert_eq!(
            siblings(tmp.path()).len(),
            1,
            "one temporary directory while writing"
        );
    }
    assert!(!root.exists());
    assert!(siblings(tmp.path()).is_empty());

    // An I/O failure mid-way (the temporary directory vanishes): the
    // writer refuses further work, and nothing appears at root.
    let mut w = DatasetWriter::create(&root, 10, None, vec![FeatureSpec::float32("x", 1)]).unwrap();
    let t = tmp.path().join(&siblings(tmp.path())[0]);
    std::fs::remove_dir_all(&t).unwrap();
    std::fs::write(&t, b"not a directory").unwrap();
    w.add_frame(Frame::new().with("x", 1.0f32)).unwrap();
    let e = w.save_episode("t").unwrap_err();
    assert!(matches!(e, Error::Io { .. }), "{e}");
    assert!(matches!(
        w.add_frame(Frame::new().with("x", 1.0f32)),
        Err(Error::Usage(_))
    ));
    assert!(w.finish().is_err());
    assert!(!root.exists());
    std::fs::remove_file(&t).unwrap();

    // Empty dataset: refused.
    let w = DatasetWriter::create(&root, 10, None, vec![FeatureSpec::float32("x", 1)]).unwrap();
    assert!(matches!(w.finish(), Err(Error::Usage(_))));
    assert!(siblings(tmp.path()).is_empty());
}

#[test]
fn destination_rules() {
    let tmp = tempfile::tempdir().unwrap();
    let feats = || vec![FeatureSpec::float32("x", 1)];
    // Non-empty directory, or a file: refused.
    let full = tmp.path().join("full");
    std::fs::create_dir(&full).unwrap();
    std::fs::write(full.join("keep.txt"), b"x").unwrap();
    assert!(matches!(
        DatasetWriter::create(&full, 10, None, feats()),
        Err(Error::Exists { .. })
    ));
    let file = tmp.path().join("file");
    std::fs::write(&file, b"x").unwrap();
    assert!(matches!(
        DatasetWriter::create(&file, 10, None, feats()),
        Err(Error::Exists { .. })
    ));
    // An empty directory is replaced; missing parents are created.
    for root in [tmp.path().join("empty"), tmp.path().join("a/b/c")] {
        if root.ends_with("empty") {
            std::fs::create_dir(&root).unwrap();
        }
        let mut w = DatasetWriter::create(&root, 10, None, feats()).unwrap();
        w.add_frame(Frame::new().with("x", 2.0f32)).unwrap();
        w.save_episode("t").unwrap();
        assert_eq!(w.finish().unwrap(), root);
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(
            ds.read_episode(0, None).unwrap().column("x"),
            Some(&Column::Float32 {
                width: 1,
                data: vec![2.0]
            })
        );
    }
    assert_eq!(std::fs::read_to_string(full.join("keep.txt")).unwrap(), "x");
}
