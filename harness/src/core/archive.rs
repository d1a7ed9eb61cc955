//! The result archive: one folder per cell (its resolved spec, log, result, checkpoint, and
//! whatever files its suite writes there), the tables built from them (parquet, through
//! polars) and a manifest with checksums. One format for every suite.
//!
//! Invariants: every file is written atomically (a temporary file in the same folder, then
//! a rename), so a run killed at any moment leaves only whole files; a cell is finished
//! exactly when its `result.json` exists (written last, with the blake3 of every other file
//! of the cell); only this module writes parquet.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};

use polars::prelude::*;
use serde::{Deserialize, Serialize};

use super::plan::{Cell, Plan};
use super::settings::Value;
use super::spec::Spec;
use super::suite::{CellOutput, Metric, Suite};

/// The archive's format version, in every manifest.
pub const FORMAT: u32 = 2;

/// Errors of the archive, with the path involved.
#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Polars { path: PathBuf, source: PolarsError },
    /// The path is not an archive at all (bad input, not a damaged archive).
    #[error("{path}: {message}")]
    NotAnArchive { path: PathBuf, message: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ArchiveError + '_ {
    move |source| ArchiveError::Io { path: path.to_path_buf(), source }
}

/// Writes `bytes` to `path` atomically: temporary file beside it, fsync, rename.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), ArchiveError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(dir).map_err(io(dir))?;
    let mut tmp = tempfile::Builder::new().prefix(".tmp-").tempfile_in(dir).map_err(io(dir))?;
    tmp.write_all(bytes).map_err(io(path))?;
    // Temporary files are private (0600); results are for everyone who may read the folder.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file().set_permissions(fs::Permissions::from_mode(0o644)).map_err(io(path))?;
    }
    tmp.as_file().sync_all().map_err(io(path))?;
    tmp.persist(path).map_err(|e| ArchiveError::Io { path: path.to_path_buf(), source: e.error })?;
    Ok(())
}

pub(crate) fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), ArchiveError> {
    let mut bytes = serde_json::to_vec_pretty(value).expect("archive values serialise");
    bytes.push(b'\n');
    atomic_write(path, &bytes)
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ArchiveError> {
    let bytes = fs::read(path).map_err(io(path))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| ArchiveError::Invalid { path: path.to_path_buf(), message: e.to_string() })
}

/// The blake3 of a file's bytes, as hex.
pub fn file_hash(path: &Path) -> Result<String, ArchiveError> {
    Ok(blake3::hash(&fs::read(path).map_err(io(path))?).to_hex().to_string())
}

/// One column of a table a suite fills: typed, nullable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", content = "values", rename_all = "snake_case")]
pub enum ColumnData {
    F64(Vec<Option<f64>>),
    U64(Vec<Option<u64>>),
    I64(Vec<Option<i64>>),
    Bool(Vec<Option<bool>>),
    Str(Vec<Option<String>>),
}

impl ColumnData {
    pub fn len(&self) -> usize {
        match self {
            ColumnData::F64(v) => v.len(),
            ColumnData::U64(v) => v.len(),
            ColumnData::I64(v) => v.len(),
            ColumnData::Bool(v) => v.len(),
            ColumnData::Str(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn column(&self, name: &str) -> Column {
        match self {
            ColumnData::F64(v) => Column::new(name.into(), v),
            ColumnData::U64(v) => Column::new(name.into(), v),
            ColumnData::I64(v) => Column::new(name.into(), v),
            ColumnData::Bool(v) => Column::new(name.into(), v),
            ColumnData::Str(v) => Column::new(name.into(), v),
        }
    }
    /// `n` nulls of this column's type.
    fn nulls_like(&self, n: usize) -> ColumnData {
        match self {
            ColumnData::F64(_) => ColumnData::F64(vec![None; n]),
            ColumnData::U64(_) => ColumnData::U64(vec![None; n]),
            ColumnData::I64(_) => ColumnData::I64(vec![None; n]),
            ColumnData::Bool(_) => ColumnData::Bool(vec![None; n]),
            ColumnData::Str(_) => ColumnData::Str(vec![None; n]),
        }
    }
    /// A setting's value `n` times, in a column of this one's type (nulls when it has none).
    fn repeat_like(&self, v: Option<&Value>, n: usize) -> ColumnData {
        match (self, v) {
            (ColumnData::I64(_), Some(Value::Int(i))) => ColumnData::I64(vec![Some(*i); n]),
            (ColumnData::F64(_), Some(Value::Float(x))) => ColumnData::F64(vec![Some(*x); n]),
            (ColumnData::F64(_), Some(Value::Int(i))) => ColumnData::F64(vec![Some(*i as f64); n]),
            (ColumnData::Bool(_), Some(Value::Bool(b))) => ColumnData::Bool(vec![Some(*b); n]),
            (ColumnData::Str(_), Some(Value::Str(s))) => ColumnData::Str(vec![Some(s.to_string()); n]),
            (like, _) => like.nulls_like(n),
        }
    }
    fn append(&mut self, other: &ColumnData) -> bool {
        match (self, other) {
            (ColumnData::F64(a), ColumnData::F64(b)) => a.extend_from_slice(b),
            (ColumnData::U64(a), ColumnData::U64(b)) => a.extend_from_slice(b),
            (ColumnData::I64(a), ColumnData::I64(b)) => a.extend_from_slice(b),
            (ColumnData::Bool(a), ColumnData::Bool(b)) => a.extend_from_slice(b),
            (ColumnData::Str(a), ColumnData::Str(b)) => a.extend_from_slice(b),
            _ => return false,
        }
        true
    }
}

/// Rows of one table from one cell: named columns of equal length.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Columns {
    pub columns: Vec<(String, ColumnData)>,
}

impl Columns {
    pub fn with(mut self, name: &str, data: ColumnData) -> Self {
        self.columns.push((name.to_string(), data));
        self
    }
    pub fn rows(&self) -> usize {
        self.columns.first().map(|c| c.1.len()).unwrap_or(0)
    }
}

/// A trained model as the archive keeps it under the cell's training id: its weights, its
/// loss curve and how long it trained.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainedModel {
    #[serde(skip)]
    pub checkpoint: Vec<u8>,
    pub curve: Vec<(usize, f64)>,
    /// The validation loss at logged steps (empty when the suite has no validation data).
    #[serde(default)]
    pub val_curve: Vec<(usize, f64)>,
    pub train_seconds: f64,
}

/// `result.json`: what a finished cell measured, and the checksum of each of its files.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellResult {
    pub metrics: Vec<Metric>,
    pub tables: BTreeMap<String, Columns>,
    /// `(step, loss)` of a trained model.
    pub curve: Vec<(usize, f64)>,
    pub train_seconds: f64,
    pub eval_seconds: f64,
    /// The backend that ran its networks ([`crate::learn::Backend`]'s name; `none` for a
    /// data cell; results written before backends could be chosen were flex's).
    #[serde(default = "flex")]
    pub backend: String,
    /// Threads its networks ran on (results agree to the bit only at the same backend and
    /// thread count); none for a data cell and for results written before it was recorded.
    #[serde(default)]
    pub threads: Option<usize>,
    /// blake3 of every other file in the cell's folder, by name.
    pub files: BTreeMap<String, String>,
}

fn flex() -> String {
    "flex".into()
}

/// Why a cell has no result: it failed, or a dependency did and it was skipped.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Failure {
    pub status: String,
    pub reason: String,
}

/// One cell's folder, `ARCHIVE/cells/<id>/`.
pub struct CellDir(pub PathBuf);

impl CellDir {
    pub fn result_path(&self) -> PathBuf {
        self.0.join("result.json")
    }
    pub fn checkpoint_path(&self) -> PathBuf {
        self.0.join("model.safetensors")
    }
    pub fn failure_path(&self) -> PathBuf {
        self.0.join("failed.json")
    }
    /// Finished: the result is written last.
    pub fn is_done(&self) -> bool {
        self.result_path().is_file()
    }
    /// Writes the resolved cell before it runs, and clears what a killed run left.
    pub fn begin(&self, cell: &Cell) -> Result<(), ArchiveError> {
        fs::create_dir_all(&self.0).map_err(io(&self.0))?;
        if let Ok(entries) = fs::read_dir(&self.0) {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(".tmp-") {
                    let _ = fs::remove_file(e.path());
                }
            }
        }
        let _ = fs::remove_file(self.failure_path());
        #[derive(Serialize)]
        struct CellFile<'a> {
            learn_version: &'static str,
            #[serde(flatten)]
            cell: &'a Cell,
            full_settings: &'a super::settings::Settings,
        }
        write_json(
            &self.0.join("cell.json"),
            &CellFile { learn_version: super::plan::LEARN_VERSION, cell, full_settings: &cell.full_settings },
        )
    }
    /// Writes one of the cell's own files (a suite's data, a checkpoint), atomically.
    pub fn put(&self, name: &str, bytes: &[u8]) -> Result<(), ArchiveError> {
        atomic_write(&self.0.join(name), bytes)
    }
    /// Writes a finished cell: checkpoint, log, then the result (the "done" marker) with
    /// the checksums of every file in the folder.
    pub fn finish(
        &self,
        out: &CellOutput,
        curve: Vec<(usize, f64)>,
        backend: &str,
        threads: Option<usize>,
    ) -> Result<CellResult, ArchiveError> {
        if let Some(m) = &out.trained {
            self.put("model.safetensors", &m.checkpoint)?;
        }
        let mut log = out.log.join("\n");
        log.push('\n');
        self.put("log.txt", log.as_bytes())?;
        let mut files = BTreeMap::new();
        for e in fs::read_dir(&self.0).map_err(io(&self.0))?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(".tmp-") || name == "result.json" || !e.path().is_file() {
                continue;
            }
            files.insert(name, file_hash(&e.path())?);
        }
        let result = CellResult {
            metrics: out.metrics.clone(),
            tables: out.tables.clone(),
            curve,
            train_seconds: out.train_seconds,
            eval_seconds: out.eval_seconds,
            backend: backend.to_string(),
            threads,
            files,
        };
        write_json(&self.result_path(), &result)?;
        Ok(result)
    }
    pub fn fail(&self, status: &str, reason: &str) -> Result<(), ArchiveError> {
        fs::create_dir_all(&self.0).map_err(io(&self.0))?;
        write_json(&self.failure_path(), &Failure { status: status.into(), reason: reason.to_string() })
    }
    pub fn read_result(&self) -> Result<CellResult, ArchiveError> {
        read_json(&self.result_path())
    }
    pub fn read_checkpoint(&self) -> Result<Vec<u8>, ArchiveError> {
        fs::read(self.checkpoint_path()).map_err(io(&self.checkpoint_path()))
    }
    pub fn read_failure(&self) -> Option<Failure> {
        read_json(&self.failure_path()).ok()
    }
    pub fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

/// An archive folder.
pub struct Archive {
    pub root: PathBuf,
}

/// The tables every archive has.
pub const COMMON_TABLES: [&str; 2] = ["cells", "metrics"];

/// A table's entry in the manifest.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TableEntry {
    pub file: String,
    pub rows: usize,
    pub blake3: String,
}

/// `manifest.json`: how to reproduce every number in the archive.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub suite: String,
    pub spec_name: String,
    pub spec_path: String,
    /// The spec file as it was read.
    pub spec_source: String,
    /// The validated spec (every default filled in).
    pub resolved: serde_json::Value,
    /// The expanded plan: every cell with its settings, seed and dependencies.
    pub plan: serde_json::Value,
    pub seeds: Vec<u64>,
    /// The swept settings, each a column of every table.
    pub axes: Vec<String>,
    pub revision: String,
    pub versions: BTreeMap<String, String>,
    pub machine: BTreeMap<String, String>,
    pub created_unix: u64,
    /// Ids of the cells that failed, and of those skipped because a dependency failed.
    pub failed: Vec<String>,
    pub skipped: Vec<String>,
    pub tables: BTreeMap<String, TableEntry>,
}

impl Archive {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    pub fn cell(&self, id: &str) -> CellDir {
        CellDir(self.root.join("cells").join(id))
    }
    /// `models/<train id>.safetensors` and `.json`: trained weights shared by the cells
    /// that differ only in how they are evaluated. The JSON is written last.
    fn model_paths(&self, train_id: &str) -> (PathBuf, PathBuf) {
        let dir = self.root.join("models");
        (dir.join(format!("{train_id}.safetensors")), dir.join(format!("{train_id}.json")))
    }
    pub fn read_model(&self, train_id: &str) -> Result<Option<TrainedModel>, ArchiveError> {
        let (weights, meta) = self.model_paths(train_id);
        if !(weights.is_file() && meta.is_file()) {
            return Ok(None);
        }
        let mut m: TrainedModel = read_json(&meta)?;
        m.checkpoint = fs::read(&weights).map_err(io(&weights))?;
        Ok(Some(m))
    }
    pub fn write_model(&self, train_id: &str, m: &TrainedModel) -> Result<(), ArchiveError> {
        let (weights, meta) = self.model_paths(train_id);
        atomic_write(&weights, &m.checkpoint)?;
        write_json(&meta, m)
    }
    /// Whether `id` is finished in this archive and its files match the checksums its
    /// result lists (what makes it safe to borrow).
    pub fn finished_intact(&self, id: &str) -> bool {
        let dir = self.cell(id);
        let Ok(result) = dir.read_result() else { return false };
        result.files.iter().all(|(name, hash)| file_hash(&dir.path(name)).is_ok_and(|h| h == *hash))
    }

    /// Copies the finished cell `id` of `source` into this archive (hard links where the
    /// file system allows, else copies), with the trained weights of `train_id` when
    /// `source` has them: into a temporary folder, then one rename, so the cell appears
    /// whole or not at all. A partial folder of the cell here is replaced.
    pub fn import_cell(&self, source: &Archive, id: &str, train_id: &str) -> Result<(), ArchiveError> {
        let from = source.cell(id).0;
        let cells = self.root.join("cells");
        fs::create_dir_all(&cells).map_err(io(&cells))?;
        let tmp = tempfile::Builder::new().prefix(".import-").tempdir_in(&cells).map_err(io(&cells))?;
        let link = |src: &Path, dst: &Path| -> Result<(), ArchiveError> {
            if fs::hard_link(src, dst).is_err() {
                fs::copy(src, dst).map_err(io(src))?;
            }
            Ok(())
        };
        // result.json last: a reader of the temporary folder never sees it done early.
        let mut names: Vec<_> =
            fs::read_dir(&from).map_err(io(&from))?.flatten().map(|e| e.file_name()).collect();
        names.retain(|n| !n.to_string_lossy().starts_with(".tmp-"));
        names.sort_by_key(|n| n == "result.json");
        for n in names {
            let src = from.join(&n);
            if src.is_file() {
                link(&src, &tmp.path().join(&n))?;
            }
        }
        let (w, m) = source.model_paths(train_id);
        let (w2, m2) = self.model_paths(train_id);
        if w.is_file() && m.is_file() && !m2.is_file() {
            let dir = self.root.join("models");
            fs::create_dir_all(&dir).map_err(io(&dir))?;
            let tw = dir.join(format!(".tmp-import-{train_id}"));
            let _ = fs::remove_file(&tw);
            link(&w, &tw)?;
            fs::rename(&tw, &w2).map_err(io(&w2))?;
            let tm = dir.join(format!(".tmp-import-{train_id}.json"));
            let _ = fs::remove_file(&tm);
            link(&m, &tm)?;
            fs::rename(&tm, &m2).map_err(io(&m2))?;
        }
        let dest = self.cell(id).0;
        if dest.exists() {
            fs::remove_dir_all(&dest).map_err(io(&dest))?;
        }
        let kept = tmp.keep();
        fs::rename(&kept, &dest).map_err(io(&dest))?;
        Ok(())
    }

    pub fn manifest_path(&self) -> PathBuf {
        self.root.join("manifest.json")
    }
    pub fn table_path(&self, name: &str) -> PathBuf {
        self.root.join(format!("{name}.parquet"))
    }

    /// Takes `ARCHIVE/.lock` for this process; a lock left by a process that is gone is
    /// taken over.
    pub fn lock(&self) -> Result<ArchiveLock, ArchiveError> {
        fs::create_dir_all(&self.root).map_err(io(&self.root))?;
        let path = self.root.join(".lock");
        for _ in 0..2 {
            match fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    let _ = writeln!(f, "{}", std::process::id());
                    return Ok(ArchiveLock(path));
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let pid = fs::read_to_string(&path).unwrap_or_default();
                    let pid = pid.trim();
                    let alive = !pid.is_empty() && Path::new("/proc").join(pid).exists();
                    if alive {
                        return Err(ArchiveError::Invalid {
                            path: self.root.clone(),
                            message: format!("another run (pid {pid}) is writing this archive"),
                        });
                    }
                    let _ = fs::remove_file(&path);
                }
                Err(e) => return Err(io(&path)(e)),
            }
        }
        Err(ArchiveError::Invalid { path, message: "cannot take the archive lock".into() })
    }

    pub fn read_manifest(&self) -> Result<Manifest, ArchiveError> {
        let p = self.manifest_path();
        if !p.is_file() {
            return Err(ArchiveError::NotAnArchive {
                path: self.root.clone(),
                message: "not an archive (no manifest.json); expected the output folder of `flowdistill run`"
                    .into(),
            });
        }
        let m: Manifest = read_json(&p)?;
        if m.format != FORMAT {
            return Err(ArchiveError::Invalid {
                path: p,
                message: format!(
                    "archive format {} is not this version's {FORMAT}; rerun its spec",
                    m.format
                ),
            });
        }
        Ok(m)
    }

    pub fn read_table(&self, name: &str) -> Result<DataFrame, ArchiveError> {
        let path = self.table_path(name);
        let f = fs::File::open(&path).map_err(io(&path))?;
        ParquetReader::new(f).finish().map_err(|source| ArchiveError::Polars { path, source })
    }

    /// Builds the tables from the cell folders of `plan` and writes them and the manifest.
    pub fn write_tables(
        &self,
        spec: &Spec,
        plan: &Plan,
        suite: &dyn Suite,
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
        for cell in &plan.cells {
            let dir = self.cell(&cell.id);
            let (status, reason, result) = if dir.is_done() {
                ("ok".to_string(), None, Some(dir.read_result()?))
            } else {
                let f = dir
                    .read_failure()
                    .unwrap_or(Failure { status: "failed".into(), reason: "not run".into() });
                if f.status == "skipped" { &mut skipped } else { &mut failed }.push(cell.id.clone());
                (f.status, Some(f.reason), None)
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
            for (name, cols) in &r.tables {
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
            versions: super::provenance::versions(suite),
            machine: super::provenance::machine(),
            created_unix: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            failed,
            skipped,
            tables,
        };
        write_json(&self.manifest_path(), &manifest)?;
        Ok(manifest)
    }

    fn invalid(&self, table: &str, message: String) -> ArchiveError {
        ArchiveError::Invalid { path: self.table_path(table), message }
    }

    /// Checks every table and every finished cell's files against their checksums. Returns
    /// the problems found, each naming its file.
    pub fn verify(&self) -> Result<Vec<String>, ArchiveError> {
        Ok(self.problems(&self.read_manifest()?))
    }

    /// What does not match `m`: its tables, and the files of every finished cell.
    fn problems(&self, m: &Manifest) -> Vec<String> {
        let mut problems = Vec::new();
        for name in COMMON_TABLES {
            if !m.tables.contains_key(name) {
                problems.push(format!("{}: missing from the manifest", self.table_path(name).display()));
            }
        }
        let check = |problems: &mut Vec<String>, path: PathBuf, want: &str| match fs::read(&path) {
            Err(e) => problems.push(format!("{}: {e}", path.display())),
            Ok(bytes) => {
                let h = blake3::hash(&bytes).to_hex().to_string();
                if h != want {
                    problems
                        .push(format!("{}: blake3 {h} does not match the record's {want}", path.display()));
                }
            }
        };
        for entry in m.tables.values() {
            check(&mut problems, self.root.join(&entry.file), &entry.blake3);
        }
        for c in m.plan.get("cells").and_then(|c| c.as_array()).into_iter().flatten() {
            let id = c.get("id").and_then(|v| v.as_str()).unwrap_or_default();
            if m.failed.iter().chain(&m.skipped).any(|f| f == id) {
                continue;
            }
            let dir = self.cell(id);
            match dir.read_result() {
                Err(_) => problems.push(format!(
                    "{}: listed as finished but missing or unreadable",
                    dir.result_path().display()
                )),
                Ok(r) => {
                    for (name, want) in &r.files {
                        check(&mut problems, dir.path(name), want);
                    }
                }
            }
        }
        problems
    }

    /// The manifest, after checking that every table and cell file matches it: what
    /// `report` and `compare` read from.
    pub fn open_verified(&self) -> Result<Manifest, ArchiveError> {
        let m = self.read_manifest()?;
        let problems = self.problems(&m);
        if let Some(first) = problems.first() {
            return Err(ArchiveError::Invalid {
                path: self.root.clone(),
                message: format!(
                    "the archive does not match its checksums ({} problem{}; `flowdistill verify` lists them): {first}",
                    problems.len(),
                    if problems.len() == 1 { "" } else { "s" }
                ),
            });
        }
        Ok(m)
    }
}

/// Removes the lock when dropped.
pub struct ArchiveLock(PathBuf);

impl Drop for ArchiveLock {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.0);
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
