//! Broken v2.1 and video datasets (copies of the LeRobot-written
//! fixtures): every error names the file and the field; nothing panics.
//! Video is read with every decoder of the build.

mod common;

use common::{copy_dir, video_backends};
use std::path::{Path, PathBuf};

use distal_data::{Dataset, Error, VideoBackend};

fn copy(name: &str, tmp: &tempfile::TempDir, tag: &str) -> PathBuf {
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    let dst = tmp.path().join(tag);
    copy_dir(&src, &dst);
    dst
}

/// `e` names `file` (a path suffix) and `field` (for format errors).
#[track_caller]
fn names(e: Error, file: &str, field: Option<&str>) -> String {
    let msg = e.to_string();
    match (&e, field) {
        (
            Error::Format { path, field: f, .. } | Error::Unsupported { path, field: f, .. },
            Some(want),
        ) => {
            assert!(path.ends_with(file), "{msg}");
            assert_eq!(f, want, "{msg}");
        }
        (Error::Missing { path, .. }, None) => assert!(path.ends_with(file), "{msg}"),
        _ => panic!("unexpected error kind for {file}/{field:?}: {e:?}"),
    }
    assert!(msg.contains(file), "{msg}");
    msg
}

const TOP: &str = "observation.images.top";

#[test]
fn corrupt_and_missing_mp4() {
    let tmp = tempfile::tempdir().unwrap();
    for name in [
        "lerobot_v30_av1",
        "lerobot_v21_h264",
        "lerobot_v30_h264",
        "lerobot_v21_av1",
    ] {
        for b in video_backends(name) {
            corrupt_and_missing(&tmp, name, b);
        }
    }
}

fn corrupt_and_missing(tmp: &tempfile::TempDir, name: &str, b: VideoBackend) {
    let root = copy(name, tmp, &format!("{name}_corrupt_{}", b.name()));
    let ds = Dataset::open(&root).unwrap().with_video_backend(b);
    ds.set_frame_cache_bytes(0); // every read decodes the file as it is now
    let mp4 = ds.video_file(TOP, 0).unwrap();
    let rel = mp4
        .strip_prefix(&root)
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    let good = std::fs::read(&mp4).unwrap();
    // Garbled frame data (the second half of the file: samples, the
    // metadata is at the front): an error naming the file, or frames of
    // garbage, never a panic. (With the `ffmpeg` feature this is also what
    // crashed when rav1d's dav1d_* symbols took the place of the libdav1d
    // FFmpeg calls; see video/native.rs.)
    let mut bytes = good.clone();
    let half = bytes.len() / 2;
    for x in &mut bytes[half..] {
        *x = x.wrapping_mul(31).wrapping_add(7);
    }
    std::fs::write(&mp4, &bytes).unwrap();
    if let Err(e) = ds.read_episode(0, Some(&[TOP])) {
        eprintln!("{}", names(e, &rel, Some(TOP)));
    }
    // Keep the header, garble the rest.
    let mut bytes = good;
    let keep = 64.min(bytes.len());
    for x in &mut bytes[keep..] {
        *x = x.wrapping_mul(31).wrapping_add(7);
    }
    std::fs::write(&mp4, &bytes).unwrap();
    let e = ds.read_episode(0, Some(&[TOP])).unwrap_err();
    let m = names(e, &rel, Some(TOP));
    eprintln!("{m}");
    // Truncated to a few bytes.
    std::fs::write(&mp4, &bytes[..10]).unwrap();
    let e = ds.read_episode(0, Some(&[TOP])).unwrap_err();
    names(e, &rel, Some(TOP));
    // Missing.
    std::fs::remove_file(&mp4).unwrap();
    let e = ds.read_episode(0, Some(&[TOP])).unwrap_err();
    names(e, &rel, None);
    // The other camera still reads: only requested cameras are opened.
    ds.read_episode(0, Some(&["observation.images.wrist"]))
        .unwrap();
}

#[test]
fn video_shorter_than_the_episode_metadata() {
    for b in video_backends("lerobot_v30_h264") {
        video_shorter(b);
    }
}

fn video_shorter(b: VideoBackend) {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v30_h264", &tmp, "short");
    // Claim episode 2 starts later in the file than the video lasts.
    let p = root.join("meta/episodes/chunk-000/file-000.parquet");
    rewrite_f64_column(&p, &format!("videos/{TOP}/from_timestamp"), 2, 9.0);
    let ds = Dataset::open(&root).unwrap().with_video_backend(b);
    let e = ds.read_episode(2, Some(&[TOP])).unwrap_err();
    let m = names(e, "file-000.mp4", Some(TOP));
    assert!(m.contains("no frame at"), "{m}");
}

#[test]
fn video_frames_of_the_wrong_shape() {
    for b in video_backends("lerobot_v21_av1") {
        wrong_shape(b);
    }
}

fn wrong_shape(b: VideoBackend) {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v21_av1", &tmp, "shape");
    let p = root.join("meta/info.json");
    let t = std::fs::read_to_string(&p).unwrap().replacen(
        "32,\n                32,\n                3",
        "48,\n                32,\n                3",
        1,
    );
    std::fs::write(&p, t).unwrap();
    let ds = Dataset::open(&root).unwrap().with_video_backend(b);
    let e = ds.read_episode(1, Some(&[TOP])).unwrap_err();
    let m = names(e, "episode_000001.mp4", Some(TOP));
    assert!(m.contains("32x32") && m.contains("[48, 32, 3]"), "{m}");
}

#[test]
fn v21_missing_meta_files() {
    let tmp = tempfile::tempdir().unwrap();
    for (i, f) in ["meta/info.json", "meta/tasks.jsonl", "meta/episodes.jsonl"]
        .iter()
        .enumerate()
    {
        let root = copy("lerobot_v21_image", &tmp, &format!("m{i}"));
        std::fs::remove_file(root.join(f)).unwrap();
        names(Dataset::open(&root).unwrap_err(), f, None);
    }
    let root = copy("lerobot_v21_image", &tmp, "data");
    std::fs::remove_file(root.join("data/chunk-000/episode_000001.parquet")).unwrap();
    names(
        Dataset::open(&root).unwrap_err(),
        "data/chunk-000/episode_000001.parquet",
        None,
    );
}

#[test]
fn v21_truncated_parquet() {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v21_image", &tmp, "trunc");
    let p = root.join("data/chunk-000/episode_000002.parquet");
    let b = std::fs::read(&p).unwrap();
    std::fs::write(&p, &b[..b.len() / 2]).unwrap();
    let m = Dataset::open(&root).unwrap_err().to_string();
    assert!(
        m.contains("episode_000002.parquet") && m.contains("parquet"),
        "{m}"
    );
}

#[test]
fn v21_length_mismatch() {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v21_av1", &tmp, "len");
    let p = root.join("meta/episodes.jsonl");
    let t = std::fs::read_to_string(&p)
        .unwrap()
        .replace("\"length\": 7", "\"length\": 6");
    std::fs::write(&p, t).unwrap();
    edit_total_frames(&root, 15);
    let e = Dataset::open(&root).unwrap_err();
    let m = names(
        e,
        "episode_000001.parquet",
        Some("dataset_from_index/dataset_to_index"),
    );
    assert!(m.contains("7 rows"), "{m}");
}

#[test]
fn v21_wrong_feature_shape() {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v21_image", &tmp, "shape");
    let p = root.join("meta/info.json");
    let t = std::fs::read_to_string(&p).unwrap().replacen(
        "\"shape\": [\n                3\n            ]",
        "\"shape\": [\n                4\n            ]",
        1,
    );
    std::fs::write(&p, t).unwrap();
    // Checked against the data file's footer when the dataset opens.
    let e = Dataset::open(&root).unwrap_err();
    let m = names(e, "episode_000000.parquet", Some("observation.state"));
    assert!(m.contains("3 values") && m.contains("[4]"), "{m}");
}

#[test]
fn v21_non_utf8_task() {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v21_image", &tmp, "utf8");
    let p = root.join("meta/tasks.jsonl");
    let mut b = std::fs::read(&p).unwrap();
    let at = b.windows(5).position(|w| w == b"block").unwrap();
    b[at] = 0xff;
    std::fs::write(&p, b).unwrap();
    let m = names(
        Dataset::open(&root).unwrap_err(),
        "meta/tasks.jsonl",
        Some("task"),
    );
    assert!(m.contains("UTF-8") && m.contains("line 1"), "{m}");
}

#[test]
fn no_success_labels_says_what_was_looked_for() {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v21_image", &tmp, "nolabel");
    // Drop the next.success feature from info.json (the column may stay).
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["features"]
        .as_object_mut()
        .unwrap()
        .remove("next.success");
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let m = ds.success_labels(None).unwrap_err().to_string();
    for want in [
        "next.success",
        "success",
        "meta/episodes.jsonl",
        "distal_episodes.jsonl",
        "--success-file",
    ] {
        assert!(m.contains(want), "{want} not in {m}");
    }
    // A mapping file then works, JSON or CSV; gaps are errors.
    let j = tmp.path().join("s.json");
    std::fs::write(&j, r#"{"0": true, "1": false, "2": true}"#).unwrap();
    let l = ds.success_labels(Some(&j)).unwrap();
    assert_eq!(l.success, vec![true, false, true]);
    let c = tmp.path().join("s.csv");
    std::fs::write(&c, "episode_index,success\n0,0\n1,1\n2,false\n").unwrap();
    assert_eq!(
        ds.success_labels(Some(&c)).unwrap().success,
        vec![false, true, false]
    );
    std::fs::write(&c, "episode_index,success\n0,0\n2,false\n").unwrap();
    let m = ds.success_labels(Some(&c)).unwrap_err().to_string();
    assert!(m.contains("s.csv") && m.contains("episode 1"), "{m}");
    // An episode-level field comes before the mapping.
    let p = root.join("meta/episodes.jsonl");
    let t: String = std::fs::read_to_string(&p)
        .unwrap()
        .lines()
        .enumerate()
        .map(|(i, l)| format!("{}, \"success\": {}}}\n", &l[..l.len() - 1], i == 1))
        .collect();
    std::fs::write(&p, t).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let l = ds.success_labels(Some(&j)).unwrap();
    assert_eq!(l.success, vec![false, true, false]);
    assert!(
        l.source.contains("episode metadata field `success`"),
        "{}",
        l.source
    );
}

#[test]
fn variant_names_sidecar() {
    let tmp = tempfile::tempdir().unwrap();
    let root = copy("lerobot_v30_av1", &tmp, "var");
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.variant_names().unwrap(), None);
    std::fs::write(
        root.join("meta/variant_names.json"),
        r#"{"0": "push/clean", "2": "push/camera/1"}"#,
    )
    .unwrap();
    assert_eq!(
        ds.variant_names().unwrap().unwrap(),
        vec![
            Some("push/clean".to_string()),
            None,
            Some("push/camera/1".to_string())
        ]
    );
    std::fs::write(root.join("meta/variant_names.json"), r#"{"7": "x"}"#).unwrap();
    let m = ds.variant_names().unwrap_err().to_string();
    assert!(
        m.contains("variant_names.json") && m.contains("episode 7"),
        "{m}"
    );
}

fn edit_total_frames(root: &Path, n: usize) {
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["total_frames"] = n.into();
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// Set row `row` of float64 column `name` of a parquet file.
fn rewrite_f64_column(path: &Path, name: &str, row: usize, value: f64) {
    use arrow_array::{Array, Float64Array, RecordBatch};
    use parquet::arrow::ArrowWriter;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use std::sync::Arc;
    let f = std::fs::File::open(path).unwrap();
    let r = ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = r.map(|b| b.unwrap()).collect();
    let schema = batches[0].schema();
    let out = std::fs::File::create(path).unwrap();
    let mut w = ArrowWriter::try_new(out, schema.clone(), None).unwrap();
    for b in batches {
        let i = schema.index_of(name).unwrap();
        let col = b.column(i).as_any().downcast_ref::<Float64Array>().unwrap();
        let vals: Vec<f64> = (0..col.len())
            .map(|k| if k == row { value } else { col.value(k) })
            .collect();
        let mut cols = b.columns().to_vec();
        cols[i] = Arc::new(Float64Array::from(vals));
        w.write(&RecordBatch::try_new(schema.clone(), cols).unwrap())
            .unwrap();
    }
    w.close().unwrap();
}
