//! The MuJoCo Franka Panda suite: RLBench's tasks rebuilt from primitives with real joints,
//! each a value of [`Task`], all registered in [`TASKS`].
//!
//! An episode ([`Episode::reset`]) draws the task base's position and yaw from the seed
//! within RLBench's bounds, composes the scene around the Panda, compiles it, and lets the
//! task set its initial state (door angles, ...). Objects move only through simulated
//! contact; success is read from the simulated state after every control step and ends the
//! episode, as does the task's step limit.

pub mod appliance;
pub mod demos;
pub mod door;
pub mod eval;
pub mod flap;
pub mod obs;
pub mod parts;
pub mod pick;
pub mod plan;
pub mod policy;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::sim::{Pose2, SceneParts, Sim, SimError};
pub use plan::Plan;
pub use policy::Policy;

/// Declares each task's module (a file beside this one) and lists its value in [`TASKS`],
/// in one line per task.
macro_rules! registry {
    ($($module:ident :: $value:ident),* $(,)?) => {
        $(mod $module;)*
        /// Every task, in the paper's order (its 8, then the 8 more for K = 16).
        pub static TASKS: &[&dyn Task] = &[$(&$module::$value),*];
    };
}

// Adding a task: its file in this folder and one line here.
registry! {
    unplug_charger::UnplugCharger,
    close_door::CloseDoor,
    open_box::OpenBox,
    open_fridge::TASK,
    take_frame_off_hanger::TakeFrameOffHanger,
    open_oven::OpenOven,
    put_books_on_bookshelf::PutBooksOnBookshelf,
    take_shoes_out_of_box::TakeShoesOutOfBox,
    take_lid_off_saucepan::TakeLidOffSaucepan,
    close_microwave::TASK,
    open_microwave::TASK,
    close_fridge::TASK,
    toilet_seat_up::ToiletSeatUp,
    close_laptop_lid::CloseLaptopLid,
    phone_on_base::PhoneOnBase,
    take_umbrella_out_of_umbrella_stand::TakeUmbrellaOutOfUmbrellaStand,
}

/// The task called `name`, or the list of known names.
pub fn find(name: &str) -> Result<&'static dyn Task, String> {
    TASKS.iter().copied().find(|t| t.name() == name).ok_or_else(|| {
        let names: Vec<&str> = TASKS.iter().map(|t| t.name()).collect();
        format!("unknown task '{name}'; known tasks: {}", names.join(", "))
    })
}

/// Where a task's base may be placed: x and y ranges on the table (m, robot frame) and the
/// yaw range (+-, rad).
#[derive(Clone, Copy, Debug)]
pub struct Spawn {
    pub x: (f64, f64),
    pub y: (f64, f64),
    pub yaw: f64,
}

/// One task of the suite.
pub trait Task: Sync + Send {
    /// RLBench's name, e.g. `open_fridge`.
    fn name(&self) -> &'static str;
    /// What the scene holds, for `tasks list`.
    fn holds(&self) -> &'static str;
    /// The success condition in words, for `tasks list`.
    fn success_condition(&self) -> &'static str;
    /// Base placement bounds.
    fn spawn(&self) -> Spawn;
    /// Control steps before an episode is cut off.
    fn max_steps(&self) -> usize {
        200
    }
    /// The task's bodies around its base pose.
    fn scene(&self, base: &Pose2) -> SceneParts;
    /// Sets the initial state after compilation (e.g. a door's opening angle) and returns the
    /// numbers the success check compares against (e.g. that angle).
    fn init(&self, _sim: &mut Sim, _rng: &mut ChaCha8Rng) -> Result<Vec<f64>, SimError> {
        Ok(Vec::new())
    }
    /// RLBench's success condition, read from the simulated state.
    fn success(&self, sim: &Sim, init: &[f64]) -> Result<bool, SimError>;
    /// Puts the scene by hand (joint values, object poses; no physics step) into a state that
    /// meets the success condition (`solved`) or narrowly misses it, for the tests of the
    /// condition itself.
    fn hand_set(&self, sim: &mut Sim, base: &Pose2, init: &[f64], solved: bool) -> Result<(), SimError>;
    /// The scripted expert's plan from the state at reset.
    fn expert(&self, sim: &Sim, base: &Pose2) -> Result<Plan, SimError>;
}

/// Set in every evaluation seed and clear in every demo seed: the two never meet.
const EVAL_BIT: u64 = 1 << 63;

/// The seed of demo attempt `i` of a collection seeded `seed` (top bit clear).
pub fn demo_seed(seed: u64, i: u64) -> u64 {
    episode_seed(seed, i) & !EVAL_BIT
}

/// The seed of evaluation episode `i` of a run seeded `seed`: its own derived stream (the
/// seed mixed with a constant first) with the top bit set, so no evaluation episode is ever
/// a demo episode, whatever the two seeds.
pub fn eval_seed(seed: u64, i: u64) -> u64 {
    episode_seed(seed ^ 0xE7A1_0000_5EED_0001, i) | EVAL_BIT
}

/// A 64-bit hash of a run's seed and an index (SplitMix64 of both), so episodes are
/// independent and any one can be replayed alone.
pub fn episode_seed(seed: u64, i: u64) -> u64 {
    let mut z = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(i).wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A reset episode of a task.
pub struct Episode {
    pub task: &'static dyn Task,
    pub seed: u64,
    pub base: Pose2,
    pub sim: Sim,
    pub init: Vec<f64>,
    pub rng: ChaCha8Rng,
}

impl Episode {
    /// Draws the base pose from `seed`, builds and compiles the scene, sets the initial state.
    pub fn reset(task: &'static dyn Task, seed: u64) -> Result<Episode, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let sp = task.spawn();
        let base = Pose2 {
            x: rng.random_range(sp.x.0..=sp.x.1),
            y: rng.random_range(sp.y.0..=sp.y.1),
            yaw: rng.random_range(-sp.yaw..=sp.yaw),
        };
        let xml = crate::sim::scene::compose(&task.scene(&base));
        let mut sim = Sim::new(xml)?;
        let init = task.init(&mut sim, &mut rng)?;
        // Let contacts settle (objects resting on supports) before the first observation.
        sim.settle(4);
        Ok(Episode { task, seed, base, sim, init, rng })
    }

    pub fn success(&self) -> Result<bool, SimError> {
        self.task.success(&self.sim, &self.init)
    }
}

/// Per-task result of [`check`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CheckResult {
    pub task: String,
    pub policy: String,
    pub episodes: usize,
    pub successes: usize,
    pub mean_steps: f64,
    /// Indices of the failed episodes (episode i is seeded `eval_seed(seed, i)`).
    pub failed: Vec<u64>,
}

/// Runs `episodes` evaluation episodes of `task` with `policy` (episode i seeded
/// [`eval_seed`]`(seed, i)`) through the lock-step evaluator, physics over the rayon pool.
pub fn check(
    task: &'static dyn Task,
    episodes: usize,
    seed: u64,
    policy: &mut dyn Policy,
) -> Result<CheckResult, SimError> {
    let seeds: Vec<(u64, u64)> = (0..episodes as u64).map(|i| (i, eval_seed(seed, i))).collect();
    let runs = eval::evaluate(task, &seeds, policy, &eval::EvalConfig::default())?;
    let successes = runs.iter().filter(|r| r.record.success).count();
    let steps: usize = runs.iter().map(|r| r.record.steps).sum();
    Ok(CheckResult {
        task: task.name().into(),
        policy: policy.name(),
        episodes,
        successes,
        mean_steps: if episodes > 0 { steps as f64 / episodes as f64 } else { 0.0 },
        failed: runs.iter().filter(|r| !r.record.success).map(|r| r.record.index).collect(),
    })
}
