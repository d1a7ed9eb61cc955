//! What a cell does: [`Job`], a data cell or a model trained by a learning [`Method`], and
//! the [`MethodName`]s a spec lists. The bottom of the core: it imports nothing of it.

use serde::{Deserialize, Serialize};

use crate::learn::lambda::LambdaSchedule;
use crate::learn::methods::Method;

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

/// What a cell does: a suite's data, or a model trained by a [`Method`], the objective the
/// training loop runs (the one type of a method from the plan to the loop; [`MethodName`]
/// is only the spec's and the tables' name of it). `match`es on it are exhaustive. It
/// serialises as `{"kind": "data" | "model", "method": NAME, ...}`, `NAME` being the
/// method's name or, for a data cell, the data's (`demos`), with an expert's `task` and a
/// velocity student's `lambda`: what ids hash, so the settings a student's method carries
/// (target's samples per state, amalgamation's weight and width) are hashed as settings,
/// not here.
#[derive(Debug, Clone, PartialEq)]
pub enum Job {
    /// A suite's data for one task (`data` names it: `demos`); no training seed.
    Data { task: String, data: &'static str },
    /// A single-task CFM expert: Eq. 4 ([`Method::Cfm`]) on one task's data.
    Expert { task: String },
    /// A student of the cell's task set, trained by `method` from its tasks' data (and its
    /// experts, when the method learns from them): [`Method::Cfm`] on the pooled data is the
    /// naive student.
    Student(Method),
}

impl Serialize for Job {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(None)?;
        m.serialize_entry("kind", if self.method_name().is_some() { "model" } else { "data" })?;
        m.serialize_entry("method", self.name())?;
        match self {
            Job::Data { task, .. } | Job::Expert { task } => m.serialize_entry("task", task)?,
            Job::Student(Method::Velocity { lambda }) => m.serialize_entry("lambda", lambda)?,
            Job::Student(Method::Cfm | Method::Amalgamation { .. } | Method::Target { .. }) => {}
        }
        m.end()
    }
}

impl Job {
    /// The name of a model cell's method; `None` for a data cell.
    pub fn method_name(&self) -> Option<MethodName> {
        match self {
            Job::Data { .. } => None,
            Job::Expert { .. } => Some(MethodName::Expert),
            Job::Student(m) => Some(match m {
                Method::Cfm => MethodName::Naive,
                Method::Amalgamation { .. } => MethodName::Amalgamation,
                Method::Target { .. } => MethodName::Target,
                Method::Velocity { .. } => MethodName::Velocity,
            }),
        }
    }
    /// What a model cell trains by; `None` for a data cell.
    pub fn method(&self) -> Option<&Method> {
        match self {
            Job::Data { .. } => None,
            Job::Expert { .. } => Some(&Method::Cfm),
            Job::Student(m) => Some(m),
        }
    }
    /// The `method` column: a method's name, or the data's (`demos`).
    pub fn name(&self) -> &'static str {
        match self {
            Job::Data { data, .. } => data,
            other => other.method_name().map(MethodName::as_str).unwrap_or_default(),
        }
    }
    pub fn lambda(&self) -> Option<&LambdaSchedule> {
        match self {
            Job::Student(Method::Velocity { lambda }) => Some(lambda),
            _ => None,
        }
    }
    /// `expert[a]`, `naive`, `velocity[0.5]`, `demos[close_door]`.
    pub fn label(&self) -> String {
        match self {
            Job::Data { task, data } => format!("{data}[{task}]"),
            Job::Expert { task } => format!("expert[{task}]"),
            Job::Student(Method::Velocity { lambda }) => format!("velocity[{}]", lambda.label()),
            other => other.name().to_string(),
        }
    }
}
