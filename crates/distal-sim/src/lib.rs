//! # distal-sim
//!
//! The embedded tabletop benchmark of distal: a LIBERO-plus-like suite of
//! 2D manipulation tasks on rapier2d, rendered with tiny-skia, that runs on
//! two CPU cores. Failures arise for reasons the camera can see on some
//! tasks (misses, overshoots, misalignments) and for reasons it cannot see on
//! others (hidden mass and friction), the paper's ethernet-versus-pen-lid
//! contrast.
//!
//! ```
//! use distal_sim::{Env, EnvConfig, Variant};
//! let v: Variant = "push_block/camera/2".parse().unwrap();
//! let mut env = Env::new(v, 7, EnvConfig::default());
//! while !env.done() {
//!     let a = env.expert_action();
//!     env.step(&a);
//! }
//! let obs = env.observe();
//! assert_eq!((obs.scene.width, obs.wrists.len()), (64, 2));
//! ```

#![warn(missing_docs)]

pub mod env;
pub mod perturb;
pub mod record;
pub mod render;
pub mod tasks;
pub mod world;

pub use env::{
    ACTION_DIM, Env, EnvConfig, LAYOUT_DIM, LAYOUT_POINTS, Observation, STATE_DIM, StepInfo,
};
pub use perturb::{PerturbKind, Variant};
pub use render::Image;
pub use tasks::{FailureVisibility, TaskKind};
