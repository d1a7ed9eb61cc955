//! The core of the harness: what to run ([`specfile`] reads a [`spec`]; [`settings`],
//! [`method`], [`plan`]), how to run it ([`engine`], [`slurm`]), where results go
//! ([`archive`], [`tables`], [`provenance`]) and what is read back ([`report`],
//! [`compare`]). Its modules import one another without a circle, in the layers
//! ARCHITECTURE.md lists. It reaches task suites only through [`suite::Suite`] and a
//! [`suite::Registry`] handed to it, and never names one, not even in its tests. Tests in
//! the layer above (`suites/tests/layering.rs`) keep both: one fails if a file of the core,
//! or of `learn`, mentions the `suites` module, the `tasks` crate, or a suite's or task's
//! name in code, another if the core's modules import in a circle.

pub mod archive;
pub mod compare;
pub mod engine;
pub mod learning;
pub mod memory;
pub mod method;
pub mod plan;
pub mod provenance;
pub mod report;
pub mod settings;
pub mod slurm;
pub mod spec;
pub mod specfile;
pub mod stats;
pub mod suite;
pub mod tables;
