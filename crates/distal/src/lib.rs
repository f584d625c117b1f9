//! The distal pipeline as library functions: every stage of `distal
//! experiment` (and of the CLI commands) is one of these, callable from Rust
//! on your own data and models.
//!
//! * [`pipeline`]: the stages (detectors and their AUROCs, rewards, the
//!   value nets and labels, the policy trainings, rollouts and evaluation,
//!   the pi0.5 fine-tune and the paper's value net on LeRobot datasets);
//! * [`experiment`]: the paper's protocol on the embedded benchmark, its
//!   studies and its report;
//! * [`json`], [`progress`]: the JSON files and progress bars they share.
//!
//! docs/ARCHITECTURE.md describes every module.

#![warn(missing_docs)]

pub mod experiment;
pub mod json;
pub mod pipeline;
pub mod progress;
