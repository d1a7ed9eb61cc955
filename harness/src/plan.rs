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
    /// Hash of what the trained weights depend on (the id less the evaluation-only
    /// settings, with the experts' training ids for their ids): cells that differ only in
    /// how they are evaluated share one trained model.
    pub train_id: String,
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

/// What a cell's id (`purpose: None`) or training id (`Some("train")`) covers.
#[derive(Serialize)]
struct HashKey<'a> {
    version: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    purpose: Option<&'static str>,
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
    fn add(
        &mut self,
        method: Method,
        tasks: Vec<ToyTask>,
        seed: u64,
        variant: usize,
        deps: Vec<String>,
    ) -> String {
        let v = &self.spec.variants[variant];
        let settings = v.settings.relevant_to(method.name().as_str());
        let dep_trains: Vec<String> =
            deps.iter().map(|d| self.cells[self.index[d]].train_id.clone()).collect();
        let key = |purpose, settings, deps| {
            cell_id(&HashKey {
                version: LEARN_VERSION,
                purpose,
                suite: self.spec.suite,
                method: &method,
                tasks: &tasks,
                seed,
                settings,
                deps,
            })
        };
        let train_settings = v.settings.training_of(method.name().as_str());
        let train_id = key(Some("train"), &train_settings, &dep_trains);
        let id = key(None, &settings, &deps);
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
                train_id,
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
                        .map(|t| {
                            b.add(
                                Method::Expert { task: t.name.clone() },
                                vec![t.clone()],
                                seed,
                                variant,
                                vec![],
                            )
                        })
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
                                    b.add(
                                        Method::Velocity { lambda: *lambda },
                                        tasks.clone(),
                                        seed,
                                        variant,
                                        experts.clone(),
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    if spec.methods.contains(&MethodName::Velocity) && spec.lambdas.iter().any(|l| l.constant() == Some(0.0))
    {
        notes.push("velocity with lambda = 0 is Eq. 4 on the pooled data, i.e. `naive`: it is trained once, as the naive cell".into());
    }
    if needs_experts && !spec.methods.contains(&MethodName::Expert) {
        notes.push(
            "experts are trained because distillation needs them; their metrics are reported too".into(),
        );
    }
    // Experts have no deps and were added before their students: the order is topological.
    Plan { spec: spec.name.clone(), learn_version: LEARN_VERSION, cells: b.cells, notes }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec;
    use std::path::Path;

    fn parse(text: &str) -> Spec {
        spec::parse(text, Path::new("t.yaml")).unwrap_or_else(|e| panic!("{e}"))
    }

    const SNAPSHOT_SPEC: &str = "\
name: snap
profile: smoke
tasks:
  - {name: a, mu: -5, sigma: 0.2}
  - {name: b, mu: 5, sigma: 0.2}
  - {name: c, mu: 0, sigma: 0.5}
k: [2, 3]
methods: [expert, naive, amalgamation, target, velocity]
lambda: [0, 0.5]
lambda_schedules:
  - {kind: linear, start: 1, end: 0}
seeds: [0, 1]
zip:
  steps: [100, 200]
  lr: [0.001, 0.002]
";

    #[test]
    fn plan_expansion_snapshot() {
        let p = plan(&parse(SNAPSHOT_SPEC));
        let rows: Vec<String> = p
            .cells
            .iter()
            .map(|c| {
                format!(
                    "{} {:<24} tasks={:<6} seed={} variant={:<18} deps={} aliases={}",
                    c.id,
                    c.method.label(),
                    c.task_names(),
                    c.seed,
                    c.variant_label,
                    c.deps.join("+"),
                    c.aliases.join("+")
                )
            })
            .collect();
        insta::assert_snapshot!(format!("{}\n{}", rows.join("\n"), p.notes.join("\n")));
    }

    #[test]
    fn experts_are_shared_between_task_sets_and_students() {
        let p = plan(&parse(SNAPSHOT_SPEC));
        let experts: Vec<&Cell> = p.cells.iter().filter(|c| c.is_expert()).collect();
        // 3 tasks x 2 seeds x 2 variants, even though task a and b are in both task sets.
        assert_eq!(experts.len(), 12);
        let students: Vec<&Cell> = p.cells.iter().filter(|c| !c.is_expert()).collect();
        // per (set, seed, variant): naive, amalgamation, target, velocity[0.5], velocity[linear]
        assert_eq!(students.len(), 2 * 2 * 2 * 5);
        for s in &students {
            for d in &s.deps {
                let e = p.cell(d).expect("deps are in the plan");
                assert!(e.is_expert());
                assert_eq!((e.seed, e.variant), (s.seed, s.variant));
                assert!(s.tasks.contains(&e.tasks[0]));
            }
            let pos = |id: &str| p.cells.iter().position(|c| c.id == id).unwrap();
            assert!(s.deps.iter().all(|d| pos(d) < pos(&s.id)), "deps come first");
        }
        // The K = 2 and K = 3 students of one seed and variant use the same experts of a, b.
        let k2 = students
            .iter()
            .find(|c| c.tasks.len() == 2 && c.seed == 0 && c.variant == 0 && c.method == Method::Target)
            .unwrap();
        let k3 = students
            .iter()
            .find(|c| c.tasks.len() == 3 && c.seed == 0 && c.variant == 0 && c.method == Method::Target)
            .unwrap();
        assert_eq!(k2.deps[..], k3.deps[..2]);
    }

    #[test]
    fn ids_cover_exactly_what_a_method_depends_on() {
        let base = "name: h\nmethods: [expert, naive, amalgamation]\nseeds: [0]\n";
        let ids = |extra: &str| -> Vec<(String, String)> {
            plan(&parse(&format!("{base}{extra}")))
                .cells
                .iter()
                .map(|c| (c.method.label(), c.id.clone()))
                .collect()
        };
        let a = ids("");
        let ka = ids("settings: {ka_weight: 3.0}\n");
        let lr = ids("settings: {lr: 0.01}\n");
        let get = |v: &[(String, String)], m: &str| v.iter().find(|x| x.0 == m).unwrap().1.clone();
        // A student-only setting retrains only the student that reads it.
        assert_eq!(get(&a, "expert[a]"), get(&ka, "expert[a]"));
        assert_eq!(get(&a, "naive"), get(&ka, "naive"));
        assert_ne!(get(&a, "amalgamation"), get(&ka, "amalgamation"));
        // A shared setting changes everything.
        assert_ne!(get(&a, "expert[a]"), get(&lr, "expert[a]"));
        assert_ne!(get(&a, "naive"), get(&lr, "naive"));
        // The spec's name and its other cells do not.
        let renamed: Vec<(String, String)> = plan(&parse(&base.replace("name: h", "name: other")))
            .cells
            .iter()
            .map(|c| (c.method.label(), c.id.clone()))
            .collect();
        assert_eq!(a, renamed);
    }

    #[test]
    fn evaluation_settings_change_ids_but_not_training_ids() {
        let base = "name: t\nmethods: [expert, naive, target, velocity]\nseeds: [0]\n";
        let cells = |extra: &str| -> Vec<Cell> { plan(&parse(&format!("{base}{extra}"))).cells };
        let (a, b) = (cells(""), cells("settings: {sample_steps: 8, n_eval: 100}\n"));
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.method, y.method);
            assert_ne!(x.id, y.id, "{}: results differ", x.method.label());
            // Target distillation samples its experts while it trains; nobody else does.
            assert_eq!(x.train_id == y.train_id, x.method != Method::Target, "{}", x.method.label());
        }
        let c = cells("settings: {n_eval: 100}\n");
        assert!(a.iter().zip(&c).all(|(x, y)| x.train_id == y.train_id));
        let d = cells("settings: {lr: 0.01}\n");
        assert!(a.iter().zip(&d).all(|(x, y)| x.train_id != y.train_id));
    }

    #[test]
    fn lambda_zero_is_the_naive_cell() {
        let p = plan(&parse("name: z\nmethods: [naive, velocity]\nlambda: [0, 1]\nseeds: [0]\n"));
        let naive: Vec<&Cell> = p.cells.iter().filter(|c| c.method == Method::Naive).collect();
        assert_eq!(naive.len(), 1);
        assert_eq!(naive[0].aliases, vec!["velocity[0]".to_string()]);
        assert!(p.notes.iter().any(|n| n.contains("lambda = 0")));
        // With lambda = 0 only, no expert is needed.
        let p = plan(&parse("name: z\nmethods: [velocity]\nlambda: [0]\nseeds: [0]\n"));
        assert_eq!(p.cells.len(), 1);
    }
}
