//! Scripted-expert plans: waypoints turned into one action per control step, with eased
//! straight-line moves, arcs about hinge axes, and gripper changes. The plan is made once at
//! reset from the simulated state (object poses, joint angles) and executed through the same
//! controller as every policy.

use nalgebra::{Matrix3, Vector3};

use crate::sim::{Action, Pose, geom};

/// Largest tcp travel per control step of a move (m; 0.2 m/s at 20 Hz).
pub const STEP_M: f64 = 0.01;
/// Lowest height (m) at which a grasp approaches its object from above.
pub const TRAVEL_Z: f64 = 0.28;
/// Largest tcp travel per control step while carrying a door or panel by its handle (m).
pub const CARRY_STEP_M: f64 = 0.004;
/// Largest tcp rotation per control step (rad).
pub const STEP_RAD: f64 = 0.05;

/// An expert's plan under construction: the actions so far and where they end.
#[derive(Clone, Debug)]
pub struct Plan {
    pub actions: Vec<Action>,
    pub at: Pose,
    pub grip: f64,
}

impl Plan {
    pub fn new(start: Pose, grip: f64) -> Plan {
        Plan { actions: Vec::new(), at: start, grip }
    }

    fn push(&mut self, pose: Pose) {
        self.at = pose;
        self.actions.push(Action { pose, gripper: self.grip });
    }

    /// An eased straight move to `to` (position and slerped rotation) at the plan's speed.
    pub fn move_to(&mut self, to: Pose) -> &mut Self {
        let d = (to.pos - self.at.pos).norm();
        let r = geom::rot_error(&to.rot, &self.at.rot).norm();
        let steps = ((d / STEP_M).max(r / STEP_RAD).ceil() as usize).max(3);
        self.move_in(to, steps)
    }

    /// An eased straight move to `to` in exactly `steps` control steps.
    pub fn move_in(&mut self, to: Pose, steps: usize) -> &mut Self {
        let from = self.at;
        for k in 1..=steps {
            let s = geom::ease(k as f64 / steps as f64);
            self.push(Pose {
                pos: from.pos + (to.pos - from.pos) * s,
                rot: geom::slerp(&from.rot, &to.rot, s),
            });
        }
        self
    }

    /// A move to `pos` keeping the rotation.
    pub fn move_pos(&mut self, pos: Vector3<f64>) -> &mut Self {
        let rot = self.at.rot;
        self.move_to(Pose { pos, rot })
    }

    /// Rotates the tcp pose (position and orientation) about the line through `center` along
    /// `axis` by `angle` radians, at constant angular speed (eased at both ends).
    pub fn arc(&mut self, center: Vector3<f64>, axis: Vector3<f64>, angle: f64) -> &mut Self {
        self.arc_with(center, axis, angle, 1.0, STEP_M)
    }

    /// Moves the tcp's position along the circle about the line through `center` along `axis`
    /// by `angle` radians, keeping its orientation (pushing a lid or flap along its arc).
    pub fn arc_pos(&mut self, center: Vector3<f64>, axis: Vector3<f64>, angle: f64) -> &mut Self {
        self.arc_with(center, axis, angle, 0.0, STEP_M)
    }

    /// Moves the tcp along the circle about the line through `center` along `axis` by `angle`
    /// radians, turning its orientation by `spin` x `angle` about the same axis (1: as if
    /// fixed to the door, [`Plan::arc`]; 0: keeping it, [`Plan::arc_pos`]), at most `step_m`
    /// of travel per control step (carrying a heavy door, the servos' lag at full speed pulls
    /// the fingers off its handle: [`CARRY_STEP_M`]).
    pub fn arc_with(
        &mut self,
        center: Vector3<f64>,
        axis: Vector3<f64>,
        angle: f64,
        spin: f64,
        step_m: f64,
    ) -> &mut Self {
        let from = self.at;
        let radius = (from.pos - center).cross(&axis.normalize()).norm();
        let steps =
            ((radius * angle.abs() / step_m).max(spin.abs() * angle.abs() / STEP_RAD).ceil() as usize).max(4);
        for k in 1..=steps {
            let a = angle * geom::ease(k as f64 / steps as f64);
            let r: Matrix3<f64> = geom::rot_axis(&axis, a);
            let turn: Matrix3<f64> = geom::rot_axis(&axis, a * spin);
            self.push(Pose { pos: center + r * (from.pos - center), rot: turn * from.rot });
        }
        self
    }

    /// Sets the gripper and holds the pose for `steps` control steps while it moves.
    pub fn grip(&mut self, value: f64, steps: usize) -> &mut Self {
        self.grip = value;
        let at = self.at;
        for _ in 0..steps {
            self.push(at);
        }
        self
    }

    /// A top-down grasp at `pos` with the hand's x axis at `yaw`: open, over it (`clear` m
    /// above it, and at least [`TRAVEL_Z`] high, so the approach clears the scene), down,
    /// close.
    pub fn grasp_top(&mut self, pos: Vector3<f64>, yaw: f64, clear: f64) -> &mut Self {
        let rot = top_down(yaw);
        self.grip(1.0, 2);
        let over = Vector3::new(pos.x, pos.y, (pos.z + clear).max(TRAVEL_Z));
        self.move_to(Pose { pos: over, rot });
        self.move_to(Pose { pos, rot });
        // The arm lags the plan by a few steps: let it arrive before closing.
        self.hold(4);
        self.grip(0.0, 10)
    }

    /// Carries what is held: up to `lift_z`, across to above `place`, down to `place`, then
    /// lets go and goes up by `up`.
    pub fn carry_to(&mut self, lift_z: f64, place: Vector3<f64>, yaw: f64, up: f64) -> &mut Self {
        let rot = top_down(yaw);
        let p = self.at.pos;
        self.move_to(Pose { pos: Vector3::new(p.x, p.y, lift_z), rot: self.at.rot });
        self.move_to(Pose { pos: Vector3::new(place.x, place.y, lift_z), rot });
        self.move_to(Pose { pos: place, rot });
        self.hold(2);
        self.release_up(up)
    }

    /// Opens the gripper and goes straight up by `up` m.
    pub fn release_up(&mut self, up: f64) -> &mut Self {
        self.grip(1.0, 8);
        let p = self.at.pos + Vector3::new(0.0, 0.0, up);
        self.move_pos(p)
    }

    /// Holds the pose for `steps` control steps.
    pub fn hold(&mut self, steps: usize) -> &mut Self {
        let g = self.grip;
        self.grip(g, steps)
    }
}

/// The top-down tcp orientation with the hand's x axis at `yaw`, taken modulo pi into
/// (-pi/2, pi/2] (the Franka Hand is symmetric under a half turn), so the wrist stays in range.
pub fn top_down(yaw: f64) -> Matrix3<f64> {
    geom::top_down(wrap_half(yaw))
}

/// The top-down orientation at `yaw` (or the same grip turned by a multiple of pi) from which
/// turning by `delta` about world z keeps joint 7 nearest the middle of its range throughout,
/// so a long arc at `at` stays reachable. With the tcp pointing down, joint 7 is about
/// atan2(y, x) + pi/4 - yaw (joint 1 faces the tcp; the hand is mounted at -pi/4).
pub fn top_down_for_turn(yaw: f64, delta: f64, at: &Vector3<f64>) -> Matrix3<f64> {
    let pi = std::f64::consts::PI;
    let centre = at.y.atan2(at.x) + pi / 4.0;
    let y = wrap_half(yaw);
    let best = [y - pi, y, y + pi]
        .into_iter()
        .min_by(|a, b| {
            let ca = (a - centre).abs().max((a + delta - centre).abs());
            let cb = (b - centre).abs().max((b + delta - centre).abs());
            ca.total_cmp(&cb)
        })
        .unwrap_or(y);
    geom::top_down(best)
}

/// `yaw` modulo pi, into (-pi/2, pi/2].
pub fn wrap_half(yaw: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let mut y = yaw.rem_euclid(pi);
    if y > pi / 2.0 {
        y -= pi;
    }
    y
}

/// The yaw of a horizontal direction.
pub fn yaw_of(v: &Vector3<f64>) -> f64 {
    v.y.atan2(v.x)
}
