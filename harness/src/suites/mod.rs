//! The task suites. Each is one folder here with a type that implements
//! [`crate::core::suite::Suite`]; [`registry`] lists them, one line each. Adding a suite is
//! a folder and a line (the recipe is in README; `tests/e2e/fake_suite/` does it in a test).

pub mod panda;
pub mod toy;

use crate::core::suite::Registry;

/// Every suite this build knows, the default (`toy`) first.
pub fn registry() -> Registry {
    Registry::new(vec![&toy::TOY, &panda::PANDA])
}

#[cfg(test)]
mod tests;
