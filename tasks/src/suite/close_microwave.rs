//! close_microwave: a microwave stands with its door open 60-80 deg; push it shut.

use super::appliance::{Appliance, Goal};

pub const TASK: Appliance = Appliance {
    task: "close_microwave",
    prefix: "microwave",
    door_name: "microwave_door",
    half: [0.12, 0.14, 0.11],
    handle: None,
    damping: 0.3,
    spawn_x: (0.66, 0.74),
    spawn_y: 0.17,
    holds: "a microwave (0.24 x 0.28 x 0.22 m cabinet) whose door, hinged on its left edge, stands open 60-80 deg",
    goal: Goal::Close,
};
