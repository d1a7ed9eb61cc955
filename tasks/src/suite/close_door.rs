//! close_door: a door in a frame stands open towards the robot; push it shut.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::door::Door;
use super::parts::bx;
use super::{Plan, Spawn, Task};
use crate::sim::{Pose2, SceneParts, Sim, SimError};

pub struct CloseDoor;

const DOOR: Door = Door {
    name: "door",
    hinge: [0.0, 0.15],
    width: 0.3,
    z: (0.01, 0.36),
    handle: None,
    max: 1.6,
    damping: 0.3,
};

impl Task for CloseDoor {
    fn name(&self) -> &'static str {
        "close_door"
    }
    fn holds(&self) -> &'static str {
        "a door (0.30 x 0.35 m) hinged in a frame on a base plate, open 45-80 deg towards the robot"
    }
    fn success_condition(&self) -> &'static str {
        "the door's hinge has moved more than 25 deg towards closed from where it started"
    }
    fn spawn(&self) -> Spawn {
        Spawn { x: (0.42, 0.65), y: (-0.26, 0.26), yaw: std::f64::consts::FRAC_PI_4 }
    }
    fn scene(&self, base: &Pose2) -> SceneParts {
        let mut b = format!("<body name=\"door_base\" {}>\n", base.attrs());
        b += &bx("door_plate", [0.03, 0.0, 0.005], [0.05, 0.2, 0.005], "fixed");
        b += &bx("door_post_l", [0.03, 0.175, 0.19], [0.015, 0.015, 0.18], "fixed");
        b += &bx("door_post_r", [0.03, -0.175, 0.19], [0.015, 0.015, 0.18], "fixed");
        b += &bx("door_lintel", [0.03, 0.0, 0.385], [0.015, 0.19, 0.015], "fixed");
        b += &DOOR.xml();
        b += "</body>\n";
        SceneParts { worldbody: b, ..Default::default() }
    }
    fn init(&self, sim: &mut Sim, rng: &mut ChaCha8Rng) -> Result<Vec<f64>, SimError> {
        let th = rng.random_range(45f64.to_radians()..80f64.to_radians());
        let j = sim.joint(&DOOR.joint())?;
        sim.set_joint_value(j, th);
        Ok(vec![th])
    }
    fn success(&self, sim: &Sim, init: &[f64]) -> Result<bool, SimError> {
        let th = sim.joint_value(sim.joint(&DOOR.joint())?);
        Ok(init[0] - th > 25f64.to_radians())
    }
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError> {
        let th = sim.joint_value(sim.joint(&DOOR.joint())?);
        let mut plan = Plan::new(sim.tcp(), 1.0);
        plan.grip(0.0, 6);
        DOOR.push_closed(&mut plan, base, th, th - 5f64.to_radians());
        Ok(plan)
    }
    fn hand_set(&self, sim: &mut Sim, _base: &Pose2, init: &[f64], solved: bool) -> Result<(), SimError> {
        let j = sim.joint(&DOOR.joint())?;
        sim.set_joint_value(
            j,
            if solved { init[0] - 30f64.to_radians() } else { init[0] - 20f64.to_radians() },
        );
        Ok(())
    }
}
