//! From a resolved spec to a DAG of cells.
//!
//! A cell is one model to train and evaluate. Its id is a content hash of everything its
//! result depends on (method, tasks, seed, the settings its method reads, its dependencies'
//! ids and [`LEARN_VERSION`]), so a cell is trained once: an expert is shared by every
//! student of the same seed and settings, and a finished cell is never trained again.

use std::collections::BTreeMap;

use serde::Serialize;
use tasks::ToyTask;

use crate::learn::lambda::LambdaSchedule;
use crate::settings::{Settings, Value};
use crate::spec::{MethodName, Spec, Suite};

/// Bumped whenever training or evaluation would give other numbers for the same settings:
/// it is part of every cell's hash, so old results are never mixed with new ones.
pub const LEARN_VERSION: &str = "toy-1";

/// What a cell trains. One variant per method; `match`es on it are exhaustive.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum Method {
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

impl Method {
    pub fn name(&self) -> MethodName {
        match self {
            Method::Expert { .. } => MethodName::Expert,
            Method::Naive => MethodName::Naive,
            Method::Amalgamation => MethodName::Amalgamation,
            Method::Target => MethodName::Target,
            Method::Velocity { .. } => MethodName::Velocity,
        }
    }
    pub fn lambda(&self) -> Option<&LambdaSchedule> {
        match self {
            Method::Velocity { lambda } => Some(lambda),
            _ => None,
        }
    }
    /// `expert[a]`, `naive`, `velocity[0.5]`.
    pub fn label(&self) -> String {
        match self {
            Method::Expert { task } => format!("expert[{task}]"),
            Method::Velocity { lambda } => format!("velocity[{}]", lambda.label()),
            other => other.name().as_str().to_string(),
        }
    }
}

/// One node of the plan.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub id: String,
    pub suite: Suite,
    #[serde(flatten)]
    pub method: Method,
    /// The tasks the model is trained to reach: the expert's one task, or the task set.
    pub tasks: Vec<ToyTask>,
    pub seed: u64,
    /// Index into the spec's variants, and that variant's label.
    pub variant: usize,
    pub variant_label: String,
    /// The settings the method depends on (what the id covers).
    pub settings: BTreeMap<&'static str, Value>,
    /// Ids of the expert cells this one needs, in task order.
    pub deps: Vec<String>,
    /// Other names this cell answers to (e.g. `velocity[0]`, which is `naive`).
    pub aliases: Vec<String>,
    #[serde(skip)]
    pub full_settings: Settings,
}

impl Cell {
    pub fn task_names(&self) -> String {
        self.tasks.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(",")
    }
    pub fn is_expert(&self) -> bool {
        matches!(self.method, Method::Expert { .. })
    }
}

/// The expanded sweep: cells in dependency order (every cell after its deps).
#[derive(Debug, Clone, Serialize)]
pub struct Plan {
    pub spec: String,
    pub learn_version: &'static str,
    pub cells: Vec<Cell>,
    pub notes: Vec<String>,
}

impl Plan {
    pub fn cell(&self, id: &str) -> Option<&Cell> {
        self.cells.iter().find(|c| c.id == id)
    }
}

#[derive(Serialize)]
struct HashKey<'a> {
    version: &'static str,
    suite: Suite,
    #[serde(flatten)]
    method: &'a Method,
    tasks: &'a [ToyTask],
    seed: u64,
    settings: &'a BTreeMap<&'static str, Value>,
    deps: &'a [String],
}

fn cell_id(key: &HashKey<'_>) -> String {
    let json = serde_json::to_vec(key).expect("hash keys serialise");
    blake3::hash(&json).to_hex()[..16].to_string()
}

struct Builder<'s> {
    spec: &'s Spec,
    cells: Vec<Cell>,
    index: BTreeMap<String, usize>,
}

impl Builder<'_> {
    fn add(&mut self, method: Method, tasks: Vec<ToyTask>, seed: u64, variant: usize, deps: Vec<String>) -> String {
        let v = &self.spec.variants[variant];
        let settings = v.settings.relevant_to(method.name().as_str());
        let id = cell_id(&HashKey {
            version: LEARN_VERSION,
            suite: self.spec.suite,
            method: &method,
            tasks: &tasks,
            seed,
            settings: &settings,
            deps: &deps,
        });
        if !self.index.contains_key(&id) {
            self.index.insert(id.clone(), self.cells.len());
            self.cells.push(Cell {
                id: id.clone(),
                suite: self.spec.suite,
                method,
                tasks,
                seed,
                variant,
                variant_label: v.label(),
                settings,
                deps,
                aliases: Vec::new(),
                full_settings: v.settings.clone(),
            });
        }
        id
    }

    fn alias(&mut self, id: &str, alias: String) {
        let c = &mut self.cells[self.index[id]];
        if !c.aliases.contains(&alias) {
            c.aliases.push(alias);
        }
    }
}

/// Expands `spec` into its cells.
pub fn plan(spec: &Spec) -> Plan {
    let mut b = Builder { spec, cells: Vec::new(), index: BTreeMap::new() };
    let mut notes = Vec::new();
    let needs_experts = spec.methods.iter().any(|m| {
        matches!(m, MethodName::Expert | MethodName::Amalgamation | MethodName::Target)
            || (*m == MethodName::Velocity && spec.lambdas.iter().any(|l| l.constant() != Some(0.0)))
    });
    for variant in 0..spec.variants.len() {
        for &seed in &spec.seeds {
            for set in &spec.task_sets {
                let tasks: Vec<ToyTask> = set.iter().map(|&i| spec.tasks[i].clone()).collect();
                let experts: Vec<String> = if needs_experts {
                    tasks
                        .iter()
                        .map(|t| b.add(Method::Expert { task: t.name.clone() }, vec![t.clone()], seed, variant, vec![]))
                        .collect()
                } else {
                    Vec::new()
                };
                for &m in &spec.methods {
                    match m {
                        MethodName::Expert => {}
                        MethodName::Naive => {
                            b.add(Method::Naive, tasks.clone(), seed, variant, vec![]);
                        }
                        MethodName::Amalgamation => {
                            b.add(Method::Amalgamation, tasks.clone(), seed, variant, experts.clone());
                        }
                        MethodName::Target => {
                            b.add(Method::Target, tasks.clone(), seed, variant, experts.clone());
                        }
                        MethodName::Velocity => {
                            for lambda in &spec.lambdas {
                                if lambda.constant() == Some(0.0) {
                                    let id = b.add(Method::Naive, tasks.clone(), seed, variant, vec![]);
                                    b.alias(&id, "velocity[0]".into());
                                } else {
                                    b.add(Method::Velocity { lambda: *lambda }, tasks.clone(), seed, variant, experts.clone());
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    if spec.methods.contains(&MethodName::Velocity) && spec.lambdas.iter().any(|l| l.constant() == Some(0.0)) {
        notes.push("velocity with lambda = 0 is Eq. 4 on the pooled data, i.e. `naive`: it is trained once, as the naive cell".into());
    }
    if needs_experts && !spec.methods.contains(&MethodName::Expert) {
        notes.push("experts are trained because distillation needs them; their metrics are reported too".into());
    }
    // Experts have no deps and were added before their students: the order is topological.
    Plan { spec: spec.name.clone(), learn_version: LEARN_VERSION, cells: b.cells, notes }
}
