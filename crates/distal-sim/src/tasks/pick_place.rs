//! Pick an object and place it in a bin. A missed grasp is visible; a slip
//! caused by the hidden mass and gripper friction is not, until it happens.

use rand_chacha::ChaCha8Rng;

use super::HiddenDraw;
use super::{Task, aligned, dist, go_to, noisy, one_arm, spot, symmetric_target, uniform};
use crate::perturb::Layout;
use crate::render::Prim;
use crate::world::{GRIP_CLOSED, ObjectSpec, ShapeDesc, World};

const HX: f32 = 0.026;
const HY: f32 = 0.016;
/// The bin: a square of this half side; the object must be released inside
/// its inner part.
const BIN: f32 = 0.06;
const BIN_INNER: f32 = 0.045;

#[derive(Clone, Copy, PartialEq, Debug)]
enum Phase {
    Reach,
    Close,
    Carry,
    Release,
}

pub struct PickPlace {
    obj: usize,
    bin: [f32; 2],
    mass: f32,
    grip_friction: f32,
    phase: Phase,
    wait: usize,
    /// Last commanded translation, for the expert's smooth acceleration.
    last: [f32; 2],
}

impl PickPlace {
    pub fn new(
        world: &mut World,
        rng: &mut ChaCha8Rng,
        layout: &Layout,
        hidden: &HiddenDraw,
    ) -> Self {
        let o = spot(rng, -0.05, 0.0, 0.15, layout.spread);
        let mut bin = spot(rng, 0.05, 0.1, 0.18, layout.spread);
        for _ in 0..100 {
            if dist(o, bin) > 0.2 {
                break;
            }
            bin = spot(rng, 0.05, 0.1, 0.18, layout.spread);
        }
        let mass = hidden.draw(rng, "object_mass", 0.1, 0.5);
        let grip_friction = hidden.draw(rng, "grip_friction", 0.35, 1.0);
        let obj = world.add_object(ObjectSpec {
            name: "object",
            shape: ShapeDesc::rect(HX, HY),
            color: [230, 120, 30],
            mass,
            table_friction: 0.4,
            grip_friction,
            graspable: true,
            lift_when_grasped: true,
            pose: [o[0], o[1], uniform(rng, -1.5, 1.5)],
        });
        Self {
            obj,
            bin,
            mass,
            grip_friction,
            phase: Phase::Reach,
            wait: 0,
            last: [0.0, 0.0],
        }
    }

    fn in_bin(&self, world: &World) -> bool {
        let p = world.object_pose(self.obj);
        (p[0] - self.bin[0]).abs() < BIN_INNER && (p[1] - self.bin[1]).abs() < BIN_INNER
    }
}

impl Task for PickPlace {
    fn instruction(&self) -> String {
        "pick up the orange object and place it in the bin".into()
    }

    fn paraphrases(&self) -> [String; 3] {
        [
            "pick the orange object and put it in the bin".into(),
            "into the bin, place the orange object you pick up".into(),
            "grab the tangerine item and drop it into the basket".into(),
        ]
    }

    fn success(&self, world: &World) -> bool {
        !world.objects[self.obj].lifted && world.held_by(0).is_none() && self.in_bin(world)
    }

    fn expert(&mut self, world: &World, rng: &mut ChaCha8Rng) -> [f32; 8] {
        let hand = world.effectors[0].pose;
        let o = world.object_pose(self.obj);
        let holding = world.held_by(0) == Some(self.obj);
        // Re-plan after a slip or a missed grasp.
        if matches!(self.phase, Phase::Carry) && !holding {
            self.phase = Phase::Reach;
        }
        let (m, grip) = match self.phase {
            Phase::Reach => {
                let target_angle = symmetric_target(hand[2], o[2]);
                let m = go_to(hand, [o[0], o[1]], Some(target_angle), 0.8);
                if dist([hand[0], hand[1]], [o[0], o[1]]) < 0.004 && aligned(hand, o[2], 0.08) {
                    self.phase = Phase::Close;
                    self.wait = 0;
                }
                (m, 0.0)
            }
            Phase::Close => {
                self.wait += 1;
                if self.wait >= 2 {
                    self.phase = if holding { Phase::Carry } else { Phase::Reach };
                }
                ([0.0, 0.0, 0.0], 1.0)
            }
            Phase::Carry => {
                // Gentle acceleration: at most 0.15 of the top speed per step.
                let m = go_to(hand, self.bin, None, 0.6);
                let ax = (m[0] - self.last[0]).clamp(-0.15, 0.15);
                let ay = (m[1] - self.last[1]).clamp(-0.15, 0.15);
                if dist([hand[0], hand[1]], self.bin) < 0.01 {
                    self.phase = Phase::Release;
                }
                ([self.last[0] + ax, self.last[1] + ay, 0.0], 1.0)
            }
            Phase::Release => ([0.0, 0.0, 0.0], 0.0),
        };
        self.last = [m[0], m[1]];
        let grip = if world.effectors[0].grip >= GRIP_CLOSED && self.phase == Phase::Carry {
            1.0
        } else {
            grip
        };
        // Less noise while carrying: the expert moves smoothly.
        let sigma = if self.phase == Phase::Carry {
            0.02
        } else {
            0.04
        };
        noisy(one_arm(0, m, grip, 0.0), rng, sigma)
    }

    fn goals(&self, out: &mut Vec<Prim>) {
        let [x, y] = self.bin;
        out.push(Prim::Poly {
            pts: vec![
                [x - BIN, y - BIN],
                [x + BIN, y - BIN],
                [x + BIN, y + BIN],
                [x - BIN, y + BIN],
            ],
            color: [120, 90, 60],
            alpha: 1.0,
        });
        let i = BIN - 0.008;
        out.push(Prim::Poly {
            pts: vec![
                [x - i, y - i],
                [x + i, y - i],
                [x + i, y + i],
                [x - i, y + i],
            ],
            color: [160, 130, 95],
            alpha: 1.0,
        });
    }

    fn hidden(&self) -> serde_json::Value {
        serde_json::json!({ "object_mass": self.mass, "grip_friction": self.grip_friction })
    }
}
