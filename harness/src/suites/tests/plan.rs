//! `core::plan` through the real registry (moved from its own test module, which may not name a suite).

use crate::core::method::{Job, MethodName};
use crate::core::plan::*;
use crate::core::spec::Spec;
use crate::core::specfile;
use crate::learn::methods::Method;
use crate::suites::registry;
use std::path::Path;

fn parse(text: &str) -> Spec {
    specfile::parse(text, Path::new("t.yaml"), &registry()).unwrap_or_else(|e| panic!("{e}"))
}
fn plan_of(text: &str) -> Plan {
    registry().plan(&parse(text))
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
    let p = plan_of(SNAPSHOT_SPEC);
    let rows: Vec<String> = p
        .cells
        .iter()
        .map(|c| {
            format!(
                "{} {:<24} tasks={:<6} seed={} variant={:<18} deps={} aliases={}",
                c.id,
                c.job.label(),
                c.task_names(),
                c.seed.map(|s| s.to_string()).unwrap_or_default(),
                c.variant_label,
                c.deps().join("+"),
                c.aliases.join("+")
            )
        })
        .collect();
    insta::assert_snapshot!(format!("{}\n{}", rows.join("\n"), p.notes.join("\n")));
}

#[test]
fn experts_are_shared_between_task_sets_and_students() {
    let p = plan_of(SNAPSHOT_SPEC);
    let experts: Vec<&Cell> = p.cells.iter().filter(|c| c.is_expert()).collect();
    // 3 tasks x 2 seeds x 2 variants, even though task a and b are in both task sets.
    assert_eq!(experts.len(), 12);
    let students: Vec<&Cell> = p.cells.iter().filter(|c| !c.is_expert()).collect();
    // per (set, seed, variant): naive, amalgamation, target, velocity[0.5], velocity[linear]
    assert_eq!(students.len(), 2 * 2 * 2 * 5);
    for s in &students {
        for d in &s.dependencies {
            assert_eq!(d.kind, DepKind::Expert, "the toy has no data cells");
            let e = p.cell(&d.id).expect("deps are in the plan");
            assert!(e.is_expert());
            assert_eq!((e.seed, e.variant), (s.seed, s.variant));
            assert!(s.tasks.contains(&e.tasks[0]));
            assert_eq!(e.tasks[0].name, d.task);
        }
        let pos = |id: &str| p.cells.iter().position(|c| c.id == id).unwrap();
        assert!(s.deps().iter().all(|d| pos(d) < pos(&s.id)), "deps come first");
    }
    // The K = 2 and K = 3 students of one seed and variant use the same experts of a, b.
    let find = |k: usize| {
        students
            .iter()
            .find(|c| {
                c.tasks.len() == k
                    && c.seed == Some(0)
                    && c.variant == 0
                    && c.job.method_name() == Some(MethodName::Target)
            })
            .unwrap()
    };
    assert_eq!(find(2).deps()[..], find(3).deps()[..2]);
}

#[test]
fn ids_cover_exactly_what_a_method_depends_on() {
    let base = "name: h\nmethods: [expert, naive, amalgamation]\nseeds: [0]\n";
    let ids = |extra: &str| -> Vec<(String, String)> {
        plan_of(&format!("{base}{extra}")).cells.iter().map(|c| (c.job.label(), c.id.clone())).collect()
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
    let renamed: Vec<(String, String)> = plan_of(&base.replace("name: h", "name: other"))
        .cells
        .iter()
        .map(|c| (c.job.label(), c.id.clone()))
        .collect();
    assert_eq!(a, renamed);
}

#[test]
fn evaluation_settings_change_ids_but_not_training_ids() {
    let base = "name: t\nmethods: [expert, naive, target, velocity]\nseeds: [0]\n";
    let cells = |extra: &str| -> Vec<Cell> { plan_of(&format!("{base}{extra}")).cells };
    let (a, b) = (cells(""), cells("settings: {sample_steps: 8, n_eval: 100}\n"));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.job, y.job);
        assert_ne!(x.id, y.id, "{}: results differ", x.job.label());
        // Target distillation samples its experts while it trains; nobody else does.
        assert_eq!(
            x.train_id == y.train_id,
            x.job.method_name() != Some(MethodName::Target),
            "{}",
            x.job.label()
        );
    }
    let c = cells("settings: {n_eval: 100}\n");
    assert!(a.iter().zip(&c).all(|(x, y)| x.train_id == y.train_id));
    let d = cells("settings: {lr: 0.01}\n");
    assert!(a.iter().zip(&d).all(|(x, y)| x.train_id != y.train_id));
}

#[test]
fn lambda_zero_is_the_naive_cell() {
    let p = plan_of("name: z\nmethods: [naive, velocity]\nlambda: [0, 1]\nseeds: [0]\n");
    let naive: Vec<&Cell> = p.cells.iter().filter(|c| c.job == Job::Student(Method::Cfm)).collect();
    assert_eq!(naive.len(), 1);
    assert_eq!(naive[0].aliases, vec!["velocity[0]".to_string()]);
    assert!(p.notes.iter().any(|n| n.contains("lambda = 0")));
    // With lambda = 0 only, no expert is needed.
    let p = plan_of("name: z\nmethods: [velocity]\nlambda: [0]\nseeds: [0]\n");
    assert_eq!(p.cells.len(), 1);
}

#[test]
fn panda_plans_one_data_cell_per_task_across_sets() {
    let p = plan_of("name: p\nsuite: panda\nk: [2, 4]\n");
    assert_eq!(p.cells.len(), 4, "the K = 2 tasks are in both sets and collected once");
    assert!(p.cells.iter().all(|c| c.is_data() && c.seed.is_none() && c.deps().is_empty()));
    assert_eq!(p.cells[0].job.label(), "demos[unplug_charger]");
    let ids = |text: &str| plan_of(text).cells.iter().map(|c| c.id.clone()).collect::<Vec<_>>();
    let a = ids("name: p\nsuite: panda\ntasks: [close_door]\n");
    assert_eq!(a, ids("name: other\nsuite: panda\ntask_sets: [[close_door]]\n"));
    for other in [
        "name: p\nsuite: panda\ntasks: [close_door]\nsettings: {demos: 10}\n",
        "name: p\nsuite: panda\ntasks: [close_door]\nsettings: {demo_seed: 1}\n",
        "name: p\nsuite: panda\ntasks: [close_door]\nprofile: smoke\n",
    ] {
        assert_ne!(a, ids(other), "{other}");
    }
}

/// Every sweep under `sweeps/`, planned as `plan --json` plans it: each cell's id, training
/// id and label, and the blake3 of the whole `plan --json` text. A change of any cell id, or
/// of anything else `plan --json` prints, shows here (issue 35: refactors leave every plan
/// as it was; a change that means to move ids updates this snapshot in its own commit).
#[test]
fn every_sweep_plans_the_ids_it_planned() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sweeps");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("sweeps/ is readable")
        .map(|e| e.expect("sweeps/ entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "yaml"))
        .collect();
    files.sort();
    assert!(files.len() >= 10, "expected the sweeps of sweeps/, found {}", files.len());
    let mut out = String::new();
    for f in &files {
        let s = specfile::load(f, &registry()).unwrap_or_else(|e| panic!("{e}"));
        let p = registry().plan(&s);
        let json = serde_json::to_string_pretty(&p).expect("plans serialise");
        let name = f.file_name().unwrap().to_string_lossy();
        out.push_str(&format!(
            "{name}: {} cells, plan --json blake3 {}\n",
            p.cells.len(),
            blake3::hash(json.as_bytes())
        ));
        for c in &p.cells {
            out.push_str(&format!("  {} train {} {}\n", c.id, c.train_id, c.job.label()));
        }
    }
    insta::assert_snapshot!(out);
}

/// A model cell carries its learning resolved when it was planned, by its suite's rules: a
/// toy model budgets by `steps` with the amalgamation block on the hidden layer; a Panda
/// model at the paper profile by its 1500 `epochs` (the steps follow its demos), at the cpu
/// profile by `steps` (5000 an expert, 40000 a student of Table I's 8 tasks), the block on
/// the condition. A data cell has none.
#[test]
fn every_model_cell_carries_its_learning_resolved_by_its_suite() {
    use crate::core::learning::{PerTask, Rules, method_of};
    use crate::learn::amalgam::FeatureSite;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sweeps");
    for (file, profile, per_task, site) in [
        ("toy.yaml", None, PerTask::Steps(1500), FeatureSite::Hidden),
        ("table1.yaml", Some("paper"), PerTask::Epochs(1500), FeatureSite::Condition),
        ("table1.yaml", Some("cpu"), PerTask::Steps(5000), FeatureSite::Condition),
    ] {
        let path = dir.join(file);
        let s = specfile::load_with_profile(&path, &registry(), profile).unwrap_or_else(|e| panic!("{e}"));
        let p = registry().plan(&s);
        let mut methods = 0;
        for c in &p.cells {
            let Some(l) = &c.learning else {
                assert!(c.is_data(), "{file} {profile:?}: model cell {} has no learning", c.job.label());
                continue;
            };
            assert!(!c.is_data(), "{file}: a data cell with learning");
            assert_eq!((l.budget.per_task, l.budget.tasks), (per_task, c.tasks.len()), "{file} {profile:?}");
            assert_eq!(l.budget.student.is_none(), c.is_expert());
            // The method the job carries is its name's, with the cell's settings.
            let (name, method) = (c.job.method_name().unwrap(), c.job.method().unwrap());
            let rules = Rules { site, ..Rules::default() };
            let resolved = method_of(name, c.job.lambda().copied(), &c.full_settings, rules);
            assert_eq!(resolved.as_ref(), Some(method), "{file}: {}", c.job.label());
            if let Method::Amalgamation { site: s, .. } = method {
                assert_eq!(*s, site, "{file}: the suite's site");
            }
            methods += 1;
        }
        assert!(methods > 0, "{file}: no model cell");
        if profile == Some("cpu") {
            let steps = |j: &str| {
                let c = p.cells.iter().find(|c| c.job.label().starts_with(j)).unwrap();
                c.learning.as_ref().unwrap().budget.optim(&[]).steps
            };
            assert_eq!((steps("expert"), steps("naive"), steps("velocity")), (5000, 40000, 40000));
        }
    }
}
