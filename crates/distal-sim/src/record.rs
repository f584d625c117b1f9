//! Recording episodes as LeRobot v3.0 datasets (through `distal-data`).
//!
//! Each frame `t` holds the observation before action `t` and the action
//! itself; `next.done` and `next.success` describe the state after it (so
//! the last frame of a successful episode has `next.success = true`).
//!
//! | feature | dtype | shape |
//! |---|---|---|
//! | `observation.images.scene` | image | (H, W, 3) |
//! | `observation.images.wrist_left` | image | (h, w, 3) |
//! | `observation.images.wrist_right` | image | (h, w, 3) |
//! | `observation.state` | float32 | (8,) |
//! | `action` | float32 | (8,) |
//! | `next.done`, `next.success` | bool | (1,) |
//!
//! The LeRobot task of a frame is the instruction the policy saw. distal's
//! episode sidecar (`meta/distal_episodes.jsonl`) records, per episode:
//! `success`, `variant`, `task_kind`, `visibility`, `seed`, `steps`,
//! `instruction`, `canonical_instruction` and the `hidden` physical
//! parameters — kept for analysis, never given to policies.

use distal_data::{DatasetWriter, FeatureSpec, Frame, RgbImage};
use serde::{Deserialize, Serialize};

use crate::env::{ACTION_DIM, Env, EnvConfig, Observation, STATE_DIM, StepInfo};
use crate::render::Image;
use crate::tasks::FailureVisibility;

/// Control rate of recorded datasets.
pub const FPS: u32 = 10;

/// Names of the state and action dimensions.
pub const STATE_NAMES: [&str; STATE_DIM] = [
    "left_x",
    "left_y",
    "left_theta",
    "left_grip",
    "right_x",
    "right_y",
    "right_theta",
    "right_grip",
];
/// Names of the action dimensions.
pub const ACTION_NAMES: [&str; ACTION_DIM] = [
    "left_dx",
    "left_dy",
    "left_dtheta",
    "left_grip",
    "right_dx",
    "right_dy",
    "right_dtheta",
    "right_grip",
];

/// The scene camera's feature name.
pub const SCENE_KEY: &str = "observation.images.scene";
/// The wrist cameras' feature names.
pub const WRIST_KEYS: [&str; 2] = [
    "observation.images.wrist_left",
    "observation.images.wrist_right",
];

/// The features of a recorded dataset for these camera settings (all three
/// cameras are recorded).
pub fn features(cfg: &EnvConfig) -> Vec<FeatureSpec> {
    let (s, w) = (cfg.image_size as usize, cfg.wrist_size as usize);
    vec![
        FeatureSpec::image(SCENE_KEY, s, s),
        FeatureSpec::image(WRIST_KEYS[0], w, w),
        FeatureSpec::image(WRIST_KEYS[1], w, w),
        FeatureSpec::float32("observation.state", STATE_DIM).with_names(&STATE_NAMES),
        FeatureSpec::float32("action", ACTION_DIM).with_names(&ACTION_NAMES),
        FeatureSpec::bool("next.done", 1),
        FeatureSpec::bool("next.success", 1),
    ]
}

/// The camera settings that recording needs: all three cameras.
pub fn recording_config(image_size: u32, wrist_size: u32) -> EnvConfig {
    EnvConfig {
        image_size,
        wrist_size,
        wrist_cameras: 2,
    }
}

/// What happened in one recorded episode (also its sidecar entry).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Whether the task was accomplished.
    pub success: bool,
    /// The variant, e.g. `push_block/camera/2`.
    pub variant: String,
    /// The task name.
    pub task_kind: String,
    /// Whether the task's failures are visible.
    pub visibility: FailureVisibility,
    /// The episode seed.
    pub seed: u64,
    /// Steps taken (= frames recorded).
    pub steps: usize,
    /// The instruction the policy saw.
    pub instruction: String,
    /// The instruction before any paraphrase.
    pub canonical_instruction: String,
    /// The hidden physical parameters.
    pub hidden: serde_json::Value,
}

fn rgb(img: Image) -> distal_data::Result<RgbImage> {
    RgbImage::new(img.width, img.height, img.rgb)
}

/// One recorded frame: the observation before `action`, the action, and the
/// outcome of the step.
pub fn frame(
    obs: Observation,
    action: &[f32; ACTION_DIM],
    info: &StepInfo,
) -> distal_data::Result<Frame> {
    let mut wrists = obs.wrists.into_iter();
    let (Some(wl), Some(wr)) = (wrists.next(), wrists.next()) else {
        return Err(distal_data::Error::Usage(
            "recording needs both wrist cameras (EnvConfig::wrist_cameras = 2)".into(),
        ));
    };
    Ok(Frame::new()
        .with(SCENE_KEY, rgb(obs.scene)?)
        .with(WRIST_KEYS[0], rgb(wl)?)
        .with(WRIST_KEYS[1], rgb(wr)?)
        .with("observation.state", obs.state.to_vec())
        .with("action", action.to_vec())
        .with("next.done", info.done)
        .with("next.success", info.success))
}

/// The sidecar entry of a finished episode.
pub fn summary(env: &Env) -> EpisodeSummary {
    EpisodeSummary {
        success: env.success(),
        variant: env.variant().to_string(),
        task_kind: env.variant().task.name().to_string(),
        visibility: env.variant().task.visibility(),
        seed: env.seed(),
        steps: env.steps(),
        instruction: env.instruction().to_string(),
        canonical_instruction: env.canonical_instruction(),
        hidden: env.hidden(),
    }
}

/// Runs `env` to the end with `policy` choosing each action from the current
/// observation, recording every frame into `writer` as one episode. With
/// `keep = |summary| false` the episode is discarded instead (e.g. to keep
/// only successful demonstrations). Returns the summary and whether it was
/// saved.
pub fn record_episode(
    writer: &mut DatasetWriter,
    env: &mut Env,
    mut policy: impl FnMut(&Observation, &mut Env) -> [f32; ACTION_DIM],
    keep: impl Fn(&EpisodeSummary) -> bool,
) -> distal_data::Result<(EpisodeSummary, bool)> {
    if env.config().wrist_cameras != 2 {
        return Err(distal_data::Error::Usage(format!(
            "recording needs both wrist cameras (EnvConfig::wrist_cameras = 2), got {}",
            env.config().wrist_cameras
        )));
    }
    while !env.done() {
        let obs = env.observe();
        let action = policy(&obs, env);
        let info = env.step(&action);
        writer.add_frame(frame(obs, &action, &info)?)?;
    }
    let summary = summary(env);
    if keep(&summary) {
        let extra = serde_json::to_value(&summary).expect("summary serialises");
        writer.save_episode_with_extra(env.instruction(), extra)?;
        Ok((summary, true))
    } else {
        writer.clear_episode();
        Ok((summary, false))
    }
}
