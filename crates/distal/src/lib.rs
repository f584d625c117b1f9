//! The distal pipeline as library functions: every stage of `distal
//! experiment` (and of the CLI commands) is one of these, callable from Rust
//! on your own data and models.

pub mod experiment;
pub mod json;
pub mod pipeline;
pub mod progress;
