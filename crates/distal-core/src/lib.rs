//! # distal-core
//!
//! The numerical core of distal, the Rust toolkit for DistAL
//! (Distance-based Advantage Learning). It is pure math: no models, no
//! datasets, no CLI. Every per-frame array is laid out episode after episode
//! (see [`episodes::EpisodeLayout`]).
//!
//! | module | the paper's step |
//! |---|---|
//! | [`knn`] | step 1: mean-of-k L2 distance to the training embeddings (eq. 1) |
//! | [`reward`] | step 2: distance → dense reward in [-1, 0] with the terminal failure penalty; RECAP's binary reward |
//! | [`returns`] | undiscounted returns, normalised per task, clipped to [-1, 0] |
//! | [`bins`] | step 3: 201 return bins, one-hot / two-hot / HL-Gauss targets, expected value |
//! | [`advantage`] | step 4: Monte-Carlo and N-step advantages, per-task 70th-percentile threshold, labels |
//! | [`auroc`] | failure prediction: sklearn-exact AUROC, per trajectory and per timestep, bootstrap CI |
//! | [`compare`] | the experiment's statistics: two-way (seeds × episodes) bootstrap of success, paired differences, minimum detectable differences, normal and Student-t quantiles |
//! | [`mahalanobis`] | the Mahalanobis detector: per-task means, tied Ledoit-Wolf covariance |

#![warn(missing_docs)]

pub mod advantage;
pub mod atomic;
pub mod auroc;
pub mod bins;
pub mod compare;
pub mod episodes;
pub mod error;
pub mod knn;
pub mod mahalanobis;
pub mod returns;
pub mod reward;
pub mod stats;

pub use episodes::EpisodeLayout;
pub use error::{Error, Result};
