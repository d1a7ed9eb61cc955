//! Vertical-axis hinged doors (door in a frame, fridge, microwave): geometry, the body's MJCF,
//! and the two expert manoeuvres, pushing a door shut on its front face and pulling it open
//! by grasping its handle bar from the front, both along the hinge's arc.
//!
//! Base frame: the door's front faces -x (towards the robot at yaw 0); the hinge line is at
//! `hinge` (x, y; z from 0), on the door's +y edge; the door extends along -y by `width`.
//! The joint's positive direction (axis -z) swings the free edge towards -x: 0 is closed.

use nalgebra::Vector3;

use super::parts::{Axis, bx, hinge, inertial, sleeve};
use super::plan::{Plan, top_down_for_turn, yaw_of};
use crate::sim::{Pose, Pose2, geom};

/// Door half-thickness.
pub const HALF_T: f64 = 0.01;
/// Handle bar: distance of its centre from the front face, and its radius.
pub const BAR_OFF: f64 = 0.024;
pub const BAR_R: f64 = 0.009;
/// How far above a door's top the closed hand passes on its way to push it.
pub const CLEAR: f64 = 0.12;
/// The closed fingers' half-thickness along the hand's x axis (pads + finger box).
pub const FINGER_HALF: f64 = 0.0085;

/// How far below horizontal the hand points when it grasps a door's handle at height `z`
/// (rad): nearly level at a fridge's handle, steeper at a microwave's low one, where a level
/// hand would bring the forearm down to the table.
pub fn grasp_pitch(z: f64) -> f64 {
    (1.2 - 2.0 * z).clamp(0.4, 1.1)
}

#[derive(Clone, Copy, Debug)]
pub struct Door {
    pub name: &'static str,
    /// Hinge line position (x, y) in the base frame.
    pub hinge: [f64; 2],
    pub width: f64,
    /// Bottom and top of the door panel (m above the table).
    pub z: (f64, f64),
    /// Handle bar's vertical extent, if the door has one (a bar on standoffs at both ends).
    pub handle: Option<(f64, f64)>,
    /// Opening limit (rad).
    pub max: f64,
    pub damping: f64,
}

impl Door {
    pub fn joint(&self) -> String {
        format!("{}_hinge", self.name)
    }

    /// The door's body (at the hinge line), its hinge joint, panel and handle.
    pub fn xml(&self) -> String {
        let [hx, hy] = self.hinge;
        let (z0, z1) = self.z;
        let w = self.width;
        let zc = 0.5 * (z0 + z1);
        let mut s = format!("<body name=\"{}\" pos=\"{hx:.5} {hy:.5} 0\">\n", self.name);
        s += &inertial([0.0, -w / 2.0, zc], 1.0, [HALF_T, w / 2.0, 0.5 * (z1 - z0)]);
        s += &hinge(&self.joint(), [0.0, 0.0, -1.0], (0.0, self.max), self.damping);
        s += &bx(
            &format!("{}_panel", self.name),
            [0.0, -w / 2.0, zc],
            [HALF_T, w / 2.0 - 0.002, 0.5 * (z1 - z0)],
            "obj",
        );
        if let Some((b0, b1)) = self.handle {
            // A closed handle: a bar on two standoffs, one at each end, so it must be grasped
            // (closed fingers around it) to pull the door; the bar is a sleeve turning on its
            // axle, so a grip on it stays put while the door swings.
            let y = -w + 0.04;
            let x = -HALF_T - BAR_OFF;
            s += &sleeve(
                &format!("{}_bar", self.name),
                &format!("{}_bar_sleeve", self.name),
                [x, y, 0.5 * (b0 + b1)],
                Axis::Z,
                0.5 * (b1 - b0),
                BAR_R,
                r#"mass="0.05" diaginertia="1e-4 1e-4 2e-6""#,
            );
            for (k, z) in [(0, b0 + 0.008), (1, b1 - 0.008)] {
                s += &bx(
                    &format!("{}_standoff{k}", self.name),
                    [-HALF_T - BAR_OFF / 2.0, y, z],
                    [BAR_OFF / 2.0, 0.008, 0.008],
                    "handle",
                );
            }
        }
        s += "</body>\n";
        s
    }

    /// Unit vector from the hinge along the panel at opening angle `th` (base frame).
    fn along(th: f64) -> [f64; 3] {
        [-th.sin(), -th.cos(), 0.0]
    }

    /// Outward normal of the front face at angle `th` (base frame).
    fn normal(th: f64) -> [f64; 3] {
        [-th.cos(), th.sin(), 0.0]
    }

    /// World point at distance `r` from the hinge along the panel, `off` out of the front face
    /// (from the panel's mid-plane), at height `z`, when the door is at `th`.
    fn point(&self, base: &Pose2, th: f64, r: f64, off: f64, z: f64) -> Vector3<f64> {
        let a = Self::along(th);
        let n = Self::normal(th);
        let local = [self.hinge[0] + r * a[0] + off * n[0], self.hinge[1] + r * a[1] + off * n[1], z];
        base.point(local)
    }

    /// The top-down tcp orientation with the hand's x axis along the front normal.
    /// `turn` is the yaw change about world z still to come (an arc), so the grip is chosen
    /// to keep the wrist in range throughout.
    fn facing(base: &Pose2, th: f64, turn: f64, at: &Vector3<f64>) -> nalgebra::Matrix3<f64> {
        top_down_for_turn(yaw_of(&base.dir(Self::normal(th))), turn, at)
    }

    /// Pushes the door from `th` (its current angle) towards closed by `sweep` rad: the closed
    /// fingers come down beside the front face near the free edge, just below the top, and
    /// follow the hinge's arc.
    pub fn push_closed(&self, plan: &mut Plan, base: &Pose2, th: f64, sweep: f64) {
        let r = 0.6 * self.width;
        let z = self.z.1 - 0.03;
        let rot = Self::facing(base, th, sweep, &self.point(base, th, r, 0.0, z));
        let touch = HALF_T + FINGER_HALF + 0.004;
        plan.move_to(Pose { pos: self.point(base, th, r, 0.09, self.z.1 + CLEAR), rot });
        plan.move_to(Pose { pos: self.point(base, th, r, 0.09, z), rot });
        plan.move_to(Pose { pos: self.point(base, th, r, touch, z), rot });
        let h = base.point([self.hinge[0], self.hinge[1], 0.0]);
        plan.arc(h, Vector3::z(), sweep);
        let up = plan.at.pos + Vector3::new(0.0, 0.0, 0.12);
        plan.move_pos(up);
    }

    /// The handle bar's centre (world) when the door is at `th`.
    pub fn bar_center(&self, base: &Pose2, th: f64) -> Vector3<f64> {
        let (b0, b1) = self.handle.unwrap_or((self.z.0, self.z.1));
        self.point(base, th, self.width - 0.04, HALF_T + BAR_OFF, 0.5 * (b0 + b1))
    }

    /// Pulls the door open from closed by `sweep` rad: the open hand comes at the handle from
    /// the front, pitched [`grasp_pitch`] below horizontal (fingers closing horizontally
    /// round the vertical bar), grasps it, and carries it along the hinge's arc; then lets go
    /// and backs away.
    pub fn grasp_open(&self, plan: &mut Plan, base: &Pose2, sweep: f64) {
        let bar = self.bar_center(base, 0.0);
        let rot = geom::pitched(yaw_of(&-base.dir(Self::normal(0.0))), grasp_pitch(bar.z));
        let into = Vector3::from(rot.column(2));
        plan.grip(1.0, 2);
        // Turn the hand first, well clear of the door, then approach along the tool axis: the
        // controller tracks a pure translation far better than a turn and a long move at once.
        plan.move_to(Pose { pos: bar - into * 0.2 + Vector3::new(0.0, 0.0, 0.04), rot });
        plan.hold(4);
        plan.move_to(Pose { pos: bar - into * 0.1, rot });
        plan.hold(4);
        // The last 10 cm at half speed, then let the arm settle round the bar before closing.
        plan.move_in(Pose { pos: bar - into * 0.002, rot }, 20);
        plan.hold(8);
        plan.grip(0.0, 10);
        let h = base.point([self.hinge[0], self.hinge[1], 0.0]);
        // The hand keeps its orientation; the sleeve turns in the grip. (Turning the hand with
        // the door, wholly or in part, lost the grip or the reach far more often.)
        plan.arc_with(h, -Vector3::z(), sweep, 0.0, super::plan::CARRY_STEP_M);
        plan.hold(3);
        plan.grip(1.0, 8);
        let out = base.dir(Self::normal(sweep));
        let at = plan.at.pos;
        plan.move_pos(at + out * 0.1);
        plan.move_pos(at + out * 0.1 + Vector3::new(0.0, 0.0, 0.1));
    }

    /// What the open-topped hook the handle once was allowed: the closed fingers come down
    /// between the face and the bar and press the bar along the hinge's arc. With a closed
    /// handle this opens nothing (a test shows it); no expert uses it.
    pub fn hook_open(&self, plan: &mut Plan, base: &Pose2, sweep: f64) {
        let Some((_, b1)) = self.handle else { return };
        let r = self.width - 0.04;
        let z = b1 - 0.03;
        let rot = Self::facing(base, 0.0, -sweep, &self.point(base, 0.0, r, 0.0, z));
        let gap = HALF_T + 0.5 * (BAR_OFF - BAR_R);
        let press = HALF_T + BAR_OFF - BAR_R - FINGER_HALF + 0.004;
        plan.grip(0.0, 6);
        plan.move_to(Pose { pos: self.point(base, 0.0, r, gap, b1 + 0.1), rot });
        plan.move_to(Pose { pos: self.point(base, 0.0, r, gap, z), rot });
        plan.move_to(Pose { pos: self.point(base, 0.0, r, press, z), rot });
        let h = base.point([self.hinge[0], self.hinge[1], 0.0]);
        plan.arc(h, -Vector3::z(), sweep);
    }
}
