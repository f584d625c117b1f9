//! `distal dataset info` and `distal dataset frames` on the LeRobot-written
//! fixtures of distal-data.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn distal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(args)
        .output()
        .expect("the distal binary runs")
}

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../distal-data/tests/fixtures")
        .join(rel)
}

#[test]
fn info_json_lists_cameras_episodes_and_success_per_task() {
    let o = distal(&[
        "dataset",
        "info",
        fixture("lerobot_v21_av1").to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["codebase_version"], "v2.1");
    assert_eq!(v["episodes"], 3);
    assert_eq!(v["frames"], 16);
    let cams = v["cameras"].as_array().unwrap();
    assert_eq!(cams.len(), 2);
    assert_eq!(cams[0]["codec"], "av1");
    assert_eq!(v["success_source"], "column `next.success`");
    let tasks = v["tasks"].as_array().unwrap();
    let rate = |t: &str| {
        tasks.iter().find(|x| x["task"] == t).unwrap()["success_rate"]
            .as_f64()
            .unwrap()
    };
    assert_eq!(rate("push the block"), 1.0);
    assert_eq!(rate("pick the cube"), 0.0);
    // Text output has the same sections.
    let o = distal(&[
        "dataset",
        "info",
        fixture("lerobot_v30_h264").to_str().unwrap(),
    ]);
    let s = String::from_utf8(o.stdout).unwrap();
    for want in [
        "features:",
        "cameras:",
        "video (h264 mp4)",
        "tasks:",
        "100.0% (2/2)",
        "episodes:",
    ] {
        assert!(s.contains(want), "{want} not in\n{s}");
    }
}

#[test]
fn frames_writes_the_decoded_pngs() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ep2");
    let o = distal(&[
        "dataset",
        "frames",
        fixture("lerobot_v30_h264").to_str().unwrap(),
        "--episode",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--camera",
        "observation.images.wrist",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = out.join("observation.images.wrist");
    assert!(!out.join("observation.images.top").exists());
    // Episode 2 is frames 12..16; PyAV's decode of them is the reference.
    let refs = std::fs::read(fixture("lerobot_v30_h264.observation.images.wrist.rgb")).unwrap();
    for k in 0..4 {
        let f = std::fs::File::open(dir.join(format!("frame_{k:06}.png"))).unwrap();
        let mut r = png::Decoder::new(std::io::BufReader::new(f))
            .read_info()
            .unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (32, 32));
        let want = &refs[(12 + k) * 3072..(13 + k) * 3072];
        let mae = buf[..3072]
            .iter()
            .zip(want)
            .map(|(&a, &b)| (a as i32 - b as i32).unsigned_abs() as f64)
            .sum::<f64>()
            / 3072.0;
        assert!(mae <= 1.0, "frame {k}: MAE {mae}");
    }
}

#[test]
fn errors_name_the_problem() {
    let o = distal(&["dataset", "info", "/nonexistent/ds"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/ds"));
    let tmp = tempfile::tempdir().unwrap();
    let o = distal(&[
        "dataset",
        "frames",
        fixture("lerobot_v21_image").to_str().unwrap(),
        "--episode",
        "9",
        "--out",
        tmp.path().to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("episode 9 out of range"), "{e}");
}
