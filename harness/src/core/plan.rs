//! From a resolved spec to a DAG of cells.
//!
//! A cell is one unit of work: a suite's data for one task (the Panda's demos), or one
//! model to train and evaluate. Its id is a content hash of everything its result depends
//! on (suite and its version, what it does, its tasks' definitions, seed, the settings its
//! kind reads (`Scope` in the settings table), its dependencies' ids and, for models,
//! [`LEARN_VERSION`](crate::learn::LEARN_VERSION)),
//! so a cell is computed once: a demo set is shared by every model of its task, an expert by
//! every student of the same seed and settings, and a finished cell is never run again.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::learning::{self, Learning, Rules};
use super::method::{Job, MethodName};
use super::settings::{Reader, Settings, Value};
use super::spec::{Spec, TaskDef};
use crate::learn::lambda::LambdaSchedule;

/// A data cell a suite asks for on behalf of a task's models (the Panda's demos): the core
/// plans one per task and settings, and makes every model of the task depend on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DataKind {
    /// What the data is called in labels and tables (`demos`).
    pub name: &'static str,
}

/// Which settings a cell of `job` reads (`Scope` in the settings table).
fn reader(job: &Job) -> Reader {
    job.method_name().map(Reader::Model).unwrap_or(Reader::Data)
}

/// What a dependency is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepKind {
    /// A task's data cell (demos).
    Data,
    /// A trained task expert.
    Expert,
}

/// One dependency of a cell, by kind.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dep {
    pub kind: DepKind,
    pub id: String,
    pub task: String,
}

/// One node of the plan. It serialises with `deps` (the dependencies' ids, in order) beside
/// `dependencies` (the same, typed).
#[derive(Debug, Clone)]
pub struct Cell {
    pub id: String,
    pub suite: &'static str,
    pub job: Job,
    /// The tasks the cell is about: a data cell's or an expert's one task, or the task set.
    pub tasks: Vec<TaskDef>,
    /// The training seed; none for a data cell.
    pub seed: Option<u64>,
    /// Index into the spec's variants, the settings its axes set, and a label of them.
    pub variant: usize,
    pub axes: BTreeMap<&'static str, Value>,
    pub variant_label: String,
    /// The settings the cell's kind depends on (what the id covers).
    pub settings: BTreeMap<&'static str, Value>,
    /// The cells this one needs, in order, with their kinds.
    pub dependencies: Vec<Dep>,
    /// Hash of what the trained weights depend on (the id less the evaluation-only
    /// settings, with the dependencies' training ids for their ids): cells that differ only
    /// in how they are evaluated share one trained model.
    pub train_id: String,
    /// Other names this cell answers to (e.g. `velocity[0]`, which is `naive`).
    pub aliases: Vec<String>,
    pub full_settings: Settings,
    /// How a model cell learns, resolved from `full_settings` when it was planned (none
    /// for a data cell); not serialised: it is a function of the settings and the job.
    pub learning: Option<Learning>,
}

impl Serialize for Cell {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct View<'a> {
            id: &'a str,
            suite: &'static str,
            #[serde(flatten)]
            job: &'a Job,
            tasks: &'a [TaskDef],
            seed: Option<u64>,
            variant: usize,
            axes: &'a BTreeMap<&'static str, Value>,
            variant_label: &'a str,
            settings: &'a BTreeMap<&'static str, Value>,
            deps: Vec<&'a str>,
            dependencies: &'a [Dep],
            train_id: &'a str,
            aliases: &'a [String],
        }
        View {
            id: &self.id,
            suite: self.suite,
            job: &self.job,
            tasks: &self.tasks,
            seed: self.seed,
            variant: self.variant,
            axes: &self.axes,
            variant_label: &self.variant_label,
            settings: &self.settings,
            deps: self.deps(),
            dependencies: &self.dependencies,
            train_id: &self.train_id,
            aliases: &self.aliases,
        }
        .serialize(s)
    }
}

impl Cell {
    /// The ids of the cells this one needs, in order.
    pub fn deps(&self) -> Vec<&str> {
        self.dependencies.iter().map(|d| d.id.as_str()).collect()
    }
    pub fn task_names(&self) -> String {
        self.tasks.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(",")
    }
    pub fn is_expert(&self) -> bool {
        matches!(self.job, Job::Expert { .. })
    }
    pub fn is_data(&self) -> bool {
        self.job.method_name().is_none()
    }
}

/// The expanded sweep: cells in dependency order (every cell after its deps).
#[derive(Debug, Clone, Serialize)]
pub struct Plan {
    pub spec: String,
    pub suite: &'static str,
    pub learn_version: &'static str,
    pub suite_version: &'static str,
    pub cells: Vec<Cell>,
    pub notes: Vec<String>,
}

impl Plan {
    pub fn cell(&self, id: &str) -> Option<&Cell> {
        self.cells.iter().find(|c| c.id == id)
    }
}

/// What a cell's id (`purpose: None`) or training id (`Some("train")`) covers.
#[derive(Serialize)]
struct HashKey<'a> {
    version: &'static str,
    suite_version: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    purpose: Option<&'static str>,
    suite: &'static str,
    #[serde(flatten)]
    job: &'a Job,
    tasks: &'a [TaskDef],
    seed: Option<u64>,
    settings: &'a BTreeMap<&'static str, Value>,
    deps: &'a [String],
}

fn cell_id(key: &HashKey<'_>) -> String {
    let json = serde_json::to_vec(key).expect("hash keys serialise");
    blake3::hash(&json).to_hex()[..16].to_string()
}

/// Builds a plan: cells added after their dependencies; equal ids are one cell. Suites that
/// plan their own shape ([`crate::core::suite::Suite::plan`]) add cells through it.
pub struct PlanBuilder<'s> {
    spec: &'s Spec,
    /// The suite's name and version ([`crate::core::suite::Suite::version`]), in every id.
    suite: &'static str,
    suite_version: &'static str,
    /// The suite's rules of its models' learning, resolved into each model cell.
    rules: Rules,
    cells: Vec<Cell>,
    index: BTreeMap<String, usize>,
    notes: Vec<String>,
}

impl<'s> PlanBuilder<'s> {
    /// An empty plan of `spec`, whose suite is `suite` at `suite_version` with learning
    /// `rules`.
    pub fn new(spec: &'s Spec, suite: &'static str, suite_version: &'static str, rules: Rules) -> Self {
        Self {
            spec,
            suite,
            suite_version,
            rules,
            cells: Vec::new(),
            index: BTreeMap::new(),
            notes: Vec::new(),
        }
    }

    /// The plan built.
    pub fn finish(self) -> Plan {
        Plan {
            spec: self.spec.name.clone(),
            suite: self.suite,
            learn_version: crate::learn::LEARN_VERSION,
            suite_version: self.suite_version,
            cells: self.cells,
            notes: self.notes,
        }
    }

    /// Adds a cell (or finds the equal one already planned) and returns its id. Every
    /// dependency must have been added before.
    pub fn add(
        &mut self,
        job: Job,
        tasks: Vec<TaskDef>,
        seed: Option<u64>,
        variant: usize,
        deps: Vec<Dep>,
    ) -> String {
        let v = &self.spec.variants[variant];
        let settings = v.settings.relevant_to(reader(&job));
        let train_settings = v.settings.training_of(reader(&job));
        let dep_ids: Vec<String> = deps.iter().map(|d| d.id.clone()).collect();
        let dep_trains: Vec<String> = deps
            .iter()
            .map(|d| {
                self.cells[*self.index.get(&d.id).expect("dependencies are added first")].train_id.clone()
            })
            .collect();
        // A data cell (demos) is made by the suite alone: the learning core's version is not
        // part of it, so a change there retrains models without collecting demos again.
        let version = if job.method_name().is_none() { "data" } else { crate::learn::LEARN_VERSION };
        let key = |purpose, settings, deps| {
            cell_id(&HashKey {
                version,
                suite_version: self.suite_version,
                purpose,
                suite: self.suite,
                job: &job,
                tasks: &tasks,
                seed,
                settings,
                deps,
            })
        };
        let train_id = key(Some("train"), &train_settings, &dep_trains);
        let id = key(None, &settings, &dep_ids);
        if !self.index.contains_key(&id) {
            self.index.insert(id.clone(), self.cells.len());
            let learning = Learning::of(&job, tasks.len(), &v.settings, self.rules);
            self.cells.push(Cell {
                id: id.clone(),
                suite: self.suite,
                job,
                tasks,
                seed,
                variant,
                axes: v.axes.clone(),
                variant_label: v.label(),
                settings,
                dependencies: deps,
                train_id,
                aliases: Vec::new(),
                full_settings: v.settings.clone(),
                learning,
            });
        }
        id
    }

    /// The job of a student trained by the method `name` (velocity's at `lambda`), its
    /// method's settings those of `variant` ([`learning::method_of`]); `None` for velocity
    /// without a lambda.
    pub fn student(&self, name: MethodName, lambda: Option<LambdaSchedule>, variant: usize) -> Option<Job> {
        let s = &self.spec.variants[variant].settings;
        learning::method_of(name, lambda, s, self.rules).map(Job::Student)
    }

    /// Another name the cell `id` answers to.
    pub fn alias(&mut self, id: &str, alias: String) {
        let c = &mut self.cells[self.index[id]];
        if !c.aliases.contains(&alias) {
            c.aliases.push(alias);
        }
    }

    /// A note for people, printed with the plan.
    pub fn note(&mut self, text: impl Into<String>) {
        let text = text.into();
        if !self.notes.contains(&text) {
            self.notes.push(text);
        }
    }
}

/// The paper's shape from the common axes: for each variant x seed x task set, a data cell
/// per task when the suite's models need one (`data`), the set's experts (each on its task's
/// data cell), and one student per method (and per lambda for `velocity`; lambda = 0 is the
/// naive cell, planned once with an alias), each on the set's data cells and experts. A spec
/// with no methods plans its data cells only.
pub fn standard(spec: &Spec, data: Option<DataKind>, b: &mut PlanBuilder<'_>) {
    let needs_experts = spec.methods.iter().any(|m| {
        m.needs_experts()
            && (*m != MethodName::Velocity || spec.lambdas.iter().any(|l| l.constant() != Some(0.0)))
    });
    // Data cells have no training seed.
    let seeds: Vec<Option<u64>> =
        if spec.methods.is_empty() { vec![None] } else { spec.seeds.iter().copied().map(Some).collect() };
    for variant in 0..spec.variants.len() {
        for &seed in &seeds {
            for set in &spec.task_sets {
                if spec.excludes(variant, set.len()) {
                    b.note("`exclude:` leaves some (variant, task set) pairs out of the plan");
                    continue;
                }
                let tasks: Vec<TaskDef> = set.iter().map(|&i| spec.tasks[i].clone()).collect();
                let data_deps: Vec<Dep> = match data {
                    None => Vec::new(),
                    Some(d) => tasks
                        .iter()
                        .map(|t| {
                            let job = Job::Data { task: t.name.clone(), data: d.name };
                            let id = b.add(job, vec![t.clone()], None, variant, vec![]);
                            Dep { kind: DepKind::Data, id, task: t.name.clone() }
                        })
                        .collect(),
                };
                if spec.methods.is_empty() {
                    continue;
                }
                let experts: Vec<Dep> = if needs_experts {
                    tasks
                        .iter()
                        .enumerate()
                        .map(|(i, t)| {
                            let job = Job::Expert { task: t.name.clone() };
                            let deps = data_deps.get(i).cloned().into_iter().collect();
                            let id = b.add(job, vec![t.clone()], seed, variant, deps);
                            Dep { kind: DepKind::Expert, id, task: t.name.clone() }
                        })
                        .collect()
                } else {
                    Vec::new()
                };
                let with_experts: Vec<Dep> = data_deps.iter().chain(&experts).cloned().collect();
                // Each student's job, its method from the variant's settings (`PlanBuilder::student`).
                let student = |b: &PlanBuilder<'_>, m, lambda| {
                    b.student(m, lambda, variant).expect("velocity is planned with its lambda")
                };
                for &m in &spec.methods {
                    match m {
                        MethodName::Expert => {}
                        MethodName::Naive => {
                            let job = student(b, m, None);
                            b.add(job, tasks.clone(), seed, variant, data_deps.clone());
                        }
                        MethodName::Amalgamation | MethodName::Target => {
                            let job = student(b, m, None);
                            b.add(job, tasks.clone(), seed, variant, with_experts.clone());
                        }
                        MethodName::Velocity => {
                            for lambda in &spec.lambdas {
                                if lambda.constant() == Some(0.0) {
                                    let naive = student(b, MethodName::Naive, None);
                                    let id = b.add(naive, tasks.clone(), seed, variant, data_deps.clone());
                                    b.alias(&id, "velocity[0]".into());
                                    b.note("velocity with lambda = 0 is Eq. 4 on the pooled data, i.e. `naive`: it is trained once, as the naive cell");
                                } else {
                                    let job = student(b, m, Some(*lambda));
                                    b.add(job, tasks.clone(), seed, variant, with_experts.clone());
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    if needs_experts && !spec.methods.contains(&MethodName::Expert) {
        b.note("experts are trained because distillation needs them; their metrics are reported too");
    }
}
