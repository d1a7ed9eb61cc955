//! Running sweeps: archive contents, reruns, resume after SIGKILL, failures, reports.

use std::time::{Duration, Instant};

use crate::support::*;

const ALL: &str =
    "methods: [expert, naive, amalgamation, target, velocity]\nlambda: [0, 0.5, 1]\nseeds: [0]\n";

fn trained_count(err: &str) -> usize {
    // "...: 7 cells (7 trained, 0 already finished, 0 failed) in 0.8 s"
    let i = err.find(" trained,").expect("a summary line");
    err[..i].rsplit('(').next().unwrap().trim().parse().unwrap()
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

    // An archive compared with itself differs nowhere.
    let c = sb.run(&["compare", "arch", "arch"]);
    assert!(c.status.success(), "{}", stderr(&c));
    let text = stdout(&c);
    assert!(text.contains("0 only in A, 0 only in B"), "{text}");
    assert!(
        text.lines().filter(|l| l.contains("w1_pooled")).all(|l| l.trim_end().ends_with("+0.00000")),
        "{text}"
    );

    // Tampering is caught.
    std::fs::write(sb.path("arch/metrics.parquet"), b"not parquet").unwrap();
    let v = sb.run(&["verify", "arch"]);
    assert_eq!(v.status.code(), Some(1));
    assert!(stdout(&v).contains("does not match"), "{}", stdout(&v));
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
    assert!(err.contains("5 cells (1 trained, 4 evaluated with reused weights, 0 already finished"), "{err}");
    assert!(sb.run(&["verify", "arch"]).status.success());
}

#[test]
fn a_run_killed_with_sigkill_resumes_to_the_same_archive() {
    let spec = tiny_spec("kill", &format!("{ALL}grid:\n  steps: [150]\n"));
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
    assert!(!sb.path("arch/manifest.json").exists(), "the run finished before it was killed");

    let o = sb.run(&["run", "spec.yaml", "--out", "arch", "--jobs", "1", "--no-report"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let trained = trained_count(&stderr(&o));
    assert!((1..7).contains(&trained), "resumed run trained {trained} cells");
    assert!(sb.run(&["verify", "arch"]).status.success());
    // Same cells, same numbers.
    let c = sb.run(&["compare", clean.path("arch").to_str().unwrap(), "arch"]);
    let text = stdout(&c);
    assert!(text.contains("0 only in A, 0 only in B"), "{text}");
    for line in text.lines().filter(|l| l.contains("w1_pooled") || l.contains(" mean ")) {
        assert!(line.trim_end().ends_with("+0.00000") || line.trim_end().ends_with("-0.00000"), "{line}");
    }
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
    assert!(sb.run(&["verify", "arch"]).status.success());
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
    assert_eq!(v["cells"].as_array().unwrap().len(), 7);
    assert!(!sb.path("results").exists(), "plan wrote something");
}
