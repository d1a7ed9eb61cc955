//! put_books_on_bookshelf: a book lies on the table in front of a shelf with a top, two other
//! books already on it; put the book into the shelf, under its top, and let go.
//!
//! The top leaves no room for a hand above a book inside, so the expert sets the book on the
//! front of the board (which reaches out past the shelf as a ledge), lets go, and pushes it in
//! with the closed fingers from its near end.

use nalgebra::Vector3;

use super::parts::{bx, bx_rgba, free_body, inertial};
use super::plan::top_down;
use super::{Plan, Spawn, Task};
use crate::sim::{Pose, Pose2, SceneParts, Sim, SimError};

pub struct PutBooksOnBookshelf;

/// Shelf (base frame): inner half-width, half-depth, board height and thickness.
const IN_Y: f64 = 0.13;
const IN_X: f64 = 0.1;
const BOARD_Z: f64 = 0.1;
const BOARD_T: f64 = 0.02;
/// The board's surface, and the underside of the top (a 6 cm opening).
const SURFACE: f64 = BOARD_Z + BOARD_T;
const TOP_Z: f64 = SURFACE + 0.06;
/// The top covers the shelf from this x (base frame) to the back; in front of it the board is
/// open above.
const TOP_FRONT: f64 = 0.0;
/// How far the board reaches out in front of the shelf's sides (a ledge to push from).
const LEDGE: f64 = 0.07;
const BOOK: [f64; 3] = [0.06, 0.025, 0.02];
const BOOK_AT: [f64; 2] = [-0.26, 0.0];
/// The other books, lying in the shelf at its sides.
const OTHERS_Y: [f64; 2] = [-0.095, 0.095];
/// Where the expert sets the book down on the board's open front (base x of its centre).
const SET_X: f64 = -0.08;
/// Height of the tcp above the board while pushing: the fingertips 1 cm above the board and
/// the fingers' outer blocks (which end 5 mm above the tcp) below the book's top, so the
/// fingers push the book's end face flat and cannot ride onto it.
const PUSH_Z: f64 = 0.02;

impl Task for PutBooksOnBookshelf {
    fn name(&self) -> &'static str {
        "put_books_on_bookshelf"
    }
    fn holds(&self) -> &'static str {
        "a shelf (a board 0.1 m up between two sides and a back, reaching out in front as a ledge, and a top 6 cm above the board over its back half) holding two books at its sides, and a book (free, 0.12 x 0.05 x 0.04 m) on the table in front of it"
    }
    fn success_condition(&self) -> &'static str {
        "the book lies in the shelf with at least half of it under the top (its centre past the top's front edge, between the sides, on the board), and the gripper holds nothing"
    }
    fn max_steps(&self) -> usize {
        300
    }
    fn spawn(&self) -> Spawn {
        Spawn { x: (0.62, 0.68), y: (-0.1, 0.1), yaw: std::f64::consts::FRAC_PI_2 }
    }
    fn scene(&self, base: &Pose2) -> SceneParts {
        let top_half_x = (IN_X - TOP_FRONT) / 2.0;
        let side_h = TOP_Z + 0.02;
        let (b0, b1) = (-IN_X - LEDGE, IN_X);
        let mut b = format!("<body name=\"shelf\" {}>\n", base.attrs());
        b += &bx(
            "shelf_board",
            [(b0 + b1) / 2.0, 0.0, BOARD_Z + BOARD_T / 2.0],
            [(b1 - b0) / 2.0, IN_Y, BOARD_T / 2.0],
            "fixed",
        );
        b += &bx("shelf_under", [(b0 + b1) / 2.0, 0.0, BOARD_Z / 2.0], [(b1 - b0) / 2.0, IN_Y, BOARD_Z / 2.0], "fixed");
        b += &bx("shelf_back", [IN_X + 0.01, 0.0, side_h / 2.0], [0.01, IN_Y + 0.02, side_h / 2.0], "fixed");
        b += &bx("shelf_left", [0.0, IN_Y + 0.01, side_h / 2.0], [IN_X, 0.01, side_h / 2.0], "fixed");
        b += &bx("shelf_right", [0.0, -IN_Y - 0.01, side_h / 2.0], [IN_X, 0.01, side_h / 2.0], "fixed");
        b += &bx("shelf_top", [TOP_FRONT + top_half_x, 0.0, TOP_Z + 0.01], [top_half_x, IN_Y + 0.02, 0.01], "fixed");
        b += "</body>\n";
        for (k, y) in OTHERS_Y.iter().enumerate() {
            b += &free_body(&format!("shelf_book{k}"), base.point([0.03, *y, SURFACE + BOOK[2] + 0.001]), base.yaw);
            b += &inertial([0.0; 3], 0.2, BOOK);
            b += &bx_rgba(&format!("shelf_book{k}_body"), [0.0; 3], BOOK, "obj", "0.15 0.3 0.55 1");
            b += "</body>\n";
        }
        b += &free_body("book", base.point([BOOK_AT[0], BOOK_AT[1], BOOK[2] + 0.001]), base.yaw);
        b += &inertial([0.0; 3], 0.2, BOOK);
        b += &bx_rgba("book_body", [0.0; 3], BOOK, "obj", "0.6 0.1 0.1 1");
        b += "</body>\n";
        SceneParts { worldbody: b, ..Default::default() }
    }
    fn success(&self, sim: &Sim, _init: &[f64]) -> Result<bool, SimError> {
        let shelf = sim.body("shelf")?;
        let book = sim.body("book")?;
        let rel = sim.pos_in(shelf, book);
        let inside =
            rel.x > TOP_FRONT && rel.x < IN_X && rel.y.abs() < IN_Y && rel.z > SURFACE && rel.z < TOP_Z;
        Ok(inside && !sim.grasped(book))
    }
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError> {
        let book = sim.body("book")?;
        let at = sim.body_pos(book) + Vector3::new(0.0, 0.0, 0.003);
        let mut plan = Plan::new(sim.tcp(), 1.0);
        plan.grasp_top(at, super::pick::yaw(sim, book), 0.1);
        // Onto the board's open front, then let go and rise.
        let set = base.point([SET_X, 0.0, SURFACE + BOOK[2] + 0.006]);
        plan.carry_to(0.32, set, base.yaw, 0.1);
        // The closed fingers behind the book's near end, the hand's long side across the
        // shelf (so it stays in front of the top), then in along the shelf's depth.
        plan.grip(0.0, 4);
        let rot = top_down(base.yaw);
        let behind = base.point([SET_X - BOOK[0] - 0.02, 0.0, SURFACE + PUSH_Z]);
        plan.move_to(Pose { pos: behind + Vector3::new(0.0, 0.0, 0.1), rot });
        plan.move_to(Pose { pos: behind, rot });
        plan.move_pos(base.point([TOP_FRONT + 0.035 - BOOK[0] - 0.012, 0.0, SURFACE + PUSH_Z]));
        plan.hold(2);
        let back = plan.at.pos + base.dir([-0.04, 0.0, 0.0]);
        plan.move_pos(back);
        let up = plan.at.pos + Vector3::new(0.0, 0.0, 0.1);
        plan.move_pos(up);
        Ok(plan)
    }
    fn hand_set(&self, sim: &mut Sim, base: &Pose2, _init: &[f64], solved: bool) -> Result<(), SimError> {
        let j = sim.joint("book_free")?;
        // Unsolved: on the board's open front, where a top-down drop leaves it.
        let x = if solved { TOP_FRONT + 0.02 } else { SET_X };
        sim.set_free_pos(j, base.point([x, 0.0, SURFACE + BOOK[2] + 0.001]));
        Ok(())
    }
}
