//! Actions and the end-effector controller.
//!
//! An action is PointFlowMatch's: an absolute target pose of the tool centre point (`tcp`
//! site) — xyz and the 6-D rotation (first two columns of its rotation matrix) — and a
//! gripper command in [0, 1] (1 = open), 10 numbers. Once per control step the controller
//! solves inverse kinematics for the target by damped least squares on MuJoCo's site
//! Jacobian (a few Gauss-Newton iterations on a scratch copy of the state, with a null-space
//! pull towards the home posture), limits each joint's change to [`MAX_JOINT_STEP`] (Franka's
//! datasheet speed limits over 50 ms) and the joint ranges, and hands the joint targets to the
//! position actuators. The gripper is binary, as RLBench's: a command of at least
//! [`GRIPPER_THRESHOLD`] opens the fingers fully (0.04 m each), anything below closes them.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use super::geom;

/// Numbers in an action.
pub const ACTION_DIM: usize = 10;
/// Largest change of each joint target per control step (rad): Franka's datasheet limits
/// (2.175 rad/s for joints 1-4, 2.61 rad/s for joints 5-7) times the 0.05 s control step.
pub const MAX_JOINT_STEP: [f64; 7] = [0.10875, 0.10875, 0.10875, 0.10875, 0.1305, 0.1305, 0.1305];
/// Gripper commands at or above this open the gripper; below it, close it (RLBench's
/// discrete gripper; PointFlowMatch's predicted gripper value is compared with the same 0.5).
pub const GRIPPER_THRESHOLD: f64 = 0.5;

/// The finger target (m, each finger) for a gripper command: fully open, or 1.5 cm past
/// closed (the joint stops at 0), so a closed grip presses with up to the actuator's 35 N.
pub fn finger_target(command: f64) -> f64 {
    if command >= GRIPPER_THRESHOLD { 0.04 } else { -0.015 }
}
/// Damping of the least-squares solve (m / rad).
pub const DAMPING: f64 = 0.03;
/// Gauss-Newton iterations per control step.
pub const IK_ITERATIONS: usize = 6;
/// Gain of the null-space pull towards the home posture, per iteration.
pub const NULLSPACE_GAIN: f64 = 0.05;

/// A pose of the tcp: position and rotation in the world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub pos: Vector3<f64>,
    pub rot: Matrix3<f64>,
}

/// A 10-D action: target tcp pose and gripper command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Action {
    pub pose: Pose,
    /// 1 = open, 0 = closed; thresholded at [`GRIPPER_THRESHOLD`].
    pub gripper: f64,
}

impl Action {
    pub fn to_array(&self) -> [f64; ACTION_DIM] {
        let r = geom::rot6d(&self.pose.rot);
        let p = self.pose.pos;
        [p.x, p.y, p.z, r[0], r[1], r[2], r[3], r[4], r[5], self.gripper]
    }
    /// Reads an action; the rotation is orthonormalised, the gripper clamped to [0, 1] and
    /// non-finite numbers replaced (position by `fallback`'s, gripper by 1).
    pub fn from_slice(v: &[f64], fallback: &Pose) -> Action {
        let mut pos = Vector3::new(v[0], v[1], v[2]);
        if !pos.iter().all(|x| x.is_finite()) {
            pos = fallback.pos;
        }
        let rot =
            if v[3..9].iter().all(|x| x.is_finite()) { geom::from_rot6d(&v[3..9]) } else { fallback.rot };
        let gripper = if v[9].is_finite() { v[9].clamp(0.0, 1.0) } else { 1.0 };
        Action { pose: Pose { pos, rot }, gripper }
    }
}

/// Damped least-squares IK state: joint ranges and the home posture.
#[derive(Clone, Debug)]
pub struct Controller {
    pub lower: [f64; 7],
    pub upper: [f64; 7],
    pub home: [f64; 7],
}

impl Controller {
    /// One damped least-squares update of the arm's joints `q` towards `target`, given the
    /// current tcp pose and its 6x7 Jacobian (rows: linear xyz, angular xyz). A joint that
    /// the step would push past its range is frozen (its Jacobian column zeroed) and the step
    /// solved again, so the others take up the motion instead of stalling at the limit.
    pub fn dls_update(&self, q: &mut [f64; 7], current: &Pose, target: &Pose, jac: &SMatrix<f64, 6, 7>) {
        let ep = target.pos - current.pos;
        let er = geom::rot_error(&target.rot, &current.rot);
        let e = SVector::<f64, 6>::new(ep.x, ep.y, ep.z, er.x, er.y, er.z);
        let qv = SVector::<f64, 7>::from_column_slice(q);
        let home = SVector::<f64, 7>::from_column_slice(&self.home);
        let mut j = *jac;
        let mut frozen = [false; 7];
        let mut dq = SVector::<f64, 7>::zeros();
        for _ in 0..4 {
            let jjt = j * j.transpose() + SMatrix::<f64, 6, 6>::identity() * (DAMPING * DAMPING);
            let Some(chol) = jjt.cholesky() else { return };
            let pinv = j.transpose() * chol.inverse();
            let null = SMatrix::<f64, 7, 7>::identity() - pinv * j;
            let mut pull = (home - qv) * NULLSPACE_GAIN;
            for i in 0..7 {
                if frozen[i] {
                    pull[i] = 0.0;
                }
            }
            dq = pinv * e + null * pull;
            let mut again = false;
            for i in 0..7 {
                if frozen[i] {
                    dq[i] = 0.0;
                } else if q[i] + dq[i] > self.upper[i] || q[i] + dq[i] < self.lower[i] {
                    frozen[i] = true;
                    j.set_column(i, &SVector::<f64, 6>::zeros());
                    again = true;
                }
            }
            if !again {
                break;
            }
        }
        for i in 0..7 {
            q[i] = (q[i] + dq[i]).clamp(self.lower[i], self.upper[i]);
        }
    }

    /// Limits the change from `from` to `to` per joint to [`MAX_JOINT_STEP`].
    pub fn limit_step(&self, from: &[f64; 7], to: &mut [f64; 7]) {
        for i in 0..7 {
            to[i] = to[i]
                .clamp(from[i] - MAX_JOINT_STEP[i], from[i] + MAX_JOINT_STEP[i])
                .clamp(self.lower[i], self.upper[i]);
        }
    }
}
