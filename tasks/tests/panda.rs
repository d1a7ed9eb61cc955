//! The Panda model against Franka's DH chain, and the controller's tracking.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use tasks::sim::{Action, Pose, Sim, dh, env::HOME, geom, scene};

fn empty_scene() -> Sim {
    Sim::new(scene::compose(&Default::default())).expect("the empty scene compiles")
}

#[test]
fn the_standalone_panda_compiles() {
    Sim::new(scene::PANDA_XML.to_string()).expect("panda.xml compiles on its own");
}

#[test]
fn flange_pose_matches_the_dh_chain_at_random_joint_angles() {
    let mut sim = empty_scene();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (lo, hi) = (sim.controller.lower, sim.controller.upper);
    for _ in 0..50 {
        let q: [f64; 7] = std::array::from_fn(|i| rng.random_range(lo[i]..hi[i]));
        sim.set_arm(&q, 1.0);
        let got = sim.flange();
        let want = dh::flange(&q);
        assert!((got.pos - want.pos).norm() < 1e-9, "position {:?} vs {:?} at {q:?}", got.pos, want.pos);
        assert!((got.rot - want.rot).norm() < 1e-9, "rotation at {q:?}");
    }
}

#[test]
fn tcp_is_0_1034_m_beyond_the_flange() {
    let sim = empty_scene();
    let (f, t) = (sim.flange(), sim.tcp());
    assert!((t.pos - (f.pos + f.rot.column(2) * 0.1034)).norm() < 1e-9);
}

#[test]
fn controller_reaches_targets_and_holds_them() {
    let mut sim = empty_scene();
    let targets = [
        Pose { pos: Vector3::new(0.5, 0.2, 0.25), rot: geom::top_down(0.4) },
        Pose { pos: Vector3::new(0.45, -0.25, 0.1), rot: geom::top_down(-0.9) },
        Pose {
            pos: Vector3::new(0.6, 0.0, 0.35),
            rot: geom::top_down(0.0) * geom::rot_axis(&Vector3::y(), 0.5),
        },
        Pose {
            pos: Vector3::new(0.55, 0.15, 0.3),
            rot: geom::top_down(1.2) * geom::rot_axis(&Vector3::x(), -0.4),
        },
        Pose { pos: Vector3::new(0.65, 0.0, 0.05), rot: geom::top_down(0.0) },
    ];
    for target in targets {
        // An eased path from where the tcp is, as the experts and policies give.
        let from = sim.tcp();
        for k in 0..=60 {
            let s = geom::ease(k as f64 / 40.0);
            let pose = Pose {
                pos: from.pos + (target.pos - from.pos) * s,
                rot: geom::slerp(&from.rot, &target.rot, s),
            };
            sim.step(&Action { pose, gripper: 1.0 });
        }
        let now = sim.tcp();
        let ep = (now.pos - target.pos).norm();
        let er = geom::rot_error(&target.rot, &now.rot).norm();
        assert!(ep < 0.003 && er < 0.02, "target {:?}: off by {ep} m, {er} rad", target.pos);
    }
}

#[test]
fn home_posture_points_the_tcp_down() {
    let mut sim = empty_scene();
    sim.set_arm(&HOME, 1.0);
    let t = sim.tcp();
    assert!((t.rot - geom::top_down(0.0)).norm() < 1e-4);
    assert!((t.pos - Vector3::new(0.307, 0.0, 0.487)).norm() < 2e-3, "{:?}", t.pos);
}

#[test]
fn garbage_actions_are_sanitised_and_the_arm_stays_finite() {
    let mut sim = empty_scene();
    let home = sim.tcp();
    let nan = [f64::NAN, 0.2, f64::INFINITY, 0.0, 0.0, 0.0, f64::NAN, 1.0, 0.0, f64::NAN];
    let a = Action::from_slice(&nan, &home);
    assert!(a.to_array().iter().all(|x| x.is_finite()));
    assert_eq!(a.gripper, 1.0);
    // A target far out of reach: the arm moves at most MAX_JOINT_STEP per joint and step.
    let far =
        Action { pose: Pose { pos: Vector3::new(5.0, -3.0, 4.0), rot: geom::top_down(0.0) }, gripper: 0.0 };
    for _ in 0..30 {
        let before = sim.arm_q();
        sim.step(&far);
        let after = sim.arm_q();
        assert!(after.iter().all(|x| x.is_finite()));
        for i in 0..7 {
            assert!((after[i] - before[i]).abs() < tasks::sim::control::MAX_JOINT_STEP[i] + 0.05);
            assert!(after[i] >= sim.controller.lower[i] - 0.02 && after[i] <= sim.controller.upper[i] + 0.02);
        }
    }
}
