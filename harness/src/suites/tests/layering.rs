//! The layering guard: no file of `core/` or `learn/`, its tests included, names a suite.
//! It lives here, above both, so that it may name the suites it looks for.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Which core modules each core module imports.
type Graph = BTreeMap<String, BTreeSet<String>>;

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

/// The module of `core/` that `file` (under `core`) belongs to: `archive` for `archive.rs`,
/// `report` for `report/mod.rs` and `report/frame.rs`.
fn core_module(core: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(core).expect("a file of the core");
    let first = rel.components().next().expect("a path").as_os_str().to_string_lossy().to_string();
    first.trim_end_matches(".rs").to_string()
}

/// The modules of the core that one line of code names: `super::NAME` (`super::super::` from
/// a submodule's file), `crate::core::NAME`, and each name of a `{...}` group after either.
fn named_modules(code: &str, nested: bool) -> Vec<String> {
    let mut out = Vec::new();
    let prefixes: &[&str] =
        if nested { &["super::super::", "crate::core::"] } else { &["super::", "crate::core::"] };
    for prefix in prefixes {
        for (i, _) in code.match_indices(prefix) {
            // `super::super::x` also contains `super::x`: read only where a prefix starts.
            let before = &code[..i];
            if before.ends_with("super::")
                || before.ends_with(|c: char| c.is_ascii_alphanumeric() || c == '_')
            {
                continue;
            }
            let rest = &code[i + prefix.len()..];
            let ident = |s: &str| {
                s.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect::<String>()
            };
            if let Some(group) = rest.strip_prefix('{') {
                let (mut depth, mut start) = (0usize, 0usize);
                for (j, c) in group.char_indices() {
                    match c {
                        '{' => depth += 1,
                        '}' if depth == 0 => {
                            out.push(ident(group[start..j].trim_start()));
                            break;
                        }
                        '}' => depth -= 1,
                        ',' if depth == 0 => {
                            out.push(ident(group[start..j].trim_start()));
                            start = j + 1;
                        }
                        _ => {}
                    }
                }
            } else {
                out.push(ident(rest));
            }
        }
    }
    out.retain(|m| !m.is_empty());
    out
}

/// The import graph of the core's modules under `core`: which modules each one's files name
/// in code (comments are prose), tests included.
fn core_graph(core: &Path) -> Graph {
    let files = rust_files(core);
    let modules: BTreeSet<String> =
        files.iter().map(|f| core_module(core, f)).filter(|m| m != "mod").collect();
    let mut graph: Graph = modules.iter().map(|m| (m.clone(), Default::default())).collect();
    for f in &files {
        let from = core_module(core, f);
        if from == "mod" {
            continue; // core/mod.rs declares the modules
        }
        // A file in a module's folder other than its mod.rs reaches the core by `super::super::`.
        let nested = f.parent() != Some(core) && f.file_name().is_some_and(|n| n != "mod.rs");
        for line in std::fs::read_to_string(f).unwrap().lines() {
            let l = line.trim_start();
            if l.starts_with("//") {
                continue;
            }
            let code = l.split(" //").next().unwrap_or(l);
            for to in named_modules(code, nested) {
                if to != from && modules.contains(&to) {
                    graph.get_mut(&from).unwrap().insert(to);
                }
            }
        }
    }
    graph
}

/// A circle of the graph (`a -> b -> a`), if it has one.
fn circle(graph: &Graph) -> Option<Vec<String>> {
    fn visit(
        m: &str,
        graph: &Graph,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            let mut c = path[i..].to_vec();
            c.push(m.to_string());
            return Some(c);
        }
        if done.contains(m) {
            return None;
        }
        path.push(m.to_string());
        for to in &graph[m] {
            if let Some(c) = visit(to, graph, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(m.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph.keys().find_map(|m| visit(m, graph, &mut Vec::new(), &mut done))
}

/// The core's modules import each other without a circle (issue 35): from the bottom,
/// `method`, `stats`, `memory`; `settings`; `provenance`; `spec`; `plan`; `archive`;
/// `report`; the seam `suite`; and above it what reads specs and runs them (`specfile`,
/// `tables`, `engine`, `slurm`, `compare`). ARCHITECTURE.md gives the layers.
#[test]
fn the_core_imports_without_a_circle() {
    let core = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/core");
    let graph = core_graph(&core);
    assert!(graph["suite"].contains("archive") && graph["engine"].contains("suite"), "{graph:#?}");
    if let Some(c) = circle(&graph) {
        panic!("the core's modules import in a circle: {}\n{graph:#?}", c.join(" -> "));
    }
}

/// The circle test catches a circle through a submodule's file and a `{...}` group, and
/// passes names in comments and the same layering without the back edge.
#[test]
fn the_circle_test_fails_on_a_core_with_a_circle() {
    let dir = tempfile::tempdir().unwrap();
    let core = dir.path().join("core");
    std::fs::create_dir_all(core.join("report")).unwrap();
    std::fs::write(core.join("mod.rs"), "pub mod archive;\npub mod plan;\npub mod report;\n").unwrap();
    std::fs::write(core.join("plan.rs"), "// super::report is prose\nuse crate::learn::X;\n").unwrap();
    std::fs::write(core.join("report/mod.rs"), "pub mod frame;\nuse super::{archive::A, plan};\n").unwrap();
    std::fs::write(core.join("archive.rs"), "use super::plan::Cell;\n").unwrap();
    assert_eq!(circle(&core_graph(&core)), None, "{:#?}", core_graph(&core));
    std::fs::write(
        core.join("report/frame.rs"),
        "use super::frame::X;\nfn f() { super::super::plan::g() }\n",
    )
    .unwrap();
    assert_eq!(circle(&core_graph(&core)), None, "{:#?}", core_graph(&core));
    std::fs::write(core.join("plan.rs"), "fn f() -> crate::core::report::frame::Row { todo!() }\n").unwrap();
    let c = circle(&core_graph(&core)).expect("plan -> report -> plan is a circle");
    assert!(c.contains(&"plan".to_string()) && c.contains(&"report".to_string()), "{c:?}");
}
