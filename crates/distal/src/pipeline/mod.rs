//! Pipeline stages on the embedded benchmark and on recorded datasets.

pub mod auroc;
pub mod detect;
pub mod eval;
pub mod frames;
pub mod labels;
pub mod par;
pub mod perception;
pub mod pi05_finetune;
pub mod pi05_inputs;
pub mod policy_train;
pub mod recording;
pub mod remote;
pub mod rewards;
pub mod rollout;
pub mod value_vlm;
