//! Pipeline stages on the embedded benchmark and on recorded datasets.

pub mod detect;
pub mod frames;
pub mod labels;
pub mod par;
pub mod perception;
pub mod policy_train;
pub mod remote;
pub mod rewards;
pub mod rollout;
