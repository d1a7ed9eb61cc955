//! Tests of the core and the learning code through the real suites. They live here, in the
//! layer above, because `core/` and `learn/` never name a suite, their tests included
//! ([`layering`]); the core's own tests use no suite.

mod engine;
mod layering;
mod plan;
mod settings;
mod spec;
