//! The physical world: a top-down tabletop on rapier2d.
//!
//! * The table is the square `[-TABLE_HALF, TABLE_HALF]²` (metres), seen from
//!   above; there is no gravity in the plane. Objects slide on the table with
//!   **Coulomb friction** (`μ_table · m · g` against their motion), so they
//!   stop when nobody pushes them.
//! * Two **end-effectors** are kinematic discs driven by per-step pose deltas
//!   (at most [`MAX_STEP`] m and [`MAX_TURN`] rad per control step), each with
//!   a gripper whose closure `g ∈ [0, 1]` sets the grip force `g·GRIP_FORCE`.
//! * **Grasping is an honest contact rule.** Closing the gripper while the hand
//!   is over a graspable object attaches it with a fixed joint. Every physics
//!   substep, the force that joint transmits (inertia, contacts, pulled links)
//!   plus, for lifted objects, their weight is compared with the friction the
//!   grip can hold: `μ_grip · g · GRIP_FORCE · quality`. More than that and the
//!   object **slips** out of the hand. `quality` falls when the grasp is off the
//!   object's centre or at an angle to it; `μ_grip` and the mass are hidden
//!   per-episode parameters that never appear in the image.
//! * **Breakable links** hold parts together (a pen's cap on its body) until
//!   the force across them exceeds a (hidden) threshold.

use rapier2d::prelude::*;

/// Half the side of the square table, metres.
pub const TABLE_HALF: f32 = 0.4;
/// Control rate, Hz.
pub const CONTROL_HZ: f32 = 10.0;
/// Physics substeps per control step.
pub const SUBSTEPS: usize = 5;
/// Translation per control step at |action| = 1, metres (0.4 m/s).
pub const MAX_STEP: f32 = 0.04;
/// Rotation per control step at |action| = 1, radians.
pub const MAX_TURN: f32 = 0.25;
/// Radius of an effector's hand (its pushing disc).
pub const HAND_RADIUS: f32 = 0.022;
/// Grip force at full closure, newtons.
pub const GRIP_FORCE: f32 = 12.0;
/// Gravity, m/s² (only for the Coulomb table friction and lifted weights).
pub const GRAVITY: f32 = 9.81;
/// Gripper closure above which the gripper holds.
pub const GRIP_CLOSED: f32 = 0.5;
/// How much the gripper closure can change per control step.
pub const GRIP_RATE: f32 = 0.6;

/// Collision groups: table-level objects and hands; lifted objects collide
/// with nothing.
const GROUP_TABLE: Group = Group::GROUP_1;

/// Geometry of an object: a union of boxes (in the body frame) or a disc.
#[derive(Debug, Clone, PartialEq)]
pub enum ShapeDesc {
    /// Boxes `(centre x, centre y, half x, half y)` in the body frame.
    Boxes(Vec<[f32; 4]>),
    /// A disc of this radius.
    Disc(f32),
}

impl ShapeDesc {
    /// A single box of half extents `(hx, hy)`.
    pub fn rect(hx: f32, hy: f32) -> Self {
        ShapeDesc::Boxes(vec![[0.0, 0.0, hx, hy]])
    }

    /// Whether the body-frame point `p` lies inside the shape.
    pub fn contains_local(&self, p: Vector) -> bool {
        match self {
            ShapeDesc::Boxes(b) => b
                .iter()
                .any(|[cx, cy, hx, hy]| (p.x - cx).abs() <= *hx && (p.y - cy).abs() <= *hy),
            ShapeDesc::Disc(r) => p.length() <= *r,
        }
    }

    /// Largest distance from the body origin to the shape's boundary.
    pub fn radius(&self) -> f32 {
        match self {
            ShapeDesc::Boxes(b) => b
                .iter()
                .map(|[cx, cy, hx, hy]| ((cx.abs() + hx).powi(2) + (cy.abs() + hy).powi(2)).sqrt())
                .fold(0.0, f32::max),
            ShapeDesc::Disc(r) => *r,
        }
    }

    /// Area of the shape (boxes are assumed not to overlap).
    pub fn area(&self) -> f32 {
        match self {
            ShapeDesc::Boxes(b) => b.iter().map(|[_, _, hx, hy]| 4.0 * hx * hy).sum(),
            ShapeDesc::Disc(r) => std::f32::consts::PI * r * r,
        }
    }
}

/// What an object is made of and how it may be handled.
#[derive(Debug, Clone)]
pub struct ObjectSpec {
    /// Name (for tasks and debugging).
    pub name: &'static str,
    /// Geometry.
    pub shape: ShapeDesc,
    /// Colour in the image (before lighting perturbations).
    pub color: [u8; 3],
    /// Mass, kg (hidden when it varies per episode).
    pub mass: f32,
    /// Coulomb friction against the table.
    pub table_friction: f32,
    /// Friction between gripper and object (hidden).
    pub grip_friction: f32,
    /// Whether a gripper can hold it.
    pub graspable: bool,
    /// Whether holding it lifts it off the table (pick-and-place) or keeps it
    /// sliding on the table (planar manipulation).
    pub lift_when_grasped: bool,
    /// Initial pose `(x, y, θ)`.
    pub pose: [f32; 3],
}

/// An object in the world.
#[derive(Debug, Clone)]
pub struct Object {
    /// Its specification.
    pub spec: ObjectSpec,
    /// Its rigid body.
    pub body: RigidBodyHandle,
    /// Its colliders.
    pub colliders: Vec<ColliderHandle>,
    /// Held and lifted off the table right now.
    pub lifted: bool,
}

/// A grasp in progress.
#[derive(Debug, Clone, Copy)]
pub struct Grasp {
    /// Held object (index into [`World::objects`]).
    pub object: usize,
    /// The joint that holds it.
    pub joint: ImpulseJointHandle,
    /// Grasp quality in (0, 1]: lower when off-centre or at an angle.
    pub quality: f32,
}

/// One end-effector.
#[derive(Debug, Clone)]
pub struct Effector {
    /// Its kinematic body.
    pub body: RigidBodyHandle,
    /// Its hand collider.
    pub collider: ColliderHandle,
    /// Pose `(x, y, θ)` at the end of the last step.
    pub pose: [f32; 3],
    /// Gripper closure in [0, 1].
    pub grip: f32,
    /// The current grasp.
    pub held: Option<Grasp>,
}

/// Something that happened during a step (for analysis and tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WorldEvent {
    /// Effector `effector` closed on object `object` with this quality.
    Grasped {
        /// The effector.
        effector: usize,
        /// The object.
        object: usize,
        /// The grasp quality in (0, 1].
        quality: f32,
    },
    /// The object slipped out of the effector's hand: the force it needed
    /// exceeded what the grip could hold.
    Slipped {
        /// The effector.
        effector: usize,
        /// The object.
        object: usize,
        /// The force the object needed.
        needed: f32,
        /// The force the grip could hold.
        capacity: f32,
    },
    /// The effector opened and let go of the object.
    Released {
        /// The effector.
        effector: usize,
        /// The object.
        object: usize,
    },
    /// A breakable link parted.
    LinkBroke {
        /// The link.
        link: usize,
    },
}

/// A joint between two objects that breaks above a force.
#[derive(Debug, Clone)]
pub struct Link {
    /// The two objects.
    pub objects: (usize, usize),
    /// The joint, while intact.
    pub joint: Option<ImpulseJointHandle>,
    /// Force at which it breaks, newtons (hidden).
    pub break_force: f32,
}

/// The simulated tabletop.
pub struct World {
    physics: PhysicsWorld,
    /// The objects, in the order they were added.
    pub objects: Vec<Object>,
    /// The two effectors (the right one is parked on one-arm tasks).
    pub effectors: [Effector; 2],
    /// Breakable links.
    pub links: Vec<Link>,
    /// Events of the last control step.
    pub events: Vec<WorldEvent>,
}

fn wrap_angle(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut x = (a + std::f32::consts::PI) % t;
    if x < 0.0 {
        x += t;
    }
    x - std::f32::consts::PI
}

/// Smallest rotation between two orientations of a shape with a 180°
/// symmetry, in [0, π/2].
pub fn axis_angle_error(a: f32, b: f32) -> f32 {
    let d = wrap_angle(a - b).abs();
    d.min(std::f32::consts::PI - d)
}

impl World {
    /// An empty table with both effectors at the given poses. With
    /// `hands_push`, the hands are pushers that touch the table and collide
    /// with objects; without it they move above the objects (top-down
    /// grasping) and only what they hold collides.
    pub fn new(effector_poses: [[f32; 3]; 2], hands_push: bool) -> Self {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::ZERO;
        physics.integration_parameters.dt = 1.0 / (CONTROL_HZ * SUBSTEPS as f32);
        // Objects are centimetres across: scale rapier's tolerances (contact
        // prediction 2 cm, allowed penetration 5 mm at the default unit of 1 m).
        physics.integration_parameters.length_unit = 0.01;
        let make = |physics: &mut PhysicsWorld, p: [f32; 3]| {
            let body = RigidBodyBuilder::kinematic_position_based()
                .translation(Vector::new(p[0], p[1]))
                .rotation(p[2]);
            let groups = if hands_push {
                InteractionGroups::new(GROUP_TABLE, GROUP_TABLE, InteractionTestMode::And)
            } else {
                InteractionGroups::new(Group::NONE, Group::NONE, InteractionTestMode::And)
            };
            let collider = ColliderBuilder::ball(HAND_RADIUS)
                .friction(0.4)
                .collision_groups(groups);
            let (body, collider) = physics.insert(body, collider);
            Effector {
                body,
                collider,
                pose: p,
                grip: 0.0,
                held: None,
            }
        };
        let effectors = [
            make(&mut physics, effector_poses[0]),
            make(&mut physics, effector_poses[1]),
        ];
        Self {
            physics,
            objects: Vec::new(),
            effectors,
            links: Vec::new(),
            events: Vec::new(),
        }
    }

    /// Adds an object; returns its index.
    pub fn add_object(&mut self, spec: ObjectSpec) -> usize {
        let [x, y, th] = spec.pose;
        let body = RigidBodyBuilder::dynamic()
            .translation(Vector::new(x, y))
            .rotation(th)
            .can_sleep(false);
        let body = self.physics.insert_body(body);
        let area = spec.shape.area().max(1e-6);
        let density = spec.mass / area;
        let groups = InteractionGroups::new(GROUP_TABLE, GROUP_TABLE, InteractionTestMode::And);
        let mut colliders = Vec::new();
        match &spec.shape {
            ShapeDesc::Boxes(boxes) => {
                for [cx, cy, hx, hy] in boxes {
                    let c = ColliderBuilder::cuboid(*hx, *hy)
                        .translation(Vector::new(*cx, *cy))
                        .density(density)
                        .friction(0.5)
                        .restitution(0.0)
                        .collision_groups(groups);
                    colliders.push(self.physics.insert_collider(c, Some(body)));
                }
            }
            ShapeDesc::Disc(r) => {
                let c = ColliderBuilder::ball(*r)
                    .density(density)
                    .friction(0.5)
                    .collision_groups(groups);
                colliders.push(self.physics.insert_collider(c, Some(body)));
            }
        }
        self.objects.push(Object {
            spec,
            body,
            colliders,
            lifted: false,
        });
        self.objects.len() - 1
    }

    /// Joins two objects rigidly, in their current relative pose, until the
    /// force across the joint exceeds `break_force`; returns the link index.
    pub fn add_link(&mut self, a: usize, b: usize, break_force: f32) -> usize {
        let joint = self.fixed_joint_between(self.objects[a].body, self.objects[b].body);
        self.links.push(Link {
            objects: (a, b),
            joint: Some(joint),
            break_force,
        });
        self.links.len() - 1
    }

    fn fixed_joint_between(
        &mut self,
        b1: RigidBodyHandle,
        b2: RigidBodyHandle,
    ) -> ImpulseJointHandle {
        let p1 = *self.physics.bodies[b1].position();
        let p2 = *self.physics.bodies[b2].position();
        // Frame of body 2 expressed in body 1.
        let rel = p1.inv_mul(&p2);
        let mut joint = FixedJointBuilder::new()
            .local_frame1(rel)
            .local_frame2(Pose::identity())
            .build();
        joint.set_contacts_enabled(false);
        self.physics.impulse_joints.insert(b1, b2, joint, true)
    }

    /// Pose `(x, y, θ)` of an object.
    pub fn object_pose(&self, i: usize) -> [f32; 3] {
        let b = &self.physics.bodies[self.objects[i].body];
        let t = b.translation();
        [t.x, t.y, b.rotation().angle()]
    }

    /// Speed of an object, m/s.
    pub fn object_speed(&self, i: usize) -> f32 {
        self.physics.bodies[self.objects[i].body].linvel().length()
    }

    /// Transforms a body-frame point of object `i` to the world.
    pub fn object_point(&self, i: usize, local: [f32; 2]) -> [f32; 2] {
        let p = self.physics.bodies[self.objects[i].body]
            .position()
            .transform_point(Vector::new(local[0], local[1]));
        [p.x, p.y]
    }

    /// Transforms a world point into object `i`'s frame.
    pub fn to_object_frame(&self, i: usize, world: [f32; 2]) -> [f32; 2] {
        let p = self.physics.bodies[self.objects[i].body]
            .position()
            .inverse_transform_point(Vector::new(world[0], world[1]));
        [p.x, p.y]
    }

    /// Whether a link is still intact.
    pub fn link_intact(&self, link: usize) -> bool {
        self.links[link].joint.is_some()
    }

    /// Which object effector `e` holds, if any.
    pub fn held_by(&self, e: usize) -> Option<usize> {
        self.effectors[e].held.map(|g| g.object)
    }

    /// Advances one control step. `action` is `[dx, dy, dθ, grip]` per
    /// effector: pose deltas in [-1, 1] (scaled by [`MAX_STEP`], [`MAX_TURN`])
    /// and a gripper closure target in [0, 1]. Out-of-range values are clamped;
    /// non-finite ones count as 0.
    pub fn step(&mut self, action: &[f32; 8]) {
        self.events.clear();
        let a = action.map(|v| if v.is_finite() { v } else { 0.0 });
        let mut targets = [[0f32; 3]; 2];
        for e in 0..2 {
            let [dx, dy, dth, g] = [a[4 * e], a[4 * e + 1], a[4 * e + 2], a[4 * e + 3]];
            let p = self.effectors[e].pose;
            let lim = TABLE_HALF - HAND_RADIUS;
            targets[e] = [
                (p[0] + dx.clamp(-1.0, 1.0) * MAX_STEP).clamp(-lim, lim),
                (p[1] + dy.clamp(-1.0, 1.0) * MAX_STEP).clamp(-lim, lim),
                wrap_angle(p[2] + dth.clamp(-1.0, 1.0) * MAX_TURN),
            ];
            // The gripper moves towards its target at a finite rate.
            let goal = g.clamp(0.0, 1.0);
            let cur = self.effectors[e].grip;
            let next = cur + (goal - cur).clamp(-GRIP_RATE, GRIP_RATE);
            self.update_grip(e, next);
        }
        let dt = self.physics.integration_parameters.dt;
        for s in 1..=SUBSTEPS {
            let f = s as f32 / SUBSTEPS as f32;
            for (e, target) in targets.iter().enumerate() {
                let p = self.effectors[e].pose;
                let dth = wrap_angle(target[2] - p[2]);
                let pose = Pose::new(
                    Vector::new(p[0] + (target[0] - p[0]) * f, p[1] + (target[1] - p[1]) * f),
                    p[2] + dth * f,
                );
                self.physics.bodies[self.effectors[e].body].set_next_kinematic_position(pose);
            }
            self.apply_table_friction(dt);
            self.physics.step();
            self.check_grasps(dt);
            self.check_links(dt);
        }
        for (e, target) in targets.iter().enumerate() {
            self.effectors[e].pose = *target;
        }
    }

    /// Coulomb friction of table-level objects against the table.
    fn apply_table_friction(&mut self, dt: f32) {
        for o in &self.objects {
            if o.lifted {
                continue;
            }
            let b = &mut self.physics.bodies[o.body];
            let dv = o.spec.table_friction * GRAVITY * dt;
            let v = b.linvel();
            let speed = v.length();
            let nv = if speed <= dv {
                Vector::ZERO
            } else {
                v * (1.0 - dv / speed)
            };
            // Rotational friction: the same deceleration at a typical lever
            // arm of half the object's radius.
            let w = b.angvel();
            let dw = dv / (0.5 * o.spec.shape.radius()).max(1e-3);
            let nw = if w.abs() <= dw {
                0.0
            } else {
                w - dw * w.signum()
            };
            b.set_linvel(nv, true);
            b.set_angvel(nw, true);
        }
    }

    /// Opens or closes effector `e`'s gripper to `grip`, grasping or
    /// releasing as that crosses [`GRIP_CLOSED`].
    fn update_grip(&mut self, e: usize, grip: f32) {
        let was_closed = self.effectors[e].grip >= GRIP_CLOSED;
        self.effectors[e].grip = grip;
        let closed = grip >= GRIP_CLOSED;
        if was_closed && !closed {
            if let Some(g) = self.effectors[e].held.take() {
                self.drop_object(g);
                self.events.push(WorldEvent::Released {
                    effector: e,
                    object: g.object,
                });
            }
        } else if !was_closed && closed && self.effectors[e].held.is_none() {
            self.try_grasp(e);
        }
    }

    /// Attaches the object under effector `e`'s hand, if any.
    fn try_grasp(&mut self, e: usize) {
        let p = self.effectors[e].pose;
        let hand = Vector::new(p[0], p[1]);
        let held_elsewhere: Vec<usize> = self
            .effectors
            .iter()
            .filter_map(|f| f.held.map(|g| g.object))
            .collect();
        let mut best: Option<(usize, f32)> = None;
        for (i, o) in self.objects.iter().enumerate() {
            if !o.spec.graspable || held_elsewhere.contains(&i) {
                continue;
            }
            let pos = self.physics.bodies[o.body].position();
            let local = pos.inverse_transform_point(hand);
            // The hand must be over the object (top-down grasp).
            if !o.spec.shape.contains_local(local) {
                continue;
            }
            let q = grasp_quality(
                &o.spec.shape,
                local,
                axis_angle_error(p[2], pos.rotation.angle()),
            );
            if best.is_none_or(|(_, bq)| q > bq) {
                best = Some((i, q));
            }
        }
        let Some((i, quality)) = best else { return };
        let joint = self.fixed_joint_between(self.effectors[e].body, self.objects[i].body);
        self.effectors[e].held = Some(Grasp {
            object: i,
            joint,
            quality,
        });
        if self.objects[i].spec.lift_when_grasped {
            self.set_lifted(i, true);
        }
        self.events.push(WorldEvent::Grasped {
            effector: e,
            object: i,
            quality,
        });
    }

    fn set_lifted(&mut self, i: usize, lifted: bool) {
        self.objects[i].lifted = lifted;
        let groups = if lifted {
            InteractionGroups::new(Group::NONE, Group::NONE, InteractionTestMode::And)
        } else {
            InteractionGroups::new(GROUP_TABLE, GROUP_TABLE, InteractionTestMode::And)
        };
        for &c in &self.objects[i].colliders {
            self.physics.colliders[c].set_collision_groups(groups);
        }
        if !lifted {
            // Set down: it lands without the hand's velocity.
            let b = &mut self.physics.bodies[self.objects[i].body];
            b.set_linvel(Vector::ZERO, true);
            b.set_angvel(0.0, true);
        }
    }

    fn drop_object(&mut self, g: Grasp) {
        self.physics.impulse_joints.remove(g.joint, true);
        if self.objects[g.object].lifted {
            self.set_lifted(g.object, false);
        }
    }

    /// Slip check: the force each grasp transmits against what it can hold.
    fn check_grasps(&mut self, dt: f32) {
        for e in 0..2 {
            let Some(g) = self.effectors[e].held else {
                continue;
            };
            let Some(j) = self.physics.impulse_joints.get(g.joint) else {
                continue;
            };
            let planar = Vector::new(j.impulses[0], j.impulses[1]).length() / dt;
            let o = &self.objects[g.object];
            let weight = if o.lifted { o.spec.mass * GRAVITY } else { 0.0 };
            let needed = (planar * planar + weight * weight).sqrt();
            let capacity = o.spec.grip_friction * self.effectors[e].grip * GRIP_FORCE * g.quality;
            if needed > capacity {
                self.effectors[e].held = None;
                self.drop_object(g);
                self.events.push(WorldEvent::Slipped {
                    effector: e,
                    object: g.object,
                    needed,
                    capacity,
                });
            }
        }
    }

    fn check_links(&mut self, dt: f32) {
        for l in 0..self.links.len() {
            let Some(h) = self.links[l].joint else {
                continue;
            };
            let Some(j) = self.physics.impulse_joints.get(h) else {
                continue;
            };
            let force = Vector::new(j.impulses[0], j.impulses[1]).length() / dt;
            if force > self.links[l].break_force {
                self.physics.impulse_joints.remove(h, true);
                self.links[l].joint = None;
                self.events.push(WorldEvent::LinkBroke { link: l });
            }
        }
    }
}

/// Grasp quality: 1 for a centred, aligned grasp, lower off-centre (relative
/// to the object's extent) and at an angle to its axes.
fn grasp_quality(shape: &ShapeDesc, local: Vector, angle_error: f32) -> f32 {
    let r = shape.radius().max(1e-3);
    let off = (local.length() / r).min(1.0);
    let q_pos = 1.0 - 0.6 * off * off;
    let q_ang = 0.6 + 0.4 * (2.0 * angle_error).cos();
    (q_pos * q_ang).clamp(0.05, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(pose: [f32; 3], mass: f32, mu_grip: f32) -> ObjectSpec {
        ObjectSpec {
            name: "block",
            shape: ShapeDesc::rect(0.03, 0.03),
            color: [200, 50, 50],
            mass,
            table_friction: 0.4,
            grip_friction: mu_grip,
            graspable: true,
            lift_when_grasped: true,
            pose,
        }
    }

    #[test]
    fn pushed_block_moves_then_stops() {
        let mut w = World::new([[-0.2, 0.0, 0.0], [0.35, 0.35, 0.0]], true);
        let b = w.add_object(block([0.0, 0.0, 0.0], 0.2, 0.8));
        for _ in 0..8 {
            w.step(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        }
        let moved = w.object_pose(b)[0];
        assert!(moved > 0.05, "the block was pushed: x = {moved}");
        for _ in 0..10 {
            w.step(&[-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        }
        assert!(w.object_speed(b) < 1e-3, "table friction stops it");
    }

    #[test]
    fn grasp_carry_release() {
        let mut w = World::new([[0.0, 0.0, 0.0], [0.35, 0.35, 0.0]], false);
        let b = w.add_object(block([0.0, 0.0, 0.0], 0.1, 1.0));
        w.step(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(w.held_by(0), Some(b));
        for _ in 0..5 {
            w.step(&[0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        }
        assert_eq!(w.held_by(0), Some(b), "{:?}", w.events);
        let x = w.object_pose(b)[0];
        assert!((x - 0.1).abs() < 0.01, "carried to x = {x}");
        w.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(w.held_by(0), None);
    }

    #[test]
    fn heavy_slippery_object_slips() {
        let mut w = World::new([[0.0, 0.0, 0.0], [0.35, 0.35, 0.0]], false);
        w.add_object(block([0.0, 0.0, 0.0], 1.0, 0.3));
        w.step(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(
            w.events
                .iter()
                .any(|e| matches!(e, WorldEvent::Slipped { .. })),
            "{:?}",
            w.events
        );
        assert_eq!(w.held_by(0), None);
    }

    #[test]
    fn link_breaks_above_its_force() {
        let mut w = World::new([[-0.05, 0.0, 0.0], [0.03, 0.0, 0.0]], false);
        let body = w.add_object(ObjectSpec {
            lift_when_grasped: false,
            ..block([-0.05, 0.0, 0.0], 0.2, 1.0)
        });
        let cap = w.add_object(ObjectSpec {
            lift_when_grasped: false,
            ..block([0.03, 0.0, 0.0], 0.05, 1.0)
        });
        let link = w.add_link(body, cap, 3.0);
        w.step(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!((w.held_by(0), w.held_by(1)), (Some(body), Some(cap)));
        for _ in 0..6 {
            w.step(&[0.0, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 1.0]);
        }
        assert!(!w.link_intact(link), "pulling apart breaks the link");
        assert!(w.object_pose(cap)[0] - w.object_pose(body)[0] > 0.09);
    }

    #[test]
    fn same_actions_same_world() {
        let run = || {
            let mut w = World::new([[-0.2, 0.01, 0.0], [0.35, 0.35, 0.0]], true);
            let b = w.add_object(block([0.0, 0.0, 0.3], 0.2, 0.8));
            for i in 0..20 {
                let t = i as f32 * 0.3;
                w.step(&[t.cos(), 0.3 * t.sin(), 0.1, 0.0, 0.0, 0.0, 0.0, 0.0]);
            }
            w.object_pose(b)
        };
        assert_eq!(run().map(f32::to_bits), run().map(f32::to_bits));
    }
}
