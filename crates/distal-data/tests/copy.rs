//! Dataset copies with distal's results: a sidecar table or added
//! per-frame columns; the input is never modified.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use distal_data::{
    ColumnNaming, Dataset, Dtype, TableColumn, write_copy_with_columns, write_copy_with_sidecar,
};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn snapshot(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(d: &Path, root: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, root, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut m = BTreeMap::new();
    walk(root, root, &mut m);
    m
}

fn results(n: usize) -> [(&'static str, TableColumn); 2] {
    [
        (
            "value",
            TableColumn::F64((0..n).map(|i| -(i as f64) * 0.125).collect()),
        ),
        (
            "label",
            TableColumn::Bool((0..n).map(|i| i % 3 == 0).collect()),
        ),
    ]
}

#[test]
fn column_copies_read_back_and_leave_the_input_alone() {
    let tmp = tempfile::tempdir().unwrap();
    for name in ["lerobot_v30_av1", "lerobot_v21_image", "lerobot_v30_tiny"] {
        let before = snapshot(&fixture(name));
        let src = Dataset::open(fixture(name)).unwrap();
        let n = src.num_frames();
        let cols = results(n);
        let naming = ColumnNaming::EvoRl { tag: "run1".into() };
        let dst = tmp.path().join(format!("{name}_cols"));
        write_copy_with_columns(&src, &dst, &cols, &naming).unwrap();
        let ds = Dataset::open(&dst).unwrap();
        let v = "complementary_info.value_run1";
        let l = "complementary_info.label_run1";
        assert_eq!(ds.feature(v).unwrap().dtype, Dtype::Float32);
        assert_eq!(ds.feature(l).unwrap().dtype, Dtype::Bool);
        let f = ds.read_frames(0..n, None).unwrap();
        let g = src.read_frames(0..n, None).unwrap();
        for (k, c) in &g.columns {
            assert_eq!(f.column(k), Some(c), "{name}: {k} changed");
        }
        assert_eq!(f.index, g.index);
        let want: Vec<f32> = (0..n).map(|i| -(i as f32) * 0.125).collect();
        assert_eq!(f.column(v).unwrap().as_f32().unwrap(), want.as_slice());
        let lb: Vec<bool> = (0..n).map(|i| i % 3 == 0).collect();
        assert_eq!(f.column(l).unwrap().as_bool().unwrap(), lb.as_slice());
        if !ds.info().is_v21() {
            let st = &ds.stats().unwrap()[v];
            assert_eq!(st.min, vec![-((n - 1) as f64) * 0.125]);
            assert_eq!(st.max, vec![0.0]);
        }

        let dst = tmp.path().join(format!("{name}_side"));
        write_copy_with_sidecar(&src, &dst, "run1", &cols).unwrap();
        let side = dst.join("meta/distal_run1.parquet");
        assert!(side.is_file());
        // Everything else is byte-identical to the input.
        let mut copy = snapshot(&dst);
        copy.remove(Path::new("meta/distal_run1.parquet"));
        assert!(
            copy == before,
            "{name}: sidecar copy differs from the input"
        );
        assert!(snapshot(&fixture(name)) == before, "{name}: input modified");
    }
}

#[test]
fn copy_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let src = Dataset::open(fixture("lerobot_v30_av1")).unwrap();
    let n = src.num_frames();
    // Wrong length.
    let bad = [("value", TableColumn::F64(vec![0.0; n - 1]))];
    let e = write_copy_with_sidecar(&src, &tmp.path().join("a"), "t", &bad).unwrap_err();
    assert!(e.to_string().contains("`value` has 15 values"), "{e}");
    assert!(!tmp.path().join("a").exists());
    // Into the input.
    let e = write_copy_with_sidecar(
        &src,
        &fixture("lerobot_v30_av1").join("x"),
        "t",
        &results(n),
    )
    .unwrap_err();
    assert!(e.to_string().contains("must not be the input"), "{e}");
    // Destination not empty.
    let d = tmp.path().join("full");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("f"), b"x").unwrap();
    let e = write_copy_with_columns(&src, &d, &results(n), &ColumnNaming::Plain).unwrap_err();
    assert!(e.to_string().contains("already exists"), "{e}");
    // A column that exists already.
    let dup = [("action", TableColumn::F64(vec![0.0; n]))];
    let e = write_copy_with_columns(&src, &tmp.path().join("b"), &dup, &ColumnNaming::Plain)
        .unwrap_err();
    assert!(e.to_string().contains("`action` already exists"), "{e}");
    // Bad tag.
    let e = write_copy_with_sidecar(&src, &tmp.path().join("c"), "../x", &results(n)).unwrap_err();
    assert!(e.to_string().contains("tag"), "{e}");
    // Nothing left behind.
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, vec![std::ffi::OsString::from("full")], "{left:?}");
}
