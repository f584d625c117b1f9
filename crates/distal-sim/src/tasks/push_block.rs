//! Push a block into a goal circle. Failures are visible: the block misses
//! the circle, or overshoots it.

use rand_chacha::ChaCha8Rng;

use super::HiddenDraw;
use super::{Pusher, Task, dist, noisy, one_arm, spot, uniform};
use crate::perturb::Layout;
use crate::render::Prim;
use crate::world::{ObjectSpec, ShapeDesc, World};

const HALF: f32 = 0.03;
/// Goal circle radius; success needs the block's centre within `TOL` of its
/// centre, settled.
const GOAL_R: f32 = 0.05;
const TOL: f32 = 0.03;

pub struct PushBlock {
    block: usize,
    goal: [f32; 2],
    pusher: Pusher,
    friction: f32,
}

impl PushBlock {
    pub fn new(
        world: &mut World,
        rng: &mut ChaCha8Rng,
        layout: &Layout,
        hidden: &HiddenDraw,
    ) -> Self {
        let b = spot(rng, 0.0, 0.0, 0.15, layout.spread);
        let mut goal = spot(rng, 0.0, 0.05, 0.2, layout.spread);
        for _ in 0..100 {
            if dist(b, goal) > 0.15 {
                break;
            }
            goal = spot(rng, 0.0, 0.05, 0.2, layout.spread);
        }
        let friction = hidden.draw(rng, "block_table_friction", 0.3, 0.5);
        let block = world.add_object(ObjectSpec {
            name: "block",
            shape: ShapeDesc::rect(HALF, HALF),
            color: [200, 40, 40],
            mass: 0.3,
            table_friction: friction,
            grip_friction: 0.8,
            graspable: false,
            lift_when_grasped: false,
            pose: [b[0], b[1], uniform(rng, -0.5, 0.5)],
        });
        Self {
            block,
            goal,
            pusher: Pusher::new(),
            friction,
        }
    }
}

impl Task for PushBlock {
    fn instruction(&self) -> String {
        "push the red block into the green circle".into()
    }

    fn paraphrases(&self) -> [String; 3] {
        [
            "move the red block into the green circle".into(),
            "into the green circle, push the red block".into(),
            "shove the crimson cube onto the emerald disk".into(),
        ]
    }

    fn success(&self, world: &World) -> bool {
        let p = world.object_pose(self.block);
        dist([p[0], p[1]], self.goal) < TOL && world.object_speed(self.block) < 0.05
    }

    fn expert(&mut self, world: &World, rng: &mut ChaCha8Rng) -> [f32; 8] {
        let m = self
            .pusher
            .act(world, 0, self.block, self.goal, HALF * 1.2, 0.8);
        noisy(one_arm(0, m, 0.0, 0.0), rng, 0.05)
    }

    fn goals(&self, out: &mut Vec<Prim>) {
        out.push(Prim::Disc {
            c: self.goal,
            r: GOAL_R,
            color: [60, 170, 80],
            alpha: 0.8,
        });
    }

    fn hidden(&self) -> serde_json::Value {
        serde_json::json!({ "block_table_friction": self.friction })
    }
}
