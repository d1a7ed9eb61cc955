//! Archives that can be trusted and carried: every byte checked before use (tampering is
//! refused by `verify`, `report` and `compare`, and a run recomputes what it would have
//! consumed), non-finite metrics, locks, archives of other specs and suites, where reports
//! go, light archives (`prune`) and the committed light archives under `results/`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use crate::support::*;

/// The id of the first cell of `archive` whose `cell.json` says `method` (and, when given,
/// names `task` among its tasks).
fn cell_of(archive: &Path, method: &str, task: Option<&str>) -> String {
    let mut ids: Vec<String> = std::fs::read_dir(archive.join("cells"))
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("cell.json").is_file())
        .filter(|e| {
            let v: serde_json::Value =
                serde_json::from_slice(&std::fs::read(e.path().join("cell.json")).unwrap()).unwrap();
            v["method"] == method
                && task.is_none_or(|t| v["tasks"].as_array().unwrap().iter().any(|x| x["name"] == t))
        })
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    ids.sort();
    ids.into_iter().next().unwrap_or_else(|| panic!("no {method} cell in {}", archive.display()))
}

fn result_json(archive: &Path, id: &str) -> PathBuf {
    archive.join("cells").join(id).join("result.json")
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn flip_byte(path: &Path) {
    let mut b = std::fs::read(path).unwrap();
    let i = b.len() / 2;
    b[i] ^= 0x5a;
    std::fs::write(path, b).unwrap();
}

/// `verify`, `report` and `compare` (against `other`) all refuse `archive` with exit 1,
/// naming `file` (a part of the path).
fn refused_by_all(sb: &Sandbox, archive: &str, other: &str, file: &str) {
    let v = sb.run(&["verify", archive]);
    assert_eq!(v.status.code(), Some(1), "verify: {}{}", stdout(&v), stderr(&v));
    assert!(stdout(&v).contains(file), "verify names {file}: {}", stdout(&v));
    let r = sb.run(&["report", archive, "--out", "refused-report"]);
    assert_eq!(r.status.code(), Some(1), "report: {}", stderr(&r));
    assert!(stderr(&r).contains(file), "report names {file}: {}", stderr(&r));
    assert!(!sb.path("refused-report").exists(), "report wrote nothing");
    for (a, b) in [(archive, other), (other, archive)] {
        let c = sb.run(&["compare", a, b]);
        assert_eq!(c.status.code(), Some(1), "compare {a} {b}: {}", stderr(&c));
        assert!(stderr(&c).contains(file), "compare names {file}: {}", stderr(&c));
    }
}

fn ok(o: &Output) -> String {
    assert!(o.status.success(), "{}{}", stdout(o), stderr(o));
    stderr(o)
}

fn metric_values(dir: &Path) -> BTreeMap<(String, String, String, String), f64> {
    let m: polars::prelude::DataFrame =
        harness::core::archive::Archive::new(dir).read_table("metrics").unwrap();
    use harness::core::report::frame::{floats, strs};
    let (cell, task, name) =
        (strs(&m, "cell").unwrap(), strs(&m, "task").unwrap(), strs(&m, "metric").unwrap());
    let v = floats(&m, "value").unwrap();
    (0..m.height())
        .filter(|&i| !name[i].as_deref().unwrap_or("").ends_with("_seconds"))
        .map(|i| {
            let key = (
                cell[i].clone().unwrap(),
                task[i].clone().unwrap_or_default(),
                name[i].clone().unwrap(),
                String::new(),
            );
            (key, v[i].unwrap())
        })
        .collect()
}

const TOY: &str = "methods: [naive, velocity]\nlambda: [1]\nseeds: [0]\n";

#[test]
fn tampering_with_a_full_archive_is_refused_and_a_run_recomputes_what_it_would_consume() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", &tiny_spec("tamper", TOY));
    ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
    ok(&sb.run(&["run", "spec.yaml", "--out", "b", "--no-report", "--no-reuse"]));
    let (a, b) = (sb.path("a"), sb.path("b"));
    let want = metric_values(&b);
    assert_eq!(metric_values(&a), want);

    // An edited number in a result (still valid JSON).
    let student = cell_of(&a, "velocity", None);
    let path = result_json(&a, &student);
    let mut r = read_json(&path);
    let v = r["metrics"][0]["value"].as_f64().unwrap();
    r["metrics"][0]["value"] = serde_json::json!(v + 3.0);
    std::fs::write(&path, serde_json::to_vec_pretty(&r).unwrap()).unwrap();
    refused_by_all(&sb, "a", "b", &format!("{student}/result.json"));
    let err = ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
    assert!(err.contains(&format!("[{student}]")) && err.contains("not finished"), "{err}");
    ok(&sb.run(&["verify", "a"]));
    assert_eq!(metric_values(&a), want, "the edited value is gone");

    // A flipped byte in a shared model file: the expert is recomputed (and then gives the
    // same bits, so its students stay finished).
    let expert = cell_of(&a, "expert", None);
    let r = read_json(&result_json(&a, &expert));
    let weights =
        r["models"].as_object().unwrap().keys().find(|k| k.ends_with(".safetensors")).unwrap().clone();
    let original = std::fs::read(a.join(&weights)).unwrap();
    flip_byte(&a.join(&weights));
    refused_by_all(&sb, "a", "b", &weights);
    let err = ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
    assert!(err.contains(&format!("[{expert}]")) && err.contains("not used"), "{err}");
    assert!(err.contains("(1 run, 0 evaluated with reused weights"), "only the expert trains again: {err}");
    assert_eq!(std::fs::read(a.join(&weights)).unwrap(), original);
    ok(&sb.run(&["verify", "a"]));

    // A deleted result: the cell is evaluated again with its stored weights.
    let naive = cell_of(&a, "naive", None);
    std::fs::remove_file(result_json(&a, &naive)).unwrap();
    refused_by_all(&sb, "a", "b", &format!("{naive}/result.json"));
    let err = ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
    assert!(err.contains("(0 run, 1 evaluated with reused weights"), "{err}");
    ok(&sb.run(&["verify", "a"]));
    assert_eq!(metric_values(&a), want);
}

/// `--out` holding another spec's or suite's archive, `compare` across suites, where reports
/// go, and a report folder of another archive.
#[test]
fn archives_and_reports_of_other_specs_and_suites_are_refused_unless_forced() {
    let sb = Sandbox::new();
    sb.write("toy.yaml", &tiny_spec("one", "methods: [naive]\nseeds: [0]\n"));
    sb.write("other.yaml", &tiny_spec("two", "methods: [naive]\nseeds: [0]\n"));
    sb.write(
        "panda.yaml",
        "{name: one, suite: panda, profile: smoke, task_sets: [[close_door]], settings: {demos: 1, validation_demos: 0, cloud_points: 64, camera_resolution: 24}}\n",
    );
    ok(&sb.run(&["run", "toy.yaml", "--out", "t"]));
    for spec in ["other.yaml", "panda.yaml"] {
        let o = sb.run(&["run", spec, "--out", "t"]);
        assert_eq!(o.status.code(), Some(2), "{spec}: {}", stderr(&o));
        assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
    }
    // A Panda archive beside it, then compare across suites: refused.
    ok(&sb.run(&["run", "panda.yaml", "--out", "p", "--no-report"]));
    let c = sb.run(&["compare", "t", "p"]);
    assert_eq!(c.status.code(), Some(2), "{}", stderr(&c));
    assert!(stderr(&c).contains("suite"), "{}", stderr(&c));
    // Forced, the Panda spec replaces the toy's tables.
    ok(&sb.run(&["run", "panda.yaml", "--out", "t", "--force", "--no-report"]));
    assert!(!sb.path("t/toy_field.parquet").exists(), "the toy's tables are gone");
    ok(&sb.run(&["verify", "t"]));

    // Reports: beside the results/ folder that holds the archive, or beside the archive.
    std::fs::create_dir_all(sb.path("checkout/results")).unwrap();
    std::fs::create_dir_all(sb.path("scratch")).unwrap();
    let run_in = |dir: &str, args: &[&str]| {
        sb.command(args).current_dir(sb.path(dir)).output().expect("the binary runs")
    };
    ok(&run_in("checkout", &["run", "../toy.yaml", "--out", "results/one"]));
    assert!(sb.path("checkout/reports/one/metrics.md").is_file());
    ok(&run_in("checkout", &["run", "../toy.yaml", "--out", "../scratch/one"]));
    assert!(sb.path("scratch/reports/one/metrics.md").is_file(), "the scratch archive's report is beside it");
    let src = read_json(&sb.path("checkout/reports/one/archive.json"));
    assert_eq!(src["archive"], "one");
    assert_eq!(src["manifest_blake3"].as_str().unwrap().len(), 64);
    // Another archive's report is not written over without --force.
    let o = run_in("checkout", &["report", "../t", "--out", "reports/one"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let o = run_in("checkout", &["run", "../other.yaml", "--out", "results/x", "--report", "reports/one"]);
    assert_eq!(o.status.code(), Some(2), "refused before anything runs: {}", stderr(&o));
    assert!(!sb.path("checkout/results/x").exists());
    ok(&run_in("checkout", &["report", "../t", "--out", "reports/one", "--force"]));
    assert_eq!(read_json(&sb.path("checkout/reports/one/archive.json"))["suite"], "panda");
}

/// An interrupted archive is an archive; a lock of a live process that is not a run does not
/// block one.
#[test]
fn interrupted_archives_verify_and_stale_locks_of_live_processes_do_not_block() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", &tiny_spec("lock", TOY));
    // A live process that is not flowdistill holds the lock, in both formats.
    let mut sleeper = std::process::Command::new("sleep").arg("30").spawn().unwrap();
    std::fs::create_dir_all(sb.path("a")).unwrap();
    for lock in [format!("{}\n", sleeper.id()), format!("{} {} 1\n", host(), sleeper.id())] {
        std::fs::write(sb.path("a/.lock"), lock).unwrap();
        ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
        assert!(!sb.path("a/.lock").exists());
    }
    // A lock of a process on another host is respected.
    std::fs::write(sb.path("a/.lock"), "elsewhere 1 1\n").unwrap();
    let o = sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("elsewhere"), "{}", stderr(&o));
    std::fs::remove_file(sb.path("a/.lock")).unwrap();
    sleeper.kill().unwrap();
    let _ = sleeper.wait();
    // No manifest (a run killed before it wrote one): verify and status say what is finished.
    std::fs::remove_file(sb.path("a/manifest.json")).unwrap();
    let v = sb.run(&["verify", "a"]);
    assert_eq!(v.status.code(), Some(0), "{}", stderr(&v));
    assert!(stdout(&v).contains("4 finished cells"), "{}", stdout(&v));
    let s = sb.run(&["status", "a", "--json"]);
    assert_eq!(s.status.code(), Some(0), "{}", stderr(&s));
    let j: serde_json::Value = serde_json::from_str(&stdout(&s)).unwrap();
    assert_eq!(j["counts"]["finished"], 4, "{j}");
    // Without a manifest, the cells' own records are still checked.
    let naive = cell_of(&sb.path("a"), "naive", None);
    std::fs::remove_file(result_json(&sb.path("a"), &naive)).unwrap();
    flip_byte(&sb.path(&format!("a/cells/{}/model.safetensors", cell_of(&sb.path("a"), "expert", None))));
    let v = sb.run(&["verify", "a"]);
    assert_eq!(v.status.code(), Some(1), "{}", stdout(&v));
    assert!(stdout(&v).contains("model.safetensors"), "{}", stdout(&v));
}

fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap().trim().to_string()
}

/// Files under `dir` with their bytes, by path relative to it.
/// A Panda smoke archive of every method on two tasks: a flipped byte in a demo file, then
/// pruned to a light archive (at least 90% of its bytes go, `verify`, `report` and `compare`
/// work on it and agree with the full archive), then tampering with the light archive.
#[test]
fn demo_files_are_checked_and_a_pruned_archive_reports_what_the_full_one_did() {
    let sb = Sandbox::new();
    sb.write("x.yaml", crate::panda::EVERY_METHOD);
    ok(&sb.run(&["run", "x.yaml", "--out", "a", "--no-report"]));
    ok(&sb.run(&["run", "x.yaml", "--out", "b", "--no-report", "--no-reuse"]));
    let a = sb.path("a");
    let want = metric_values(&a);

    // A flipped byte in a demo file: refused; the run collects those demos again, before
    // anything reads them, and their experts and students stay finished (same bits).
    let demos = cell_of(&a, "demos", Some("close_door"));
    let steps = format!("{demos}/steps.parquet");
    flip_byte(&a.join("cells").join(&steps));
    refused_by_all(&sb, "a", "b", &steps);
    let err = ok(&sb.run(&["run", "x.yaml", "--out", "a", "--no-report", "--no-reuse"]));
    assert!(err.contains(&format!("[{demos}]")) && err.contains("not finished"), "{err}");
    assert!(err.contains("(1 run, 0 evaluated with reused weights"), "only the demos run: {err}");
    // With the sibling archive to borrow from, the intact copy of those demos is taken
    // instead (checked against its own archive's records).
    flip_byte(&a.join("cells").join(&steps));
    let err = ok(&sb.run(&["run", "x.yaml", "--out", "a", "--no-report"]));
    assert!(err.contains("1 finished cells copied from b") && err.contains("(0 run,"), "{err}");
    ok(&sb.run(&["verify", "a"]));
    assert_eq!(metric_values(&a), want);

    // Prune.
    ok(&sb.run(&["report", "a", "--out", "full-report"]));
    copy_tree(&a, &sb.path("full"));
    let before: u64 = tree(&a).values().map(|b| b.len() as u64).sum();
    let p = sb.run(&["prune", "a"]);
    assert!(p.status.success(), "{}", stderr(&p));
    let after: u64 = tree(&a).values().map(|b| b.len() as u64).sum();
    assert!(after * 10 <= before, "pruning left {after} of {before} bytes");
    assert!(!a.join("cells").join(&steps).exists());
    let v = sb.run(&["verify", "a"]);
    assert!(v.status.success() && stdout(&v).contains("light"), "{}", stdout(&v));
    // `plan` shows a cell as `copy` only from an archive a run would copy it from: not the
    // light one, whose files are pruned, but the whole sibling after it in name order.
    let plan = ok_stdout(&sb.run(&["plan", "x.yaml", "--out", "c"]));
    assert!(plan.contains("copy b") && !plan.contains("copy a"), "{plan}");
    ok(&sb.run(&["report", "a", "--out", "light-report"]));
    assert_eq!(tree(&sb.path("light-report")), tree(&sb.path("full-report")), "the same report, to the byte");
    let c = sb.run(&["compare", "a", "full", "--json"]);
    let j: serde_json::Value = serde_json::from_str(&ok_stdout(&c)).unwrap();
    assert_eq!((j["only_a"].as_u64(), j["only_b"].as_u64()), (Some(0), Some(0)), "{j}");
    for m in j["success"].as_array().unwrap() {
        assert_eq!(m["average_diff"], 0.0, "{m}");
    }
    for m in j["metrics"].as_array().unwrap() {
        assert_eq!(m["diff"], 0.0, "{m}");
    }
    let s = sb.run(&["status", "a", "--json"]);
    let j: serde_json::Value = serde_json::from_str(&ok_stdout(&s)).unwrap();
    assert_eq!(j["counts"]["finished"], 8, "{j}");

    // Tampering with the light archive.
    let student = cell_of(&a, "velocity", None);
    let path = result_json(&a, &student);
    let kept = std::fs::read(&path).unwrap();
    let mut r = read_json(&path);
    r["eval_seconds"] = serde_json::json!(r["eval_seconds"].as_f64().unwrap() + 1.0);
    std::fs::write(&path, serde_json::to_vec_pretty(&r).unwrap()).unwrap();
    refused_by_all(&sb, "a", "full", &format!("{student}/result.json"));
    std::fs::remove_file(&path).unwrap();
    refused_by_all(&sb, "a", "full", &format!("{student}/result.json"));
    std::fs::write(&path, kept).unwrap();
    ok(&sb.run(&["verify", "a"]));
    let back = a.join("cells").join(&steps);
    std::fs::write(&back, b"other bytes").unwrap();
    refused_by_all(&sb, "a", "full", &steps);
    std::fs::remove_file(&back).unwrap();
    ok(&sb.run(&["verify", "a"]));

    // One student more on the light archive: the demos and experts it needs are rebuilt
    // first (`plan` says so), identical on this machine, and only the student trains.
    sb.write("y.yaml", &crate::panda::EVERY_METHOD.replace("lambda: [0.5]", "lambda: [0.5, 1]"));
    let plan = ok_stdout(&sb.run(&["plan", "y.yaml", "--out", "a"]));
    assert!(plan.contains("1 to run, 4 to rebuild"), "{plan}");
    let rebuilt: Vec<&str> = plan.lines().filter(|l| l.contains("  rebuild  ")).collect();
    assert_eq!(rebuilt.len(), 4, "{plan}");
    assert_eq!(rebuilt.iter().filter(|l| l.contains(" demos")).count(), 2, "{plan}");
    let err = ok(&sb.run(&["run", "y.yaml", "--out", "a", "--no-report", "--no-reuse"]));
    assert_eq!(err.matches("rebuilt identical").count(), 4, "{err}");
    assert!(err.contains("(1 run, 0 evaluated with reused weights"), "only the new student trains: {err}");
    ok(&sb.run(&["verify", "a"]));
    // The rebuilt artifacts are checked like the rest.
    let experts = std::fs::read_dir(a.join("rebuilt")).unwrap().count();
    assert_eq!(experts, 4);
    let (before, after) = (metric_values(&sb.path("full")), metric_values(&a));
    assert!(before.iter().all(|(k, v)| after.get(k) == Some(v)), "the recorded rows stay as they were");
    assert!(after.len() > before.len(), "and the new student's are added");

    // A light archive of a run in flight (`--keep-checkpoints`) keeps the weights its
    // unfinished cells read: the new student's two experts; only their demos are rebuilt.
    // (In a folder of its own: beside `a`, where that student finished, it would be copied.)
    copy_tree(&sb.path("full"), &sb.path("alone/k"));
    let k = sb.path("alone/k");
    let k = k.to_str().unwrap();
    ok(&sb.run(&["run", "y.yaml", "--out", k, "--tables-only", "--no-report"]));
    let p = ok_stdout(&sb.run(&["prune", k, "--keep-checkpoints"]));
    assert!(p.contains("kept the weights of 2 finished cells"), "{p}");
    for t in ["close_door", "open_box"] {
        let e = cell_of(Path::new(k), "expert", Some(t));
        assert!(Path::new(k).join("cells").join(&e).join("model.safetensors").is_file(), "{e}");
    }
    ok(&sb.run(&["verify", k]));
    let plan = ok_stdout(&sb.run(&["plan", "y.yaml", "--out", k]));
    assert!(plan.contains("1 to run, 2 to rebuild"), "{plan}");
    let err = ok(&sb.run(&["run", "y.yaml", "--out", k, "--no-report"]));
    assert_eq!(err.matches("rebuilt identical").count(), 2, "{err}");
    ok(&sb.run(&["verify", k]));
    assert_eq!(metric_values(Path::new(k)), after, "the student the kept experts taught, to the bit");
    // A kept teacher is copied whole into an archive beside it (its shared weights from its
    // own); the demos, pruned there, come as light copies: nothing that runs reads them.
    sb.write(
        "e.yaml",
        &crate::panda::EVERY_METHOD.replace(
            "methods: [expert, naive, amalgamation, target, velocity], lambda: [0.5]",
            "methods: [expert]",
        ),
    );
    let e = sb.path("alone/e");
    let err = ok(&sb.run(&["run", "e.yaml", "--out", e.to_str().unwrap(), "--no-report"]));
    assert!(
        err.contains("4 finished cells copied from")
            && err.contains("2 of them light")
            && err.contains("(0 run,"),
        "{err}"
    );
    ok(&sb.run(&["verify", e.to_str().unwrap()]));

    // A run beside a light archive only (a committed run on a fresh machine): its finished
    // cells are copied light, the artifacts a cell that runs reads are computed again, and
    // only the new student trains, to the same bits as beside the full archive.
    copy_tree(&sb.path("full"), &sb.path("solo/a"));
    ok(&sb.run(&["prune", "solo/a"]));
    let plan = ok_stdout(&sb.run(&["plan", "y.yaml", "--out", "solo/n"]));
    assert!(
        plan.contains(
            "0 done, 8 to copy (8 light: their source pruned their artifacts), 1 to run, 4 to rebuild"
        ),
        "{plan}"
    );
    let rebuilt: Vec<&str> = plan.lines().filter(|l| l.contains("copy light solo/a, rebuild")).collect();
    assert_eq!(rebuilt.len(), 4, "the new student's demos and experts: {plan}");
    let err = ok(&sb.run(&["run", "y.yaml", "--out", "solo/n", "--no-report"]));
    assert!(err.contains("8 finished cells copied from solo/a"), "{err}");
    assert_eq!(err.matches("rebuilt identical").count(), 4, "{err}");
    assert!(err.contains("(1 run, 0 evaluated with reused weights"), "only the new student trains: {err}");
    let v = sb.run(&["verify", "solo/n"]);
    assert!(v.status.success() && stdout(&v).contains("light"), "{}", stdout(&v));
    assert_eq!(metric_values(&sb.path("solo/n")), after, "every row as beside the full archive");
    // Pruned in its turn, it still verifies.
    ok(&sb.run(&["prune", "solo/n"]));
    ok(&sb.run(&["verify", "solo/n"]));
}

fn ok_stdout(o: &Output) -> String {
    assert!(o.status.success(), "{}{}", stdout(o), stderr(o));
    stdout(o)
}

/// Whether `results/NAME` is not the committed archive: untracked (a run's scratch archive
/// beside the committed ones) or modified in the working tree (a run in flight writing to
/// it), by git; `false` where git cannot say (no checkout), so that every archive is checked.
fn not_as_committed(root: &Path, name: &str) -> bool {
    let git = |args: &[&str]| std::process::Command::new("git").arg("-C").arg(root).args(args).output().ok();
    let manifest = format!("results/{name}/manifest.json");
    let (Some(tracked), Some(status)) = (
        git(&["ls-files", "--", &manifest]),
        git(&["status", "--porcelain", "--", &format!("results/{name}"), &format!("reports/{name}")]),
    ) else {
        return false;
    };
    if !tracked.status.success() || !status.status.success() {
        return false;
    }
    tracked.stdout.is_empty() || !status.stdout.is_empty()
}

/// Every light archive committed under `results/` regenerates its `reports/NAME/` byte for
/// byte: what makes each committed run checkable from a fresh clone. An archive that is not
/// as committed (a live run's) is left out, and said so.
#[test]
fn every_committed_light_archive_regenerates_its_report() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut checked = 0;
    for e in std::fs::read_dir(root.join("results")).unwrap().flatten() {
        if !e.path().join("manifest.json").is_file() {
            continue;
        }
        let name = e.file_name().to_string_lossy().into_owned();
        if not_as_committed(&root, &name) {
            eprintln!("results/{name}: untracked or modified in the working tree, not checked");
            continue;
        }
        let sb = Sandbox::new();
        let out = sb.path("report");
        let o = sb.run(&["report", e.path().to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let committed = root.join("reports").join(&name);
        let made = tree(&out);
        let ignored = |p: &Path| name == "toy" && p.extension().is_some_and(|x| x == "svg");
        for (rel, bytes) in &made {
            if ignored(rel) {
                continue;
            }
            let c = std::fs::read(committed.join(rel))
                .unwrap_or_else(|_| panic!("reports/{name}/{} is not committed", rel.display()));
            assert!(c == *bytes, "reports/{name}/{} differs from what results/{name} gives", rel.display());
        }
        for rel in tree(&committed).keys() {
            assert!(
                made.contains_key(rel),
                "reports/{name}/{} is not made from results/{name}",
                rel.display()
            );
        }
        let v = sb.run(&["verify", e.path().to_str().unwrap()]);
        assert!(v.status.success(), "{name}: {}", stdout(&v));
        checked += 1;
    }
    assert!(checked >= 1, "results/ holds no light archive");
}

/// `result.json` with what differs between two runs of one cell taken out: timings, the log
/// and the models' records (they hold timings) and a resumed training's segments.
fn without_timings(path: &Path) -> serde_json::Value {
    let mut r = read_json(path);
    let o = r.as_object_mut().unwrap();
    for k in ["train_seconds", "eval_seconds", "training_segments"] {
        o.remove(k);
    }
    o["files"].as_object_mut().unwrap().remove("log.txt");
    // The models' records hold their training time.
    o["models"].as_object_mut().unwrap().retain(|k, _| !k.ends_with(".json"));
    for m in o["metrics"].as_array_mut().unwrap() {
        if m["metric"].as_str().is_some_and(|n| n.ends_with("_seconds")) {
            m["value"] = serde_json::Value::Null;
        }
    }
    r
}

/// A training killed with SIGKILL after a checkpoint resumes from it and ends with the
/// weights and result an uninterrupted run gives.
#[test]
fn a_training_killed_after_a_checkpoint_resumes_to_the_same_bits() {
    let spec = tiny_spec("resume", "  checkpoint_every: 300\nmethods: [naive]\nseeds: [0]\n")
        .replace("steps: 40", "steps: 6000");
    let clean = Sandbox::new();
    clean.write("spec.yaml", &spec);
    ok(&clean.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
    let id = cell_of(&clean.path("a"), "naive", None);
    assert!(
        !clean.path(&format!("a/cells/{id}/train-checkpoint.bin")).exists(),
        "a finished cell keeps none"
    );

    let sb = Sandbox::new();
    sb.write("spec.yaml", &spec);
    let mut child = sb
        .command(&["run", "spec.yaml", "--out", "a", "--no-report"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let ckpt = sb.path(&format!("a/cells/{id}/train-checkpoint.bin"));
    let t0 = std::time::Instant::now();
    while !ckpt.exists() && t0.elapsed() < std::time::Duration::from_secs(120) {
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(ckpt.exists(), "no checkpoint was written");
    assert!(!result_json(&sb.path("a"), &id).exists(), "the training finished before it was killed");
    let err = ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
    assert!(err.contains("resuming its training at step"), "{err}");
    assert_eq!(
        std::fs::read(sb.path(&format!("a/cells/{id}/model.safetensors"))).unwrap(),
        std::fs::read(clean.path(&format!("a/cells/{id}/model.safetensors"))).unwrap(),
        "the resumed training's weights are the uninterrupted one's"
    );
    let (got, want) = (result_json(&sb.path("a"), &id), result_json(&clean.path("a"), &id));
    assert_eq!(without_timings(&got), without_timings(&want));
    let segments = read_json(&got)["training_segments"].as_array().unwrap().clone();
    assert_eq!(segments.len(), 2, "{segments:?}");
    assert_eq!(segments[0]["from_step"], 0);
    assert!(segments[1]["from_step"].as_u64().unwrap() % 300 == 0);
    assert!(segments.iter().all(|s| s["revision"].is_string() && s["backend"] == "flex"));
    ok(&sb.run(&["verify", "a"]));
}

mod fake {
    //! The same rules on the fake suite's three-level DAG, through the library.
    use std::path::Path;

    use harness::core::archive::Archive;
    use harness::core::engine::{self, RunOptions, RunSummary};
    use harness::core::specfile;
    use harness::learn::Compute;

    use crate::fake_suite::registry;

    fn run(text: &str, out: &Path) -> RunSummary {
        let s = specfile::parse(text, Path::new("f.yaml"), &registry()).expect("a valid fake spec");
        let p = registry().plan(&s);
        let opts =
            RunOptions { out: out.to_path_buf(), jobs: 1, compute: Compute::default(), reuse: Vec::new() };
        engine::run(&s, &p, &registry(), &opts).expect("the run writes its archive")
    }

    const SPEC: &str = "name: f\nsuite: fake\ntasks: [alpha, beta, nan]\ntask_sets: [[alpha, beta], [alpha, nan]]\nmethods: [expert, naive, velocity]\nlambda: [0.5]\nseeds: [0]\n";

    #[test]
    fn a_non_finite_metric_fails_its_cell_cleanly_and_the_next_run_goes_on() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("a");
        let first = run(SPEC, &out);
        assert_eq!(first.failed.len(), 1, "{:?}", first.failed);
        assert!(first.failed[0].0.starts_with("expert[nan]"), "{:?}", first.failed);
        assert!(first.failed[0].2.contains("not finite"), "{:?}", first.failed);
        assert_eq!(first.skipped.len(), 1, "velocity on [alpha, nan] needs it: {:?}", first.skipped);
        let a = Archive::new(&out);
        assert!(a.verify().unwrap().is_empty());
        // The next run tries the failed cell again and goes on with the rest finished.
        let second = run(SPEC, &out);
        assert_eq!((second.failed.len(), second.ran, second.cached), (1, 0, first.ran));
        // A null metric that an earlier version wrote: the cell is run again, not stuck.
        let id = a.cell_ids_done().into_iter().find(|id| {
            let r = a.cell(id).read_result().unwrap();
            r.metrics.iter().any(|m| m.metric == "experts_read")
        });
        let id = id.expect("a student");
        let path = a.cell(&id).result_path();
        let text = std::fs::read_to_string(&path).unwrap();
        let i = text.find("\"value\": ").unwrap() + "\"value\": ".len();
        let j = i + text[i..].find(',').unwrap();
        std::fs::write(&path, format!("{}null{}", &text[..i], &text[j..])).unwrap();
        std::fs::remove_file(out.join("manifest.json")).unwrap();
        let third = run(SPEC, &out);
        assert_eq!((third.ran + third.reused, third.failed.len()), (1, 1), "{third:?}");
        assert!(a.verify().unwrap().is_empty());
    }

    #[test]
    fn a_cell_computed_from_since_replaced_inputs_is_not_finished() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("a");
        let spec = "name: f\nsuite: fake\ntasks: [alpha, beta]\ntask_sets: [[alpha, beta]]\nmethods: [expert, naive, velocity]\nlambda: [0.5]\nseeds: [0]\n";
        let first = run(spec, &out);
        assert!(first.failed.is_empty(), "{first:?}");
        let a = Archive::new(&out);
        // The demos of alpha replaced, with a record that matches them (as if computed again
        // elsewhere, to other bits), and no manifest to tell.
        let demos = super::cell_of(&out, "demos", Some("alpha"));
        let d = a.cell(&demos);
        std::fs::write(d.path("demos.bin"), b"other demo bytes").unwrap();
        let mut r = d.read_result().unwrap();
        r.files.insert("demos.bin".into(), harness::core::archive::file_hash(&d.path("demos.bin")).unwrap());
        let mut bytes = serde_json::to_vec_pretty(&r).unwrap();
        bytes.push(b'\n');
        std::fs::write(d.result_path(), bytes).unwrap();
        std::fs::remove_file(out.join("manifest.json")).unwrap();
        // alpha's expert and both students read alpha's demos: they run again; beta's expert
        // does not.
        let second = run(spec, &out);
        assert_eq!((second.ran, second.cached), (3, first.ran - 3), "{second:?}");
        assert!(a.verify().unwrap().is_empty());
    }
}

/// A light archive whose tables are written again (`run --tables-only`, as the end of a
/// sitting does) and that is pruned again still verifies: its `pruned_from` is the manifest
/// without its pruning record.
#[test]
fn a_light_archive_retabled_and_pruned_again_verifies() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", &tiny_spec("light", "methods: [naive]\nseeds: [0]\n"));
    ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--no-report"]));
    ok(&sb.run(&["prune", "a"]));
    ok(&sb.run(&["verify", "a"]));
    ok(&sb.run(&["run", "spec.yaml", "--out", "a", "--tables-only", "--no-report"]));
    ok(&sb.run(&["verify", "a"]));
    ok(&sb.run(&["prune", "a"]));
    ok(&sb.run(&["verify", "a"]));
}
