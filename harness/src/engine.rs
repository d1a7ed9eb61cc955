//! How to run: executes a plan's cells under a thread budget, skips finished cells, isolates
//! failures, and writes the archive. It sees resolved cells only; what a cell learns is the
//! suite runner's ([`crate::toy::run_cell`]).
//!
//! Each cell is its own fault domain: a NaN loss, a divergence or a panic fails that cell
//! (recorded with its reason in its folder and in `cells.parquet`), its dependants fail
//! with "expert failed", and every other cell goes on.

use std::io::IsTerminal;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use crate::archive::{Archive, ArchiveError};
use crate::plan::{Cell, Plan};
use crate::spec::Spec;

/// How to run a plan.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub out: PathBuf,
    /// Cells trained at once; each runs its network on one thread of the same pool, so
    /// the process never uses more than `jobs` threads for compute.
    pub jobs: usize,
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    pub total: usize,
    pub cached: usize,
    pub trained: usize,
    /// Cells evaluated with weights an earlier cell had trained (same training id).
    pub reused: usize,
    /// `(cell label, cell id, reason)`.
    pub failed: Vec<(String, String, String)>,
    pub seconds: f64,
}

/// Runs `f`, turning a panic into an error that carries the panic's message.
pub fn isolate<T>(f: impl FnOnce() -> Result<T, String>) -> Result<T, String> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic payload".into());
            Err(format!("panicked: {msg}"))
        }
    }
}

/// A short human name for a cell: `velocity[0.5] a,b seed 1`.
pub fn describe(cell: &Cell) -> String {
    let mut s = format!("{} {} seed {}", cell.method.label(), cell.task_names(), cell.seed);
    if !cell.variant_label.is_empty() {
        s.push_str(&format!(" ({})", cell.variant_label));
    }
    s
}

struct Progress {
    bar: Option<ProgressBar>,
    done: Mutex<usize>,
    total: usize,
}

impl Progress {
    fn new(total: usize) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = ProgressBar::new(total as u64);
            b.set_style(
                ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30}] {pos}/{len} cells, ETA {eta} {msg}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            b
        });
        Self { bar, done: Mutex::new(0), total }
    }
    fn finished(&self, cell: &Cell, outcome: &str, seconds: f64) {
        let mut done = self.done.lock().expect("progress lock");
        *done += 1;
        let line = format!("[{:>3}/{}] {outcome:<6} {} ({seconds:.1} s)", *done, self.total, describe(cell));
        match &self.bar {
            Some(b) => {
                b.inc(1);
                b.set_message(describe(cell));
                if outcome != "ok" && outcome != "reused" {
                    b.println(line);
                }
            }
            None => eprintln!("{line}"),
        }
    }
    fn end(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

/// Runs every unfinished cell of `plan` into `opts.out`, then writes the tables and the
/// manifest. Errors are the archive's (disk); cell failures are in the summary.
pub fn run(spec: &Spec, plan: &Plan, opts: &RunOptions) -> Result<RunSummary, ArchiveError> {
    let started = Instant::now();
    let archive = Archive::new(&opts.out);
    let _lock = archive.lock()?;
    let todo: Vec<&Cell> = plan.cells.iter().filter(|c| !archive.cell(&c.id).is_done()).collect();
    let mut summary =
        RunSummary { total: plan.cells.len(), cached: plan.cells.len() - todo.len(), ..Default::default() };
    if summary.cached > 0 {
        eprintln!(
            "{} of {} cells already finished in {}; skipping them",
            summary.cached,
            summary.total,
            opts.out.display()
        );
    }
    let progress = Progress::new(todo.len());
    let failures: Mutex<Vec<(String, String, String)>> = Mutex::new(Vec::new());
    let disk_error: Mutex<Option<ArchiveError>> = Mutex::new(None);
    let reused = Mutex::new(0usize);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs.max(1))
        .thread_name(|i| format!("cell-{i}"))
        .build()
        .expect("a thread pool");
    // Waves in dependency order: cells without deps (experts, naive), then the rest.
    let (first, second): (Vec<&Cell>, Vec<&Cell>) = todo.iter().partition(|c| c.deps.is_empty());
    for wave in [first, second] {
        pool.install(|| {
            wave.par_iter().with_max_len(1).for_each(|cell| {
                let t0 = Instant::now();
                let dir = archive.cell(&cell.id);
                let outcome = run_one(&archive, cell);
                let label = match outcome {
                    Ok(false) => "ok",
                    Ok(true) => {
                        *reused.lock().expect("lock") += 1;
                        "reused"
                    }
                    Err(Outcome::Failed(reason)) => {
                        let _ = dir.fail(&reason);
                        failures.lock().expect("lock").push((describe(cell), cell.id.clone(), reason));
                        "FAILED"
                    }
                    Err(Outcome::Disk(e)) => {
                        disk_error.lock().expect("lock").get_or_insert(e);
                        "ERROR"
                    }
                };
                progress.finished(cell, label, t0.elapsed().as_secs_f64());
            })
        });
        if let Some(e) = disk_error.lock().expect("lock").take() {
            progress.end();
            return Err(e);
        }
    }
    progress.end();
    summary.failed = failures.into_inner().expect("lock");
    summary.reused = reused.into_inner().expect("lock");
    summary.trained = todo.len() - summary.failed.len() - summary.reused;
    archive.write_tables(spec, plan)?;
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

enum Outcome {
    Failed(String),
    Disk(ArchiveError),
}

/// Runs one cell; `Ok(true)` when it reused weights trained for its training id.
fn run_one(archive: &Archive, cell: &Cell) -> Result<bool, Outcome> {
    let dir = archive.cell(&cell.id);
    let stored = archive.read_model(&cell.train_id).map_err(Outcome::Disk)?;
    let mut experts = Vec::with_capacity(cell.deps.len());
    if stored.is_none() {
        for dep in &cell.deps {
            let d = archive.cell(dep);
            if !d.is_done() {
                return Err(Outcome::Failed(format!("its expert {dep} failed")));
            }
            experts.push(d.read_checkpoint().map_err(Outcome::Disk)?);
        }
    }
    dir.begin(cell).map_err(Outcome::Disk)?;
    let (result, trained) =
        isolate(|| crate::toy::run_cell(cell, &experts, stored.as_ref())).map_err(Outcome::Failed)?;
    if stored.is_none() {
        archive.write_model(&cell.train_id, &trained).map_err(Outcome::Disk)?;
    }
    dir.finish(&result, &trained.checkpoint).map_err(Outcome::Disk)?;
    Ok(stored.is_some())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isolate_turns_panics_into_errors() {
        let r: Result<(), String> = isolate(|| panic!("boom {}", 7));
        assert_eq!(r.unwrap_err(), "panicked: boom 7");
        let r: Result<(), String> = isolate(|| panic!("static"));
        assert_eq!(r.unwrap_err(), "panicked: static");
        assert_eq!(isolate(|| Ok::<_, String>(3)).unwrap(), 3);
        assert_eq!(isolate(|| Err::<(), _>("nan".to_string())).unwrap_err(), "nan");
    }

    fn tiny() -> (Spec, Plan) {
        let text = "name: resume\nprofile: smoke\nmethods: [velocity]\nlambda: [1]\nseeds: [0]\n\
                    settings: {steps: 30, n_data: 64, n_eval: 100, sample_steps: 4, batch_size: 32}\n";
        let spec = crate::spec::parse(text, std::path::Path::new("r.yaml")).unwrap();
        let plan = crate::plan::plan(&spec);
        (spec, plan)
    }

    #[test]
    fn resume_after_a_simulated_crash_trains_only_the_lost_cell() {
        let dir = tempfile::tempdir().unwrap();
        let (spec, plan) = tiny();
        let opts = RunOptions { out: dir.path().join("a"), jobs: 2 };
        let first = run(&spec, &plan, &opts).unwrap();
        assert_eq!((first.trained, first.cached, first.failed.len()), (3, 0, 0));
        let archive = Archive::new(&opts.out);
        // A crash while the student was being written: its result never landed, a
        // temporary file and a stale lock were left behind.
        let student = plan.cells.iter().find(|c| !c.deps.is_empty()).unwrap();
        let dir_s = archive.cell(&student.id);
        std::fs::remove_file(dir_s.result_path()).unwrap();
        std::fs::remove_file(opts.out.join("models").join(format!("{}.json", student.train_id))).unwrap();
        std::fs::write(dir_s.0.join(".tmp-half-written"), b"partial").unwrap();
        std::fs::write(opts.out.join(".lock"), b"999999999\n").unwrap();
        let before = std::fs::read(archive.cell(&plan.cells[0].id).checkpoint_path()).unwrap();
        let second = run(&spec, &plan, &opts).unwrap();
        assert_eq!((second.trained, second.reused, second.cached), (1, 0, 2));
        assert!(dir_s.is_done());
        assert!(!dir_s.0.join(".tmp-half-written").exists());
        // The experts were not trained again.
        assert_eq!(before, std::fs::read(archive.cell(&plan.cells[0].id).checkpoint_path()).unwrap());
        assert!(archive.verify().unwrap().is_empty());
        // A crash after its weights were stored: the cell is only evaluated again.
        std::fs::remove_file(dir_s.result_path()).unwrap();
        let third = run(&spec, &plan, &opts).unwrap();
        assert_eq!((third.trained, third.reused, third.cached), (0, 1, 2));
        assert!(dir_s.is_done());
    }

    #[test]
    fn a_live_lock_refuses_a_second_writer() {
        let dir = tempfile::tempdir().unwrap();
        let archive = Archive::new(dir.path());
        let _held = archive.lock().unwrap();
        assert!(archive.lock().is_err());
    }
}
