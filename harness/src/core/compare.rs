//! `compare A B`: two archives of any suite, each verified against its checksums first.
//!
//! - **Episodes** (archives with an `episodes` table: `task`, `episode_seed`, `success`):
//!   episodes are paired by (model, training seed, task, episode seed). Per task: both
//!   success rates, their difference, the exact McNemar test on the discordant pairs, and
//!   Holm's correction across the model's tasks; per model: the difference of task averages
//!   with a paired bootstrap interval ([`stats::paired_bootstrap_difference`]).
//! - **Metrics** (every suite; for episode archives the metrics that are not success rates):
//!   values paired by (model, metric, task, training seed); the mean difference over seeds
//!   with a paired Student-t interval (none for a single seed).
//!
//! Models are matched by what they are (method, lambda, task set, the swept settings'
//! values), not by cell id, so archives made by different code versions still compare. The
//! command exits 0 when the comparison ran, whatever it found.

use std::collections::BTreeMap;

use polars::prelude::DataType;
use serde::Serialize;

use super::archive::{Archive, ArchiveError, Manifest};
use super::report::frame::{self, ModelKey};
use super::report::{aggregate, display_name};
use super::stats::{self, BOOTSTRAP_RESAMPLES};

/// The tests a comparison runs, named in its output.
pub const TESTS: [&str; 4] = [
    "McNemar: exact two-sided binomial test on the discordant episode pairs of a task",
    "Holm: step-down correction of the McNemar p-values across a model's tasks (family-wise 5%)",
    "paired bootstrap: 95% percentile interval of the difference of task averages, episode pairs resampled within tasks",
    "paired t: 95% Student-t interval of the mean difference of a metric over training seeds",
];

#[derive(Debug, Clone, Serialize)]
pub struct TaskDiff {
    pub task: String,
    pub pairs: usize,
    pub a_rate: f64,
    pub b_rate: f64,
    pub diff: f64,
    /// Pairs where only A succeeded / only B did.
    pub a_only: usize,
    pub b_only: usize,
    pub mcnemar_p: f64,
    pub holm_p: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelDiff {
    pub model: String,
    pub task_set: String,
    pub variant: String,
    pub seed: u64,
    pub tasks: Vec<TaskDiff>,
    pub average_a: f64,
    pub average_b: f64,
    pub average_diff: f64,
    pub average_ci95: (f64, f64),
    /// Episodes present on one side only (not paired).
    pub unpaired: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct MetricDiff {
    pub model: String,
    pub task_set: String,
    pub variant: String,
    pub metric: String,
    pub task: Option<String>,
    pub seeds: usize,
    pub a_mean: f64,
    pub b_mean: f64,
    pub diff: f64,
    pub ci95: Option<(f64, f64)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub a: String,
    pub b: String,
    pub tests: Vec<&'static str>,
    pub bootstrap_resamples: usize,
    pub success: Vec<ModelDiff>,
    pub metrics: Vec<MetricDiff>,
    /// Metric values (model, seed, metric, task) of one side only.
    pub only_a: usize,
    pub only_b: usize,
}

type EpisodeKey = (ModelKey, u64, String, u64);

fn episodes(a: &Archive, m: &Manifest) -> Result<Option<BTreeMap<EpisodeKey, bool>>, ArchiveError> {
    if !m.tables.contains_key("episodes") {
        return Ok(None);
    }
    let t = frame::table(a, m, "episodes")?;
    let polars = |source| ArchiveError::Polars { path: a.table_path("episodes"), source };
    let seeds = frame::uints(&t.df, "episode_seed").map_err(polars)?;
    let success: Vec<Option<bool>> =
        t.df.column("success")
            .and_then(|c| Ok(c.cast(&DataType::Boolean)?.bool()?.iter().collect()))
            .map_err(polars)?;
    let mut out = BTreeMap::new();
    for i in 0..t.cell.len() {
        let key = (
            t.model[i].clone(),
            t.seed[i],
            t.task[i].clone().unwrap_or_default(),
            seeds[i].unwrap_or_default(),
        );
        out.insert(key, success[i] == Some(true));
    }
    Ok(Some(out))
}

fn paired(ea: &BTreeMap<EpisodeKey, bool>, eb: &BTreeMap<EpisodeKey, bool>) -> Vec<ModelDiff> {
    // (model, seed) -> task -> pairs; and unpaired counts.
    let mut by: BTreeMap<(ModelKey, u64), BTreeMap<String, Vec<(bool, bool)>>> = BTreeMap::new();
    let mut unpaired: BTreeMap<(ModelKey, u64), usize> = BTreeMap::new();
    for (k, a) in ea {
        match eb.get(k) {
            Some(b) => {
                by.entry((k.0.clone(), k.1)).or_default().entry(k.2.clone()).or_default().push((*a, *b))
            }
            None => *unpaired.entry((k.0.clone(), k.1)).or_default() += 1,
        }
    }
    for k in eb.keys().filter(|k| !ea.contains_key(*k)) {
        *unpaired.entry((k.0.clone(), k.1)).or_default() += 1;
    }
    by.into_iter()
        .map(|((model, seed), tasks)| {
            let mut rows: Vec<TaskDiff> = tasks
                .iter()
                .map(|(task, p)| {
                    let n = p.len();
                    let ka = p.iter().filter(|x| x.0).count();
                    let kb = p.iter().filter(|x| x.1).count();
                    let a_only = p.iter().filter(|x| x.0 && !x.1).count();
                    let b_only = p.iter().filter(|x| !x.0 && x.1).count();
                    TaskDiff {
                        task: task.clone(),
                        pairs: n,
                        a_rate: ka as f64 / n as f64,
                        b_rate: kb as f64 / n as f64,
                        diff: (kb as f64 - ka as f64) / n as f64,
                        a_only,
                        b_only,
                        mcnemar_p: stats::mcnemar_exact(a_only, b_only),
                        holm_p: 1.0,
                    }
                })
                .collect();
            let adj = stats::holm(&rows.iter().map(|r| r.mcnemar_p).collect::<Vec<_>>());
            for (r, h) in rows.iter_mut().zip(adj) {
                r.holm_p = h;
            }
            let pairs: stats::Pairs = tasks.into_values().collect();
            let (diff, ci) = stats::paired_bootstrap_difference(&pairs, 0.95);
            let mean = |f: fn(&TaskDiff) -> f64| rows.iter().map(f).sum::<f64>() / rows.len() as f64;
            ModelDiff {
                model: display_name(&model),
                task_set: model.task_set.clone(),
                variant: model.variant.clone(),
                seed,
                average_a: mean(|r| r.a_rate),
                average_b: mean(|r| r.b_rate),
                average_diff: diff,
                average_ci95: ci,
                unpaired: unpaired.remove(&(model, seed)).unwrap_or(0),
                tasks: rows,
            }
        })
        .collect()
}

/// Compares `a` and `b` (both verified first).
pub fn compare(a: &Archive, b: &Archive) -> Result<Comparison, ArchiveError> {
    let ma = a.open_verified()?;
    let mb = b.open_verified()?;
    if ma.suite != mb.suite {
        return Err(ArchiveError::Refused {
            path: b.root.clone(),
            message: format!(
                "an archive of the {} suite; {} is of the {} suite, and archives of different suites have nothing to pair",
                mb.suite,
                a.root.display(),
                ma.suite
            ),
        });
    }
    let (ea, eb) = (episodes(a, &ma)?, episodes(b, &mb)?);
    let success = match (&ea, &eb) {
        (Some(x), Some(y)) => paired(x, y),
        _ => Vec::new(),
    };
    let skip_success = ea.is_some() && eb.is_some();
    type Key = (ModelKey, String, Option<String>);
    let index = |rows: Vec<frame::MetricRow>| -> BTreeMap<Key, BTreeMap<Option<u64>, f64>> {
        let mut m: BTreeMap<Key, BTreeMap<Option<u64>, f64>> = BTreeMap::new();
        for r in rows.into_iter().filter(|r| !(skip_success && r.metric == "success_rate")) {
            m.entry((r.model, r.metric, r.task)).or_default().insert(r.seed, r.value);
        }
        m
    };
    let ia = index(frame::metrics(a, &ma)?);
    let ib = index(frame::metrics(b, &mb)?);
    let mut metrics = Vec::new();
    let (mut only_a, mut only_b) = (0, 0);
    for (key, va) in &ia {
        let Some(vb) = ib.get(key) else {
            only_a += va.len();
            continue;
        };
        let diffs: Vec<f64> = va.iter().filter_map(|(s, x)| vb.get(s).map(|y| y - x)).collect();
        only_a += va.keys().filter(|s| !vb.contains_key(*s)).count();
        only_b += vb.keys().filter(|s| !va.contains_key(*s)).count();
        if diffs.is_empty() {
            continue;
        }
        let shared: Vec<(f64, f64)> = va.iter().filter_map(|(s, x)| vb.get(s).map(|y| (*x, *y))).collect();
        let agg = aggregate(&diffs);
        let (m, metric, task) = key;
        metrics.push(MetricDiff {
            model: display_name(m),
            task_set: m.task_set.clone(),
            variant: m.variant.clone(),
            metric: metric.clone(),
            task: task.clone(),
            seeds: diffs.len(),
            a_mean: shared.iter().map(|p| p.0).sum::<f64>() / shared.len() as f64,
            b_mean: shared.iter().map(|p| p.1).sum::<f64>() / shared.len() as f64,
            diff: agg.mean,
            ci95: agg.half.map(|h| (agg.mean - h, agg.mean + h)),
        });
    }
    only_b += ib.iter().filter(|(k, _)| !ia.contains_key(*k)).map(|(_, v)| v.len()).sum::<usize>();
    Ok(Comparison {
        a: a.root.display().to_string(),
        b: b.root.display().to_string(),
        tests: TESTS.to_vec(),
        bootstrap_resamples: BOOTSTRAP_RESAMPLES,
        success,
        metrics,
        only_a,
        only_b,
    })
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

impl Comparison {
    /// The comparison as text tables.
    pub fn text(&self) -> String {
        let mut s = format!("A = {}\nB = {}\n", self.a, self.b);
        if !self.success.is_empty() {
            s.push_str("\nSuccess (%), episodes paired by (model, seed, task, episode seed); B - A:\n");
            for m in &self.success {
                let variant = if m.variant.is_empty() { String::new() } else { format!(" ({})", m.variant) };
                s.push_str(&format!("\n{}{variant}, tasks {}, seed {}\n", m.model, m.task_set, m.seed));
                s.push_str(&format!(
                    "  {:<24} {:>5} {:>7} {:>7} {:>7} {:>6} {:>6} {:>10} {:>8}\n",
                    "task", "pairs", "A", "B", "B - A", "A only", "B only", "McNemar p", "Holm p"
                ));
                for t in &m.tasks {
                    s.push_str(&format!(
                        "  {:<24} {:>5} {:>7} {:>7} {:>+7.1} {:>6} {:>6} {:>10.4} {:>8.4}{}\n",
                        t.task,
                        t.pairs,
                        pct(t.a_rate),
                        pct(t.b_rate),
                        100.0 * t.diff,
                        t.a_only,
                        t.b_only,
                        t.mcnemar_p,
                        t.holm_p,
                        if t.holm_p < 0.05 { " *" } else { "" }
                    ));
                }
                s.push_str(&format!(
                    "  {:<24} {:>5} {:>7} {:>7} {:>+7.1}  95% paired bootstrap [{:+.1}, {:+.1}]{}\n",
                    "average",
                    "",
                    pct(m.average_a),
                    pct(m.average_b),
                    100.0 * m.average_diff,
                    100.0 * m.average_ci95.0,
                    100.0 * m.average_ci95.1,
                    if m.unpaired > 0 {
                        format!("; {} episodes unpaired", m.unpaired)
                    } else {
                        String::new()
                    }
                ));
            }
            s.push_str("  (* Holm-adjusted p < 0.05)\n");
        }
        if !self.metrics.is_empty() {
            s.push_str(
                "\nMetrics, paired by training seed; B - A with a 95% paired t interval over seeds:\n",
            );
            s.push_str(&format!(
                "{:<24} {:<8} {:<10} {:<13} {:<6} {:>5} {:>12} {:>12} {:>12}  {}\n",
                "model", "tasks", "variant", "metric", "task", "seeds", "A", "B", "B - A", "95% interval"
            ));
            for m in &self.metrics {
                s.push_str(&format!(
                    "{:<24} {:<8} {:<10} {:<13} {:<6} {:>5} {:>12.5} {:>12.5} {:>+12.5}  {}\n",
                    m.model,
                    m.task_set,
                    if m.variant.is_empty() { "-" } else { &m.variant },
                    m.metric,
                    m.task.as_deref().unwrap_or("-"),
                    m.seeds,
                    m.a_mean,
                    m.b_mean,
                    m.diff,
                    m.ci95.map_or("- (one seed)".into(), |(lo, hi)| format!("[{lo:+.5}, {hi:+.5}]"))
                ));
            }
        }
        s.push_str(&format!(
            "\n{} models with paired episodes, {} metrics compared; {} values only in A, {} only in B\ntests:\n",
            self.success.len(),
            self.metrics.len(),
            self.only_a,
            self.only_b
        ));
        for t in &self.tests {
            s.push_str(&format!("  - {t}\n"));
        }
        s
    }
}
