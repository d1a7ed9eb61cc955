//! Panels hinged about a horizontal axis (a box lid, a toilet seat, a laptop screen, an oven
//! door): where a point of the panel is at a given angle, and the expert's lift-by-the-lip
//! manoeuvre. Base frame; the hinge line runs along y through (x, z) = `hinge`. At angle 0
//! the panel extends from the hinge along `dir0` (unit, in the x-z plane); a positive angle
//! turns it about the hinge axis `axis` (+y or -y).

use nalgebra::Vector3;

use super::plan::Plan;
use crate::sim::{Pose, Pose2};

#[derive(Clone, Copy, Debug)]
pub struct Flap {
    pub hinge: [f64; 2],
    pub dir0: [f64; 2],
    /// +1: positive angles turn about +y; -1: about -y.
    pub axis: f64,
}

impl Flap {
    /// Unit vector along the panel, and the normal of its "upper" face (the face on the side
    /// of positive motion), at angle `a` (base frame).
    fn frame(&self, a: f64) -> ([f64; 3], [f64; 3]) {
        // Rotation about s*y by a: (x, z) -> (x cos + s z sin, -s x sin + z cos).
        let (c, sn) = (a.cos(), a.sin() * self.axis);
        let [dx, dz] = self.dir0;
        let d = [dx * c + dz * sn, 0.0, -dx * sn + dz * c];
        // The normal is the panel direction turned a further quarter turn forward.
        let a2 = a + std::f64::consts::FRAC_PI_2;
        let (c2, s2) = (a2.cos(), a2.sin() * self.axis);
        let n = [dx * c2 + dz * s2, 0.0, -dx * s2 + dz * c2];
        (d, n)
    }

    /// World point `r` along the panel from the hinge and `off` along the normal of motion,
    /// at angle `a`, and `y` across.
    pub fn point(&self, base: &Pose2, a: f64, r: f64, off: f64, y: f64) -> Vector3<f64> {
        let (d, n) = self.frame(a);
        base.point([self.hinge[0] + r * d[0] + off * n[0], y, self.hinge[1] + r * d[2] + off * n[2]])
    }

    /// The hinge axis (world), oriented so a positive rotation opens.
    pub fn axis_world(&self, base: &Pose2) -> Vector3<f64> {
        base.dir([0.0, self.axis, 0.0])
    }

    pub fn hinge_world(&self, base: &Pose2) -> Vector3<f64> {
        base.point([self.hinge[0], 0.0, self.hinge[1]])
    }

    /// Grips a spinning bar `r` along the panel and `up` off its face, top-down and across
    /// the bar (the hand's x along the hinge), then carries it round the hinge by `sweep`
    /// rad; the bar turns inside the grip.
    pub fn turn_by_bar(&self, plan: &mut Plan, base: &Pose2, r: f64, up: f64, sweep: f64) {
        let at = self.point(base, 0.0, r, up, 0.0);
        plan.grasp_top(at, base.yaw + std::f64::consts::FRAC_PI_2, 0.1);
        plan.arc_with(self.hinge_world(base), self.axis_world(base), sweep, 0.0, super::plan::CARRY_STEP_M);
    }

    /// Moves the tcp (keeping its orientation) along the panel's arc by `sweep` rad.
    pub fn follow(&self, plan: &mut Plan, base: &Pose2, sweep: f64) {
        plan.arc_pos(self.hinge_world(base), self.axis_world(base), sweep);
    }
}

/// Goes to `pos` from above: over it at `clear` m higher, then down.
pub fn from_above(plan: &mut Plan, pos: Vector3<f64>, rot: nalgebra::Matrix3<f64>, clear: f64) {
    plan.move_to(Pose { pos: pos + Vector3::new(0.0, 0.0, clear), rot });
    plan.move_to(Pose { pos, rot });
}
