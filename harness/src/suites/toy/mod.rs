//! The paper's 1-D toy (Section IV-A) as a suite: each task is a 1-D Gaussian target
//! reached from N(0, 1); every method trains on samples it draws from its seed; models are
//! judged by distribution metrics ([`tasks::toy::evaluate`]). Its own tables hold what the
//! figure draws: the learned field, samples and trajectories, and the density path.

pub mod figure;
mod report;
pub mod run;

use serde_saphyr::Spanned;
use tasks::ToyTask;

use crate::core::archive::ArchiveError;
use crate::core::method::MethodName;
use crate::core::report::ReportFile;
use crate::core::settings::{Kind, POS, Scalar, Scope, SettingDef, Value};
use crate::core::spec::{Ctx, SpecError, valid_name};
use crate::core::suite::{
    CellContext, CellError, CellOutput, DataKind, ReportView, Suite, TaskDef, TaskEntry,
};

/// The toy suite.
pub struct Toy;
pub static TOY: Toy = Toy;

/// Bumped when a toy cell would give other numbers for the same settings.
pub const VERSION: &str = "toy-2";

/// The keys of the toy suite's rows, and of the learning rows ([`crate::core::settings::key`]).
pub mod key {
    use crate::core::settings::Key;
    pub use crate::core::settings::key::*;
    pub const HIDDEN: Key<usize> = Key::new("hidden");
    pub const LAYERS: Key<usize> = Key::new("layers");
    pub const TIME_DIM: Key<usize> = Key::new("time_dim");
    pub const N_DATA: Key<usize> = Key::new("n_data");
    pub const N_EVAL: Key<usize> = Key::new("n_eval");
}

use Value::Int as I;
#[rustfmt::skip] // a table: one setting a line
const SETTINGS: &[SettingDef] = &[
    SettingDef { name: "hidden", kind: POS, scope: Scope::Shared, smoke: I(64), default: I(64), doc: "toy: width of the MLP's hidden layers" },
    SettingDef { name: "layers", kind: POS, scope: Scope::Shared, smoke: I(3), default: I(3), doc: "toy: hidden layers of the MLP" },
    SettingDef { name: "time_dim", kind: Kind::Count { min: 2 }, scope: Scope::Shared, smoke: I(16), default: I(16), doc: "toy: width of the sinusoidal time embedding" },
    SettingDef { name: "n_data", kind: POS, scope: Scope::Shared, smoke: I(500), default: I(2000), doc: "toy: training examples per task" },
    SettingDef { name: "n_eval", kind: Kind::Count { min: 2 }, scope: Scope::Eval { trains: &[] }, smoke: I(1000), default: I(4000), doc: "toy: samples drawn to evaluate a model" },
];

/// A task's definition as the core keeps it.
pub fn task_def(t: &ToyTask) -> TaskDef {
    TaskDef { name: t.name.clone(), definition: serde_json::json!({"mu": t.mu, "sigma": t.sigma}) }
}

/// The toy task a core task stands for.
pub fn toy_task(t: &TaskDef) -> Result<ToyTask, CellError> {
    let get = |k: &str| t.definition.get(k).and_then(|v| v.as_f64());
    match (get("mu"), get("sigma")) {
        (Some(mu), Some(sigma)) => Ok(ToyTask::new(t.name.clone(), mu, sigma)),
        _ => Err(CellError::Other(format!("task {} is not a toy task: {}", t.name, t.definition))),
    }
}

fn number(v: &Spanned<Scalar>) -> Option<f64> {
    match v.value {
        Scalar::Int(i) => Some(i as f64),
        Scalar::Float(x) => Some(x),
        _ => None,
    }
}

impl Suite for Toy {
    fn name(&self) -> &'static str {
        "toy"
    }
    fn version(&self) -> &'static str {
        VERSION
    }
    fn settings(&self) -> &'static [SettingDef] {
        SETTINGS
    }
    fn methods(&self) -> &'static [MethodName] {
        &MethodName::ALL
    }
    fn default_tasks(&self) -> Vec<TaskDef> {
        ToyTask::paper_pair().iter().map(task_def).collect()
    }
    fn task(&self, entry: &Spanned<TaskEntry>, ctx: &Ctx<'_>) -> Result<TaskDef, SpecError> {
        let TaskEntry::Fields(fields) = &entry.value else {
            return Err(ctx.at(
                entry.referenced,
                "a toy task is a mapping {name, mu, sigma}; expected e.g. {name: a, mu: -5, sigma: 0.2}",
            ));
        };
        let (mut name, mut mu, mut sigma) = (None, None, None);
        for (k, v) in fields {
            match k.value.as_str() {
                "name" => name = Some(v),
                "mu" => mu = Some(v),
                "sigma" => sigma = Some(v),
                other => {
                    return Err(ctx.at(
                        k.referenced,
                        format!("unknown field `{other}` in a toy task; expected name, mu, sigma"),
                    ));
                }
            }
        }
        let missing = |what: &str| {
            ctx.at(entry.referenced, format!("this toy task has no `{what}`; expected name, mu and sigma"))
        };
        let name = name.ok_or_else(|| missing("name"))?;
        let (mu_v, sigma_v) = (mu.ok_or_else(|| missing("mu"))?, sigma.ok_or_else(|| missing("sigma"))?);
        let Scalar::Str(n) = &name.value else {
            return Err(ctx.at(
                name.referenced,
                format!("task name {} is not valid; expected letters a-z, digits, `_` or `-`", name.value),
            ));
        };
        if !valid_name(n) {
            return Err(ctx.at(
                name.referenced,
                format!("task name {n:?} is not valid; expected letters a-z, digits, `_` or `-`"),
            ));
        }
        let mu = number(mu_v).filter(|x| x.is_finite());
        let Some(mu) = mu else {
            return Err(ctx.at(mu_v.referenced, format!("mu must be a finite number, got {}", mu_v.value)));
        };
        let sigma = number(sigma_v).filter(|x| x.is_finite() && *x > 0.0);
        let Some(sigma) = sigma else {
            return Err(ctx.at(
                sigma_v.referenced,
                format!("sigma must be a finite number > 0, got {}", sigma_v.value),
            ));
        };
        Ok(task_def(&ToyTask::new(n.clone(), mu, sigma)))
    }
    fn data(&self) -> Option<DataKind> {
        None // every toy model draws its data from its seed
    }
    fn run_cell(&self, cx: &CellContext<'_>) -> Result<CellOutput, CellError> {
        run::run_cell(cx)
    }
    fn tables(&self) -> &'static [&'static str] {
        &run::TABLES
    }
    fn report(&self, view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError> {
        report::report(view)
    }
}
