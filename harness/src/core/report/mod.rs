//! Tables and figures, regenerated from an archive alone (its manifest and parquet tables),
//! after checking it against its checksums.
//!
//! The core writes `metrics.csv` (the metrics in long form, aggregated over seeds: mean, a
//! 95% interval (Wilson over the pooled episodes for a rate, Student-t over seeds otherwise),
//! n) for every suite; the archive's suite adds its own pieces (the toy: its
//! tables in Markdown and LaTeX and its figure; the Panda: its demo table), built with the
//! helpers here.

pub mod frame;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::style::FontStyle;
use statrs::distribution::{ContinuousCDF, StudentsT};

use super::archive::{Archive, ArchiveError, Manifest, atomic_write};
use super::method::MethodName;
use frame::{MetricRow, ModelKey};

/// A report file: its name in the report folder and its bytes.
pub type ReportFile = (String, Vec<u8>);

static FONT: Once = Once::new();
const FONT_BYTES: &[u8] = include_bytes!("../../../../assets/fonts/DejaVuSans.ttf");

/// Registers the shipped font (DejaVu Sans) as plotters' `sans-serif`, once per process.
pub fn register_font() {
    FONT.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT_BYTES);
    });
}

/// An RGB buffer (as plotters' bitmap backend fills it) encoded as PNG.
pub fn png_bytes(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().map_err(|e| e.to_string())?;
        wr.write_image_data(rgb).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// [`png_bytes`] at the best compression with the Paeth filter: the smallest files, for
/// pictures kept by the dozen (the README's snapshots, a report's strips).
pub fn png_bytes_small(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Best);
        enc.set_filter(png::FilterType::Paeth);
        let mut wr = enc.write_header().map_err(|e| e.to_string())?;
        wr.write_image_data(rgb).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// A figure drawn the same way onto any plotters backend (so PNG and SVG match).
pub trait Figure {
    /// Width and height in pixels.
    fn size(&self) -> (u32, u32);
    fn draw<DB: plotters::prelude::DrawingBackend>(
        &self,
        root: plotters::prelude::DrawingArea<DB, plotters::coord::Shift>,
    ) -> Result<(), String>
    where
        DB::ErrorType: 'static;
}

/// `(stem.png, stem.svg)` of a figure.
pub fn render(stem: &str, fig: &impl Figure) -> Result<Vec<ReportFile>, String> {
    use plotters::prelude::{BitMapBackend, IntoDrawingArea, SVGBackend};
    register_font();
    let (w, h) = fig.size();
    let mut svg = String::new();
    fig.draw(SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area())?;
    let mut raw = vec![0u8; (w * h * 3) as usize];
    fig.draw(BitMapBackend::with_buffer(&mut raw, (w, h)).into_drawing_area())?;
    Ok(vec![(format!("{stem}.png"), png_bytes(&raw, w, h)?), (format!("{stem}.svg"), svg.into_bytes())])
}

/// Mean, 95% half-interval (Student t; none for one value) and count of `xs`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agg {
    pub n: usize,
    pub mean: f64,
    pub half: Option<f64>,
}

pub fn aggregate(xs: &[f64]) -> Agg {
    let n = xs.len();
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return Agg { n, mean, half: None };
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let t = StudentsT::new(0.0, 1.0, (n - 1) as f64).expect("n > 1").inverse_cdf(0.975);
    Agg { n, mean, half: Some(t * (var / n as f64).sqrt()) }
}

fn method_rank(m: &str) -> usize {
    MethodName::ALL.iter().position(|x| x.as_str() == m).unwrap_or(MethodName::ALL.len())
}

pub use super::stats::wilson;

/// A model's name in tables: `Expert (a)`, `Velocity λ=0.5`; a data cell by its label.
pub fn display_name(m: &ModelKey) -> String {
    let Some(method) = m.method_name() else {
        return m.label.clone();
    };
    match method {
        MethodName::Expert => {
            format!("Expert ({})", m.label.trim_start_matches("expert[").trim_end_matches(']'))
        }
        MethodName::Naive => "Naive multi-task".into(),
        MethodName::Amalgamation => "Amalgamation".into(),
        MethodName::Target => "Target distillation".into(),
        MethodName::Velocity => format!("Velocity λ={}", m.schedule.as_deref().unwrap_or("?")),
    }
}

fn model_order(a: &ModelKey, b: &ModelKey, lambdas: &BTreeMap<ModelKey, Option<f64>>) -> std::cmp::Ordering {
    (a.task_set.as_str(), a.variant.as_str(), method_rank(&a.method))
        .cmp(&(b.task_set.as_str(), b.variant.as_str(), method_rank(&b.method)))
        .then_with(|| {
            let la = lambdas.get(a).copied().flatten().unwrap_or(f64::INFINITY);
            let lb = lambdas.get(b).copied().flatten().unwrap_or(f64::INFINITY);
            la.total_cmp(&lb)
        })
        .then_with(|| a.label.cmp(&b.label))
}

/// `(model, metric, task) -> values over seeds`, and models in table order.
pub struct Summary {
    pub models: Vec<ModelKey>,
    pub lambda: BTreeMap<ModelKey, Option<f64>>,
    pub values: BTreeMap<(ModelKey, String, Option<String>), Vec<f64>>,
    /// Beside each value, the episodes or samples it is over (its row's `n`).
    pub counts: BTreeMap<(ModelKey, String, Option<String>), Vec<u64>>,
}

pub fn summarize(rows: &[MetricRow]) -> Summary {
    let mut values: BTreeMap<(ModelKey, String, Option<String>), Vec<f64>> = BTreeMap::new();
    let mut counts: BTreeMap<(ModelKey, String, Option<String>), Vec<u64>> = BTreeMap::new();
    let mut lambda = BTreeMap::new();
    for r in rows {
        let key = (r.model.clone(), r.metric.clone(), r.task.clone());
        values.entry(key.clone()).or_default().push(r.value);
        counts.entry(key).or_default().push(r.n);
        lambda.insert(r.model.clone(), r.lambda);
    }
    let mut models: Vec<ModelKey> = lambda.keys().cloned().collect();
    models.sort_by(|a, b| model_order(a, b, &lambda));
    Summary { models, lambda, values, counts }
}

impl Summary {
    pub fn get(&self, m: &ModelKey, metric: &str, task: Option<&str>) -> Option<Agg> {
        self.values.get(&(m.clone(), metric.to_string(), task.map(str::to_string))).map(|v| aggregate(v))
    }

    /// The `(task set, variant)` groups a report shows: one per student task set; experts
    /// alone form groups only when no student was trained.
    pub fn groups(&self) -> Vec<(String, String)> {
        let mut g: Vec<(String, String)> = self
            .models
            .iter()
            .filter(|m| !m.is(MethodName::Expert))
            .map(|m| (m.task_set.clone(), m.variant.clone()))
            .collect();
        if g.is_empty() {
            g = self.models.iter().map(|m| (m.task_set.clone(), m.variant.clone())).collect();
        }
        g.sort();
        g.dedup();
        g
    }

    /// The models of a group, in table order: the experts of its tasks, then its students.
    pub fn group_models(&self, set: &str, variant: &str) -> Vec<&ModelKey> {
        let tasks: Vec<&str> = set.split(',').collect();
        let mut out: Vec<&ModelKey> = tasks
            .iter()
            .filter_map(|t| {
                self.models
                    .iter()
                    .find(|m| m.is(MethodName::Expert) && m.variant == variant && m.task_set == *t)
            })
            .collect();
        out.extend(
            self.models
                .iter()
                .filter(|m| !m.is(MethodName::Expert) && m.variant == variant && m.task_set == set),
        );
        if out.is_empty() {
            out.extend(self.models.iter().filter(|m| m.variant == variant && m.task_set == set));
        }
        out
    }
}

/// How a cell of a table shows an aggregate.
#[derive(Clone, Copy)]
pub enum Style {
    Markdown,
    Latex,
}

pub fn fmt_agg(a: Option<Agg>, style: Style) -> String {
    match a {
        None => "–".into(),
        Some(a) => match (a.half, style) {
            (None, _) => format!("{:.3}", a.mean),
            (Some(h), Style::Markdown) => format!("{:.3} ± {:.3}", a.mean, h),
            (Some(h), Style::Latex) => format!("${:.3} \\pm {:.3}$", a.mean, h),
        },
    }
}

/// A table of a report: a caption, a header row and rows of cells.
pub struct TableData {
    pub caption: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

pub fn markdown(title: &str, tables: &[TableData]) -> String {
    let mut s = format!("# {title}\n");
    for t in tables {
        s.push_str(&format!("\n{}\n\n", t.caption));
        s.push_str(&format!("| {} |\n", t.header.join(" | ")));
        s.push_str(&format!("|{}|\n", t.header.iter().map(|_| "---").collect::<Vec<_>>().join("|")));
        for r in &t.rows {
            s.push_str(&format!("| {} |\n", r.join(" | ")));
        }
    }
    s
}

fn latex_escape(s: &str) -> String {
    s.replace('\\', "\\textbackslash{}")
        .replace('_', "\\_")
        .replace('&', "\\&")
        .replace('%', "\\%")
        .replace('#', "\\#")
        .replace('λ', "$\\lambda$")
        .replace('±', "$\\pm$")
}

/// A caption or note in LaTeX: escaped as a cell is, with the Markdown it shares with the
/// `.md` files (`*emphasis*`, `` `code` ``) as `\emph{}` and `\texttt{}`.
pub fn latex_text(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find(['*', '`']) {
        let mark = &rest[i..i + 1];
        match rest[i + 1..].find(mark) {
            Some(j) if j > 0 => {
                out.push_str(&latex_escape(&rest[..i]));
                let inner = latex_escape(&rest[i + 1..i + 1 + j]);
                out.push_str(&if mark == "*" {
                    format!("\\emph{{{inner}}}")
                } else {
                    format!("\\texttt{{{inner}}}")
                });
                rest = &rest[i + 2 + j..];
            }
            _ => {
                out.push_str(&latex_escape(&rest[..=i]));
                rest = &rest[i + 1..];
            }
        }
    }
    out.push_str(&latex_escape(rest));
    out
}

/// A cell already in LaTeX (a math entry, an indented row label) passes as it is.
fn is_latex(c: &str) -> bool {
    c.starts_with('$') || c.starts_with("\\quad ")
}

pub fn latex(tables: &[TableData]) -> String {
    let mut s = String::from("% Generated by `flowdistill report`; needs \\usepackage{booktabs}.\n");
    for t in tables {
        s.push_str("\\begin{table}[t]\n\\centering\n");
        s.push_str(&format!("\\caption{{{}}}\n\\footnotesize\n", latex_text(&t.caption)));
        s.push_str(&format!("\\begin{{tabular}}{{l{}}}\n\\toprule\n", "c".repeat(t.header.len() - 1)));
        s.push_str(&format!(
            "{} \\\\\n\\midrule\n",
            t.header.iter().map(|h| latex_escape(h)).collect::<Vec<_>>().join(" & ")
        ));
        for r in &t.rows {
            let cells: Vec<String> =
                r.iter().map(|c| if is_latex(c) { c.clone() } else { latex_escape(c) }).collect();
            s.push_str(&format!("{} \\\\\n", cells.join(" & ")));
        }
        s.push_str("\\bottomrule\n\\end{tabular}\n\\end{table}\n\n");
    }
    s
}

pub fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
}

/// A rate's pooled successes and trials over its seeds' rows, when every row is a fraction
/// of a count (`*_rate` metrics: `value` successes of `n` trials).
fn pooled_rate(metric: &str, vals: &[f64], counts: Option<&Vec<u64>>) -> Option<(usize, usize)> {
    let counts = counts?;
    if !metric.ends_with("_rate") || counts.len() != vals.len() || counts.contains(&0) {
        return None;
    }
    if vals.iter().any(|v| !(0.0..=1.0).contains(v)) {
        return None;
    }
    let k: f64 = vals.iter().zip(counts).map(|(v, &n)| (v * n as f64).round()).sum();
    Some((k as usize, counts.iter().sum::<u64>() as usize))
}

/// `metrics.csv`: every metric in long form, aggregated over training seeds. A rate
/// (`*_rate`) has its 95% Wilson interval over the pooled episodes (never outside [0, 1]);
/// any other metric a Student-t interval over seeds; the `interval` column says which.
fn csv(s: &Summary) -> String {
    let mut out =
        String::from("task_set,variant,method,label,lambda,metric,task,n,mean,ci95_low,ci95_high,interval\n");
    for m in &s.models {
        for (key, vals) in s.values.range((m.clone(), String::new(), None)..) {
            let (mk, metric, task) = key;
            if mk != m {
                break;
            }
            let a = aggregate(vals);
            let (lo, hi, interval) = match (pooled_rate(metric, vals, s.counts.get(key)), a.half) {
                (Some((k, n)), _) => {
                    let (lo, hi) = wilson(k, n, 0.95);
                    (format!("{lo}"), format!("{hi}"), "wilson")
                }
                (None, Some(h)) => (format!("{}", a.mean - h), format!("{}", a.mean + h), "t"),
                (None, None) => (String::new(), String::new(), ""),
            };
            out.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{},{}\n",
                csv_field(&m.task_set),
                csv_field(&m.variant),
                m.method,
                csv_field(&m.label),
                m.schedule.as_deref().map(csv_field).unwrap_or_default(),
                metric,
                task.as_deref().unwrap_or(""),
                a.n,
                a.mean,
                lo,
                hi,
                interval
            ));
        }
    }
    out
}

/// The file of a report folder that names the archive it came from.
pub const SOURCE_FILE: &str = "archive.json";

/// `archive.json` of a report: which archive it is of. An archive and its light copy give
/// the same one ([`Archive::identity`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Source {
    /// The spec's name.
    pub archive: String,
    pub suite: String,
    /// [`Archive::identity`]: the blake3 of its manifest (before pruning).
    pub manifest_blake3: String,
    /// The revision the archive was computed at.
    pub revision: String,
}

/// Whether a report of the archive of spec `spec_name` (suite `suite`) may be written into
/// `out`: yes when `out` is empty or absent, or holds a report of the same spec and suite;
/// otherwise only with `force`. What a report of another archive, or a folder of files of
/// no named archive, would lose is refused up front, before anything runs.
pub fn check_target(out: &Path, suite: &str, spec_name: &str, force: bool) -> Result<(), ArchiveError> {
    if force {
        return Ok(());
    }
    let refuse = |what: String| ArchiveError::Refused {
        path: out.to_path_buf(),
        message: format!(
            "{what}; a report of {spec_name:?} is not written over it without --force (or choose another folder: --report DIR, report --out DIR)"
        ),
    };
    let src = out.join(SOURCE_FILE);
    if src.is_file() {
        let s: Source = super::archive::read_json(&src)?;
        if s.suite != suite || s.archive != spec_name {
            return Err(refuse(format!(
                "holds the report of another archive ({:?}, suite {})",
                s.archive, s.suite
            )));
        }
        return Ok(());
    }
    let has_files = std::fs::read_dir(out).map(|mut d| d.next().is_some()).unwrap_or(false);
    if has_files {
        return Err(refuse("holds files that no archive.json says are a report of this archive".into()));
    }
    Ok(())
}

/// What a suite's report reads: the manifest, the metrics summary and the tables.
pub struct ReportView<'a> {
    pub archive: &'a Archive,
    pub manifest: &'a Manifest,
    pub summary: &'a Summary,
}

/// The suites whose pieces a report draws: [`crate::core::suite::Registry`] is one.
pub trait SuiteReports {
    /// The names of the suites there are.
    fn names(&self) -> Vec<&'static str>;
    /// Suite `suite`'s pieces of the report of `view`; none when there is no such suite.
    fn report(&self, suite: &str, view: &ReportView<'_>) -> Option<Result<Vec<ReportFile>, ArchiveError>>;
}

/// Writes the whole report for `archive` into `out` after verifying it: `metrics.csv`, then
/// its suite's pieces, then `archive.json` naming the archive ([`Source`]). A folder that
/// holds another archive's report is refused unless `force` ([`check_target`]). Returns the
/// files written.
pub fn write(
    archive: &Archive,
    out: &Path,
    registry: &dyn SuiteReports,
    force: bool,
) -> Result<Vec<PathBuf>, ArchiveError> {
    let manifest = archive.open_verified()?;
    check_target(out, &manifest.suite, &manifest.spec_name, force)?;
    let source = Source {
        archive: manifest.spec_name.clone(),
        suite: manifest.suite.clone(),
        manifest_blake3: archive.identity()?,
        revision: manifest.revision.clone(),
    };
    let unknown = || ArchiveError::Invalid {
        path: archive.manifest_path(),
        message: format!(
            "suite {:?} is not known to this build; expected one of {}",
            manifest.suite,
            registry.names().join(", ")
        ),
    };
    if !registry.names().contains(&manifest.suite.as_str()) {
        return Err(unknown());
    }
    let rows = frame::metrics(archive, &manifest)?;
    let summary = summarize(&rows);
    // The manifest lists the unfinished cells' ids; their labels and reasons are read only
    // when there are any.
    let note = if manifest.failed.is_empty() && manifest.skipped.is_empty() {
        None
    } else {
        let (unfinished, total) = frame::unfinished(archive, &manifest)?;
        unfinished_note(&unfinished, total)
    };
    let mut files = Vec::new();
    let mut put = |name: &str, bytes: &[u8]| -> Result<(), ArchiveError> {
        let p = out.join(name);
        atomic_write(&p, bytes)?;
        files.push(p);
        Ok(())
    };
    put("metrics.csv", csv(&summary).as_bytes())?;
    let view = ReportView { archive, manifest: &manifest, summary: &summary };
    for (name, bytes) in registry.report(&manifest.suite, &view).ok_or_else(unknown)?? {
        let bytes = match &note {
            Some(n) => with_note(&name, bytes, n),
            None => bytes,
        };
        put(&name, &bytes)?;
    }
    let mut bytes = serde_json::to_vec_pretty(&source).expect("serialises");
    bytes.push(b'\n');
    put(SOURCE_FILE, &bytes)?;
    Ok(files)
}

/// The line every Markdown and LaTeX file of a report carries under its title when cells
/// of the archive's plan have no result (a run stopped early, `run --tables-only`, a failed
/// cell): which, and why. None when every cell finished, so a complete archive's report is
/// unchanged by it.
pub fn unfinished_note(cells: &[frame::Unfinished], total: usize) -> Option<String> {
    if cells.is_empty() {
        return None;
    }
    let list: Vec<String> = cells
        .iter()
        .map(|c| {
            // What tells apart the cells of one label: a student's task-set size, the
            // variant, the seed (`naive, K = 2, budget=0.125, seed 0`).
            let mut at = String::new();
            if let Some(k) = c.k {
                at.push_str(&format!(", K = {k}"));
            }
            if !c.variant.is_empty() {
                at.push_str(&format!(", {}", c.variant));
            }
            if let Some(s) = c.seed {
                at.push_str(&format!(", seed {s}"));
            }
            let reason = c.reason.lines().next().unwrap_or("").trim();
            let why = if reason == "not run" {
                reason.to_string()
            } else if reason.is_empty() {
                c.status.clone()
            } else if reason.chars().count() > 80 {
                format!("{}: {}…", c.status, reason.chars().take(80).collect::<String>())
            } else {
                format!("{}: {reason}", c.status)
            };
            format!("{}{at} ({why})", c.label)
        })
        .collect();
    Some(format!(
        "Unfinished: {} of the plan's {total} cells have no result, so their rows (and the \
         comparisons that need them) are missing here: {}.",
        cells.len(),
        list.join("; ")
    ))
}

/// `bytes` of the report file `name` with `note` under its title: a paragraph in Markdown,
/// a comment in LaTeX; other files as they are.
pub fn with_note(name: &str, bytes: Vec<u8>, note: &str) -> Vec<u8> {
    let (title, insert) = if name.ends_with(".md") {
        ("# ", format!("\n{note}\n"))
    } else if name.ends_with(".tex") {
        ("%", format!("% {note}\n"))
    } else {
        return bytes;
    };
    let text = match String::from_utf8(bytes) {
        Ok(t) => t,
        Err(e) => return e.into_bytes(),
    };
    match text.split_once('\n') {
        Some((first, rest)) if first.starts_with(title) => format!("{first}\n{insert}{rest}").into_bytes(),
        _ if title == "# " => format!("{note}\n\n{text}").into_bytes(),
        _ => format!("{insert}{text}").into_bytes(),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn wilson_matches_published_values() {
        // 95% intervals: 0 of 100 is [0, 3.70%], 95 of 100 [88.8%, 97.8%], 50 of 100 [40.4%, 59.6%].
        let close = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).abs() < 5e-4 && (a.1 - b.1).abs() < 5e-4;
        assert!(close(super::wilson(0, 100, 0.95), (0.0, 0.0370)));
        assert!(close(super::wilson(95, 100, 0.95), (0.8883, 0.9785)));
        assert!(close(super::wilson(50, 100, 0.95), (0.4038, 0.5962)));
        assert_eq!(super::wilson(0, 0, 0.95), (0.0, 1.0));
    }

    use super::*;

    #[test]
    fn interval_by_hand() {
        // n = 3, mean 2, s = 1, t_{0.975, 2} = 4.302653
        let a = aggregate(&[1.0, 2.0, 3.0]);
        assert_eq!(a.n, 3);
        assert!((a.mean - 2.0).abs() < 1e-12);
        assert!((a.half.unwrap() - 4.302653 / 3f64.sqrt()).abs() < 1e-5);
        assert_eq!(aggregate(&[5.0]).half, None);
    }

    #[test]
    fn unfinished_cells_are_named_under_each_title() {
        let cell = |label: &str, seed, status: &str, reason: &str| frame::Unfinished {
            label: label.into(),
            k: None,
            variant: String::new(),
            seed,
            status: status.into(),
            reason: reason.into(),
        };
        assert_eq!(unfinished_note(&[], 9), None);
        let long = format!("training diverged\n{}", "x".repeat(200));
        let note = unfinished_note(
            &[
                cell("naive", Some(1), "failed", "not run"),
                cell("demos[a]", None, "failed", &long),
                cell("velocity[0.5]", Some(1), "skipped", "dependency demos[a] failed"),
            ],
            9,
        )
        .unwrap();
        assert_eq!(
            note,
            "Unfinished: 3 of the plan's 9 cells have no result, so their rows (and the comparisons \
             that need them) are missing here: naive, seed 1 (not run); demos[a] (failed: training \
             diverged); velocity[0.5], seed 1 (skipped: dependency demos[a] failed)."
        );
        // A swept student names its task-set size and variant, so the cells of one label
        // (a budget study's naive students) tell apart.
        let swept = frame::Unfinished {
            k: Some(2),
            variant: "budget=0.125".into(),
            ..cell("naive", Some(0), "failed", "not run")
        };
        assert_eq!(
            unfinished_note(&[swept], 32).unwrap(),
            "Unfinished: 1 of the plan's 32 cells have no result, so their rows (and the comparisons \
             that need them) are missing here: naive, K = 2, budget=0.125, seed 0 (not run)."
        );
        let put = |name: &str, text: &str| String::from_utf8(with_note(name, text.into(), "N.")).unwrap();
        assert_eq!(put("t.md", "# T\n\ncap\n"), "# T\n\nN.\n\ncap\n");
        assert_eq!(put("t.md", "| a |\n"), "N.\n\n| a |\n");
        assert_eq!(put("t.tex", "% gen\n\\begin\n"), "% gen\n% N.\n\\begin\n");
        assert_eq!(put("t.tex", "\\begin\n"), "% N.\n\\begin\n");
        assert_eq!(put("t.csv", "a,b\n"), "a,b\n");
    }

    #[test]
    fn a_rates_interval_is_wilsons_over_pooled_episodes_and_stays_in_0_1() {
        use super::frame::{MetricRow, ModelKey};
        let key = ModelKey {
            task_set: "a".into(),
            variant: String::new(),
            method: "expert".into(),
            label: "expert[a]".into(),
            schedule: None,
        };
        let row = |metric: &str, seed, value, n| MetricRow {
            cell: format!("c{seed}"),
            model: key.clone(),
            lambda: None,
            seed: Some(seed),
            task: Some("a".into()),
            metric: metric.into(),
            value,
            n,
        };
        // Two seeds at 100% and 85%: a t interval over 2 seeds runs far past 1.
        let rows = [
            row("success_rate", 0, 1.0, 100),
            row("success_rate", 1, 0.85, 100),
            row("w1", 0, 0.2, 50),
            row("w1", 1, 0.3, 50),
        ];
        let text = super::csv(&super::summarize(&rows));
        let line = |m: &str| {
            text.lines().find(|l| l.contains(m)).unwrap().split(',').map(str::to_string).collect::<Vec<_>>()
        };
        let rate = line("success_rate");
        let (lo, hi) = super::wilson(185, 200, 0.95);
        assert_eq!(rate[9..], [lo.to_string(), hi.to_string(), "wilson".to_string()]);
        assert!(hi <= 1.0 && lo >= 0.0);
        assert_eq!(line("w1")[11], "t");
    }
}
