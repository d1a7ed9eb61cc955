//! close_fridge: a fridge stands with its door open 60-80 deg; push it shut.

use super::appliance::{Appliance, Goal};

pub const TASK: Appliance = Appliance {
    task: "close_fridge",
    prefix: "fridge",
    door_name: "fridge_door",
    half: [0.15, 0.15, 0.25],
    handle: None,
    damping: 0.5,
    spawn_x: (0.6, 0.7),
    spawn_y: 0.1,
    holds: "a fridge (0.30 x 0.30 x 0.50 m cabinet with a shelf) whose door, hinged on its left edge, stands open 60-80 deg",
    goal: Goal::Close,
};
