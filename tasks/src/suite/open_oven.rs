//! open_oven: an oven on a plinth with a bottom-hinged door and a bar handle; pull the door
//! down open and let go.

use super::flap::Flap;
use super::parts::{bx, cabinet, hinge_f, inertial, spinning_bar};
use super::{Plan, Spawn, Task};
use crate::sim::{Pose2, SceneParts, Sim, SimError};

pub struct OpenOven;

const HALF: [f64; 3] = [0.15, 0.2, 0.14];
const PLINTH: f64 = 0.13;
const DOOR: Flap = Flap { hinge: [-HALF[0] - 0.012, PLINTH + 0.005], dir0: [0.0, 1.0], axis: -1.0 };
const DOOR_H: f64 = 0.28;
const THICK: f64 = 0.02;
/// The handle bar runs along the door's top edge, 2.5 cm above it on two posts.
const BAR_R: f64 = DOOR_H + 0.025;
const BAR_OFF: f64 = THICK / 2.0;
/// Height of the control panel above the cabinet's top.
const PANEL_H: f64 = 0.065;
const THRESHOLD: f64 = 80.0 * std::f64::consts::PI / 180.0;

impl Task for OpenOven {
    fn name(&self) -> &'static str {
        "open_oven"
    }
    fn holds(&self) -> &'static str {
        "an oven (0.30 x 0.40 x 0.28 m) on a plinth with a control panel on top, its door hinged at the bottom (2.5 N m of friction against at most 1.5 N m of gravity, so it stays where it is left) and closed, with a bar handle above the door's top edge"
    }
    fn success_condition(&self) -> &'static str {
        "the door's hinge has opened more than 80 deg and the gripper holds nothing"
    }
    fn spawn(&self) -> Spawn {
        Spawn { x: (0.72, 0.8), y: (-0.26, 0.26), yaw: std::f64::consts::FRAC_PI_4 }
    }
    fn scene(&self, base: &Pose2) -> SceneParts {
        let mut b = format!("<body name=\"oven\" {}>\n", base.attrs());
        b += &bx("oven_plinth", [0.0, 0.0, PLINTH / 2.0], [HALF[0], HALF[1], PLINTH / 2.0], "fixed");
        b += &format!("<body name=\"oven_cabinet\" pos=\"0 0 {PLINTH}\">\n");
        b += &cabinet("oven", HALF, 0.015);
        b += "</body>\n";
        // A control panel on the cabinet's top, 5 cm behind the bar's axis: room for the
        // open fingers of a grasp from above, but not for a hand reaching in behind the bar
        // from the cabinet's top to hook it. Low enough (6.5 cm) for the hand's body to pass
        // over it during the grasp.
        let bar_x = DOOR.hinge[0] - BAR_OFF;
        let (px0, px1) = (bar_x + 0.05, bar_x + 0.082);
        let top = PLINTH + 2.0 * HALF[2];
        b += &bx(
            "oven_panel",
            [(px0 + px1) / 2.0, 0.0, top + PANEL_H / 2.0],
            [(px1 - px0) / 2.0, HALF[1], PANEL_H / 2.0],
            "fixed",
        );
        b += &format!("<body name=\"oven_door\" pos=\"{} 0 {}\">\n", DOOR.hinge[0], DOOR.hinge[1]);
        b += &inertial([-THICK / 2.0, 0.0, DOOR_H / 2.0], 1.0, [THICK / 2.0, 0.19, DOOR_H / 2.0]);
        b += &hinge_f("oven_hinge", [0.0, -1.0, 0.0], (0.0, 1.6), 0.4, 2.5);
        b += &bx(
            "oven_door_panel",
            [-THICK / 2.0, 0.0, DOOR_H / 2.0],
            [THICK / 2.0, 0.19, DOOR_H / 2.0],
            "obj",
        );
        b += &spinning_bar("oven_bar", [-BAR_OFF, 0.0, BAR_R], 0.1, 0.008);
        for (k, y) in [(0, -0.106), (1, 0.106)] {
            b += &bx(
                &format!("oven_post{k}"),
                [-BAR_OFF, y, DOOR_H + 0.0125],
                [0.005, 0.005, 0.0125],
                "handle",
            );
        }
        b += "</body>\n</body>\n";
        SceneParts { worldbody: b, ..Default::default() }
    }
    fn success(&self, sim: &Sim, _init: &[f64]) -> Result<bool, SimError> {
        let door = sim.body("oven_door")?;
        let bar = sim.body("oven_bar")?;
        let open = sim.joint_value(sim.joint("oven_hinge")?) > THRESHOLD;
        Ok(open && !sim.grasped(door) && !sim.grasped(bar))
    }
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError> {
        let mut plan = Plan::new(sim.tcp(), 1.0);
        DOOR.turn_by_bar(&mut plan, base, BAR_R, BAR_OFF, 88f64.to_radians());
        plan.release_up(0.12);
        Ok(plan)
    }
    fn hand_set(&self, sim: &mut Sim, _base: &Pose2, _init: &[f64], solved: bool) -> Result<(), SimError> {
        let j = sim.joint("oven_hinge")?;
        sim.set_joint_value(j, if solved { 85f64.to_radians() } else { 75f64.to_radians() });
        Ok(())
    }
}
