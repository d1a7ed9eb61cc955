//! The evaluator, the policy contract, the observation and the seed streams.

use std::collections::HashSet;

use tasks::sim::{Action, CloudConfig};
use tasks::suite::demos::{DemoConfig, collect};
use tasks::suite::eval::{EpisodeRecord, EvalConfig, evaluate};
use tasks::suite::obs::Observation;
use tasks::suite::policy::{Expert, Idle, Policy, Query, Random, scripted};
use tasks::suite::{self, Episode, demo_seed, eval_seed};

fn seeds(n: u64) -> Vec<(u64, u64)> {
    (0..n).map(|i| (i, eval_seed(7, i))).collect()
}

fn records(runs: Vec<tasks::suite::eval::EpisodeRun>) -> Vec<EpisodeRecord> {
    // Wall time is the one field that is not a function of the episode.
    runs.into_iter().map(|r| EpisodeRecord { seconds: 0.0, ..r.record }).collect()
}

#[test]
fn evaluation_seeds_and_demo_seeds_do_not_overlap() {
    let mut demo = HashSet::new();
    let mut eval = HashSet::new();
    for seed in 0..5 {
        for i in 0..2000 {
            demo.insert(demo_seed(seed, i));
            eval.insert(eval_seed(seed, i));
        }
    }
    assert_eq!(demo.len(), 10_000, "demo seeds repeat");
    assert_eq!(eval.len(), 10_000, "evaluation seeds repeat");
    assert!(demo.is_disjoint(&eval));
    // Not by luck: the streams differ in the top bit.
    assert!(demo.iter().all(|s| s >> 63 == 0) && eval.iter().all(|s| s >> 63 == 1));
}

#[test]
fn the_evaluator_on_the_expert_reproduces_episodes_run_by_hand() {
    for name in ["close_door", "open_box"] {
        let task = suite::find(name).unwrap();
        let runs =
            records(evaluate(task, &seeds(4), &mut Expert::default(), &EvalConfig::default()).unwrap());
        for (r, &(_, seed)) in runs.iter().zip(&seeds(4)) {
            // The same episode without the evaluator: plan at reset, one action per step.
            let mut ep = Episode::reset(task, seed).unwrap();
            let plan = task.expert(&ep.sim, &ep.base).unwrap().actions;
            let (mut success, mut steps) = (false, 0);
            for k in 0..task.max_steps() {
                ep.sim.step(plan.get(k).or(plan.last()).unwrap());
                steps = k + 1;
                if ep.success().unwrap() {
                    success = true;
                    break;
                }
            }
            assert_eq!((r.success, r.steps), (success, steps), "{name} seed {seed}");
        }
        let check = suite::check(task, 4, 7, &mut Expert::default()).unwrap();
        assert_eq!(check.successes, runs.iter().filter(|r| r.success).count());
    }
}

#[test]
fn episodes_in_lock_step_give_the_same_records_as_one_at_a_time() {
    let task = suite::find("close_laptop_lid").unwrap();
    let cfg = EvalConfig { obs_horizon: 2, ..Default::default() };
    let make: [fn() -> Box<dyn Policy>; 3] =
        [|| Box::new(Expert::default()), || Box::new(Random::default()), || Box::new(Idle::default())];
    for policy in make {
        let together = records(evaluate(task, &seeds(5), policy().as_mut(), &cfg).unwrap());
        let alone: Vec<EpisodeRecord> = seeds(5)
            .into_iter()
            .flat_map(|s| records(evaluate(task, &[s], policy().as_mut(), &cfg).unwrap()))
            .collect();
        assert_eq!(together, alone, "{}", policy().name());
    }
}

/// The expert, keeping every observation the evaluator shows it.
struct Watching {
    expert: Expert,
    seen: Vec<Observation>,
}

impl Policy for Watching {
    fn name(&self) -> String {
        "watching expert".into()
    }
    fn reset(&mut self, slot: usize, ep: &Episode) -> Result<(), tasks::sim::SimError> {
        self.expert.reset(slot, ep)
    }
    fn act(&mut self, queries: &[Query<'_>]) -> Vec<Vec<Action>> {
        self.seen.extend(queries.iter().map(|q| q.history[q.history.len() - 1].clone()));
        self.expert.act(queries)
    }
}

#[test]
fn a_demo_step_holds_what_the_evaluator_shows_a_policy_in_the_same_state() {
    let task = suite::find("close_door").unwrap();
    let cloud = CloudConfig { resolution: 24, points: 64, ..Default::default() };
    let set =
        collect(task, &DemoConfig { n: 1, validation: 0, seed: 4, cloud: cloud.clone() }, &|_| {}).unwrap();
    let demo = &set.episodes[0];
    // The evaluator, asked by a policy that reads clouds, on the demo's seed: the same
    // states, so exactly the same observations at every step.
    let mut p = Watching { expert: Expert::default(), seen: Vec::new() };
    let cfg = EvalConfig { cloud, ..Default::default() };
    evaluate(task, &[(0, demo.seed)], &mut p, &cfg).unwrap();
    assert_eq!(p.seen.len(), demo.steps.len());
    for (k, (seen, step)) in p.seen.iter().zip(&demo.steps).enumerate() {
        assert_eq!(seen, &Observation { cloud: step.cloud.clone(), proprio: step.proprio }, "step {k}");
    }
}

#[test]
fn the_cloud_holds_no_robot_base_points_and_keeps_the_table_and_the_gripper_entry_is_binary() {
    let task = suite::find("close_door").unwrap();
    let cloud = CloudConfig { resolution: 64, points: 1024, ..Default::default() };
    let set = collect(task, &DemoConfig { n: 1, validation: 0, seed: 1, cloud }, &|_| {}).unwrap();
    let steps = &set.episodes[0].steps;
    for s in steps {
        assert!(s.cloud.iter().all(|p| p[0] >= 0.1 && p[0] <= 1.0 && p[1].abs() <= 0.65 && p[2] >= -0.05));
        assert!(s.proprio[9] == 0.0 || s.proprio[9] == 1.0, "gripper entry {}", s.proprio[9]);
        assert!(s.action[9] == 0.0 || s.action[9] == 1.0, "expert gripper command {}", s.action[9]);
    }
    // The table top is in the cloud (PointFlowMatch keeps it).
    assert!(steps[0].cloud.iter().filter(|p| p[2].abs() < 0.01).count() > 100);
    // The expert closes its gripper: both values appear.
    assert!(steps.iter().any(|s| s.proprio[9] == 0.0) && steps.iter().any(|s| s.proprio[9] == 1.0));
}

#[test]
fn every_expert_command_is_on_one_side_of_the_gripper_threshold() {
    for task in suite::TASKS {
        let ep = Episode::reset(*task, eval_seed(0, 0)).unwrap();
        let plan = task.expert(&ep.sim, &ep.base).unwrap();
        assert!(plan.actions.iter().all(|a| a.gripper == 0.0 || a.gripper == 1.0), "{}", task.name());
    }
    assert!(scripted("teleport", suite::TASKS[0]).is_err());
}
