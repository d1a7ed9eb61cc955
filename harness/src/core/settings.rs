//! Scalar hyper-parameters: their names, types, ranges, profile defaults, and who depends on
//! them. One table per spec is the single source of truth: [`LEARNING`] (the rows every
//! suite that trains models shares) followed by the rows its suite registers
//! ([`crate::core::suite::Suite::settings`]). The spec validates against it, the plan
//! hashes through it, docs/settings.md lists every row (generated).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::method::MethodName;

/// A scalar as written in a spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Scalar {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
}

impl std::fmt::Display for Scalar {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Scalar::Bool(b) => write!(f, "{b}"),
            Scalar::Int(i) => write!(f, "{i}"),
            Scalar::Float(x) => write!(f, "{x}"),
            Scalar::Str(s) => write!(f, "{s:?}"),
        }
    }
}

/// What kind of value a setting takes.
#[derive(Debug, Clone, Copy)]
pub enum Kind {
    /// An integer `>= min`.
    Count {
        min: i64,
    },
    /// An integer in `[min, max]`.
    CountIn {
        min: i64,
        max: i64,
    },
    /// A finite number in `[min, max]` (`max_open`: `max` itself excluded).
    Number {
        min: f64,
        max: f64,
        min_open: bool,
        max_open: bool,
    },
    Flag,
    Choice(&'static [&'static str]),
}

/// Who depends on a setting: a cell's hash covers the settings its kind depends on, so an
/// expert is not retrained when only a student setting changes, and a data cell (demos) is
/// not collected again when only training changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Training and evaluation of every model, experts included.
    Shared,
    /// Only the models of these methods (students, or experts alone).
    Methods(&'static [MethodName]),
    /// Evaluation of every model, and the training of these methods (target distillation
    /// samples its experts while it trains). A change retrains nobody else: the trained
    /// weights are reused and only evaluated again.
    Eval { trains: &'static [MethodName] },
    /// The data cells (a task's demos). Models see such a setting through their data
    /// dependency's id, not directly.
    Data,
    /// How a cell is run, not what it computes (how often training saves a checkpoint): in
    /// no id, so changing it changes no result.
    Run,
}

/// One setting.
#[derive(Debug, Clone, Copy)]
pub struct SettingDef {
    pub name: &'static str,
    pub kind: Kind,
    pub scope: Scope,
    pub smoke: Value,
    pub default: Value,
    pub doc: &'static str,
}

/// A validated setting value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Value {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(&'static str),
}

pub const POS: Kind = Kind::Count { min: 1 };
pub const NONNEG: Kind = Kind::Count { min: 0 };
pub const fn positive(max: f64) -> Kind {
    Kind::Number { min: 0.0, max, min_open: true, max_open: false }
}
pub const fn unit_open() -> Kind {
    Kind::Number { min: 0.0, max: 1.0, min_open: false, max_open: true }
}

use MethodName::{Amalgamation, Naive, Target, Velocity};
use Scope::{Eval, Methods, Shared};
const SAMPLER: Scope = Eval { trains: &[Target] };
const ALL_STUDENTS: Scope = Methods(&[Naive, Amalgamation, Target, Velocity]);
use Value::{Bool as B, Float as F, Int as I, Str as S};

/// A setting as code names it: its row's name and the type its kind reads as
/// ([`Settings::get`]). Code reads settings only through keys, declared once beside their
/// table ([`key`] for [`LEARNING`], each suite's `key` module for its rows), so a misspelt
/// name does not compile; `suites/tests/settings.rs` checks every declared key against its
/// row (the name is one, the type fits the kind).
pub struct Key<T> {
    pub name: &'static str,
    kind: std::marker::PhantomData<fn() -> T>,
}

impl<T> Key<T> {
    pub const fn new(name: &'static str) -> Self {
        Key { name, kind: std::marker::PhantomData }
    }
}

impl<T> Clone for Key<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Key<T> {}

/// A type a setting's value reads as: `usize` (counts), `f64` (numbers, counts too),
/// `bool` (flags), `&'static str` (choices).
pub trait Read: Sized {
    /// Which kinds read as this type.
    fn fits(kind: Kind) -> bool;
    fn read(v: Value) -> Option<Self>;
}

impl Read for usize {
    fn fits(kind: Kind) -> bool {
        matches!(kind, Kind::Count { .. } | Kind::CountIn { .. })
    }
    fn read(v: Value) -> Option<Self> {
        match v {
            Value::Int(i) => usize::try_from(i).ok(),
            _ => None,
        }
    }
}
impl Read for f64 {
    fn fits(kind: Kind) -> bool {
        matches!(kind, Kind::Number { .. } | Kind::Count { .. } | Kind::CountIn { .. })
    }
    fn read(v: Value) -> Option<Self> {
        match v {
            Value::Float(x) => Some(x),
            Value::Int(i) => Some(i as f64),
            _ => None,
        }
    }
}
impl Read for bool {
    fn fits(kind: Kind) -> bool {
        matches!(kind, Kind::Flag)
    }
    fn read(v: Value) -> Option<Self> {
        match v {
            Value::Bool(b) => Some(b),
            _ => None,
        }
    }
}
impl Read for &'static str {
    fn fits(kind: Kind) -> bool {
        matches!(kind, Kind::Choice(_))
    }
    fn read(v: Value) -> Option<Self> {
        match v {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

/// The keys of the [`LEARNING`] rows.
pub mod key {
    use super::Key;
    pub const STEPS: Key<usize> = Key::new("steps");
    pub const STUDENT_STEPS: Key<usize> = Key::new("student_steps");
    pub const BUDGET: Key<f64> = Key::new("budget");
    pub const BATCH_SIZE: Key<usize> = Key::new("batch_size");
    pub const LR: Key<f64> = Key::new("lr");
    pub const WEIGHT_DECAY: Key<f64> = Key::new("weight_decay");
    pub const BETA1: Key<f64> = Key::new("beta1");
    pub const BETA2: Key<f64> = Key::new("beta2");
    pub const EPS: Key<f64> = Key::new("eps");
    pub const WARMUP_STEPS: Key<usize> = Key::new("warmup_steps");
    pub const COSINE: Key<bool> = Key::new("cosine");
    pub const EMA_DECAY: Key<f64> = Key::new("ema_decay");
    pub const EMA_POWER: Key<f64> = Key::new("ema_power");
    pub const TIME_SCALE: Key<f64> = Key::new("time_scale");
    pub const SOLVER: Key<&'static str> = Key::new("solver");
    pub const TIME_GRID: Key<&'static str> = Key::new("time_grid");
    pub const SAMPLE_STEPS: Key<usize> = Key::new("sample_steps");
    pub const DIVERGENCE_THRESHOLD: Key<f64> = Key::new("divergence_threshold");
    pub const CONDITION: Key<&'static str> = Key::new("condition");
    pub const TARGET_SAMPLES_PER_STATE: Key<usize> = Key::new("target_samples_per_state");
    pub const KA_WEIGHT: Key<f64> = Key::new("ka_weight");
    pub const KA_HIDDEN: Key<usize> = Key::new("ka_hidden");
    pub const CHECKPOINT_EVERY: Key<usize> = Key::new("checkpoint_every");
}

/// The settings of training and sampling that every suite with methods shares (a spec may
/// name them under `settings:`, `grid:` or `zip:`).
#[rustfmt::skip] // a table: one setting a line
pub const LEARNING: &[SettingDef] = &[
    SettingDef { name: "steps", kind: POS, scope: Shared, smoke: I(150), default: I(1500), doc: "optimiser steps of an expert: each task's training budget; a student of K tasks trains the sum of its experts' (K x steps), its batches drawn from each task in proportion to that task's budget" },
    SettingDef { name: "student_steps", kind: NONNEG, scope: ALL_STUDENTS, smoke: I(0), default: I(0), doc: "a student's optimiser steps fixed by hand when > 0 (0: the sum of its experts' budgets)" },
    SettingDef { name: "budget", kind: positive(1e3), scope: ALL_STUDENTS, smoke: F(1.0), default: F(1.0), doc: "a student's steps as a multiple of the matched budget (or of `student_steps`), its warm-up scaled alike (`sweeps/budget.yaml`: 1/8 to 1)" },
    SettingDef { name: "batch_size", kind: POS, scope: Shared, smoke: I(128), default: I(256), doc: "examples per step" },
    SettingDef { name: "lr", kind: positive(1e4), scope: Shared, smoke: F(3e-3), default: F(3e-3), doc: "AdamW learning rate (the paper's PFP runs: 3e-5)" },
    SettingDef { name: "weight_decay", kind: Kind::Number { min: 0.0, max: 1.0, min_open: false, max_open: false }, scope: Shared, smoke: F(1e-6), default: F(1e-6), doc: "AdamW weight decay (paper: 1e-6)" },
    SettingDef { name: "beta1", kind: unit_open(), scope: Shared, smoke: F(0.9), default: F(0.9), doc: "AdamW beta1 (PFP: 0.95)" },
    SettingDef { name: "beta2", kind: unit_open(), scope: Shared, smoke: F(0.999), default: F(0.999), doc: "AdamW beta2" },
    SettingDef { name: "eps", kind: positive(1.0), scope: Shared, smoke: F(1e-8), default: F(1e-8), doc: "AdamW epsilon (PyTorch's 1e-8, not burn's 1e-5)" },
    SettingDef { name: "warmup_steps", kind: NONNEG, scope: Shared, smoke: I(10), default: I(100), doc: "linear warm-up steps" },
    SettingDef { name: "cosine", kind: Kind::Flag, scope: Shared, smoke: B(true), default: B(true), doc: "cosine decay of the learning rate after warm-up" },
    SettingDef { name: "ema_decay", kind: unit_open(), scope: Shared, smoke: F(0.0), default: F(0.99), doc: "EMA decay of the weights (0: off)" },
    SettingDef { name: "ema_power", kind: Kind::Number { min: 0.0, max: 10.0, min_open: false, max_open: false }, scope: Shared, smoke: F(0.0), default: F(0.0), doc: "EMA decay warm-up: decay at step s is min(ema_decay, 1 - (1 + s)^-power) (diffusion_policy's configs: 0.75; 0: constant ema_decay)" },
    SettingDef { name: "time_scale", kind: positive(1e4), scope: Shared, smoke: F(20.0), default: F(20.0), doc: "t is multiplied by this before the embedding (PFP: 20)" },
    SettingDef { name: "solver", kind: Kind::Choice(&["euler", "midpoint", "rk4"]), scope: SAMPLER, smoke: S("euler"), default: S("euler"), doc: "ODE solver" },
    SettingDef { name: "time_grid", kind: Kind::Choice(&["uniform", "exp"]), scope: SAMPLER, smoke: S("exp"), default: S("exp"), doc: "step placement (exp: PFP's dt ~ exp(-4t))" },
    SettingDef { name: "sample_steps", kind: POS, scope: SAMPLER, smoke: I(20), default: I(50), doc: "ODE steps per sample (PFP: 50)" },
    SettingDef { name: "divergence_threshold", kind: positive(f64::MAX), scope: Shared, smoke: F(1e6), default: F(1e6), doc: "a loss above this fails the cell as diverged" },
    SettingDef { name: "condition", kind: Kind::Choice(&["none", "task_id"]), scope: ALL_STUDENTS, smoke: S("none"), default: S("none"), doc: "students' conditioning (paper: none)" },
    SettingDef { name: "target_samples_per_state", kind: POS, scope: Methods(&[Target]), smoke: I(1), default: I(1), doc: "target distillation: expert samples added per training example" },
    SettingDef { name: "ka_weight", kind: Kind::Number { min: 0.0, max: 1e6, min_open: false, max_open: false }, scope: Methods(&[Amalgamation]), smoke: F(10.0), default: F(10.0), doc: "amalgamation: weight of MMD + reconstruction (reference: 10)" },
    SettingDef { name: "ka_hidden", kind: POS, scope: Methods(&[Amalgamation]), smoke: I(32), default: I(32), doc: "amalgamation: width h of the common feature space" },
    SettingDef { name: "checkpoint_every", kind: NONNEG, scope: Scope::Run, smoke: I(0), default: I(0), doc: "a model saves its whole training state every this many steps (0: never), and a killed cell resumes from the last one; in no id" },
];

/// One suite as the settings reference shows it: its name, its table and its profiles.
pub struct SuiteSettings {
    pub name: &'static str,
    pub table: Table,
    pub profiles: &'static [Profile],
}

/// The settings reference (`docs/settings.md`, `flowdistill settings --markdown`): every
/// row of every suite given (a registry's, [`crate::core::suite::Registry::settings_reference`]),
/// with its kind, scope (which cells' ids it enters), values at each profile and meaning. A
/// test keeps the committed file equal to it.
pub fn reference(suites: &[SuiteSettings]) -> String {
    let mut out = String::from(
        "# Settings\n\nGenerated from the settings tables (`harness/src/core/settings.rs`, \
         `harness/src/suites/*/mod.rs`) by `./flowdistill settings > docs/settings.md`; \
         a test keeps this file equal to them. A spec sets them under `settings:` (every cell), \
         `grid:` (the product of the lists) or `zip:` (the lists side by side), and a spec may \
         set only its suite's rows. A row's scope decides which cells' ids it enters: a model of \
         every method, only some methods' models, evaluation (the trained weights are reused; \
         target distillation also samples with these while it trains), the data cells (models \
         see them through their data's id) or none.\n",
    );
    let scope = |s: Scope| match s {
        Scope::Shared => "every model".to_string(),
        Scope::Methods(ms) => ms.iter().map(|m| m.as_str()).collect::<Vec<_>>().join(", "),
        Scope::Eval { trains: [] } => "evaluation".to_string(),
        Scope::Eval { trains } => {
            format!(
                "evaluation; training of {}",
                trains.iter().map(|m| m.as_str()).collect::<Vec<_>>().join(", ")
            )
        }
        Scope::Data => "data cells".to_string(),
        Scope::Run => "none".to_string(),
    };
    let number = |x: f64| {
        if x != 0.0 && (x.abs() < 1e-3 || x.abs() >= 1e6) { format!("{x:e}") } else { format!("{x}") }
    };
    let kind = |k: Kind| match k {
        Kind::Count { min } => format!("integer >= {min}"),
        Kind::CountIn { min, max } => format!("integer {min} to {max}"),
        Kind::Number { min, max, min_open, max_open } => {
            let lo = if min_open { "(" } else { "[" };
            let hi = if max_open { ")" } else { "]" };
            if max == f64::MAX {
                format!("number > {}", number(min))
            } else {
                format!("number in {lo}{}, {}{hi}", number(min), number(max))
            }
        }
        Kind::Flag => "true or false".to_string(),
        Kind::Choice(cs) => cs.join(", "),
    };
    let value = |v: &Value| match v {
        Value::Bool(b) => b.to_string(),
        Value::Int(i) => i.to_string(),
        Value::Float(x) => number(*x),
        Value::Str(s) => s.to_string(),
    };
    let table = |out: &mut String, rows: &[SettingDef], profiles: &[Profile], t: Table| {
        let settings: Vec<Settings> = profiles.iter().map(|p| Settings::of_profile(t, p)).collect();
        out.push_str(&format!(
            "\n| setting | kind | scope | {} | meaning |\n|---|---|---|{}---|\n",
            profiles.iter().map(|p| format!("`{}`", p.name)).collect::<Vec<_>>().join(" | "),
            "---|".repeat(profiles.len())
        ));
        for d in rows {
            let vals: Vec<String> = settings.iter().map(|s| value(&s.values[d.name])).collect();
            out.push_str(&format!(
                "| `{}` | {} | {} | {} | {} |\n",
                d.name,
                kind(d.kind),
                scope(d.scope),
                vals.join(" | "),
                d.doc.replace('|', "\\|")
            ));
        }
    };
    for suite in suites {
        let t = suite.table;
        out.push_str(&format!(
            "\n## Suite `{}`\n\nProfiles (`profile:` in a spec; the first is the default):\n\n",
            suite.name
        ));
        for p in suite.profiles {
            out.push_str(&format!("- `{}`: {}\n", p.name, p.doc));
        }
        if t.learning {
            out.push_str("\nTraining and sampling (every suite that trains models):\n");
            table(&mut out, LEARNING, suite.profiles, t);
        }
        if !t.suite.is_empty() {
            out.push_str(&format!("\nThe `{}` suite's own:\n", suite.name));
            table(&mut out, t.suite, suite.profiles, t);
        }
    }
    out
}

/// A named set of settings values: a column of the table (`smoke` or `default`) with some
/// rows set otherwise. Suites name theirs ([`crate::core::suite::Suite::profiles`]); the
/// first is what a spec without `profile:` gets.
#[derive(Debug, Clone, Copy)]
pub struct Profile {
    pub name: &'static str,
    /// Starts from the rows' `smoke` column (else `default`).
    pub smoke: bool,
    /// Rows set otherwise, by name (each must be a row of the table and valid for it).
    pub set: &'static [(&'static str, Value)],
    pub doc: &'static str,
}

/// The profiles of a suite that names none of its own: `default` and `smoke`.
pub const PROFILES: &[Profile] = &[
    Profile { name: "default", smoke: false, set: &[], doc: "the rows' default values" },
    Profile { name: "smoke", smoke: true, set: &[], doc: "small and fast, for tests" },
];

/// The rows of one spec: [`LEARNING`] when its suite trains models, then the suite's own.
#[derive(Debug, Clone, Copy)]
pub struct Table {
    pub learning: bool,
    pub suite: &'static [SettingDef],
}

impl Table {
    pub fn rows(self) -> impl Iterator<Item = &'static SettingDef> {
        let learning: &'static [SettingDef] = if self.learning { LEARNING } else { &[] };
        learning.iter().chain(self.suite)
    }
    pub fn def(self, name: &str) -> Option<&'static SettingDef> {
        self.rows().find(|d| d.name == name)
    }
    pub fn names(self) -> Vec<&'static str> {
        self.rows().map(|d| d.name).collect()
    }
}

/// Checks `raw` against `def` and converts it.
pub fn check(def: &SettingDef, raw: &Scalar) -> Result<Value, String> {
    match (def.kind, raw) {
        (Kind::Count { min }, Scalar::Int(i)) => {
            if *i < min {
                Err(format!("`{}` must be an integer >= {min}, got {i}", def.name))
            } else {
                Ok(Value::Int(*i))
            }
        }
        (Kind::Count { min }, other) => {
            Err(format!("`{}` must be an integer >= {min}, got {other}", def.name))
        }
        (Kind::CountIn { min, max }, Scalar::Int(i)) if (min..=max).contains(i) => Ok(Value::Int(*i)),
        (Kind::CountIn { min, max }, other) => {
            Err(format!("`{}` must be an integer from {min} to {max}, got {other}", def.name))
        }
        (Kind::Number { min, max, min_open, max_open }, Scalar::Int(_) | Scalar::Float(_)) => {
            let x = match raw {
                Scalar::Int(i) => *i as f64,
                Scalar::Float(x) => *x,
                _ => unreachable!(),
            };
            let lo_ok = if min_open { x > min } else { x >= min };
            let hi_ok = if max_open { x < max } else { x <= max };
            if !x.is_finite() || !lo_ok || !hi_ok {
                let lb = if min_open { "(" } else { "[" };
                let rb = if max_open { ")" } else { "]" };
                Err(format!("`{}` must be a number in {lb}{min}, {max}{rb}, got {x}", def.name))
            } else {
                Ok(Value::Float(x))
            }
        }
        (Kind::Number { .. }, other) => Err(format!("`{}` must be a number, got {other}", def.name)),
        (Kind::Flag, Scalar::Bool(b)) => Ok(Value::Bool(*b)),
        (Kind::Flag, other) => Err(format!("`{}` must be true or false, got {other}", def.name)),
        (Kind::Choice(options), Scalar::Str(s)) => match options.iter().find(|o| **o == s) {
            Some(o) => Ok(Value::Str(o)),
            None => Err(format!("`{}` must be one of {}, got {s:?}", def.name, options.join(", "))),
        },
        (Kind::Choice(options), other) => {
            Err(format!("`{}` must be one of {}, got {other}", def.name, options.join(", ")))
        }
    }
}

/// A complete, validated assignment of every setting of a spec's table.
#[derive(Debug, Clone)]
pub struct Settings {
    values: BTreeMap<&'static str, Value>,
    /// The rows the values are of (their scopes decide what a hash covers).
    table: Table,
}

/// Two assignments are equal when their values are.
impl PartialEq for Settings {
    fn eq(&self, other: &Self) -> bool {
        self.values == other.values
    }
}

impl Serialize for Settings {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.values.serialize(s)
    }
}

/// Whom a hash is for: a data cell, or a model of a method.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reader {
    Data,
    Model(MethodName),
}

impl Settings {
    pub fn profile(table: Table, smoke: bool) -> Self {
        let values = table.rows().map(|d| (d.name, if smoke { d.smoke } else { d.default })).collect();
        Settings { values, table }
    }

    /// The values of a named profile: its column, then its own rows.
    pub fn of_profile(table: Table, profile: &Profile) -> Self {
        let mut s = Self::profile(table, profile.smoke);
        for (name, value) in profile.set {
            let def =
                table.def(name).unwrap_or_else(|| panic!("profile {}: {name} is not a row", profile.name));
            s.set(def.name, *value);
        }
        s
    }

    /// Sets a validated value of a setting of this table.
    pub fn set(&mut self, name: &'static str, value: Value) {
        debug_assert!(self.table.def(name).is_some(), "{name} is a row of the table");
        self.values.insert(name, value);
    }

    pub fn values(&self) -> &BTreeMap<&'static str, Value> {
        &self.values
    }
    /// The rows these are values of.
    pub fn table(&self) -> Table {
        self.table
    }

    /// The settings the result of a cell read by `reader` depends on: its id's.
    pub fn relevant_to(&self, reader: Reader) -> BTreeMap<&'static str, Value> {
        self.select(|scope| match (reader, scope) {
            (_, Scope::Run) => false,
            (Reader::Data, Scope::Data) => true,
            (Reader::Data, _) | (Reader::Model(_), Scope::Data) => false,
            (Reader::Model(_), Scope::Shared | Scope::Eval { .. }) => true,
            (Reader::Model(m), Scope::Methods(methods)) => methods.contains(&m),
        })
    }

    /// The settings the trained weights of a model depend on: its training id's.
    /// (Evaluation-only settings are left out, so their sweeps reuse the weights.)
    pub fn training_of(&self, reader: Reader) -> BTreeMap<&'static str, Value> {
        self.select(|scope| match (reader, scope) {
            (_, Scope::Run) => false,
            (Reader::Data, Scope::Data) => true,
            (Reader::Data, _) | (Reader::Model(_), Scope::Data) => false,
            (Reader::Model(_), Scope::Shared) => true,
            (Reader::Model(m), Scope::Methods(methods) | Scope::Eval { trains: methods }) => {
                methods.contains(&m)
            }
        })
    }

    fn select(&self, keep: impl Fn(Scope) -> bool) -> BTreeMap<&'static str, Value> {
        self.table.rows().filter(|d| keep(d.scope)).map(|d| (d.name, self.values[d.name])).collect()
    }

    /// The value of `key`'s setting. Every key names a row of its table and reads as its
    /// kind (checked by a test over every declared key), and a cell's settings hold every
    /// row of its table, so this does not fail on a cell's settings.
    pub fn get<T: Read>(&self, key: Key<T>) -> T {
        self.lookup(key).unwrap_or_else(|| {
            panic!("setting {} is a row of this table, of the kind its key reads", key.name)
        })
    }
    /// The value of `key`'s setting when these settings' table has its row (a data cell's
    /// settings lack the models' rows).
    pub fn lookup<T: Read>(&self, key: Key<T>) -> Option<T> {
        self.values.get(key.name).copied().and_then(T::read)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: Table = Table { learning: true, suite: &[] };

    fn def(name: &str) -> &'static SettingDef {
        ALL.def(name).unwrap()
    }

    #[test]
    fn profiles_are_complete_and_valid() {
        for smoke in [true, false] {
            let s = Settings::profile(ALL, smoke);
            for d in LEARNING {
                let raw = match s.values[d.name] {
                    Value::Bool(b) => Scalar::Bool(b),
                    Value::Int(i) => Scalar::Int(i),
                    Value::Float(x) => Scalar::Float(x),
                    Value::Str(x) => Scalar::Str(x.into()),
                };
                assert!(check(d, &raw).is_ok(), "{} profile value {raw}", d.name);
            }
        }
    }

    #[test]
    fn scopes_pick_what_each_reader_depends_on() {
        const DATA: &[SettingDef] = &[SettingDef {
            name: "demos",
            kind: POS,
            scope: Scope::Data,
            smoke: I(1),
            default: I(2),
            doc: "",
        }];
        let s = Settings::profile(Table { learning: true, suite: DATA }, false);
        let data = s.relevant_to(Reader::Data);
        assert_eq!(data.keys().copied().collect::<Vec<_>>(), vec!["demos"]);
        let expert = s.relevant_to(Reader::Model(MethodName::Expert));
        assert!(!expert.contains_key("demos") && !expert.contains_key("ka_weight"));
        assert!(expert.contains_key("lr") && expert.contains_key("sample_steps"));
        let ka = s.relevant_to(Reader::Model(MethodName::Amalgamation));
        assert!(ka.contains_key("ka_weight"));
        // Only target distillation trains with the sampler.
        assert!(!s.training_of(Reader::Model(MethodName::Naive)).contains_key("sample_steps"));
        assert!(s.training_of(Reader::Model(MethodName::Target)).contains_key("sample_steps"));
        // A student's budget settings are the students' alone: in their ids, not an expert's.
        for name in ["student_steps", "budget"] {
            assert!(!expert.contains_key(name), "{name}");
            assert!(s.relevant_to(Reader::Model(MethodName::Naive)).contains_key(name), "{name}");
        }
    }

    #[test]
    fn checks_reject_out_of_range() {
        assert!(check(def("batch_size"), &Scalar::Int(0)).is_err());
        assert!(check(def("steps"), &Scalar::Int(-3)).is_err());
        assert!(check(def("lr"), &Scalar::Float(f64::NAN)).is_err());
        assert!(check(def("lr"), &Scalar::Int(0)).is_err());
        assert!(check(def("ema_decay"), &Scalar::Float(1.0)).is_err());
        assert!(check(def("solver"), &Scalar::Str("heun".into())).is_err());
        assert_eq!(check(def("lr"), &Scalar::Int(1)).unwrap(), Value::Float(1.0));
    }
}
