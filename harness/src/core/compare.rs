//! `compare A B`: both values and their difference, per shared model and metric, for
//! archives of any suite (each verified against its checksums first).
//!
//! Models are matched by what they are (method, lambda, task set, the swept settings'
//! values, seed), not by cell id, so archives made by different code versions still compare.

use std::collections::BTreeMap;

use super::archive::{Archive, ArchiveError};
use super::report::frame::{self, ModelKey};

type Key = (ModelKey, Option<u64>, String, Option<String>);

fn index(rows: Vec<frame::MetricRow>) -> BTreeMap<Key, f64> {
    rows.into_iter().map(|r| ((r.model, r.seed, r.metric, r.task), r.value)).collect()
}

/// The comparison as text: one line per shared (model, seed, metric, task), then counts of
/// what only one side has.
pub fn compare(a: &Archive, b: &Archive) -> Result<String, ArchiveError> {
    let ma = a.open_verified()?;
    let mb = b.open_verified()?;
    let ia = index(frame::metrics(a, &ma)?);
    let ib = index(frame::metrics(b, &mb)?);
    let mut out = format!("A = {}\nB = {}\n", a.root.display(), b.root.display());
    out.push_str(&format!(
        "{:<24} {:<8} {:<10} {:>4}  {:<13} {:<6} {:>12} {:>12} {:>12}\n",
        "model", "tasks", "variant", "seed", "metric", "task", "A", "B", "B - A"
    ));
    let mut shared = 0;
    for (key, va) in &ia {
        let Some(vb) = ib.get(key) else { continue };
        shared += 1;
        let (m, seed, metric, task) = key;
        out.push_str(&format!(
            "{:<24} {:<8} {:<10} {:>4}  {:<13} {:<6} {:>12.5} {:>12.5} {:>+12.5}\n",
            m.label,
            m.task_set,
            if m.variant.is_empty() { "-" } else { &m.variant },
            seed.map(|s| s.to_string()).unwrap_or_else(|| "-".into()),
            metric,
            task.as_deref().unwrap_or("-"),
            va,
            vb,
            vb - va
        ));
    }
    let only_a = ia.keys().filter(|k| !ib.contains_key(*k)).count();
    let only_b = ib.keys().filter(|k| !ia.contains_key(*k)).count();
    out.push_str(&format!("{shared} shared values; {only_a} only in A, {only_b} only in B\n"));
    Ok(out)
}
