//! `distal serve` and `distal sim eval --server` as processes, and their
//! interop with PyPI's openpi-client and openpi-server.
//!
//! The Python tests need a Python with the packages pinned in
//! tools/openpi/requirements.txt: `$DISTAL_OPENPI_PYTHON`, or the
//! workspace's `.venv/bin/python` (what .ci/run installs). Without one they
//! fail under `CI=true` (CI must check the interop), and elsewhere print a
//! `SKIPPED` line that `cargo test` shows (it bypasses the captured output)
//! and check nothing.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::openpi::{Serve, checkpoint, python_or_skip, root};
use distal_serve::Client;
use distal_serve::codec::{Dtype, Map, NdArray, Value};

fn run_python(py: &Path, args: &[&str]) -> String {
    let out = Command::new(py)
        .arg(root().join("tools/openpi/interop.py"))
        .args(args)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "interop.py {args:?} failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

#[test]
fn openpi_client_drives_distal_serve() {
    let Some(py) = python_or_skip("openpi_client_drives_distal_serve") else {
        return;
    };
    // The constant policy: shape, dtype, timing; a malformed array raises.
    let s = Serve::start(&["--policy", "constant:10,7"]);
    let out = run_python(
        &py,
        &[
            "client",
            &s.url,
            "--shape",
            "10,7",
            "--bad",
            "malformed-array",
        ],
    );
    assert!(
        out.contains("ok server error raised in the client"),
        "{out}"
    );
    s.stop();
    // A real (random) flow policy with LIBERO's keys: 224 px images resized
    // to the policy's 32 px, 7 of its 8 action dims kept; a missing key raises.
    let dir = tempfile::tempdir().unwrap();
    checkpoint(dir.path());
    let cfg = dir.path().join("libero.toml");
    std::fs::write(
        &cfg,
        "[mapping]\naction_dim = 7\n[metadata]\nrobot = \"libero\"\n",
    )
    .unwrap();
    let s = Serve::start(&[
        "--policy",
        dir.path().to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    let out = run_python(
        &py,
        &[
            "client",
            &s.url,
            "--shape",
            "10,7",
            "--bad",
            "missing-state",
        ],
    );
    assert!(out.contains("'robot': 'libero'"), "{out}");
    assert!(out.contains("missing key"), "{out}");
    s.stop();
}

#[test]
fn rust_client_against_the_openpi_reference_server() {
    let Some(py) = python_or_skip("rust_client_against_the_openpi_reference_server") else {
        return;
    };
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    struct Kill(Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _server = Kill(
        Command::new(&py)
            .arg(root().join("tools/openpi/interop.py"))
            .args([
                "reference-server",
                "--port",
                &port.to_string(),
                "--shape",
                "10,7",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let url = format!("ws://127.0.0.1:{port}");
    let t = Instant::now();
    let mut c = loop {
        match Client::connect(&url, None) {
            Ok(c) => break c,
            Err(_) if t.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => panic!("the reference server did not come up: {e}"),
        }
    };
    assert!(c.metadata().is_empty());
    let mut obs = Map::new();
    obs.insert(
        "observation/image",
        Value::Array(NdArray::from_u8(vec![224, 224, 3], vec![7; 224 * 224 * 3]).unwrap()),
    );
    obs.insert(
        "observation/state",
        Value::Array(NdArray::from_f32(vec![8], &[0.5; 8]).unwrap()),
    );
    obs.insert("prompt", Value::Str("pick up the bowl".into()));
    for i in 0..3 {
        let r = c.infer(&obs).unwrap();
        let a = r.get("actions").and_then(Value::as_array).unwrap();
        assert_eq!(a.shape(), &[10, 7]);
        assert_eq!(a.dtype(), Dtype::F32);
        let st = r.get("server_timing").and_then(Value::as_map).unwrap();
        assert!(st.get("infer_ms").is_some());
        assert_eq!(st.get("prev_total_ms").is_some(), i > 0);
    }
    // The reference server's traceback arrives as the client's Server error.
    obs.insert("raise", Value::Bool(true));
    match c.infer(&obs) {
        Err(distal_serve::ClientError::Server(t)) => {
            assert!(
                t.contains("Traceback") && t.contains("asked to raise"),
                "{t}"
            )
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn sim_eval_runs_benchmark_episodes_through_distal_serve() {
    let dir = tempfile::tempdir().unwrap();
    checkpoint(dir.path());
    let s = Serve::start(&[
        "--policy",
        dir.path().to_str().unwrap(),
        "--euler-steps",
        "2",
    ]);
    let out = Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(["sim", "eval", "--server", &s.url, "--task", "push_block"])
        .args(["--episodes", "2", "--parallel", "2", "--image-size", "32"])
        .args(["--wrist-cameras", "1", "--replan", "5"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("| push_block | 2 |"), "{text}");
    assert!(text.contains("requests, round trip p50"), "{text}");
    // A policy the client's observations do not fit fails clearly: the
    // privileged layout makes the state 8 + layout wide.
    let out = Command::new(env!("CARGO_BIN_EXE_distal"))
        .args(["sim", "eval", "--server", &s.url, "--task", "push_block"])
        .args(["--episodes", "1", "--parallel", "1", "--image-size", "32"])
        .args(["--wrist-cameras", "1", "--privileged-layout"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the policy takes 8"), "{err}");
    s.stop();
}

#[test]
fn serve_and_sim_eval_have_help_and_reject_bad_flags() {
    let distal = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_distal"))
            .args(args)
            .output()
            .unwrap()
    };
    for cmd in [vec!["serve", "--help"], vec!["sim", "eval", "--help"]] {
        let o = distal(&cmd);
        assert!(o.status.success(), "{cmd:?}");
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("Usage"),
            "{cmd:?}"
        );
    }
    for (args, want) in [
        (vec!["serve", "--policy", "nope"], "not constant:H,D"),
        (vec!["serve", "--policy", "constant:0,7"], "H and D must be"),
        (
            vec!["serve", "--policy", "constant:1,1", "--label", "great"],
            "expected positive",
        ),
        (
            vec!["serve", "--policy", "constant:1,1", "--max-batch", "0"],
            "max_batch",
        ),
        (
            vec![
                "sim",
                "eval",
                "--server",
                "ws://127.0.0.1:1",
                "--episodes",
                "1",
            ],
            "connecting to ws://127.0.0.1:1",
        ),
    ] {
        let o = distal(&args);
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(want), "{args:?}: {err}");
    }
}
