//! Pipeline stages on the embedded benchmark and on recorded datasets.

pub mod frames;
pub mod rollout;
