//! Broken datasets: every error names the file and the field.

mod common;

use common::copy_dir;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{BinaryArray, Int64Array, RecordBatch, StringArray};
use arrow_buffer::{Buffer, OffsetBuffer};
use arrow_schema::{DataType, Field, Schema};
use distal_data::{Dataset, Error, WriterOptions};
use parquet::arrow::ArrowWriter;

struct Fixture {
    _tmp: tempfile::TempDir,
    good: PathBuf,
    n: usize,
}

impl Fixture {
    fn new() -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let good = tmp.path().join("good");
        common::write(&good, WriterOptions::default()).unwrap();
        Fixture {
            good,
            _tmp: tmp,
            n: 0,
        }
    }

    /// A fresh copy of the good dataset.
    fn copy(&mut self) -> PathBuf {
        self.n += 1;
        let p = self.good.parent().unwrap().join(format!("bad{}", self.n));
        copy_dir(&self.good, &p);
        p
    }
}

fn edit_info(root: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// The error is `Format` for `file` (a path suffix) and `field`.
#[track_caller]
fn assert_format(r: Result<Dataset, Error>, file: &str, field: &str) -> String {
    match r {
        Err(e @ Error::Format { .. }) => {
            let Error::Format { path, field: f, .. } = &e else {
                unreachable!()
            };
            assert!(
                path.ends_with(file),
                "path {} does not end with {file}: {e}",
                path.display()
            );
            assert_eq!(f, field, "{e}");
            let msg = e.to_string();
            assert!(msg.contains(file) && msg.contains(field), "{msg}");
            msg
        }
        Err(e) => panic!("expected a format error for {file} / {field}, got {e:?}"),
        Ok(_) => panic!("expected a format error for {file} / {field}, it opened"),
    }
}

#[test]
fn missing_meta_files() {
    let mut fx = Fixture::new();
    for (file, what) in [
        ("meta/info.json", "info"),
        ("meta/tasks.parquet", "task"),
        ("meta/episodes", "episode"),
        ("data/chunk-000/file-000.parquet", "data file"),
    ] {
        let root = fx.copy();
        let p = root.join(file);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).unwrap();
        } else {
            std::fs::remove_file(&p).unwrap();
        }
        match Dataset::open(&root) {
            Err(e @ Error::Missing { .. }) => {
                let Error::Missing { path, .. } = &e else {
                    unreachable!()
                };
                assert_eq!(path, &p, "{e}");
                assert!(
                    e.to_string().contains(file) && e.to_string().contains(what),
                    "{e}"
                );
            }
            other => panic!("{file}: expected Missing, got {other:?}"),
        }
    }
    assert!(matches!(
        Dataset::open(fx.good.join("nope")),
        Err(Error::Missing { .. })
    ));
}

#[test]
fn bad_info_json() {
    let mut fx = Fixture::new();
    let root = fx.copy();
    edit_info(&root, |v| v["codebase_version"] = "v1.6".into());
    let m = assert_format(Dataset::open(&root), "meta/info.json", "codebase_version");
    assert!(m.contains("v2.1"), "{m}");

    let root = fx.copy();
    edit_info(&root, |v| {
        v.as_object_mut().unwrap().remove("fps");
    });
    assert_format(Dataset::open(&root), "meta/info.json", "fps");

    let root = fx.copy();
    edit_info(&root, |v| v["total_frames"] = 999.into());
    assert_format(Dataset::open(&root), "meta/info.json", "total_frames");

    let root = fx.copy();
    edit_info(&root, |v| v["total_episodes"] = 3.into());
    assert_format(Dataset::open(&root), "meta/info.json", "total_episodes");

    let root = fx.copy();
    edit_info(&root, |v| v["total_tasks"] = 7.into());
    assert_format(Dataset::open(&root), "meta/info.json", "total_tasks");

    let root = fx.copy();
    edit_info(&root, |v| {
        v["features"].as_object_mut().unwrap().remove("task_index");
    });
    assert_format(
        Dataset::open(&root),
        "meta/info.json",
        "features.task_index",
    );

    let root = fx.copy();
    edit_info(&root, |v| {
        v["features"]["action"]["shape"] = serde_json::json!("two")
    });
    assert_format(
        Dataset::open(&root),
        "meta/info.json",
        "features.action.shape",
    );

    let root = fx.copy();
    std::fs::write(root.join("meta/info.json"), b"{ not json").unwrap();
    match Dataset::open(&root) {
        Err(e @ Error::Json { .. }) => assert!(e.to_string().contains("meta/info.json"), "{e}"),
        other => panic!("expected a JSON error, got {other:?}"),
    }
}

#[test]
fn wrong_feature_shape_or_type() {
    let mut fx = Fixture::new();
    let root = fx.copy();
    edit_info(&root, |v| {
        v["features"]["observation.state"]["shape"] = serde_json::json!([5])
    });
    let m = assert_format(
        Dataset::open(&root),
        "data/chunk-000/file-000.parquet",
        "observation.state",
    );
    assert!(m.contains("[5]"), "{m}");

    let root = fx.copy();
    edit_info(&root, |v| {
        v["features"]["action"]["dtype"] = "float64".into()
    });
    assert_format(
        Dataset::open(&root),
        "data/chunk-000/file-000.parquet",
        "action",
    );

    let root = fx.copy();
    edit_info(&root, |v| {
        v["features"]["next.reward"]["shape"] = serde_json::json!([2])
    });
    assert_format(
        Dataset::open(&root),
        "data/chunk-000/file-000.parquet",
        "next.reward",
    );

    // The image's size is checked against each decoded PNG.
    let root = fx.copy();
    edit_info(&root, |v| {
        v["features"]["observation.images.cam"]["shape"] = serde_json::json!([12, 15, 3])
    });
    let ds = Dataset::open(&root).unwrap();
    match ds.read_episode(0, Some(&["observation.images.cam"])) {
        Err(e @ Error::Format { .. }) => {
            let m = e.to_string();
            assert!(
                m.contains("file-000.parquet")
                    && m.contains("observation.images.cam")
                    && m.contains("row 0"),
                "{m}"
            );
        }
        other => panic!("expected a format error, got {other:?}"),
    }

    // A feature info.json declares that the data file lacks.
    let root = fx.copy();
    edit_info(&root, |v| {
        v["features"]["observation.extra"] =
            serde_json::json!({"dtype": "float32", "shape": [1], "names": null});
    });
    assert_format(
        Dataset::open(&root),
        "data/chunk-000/file-000.parquet",
        "observation.extra",
    );
}

#[test]
fn data_length_disagrees_with_episode_metadata() {
    let mut fx = Fixture::new();
    // A data file from a dataset whose last episode is one frame shorter.
    let other = fx.good.parent().unwrap().join("short");
    {
        use distal_data::{DatasetWriter, Frame};
        let mut w =
            DatasetWriter::create(&other, 15, Some("distal_test"), common::features()).unwrap();
        for (ep, (len, _)) in common::plan().into_iter().enumerate() {
            let len = if ep == 3 { len - 1 } else { len };
            for fr in 0..len {
                w.add_frame(common::frame(ep, fr, len) as Frame).unwrap();
            }
            w.save_episode(common::TASKS[ep]).unwrap();
        }
        w.finish().unwrap();
    }
    let root = fx.copy();
    std::fs::copy(
        other.join("data/chunk-000/file-000.parquet"),
        root.join("data/chunk-000/file-000.parquet"),
    )
    .unwrap();
    let m = assert_format(
        Dataset::open(&root),
        "data/chunk-000/file-000.parquet",
        "dataset_from_index/dataset_to_index",
    );
    assert!(m.contains("15 rows") && m.contains("16 frames"), "{m}");
}

fn write_tasks_file(path: &Path, col: Arc<dyn arrow_array::Array>) {
    let schema = Arc::new(Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("__index_level_0__", col.data_type().clone(), true),
    ]));
    let n = col.len() as i64;
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![Arc::new(Int64Array::from((0..n).collect::<Vec<_>>())), col],
    )
    .unwrap();
    let mut w = ArrowWriter::try_new(std::fs::File::create(path).unwrap(), schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

#[test]
fn non_utf8_task() {
    let mut fx = Fixture::new();
    let bad: &[u8] = b"pick the \xff cube";
    // As a binary column: the reader checks UTF-8 itself and names the row.
    let root = fx.copy();
    let col = Arc::new(BinaryArray::from(vec![
        b"push the block".as_ref(),
        bad,
        b"stack the cups".as_ref(),
    ]));
    write_tasks_file(&root.join("meta/tasks.parquet"), col);
    let m = assert_format(Dataset::open(&root), "meta/tasks.parquet", "task");
    assert!(m.contains("row 1") && m.contains("UTF-8"), "{m}");

    // As a string column holding invalid bytes (parquet does not check):
    // the decoder's error is reported for the file and the field.
    let root = fx.copy();
    let values: Vec<u8> = [b"push the block".as_ref(), bad, b"stack the cups".as_ref()].concat();
    let offsets = OffsetBuffer::from_lengths([14usize, bad.len(), 14]);
    // SAFETY: deliberately invalid UTF-8, to test the reader's handling of
    // a file another writer produced; the array is only written out.
    let col = unsafe { StringArray::new_unchecked(offsets, Buffer::from_vec(values), None) };
    write_tasks_file(&root.join("meta/tasks.parquet"), Arc::new(col));
    let m = assert_format(Dataset::open(&root), "meta/tasks.parquet", "task");
    assert!(m.to_lowercase().contains("utf"), "{m}");
}

#[test]
fn tasks_and_episodes_inconsistent() {
    let mut fx = Fixture::new();
    // task_index not 0..n in row order.
    let root = fx.copy();
    let schema = Arc::new(Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("task", DataType::Utf8, true),
    ]));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(Int64Array::from(vec![0, 2, 1])),
            Arc::new(StringArray::from(vec![
                "push the block",
                "pick the cube",
                "stack the cups",
            ])),
        ],
    )
    .unwrap();
    let mut w = ArrowWriter::try_new(
        std::fs::File::create(root.join("meta/tasks.parquet")).unwrap(),
        schema,
        None,
    )
    .unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    assert_format(Dataset::open(&root), "meta/tasks.parquet", "task_index");

    // A task column named `task` (no pandas metadata) is read too.
    let root = fx.copy();
    write_tasks_file(
        &root.join("meta/tasks.parquet"),
        Arc::new(StringArray::from(vec![
            "push the block",
            "pick the cube",
            "stack the cups",
        ])),
    );
    Dataset::open(&root).unwrap();

    // An episode whose task is not in the table.
    let root = fx.copy();
    write_tasks_file(
        &root.join("meta/tasks.parquet"),
        Arc::new(StringArray::from(vec![
            "push the block",
            "pick the cube",
            "other",
        ])),
    );
    assert_format(
        Dataset::open(&root),
        "meta/episodes/chunk-000/file-000.parquet",
        "tasks",
    );
}

#[test]
fn bad_sidecar_and_stats() {
    let mut fx = Fixture::new();
    let root = fx.copy();
    let p = root.join("meta/distal_episodes.jsonl");
    let text = std::fs::read_to_string(&p).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines.swap(0, 1);
    std::fs::write(&p, lines.join("\n")).unwrap();
    let m = assert_format(
        Dataset::open(&root),
        "meta/distal_episodes.jsonl",
        "episode_index",
    );
    assert!(m.contains("line 1"), "{m}");

    let root = fx.copy();
    std::fs::write(
        root.join("meta/distal_episodes.jsonl"),
        "{\"episode_index\": 0}\n{oops\n",
    )
    .unwrap();
    match Dataset::open(&root) {
        Err(e @ Error::Json { line: Some(2), .. }) => assert!(
            e.to_string().contains("distal_episodes.jsonl line 2"),
            "{e}"
        ),
        other => panic!("expected a JSON error on line 2, got {other:?}"),
    }

    let root = fx.copy();
    std::fs::write(
        root.join("meta/distal_episodes.jsonl"),
        "{\"episode_index\": 0}\n",
    )
    .unwrap();
    assert_format(
        Dataset::open(&root),
        "meta/distal_episodes.jsonl",
        "episode_index",
    );

    let root = fx.copy();
    std::fs::write(
        root.join("meta/stats.json"),
        r#"{"action": {"min": [0], "max": [1, 2], "mean": [0], "std": [0]}}"#,
    )
    .unwrap();
    assert_format(Dataset::open(&root), "meta/stats.json", "action");

    // No stats.json, no sidecar: both optional.
    let root = fx.copy();
    std::fs::remove_file(root.join("meta/stats.json")).unwrap();
    std::fs::remove_file(root.join("meta/distal_episodes.jsonl")).unwrap();
    let ds = Dataset::open(&root).unwrap();
    assert!(ds.stats().is_none() && ds.episode_extra(0).is_none());
}

#[test]
fn corrupt_parquet_names_the_file() {
    let mut fx = Fixture::new();
    let root = fx.copy();
    let p = root.join("data/chunk-000/file-000.parquet");
    let mut bytes = std::fs::read(&p).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&p, bytes).unwrap();
    match Dataset::open(&root) {
        Err(e @ Error::Parquet { .. }) => assert!(
            e.to_string().contains("data/chunk-000/file-000.parquet"),
            "{e}"
        ),
        other => panic!("expected a parquet error, got {other:?}"),
    }
}
