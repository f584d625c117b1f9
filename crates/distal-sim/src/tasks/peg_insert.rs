//! Insert a peg into the slot of a port that the other arm holds steady (the
//! paper's ethernet-cable analogue). Failures are visible: a misaligned peg
//! jams against the slot walls, or the unheld port is pushed away.

use rand_chacha::ChaCha8Rng;

use super::HiddenDraw;
use super::{Task, aligned, dist, go_to, noisy, spot, symmetric_target, uniform, wrap};
use crate::perturb::Layout;
use crate::render::Prim;
use crate::world::{ObjectSpec, ShapeDesc, World};

/// The peg: half extents along its axis (local x) and across.
const PEG_HX: f32 = 0.04;
const PEG_HY: f32 = 0.01;
/// The slot: from the mouth at local x = MOUTH to the bottom at x = BOTTOM,
/// half width SLOT_HW (3.5 mm clearance on each side of the peg).
const MOUTH: f32 = -0.05;
const BOTTOM: f32 = 0.02;
const SLOT_HW: f32 = 0.0135;
/// Success: the peg's tip this deep past the mouth, centred, and the port
/// moved less than `STEADY` from where it started.
const DEPTH: f32 = 0.045;
const STEADY: f32 = 0.03;

#[derive(Clone, Copy, PartialEq, Debug)]
enum Phase {
    Reach,
    Close,
    Align,
    Insert,
}

pub struct PegInsert {
    port: usize,
    peg: usize,
    port_start: [f32; 2],
    phase: Phase,
    hold_phase: Phase,
    wait: usize,
    hold_wait: usize,
    port_friction: f32,
}

impl PegInsert {
    pub fn new(
        world: &mut World,
        rng: &mut ChaCha8Rng,
        layout: &Layout,
        hidden: &HiddenDraw,
    ) -> Self {
        let pp = spot(rng, 0.14, 0.05, 0.05, layout.spread);
        let port_angle = uniform(rng, -0.35, 0.35) * layout.spread;
        let port_friction = hidden.draw(rng, "port_table_friction", 0.2, 0.4);
        let port = world.add_object(ObjectSpec {
            name: "port",
            shape: ShapeDesc::Boxes(vec![
                // Back block behind the slot bottom, and the two side walls.
                [0.035, 0.0, 0.015, 0.04],
                [
                    (MOUTH + BOTTOM) / 2.0,
                    SLOT_HW + 0.014,
                    (BOTTOM - MOUTH) / 2.0,
                    0.014,
                ],
                [
                    (MOUTH + BOTTOM) / 2.0,
                    -SLOT_HW - 0.014,
                    (BOTTOM - MOUTH) / 2.0,
                    0.014,
                ],
            ]),
            color: [70, 110, 160],
            mass: 0.6,
            table_friction: port_friction,
            grip_friction: 0.9,
            graspable: true,
            lift_when_grasped: false,
            pose: [pp[0], pp[1], port_angle],
        });
        let pg = spot(rng, -0.15, 0.05, 0.05, layout.spread);
        let peg = world.add_object(ObjectSpec {
            name: "peg",
            shape: ShapeDesc::rect(PEG_HX, PEG_HY),
            color: [220, 200, 60],
            mass: 0.08,
            table_friction: 0.4,
            grip_friction: 0.9,
            graspable: true,
            lift_when_grasped: false,
            pose: [pg[0], pg[1], uniform(rng, -1.2, 1.2)],
        });
        Self {
            port,
            peg,
            port_start: pp,
            phase: Phase::Reach,
            hold_phase: Phase::Reach,
            wait: 0,
            hold_wait: 0,
            port_friction,
        }
    }

    /// The peg's tip in the port frame, and its axis angle relative to the slot.
    fn peg_in_port(&self, world: &World) -> ([f32; 2], f32) {
        let tip = world.object_point(self.peg, [PEG_HX, 0.0]);
        let local = world.to_object_frame(self.port, tip);
        let rel = wrap(world.object_pose(self.peg)[2] - world.object_pose(self.port)[2]);
        (local, rel)
    }
}

impl Task for PegInsert {
    fn instruction(&self) -> String {
        "hold the blue port steady and insert the yellow peg into its slot".into()
    }

    fn paraphrases(&self) -> [String; 3] {
        [
            "keep the blue port still and put the yellow peg into its slot".into(),
            "insert the yellow peg into the slot of the blue port while holding the port".into(),
            "brace the azure socket and plug the golden pin into the opening".into(),
        ]
    }

    fn success(&self, world: &World) -> bool {
        let (tip, rel) = self.peg_in_port(world);
        let p = world.object_pose(self.port);
        tip[0] >= MOUTH + DEPTH
            && tip[1].abs() < SLOT_HW
            && rel.abs() < 0.2
            && dist([p[0], p[1]], self.port_start) < STEADY
    }

    fn expert(&mut self, world: &World, rng: &mut ChaCha8Rng) -> [f32; 8] {
        let mut a = [0f32; 8];
        // Right arm: grasp the port's back block and hold still.
        let right = world.effectors[1].pose;
        let port = world.object_pose(self.port);
        let hold_at = world.object_point(self.port, [0.035, 0.0]);
        match self.hold_phase {
            Phase::Reach => {
                let m = go_to(
                    right,
                    hold_at,
                    Some(symmetric_target(right[2], port[2])),
                    0.8,
                );
                a[4..7].copy_from_slice(&m);
                if dist([right[0], right[1]], hold_at) < 0.004 && aligned(right, port[2], 0.1) {
                    self.hold_phase = Phase::Close;
                }
            }
            _ => {
                a[7] = 1.0;
                self.hold_wait += 1;
                if world.held_by(1) != Some(self.port) && self.hold_wait > 2 {
                    self.hold_phase = Phase::Reach;
                    self.hold_wait = 0;
                    a[7] = 0.0;
                }
            }
        }
        // Left arm: grasp the peg behind its middle, align it with the slot,
        // then slide it in along the slot axis.
        let left = world.effectors[0].pose;
        let peg = world.object_pose(self.peg);
        let holding = world.held_by(0) == Some(self.peg);
        if matches!(self.phase, Phase::Align | Phase::Insert) && !holding {
            self.phase = Phase::Reach;
        }
        let grasp_local = -0.02;
        let (slot_c, slot_s) = (port[2].cos(), port[2].sin());
        match self.phase {
            Phase::Reach => {
                let g = world.object_point(self.peg, [grasp_local, 0.0]);
                let m = go_to(left, g, Some(symmetric_target(left[2], peg[2])), 0.8);
                a[..3].copy_from_slice(&m);
                if dist([left[0], left[1]], g) < 0.004 && aligned(left, peg[2], 0.08) {
                    self.phase = Phase::Close;
                    self.wait = 0;
                }
            }
            Phase::Close => {
                a[3] = 1.0;
                self.wait += 1;
                if self.wait >= 2 {
                    self.phase = if holding { Phase::Align } else { Phase::Reach };
                }
            }
            Phase::Align | Phase::Insert => {
                a[3] = 1.0;
                // The hand's offset from the peg centre, in the peg frame, is
                // fixed by the grasp; steer the peg, not the hand.
                let hand_local = world.to_object_frame(self.peg, [left[0], left[1]]);
                let peg_angle_target = port[2];
                // Peg centre target: on the slot axis, before the mouth
                // (align) or advancing into the slot (insert).
                let depth = if self.phase == Phase::Align {
                    MOUTH - PEG_HX - 0.025
                } else {
                    MOUTH + DEPTH + 0.01 - PEG_HX
                };
                let target_centre = world.object_point(self.port, [depth, 0.0]);
                let (c, s) = (peg_angle_target.cos(), peg_angle_target.sin());
                let hand_target = [
                    target_centre[0] + c * hand_local[0] - s * hand_local[1],
                    target_centre[1] + s * hand_local[0] + c * hand_local[1],
                ];
                // Rotating the peg about the hand: turn the hand by the peg's error.
                let ang_err = wrap(peg_angle_target - peg[2]);
                let speed = if self.phase == Phase::Align {
                    0.6
                } else {
                    0.15
                };
                let mut m = go_to(left, hand_target, None, speed);
                m[2] = (ang_err / crate::world::MAX_TURN).clamp(-1.0, 1.0);
                a[..3].copy_from_slice(&m);
                if self.phase == Phase::Align {
                    let (tip, rel) = self.peg_in_port(world);
                    let on_axis = tip[1].abs() < 0.0015 && rel.abs() < 0.02;
                    let before = tip[0] < MOUTH - 0.01;
                    if on_axis && before && dist([left[0], left[1]], hand_target) < 0.006 {
                        self.phase = Phase::Insert;
                    }
                } else {
                    let (tip, _) = self.peg_in_port(world);
                    // Drifted off the axis before entering: back up and re-align.
                    if tip[0] < MOUTH && tip[1].abs() > 0.0025 {
                        self.phase = Phase::Align;
                    }
                }
                let _ = (slot_c, slot_s);
            }
        }
        noisy(
            a,
            rng,
            if self.phase == Phase::Insert {
                0.01
            } else {
                0.04
            },
        )
    }

    fn goals(&self, out: &mut Vec<Prim>) {
        // The slot's floor is shown darker so the opening is visible.
        let _ = out;
    }

    fn hidden(&self) -> serde_json::Value {
        serde_json::json!({ "port_table_friction": self.port_friction })
    }
}
