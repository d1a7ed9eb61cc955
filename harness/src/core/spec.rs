//! A sweep spec as the core plans it: a validated [`Spec`], its tasks ([`TaskDef`], read
//! from [`TaskEntry`]s by their suite), and the located errors reading one gives
//! ([`SpecError`], [`Ctx`]). Reading a spec file against the suites is
//! [`super::specfile`]'s; this module imports only the settings below it.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{self, Deserializer, MapAccess, Visitor};
use serde::{Deserialize, Serialize};
use serde_saphyr::{Location, Spanned};

use super::method::MethodName;
use super::settings::{Scalar, Settings, Value};
use crate::learn::lambda::LambdaSchedule;

/// A spec that cannot be used, with where and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}:{line}:{column}: {message}", file.display())]
pub struct SpecError {
    pub file: PathBuf,
    pub line: u64,
    pub column: u64,
    pub message: String,
}

/// A validated spec: everything the planner needs, nothing left to default.
#[derive(Debug, Clone, Serialize)]
pub struct Spec {
    pub name: String,
    pub description: Option<String>,
    pub suite: &'static str,
    pub profile: String,
    pub tasks: Vec<TaskDef>,
    /// Indices into `tasks`.
    pub task_sets: Vec<Vec<usize>>,
    pub methods: Vec<MethodName>,
    /// Constant lambdas first (in spec order), then schedules.
    pub lambdas: Vec<LambdaSchedule>,
    pub seeds: Vec<u64>,
    /// The settings swept by `grid` and `zip` (each a column of the archive's tables).
    pub axes: Vec<&'static str>,
    /// One resolved setting assignment per point of the `grid` x `zip` expansion.
    pub variants: Vec<Variant>,
    /// (variant, task set) pairs the spec leaves out (`exclude:`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub exclude: Vec<Exclude>,
    #[serde(skip)]
    pub source: String,
    #[serde(skip)]
    pub path: PathBuf,
}

/// An `exclude:` entry: the (variant, task set) pairs whose variant has every one of these
/// axis values and whose task set's size is in `k` (any size when `k` is not given) are
/// not planned, as a matrix exclude is (`{student_scale: 2, k: [2, 4, 8]}`: the larger
/// student only at K = 16).
#[derive(Debug, Clone, Serialize)]
pub struct Exclude {
    pub axes: BTreeMap<&'static str, Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub k: Option<Vec<usize>>,
}

impl Spec {
    /// Whether `variant` on a task set of `k` tasks is left out by an `exclude:` entry.
    pub fn excludes(&self, variant: usize, k: usize) -> bool {
        let Some(v) = self.variants.get(variant) else { return false };
        self.exclude.iter().any(|x| {
            x.k.as_ref().is_none_or(|ks| ks.contains(&k))
                && x.axes.iter().all(|(a, val)| v.axes.get(a) == Some(val))
        })
    }
}

/// One point of the hyper-parameter expansion: the full settings and what the axes set.
#[derive(Debug, Clone, Serialize)]
pub struct Variant {
    pub settings: Settings,
    pub axes: BTreeMap<&'static str, Value>,
}

impl Variant {
    /// `steps=300,lr=0.001`, or empty when no axis is swept (for people; tables keep each
    /// axis as its own column).
    pub fn label(&self) -> String {
        label_of(self.axes.iter().map(|(k, v)| (*k, *v)))
    }
}

/// `k=v,...` of axis values, in the order given.
pub fn label_of<'a>(axes: impl Iterator<Item = (&'a str, Value)>) -> String {
    axes.map(|(k, v)| match v {
        Value::Bool(b) => format!("{k}={b}"),
        Value::Int(i) => format!("{k}={i}"),
        Value::Float(x) => format!("{k}={x}"),
        Value::Str(s) => format!("{k}={s}"),
    })
    .collect::<Vec<_>>()
    .join(",")
}

/// Names of specs, tasks and axes: `[a-z0-9_-]+`.
pub fn valid_name(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

/// Where errors of one spec file point.
pub struct Ctx<'a> {
    pub file: &'a Path,
}

impl Ctx<'_> {
    pub fn at(&self, loc: Location, message: impl Into<String>) -> SpecError {
        SpecError {
            file: self.file.to_path_buf(),
            line: loc.line().max(1),
            column: loc.column().max(1),
            message: message.into(),
        }
    }
    pub fn top(&self, message: impl Into<String>) -> SpecError {
        SpecError { file: self.file.to_path_buf(), line: 1, column: 1, message: message.into() }
    }
}

/// A task as the core sees it: a name, and the definition its cells' ids hash (the toy's
/// `mu` and `sigma`, a Panda scene's digest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskDef {
    pub name: String,
    pub definition: serde_json::Value,
}

/// One entry of a spec's `tasks:` list, before its suite reads it: a bare name
/// (`close_door`) or a mapping of scalars (`{name: a, mu: -5, sigma: 0.2}`), every key and
/// value with its location.
#[derive(Debug, Clone)]
pub enum TaskEntry {
    Name(String),
    Fields(Vec<(Spanned<String>, Spanned<Scalar>)>),
}

impl<'de> Deserialize<'de> for TaskEntry {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = TaskEntry;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a task name or a mapping that defines a task")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<TaskEntry, E> {
                Ok(TaskEntry::Name(v.to_string()))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<TaskEntry, A::Error> {
                let mut fields = Vec::new();
                while let Some(k) = map.next_key::<Spanned<String>>()? {
                    fields.push((k, map.next_value::<Spanned<Scalar>>()?));
                }
                Ok(TaskEntry::Fields(fields))
            }
        }
        d.deserialize_any(V)
    }
}
