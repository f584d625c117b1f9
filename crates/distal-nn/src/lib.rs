//! # distal-nn
//!
//! Models and training on candle (work in progress).

pub mod train;
