//! The Slurm launcher: the same plan and archive as a local run, its cells run as Slurm
//! job-array tasks instead of on this machine's thread pool.
//!
//! `run --launcher slurm` plans as a local run does, copies finished cells from sibling
//! archives, writes `ARCHIVE/slurm/submission.json` (the spec as read, the profile, the
//! backend: what a worker re-plans from), and submits the cells that are neither finished
//! nor queued or running as one job array per dependency level. A level's array starts
//! `afterany` the arrays of the levels below (not `afterok`: one failed expert would hold
//! back every student, where a local run skips only its dependents; each worker checks its
//! own cell's dependencies and records a skip as a local run does). A last job, after every
//! array, writes the tables, the manifest and the report (`finalize`). Every array task runs
//! `flowdistill cell ARCHIVE ID`: one cell, with the local run's atomic writes, a per-cell
//! lock and fault isolation. `ARCHIVE/slurm/jobs.json` records what was submitted (job id,
//! level, the cell of each array index), so a second `run` submits only what is missing
//! and `status` can name each cell's state, with Slurm's reason for a killed task.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use super::archive::{Archive, ArchiveError, atomic_write, read_json, write_json};
use super::engine;
use super::plan::Plan;
use super::spec::Spec;
use super::specfile;
use super::suite::Registry;

/// `sbatch` options of a submission.
#[derive(Debug, Clone, Default)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// At most this many tasks of an array at once (`%N`).
    pub max_parallel: Option<usize>,
    pub time: Option<String>,
    pub mem: Option<String>,
    pub cpus_per_task: usize,
    /// Passed to every `sbatch` as they are.
    pub sbatch_args: Vec<String>,
    /// The backend's name (`flex`, `libtorch`, `libtorch-cuda`).
    pub backend: String,
    /// Folder the finalize job writes the report into.
    pub report_dir: PathBuf,
}

/// What a worker needs to re-plan the spec exactly: `ARCHIVE/slurm/submission.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Submission {
    pub spec_path: String,
    pub spec_source: String,
    pub profile: Option<String>,
    pub backend: String,
    pub cpus_per_task: usize,
    pub report_dir: String,
}

/// One submitted job: an array of one level's cells, or the finalize job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobRecord {
    pub job_id: String,
    /// `array` or `finalize`.
    pub kind: String,
    pub level: usize,
    /// The cell of each array index.
    pub cells: Vec<String>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct JobLog {
    pub jobs: Vec<JobRecord>,
}

/// Slurm's view of one array task: its state and reason (`PENDING`/`Dependency`,
/// `CANCELLED`, `TIMEOUT`, `OUT_OF_MEMORY`, ...).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskState {
    pub job: String,
    pub state: String,
    pub reason: String,
}

/// Errors of the launcher (a Slurm command that failed, or the archive).
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error(transparent)]
    Archive(#[from] ArchiveError),
    #[error("{0}")]
    Slurm(String),
    #[error("{0}")]
    Input(String),
}

impl super::suite::CommandFailure {
    /// A Slurm error: its archive error as [`Self::archive`], bad input, or Slurm failing.
    pub fn slurm(e: SlurmError) -> Self {
        match e {
            SlurmError::Archive(e) => Self::archive(e),
            SlurmError::Input(m) => Self::input(m),
            SlurmError::Slurm(m) => Self::failed(m),
        }
    }
}

fn dir(archive: &Archive) -> PathBuf {
    archive.root.join("slurm")
}

fn submission_path(archive: &Archive) -> PathBuf {
    dir(archive).join("submission.json")
}

fn jobs_path(archive: &Archive) -> PathBuf {
    dir(archive).join("jobs.json")
}

pub fn read_jobs(archive: &Archive) -> Result<JobLog, ArchiveError> {
    let p = jobs_path(archive);
    if p.is_file() { read_json(&p) } else { Ok(JobLog::default()) }
}

pub fn read_submission(archive: &Archive) -> Result<Submission, ArchiveError> {
    read_json(&submission_path(archive))
}

/// The spec and plan of a submission, re-planned as the submitter planned them.
impl Submission {
    /// What re-plans an archive run locally: its manifest's spec and profile.
    pub fn of_manifest(m: &super::archive::Manifest) -> Submission {
        let profile = m.resolved.get("profile").and_then(|p| p.as_str()).map(str::to_string);
        Submission {
            spec_path: m.spec_path.clone(),
            spec_source: m.spec_source.clone(),
            profile,
            backend: String::new(),
            cpus_per_task: 1,
            report_dir: String::new(),
        }
    }
}

pub fn replan(sub: &Submission, registry: &Registry) -> Result<(Spec, Plan), SlurmError> {
    let s = specfile::parse_with_profile(
        &sub.spec_source,
        Path::new(&sub.spec_path),
        registry,
        sub.profile.as_deref(),
    )
    .map_err(|e| SlurmError::Input(e.to_string()))?;
    let p = registry.plan(&s);
    Ok((s, p))
}

fn run(cmd: &mut Command) -> Result<String, SlurmError> {
    let name = format!("{cmd:?}");
    let out = cmd
        .output()
        .map_err(|e| SlurmError::Slurm(format!("cannot run {name}: {e} (is Slurm installed?)")))?;
    if !out.status.success() {
        return Err(SlurmError::Slurm(format!(
            "{name} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// `(job id, array index)` of `123_4`; `None` for a job id that is not an array task.
fn split_task(id: &str) -> Option<(&str, usize)> {
    let (j, i) = id.split_once('_')?;
    Some((j, i.parse().ok()?))
}

/// The queued and running tasks of `jobs`, by cell id (from `squeue`, every task of an
/// array on its own line).
pub fn active(jobs: &JobLog) -> Result<BTreeMap<String, TaskState>, SlurmError> {
    let ours: BTreeMap<&str, &JobRecord> = jobs.jobs.iter().map(|j| (j.job_id.as_str(), j)).collect();
    if ours.is_empty() {
        return Ok(BTreeMap::new());
    }
    let user = std::env::var("USER").ok().filter(|u| !u.is_empty()).unwrap_or_else(|| "root".into());
    let text = run(Command::new("squeue").args(["-h", "--array", "-u", &user, "-o", "%i|%T|%r"]))?;
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let f: Vec<&str> = line.trim().split('|').collect();
        if f.len() < 3 {
            continue;
        }
        let Some((job, idx)) = split_task(f[0]) else { continue };
        if let Some(rec) = ours.get(job)
            && let Some(cell) = rec.cells.get(idx)
        {
            out.insert(cell.clone(), TaskState { job: f[0].into(), state: f[1].into(), reason: f[2].into() });
        }
    }
    Ok(out)
}

/// The final state of the submitted tasks that are no longer queued: from `sacct`, or from
/// `scontrol show job` where accounting is off (the controller keeps finished jobs for
/// `MinJobAge`). Keyed by cell id; the latest submission of a cell wins.
pub fn finished_states(jobs: &JobLog) -> BTreeMap<String, TaskState> {
    let mut by_task: BTreeMap<(String, usize), (String, String)> = BTreeMap::new();
    let arrays: Vec<&JobRecord> = jobs.jobs.iter().filter(|j| j.kind == "array").collect();
    if arrays.is_empty() {
        return BTreeMap::new();
    }
    let ids: Vec<&str> = arrays.iter().map(|j| j.job_id.as_str()).collect();
    let sacct = Command::new("sacct")
        .args(["-n", "-P", "-X", "-o", "JobID,State,Reason", "-j", &ids.join(",")])
        .output()
        .ok()
        .filter(|o| o.status.success());
    if let Some(o) = sacct {
        for line in String::from_utf8_lossy(&o.stdout).lines() {
            let f: Vec<&str> = line.split('|').collect();
            if let (Some((j, i)), Some(state)) = (f.first().and_then(|x| split_task(x)), f.get(1)) {
                by_task.insert((j.into(), i), (state.to_string(), f.get(2).unwrap_or(&"").to_string()));
            }
        }
    }
    // Without accounting, sacct answers nothing (and may still exit 0): ask the controller.
    if by_task.is_empty() {
        for id in &ids {
            let Ok(o) = Command::new("scontrol").args(["-o", "show", "job", id]).output() else {
                continue;
            };
            for line in String::from_utf8_lossy(&o.stdout).lines() {
                let kv: BTreeMap<&str, &str> =
                    line.split_whitespace().filter_map(|w| w.split_once('=')).collect();
                let (Some(j), Some(i)) =
                    (kv.get("ArrayJobId"), kv.get("ArrayTaskId").and_then(|i| i.parse().ok()))
                else {
                    continue;
                };
                let state = kv.get("JobState").unwrap_or(&"UNKNOWN").to_string();
                let reason = kv.get("Reason").unwrap_or(&"").to_string();
                by_task.insert((j.to_string(), i), (state, reason));
            }
        }
    }
    let mut out = BTreeMap::new();
    for rec in arrays {
        for (i, cell) in rec.cells.iter().enumerate() {
            if let Some((state, reason)) = by_task.get(&(rec.job_id.clone(), i)) {
                out.insert(
                    cell.clone(),
                    TaskState {
                        job: format!("{}_{i}", rec.job_id),
                        state: state.clone(),
                        reason: reason.clone(),
                    },
                );
            }
        }
    }
    out
}

/// Submits with `sbatch --parsable ARGS`; the job id it prints.
fn sbatch(args: &[String]) -> Result<String, SlurmError> {
    let out = run(Command::new("sbatch").args(args))?;
    let id = out.trim().split(';').next().unwrap_or_default().to_string();
    if id.is_empty() {
        return Err(SlurmError::Slurm("sbatch printed no job id".into()));
    }
    Ok(id)
}

fn script(path: &Path, body: &str) -> Result<(), ArchiveError> {
    atomic_write(path, body.as_bytes())?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        fs::set_permissions(path, fs::Permissions::from_mode(0o755))
            .map_err(|source| ArchiveError::Io { path: path.to_path_buf(), source })?;
    }
    Ok(())
}

fn quote(p: &Path) -> String {
    format!("'{}'", p.display().to_string().replace('\'', "'\\''"))
}

/// What a submission did.
#[derive(Debug, Default)]
pub struct Submitted {
    pub total: usize,
    pub finished: usize,
    pub copied: usize,
    pub already_queued: usize,
    /// `(job id, level, cells)` of each array submitted now.
    pub arrays: Vec<(String, usize, usize)>,
    /// The finalize job, when one was submitted.
    pub finalize: Option<String>,
}

/// Submits the unfinished cells of `plan` that are not queued or running (see the module).
pub fn submit(
    spec: &Spec,
    plan: &Plan,
    out: &Path,
    profile: Option<&str>,
    reuse: &[PathBuf],
    opts: &SlurmOptions,
) -> Result<Submitted, SlurmError> {
    let archive = Archive::new(out);
    // The submitter holds the archive's lock while it decides and submits; workers do not
    // take it (they lock their own cell).
    let _lock = archive.lock()?;
    // As a local run does: the finished cells checked (a rejected one runs again), finished
    // cells of `reuse` copied in, checked again.
    // Whole copies only: a Slurm worker does not compute a light copy's artifacts again.
    let checked = engine::check_and_import(&archive, plan, reuse, false)?;
    let copied = checked.imported;
    let sdir = dir(&archive);
    fs::create_dir_all(sdir.join("logs"))
        .map_err(|source| ArchiveError::Io { path: sdir.clone(), source })?;
    let sub = Submission {
        spec_path: spec.path.display().to_string(),
        spec_source: spec.source.clone(),
        profile: profile.map(str::to_string),
        backend: opts.backend.clone(),
        cpus_per_task: opts.cpus_per_task.max(1),
        report_dir: opts.report_dir.display().to_string(),
    };
    write_json(&submission_path(&archive), &sub)?;
    let mut log = read_jobs(&archive)?;
    let queued = active(&log)?;
    let depth = engine::levels(plan);
    let mut todo: BTreeMap<usize, Vec<String>> = BTreeMap::new();
    let mut summary = Submitted { total: plan.cells.len(), copied, ..Default::default() };
    for c in &plan.cells {
        if checked.finished.contains_key(&c.id) {
            summary.finished += 1;
        } else if queued.contains_key(&c.id) {
            summary.already_queued += 1;
        } else {
            todo.entry(depth[c.id.as_str()]).or_default().push(c.id.clone());
        }
    }
    let exe =
        std::env::current_exe().map_err(|e| SlurmError::Slurm(format!("cannot find this binary: {e}")))?;
    let root = archive
        .root
        .canonicalize()
        .map_err(|source| ArchiveError::Io { path: archive.root.clone(), source })?;
    let n = log.jobs.len();
    let logs = sdir.canonicalize().unwrap_or(sdir.clone()).join("logs");
    let mut base = vec!["--parsable".to_string(), format!("--cpus-per-task={}", sub.cpus_per_task)];
    if let Some(p) = &opts.partition {
        base.push(format!("--partition={p}"));
    }
    if let Some(t) = &opts.time {
        base.push(format!("--time={t}"));
    }
    if let Some(m) = &opts.mem {
        base.push(format!("--mem={m}"));
    }
    base.extend(opts.sbatch_args.iter().cloned());
    // Jobs still queued or running from earlier submissions come first in every dependency.
    let mut after: Vec<String> = log
        .jobs
        .iter()
        .filter(|j| {
            j.kind == "array" && queued.values().any(|t| split_task(&t.job).map(|x| x.0) == Some(&j.job_id))
        })
        .map(|j| j.job_id.clone())
        .collect();
    for (level, cells) in &todo {
        let stem = format!("{:03}-level{level}", n + summary.arrays.len());
        let list = sdir.join(format!("{stem}.cells"));
        atomic_write(&list, format!("{}\n", cells.join("\n")).as_bytes())?;
        let sh = sdir.join(format!("{stem}.sh"));
        script(
            &sh,
            &format!(
                "#!/bin/bash\n# flowdistill: level {level} of {name}, one cell per array task.\nset -e\nid=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" {list})\nexec {exe} cell {root} \"$id\"\n",
                name = spec.name,
                list = quote(&list),
                exe = quote(&exe),
                root = quote(&root),
            ),
        )?;
        let mut args = base.clone();
        args.push(format!("--job-name=fd-{}-l{level}", spec.name));
        let throttle = opts.max_parallel.map(|m| format!("%{m}")).unwrap_or_default();
        args.push(format!("--array=0-{}{throttle}", cells.len() - 1));
        args.push(format!("--output={}/%A_%a.out", logs.display()));
        if !after.is_empty() {
            args.push(format!("--dependency=afterany:{}", after.join(":")));
        }
        args.push(sh.display().to_string());
        let id = sbatch(&args)?;
        log.jobs.push(JobRecord {
            job_id: id.clone(),
            kind: "array".into(),
            level: *level,
            cells: cells.clone(),
        });
        write_json(&jobs_path(&archive), &log)?;
        summary.arrays.push((id.clone(), *level, cells.len()));
        after.push(id);
    }
    // The tables, manifest and report: after every array, or at once when nothing is left.
    if after.is_empty() {
        return Ok(summary);
    }
    let sh = sdir.join("finalize.sh");
    script(
        &sh,
        &format!(
            "#!/bin/bash\n# flowdistill: tables, manifest and report of {name} once its cells ran.\nexec {exe} finalize {root}\n",
            name = spec.name,
            exe = quote(&exe),
            root = quote(&root),
        ),
    )?;
    let mut args = base;
    args.retain(|a| !a.starts_with("--cpus-per-task"));
    args.push(format!("--job-name=fd-{}-finalize", spec.name));
    args.push(format!("--output={}/finalize-%j.out", logs.display()));
    args.push(format!("--dependency=afterany:{}", after.join(":")));
    args.push(sh.display().to_string());
    let id = sbatch(&args)?;
    log.jobs.push(JobRecord {
        job_id: id.clone(),
        kind: "finalize".into(),
        level: usize::MAX,
        cells: Vec::new(),
    });
    write_json(&jobs_path(&archive), &log)?;
    summary.finalize = Some(id);
    Ok(summary)
}

/// A cell's lock while a worker runs it: `cells/.lock-<id>` with host, pid and Slurm job.
pub struct CellLock(PathBuf);

impl Drop for CellLock {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.0);
    }
}

use super::provenance::hostname as host;

/// Takes the cell's lock; a lock of a process that is gone (on this host), or of a Slurm
/// task that is no longer running, is taken over.
pub fn lock_cell(archive: &Archive, id: &str) -> Result<CellLock, SlurmError> {
    let cells = archive.root.join("cells");
    fs::create_dir_all(&cells).map_err(|source| ArchiveError::Io { path: cells.clone(), source })?;
    let path = cells.join(format!(".lock-{id}"));
    let me =
        format!("{} {} {}", host(), std::process::id(), std::env::var("SLURM_JOB_ID").unwrap_or_default());
    for _ in 0..2 {
        match fs::OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(mut f) => {
                use std::io::Write;
                let _ = writeln!(f, "{me}");
                return Ok(CellLock(path));
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                let held = fs::read_to_string(&path).unwrap_or_default();
                let f: Vec<&str> = held.split_whitespace().collect();
                let alive = match f.as_slice() {
                    [h, pid, ..] if *h == host() => Path::new("/proc").join(pid).exists(),
                    [_, _, job] => Command::new("squeue")
                        .args(["-h", "-j", job, "-o", "%T"])
                        .output()
                        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("RUNNING")),
                    _ => false,
                };
                if alive {
                    return Err(SlurmError::Input(format!(
                        "cell {id} is being run by {} ({})",
                        held.trim(),
                        path.display()
                    )));
                }
                let _ = fs::remove_file(&path);
            }
            Err(source) => return Err(ArchiveError::Io { path, source }.into()),
        }
    }
    Err(SlurmError::Input(format!("cannot take {}", path.display())))
}

/// One cell's state for `status`.
#[derive(Debug, Clone, Serialize)]
pub struct CellStatus {
    pub id: String,
    pub cell: String,
    /// `finished`, `failed`, `running`, `queued` or `missing`.
    pub state: String,
    pub reason: Option<String>,
    pub job: Option<String>,
}

/// The state of every cell of an archive's plan: from its folders, and from Slurm for the
/// cells a submission recorded.
pub fn status(archive: &Archive, registry: &Registry) -> Result<Vec<CellStatus>, SlurmError> {
    let (_, plan) = match read_submission(archive) {
        Ok(sub) => replan(&sub, registry)?,
        Err(_) => replan(&Submission::of_manifest(&archive.read_manifest()?), registry)?,
    };
    let jobs = read_jobs(archive)?;
    let live = if jobs.jobs.is_empty() { BTreeMap::new() } else { active(&jobs)? };
    let gone = finished_states(&jobs);
    let submitted: BTreeSet<&String> = jobs.jobs.iter().flat_map(|j| &j.cells).collect();
    Ok(plan
        .cells
        .iter()
        .map(|c| {
            let dir = archive.cell(&c.id);
            let name = engine::describe(c);
            let (state, reason, job) = if dir.is_done() {
                ("finished", None, None)
            } else if let Some(t) = live.get(&c.id) {
                let s = if t.state == "RUNNING" || t.state == "COMPLETING" { "running" } else { "queued" };
                (s, (t.reason != "None").then(|| t.reason.clone()), Some(t.job.clone()))
            } else if let Some(f) = dir.read_failure() {
                let job = gone.get(&c.id).map(|t| t.job.clone());
                ("failed", Some(format!("{}: {}", f.status, f.reason)), job)
            } else if let Some(t) = gone.get(&c.id) {
                let why = if t.reason.is_empty() || t.reason == "None" {
                    format!("Slurm: {}", t.state)
                } else {
                    format!("Slurm: {} ({})", t.state, t.reason)
                };
                let state = if t.state.starts_with("COMPLETED") { "missing" } else { "failed" };
                (state, Some(why), Some(t.job.clone()))
            } else if submitted.contains(&c.id) {
                ("missing", Some("submitted; Slurm no longer knows the task".into()), None)
            } else {
                ("missing", Some("not submitted".into()), None)
            };
            CellStatus { id: c.id.clone(), cell: name, state: state.into(), reason, job }
        })
        .collect())
}
