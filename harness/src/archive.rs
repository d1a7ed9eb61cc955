//! The result archive: one folder per cell (its resolved spec, log, result, checkpoint),
//! the tables built from them (parquet, through polars) and a manifest with checksums.
//!
//! Invariants: every file is written atomically (a temporary file in the same folder, then
//! a rename), so a run killed at any moment leaves only whole files; a cell is finished
//! exactly when its `result.json` exists (written last); only this module writes parquet.

use std::fs;
use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};

use polars::prelude::*;
use serde::{Deserialize, Serialize};

use crate::plan::{Cell, Plan};
use crate::spec::Spec;
use crate::toy::{ToyResult, TrainedModel};

/// Errors of the archive, with the path involved.
#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Polars { path: PathBuf, source: PolarsError },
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

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), ArchiveError> {
    let mut bytes = serde_json::to_vec_pretty(value).expect("archive values serialise");
    bytes.push(b'\n');
    atomic_write(path, &bytes)
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ArchiveError> {
    let bytes = fs::read(path).map_err(io(path))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| ArchiveError::Invalid { path: path.to_path_buf(), message: e.to_string() })
}

/// A failed cell's record.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Failure {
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
    /// Finished: the result is written last, after the checkpoint.
    pub fn is_done(&self) -> bool {
        self.result_path().is_file() && self.checkpoint_path().is_file()
    }
    /// Writes the resolved cell before training starts.
    pub fn begin(&self, cell: &Cell) -> Result<(), ArchiveError> {
        fs::create_dir_all(&self.0).map_err(io(&self.0))?;
        // Leftovers of a killed run: temporary files that were never renamed, an old failure.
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
            full_settings: &'a crate::settings::Settings,
        }
        write_json(
            &self.0.join("cell.json"),
            &CellFile { learn_version: crate::plan::LEARN_VERSION, cell, full_settings: &cell.full_settings },
        )
    }
    /// Writes a finished cell: checkpoint, log, then the result (the "done" marker).
    pub fn finish(&self, result: &ToyResult, checkpoint: &[u8]) -> Result<(), ArchiveError> {
        atomic_write(&self.checkpoint_path(), checkpoint)?;
        let mut log = result.log.join("\n");
        log.push('\n');
        atomic_write(&self.0.join("log.txt"), log.as_bytes())?;
        write_json(&self.result_path(), result)
    }
    pub fn fail(&self, reason: &str) -> Result<(), ArchiveError> {
        fs::create_dir_all(&self.0).map_err(io(&self.0))?;
        write_json(&self.failure_path(), &Failure { reason: reason.to_string() })
    }
    pub fn read_result(&self) -> Result<ToyResult, ArchiveError> {
        read_json(&self.result_path())
    }
    pub fn read_checkpoint(&self) -> Result<Vec<u8>, ArchiveError> {
        fs::read(self.checkpoint_path()).map_err(io(&self.checkpoint_path()))
    }
    pub fn read_failure(&self) -> Option<Failure> {
        read_json(&self.failure_path()).ok()
    }
}

/// An archive folder.
pub struct Archive {
    pub root: PathBuf,
}

/// The tables of an archive, in the order they are written.
pub const TABLES: [&str; 5] = ["cells", "metrics", "toy_field", "toy_samples", "toy_density"];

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
    pub spec_name: String,
    pub spec_path: String,
    /// The spec file as it was read.
    pub spec_source: String,
    /// The validated spec (every default filled in).
    pub resolved: serde_json::Value,
    /// The expanded plan: every cell with its settings, seed and dependencies.
    pub plan: serde_json::Value,
    pub seeds: Vec<u64>,
    pub revision: String,
    pub versions: std::collections::BTreeMap<String, String>,
    pub machine: std::collections::BTreeMap<String, String>,
    pub created_unix: u64,
    pub failed: Vec<String>,
    pub tables: std::collections::BTreeMap<String, TableEntry>,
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
            return Err(ArchiveError::Invalid {
                path: self.root.clone(),
                message: "not an archive (no manifest.json); expected the output folder of `flowdistill run`"
                    .into(),
            });
        }
        read_json(&p)
    }

    pub fn read_table(&self, name: &str) -> Result<DataFrame, ArchiveError> {
        let path = self.table_path(name);
        let f = fs::File::open(&path).map_err(io(&path))?;
        ParquetReader::new(f).finish().map_err(|source| ArchiveError::Polars { path, source })
    }

    /// Builds the tables from the cell folders of `plan` and writes them and the manifest.
    pub fn write_tables(&self, spec: &Spec, plan: &Plan) -> Result<Manifest, ArchiveError> {
        let mut rows = Rows::default();
        let mut failed = Vec::new();
        for cell in &plan.cells {
            let dir = self.cell(&cell.id);
            if dir.is_done() {
                let r = dir.read_result()?;
                rows.add(cell, Ok(&r));
            } else {
                let reason = dir.read_failure().map(|f| f.reason).unwrap_or_else(|| "not run".into());
                failed.push(cell.id.clone());
                rows.add(cell, Err(&reason));
            }
        }
        let mut tables = std::collections::BTreeMap::new();
        for (name, mut df) in
            rows.frames().map_err(|source| ArchiveError::Polars { path: self.root.clone(), source })?
        {
            let path = self.table_path(name);
            let mut buf = Cursor::new(Vec::new());
            ParquetWriter::new(&mut buf)
                .finish(&mut df)
                .map_err(|source| ArchiveError::Polars { path: path.clone(), source })?;
            let bytes = buf.into_inner();
            atomic_write(&path, &bytes)?;
            tables.insert(
                name.to_string(),
                TableEntry {
                    file: format!("{name}.parquet"),
                    rows: df.height(),
                    blake3: blake3::hash(&bytes).to_hex().to_string(),
                },
            );
        }
        let manifest = Manifest {
            format: 1,
            spec_name: spec.name.clone(),
            spec_path: spec.path.display().to_string(),
            spec_source: spec.source.clone(),
            resolved: serde_json::to_value(spec).expect("spec serialises"),
            plan: serde_json::to_value(plan).expect("plan serialises"),
            seeds: spec.seeds.clone(),
            revision: crate::provenance::revision(),
            versions: crate::provenance::versions(),
            machine: crate::provenance::machine(),
            created_unix: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            failed,
            tables,
        };
        write_json(&self.manifest_path(), &manifest)?;
        Ok(manifest)
    }

    /// Checks every table against its checksum in the manifest. Returns the problems found.
    pub fn verify(&self) -> Result<Vec<String>, ArchiveError> {
        let m = self.read_manifest()?;
        let mut problems = Vec::new();
        for name in TABLES {
            let Some(entry) = m.tables.get(name) else {
                problems.push(format!("{name}: missing from the manifest"));
                continue;
            };
            let path = self.root.join(&entry.file);
            match fs::read(&path) {
                Err(e) => problems.push(format!("{}: {e}", path.display())),
                Ok(bytes) => {
                    let h = blake3::hash(&bytes).to_hex().to_string();
                    if h != entry.blake3 {
                        problems.push(format!(
                            "{}: blake3 {h} does not match the manifest's {}",
                            path.display(),
                            entry.blake3
                        ));
                    }
                }
            }
        }
        if let Some(cells) = m.plan.get("cells").and_then(|c| c.as_array()) {
            for c in cells {
                let id = c.get("id").and_then(|v| v.as_str()).unwrap_or_default();
                if !m.failed.iter().any(|f| f == id) && !self.cell(id).is_done() {
                    problems.push(format!("cell {id}: listed as finished but its result is missing"));
                }
            }
        }
        Ok(problems)
    }
}

/// Removes the lock when dropped.
pub struct ArchiveLock(PathBuf);

impl Drop for ArchiveLock {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.0);
    }
}

/// Column buffers of the five tables.
#[derive(Default)]
struct Rows {
    // cells
    c: Key,
    c_k: Vec<u32>,
    c_status: Vec<String>,
    c_reason: Vec<Option<String>>,
    c_train_s: Vec<Option<f64>>,
    c_eval_s: Vec<Option<f64>>,
    c_final_loss: Vec<Option<f64>>,
    c_deps: Vec<String>,
    c_aliases: Vec<String>,
    // metrics
    m: Key,
    m_task: Vec<Option<String>>,
    m_metric: Vec<String>,
    m_value: Vec<f64>,
    // field
    f: Key,
    f_task: Vec<Option<String>>,
    f_t: Vec<f64>,
    f_x: Vec<f64>,
    f_v: Vec<f64>,
    // samples
    s: Key,
    s_kind: Vec<String>,
    s_traj: Vec<Option<u32>>,
    s_t: Vec<f64>,
    s_x: Vec<f64>,
    s_task: Vec<Option<String>>,
    // density
    d: Key,
    d_t: Vec<f64>,
    d_x: Vec<f64>,
    d_density: Vec<f64>,
}

/// The columns that say which model a row is about.
#[derive(Default)]
struct Key {
    cell: Vec<String>,
    method: Vec<String>,
    label: Vec<String>,
    task_set: Vec<String>,
    lambda: Vec<Option<f64>>,
    schedule: Vec<Option<String>>,
    seed: Vec<u64>,
    variant: Vec<String>,
}

impl Key {
    fn push(&mut self, cell: &Cell, n: usize) {
        let lambda = cell.method.lambda();
        for _ in 0..n {
            self.cell.push(cell.id.clone());
            self.method.push(cell.method.name().as_str().into());
            self.label.push(cell.method.label());
            self.task_set.push(cell.task_names());
            self.lambda.push(lambda.and_then(|l| l.constant()));
            self.schedule.push(lambda.map(|l| l.label()));
            self.seed.push(cell.seed);
            self.variant.push(cell.variant_label.clone());
        }
    }
    fn columns(self) -> Vec<Column> {
        vec![
            Column::new("cell".into(), self.cell),
            Column::new("method".into(), self.method),
            Column::new("label".into(), self.label),
            Column::new("task_set".into(), self.task_set),
            Column::new("lambda".into(), self.lambda),
            Column::new("schedule".into(), self.schedule),
            Column::new("seed".into(), self.seed),
            Column::new("variant".into(), self.variant),
        ]
    }
}

impl Rows {
    fn add(&mut self, cell: &Cell, result: Result<&ToyResult, &str>) {
        self.c.push(cell, 1);
        self.c_k.push(cell.tasks.len() as u32);
        self.c_deps.push(cell.deps.join(","));
        self.c_aliases.push(cell.aliases.join(","));
        let r = match result {
            Err(reason) => {
                self.c_status.push("failed".into());
                self.c_reason.push(Some(reason.to_string()));
                self.c_train_s.push(None);
                self.c_eval_s.push(None);
                self.c_final_loss.push(None);
                return;
            }
            Ok(r) => r,
        };
        self.c_status.push("ok".into());
        self.c_reason.push(None);
        self.c_train_s.push(Some(r.train_seconds));
        self.c_eval_s.push(Some(r.eval_seconds));
        self.c_final_loss.push(r.curve.last().map(|c| c.1));

        self.m.push(cell, r.metrics.len());
        for m in &r.metrics {
            self.m_task.push(m.task.clone());
            self.m_metric.push(m.name.clone());
            self.m_value.push(m.value);
        }
        self.f.push(cell, r.field.len());
        for p in &r.field {
            self.f_task.push(p.task.clone());
            self.f_t.push(p.t);
            self.f_x.push(p.x);
            self.f_v.push(p.v);
        }
        self.s.push(cell, r.samples.len());
        for (x, task) in r.samples.iter().zip(&r.sample_task) {
            self.s_kind.push("final".into());
            self.s_traj.push(None);
            self.s_t.push(1.0);
            self.s_x.push(*x as f64);
            self.s_task.push(task.clone());
        }
        for (j, path) in r.traj_x.iter().enumerate() {
            self.s.push(cell, path.len());
            for (x, t) in path.iter().zip(&r.traj_t) {
                self.s_kind.push("trajectory".into());
                self.s_traj.push(Some(j as u32));
                self.s_t.push(*t);
                self.s_x.push(*x as f64);
                self.s_task.push(None);
            }
        }
        let nx = r.density_x.len();
        self.d.push(cell, r.density.len());
        for (i, v) in r.density.iter().enumerate() {
            self.d_t.push(r.density_t[i / nx]);
            self.d_x.push(r.density_x[i % nx]);
            self.d_density.push(*v);
        }
    }

    fn frames(self) -> PolarsResult<Vec<(&'static str, DataFrame)>> {
        let mut c = self.c.columns();
        c.extend([
            Column::new("k".into(), self.c_k),
            Column::new("status".into(), self.c_status),
            Column::new("reason".into(), self.c_reason),
            Column::new("train_seconds".into(), self.c_train_s),
            Column::new("eval_seconds".into(), self.c_eval_s),
            Column::new("final_loss".into(), self.c_final_loss),
            Column::new("deps".into(), self.c_deps),
            Column::new("aliases".into(), self.c_aliases),
        ]);
        let cells = DataFrame::new_infer_height(c)?;
        let mut m = self.m.columns();
        m.push(Column::new("task".into(), self.m_task));
        m.push(Column::new("metric".into(), self.m_metric));
        m.push(Column::new("value".into(), self.m_value));
        let mut f = self.f.columns();
        f.push(Column::new("task".into(), self.f_task));
        f.push(Column::new("t".into(), self.f_t));
        f.push(Column::new("x".into(), self.f_x));
        f.push(Column::new("v".into(), self.f_v));
        let mut s = self.s.columns();
        s.push(Column::new("kind".into(), self.s_kind));
        s.push(Column::new("trajectory".into(), self.s_traj));
        s.push(Column::new("t".into(), self.s_t));
        s.push(Column::new("x".into(), self.s_x));
        s.push(Column::new("task".into(), self.s_task));
        let mut d = self.d.columns();
        d.push(Column::new("t".into(), self.d_t));
        d.push(Column::new("x".into(), self.d_x));
        d.push(Column::new("density".into(), self.d_density));
        Ok(vec![
            ("cells", cells),
            ("metrics", DataFrame::new_infer_height(m)?),
            ("toy_field", DataFrame::new_infer_height(f)?),
            ("toy_samples", DataFrame::new_infer_height(s)?),
            ("toy_density", DataFrame::new_infer_height(d)?),
        ])
    }
}
