//! One episode of a variant: step it with actions, observe it as a policy
//! would, or let the scripted expert act.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::perturb::{self, Variant};
use crate::render::{self, Camera, Image, Look, Prim, Renderer};
use crate::tasks::{self, Task};
use crate::world::{TABLE_HALF, World, WorldEvent};

/// Action dimension: `[dx, dy, dθ, grip]` for the left, then the right effector.
pub const ACTION_DIM: usize = 8;
/// State dimension: `[x, y, θ, grip]` per effector, positions divided by the
/// table half side, angles by π.
pub const STATE_DIM: usize = 8;

/// Objects described by [`Env::scene_layout`].
pub const LAYOUT_OBJECTS: usize = 3;
/// Goal markings described by [`Env::scene_layout`].
pub const LAYOUT_GOALS: usize = 2;
/// Position pairs at the start of [`Env::scene_layout`].
pub const LAYOUT_POINTS: usize = LAYOUT_OBJECTS + LAYOUT_GOALS;
/// Length of [`Env::scene_layout`].
pub const LAYOUT_DIM: usize = 2 * LAYOUT_POINTS + 2 * LAYOUT_OBJECTS;

/// Rendering settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EnvConfig {
    /// Side of the scene camera image, pixels.
    pub image_size: u32,
    /// Side of the wrist camera images, pixels.
    pub wrist_size: u32,
    /// Wrist cameras to render: 0, 1 (left) or 2 (left and right).
    pub wrist_cameras: usize,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            wrist_size: 64,
            wrist_cameras: 2,
        }
    }
}

/// What a policy sees.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The top-down scene camera.
    pub scene: Image,
    /// The wrist cameras (left first), as configured.
    pub wrists: Vec<Image>,
    /// Proprioception (see [`STATE_DIM`]).
    pub state: [f32; STATE_DIM],
    /// The (possibly paraphrased) instruction.
    pub instruction: String,
}

/// The outcome of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepInfo {
    /// The task is accomplished.
    pub success: bool,
    /// The episode is over (success, or the step limit).
    pub done: bool,
    /// Grasps, slips, releases and breaks during the step.
    pub events: Vec<WorldEvent>,
}

/// One episode.
pub struct Env {
    variant: Variant,
    seed: u64,
    world: World,
    task: Box<dyn Task>,
    instruction: String,
    camera: Camera,
    look: Look,
    cfg: EnvConfig,
    scene_r: Renderer,
    wrist_r: Renderer,
    noise_rng: ChaCha8Rng,
    expert_rng: ChaCha8Rng,
    steps: usize,
    success: bool,
    prims: Vec<Prim>,
}

impl Env {
    /// A new episode of `variant`; the same `(variant, seed)` gives the
    /// bitwise-same episode.
    pub fn new(variant: Variant, seed: u64, cfg: EnvConfig) -> Self {
        Self::build(variant, seed, cfg, &serde_json::Map::new())
    }

    /// The same episode as [`new`](Self::new) with some hidden physical
    /// parameters replaced (e.g. `{"cap_friction_force": 9.0}`): everything
    /// else (layout, noise, cameras) is unchanged. Fails on a key that is not
    /// a hidden parameter of the task, or a value that is not a number.
    pub fn with_hidden(
        variant: Variant,
        seed: u64,
        cfg: EnvConfig,
        overrides: &serde_json::Map<String, serde_json::Value>,
    ) -> Result<Self, String> {
        let env = Self::build(variant, seed, cfg, overrides);
        let known = env.hidden();
        for (k, v) in overrides {
            if known.get(k).is_none() {
                let names: Vec<&String> = known
                    .as_object()
                    .map(|m| m.keys().collect())
                    .unwrap_or_default();
                return Err(format!(
                    "`{k}` is not a hidden parameter of {} (it has {names:?})",
                    variant.task
                ));
            }
            if !v.is_number() {
                return Err(format!("hidden parameter `{k}` must be a number, not {v}"));
            }
        }
        Ok(env)
    }

    fn build(
        variant: Variant,
        seed: u64,
        cfg: EnvConfig,
        overrides: &serde_json::Map<String, serde_json::Value>,
    ) -> Self {
        // Independent streams: the scene, the camera/look, the pixel noise and
        // the expert's noise each have their own seed.
        let mut root = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_d157_a1b2_c3d4);
        let mut scene_rng = ChaCha8Rng::seed_from_u64(root.random());
        let mut look_rng = ChaCha8Rng::seed_from_u64(root.random());
        let noise_rng = ChaCha8Rng::seed_from_u64(root.random());
        let expert_rng = ChaCha8Rng::seed_from_u64(root.random());
        let effectors = tasks::initial_effectors(&variant, &mut scene_rng);
        let (world, task) = tasks::build(&variant, &mut scene_rng, effectors, overrides);
        let camera = perturb::scene_camera(&variant, &mut look_rng);
        let look = perturb::look(&variant, &mut look_rng);
        let paraphrases = task.paraphrases();
        let refs = [
            paraphrases[0].as_str(),
            paraphrases[1].as_str(),
            paraphrases[2].as_str(),
        ];
        let instruction = perturb::paraphrase(&task.instruction(), &refs, &variant);
        let success = task.success(&world);
        Self {
            variant,
            seed,
            world,
            task,
            instruction,
            camera,
            look,
            cfg,
            scene_r: Renderer::new(cfg.image_size),
            wrist_r: Renderer::new(cfg.wrist_size),
            noise_rng,
            expert_rng,
            steps: 0,
            success,
            prims: Vec::new(),
        }
    }

    /// The variant.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// The rendering settings.
    pub fn config(&self) -> EnvConfig {
        self.cfg
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The instruction the policy is given.
    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    /// The task's instruction before any paraphrase.
    pub fn canonical_instruction(&self) -> String {
        self.task.instruction()
    }

    /// Steps taken so far.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The step limit.
    pub fn max_steps(&self) -> usize {
        self.variant.task.max_steps()
    }

    /// Whether the task has been accomplished.
    pub fn success(&self) -> bool {
        self.success
    }

    /// Whether the episode is over.
    pub fn done(&self) -> bool {
        self.success || self.steps >= self.max_steps()
    }

    /// The hidden physical parameters (for analysis; never for policies).
    pub fn hidden(&self) -> serde_json::Value {
        self.task.hidden()
    }

    /// The physical world (read-only).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Proprioception.
    pub fn state(&self) -> [f32; STATE_DIM] {
        let mut s = [0f32; STATE_DIM];
        for (e, eff) in self.world.effectors.iter().enumerate() {
            s[4 * e] = eff.pose[0] / TABLE_HALF;
            s[4 * e + 1] = eff.pose[1] / TABLE_HALF;
            s[4 * e + 2] = eff.pose[2] / std::f32::consts::PI;
            s[4 * e + 3] = eff.grip;
        }
        s
    }

    fn collect_prims(&mut self) {
        self.prims.clear();
        self.task.goals(&mut self.prims);
        for i in 0..self.world.objects.len() {
            if !self.world.objects[i].lifted {
                render::object_prims(&self.world, i, &mut self.prims);
            }
        }
        render::effector_prims(&self.world, &mut self.prims);
        // Lifted objects are above the table, drawn over the hands.
        for i in 0..self.world.objects.len() {
            if self.world.objects[i].lifted {
                render::object_prims(&self.world, i, &mut self.prims);
            }
        }
    }

    /// Renders the cameras and reads the state.
    pub fn observe(&mut self) -> Observation {
        self.collect_prims();
        let scene = self
            .scene_r
            .render(&self.prims, &self.camera, &self.look, &mut self.noise_rng);
        let mut wrists = Vec::with_capacity(self.cfg.wrist_cameras);
        for e in 0..self.cfg.wrist_cameras.min(2) {
            let p = self.world.effectors[e].pose;
            let cam = Camera::wrist([p[0], p[1]]);
            wrists.push(
                self.wrist_r
                    .render(&self.prims, &cam, &self.look, &mut self.noise_rng),
            );
        }
        Observation {
            scene,
            wrists,
            state: self.state(),
            instruction: self.instruction.clone(),
        }
    }

    /// Applies one action (see [`ACTION_DIM`]). Stepping a finished episode
    /// does nothing but report it finished.
    pub fn step(&mut self, action: &[f32; ACTION_DIM]) -> StepInfo {
        if self.done() {
            return StepInfo {
                success: self.success,
                done: true,
                events: Vec::new(),
            };
        }
        self.world.step(action);
        self.steps += 1;
        self.success = self.task.success(&self.world);
        StepInfo {
            success: self.success,
            done: self.done(),
            events: self.world.events.clone(),
        }
    }

    /// Ground truth of what the scene shows, for supervised perception
    /// pretraining (never part of an observation): the `x, y` (over the
    /// table half side) of the first [`LAYOUT_OBJECTS`] objects, then of the
    /// centres of the first [`LAYOUT_GOALS`] goal markings, then `cos θ,
    /// sin θ` of the objects; absent entries are 0. Length [`LAYOUT_DIM`];
    /// the first [`LAYOUT_POINTS`] pairs are positions.
    pub fn scene_layout(&self) -> [f32; LAYOUT_DIM] {
        let mut out = [0f32; LAYOUT_DIM];
        for (i, _) in self.world.objects.iter().enumerate().take(LAYOUT_OBJECTS) {
            let p = self.world.object_pose(i);
            out[2 * i] = p[0] / TABLE_HALF;
            out[2 * i + 1] = p[1] / TABLE_HALF;
            let a = 2 * LAYOUT_POINTS + 2 * i;
            out[a] = p[2].cos();
            out[a + 1] = p[2].sin();
        }
        let mut prims = Vec::new();
        self.task.goals(&mut prims);
        let centres = prims.iter().filter_map(|p| match p {
            Prim::Disc { c, .. } | Prim::Ring { c, .. } => Some(*c),
            Prim::Poly { pts, .. } | Prim::Outline { pts, .. } if !pts.is_empty() => {
                let n = pts.len() as f32;
                Some([
                    pts.iter().map(|q| q[0]).sum::<f32>() / n,
                    pts.iter().map(|q| q[1]).sum::<f32>() / n,
                ])
            }
            _ => None,
        });
        for (j, c) in centres.take(LAYOUT_GOALS).enumerate() {
            let k = 2 * LAYOUT_OBJECTS + 2 * j;
            out[k] = c[0] / TABLE_HALF;
            out[k + 1] = c[1] / TABLE_HALF;
        }
        out
    }

    /// The scripted expert's action for the current state.
    pub fn expert_action(&mut self) -> [f32; ACTION_DIM] {
        self.task.expert(&self.world, &mut self.expert_rng)
    }
}
