//! [`Sim`]: one compiled scene with its state, the Panda's ids, and the control step.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::{Matrix3, SMatrix, Vector3};

use super::control::{Action, Controller, Pose};
use super::{SUBSTEPS, geom};

/// The Panda's home posture (Franka's "ready" pose): tcp about 0.3 m in front of the base,
/// 0.48 m above the table, pointing down.
pub const HOME: [f64; 7] = {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
    [0.0, -FRAC_PI_4, 0.0, -3.0 * FRAC_PI_4, 0.0, FRAC_PI_2, FRAC_PI_4]
};

/// Opening (fraction of the full 0.08 m gap) above which the gripper counts as open, as
/// RLBench's `gripper_open` (its `get_open_amount() > 0.95`).
pub const GRIPPER_OPEN_AMOUNT: f64 = 0.95;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("the scene does not compile: {0}")]
    Compile(String),
    #[error("the scene has no {kind} named '{name}'")]
    Missing { kind: &'static str, name: String },
}

/// Ids of the Panda's parts in a compiled scene.
#[derive(Clone, Debug)]
pub struct RobotIds {
    pub tcp: usize,
    pub flange: usize,
    pub arm_qpos: [usize; 7],
    pub arm_dof: [usize; 7],
    pub finger_qpos: [usize; 2],
    pub arm_act: [usize; 7],
    pub finger_act: [usize; 2],
    pub left_finger: usize,
    pub right_finger: usize,
    /// First and one-past-last body id of the robot's subtree (link0 .. right_finger).
    pub bodies: (usize, usize),
}

/// A compiled scene and its simulated state.
pub struct Sim {
    pub model: Arc<MjModel>,
    pub data: MjData<Arc<MjModel>>,
    scratch: MjData<Arc<MjModel>>,
    pub robot: RobotIds,
    pub controller: Controller,
    /// The MJCF this was compiled from.
    pub xml: String,
}

fn id(model: &MjModel, kind: MjtObjBase, what: &'static str, name: &str) -> Result<usize, SimError> {
    model.name_to_id(kind, name).ok_or_else(|| SimError::Missing { kind: what, name: name.into() })
}

impl Sim {
    /// Compiles `xml` (a Panda scene), puts the arm at [`HOME`] with the gripper open.
    pub fn new(xml: String) -> Result<Sim, SimError> {
        let model = Arc::new(MjModel::from_xml_string(&xml).map_err(|e| SimError::Compile(e.to_string()))?);
        let m: &MjModel = &model;
        let joint = |n: &str| id(m, MjtObjBase::mjOBJ_JOINT, "joint", n);
        let act = |n: &str| id(m, MjtObjBase::mjOBJ_ACTUATOR, "actuator", n);
        let mut arm_qpos = [0; 7];
        let mut arm_dof = [0; 7];
        let mut arm_act = [0; 7];
        let mut lower = [0.0; 7];
        let mut upper = [0.0; 7];
        for i in 0..7 {
            let j = joint(&format!("joint{}", i + 1))?;
            arm_qpos[i] = m.jnt_qposadr()[j] as usize;
            arm_dof[i] = m.jnt_dofadr()[j] as usize;
            arm_act[i] = act(&format!("actuator{}", i + 1))?;
            lower[i] = m.jnt_range()[j][0];
            upper[i] = m.jnt_range()[j][1];
        }
        let f1 = joint("finger_joint1")?;
        let f2 = joint("finger_joint2")?;
        let link0 = id(m, MjtObjBase::mjOBJ_BODY, "body", "link0")?;
        let right = id(m, MjtObjBase::mjOBJ_BODY, "body", "right_finger")?;
        let robot = RobotIds {
            tcp: id(m, MjtObjBase::mjOBJ_SITE, "site", "tcp")?,
            flange: id(m, MjtObjBase::mjOBJ_SITE, "site", "flange")?,
            arm_qpos,
            arm_dof,
            finger_qpos: [m.jnt_qposadr()[f1] as usize, m.jnt_qposadr()[f2] as usize],
            arm_act,
            finger_act: [act("finger1")?, act("finger2")?],
            left_finger: id(m, MjtObjBase::mjOBJ_BODY, "body", "left_finger")?,
            right_finger: right,
            bodies: (link0, right + 1),
        };
        let data = MjData::new(model.clone());
        let scratch = MjData::new(model.clone());
        let controller = Controller { lower, upper, home: HOME };
        let mut sim = Sim { model, data, scratch, robot, controller, xml };
        sim.set_arm(&HOME, 1.0);
        Ok(sim)
    }

    /// Sets the arm's joints (and actuator targets) and the gripper opening, then runs
    /// forward kinematics. For resets and hand-set test states.
    pub fn set_arm(&mut self, q: &[f64; 7], gripper: f64) {
        let r = self.robot.clone();
        for i in 0..7 {
            self.data.qpos_mut()[r.arm_qpos[i]] = q[i];
            self.data.ctrl_mut()[r.arm_act[i]] = q[i];
        }
        for k in 0..2 {
            self.data.qpos_mut()[r.finger_qpos[k]] = 0.04 * gripper;
            self.data.ctrl_mut()[r.finger_act[k]] = 0.04 * gripper;
        }
        self.data.forward();
    }

    pub fn arm_q(&self) -> [f64; 7] {
        let mut q = [0.0; 7];
        for i in 0..7 {
            q[i] = self.data.qpos()[self.robot.arm_qpos[i]];
        }
        q
    }

    /// The tcp's pose now.
    pub fn tcp(&self) -> Pose {
        site_pose(&self.data, self.robot.tcp)
    }

    /// The flange's pose now.
    pub fn flange(&self) -> Pose {
        site_pose(&self.data, self.robot.flange)
    }

    /// Opening of the gripper in [0, 1] (finger gap / 0.08 m).
    pub fn gripper_opening(&self) -> f64 {
        let q = self.data.qpos();
        ((q[self.robot.finger_qpos[0]] + q[self.robot.finger_qpos[1]]) / 0.08).clamp(0.0, 1.0)
    }

    /// RLBench's binary `gripper_open`: 1 when the fingers are (nearly) fully open, opening
    /// above [`GRIPPER_OPEN_AMOUNT`], else 0 (closing, closed, or closed on an object).
    pub fn gripper_open(&self) -> f64 {
        if self.gripper_opening() > GRIPPER_OPEN_AMOUNT { 1.0 } else { 0.0 }
    }

    /// PointFlowMatch's 10-D proprioception: tcp position, first two rotation columns,
    /// binary gripper-open.
    pub fn proprio(&self) -> [f64; 10] {
        let p = self.tcp();
        let r = geom::rot6d(&p.rot);
        [p.pos.x, p.pos.y, p.pos.z, r[0], r[1], r[2], r[3], r[4], r[5], self.gripper_open()]
    }

    /// Applies one action: IK on the scratch state, joint targets to the actuators, then
    /// [`SUBSTEPS`] physics steps.
    pub fn step(&mut self, action: &Action) {
        let q_now = self.arm_q();
        let mut q = q_now;
        let r = self.robot.clone();
        let n = self.data.qpos().len();
        self.scratch.qpos_mut()[..n].copy_from_slice(&self.data.qpos()[..n]);
        for _ in 0..super::control::IK_ITERATIONS {
            for i in 0..7 {
                self.scratch.qpos_mut()[r.arm_qpos[i]] = q[i];
            }
            self.scratch.kinematics();
            self.scratch.com_pos();
            let current = site_pose(&self.scratch, r.tcp);
            if (action.pose.pos - current.pos).norm() < 1e-4
                && geom::rot_error(&action.pose.rot, &current.rot).norm() < 1e-3
            {
                break;
            }
            let (jp, jr) = self.scratch.jac_site(true, true, r.tcp);
            let nv = self.model.ffi().nv as usize;
            let mut jac = SMatrix::<f64, 6, 7>::zeros();
            for i in 0..7 {
                for row in 0..3 {
                    jac[(row, i)] = jp[row * nv + r.arm_dof[i]];
                    jac[(row + 3, i)] = jr[row * nv + r.arm_dof[i]];
                }
            }
            self.controller.dls_update(&mut q, &current, &action.pose, &jac);
        }
        if !q.iter().all(|x| x.is_finite()) {
            q = q_now;
        }
        self.controller.limit_step(&q_now, &mut q);
        for i in 0..7 {
            self.data.ctrl_mut()[r.arm_act[i]] = q[i];
        }
        for k in 0..2 {
            self.data.ctrl_mut()[r.finger_act[k]] = super::control::finger_target(action.gripper);
        }
        for _ in 0..SUBSTEPS {
            self.data.step();
        }
        self.data.forward();
    }

    /// Advances the physics by `n` control steps holding the current actuator targets.
    pub fn settle(&mut self, n: usize) {
        for _ in 0..n * SUBSTEPS {
            self.data.step();
        }
        self.data.forward();
    }

    pub fn body(&self, name: &str) -> Result<usize, SimError> {
        id(&self.model, MjtObjBase::mjOBJ_BODY, "body", name)
    }

    pub fn joint(&self, name: &str) -> Result<usize, SimError> {
        id(&self.model, MjtObjBase::mjOBJ_JOINT, "joint", name)
    }

    pub fn site(&self, name: &str) -> Result<usize, SimError> {
        id(&self.model, MjtObjBase::mjOBJ_SITE, "site", name)
    }

    /// Value of a hinge or slide joint.
    pub fn joint_value(&self, joint: usize) -> f64 {
        self.data.qpos()[self.model.jnt_qposadr()[joint] as usize]
    }

    /// Puts every generalised coordinate (a recorded `qpos` of this scene), at rest, and runs
    /// forward kinematics: to draw a recorded state. `false` (and nothing changed) when `q`
    /// is not this scene's length.
    pub fn set_qpos(&mut self, q: &[f64]) -> bool {
        if q.len() != self.data.qpos().len() {
            return false;
        }
        self.data.qpos_mut().copy_from_slice(q);
        self.data.qvel_mut().fill(0.0);
        self.data.forward();
        true
    }

    /// Sets a hinge or slide joint and runs forward kinematics (for hand-set states).
    pub fn set_joint_value(&mut self, joint: usize, value: f64) {
        let a = self.model.jnt_qposadr()[joint] as usize;
        self.data.qpos_mut()[a] = value;
        self.data.forward();
    }

    /// Sets the position of a free body's joint (for hand-set states), keeping its orientation.
    pub fn set_free_pos(&mut self, joint: usize, pos: Vector3<f64>) {
        let a = self.model.jnt_qposadr()[joint] as usize;
        self.data.qpos_mut()[a..a + 3].copy_from_slice(pos.as_slice());
        let d = self.model.jnt_dofadr()[joint] as usize;
        self.data.qvel_mut()[d..d + 6].fill(0.0);
        self.data.forward();
    }

    pub fn body_pos(&self, body: usize) -> Vector3<f64> {
        Vector3::from(self.data.xpos()[body])
    }

    pub fn body_rot(&self, body: usize) -> Matrix3<f64> {
        geom::mat_from_mj(&self.data.xmat()[body])
    }

    /// The position of body `b` in the frame of body `frame`.
    pub fn pos_in(&self, frame: usize, b: usize) -> Vector3<f64> {
        self.body_rot(frame).transpose() * (self.body_pos(b) - self.body_pos(frame))
    }

    pub fn site_pos(&self, site: usize) -> Vector3<f64> {
        Vector3::from(self.data.site_xpos()[site])
    }

    /// Whether some geom of `a` (or of its descendants when `subtree`) touches some geom of
    /// body `b` now.
    pub fn touching(&self, a: usize, b: usize) -> bool {
        let gb = self.model.geom_bodyid();
        self.data.contact().iter().any(|c| {
            let (b1, b2) = (gb[c.geom1 as usize] as usize, gb[c.geom2 as usize] as usize);
            (b1 == a && b2 == b) || (b1 == b && b2 == a)
        })
    }

    /// Whether both fingers touch body `b` (the gripper holds it).
    pub fn grasped(&self, b: usize) -> bool {
        self.touching(self.robot.left_finger, b) && self.touching(self.robot.right_finger, b)
    }

    /// Whether any robot body touches body `b`.
    pub fn robot_touches(&self, b: usize) -> bool {
        let gb = self.model.geom_bodyid();
        let (lo, hi) = self.robot.bodies;
        self.data.contact().iter().any(|c| {
            let (b1, b2) = (gb[c.geom1 as usize] as usize, gb[c.geom2 as usize] as usize);
            (b1 == b && (lo..hi).contains(&b2)) || (b2 == b && (lo..hi).contains(&b1))
        })
    }
}

fn site_pose(data: &MjData<Arc<MjModel>>, site: usize) -> Pose {
    Pose { pos: Vector3::from(data.site_xpos()[site]), rot: geom::mat_from_mj(&data.site_xmat()[site]) }
}
