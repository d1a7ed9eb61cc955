//! The Panda suite's success tables in the paper's layouts, from the `episodes` table alone:
//!
//! - `success_table.{md,tex,csv}` (Table I): per (task set, variant) methods as rows, tasks as
//!   columns, the average and the IQM last; each entry the success rate pooled over
//!   training seeds with its 95% Wilson interval, the average with a stratified bootstrap
//!   interval ([`stats::bootstrap_task_average`]); best per task in bold; the paper's row
//!   under each method where the task set is the paper's 8 tasks; a per-seed table after it.
//! - `lambda_table.*` (Table II), when a task set has students of two or more lambdas: the
//!   experts' average, then the task average per lambda (lambda = 0 is the naive cell).
//! - `scalability.*`, when the archive has task sets of two or more sizes K: the task
//!   average per method and K, with the experts' average of the same tasks.
//!
//! Every number is a function of the archive's episodes (and the seeded bootstrap), so the
//! files are the same to the byte when regenerated.

use std::collections::BTreeMap;

use polars::prelude::DataType;

use super::paper::{self, Published, table1_tasks};
use super::training;
use crate::core::archive::ArchiveError;
use crate::core::method::MethodName;
use crate::core::report::frame::{self, ModelKey};
use crate::core::report::{ReportFile, TableData, csv_field, display_name, latex, markdown};
use crate::core::stats::{self, BOOTSTRAP_RESAMPLES, Runs};
use crate::core::suite::ReportView;

/// A model's evaluation episodes: `task -> seed -> (episode seed, success)` in record order.
#[derive(Debug, Clone)]
pub struct Model {
    pub key: ModelKey,
    pub lambda: Option<f64>,
    pub runs: BTreeMap<String, BTreeMap<u64, Vec<(u64, bool)>>>,
}

impl Model {
    fn on(&self, task: &str) -> Option<&BTreeMap<u64, Vec<(u64, bool)>>> {
        self.runs.get(task)
    }
    /// Successes and episodes on `task`, pooled over seeds.
    pub fn pooled(&self, task: &str) -> Option<(usize, usize)> {
        let seeds = self.on(task)?;
        let eps = seeds.values().flatten();
        Some((eps.clone().filter(|e| e.1).count(), eps.count()))
    }
    pub fn seeds(&self) -> Vec<u64> {
        let mut s: Vec<u64> = self.runs.values().flat_map(|m| m.keys().copied()).collect();
        s.sort();
        s.dedup();
        s
    }
    pub fn is(&self, m: MethodName) -> bool {
        self.key.is(m)
    }
}

/// Every evaluated model of the archive, in the report's model order (none when the
/// archive has no `episodes` table).
pub fn models(view: &ReportView<'_>) -> Result<Vec<Model>, ArchiveError> {
    if !view.manifest.tables.contains_key("episodes") {
        return Ok(Vec::new());
    }
    let t = frame::table(view.archive, view.manifest, "episodes")?;
    let polars = |source| ArchiveError::Polars { path: view.archive.table_path("episodes"), source };
    let ep_seed = frame::uints(&t.df, "episode_seed").map_err(polars)?;
    let lambda = frame::floats(&t.df, "lambda").map_err(polars)?;
    let success: Vec<Option<bool>> =
        t.df.column("success")
            .and_then(|c| Ok(c.cast(&DataType::Boolean)?.bool()?.iter().collect()))
            .map_err(polars)?;
    let mut by_key: BTreeMap<ModelKey, Model> = BTreeMap::new();
    for i in 0..t.cell.len() {
        let m = by_key.entry(t.model[i].clone()).or_insert_with(|| Model {
            key: t.model[i].clone(),
            lambda: lambda[i],
            runs: BTreeMap::new(),
        });
        let task = t.task[i].clone().unwrap_or_default();
        m.runs
            .entry(task)
            .or_default()
            .entry(t.seed[i])
            .or_default()
            .push((ep_seed[i].unwrap_or_default(), success[i] == Some(true)));
    }
    let mut out: Vec<Model> = view.summary.models.iter().filter_map(|k| by_key.remove(k)).collect();
    out.extend(by_key.into_values());
    Ok(out)
}

/// A row of a success table: a model (or the experts of a task set, one per task).
pub struct Row<'a> {
    pub name: String,
    pub method: &'static str,
    pub lambda: Option<f64>,
    /// Per column task, the model that ran it.
    pub per_task: Vec<Option<&'a Model>>,
}

impl Row<'_> {
    /// `runs[task][seed]` over the tasks this row has.
    pub fn runs(&self, tasks: &[String]) -> Runs {
        tasks
            .iter()
            .zip(&self.per_task)
            .filter_map(|(t, m)| {
                let seeds = (*m)?.on(t)?;
                Some(seeds.values().map(|eps| eps.iter().map(|e| e.1).collect()).collect())
            })
            .collect()
    }
    pub fn complete(&self) -> bool {
        self.per_task.iter().all(Option::is_some)
    }
    fn seeds(&self) -> Vec<u64> {
        let mut s: Vec<u64> = self.per_task.iter().flatten().flat_map(|m| m.seeds()).collect();
        s.sort();
        s.dedup();
        s
    }
}

/// The task average of a row with its bootstrap intervals.
#[derive(Debug, Clone, Copy)]
pub struct Average {
    pub mean: f64,
    pub ci: (f64, f64),
    pub iqm: f64,
    pub iqm_ci: (f64, f64),
}

pub fn average(runs: &Runs) -> Option<Average> {
    if runs.is_empty() {
        return None;
    }
    let (ci, iqm_ci) = stats::bootstrap_task_average(runs, 0.95);
    Some(Average { mean: stats::task_average(runs), ci, iqm: stats::iqm(&stats::run_rates(runs)), iqm_ci })
}

/// A group of the report: a task set and variant, its tasks in column order, its rows.
pub struct Group<'a> {
    pub set: String,
    pub variant: String,
    pub tasks: Vec<String>,
    pub rows: Vec<Row<'a>>,
    /// The paper's 8 tasks (its published numbers apply).
    pub paper: bool,
}

fn method_str(m: &ModelKey) -> &'static str {
    m.method_name().map(MethodName::as_str).unwrap_or("data")
}

/// The groups of `models`: one per (task set, variant) with students (or with experts only
/// when no student was evaluated); rows are the experts of its tasks, then each student.
pub fn groups(models: &[Model]) -> Vec<Group<'_>> {
    let mut keys: Vec<(String, String)> = models
        .iter()
        .filter(|m| !m.is(MethodName::Expert))
        .map(|m| (m.key.task_set.clone(), m.key.variant.clone()))
        .collect();
    let experts_only = keys.is_empty();
    if experts_only {
        // One group: every expert's task, in first-seen order.
        let mut tasks: Vec<String> = Vec::new();
        for m in models.iter().filter(|m| m.is(MethodName::Expert)) {
            if !tasks.contains(&m.key.task_set) {
                tasks.push(m.key.task_set.clone());
            }
        }
        if tasks.is_empty() {
            return Vec::new();
        }
        keys.push((tasks.join(","), String::new()));
    }
    let mut seen = Vec::new();
    keys.retain(|k| {
        let new = !seen.contains(k);
        seen.push(k.clone());
        new
    });
    keys.sort_by_key(|(set, variant)| (set.split(',').count(), set.clone(), variant.clone()));
    keys.into_iter()
        .map(|(set, variant)| {
            let mut tasks: Vec<String> = set.split(',').map(str::to_string).collect();
            let paper8 = table1_tasks();
            let paper = tasks.len() == 8 && paper8.iter().all(|t| tasks.iter().any(|x| x == t));
            if paper {
                tasks = paper8.iter().map(|t| t.to_string()).collect();
            }
            let expert_of = |t: &str| {
                let mut c = models.iter().filter(|m| m.is(MethodName::Expert) && m.key.task_set == t);
                let all: Vec<&Model> = c.by_ref().collect();
                all.iter().find(|m| m.key.variant == variant).or(all.first()).copied()
            };
            let mut rows = vec![Row {
                name: "Expert (single-task)".into(),
                method: "expert",
                lambda: None,
                per_task: tasks.iter().map(|t| expert_of(t)).collect(),
            }];
            if !experts_only {
                for m in models.iter().filter(|m| {
                    !m.is(MethodName::Expert) && m.key.task_set == set && m.key.variant == variant
                }) {
                    rows.push(Row {
                        name: display_name(&m.key),
                        method: method_str(&m.key),
                        lambda: m.lambda,
                        per_task: tasks.iter().map(|_| Some(m)).collect(),
                    });
                }
            }
            Group { set, variant, tasks, rows, paper }
        })
        .collect()
}

#[derive(Clone, Copy, PartialEq)]
enum Style {
    Markdown,
    Latex,
}

fn pct(x: f64) -> String {
    format!("{:.0}", 100.0 * x)
}

/// A rate in percent: whole when it is (100 episodes), else one decimal (1 of 200 is 0.5,
/// not a 0 that could be the best of its column).
fn pct_rate(x: f64) -> String {
    let v = 100.0 * x;
    if (v - v.round()).abs() < 1e-9 { format!("{v:.0}") } else { format!("{v:.1}") }
}

fn pct1(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn entry(style: Style, value: String, ci: (String, String), bold: bool) -> String {
    match style {
        Style::Markdown if bold => format!("**{value}** [{}, {}]", ci.0, ci.1),
        Style::Markdown => format!("{value} [{}, {}]", ci.0, ci.1),
        Style::Latex if bold => format!("$\\mathbf{{{value}}}_{{\\,[{},{}]}}$", ci.0, ci.1),
        Style::Latex => format!("${value}_{{\\,[{},{}]}}$", ci.0, ci.1),
    }
}

fn short(task: &str) -> String {
    task.replace('_', " ")
}

fn group_title(g: &Group<'_>) -> String {
    let mut s = format!("K = {}: {}", g.tasks.len(), g.tasks.join(", "));
    if !g.variant.is_empty() {
        s.push_str(&format!(" ({})", g.variant));
    }
    s
}

/// The note under each table: what stands behind its numbers.
fn note(rows: &[&Row<'_>], tasks: &[String]) -> String {
    let mut eps: Vec<usize> = rows
        .iter()
        .flat_map(|r| r.per_task.iter().zip(tasks).filter_map(|(m, t)| m.and_then(|m| m.on(t))))
        .flat_map(|seeds| seeds.values().map(Vec::len))
        .collect();
    eps.sort();
    eps.dedup();
    let mut seeds: Vec<u64> = rows.iter().flat_map(|r| r.seeds()).collect();
    seeds.sort();
    seeds.dedup();
    let eps = match eps.as_slice() {
        [] => "no episodes".to_string(),
        [n] => format!("{n} evaluation episodes"),
        many => format!("{}-{} evaluation episodes", many[0], many[many.len() - 1]),
    };
    format!(
        "Success rates (%) over {eps} per model, task and training seed; {} training seed{} ({}). \
         Each task's rate is pooled over seeds, with its 95% Wilson interval. Avg. is the mean over \
         tasks of each task's mean over seeds and IQM the interquartile mean of the (task, seed) \
         rates, both with 95% stratified bootstrap intervals (tasks as strata; seeds, then episodes \
         within a seed, resampled; {BOOTSTRAP_RESAMPLES} seeded resamples; such an interval shrinks to \
         a point where every episode failed, or every one succeeded).",
        seeds.len(),
        if seeds.len() == 1 { "" } else { "s" },
        seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")
    )
}

/// Each model's net size (the first seed's cell of each).
pub type Sizes = BTreeMap<ModelKey, training::Size>;

/// A row's parameters and multiply-adds per decision: an expert row's experts are one per
/// task (`8 x 1.41 M` parameters in all, one expert's multiply-adds per decision).
fn size_cells(r: &Row<'_>, sizes: &Sizes) -> [String; 2] {
    let of: Vec<Option<training::Size>> =
        r.per_task.iter().map(|m| m.and_then(|m| sizes.get(&m.key).copied())).collect();
    let Some(first) = of.first().copied().flatten() else { return ["–".into(), "–".into()] };
    if of.iter().any(|s| *s != Some(first)) {
        return ["–".into(), "–".into()];
    }
    let params = training::millions(first.parameters);
    let n = r.per_task.len();
    let params = if r.method == "expert" && n > 1 { format!("{n} x {params}") } else { params };
    [params, training::millions(first.macs)]
}

/// Table I for one group in `style`.
fn table1(g: &Group<'_>, published: &[Published], sizes: &Sizes, style: Style) -> TableData {
    let mut header = vec!["Method".to_string()];
    header.extend(g.tasks.iter().map(|t| short(t)));
    header.push("Avg.".into());
    header.push("IQM".into());
    header.push("Params".into());
    header.push("MACs / decision".into());
    // Best pooled rate per task column among measured rows.
    let rate = |r: &Row<'_>, i: usize| {
        r.per_task[i].and_then(|m| m.pooled(&g.tasks[i])).map(|(k, n)| k as f64 / n.max(1) as f64)
    };
    // Best per task column; none where every row has the same rate (nothing to single out).
    let best: Vec<Option<f64>> = (0..g.tasks.len())
        .map(|i| {
            let rates: Vec<f64> = g.rows.iter().filter_map(|r| rate(r, i)).collect();
            let max = rates.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            rates.iter().any(|&x| x != max).then_some(max)
        })
        .collect();
    let mut rows = Vec::new();
    for r in &g.rows {
        let mut cells = vec![r.name.clone()];
        for (i, t) in g.tasks.iter().enumerate() {
            cells.push(match r.per_task[i].and_then(|m| m.pooled(t)) {
                None => "–".into(),
                Some((k, n)) => {
                    let (lo, hi) = stats::wilson(k, n, 0.95);
                    let p = k as f64 / n.max(1) as f64;
                    entry(style, pct_rate(p), (pct(lo), pct(hi)), best[i] == Some(p))
                }
            });
        }
        match average(&r.runs(&g.tasks)).filter(|_| r.complete()) {
            Some(a) => {
                cells.push(entry(style, pct1(a.mean), (pct1(a.ci.0), pct1(a.ci.1)), false));
                cells.push(entry(style, pct1(a.iqm), (pct1(a.iqm_ci.0), pct1(a.iqm_ci.1)), false));
            }
            None => cells.extend(["–".to_string(), "–".to_string()]),
        }
        cells.extend(size_cells(r, sizes));
        rows.push(cells);
        if g.paper
            && let Some(avg) = paper::lookup(published, r.method, r.lambda, "average")
        {
            let mut p = vec![match style {
                Style::Markdown => "*paper*".to_string(),
                Style::Latex => "\\quad paper".to_string(),
            }];
            for t in &g.tasks {
                p.push(
                    paper::lookup(published, r.method, r.lambda, t)
                        .map_or("–".into(), |v| format!("{v:.0}")),
                );
            }
            p.push(format!("{avg:.1}"));
            p.extend(["–".into(), "–".into(), "–".into()]);
            if style == Style::Markdown {
                p = p
                    .into_iter()
                    .enumerate()
                    .map(|(i, c)| if i == 0 { c } else { format!("*{c}*") })
                    .collect();
            }
            rows.push(p);
        }
    }
    let refs: Vec<&Row<'_>> = g.rows.iter().collect();
    let mut caption = format!(
        "Table I layout, {}. {} Params: the deployed net's parameters (the experts: one net per \
         task); MACs / decision: its multiply-adds per decision (training.md).",
        group_title(g),
        note(&refs, &g.tasks)
    );
    if g.paper {
        caption.push_str(" *paper*: the published value (RLBench, reports/paper/).");
    }
    TableData { caption, header, rows }
}

/// Per-seed rates of a group: one row per (row, seed).
fn per_seed(g: &Group<'_>) -> TableData {
    let mut header = vec!["Method".to_string(), "seed".to_string()];
    header.extend(g.tasks.iter().map(|t| short(t)));
    header.push("Avg.".into());
    let mut rows = Vec::new();
    for r in &g.rows {
        for seed in r.seeds() {
            let mut cells = vec![r.name.clone(), seed.to_string()];
            let mut rates = Vec::new();
            for (i, t) in g.tasks.iter().enumerate() {
                match r.per_task[i].and_then(|m| m.on(t)).and_then(|s| s.get(&seed)) {
                    Some(eps) => {
                        let p = eps.iter().filter(|e| e.1).count() as f64 / eps.len().max(1) as f64;
                        rates.push(p);
                        cells.push(pct_rate(p));
                    }
                    None => cells.push("–".into()),
                }
            }
            cells.push(if rates.len() == g.tasks.len() {
                pct1(rates.iter().sum::<f64>() / rates.len() as f64)
            } else {
                "–".into()
            });
            rows.push(cells);
        }
    }
    TableData { caption: format!("Per training seed, {}: success rates (%).", group_title(g)), header, rows }
}

/// The episodes two rows share, paired by (task, training seed, episode seed): per task,
/// `(a, b)` outcomes. Tasks where they share none are left out.
pub fn paired(g: &Group<'_>, a: &Row<'_>, b: &Row<'_>) -> (Vec<String>, stats::Pairs) {
    let mut tasks = Vec::new();
    let mut pairs = Vec::new();
    for (i, t) in g.tasks.iter().enumerate() {
        let (Some(ma), Some(mb)) = (a.per_task[i].and_then(|m| m.on(t)), b.per_task[i].and_then(|m| m.on(t)))
        else {
            continue;
        };
        let mut p = Vec::new();
        for (seed, ea) in ma {
            let Some(eb) = mb.get(seed) else { continue };
            let by: BTreeMap<u64, bool> = eb.iter().copied().collect();
            p.extend(ea.iter().filter_map(|(s, x)| by.get(s).map(|y| (*x, *y))));
        }
        if !p.is_empty() {
            tasks.push(t.clone());
            pairs.push(p);
        }
    }
    (tasks, pairs)
}

/// `+3.1 [-0.5, 6.8]; 1 of 8 tasks`: B - A on the task average with its paired bootstrap
/// interval, and how many tasks differ by McNemar's exact test after Holm's correction.
fn paired_entry(g: &Group<'_>, a: &Row<'_>, b: &Row<'_>) -> String {
    let (tasks, pairs) = paired(g, a, b);
    if tasks.len() != g.tasks.len() {
        return "–".into();
    }
    let (d, (lo, hi)) = stats::paired_bootstrap_difference(&pairs, 0.95);
    let p: Vec<f64> = pairs
        .iter()
        .map(|ps| {
            stats::mcnemar_exact(
                ps.iter().filter(|x| x.0 && !x.1).count(),
                ps.iter().filter(|x| !x.0 && x.1).count(),
            )
        })
        .collect();
    let sig = stats::holm(&p).iter().filter(|&&q| q < 0.05).count();
    format!("{:+.1} [{:+.1}, {:+.1}]; {sig} of {} tasks", 100.0 * d, 100.0 * lo, 100.0 * hi, tasks.len())
}

/// Every row against the experts' row and against each baseline student (naive,
/// amalgamation, target: every method but the paper's velocity distillation), on the same
/// episodes, so that each of the paper's rankings of velocity has its paired interval.
fn paired_table(g: &Group<'_>) -> Option<TableData> {
    let base: Vec<&Row<'_>> = g.rows.iter().filter(|r| r.method != "velocity" && r.complete()).collect();
    if base.is_empty() || g.rows.len() < 2 {
        return None;
    }
    let mut header = vec!["Method".to_string()];
    header.extend(base.iter().map(|b| format!("B - {}", b.name)));
    let rows = g
        .rows
        .iter()
        .filter(|r| r.complete())
        .map(|r| {
            let mut cells = vec![r.name.clone()];
            cells.extend(
                base.iter().map(|b| if std::ptr::eq(*b, r) { "–".into() } else { paired_entry(g, b, r) }),
            );
            cells
        })
        .collect();
    Some(TableData {
        caption: format!(
            "Paired differences, {}: each row (B) against the experts and each baseline student (A: \
             naive, amalgamation, target) on the same evaluation episodes (task, training seed, episode seed): the task average's \
             difference in points with its 95% paired bootstrap interval ({BOOTSTRAP_RESAMPLES} \
             seeded resamples of episode pairs within tasks), and the tasks whose success differs by \
             McNemar's exact test after Holm's correction (family-wise 5%).",
            group_title(g)
        ),
        header,
        rows,
    })
}

fn lambda_label(r: &Row<'_>) -> Option<String> {
    match r.method {
        "naive" => Some("0".into()),
        "velocity" => Some(match r.lambda {
            Some(l) => format!("{l}"),
            None => r.per_task.iter().flatten().next()?.key.schedule.clone().unwrap_or_default(),
        }),
        _ => None,
    }
}

/// The rows of a Table II: `(column label, lambda, row)`, constants in order, then schedules.
fn lambda_rows<'a, 'g>(g: &'g Group<'a>) -> Vec<(String, Option<f64>, &'g Row<'a>)> {
    let mut v: Vec<(String, Option<f64>, &Row<'_>)> = g
        .rows
        .iter()
        .filter_map(|r| {
            let l = if r.method == "naive" { Some(0.0) } else { r.lambda };
            Some((lambda_label(r)?, l, r))
        })
        .collect();
    v.sort_by(|a, b| {
        a.1.unwrap_or(f64::INFINITY).total_cmp(&b.1.unwrap_or(f64::INFINITY)).then(a.0.cmp(&b.0))
    });
    v
}

/// Whether a group has students of two or more lambdas (a Table II).
fn has_lambda_sweep(g: &Group<'_>) -> bool {
    g.rows.iter().filter(|r| r.method == "velocity").count() >= 2
}

fn table2(g: &Group<'_>, published: &[Published], style: Style) -> TableData {
    let cols = lambda_rows(g);
    let mut header = vec![String::new(), "Single-Task".into()];
    header.extend(cols.iter().map(|c| format!("λ = {}", c.0)));
    let avg_entry = |r: &Row<'_>| match average(&r.runs(&g.tasks)).filter(|_| r.complete()) {
        Some(a) => entry(style, pct1(a.mean), (pct1(a.ci.0), pct1(a.ci.1)), false),
        None => "–".into(),
    };
    let mut measured = vec!["Avg. SR (%)".to_string(), avg_entry(&g.rows[0])];
    measured.extend(cols.iter().map(|c| avg_entry(c.2)));
    let mut rows = vec![measured];
    if g.paper {
        let mut p =
            vec![if style == Style::Markdown { "*paper*".to_string() } else { "\\quad paper".into() }];
        p.push(paper::lookup(published, "expert", None, "average").map_or("–".into(), |v| format!("{v:.1}")));
        p.extend(cols.iter().map(|c| {
            paper::lookup(published, "velocity", c.1, "average").map_or("–".into(), |v| format!("{v:.1}"))
        }));
        rows.push(p);
    }
    let refs: Vec<&Row<'_>> = std::iter::once(&g.rows[0]).chain(cols.iter().map(|c| c.2)).collect();
    TableData {
        caption: format!(
            "Table II layout, {}: task average by distillation weight (λ = 0 is the naive cell). {}",
            group_title(g),
            note(&refs, &g.tasks)
        ),
        header,
        rows,
    }
}

/// `1/8`, `1/2`, `1`, `1.5`: a budget fraction as the budget study names it.
pub fn fraction(b: f64) -> String {
    for d in [2u32, 4, 8, 16, 32] {
        let n = b * d as f64;
        if b < 1.0 && (n - 1.0).abs() < 1e-9 {
            return format!("1/{d}");
        }
    }
    format!("{b}")
}

/// A group's `budget` (the grid's axis of the budget study) and the rest of its variant.
fn budget_of(variant: &str) -> Option<(f64, String)> {
    let mut budget = None;
    let mut rest = Vec::new();
    for part in variant.split(',').filter(|p| !p.is_empty()) {
        match part.strip_prefix("budget=") {
            Some(v) => budget = Some(v.parse::<f64>().ok()?),
            None => rest.push(part),
        }
    }
    Some((budget?, rest.join(",")))
}

/// One panel of the budget study: a task set (and the rest of the variant), its experts'
/// average, and per student method its rows by budget, smallest first.
pub struct BudgetPanel<'a> {
    pub title: String,
    pub experts: Option<Average>,
    pub methods: Vec<(String, &'static str, Vec<(f64, &'a Group<'a>, &'a Row<'a>)>)>,
}

/// The budget study's panels (none when no two groups differ by `budget` alone).
pub fn budget_panels<'a>(groups: &'a [Group<'a>]) -> Vec<BudgetPanel<'a>> {
    let mut panels: Vec<(String, String, BudgetPanel<'a>)> = Vec::new();
    for g in groups {
        let Some((budget, rest)) = budget_of(&g.variant) else { continue };
        let at = match panels.iter().position(|(set, r, _)| *set == g.set && *r == rest) {
            Some(i) => i,
            None => {
                let mut title = format!("K = {}: {}", g.tasks.len(), g.tasks.join(", "));
                if !rest.is_empty() {
                    title.push_str(&format!(" ({rest})"));
                }
                let experts =
                    g.rows.first().filter(|r| r.complete()).and_then(|r| average(&r.runs(&g.tasks)));
                panels.push((
                    g.set.clone(),
                    rest.clone(),
                    BudgetPanel { title, experts, methods: Vec::new() },
                ));
                panels.len() - 1
            }
        };
        let panel = &mut panels[at].2;
        for r in g.rows.iter().filter(|r| r.method != "expert" && r.complete()) {
            match panel.methods.iter_mut().find(|m| m.0 == r.name) {
                Some(m) => m.2.push((budget, g, r)),
                None => panel.methods.push((r.name.clone(), r.method, vec![(budget, g, r)])),
            }
        }
    }
    let mut out: Vec<BudgetPanel<'a>> = panels.into_iter().map(|p| p.2).collect();
    out.retain(|p| p.methods.iter().any(|m| m.2.len() >= 2));
    for p in &mut out {
        for m in &mut p.methods {
            m.2.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
    }
    out
}

/// `budget.md` / `budget.tex`: per panel the task average by student budget, and each
/// student against the naive one of the same budget on the same episodes.
fn budget_tables(panels: &[BudgetPanel<'_>], style: Style) -> Vec<TableData> {
    let mut out = Vec::new();
    for p in panels {
        let mut budgets: Vec<f64> = p.methods.iter().flat_map(|m| m.2.iter().map(|x| x.0)).collect();
        budgets.sort_by(f64::total_cmp);
        budgets.dedup();
        let mut header = vec!["Method".to_string()];
        header.extend(budgets.iter().map(|b| format!("budget {}", fraction(*b))));
        let avg = |a: Option<Average>| match a {
            Some(a) => entry(style, pct1(a.mean), (pct1(a.ci.0), pct1(a.ci.1)), false),
            None => "–".into(),
        };
        let mut rows = vec![{
            let mut r = vec!["Experts (single-task, average)".to_string()];
            r.extend(budgets.iter().map(|_| avg(p.experts)));
            r
        }];
        for (name, _, at) in &p.methods {
            let mut r = vec![name.clone()];
            r.extend(budgets.iter().map(|b| {
                at.iter()
                    .find(|x| x.0 == *b)
                    .map_or("–".into(), |(_, g, row)| avg(average(&row.runs(&g.tasks))))
            }));
            rows.push(r);
        }
        out.push(TableData {
            caption: format!(
                "Budget study, {}: the task average (%) of each student by its training budget, as a \
                 fraction of the matched budget (the sum of its experts' steps), with its 95% \
                 stratified bootstrap interval; the experts' average does not depend on it.",
                p.title
            ),
            header: header.clone(),
            rows,
        });
        let naive = p.methods.iter().find(|m| m.1 == "naive");
        let Some(naive) = naive else { continue };
        let mut rows = Vec::new();
        for (name, _, at) in p.methods.iter().filter(|m| m.1 != "naive") {
            let mut r = vec![format!("{name} - naive")];
            r.extend(budgets.iter().map(|b| {
                match (at.iter().find(|x| x.0 == *b), naive.2.iter().find(|x| x.0 == *b)) {
                    (Some((_, g, row)), Some((_, _, base))) => paired_entry(g, base, row),
                    _ => "–".into(),
                }
            }));
            rows.push(r);
        }
        out.push(TableData {
            caption: format!(
                "Budget study, {}: each student against the naive student of the same budget on the \
                 same evaluation episodes: the task average's difference in points with its 95% paired \
                 bootstrap interval, and the tasks whose success differs by McNemar's exact test after \
                 Holm's correction.",
                p.title
            ),
            header,
            rows,
        });
    }
    out
}

/// `(method row name, K -> average)` per method across groups of different sizes, and the
/// experts' average per K.
pub fn scalability<'a>(groups: &'a [Group<'a>]) -> Vec<(String, BTreeMap<usize, Average>)> {
    let mut out: Vec<(String, BTreeMap<usize, Average>)> = Vec::new();
    for g in groups {
        for r in &g.rows {
            if !r.complete() {
                continue;
            }
            let Some(a) = average(&r.runs(&g.tasks)) else { continue };
            let mut name = r.name.clone();
            if !g.variant.is_empty() && r.method != "expert" {
                name.push_str(&format!(" ({})", g.variant));
            }
            let k = g.tasks.len();
            match out.iter_mut().find(|(n, _)| *n == name) {
                Some((_, m)) => {
                    m.entry(k).or_insert(a);
                }
                None => out.push((name, BTreeMap::from([(k, a)]))),
            }
        }
    }
    out
}

fn scal_table(series: &[(String, BTreeMap<usize, Average>)], style: Style) -> TableData {
    let mut ks: Vec<usize> = series.iter().flat_map(|s| s.1.keys().copied()).collect();
    ks.sort();
    ks.dedup();
    let mut header = vec!["Method".to_string()];
    header.extend(ks.iter().map(|k| format!("K = {k}")));
    let rows = series
        .iter()
        .map(|(name, m)| {
            let mut cells = vec![name.clone()];
            cells.extend(ks.iter().map(|k| match m.get(k) {
                Some(a) => entry(style, pct1(a.mean), (pct1(a.ci.0), pct1(a.ci.1)), false),
                None => "–".into(),
            }));
            cells
        })
        .collect();
    TableData {
        caption: format!(
            "Scalability: task average (%) by number of tasks K, with 95% stratified bootstrap intervals \
             ({BOOTSTRAP_RESAMPLES} seeded resamples; tasks as strata, seeds and episodes resampled). The \
             expert row is the average of the K single-task experts of the same tasks."
        ),
        header,
        rows,
    }
}

fn csv(groups: &[Group<'_>], published: &[Published]) -> String {
    let mut s = String::from(
        "task_set,variant,row,method,lambda,task,seeds,episodes,successes,rate,lo95,hi95,iqm,iqm_lo95,iqm_hi95,paper\n",
    );
    let opt = |v: Option<f64>| v.map(|x| format!("{x}")).unwrap_or_default();
    for g in groups {
        for r in &g.rows {
            let head = format!(
                "{},{},{},{},{}",
                csv_field(&g.set),
                csv_field(&g.variant),
                csv_field(&r.name),
                r.method,
                opt(r.lambda)
            );
            for (i, t) in g.tasks.iter().enumerate() {
                let Some(m) = r.per_task[i] else { continue };
                let Some((k, n)) = m.pooled(t) else { continue };
                let (lo, hi) = stats::wilson(k, n, 0.95);
                let pub_v = if g.paper { paper::lookup(published, r.method, r.lambda, t) } else { None };
                s.push_str(&format!(
                    "{head},{t},{},{n},{k},{:.4},{lo:.4},{hi:.4},,,,{}\n",
                    m.on(t).map_or(0, BTreeMap::len),
                    k as f64 / n.max(1) as f64,
                    opt(pub_v)
                ));
            }
            if let Some(a) = average(&r.runs(&g.tasks)).filter(|_| r.complete()) {
                let pub_v =
                    if g.paper { paper::lookup(published, r.method, r.lambda, "average") } else { None };
                s.push_str(&format!(
                    "{head},average,{},,,{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{}\n",
                    r.seeds().len(),
                    a.mean,
                    a.ci.0,
                    a.ci.1,
                    a.iqm,
                    a.iqm_ci.0,
                    a.iqm_ci.1,
                    opt(pub_v)
                ));
            }
        }
    }
    s
}

/// The table files of a Panda archive (nothing when no model was evaluated), with each
/// model's size from `trained`, and a note under `success_table.md`'s title when a compared
/// model was still improving ([`training::improving_note`]).
pub fn tables(view: &ReportView<'_>, models: &[Model], trained: &[training::Trained]) -> Vec<ReportFile> {
    let groups = groups(models);
    if groups.is_empty() {
        return Vec::new();
    }
    let mut sizes = Sizes::new();
    for t in trained {
        if let Some(s) = t.size {
            sizes.entry(t.key.clone()).or_insert(s);
        }
    }
    let sizes = &sizes;
    let published = paper::published();
    let title = format!("{}: success rates", view.manifest.spec_name);
    let mut out = Vec::new();
    let both = |f: &dyn Fn(Style) -> Vec<TableData>| -> (String, String) {
        (markdown(&title, &f(Style::Markdown)), latex(&f(Style::Latex)))
    };
    let (md, tex) = both(&|st| {
        groups
            .iter()
            .flat_map(|g| {
                [Some(table1(g, &published, sizes, st)), Some(per_seed(g)), paired_table(g)]
                    .into_iter()
                    .flatten()
            })
            .collect()
    });
    let md = match training::improving_note(trained) {
        Some(note) => crate::core::report::with_note("success_table.md", md.into_bytes(), &note),
        None => md.into_bytes(),
    };
    out.push(("success_table.md".to_string(), md));
    out.push(("success_table.tex".to_string(), tex.into_bytes()));
    out.push(("success_table.csv".to_string(), csv(&groups, &published).into_bytes()));
    let lam: Vec<&Group<'_>> = groups.iter().filter(|g| has_lambda_sweep(g)).collect();
    if !lam.is_empty() {
        let (md, tex) = both(&|st| lam.iter().map(|g| table2(g, &published, st)).collect());
        out.push(("lambda_table.md".to_string(), md.into_bytes()));
        out.push(("lambda_table.tex".to_string(), tex.into_bytes()));
    }
    let panels = budget_panels(&groups);
    if !panels.is_empty() {
        let title = format!("{}: success by training budget", view.manifest.spec_name);
        out.push((
            "budget.md".to_string(),
            markdown(&title, &budget_tables(&panels, Style::Markdown)).into_bytes(),
        ));
        out.push(("budget.tex".to_string(), latex(&budget_tables(&panels, Style::Latex)).into_bytes()));
    }
    let mut ks: Vec<usize> = groups.iter().map(|g| g.tasks.len()).collect();
    ks.sort();
    ks.dedup();
    if ks.len() >= 2 {
        let series = scalability(&groups);
        let (md, tex) = both(&|st| vec![scal_table(&series, st)]);
        out.push(("scalability.md".to_string(), md.into_bytes()));
        out.push(("scalability.tex".to_string(), tex.into_bytes()));
    }
    out
}

/// The rows of a Table II (for the λ figure): `(label, lambda, average)`, and the experts'.
pub fn lambda_series(g: &Group<'_>) -> (Vec<(String, Option<f64>, Average)>, Option<Average>) {
    let experts = average(&g.rows[0].runs(&g.tasks)).filter(|_| g.rows[0].complete());
    let cols = lambda_rows(g)
        .into_iter()
        .filter(|c| c.2.complete())
        .filter_map(|(l, v, r)| Some((l, v, average(&r.runs(&g.tasks))?)))
        .collect();
    (cols, experts)
}

pub fn lambda_groups<'a, 'g>(groups: &'g [Group<'a>]) -> Vec<&'g Group<'a>> {
    groups.iter().filter(|g| has_lambda_sweep(g)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(method: &str, set: &str, lambda: Option<f64>, rates: &[(&str, u64, usize)]) -> Model {
        let label = match method {
            "expert" => format!("expert[{set}]"),
            "velocity" => format!("velocity[{}]", lambda.unwrap()),
            m => m.to_string(),
        };
        let mut runs: BTreeMap<String, BTreeMap<u64, Vec<(u64, bool)>>> = BTreeMap::new();
        for &(task, seed, wins) in rates {
            let eps = (0..10).map(|i| (i, (i as usize) < wins)).collect();
            runs.entry(task.into()).or_default().insert(seed, eps);
        }
        Model {
            key: ModelKey {
                task_set: set.into(),
                variant: String::new(),
                method: method.into(),
                label,
                schedule: lambda.map(|l| format!("{l}")),
            },
            lambda,
            runs,
        }
    }

    fn fixture() -> Vec<Model> {
        vec![
            model("expert", "a", None, &[("a", 0, 7), ("a", 1, 5)]),
            model("expert", "b", None, &[("b", 0, 2), ("b", 1, 4)]),
            model("naive", "a,b", None, &[("a", 0, 6), ("b", 0, 3), ("a", 1, 6), ("b", 1, 3)]),
            model("velocity", "a,b", Some(0.5), &[("a", 0, 9), ("b", 0, 8), ("a", 1, 9), ("b", 1, 6)]),
            model("velocity", "a,b", Some(1.0), &[("a", 0, 1), ("b", 0, 1), ("a", 1, 1), ("b", 1, 1)]),
        ]
    }

    #[test]
    fn table_one_pools_seeds_and_bolds_the_best() {
        let models = fixture();
        let gs = groups(&models);
        assert_eq!(gs.len(), 1);
        let g = &gs[0];
        assert_eq!(g.rows.len(), 4);
        assert_eq!(g.rows[0].name, "Expert (single-task)");
        let t = table1(g, &[], &Sizes::new(), Style::Markdown);
        // Expert on a: 12 of 20 pooled; Wilson [39, 78].
        let (lo, hi) = stats::wilson(12, 20, 0.95);
        assert_eq!(t.rows[0][1], format!("60 [{}, {}]", pct(lo), pct(hi)));
        // Velocity 0.5 is best on both tasks: 18/20 and 14/20.
        assert!(t.rows[2][1].starts_with("**90**") && t.rows[2][2].starts_with("**70**"), "{:?}", t.rows[2]);
        // Its average: (0.9 + 0.7) / 2 = 80.0.
        assert!(t.rows[2][3].starts_with("80.0 ["), "{:?}", t.rows[2]);
        // Per seed: the experts' seed 1 average (0.5 + 0.4) / 2.
        let s = per_seed(g);
        assert_eq!(s.rows[1], ["Expert (single-task)", "1", "50", "40", "45.0"]);
        assert!(
            t.caption.contains("10 evaluation episodes") && t.caption.contains("2 training seeds (0, 1)")
        );
    }

    #[test]
    fn paired_differences_join_the_same_episodes() {
        let models = fixture();
        let gs = groups(&models);
        let g = &gs[0];
        // Velocity 0.5 (row 2) against naive (row 1): a 18/20 vs 12/20, b 14/20 vs 6/20; the
        // fixture's successes are the first k episodes, so every naive success is one of
        // velocity's: b = 0 and c = 6 and 8 discordant pairs.
        let (tasks, pairs) = paired(g, &g.rows[1], &g.rows[2]);
        assert_eq!(tasks, ["a", "b"]);
        assert_eq!(pairs[0].len(), 20);
        assert_eq!(pairs[1].iter().filter(|p| !p.0 && p.1).count(), 8);
        let e = paired_entry(g, &g.rows[1], &g.rows[2]);
        assert!(e.starts_with("+35.0 ["), "{e}");
        let t = paired_table(g).unwrap();
        assert_eq!(t.header, ["Method", "B - Expert (single-task)", "B - Naive multi-task"]);
        assert_eq!(t.rows[1][2], "–", "naive against itself");
        // A target student is a baseline: every row, velocity's included, is paired against
        // it, and no velocity row is a column.
        let mut models = fixture();
        models.push(model("target", "a,b", None, &[("a", 0, 5), ("b", 0, 2), ("a", 1, 4), ("b", 1, 2)]));
        let gs = groups(&models);
        let t = paired_table(&gs[0]).unwrap();
        assert_eq!(
            t.header,
            ["Method", "B - Expert (single-task)", "B - Naive multi-task", "B - Target distillation"]
        );
        let velocity = t.rows.iter().find(|r| r[0] == "Velocity λ=0.5").unwrap();
        // Velocity 0.5 against target: a 18/20 vs 9/20, b 14/20 vs 4/20: (45 + 50) / 2 points.
        assert!(velocity[3].starts_with("+47.5 ["), "{velocity:?}");
    }

    #[test]
    fn table_two_orders_lambdas_with_naive_as_zero() {
        let models = fixture();
        let gs = groups(&models);
        assert!(has_lambda_sweep(&gs[0]));
        let t = table2(&gs[0], &[], Style::Markdown);
        assert_eq!(t.header, ["", "Single-Task", "λ = 0", "λ = 0.5", "λ = 1"]);
        assert!(t.rows[0][2].starts_with("45.0 ["), "{:?}", t.rows[0]);
        assert!(t.rows[0][4].starts_with("10.0 ["));
    }

    #[test]
    fn paper_rows_follow_the_papers_task_set() {
        let tasks: Vec<(&str, u64, usize)> = table1_tasks().into_iter().map(|t| (t, 0u64, 5usize)).collect();
        let set = table1_tasks().join(",");
        let mut models: Vec<Model> =
            table1_tasks().into_iter().map(|t| model("expert", t, None, &[(t, 0, 5)])).collect();
        models.push(model("naive", &set, None, &tasks));
        let published = paper::published();
        let gs = groups(&models);
        assert!(gs[0].paper);
        // Sizes: every expert 1.41 M parameters, the student twice as wide.
        let mut sizes = Sizes::new();
        for m in &models {
            let s = if m.is(MethodName::Expert) { (1_410_000, 2_000_000) } else { (5_200_000, 7_000_000) };
            sizes.insert(m.key.clone(), training::Size { parameters: s.0, macs: s.1 });
        }
        let t = table1(&gs[0], &published, &sizes, Style::Markdown);
        assert_eq!(t.rows[1][0], "*paper*");
        assert_eq!(t.rows[1][1], "*70*");
        assert_eq!(t.rows[3][9], "*61.4*");
        assert_eq!(t.header[11..], ["Params", "MACs / decision"]);
        assert_eq!(t.rows[0][11..], ["8 x 1.41 M", "2.00 M"], "one expert per task, one runs per decision");
        assert_eq!(t.rows[2][11..], ["5.20 M", "7.00 M"]);
        assert_eq!(t.rows[1][11..], ["*–*", "*–*"]);
        // Without a size (an archive whose plan lacks the cell): a dash, not a guess.
        let t = table1(&gs[0], &published, &Sizes::new(), Style::Markdown);
        assert_eq!(t.rows[2][11..], ["–", "–"]);
        let tex = table1(&gs[0], &published, &sizes, Style::Latex);
        assert_eq!(tex.rows[0][1], "$50_{\\,[24,76]}$", "ties everywhere: nothing in bold");
    }

    #[test]
    fn the_budget_study_lines_up_students_by_budget_against_naive() {
        let at = |mut m: Model, variant: &str| {
            m.key.variant = variant.into();
            m
        };
        let ab = |wins: usize| [("a", 0, wins), ("b", 0, wins)];
        let mut models = vec![
            at(model("expert", "a", None, &[("a", 0, 8)]), "budget=0.25"),
            at(model("expert", "b", None, &[("b", 0, 6)]), "budget=0.25"),
        ];
        for (b, naive, vel) in [("0.25", 1, 4), ("0.5", 3, 5), ("1", 6, 6)] {
            models.push(at(model("naive", "a,b", None, &ab(naive)), &format!("budget={b}")));
            models.push(at(model("velocity", "a,b", Some(0.5), &ab(vel)), &format!("budget={b}")));
        }
        let gs = groups(&models);
        let panels = budget_panels(&gs);
        assert_eq!(panels.len(), 1);
        let p = &panels[0];
        assert!((p.experts.unwrap().mean - 0.7).abs() < 1e-12);
        let budgets: Vec<Vec<f64>> = p.methods.iter().map(|m| m.2.iter().map(|x| x.0).collect()).collect();
        assert_eq!(budgets, vec![vec![0.25, 0.5, 1.0]; 2], "smallest first, per method");
        let t = budget_tables(&panels, Style::Markdown);
        assert_eq!(t[0].header, ["Method", "budget 1/4", "budget 1/2", "budget 1"]);
        assert!(
            t[0].rows[1][1].starts_with("10.0 [") && t[0].rows[2][1].starts_with("40.0 ["),
            "{:?}",
            t[0].rows
        );
        // Velocity against naive of the same budget: +30, +20, 0 points.
        assert_eq!(t[1].rows.len(), 1);
        let d: Vec<&str> = t[1].rows[0][1..].iter().map(|c| c.split(' ').next().unwrap()).collect();
        assert_eq!(d, ["+30.0", "+20.0", "+0.0"]);
        // No budget axis, no study.
        assert!(budget_panels(&groups(&fixture())).is_empty());
        assert_eq!(
            [fraction(0.125), fraction(0.5), fraction(1.0), fraction(1.5)],
            ["1/8", "1/2", "1", "1.5"]
        );
    }
}
