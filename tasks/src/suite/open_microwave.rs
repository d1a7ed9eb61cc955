//! open_microwave: a closed microwave with a vertical bar handle; pull its door open.

use super::appliance::{Appliance, Goal};

pub const TASK: Appliance = Appliance {
    task: "open_microwave",
    prefix: "microwave",
    door_name: "microwave_door",
    half: [0.12, 0.14, 0.11],
    handle: Some((0.05, 0.19)),
    damping: 0.3,
    spawn_x: (0.82, 0.9),
    spawn_y: 0.1,
    holds: "a microwave (0.24 x 0.28 x 0.22 m cabinet), door closed, hinged on its left edge, with a vertical bar handle",
    goal: Goal::Open(70.0 * std::f64::consts::PI / 180.0),
};
