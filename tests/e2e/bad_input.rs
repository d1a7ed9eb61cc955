//! Every kind of bad spec: exit code 2, a `FILE:LINE:COL: ...` message, nothing written,
//! no panic.

use crate::support::*;

fn check_rejected(name: &str, text: &str, line: u64, expect: &str) {
    let sb = Sandbox::new();
    let spec = sb.write("spec.yaml", text);
    for cmd in [vec!["validate", "spec.yaml"], vec!["run", "spec.yaml", "--out", "out"]] {
        let o = sb.run(&cmd);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {cmd:?} exit code; stderr: {err}");
        let prefix = format!("error: {}:{line}:", spec.file_name().unwrap().to_string_lossy());
        let first = err.lines().next().unwrap_or_default();
        assert!(first.starts_with(&prefix), "{name}: expected `{prefix}COL: ...`, got {first:?}");
        let col = first[prefix.len()..].split(':').next().unwrap_or_default();
        assert!(col.parse::<u64>().is_ok_and(|c| c >= 1), "{name}: no column in {first:?}");
        assert!(err.contains(expect), "{name}: expected {expect:?} in {err:?}");
        assert!(!err.contains("panicked"), "{name}: panicked: {err}");
    }
    assert!(!sb.path("out").exists(), "{name}: `run` wrote something");
    assert!(!sb.path("results").exists() && !sb.path("reports").exists(), "{name}: wrote results");
}

const OK_TAIL: &str = "methods: [naive]\nseeds: [0]\n";

#[test]
fn empty_spec() {
    check_rejected("empty", "", 1, "empty");
    check_rejected("only comments", "# nothing\n\n", 1, "empty");
}

#[test]
fn not_yaml() {
    // The parser notices the unclosed list on the next line.
    check_rejected("not yaml", "name: x\nmethods: [naive\nseeds: [0]\n", 3, "expected");
}

#[test]
fn not_a_mapping() {
    check_rejected("a list", "- naive\n- target\n", 1, "expected");
    check_rejected("a scalar", "just words\n", 1, "expected");
}

#[test]
fn unknown_key() {
    check_rejected("unknown key", "name: x\nmethods: [naive]\nseeds: [0]\nlambdas: [0.5]\n", 4, "lambdas");
    check_rejected(
        "unknown setting",
        "name: x\nmethods: [naive]\nseeds: [0]\nsettings:\n  stepz: 3\n",
        5,
        "unknown setting `stepz`",
    );
}

#[test]
fn tab_indent() {
    check_rejected("tab", "name: x\nsettings:\n\tsteps: 3\nmethods: [naive]\nseeds: [0]\n", 3, "");
}

#[test]
fn alias_bomb() {
    let mut text = String::from("a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n");
    for i in 1..10 {
        let prev = format!("*a{}", i - 1);
        text.push_str(&format!("a{i}: &a{i} [{}]\n", [prev.as_str(); 10].join(", ")));
    }
    text.push_str("name: x\nmethods: [naive]\nseeds: [0]\n");
    let sb = Sandbox::new();
    sb.write("spec.yaml", &text);
    let o = sb.run(&["run", "spec.yaml", "--out", "out"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).starts_with("error: spec.yaml:"), "{}", stderr(&o));
    assert!(!sb.path("out").exists());
}

#[test]
fn lambda_out_of_range_or_nan() {
    let head = "name: x\nmethods: [velocity]\nseeds: [0]\n";
    check_rejected(
        "lambda > 1",
        &format!("{head}lambda: [0.5, 1.5]\n"),
        4,
        "lambda must be a number in [0, 1], got 1.5",
    );
    check_rejected("lambda < 0", &format!("{head}lambda: [-0.1]\n"), 4, "[0, 1]");
    check_rejected("lambda NaN", &format!("{head}lambda: [.nan]\n"), 4, "NaN");
    check_rejected(
        "schedule out of range",
        &format!("{head}lambda_schedules:\n  - {{kind: linear, start: 2, end: 0}}\n"),
        5,
        "`start` must be in [0, 1]",
    );
}

#[test]
fn unknown_method() {
    check_rejected(
        "unknown method",
        "name: x\nmethods: [naive, distill]\nseeds: [0]\n",
        2,
        "unknown method \"distill\"",
    );
}

#[test]
fn empty_axis() {
    check_rejected("empty methods", "name: x\nmethods: []\nseeds: [0]\n", 2, "`methods` is empty");
    check_rejected("empty seeds", "name: x\nmethods: [naive]\nseeds: []\n", 3, "`seeds` is empty");
    check_rejected(
        "empty grid axis",
        &format!("name: x\n{OK_TAIL}grid:\n  lr: []\n"),
        5,
        "axis `lr` is empty",
    );
    check_rejected(
        "empty lambda",
        "name: x\nmethods: [velocity]\nseeds: [0]\nlambda: []\n",
        4,
        "`lambda` is empty",
    );
}

#[test]
fn negative_seed_or_count() {
    check_rejected(
        "negative seed",
        "name: x\nmethods: [naive]\nseeds: [0, -1]\n",
        3,
        "seed must be an integer >= 0, got -1",
    );
    check_rejected(
        "negative steps",
        &format!("name: x\n{OK_TAIL}settings:\n  steps: -5\n"),
        5,
        "`steps` must be an integer >= 1, got -5",
    );
    check_rejected("negative k", &format!("name: x\n{OK_TAIL}k: [-2]\n"), 4, "k = -2");
}

#[test]
fn zero_batch() {
    check_rejected(
        "zero batch",
        &format!("name: x\n{OK_TAIL}settings:\n  batch_size: 0\n"),
        5,
        "`batch_size` must be an integer >= 1, got 0",
    );
    check_rejected(
        "zero batch in grid",
        &format!("name: x\n{OK_TAIL}grid:\n  batch_size: [32, 0]\n"),
        5,
        "got 0",
    );
}

#[test]
fn bad_names() {
    check_rejected(
        "spec name",
        &format!("name: Toy Run\n{OK_TAIL}"),
        1,
        "spec name \"Toy Run\" is not valid",
    );
    check_rejected(
        "task name",
        &format!("name: x\n{OK_TAIL}tasks:\n  - {{name: TaskA, mu: 1, sigma: 0.2}}\n"),
        5,
        "task name \"TaskA\" is not valid",
    );
}

#[test]
fn missing_file_is_bad_input() {
    let sb = Sandbox::new();
    let o = sb.run(&["run", "nope.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("nope.yaml:1:1: cannot read the spec"), "{}", stderr(&o));
}

#[test]
fn bad_flags_are_bad_input() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", &tiny_spec("x", OK_TAIL));
    assert_eq!(sb.run(&["run", "spec.yaml", "--jobs", "0", "--out", "out"]).status.code(), Some(2));
    assert_eq!(sb.run(&["run", "spec.yaml", "--jobs", "many"]).status.code(), Some(2));
    assert!(!sb.path("out").exists());
    let o = sb.run(&["report", "no-such-archive"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("not an archive"), "{}", stderr(&o));
}
