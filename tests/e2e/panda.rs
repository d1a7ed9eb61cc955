//! The Panda suite from the command line: `tasks ...` and `suite: panda` sweeps.

use crate::support::*;

#[test]
fn tasks_list_names_all_sixteen() {
    let sb = Sandbox::new();
    let o = sb.run(&["tasks", "list", "--json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let rows: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let rows = rows.as_array().expect("a list");
    assert_eq!(rows.len(), 16);
    assert!(rows.iter().all(|r| r["task"].is_string() && r["holds"].is_string() && r["success"].is_string()));
    let text = stdout(&sb.run(&["tasks", "list"]));
    assert!(text.contains("take_umbrella_out_of_umbrella_stand") && text.contains("success:"));
}

#[test]
fn tasks_check_json_counts_expert_and_idle_episodes() {
    let sb = Sandbox::new();
    for (policy, want) in [("expert", 2), ("idle", 0)] {
        let o = sb.run(&[
            "tasks",
            "check",
            "close_door",
            "open_box",
            "--episodes",
            "2",
            "--seed",
            "4",
            "--policy",
            policy,
            "--json",
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let rows: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
        let rows = rows.as_array().expect("a list");
        assert_eq!(rows.len(), 2);
        for r in rows {
            assert_eq!(r["episodes"], 2);
            assert_eq!(r["successes"], want, "{policy}: {r}");
            assert!(r["task"].is_string());
        }
    }
}

#[test]
fn tasks_bad_input_exits_2_with_the_known_names() {
    let sb = Sandbox::new();
    let o = sb.run(&["tasks", "check", "open_drawer"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("unknown task 'open_drawer'") && stderr(&o).contains("close_laptop_lid"));
    for args in [
        vec!["tasks", "check", "close_door", "--seed", "x"],
        vec!["tasks", "check", "close_door", "--seed", "-3"],
        vec!["tasks", "check", "close_door", "--episodes", "0"],
        vec!["tasks", "check", "close_door", "--policy", "clever"],
        vec!["tasks", "show", "close_door", "--seed", "1.5", "--out", "x.xml"],
        vec!["tasks", "snapshot", "nope", "--out", "x.png"],
        vec!["tasks", "demos", "close_door", "--n", "0", "--out", "d"],
    ] {
        let o = sb.run(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{args:?}");
    }
    assert!(!sb.path("x.xml").exists() && !sb.path("x.png").exists() && !sb.path("d").exists());
}

#[test]
fn tasks_show_writes_a_standalone_scene_that_compiles() {
    let sb = Sandbox::new();
    let o = sb.run(&["tasks", "show", "open_oven", "--seed", "7", "--out", "oven.xml"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let xml = std::fs::read_to_string(sb.path("oven.xml")).expect("written");
    assert!(xml.contains("<key name=\"reset\"") && xml.contains("oven_hinge"));
    tasks::sim::Sim::new(xml).expect("the exported scene compiles");
}

#[test]
fn tasks_snapshot_writes_a_png() {
    let sb = Sandbox::new();
    let o = sb.run(&[
        "tasks",
        "snapshot",
        "close_laptop_lid",
        "--points",
        "256",
        "--resolution",
        "32",
        "--out",
        "s.png",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let png = std::fs::read(sb.path("s.png")).expect("written");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
}

const SMOKE: &str = "name: demos_smoke\nsuite: panda\nprofile: smoke\ntask_sets:\n  - [close_door]\nsettings:\n  demos: 2\n  cloud_points: 64\n  camera_resolution: 24\n";

/// The one demo cell folder of an archive.
fn demo_cell(root: &std::path::Path) -> std::path::PathBuf {
    std::fs::read_dir(root.join("cells")).unwrap().next().unwrap().unwrap().path()
}

#[test]
fn panda_sweep_collects_demo_cells_once_with_the_same_bytes_every_time() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", SMOKE);
    let a = sb.run(&["run", "spec.yaml", "--out", "a"]);
    assert_eq!(a.status.code(), Some(0), "{}", stderr(&a));
    assert!(
        stderr(&a).contains("1 cells (1 run, 0 evaluated with reused weights, 0 already finished"),
        "{}",
        stderr(&a)
    );
    let again = sb.run(&["run", "spec.yaml", "--out", "a"]);
    assert!(stderr(&again).contains("1 of 1 cells already finished"), "{}", stderr(&again));
    let b = sb.run(&["run", "spec.yaml", "--out", "b", "--jobs", "1"]);
    assert_eq!(b.status.code(), Some(0), "{}", stderr(&b));
    let cell = |root: &str| {
        let d = demo_cell(&sb.path(root));
        (
            d.file_name().unwrap().to_owned(),
            std::fs::read(d.join("steps.parquet")).unwrap(),
            std::fs::read(d.join("episodes.parquet")).unwrap(),
        )
    };
    assert_eq!(cell("a"), cell("b"), "same spec, same cell id and the same bytes");
    // One archive format: the manifest, cells.parquet and the suite's table.
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(sb.path("a/manifest.json")).unwrap()).unwrap();
    assert_eq!((manifest["suite"].as_str(), manifest["format"].as_u64()), (Some("panda"), Some(2)));
    assert_eq!(manifest["plan"]["cells"][0]["method"], "demos");
    assert!(manifest["plan"]["cells"][0]["seed"].is_null(), "demo cells have no training seed");
    let archive = harness::core::archive::Archive::new(sb.path("a"));
    let demos = archive.read_table("panda_demos").unwrap();
    // 2 training demos and the smoke profile's 1 validation demo.
    let kept = harness::core::report::frame::uints(&demos, "kept").unwrap();
    assert_eq!(kept, vec![Some(3)]);
    use polars::prelude::SerReader;
    let episodes = polars::prelude::ParquetReader::new(
        std::fs::File::open(demo_cell(&sb.path("a")).join("episodes.parquet")).unwrap(),
    )
    .finish()
    .unwrap();
    let split = harness::core::report::frame::strs(&episodes, "split").unwrap();
    assert_eq!(split, vec![Some("train".to_string()), Some("train".into()), Some("validation".into())]);
    let cells = archive.read_table("cells").unwrap();
    let status = harness::core::report::frame::strs(&cells, "status").unwrap();
    assert_eq!(status, vec![Some("ok".to_string())]);
    let md = std::fs::read_to_string(sb.path("reports/a/demos.md")).expect("the run writes its report");
    assert!(md.contains("| close_door | 2 + 1 | 0 |"), "{md}");
    let ok = sb.run(&["verify", "a"]);
    assert_eq!(ok.status.code(), Some(0), "{}", stdout(&ok));
    // A changed demo file is caught, and the report refuses the archive.
    std::fs::write(demo_cell(&sb.path("a")).join("steps.parquet"), b"not parquet").unwrap();
    let bad = sb.run(&["verify", "a"]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(stdout(&bad).contains("steps.parquet"), "{}", stdout(&bad));
    let r = sb.run(&["report", "a", "--out", "r"]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("steps.parquet"), "{}", stderr(&r));
}

/// At most `--jobs` cells are in flight at once, even though each demo cell runs its
/// episodes in parallel on the same pool. (When cells were jobs of that pool, a worker
/// waiting inside one cell's episodes took the next cell: all 8 demo cells of this spec
/// were begun before any finished, each holding its demos in memory.) A cell is in flight
/// from the moment its folder exists until its `result.json` does.
#[test]
fn panda_demo_cells_run_at_most_jobs_at_once() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let registry = harness::suites::registry();
    let text =
        "name: p\nsuite: panda\nk: [8]\nsettings: {demos: 6, cloud_points: 128, camera_resolution: 24}\n";
    let spec = harness::core::spec::parse(text, std::path::Path::new("p.yaml"), &registry).unwrap();
    let plan = harness::core::plan::plan(&spec, &registry);
    assert_eq!(plan.cells.len(), 8);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a");
    let stop = AtomicBool::new(false);
    let most = std::thread::scope(|s| {
        let watcher = s.spawn(|| {
            let mut most = 0;
            while !stop.load(Ordering::Relaxed) {
                let begun = std::fs::read_dir(out.join("cells")).map(|r| r.count()).unwrap_or(0);
                let done =
                    files_under(&out.join("cells")).iter().filter(|p| p.ends_with("result.json")).count();
                most = most.max(begun.saturating_sub(done));
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            most
        });
        let opts = harness::core::engine::RunOptions {
            out: out.clone(),
            jobs: 2,
            compute: harness::learn::Compute::default(),
        };
        let summary = harness::core::engine::run(&spec, &plan, &registry, &opts).unwrap();
        stop.store(true, Ordering::Relaxed);
        assert_eq!((summary.ran, summary.failed.len()), (8, 0));
        watcher.join().unwrap()
    });
    assert!((1..=2).contains(&most), "{most} cells were in flight at once with --jobs 2");
}
