//! Cabinets with a side-hinged door (fridge, microwave), to be opened by the door's bar
//! handle or pushed shut from standing open: one [`Appliance`] value per task.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::door::{Door, HALF_T};
use super::parts::{bx, cabinet};
use super::{Plan, Spawn, Task};
use crate::sim::{Pose2, SceneParts, Sim, SimError};

/// What the task asks of the door.
#[derive(Clone, Copy, Debug)]
pub enum Goal {
    /// The door starts open 60-80 deg; success within 10 deg of closed.
    Close,
    /// The door starts closed; success past this angle (rad).
    Open(f64),
}

/// A cabinet (outer half extents `half`, a shelf at half height) whose door is hinged on
/// its +y front edge, as one task.
#[derive(Clone, Copy, Debug)]
pub struct Appliance {
    pub task: &'static str,
    /// Body-name prefix (`fridge`, `microwave`).
    pub prefix: &'static str,
    /// `<prefix>_door`.
    pub door_name: &'static str,
    pub half: [f64; 3],
    /// The door's bar handle (vertical extent), for opening.
    pub handle: Option<(f64, f64)>,
    pub damping: f64,
    pub spawn_x: (f64, f64),
    /// The base's y range is +-this (m).
    pub spawn_y: f64,
    pub holds: &'static str,
    pub goal: Goal,
}

impl Appliance {
    pub const fn door(&self) -> Door {
        Door {
            name: self.door_name,
            hinge: [-self.half[0] - HALF_T - 0.003, self.half[1]],
            width: 2.0 * self.half[1],
            z: (0.01, 2.0 * self.half[2]),
            handle: self.handle,
            max: 1.75,
            damping: self.damping,
        }
    }
}

const CLOSED: f64 = 10.0 * std::f64::consts::PI / 180.0;

impl Task for Appliance {
    fn name(&self) -> &'static str {
        self.task
    }
    fn holds(&self) -> &'static str {
        self.holds
    }
    fn success_condition(&self) -> &'static str {
        match self.goal {
            Goal::Close => "the door is within 10 deg of closed",
            Goal::Open(_) => "the door has opened more than 70 deg",
        }
    }
    fn spawn(&self) -> Spawn {
        Spawn { x: self.spawn_x, y: (-self.spawn_y, self.spawn_y), yaw: std::f64::consts::FRAC_PI_4 }
    }
    fn scene(&self, base: &Pose2) -> SceneParts {
        let p = self.prefix;
        let h = self.half;
        let mut b = format!("<body name=\"{p}\" {}>\n", base.attrs());
        b += &cabinet(p, h, 0.015);
        b += &bx(&format!("{p}_shelf"), [0.0, 0.0, h[2]], [h[0] - 0.02, h[1] - 0.02, 0.005], "fixed");
        b += &self.door().xml();
        b += "</body>\n";
        SceneParts { worldbody: b, ..Default::default() }
    }
    fn init(&self, sim: &mut Sim, rng: &mut ChaCha8Rng) -> Result<Vec<f64>, SimError> {
        if let Goal::Close = self.goal {
            let th = rng.random_range(60f64.to_radians()..80f64.to_radians());
            let j = sim.joint(&self.door().joint())?;
            sim.set_joint_value(j, th);
            return Ok(vec![th]);
        }
        Ok(Vec::new())
    }
    fn success(&self, sim: &Sim, _init: &[f64]) -> Result<bool, SimError> {
        let th = sim.joint_value(sim.joint(&self.door().joint())?);
        Ok(match self.goal {
            Goal::Close => th < CLOSED,
            Goal::Open(threshold) => th > threshold,
        })
    }
    fn hand_set(&self, sim: &mut Sim, _base: &Pose2, _init: &[f64], solved: bool) -> Result<(), SimError> {
        let j = sim.joint(&self.door().joint())?;
        let (yes, no) = match self.goal {
            Goal::Close => (CLOSED / 2.0, CLOSED * 1.5),
            Goal::Open(t) => (t + 5f64.to_radians(), t - 5f64.to_radians()),
        };
        sim.set_joint_value(j, if solved { yes } else { no });
        Ok(())
    }
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError> {
        let door = self.door();
        let mut plan = Plan::new(sim.tcp(), 1.0);
        match self.goal {
            Goal::Close => {
                let th = sim.joint_value(sim.joint(&door.joint())?);
                plan.grip(0.0, 6);
                door.push_closed(&mut plan, base, th, th - 2f64.to_radians());
            }
            Goal::Open(threshold) => door.grasp_open(&mut plan, base, threshold + 14f64.to_radians()),
        }
        Ok(plan)
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Episode, eval_seed, find};
    use super::*;

    #[test]
    fn a_pre_closed_gripper_push_does_not_open_the_fridge() {
        let fridge = super::super::open_fridge::TASK;
        for i in 0..3 {
            let mut ep = Episode::reset(find("open_fridge").unwrap(), eval_seed(2, i)).unwrap();
            // The manoeuvre an open-topped hook allowed: closed fingers down behind the bar,
            // pressed along the hinge's arc.
            let mut plan = Plan::new(ep.sim.tcp(), 1.0);
            fridge.door().hook_open(&mut plan, &ep.base, 95f64.to_radians());
            for a in &plan.actions {
                ep.sim.step(a);
            }
            let j = ep.sim.joint(&fridge.door().joint()).unwrap();
            let th = ep.sim.joint_value(j).to_degrees();
            // The fingers can nudge the bar's end (about 13 deg here), far from the 70 deg
            // that counts as open; with the old open-topped hook this pulled it past 95.
            assert!(th < 20.0, "the fridge door opened to {th:.1} deg without a grasp");
            assert!(!ep.success().unwrap());
        }
    }
}
