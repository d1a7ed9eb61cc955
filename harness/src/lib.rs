//! flowdistill: a sweep harness for multi-task policies distilled from single-task
//! conditional-flow-matching experts.
//!
//! The way of a sweep: [`core::spec`] (YAML -> validated `Spec`) -> [`core::plan`] (cells, a
//! DAG with content hashes) -> [`core::engine`] (runs cells in dependency order, resumes,
//! isolates failures) -> the spec's suite ([`suites`]: trains and evaluates a cell with
//! [`learn`], or collects its data) -> [`core::archive`] (cell folders, parquet tables,
//! manifest) -> [`core::report`] (tables and figures from the archive alone). The core
//! reaches the suites only through [`core::suite::Suite`].

pub mod cli;
pub mod core;
pub mod learn;
pub mod suites;
