//! Quasi-static contact: supports, grasp, carry, release/drop and pushing.
//!
//! The robot is kinematic: each step it moves to its IK solution. Objects never move on
//! their own; they only change state through the rules here:
//!
//! - **Supports**: a free object rests on the highest support (table, plate, cube, distractor)
//!   whose footprint contains its centre; objects resting on a moved support move with it.
//! - **Grasp**: while closing, if an object lies between the two finger pads (overlapping them
//!   across and along the approach axis), the first finger to touch it pushes it towards the
//!   centre and the gripper stops at the object's width: it is then carried rigidly.
//! - **Release**: opening beyond the held width drops the object onto the support below.
//! - **Push**: a robot part (fingers, palm, links) or the carried object penetrating a free
//!   object pushes it out horizontally along the contact normal (objects pushed into others
//!   push those in turn). A contact whose normal is mostly vertical with the robot above
//!   (pressing down on something) instead blocks the robot: the TCP target is raised.
//!
//! Penetration depths and normals come from `parry3d` (f32); the simulator state is f64 and
//! is converted at this boundary.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::{Isometry as PIso, Point as PPoint, Real};
use parry3d::query;
use parry3d::shape::SharedShape;
use serde::{Deserialize, Serialize};

use crate::gripper::GripperModel;
use crate::scene::{Object, ObjectKind, Shape, Support};

/// A held object: which one, and where its centre sits in the TCP frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Grasp {
    /// Object index.
    pub object: usize,
    /// Object centre in the TCP frame (m).
    pub rel: [f64; 3],
    /// Opening at which the fingers touch it (its width along the closing axis).
    pub width: f64,
}

/// Contacts with a normal steeper than this (|n_z|) and the robot on top block instead of push.
const VERTICAL_NORMAL: Real = 0.7;
/// Largest horizontal push applied to one object per contact resolution (m).
const MAX_PUSH: f64 = 0.05;
/// Penetrations shallower than this are ignored (m).
const SLOP: f64 = 2e-4;

/// The parry shape of an object and the local frame fix (parry cylinders are y-aligned).
#[derive(Clone)]
pub struct ObjectShape {
    /// The collision shape.
    pub shape: SharedShape,
    /// Rotation applied after the object's yaw (identity, or +90° about x for cylinders).
    pub local: UnitQuaternion<f64>,
}

impl core::fmt::Debug for ObjectShape {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ObjectShape").finish_non_exhaustive()
    }
}

/// Triangular prism corner points (circumradius `r`, half height `h`), z up.
pub fn prism_points(r: f64, h: f64) -> [Point3<f64>; 6] {
    let mut pts = [Point3::origin(); 6];
    for k in 0..3 {
        let a = core::f64::consts::TAU * k as f64 / 3.0;
        pts[k] = Point3::new(r * a.cos(), r * a.sin(), -h);
        pts[k + 3] = Point3::new(r * a.cos(), r * a.sin(), h);
    }
    pts
}

impl ObjectShape {
    /// Builds the collision shape of `shape`.
    pub fn new(shape: &Shape) -> Self {
        let f = |v: f64| v as Real;
        let ident = UnitQuaternion::identity();
        match *shape {
            Shape::Cube { half } => Self {
                shape: SharedShape::cuboid(f(half), f(half), f(half)),
                local: ident,
            },
            Shape::Cuboid { half } => Self {
                shape: SharedShape::cuboid(f(half[0]), f(half[1]), f(half[2])),
                local: ident,
            },
            Shape::Cylinder {
                radius,
                half_height,
            } => Self {
                shape: SharedShape::cylinder(f(half_height), f(radius)),
                local: UnitQuaternion::from_axis_angle(
                    &Vector3::x_axis(),
                    core::f64::consts::FRAC_PI_2,
                ),
            },
            Shape::Sphere { radius } => Self {
                shape: SharedShape::ball(f(radius)),
                local: ident,
            },
            Shape::Prism {
                radius,
                half_height,
            } => {
                let pts: Vec<PPoint<Real>> = prism_points(radius, half_height)
                    .iter()
                    .map(|p| p.cast::<Real>())
                    .collect();
                let shape = SharedShape::convex_hull(&pts)
                    .unwrap_or_else(|| SharedShape::cylinder(f(half_height), f(radius)));
                Self {
                    shape,
                    local: ident,
                }
            }
        }
    }

    /// The parry pose of an object with this shape.
    pub fn pose(&self, obj: &Object) -> PIso<Real> {
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), obj.yaw) * self.local;
        Isometry3::from_parts(Translation3::new(obj.pos[0], obj.pos[1], obj.pos[2]), rot)
            .cast::<Real>()
    }
}

/// A robot part that can push objects.
#[derive(Clone)]
pub struct Pusher {
    /// Its shape.
    pub shape: SharedShape,
    /// Its world pose (parry, f32).
    pub pose: PIso<Real>,
    /// World AABB `(min, max)` (f32), for cheap rejection.
    pub aabb: ([Real; 3], [Real; 3]),
    /// Whether pressing down with it blocks the robot (fingers, palm, carried object: yes).
    pub blocks: bool,
    /// The carried object's index, if this pusher is the carried object.
    pub carried: Option<usize>,
}

impl core::fmt::Debug for Pusher {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Pusher")
            .field("aabb", &self.aabb)
            .field("blocks", &self.blocks)
            .finish_non_exhaustive()
    }
}

impl Pusher {
    /// Builds a pusher and its AABB.
    pub fn new(
        shape: SharedShape,
        pose: Isometry3<f64>,
        blocks: bool,
        carried: Option<usize>,
    ) -> Self {
        let pose = pose.cast::<Real>();
        let a = shape.compute_aabb(&pose);
        Self {
            shape,
            pose,
            aabb: (
                [a.mins.x, a.mins.y, a.mins.z],
                [a.maxs.x, a.maxs.y, a.maxs.z],
            ),
            blocks,
            carried,
        }
    }
}

/// World AABB of an object (upright shapes: footprint bounding circle, exact z).
fn object_aabb(o: &Object) -> ([Real; 3], [Real; 3]) {
    let r = o.shape.bounding_radius();
    let h = o.shape.half_height();
    (
        [
            (o.pos[0] - r) as Real,
            (o.pos[1] - r) as Real,
            (o.pos[2] - h) as Real,
        ],
        [
            (o.pos[0] + r) as Real,
            (o.pos[1] + r) as Real,
            (o.pos[2] + h) as Real,
        ],
    )
}

fn aabb_overlap(a: &([Real; 3], [Real; 3]), b: &([Real; 3], [Real; 3])) -> bool {
    (0..3).all(|i| a.0[i] <= b.1[i] && b.0[i] <= a.1[i])
}

/// Result of checking the robot against the objects.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ContactReport {
    /// Deepest downward-pressing penetration (m): how far the robot must rise.
    pub block: f64,
    /// Whether any object was pushed.
    pub pushed: bool,
    /// The objects pushed, in order.
    pub moved: Vec<usize>,
}

/// Moves object `i` (and, recursively, what rests on it) by `(dx, dy)`.
pub fn translate_with_riders(objects: &mut [Object], i: usize, dx: f64, dy: f64) {
    let mut stack = vec![i];
    let mut guard = 0;
    while let Some(k) = stack.pop() {
        guard += 1;
        if guard > objects.len() * 2 {
            break;
        }
        objects[k].pos[0] += dx;
        objects[k].pos[1] += dy;
        for (j, o) in objects.iter().enumerate() {
            if o.support == Support::Object(k) {
                stack.push(j);
            }
        }
    }
}

/// Checks every pusher against every free object. Downward-pressing contacts are reported as
/// `block` (nothing moves for them); with `apply`, the other contacts push the objects.
pub fn robot_contacts(
    pushers: &[Pusher],
    objects: &mut [Object],
    shapes: &[ObjectShape],
    held: Option<usize>,
    apply: bool,
) -> ContactReport {
    let mut report = ContactReport::default();
    // Global reject: nothing of the robot is low enough to touch any object.
    let top = objects
        .iter()
        .enumerate()
        .filter(|(i, _)| Some(*i) != held)
        .map(|(_, o)| o.top())
        .fold(f64::NEG_INFINITY, f64::max) as Real;
    for p in pushers {
        if p.aabb.0[2] > top {
            continue;
        }
        for i in 0..objects.len() {
            if Some(i) == held || p.carried == Some(i) {
                continue;
            }
            // A few iterations: a push along an EPA normal may leave a sliver of overlap.
            for _ in 0..3 {
                if !aabb_overlap(&p.aabb, &object_aabb(&objects[i])) {
                    break;
                }
                let opose = shapes[i].pose(&objects[i]);
                let c = match query::contact(&p.pose, &*p.shape, &opose, &*shapes[i].shape, 0.0) {
                    Ok(Some(c)) => c,
                    _ => break,
                };
                let depth = -(c.dist as f64);
                if depth <= SLOP {
                    break;
                }
                let n = c.normal1; // from the pusher into the object
                if p.blocks && n.z < -VERTICAL_NORMAL {
                    report.block = report.block.max(depth);
                    break;
                }
                if !apply {
                    break;
                }
                let nxy = ((n.x * n.x + n.y * n.y) as f64).sqrt();
                let (dx, dy) = if nxy > 0.3 {
                    let s = (depth / nxy + SLOP).min(MAX_PUSH);
                    (n.x as f64 / nxy * s, n.y as f64 / nxy * s)
                } else {
                    // Pushed from below or straight on: away from the pusher's centre.
                    let px = p.pose.translation.vector;
                    let mut d = [
                        objects[i].pos[0] - px.x as f64,
                        objects[i].pos[1] - px.y as f64,
                    ];
                    let l = (d[0] * d[0] + d[1] * d[1]).sqrt();
                    if l < 1e-9 {
                        d = [1.0, 0.0];
                    } else {
                        d = [d[0] / l, d[1] / l];
                    }
                    let s = (depth + SLOP).min(MAX_PUSH);
                    (d[0] * s, d[1] * s)
                };
                translate_with_riders(objects, i, dx, dy);
                report.pushed = true;
                if !report.moved.contains(&i) {
                    report.moved.push(i);
                }
            }
        }
    }
    report
}

/// Resolves overlaps between free objects after pushes or a drop: the object in `moved`
/// pushes the others out horizontally (and they push further ones), a few passes.
pub fn resolve_object_overlaps(
    objects: &mut [Object],
    shapes: &[ObjectShape],
    held: Option<usize>,
    moved: &mut Vec<usize>,
) {
    let n = objects.len();
    let mut pass = 0;
    while !moved.is_empty() && pass < 4 {
        pass += 1;
        let current = core::mem::take(moved);
        for &i in &current {
            for j in 0..n {
                if i == j || Some(j) == held || Some(i) == held {
                    continue;
                }
                // Stacked pairs touch by design.
                if objects[i].support == Support::Object(j)
                    || objects[j].support == Support::Object(i)
                {
                    continue;
                }
                if !aabb_overlap(&object_aabb(&objects[i]), &object_aabb(&objects[j])) {
                    continue;
                }
                let c = match query::contact(
                    &shapes[i].pose(&objects[i]),
                    &*shapes[i].shape,
                    &shapes[j].pose(&objects[j]),
                    &*shapes[j].shape,
                    0.0,
                ) {
                    Ok(Some(c)) => c,
                    _ => continue,
                };
                let depth = -(c.dist as f64);
                if depth <= SLOP {
                    continue;
                }
                let nv = c.normal1;
                let nxy = ((nv.x * nv.x + nv.y * nv.y) as f64).sqrt();
                let (mut dx, mut dy) = if nxy > 0.3 {
                    (nv.x as f64 / nxy, nv.y as f64 / nxy)
                } else {
                    let d = [
                        objects[j].pos[0] - objects[i].pos[0],
                        objects[j].pos[1] - objects[i].pos[1],
                    ];
                    let l = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
                    (d[0] / l, d[1] / l)
                };
                let s = if nxy > 0.3 { depth / nxy } else { depth } + SLOP;
                let s = s.min(MAX_PUSH);
                dx *= s;
                dy *= s;
                translate_with_riders(objects, j, dx, dy);
                if !moved.contains(&j) {
                    moved.push(j);
                }
            }
        }
        for &i in &current {
            settle(objects, i, held);
        }
    }
}

/// Puts free object `i` onto the highest support under its centre (a plate, cube or
/// distractor whose top is not above `i`'s bottom, else the table).
pub fn settle(objects: &mut [Object], i: usize, held: Option<usize>) {
    if Some(i) == held {
        return;
    }
    let (x, y) = (objects[i].pos[0], objects[i].pos[1]);
    let bottom = objects[i].bottom();
    let mut best: Option<(usize, f64)> = None;
    for (j, o) in objects.iter().enumerate() {
        if j == i || Some(j) == held || o.support == Support::Object(i) {
            continue;
        }
        let t = o.top();
        if t <= bottom + 0.005
            && o.footprint_contains(x, y, 0.0)
            && best.is_none_or(|(_, bt)| t > bt)
        {
            best = Some((j, t));
        }
    }
    let h = objects[i].shape.half_height();
    let (support, z) = match best {
        Some((j, t)) => (Support::Object(j), t + h),
        None => (Support::Table, h),
    };
    let dz = z - objects[i].pos[2];
    objects[i].pos[2] = z;
    objects[i].support = support;
    // Anything resting on it follows vertically.
    if dz.abs() > 1e-12 {
        let riders: Vec<usize> = (0..objects.len())
            .filter(|&j| objects[j].support == Support::Object(i))
            .collect();
        for j in riders {
            objects[j].pos[2] += dz;
        }
    }
}

/// Re-settles every free object whose support no longer holds it (its centre left the
/// support's footprint, or the support is now held).
pub fn settle_all(objects: &mut [Object], held: Option<usize>) {
    for i in 0..objects.len() {
        if Some(i) == held {
            continue;
        }
        let stale = match objects[i].support {
            Support::Table => false,
            Support::Held => true,
            Support::Object(j) => {
                Some(j) == held
                    || !objects[j].footprint_contains(objects[i].pos[0], objects[i].pos[1], 0.0)
            }
        };
        if stale {
            settle(objects, i, held);
        }
    }
}

/// The gripper's closing geometry at one instant (TCP frame: z approach, y closing).
#[derive(Debug, Clone, Copy)]
pub struct GraspGeometry {
    /// TCP pose.
    pub tcp: Isometry3<f64>,
    /// Pad half extents (x across, y thickness, z along the approach).
    pub pad_half: Vector3<f64>,
    /// Pad centre offset along the approach axis from the TCP.
    pub pad_offset: f64,
}

/// An object between the pads: its centre in the TCP frame and half width along the
/// closing axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BetweenPads {
    /// Object index.
    pub object: usize,
    /// Centre in the TCP frame.
    pub local: Vector3<f64>,
    /// Half extent along the closing axis.
    pub half_width: f64,
}

/// Objects the closing fingers would meet: overlapping the pads across (x) and along the
/// approach (z) by at least `min_overlap`, and inside the current opening.
pub fn objects_between_pads(
    g: &GraspGeometry,
    opening: f64,
    objects: &[Object],
    min_overlap: f64,
) -> Vec<BetweenPads> {
    let inv = g.tcp.inverse();
    let y_axis = g.tcp.rotation * Vector3::y();
    let x_axis = g.tcp.rotation * Vector3::x();
    let yn = (y_axis.x * y_axis.x + y_axis.y * y_axis.y).sqrt().max(1e-9);
    let xn = (x_axis.x * x_axis.x + x_axis.y * x_axis.y).sqrt().max(1e-9);
    let ydir = [y_axis.x / yn, y_axis.y / yn];
    let xdir = [x_axis.x / xn, x_axis.y / xn];
    // Pad vertical extent in world z (the approach axis points down).
    let pad_centre = g.tcp * Point3::new(0.0, 0.0, g.pad_offset);
    let pad_lo = pad_centre.z - g.pad_half.z;
    let pad_hi = pad_centre.z + g.pad_half.z;
    let mut out = Vec::new();
    for (i, o) in objects.iter().enumerate() {
        let local = inv * Point3::new(o.pos[0], o.pos[1], o.pos[2]);
        let hw = o.shape.extent_along(o.yaw, ydir);
        let hx = o.shape.extent_along(o.yaw, xdir);
        let across = g.pad_half.x + hx - local.x.abs();
        let along = pad_hi.min(o.top()) - pad_lo.max(o.bottom());
        let inside = local.y.abs() + hw <= opening / 2.0 + 1e-6;
        if across >= min_overlap && along >= min_overlap && inside {
            out.push(BetweenPads {
                object: i,
                local: local.coords,
                half_width: hw,
            });
        }
    }
    out
}

/// The gripper model's pad geometry for a TCP pose.
pub fn grasp_geometry(gripper: &GripperModel, tcp: Isometry3<f64>) -> GraspGeometry {
    GraspGeometry {
        tcp,
        pad_half: gripper.pad_half_extents,
        pad_offset: gripper.pad_depth - gripper.tcp_depth,
    }
}

/// Whether an object kind can be grasped.
pub fn graspable(kind: ObjectKind) -> bool {
    kind == ObjectKind::Cube
}

/// Moves the held object with the TCP: it is carried rigidly at its grasp offset.
pub fn carry(objects: &mut [Object], grasp: &Grasp, tcp: &Isometry3<f64>) {
    let pos = tcp * Point3::new(grasp.rel[0], grasp.rel[1], grasp.rel[2]);
    objects[grasp.object].pos = [pos.x, pos.y, pos.z];
}

/// What one control step did to the fingers: the opening after it, what they hold, and the
/// object they moved, if any (shifted while closing on it, stopped at by an ungraspable
/// object, or dropped), which must then be separated from the others.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerStep {
    /// Distance between the pads' inner faces after the step (m).
    pub opening: f64,
    /// The held object after the step.
    pub grasp: Option<Grasp>,
    /// The object the fingers moved or let go of.
    pub moved: Option<usize>,
}

/// One step of the gripper at the TCP pose `tcp` (the arm has moved, the carried object
/// with it): `close` narrows the opening by one step, and the first finger to reach an
/// object between the pads pushes it towards the centre; a graspable object the fingers
/// close on is held, anything else stops them. Opening widens by one step and drops the
/// held object once the fingers clear it.
pub fn gripper_step(
    gripper: &GripperModel,
    objects: &mut [Object],
    tcp: Isometry3<f64>,
    grasp: Option<Grasp>,
    opening: f64,
    close: bool,
    dt: f64,
) -> FingerStep {
    let step_len = gripper.opening_step(dt);
    if !close {
        let opening = (opening + step_len).min(gripper.max_opening);
        return match grasp {
            Some(g) if opening > g.width + 0.002 => {
                objects[g.object].support = Support::Table;
                settle(objects, g.object, None);
                FingerStep {
                    opening,
                    grasp: None,
                    moved: Some(g.object),
                }
            }
            _ => FingerStep {
                opening,
                grasp,
                moved: None,
            },
        };
    }
    if let Some(g) = grasp {
        return FingerStep {
            opening: g.width,
            grasp,
            moved: None,
        };
    }
    let new_open = (opening - step_len).max(gripper.min_opening);
    let geom = grasp_geometry(gripper, tcp);
    // The candidate reaching furthest out along the closing axis is touched first.
    let first = objects_between_pads(&geom, opening, objects, 0.008)
        .into_iter()
        .filter(|c| objects[c.object].kind != ObjectKind::Plate)
        .max_by(|x, y| {
            (x.local.y.abs() + x.half_width).total_cmp(&(y.local.y.abs() + y.half_width))
        });
    let mut out = FingerStep {
        opening: new_open,
        grasp: None,
        moved: None,
    };
    let Some(c) = first.filter(|c| new_open / 2.0 < c.local.y.abs() + c.half_width) else {
        // Nothing between the pads reaches a finger yet.
        return out;
    };
    let closed = new_open <= 2.0 * c.half_width + 1e-9;
    let y_to = if closed {
        0.0
    } else {
        c.local.y.signum() * (new_open / 2.0 - c.half_width)
    };
    let shift = tcp.rotation * Vector3::new(0.0, y_to - c.local.y, 0.0);
    translate_with_riders(objects, c.object, shift.x, shift.y);
    if closed {
        // The fingers stop at the object's width, holding it or not.
        out.opening = 2.0 * c.half_width;
    }
    if closed && graspable(objects[c.object].kind) {
        let o = &mut objects[c.object];
        let rel = tcp.inverse() * Point3::new(o.pos[0], o.pos[1], o.pos[2]);
        o.support = Support::Held;
        out.grasp = Some(Grasp {
            object: c.object,
            rel: [rel.x, rel.y, rel.z],
            width: out.opening,
        });
    } else {
        out.moved = Some(c.object);
    }
    out
}

/// After a step's pushes, grasp and drop: re-settles what lost its support, separates the
/// objects in `moved` from the others and puts every free object on its support.
pub fn settle_after_step(
    objects: &mut [Object],
    shapes: &[ObjectShape],
    held: Option<usize>,
    moved: &mut Vec<usize>,
) {
    settle_all(objects, held);
    resolve_object_overlaps(objects, shapes, held, moved);
    for i in 0..objects.len() {
        if Some(i) != held {
            settle(objects, i, held);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Object, ObjectKind, Shape, Support};

    fn cube(x: f64, y: f64, z: f64) -> Object {
        Object {
            kind: ObjectKind::Cube,
            shape: Shape::Cube { half: 0.02 },
            colour: [0; 3],
            pos: [x, y, z],
            yaw: 0.0,
            start_pos: [x, y, z],
            support: Support::Table,
            seg_id: 32,
        }
    }

    fn plate(x: f64, y: f64) -> Object {
        Object {
            kind: ObjectKind::Plate,
            shape: Shape::Cylinder {
                radius: 0.05,
                half_height: 0.006,
            },
            colour: [0; 3],
            pos: [x, y, 0.006],
            yaw: 0.0,
            start_pos: [x, y, 0.006],
            support: Support::Table,
            seg_id: 33,
        }
    }

    #[test]
    fn drop_lands_on_highest_support() {
        let mut objs = vec![cube(0.4, 0.0, 0.3), plate(0.4, 0.0)];
        settle(&mut objs, 0, None);
        assert_eq!(objs[0].support, Support::Object(1));
        assert!((objs[0].pos[2] - (0.012 + 0.02)).abs() < 1e-12);
        // Off the plate: the table.
        objs[0].pos = [0.6, 0.0, 0.3];
        settle(&mut objs, 0, None);
        assert_eq!(objs[0].support, Support::Table);
        assert!((objs[0].pos[2] - 0.02).abs() < 1e-12);
    }

    #[test]
    fn pad_pushes_cube_sideways_and_blocks_from_above() {
        let mut objs = vec![cube(0.4, 0.0, 0.02)];
        let shapes: Vec<ObjectShape> = objs.iter().map(|o| ObjectShape::new(&o.shape)).collect();
        // A 1 cm wide pad 5 mm into the cube's -x face, at the cube's height.
        let pad = SharedShape::cuboid(0.005, 0.02, 0.02);
        let p = Pusher::new(
            pad.clone(),
            Isometry3::translation(0.4 - 0.02 - 0.005 + 0.005, 0.0, 0.02),
            true,
            None,
        );
        let r = robot_contacts(&[p], &mut objs, &shapes, None, true);
        assert!(r.pushed);
        assert!(objs[0].pos[0] > 0.4 + 0.004, "{:?}", objs[0].pos);
        assert!(objs[0].pos[1].abs() < 1e-6);
        // Pressing from above blocks: nothing moves.
        let before = objs[0].pos;
        let p = Pusher::new(
            pad,
            Isometry3::translation(before[0], before[1], 0.04 + 0.02 - 0.004),
            true,
            None,
        );
        let r = robot_contacts(&[p], &mut objs, &shapes, None, true);
        assert!((r.block - 0.004).abs() < 1e-4, "{r:?}");
        assert_eq!(objs[0].pos, before);
    }

    #[test]
    fn closing_fingers_centre_and_hold_a_cube_stop_at_a_distractor_and_drop_on_opening() {
        let g = GripperModel::franka_hand();
        // Approach axis down, the pads at the cube's height, the cube 12 mm off centre: the
        // first step's closing finger reaches it.
        let tcp = Isometry3::from_parts(
            Translation3::new(0.4, 0.0, 0.02),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::PI),
        );
        let mut objs = vec![cube(0.4, 0.012, 0.02)];
        let (mut opening, mut grasp) = (g.max_opening, None);
        let mut moved = Vec::new();
        for _ in 0..4 {
            let f = gripper_step(&g, &mut objs, tcp, grasp, opening, true, 0.05);
            (opening, grasp) = (f.opening, f.grasp);
            moved.extend(f.moved);
        }
        let held = grasp.expect("the cube is held");
        assert_eq!(held.object, 0);
        assert!((opening - 0.04).abs() < 1e-12 && (held.width - 0.04).abs() < 1e-12);
        assert!(objs[0].pos[1].abs() < 1e-9, "centred: {:?}", objs[0].pos);
        assert_eq!(objs[0].support, Support::Held);
        // Pushed on the way in (to be separated from others), not once it is held.
        assert_eq!(moved, vec![0]);
        // Opening past the held width lets go: it lands on the table.
        objs[0].pos[2] = 0.05;
        let f = gripper_step(&g, &mut objs, tcp, grasp, opening, false, 0.05);
        assert_eq!((f.grasp, f.moved), (None, Some(0)));
        assert_eq!(objs[0].support, Support::Table);
        assert!((objs[0].pos[2] - 0.02).abs() < 1e-12);
        // A distractor stops the fingers at its width and is not held.
        let mut objs = vec![cube(0.4, 0.0, 0.02)];
        objs[0].kind = ObjectKind::Distractor;
        let (mut opening, mut grasp) = (g.max_opening, None);
        for _ in 0..4 {
            let f = gripper_step(&g, &mut objs, tcp, grasp, opening, true, 0.05);
            (opening, grasp) = (f.opening, f.grasp);
        }
        assert_eq!(grasp, None);
        assert!((opening - 0.04).abs() < 1e-12, "{opening}");
    }

    #[test]
    fn pushed_cube_pushes_neighbour_and_riders_follow() {
        let mut objs = vec![
            cube(0.4, 0.0, 0.02),
            cube(0.43, 0.0, 0.02),
            plate(0.6, 0.0),
            cube(0.6, 0.0, 0.032),
        ];
        objs[3].support = Support::Object(2);
        let shapes: Vec<ObjectShape> = objs.iter().map(|o| ObjectShape::new(&o.shape)).collect();
        let mut moved = vec![0];
        resolve_object_overlaps(&mut objs, &shapes, None, &mut moved);
        assert!(objs[1].pos[0] >= 0.44 - 1e-4, "{:?}", objs[1].pos);
        translate_with_riders(&mut objs, 2, 0.01, 0.0);
        assert!((objs[3].pos[0] - 0.61).abs() < 1e-12);
    }
}
