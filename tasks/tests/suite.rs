//! The Panda suite: scenes, success conditions, experts, demo collection.

use tasks::sim::CloudConfig;
use tasks::suite::demos::{DemoConfig, collect};
use tasks::suite::policy::{Expert, Idle};
use tasks::suite::{self, Episode, TASKS, episode_seed};

#[test]
fn sixteen_tasks_with_unique_names_and_the_papers_eight_first() {
    assert_eq!(TASKS.len(), 16);
    let names: Vec<&str> = TASKS.iter().map(|t| t.name()).collect();
    let mut sorted = names.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), 16);
    let paper = [
        "unplug_charger",
        "close_door",
        "open_box",
        "open_fridge",
        "take_frame_off_hanger",
        "open_oven",
        "put_books_on_bookshelf",
        "take_shoes_out_of_box",
    ];
    assert_eq!(&names[..8], &paper);
    let err = suite::find("open_drawer").err().expect("unknown task");
    assert!(err.contains("open_fridge") && err.contains("open_drawer"), "{err}");
}

#[test]
fn every_scene_compiles_and_starts_unsolved() {
    for task in TASKS {
        for i in 0..3 {
            let ep =
                Episode::reset(*task, episode_seed(11, i)).unwrap_or_else(|e| panic!("{}: {e}", task.name()));
            assert!(!ep.success().unwrap(), "{} starts solved (seed {i})", task.name());
            let sp = task.spawn();
            assert!(ep.base.yaw.abs() <= sp.yaw + 1e-12 && ep.base.x >= sp.x.0 && ep.base.x <= sp.x.1);
        }
    }
}

#[test]
fn resets_are_deterministic_and_seeds_differ() {
    for task in TASKS {
        let a = Episode::reset(*task, 5).unwrap();
        let b = Episode::reset(*task, 5).unwrap();
        let c = Episode::reset(*task, 6).unwrap();
        assert_eq!(a.sim.xml, b.sim.xml, "{}", task.name());
        assert_eq!(a.sim.data.qpos(), b.sim.data.qpos(), "{}", task.name());
        assert_ne!(a.base, c.base, "{}", task.name());
    }
}

#[test]
fn success_conditions_hold_on_hand_set_solved_states_and_not_on_near_misses() {
    for task in TASKS {
        for (solved, want) in [(true, true), (false, false)] {
            let mut ep = Episode::reset(*task, episode_seed(3, 0)).unwrap();
            let (base, init) = (ep.base, ep.init.clone());
            task.hand_set(&mut ep.sim, &base, &init, solved).unwrap();
            assert_eq!(ep.success().unwrap(), want, "{}: hand-set solved={solved}", task.name());
        }
    }
}

#[test]
fn experts_succeed_on_a_few_seeds_of_every_task_and_idle_does_not() {
    for task in TASKS {
        let r = suite::check(*task, 3, 42, &mut Expert::default()).unwrap();
        assert_eq!(r.successes, 3, "{}: expert failed episodes {:?}", task.name(), r.failed);
        assert!(r.mean_steps < task.max_steps() as f64);
        let idle = suite::check(*task, 1, 42, &mut Idle::default()).unwrap();
        assert_eq!(idle.successes, 0, "{}: idle succeeds", task.name());
    }
}

#[test]
fn demo_collection_is_deterministic_across_thread_counts() {
    let task = suite::find("close_door").unwrap();
    let cfg = DemoConfig {
        n: 2,
        validation: 1,
        seed: 9,
        cloud: CloudConfig { resolution: 24, points: 64, ..Default::default() },
    };
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let a = one.install(|| collect(task, &cfg, &|_| {})).unwrap();
    let b = two.install(|| collect(task, &cfg, &|_| {})).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.episodes.len(), 3);
    assert_eq!(a.episodes.iter().map(|e| e.validation).collect::<Vec<_>>(), [false, false, true]);
    let ep = &a.episodes[0];
    assert!(ep.steps.len() > 20);
    for s in &ep.steps {
        assert_eq!(s.cloud.len(), 64);
        assert!(s.cloud.iter().all(|p| p.iter().all(|x| x.is_finite()) && p[2] >= -0.05));
        assert!((0.0..=1.0).contains(&s.action[9]));
    }
    let other = collect(task, &DemoConfig { seed: 10, ..cfg.clone() }, &|_| {}).unwrap();
    assert_ne!(a.episodes[0].steps[0].cloud, other.episodes[0].steps[0].cloud);
}

#[test]
fn the_oven_door_and_the_laptop_lid_keep_their_angle_when_released() {
    for (task, joint) in [("open_oven", "oven_hinge"), ("close_laptop_lid", "laptop_hinge")] {
        for deg in [30.0f64, 60.0, 90.0] {
            let mut ep = Episode::reset(suite::find(task).unwrap(), episode_seed(4, 0)).unwrap();
            let j = ep.sim.joint(joint).unwrap();
            ep.sim.set_joint_value(j, deg.to_radians());
            // Two seconds with nothing touching it.
            ep.sim.settle(40);
            let now = ep.sim.joint_value(j).to_degrees();
            assert!((now - deg).abs() < 2.0, "{task}: released at {deg} deg, it moved to {now:.1}");
        }
    }
}

#[test]
fn a_book_dropped_top_down_beside_the_shelf_does_not_succeed() {
    let task = suite::find("put_books_on_bookshelf").unwrap();
    for y in [-0.25, 0.25] {
        let mut ep = Episode::reset(task, episode_seed(6, 0)).unwrap();
        let j = ep.sim.joint("book_free").unwrap();
        let at = ep.base.point([0.0, y, 0.12]);
        ep.sim.set_free_pos(j, at);
        ep.sim.settle(30);
        assert!(!ep.success().unwrap(), "a book dropped at y {y} beside the shelf counts as shelved");
    }
}
