//! open_fridge: a closed fridge with a vertical bar handle; pull its door open.

use super::appliance::{Appliance, Goal};

pub const TASK: Appliance = Appliance {
    task: "open_fridge",
    prefix: "fridge",
    door_name: "fridge_door",
    half: [0.15, 0.15, 0.25],
    handle: Some((0.3, 0.46)),
    damping: 0.5,
    spawn_x: (0.76, 0.84),
    spawn_y: 0.1,
    holds: "a fridge (0.30 x 0.30 x 0.50 m cabinet with a shelf), door closed, hinged on its left edge, with a vertical bar handle",
    goal: Goal::Open(70.0 * std::f64::consts::PI / 180.0),
};
