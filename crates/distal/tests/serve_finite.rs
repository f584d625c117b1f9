//! `distal serve` refuses to act on non-finite or out-of-range observations
//! and never sends non-finite actions (issue #21, item 3), checked from
//! PyPI's openpi-client (tools/openpi/nonfinite.py): every bad request
//! raises in the client with a message naming the key, and the same
//! connection, and every other, goes on being served.
//!
//! Needs the Python of tools/openpi/requirements.txt (see
//! `common::openpi::python`); without it the tests fail under `CI=true`,
//! and elsewhere print a visible `SKIPPED` line and check nothing.

mod common;

use common::openpi::{Serve, checkpoint, python_or_skip, root};

fn run_nonfinite(py: &std::path::Path, mode: &str, url: &str) -> String {
    let out = std::process::Command::new(py)
        .arg(root().join("tools/openpi/nonfinite.py"))
        .args([mode, url])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "nonfinite.py {mode} failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

#[test]
fn nan_inf_and_out_of_range_observations_are_rejected_and_the_connection_goes_on() {
    let Some(py) = python_or_skip(
        "nan_inf_and_out_of_range_observations_are_rejected_and_the_connection_goes_on",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    checkpoint(dir.path());
    let cfg = dir.path().join("libero.toml");
    std::fs::write(
        &cfg,
        "[mapping]\naction_dim = 7\n\
         [mapping.state_norm]\nmean = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n\
         std = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\n",
    )
    .unwrap();
    let s = Serve::start(&[
        "--policy",
        dir.path().to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--euler-steps",
        "2",
    ]);
    let out = run_nonfinite(&py, "inputs", &s.url);
    for want in [
        "ok NaN state rejected",
        "ok same connection after a NaN state",
        "ok inf state rejected",
        "ok 1e38 state rejected",
        "ok NaN float image rejected",
        "ok float image in [0, 255] rejected",
        "ok other client",
        "ok same connection after every rejection",
    ] {
        assert!(out.contains(want), "{want:?} not in:\n{out}");
    }
    s.stop();
}

#[test]
fn non_finite_actions_are_never_sent() {
    let Some(py) = python_or_skip("non_finite_actions_are_never_sent") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    checkpoint(dir.path());
    // Unnormalising with a huge std overflows the policy's actions to ±inf.
    let cfg = dir.path().join("overflow.toml");
    std::fs::write(
        &cfg,
        "[mapping]\naction_dim = 7\n\
         [mapping.action_norm]\nmean = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n\
         std = [3e38, 3e38, 3e38, 3e38, 3e38, 3e38, 3e38, 3e38]\n",
    )
    .unwrap();
    let s = Serve::start(&[
        "--policy",
        dir.path().to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--euler-steps",
        "2",
    ]);
    let out = run_nonfinite(&py, "actions", &s.url);
    assert!(
        out.contains("ok non-finite action chunk 1 rejected"),
        "{out}"
    );
    s.stop();
}
