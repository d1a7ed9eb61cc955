//! Every LaTeX table the reports write compiles with a real LaTeX: the committed ones under
//! `reports/`, and those of a smoke run with every table kind (Table I, Table II,
//! scalability, the budget study) and of the toy. Needs `pdflatex` (Debian's
//! `texlive-latex-base` and `texlive-latex-recommended`, for booktabs; `.ci/run` installs
//! them); skipped with a message where it is absent.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::support::{Sandbox, files_under, stderr, tiny_spec};

fn pdflatex() -> bool {
    Command::new("pdflatex").arg("--version").output().is_ok_and(|o| o.status.success())
}

/// Compiles `tex` (a report's table file) inside a minimal article in `dir`; the log's
/// tail on failure.
fn compile(tex: &Path, dir: &Path) -> Result<(), String> {
    let body = std::fs::read_to_string(tex).map_err(|e| e.to_string())?;
    let doc = format!(
        "\\documentclass{{article}}\n\\usepackage[utf8]{{inputenc}}\n\\usepackage{{booktabs}}\n\
         \\usepackage[margin=1cm,landscape]{{geometry}}\n\\begin{{document}}\n{body}\n\\end{{document}}\n"
    );
    std::fs::write(dir.join("doc.tex"), doc).map_err(|e| e.to_string())?;
    let o = Command::new("pdflatex")
        .args(["-interaction=nonstopmode", "-halt-on-error", "doc.tex"])
        .current_dir(dir)
        .output()
        .map_err(|e| e.to_string())?;
    if o.status.success() {
        return Ok(());
    }
    let log = String::from_utf8_lossy(&o.stdout);
    let tail: Vec<&str> = log.lines().rev().take(25).collect();
    Err(tail.into_iter().rev().collect::<Vec<_>>().join("\n"))
}

fn tex_files(root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        files_under(root).into_iter().filter(|p| p.extension().is_some_and(|e| e == "tex")).collect();
    v.sort();
    v
}

#[test]
fn every_latex_table_compiles() {
    if !pdflatex() {
        eprintln!("skipped: no pdflatex (apt-get install texlive-latex-base texlive-latex-recommended)");
        return;
    }
    let sb = Sandbox::new();
    sb.write(
        "p.yaml",
        "{name: p, suite: panda, profile: smoke, k: [2, 4], methods: [expert, naive, velocity], lambda: [0.5, 1.0], seeds: [0], settings: {demos: 2, validation_demos: 1, eval_episodes: 2, eval_max_steps: 12}, grid: {budget: [0.5, 1.0]}}\n",
    );
    sb.write("t.yaml", &tiny_spec("t", "methods: [expert, naive, velocity]\nlambda: [0.5]\nseeds: [0, 1]\n"));
    for spec in ["p.yaml", "t.yaml"] {
        let o = sb.run(&["run", spec, "--jobs", "2"]);
        assert_eq!(o.status.code(), Some(0), "{spec}: {}", stderr(&o));
    }
    let made = tex_files(&sb.path("reports"));
    let names: Vec<String> =
        made.iter().filter_map(|p| p.file_name()).map(|n| n.to_string_lossy().into()).collect();
    for want in ["success_table.tex", "lambda_table.tex", "scalability.tex", "budget.tex", "metrics.tex"] {
        assert!(names.iter().any(|n| n == want), "the smoke runs write {want}: {names:?}");
    }
    // `reports/paper/tables.tex` is the paper's own source (its `\eqref` and labels), not a report.
    let committed: Vec<PathBuf> = tex_files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../reports"))
        .into_iter()
        .filter(|p| !p.components().any(|c| c.as_os_str() == "paper"))
        .collect();
    let mut failures = Vec::new();
    for tex in made.iter().chain(&committed) {
        // What compiles may still print wrong: an escaped command, Markdown in a caption.
        let text = std::fs::read_to_string(tex).unwrap();
        for bad in ["\\textbackslash", "*paper*"] {
            if text.contains(bad) {
                failures.push(format!("{}: contains {bad}", tex.display()));
            }
        }
        let dir = tempfile::tempdir().unwrap();
        if let Err(log) = compile(tex, dir.path()) {
            failures.push(format!("{}:\n{log}", tex.display()));
        }
    }
    assert!(failures.is_empty(), "LaTeX errors:\n{}", failures.join("\n\n"));
}
