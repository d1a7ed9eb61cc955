//! What a cell does: [`Job`], a data cell or a model trained by one of the [`MethodName`]s.
//! The bottom of the core: it imports nothing of it.

use serde::{Deserialize, Serialize};

use crate::learn::lambda::LambdaSchedule;

/// The method names a spec may list.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MethodName {
    Expert,
    Naive,
    Amalgamation,
    Target,
    Velocity,
}

impl MethodName {
    pub const ALL: [MethodName; 5] = [
        MethodName::Expert,
        MethodName::Naive,
        MethodName::Amalgamation,
        MethodName::Target,
        MethodName::Velocity,
    ];
    pub fn as_str(self) -> &'static str {
        match self {
            MethodName::Expert => "expert",
            MethodName::Naive => "naive",
            MethodName::Amalgamation => "amalgamation",
            MethodName::Target => "target",
            MethodName::Velocity => "velocity",
        }
    }
    /// Whether its students learn from the task experts (lambda = 0 velocity is planned as
    /// the naive cell, so it never asks).
    pub fn needs_experts(self) -> bool {
        match self {
            MethodName::Expert | MethodName::Amalgamation | MethodName::Target | MethodName::Velocity => true,
            MethodName::Naive => false,
        }
    }
}

/// What a cell does. One variant per kind of work; `match`es on it are exhaustive. It
/// serialises as `{"kind": "data" | "model", "method": NAME, ...its fields}`, `NAME` being
/// the method or, for a data cell, the data's name (`demos`).
#[derive(Debug, Clone, PartialEq)]
pub enum Job {
    /// A suite's data for one task (`data` names it: `demos`); no training seed.
    Data { task: String, data: &'static str },
    /// A single-task CFM expert (Eq. 4 on one task's data).
    Expert { task: String },
    /// Naive multi-task: Eq. 4 on the pooled data (also Eq. 6 with lambda = 0).
    Naive,
    /// Knowledge amalgamation (common feature learning) from the experts.
    Amalgamation,
    /// Target-distribution distillation (Eq. 7): experts' samples added to the data.
    Target,
    /// Velocity-field distillation, Eq. 6 with `lambda` (lambda = 1: Eq. 5 alone).
    Velocity { lambda: LambdaSchedule },
}

impl Serialize for Job {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(None)?;
        m.serialize_entry("kind", if self.method().is_some() { "model" } else { "data" })?;
        m.serialize_entry("method", self.name())?;
        match self {
            Job::Data { task, .. } | Job::Expert { task } => m.serialize_entry("task", task)?,
            Job::Velocity { lambda } => m.serialize_entry("lambda", lambda)?,
            Job::Naive | Job::Amalgamation | Job::Target => {}
        }
        m.end()
    }
}

impl Job {
    /// The method of a model cell; `None` for a data cell.
    pub fn method(&self) -> Option<MethodName> {
        match self {
            Job::Data { .. } => None,
            Job::Expert { .. } => Some(MethodName::Expert),
            Job::Naive => Some(MethodName::Naive),
            Job::Amalgamation => Some(MethodName::Amalgamation),
            Job::Target => Some(MethodName::Target),
            Job::Velocity { .. } => Some(MethodName::Velocity),
        }
    }
    /// The `method` column: a method's name, or the data's (`demos`).
    pub fn name(&self) -> &'static str {
        match self {
            Job::Data { data, .. } => data,
            other => other.method().map(MethodName::as_str).unwrap_or_default(),
        }
    }
    pub fn lambda(&self) -> Option<&LambdaSchedule> {
        match self {
            Job::Velocity { lambda } => Some(lambda),
            _ => None,
        }
    }
    /// `expert[a]`, `naive`, `velocity[0.5]`, `demos[close_door]`.
    pub fn label(&self) -> String {
        match self {
            Job::Data { task, data } => format!("{data}[{task}]"),
            Job::Expert { task } => format!("expert[{task}]"),
            Job::Velocity { lambda } => format!("velocity[{}]", lambda.label()),
            other => other.name().to_string(),
        }
    }
}
