//! The layering guard: no file of `core/` or `learn/`, its tests included, names a suite.
//! It lives here, above both, so that it may name the suites it looks for.

use std::path::{Path, PathBuf};

use crate::suites::registry;

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("source folder").flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(rust_files(&p));
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
    out.sort();
    out
}

/// The names a layer below the suites may not use in code: every suite's name and every
/// task name a suite knows (the Panda suite's sixteen, the toy's defaults when longer than
/// two letters).
fn suite_names() -> Vec<String> {
    let r = registry();
    let mut names: Vec<String> = r.all().iter().map(|s| s.name().to_string()).collect();
    names.extend(r.all().iter().flat_map(|s| s.default_tasks()).map(|t| t.name));
    names.extend(tasks::suite::TASKS.iter().map(|t| t.name().to_string()));
    names.retain(|n| n.len() > 2);
    names.sort();
    names.dedup();
    names
}

/// Whether `word` occurs in `line` as a whole identifier-like word.
fn has_word(line: &str, word: &str) -> bool {
    let is_ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    line.match_indices(word).any(|(i, _)| {
        let before = line[..i].chars().next_back();
        let after = line[i + word.len()..].chars().next();
        !before.is_some_and(is_ident) && !after.is_some_and(is_ident)
    })
}

/// Each line of `text` (a whole file, its tests included) that names a suite: a path into
/// `suites::` or into the `tasks` crate anywhere, or, in code (comments are prose and may say
/// "the toy"), one of `names` as a whole word.
fn naming_lines(text: &str, names: &[String]) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim_start();
        let comment = l.starts_with("//");
        let path = l.contains("suites::") || l.contains("tasks::") || l.starts_with("use tasks");
        let code = if comment { "" } else { l.split(" //").next().unwrap_or(l) };
        if (path && !comment) || names.iter().any(|n| has_word(code, n)) {
            out.push((i + 1, line.trim().to_string()));
        }
    }
    out
}

/// Every line under `src/core` and `src/learn` of `src` that names a suite.
fn offenders(src: &Path, names: &[String]) -> Vec<String> {
    let mut out = Vec::new();
    for folder in ["core", "learn"] {
        for file in rust_files(&src.join(folder)) {
            let text = std::fs::read_to_string(&file).unwrap();
            for (line, l) in naming_lines(&text, names) {
                out.push(format!("{}:{line}: {l}", file.display()));
            }
        }
    }
    out
}

/// The core and the learning code never name a suite, tests included: neither the `suites`
/// module, nor the `tasks` crate, nor a suite's or a task's name (the way rust-analyzer keeps
/// its layering by a test). Their tests that need real suites live in `suites/tests/`.
#[test]
fn core_and_learn_never_name_a_suite() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let names = suite_names();
    assert!(names.iter().any(|n| n == "panda") && names.iter().any(|n| n == "close_door"), "{names:?}");
    let found = offenders(&src, &names);
    assert!(found.is_empty(), "the core or learn names a suite:\n{}", found.join("\n"));
}

/// The guard fails on a fixture core whose files name a suite in each way it looks for, in
/// code and in tests, and passes prose and names that only contain a suite's.
#[test]
fn the_guard_fails_on_a_core_file_that_names_a_suite() {
    let dir = tempfile::tempdir().unwrap();
    let core = dir.path().join("core");
    std::fs::create_dir_all(core.join("report")).unwrap();
    std::fs::create_dir_all(dir.path().join("learn")).unwrap();
    std::fs::write(
        core.join("clean.rs"),
        "//! The toy and the Panda suite are described in prose only.\n\
         fn pandas_are_not_panda_suites(toy_field: u8) -> u8 { toy_field } // a toy\n",
    )
    .unwrap();
    std::fs::write(core.join("report/uses.rs"), "use crate::suites::panda::model;\n").unwrap();
    std::fs::write(
        core.join("named.rs"),
        "fn default() -> &'static str {\n    \"toy\"\n}\n#[cfg(test)]\nmod tests {\n    \
         const S: &str = \"task_sets: [[close_door]]\";\n}\n",
    )
    .unwrap();
    std::fs::write(dir.path().join("learn/sim.rs"), "fn f() { let _ = tasks::sim::Action::default(); }\n")
        .unwrap();
    let found = offenders(dir.path(), &suite_names());
    let files: Vec<&str> = found.iter().map(|f| f.split(':').next().unwrap()).collect();
    assert_eq!(found.len(), 4, "{found:#?}");
    for f in ["report/uses.rs", "named.rs", "learn/sim.rs"] {
        assert!(files.iter().any(|p| p.ends_with(f)), "{f} not caught: {found:#?}");
    }
    assert!(!files.iter().any(|p| p.ends_with("clean.rs")), "{found:#?}");
    assert!(found.iter().any(|f| f.contains("close_door")), "a test module is read too: {found:#?}");
}
