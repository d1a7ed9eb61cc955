//! The task suites. Each is one folder here with a type that implements
//! [`crate::core::suite::Suite`]; [`registry`] lists them, one line each. Adding a suite is
//! a folder and a line (the recipe is in README; `tests/e2e/fake_suite/` does it in a test).

pub mod panda;
pub mod toy;

use std::process::ExitCode;

use crate::core::suite::{CommandFailure, Registry};

/// Every suite this build knows, the default (`toy`) first.
pub fn registry() -> Registry {
    Registry::new(vec![&toy::TOY, &panda::PANDA])
}

/// The suites' own commands, one line per suite that has some: they join the command line
/// beside the core's (`flowdistill tasks ...` is the Panda suite's).
#[derive(Debug, clap::Subcommand)]
pub enum SuiteCommand {
    #[command(flatten)]
    Panda(panda::cli::Command),
}

impl SuiteCommand {
    pub fn run(self, registry: &Registry) -> Result<ExitCode, CommandFailure> {
        match self {
            SuiteCommand::Panda(c) => c.run(registry),
        }
    }
}

#[cfg(test)]
mod tests;
