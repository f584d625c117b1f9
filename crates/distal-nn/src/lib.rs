//! # distal-nn
//!
//! Models and training on candle for distal: the building blocks
//! ([`nn`]), a SigLIP-style vision tower ([`vit`]), the word tokenizer with
//! the advantage suffix ([`tokenizer`]), the benchmark tier's pi0.5-shaped
//! flow policy ([`policy`]), and the trainer ([`train`]).
//!
//! Everything trains on CPU with candle's pure-Rust backend. candle 0.11's
//! fused softmax, norms and `sdpa` have no backward; these modules use
//! differentiable compositions instead (see [`nn`]).

pub mod cnn;
pub mod fused;
pub mod gemma;
pub mod gemma3;
pub mod gguf;
pub mod hf_tokenizer;
pub mod image;
pub mod nn;
pub mod pi05;
pub mod policy;
pub mod tokenizer;
pub mod train;
pub mod traits;
pub mod vae;
pub mod value;
pub mod value_vlm;
pub mod variance;
pub mod vit;
