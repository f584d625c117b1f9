//! The benchmark's tasks: each builds its scene, checks success, draws its
//! goals, and has a scripted expert with noise.

mod cap_pull;
pub(crate) mod kind;
mod peg_insert;
mod pick_place;
mod push_block;
mod push_t;
mod sort_blocks;

use rand::{Rng, RngExt};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::perturb::{Layout, Variant};
use crate::render::Prim;
use crate::world::{
    MAX_STEP, MAX_TURN, ObjectSpec, ShapeDesc, TABLE_HALF, World, axis_angle_error,
};

pub use kind::{FailureVisibility, TaskKind};

/// One episode's task logic.
pub trait Task: Send {
    /// The instruction before any language perturbation.
    fn instruction(&self) -> String;
    /// Paraphrases of the instruction for language levels 1, 2, 3.
    fn paraphrases(&self) -> [String; 3];
    /// Every instruction an episode of this task can give, over all seeds
    /// and language levels: what a prompt length must hold. A task whose
    /// instruction depends on the seed overrides this.
    fn all_instructions(&self) -> Vec<String> {
        std::iter::once(self.instruction())
            .chain(self.paraphrases())
            .collect()
    }
    /// Whether the task is accomplished now.
    fn success(&self, world: &World) -> bool;
    /// The scripted expert's next action (noise included).
    fn expert(&mut self, world: &World, rng: &mut ChaCha8Rng) -> [f32; 8];
    /// Goal markings drawn on the table, below the objects.
    fn goals(&self, out: &mut Vec<Prim>);
    /// The hidden physical parameters of the episode (never given to policies).
    fn hidden(&self) -> serde_json::Value;
}

/// Draws a task's hidden physical parameters, or takes them from overrides
/// (for counterfactual experiments). The draw happens either way, so the
/// rest of the episode (layout, noise) is the same with or without overrides.
pub struct HiddenDraw<'a> {
    overrides: &'a serde_json::Map<String, serde_json::Value>,
}

impl HiddenDraw<'_> {
    pub(crate) fn draw(&self, rng: &mut ChaCha8Rng, key: &str, lo: f32, hi: f32) -> f32 {
        let drawn = uniform(rng, lo, hi);
        self.overrides
            .get(key)
            .and_then(serde_json::Value::as_f64)
            .map_or(drawn, |v| v as f32)
    }
}

/// Builds the world and task of one episode, with optional overrides of its
/// hidden parameters (keys as in [`Task::hidden`]).
pub fn build(
    v: &Variant,
    rng: &mut ChaCha8Rng,
    effectors: [[f32; 3]; 2],
    overrides: &serde_json::Map<String, serde_json::Value>,
) -> (World, Box<dyn Task>) {
    let mut world = World::new(effectors, v.task.pushes());
    let layout = Layout::of(v);
    let hidden = HiddenDraw { overrides };
    let task: Box<dyn Task> = match v.task {
        TaskKind::PushBlock => Box::new(push_block::PushBlock::new(
            &mut world, rng, &layout, &hidden,
        )),
        TaskKind::PushT => Box::new(push_t::PushT::new(&mut world, rng, &layout, &hidden)),
        TaskKind::PickPlace => Box::new(pick_place::PickPlace::new(
            &mut world, rng, &layout, &hidden,
        )),
        TaskKind::PegInsert => Box::new(peg_insert::PegInsert::new(
            &mut world, rng, &layout, &hidden,
        )),
        TaskKind::CapPull => Box::new(cap_pull::CapPull::new(&mut world, rng, &layout, &hidden)),
        TaskKind::SortBlocks => Box::new(sort_blocks::SortBlocks::new(
            &mut world, rng, &layout, &hidden,
        )),
    };
    add_distractors(&mut world, rng, layout.distractors);
    (world, task)
}

/// Every instruction an episode of `task` can give, over all seeds and
/// language levels ([`Task::all_instructions`]): what a policy's prompt
/// length must hold.
pub fn all_instructions(task: TaskKind) -> Vec<String> {
    use rand::SeedableRng;
    let v = Variant::clean(task);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let effectors = initial_effectors(&v, &mut rng);
    build(&v, &mut rng, effectors, &serde_json::Map::new())
        .1
        .all_instructions()
}

/// Distractor objects: inert coloured discs and boxes away from the task's
/// objects (they can still be bumped into).
fn add_distractors(world: &mut World, rng: &mut ChaCha8Rng, n: usize) {
    const COLORS: [[u8; 3]; 4] = [
        [230, 200, 40],
        [160, 60, 200],
        [40, 170, 170],
        [250, 130, 30],
    ];
    for k in 0..n {
        let mut pose = [0.0, 0.0, 0.0];
        for _ in 0..50 {
            pose = [
                rng.random_range(-0.33..0.33),
                rng.random_range(-0.33..0.33),
                rng.random_range(-3.1..3.1),
            ];
            let clear = (0..world.objects.len()).all(|i| {
                let p = world.object_pose(i);
                let r = world.objects[i].spec.shape.radius();
                ((p[0] - pose[0]).powi(2) + (p[1] - pose[1]).powi(2)).sqrt() > r + 0.07
            });
            if clear {
                break;
            }
        }
        let shape = if k % 2 == 0 {
            ShapeDesc::Disc(0.022)
        } else {
            ShapeDesc::rect(0.025, 0.015)
        };
        world.add_object(ObjectSpec {
            name: "distractor",
            shape,
            color: COLORS[k % COLORS.len()],
            mass: 0.2,
            table_friction: 0.5,
            grip_friction: 0.8,
            graspable: false,
            lift_when_grasped: false,
            pose,
        });
    }
}

/// A point drawn uniformly in the centred square of half side `half·spread`,
/// kept on the table.
pub(crate) fn spot(rng: &mut ChaCha8Rng, cx: f32, cy: f32, half: f32, spread: f32) -> [f32; 2] {
    let h = half * spread;
    let lim = TABLE_HALF - 0.06;
    [
        (cx + rng.random_range(-h..=h)).clamp(-lim, lim),
        (cy + rng.random_range(-h..=h)).clamp(-lim, lim),
    ]
}

/// Distance between two points.
pub(crate) fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A normalised `[dx, dy, dθ]` that moves an effector at `pose` towards
/// `target` (position, and angle if given) at up to `speed` (fraction of the
/// maximum), slowing down over the last `MAX_STEP`.
pub(crate) fn go_to(pose: [f32; 3], target: [f32; 2], angle: Option<f32>, speed: f32) -> [f32; 3] {
    let dx = target[0] - pose[0];
    let dy = target[1] - pose[1];
    let d = (dx * dx + dy * dy).sqrt();
    let step = (d / MAX_STEP).min(speed);
    let (ux, uy) = if d > 1e-9 {
        (dx / d, dy / d)
    } else {
        (0.0, 0.0)
    };
    let dth = angle.map_or(0.0, |a| {
        let e = wrap(a - pose[2]);
        (e / MAX_TURN).clamp(-1.0, 1.0)
    });
    [ux * step, uy * step, dth]
}

/// The nearest orientation to `current` that is equivalent to `target`
/// under a 180° symmetry.
pub(crate) fn symmetric_target(current: f32, target: f32) -> f32 {
    let a = wrap(target - current);
    if a.abs() > std::f32::consts::FRAC_PI_2 {
        wrap(target + std::f32::consts::PI)
    } else {
        target
    }
}

/// Wraps an angle to (-π, π].
pub(crate) fn wrap(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut x = (a + std::f32::consts::PI) % t;
    if x < 0.0 {
        x += t;
    }
    x - std::f32::consts::PI
}

/// Whether the hand at `pose` is aligned (within `tol`) with an object axis.
pub(crate) fn aligned(pose: [f32; 3], object_angle: f32, tol: f32) -> bool {
    axis_angle_error(pose[2], object_angle) < tol
}

/// Adds the experts' motor noise (σ per translation component, normalised).
pub(crate) fn noisy(mut a: [f32; 8], rng: &mut ChaCha8Rng, sigma: f32) -> [f32; 8] {
    let n = Normal::new(0.0f32, sigma).expect("σ > 0");
    for e in 0..2 {
        a[4 * e] += n.sample(rng);
        a[4 * e + 1] += n.sample(rng);
    }
    a
}

/// Packs one arm's `[dx, dy, dθ]` and grip into an 8-d action (other arm still).
pub(crate) fn one_arm(arm: usize, m: [f32; 3], grip: f32, other_grip: f32) -> [f32; 8] {
    let mut a = [0f32; 8];
    a[4 * arm..4 * arm + 3].copy_from_slice(&m);
    a[4 * arm + 3] = grip;
    a[4 * (1 - arm) + 3] = other_grip;
    a
}

/// A smooth push controller shared by the pushing tasks: pushes object `obj`
/// (of radius `r`) with effector `arm` towards `goal`. Returns the action and
/// whether the object is within `tol` of the goal.
pub(crate) struct Pusher {
    /// Side of the detour around the object (±1), chosen once per approach.
    detour: f32,
}

impl Pusher {
    pub(crate) fn new() -> Self {
        Self { detour: 0.0 }
    }

    pub(crate) fn act(
        &mut self,
        world: &World,
        arm: usize,
        obj: usize,
        goal: [f32; 2],
        r: f32,
        speed: f32,
    ) -> [f32; 3] {
        let hand = world.effectors[arm].pose;
        let h = [hand[0], hand[1]];
        let o = world.object_pose(obj);
        let c = [o[0], o[1]];
        let to_goal = [goal[0] - c[0], goal[1] - c[1]];
        let dg = (to_goal[0].powi(2) + to_goal[1].powi(2)).sqrt().max(1e-6);
        let u = [to_goal[0] / dg, to_goal[1] / dg];
        let standoff = r + crate::world::HAND_RADIUS + 0.004;
        let behind = [c[0] - u[0] * standoff, c[1] - u[1] * standoff];
        // Where the hand is relative to the push line.
        let rel = [h[0] - c[0], h[1] - c[1]];
        let along = rel[0] * u[0] + rel[1] * u[1];
        let lateral = -rel[0] * u[1] + rel[1] * u[0];
        let pushing =
            along < -(standoff - 0.012) && lateral.abs() < 0.012 && dist(h, behind) < 0.03;
        if pushing {
            self.detour = 0.0;
            // Push along u, steering the hand back onto the line through the
            // object's centre, slowing down near the goal.
            let v = (dg / 0.08).clamp(0.15, 1.0) * speed;
            let steer = -lateral / 0.02;
            let dir = [u[0] - u[1] * steer, u[1] + u[0] * steer];
            let n = (dir[0].powi(2) + dir[1].powi(2)).sqrt().max(1e-6);
            return [dir[0] / n * v, dir[1] / n * v, 0.0];
        }
        // Approach: go behind the object, around it if the hand is on the
        // wrong side.
        let clear = r + crate::world::HAND_RADIUS + 0.03;
        if along > -(standoff - 0.005) && dist(h, c) < clear + 0.05 {
            if self.detour == 0.0 {
                self.detour = if lateral >= 0.0 { 1.0 } else { -1.0 };
            }
            let side = [
                c[0] - u[1] * self.detour * clear,
                c[1] + u[0] * self.detour * clear,
            ];
            let back = [side[0] - u[0] * clear, side[1] - u[1] * clear];
            let wp = if along > 0.0 && dist(h, side) > 0.02 {
                side
            } else {
                back
            };
            return go_to(hand, wp, None, speed);
        }
        go_to(hand, behind, None, speed)
    }
}

/// The default effector start poses, with `rng` jitter and the robot-init
/// perturbation's extra offset.
pub fn initial_effectors(v: &Variant, rng: &mut ChaCha8Rng) -> [[f32; 3]; 2] {
    let (extra, extra_angle) = crate::perturb::robot_init_offset(v);
    let mut out = [[-0.22, -0.3, 0.0], [0.3, -0.3, 0.0]];
    if v.task.arms() == 1 {
        // The unused arm waits in a corner.
        out[1] = [0.33, -0.33, 0.0];
    }
    for (e, p) in out.iter_mut().enumerate() {
        if e == 1 && v.task.arms() == 1 {
            continue;
        }
        let j = 0.03 + extra;
        p[0] += rng.random_range(-j..=j);
        p[1] += rng.random_range(-j..=j);
        p[2] += rng.random_range(-(0.1 + extra_angle)..=(0.1 + extra_angle));
        let lim = TABLE_HALF - 0.03;
        p[0] = p[0].clamp(-lim, lim);
        p[1] = p[1].clamp(-lim, lim);
    }
    out
}

/// A uniform draw in `[lo, hi]`.
pub(crate) fn uniform<R: Rng>(rng: &mut R, lo: f32, hi: f32) -> f32 {
    rng.random_range(lo..=hi)
}
