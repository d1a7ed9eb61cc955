//! The evaluator: N episodes of one task, reset from their seeds and stepped in lock-step.
//! Each round, the episodes waiting for a decision are observed (physics and clouds in
//! parallel on the rayon pool) and handed to the [`Policy`] as one batch; then every running
//! episode takes one control step (in parallel). Success is read after every control step and
//! ends the episode, as does the task's step limit.
//!
//! Execution rule for predicted pose sequences: of each answer the first `action_horizon`
//! poses are executed, then the policy is asked again (PointFlowMatch: 1, replanning every
//! pose). Each pose is reached in `pose_steps` control steps, the target moving from the last
//! commanded pose to the predicted one along a straight line (rotation: the geodesic) and the
//! gripper command taking the predicted value from the first of them. PointFlowMatch's poses
//! are 3 demo steps apart (its stride), so a policy trained on them runs with `pose_steps` 3;
//! the scripted policies give one action per control step and run with 1. The step limit
//! counts control steps.
//!
//! Every episode is independent of the others in the batch (its own simulation; its cloud
//! samples seeded from its seed and step), so N episodes in lock-step give the same records as
//! N episodes one at a time, for any policy whose answer to a query depends on that query
//! alone. A learned policy's does only up to rounding: its net answers the batch's queries at
//! once, and matrix products round differently at another batch size, which a long episode
//! can amplify (a cpu-profile expert's episodes run alone ended up to eight steps away from
//! their batched length, 3 of 8); to see an evaluated episode again, run its whole batch.

use std::collections::VecDeque;
use std::time::Instant;

use rayon::prelude::*;

use super::obs::{Observation, observe};
use super::policy::{Policy, Query};
use super::{Episode, Task};
use crate::sim::{Action, CameraRig, CloudConfig, Pose, Pose2, SimError, geom};

/// How episodes are run.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalConfig {
    /// Observations per query (PointFlowMatch: 2).
    pub obs_horizon: usize,
    /// Poses executed from each answer before the next query (PointFlowMatch: 1).
    pub action_horizon: usize,
    /// Control steps per executed pose (see the module's execution rule).
    pub pose_steps: usize,
    /// How clouds are made, for policies that read them.
    pub cloud: CloudConfig,
    /// Keep every decision's observation and the first control action taken on it.
    pub record: bool,
    /// Keep each episode's state at reset and after every control step ([`StepState`]): the
    /// small trajectory a picture of the episode is drawn from.
    pub states: bool,
    /// When > 0, episodes end after at most this many control steps (or the task's own limit
    /// when that is lower): a cap for test-sized runs. 0: the task's limit.
    pub max_steps: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            obs_horizon: 1,
            action_horizon: 1,
            pose_steps: 1,
            cloud: CloudConfig::default(),
            record: false,
            states: false,
            max_steps: 0,
        }
    }
}

/// One episode's outcome.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeRecord {
    pub task: String,
    /// Its index in the run (episode i of a check is seeded `eval_seed(seed, i)`).
    pub index: u64,
    pub seed: u64,
    pub success: bool,
    /// Control steps taken (success is checked after each).
    pub steps: usize,
    /// Wall time spent on this episode's reset, observations and steps (not the policy's).
    pub seconds: f64,
}

/// The simulated state at one step of an episode (reading it changes nothing).
#[derive(Clone, Debug, PartialEq)]
pub struct StepState {
    /// The tcp's position (world, m) and the first two columns of its rotation.
    pub tcp: [f64; 9],
    /// The gripper's opening in [0, 1] ([`crate::sim::Sim::gripper_opening`]).
    pub gripper: f64,
    /// The gripper command in force (1 open, 0 closed).
    pub command: f64,
    /// Every generalised coordinate of the scene: the arm's and fingers' joints and the
    /// task's own (hinges, slides, free bodies), in the compiled model's order.
    pub qpos: Vec<f64>,
}

impl StepState {
    fn of(sim: &crate::sim::Sim, command: f64) -> StepState {
        let p = sim.tcp();
        let r = geom::rot6d(&p.rot);
        StepState {
            tcp: [p.pos.x, p.pos.y, p.pos.z, r[0], r[1], r[2], r[3], r[4], r[5]],
            gripper: sim.gripper_opening(),
            command,
            qpos: sim.data.qpos().to_vec(),
        }
    }
}

/// An episode's outcome with where its base stood and, when recording, its trace.
#[derive(Clone, Debug)]
pub struct EpisodeRun {
    pub record: EpisodeRecord,
    pub base: Pose2,
    /// (observation, first control action taken on it) per decision, when recording.
    pub trace: Vec<(Observation, Action)>,
    /// The state at reset and after each control step, when [`EvalConfig::states`].
    pub states: Vec<StepState>,
}

struct Slot {
    ep: Episode,
    index: u64,
    history: Vec<Observation>,
    queue: VecDeque<Action>,
    /// The last control action given (the tcp pose and an open gripper before the first).
    target: Action,
    steps: usize,
    success: bool,
    seconds: f64,
    trace: Vec<(Observation, Action)>,
    states: Vec<StepState>,
}

impl Slot {
    /// Ended: succeeded, or out of control steps.
    fn done(&self, max: usize) -> bool {
        self.success || self.steps >= max
    }
    fn waiting(&self, max: usize) -> bool {
        !self.done(max) && self.queue.is_empty()
    }
}

/// Runs the episodes `(index, seed)` of `task` with `policy` in lock-step (see the module).
pub fn evaluate(
    task: &'static dyn Task,
    episodes: &[(u64, u64)],
    policy: &mut dyn Policy,
    cfg: &EvalConfig,
) -> Result<Vec<EpisodeRun>, SimError> {
    let rig = CameraRig::default();
    let cloud = policy.needs_cloud().then_some(&cfg.cloud);
    let (obs_h, act_h, pose_steps) =
        (cfg.obs_horizon.max(1), cfg.action_horizon.max(1), cfg.pose_steps.max(1));
    let max = match cfg.max_steps {
        0 => task.max_steps(),
        cap => cap.min(task.max_steps()),
    };
    let mut slots: Vec<Slot> = episodes
        .par_iter()
        .map(|&(index, seed)| {
            let t0 = Instant::now();
            let ep = Episode::reset(task, seed)?;
            let target = Action { pose: ep.sim.tcp(), gripper: 1.0 };
            let states = if cfg.states { vec![StepState::of(&ep.sim, target.gripper)] } else { Vec::new() };
            Ok(Slot {
                ep,
                index,
                history: Vec::new(),
                queue: VecDeque::new(),
                target,
                steps: 0,
                success: false,
                seconds: t0.elapsed().as_secs_f64(),
                trace: Vec::new(),
                states,
            })
        })
        .collect::<Result<_, SimError>>()?;
    for (i, s) in slots.iter().enumerate() {
        policy.reset(i, &s.ep)?;
    }
    while slots.iter().any(|s| !s.done(max)) {
        slots.par_iter_mut().filter(|s| s.waiting(max)).for_each(|s| {
            let t0 = Instant::now();
            let o = observe(&mut s.ep.sim, &rig, cloud, s.ep.seed, s.steps);
            if s.history.is_empty() {
                s.history = vec![o; obs_h];
            } else {
                s.history.remove(0);
                s.history.push(o);
            }
            s.seconds += t0.elapsed().as_secs_f64();
        });
        let waiting: Vec<usize> = (0..slots.len()).filter(|&i| slots[i].waiting(max)).collect();
        if !waiting.is_empty() {
            let queries: Vec<Query<'_>> = waiting
                .iter()
                .map(|&i| Query { slot: i, step: slots[i].steps, history: &slots[i].history })
                .collect();
            let answers = policy.act(&queries);
            drop(queries);
            for (k, &i) in waiting.iter().enumerate() {
                let s = &mut slots[i];
                let poses = answers.get(k).map(|a| a.as_slice()).unwrap_or(&[]);
                let mut from = s.target;
                for a in poses.iter().take(act_h) {
                    for j in 1..=pose_steps {
                        s.queue.push_back(towards(&from, a, j as f64 / pose_steps as f64));
                    }
                    from = *a;
                }
                // An empty answer holds the last target for a step.
                if s.queue.is_empty() {
                    s.queue.push_back(s.target);
                }
                if cfg.record {
                    let o = s.history[s.history.len() - 1].clone();
                    s.trace.push((o, s.queue[0]));
                }
            }
        }
        slots.par_iter_mut().filter(|s| !s.done(max)).try_for_each(|s| -> Result<(), SimError> {
            let t0 = Instant::now();
            let a = s.queue.pop_front().unwrap_or(s.target);
            s.ep.sim.step(&a);
            s.target = a;
            s.steps += 1;
            s.success = s.ep.success()?;
            if cfg.states {
                s.states.push(StepState::of(&s.ep.sim, a.gripper));
            }
            s.seconds += t0.elapsed().as_secs_f64();
            Ok(())
        })?;
    }
    Ok(slots
        .into_iter()
        .map(|s| EpisodeRun {
            record: EpisodeRecord {
                task: task.name().into(),
                index: s.index,
                seed: s.ep.seed,
                success: s.success,
                steps: s.steps,
                seconds: s.seconds,
            },
            base: s.ep.base,
            trace: s.trace,
            states: s.states,
        })
        .collect())
}

/// The control action a fraction `s` of the way from `from`'s pose to `to`'s, with `to`'s
/// gripper command.
fn towards(from: &Action, to: &Action, s: f64) -> Action {
    if s >= 1.0 {
        return *to;
    }
    let pose = Pose {
        pos: from.pose.pos + (to.pose.pos - from.pose.pos) * s,
        rot: geom::slerp(&from.pose.rot, &to.pose.rot, s),
    };
    Action { pose, gripper: to.gripper }
}
