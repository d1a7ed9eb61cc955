//! The `flowdistill` binary: thin glue over the library.
use clap::Parser;

fn main() -> std::process::ExitCode {
    harness::cli::main_with(harness::cli::Cli::parse())
}
