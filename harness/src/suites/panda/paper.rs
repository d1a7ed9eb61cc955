//! The paper's published numbers (Tables I and II, and the values the text states for
//! Fig. 3), transcribed once into `reports/paper/published.csv` and compiled in, so that a
//! report can set them beside what an archive measured.

/// The transcription, as shipped.
pub const PUBLISHED_CSV: &str = include_str!("../../../../reports/paper/published.csv");
/// The tables' LaTeX source, copied verbatim from the paper (the test checks the CSV
/// against it).
pub const TABLES_TEX: &str = include_str!("../../../../reports/paper/tables.tex");

/// One published success rate (percent).
#[derive(Debug, Clone, PartialEq)]
pub struct Published {
    /// `table1`, `table2` or `figure3`.
    pub table: String,
    /// The harness's method name (`expert`, `naive`, `amalgamation`, `target`, `velocity`).
    pub method: String,
    pub lambda: Option<f64>,
    pub k: usize,
    /// A task name, or `average`.
    pub task: String,
    pub success: f64,
}

/// Parses [`PUBLISHED_CSV`]; the file is part of the build, so a malformed line is a bug
/// caught by the tests.
pub fn published() -> Vec<Published> {
    PUBLISHED_CSV
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Published {
                table: f[0].to_string(),
                method: f[1].to_string(),
                lambda: f[2].parse().ok(),
                k: f[3].parse().expect("k is a count"),
                task: f[4].to_string(),
                success: f[5].parse().expect("success is a number"),
            }
        })
        .collect()
}

/// The paper's 8 tasks in Table I's column order: the suite's first 8 (its task list is in
/// the paper's order; `tasks/tests/suite.rs` holds it to that).
pub fn table1_tasks() -> Vec<&'static str> {
    tasks::suite::TASKS[..8].iter().map(|t| t.name()).collect()
}

/// The published rate of `method` (with `lambda` for velocity) on `task` (or `average`) of
/// the paper's 8-task set, from Table I, else Table II.
pub fn lookup(all: &[Published], method: &str, lambda: Option<f64>, task: &str) -> Option<f64> {
    let same_lambda = |p: &Published| match (p.lambda, lambda) {
        (None, None) => true,
        (Some(a), Some(b)) => (a - b).abs() < 1e-9,
        _ => method != "velocity",
    };
    ["table1", "table2"].iter().find_map(|t| {
        all.iter()
            .find(|p| p.table == *t && p.method == method && p.task == task && p.k == 8 && same_lambda(p))
            .map(|p| p.success)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The numbers of a tabular row, `\textbf{}` removed.
    fn numbers(row: &str) -> Vec<f64> {
        row.replace("\\textbf{", "")
            .replace('}', "")
            .split('&')
            .skip(1)
            .map(|c| c.trim().trim_end_matches("\\\\").trim().parse().expect("a number"))
            .collect()
    }

    #[test]
    fn transcription_equals_the_tex_source() {
        let all = published();
        let rows: [(&str, &str, Option<f64>); 5] = [
            ("Expert Policy", "expert", None),
            ("Naive Multi-Task", "naive", None),
            ("Amalgamation", "amalgamation", None),
            ("Ours (Distilling Learned Target Distribution)", "target", None),
            ("Ours (Eq.", "velocity", Some(0.5)),
        ];
        let mut checked = 0;
        for (prefix, method, lambda) in rows {
            let line = TABLES_TEX.lines().find(|l| l.trim_start().starts_with(prefix)).expect(prefix);
            let nums = numbers(line);
            assert_eq!(nums.len(), 9, "{line}");
            for (task, want) in table1_tasks().into_iter().chain(["average"]).zip(&nums) {
                let got = all
                    .iter()
                    .find(|p| p.table == "table1" && p.method == method && p.task == task)
                    .unwrap_or_else(|| panic!("{method} {task} missing"));
                assert_eq!(got.success, *want, "{method} {task}");
                assert_eq!(got.lambda, lambda);
                checked += 1;
            }
        }
        // Table II: Single-Task, then lambda = 0, 0.25, 0.5, 0.75, 1.0.
        let line = TABLES_TEX.lines().find(|l| l.starts_with("Avg. SR")).expect("Table II row");
        let nums = numbers(line);
        let cols: [(&str, Option<f64>); 6] = [
            ("expert", None),
            ("velocity", Some(0.0)),
            ("velocity", Some(0.25)),
            ("velocity", Some(0.5)),
            ("velocity", Some(0.75)),
            ("velocity", Some(1.0)),
        ];
        for ((method, lambda), want) in cols.iter().zip(&nums) {
            let got = all
                .iter()
                .find(|p| p.table == "table2" && p.method == *method && p.lambda == *lambda)
                .expect("table2 entry");
            assert_eq!(got.success, *want);
            checked += 1;
        }
        // Nothing in the CSV that the tex does not have (figure3 rows restate the text).
        assert_eq!(checked, all.iter().filter(|p| p.table != "figure3").count());
        for p in all.iter().filter(|p| p.table == "figure3") {
            assert_eq!(Some(p.success), lookup(&all, &p.method, p.lambda, &p.task));
        }
        // The copy is verbatim where the paper's source is at hand (the workspace's
        // `../shared/paper/`; a clean clone alone does not have it).
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/paper/distillation-cfm-multitask.tex");
        if let Ok(tex) = std::fs::read_to_string(&src) {
            for block in TABLES_TEX.split("\\end{tabular}\n").filter(|b| b.contains("\\begin{tabular}")) {
                let body = &block[block.find("\\begin{tabular}").expect("begins")..];
                assert!(tex.contains(body), "not verbatim in {}", src.display());
            }
        }
    }

    #[test]
    fn lookup_matches_methods_and_lambdas() {
        let all = published();
        assert_eq!(lookup(&all, "velocity", Some(0.5), "average"), Some(79.5));
        assert_eq!(lookup(&all, "velocity", Some(0.25), "average"), Some(69.0));
        assert_eq!(lookup(&all, "velocity", Some(0.25), "open_box"), None);
        assert_eq!(lookup(&all, "naive", None, "open_box"), Some(97.0));
        assert_eq!(lookup(&all, "expert", None, "average"), Some(64.4));
    }
}
