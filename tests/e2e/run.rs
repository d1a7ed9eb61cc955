//! Running sweeps: archive contents, reruns, resume after SIGKILL, failures, reports.

use std::time::{Duration, Instant};

use crate::support::*;

const ALL: &str =
    "methods: [expert, naive, amalgamation, target, velocity]\nlambda: [0, 0.5, 1]\nseeds: [0]\n";

fn trained_count(err: &str) -> usize {
    // "...: 7 cells (7 run, 0 evaluated with reused weights, 0 already finished, ...) in 0.8 s"
    let i = err.find(" run,").expect("a summary line");
    err[..i].rsplit('(').next().unwrap().trim().parse().unwrap()
}

/// Reads a parquet table of an archive.
fn table(dir: &std::path::Path, name: &str) -> polars::prelude::DataFrame {
    harness::core::archive::Archive::new(dir).read_table(name).unwrap()
}

fn col_strs(df: &polars::prelude::DataFrame, name: &str) -> Vec<Option<String>> {
    harness::core::report::frame::strs(df, name).unwrap()
}

fn col_floats(df: &polars::prelude::DataFrame, name: &str) -> Vec<Option<f64>> {
    harness::core::report::frame::floats(df, name).unwrap()
}

/// `(label, metric, task) -> value` of an archive's seed-0 metrics.
fn metric_values(dir: &std::path::Path) -> std::collections::BTreeMap<(String, String, String), f64> {
    let df = table(dir, "metrics");
    let (l, m, t, v) =
        (col_strs(&df, "label"), col_strs(&df, "metric"), col_strs(&df, "task"), col_floats(&df, "value"));
    (0..df.height())
        .map(|i| {
            ((l[i].clone().unwrap(), m[i].clone().unwrap(), t[i].clone().unwrap_or_default()), v[i].unwrap())
        })
        .collect()
}

#[test]
fn a_run_writes_a_complete_archive_and_report_and_reruns_for_free() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", &tiny_spec("e2e", ALL));
    let o = sb.run(&["run", "spec.yaml", "--out", "arch", "--jobs", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(trained_count(&stderr(&o)), 7, "{}", stderr(&o));
    for t in [
        "manifest.json",
        "cells.parquet",
        "metrics.parquet",
        "toy_field.parquet",
        "toy_samples.parquet",
        "toy_density.parquet",
    ] {
        assert!(sb.path("arch").join(t).is_file(), "missing {t}");
    }
    // The report goes to reports/<archive name>/.
    for f in ["metrics.md", "metrics.tex", "metrics.csv", "toy_figure.png", "toy_figure.svg"] {
        assert!(sb.path("reports/arch").join(f).is_file(), "missing report file {f}");
    }
    let md = std::fs::read_to_string(sb.path("reports/arch/metrics.md")).unwrap();
    for name in [
        "Expert (a)",
        "Expert (b)",
        "Naive multi-task",
        "Amalgamation",
        "Target distillation",
        "Velocity λ=0.5",
        "Velocity λ=1",
    ] {
        assert!(md.contains(name), "{name} missing from\n{md}");
    }
    // The report's numbers are the archive's: the naive model's pooled W1 in the table is
    // the value in metrics.parquet (one seed, so no interval), to three decimals.
    let values = metric_values(&sb.path("arch"));
    let w1 = values[&("naive".to_string(), "w1_pooled".to_string(), String::new())];
    let naive_row = md.lines().find(|l| l.starts_with("| Naive multi-task | 1 |")).expect("a naive row");
    assert!(naive_row.contains(&format!("| {w1:.3} |")), "{naive_row} lacks {w1:.3}");
    let csv = std::fs::read_to_string(sb.path("reports/arch/metrics.csv")).unwrap();
    let line =
        csv.lines().find(|l| l.contains(",naive,naive,,w1_pooled,,")).expect("a csv line for naive w1");
    // (One seed: no interval, and no interval method.)
    assert!(line.ends_with(&format!(",1,{w1},,,")), "{line}");
    // Every metric of every model is there once, with its sample count.
    assert_eq!(values.len(), table(&sb.path("arch"), "metrics").height());
    let n = harness::core::report::frame::uints(&table(&sb.path("arch"), "metrics"), "n").unwrap();
    assert!(n.iter().all(|&x| x == Some(300)), "n_eval is each metric's n");
    let tex = std::fs::read_to_string(sb.path("reports/arch/metrics.tex")).unwrap();
    assert!(tex.contains("\\toprule") && tex.contains("\\bottomrule"));
    let png = std::fs::read(sb.path("reports/arch/toy_figure.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let width = u32::from_be_bytes(png[16..20].try_into().unwrap());
    assert!(width >= 1600, "figure is {width} px wide");

    let v = sb.run(&["verify", "arch"]);
    assert!(v.status.success(), "{}", stdout(&v));

    // A rerun trains nothing and leaves the results as they were.
    let before = std::fs::read(sb.path("arch/metrics.parquet")).unwrap();
    let o = sb.run(&["run", "spec.yaml", "--out", "arch", "--no-report"]);
    assert!(o.status.success());
    assert_eq!(trained_count(&stderr(&o)), 0, "{}", stderr(&o));
    assert!(stderr(&o).contains("7 of 7 cells already finished"));
    assert_eq!(before, std::fs::read(sb.path("arch/metrics.parquet")).unwrap());

    // Tampering is caught by verify, and report and compare refuse the archive (exit 1,
    // naming the file); a single flipped byte is enough.
    let path = sb.path("arch/metrics.parquet");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    let v = sb.run(&["verify", "arch"]);
    assert_eq!(v.status.code(), Some(1));
    assert!(
        stdout(&v).contains("metrics.parquet: blake3") && stdout(&v).contains("does not match"),
        "{}",
        stdout(&v)
    );
    for cmd in [vec!["report", "arch", "--out", "r2"], vec!["compare", "arch", "arch"]] {
        let o = sb.run(&cmd);
        assert_eq!(o.status.code(), Some(1), "{cmd:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("metrics.parquet") && stderr(&o).contains("checksums"),
            "{cmd:?}: {}",
            stderr(&o)
        );
    }
    assert!(!sb.path("r2").exists(), "a report of a damaged archive was written");
    // A changed checkpoint is caught too (every file of a cell is checksummed).
    bytes[mid] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    assert!(sb.run(&["verify", "arch"]).status.success());
    let ckpt =
        files_under(&sb.path("arch/cells")).into_iter().find(|p| p.ends_with("model.safetensors")).unwrap();
    std::fs::write(&ckpt, b"weights").unwrap();
    let v = sb.run(&["verify", "arch"]);
    assert_eq!(v.status.code(), Some(1));
    assert!(stdout(&v).contains("model.safetensors"), "{}", stdout(&v));
}

#[test]
fn compare_reports_the_known_difference_between_two_archives() {
    let sb = Sandbox::new();
    // B is A plus a velocity student (and the experts it needs), with A's naive model
    // trained the same way, plus a seed A lacks.
    sb.write("a.yaml", &tiny_spec("cmp", "methods: [naive]\nseeds: [0]\n"));
    sb.write("b.yaml", &tiny_spec("cmp", "methods: [naive, velocity]\nlambda: [1]\nseeds: [0, 1]\n"));
    for (spec, out) in [("a.yaml", "a"), ("b.yaml", "b")] {
        let o = sb.run(&["run", spec, "--out", out, "--no-report"]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let (va, vb) = (metric_values(&sb.path("a")), metric_values(&sb.path("b")));
    let rows = |dir: &str| table(&sb.path(dir), "metrics").height();
    let c = sb.run(&["compare", "a", "b", "--json"]);
    assert!(c.status.success(), "{}", stderr(&c));
    let j: serde_json::Value = serde_json::from_str(&stdout(&c)).expect("compare --json is JSON");
    // Shared: A's naive seed 0, every metric; only in B: the rest of B.
    let shared = rows("a");
    let metrics = j["metrics"].as_array().unwrap();
    assert_eq!(metrics.len(), shared, "{j}");
    assert_eq!(j["only_a"], 0);
    assert_eq!(j["only_b"].as_u64().unwrap() as usize, rows("b") - shared);
    for m in metrics.iter().filter(|m| m["model"] == "Naive multi-task") {
        assert!(m["diff"].as_f64().unwrap().abs() < 1e-12, "{m}");
        assert_eq!(m["seeds"], 1);
        assert!(m["ci95"].is_null(), "one seed has no interval: {m}");
    }
    let tests: Vec<&str> = j["tests"].as_array().unwrap().iter().map(|t| t.as_str().unwrap()).collect();
    for name in ["McNemar", "Holm", "paired bootstrap", "paired t"] {
        assert!(tests.iter().any(|t| t.starts_with(name)), "{tests:?}");
    }
    let text = stdout(&sb.run(&["compare", "a", "b"]));
    assert!(text.contains("tests:\n  - McNemar") && text.contains("0 values only in A"), "{text}");
    // The other way round, with a model trained differently: B - A is the difference.
    sb.write("c.yaml", &tiny_spec("cmp", "methods: [naive]\nseeds: [0]\n").replace("steps: 40", "steps: 60"));
    assert!(sb.run(&["run", "c.yaml", "--out", "c", "--no-report"]).status.success());
    let vc = metric_values(&sb.path("c"));
    let j: serde_json::Value =
        serde_json::from_str(&stdout(&sb.run(&["compare", "a", "c", "--json"]))).unwrap();
    let key = ("naive".to_string(), "w1_pooled".to_string(), String::new());
    let m = j["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["model"] == "Naive multi-task" && m["metric"] == "w1_pooled")
        .expect("a w1 entry");
    let f = |k: &str| m[k].as_f64().unwrap();
    assert!((f("a_mean") - va[&key]).abs() < 1e-12 && (f("b_mean") - vc[&key]).abs() < 1e-12, "{m}");
    assert!((f("diff") - (vc[&key] - va[&key])).abs() < 1e-12, "{m}");
    assert_ne!(va[&key], vc[&key], "more steps changed nothing");
    let _ = vb;
}

#[test]
fn a_disk_failure_while_running_exits_1_with_the_path() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", &tiny_spec("io", "methods: [naive]\nseeds: [0]\n"));
    sb.write("file", "not a folder");
    let o = sb.run(&["run", "spec.yaml", "--out", "file/arch"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).starts_with("error: ") && stderr(&o).contains("file/arch"), "{}", stderr(&o));
}

#[test]
fn adding_a_lambda_trains_only_the_new_student() {
    let sb = Sandbox::new();
    sb.write("one.yaml", &tiny_spec("grow", "methods: [velocity]\nlambda: [0.5]\nseeds: [0]\n"));
    let o = sb.run(&["run", "one.yaml", "--out", "arch", "--no-report"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(trained_count(&stderr(&o)), 3); // two experts and the student
    sb.write("two.yaml", &tiny_spec("grow", "methods: [velocity]\nlambda: [0.5, 0.75]\nseeds: [0]\n"));
    let o = sb.run(&["run", "two.yaml", "--out", "arch", "--no-report"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(trained_count(&stderr(&o)), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("3 of 4 cells already finished"), "{}", stderr(&o));
}

#[test]
fn changing_only_evaluation_settings_trains_nothing_but_target_distillation() {
    let sb = Sandbox::new();
    sb.write("a.yaml", &tiny_spec("eval", "methods: [naive, target, velocity]\nlambda: [1]\nseeds: [0]\n"));
    let o = sb.run(&["run", "a.yaml", "--out", "arch", "--no-report"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(trained_count(&stderr(&o)), 5);
    // More ODE steps and samples at evaluation: new cells, the same trained weights, except
    // for target distillation, whose training samples its experts with that sampler.
    let b = tiny_spec("eval", "methods: [naive, target, velocity]\nlambda: [1]\nseeds: [0]\n")
        .replace("sample_steps: 8", "sample_steps: 16")
        .replace("n_eval: 300", "n_eval: 500");
    sb.write("b.yaml", &b);
    let o = sb.run(&["run", "b.yaml", "--out", "arch", "--no-report"]);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("5 cells (1 run, 4 evaluated with reused weights, 0 already finished"), "{err}");
    assert!(sb.run(&["verify", "arch"]).status.success());
}

#[test]
fn a_run_killed_with_sigkill_resumes_to_the_same_archive() {
    let spec = tiny_spec("kill", ALL).replace("  steps: 40\n", "  steps: 150\n");
    // The uninterrupted reference.
    let clean = Sandbox::new();
    clean.write("spec.yaml", &spec);
    let o = clean.run(&["run", "spec.yaml", "--out", "arch", "--jobs", "1", "--no-report"]);
    assert!(o.status.success(), "{}", stderr(&o));

    let sb = Sandbox::new();
    sb.write("spec.yaml", &spec);
    let mut child = sb
        .command(&["run", "spec.yaml", "--out", "arch", "--jobs", "1", "--no-report"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once the first cell has finished and before the last one has.
    let t0 = Instant::now();
    loop {
        let done = files_under(&sb.path("arch/cells")).iter().filter(|p| p.ends_with("result.json")).count();
        if done >= 2 || t0.elapsed() > Duration::from_secs(60) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let done = files_under(&sb.path("arch/cells")).iter().filter(|p| p.ends_with("result.json")).count();
    assert!(done < 7, "the run finished before it was killed");

    let o = sb.run(&["run", "spec.yaml", "--out", "arch", "--jobs", "1", "--no-report"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let trained = trained_count(&stderr(&o));
    assert!((1..7).contains(&trained), "resumed run trained {trained} cells");
    assert!(sb.run(&["verify", "arch"]).status.success());
    // Same cells, same numbers, bit for bit.
    assert_eq!(metric_values(&clean.path("arch")), metric_values(&sb.path("arch")));
    let c = sb.run(&["compare", clean.path("arch").to_str().unwrap(), "arch"]);
    let text = stdout(&c);
    assert!(text.contains("0 values only in A, 0 only in B"), "{text}");
    // No temporary file survived.
    assert!(
        files_under(&sb.path("arch")).iter().all(|p| !p
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with(".tmp-"))
    );
}

#[test]
fn a_diverging_cell_fails_alone_and_the_run_says_which() {
    let sb = Sandbox::new();
    // lr = 1000 makes AdamW blow the loss past the threshold; lr = 0.003 trains normally.
    let extra =
        "methods: [naive]\nseeds: [0]\ngrid:\n  lr: [0.003, 1000.0]\n  divergence_threshold: [1000]\n";
    sb.write("spec.yaml", &tiny_spec("fail", extra).replace("steps: 40", "steps: 300"));
    let o = sb.run(&["run", "spec.yaml", "--out", "arch"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("1 failed"), "{err}");
    assert!(err.contains("failed: naive a,b seed 0 (divergence_threshold=1000,lr=1000)"), "{err}");
    assert!(err.contains("divergence threshold") || err.contains("not finite"), "{err}");
    // The other cell finished, the archive and the report exist and record the failure.
    assert!(sb.path("arch/manifest.json").is_file());
    assert!(sb.path("reports/arch/metrics.md").is_file());
    let manifest = std::fs::read_to_string(sb.path("arch/manifest.json")).unwrap();
    let m: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    assert_eq!(m["failed"].as_array().unwrap().len(), 1);
    assert_eq!(m["format"], harness::core::archive::FORMAT);
    assert!(sb.run(&["verify", "arch"]).status.success());
    // The swept settings are typed columns of every table; the failure is in cells.parquet.
    let cells = table(&sb.path("arch"), "cells");
    let lr = col_floats(&cells, "lr");
    let status = col_strs(&cells, "status");
    let reason = col_strs(&cells, "reason");
    let i = lr.iter().position(|x| *x == Some(1000.0)).unwrap();
    assert_eq!(status[i].as_deref(), Some("failed"));
    assert!(reason[i].as_deref().unwrap().contains("divergence threshold"), "{:?}", reason[i]);
    let j = lr.iter().position(|x| *x == Some(0.003)).unwrap();
    assert_eq!((status[j].as_deref(), reason[j].as_deref()), (Some("ok"), None));
    let metrics = table(&sb.path("arch"), "metrics");
    for c in [
        "method",
        "lambda",
        "schedule",
        "seed",
        "task_set",
        "task",
        "metric",
        "value",
        "n",
        "lr",
        "divergence_threshold",
    ] {
        assert!(metrics.schema().contains(c), "metrics.parquet lacks `{c}`");
    }
}

#[test]
fn plan_prints_cells_and_json() {
    let sb = Sandbox::new();
    sb.write("spec.yaml", &tiny_spec("p", ALL));
    let o = sb.run(&["plan", "spec.yaml"]);
    assert!(o.status.success());
    let text = stdout(&o);
    assert!(text.contains("7 cells") && text.contains("naive (= velocity[0])"), "{text}");
    let o = sb.run(&["plan", "spec.yaml", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let cells = v["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 7);
    for c in cells {
        assert!(c["id"].is_string() && c["suite"] == "toy" && c["method"].is_string(), "{c}");
        assert!(c["deps"].is_array() && c["dependencies"].is_array(), "{c}");
    }
    let velocity = cells.iter().find(|c| c["method"] == "velocity").unwrap();
    assert_eq!(velocity["deps"].as_array().unwrap().len(), 2);
    assert_eq!(velocity["dependencies"][0]["kind"], "expert");
    assert_eq!(velocity["dependencies"][0]["task"], "a");
    assert_eq!(velocity["lambda"]["value"], 0.5);
    assert!(!sb.path("results").exists(), "plan wrote something");
}

/// `run --tables-only` runs nothing: the tables and report of the finished cells, the rest
/// listed as not run.
#[test]
fn tables_only_writes_what_finished_and_runs_nothing() {
    let sb = Sandbox::new();
    sb.write("a.yaml", &tiny_spec("t", "methods: [naive]\nseeds: [0]\n"));
    assert!(sb.run(&["run", "a.yaml", "--out", "arch", "--no-report"]).status.success());
    sb.write("b.yaml", &tiny_spec("t", "methods: [naive, velocity]\nlambda: [1]\nseeds: [0]\n"));
    let o = sb.run(&["run", "b.yaml", "--out", "arch", "--tables-only"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("tables of 4 cells written (3 not finished)"), "{}", stderr(&o));
    assert!(!sb.path("arch/models").read_dir().map(|d| d.count() > 2).unwrap_or(false), "nothing trained");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(sb.path("arch/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["failed"].as_array().unwrap().len(), 3, "{manifest}");
    assert!(sb.path("reports/arch/metrics.csv").is_file());
    assert!(sb.run(&["verify", "arch"]).status.success());
    // The report names what is missing under its title; finished, it no longer does.
    let md = std::fs::read_to_string(sb.path("reports/arch/metrics.md")).unwrap();
    let note = md.lines().nth(2).unwrap_or_default();
    assert!(note.starts_with("Unfinished: 3 of the plan's 4 cells have no result"), "{md}");
    assert_eq!(note.matches("(not run)").count(), 3, "{md}");
    assert!(note.contains("velocity"), "{md}");
    assert!(sb.run(&["run", "b.yaml", "--out", "arch"]).status.success());
    let md = std::fs::read_to_string(sb.path("reports/arch/metrics.md")).unwrap();
    assert!(!md.contains("Unfinished"), "{md}");
}
