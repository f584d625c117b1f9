//! # distal-nn
//!
//! Models and training on candle for distal. Everything trains on the CPU
//! with candle's pure-Rust backend, and on NVIDIA GPUs with the `cuda`
//! feature ([`device`]). candle 0.11's own fused softmax, norms and `sdpa`
//! have no backward, so the models use differentiable compositions or this
//! crate's fused CPU kernels with hand-written backward passes ([`fused`];
//! see [`nn`]).
//!
//! * **Seams:** [`traits`] (`Encoder`, `FlowPolicy`, `ValueModel`,
//!   `Detector`), implemented by both tiers so the pipeline never cares
//!   which one runs; [`obs`] (`ObsBatch`, the observation batch every model
//!   reads).
//! * **Devices:** [`device`] (`cpu`, `cuda`, `cuda:N`; GPUs in a build
//!   with the `cuda` feature).
//! * **Building blocks:** [`nn`] (linear, norms, adaRMS, attention, the
//!   seeded initialiser), [`fused`] (the fused kernels), [`vit`] (a
//!   SigLIP-style tower), [`cnn`] (a keypoint CNN), [`gemma`] (RMSNorm,
//!   RoPE, GeGLU, grouped-query attention), [`gemma3`] (the Gemma3 text
//!   model), [`gguf`] (Gemma3 from GGUF files).
//! * **Inputs:** [`image`] (camera images → model inputs: resize with
//!   padding or stretched, `3 × S × S` floats in [-1, 1], tensors; used by
//!   the server, the CLI and the pipelines), [`tokenizer`] (the
//!   benchmark's word tokenizer with the advantage suffix), [`hf_tokenizer`]
//!   (a Hugging Face `tokenizer.json`).
//! * **Flow policies:** [`flow`] (the Euler/CFG sampler and its options,
//!   shared by both), [`mini_pi05`] (the benchmark tier's pi0.5-shaped
//!   policy), [`pi05`] (the real pi0.5: config, checkpoint loading,
//!   prompts, normalisation, fine-tuning).
//! * **Value nets:** [`value_head`] (the bin head, cross-entropy and
//!   targets, shared by both), [`value`] (the benchmark tier's),
//!   [`value_vlm`] (the paper's SigLIP + Gemma3 value net).
//! * **Detectors:** [`variance`] (action-chunk variance), [`vae`] (VAE
//!   likelihood).
//! * **Training:** [`train`] (AdamW, schedules, EMA, accumulation, freezing,
//!   atomic checkpoints that resume bitwise).

#![warn(missing_docs)]

pub mod cnn;
pub mod device;
pub mod flow;
pub mod fused;
pub mod gemma;
pub mod gemma3;
pub mod gguf;
pub mod hf_tokenizer;
pub mod image;
pub mod mini_pi05;
pub mod nn;
pub mod obs;
pub mod pi05;
pub mod tokenizer;
pub mod train;
pub mod traits;
pub mod vae;
pub mod value;
pub mod value_head;
pub mod value_vlm;
pub mod variance;
pub mod vit;
