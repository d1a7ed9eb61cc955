//! Every kind of bad spec: exit code 2, a `FILE:LINE:COL: ...` message that says what is
//! wrong, nothing written, no panic. The task-list cases run on both suites.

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
        assert!(!expect.is_empty(), "{name}: a case must name its message");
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
    check_rejected(
        "tab",
        "name: x\nsettings:\n\tsteps: 3\nmethods: [naive]\nseeds: [0]\n",
        3,
        "tabs disallowed",
    );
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
fn toy_task_definitions() {
    let t = |task: &str| format!("name: x\n{OK_TAIL}tasks:\n  - {task}\n");
    check_rejected(
        "sigma 0",
        &t("{name: a, mu: 1, sigma: 0}"),
        5,
        "sigma must be a finite number > 0, got 0",
    );
    check_rejected("mu text", &t("{name: a, mu: far, sigma: 1}"), 5, "mu must be a finite number");
    check_rejected("no sigma", &t("{name: a, mu: 1}"), 5, "this toy task has no `sigma`");
    check_rejected(
        "extra field",
        &t("{name: a, mu: 1, sigma: 1, weight: 2}"),
        5,
        "unknown field `weight` in a toy task",
    );
    check_rejected("a bare name", &t("a"), 5, "a toy task is a mapping {name, mu, sigma}");
}

#[test]
fn lambda_schedules_deny_unknown_fields() {
    check_rejected(
        "schedule field",
        "name: x\nmethods: [velocity]\nseeds: [0]\nlambda_schedules:\n  - {kind: linear, start: 1, end: 0, slope: 3}\n",
        5,
        "slope",
    );
}

/// A spec head and its task list for each suite, and the lines they take.
struct Suite {
    name: &'static str,
    head: &'static str,
    tasks: &'static str,
    /// Task names the task list defines.
    first: &'static str,
    second: &'static str,
    count: usize,
}

const SUITES: [Suite; 2] = [
    Suite {
        name: "toy",
        head: "name: x\nsuite: toy\nmethods: [naive]\nseeds: [0]\n",
        tasks: "tasks:\n  - {name: a, mu: -5, sigma: 0.2}\n  - {name: b, mu: 5, sigma: 0.2}\n",
        first: "a",
        second: "b",
        count: 2,
    },
    Suite {
        name: "panda",
        head: "name: x\nsuite: panda\n",
        tasks: "tasks: [close_door, open_box]\n",
        first: "close_door",
        second: "open_box",
        count: 2,
    },
];

fn lines(s: &str) -> u64 {
    s.lines().count() as u64
}

#[test]
fn task_lists_are_checked_alike_in_every_suite() {
    for s in &SUITES {
        let base = format!("{}{}", s.head, s.tasks);
        let next = lines(&base) + 1; // the line after the task list
        let case = |what: &str| format!("{}: {what}", s.name);
        let (a, b) = (s.first, s.second);
        check_rejected(
            &case("empty tasks"),
            &format!("{}tasks: []\n", s.head),
            lines(s.head) + 1,
            "`tasks` is empty",
        );
        check_rejected(
            &case("empty task_sets"),
            &format!("{base}task_sets: []\n"),
            next,
            "`task_sets` is empty",
        );
        check_rejected(
            &case("an empty set"),
            &format!("{base}task_sets: [[{a}], []]\n"),
            next,
            "a task set is empty",
        );
        check_rejected(
            &case("unknown task in a set"),
            &format!("{base}task_sets: [[{a}, nope]]\n"),
            next,
            "unknown task \"nope\"",
        );
        check_rejected(
            &case("duplicate in a set"),
            &format!("{base}task_sets: [[{a}, {b}, {a}]]\n"),
            next,
            &format!("task \"{a}\" appears twice in this set"),
        );
        check_rejected(&case("empty k"), &format!("{base}k: []\n"), next, "`k` is empty");
        check_rejected(
            &case("k too large"),
            &format!("{base}k: [1, {}]\n", s.count + 1),
            next,
            &format!("k = {} is out of range; expected 1 to {}", s.count + 1, s.count),
        );
        check_rejected(&case("k zero"), &format!("{base}k: [0]\n"), next, "k = 0 is out of range");
        check_rejected(&case("negative k"), &format!("{base}k: [-2]\n"), next, "k = -2 is out of range");
        check_rejected(&case("k twice"), &format!("{base}k: [2, 2]\n"), next, "k = 2 is listed twice");
        check_rejected(
            &case("task_sets and an empty k"),
            &format!("{base}task_sets: [[{a}]]\nk: []\n"),
            next + 1,
            "give either `task_sets` or `k`, not both",
        );
        check_rejected(
            &case("k and task_sets"),
            &format!("{base}k: [1]\ntask_sets: [[{a}]]\n"),
            next,
            "give either `task_sets` or `k`, not both",
        );
        check_rejected(
            &case("a task twice"),
            &format!("{}{}", s.head, s.tasks.replacen(b, a, 1)),
            lines(s.head) + if s.name == "toy" { 3 } else { 1 },
            &format!("task \"{a}\" is listed twice"),
        );
        check_rejected(
            &case("unknown setting"),
            &format!("{base}settings:\n  stepz: 3\n"),
            next + 1,
            "unknown setting `stepz`",
        );
        check_rejected(&case("unknown key"), &format!("{base}taskz: []\n"), next, "taskz");
    }
    // The panda's own: a task it does not have, a task defined instead of named, a method
    // without seeds, a lambda without velocity, settings out of range, training seeds with
    // nothing to train, a profile it does not have.
    let p = SUITES[1].head;
    check_rejected(
        "panda: unknown task",
        &format!("{p}tasks: [close_door, open_drawer]\n"),
        3,
        "unknown task 'open_drawer'",
    );
    check_rejected(
        "panda: defined task",
        &format!("{p}tasks:\n  - {{name: a, mu: 1, sigma: 1}}\n"),
        4,
        "a panda task is named",
    );
    check_rejected("panda: a method without seeds", &format!("{p}methods: [naive]\n"), 1, "missing `seeds`");
    check_rejected(
        "panda: a lambda without velocity",
        &format!("{p}methods: [naive]\nseeds: [0]\nlambda: [0.5]\n"),
        5,
        "`velocity` is not among the methods",
    );
    check_rejected(
        "panda: a zero-wide U-Net",
        &format!("{p}methods: [expert]\nseeds: [0]\nsettings:\n  unet_width: 0\n"),
        6,
        "`unet_width` must be an integer from 1 to 8192, got 0",
    );
    check_rejected(
        "panda: unknown profile",
        &format!("{p}profile: default\n"),
        3,
        "expected one of `paper`, `cpu`, `smoke`",
    );
    check_rejected(
        "panda: demos 0",
        &format!("{p}settings:\n  demos: 0\n"),
        4,
        "`demos` must be an integer from 1 to 100000, got 0",
    );
    check_rejected("panda: seeds", &format!("{p}seeds: [0]\n"), 3, "this spec trains no method");
    check_rejected("panda: k 17", &format!("{p}k: [17]\n"), 3, "k = 17 is out of range; expected 1 to 16");
    check_rejected(
        "unknown suite",
        "name: x\nsuite: rlbench\n",
        2,
        "unknown suite \"rlbench\"; expected one of toy, panda",
    );
}

/// What the Panda net cannot be built from is refused when the spec is read, at the line
/// that sets it, instead of failing each cell inside burn.
#[test]
fn net_constraints_and_conflicts_are_refused_at_their_line() {
    let head =
        "name: b\nsuite: panda\nprofile: smoke\ntask_sets: [[close_door]]\nmethods: [naive]\nseeds: [0]\n";
    check_rejected(
        "horizon",
        &format!("{head}settings:\n  horizon: 5\n"),
        8,
        "`horizon` must be a multiple of 4",
    );
    check_rejected(
        "groups",
        &format!("{head}settings:\n  groups: 7\n"),
        8,
        "`groups` (7) must divide every U-Net width",
    );
    check_rejected(
        "groups against a swept width",
        &format!("{head}grid:\n  unet_width: [16, 20]\n"),
        8,
        "`unet_width` 20 times 1, 2, 4",
    );
    check_rejected(
        "odd time_dim",
        &format!("{head}grid:\n  time_dim: [16, 17]\n"),
        8,
        "`time_dim` must be even",
    );
    check_rejected(
        "set and swept",
        &format!("name: x\n{OK_TAIL}settings:\n  lr: 0.001\ngrid:\n  lr: [0.001, 0.01]\n"),
        7,
        "`lr` is both set in `settings` and swept",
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
    for flag in ["--batch", "--steps", "--threads"] {
        let o = sb.run(&["step-cost", "--profile", "smoke", flag, "0"]);
        assert_eq!(o.status.code(), Some(2), "{flag} 0: {}", stderr(&o));
        assert!(stderr(&o).contains(&format!("{flag} must be at least 1")), "{}", stderr(&o));
    }
    let o = sb.run(&["report", "no-such-archive"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("not an archive"), "{}", stderr(&o));
}

/// Every sweep file the repository ships is a valid spec (a renamed profile or setting
/// breaks none of them silently).
#[test]
fn every_shipped_sweep_validates() {
    let sb = Sandbox::new();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../sweeps");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "yaml") {
            let o = sb.run(&["validate", p.to_str().unwrap()]);
            assert_eq!(o.status.code(), Some(0), "{}: {}", p.display(), stderr(&o));
            n += 1;
        }
    }
    assert!(n >= 10, "{n} sweep files");
}

/// A reader that stops reading (`plan --json | head -c 100`) ends the command quietly: no
/// panic, no backtrace (Rust ignores SIGPIPE unless the binary says otherwise).
#[test]
fn a_closed_stdout_ends_a_command_without_a_panic() {
    use std::io::Read;
    let sb = Sandbox::new();
    let seeds: Vec<String> = (0..400).map(|s| s.to_string()).collect();
    sb.write("spec.yaml", &tiny_spec("pipe", &format!("methods: [naive]\nseeds: [{}]\n", seeds.join(", "))));
    // Far more than a pipe holds (64 KiB on Linux), so the writer is still writing when the
    // reader goes.
    let whole = sb.run(&["plan", "spec.yaml", "--json"]);
    assert!(whole.status.success() && whole.stdout.len() > 256 << 10, "{}", stderr(&whole));
    let mut child = sb
        .command(&["plan", "spec.yaml", "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the binary starts");
    let mut first = [0u8; 100];
    child.stdout.take().expect("piped").read_exact(&mut first).expect("the plan's first bytes");
    // The pipe's reading end is closed here (dropped), before the plan is all written.
    let o = child.wait_with_output().expect("the binary ends");
    let err = stderr(&o);
    assert!(!err.contains("panicked") && !err.contains("Broken pipe"), "{err}");
}
