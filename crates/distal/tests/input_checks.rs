//! Regression tests of issue #21's input-handling items: every one of
//! these failed (or panicked) before the fix.
//!
//! * item 4: `.npy` shapes whose element count overflows, and trailing bytes;
//! * item 5: `advantage --write-dataset` leaves no `--out` behind on failure;
//! * item 7: `--threads` and `auroc --bootstrap` have bounds, stated in the error;
//! * item 8: a saved kNN index is verified against its checksum (`--no-verify`);
//! * item 10: errors say things once; `dataset info` on a file; `--log bogus`;
//!   `dataset frames` leaves nothing on failure; missing output parents are
//!   created (the one rule);
//! * item 6: `preset` in an experiment's `--config` file is its base;
//! * item 7: the experiment's sizes have ranges, checked before anything is
//!   written;
//! * item 9: one experiment at a time per run directory (an OS lock).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use distal_data::{Dataset, TableColumn, write_frame_table};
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

fn err(o: &Output) -> String {
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "expected a failure; stderr: {e}");
    assert_ne!(o.status.code(), Some(101), "a panic: {e}");
    e
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "distal failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn write_npy(path: &Path, data: &[f32], shape: &[u64]) {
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

/// A `.npy` (v1.0, `<f4`, C order) with the shape written as given and
/// `data` after the header, whatever the shape says.
fn raw_npy(path: &Path, shape: &str, data: &[f32]) {
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../distal-data/tests/fixtures")
        .join(rel)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

// ---------------------------------------------------------------- item 4

#[test]
fn npy_shapes_that_overflow_and_trailing_bytes_are_errors_not_panics() {
    let tmp = tempfile::tempdir().unwrap();
    let q = tmp.path().join("q.npy");
    write_npy(&q, &[0.0; 8], &[1, 8]);
    let out = tmp.path().join("d.npy");
    for (name, shape) in [
        ("wraps_to_0", "(4611686018427387904, 8)"),
        ("wraps_to_8", "(2305843009213693953, 8)"),
        ("u64_max", "(18446744073709551615, 18446744073709551615)"),
    ] {
        let t = tmp.path().join(format!("{name}.npy"));
        raw_npy(&t, shape, &[1.0; 8]);
        let e = err(&distal(&[
            "knn",
            "--index-features",
            p(&t),
            "--query",
            p(&q),
            "--k",
            "1",
            "--out",
            p(&out),
        ]));
        assert!(
            e.contains(p(&t)) && e.contains("more elements"),
            "{name}: {e}"
        );
        // Every command reading .npy goes through the one reader.
        let e = err(&distal(&["auroc", "--scores", p(&t), "--labels", p(&t)]));
        assert!(e.contains("more elements"), "{name}: {e}");
    }
    // Trailing bytes after the data, and a short file.
    let t = tmp.path().join("trailing.npy");
    raw_npy(&t, "(2, 4)", &[1.0; 9]);
    let e = err(&distal(&[
        "knn",
        "--index-features",
        p(&t),
        "--query",
        p(&q),
        "--k",
        "1",
        "--out",
        p(&out),
    ]));
    assert!(e.contains("4 trailing bytes"), "{e}");
    let t = tmp.path().join("short.npy");
    raw_npy(&t, "(2, 4)", &[1.0; 7]);
    let e = err(&distal(&[
        "knn",
        "--index-features",
        p(&t),
        "--query",
        p(&q),
        "--k",
        "1",
        "--out",
        p(&out),
    ]));
    assert!(e.contains("truncated"), "{e}");
    assert!(!out.exists());
}

#[test]
fn knn_index_build_rejects_a_row_count_whose_size_overflows() {
    use distal_core::knn::{BuildOptions, KnnIndex};
    let features = [1.0f32; 8];
    for n in [1usize << 62, (1usize << 61) + 1] {
        let e = KnnIndex::build(&features, n, 8, None, &BuildOptions::default())
            .err()
            .expect("an error")
            .to_string();
        assert!(e.contains("hold 8 values"), "{e}");
    }
}

// ---------------------------------------------------------------- item 5

fn labels_inputs(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let ds = fixture("lerobot_v21_av1");
    let lengths: Vec<usize> = Dataset::open(&ds)
        .unwrap()
        .episodes()
        .iter()
        .map(|e| e.length)
        .collect();
    let n: usize = lengths.iter().sum();
    let rewards = dir.join("r.parquet");
    ok(&distal(&[
        "reward",
        "--dataset",
        p(&ds),
        "--kind",
        "recap",
        "--out",
        p(&rewards),
    ]));
    let values = dir.join("v.parquet");
    let v: Vec<f64> = (0..n).map(|i| -((i % 7) as f64) / 10.0).collect();
    write_frame_table(&values, &lengths, 0, &[("value", TableColumn::F64(v))]).unwrap();
    (ds, rewards, values)
}

#[test]
fn advantage_write_dataset_failures_leave_no_out_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, rewards, values) = labels_inputs(tmp.path());
    let out = tmp.path().join("labels.parquet");
    let full = tmp.path().join("full");
    std::fs::create_dir(&full).unwrap();
    std::fs::write(full.join("keep.txt"), b"mine").unwrap();
    let run = |copy: &Path| {
        distal(&[
            "advantage",
            "--dataset",
            p(&ds),
            "--rewards",
            p(&rewards),
            "--values",
            p(&values),
            "--out",
            p(&out),
            "--write-dataset",
            p(copy),
        ])
    };
    // A non-empty target, and the input dataset itself.
    let e = err(&run(&full));
    assert!(e.contains("not an empty directory"), "{e}");
    assert!(!out.exists(), "--out was written before the copy failed");
    assert_eq!(std::fs::read(full.join("keep.txt")).unwrap(), b"mine");
    let e = err(&run(&ds));
    assert!(e.contains("must not be the input dataset"), "{e}");
    assert!(!out.exists(), "--out was written before the copy failed");
    // The table inside the copy it is about to write is refused up front.
    let copy = tmp.path().join("copy");
    let e = err(&distal(&[
        "advantage",
        "--dataset",
        p(&ds),
        "--rewards",
        p(&rewards),
        "--values",
        p(&values),
        "--out",
        p(&copy.join("labels.parquet")),
        "--write-dataset",
        p(&copy),
    ]));
    assert!(e.contains("is inside --write-dataset"), "{e}");
    assert!(!copy.exists());
    // A later write that fails removes the earlier output: --out is a
    // directory, so the table cannot be renamed onto it.
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("x"), b"x").unwrap();
    err(&run(&copy));
    assert!(!copy.exists(), "the copy stayed after --out failed");
    std::fs::remove_dir_all(&out).unwrap();
    // And all is well when both can be written.
    ok(&run(&copy));
    assert!(out.is_file() && copy.join("meta/info.json").is_file());
}

// ---------------------------------------------------------------- item 7

#[test]
fn threads_and_bootstrap_are_bounded_and_the_error_states_the_range() {
    let tmp = tempfile::tempdir().unwrap();
    let s = tmp.path().join("s.npy");
    write_npy(&s, &[0.1, 0.9, 0.4, 0.6], &[4]);
    let l = tmp.path().join("l.npy");
    {
        let f = std::fs::File::create(&l).unwrap();
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[4])
            .writer(f)
            .begin_nd()
            .unwrap();
        w.extend([0i64, 1, 0, 1].iter()).unwrap();
        w.finish().unwrap();
    }
    let t = Instant::now();
    let e = err(&distal(&[
        "--threads",
        "5000",
        "auroc",
        "--scores",
        p(&s),
        "--labels",
        p(&l),
    ]));
    assert!(e.contains("--threads 5000") && e.contains("1..="), "{e}");
    let e = err(&distal(&[
        "--threads",
        "0",
        "auroc",
        "--scores",
        p(&s),
        "--labels",
        p(&l),
    ]));
    assert!(e.contains("1..="), "{e}");
    let e = err(&distal(&[
        "auroc",
        "--scores",
        p(&s),
        "--labels",
        p(&l),
        "--bootstrap",
        "100000000000",
    ]));
    assert!(e.contains("1..=100000"), "{e}");
    assert!(t.elapsed() < Duration::from_secs(30), "{:?}", t.elapsed());
    ok(&distal(&[
        "--threads",
        "2",
        "auroc",
        "--scores",
        p(&s),
        "--labels",
        p(&l),
        "--bootstrap",
        "100000",
    ]));
}

// ---------------------------------------------------------------- item 8

#[test]
fn an_edited_knn_index_fails_its_checksum_unless_no_verify() {
    let tmp = tempfile::tempdir().unwrap();
    let (n, m, d) = (40usize, 5usize, 8usize);
    let x: Vec<f32> = (0..n * d).map(|i| ((i * 37) % 101) as f32 / 10.0).collect();
    let q: Vec<f32> = (0..m * d).map(|i| ((i * 11) % 53) as f32 / 7.0).collect();
    let (xp, qp) = (tmp.path().join("x.npy"), tmp.path().join("q.npy"));
    write_npy(&xp, &x, &[n as u64, d as u64]);
    write_npy(&qp, &q, &[m as u64, d as u64]);
    let index = tmp.path().join("x.index");
    let d0 = tmp.path().join("d0.npy");
    ok(&distal(&[
        "knn",
        "--index-features",
        p(&xp),
        "--query",
        p(&qp),
        "--k",
        "3",
        "--save-index",
        p(&index),
        "--out",
        p(&d0),
    ]));
    let d1 = tmp.path().join("d1.npy");
    let by_index = |extra: &[&str]| {
        let mut args = vec![
            "knn",
            "--index",
            p(&index),
            "--query",
            p(&qp),
            "--k",
            "3",
            "--out",
            p(&d1),
        ];
        args.extend_from_slice(extra);
        distal(&args)
    };
    ok(&by_index(&[]));
    assert_eq!(std::fs::read(&d0).unwrap(), std::fs::read(&d1).unwrap());
    std::fs::remove_file(&d1).unwrap();
    // Edit one float of the stored `features` tensor in place (row 5 of x,
    // stored as given: L2, no subsample): distances change, nothing else.
    let mut bytes = std::fs::read(&index).unwrap();
    let needle = x[5 * d + 3].to_le_bytes();
    let at = bytes
        .windows(4)
        .position(|w| w == needle)
        .expect("the feature bytes are in the file");
    bytes[at..at + 4].copy_from_slice(&(x[5 * d + 3] * 1.5).to_le_bytes());
    std::fs::write(&index, &bytes).unwrap();
    let e = err(&by_index(&[]));
    assert!(
        e.contains(p(&index)) && e.contains("tensors_sha256") && e.contains("do not match"),
        "{e}"
    );
    assert!(!d1.exists());
    // --no-verify skips the pass (the user vouches for the file).
    ok(&by_index(&["--no-verify"]));
    assert!(d1.exists());
}

// ---------------------------------------------------------------- item 10

#[test]
fn error_messages_say_each_thing_once() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, rewards, _) = labels_inputs(tmp.path());
    let junk = tmp.path().join("junk.parquet");
    std::fs::write(&junk, b"not a parquet file at all, just bytes").unwrap();
    let e = err(&distal(&[
        "advantage",
        "--dataset",
        p(&ds),
        "--rewards",
        p(&rewards),
        "--values",
        p(&junk),
        "--out",
        p(&tmp.path().join("l.parquet")),
    ]));
    let line = e.trim().trim_start_matches("error: ");
    let parts: Vec<&str> = line.split(": ").collect();
    for (i, a) in parts.iter().enumerate() {
        for b in &parts[i + 1..] {
            assert!(a.len() < 8 || !b.contains(a), "{a:?} repeated in {e}");
        }
    }
    assert!(e.contains(p(&junk)), "{e}");
}

#[test]
fn dataset_info_on_a_regular_file_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let f = tmp.path().join("info.json");
    std::fs::write(&f, b"{}").unwrap();
    let e = err(&distal(&["dataset", "info", p(&f)]));
    assert!(e.contains("is a file, not a dataset directory"), "{e}");
    assert!(!e.contains("missing"), "{e}");
}

#[test]
fn an_unknown_log_level_is_an_error() {
    let o = distal(&["--log", "bogus", "sim", "list"]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("bogus") && e.contains("debug"), "{e}");
    ok(&distal(&["--log", "info", "sim", "list"]));
}

#[test]
fn dataset_frames_failing_midway_leaves_nothing_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    copy_dir(&fixture("lerobot_v30_h264"), &ds);
    // Damage every video of one camera; the other decodes fine.
    let mut damaged = 0;
    for e in walk(&ds.join("videos")) {
        if e.to_string_lossy().contains("observation.images.wrist") && e.is_file() {
            std::fs::write(&e, b"not an mp4").unwrap();
            damaged += 1;
        }
    }
    assert!(damaged > 0);
    let out = tmp.path().join("frames/ep0");
    let e = err(&distal(&[
        "dataset",
        "frames",
        p(&ds),
        "--episode",
        "0",
        "--out",
        p(&out),
    ]));
    assert!(
        e.contains("observation.images.wrist") || e.contains("mp4"),
        "{e}"
    );
    assert!(
        !tmp.path().join("frames").exists(),
        "left behind: {:?}",
        walk(&tmp.path().join("frames"))
    );
    // An --out that existed before is kept, emptied of what the run wrote.
    std::fs::create_dir_all(&out).unwrap();
    err(&distal(&[
        "dataset",
        "frames",
        p(&ds),
        "--episode",
        "0",
        "--out",
        p(&out),
    ]));
    assert!(out.is_dir());
    assert_eq!(walk(&out), Vec::<PathBuf>::new());
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd {
            let path = e.unwrap().path();
            out.push(path.clone());
            if path.is_dir() {
                out.extend(walk(&path));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn missing_output_parents_are_created_by_every_command() {
    let tmp = tempfile::tempdir().unwrap();
    let x = tmp.path().join("x.npy");
    write_npy(&x, &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0], &[3, 2]);
    let deep = tmp.path().join("a/b");
    ok(&distal(&[
        "knn",
        "--index-features",
        p(&x),
        "--query",
        p(&x),
        "--k",
        "1",
        "--out",
        p(&deep.join("d.npy")),
        "--out-indices",
        p(&deep.join("i/i.npy")),
        "--save-index",
        p(&deep.join("idx/x.index")),
    ]));
    assert!(deep.join("d.npy").is_file());
    assert!(deep.join("i/i.npy").is_file());
    assert!(deep.join("idx/x.index").is_file());
    let ds = fixture("lerobot_v21_av1");
    let r = tmp.path().join("c/d/r.parquet");
    ok(&distal(&[
        "reward",
        "--dataset",
        p(&ds),
        "--kind",
        "recap",
        "--out",
        p(&r),
    ]));
    assert!(r.is_file());
}

// ---------------------------------------------------------------- item 6

#[test]
fn the_config_files_preset_is_honoured_and_conflicts_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, "preset = \"tiny\"\n").unwrap();
    // The printed configuration is the tiny preset's (image_size 32, where
    // the default quick preset has 64), and prints back to itself.
    let o = distal(&["experiment", "--config", p(&cfg), "--print-config"]);
    ok(&o);
    let printed = String::from_utf8(o.stdout).unwrap();
    assert!(printed.starts_with("preset = \"tiny\"\n"), "{printed}");
    assert!(printed.contains("\nimage_size = 32\n"), "{printed}");
    let again_path = tmp.path().join("printed.toml");
    std::fs::write(&again_path, &printed).unwrap();
    let o = distal(&["experiment", "--config", p(&again_path), "--print-config"]);
    ok(&o);
    assert_eq!(String::from_utf8(o.stdout).unwrap(), printed);
    // A --preset naming another preset is an error naming both.
    let e = err(&distal(&[
        "experiment",
        "--preset",
        "paper",
        "--config",
        p(&cfg),
        "--print-config",
    ]));
    assert!(
        e.contains("--preset paper conflicts") && e.contains("preset = \"tiny\""),
        "{e}"
    );
    // An unknown preset name, in the file or on the command line.
    std::fs::write(&cfg, "preset = \"tinny\"\n").unwrap();
    let e = err(&distal(&[
        "experiment",
        "--config",
        p(&cfg),
        "--print-config",
    ]));
    assert!(
        e.contains("c.toml") && e.contains("unknown preset `tinny`"),
        "{e}"
    );
    let e = err(&distal(&[
        "experiment",
        "--preset",
        "tinny",
        "--print-config",
    ]));
    assert!(e.contains("unknown preset `tinny`"), "{e}");
}

// ---------------------------------------------------------------- item 7

#[test]
fn experiment_sizes_out_of_range_fail_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    for (text, want) in [
        (
            "image_size = 100000\n",
            "config `image_size`: 100000 is not in 16..=256",
        ),
        (
            "[policy]\naction_horizon = 100000\n",
            "config `policy.action_horizon`: 100000 is not in 1..=1024",
        ),
        (
            "[deploy.rollout]\nparallel = 1000000\n",
            "config `deploy.rollout.parallel`: 1000000 is not in 1..=4096",
        ),
    ] {
        let cfg = tmp.path().join("big.toml");
        std::fs::write(&cfg, format!("preset = \"tiny\"\n{text}")).unwrap();
        let t0 = Instant::now();
        let e = err(&distal(&[
            "experiment",
            "--config",
            p(&cfg),
            "--out",
            p(&out),
        ]));
        assert!(e.contains(want), "{text}: {e}");
        assert!(t0.elapsed() < Duration::from_secs(30));
        // Nothing written: no run directory, no `demos.partial`.
        assert!(!out.exists(), "{text}: {:?}", walk(&out));
    }
}

// ---------------------------------------------------------------- item 9

#[test]
fn one_experiment_at_a_time_per_run_directory() {
    use distal::experiment::manifest::{LOCK_FILE, RunLock};
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let lock_file = out.join(LOCK_FILE);
    // While another process (this test) holds the lock, a second run fails
    // at once, naming the lock and the holder's pid, and reads or writes
    // nothing in the directory.
    let held = RunLock::acquire(&out).unwrap();
    let t0 = Instant::now();
    let e = err(&distal(&[
        "experiment",
        "--preset",
        "tiny",
        "--out",
        p(&out),
        "--resume",
    ]));
    assert!(t0.elapsed() < Duration::from_secs(30));
    assert!(e.contains(&lock_file.display().to_string()), "{e}");
    assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
    assert_eq!(walk(&out), vec![lock_file.clone()]);
    drop(held);

    // A run killed with SIGKILL while it holds the lock leaves the file but
    // not the lock: `--resume` runs.
    let child_log = tmp.path().join("child.stderr");
    let mut child = Command::new(env!("CARGO_BIN_EXE_distal"))
        .args([
            "experiment",
            "--preset",
            "tiny",
            "--out",
            p(&out),
            "--resume",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&child_log).unwrap())
        .spawn()
        .unwrap();
    let pid = child.id().to_string();
    let deadline = Instant::now() + Duration::from_secs(120);
    let holder = || {
        std::fs::read_to_string(&lock_file)
            .ok()
            .map(|s| s.trim().to_string())
    };
    while holder().as_deref() != Some(pid.as_str()) {
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "the run ended ({status}) before it was killed; its stderr:\n{}",
                std::fs::read_to_string(&child_log).unwrap_or_default()
            );
        }
        assert!(Instant::now() < deadline, "the run never took the lock");
        std::thread::sleep(Duration::from_millis(1));
    }
    // The lock is really held by the child.
    let e = RunLock::acquire(&out).unwrap_err().to_string();
    assert!(e.contains(&format!("pid {pid}")), "{e}");
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    assert!(lock_file.is_file());
    ok(&distal(&[
        "experiment",
        "--preset",
        "tiny",
        "--out",
        p(&out),
        "--resume",
    ]));
    assert!(out.join("report.json").is_file());
}
