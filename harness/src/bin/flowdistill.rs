//! The `flowdistill` binary: thin glue over the library.
use clap::Parser;

fn main() -> std::process::ExitCode {
    // Rust starts with SIGPIPE ignored, so that `println!` to a reader that went away
    // (`flowdistill plan --json | head`) panics. Like other Unix tools, end quietly instead;
    // every archive write is atomic and a lock whose process is gone is taken over, so
    // nothing is left half-written.
    #[cfg(unix)]
    // SAFETY: called first in `main`, before any thread starts; SIG_DFL is a valid handler.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    harness::cli::main_with(harness::cli::Cli::parse())
}
