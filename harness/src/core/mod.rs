//! The core of the harness: what to run ([`spec`], [`settings`], [`plan`]), how to run it
//! ([`engine`]), where results go ([`archive`], [`provenance`]) and what is read back
//! ([`report`], [`compare`]). It reaches task suites only through [`suite::Suite`] and a
//! [`suite::Registry`] handed to it, and never names one: a test below fails if a file of
//! the core, or of `learn`, mentions the `suites` module or the `tasks` crate.

pub mod archive;
pub mod compare;
pub mod engine;
pub mod memory;
pub mod plan;
pub mod provenance;
pub mod report;
pub mod settings;
pub mod slurm;
pub mod spec;
pub mod stats;
pub mod suite;

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};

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
        out
    }

    /// The core and the learning code never name a suite: neither the `suites` module nor
    /// the `tasks` crate (where the suites' simulators and task definitions live). Their
    /// tests may (they plan real specs through the real registry).
    #[test]
    fn core_and_learn_never_import_a_suite() {
        let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut offenders = Vec::new();
        for folder in ["core", "learn"] {
            for file in rust_files(&src.join(folder)) {
                let text = std::fs::read_to_string(&file).unwrap();
                // Code up to the first test module (tests exercise the real suites).
                let code = text.split("#[cfg(test)]").next().unwrap_or_default();
                for (i, line) in code.lines().enumerate() {
                    let l = line.trim_start();
                    if l.starts_with("//") {
                        continue;
                    }
                    if l.contains("suites::") || l.contains("tasks::") || l.contains("use tasks") {
                        offenders.push(format!("{}:{}: {}", file.display(), i + 1, line.trim()));
                    }
                }
            }
        }
        assert!(offenders.is_empty(), "the core names a suite:\n{}", offenders.join("\n"));
    }
}
