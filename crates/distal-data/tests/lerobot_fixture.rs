//! Read a dataset that LeRobot 0.4.4 itself recorded
//! (tests/fixtures/lerobot_v30_tiny, made by
//! tools/fixtures/check_lerobot_roundtrip.py gen) and compare with the
//! values LeRobot was given and the stats LeRobot computed.

use std::path::PathBuf;

use distal_data::{Dataset, DatasetWriter, Dtype, FeatureStats, Frame, Value};
use serde_json::Value as Json;

fn fixture() -> (Dataset, Json) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let ds = Dataset::open(dir.join("lerobot_v30_tiny")).unwrap();
    let exp: Json = serde_json::from_str(
        &std::fs::read_to_string(dir.join("lerobot_v30_tiny.expected.json")).unwrap(),
    )
    .unwrap();
    (ds, exp)
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn f32s(v: &Json) -> Vec<f32> {
    match v {
        Json::Array(a) => a.iter().map(|x| x.as_f64().unwrap() as f32).collect(),
        x => vec![x.as_f64().unwrap() as f32],
    }
}

/// Flatten LeRobot's nested stats JSON (bools as 0/1).
fn flat(v: &Json, out: &mut Vec<f64>) {
    match v {
        Json::Array(a) => a.iter().for_each(|x| flat(x, out)),
        Json::Bool(b) => out.push(*b as u8 as f64),
        x => out.push(x.as_f64().unwrap()),
    }
}

fn stats_equal(got: &FeatureStats, want: &Json, what: &str) {
    for (k, g) in [
        ("min", &got.min),
        ("max", &got.max),
        ("mean", &got.mean),
        ("std", &got.std),
    ] {
        let mut w = Vec::new();
        flat(&want[k], &mut w);
        assert_eq!(g, &w, "{what} {k}");
    }
    assert_eq!(
        got.count,
        want["count"][0].as_u64().unwrap(),
        "{what} count"
    );
    for (q, _) in distal_data::stats::QUANTILES {
        let mut w = Vec::new();
        flat(&want[q], &mut w);
        assert_eq!(got.quantile(q).unwrap(), w.as_slice(), "{what} {q}");
    }
}

#[test]
fn reads_lerobot_written_dataset_identically() {
    let (ds, exp) = fixture();
    let frames = exp["frames"].as_array().unwrap();
    assert_eq!(ds.num_frames(), frames.len());
    assert_eq!(ds.num_episodes(), 3);
    assert_eq!(ds.fps() as u64, exp["fps"].as_u64().unwrap());
    assert_eq!(ds.info().robot_type.as_deref(), Some("distal_test"));
    assert_eq!(
        ds.feature("observation.images.cam").unwrap().dtype,
        Dtype::Image
    );
    let tasks = exp["tasks"].as_object().unwrap();
    assert_eq!(ds.tasks().len(), tasks.len());
    for (t, i) in tasks {
        assert_eq!(ds.task(i.as_i64().unwrap()), Some(t.as_str()));
    }

    let all = ds.read_frames(0..ds.num_frames(), None).unwrap();
    let imgs = all
        .column("observation.images.cam")
        .unwrap()
        .as_images()
        .unwrap();
    for f in frames {
        let i = f["index"].as_u64().unwrap() as usize;
        assert_eq!(all.index[i], i as i64);
        assert_eq!(all.episode_index[i], f["episode_index"].as_i64().unwrap());
        assert_eq!(all.frame_index[i], f["frame_index"].as_i64().unwrap());
        assert_eq!(all.timestamp[i], f["timestamp"].as_f64().unwrap() as f32);
        assert_eq!(ds.task(all.task_index[i]), f["task"].as_str());
        for k in ["observation.state", "action", "next.reward"] {
            assert_eq!(
                all.column(k).unwrap().value(i),
                Some(Value::Float32(f32s(&f[k]))),
                "{k} {i}"
            );
        }
        assert_eq!(
            all.column("next.done").unwrap().value(i),
            Some(Value::Bool(vec![f["next.done"].as_bool().unwrap()]))
        );
        assert_eq!(
            imgs[i].as_bytes(),
            unhex(f["observation.images.cam"].as_str().unwrap()).as_slice(),
            "image {i}"
        );
        assert_eq!((imgs[i].width(), imgs[i].height()), (32, 32));
    }

    // Episode metadata and LeRobot's per-episode stats, as written.
    for (e, want) in ds
        .episodes()
        .iter()
        .zip(exp["episodes"].as_array().unwrap())
    {
        assert_eq!(
            e.episode_index as u64,
            want["episode_index"].as_u64().unwrap()
        );
        assert_eq!(e.length as u64, want["length"].as_u64().unwrap());
        assert_eq!(
            e.dataset_from_index as u64,
            want["dataset_from_index"].as_u64().unwrap()
        );
        assert_eq!(
            e.dataset_to_index as u64,
            want["dataset_to_index"].as_u64().unwrap()
        );
        let wt: Vec<&str> = want["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t.as_str().unwrap())
            .collect();
        assert_eq!(e.tasks, wt);
        let mut by_feature: std::collections::BTreeMap<&str, serde_json::Map<String, Json>> =
            Default::default();
        for (k, v) in want["stats"].as_object().unwrap() {
            let (feat, stat) = k.rsplit_once('/').unwrap();
            by_feature
                .entry(feat)
                .or_default()
                .insert(stat.to_string(), v.clone());
        }
        assert_eq!(e.stats.len(), by_feature.len());
        for (feat, m) in by_feature {
            stats_equal(
                &e.stats[feat],
                &Json::Object(m),
                &format!("episode {} {feat}", e.episode_index),
            );
        }
        // Random access by episode gives the same frames.
        let one = ds
            .read_episode(e.episode_index, Some(&["observation.state"]))
            .unwrap();
        assert_eq!(
            one.index,
            (e.dataset_from_index as i64..e.dataset_to_index as i64).collect::<Vec<_>>()
        );
    }
    // meta/stats.json.
    let st = ds.stats().unwrap();
    for (feat, v) in exp["stats"].as_object().unwrap() {
        stats_equal(&st[feat], v, &format!("stats.json {feat}"));
    }
    assert_eq!(st["observation.images.cam"].shape, vec![3, 1, 1]);
}

/// Re-record LeRobot's dataset through distal's writer: same frames, and
/// stats that agree with LeRobot's (except image std, which LeRobot 0.4.4
/// computes from overflowed uint8 squares).
#[test]
fn rewriting_lerobot_dataset_reproduces_it() {
    let (ds, _) = fixture();
    let user: Vec<_> = ds
        .features()
        .iter()
        .filter(|f| !f.is_default())
        .cloned()
        .collect();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("again");
    let mut w = DatasetWriter::create(
        &root,
        ds.fps(),
        ds.info().robot_type.as_deref(),
        user.clone(),
    )
    .unwrap();
    for e in ds.episodes() {
        let fr = ds.read_episode(e.episode_index, None).unwrap();
        for i in 0..fr.len() {
            let mut f = Frame::new().with_task(ds.task(fr.task_index[i]).unwrap());
            for (k, c) in &fr.columns {
                f = f.with(k.clone(), c.value(i).unwrap());
            }
            w.add_frame(f).unwrap();
        }
        w.save_episode(&e.tasks[0]).unwrap();
    }
    w.finish().unwrap();
    let again = Dataset::open(&root).unwrap();
    assert_eq!(again.tasks(), ds.tasks());
    let n = ds.num_frames();
    assert_eq!(
        again.read_frames(0..n, None).unwrap(),
        ds.read_frames(0..n, None).unwrap()
    );
    assert_eq!(again.features(), ds.features());

    let close = |a: &[f64], b: &[f64], what: &str| {
        assert_eq!(a.len(), b.len(), "{what}");
        let scale = 1.0 + b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x - y).abs() <= 1e-6 * scale,
                "{what}: distal {a:?} vs lerobot {b:?}"
            );
        }
    };
    for (mine, theirs) in again.episodes().iter().zip(ds.episodes()) {
        assert_eq!(mine.tasks, theirs.tasks);
        for (feat, t) in &theirs.stats {
            let m = &mine.stats[feat];
            let what = format!("episode {} {feat}", mine.episode_index);
            assert_eq!(m.shape, t.shape, "{what}");
            assert_eq!(m.count, t.count, "{what}");
            close(&m.min, &t.min, &format!("{what} min"));
            close(&m.max, &t.max, &format!("{what} max"));
            close(&m.mean, &t.mean, &format!("{what} mean"));
            if feat != "observation.images.cam" {
                close(&m.std, &t.std, &format!("{what} std"));
            }
            // min, max and LeRobot's histogram quantiles agree exactly.
            assert_eq!(m.min, t.min, "{what} min");
            assert_eq!(m.max, t.max, "{what} max");
            for (q, _) in distal_data::stats::QUANTILES {
                assert_eq!(m.quantile(q).unwrap(), t.quantile(q).unwrap(), "{what} {q}");
            }
        }
    }
}
