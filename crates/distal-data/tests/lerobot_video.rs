//! Datasets that LeRobot itself wrote (tools/fixtures/gen_lerobot_video.py):
//! v3.0 with AV1 and H.264 video (lerobot 0.4.4), v2.1 with PNG images and
//! with AV1 and H.264 video (lerobot 0.3.3). distal must read the same
//! values LeRobot was given, and decode the same frames PyAV decodes
//! (mean absolute error <= 1 per frame; exact for PNG). Video is checked
//! with every decoder of the build: the native one always, FFmpeg's too
//! with the `ffmpeg` feature.

use std::path::PathBuf;

mod common;

use distal_data::{Column, Dataset, RgbImage, VideoBackend};
use serde_json::Value as Json;

const CAMS: [&str; 2] = ["observation.images.top", "observation.images.wrist"];

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn load(name: &str) -> (Dataset, Json) {
    load_with(name, VideoBackend::Auto)
}

fn load_with(name: &str, backend: VideoBackend) -> (Dataset, Json) {
    let ds = Dataset::open(dir().join(name))
        .unwrap()
        .with_video_backend(backend);
    let exp: Json = serde_json::from_str(
        &std::fs::read_to_string(dir().join(format!("{name}.expected.json"))).unwrap(),
    )
    .unwrap();
    (ds, exp)
}

/// PyAV's decode of every frame of `cam`, in global index order.
fn reference(name: &str, cam: &str, n: usize) -> Vec<Vec<u8>> {
    let raw = std::fs::read(dir().join(format!("{name}.{cam}.rgb"))).unwrap();
    assert_eq!(raw.len(), n * 32 * 32 * 3);
    raw.chunks(32 * 32 * 3).map(<[u8]>::to_vec).collect()
}

fn mae(a: &RgbImage, b: &[u8]) -> f64 {
    assert_eq!(a.as_bytes().len(), b.len());
    let s: u64 = a
        .as_bytes()
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as i64 - y as i64).unsigned_abs())
        .sum();
    s as f64 / b.len() as f64
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// Every frame's non-image values equal what LeRobot was given.
fn check_values(ds: &Dataset, exp: &Json) {
    let frames = exp["frames"].as_array().unwrap();
    assert_eq!(ds.num_frames(), frames.len());
    assert_eq!(ds.num_episodes(), 3);
    let all = ds
        .read_frames(
            0..ds.num_frames(),
            Some(&["observation.state", "action", "next.success"]),
        )
        .unwrap();
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(all.index[i], f["index"].as_i64().unwrap());
        assert_eq!(all.episode_index[i], f["episode_index"].as_i64().unwrap());
        assert_eq!(all.frame_index[i], f["frame_index"].as_i64().unwrap());
        assert_eq!(all.timestamp[i], f["timestamp"].as_f64().unwrap() as f32);
        assert_eq!(
            ds.task(all.task_index[i]).unwrap(),
            f["task"].as_str().unwrap()
        );
        for (k, w) in [("observation.state", 3), ("action", 2)] {
            let got = &all.column(k).unwrap().as_f32().unwrap()[i * w..(i + 1) * w];
            let want: Vec<f32> = f[k]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect();
            assert_eq!(got, want.as_slice(), "{k} frame {i}");
        }
        assert_eq!(
            all.column("next.success").unwrap().as_bool().unwrap()[i],
            f["next.success"].as_bool().unwrap()
        );
    }
    // Success per episode from the next.success column.
    let want: Vec<bool> = exp["success"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_bool().unwrap())
        .collect();
    let labels = ds.success_labels(None).unwrap();
    assert_eq!(labels.success, want);
    assert_eq!(labels.source, "column `next.success`");
}

fn check_video(name: &str) {
    for b in common::video_backends(name) {
        check_video_with(name, b);
    }
}

fn check_video_with(name: &str, backend: VideoBackend) {
    let (ds, exp) = load_with(name, backend);
    let label = format!("{name} ({})", backend.name());
    check_values(&ds, &exp);
    let n = ds.num_frames();
    for cam in CAMS {
        let refs = reference(name, cam, n);
        // Whole dataset in one random-access read ...
        let f = ds.read_frames(0..n, Some(&[cam])).unwrap();
        assert_eq!(f.columns.len(), 1, "only the requested camera is decoded");
        let imgs = f.column(cam).unwrap().as_images().unwrap();
        let mut worst = 0.0f64;
        for (i, img) in imgs.iter().enumerate() {
            assert_eq!((img.height(), img.width()), (32, 32));
            let e = mae(img, &refs[i]);
            worst = worst.max(e);
            assert!(e <= 1.0, "{label} {cam} frame {i}: MAE {e} vs PyAV");
        }
        eprintln!("{label} {cam}: worst MAE vs PyAV {worst:.3}");
        // ... and per episode, streamed in batches of 3, cache off (decoded
        // again), with identical frames.
        ds.set_frame_cache_bytes(0);
        for e in 0..ds.num_episodes() {
            let ep = ds.episode(e).unwrap().clone();
            let mut got = Vec::new();
            for b in ds.stream_episode(e, Some(&[cam]), 3).unwrap() {
                got.extend(
                    b.unwrap()
                        .column(cam)
                        .unwrap()
                        .as_images()
                        .unwrap()
                        .to_vec(),
                );
            }
            assert_eq!(
                got.as_slice(),
                &imgs[ep.frames()],
                "{label} {cam} ep {e} streamed"
            );
        }
        // Random single frames, backwards (seeks).
        for i in (0..n).rev().step_by(3) {
            let one = ds.read_frames(i..i + 1, Some(&[cam])).unwrap();
            assert_eq!(&one.column(cam).unwrap().as_images().unwrap()[0], &imgs[i]);
        }
        ds.set_frame_cache_bytes(distal_data::DEFAULT_FRAME_CACHE_BYTES);
    }
}

#[test]
fn v30_av1_video() {
    check_video("lerobot_v30_av1");
}

#[test]
fn v30_h264_video() {
    check_video("lerobot_v30_h264");
}

#[test]
fn v21_av1_video() {
    check_video("lerobot_v21_av1");
}

#[test]
fn v21_h264_video() {
    check_video("lerobot_v21_h264");
}

#[test]
fn v30_episodes_share_one_mp4_with_offsets() {
    let (ds, _) = load("lerobot_v30_av1");
    let files: Vec<PathBuf> = (0..3).map(|e| ds.video_file(CAMS[0], e).unwrap()).collect();
    assert!(files.iter().all(|f| f == &files[0]), "{files:?}");
    let spans: Vec<f64> = ds
        .episodes()
        .iter()
        .map(|e| e.videos[CAMS[0]].from_timestamp)
        .collect();
    assert_eq!(spans[0], 0.0);
    assert!(
        (spans[1] - 0.5).abs() < 1e-6 && (spans[2] - 1.2).abs() < 1e-6,
        "{spans:?}"
    );
}

#[test]
fn v21_images_in_parquet_exact() {
    let (ds, exp) = load("lerobot_v21_image");
    assert_eq!(ds.info().codebase_version, "v2.1");
    check_values(&ds, &exp);
    let f = ds.read_frames(0..ds.num_frames(), None).unwrap();
    let imgs = f.column(CAMS[0]).unwrap().as_images().unwrap();
    for (i, fr) in exp["frames"].as_array().unwrap().iter().enumerate() {
        assert_eq!(
            imgs[i].as_bytes(),
            unhex(fr[CAMS[0]].as_str().unwrap()).as_slice()
        );
    }
    // v2.1 per-episode stats (meta/episodes_stats.jsonl) are read.
    let st = &ds.episode(1).unwrap().stats["observation.state"];
    assert_eq!(st.count, 7);
    assert_eq!(st.min, vec![1.0, -1.5, 0.0]);
    assert!(matches!(
        f.column("action"),
        Some(Column::Float32 { width: 2, .. })
    ));
    // No meta/stats.json in v2.1: aggregated from the episodes, as LeRobot does.
    let agg = &ds.stats().unwrap()["observation.state"];
    assert_eq!(agg.count, 16);
    assert_eq!(agg.min, vec![0.0, -1.5, 0.0]);
    assert_eq!(agg.max, vec![4.0, 0.0, 0.75]);
    let want_mean0 = (1.0 * 5.0 + 2.5 * 7.0 + 2.75 * 4.0) / 16.0;
    assert!((agg.mean[0] - want_mean0).abs() < 1e-12, "{:?}", agg.mean);
}

#[test]
fn frame_cache_stays_within_its_bound_and_serves_hits() {
    // A private copy, so that its mp4 can be destroyed after decoding.
    let tmp = tempfile::tempdir().unwrap();
    let src = dir().join("lerobot_v30_h264");
    for e in walk(&src) {
        let to = tmp.path().join(e.strip_prefix(&src).unwrap());
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&e, &to).unwrap();
    }
    let ds = Dataset::open(tmp.path()).unwrap();
    let frame = 32 * 32 * 3;
    ds.set_frame_cache_bytes(5 * frame);
    let cam = CAMS[0];
    let all = ds.read_frames(0..16, Some(&[cam])).unwrap();
    let (n, bytes) = ds.frame_cache_usage();
    assert_eq!(
        (n, bytes),
        (5, 5 * frame),
        "the 5 most recent frames are kept"
    );
    // With the mp4 gone, the cached frames (11..16) still come back, equal,
    // also through a clone (the cache is shared); others fail.
    std::fs::write(ds.video_file(cam, 0).unwrap(), b"gone").unwrap();
    let again = ds.clone().read_frames(11..16, Some(&[cam])).unwrap();
    assert_eq!(
        again.column(cam).unwrap().as_images().unwrap(),
        &all.column(cam).unwrap().as_images().unwrap()[11..16]
    );
    assert!(ds.read_frames(0..1, Some(&[cam])).is_err());
    ds.set_frame_cache_bytes(0);
    assert_eq!(ds.frame_cache_usage(), (0, 0));
}

fn walk(d: &std::path::Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(d).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
