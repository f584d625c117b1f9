//! `distal reward` and `distal advantage` on a LeRobot-written dataset
//! (distal-data's v2.1 fixture: 3 episodes, 16 frames, success in
//! `next.success`), checked against the closed forms of the paper's
//! reward, return and label rules.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use distal_data::{Dataset, TableColumn, read_frame_table, write_frame_table};

fn distal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(args)
        .output()
        .expect("the distal binary runs")
}

fn dataset() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../distal-data/tests/fixtures/lerobot_v21_av1")
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn ok(o: &Output) -> serde_json::Value {
    assert!(
        o.status.success(),
        "distal failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("JSON on stdout")
}

fn err(o: &Output) -> String {
    assert!(!o.status.success(), "expected a failure");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn write_npy(path: &Path, data: &[f32]) {
    use npyz::WriterBuilder;
    let f = std::fs::File::create(path).unwrap();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[data.len() as u64])
        .writer(f)
        .begin_nd()
        .unwrap();
    w.extend(data.iter()).unwrap();
    w.finish().unwrap();
}

struct Layout {
    lengths: Vec<usize>,
    success: Vec<bool>,
    task: Vec<String>,
}

fn layout() -> Layout {
    let ds = Dataset::open(dataset()).unwrap();
    Layout {
        lengths: ds.episodes().iter().map(|e| e.length).collect(),
        success: ds.success_labels(None).unwrap().success,
        task: ds.episodes().iter().map(|e| e.tasks[0].clone()).collect(),
    }
}

fn advantage(rewards: &Path, values: &Path, out: &Path, extra: &[&str]) -> Output {
    let ds = dataset();
    let mut args = vec![
        "advantage",
        "--dataset",
        p(&ds),
        "--rewards",
        p(rewards),
        "--values",
        p(values),
        "--out",
        p(out),
    ];
    args.extend_from_slice(extra);
    distal(&args)
}

fn recap_rewards(dir: &Path) -> PathBuf {
    let rewards = dir.join("r.parquet");
    ok(&distal(&[
        "reward",
        "--dataset",
        p(&dataset()),
        "--kind",
        "recap",
        "--out",
        p(&rewards),
    ]));
    rewards
}

#[test]
fn rewards_and_returns_follow_the_closed_form() {
    let tmp = tempfile::tempdir().unwrap();
    let l = layout();
    let n: usize = l.lengths.iter().sum();
    let d: Vec<f32> = (0..n).map(|i| ((i * 7) % 11) as f32 * 0.5 + 1.0).collect();
    let dist = tmp.path().join("dist.npy");
    write_npy(&dist, &d);
    let out = tmp.path().join("d.parquet");
    let c_fail = 50.0;
    let summary = ok(&distal(&[
        "reward",
        "--dataset",
        p(&dataset()),
        "--distances",
        p(&dist),
        "--p-lo",
        "0",
        "--p-hi",
        "100",
        "--no-rescale",
        "--c-fail",
        "50",
        "--out",
        p(&out),
    ]));
    assert_eq!(summary["frames"], n);
    assert_eq!(summary["success_source"], "column `next.success`");
    let t = read_frame_table(&out).unwrap();
    t.check_frames(&l.lengths, 0).unwrap();
    // With p0/p100 and no rescale: r = -(d - min)/(max - min), the last
    // frame 0 on success and -c_fail on failure.
    let (lo, hi) = d.iter().fold((f64::MAX, f64::MIN), |(a, b), &x| {
        (a.min(x as f64), b.max(x as f64))
    });
    let mut want_r: Vec<f64> = d.iter().map(|&x| -(x as f64 - lo) / (hi - lo)).collect();
    let mut start = 0;
    for (e, &len) in l.lengths.iter().enumerate() {
        want_r[start + len - 1] = if l.success[e] { 0.0 } else { -c_fail };
        start += len;
    }
    let r = t.f64_column("reward").unwrap();
    for (a, b) in r.iter().zip(&want_r) {
        assert!((a - b).abs() < 1e-12, "{r:?} vs {want_r:?}");
    }
    // Returns: reverse sums over the task's longest episode, clipped.
    let mut start = 0;
    let g = t.f64_column("return").unwrap();
    for (e, &len) in l.lengths.iter().enumerate() {
        let scale = l
            .lengths
            .iter()
            .zip(&l.task)
            .filter(|(_, k)| **k == l.task[e])
            .map(|(m, _)| *m)
            .max()
            .unwrap() as f64;
        let mut acc = 0.0;
        for i in (start..start + len).rev() {
            acc += want_r[i];
            assert!((g[i] - (acc / scale).clamp(-1.0, 0.0)).abs() < 1e-12);
            assert_eq!(t.f64_column("return_scale").unwrap()[i], scale);
        }
        start += len;
    }
    assert_eq!(t.f64_column("distance").unwrap()[3], d[3] as f64);

    // The default shaping rescales the pre-terminal rewards to mean -1.
    let out2 = tmp.path().join("d2.parquet");
    let s2 = ok(&distal(&[
        "reward",
        "--dataset",
        p(&dataset()),
        "--distances",
        p(&dist),
        "--out",
        p(&out2),
    ]));
    assert!(s2["distal"]["scale"].as_f64().unwrap() > 1.0, "{s2}");

    // RECAP: -1 per step, no distances needed.
    let rr = read_frame_table(&recap_rewards(tmp.path())).unwrap();
    assert!(rr.f64_column("distance").is_err());
    assert_eq!(rr.f64_column("reward").unwrap()[0], -1.0);
}

#[test]
fn advantage_labels_thirty_percent_per_task_and_writes_a_labelled_copy() {
    let tmp = tempfile::tempdir().unwrap();
    let l = layout();
    let n: usize = l.lengths.iter().sum();
    let rewards = recap_rewards(tmp.path());
    let values = tmp.path().join("v.parquet");
    let v: Vec<f64> = (0..n).map(|i| -(((i * 5) % 7) as f64) / 10.0).collect();
    write_frame_table(
        &values,
        &l.lengths,
        0,
        &[("value", TableColumn::F64(v.clone()))],
    )
    .unwrap();
    let out = tmp.path().join("l.parquet");
    let copy = tmp.path().join("labelled");
    let s = ok(&advantage(
        &rewards,
        &values,
        &out,
        &["--write-dataset", p(&copy)],
    ));
    let r = read_frame_table(&rewards).unwrap();
    let g = r.f64_column("return").unwrap();
    let t = read_frame_table(&out).unwrap();
    let adv = t.f64_column("advantage").unwrap();
    let shifted = t.f64_column("advantage_shifted").unwrap();
    let label = t.bool_column("label").unwrap();
    for i in 0..n {
        assert!((adv[i] - (g[i] - v[i])).abs() < 1e-12, "A = G - V");
        assert_eq!(label[i], shifted[i] > 0.0);
    }
    // Per task: the threshold is the 70th percentile of its advantages
    // (numpy's linear interpolation), and the label is A > threshold.
    for task in s["tasks"].as_array().unwrap() {
        let name = task["task"].as_str().unwrap();
        let mut a: Vec<f64> = Vec::new();
        let mut start = 0;
        for (e, &len) in l.lengths.iter().enumerate() {
            if l.task[e] == name {
                a.extend_from_slice(&adv[start..start + len]);
            }
            start += len;
        }
        a.sort_by(f64::total_cmp);
        let pos = 0.7 * (a.len() - 1) as f64;
        let (i, f) = (pos.floor() as usize, pos - pos.floor());
        let want = a[i] + f * (a[(i + 1).min(a.len() - 1)] - a[i]);
        let got = task["threshold"].as_f64().unwrap();
        assert!((got - want).abs() < 1e-12, "{task} vs {want}");
        let positive = a.iter().filter(|&&x| x > want).count();
        assert_eq!(task["positive"], positive, "{task}");
    }
    let ds = Dataset::open(&copy).unwrap();
    assert!(ds.feature("complementary_info.label_distal").is_some());
    assert_eq!(ds.num_frames(), n);

    // N-step with N = 1: A_t = r̃_t + V_{t+1} - V_t inside an episode.
    let out1 = tmp.path().join("l1.parquet");
    ok(&advantage(&rewards, &values, &out1, &["--n-step", "1"]));
    let rs = r.f64_column("scaled_reward").unwrap();
    let a1 = read_frame_table(&out1).unwrap();
    let a1 = a1.f64_column("advantage").unwrap();
    assert!((a1[0] - (rs[0] + v[1] - v[0])).abs() < 1e-12);
}

#[test]
fn mismatched_inputs_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let l = layout();
    let n: usize = l.lengths.iter().sum();
    let x = tmp.path().join("x.parquet");
    // Too few distances.
    let dist = tmp.path().join("short.npy");
    write_npy(&dist, &vec![1.0; n - 1]);
    let e = err(&distal(&[
        "reward",
        "--dataset",
        p(&dataset()),
        "--distances",
        p(&dist),
        "--out",
        p(&x),
    ]));
    assert!(
        e.contains("short.npy") && e.contains(&format!("{n} frames")),
        "{e}"
    );
    assert!(!x.exists());
    // distal without distances.
    let e = err(&distal(&[
        "reward",
        "--dataset",
        p(&dataset()),
        "--out",
        p(&x),
    ]));
    assert!(e.contains("--distances"), "{e}");
    // A value table made for another dataset.
    let rewards = recap_rewards(tmp.path());
    let values = tmp.path().join("other.parquet");
    write_frame_table(
        &values,
        &[n],
        0,
        &[("value", TableColumn::F64(vec![0.0; n]))],
    )
    .unwrap();
    let l_out = tmp.path().join("l.parquet");
    let e = err(&advantage(&rewards, &values, &l_out, &[]));
    assert!(
        e.contains("other.parquet") && e.contains("another dataset"),
        "{e}"
    );
    // A missing value column is named with the columns that exist.
    let e = err(&advantage(&rewards, &rewards, &l_out, &[]));
    assert!(e.contains("value") && e.contains("reward, return"), "{e}");
    assert!(!l_out.exists());
    let _ = l;
}
