//! take_frame_off_hanger: a picture frame hangs by a hook on a short rail in front of a wall;
//! lift it off, carry it to the marked region on the table and let go.

use nalgebra::Vector3;

use super::parts::{bx, bx_rgba, free_body, inertial, region};
use super::{Plan, Spawn, Task};
use crate::sim::{Pose, Pose2, SceneParts, Sim, SimError};

pub struct TakeFrameOffHanger;

/// Wall front face (base x), rail top height.
const WALL_X: f64 = 0.062;
const RAIL_TOP: f64 = 0.308;
/// Frame plate half extents; the frame body's origin is the plate's centre.
const PLATE: [f64; 3] = [0.006, 0.1, 0.08];
const PLATE_X: f64 = -0.002;
const PLATE_Z: f64 = 0.235;
/// Where the fingers take the frame's top edge: off the hook, to one side.
const GRIP_Y: f64 = 0.07;
/// Target region on the table (base frame): centre and half extents.
const REGION: [f64; 2] = [-0.22, 0.0];
const REGION_HALF: [f64; 2] = [0.12, 0.15];

impl Task for TakeFrameOffHanger {
    fn name(&self) -> &'static str {
        "take_frame_off_hanger"
    }
    fn holds(&self) -> &'static str {
        "a wall with a short rail, a picture frame (free, 0.20 x 0.16 m) hanging on the rail by a hook, and a marked region on the table"
    }
    fn success_condition(&self) -> &'static str {
        "the frame is off the hanger, lying in the target region, and the gripper holds nothing"
    }
    fn spawn(&self) -> Spawn {
        Spawn { x: (0.5, 0.58), y: (-0.08, 0.08), yaw: std::f64::consts::PI }
    }
    fn scene(&self, base: &Pose2) -> SceneParts {
        let mut b = format!("<body name=\"hanger\" {}>\n", base.attrs());
        b += &bx("hanger_wall", [WALL_X + 0.01, 0.0, 0.165], [0.01, 0.16, 0.165], "fixed");
        b += &bx("hanger_rail", [0.02, 0.0, RAIL_TOP - 0.008], [0.008, 0.03, 0.008], "fixed");
        // Two brackets hold the rail off the wall, beside the frame's hook.
        for (k, y) in [(0, -0.026), (1, 0.026)] {
            b += &bx(
                &format!("hanger_bracket{k}"),
                [(0.028 + WALL_X) / 2.0, y, RAIL_TOP - 0.008],
                [(WALL_X - 0.028) / 2.0, 0.004, 0.008],
                "fixed",
            );
        }
        b += &region("hanger_region", [REGION[0], REGION[1], 0.002], [REGION_HALF[0], REGION_HALF[1], 0.002]);
        b += "</body>\n";
        b += &free_body("frame", base.point([PLATE_X, 0.0, PLATE_Z]), base.yaw);
        b += &inertial([0.0; 3], 0.2, PLATE);
        b += &bx_rgba("frame_plate", [0.0; 3], PLATE, "obj", "0.55 0.35 0.15 1");
        // The hook: a tab over the rail and a lip dropping behind it; a bumper rests on the wall.
        let top = PLATE[2];
        let back = PLATE[0];
        b += &bx(
            "frame_tab",
            [back + 0.015, 0.0, top - 0.001 + 0.003 - (PLATE_Z + top - RAIL_TOP)],
            [0.015, 0.02, 0.003],
            "handle",
        );
        b +=
            &bx("frame_lip", [back + 0.028, 0.0, RAIL_TOP - PLATE_Z - 0.008], [0.002, 0.02, 0.011], "handle");
        b += &bx(
            "frame_bumper",
            [(WALL_X - PLATE_X + back) / 2.0 - 0.0005, 0.0, -top + 0.01],
            [(WALL_X - PLATE_X - back) / 2.0 - 0.0005, 0.06, 0.006],
            "handle",
        );
        b += "</body>\n";
        SceneParts { worldbody: b, ..Default::default() }
    }
    fn success(&self, sim: &Sim, _init: &[f64]) -> Result<bool, SimError> {
        let hanger = sim.body("hanger")?;
        let frame = sim.body("frame")?;
        let rel = sim.pos_in(hanger, frame);
        let inside = (rel.x - REGION[0]).abs() < REGION_HALF[0]
            && (rel.y - REGION[1]).abs() < REGION_HALF[1]
            && rel.z < 0.1;
        Ok(inside && !sim.grasped(frame) && !sim.robot_touches(frame))
    }
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError> {
        let frame = sim.body("frame")?;
        let f = sim.body_pos(frame);
        let fr = sim.body_rot(frame);
        let top = f + fr * Vector3::new(0.0, GRIP_Y, PLATE[2] - 0.012);
        // Fingers close across the plate's thickness: the hand's y along the plate's normal.
        let yaw = base.yaw + std::f64::consts::FRAC_PI_2;
        let mut plan = Plan::new(sim.tcp(), 1.0);
        // Fully open, the back finger fits between the plate and the wall.
        let rot = super::plan::top_down(yaw);
        plan.grip(1.0, 2);
        plan.move_to(Pose { pos: Vector3::new(top.x, top.y, top.z + 0.1), rot });
        plan.move_to(Pose { pos: top, rot });
        plan.grip(0.0, 10);
        // Up off the rail, away from the wall, then to the region and down near the table.
        plan.move_pos(top + Vector3::new(0.0, 0.0, 0.05));
        let away = plan.at.pos + base.dir([-0.1, 0.0, 0.0]);
        plan.move_pos(away);
        let over = base.point([REGION[0], REGION[1] + GRIP_Y, 0.0]);
        let low = PLATE[2] * 2.0 - 0.012 + 0.015;
        plan.move_pos(Vector3::new(over.x, over.y, plan.at.pos.z));
        plan.move_pos(Vector3::new(over.x, over.y, low));
        plan.hold(2);
        plan.release_up(0.12);
        Ok(plan)
    }
    fn hand_set(&self, sim: &mut Sim, base: &Pose2, _init: &[f64], solved: bool) -> Result<(), SimError> {
        let j = sim.joint("frame_free")?;
        let z = if solved { 0.05 } else { 0.2 };
        sim.set_free_pos(j, base.point([REGION[0], REGION[1], z]));
        Ok(())
    }
}
