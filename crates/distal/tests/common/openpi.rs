//! `distal serve` as a process and the pinned openpi Python
//! (tools/openpi/requirements.txt): the helpers of the openpi tests.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use candle_nn::VarMap;
use distal::pipeline::policy_train::PolicyFiles;
use distal_nn::mini_pi05::{MiniPi05, PolicyConfig};
use distal_nn::tokenizer::WordTokenizer;

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A Python that imports openpi_client and openpi_server
/// (`$DISTAL_OPENPI_PYTHON`, or the workspace's `.venv/bin/python`, what
/// .ci/run installs), or why there is none.
pub fn python() -> Result<PathBuf, String> {
    let candidates: Vec<PathBuf> = match std::env::var_os("DISTAL_OPENPI_PYTHON") {
        Some(p) => vec![p.into()],
        None => vec![root().join(".venv/bin/python")],
    };
    for p in &candidates {
        let ok = Command::new(p)
            .args([
                "-c",
                "import openpi_client.websocket_client_policy, openpi_server",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return Ok(p.clone());
        }
    }
    Err(format!(
        "no Python with openpi-client/openpi-server (tried {candidates:?}); \
         install with: python3 -m venv .venv && .venv/bin/pip install -r tools/openpi/requirements.txt"
    ))
}

/// The reference Python for the test `test`; without one, under `CI=true`
/// the test fails (CI must check the interop), elsewhere it is skipped with
/// a `SKIPPED` line that `cargo test` shows.
pub fn python_or_skip(test: &str) -> Option<PathBuf> {
    match python() {
        Ok(p) => Some(p),
        Err(why) if std::env::var("CI").is_ok_and(|v| v == "true") => {
            panic!("{test}: {why} (CI=true: the openpi reference is required)")
        }
        Err(why) => {
            // Straight to the process's stderr: libtest captures only the
            // print macros, so the line shows beside `ok`.
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "SKIPPED {test}: {why}");
            None
        }
    }
}

/// A running `distal serve` and its URL; SIGTERM and a clean exit on
/// [`Serve::stop`], a kill on drop.
pub struct Serve {
    child: Child,
    pub url: String,
}

impl Serve {
    pub fn start(args: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_distal"))
            .arg("serve")
            .args(args)
            .args(["--port", "0"])
            .stdout(Stdio::piped())
            .spawn()
            .expect("start distal serve");
        let mut line = String::new();
        BufReader::new(child.stdout.as_mut().unwrap())
            .read_line(&mut line)
            .unwrap();
        let url = line
            .split_whitespace()
            .find(|w| w.starts_with("ws://"))
            .unwrap_or_else(|| panic!("no address in {line:?}"))
            .to_string();
        Self { child, url }
    }

    /// SIGTERM, then the exit status must be success within 10 s.
    pub fn stop(mut self) {
        let pid = self.child.id().to_string();
        let st = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
        assert!(st.success());
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                assert!(s.success(), "distal serve exited with {s}");
                return;
            }
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "no exit after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A tiny random checkpoint: 2 cameras of 32 px, state 8, actions (10, 8).
pub fn checkpoint(dir: &Path) {
    let mut pc = PolicyConfig {
        cameras: 2,
        action_horizon: 10,
        ..PolicyConfig::default()
    };
    pc.vision.image_size = 32;
    let tok = WordTokenizer::build(
        [
            "pick up the black bowl and place it on the plate",
            "push the block",
        ],
        pc.max_prompt_len,
    );
    let vm = VarMap::new();
    MiniPi05::new(&vm, &pc, 1, &candle_core::Device::Cpu).unwrap();
    PolicyFiles::save(dir, &vm, &pc, &tok).unwrap();
}
