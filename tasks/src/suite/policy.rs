//! The policy contract: a [`Policy`] acts on a batch of observation histories, one per
//! running episode, and answers each with a sequence of actions. The scripted policies
//! (expert, replay, idle, random) implement it, and a learned policy plugs into the same
//! evaluator ([`super::eval`]).

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::obs::Observation;
use super::{Episode, Task, demo_seed};
use crate::sim::{Action, Pose, SimError, geom};

/// What a policy is asked at a decision point of one episode.
#[derive(Clone, Copy, Debug)]
pub struct Query<'a> {
    /// The episode's place in the batch (stable for the episode's life).
    pub slot: usize,
    /// Control steps taken so far in the episode.
    pub step: usize,
    /// The last `obs_horizon` observations, oldest first; at the episode's start the first
    /// observation is repeated to fill it (as PointFlowMatch pads).
    pub history: &'a [Observation],
}

/// A policy acting on a batch of episodes.
pub trait Policy: Send {
    /// Its name in tables (`expert`, `replay`, ...).
    fn name(&self) -> String;
    /// Whether its observations need point clouds (scripted policies read none).
    fn needs_cloud(&self) -> bool {
        true
    }
    /// A new episode starts in `slot`. Scripted policies may read the simulated state (the
    /// expert plans from it); a learned policy must not.
    fn reset(&mut self, _slot: usize, _episode: &Episode) -> Result<(), SimError> {
        Ok(())
    }
    /// One sequence of at least one action per query, in the queries' order.
    fn act(&mut self, queries: &[Query<'_>]) -> Vec<Vec<Action>>;
}

/// The tcp pose in a proprioception vector.
pub fn proprio_pose(p: &[f32; 10]) -> Pose {
    let v: Vec<f64> = p.iter().map(|&x| x as f64).collect();
    Pose { pos: Vector3::new(v[0], v[1], v[2]), rot: geom::from_rot6d(&v[3..9]) }
}

fn grow<T: Default>(v: &mut Vec<T>, slot: usize) -> &mut T {
    if v.len() <= slot {
        v.resize_with(slot + 1, T::default);
    }
    &mut v[slot]
}

/// A fixed action sequence per slot, played one action per control step; past its end the
/// last action is held (the gripper and pose where the sequence left them).
fn play(seq: &[Action], step: usize, fallback: &Observation) -> Action {
    match seq.get(step).or(seq.last()) {
        Some(a) => *a,
        None => Action { pose: proprio_pose(&fallback.proprio), gripper: 1.0 },
    }
}

/// The task's scripted expert: at reset it plans from the simulated state, then follows its
/// plan whatever it observes.
#[derive(Default)]
pub struct Expert {
    plans: Vec<Vec<Action>>,
    clouds: bool,
}

impl Expert {
    /// The expert asking for clouds in its observations (which it ignores), as demo
    /// recording and the cloud-inclusive benchmarks want.
    pub fn with_clouds() -> Expert {
        Expert { plans: Vec::new(), clouds: true }
    }
}

impl Policy for Expert {
    fn name(&self) -> String {
        "expert".into()
    }
    fn needs_cloud(&self) -> bool {
        self.clouds
    }
    fn reset(&mut self, slot: usize, ep: &Episode) -> Result<(), SimError> {
        *grow(&mut self.plans, slot) = ep.task.expert(&ep.sim, &ep.base)?.actions;
        Ok(())
    }
    fn act(&mut self, queries: &[Query<'_>]) -> Vec<Vec<Action>> {
        queries.iter().map(|q| vec![play(&self.plans[q.slot], q.step, &q.history[0])]).collect()
    }
}

/// The seed of the episode whose expert plan [`Replay`] replays: the first demo episode of
/// demo seed 0.
pub fn replay_source_seed() -> u64 {
    demo_seed(0, 0)
}

/// The expert's action sequence planned once, on the episode seeded [`replay_source_seed`],
/// and replayed open-loop on every episode: the floor a policy that ignores what it sees
/// reaches. A task where this succeeds often is not testing perception.
pub struct Replay {
    actions: Vec<Action>,
}

impl Replay {
    pub fn new(task: &'static dyn Task) -> Result<Replay, SimError> {
        let ep = Episode::reset(task, replay_source_seed())?;
        Ok(Replay { actions: task.expert(&ep.sim, &ep.base)?.actions })
    }
}

impl Policy for Replay {
    fn name(&self) -> String {
        "replay".into()
    }
    fn needs_cloud(&self) -> bool {
        false
    }
    fn act(&mut self, queries: &[Query<'_>]) -> Vec<Vec<Action>> {
        queries.iter().map(|q| vec![play(&self.actions, q.step, &q.history[0])]).collect()
    }
}

/// Holds the tcp pose it starts from, gripper open.
#[derive(Default)]
pub struct Idle {
    start: Vec<Option<Action>>,
}

impl Policy for Idle {
    fn name(&self) -> String {
        "idle".into()
    }
    fn needs_cloud(&self) -> bool {
        false
    }
    fn reset(&mut self, slot: usize, ep: &Episode) -> Result<(), SimError> {
        *grow(&mut self.start, slot) = Some(Action { pose: ep.sim.tcp(), gripper: 1.0 });
        Ok(())
    }
    fn act(&mut self, queries: &[Query<'_>]) -> Vec<Vec<Action>> {
        queries
            .iter()
            .map(|q| {
                let hold = || Action { pose: proprio_pose(&q.history[0].proprio), gripper: 1.0 };
                vec![self.start.get(q.slot).copied().flatten().unwrap_or_else(hold)]
            })
            .collect()
    }
}

/// A random walk: each step a target within 2 cm and 0.1 rad of the observed tcp pose
/// (twice the experts' 1 cm per step), kept above the table, and a random open/close
/// command; seeded per episode from its seed.
#[derive(Default)]
pub struct Random {
    rngs: Vec<Option<ChaCha8Rng>>,
}

impl Policy for Random {
    fn name(&self) -> String {
        "random".into()
    }
    fn needs_cloud(&self) -> bool {
        false
    }
    fn reset(&mut self, slot: usize, ep: &Episode) -> Result<(), SimError> {
        *grow(&mut self.rngs, slot) = Some(ChaCha8Rng::seed_from_u64(ep.seed ^ 0x005E_ED0F_4A4D));
        Ok(())
    }
    fn act(&mut self, queries: &[Query<'_>]) -> Vec<Vec<Action>> {
        queries
            .iter()
            .map(|q| {
                let rng = grow(&mut self.rngs, q.slot)
                    .get_or_insert_with(|| ChaCha8Rng::seed_from_u64(q.slot as u64));
                let now = proprio_pose(&q.history[q.history.len() - 1].proprio);
                let mut r = |a: f64| rng.random_range(-a..a);
                let d = Vector3::new(r(0.02), r(0.02), r(0.02));
                let axis = Vector3::new(r(1.0), r(1.0), r(1.0));
                let rot = geom::rot_axis(&axis, r(0.1)) * now.rot;
                let pos = now.pos + d;
                let pos = Vector3::new(pos.x, pos.y, pos.z.max(0.02));
                let gripper = if rng.random_bool(0.5) { 1.0 } else { 0.0 };
                vec![Action { pose: Pose { pos, rot }, gripper }]
            })
            .collect()
    }
}

/// The scripted policies by name, for `tasks check --policy`.
pub const SCRIPTED: &[&str] = &["expert", "replay", "idle", "random"];

/// Whether `name` is a scripted policy, or the message that says which are.
pub fn known(name: &str) -> Result<(), String> {
    if SCRIPTED.contains(&name) {
        Ok(())
    } else {
        Err(format!("unknown policy '{name}'; known policies: {}", SCRIPTED.join(", ")))
    }
}

/// A scripted policy for `task` by name.
pub fn scripted(name: &str, task: &'static dyn Task) -> Result<Box<dyn Policy>, String> {
    known(name)?;
    Ok(match name {
        "expert" => Box::new(Expert::default()),
        "replay" => Box::new(Replay::new(task).map_err(|e| format!("{}: {e}", task.name()))?),
        "idle" => Box::new(Idle::default()),
        _ => Box::new(Random::default()),
    })
}
