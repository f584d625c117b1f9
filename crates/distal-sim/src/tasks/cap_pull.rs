//! Pull the cap off a pen while the other arm holds the pen's body (the
//! paper's pen-lid analogue). Whether the cap comes off depends on a hidden
//! friction threshold and on how well each grip holds, so success and failure
//! look alike until the moment of the pull.

use rand_chacha::ChaCha8Rng;

use super::HiddenDraw;
use super::{Task, aligned, dist, go_to, noisy, spot, symmetric_target, uniform};
use crate::perturb::Layout;
use crate::render::Prim;
use crate::world::{ObjectSpec, ShapeDesc, World};

const BODY_HX: f32 = 0.06;
const BODY_HY: f32 = 0.01;
const CAP_HX: f32 = 0.022;
const CAP_HY: f32 = 0.012;
/// Success: the cap this far from where it sat on the body.
const PULLED: f32 = 0.04;

#[derive(Clone, Copy, PartialEq, Debug)]
enum Phase {
    Reach,
    Close,
    Pull,
}

pub struct CapPull {
    body: usize,
    cap: usize,
    link: usize,
    cap_force: f32,
    body_grip: f32,
    cap_grip: f32,
    phases: [Phase; 2],
    waits: [usize; 2],
    pulled_for: usize,
}

impl CapPull {
    pub fn new(
        world: &mut World,
        rng: &mut ChaCha8Rng,
        layout: &Layout,
        hidden: &HiddenDraw,
    ) -> Self {
        let c = spot(rng, 0.0, 0.05, 0.06, layout.spread);
        let th = uniform(rng, -0.4, 0.4) * layout.spread;
        let (s, co) = th.sin_cos();
        let body_grip = hidden.draw(rng, "body_grip_friction", 0.5, 1.0);
        let cap_grip = hidden.draw(rng, "cap_grip_friction", 0.5, 1.0);
        let cap_force = hidden.draw(rng, "cap_friction_force", 2.0, 7.0);
        let body = world.add_object(ObjectSpec {
            name: "pen body",
            shape: ShapeDesc::rect(BODY_HX, BODY_HY),
            color: [30, 90, 200],
            mass: 0.05,
            table_friction: 0.3,
            grip_friction: body_grip,
            graspable: true,
            lift_when_grasped: false,
            pose: [c[0], c[1], th],
        });
        let off = BODY_HX + CAP_HX;
        let cap = world.add_object(ObjectSpec {
            name: "cap",
            shape: ShapeDesc::rect(CAP_HX, CAP_HY),
            color: [20, 20, 110],
            mass: 0.02,
            table_friction: 0.3,
            grip_friction: cap_grip,
            graspable: true,
            lift_when_grasped: false,
            pose: [c[0] + off * co, c[1] + off * s, th],
        });
        let link = world.add_link(body, cap, cap_force);
        Self {
            body,
            cap,
            link,
            cap_force,
            body_grip,
            cap_grip,
            phases: [Phase::Reach; 2],
            waits: [0; 2],
            pulled_for: 0,
        }
    }
}

impl Task for CapPull {
    fn instruction(&self) -> String {
        "hold the pen and pull its cap off".into()
    }

    fn paraphrases(&self) -> [String; 3] {
        [
            "hold the pen and take its cap off".into(),
            "pull off the cap of the pen while holding the pen".into(),
            "grip the marker and yank the lid away".into(),
        ]
    }

    fn success(&self, world: &World) -> bool {
        let attached = world.object_point(self.body, [BODY_HX + CAP_HX, 0.0]);
        let cap = world.object_pose(self.cap);
        !world.link_intact(self.link) && dist(attached, [cap[0], cap[1]]) > PULLED
    }

    fn expert(&mut self, world: &World, rng: &mut ChaCha8Rng) -> [f32; 8] {
        let mut a = [0f32; 8];
        let targets = [(0usize, self.body, -0.02f32), (1, self.cap, 0.0)];
        for (arm, obj, local_x) in targets {
            let hand = world.effectors[arm].pose;
            let o = world.object_pose(obj);
            let holding = world.held_by(arm) == Some(obj);
            if self.phases[arm] == Phase::Pull && !holding {
                // A slipped grip is not retried: the expert pulls once, with
                // full grip, as a person would.
                a[4 * arm + 3] = 0.0;
                continue;
            }
            match self.phases[arm] {
                Phase::Reach => {
                    let g = world.object_point(obj, [local_x, 0.0]);
                    let m = go_to(hand, g, Some(symmetric_target(hand[2], o[2])), 0.7);
                    a[4 * arm..4 * arm + 3].copy_from_slice(&m);
                    if dist([hand[0], hand[1]], g) < 0.003 && aligned(hand, o[2], 0.06) {
                        self.phases[arm] = Phase::Close;
                        self.waits[arm] = 0;
                    }
                }
                Phase::Close => {
                    a[4 * arm + 3] = 1.0;
                    self.waits[arm] += 1;
                    if self.waits[arm] >= 2 {
                        self.phases[arm] = if holding { Phase::Pull } else { Phase::Reach };
                    }
                }
                Phase::Pull => {
                    a[4 * arm + 3] = 1.0;
                }
            }
        }
        // Pull with the right arm once both hold, slowly along the pen axis.
        if self.phases == [Phase::Pull, Phase::Pull] && world.held_by(1) == Some(self.cap) {
            let th = world.object_pose(self.body)[2];
            let v = 0.25;
            a[4] = v * th.cos();
            a[5] = v * th.sin();
            self.pulled_for += 1;
        }
        noisy(a, rng, 0.02)
    }

    fn goals(&self, _out: &mut Vec<Prim>) {}

    fn hidden(&self) -> serde_json::Value {
        serde_json::json!({
            "cap_friction_force": self.cap_force,
            "body_grip_friction": self.body_grip,
            "cap_grip_friction": self.cap_grip,
        })
    }
}
