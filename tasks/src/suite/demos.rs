//! Demo collection: the scripted expert's successful episodes with what the policy sees
//! (point cloud + proprioception, built by [`super::obs::observe`] as the evaluator builds
//! them) and the action it took, at every control step.
//!
//! Attempt i of a collection seeded `seed` is the episode seeded [`demo_seed`]`(seed, i)`;
//! attempts run in lock-step batches through the evaluator and the first `n + validation`
//! successful ones in attempt order are kept: the first `n` for training, the next
//! `validation` for validation (PointFlowMatch: 100 + 10). The same seed and settings give the
//! same demos, bit for bit, on any number of threads.

use super::eval::{EvalConfig, evaluate};
use super::policy::Expert;
use super::{Task, demo_seed};
use crate::sim::{CloudConfig, Pose2, SimError};

/// What to collect.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DemoConfig {
    /// Successful episodes kept for training.
    pub n: usize,
    /// Successful episodes kept for validation, after the training ones.
    pub validation: usize,
    pub seed: u64,
    pub cloud: CloudConfig,
}

/// One control step of a demo: the observation before the action, and the action.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoStep {
    /// `cloud.points` points, world frame.
    pub cloud: Vec<[f32; 3]>,
    /// tcp xyz, first two rotation columns, binary gripper-open.
    pub proprio: [f32; 10],
    /// Target tcp xyz, rot6d, gripper command (1 open, 0 closed).
    pub action: [f32; 10],
}

/// One kept episode.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoEpisode {
    /// Attempt index (the episode's seed is `demo_seed(config.seed, attempt)`).
    pub attempt: u64,
    pub seed: u64,
    pub base: Pose2,
    /// Kept for validation (else for training).
    pub validation: bool,
    pub steps: Vec<DemoStep>,
}

/// A task's demos.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoSet {
    pub task: String,
    pub config: DemoConfig,
    /// Training episodes first, then validation ones.
    pub episodes: Vec<DemoEpisode>,
    /// Attempts whose expert episode failed (and were dropped).
    pub failed: Vec<u64>,
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("{task}: only {kept} of {n} demos after {attempts} attempts (the expert fails too often)")]
    TooManyFailures { task: String, kept: usize, n: usize, attempts: u64 },
}

/// The evaluator's settings for recording demos: one observation and one action per control
/// step.
pub fn record_config(cloud: &CloudConfig) -> EvalConfig {
    EvalConfig { cloud: cloud.clone(), record: true, ..Default::default() }
}

/// An attempt's demo steps (when the expert succeeded) and its base pose.
pub type Recorded = (Option<Vec<DemoStep>>, Pose2);

/// Runs the expert on the attempts `(index, seed)` and returns each attempt's record, in the
/// order given.
pub fn record(
    task: &'static dyn Task,
    attempts: &[(u64, u64)],
    cloud: &CloudConfig,
) -> Result<Vec<Recorded>, SimError> {
    let mut expert = Expert::with_clouds();
    let runs = evaluate(task, attempts, &mut expert, &record_config(cloud))?;
    Ok(runs
        .into_iter()
        .map(|r| {
            let steps = r.trace.into_iter().map(|(o, a)| DemoStep {
                cloud: o.cloud,
                proprio: o.proprio,
                action: a.to_array().map(|x| x as f32),
            });
            (r.record.success.then(|| steps.collect()), r.base)
        })
        .collect())
}

/// Collects `cfg.n + cfg.validation` successful expert demos of `task`; gives up after
/// `2 (n + validation) + 10` attempts. `progress` is told each finished batch's size.
pub fn collect(
    task: &'static dyn Task,
    cfg: &DemoConfig,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DemoSet, DemoError> {
    let want = cfg.n + cfg.validation;
    let limit = 2 * want as u64 + 10;
    let mut episodes = Vec::new();
    let mut failed = Vec::new();
    let mut next = 0u64;
    while episodes.len() < want {
        if next >= limit {
            return Err(DemoError::TooManyFailures {
                task: task.name().into(),
                kept: episodes.len(),
                n: want,
                attempts: next,
            });
        }
        let need = (want - episodes.len()) as u64;
        // Lock-step batches of at most 32 episodes bound the memory of the traces in flight.
        let batch: Vec<(u64, u64)> =
            (next..(next + need.min(32)).min(limit)).map(|i| (i, demo_seed(cfg.seed, i))).collect();
        next += batch.len() as u64;
        let results = record(task, &batch, &cfg.cloud)?;
        progress(batch.len() as u64);
        for (&(i, seed), (steps, base)) in batch.iter().zip(results) {
            match steps {
                Some(steps) if episodes.len() < want => {
                    let validation = episodes.len() >= cfg.n;
                    episodes.push(DemoEpisode { attempt: i, seed, base, validation, steps })
                }
                Some(_) => {}
                None => failed.push(i),
            }
        }
    }
    Ok(DemoSet { task: task.name().into(), config: cfg.clone(), episodes, failed })
}
