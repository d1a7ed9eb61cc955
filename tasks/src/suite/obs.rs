//! What a policy sees, built in one place for demos and the evaluator alike: the point cloud
//! of the five cameras (when asked for) and PointFlowMatch's 10-D proprioception.

use crate::sim::{CameraRig, CloudConfig, Sim};

/// One observation: the cloud (empty when the policy reads none) and the proprioception
/// (tcp xyz, first two rotation columns, binary gripper-open).
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// `cloud.points` points, world frame; empty when no cloud was asked for.
    pub cloud: Vec<[f32; 3]>,
    pub proprio: [f32; 10],
}

/// Seed of the cloud sampling of control step `step` of the episode seeded `episode`.
pub fn cloud_seed(episode: u64, step: usize) -> u64 {
    super::episode_seed(episode, step as u64)
}

/// The observation of `sim` now, at control step `step` of the episode seeded `episode`.
/// Deterministic in the state, the episode seed and the step.
pub fn observe(
    sim: &mut Sim,
    rig: &CameraRig,
    cloud: Option<&CloudConfig>,
    episode: u64,
    step: usize,
) -> Observation {
    let cloud = match cloud {
        Some(cfg) => rig.cloud(sim, cfg, cloud_seed(episode, step)).points,
        None => Vec::new(),
    };
    Observation { cloud, proprio: sim.proprio().map(|x| x as f32) }
}
