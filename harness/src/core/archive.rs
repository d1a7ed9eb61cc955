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

use super::plan::Cell;
use super::settings::Value;

/// The file name of a model cell's latest training checkpoint.
pub const TRAIN_CHECKPOINT: &str = "train-checkpoint.bin";

/// The archive's format version, in every manifest. Format 3 adds the digests that chain
/// every file to the manifest (`Manifest::cells`, `CellResult::models` and `::inputs`,
/// `TrainedModel::weights_blake3`) and light archives (`Manifest::pruned`); format 2
/// archives are still read (their result files are then checked file by file only).
pub const FORMAT: u32 = 3;
/// The formats this version reads.
pub const READS: [u32; 2] = [2, 3];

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
    /// The request does not fit the archive (another suite's or spec's archive, a report
    /// folder of another archive): bad input, nothing was written.
    #[error("{path}: {message}")]
    Refused { path: PathBuf, message: String },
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
    pub(crate) fn column(&self, name: &str) -> Column {
        match self {
            ColumnData::F64(v) => Column::new(name.into(), v),
            ColumnData::U64(v) => Column::new(name.into(), v),
            ColumnData::I64(v) => Column::new(name.into(), v),
            ColumnData::Bool(v) => Column::new(name.into(), v),
            ColumnData::Str(v) => Column::new(name.into(), v),
        }
    }
    /// `n` nulls of this column's type.
    pub(crate) fn nulls_like(&self, n: usize) -> ColumnData {
        match self {
            ColumnData::F64(_) => ColumnData::F64(vec![None; n]),
            ColumnData::U64(_) => ColumnData::U64(vec![None; n]),
            ColumnData::I64(_) => ColumnData::I64(vec![None; n]),
            ColumnData::Bool(_) => ColumnData::Bool(vec![None; n]),
            ColumnData::Str(_) => ColumnData::Str(vec![None; n]),
        }
    }
    /// A setting's value `n` times, in a column of this one's type (nulls when it has none).
    pub(crate) fn repeat_like(&self, v: Option<&Value>, n: usize) -> ColumnData {
        match (self, v) {
            (ColumnData::I64(_), Some(Value::Int(i))) => ColumnData::I64(vec![Some(*i); n]),
            (ColumnData::F64(_), Some(Value::Float(x))) => ColumnData::F64(vec![Some(*x); n]),
            (ColumnData::F64(_), Some(Value::Int(i))) => ColumnData::F64(vec![Some(*i as f64); n]),
            (ColumnData::Bool(_), Some(Value::Bool(b))) => ColumnData::Bool(vec![Some(*b); n]),
            (ColumnData::Str(_), Some(Value::Str(s))) => ColumnData::Str(vec![Some(s.to_string()); n]),
            (like, _) => like.nulls_like(n),
        }
    }
    pub(crate) fn append(&mut self, other: &ColumnData) -> bool {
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

/// A metric of a cell: `value` measured on `n` samples or episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metric {
    pub task: Option<String>,
    pub metric: String,
    pub value: f64,
    pub n: u64,
}

/// What a cell returns; the engine writes it.
#[derive(Debug, Default)]
pub struct CellOutput {
    pub metrics: Vec<Metric>,
    /// Rows for the suite's own tables ([`crate::core::suite::Suite::tables`]), by table name.
    pub tables: BTreeMap<String, Columns>,
    /// The trained model (model cells), kept under the cell's training id.
    pub trained: Option<TrainedModel>,
    pub train_seconds: f64,
    pub eval_seconds: f64,
    pub log: Vec<String>,
}

/// Column `name` of `df` as strings (`report::frame::strs`).
pub fn str_column(df: &DataFrame, name: &str) -> PolarsResult<Vec<Option<String>>> {
    Ok(df.column(name)?.as_materialized_series().str()?.iter().map(|s| s.map(str::to_string)).collect())
}

/// A model cell's weights in its folder (what its dependents read).
pub const CELL_WEIGHTS: &str = "model.safetensors";

/// The file of a cell's rows of table `name`.
pub fn rows_file(name: &str) -> String {
    format!("rows-{name}.parquet")
}

/// `cols` as a parquet file.
fn columns_parquet(cols: &Columns) -> PolarsResult<Vec<u8>> {
    let mut df = DataFrame::new_infer_height(cols.columns.iter().map(|(n, c)| c.column(n)).collect())?;
    let mut buf = Cursor::new(Vec::new());
    ParquetWriter::new(&mut buf).finish(&mut df)?;
    Ok(buf.into_inner())
}

/// A parquet file's columns back as [`Columns`], in order and exactly.
fn frame_columns(df: &DataFrame) -> PolarsResult<Columns> {
    let mut out = Columns::default();
    for c in df.columns() {
        let s = c.as_materialized_series();
        let data = match s.dtype() {
            DataType::Float64 => ColumnData::F64(s.f64()?.iter().collect()),
            DataType::UInt64 => ColumnData::U64(s.u64()?.iter().collect()),
            DataType::Int64 => ColumnData::I64(s.i64()?.iter().collect()),
            DataType::Boolean => ColumnData::Bool(s.bool()?.iter().collect()),
            DataType::String => ColumnData::Str(s.str()?.iter().map(|v| v.map(str::to_string)).collect()),
            other => {
                polars_bail!(ComputeError: "column {} has type {other}, not one a cell writes", c.name())
            }
        };
        out.columns.push((c.name().to_string(), data));
    }
    Ok(out)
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
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TrainedModel {
    #[serde(skip)]
    pub checkpoint: Vec<u8>,
    pub curve: Vec<(usize, f64)>,
    /// The validation loss at logged steps (empty when the suite has no validation data).
    #[serde(default)]
    pub val_curve: Vec<(usize, f64)>,
    pub train_seconds: f64,
    /// blake3 of the weights file beside this record (written by the archive; none in
    /// records written before format 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_blake3: Option<String>,
    /// What it was trained on: its cell's [`CellResult::inputs`], by the dependencies'
    /// training ids (written by the archive).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub inputs: BTreeMap<String, String>,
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
    /// blake3 of the shared files the cell wrote or evaluated (`models/<train id>.*`), by
    /// their path in the archive.
    #[serde(default)]
    pub models: BTreeMap<String, String>,
    /// What the cell consumed: for each dependency (by id), the [`CellResult::artifact_digest`]
    /// it had when this cell read it. A cell whose dependency has since other files is not
    /// finished.
    #[serde(default)]
    pub inputs: BTreeMap<String, String>,
    /// A model that resumed from training checkpoints: each segment of its training (where
    /// it started, and the revision, backend, threads and CPU that ran it). Empty for a
    /// training that ran in one go.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub training_segments: Vec<Segment>,
    /// A rebuilt artifact's result (`rebuilt/<id>/`): how each artifact compares with the one
    /// the archive recorded, and where each was computed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rebuild: Option<Rebuild>,
}

/// How a cell's artifacts computed again compare with the recorded ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rebuild {
    /// Per artifact (file name): the recorded blake3 and the rebuilt one.
    pub artifacts: BTreeMap<String, (String, String)>,
    /// The backend, threads and CPU of the recorded computation, and of this one.
    pub recorded: BTreeMap<String, String>,
    pub here: BTreeMap<String, String>,
}

impl Rebuild {
    /// Every artifact rebuilt to the recorded bytes.
    pub fn identical(&self) -> bool {
        self.artifacts.values().all(|(a, b)| a == b)
    }
    /// `rebuilt identical`, or `rebuilt different (...)` naming the artifacts that differ and
    /// both machines.
    pub fn describe(&self) -> String {
        if self.identical() {
            return "rebuilt identical".into();
        }
        let differ: Vec<&str> =
            self.artifacts.iter().filter(|(_, (a, b))| a != b).map(|(n, _)| n.as_str()).collect();
        let show = |m: &BTreeMap<String, String>| {
            m.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
        };
        format!(
            "rebuilt different: {} (recorded: {}; here: {})",
            differ.join(", "),
            show(&self.recorded),
            show(&self.here)
        )
    }
}

/// One stretch of a model's training between a start or resume and a checkpoint or the end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub from_step: usize,
    pub revision: String,
    pub backend: String,
    pub threads: usize,
    pub cpu: String,
}

/// What the engine records in a cell's result beside the suite's output.
#[derive(Debug, Clone, Default)]
pub struct Recorded {
    pub backend: String,
    pub threads: Option<usize>,
    pub models: BTreeMap<String, String>,
    pub inputs: BTreeMap<String, String>,
    pub segments: Vec<Segment>,
}

/// The magic bytes of a training checkpoint file (`cells/<id>/train-checkpoint.bin`).
const CKPT_MAGIC: &[u8; 8] = b"FDCKPT01";

/// The header of a training checkpoint file: which inputs it was trained on (`tag`), the
/// steps done, and the training segments so far. The learner's state follows it, opaque here.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointHeader {
    pub tag: String,
    pub step: usize,
    pub segments: Vec<Segment>,
    /// blake3 of the state that follows.
    pub blake3: String,
}

fn flex() -> String {
    "flex".into()
}

impl CellResult {
    /// The digest of what the cell gives its dependents: the names and blake3s of its files
    /// and of the shared weights it lists, less its resolved cell, its table rows and what
    /// holds timings (its log, the models' records), so that a cell computed again to the
    /// same bits gives the same digest.
    pub fn artifact_digest(&self) -> String {
        let mut h = blake3::Hasher::new();
        for (name, hash) in self.files.iter().filter(|(n, _)| is_artifact(n)) {
            h.update(format!("cell/{name}\0{hash}\n").as_bytes());
        }
        for (path, hash) in self.models.iter().filter(|(p, _)| !p.ends_with(".json")) {
            h.update(format!("{path}\0{hash}\n").as_bytes());
        }
        h.finalize().to_hex().to_string()
    }

    /// The first metric that is not a finite number, described.
    pub fn non_finite(&self) -> Option<String> {
        non_finite(&self.metrics)
    }
}

/// Whether the cell file `name` is an artifact, what a dependent reads: not its
/// `cell.json` (a function of the id but for the settings of no id, `checkpoint_every`: what
/// the cell is, not what it gives), its log (timings) or its rows of the tables (its results,
/// with timings).
pub fn is_artifact(name: &str) -> bool {
    !matches!(name, "log.txt" | "cell.json") && !name.starts_with("rows-")
}

/// The first of `metrics` that is not a finite number, described: a result is finite or its
/// cell failed.
pub fn non_finite(metrics: &[Metric]) -> Option<String> {
    metrics.iter().find(|m| !m.value.is_finite()).map(|m| {
        format!(
            "metric {}{} is {} (not finite)",
            m.metric,
            m.task.as_deref().map(|t| format!(" of {t}")).unwrap_or_default(),
            m.value
        )
    })
}

/// A file a light archive no longer holds (`flowdistill prune`): its size and blake3.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PrunedFile {
    pub bytes: u64,
    pub blake3: String,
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
        self.0.join(CELL_WEIGHTS)
    }
    pub fn failure_path(&self) -> PathBuf {
        self.0.join("failed.json")
    }
    /// The latest training checkpoint of an unfinished model cell.
    pub fn train_checkpoint_path(&self) -> PathBuf {
        self.0.join(TRAIN_CHECKPOINT)
    }
    /// Writes a training checkpoint (header, then the learner's `state`) atomically.
    pub fn put_train_checkpoint(&self, header: &CheckpointHeader, state: &[u8]) -> Result<(), ArchiveError> {
        let json = serde_json::to_vec(header).expect("headers serialise");
        let mut bytes = Vec::with_capacity(16 + json.len() + state.len());
        bytes.extend_from_slice(CKPT_MAGIC);
        bytes.extend_from_slice(&(json.len() as u64).to_le_bytes());
        bytes.extend_from_slice(&json);
        bytes.extend_from_slice(state);
        atomic_write(&self.train_checkpoint_path(), &bytes)
    }
    /// The training checkpoint here, checked: its header and its state (whose blake3 the
    /// header records). `Ok(None)` when there is none; `Err` for one that does not check.
    pub fn read_train_checkpoint(&self) -> Result<Option<(CheckpointHeader, Vec<u8>)>, String> {
        let path = self.train_checkpoint_path();
        let bytes = match fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(format!("{}: {e}", path.display())),
        };
        let bad = |why: &str| format!("{}: {why}", path.display());
        if bytes.len() < 16 || &bytes[..8] != CKPT_MAGIC {
            return Err(bad("not a training checkpoint"));
        }
        let n = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
        let json = bytes.get(16..16usize.saturating_add(n)).ok_or_else(|| bad("truncated"))?;
        let header: CheckpointHeader = serde_json::from_slice(json).map_err(|e| bad(&e.to_string()))?;
        let state = bytes[16 + n..].to_vec();
        let got = blake3::hash(&state).to_hex().to_string();
        if got != header.blake3 {
            return Err(bad(&format!("state has blake3 {got}, its header records {}", header.blake3)));
        }
        Ok(Some((header, state)))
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
            &CellFile {
                learn_version: crate::learn::LEARN_VERSION,
                cell,
                full_settings: &cell.full_settings,
            },
        )
    }
    /// Writes one of the cell's own files (a suite's data, a checkpoint), atomically.
    pub fn put(&self, name: &str, bytes: &[u8]) -> Result<(), ArchiveError> {
        atomic_write(&self.0.join(name), bytes)
    }
    /// Writes a finished cell: checkpoint, log, then the result (the "done" marker) with
    /// the checksums of every file in the folder.
    /// The training checkpoint of an unfinished cell goes (a finished cell resumes nothing).
    ///
    /// `rec` is what the engine adds to the suite's output.
    pub fn finish(
        &self,
        out: &CellOutput,
        curve: Vec<(usize, f64)>,
        rec: Recorded,
    ) -> Result<CellResult, ArchiveError> {
        if let Some(m) = &out.trained {
            self.put(CELL_WEIGHTS, &m.checkpoint)?;
        }
        let ckpt = self.train_checkpoint_path();
        if ckpt.exists() {
            fs::remove_file(&ckpt).map_err(io(&ckpt))?;
        }
        let mut log = out.log.join("\n");
        log.push('\n');
        self.put("log.txt", log.as_bytes())?;
        // The cell's rows of its suite's tables, one parquet file each: JSON would make the
        // result (what a light archive keeps) ten times larger.
        for (name, cols) in out.tables.iter().filter(|(_, c)| c.rows() > 0) {
            let path = self.path(&rows_file(name));
            self.put(
                &rows_file(name),
                &columns_parquet(cols).map_err(|source| ArchiveError::Polars { path, source })?,
            )?;
        }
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
            tables: BTreeMap::new(),
            curve,
            train_seconds: out.train_seconds,
            eval_seconds: out.eval_seconds,
            backend: rec.backend,
            threads: rec.threads,
            files,
            models: rec.models,
            inputs: rec.inputs,
            training_segments: rec.segments,
            rebuild: None,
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
    /// blake3 of each finished cell's `result.json`, by cell id (format 3): with the tables'
    /// checksums, what chains every file of the archive to this manifest.
    #[serde(default)]
    pub cells: BTreeMap<String, String>,
    /// The files `flowdistill prune` removed, by path in the archive: a light archive.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub pruned: BTreeMap<String, PrunedFile>,
    /// The blake3 of this manifest as it was before it was pruned: the archive it is the
    /// light copy of (see [`Archive::identity`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pruned_from: Option<String>,
    /// blake3 of each rebuilt artifact's `result.json` (`rebuilt/<id>/`), by cell id.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rebuilt: BTreeMap<String, String>,
}

impl Manifest {
    /// The bytes this manifest is written as.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut bytes = serde_json::to_vec_pretty(self).expect("archive values serialise");
        bytes.push(b'\n');
        bytes
    }
    /// The manifest it was before pruning: `pruned` and `pruned_from` taken out.
    fn unpruned(&self) -> Manifest {
        Manifest { pruned: BTreeMap::new(), pruned_from: None, ..self.clone() }
    }
}

impl Archive {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    pub fn cell(&self, id: &str) -> CellDir {
        CellDir(self.root.join("cells").join(id))
    }
    /// `rebuilt/<id>/`: the artifacts of a finished cell of a light archive computed again
    /// because a cell that runs needs them; its own `result.json` lists them, with how they
    /// compare with the recorded ones ([`CellResult::rebuild`]).
    pub fn rebuilt(&self, id: &str) -> CellDir {
        CellDir(self.root.join("rebuilt").join(id))
    }
    /// The checked result of `rebuilt/<id>/`, when there is one that checks.
    pub fn read_rebuilt(
        &self,
        id: &str,
        pruned: &BTreeMap<String, PrunedFile>,
        need_files: bool,
    ) -> Option<CellResult> {
        let r = self.check_result_at(&format!("rebuilt/{id}"), None, pruned, need_files).ok()?.0;
        r.rebuild.is_some().then_some(r)
    }
    /// The digest cell `id` gives a dependent that reads its rebuilt artifacts: the recorded
    /// one when every artifact was rebuilt identical, else the rebuilt files' own.
    pub fn rebuilt_digest(&self, recorded: &CellResult, rebuilt: &CellResult) -> String {
        if rebuilt.rebuild.as_ref().is_some_and(Rebuild::identical) {
            recorded.artifact_digest()
        } else {
            rebuilt.artifact_digest()
        }
    }
    /// The ids that have a rebuilt folder with a result, in name order.
    pub fn rebuilt_ids(&self) -> Vec<String> {
        self.done_ids("rebuilt")
    }
    /// `models/<train id>.safetensors` and `.json`: trained weights shared by the cells
    /// that differ only in how they are evaluated. The JSON is written last.
    fn model_paths(&self, train_id: &str) -> (PathBuf, PathBuf) {
        let dir = self.root.join("models");
        (dir.join(format!("{train_id}.safetensors")), dir.join(format!("{train_id}.json")))
    }
    /// The trained model of `train_id`, when its record and weights are here and the weights
    /// match the blake3 the record gives them. `Err` with the reason for weights that are
    /// there but do not match (or a record that cannot be read): never used, trained again.
    pub fn read_model(
        &self,
        train_id: &str,
        inputs: &BTreeMap<String, String>,
    ) -> Result<Option<TrainedModel>, String> {
        let Some(m) = self.read_trained(train_id)? else { return Ok(None) };
        if !m.inputs.is_empty() && m.inputs != *inputs {
            let (_, meta) = self.model_paths(train_id);
            return Err(format!("{}: trained on other inputs than its cell has now", meta.display()));
        }
        Ok(Some(m))
    }
    /// The model of `train_id` with its weights, checked against the record's blake3 (none
    /// when its files are not there).
    pub fn read_trained(&self, train_id: &str) -> Result<Option<TrainedModel>, String> {
        let (weights, meta) = self.model_paths(train_id);
        if !(weights.is_file() && meta.is_file()) {
            return Ok(None);
        }
        let mut m: TrainedModel = read_json(&meta).map_err(|e| e.to_string())?;
        m.checkpoint = fs::read(&weights).map_err(|e| format!("{}: {e}", weights.display()))?;
        if let Some(want) = &m.weights_blake3 {
            let got = blake3::hash(&m.checkpoint).to_hex().to_string();
            if got != *want {
                return Err(format!(
                    "{}: blake3 {got} does not match the record's {want}",
                    weights.display()
                ));
            }
        }
        Ok(Some(m))
    }
    /// Writes the model of `train_id` (weights, then its record with their blake3) and
    /// returns the blake3 of both files by their path in the archive.
    pub fn write_model(
        &self,
        train_id: &str,
        m: &TrainedModel,
        inputs: &BTreeMap<String, String>,
    ) -> Result<BTreeMap<String, String>, ArchiveError> {
        let (weights, meta) = self.model_paths(train_id);
        atomic_write(&weights, &m.checkpoint)?;
        let record = TrainedModel {
            checkpoint: Vec::new(),
            weights_blake3: Some(blake3::hash(&m.checkpoint).to_hex().to_string()),
            inputs: inputs.clone(),
            curve: m.curve.clone(),
            val_curve: m.val_curve.clone(),
            train_seconds: m.train_seconds,
        };
        write_json(&meta, &record)?;
        self.model_digests(train_id)
    }
    /// The blake3 of the model files of `train_id`, by their path in the archive.
    pub fn model_digests(&self, train_id: &str) -> Result<BTreeMap<String, String>, ArchiveError> {
        let (weights, meta) = self.model_paths(train_id);
        let mut out = BTreeMap::new();
        for p in [weights, meta] {
            out.insert(self.relative(&p), file_hash(&p)?);
        }
        Ok(out)
    }
    /// `path` (under the archive) relative to its root, with `/`.
    fn relative(&self, path: &Path) -> String {
        let rel = path.strip_prefix(&self.root).unwrap_or(path);
        rel.components().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/")
    }
    /// Checks cell `id` as a finished cell and returns its result with the blake3 of its
    /// `result.json`: that file parses (and has the blake3 `listed`, the manifest's, when
    /// given), its metrics are finite, and every file it lists (its folder's and the shared
    /// model files) is here with the recorded bytes, or was pruned with those bytes
    /// (`pruned`, the manifest's record) unless `need_files`. `Err` names the first file that
    /// does not match and why.
    pub fn check_cell(
        &self,
        id: &str,
        listed: Option<&str>,
        pruned: &BTreeMap<String, PrunedFile>,
        need_files: bool,
    ) -> Result<(CellResult, String), String> {
        self.check_result_at(&format!("cells/{id}"), listed, pruned, need_files)
    }

    /// [`Archive::check_cell`] for the result in the folder `rel` (relative to the root):
    /// `cells/<id>`, or `rebuilt/<id>` for a rebuilt artifact.
    pub fn check_result_at(
        &self,
        rel: &str,
        listed: Option<&str>,
        pruned: &BTreeMap<String, PrunedFile>,
        need_files: bool,
    ) -> Result<(CellResult, String), String> {
        self.check_result_needing(rel, listed, pruned, need_files, need_files)
    }

    /// [`Archive::check_cell`] as a dependent needs it: every file of the cell's folder here
    /// (what a dependent reads), its `models/` copies here or pruned (they serve reuse
    /// only; decision 0006).
    pub fn check_dependency(
        &self,
        id: &str,
        pruned: &BTreeMap<String, PrunedFile>,
    ) -> Result<(CellResult, String), String> {
        self.check_result_needing(&format!("cells/{id}"), None, pruned, true, false)
    }

    /// Whether finished cell `id` can be copied whole into another archive: its record and
    /// every file of its folder here and intact, and each shared weights file (`models/`)
    /// here too or, where a light archive pruned it and kept the cell's own weights (a
    /// teacher of a run in flight), the same bytes as those ([`Archive::import_cell`] takes
    /// them from the folder then).
    pub fn importable(&self, id: &str, listed: Option<&str>, pruned: &BTreeMap<String, PrunedFile>) -> bool {
        let Ok((r, _)) = self.check_result_needing(&format!("cells/{id}"), listed, pruned, true, false)
        else {
            return false;
        };
        let own = r.files.get(CELL_WEIGHTS);
        r.models.iter().all(|(rel, want)| {
            self.root.join(rel).is_file() || (rel.ends_with(".safetensors") && own == Some(want))
        })
    }

    fn check_result_needing(
        &self,
        rel: &str,
        listed: Option<&str>,
        pruned: &BTreeMap<String, PrunedFile>,
        need_files: bool,
        need_models: bool,
    ) -> Result<(CellResult, String), String> {
        let path = self.root.join(rel).join("result.json");
        let bytes = fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let digest = blake3::hash(&bytes).to_hex().to_string();
        if let Some(want) = listed
            && digest != want
        {
            return Err(format!("{}: blake3 {digest} does not match the manifest's {want}", path.display()));
        }
        let r: CellResult = serde_json::from_slice(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        if let Some(m) = r.non_finite() {
            return Err(format!("{}: {m}", path.display()));
        }
        for (name, want) in &r.files {
            self.check_file(&format!("{rel}/{name}"), want, pruned, need_files)?;
        }
        for (rel, want) in &r.models {
            self.check_file(rel, want, pruned, need_models)?;
        }
        Ok((r, digest))
    }

    /// One recorded file (`rel`, relative to the root) against the blake3 `want`.
    fn check_file(
        &self,
        rel: &str,
        want: &str,
        pruned: &BTreeMap<String, PrunedFile>,
        need_files: bool,
    ) -> Result<(), String> {
        let path = self.root.join(rel);
        match fs::read(&path) {
            Ok(bytes) => {
                let got = blake3::hash(&bytes).to_hex().to_string();
                if got != want {
                    return Err(format!(
                        "{}: blake3 {got} does not match the record's {want}",
                        path.display()
                    ));
                }
                Ok(())
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => match pruned.get(rel) {
                Some(p) if p.blake3 != want => Err(format!(
                    "{}: pruned with blake3 {}, but its cell records {want}",
                    path.display(),
                    p.blake3
                )),
                Some(_) if need_files => Err(format!("{}: pruned (this is a light archive)", path.display())),
                Some(_) => Ok(()),
                None => Err(format!("{}: missing, and not recorded as pruned", path.display())),
            },
            Err(e) => Err(format!("{}: {e}", path.display())),
        }
    }

    /// The cell ids that have a folder with a `result.json`, in name order.
    pub fn cell_ids_done(&self) -> Vec<String> {
        self.done_ids("cells")
    }

    /// The names of the folders under `folder` (`cells`, `rebuilt`) that hold a
    /// `result.json`, in name order.
    fn done_ids(&self, folder: &str) -> Vec<String> {
        let dir = self.root.join(folder);
        let mut ids: Vec<String> = fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| !n.starts_with('.') && CellDir(dir.join(n)).is_done())
            .collect();
        ids.sort();
        ids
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
        // A teacher a light archive kept has its own weights only ([`Archive::importable`]
        // checked they are the shared file's bytes).
        // A light copy's record comes without its weights (the source pruned them).
        let w = if w.is_file() { w } else { from.join(CELL_WEIGHTS) };
        if m.is_file() && !m2.is_file() {
            let dir = self.root.join("models");
            fs::create_dir_all(&dir).map_err(io(&dir))?;
            if w.is_file() {
                let tw = dir.join(format!(".tmp-import-{train_id}"));
                let _ = fs::remove_file(&tw);
                link(&w, &tw)?;
                fs::rename(&tw, &w2).map_err(io(&w2))?;
            }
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

    /// Takes `ARCHIVE/.lock` for this process. The lock names its holder by host, pid and
    /// the process's start time ([`process_tag`]), so a lock whose holder is gone, or whose
    /// pid now belongs to another process, is taken over; a lock held on another host is
    /// respected (it cannot be checked from here).
    pub fn lock(&self) -> Result<ArchiveLock, ArchiveError> {
        fs::create_dir_all(&self.root).map_err(io(&self.root))?;
        let path = self.root.join(".lock");
        for _ in 0..2 {
            match fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    let _ = writeln!(f, "{}", process_tag(std::process::id()).unwrap_or_default());
                    return Ok(ArchiveLock(path));
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let held = fs::read_to_string(&path).unwrap_or_default();
                    if let Some(holder) = lock_holder_alive(held.trim()) {
                        return Err(ArchiveError::Invalid {
                            path: self.root.clone(),
                            message: format!(
                                "another run ({holder}) is writing this archive; if it is not, remove {}",
                                path.display()
                            ),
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
        if !READS.contains(&m.format) {
            return Err(ArchiveError::Invalid {
                path: p,
                message: format!(
                    "archive format {} is not one this version reads ({READS:?}); rerun its spec",
                    m.format
                ),
            });
        }
        Ok(m)
    }

    /// Whether a run of spec `spec_name` (suite `suite`) may write into this folder: yes when
    /// it holds no archive or one of the same spec and suite; another spec's or suite's
    /// archive only with `force`, and then that archive's tables are removed (its cell
    /// folders stay: cells of other ids are never read).
    pub fn check_owner(&self, suite: &str, spec_name: &str, force: bool) -> Result<(), ArchiveError> {
        let theirs = match self.read_manifest() {
            Ok(m) => Some((m.suite.clone(), m.spec_name.clone(), Some(m))),
            Err(ArchiveError::NotAnArchive { .. }) => self.cell_ids_done().iter().find_map(|id| {
                let v: serde_json::Value = read_json(&self.cell(id).path("cell.json")).ok()?;
                let s = v.get("suite")?.as_str()?.to_string();
                (s != suite).then(|| (s, "?".to_string(), None))
            }),
            Err(e) => return Err(e),
        };
        let Some((their_suite, their_spec, manifest)) = theirs else { return Ok(()) };
        if their_suite == suite && (their_spec == spec_name || their_spec == "?") {
            return Ok(());
        }
        if !force {
            return Err(ArchiveError::Refused {
                path: self.root.clone(),
                message: format!(
                    "holds the archive of spec {their_spec:?} (suite {their_suite}); a run of {spec_name:?} (suite {suite}) does not write into it without --force (or choose another --out)"
                ),
            });
        }
        for entry in manifest.iter().flat_map(|m| m.tables.values()) {
            let p = self.root.join(&entry.file);
            if p.is_file() {
                fs::remove_file(&p).map_err(io(&p))?;
            }
        }
        Ok(())
    }

    /// Makes this archive a light archive: removes the heavy files (a data cell's files but
    /// its `cell.json` and log, a model cell's weights, `models/*.safetensors`, Slurm's logs)
    /// after recording each (path, size, blake3) in the manifest, with the blake3 of the
    /// manifest it was. The training checkpoints of unfinished cells go too, unless
    /// `keep_checkpoints` (so that a light archive can carry a long training to another
    /// machine). The archive must verify first. The manifest is written before any file
    /// goes, so a prune killed halfway leaves files that still match their record, and
    /// pruning again finishes it.
    pub fn prune(&self, keep_checkpoints: bool) -> Result<Pruned, ArchiveError> {
        let _lock = self.lock()?;
        let m = self.open_verified()?;
        // A light archive whose tables were written again (`run --tables-only`, or a run
        // that rebuilt its pruned demos) carries its pruning record and no `pruned_from`:
        // the archive it stands for is that manifest without the record, which is what
        // `verify` recomputes.
        let identity = match (&m.pruned_from, m.pruned.is_empty()) {
            (None, false) => blake3::hash(&m.unpruned().to_bytes()).to_hex().to_string(),
            _ => self.identity()?,
        };
        let kinds = self.read_table("cells")?;
        let polars = |source| ArchiveError::Polars { path: self.table_path("cells"), source };
        let ids = str_column(&kinds, "cell").map_err(polars)?;
        let kind = str_column(&kinds, "kind").map_err(polars)?;
        let data: std::collections::BTreeSet<String> = ids
            .into_iter()
            .zip(kind)
            .filter(|(_, k)| k.as_deref() == Some("data"))
            .filter_map(|(i, _)| i)
            .collect();
        // With the checkpoints, the weights a cell still to finish reads: its teachers'
        // (decision 0006). Their `models/` copy goes (the cell folder's is what is read).
        let teachers = if keep_checkpoints { unfinished_deps(&m) } else { Default::default() };
        let mut out = Pruned::default();
        let mut heavy: BTreeMap<String, String> = BTreeMap::new();
        let folders = m
            .cells
            .keys()
            .map(|id| (id, format!("cells/{id}")))
            .chain(m.rebuilt.keys().map(|id| (id, format!("rebuilt/{id}"))));
        for (id, rel) in folders {
            let r: CellResult = read_json(&self.root.join(&rel).join("result.json"))?;
            for (name, hash) in &r.files {
                let keep = if data.contains(id) {
                    name == "cell.json" || name == "log.txt" || name.starts_with("rows-")
                } else {
                    !name.ends_with(".safetensors") || (rel.starts_with("cells/") && teachers.contains(id))
                };
                if keep && name.ends_with(".safetensors") {
                    out.kept_weights += 1;
                }
                if !keep {
                    heavy.insert(format!("{rel}/{name}"), hash.clone());
                }
            }
            for (rel, hash) in r.models.iter().filter(|(p, _)| p.ends_with(".safetensors")) {
                heavy.insert(rel.clone(), hash.clone());
            }
        }
        // An unfinished cell's checkpoint is in no result: removed, not recorded (the
        // cell's next run writes its own).
        let checkpoints: Vec<PathBuf> = if keep_checkpoints {
            Vec::new()
        } else {
            fs::read_dir(self.root.join("cells"))
                .into_iter()
                .flatten()
                .flatten()
                .map(|e| e.path().join(TRAIN_CHECKPOINT))
                .filter(|p| p.is_file())
                .collect()
        };
        for e in fs::read_dir(self.root.join("slurm/logs")).into_iter().flatten().flatten() {
            if e.path().is_file() {
                let rel = format!("slurm/logs/{}", e.file_name().to_string_lossy());
                heavy.insert(rel, file_hash(&e.path())?);
            }
        }
        let mut record = m.pruned.clone();
        for (rel, hash) in &heavy {
            let path = self.root.join(rel);
            if let Ok(meta) = fs::metadata(&path) {
                record.insert(rel.clone(), PrunedFile { bytes: meta.len(), blake3: hash.clone() });
                out.files += 1;
                out.bytes += meta.len();
            }
        }
        let light =
            Manifest { pruned: record, pruned_from: Some(m.pruned_from.clone().unwrap_or(identity)), ..m };
        atomic_write(&self.manifest_path(), &light.to_bytes())?;
        for rel in heavy.keys() {
            let path = self.root.join(rel);
            match fs::remove_file(&path) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io(&path)(e)),
            }
        }
        for path in checkpoints {
            out.files += 1;
            out.bytes += fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            fs::remove_file(&path).map_err(io(&path))?;
        }
        out.left = dir_bytes(&self.root);
        Ok(out)
    }

    /// Adds `files` (light copies' files their sources pruned, [`crate::core::engine::import_finished`])
    /// to the manifest's record of pruned files, so that the copied cells check as a light
    /// archive's do (a copy's record of a path replaces one the manifest had: the copy
    /// replaced the cell's folder). An archive with no manifest yet is
    /// left as it is: its first tables record them ([`Archive::write_tables_recording`]).
    /// The caller holds the archive's lock.
    pub fn record_pruned(&self, files: &BTreeMap<String, PrunedFile>) -> Result<(), ArchiveError> {
        if files.is_empty() || !self.manifest_path().is_file() {
            return Ok(());
        }
        let mut m = self.read_manifest()?;
        let before = m.pruned.clone();
        m.pruned.extend(files.iter().map(|(rel, p)| (rel.clone(), p.clone())));
        if m.pruned != before {
            atomic_write(&self.manifest_path(), &m.to_bytes())?;
        }
        Ok(())
    }

    /// What names this archive: the blake3 of its manifest, or for a light archive that of
    /// the manifest it was pruned from (so an archive and its light copy are one archive).
    pub fn identity(&self) -> Result<String, ArchiveError> {
        let m = self.read_manifest()?;
        Ok(match &m.pruned_from {
            Some(d) => d.clone(),
            None => file_hash(&self.manifest_path())?,
        })
    }

    pub fn read_table(&self, name: &str) -> Result<DataFrame, ArchiveError> {
        let path = self.table_path(name);
        let f = fs::File::open(&path).map_err(io(&path))?;
        ParquetReader::new(f).finish().map_err(|source| ArchiveError::Polars { path, source })
    }

    /// Finished cell `id`'s rows of one table (its `rows-<table>.parquet`), read after the
    /// cell's record and files were checked; none when the cell wrote no such rows.
    pub fn cell_rows(&self, id: &str, table: &str) -> Result<Option<DataFrame>, ArchiveError> {
        let pruned = self.read_manifest().map(|m| m.pruned).unwrap_or_default();
        let (r, _) = self
            .check_cell(id, None, &pruned, false)
            .map_err(|message| ArchiveError::Invalid { path: self.cell(id).result_path(), message })?;
        let name = rows_file(table);
        if !r.files.contains_key(&name) {
            return Ok(None);
        }
        let path = self.cell(id).path(&name);
        let f = fs::File::open(&path).map_err(io(&path))?;
        ParquetReader::new(f).finish().map(Some).map_err(|source| ArchiveError::Polars { path, source })
    }

    /// A finished cell's rows of its suite's tables: its `rows-<table>.parquet` files (read
    /// after its record was checked), or the `tables` of a result written before them.
    pub(crate) fn cell_tables(
        &self,
        dir: &CellDir,
        r: &CellResult,
    ) -> Result<BTreeMap<String, Columns>, ArchiveError> {
        let mut out = r.tables.clone();
        for name in r.files.keys() {
            let Some(table) = name.strip_prefix("rows-").and_then(|n| n.strip_suffix(".parquet")) else {
                continue;
            };
            let path = dir.path(name);
            let f = fs::File::open(&path).map_err(io(&path))?;
            let polars = |source| ArchiveError::Polars { path: path.clone(), source };
            let df = ParquetReader::new(f).finish().map_err(polars)?;
            out.insert(table.to_string(), frame_columns(&df).map_err(polars)?);
        }
        Ok(out)
    }

    pub(crate) fn invalid(&self, table: &str, message: String) -> ArchiveError {
        ArchiveError::Invalid { path: self.table_path(table), message }
    }

    /// Checks every table and every finished cell's files against their checksums. Returns
    /// the problems found, each naming its file.
    pub fn verify(&self) -> Result<Vec<String>, ArchiveError> {
        Ok(self.problems(&self.read_manifest()?))
    }

    /// What does not match `m`: its tables, the `result.json` of every finished cell and
    /// every file that result lists (a light archive's pruned files as recorded), each
    /// problem naming its file.
    fn problems(&self, m: &Manifest) -> Vec<String> {
        let mut problems = Vec::new();
        for name in COMMON_TABLES {
            if !m.tables.contains_key(name) {
                problems.push(format!("{}: missing from the manifest", self.table_path(name).display()));
            }
        }
        for entry in m.tables.values() {
            if let Err(p) = self.check_file(&entry.file, &entry.blake3, &BTreeMap::new(), true) {
                problems.push(p);
            }
        }
        if let Some(want) = &m.pruned_from {
            let got = blake3::hash(&m.unpruned().to_bytes()).to_hex().to_string();
            if got != *want {
                problems.push(format!(
                    "{}: without its pruning record it has blake3 {got}, not the {want} it was pruned from",
                    self.manifest_path().display()
                ));
            }
        }
        for (rel, p) in &m.pruned {
            let path = self.root.join(rel);
            if let Ok(bytes) = fs::read(&path) {
                let got = blake3::hash(&bytes).to_hex().to_string();
                if got != p.blake3 {
                    problems.push(format!(
                        "{}: put back with blake3 {got}; it was pruned with {}",
                        path.display(),
                        p.blake3
                    ));
                }
            }
        }
        if m.format >= 3 {
            for (id, digest) in &m.cells {
                if let Err(p) = self.check_cell(id, Some(digest), &m.pruned, false) {
                    problems.push(p);
                }
            }
            for (id, digest) in &m.rebuilt {
                if let Err(p) = self.check_result_at(&format!("rebuilt/{id}"), Some(digest), &m.pruned, false)
                {
                    problems.push(p);
                }
            }
            return problems;
        }
        // Format 2: the finished cells are the plan's less the failed and skipped.
        for c in m.plan.get("cells").and_then(|c| c.as_array()).into_iter().flatten() {
            let id = c.get("id").and_then(|v| v.as_str()).unwrap_or_default();
            if m.failed.iter().chain(&m.skipped).any(|f| f == id) {
                continue;
            }
            if let Err(p) = self.check_cell(id, None, &m.pruned, false) {
                problems.push(p);
            }
        }
        problems
    }

    /// An archive without a manifest (a run interrupted, or still running, before it wrote
    /// one): the finished cells found in `cells/` and what does not match their records.
    pub fn verify_cells(&self) -> (usize, Vec<String>) {
        let ids = self.cell_ids_done();
        let problems =
            ids.iter().filter_map(|id| self.check_cell(id, None, &BTreeMap::new(), false).err()).collect();
        (ids.len(), problems)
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

/// `host pid start`: this host's name, `pid` and the process's start time (clock ticks
/// since boot, `/proc/<pid>/stat`'s field 22), which together name one process even after
/// its pid is reused. `None` when the process is not running here.
pub fn process_tag(pid: u32) -> Option<String> {
    Some(format!("{} {pid} {}", super::provenance::hostname(), process_start(pid)?))
}

/// The start time of process `pid` while it runs (a zombie, killed and not yet reaped, does
/// not run).
fn process_start(pid: u32) -> Option<u64> {
    let stat = fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let rest: Vec<&str> = stat[stat.rfind(')')? + 1..].split_whitespace().collect();
    if matches!(rest.first(), Some(&("Z" | "X" | "x"))) {
        return None;
    }
    rest.get(19)?.parse().ok()
}

/// Whether the lock text `held` names a process that still holds it: described, or `None`
/// when it is stale. Locks of earlier versions held a bare pid: held when that pid runs a
/// flowdistill.
fn lock_holder_alive(held: &str) -> Option<String> {
    let parts: Vec<&str> = held.split_whitespace().collect();
    match parts.as_slice() {
        [host, pid, start] => {
            if *host != super::provenance::hostname() {
                return Some(format!("pid {pid} on host {host}"));
            }
            let pid: u32 = pid.parse().ok()?;
            (process_start(pid)?.to_string() == *start).then(|| format!("pid {pid}"))
        }
        [pid] => {
            let pid: u32 = pid.parse().ok()?;
            let cmd = fs::read(format!("/proc/{pid}/cmdline")).ok()?;
            String::from_utf8_lossy(&cmd).contains("flowdistill").then(|| format!("pid {pid}"))
        }
        _ => None,
    }
}

/// What [`Archive::prune`] removed, and the bytes left.
#[derive(Debug, Clone, Default)]
pub struct Pruned {
    pub files: usize,
    pub bytes: u64,
    pub left: u64,
    /// Weights kept because an unfinished cell reads them (`--keep-checkpoints`).
    pub kept_weights: usize,
}

/// The finished cells of the manifest's plan that a cell still to finish depends on.
fn unfinished_deps(m: &Manifest) -> std::collections::BTreeSet<String> {
    let cells = m.plan.get("cells").and_then(|c| c.as_array()).map(Vec::as_slice).unwrap_or_default();
    cells
        .iter()
        .filter(|c| c.get("id").and_then(|i| i.as_str()).is_some_and(|id| !m.cells.contains_key(id)))
        .flat_map(|c| c.get("deps").and_then(|d| d.as_array()).map(Vec::as_slice).unwrap_or_default())
        .filter_map(|d| d.as_str())
        .filter(|d| m.cells.contains_key(*d))
        .map(str::to_string)
        .collect()
}

/// The bytes of every file under `dir`.
pub fn dir_bytes(dir: &Path) -> u64 {
    fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| {
            let p = e.path();
            if p.is_dir() { dir_bytes(&p) } else { e.metadata().map(|m| m.len()).unwrap_or(0) }
        })
        .sum()
}

/// Removes the lock when dropped.
pub struct ArchiveLock(PathBuf);

impl Drop for ArchiveLock {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.0);
    }
}
