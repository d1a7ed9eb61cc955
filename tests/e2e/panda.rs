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

#[test]
fn tasks_render_draws_the_scripted_expert() {
    let sb = Sandbox::new();
    let args = ["tasks", "render", "close_door", "--seed", "2", "--points", "128", "--resolution", "24"];
    let o = sb.run(&[&args[..], &["--out", "e.gif", "--every", "40"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("scripted expert: success in"), "{}", stderr(&o));
    let mut d = gif::DecodeOptions::new().read_info(std::fs::File::open(sb.path("e.gif")).unwrap()).unwrap();
    let mut frames = 0;
    while d.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    assert!(frames >= 2, "{frames}");
    let o = sb.run(&[&args[..], &["--out", "e.png", "--frames", "3"]].concat());
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(&std::fs::read(sb.path("e.png")).unwrap()[..8], b"\x89PNG\r\n\x1a\n");
    let o = sb.run(&[&args[..], &["--out", "e.png", "--frames", "0"]].concat());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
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
    let b = sb.run(&["run", "spec.yaml", "--out", "b", "--jobs", "1", "--no-reuse"]);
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
    assert_eq!(
        (manifest["suite"].as_str(), manifest["format"].as_u64()),
        (Some("panda"), Some(u64::from(harness::core::archive::FORMAT)))
    );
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
    let spec = harness::core::specfile::parse(text, std::path::Path::new("p.yaml"), &registry).unwrap();
    let plan = registry.plan(&spec);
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
            reuse: Vec::new(),
        };
        let summary = harness::core::engine::run(&spec, &plan, &registry, &opts).unwrap();
        stop.store(true, Ordering::Relaxed);
        assert_eq!((summary.ran, summary.failed.len()), (8, 0));
        watcher.join().unwrap()
    });
    assert!((1..=2).contains(&most), "{most} cells were in flight at once with --jobs 2");
}

/// The issue's spec as written: every method on 2 tasks at the smoke profile.
pub const EVERY_METHOD: &str = "{name: x, suite: panda, profile: smoke, task_sets: [[close_door, open_box]], methods: [expert, naive, amalgamation, target, velocity], lambda: [0.5], seeds: [0]}\n";

/// Demos -> experts -> students -> evaluation on 2 tasks: one episode row per evaluation
/// episode, success rates equal to their episodes' mean, the students' experts shared, and
/// a rerun that recomputes nothing.
#[test]
fn panda_smoke_sweep_runs_every_method_end_to_end() {
    use harness::core::report::frame::{floats, strs, uints};
    let sb = Sandbox::new();
    sb.write("x.yaml", EVERY_METHOD);
    let p = sb.run(&["plan", "x.yaml", "--json"]);
    assert_eq!(p.status.code(), Some(0), "{}", stderr(&p));
    let plan: serde_json::Value = serde_json::from_str(&stdout(&p)).unwrap();
    let cells = plan["cells"].as_array().unwrap();
    let of = |m: &str| cells.iter().filter(|c| c["method"] == m).collect::<Vec<_>>();
    let experts = of("expert");
    assert_eq!(experts.len(), 2, "each expert once");
    let expert_ids: std::collections::BTreeSet<&str> =
        experts.iter().map(|c| c["id"].as_str().unwrap()).collect();
    for m in ["amalgamation", "target", "velocity"] {
        let s = of(m);
        assert_eq!(s.len(), 1, "{m}");
        let deps: std::collections::BTreeSet<&str> = s[0]["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|d| d.as_str())
            .filter(|d| expert_ids.contains(d))
            .collect();
        assert_eq!(deps, expert_ids, "{m} distils from the two shared experts");
    }
    assert!(
        of("naive")[0]["deps"].as_array().unwrap().iter().all(|d| !expert_ids.contains(d.as_str().unwrap()))
    );
    let a = sb.run(&["run", "x.yaml", "--out", "a"]);
    assert_eq!(a.status.code(), Some(0), "{}", stderr(&a));
    let archive = harness::core::archive::Archive::new(sb.path("a"));
    let eps = archive.read_table("episodes").unwrap();
    // Experts: 1 task x 2 episodes each; students: 2 tasks x 2 episodes each.
    assert_eq!(eps.height(), 2 * 2 + 4 * 2 * 2);
    let ecell = strs(&eps, "cell").unwrap();
    let etask = strs(&eps, "task").unwrap();
    let seeds = uints(&eps, "episode_seed").unwrap();
    let success: Vec<Option<bool>> = eps.column("success").unwrap().bool().unwrap().iter().collect();
    assert!(success.iter().all(Option::is_some));
    for c in ["method", "control_steps", "seconds"] {
        assert!(eps.column(c).is_ok(), "episodes has {c}");
    }
    // The same evaluation episodes for every model of a task.
    let seeds_of = |task: &str, cell: &str| -> Vec<u64> {
        (0..eps.height())
            .filter(|&i| etask[i].as_deref() == Some(task) && ecell[i].as_deref() == Some(cell))
            .map(|i| seeds[i].unwrap())
            .collect()
    };
    let metrics = archive.read_table("metrics").unwrap();
    let (mcell, mtask, mname) =
        (strs(&metrics, "cell").unwrap(), strs(&metrics, "task").unwrap(), strs(&metrics, "metric").unwrap());
    let value = floats(&metrics, "value").unwrap();
    let mut rates = 0;
    let mut seen_seeds: std::collections::BTreeMap<String, Vec<u64>> = Default::default();
    for i in 0..metrics.height() {
        if mname[i].as_deref() != Some("success_rate") {
            continue;
        }
        rates += 1;
        let (cell, task) = (mcell[i].clone().unwrap(), mtask[i].clone().unwrap());
        let rows: Vec<bool> = (0..eps.height())
            .filter(|&j| ecell[j].as_deref() == Some(&*cell) && etask[j].as_deref() == Some(&*task))
            .map(|j| success[j].unwrap())
            .collect();
        assert_eq!(rows.len(), 2, "{cell} {task}");
        let mean = rows.iter().filter(|&&s| s).count() as f64 / rows.len() as f64;
        assert_eq!(value[i], Some(mean), "{cell} {task}");
        let s = seeds_of(&task, &cell);
        let first = seen_seeds.entry(task.clone()).or_insert_with(|| s.clone());
        assert_eq!(*first, s, "{task}: every model meets the same episodes");
    }
    assert_eq!(rates, 2 + 4 * 2, "a success rate per (model, task)");
    // Each cell names its backend: flex for the models, none for the demos.
    let table = archive.read_table("cells").unwrap();
    let (kind, backend) = (strs(&table, "kind").unwrap(), strs(&table, "backend").unwrap());
    let threads = uints(&table, "threads").unwrap();
    for ((k, b), t) in kind.iter().zip(&backend).zip(&threads) {
        let want = if k.as_deref() == Some("data") { "none" } else { "flex" };
        assert_eq!(b.as_deref(), Some(want), "{k:?}");
        assert_eq!(t.is_some(), k.as_deref() == Some("model"), "threads recorded for models only: {k:?}");
    }
    let curves = archive.read_table("panda_curves").unwrap();
    let split = strs(&curves, "split").unwrap();
    assert!(split.iter().any(|s| s.as_deref() == Some("validation")), "validation loss is logged");
    // The traces: of each (model, task) the first successful and the first failed episode
    // there is, from step 0 (reset) to its last control step.
    let traces = archive.read_table("panda_traces").unwrap();
    let (tcell, ttask, tvar) =
        (strs(&traces, "cell").unwrap(), strs(&traces, "task").unwrap(), strs(&traces, "variable").unwrap());
    let (tep, tstep) = (uints(&traces, "episode").unwrap(), uints(&traces, "step").unwrap());
    let steps_of = |cell: &str, task: &str, ep: u64| -> u64 {
        let steps = uints(&eps, "control_steps").unwrap();
        let epi = uints(&eps, "episode").unwrap();
        (0..eps.height())
            .find(|&i| {
                ecell[i].as_deref() == Some(cell) && etask[i].as_deref() == Some(task) && epi[i] == Some(ep)
            })
            .map(|i| steps[i].unwrap())
            .unwrap()
    };
    let mut traced = std::collections::BTreeSet::new();
    for i in 0..traces.height() {
        traced.insert((tcell[i].clone().unwrap(), ttask[i].clone().unwrap(), tep[i].unwrap()));
    }
    assert!(!traced.is_empty());
    for (cell, task, ep) in &traced {
        let last = (0..traces.height())
            .filter(|&i| {
                tcell[i].as_deref() == Some(cell) && ttask[i].as_deref() == Some(task) && tep[i] == Some(*ep)
            })
            .filter(|&i| tvar[i].as_deref() == Some("tcp_x"))
            .map(|i| tstep[i].unwrap())
            .max()
            .unwrap();
        assert_eq!(last, steps_of(cell, task, *ep), "{cell} {task} {ep}: a state per control step");
    }
    // `render` simulates a recorded episode again: the outcome the archive has, a GIF of
    // every `every`-th step and the last, and a strip.
    let (cell, task, ep) = traced.iter().next().unwrap().clone();
    let steps = steps_of(&cell, &task, ep);
    let ep_arg = ep.to_string();
    let r = sb.run(&[
        "render",
        "a",
        "--cell",
        &cell,
        "--task",
        &task,
        "--episode",
        &ep_arg,
        "--out",
        "r.gif",
        "--every",
        "3",
    ]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    let said = stderr(&r);
    let outcome = said.lines().find(|l| l.contains("(recorded: ")).unwrap_or_else(|| panic!("{said}"));
    let (now, then) = outcome.split_once(" (recorded: ").unwrap();
    assert!(now.ends_with(&then[..then.len() - 1]), "the same outcome as recorded: {outcome}");
    let gif = std::fs::File::open(sb.path("r.gif")).unwrap();
    let mut d = gif::DecodeOptions::new().read_info(gif).expect("a GIF");
    let mut frames = 0;
    while d.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    let states = steps as usize + 1;
    assert_eq!(frames, states.div_ceil(3) + usize::from((states - 1) % 3 != 0), "{steps} control steps");
    let r = sb.run(&[
        "render",
        "a",
        "--cell",
        &cell,
        "--task",
        &task,
        "--episode",
        &ep_arg,
        "--out",
        "r.png",
        "--frames",
        "4",
    ]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    assert_eq!(&std::fs::read(sb.path("r.png")).unwrap()[..8], b"\x89PNG\r\n\x1a\n");
    for bad in [
        vec!["render", "a", "--cell", &cell, "--task", &task, "--out", "r.bmp"],
        vec!["render", "a", "--cell", "nope", "--task", &task, "--out", "r.png"],
        vec!["render", "a", "--cell", &cell, "--task", &task, "--episode", "99", "--out", "r.png"],
    ] {
        let o = sb.run(&bad);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
    }
    // `task-loss`: each model's validation loss on each of its tasks, a student's beside its
    // task's expert's on the same examples; the same numbers whichever cells are scored.
    let r = sb.run(&["task-loss", "a", "--json", "--batches", "2"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&r.stdout).expect("JSON rows");
    assert_eq!(rows.len(), 2 + 4 * 2, "a row per (model, task)");
    let own: std::collections::BTreeMap<String, f64> = rows
        .iter()
        .filter(|r| r["model"].as_str().unwrap().starts_with("expert"))
        .map(|r| (r["task"].as_str().unwrap().to_string(), r["loss"].as_f64().unwrap()))
        .collect();
    assert_eq!(own.len(), 2);
    for row in &rows {
        let loss = row["loss"].as_f64().unwrap();
        assert!(loss.is_finite() && loss > 0.0, "{row}");
        assert_eq!(row["expert_loss"].as_f64(), Some(own[row["task"].as_str().unwrap()]), "{row}");
    }
    let expert = rows.iter().find(|r| r["model"].as_str().unwrap().starts_with("expert")).unwrap();
    let r =
        sb.run(&["task-loss", "a", "--json", "--batches", "2", "--cell", expert["cell"].as_str().unwrap()]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    let alone: Vec<serde_json::Value> = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(alone.len(), 1);
    assert_eq!(alone[0]["loss"], expert["loss"], "scored alone, the same examples");
    // A student named alone is scored beside its two experts: its ratio column is filled,
    // with the same numbers as when every model is scored.
    let student = rows.iter().find(|r| !r["model"].as_str().unwrap().starts_with("expert")).unwrap();
    let r =
        sb.run(&["task-loss", "a", "--json", "--batches", "2", "--cell", student["cell"].as_str().unwrap()]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    let beside: Vec<serde_json::Value> = serde_json::from_slice(&r.stdout).unwrap();
    let want: Vec<&serde_json::Value> = rows
        .iter()
        .filter(|r| r["model"].as_str().unwrap().starts_with("expert") || r["cell"] == student["cell"])
        .collect();
    assert_eq!(beside.iter().collect::<Vec<_>>(), want, "the student and its experts, in plan order");
    for bad in [vec!["task-loss", "a", "--batches", "0"], vec!["task-loss", "a", "--cell", "nope"]] {
        let o = sb.run(&bad);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
    }
    // A light archive's demos are pruned: they are read from a whole copy beside it, the
    // same numbers; with none there, exit 2. (`l` is `a` pruned, its weights put back.)
    copy_tree(&sb.path("a"), &sb.path("light/l"));
    copy_tree(&sb.path("a"), &sb.path("light/z"));
    assert_eq!(sb.run(&["prune", "light/l"]).status.code(), Some(0));
    for (rel, bytes) in tree(&sb.path("a")) {
        let to = sb.path("light/l").join(&rel);
        if rel.extension().is_some_and(|x| x == "safetensors") && !to.exists() {
            std::fs::write(to, bytes).unwrap();
        }
    }
    let r = sb.run(&["task-loss", "light/l", "--json", "--batches", "2"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    let beside: Vec<serde_json::Value> = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(beside, rows, "demos from the archive beside it");
    std::fs::remove_dir_all(sb.path("light/z")).unwrap();
    let o = sb.run(&["task-loss", "light/l", "--batches", "2"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("no archive beside it holds them whole"), "{}", stderr(&o));
    let again = sb.run(&["run", "x.yaml", "--out", "a"]);
    assert_eq!(again.status.code(), Some(0), "{}", stderr(&again));
    assert!(stderr(&again).contains("8 of 8 cells already finished"), "{}", stderr(&again));

    // The report: the paper's layouts and figures, its rates those of the episodes.
    let report = |dir: &str, name: &str| std::fs::read(sb.path(&format!("reports/{dir}/{name}"))).unwrap();
    let csv = String::from_utf8(report("a", "success_table.csv")).unwrap();
    let mut checked = 0;
    for line in csv.lines().skip(1) {
        // The task set is quoted (it has commas); the other fields have none here.
        let rest = line.strip_prefix('"').and_then(|l| l.split_once("\",")).map_or(line, |(_, r)| r);
        let f: Vec<&str> = rest.split(',').collect();
        let (row, task, episodes, successes, rate) = (f[1], f[4], f[6], f[7], f[8]);
        if task == "average" {
            continue;
        }
        let (k, n): (f64, f64) = (successes.parse().unwrap(), episodes.parse().unwrap());
        assert_eq!(n, 2.0, "{line}");
        assert_eq!(format!("{:.4}", k / n), rate, "{line}");
        checked += 1;
        assert!(!row.is_empty());
    }
    // The experts' row (one per task) and 4 students, on 2 tasks each.
    assert_eq!(checked, 2 + 4 * 2, "{csv}");
    let md = String::from_utf8(report("a", "success_table.md")).unwrap();
    assert!(md.contains("| Method | close door | open box | Avg. | IQM |") && md.contains("Wilson"), "{md}");
    assert!(String::from_utf8(report("a", "success_table.tex")).unwrap().contains("\\toprule"));
    for f in ["success_bars.png", "success_bars.svg", "loss_curves.png", "loss_curves.svg"] {
        assert!(report("a", f).len() > 1000, "{f}");
    }
    // A strip per (model, task) with traces, each shown in strips.md.
    let strips = String::from_utf8(report("a", "strips.md")).unwrap();
    let pairs: std::collections::BTreeSet<(String, String)> =
        traced.iter().map(|(c, t, _)| (c.clone(), t.clone())).collect();
    for (c, t) in &pairs {
        let f = format!("strips/{c}-{t}.png");
        assert!(strips.contains(&format!("]({f})")), "{f} in {strips}");
        assert_eq!(&report("a", &f)[..8], b"\x89PNG\r\n\x1a\n");
    }
    // An archive against itself: every pair agrees, McNemar and Holm say p = 1.
    let c = sb.run(&["compare", "a", "a", "--json"]);
    assert_eq!(c.status.code(), Some(0), "{}", stderr(&c));
    let j: serde_json::Value = serde_json::from_str(&stdout(&c)).unwrap();
    let models = j["success"].as_array().unwrap();
    assert_eq!(models.len(), 2 + 4, "{j}");
    for m in models {
        assert_eq!(m["average_diff"], 0.0);
        for t in m["tasks"].as_array().unwrap() {
            assert_eq!(
                (t["pairs"].as_u64(), t["mcnemar_p"].as_f64(), t["holm_p"].as_f64()),
                (Some(2), Some(1.0), Some(1.0))
            );
        }
    }
    // The same spec from scratch in another archive: the same tables to the byte.
    let b = sb.run(&["run", "x.yaml", "--out", "b", "--no-reuse"]);
    assert_eq!(b.status.code(), Some(0), "{}", stderr(&b));
    for f in [
        "success_table.md",
        "success_table.tex",
        "success_table.csv",
        "success.md",
        "demos.md",
        "metrics.csv",
    ] {
        assert_eq!(report("a", f), report("b", f), "{f} differs between two runs of one spec");
    }
    // A third archive copies every finished cell from its siblings instead of running it,
    // and `plan` says so beforehand.
    let plan = stdout(&sb.run(&["plan", "x.yaml", "--out", "c"]));
    assert!(plan.contains("0 done, 8 to copy, 0 to run") && plan.contains("copy a"), "{plan}");
    let c = sb.run(&["run", "x.yaml", "--out", "c"]);
    assert_eq!(c.status.code(), Some(0), "{}", stderr(&c));
    assert!(
        stderr(&c).contains("8 finished cells copied from a") && stderr(&c).contains("(0 run,"),
        "{}",
        stderr(&c)
    );
    assert_eq!(report("a", "success_table.csv"), report("c", "success_table.csv"));
    assert!(sb.run(&["verify", "c"]).status.success());
}

/// `plan`'s rows as (method, steps), read from its columns (two or more spaces apart).
fn planned_steps(plan: &str) -> Vec<(String, String)> {
    let mut lines = plan.lines().skip(1);
    let header: Vec<&str> = lines.next().unwrap().split("  ").filter(|c| !c.is_empty()).collect();
    let at = |name: &str| header.iter().position(|h| h.trim() == name).unwrap();
    let (m, st) = (at("method"), at("steps"));
    lines
        .map(|l| l.split("  ").map(str::trim).filter(|c| !c.is_empty()).collect::<Vec<_>>())
        .filter(|r| r.len() == header.len())
        .map(|r| (r[m].to_string(), r[st].to_string()))
        .collect()
}

/// The budget rule on the plan: at the cpu profile an expert trains 5000 steps and a student
/// of K tasks the sum of its experts' budgets, for Table I's K = 8 and for K = 2; a student's
/// steps fixed by hand (`student_steps`) or scaled (`budget`) are the plan's too.
#[test]
fn plan_gives_each_student_the_summed_budget_of_its_experts() {
    let sb = Sandbox::new();
    let table1 = concat!(env!("CARGO_MANIFEST_DIR"), "/../sweeps/table1.yaml");
    let plan = |spec: &str| {
        let o = sb.run(&["plan", spec, "--profile", "cpu", "--out", "none"]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        planned_steps(&stdout(&o))
    };
    let check = |rows: Vec<(String, String)>, expert: &str, student: &str| {
        let models: Vec<_> = rows.into_iter().filter(|(m, _)| !m.starts_with("demos")).collect();
        assert!(models.iter().any(|(m, _)| m.starts_with("expert")) && models.len() > 2, "{models:?}");
        for (m, steps) in models {
            let want = if m.starts_with("expert") { expert } else { student };
            assert_eq!(steps, want, "{m}");
        }
    };
    check(plan(table1), "5000", "40000");
    let two = "{name: b, suite: panda, k: [2], methods: [expert, naive, amalgamation, target, velocity], lambda: [0.5], seeds: [0]";
    sb.write("two.yaml", &format!("{two}}}\n"));
    check(plan("two.yaml"), "5000", "10000");
    sb.write("fixed.yaml", &format!("{two}, settings: {{student_steps: 1234}}}}\n"));
    check(plan("fixed.yaml"), "5000", "1234");
    sb.write(
        "eighth.yaml",
        "{name: e, suite: panda, k: [8], methods: [expert, naive], seeds: [0], settings: {budget: 0.125}}\n",
    );
    check(plan("eighth.yaml"), "5000", "5000");
}

/// A budget study sweeps the settings that set a model's training, and its tables are
/// written: no swept name collides with a column of a suite's table (`panda_demos` and
/// `episodes` once had `steps` and `demo_seed`, and such a sweep failed after training).
#[test]
fn a_sweep_over_every_budget_setting_writes_its_tables() {
    let sb = Sandbox::new();
    sb.write(
        "x.yaml",
        "{name: x, suite: panda, profile: smoke, task_sets: [[close_door, open_box]], methods: [expert, naive], seeds: [0], settings: {demos: 2, validation_demos: 1, eval_episodes: 1, eval_max_steps: 12}, zip: {steps: [8, 10], student_steps: [0, 12], budget: [0.5, 1.0], warmup_steps: [2, 3], epochs: [0, 1], lr: [0.001, 0.002], batch_size: [4, 8], demo_seed: [0, 1]}}\n",
    );
    let plan = stdout(&sb.run(&["plan", "x.yaml", "--out", "a"]));
    let rows = planned_steps(&plan);
    for want in ["8", "1 epochs", "12"] {
        assert!(rows.iter().any(|(_, s)| s == want), "{want} in {rows:?}");
    }
    let a = sb.run(&["run", "x.yaml", "--out", "a"]);
    assert_eq!(a.status.code(), Some(0), "{}", stderr(&a));
    let archive = harness::core::archive::Archive::new(sb.path("a"));
    for table in ["panda_demos", "episodes", "panda_curves", "metrics"] {
        let df = archive.read_table(table).unwrap();
        for axis in ["steps", "student_steps", "budget", "epochs", "demo_seed"] {
            assert!(df.column(axis).is_ok(), "{table} has the swept {axis}");
        }
    }
}

/// The path a GPU user runs, at test size: `--profile paper` (4096-point clouds from 128 px
/// cameras, PFP's net of 73.7 M parameters, 50 Euler steps per decision) with its counts cut
/// down: 2 tasks, 10 demos each, 20 optimiser steps at batch 8 for the two experts and a
/// velocity student (lambda 0.5), 2 evaluation episodes per task capped at 24 control steps.
/// On libtorch's CPU when this build has it (`FLOWDISTILL_BACKEND=libtorch`), else flex.
/// Minutes, so only with `FLOWDISTILL_PAPER_RUN=1` (docs: "Backends and speed").
#[test]
fn paper_profile_reduced_run_goes_end_to_end() {
    if std::env::var_os("FLOWDISTILL_PAPER_RUN").is_none() {
        eprintln!("skipped: set FLOWDISTILL_PAPER_RUN=1 to run the paper profile's reduced run (minutes)");
        return;
    }
    let backend = if harness::learn::Backend::Libtorch.built() { "libtorch" } else { "flex" };
    let sb = Sandbox::new();
    sb.write(
        "paper.yaml",
        "name: paper_reduced\nsuite: panda\nprofile: paper\ntask_sets: [[close_door, open_box]]\n\
         methods: [velocity]\nlambda: [0.5]\nseeds: [0]\nsettings:\n  demos: 10\n  validation_demos: 1\n\
         \x20 epochs: 0\n  steps: 20\n  batch_size: 8\n  warmup_steps: 5\n  eval_episodes: 2\n  eval_max_steps: 24\n",
    );
    let start = std::time::Instant::now();
    let o = sb.run(&["run", "paper.yaml", "--out", "a", "--backend", backend, "--jobs", "1", "--no-report"]);
    let secs = start.elapsed().as_secs_f64();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    eprintln!("paper profile, reduced, on {backend}: {secs:.0} s");
    let cells = std::fs::read_dir(sb.path("a/cells")).unwrap().flatten().collect::<Vec<_>>();
    assert_eq!(cells.len(), 5, "2 demo cells, 2 experts, 1 student");
    let mut methods = Vec::new();
    for c in &cells {
        let result: serde_json::Value =
            serde_json::from_slice(&std::fs::read(c.path().join("result.json")).expect("finished")).unwrap();
        let cell: serde_json::Value =
            serde_json::from_slice(&std::fs::read(c.path().join("cell.json")).unwrap()).unwrap();
        let s = &cell["full_settings"];
        methods.push(cell["method"].as_str().unwrap_or("?").to_string());
        assert_eq!(
            (s["cloud_points"].as_i64(), s["camera_resolution"].as_i64()),
            (Some(4096), Some(128)),
            "{cell}"
        );
        if cell["method"] != "demos" {
            assert_eq!((s["unet_width"].as_i64(), s["pointnet_out"].as_i64()), (Some(256), Some(1024)));
            assert_eq!(s["sample_steps"].as_i64(), Some(50), "the paper's 50 Euler steps");
            assert_eq!(result["backend"], backend);
            // Per task of the model, its success measured on the 2 episodes.
            let tasks: std::collections::BTreeSet<&str> = result["metrics"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|m| m["task"].is_string())
                .inspect(|m| assert_eq!(m["n"], 2, "{m}"))
                .filter_map(|m| m["task"].as_str())
                .collect();
            let want = if cell["method"] == "velocity" { 2 } else { 1 };
            assert_eq!(tasks.len(), want, "{result}");
        }
    }
    methods.sort();
    assert_eq!(methods, ["demos", "demos", "expert", "expert", "velocity"]);
}

/// A batch no machine can hold fails its cell before it trains, with the estimate and the
/// memory it was held to in `failed.json`, instead of aborting the process (exit 134) with
/// a lock and a half-written cell: in both suites, and the run goes on to its end.
#[test]
fn an_unfittable_batch_fails_its_cell_cleanly() {
    let sb = Sandbox::new();
    let panda = "{name: m, suite: panda, profile: smoke, task_sets: [[close_door]], methods: [expert], seeds: [0], settings: {batch_size: 1000000000}}\n";
    let toy =
        tiny_spec("t", "methods: [naive]\nseeds: [0]\n").replace("batch_size: 64", "batch_size: 1000000000");
    for (name, text) in [("panda", panda.to_string()), ("toy", toy)] {
        sb.write(&format!("{name}.yaml"), &text);
        let o = sb.run(&["run", &format!("{name}.yaml"), "--out", name, "--no-report"]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{name}: a failed cell, not an abort: {err}");
        assert!(!err.contains("panicked") && !err.contains("backtrace"), "{name}: {err}");
        let failed: Vec<_> =
            files_under(&sb.path(name)).into_iter().filter(|p| p.ends_with("failed.json")).collect();
        assert_eq!(failed.len(), 1, "{name}: {failed:?}");
        let why = std::fs::read_to_string(&failed[0]).unwrap();
        assert!(
            why.contains("training at batch 1000000000 is estimated to need") && why.contains("GiB"),
            "{name}: {why}"
        );
        assert!(!files_under(&sb.path(name)).iter().any(|p| p.ends_with(".lock")), "{name}: a lock is left");
        assert!(sb.run(&["verify", name]).status.code() != Some(2), "{name}: the archive reads back");
    }
}
