//! Sort a red and a blue block into the left and right zones, as the
//! instruction says ("red left, blue right" or the swap). Failures are
//! visible: a block in the wrong zone, or short of it.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use super::HiddenDraw;
use super::{Pusher, Task, noisy, one_arm, spot, uniform};
use crate::perturb::Layout;
use crate::render::Prim;
use crate::world::{ObjectSpec, ShapeDesc, World};

const HALF: f32 = 0.025;
/// Zones: x ∈ ±[ZONE_X0, ZONE_X1], |y| ≤ ZONE_Y.
const ZONE_X0: f32 = 0.18;
const ZONE_X1: f32 = 0.38;
const ZONE_Y: f32 = 0.2;

pub struct SortBlocks {
    red: usize,
    blue: usize,
    /// Whether red goes left.
    red_left: bool,
    pusher: Pusher,
    /// Which block the expert is pushing (0 red, 1 blue).
    phase: usize,
}

fn in_zone(p: [f32; 3], left: bool) -> bool {
    let x = if left { -p[0] } else { p[0] };
    (ZONE_X0 + HALF * 0.5..=ZONE_X1).contains(&x) && p[1].abs() <= ZONE_Y
}

impl SortBlocks {
    pub fn new(
        world: &mut World,
        rng: &mut ChaCha8Rng,
        layout: &Layout,
        _hidden: &HiddenDraw,
    ) -> Self {
        let red_left = rng.random_bool(0.5);
        let red_top = rng.random_bool(0.5);
        let place = |top: bool, rng: &mut ChaCha8Rng| {
            let cy = if top { 0.13 } else { -0.13 };
            let p = spot(rng, 0.0, cy, 0.06, layout.spread);
            [p[0], p[1], uniform(rng, -0.4, 0.4)]
        };
        let pr = place(red_top, rng);
        let pb = place(!red_top, rng);
        let spec = |name, color, pose| ObjectSpec {
            name,
            shape: ShapeDesc::rect(HALF, HALF),
            color,
            mass: 0.25,
            table_friction: 0.4,
            grip_friction: 0.8,
            graspable: false,
            lift_when_grasped: false,
            pose,
        };
        let red = world.add_object(spec("red block", [200, 40, 40], pr));
        let blue = world.add_object(spec("blue block", [40, 70, 210], pb));
        Self {
            red,
            blue,
            red_left,
            pusher: Pusher::new(),
            phase: 0,
        }
    }

    fn target(&self, left: bool, y: f32) -> [f32; 2] {
        let x = 0.5 * (ZONE_X0 + ZONE_X1);
        [if left { -x } else { x }, y.clamp(-0.12, 0.12)]
    }
}

/// The instruction and its three paraphrases, for "red goes left" or not.
fn texts(red_left: bool) -> (String, [String; 3]) {
    let (r, b) = if red_left {
        ("left", "right")
    } else {
        ("right", "left")
    };
    (
        format!("put the red block on the {r} and the blue block on the {b}"),
        [
            format!("move the red block to the {r} and the blue block to the {b}"),
            format!("the blue block goes on the {b} and the red block on the {r}"),
            format!("slide the scarlet cube {r}ward and the navy cube {b}ward"),
        ],
    )
}

impl Task for SortBlocks {
    fn instruction(&self) -> String {
        texts(self.red_left).0
    }

    fn paraphrases(&self) -> [String; 3] {
        texts(self.red_left).1
    }

    fn all_instructions(&self) -> Vec<String> {
        [true, false]
            .into_iter()
            .flat_map(|red_left| {
                let (i, p) = texts(red_left);
                std::iter::once(i).chain(p)
            })
            .collect()
    }

    fn success(&self, world: &World) -> bool {
        in_zone(world.object_pose(self.red), self.red_left)
            && in_zone(world.object_pose(self.blue), !self.red_left)
    }

    fn expert(&mut self, world: &World, rng: &mut ChaCha8Rng) -> [f32; 8] {
        let red_done = in_zone(world.object_pose(self.red), self.red_left);
        let blue_done = in_zone(world.object_pose(self.blue), !self.red_left);
        if self.phase == 0 && red_done {
            self.phase = 1;
            self.pusher = Pusher::new();
        }
        if self.phase == 1 && blue_done && !red_done {
            self.phase = 0;
            self.pusher = Pusher::new();
        }
        let (obj, left) = if self.phase == 0 {
            (self.red, self.red_left)
        } else {
            (self.blue, !self.red_left)
        };
        let p = world.object_pose(obj);
        let goal = self.target(left, p[1]);
        let m = self.pusher.act(world, 0, obj, goal, HALF * 1.2, 0.8);
        noisy(one_arm(0, m, 0.0, 0.0), rng, 0.05)
    }

    fn goals(&self, out: &mut Vec<Prim>) {
        for (sign, color) in [(-1.0f32, [235, 235, 235]), (1.0, [235, 235, 235])] {
            let (x0, x1) = (sign * ZONE_X0, sign * ZONE_X1);
            out.push(Prim::Outline {
                pts: vec![[x0, -ZONE_Y], [x1, -ZONE_Y], [x1, ZONE_Y], [x0, ZONE_Y]],
                width: 0.006,
                color,
            });
        }
    }

    fn hidden(&self) -> serde_json::Value {
        serde_json::json!({})
    }
}
