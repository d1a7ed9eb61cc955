//! close_laptop_lid: an open laptop; push its screen shut from behind.

use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::flap::Flap;
use super::parts::{bx, hinge_f, inertial};
use super::plan::top_down;
use super::{Plan, Spawn, Task};
use crate::sim::{Pose, Pose2, SceneParts, Sim, SimError};

pub struct CloseLaptopLid;

const SCREEN: Flap = Flap { hinge: [0.113, 0.023], dir0: [-1.0, 0.0], axis: 1.0 };
const LEN: f64 = 0.19;
const THICK: f64 = 0.008;

impl Task for CloseLaptopLid {
    fn name(&self) -> &'static str {
        "close_laptop_lid"
    }
    fn holds(&self) -> &'static str {
        "a laptop (0.22 x 0.30 m base) whose screen, on a friction hinge at the back (0.6 N m, twice the screen's largest gravity torque, so it holds any angle), stands open 95-105 deg"
    }
    fn success_condition(&self) -> &'static str {
        "the screen's hinge is within 10 deg of closed"
    }
    fn spawn(&self) -> Spawn {
        Spawn { x: (0.44, 0.58), y: (-0.18, 0.18), yaw: std::f64::consts::FRAC_PI_4 }
    }
    fn scene(&self, base: &Pose2) -> SceneParts {
        let mut b = format!("<body name=\"laptop\" {}>\n", base.attrs());
        b += &bx("laptop_base", [0.0, 0.0, 0.01], [0.11, 0.15, 0.01], "fixed");
        b += &format!("<body name=\"laptop_screen\" pos=\"{} 0 {}\">\n", SCREEN.hinge[0], SCREEN.hinge[1]);
        b += &inertial([-LEN / 2.0, 0.0, THICK / 2.0], 0.3, [LEN / 2.0, 0.145, THICK / 2.0]);
        b += &hinge_f("laptop_hinge", [0.0, 1.0, 0.0], (0.0, 1.92), 0.05, 0.6);
        b += &bx(
            "laptop_screen_panel",
            [-LEN / 2.0, 0.0, THICK / 2.0],
            [LEN / 2.0, 0.145, THICK / 2.0],
            "obj",
        );
        b += "</body>\n</body>\n";
        SceneParts { worldbody: b, ..Default::default() }
    }
    fn init(&self, sim: &mut Sim, rng: &mut ChaCha8Rng) -> Result<Vec<f64>, SimError> {
        let a = rng.random_range(95f64.to_radians()..105f64.to_radians());
        let j = sim.joint("laptop_hinge")?;
        sim.set_joint_value(j, a);
        Ok(vec![a])
    }
    fn success(&self, sim: &Sim, _init: &[f64]) -> Result<bool, SimError> {
        Ok(sim.joint_value(sim.joint("laptop_hinge")?) < 10f64.to_radians())
    }
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError> {
        let a = sim.joint_value(sim.joint("laptop_hinge")?);
        let mut plan = Plan::new(sim.tcp(), 1.0);
        plan.grip(0.0, 6);
        let rot = top_down(base.yaw);
        let r = LEN - 0.025;
        let touch = THICK + 0.0085 + 0.003;
        let behind = SCREEN.point(base, a, r, 0.07, 0.0);
        plan.move_to(Pose { pos: behind + Vector3::new(0.0, 0.0, 0.1), rot });
        plan.move_to(Pose { pos: behind, rot });
        plan.move_to(Pose { pos: SCREEN.point(base, a, r, touch, 0.0), rot });
        SCREEN.follow(&mut plan, base, -(a + 5f64.to_radians()));
        plan.hold(4);
        let up = plan.at.pos + Vector3::new(0.0, 0.0, 0.1);
        plan.move_pos(up);
        Ok(plan)
    }
    fn hand_set(&self, sim: &mut Sim, _base: &Pose2, _init: &[f64], solved: bool) -> Result<(), SimError> {
        let j = sim.joint("laptop_hinge")?;
        sim.set_joint_value(j, if solved { 5f64.to_radians() } else { 15f64.to_radians() });
        Ok(())
    }
}
