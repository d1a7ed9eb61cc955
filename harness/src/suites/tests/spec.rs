//! `core::spec` through the real registry (moved from its own test module, which may not name a suite).

use std::collections::BTreeSet;
use std::path::Path;

use crate::core::settings::{Settings, Table, Value};
use crate::core::spec::*;
use crate::learn::lambda::LambdaSchedule;
use crate::suites::registry;

fn parse(text: &str) -> Result<Spec, SpecError> {
    crate::core::specfile::parse(text, Path::new("s.yaml"), &registry())
}
fn err(text: &str) -> SpecError {
    parse(text).expect_err("the spec is rejected")
}

#[test]
fn errors_point_at_the_offending_value() {
    let e = err("name: x\nmethods: [velocity]\nseeds: [0]\nlambda: [0.5, 2]\n");
    assert_eq!((e.line, e.column), (4, 15), "{e}");
    assert_eq!(e.to_string(), "s.yaml:4:15: lambda must be a number in [0, 1], got 2");
    let e = err("name: x\nmethods: [naive, nope]\nseeds: [0]\n");
    assert_eq!((e.line, e.column), (2, 18), "{e}");
    let e = err("name: x\nmethods: [naive]\nseeds: [3, -1]\n");
    assert_eq!((e.line, e.column), (3, 12), "{e}");
    let e = err("name: x\nmethods: [naive]\nseeds: [0]\nsettings:\n  batch_size: 0\n");
    assert_eq!((e.line, e.column), (5, 15), "{e}");
}

#[test]
fn defaults_are_filled_in() {
    let s = parse("name: x\nmethods: [velocity]\nseeds: [0]\n").unwrap();
    assert_eq!(s.suite, "toy");
    assert_eq!(s.tasks.iter().map(|t| t.name.as_str()).collect::<Vec<_>>(), ["a", "b"]);
    assert_eq!(s.tasks[0].definition, serde_json::json!({"mu": -5.0, "sigma": 0.2}));
    assert_eq!(s.task_sets, vec![vec![0, 1]]);
    assert_eq!(s.lambdas, vec![LambdaSchedule::Constant { value: 0.5 }]);
    assert_eq!(s.variants.len(), 1);
    assert!(s.axes.is_empty());
    let table = Table { learning: true, suite: registry().get("toy").unwrap().settings() };
    assert_eq!(s.variants[0].settings, Settings::profile(table, false));
}

#[test]
fn exclude_leaves_out_a_variant_at_some_sizes_and_checks_its_entries() {
    let spec = "name: x\nmethods: [naive]\nseeds: [0]\ntasks:\n  - {name: a, mu: 0, sigma: 1}\n  - {name: b, mu: 1, sigma: 1}\n  - {name: c, mu: 2, sigma: 1}\nk: [2, 3]\ngrid:\n  hidden: [32, 64]\n";
    let s = parse(&format!("{spec}exclude:\n  - {{hidden: 64, k: [2]}}\n")).unwrap();
    let wide = s.variants.iter().position(|v| v.axes.get("hidden") == Some(&Value::Int(64))).unwrap();
    assert!(s.excludes(wide, 2) && !s.excludes(wide, 3) && !s.excludes(1 - wide, 2));
    let p = registry().plan(&s);
    let naive: Vec<_> =
        p.cells.iter().filter(|c| c.job.method().is_some()).map(|c| (c.tasks.len(), c.variant)).collect();
    assert_eq!(naive.len(), 3, "{naive:?}: 2 sizes x 2 widths less one");
    assert!(!naive.contains(&(2, wide)));
    // Without k: that variant everywhere.
    let s = parse(&format!("{spec}exclude:\n  - {{hidden: 64}}\n")).unwrap();
    assert!(s.excludes(wide, 2) && s.excludes(wide, 3));
    // Each entry checked at its line.
    let e = err(&format!("{spec}exclude:\n  - {{hidden: 64, k: [5]}}\n"));
    assert!(e.message.contains("no task set of 5 tasks") && e.line == 12, "{e}");
    let e = err(&format!("{spec}exclude:\n  - {{lr: 0.1}}\n"));
    assert!(e.message.contains("`lr` is not swept"), "{e}");
    let e = err(&format!("{spec}exclude:\n  - {{hidden: 16}}\n"));
    assert!(e.message.contains("never takes the value 16"), "{e}");
    let e = err(&format!("{spec}exclude:\n  - {{k: 2}}\n"));
    assert!(e.message.contains("a list of task set sizes"), "{e}");
}

#[test]
fn grid_and_zip_expand() {
    let s = parse(
        "name: x\nmethods: [naive]\nseeds: [0]\ngrid:\n  hidden: [32, 64]\n  layers: [2, 3, 4]\nzip:\n  steps: [10, 20]\n  lr: [0.1, 0.2]\n",
    )
    .unwrap();
    assert_eq!(s.variants.len(), 2 * 3 * 2);
    assert_eq!(s.axes, ["hidden", "layers", "lr", "steps"]);
    let labels: BTreeSet<String> = s.variants.iter().map(Variant::label).collect();
    assert_eq!(labels.len(), 12);
    assert!(labels.contains("hidden=32,layers=4,lr=0.2,steps=20"));
    assert!(!labels.iter().any(|l| l.contains("lr=0.1") && l.contains("steps=20")), "zip pairs values");
    let e = err("name: x\nmethods: [naive]\nseeds: [0]\nzip:\n  steps: [10, 20]\n  lr: [0.1]\n");
    assert!(e.message.contains("equal lengths"), "{e}");
}

#[test]
fn k_takes_the_first_tasks() {
    let s = parse(
        "name: x\nmethods: [naive]\nseeds: [0]\ntasks:\n  - {name: a, mu: 0, sigma: 1}\n  - {name: b, mu: 1, sigma: 1}\n  - {name: c, mu: 2, sigma: 1}\nk: [1, 3]\n",
    )
    .unwrap();
    assert_eq!(s.task_sets, vec![vec![0], vec![0, 1, 2]]);
    let e = err("name: x\nmethods: [naive]\nseeds: [0]\nk: [3]\n");
    assert!(e.message.contains("expected 1 to 2"), "{e}");
    let p = parse("name: p\nsuite: panda\nk: [2, 8]\n").unwrap();
    assert_eq!(p.task_sets[1].len(), 8);
    assert_eq!(p.tasks[p.task_sets[0][1]].name, "close_door");
}

#[test]
fn suites_keep_their_settings_apart() {
    let e = err("name: x\nsuite: panda\nsettings:\n  hidden: 3\n");
    assert!(e.message.contains("unknown setting `hidden` for the panda suite"), "{e}");
    let e = err("name: x\nsuite: panda\nprofile: default\n");
    assert!(e.message.contains("expected one of `paper`, `cpu`, `smoke`"), "{e}");
    let e = err("name: x\nmethods: [naive]\nseeds: [0]\nsettings:\n  demos: 3\n");
    assert!(e.message.contains("unknown setting `demos` for the toy suite"), "{e}");
}
