//! take_shoes_out_of_box: a shoe box with its lid closed holds two shoes; open the lid, take
//! both shoes out onto the table beside it, and let go.

use nalgebra::Vector3;

use super::flap::Flap;
use super::parts::{bx_rgba, free_body, inertial, lidded_box};
use super::{Plan, Spawn, Task};
use crate::sim::{Pose2, SceneParts, Sim, SimError};

pub struct TakeShoesOutOfBox;

const HX: f64 = 0.1;
const HY: f64 = 0.15;
const H: f64 = 0.07;
const LID: Flap = Flap { hinge: [HX, H + 0.001], dir0: [-1.0, 0.0], axis: 1.0 };
const BAR_R: f64 = 2.0 * HX - 0.025;
const BAR_UP: f64 = 0.045;
const SHOE: [f64; 3] = [0.06, 0.025, 0.025];
const SHOE_Y: [f64; 2] = [-0.045, 0.045];
/// Where the shoes are put down: beside the box, this far from its centre line (base y).
const OUT_Y: f64 = HY + 0.09;

impl Task for TakeShoesOutOfBox {
    fn name(&self) -> &'static str {
        "take_shoes_out_of_box"
    }
    fn holds(&self) -> &'static str {
        "a shoe box (0.20 x 0.30 x 0.07 m) with a closed, hinged lid (bar handle at its front) and two shoes (free) inside"
    }
    fn success_condition(&self) -> &'static str {
        "both shoes rest on the table outside the box and the gripper holds nothing"
    }
    fn spawn(&self) -> Spawn {
        Spawn { x: (0.48, 0.56), y: (-0.08, 0.08), yaw: std::f64::consts::FRAC_PI_8 }
    }
    fn max_steps(&self) -> usize {
        480
    }
    fn scene(&self, base: &Pose2) -> SceneParts {
        let t = 0.01;
        let mut b = lidded_box("shoebox", &base.attrs(), [HX, HY, H], BAR_R, BAR_UP);
        for (k, y) in SHOE_Y.iter().enumerate() {
            b += &free_body(&format!("shoe{k}"), base.point([0.0, *y, t + SHOE[2] + 0.001]), base.yaw);
            b += &inertial([0.0; 3], 0.15, SHOE);
            b += &bx_rgba(&format!("shoe{k}_body"), [0.0; 3], SHOE, "obj", "0.25 0.15 0.35 1");
            b += "</body>\n";
        }
        SceneParts { worldbody: b, ..Default::default() }
    }
    fn success(&self, sim: &Sim, _init: &[f64]) -> Result<bool, SimError> {
        let bx = sim.body("shoebox")?;
        for k in 0..2 {
            let s = sim.body(&format!("shoe{k}"))?;
            let rel = sim.pos_in(bx, s);
            let outside = rel.x.abs() > HX + 0.01 || rel.y.abs() > HY + 0.01;
            if !outside || rel.z > 0.05 || sim.grasped(s) {
                return Ok(false);
            }
        }
        Ok(true)
    }
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError> {
        let mut plan = Plan::new(sim.tcp(), 1.0);
        // The lid, as in open_box: carry its spinning bar round the hinge past upright.
        let open = 105f64.to_radians();
        LID.turn_by_bar(&mut plan, base, BAR_R, BAR_UP, open);
        // Past upright the bar is on the lid's far side: let go, back off the lid along its
        // face's normal, and only then rise and come back over the box.
        plan.grip(1.0, 8);
        plan.move_pos(LID.point(base, open - 5f64.to_radians(), BAR_R, BAR_UP + 0.07, 0.0));
        let p = plan.at.pos;
        plan.move_pos(Vector3::new(p.x, p.y, H + 2.0 * HX + 0.15));
        for k in 0..2 {
            let s = sim.body(&format!("shoe{k}"))?;
            let p = sim.body_pos(s) + Vector3::new(0.0, 0.0, 0.008);
            plan.grip(1.0, 2);
            let rot = super::plan::top_down(super::pick::yaw(sim, s));
            plan.move_to(crate::sim::Pose { pos: Vector3::new(p.x, p.y, super::plan::TRAVEL_Z), rot });
            plan.move_to(crate::sim::Pose { pos: p, rot });
            plan.grip(0.0, 10);
            let place = base.point([0.0, OUT_Y * SHOE_Y[k].signum(), SHOE[2] + 0.008]);
            plan.carry_to(0.2, place, base.yaw, 0.1);
        }
        Ok(plan)
    }
    fn hand_set(&self, sim: &mut Sim, base: &Pose2, _init: &[f64], solved: bool) -> Result<(), SimError> {
        for (k, y) in SHOE_Y.iter().enumerate() {
            // Unsolved: the second shoe stays in the box.
            if !solved && k == 1 {
                continue;
            }
            let j = sim.joint(&format!("shoe{k}_free"))?;
            sim.set_free_pos(j, base.point([0.0, OUT_Y * y.signum(), SHOE[2] + 0.001]));
        }
        Ok(())
    }
}
