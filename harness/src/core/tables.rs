//! The archive's tables built from its cell folders: `cells`, `metrics` and each suite's
//! own, every row under the key columns that say which cell it is about, then one column
//! per swept setting; and the manifest that lists them with their checksums. Above the
//! suites ([`Suite::tables`] names a suite's tables), beside the engine that calls it.

use std::collections::BTreeMap;
use std::io::Cursor;

use polars::prelude::*;

use super::archive::{
    Archive, ArchiveError, COMMON_TABLES, ColumnData, Columns, FORMAT, Failure, Manifest, TableEntry,
    atomic_write,
};
use super::plan::{Cell, Plan};
use super::settings::Value;
use super::spec::Spec;
use super::suite::Suite;

impl Archive {
    /// Builds the tables from the cell folders of `plan` and writes them and the manifest.
    pub fn write_tables(
        &self,
        spec: &Spec,
        plan: &Plan,
        suite: &dyn Suite,
    ) -> Result<Manifest, ArchiveError> {
        self.write_tables_recording(spec, plan, suite, &BTreeMap::new())
    }

    /// [`Archive::write_tables`], its manifest recording as pruned, beside what it recorded
    /// already, the files `imported` (light copies' files their sources pruned, copied into
    /// an archive that had no manifest yet).
    pub fn write_tables_recording(
        &self,
        spec: &Spec,
        plan: &Plan,
        suite: &dyn Suite,
        imported: &BTreeMap<String, super::archive::PrunedFile>,
    ) -> Result<Manifest, ArchiveError> {
        let s = |n: &str| (n.to_string(), ColumnData::Str(vec![]));
        let f = |n: &str| (n.to_string(), ColumnData::F64(vec![]));
        let u = |n: &str| (n.to_string(), ColumnData::U64(vec![]));
        let cells_schema = vec![
            s("kind"),
            u("k"),
            s("status"),
            s("reason"),
            f("train_seconds"),
            f("eval_seconds"),
            s("backend"),
            u("threads"),
            f("final_loss"),
            s("deps"),
            s("aliases"),
            s("train_id"),
        ];
        let mut cells = TableBuilder::new(spec, cells_schema);
        let mut metrics = TableBuilder::new(spec, vec![s("task"), s("metric"), f("value"), u("n")]);
        let mut extra: BTreeMap<String, TableBuilder> =
            suite.tables().iter().map(|t| (t.to_string(), TableBuilder::new(spec, Vec::new()))).collect();
        let (mut failed, mut skipped) = (Vec::new(), Vec::new());
        // A light archive's record of what was pruned stays for the files still absent.
        let mut pruned = self.read_manifest().map(|m| m.pruned).unwrap_or_default();
        pruned.extend(imported.iter().map(|(rel, p)| (rel.clone(), p.clone())));
        pruned.retain(|rel, _| !self.root.join(rel).exists());
        let pruned_now = pruned.clone();
        let mut digests = BTreeMap::new();
        for cell in &plan.cells {
            let dir = self.cell(&cell.id);
            let checked = dir.is_done().then(|| self.check_cell(&cell.id, None, &pruned, false));
            let (status, reason, result) = match checked {
                Some(Ok((r, digest))) => {
                    digests.insert(cell.id.clone(), digest);
                    ("ok".to_string(), None, Some(r))
                }
                Some(Err(why)) => {
                    failed.push(cell.id.clone());
                    ("failed".to_string(), Some(format!("its record does not check: {why}")), None)
                }
                None => {
                    let f = dir
                        .read_failure()
                        .unwrap_or(Failure { status: "failed".into(), reason: "not run".into() });
                    if f.status == "skipped" { &mut skipped } else { &mut failed }.push(cell.id.clone());
                    (f.status, Some(f.reason), None)
                }
            };
            let r = result.as_ref();
            cells
                .push(
                    cell,
                    &Columns::default()
                        .with(
                            "kind",
                            ColumnData::Str(vec![Some(if cell.is_data() { "data" } else { "model" }.into())]),
                        )
                        .with("k", ColumnData::U64(vec![Some(cell.tasks.len() as u64)]))
                        .with("status", ColumnData::Str(vec![Some(status)]))
                        .with("reason", ColumnData::Str(vec![reason]))
                        .with("train_seconds", ColumnData::F64(vec![r.map(|r| r.train_seconds)]))
                        .with("eval_seconds", ColumnData::F64(vec![r.map(|r| r.eval_seconds)]))
                        .with("backend", ColumnData::Str(vec![r.map(|r| r.backend.clone())]))
                        .with("threads", ColumnData::U64(vec![r.and_then(|r| r.threads.map(|t| t as u64))]))
                        .with(
                            "final_loss",
                            ColumnData::F64(vec![r.and_then(|r| r.curve.last().map(|c| c.1))]),
                        )
                        .with("deps", ColumnData::Str(vec![Some(cell.deps().join(","))]))
                        .with("aliases", ColumnData::Str(vec![Some(cell.aliases.join(","))]))
                        .with("train_id", ColumnData::Str(vec![Some(cell.train_id.clone())])),
                )
                .map_err(|m| self.invalid("cells", m))?;
            let Some(r) = r else { continue };
            metrics
                .push(
                    cell,
                    &Columns::default()
                        .with("task", ColumnData::Str(r.metrics.iter().map(|m| m.task.clone()).collect()))
                        .with(
                            "metric",
                            ColumnData::Str(r.metrics.iter().map(|m| Some(m.metric.clone())).collect()),
                        )
                        .with("value", ColumnData::F64(r.metrics.iter().map(|m| Some(m.value)).collect()))
                        .with("n", ColumnData::U64(r.metrics.iter().map(|m| Some(m.n)).collect())),
                )
                .map_err(|m| self.invalid("metrics", m))?;
            for (name, cols) in &self.cell_tables(&dir, &r)? {
                let Some(b) = extra.get_mut(name) else {
                    return Err(self.invalid(
                        name,
                        format!("cell {} wrote a table its suite does not register", cell.id),
                    ));
                };
                b.push(cell, cols).map_err(|m| self.invalid(name, m))?;
            }
        }
        let mut tables = BTreeMap::new();
        let all = [("cells".to_string(), cells), ("metrics".to_string(), metrics)].into_iter().chain(extra);
        for (name, builder) in all {
            if builder.rows == 0 && !COMMON_TABLES.contains(&name.as_str()) {
                continue; // a suite table no finished cell filled
            }
            let path = self.table_path(&name);
            let mut df =
                builder.frame().map_err(|source| ArchiveError::Polars { path: path.clone(), source })?;
            let mut buf = Cursor::new(Vec::new());
            ParquetWriter::new(&mut buf)
                .finish(&mut df)
                .map_err(|source| ArchiveError::Polars { path: path.clone(), source })?;
            let bytes = buf.into_inner();
            atomic_write(&path, &bytes)?;
            tables.insert(
                name.clone(),
                TableEntry {
                    file: format!("{name}.parquet"),
                    rows: df.height(),
                    blake3: blake3::hash(&bytes).to_hex().to_string(),
                },
            );
        }
        let manifest = Manifest {
            format: FORMAT,
            suite: spec.suite.to_string(),
            spec_name: spec.name.clone(),
            spec_path: spec.path.display().to_string(),
            spec_source: spec.source.clone(),
            resolved: serde_json::to_value(spec).expect("spec serialises"),
            plan: serde_json::to_value(plan).expect("plan serialises"),
            seeds: spec.seeds.clone(),
            axes: spec.axes.iter().map(|a| a.to_string()).collect(),
            revision: super::provenance::revision(),
            versions: super::provenance::versions(suite.version()),
            machine: super::provenance::machine(),
            created_unix: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            failed,
            skipped,
            tables,
            cells: digests,
            pruned,
            pruned_from: None,
            rebuilt: self
                .rebuilt_ids()
                .into_iter()
                .filter_map(|id| {
                    let (_, digest) =
                        self.check_result_at(&format!("rebuilt/{id}"), None, &pruned_now, false).ok()?;
                    Some((id, digest))
                })
                .collect(),
        };
        atomic_write(&self.manifest_path(), &manifest.to_bytes())?;
        Ok(manifest)
    }
}

/// The columns that say which cell a row is about, in front of every table's own.
pub const KEY_COLUMNS: [&str; 9] =
    ["cell", "suite", "method", "label", "task_set", "lambda", "schedule", "seed", "variant"];

/// A table under construction: the key columns, one column per swept setting, then the
/// table's own columns as its cells give them.
struct TableBuilder {
    axes: Vec<&'static str>,
    rows: usize,
    key: Vec<(String, ColumnData)>,
    /// One column per swept setting, typed by the setting's values.
    axis_cols: Vec<ColumnData>,
    own: Vec<(String, ColumnData)>,
}

impl TableBuilder {
    /// A table of `spec`'s archive; `own` fixes its own columns' names and types up front
    /// (empty: the first cell's rows decide them).
    fn new(spec: &Spec, own: Vec<(String, ColumnData)>) -> Self {
        let first = spec.variants.first().map(|v| v.axes.clone()).unwrap_or_default();
        let axis_cols = spec
            .axes
            .iter()
            .map(|a| match first.get(a) {
                Some(Value::Int(_)) => ColumnData::I64(vec![]),
                Some(Value::Bool(_)) => ColumnData::Bool(vec![]),
                Some(Value::Str(_)) => ColumnData::Str(vec![]),
                _ => ColumnData::F64(vec![]),
            })
            .collect();
        let key = vec![
            ("cell".into(), ColumnData::Str(vec![])),
            ("suite".into(), ColumnData::Str(vec![])),
            ("method".into(), ColumnData::Str(vec![])),
            ("label".into(), ColumnData::Str(vec![])),
            ("task_set".into(), ColumnData::Str(vec![])),
            ("lambda".into(), ColumnData::F64(vec![])),
            ("schedule".into(), ColumnData::Str(vec![])),
            ("seed".into(), ColumnData::U64(vec![])),
            ("variant".into(), ColumnData::U64(vec![])),
        ];
        Self { axes: spec.axes.clone(), rows: 0, key, axis_cols, own }
    }

    fn push(&mut self, cell: &Cell, cols: &Columns) -> Result<(), String> {
        let n = cols.rows();
        if cols.columns.iter().any(|(_, c)| c.len() != n) {
            return Err(format!("cell {}: columns of unequal length", cell.id));
        }
        if n == 0 {
            return Ok(());
        }
        if self.own.is_empty() && self.rows == 0 {
            for (name, c) in &cols.columns {
                if KEY_COLUMNS.contains(&name.as_str()) || self.axes.contains(&name.as_str()) {
                    return Err(format!("column `{name}` collides with a key column"));
                }
                self.own.push((name.clone(), c.nulls_like(0)));
            }
        }
        let names: Vec<&str> = cols.columns.iter().map(|c| c.0.as_str()).collect();
        let want: Vec<&str> = self.own.iter().map(|c| c.0.as_str()).collect();
        if names != want {
            return Err(format!("cell {}: columns {names:?}, expected {want:?}", cell.id));
        }
        let lambda = cell.job.lambda();
        let rep = |s: Option<String>| ColumnData::Str(vec![s; n]);
        let key = [
            rep(Some(cell.id.clone())),
            rep(Some(cell.suite.to_string())),
            rep(Some(cell.job.name().to_string())),
            rep(Some(cell.job.label())),
            rep(Some(cell.task_names())),
            ColumnData::F64(vec![lambda.and_then(|l| l.constant()); n]),
            rep(lambda.map(|l| l.label())),
            ColumnData::U64(vec![cell.seed; n]),
            ColumnData::U64(vec![Some(cell.variant as u64); n]),
        ];
        for ((_, col), add) in self.key.iter_mut().zip(&key) {
            col.append(add);
        }
        for (a, col) in self.axes.iter().zip(&mut self.axis_cols) {
            let add = col.repeat_like(cell.axes.get(a), n);
            col.append(&add);
        }
        for ((name, col), (_, add)) in self.own.iter_mut().zip(&cols.columns) {
            if !col.append(add) {
                return Err(format!("cell {}: column `{name}` changed its type", cell.id));
            }
        }
        self.rows += n;
        Ok(())
    }

    fn frame(self) -> PolarsResult<DataFrame> {
        let mut cols: Vec<Column> = self.key.iter().map(|(n, c)| c.column(n)).collect();
        cols.extend(self.axes.iter().zip(&self.axis_cols).map(|(a, c)| c.column(a)));
        cols.extend(self.own.iter().map(|(n, c)| c.column(n)));
        DataFrame::new_infer_height(cols)
    }
}
