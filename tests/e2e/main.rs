//! End-to-end tests: they drive the `flowdistill` binary as a user would, each in a fresh
//! temporary directory, and the library where a test needs a suite of its own (the fake
//! suite of `fake_suite/`). Split by subject; shared helpers in `support`.

mod archive;
mod bad_input;
mod dag;
mod docs;
mod fake_suite;
mod latex;
mod panda;
mod run;
mod slurm;
mod support;
