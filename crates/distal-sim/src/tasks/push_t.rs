//! Push a T-shaped block onto a goal pose, scored by the covered fraction of
//! the goal's area (after gym-pusht: success at coverage ≥ 0.95). Failures
//! are visible: a T left off-pose.

use rand_chacha::ChaCha8Rng;

use super::HiddenDraw;
use super::{Task, dist, go_to, noisy, one_arm, spot, uniform, wrap};
use crate::perturb::Layout;
use crate::render::Prim;
use crate::world::{HAND_RADIUS, ObjectSpec, ShapeDesc, World};

/// The T: a top bar and a stem, in the body frame.
const BAR: [f32; 4] = [0.0, 0.03, 0.08, 0.02];
const STEM: [f32; 4] = [0.0, -0.05, 0.02, 0.06];
/// Success threshold on the covered fraction.
pub const COVERAGE: f32 = 0.95;
const GOAL: [f32; 3] = [0.0, 0.03, 0.0];

pub struct PushT {
    t: usize,
    samples: Vec<[f32; 2]>,
    friction: f32,
}

fn t_shape() -> ShapeDesc {
    ShapeDesc::Boxes(vec![BAR, STEM])
}

/// World point of a body-frame point at `pose`.
fn at(pose: [f32; 3], p: [f32; 2]) -> [f32; 2] {
    let (s, c) = pose[2].sin_cos();
    [pose[0] + c * p[0] - s * p[1], pose[1] + s * p[0] + c * p[1]]
}

/// Body-frame point of a world point for `pose`.
fn into(pose: [f32; 3], p: [f32; 2]) -> [f32; 2] {
    let (s, c) = pose[2].sin_cos();
    let (dx, dy) = (p[0] - pose[0], p[1] - pose[1]);
    [c * dx + s * dy, -s * dx + c * dy]
}

impl PushT {
    pub fn new(
        world: &mut World,
        rng: &mut ChaCha8Rng,
        layout: &Layout,
        hidden: &HiddenDraw,
    ) -> Self {
        let mut p = spot(rng, GOAL[0], GOAL[1], 0.12, layout.spread);
        for _ in 0..100 {
            if dist(p, [GOAL[0], GOAL[1]]) > 0.06 {
                break;
            }
            p = spot(rng, GOAL[0], GOAL[1], 0.12, layout.spread);
        }
        let th = uniform(rng, -0.8, 0.8) * layout.spread.min(1.5);
        let friction = hidden.draw(rng, "t_table_friction", 0.3, 0.5);
        let t = world.add_object(ObjectSpec {
            name: "T block",
            shape: t_shape(),
            color: [120, 120, 130],
            mass: 0.3,
            table_friction: friction,
            grip_friction: 0.8,
            graspable: false,
            lift_when_grasped: false,
            pose: [p[0], p[1], th],
        });
        // A 4 mm grid over the T, for the coverage.
        let mut samples = Vec::new();
        for [cx, cy, hx, hy] in [BAR, STEM] {
            let (nx, ny) = (
                (2.0 * hx / 0.004).round() as i32,
                (2.0 * hy / 0.004).round() as i32,
            );
            for i in 0..nx {
                for j in 0..ny {
                    samples.push([
                        cx - hx + (i as f32 + 0.5) * 0.004,
                        cy - hy + (j as f32 + 0.5) * 0.004,
                    ]);
                }
            }
        }
        Self {
            t,
            samples,
            friction,
        }
    }

    /// The covered fraction of the goal's area.
    pub fn coverage(&self, world: &World) -> f32 {
        let shape = t_shape();
        let pose = world.object_pose(self.t);
        let inside = self
            .samples
            .iter()
            .filter(|&&s| {
                let w = at(pose, s);
                let g = into(GOAL, w);
                shape.contains_local(rapier2d::math::Vector::new(g[0], g[1]))
            })
            .count();
        inside as f32 / self.samples.len() as f32
    }

    /// A point to push from, its push direction (world), and the speed.
    fn plan(&self, world: &World) -> ([f32; 2], [f32; 2], f32) {
        let pose = world.object_pose(self.t);
        let e_th = wrap(GOAL[2] - pose[2]);
        let e_p = [GOAL[0] - pose[0], GOAL[1] - pose[1]];
        let d = (e_p[0].powi(2) + e_p[1].powi(2)).sqrt();
        let rotate = (e_th.abs() > 0.03 && (e_th.abs() > 0.25 || d < 0.02))
            || (d < 0.002 && e_th.abs() > 0.012);
        let (s, c) = pose[2].sin_cos();
        let local_dir = |v: [f32; 2]| [c * v[0] - s * v[1], s * v[0] + c * v[1]];
        if rotate {
            // Push a bar end perpendicular to the bar; choose above/below so
            // that the push also moves the T along its y axis towards the goal.
            let ey = -s * e_p[0] + c * e_p[1];
            let ccw = e_th > 0.0;
            // (contact x, contact y, push direction in y)
            let (x, y, dy) = match (ccw, ey > 0.0) {
                (true, true) => (0.075, BAR[1] - BAR[3], 1.0),
                (true, false) => (-0.075, BAR[1] + BAR[3], -1.0),
                (false, true) => (-0.075, BAR[1] - BAR[3], 1.0),
                (false, false) => (0.075, BAR[1] + BAR[3], -1.0),
            };
            let contact = at(pose, [x, y]);
            let dir = local_dir([0.0, dy]);
            let speed = (e_th.abs() / 0.3).clamp(0.06, 0.5);
            return (contact, dir, speed);
        }
        // Translate: push along the line through the centre of mass.
        let u = [e_p[0] / d.max(1e-6), e_p[1] / d.max(1e-6)];
        let com = world.object_point(self.t, [0.0, -0.0043]);
        let shape = t_shape();
        let mut contact = com;
        for k in (0..80).rev() {
            let p = [
                com[0] - u[0] * 0.002 * k as f32,
                com[1] - u[1] * 0.002 * k as f32,
            ];
            let l = into(pose, p);
            if shape.contains_local(rapier2d::math::Vector::new(l[0], l[1])) {
                contact = p;
                break;
            }
        }
        let speed = (d / 0.05).clamp(0.03, 0.6);
        (contact, u, speed)
    }
}

impl Task for PushT {
    fn instruction(&self) -> String {
        "push the T block onto the green T".into()
    }

    fn paraphrases(&self) -> [String; 3] {
        [
            "move the T block onto the green T".into(),
            "onto the green T, push the T block".into(),
            "nudge the tee piece so it covers the emerald outline".into(),
        ]
    }

    fn success(&self, world: &World) -> bool {
        self.coverage(world) >= COVERAGE
    }

    fn expert(&mut self, world: &World, rng: &mut ChaCha8Rng) -> [f32; 8] {
        let hand = world.effectors[0].pose;
        let h = [hand[0], hand[1]];
        let (contact, dir, speed) = self.plan(world);
        let start = [
            contact[0] - dir[0] * (HAND_RADIUS + 0.008),
            contact[1] - dir[1] * (HAND_RADIUS + 0.008),
        ];
        // On the push line, behind the contact: push (steering back onto the line).
        let rel = [h[0] - contact[0], h[1] - contact[1]];
        let along = rel[0] * dir[0] + rel[1] * dir[1];
        let lateral = -rel[0] * dir[1] + rel[1] * dir[0];
        let on_line =
            lateral.abs() < 0.004 && along > -(HAND_RADIUS + 0.015) && along < -HAND_RADIUS + 0.006;
        let m = if on_line {
            let steer = (-lateral / 0.01).clamp(-0.5, 0.5);
            let v = [dir[0] - dir[1] * steer, dir[1] + dir[0] * steer];
            let n = (v[0].powi(2) + v[1].powi(2)).sqrt();
            [v[0] / n * speed, v[1] / n * speed, 0.0]
        } else {
            // Travel around the T (a circle about its centre) to the start point.
            let pose = world.object_pose(self.t);
            let centre = [pose[0], pose[1]];
            let ring = 0.1 + HAND_RADIUS + 0.02;
            let ah = (h[1] - centre[1]).atan2(h[0] - centre[0]);
            let at_ = (start[1] - centre[1]).atan2(start[0] - centre[0]);
            let da = wrap(at_ - ah);
            let rh = dist(h, centre);
            if da.abs() > 0.35 && rh < ring + 0.03 {
                let wp = if rh < ring - 0.01 {
                    [centre[0] + ring * ah.cos(), centre[1] + ring * ah.sin()]
                } else {
                    let a = ah + da.signum() * 0.5;
                    [centre[0] + ring * a.cos(), centre[1] + ring * a.sin()]
                };
                go_to(hand, wp, None, 0.8)
            } else {
                go_to(hand, start, None, 0.7)
            }
        };
        noisy(one_arm(0, m, 0.0, 0.0), rng, 0.01)
    }

    fn goals(&self, out: &mut Vec<Prim>) {
        for [cx, cy, hx, hy] in [BAR, STEM] {
            let pts = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
                .map(|[x, y]| at(GOAL, [cx + x, cy + y]))
                .to_vec();
            out.push(Prim::Poly {
                pts,
                color: [90, 190, 110],
                alpha: 0.85,
            });
        }
    }

    fn hidden(&self) -> serde_json::Value {
        serde_json::json!({ "t_table_friction": self.friction })
    }
}
