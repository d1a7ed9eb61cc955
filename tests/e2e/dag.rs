//! The engine on a three-level DAG (demos -> experts -> students) of the fake suite: order,
//! resume after SIGKILL, and dependents of a failed cell skipped with the reason.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use harness::core::archive::Archive;
use harness::core::engine::{self, RunOptions, RunSummary};
use harness::core::plan::{DepKind, Plan};
use harness::core::report::frame::{floats, strs};
use harness::core::spec::Spec;
use harness::core::specfile;
use harness::learn::Compute;

use crate::fake_suite::registry;
use crate::support::files_under;

const SPEC: &str = "\
name: dag
suite: fake
tasks: [alpha, beta, broken]
task_sets: [[alpha, beta], [alpha, broken]]
methods: [expert, naive, velocity]
lambda: [0.5]
seeds: [0]
settings: {delay_ms: 150}
";

fn spec_and_plan() -> (Spec, Plan) {
    let s = specfile::parse(SPEC, Path::new("dag.yaml"), &registry()).expect("the fake spec is valid");
    let p = registry().plan(&s);
    (s, p)
}

fn run(out: &Path) -> RunSummary {
    let (s, p) = spec_and_plan();
    let opts = RunOptions { out: out.to_path_buf(), jobs: 1, compute: Compute::default(), reuse: Vec::new() };
    engine::run(&s, &p, &registry(), &opts).expect("the run writes its archive")
}

/// Not a test of its own: the child process the resume test kills.
#[test]
#[ignore = "the child process of the SIGKILL test; run by it"]
fn fake_sweep_child() {
    if let Ok(out) = std::env::var("FLOWDISTILL_FAKE_ARCHIVE") {
        run(Path::new(&out));
    }
}

/// Not a test of its own: the child process of the quiet-panic test.
#[test]
#[ignore = "the child process of the panic test; run by it"]
fn fake_panic_child() {
    if let Ok(out) = std::env::var("FLOWDISTILL_FAKE_ARCHIVE") {
        let text = SPEC
            .replace("[alpha, beta, broken]", "[alpha, panics]")
            .replace("task_sets: [[alpha, beta], [alpha, broken]]", "task_sets: [[alpha, panics]]");
        let s = specfile::parse(&text, Path::new("p.yaml"), &registry()).unwrap();
        let p = registry().plan(&s);
        let opts = RunOptions { out: out.into(), jobs: 1, compute: Compute::default(), reuse: Vec::new() };
        engine::run(&s, &p, &registry(), &opts).unwrap();
    }
}

/// A panic inside a cell (here on a rayon worker) fails that cell with the panic's message
/// in its `failed.json`, and no backtrace reaches the terminal, even with RUST_BACKTRACE.
#[test]
fn a_panic_in_a_cell_is_recorded_without_a_backtrace() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("arch");
    let o = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "dag::fake_panic_child", "--ignored", "--test-threads", "1", "--nocapture"])
        .env("FLOWDISTILL_FAKE_ARCHIVE", &out)
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("stack backtrace") && !err.contains("panicked at"), "{err}");
    let failed: Vec<_> =
        files_under(&out.join("cells")).into_iter().filter(|p| p.ends_with("failed.json")).collect();
    let reasons: Vec<String> = failed.iter().map(|p| std::fs::read_to_string(p).unwrap()).collect();
    assert!(reasons.iter().any(|r| r.contains("panicked: this expert panics")), "{reasons:?}");
}

#[test]
fn the_fake_suite_plans_three_levels_with_typed_dependencies() {
    let (_, p) = spec_and_plan();
    let labels: Vec<String> = p.cells.iter().map(|c| c.job.label()).collect();
    // 3 demo cells, 3 experts, then naive and velocity for each of the two sets.
    assert_eq!(p.cells.len(), 10, "{labels:?}");
    assert_eq!(p.cells.iter().filter(|c| c.is_data()).count(), 3);
    for c in &p.cells {
        let kinds: Vec<DepKind> = c.dependencies.iter().map(|d| d.kind).collect();
        match c.job.name() {
            "demos" => assert!(kinds.is_empty()),
            "expert" => assert_eq!(kinds, [DepKind::Data]),
            "naive" => assert_eq!(kinds, [DepKind::Data, DepKind::Data]),
            "velocity" => assert_eq!(kinds, [DepKind::Data, DepKind::Data, DepKind::Expert, DepKind::Expert]),
            other => panic!("unexpected cell {other}"),
        }
        for d in &c.dependencies {
            let dep = p.cell(&d.id).expect("dependencies are planned");
            assert_eq!(dep.tasks[0].name, d.task);
        }
    }
}

fn metric_by_cell(archive: &Archive, name: &str) -> BTreeMap<String, f64> {
    let df = archive.read_table("metrics").unwrap();
    let cell = strs(&df, "cell").unwrap();
    let metric = strs(&df, "metric").unwrap();
    let value = floats(&df, "value").unwrap();
    (0..df.height())
        .filter(|&i| metric[i].as_deref() == Some(name))
        .map(|i| (cell[i].clone().unwrap(), value[i].unwrap()))
        .collect()
}

#[test]
fn a_three_level_dag_runs_in_order_resumes_after_sigkill_and_skips_dependents_of_failures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("arch");
    // A child process runs the sweep; it is killed once the demo cells are done and
    // before the last level has finished.
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "dag::fake_sweep_child", "--ignored", "--test-threads", "1"])
        .env("FLOWDISTILL_FAKE_ARCHIVE", &out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let done = || files_under(&out.join("cells")).iter().filter(|p| p.ends_with("result.json")).count();
    while done() < 4 && t0.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let finished_before = done();
    assert!((4..10).contains(&finished_before), "killed after {finished_before} cells");
    // (The run wrote its manifest before its first cell, so the killed archive is one.)
    assert!(out.join("manifest.json").exists(), "an interrupted run's archive has a manifest");
    let (_, p) = spec_and_plan();
    let archive = Archive::new(&out);
    let before: BTreeMap<String, Vec<u8>> = p
        .cells
        .iter()
        .filter(|c| archive.cell(&c.id).is_done())
        .map(|c| (c.id.clone(), std::fs::read(archive.cell(&c.id).result_path()).unwrap()))
        .collect();

    let summary = run(&out);
    assert_eq!(summary.cached, before.len(), "finished cells are not run again");
    for (id, bytes) in &before {
        assert_eq!(&std::fs::read(archive.cell(id).result_path()).unwrap(), bytes, "{id} was rewritten");
    }
    // expert[broken] fails; velocity on [alpha, broken] needs it and is skipped; naive on
    // the same set needs only demos and runs.
    assert_eq!(summary.failed.len(), 1, "{:?}", summary.failed);
    assert!(summary.failed[0].0.starts_with("expert[broken]"), "{:?}", summary.failed);
    assert!(summary.failed[0].2.contains("this expert always fails"));
    assert_eq!(summary.skipped.len(), 1, "{:?}", summary.skipped);
    assert!(summary.skipped[0].0.starts_with("velocity[0.5] alpha,broken"), "{:?}", summary.skipped);
    assert_eq!(summary.cached + summary.ran + summary.failed.len() + summary.skipped.len(), 10);
    assert!(archive.verify().unwrap().is_empty());

    // The archive says why: status and reason of every cell.
    let cells = archive.read_table("cells").unwrap();
    let (label, status, reason) =
        (strs(&cells, "label").unwrap(), strs(&cells, "status").unwrap(), strs(&cells, "reason").unwrap());
    let set = strs(&cells, "task_set").unwrap();
    let row = |l: &str, s: &str| {
        (0..cells.height()).find(|&i| label[i].as_deref() == Some(l) && set[i].as_deref() == Some(s)).unwrap()
    };
    let i = row("velocity[0.5]", "alpha,broken");
    assert_eq!(status[i].as_deref(), Some("skipped"));
    let broken = p.cells.iter().find(|c| c.job.label() == "expert[broken]").unwrap();
    assert_eq!(
        reason[i].as_deref(),
        Some(format!("its dependency expert[broken] [{}] failed", broken.id).as_str())
    );
    assert_eq!(status[row("expert[broken]", "broken")].as_deref(), Some("failed"));
    assert_eq!(status[row("naive", "alpha,broken")].as_deref(), Some("ok"));
    let manifest = archive.read_manifest().unwrap();
    assert_eq!((manifest.failed.len(), manifest.skipped.len()), (1, 1));

    // Order: every cell started after each of its dependencies ended.
    let started = metric_by_cell(&archive, "started_ns");
    let ended = metric_by_cell(&archive, "ended_ns");
    let mut checked = 0;
    for c in &p.cells {
        let Some(s) = started.get(&c.id) else { continue };
        for d in &c.dependencies {
            let e = ended.get(&d.id).expect("a finished cell's dependencies finished");
            assert!(e <= s, "{} started before its dependency {} ended", c.job.label(), d.id);
            checked += 1;
        }
    }
    assert!(checked >= 10, "only {checked} dependency edges checked");
    // Students read what their dependencies left: 2 experts and 2 demo sets.
    let (experts, demos) =
        (metric_by_cell(&archive, "experts_read"), metric_by_cell(&archive, "demo_sets_read"));
    let v =
        p.cells.iter().find(|c| c.job.label() == "velocity[0.5]" && c.task_names() == "alpha,beta").unwrap();
    assert_eq!((experts[&v.id], demos[&v.id]), (2.0, 2.0));

    // The suite's table and report come through the same code as the toy's.
    assert_eq!(manifest.tables["fake_demos"].rows, 3);
    let report = dir.path().join("report");
    let files = harness::core::report::write(&archive, &report, &registry(), false).unwrap();
    assert!(files.iter().any(|f| f.ends_with("fake.md")) && files.iter().any(|f| f.ends_with("metrics.csv")));

    // A rerun does nothing new; the failed cell is tried again and fails again.
    let again = run(&out);
    assert_eq!((again.cached, again.ran, again.failed.len(), again.skipped.len()), (8, 0, 1, 1));
}
