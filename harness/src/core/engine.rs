//! How to run: executes a plan's cells under a thread budget, in dependency order, skips
//! finished cells, isolates failures, and writes the archive. It sees resolved cells only;
//! what a cell does is its suite's ([`Suite::run_cell`]).
//!
//! Each cell is its own fault domain: a NaN loss, a divergence or a panic fails that cell
//! (recorded with its reason in its folder and in `cells.parquet`), the cells that depend on
//! it, at any depth, are skipped with the reason, and every other cell goes on.

use std::collections::{BTreeMap, BTreeSet};
use std::io::IsTerminal;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use super::archive::{Archive, ArchiveError};
use super::plan::{Cell, Plan};
use super::spec::Spec;
use super::suite::{CellContext, CellError, Registry, Resolved, Suite, TrainCheckpoints};
use crate::learn::Compute;

/// How to run a plan.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub out: PathBuf,
    /// Cells run at once; each runs its network (or its episodes) on the same pool, so the
    /// process never uses more than `jobs` threads for compute.
    pub jobs: usize,
    pub compute: Compute,
    /// Archives whose finished cells of the same id are copied in instead of being run
    /// ([`default_sources`]: the out folder's siblings).
    pub reuse: Vec<PathBuf>,
}

/// The archives a run into `out` borrows finished cells from by default: every folder
/// beside it that holds cells (`results/*` for `results/<name>`), in name order.
pub fn default_sources(out: &Path) -> Vec<PathBuf> {
    // `results/a` has siblings `results/*`; a bare `a` has `./*`, named without the `./`.
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty());
    let me = out.canonicalize().ok();
    let mut v: Vec<PathBuf> = std::fs::read_dir(parent.unwrap_or(Path::new(".")))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| parent.map_or_else(|| PathBuf::from(e.file_name()), |p| p.join(e.file_name())))
        .filter(|p| p.join("cells").is_dir() && p.canonicalize().ok() != me)
        .collect();
    v.sort();
    v
}

/// Where a run would copy a cell from ([`borrowable`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Borrowed {
    pub from: PathBuf,
    /// A light copy: the source pruned some of the cell's files, so its record comes over
    /// without them ([`source_of`]).
    pub light: bool,
    /// Of a light copy: the source pruned artifacts of the cell's own folder (a demo cell's
    /// demos, a model's weights), which a dependent that runs makes the run compute again.
    pub lacks_artifacts: bool,
}

/// For each cell of `plan` not finished in `out`: the first of `sources` a run would copy
/// it from (`id -> source`, [`source_of`]: its files checked against their records), what
/// `plan` shows. `light`: whether a light copy counts (a local run's; a Slurm submission
/// copies whole cells only).
pub fn borrowable(plan: &Plan, out: &Path, sources: &[PathBuf], light: bool) -> BTreeMap<String, Borrowed> {
    let here = Archive::new(out);
    let sources = open_sources(sources);
    plan.cells
        .iter()
        .filter(|c| !here.cell(&c.id).is_done())
        .filter_map(|c| {
            let copy = source_of(&c.id, &sources, light)?;
            Some((
                c.id.clone(),
                Borrowed {
                    from: copy.from.root.clone(),
                    light: !copy.pruned.is_empty(),
                    lacks_artifacts: lacks_own_files(&c.id, &copy.pruned),
                },
            ))
        })
        .collect()
}

/// The first of the archives `sources` that holds cell `id` finished and whole, its files
/// checked against its records ([`Archive::importable`]): what a run would copy the cell
/// from.
pub fn whole_copy(id: &str, sources: &[PathBuf]) -> Option<Archive> {
    source_of(id, &open_sources(sources), false).map(|c| Archive::new(&c.from.root))
}

/// The archives finished cells may be copied from, each with its manifest when it reads.
fn open_sources(sources: &[PathBuf]) -> Vec<(Archive, Option<super::archive::Manifest>)> {
    sources
        .iter()
        .map(|p| {
            let a = Archive::new(p);
            let m = a.read_manifest().ok();
            (a, m)
        })
        .collect()
}

/// Whether `pruned` (a light copy's record) holds files of cell `id`'s own folder: what a
/// dependent reads, so what a run rebuilds where one runs.
fn lacks_own_files(id: &str, pruned: &BTreeMap<String, super::archive::PrunedFile>) -> bool {
    let own = format!("cells/{id}/");
    pruned.keys().any(|p| p.starts_with(&own))
}

/// A finished cell to copy, and the record of the files its source pruned (empty for a
/// whole copy): what the copy's archive records as pruned.
struct Copy<'a> {
    from: &'a Archive,
    pruned: BTreeMap<String, super::archive::PrunedFile>,
}

/// The first of `sources` that holds cell `id` finished and whole: its files all there (a
/// kept teacher's shared weights are its own), which is what a run copies
/// ([`import_finished`]) and `plan` shows as `copy`. Else, with `light`, the first that holds
/// it finished in a light archive: its record checks, each absent file as the source's
/// manifest recorded it pruned, and those records come with it. A light copy is the
/// record of a finished cell: its metrics and tables count, and an artifact it lacks is
/// computed again only where a cell that runs reads it ([`rebuilds`]), as in the archive it
/// came from.
fn source_of<'a>(
    id: &str,
    sources: &'a [(Archive, Option<super::archive::Manifest>)],
    light: bool,
) -> Option<Copy<'a>> {
    let none = BTreeMap::new();
    let listed = |m: &Option<super::archive::Manifest>| m.as_ref().and_then(|m| m.cells.get(id)).cloned();
    let pruned_of = |m: &'a Option<super::archive::Manifest>| m.as_ref().map_or(&none, |m| &m.pruned);
    let whole = sources
        .iter()
        .find(|(a, m)| a.cell(id).is_done() && a.importable(id, listed(m).as_deref(), pruned_of(m)));
    if let Some((a, _)) = whole {
        return Some(Copy { from: a, pruned: BTreeMap::new() });
    }
    if !light {
        return None;
    }
    sources.iter().find_map(|(a, m)| {
        // A light archive only: a cell whose files are missing with no record is not one.
        let pruned = pruned_of(m);
        if pruned.is_empty() || !a.cell(id).is_done() {
            return None;
        }
        let (r, _) = a.check_cell(id, listed(m).as_deref(), pruned, false).ok()?;
        let files = r.files.keys().map(|n| format!("cells/{id}/{n}")).chain(r.models.keys().cloned());
        let record = files
            .filter(|rel| !a.root.join(rel).exists())
            .filter_map(|rel| Some((rel.clone(), pruned.get(&rel)?.clone())))
            .collect();
        Some(Copy { from: a, pruned: record })
    })
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    pub total: usize,
    pub cached: usize,
    /// Of the cached, those copied from other archives ([`RunOptions::reuse`]).
    pub imported: usize,
    /// Cells run to the end (trained and evaluated, or data collected).
    pub ran: usize,
    /// Cells evaluated with weights an earlier cell had trained (same training id).
    pub reused: usize,
    /// `(cell label, cell id, reason)`.
    pub failed: Vec<(String, String, String)>,
    /// Cells not run because a dependency failed: `(cell label, cell id, reason)`.
    pub skipped: Vec<(String, String, String)>,
    /// Finished cells of a light archive whose artifacts were computed again:
    /// `(cell label, cell id, rebuilt identical | rebuilt different ...)`.
    pub rebuilt: Vec<(String, String, String)>,
    pub seconds: f64,
}

/// Cells inside [`isolate`] now, process-wide, and on this thread.
static CELLS_IN_FLIGHT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
thread_local! {
    static IN_CELL: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// A panic hook that stays quiet about a panic inside a cell (on the thread that runs it, or
/// on a worker of a rayon pool while cells run): [`isolate`] records its message in the
/// cell's `failed.json` and the run prints one line for it, so no backtrace reaches the
/// terminal. Every other panic goes to the hook that was there.
fn quiet_cell_panics() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let in_cell = IN_CELL.with(|c| c.get() > 0)
                || (rayon::current_thread_index().is_some()
                    && CELLS_IN_FLIGHT.load(std::sync::atomic::Ordering::SeqCst) > 0);
            if !in_cell {
                previous(info);
            }
        }));
    });
}

/// Runs `f`, turning a panic into an error that carries the panic's message (and printing
/// no backtrace for it: [`quiet_cell_panics`]).
pub fn isolate<T>(f: impl FnOnce() -> Result<T, CellError>) -> Result<T, String> {
    use std::sync::atomic::Ordering::SeqCst;
    quiet_cell_panics();
    CELLS_IN_FLIGHT.fetch_add(1, SeqCst);
    IN_CELL.with(|c| c.set(c.get() + 1));
    let r = catch_unwind(AssertUnwindSafe(f));
    IN_CELL.with(|c| c.set(c.get() - 1));
    CELLS_IN_FLIGHT.fetch_sub(1, SeqCst);
    match r {
        Ok(r) => r.map_err(|e| e.to_string()),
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

/// A short human name for a cell: `velocity[0.5] a,b seed 1`, `demos[close_door]`.
pub fn describe(cell: &Cell) -> String {
    let mut s = match cell.seed {
        Some(seed) => format!("{} {} seed {seed}", cell.job.label(), cell.task_names()),
        None => cell.job.label(),
    };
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
        let line = format!("[{:>3}/{}] {outcome:<7} {} ({seconds:.1} s)", *done, self.total, describe(cell));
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

/// Each cell's depth in the DAG: 0 without dependencies, else one more than its deepest
/// dependency. Cells of one depth never depend on each other.
pub fn levels(plan: &Plan) -> BTreeMap<&str, usize> {
    let mut depth: BTreeMap<&str, usize> = BTreeMap::new();
    // Plans are in topological order: every dependency comes before its dependents.
    for c in &plan.cells {
        let d =
            c.dependencies.iter().filter_map(|d| depth.get(d.id.as_str())).map(|d| d + 1).max().unwrap_or(0);
        depth.insert(&c.id, d);
    }
    depth
}

/// The cells of a run still to start, in the order they are taken: a cell is ready when
/// every dependency of it in the run has been attempted; of the ready cells the one with the
/// longest chain of dependents in the run goes first (so the demos and experts that whole
/// students wait on are not held up behind a naive student), then the one with more
/// dependencies (a distilling student, with its experts, costs more than a naive one, so it
/// starts before a naive one fills the last core), then plan order.
pub(crate) struct ReadyQueue {
    state: Mutex<QueueState>,
    changed: std::sync::Condvar,
    /// Per cell (an index into the run's cells): the cells that depend on it.
    dependents: Vec<Vec<usize>>,
    /// Per cell: its sort key, smallest first.
    key: Vec<Key>,
}

/// Longest chain of dependents, most dependencies, then plan order (smallest first).
type Key = (std::cmp::Reverse<usize>, std::cmp::Reverse<usize>, usize);

struct QueueState {
    /// Per cell: dependencies in the run not yet attempted.
    waiting: Vec<usize>,
    ready: std::collections::BTreeSet<(Key, usize)>,
    in_flight: usize,
    /// Cells not taken yet (ready or waiting).
    untaken: usize,
    stopped: bool,
}

impl ReadyQueue {
    /// `todo`: the run's cells in plan order (a topological order).
    pub(crate) fn new(todo: &[&Cell]) -> Self {
        use std::cmp::Reverse;
        let index: BTreeMap<&str, usize> = todo.iter().enumerate().map(|(i, c)| (c.id.as_str(), i)).collect();
        let mut dependents = vec![Vec::new(); todo.len()];
        let mut waiting = vec![0; todo.len()];
        for (i, c) in todo.iter().enumerate() {
            for d in &c.dependencies {
                if let Some(&j) = index.get(d.id.as_str()) {
                    dependents[j].push(i);
                    waiting[i] += 1;
                }
            }
        }
        // Dependents come later in plan order: heights from the back.
        let mut height = vec![0usize; todo.len()];
        for i in (0..todo.len()).rev() {
            height[i] = dependents[i].iter().map(|&j| height[j] + 1).max().unwrap_or(0);
        }
        let key: Vec<Key> =
            (0..todo.len()).map(|i| (Reverse(height[i]), Reverse(todo[i].dependencies.len()), i)).collect();
        let ready = (0..todo.len()).filter(|&i| waiting[i] == 0).map(|i| (key[i], i)).collect();
        ReadyQueue {
            state: Mutex::new(QueueState {
                waiting,
                ready,
                in_flight: 0,
                untaken: todo.len(),
                stopped: false,
            }),
            changed: std::sync::Condvar::new(),
            dependents,
            key,
        }
    }

    /// The next cell to run; `None` when no cell is left to start (or the run is stopped).
    /// While cells wait on others in flight, a caller that is a worker of a rayon pool runs
    /// that pool's pending jobs (the parallel work of the cells in flight) instead of
    /// blocking its thread.
    pub(crate) fn take(&self) -> Option<usize> {
        loop {
            let mut st = self.state.lock().expect("lock");
            if st.stopped {
                return None;
            }
            if let Some(first) = st.ready.pop_first() {
                st.in_flight += 1;
                st.untaken -= 1;
                return Some(first.1);
            }
            if st.untaken == 0 || st.in_flight == 0 {
                return None;
            }
            drop(st);
            if rayon::yield_now() != Some(rayon::Yield::Executed) {
                let st = self.state.lock().expect("lock");
                // Woken by `done`, or after a while to look for pool work again.
                let _ = self.changed.wait_timeout(st, std::time::Duration::from_millis(20)).expect("lock");
            }
        }
    }

    /// Cell `i` has been attempted; `stop`: start nothing more.
    pub(crate) fn done(&self, i: usize, stop: bool) {
        // Not `expect`: this runs in a drop, maybe while unwinding.
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        st.in_flight -= 1;
        st.stopped |= stop;
        for &j in &self.dependents[i] {
            st.waiting[j] -= 1;
            if st.waiting[j] == 0 {
                let k = self.key[j];
                st.ready.insert((k, j));
            }
        }
        self.changed.notify_all();
    }
}

/// A cell taken from a [`ReadyQueue`]: reported attempted when dropped.
struct Taken<'a> {
    queue: &'a ReadyQueue,
    cell: usize,
    stop: bool,
}

impl Drop for Taken<'_> {
    fn drop(&mut self) {
        self.queue.done(self.cell, self.stop);
    }
}

/// What became of one cell.
pub enum Outcome {
    Ran,
    /// Evaluated with weights an earlier cell had trained.
    Reused,
    /// Finished before one of its dependencies ran again, which gave what it had consumed.
    Cached,
    /// A finished cell's pruned artifacts computed again: how they compare with the record.
    Rebuilt(String),
    Failed(String),
    /// Not run: a dependency is not finished.
    Skipped(String),
    Disk(ArchiveError),
}

/// What [`import_finished`] copied.
#[derive(Debug, Default)]
pub struct Imported {
    /// Cells copied, per source.
    pub per_source: BTreeMap<String, usize>,
    pub ids: BTreeSet<String>,
    /// Of the light copies, the files their sources pruned, as recorded there: the record
    /// this archive's manifest takes on ([`Archive::record_pruned`]).
    pub pruned: BTreeMap<String, super::archive::PrunedFile>,
}

/// Copies into `archive` every cell of `plan` that is not finished there but is finished,
/// with every file matching its record (and its record the source's manifest, where that
/// lists it), in one of `sources`; with `light`, a cell a light archive holds without some
/// of its files too, with their pruning record ([`source_of`]).
pub fn import_finished(
    archive: &Archive,
    plan: &Plan,
    sources: &[PathBuf],
    light: bool,
) -> Result<Imported, ArchiveError> {
    let sources = open_sources(sources);
    let mut out = Imported::default();
    for cell in &plan.cells {
        if archive.cell(&cell.id).is_done() {
            continue;
        }
        if let Some(copy) = source_of(&cell.id, &sources, light) {
            archive.import_cell(copy.from, &cell.id, &cell.train_id)?;
            *out.per_source.entry(copy.from.root.display().to_string()).or_default() += 1;
            out.ids.insert(cell.id.clone());
            out.pruned.extend(copy.pruned);
        }
    }
    Ok(out)
}

/// The finished cells of `plan` in `archive`, each checked before anything is built on it.
#[derive(Debug, Default)]
pub struct Checked {
    /// Cells finished, with the digests a dependent may have consumed of them: their
    /// [`CellResult::artifact_digest`](super::archive::CellResult::artifact_digest), and their
    /// rebuilt artifacts' where a light archive rebuilt them.
    pub finished: BTreeMap<String, Vec<String>>,
    /// Cells whose own record checks but one of whose dependencies is to be run again: they
    /// are finished once it has, if it then gives what they consumed.
    pub pending: BTreeSet<String>,
    /// Cells whose record did not check, with the reason: their `result.json` was removed,
    /// and they run again.
    pub rejected: Vec<(String, String)>,
}

/// Checks every cell of `plan` that has a `result.json` in `archive` (in plan order, so a
/// dependency is judged before its dependents): its record against the manifest's digest of
/// it, its files against its record, its metrics finite, and what it consumed against what
/// its dependencies hold now. A cell that fails loses its `result.json` (so it runs again,
/// and nothing waits on it as finished); one whose dependency failed waits for that to run
/// ([`Checked::pending`]).
pub fn check_finished(archive: &Archive, plan: &Plan) -> Result<Checked, ArchiveError> {
    check_cells(archive, plan, &BTreeSet::new(), &BTreeMap::new())
}

/// [`check_finished`]; the cells of `copied` were copied in from other archives since this
/// one's manifest was written, so they are checked against their own records (and were
/// against their source's manifest), not against the digest this manifest has for the cell;
/// `imported_pruned`: the files light copies came without, as their sources recorded them
/// (in no manifest of this archive yet when it has none).
fn check_cells(
    archive: &Archive,
    plan: &Plan,
    copied: &BTreeSet<String>,
    imported_pruned: &BTreeMap<String, super::archive::PrunedFile>,
) -> Result<Checked, ArchiveError> {
    let manifest = archive.read_manifest().ok();
    let mut pruned = manifest.as_ref().map(|m| m.pruned.clone()).unwrap_or_default();
    pruned.extend(imported_pruned.iter().map(|(k, v)| (k.clone(), v.clone())));
    let pruned = &pruned;
    let mut out = Checked::default();
    for cell in &plan.cells {
        let dir = archive.cell(&cell.id);
        if !dir.is_done() {
            continue;
        }
        let listed = manifest.as_ref().and_then(|m| m.cells.get(&cell.id)).map(String::as_str);
        let listed = listed.filter(|_| !copied.contains(&cell.id));
        let why = match archive.check_cell(&cell.id, listed, pruned, false) {
            Err(why) => why,
            Ok((r, _)) => match stale_input(cell, &r.inputs, &out.finished) {
                None if cell.dependencies.iter().all(|d| out.finished.contains_key(&d.id)) => {
                    let mut digests = vec![r.artifact_digest()];
                    if let Some(rebuilt) = archive.read_rebuilt(&cell.id, pruned, false) {
                        digests.push(archive.rebuilt_digest(&r, &rebuilt));
                    }
                    out.finished.insert(cell.id.clone(), digests);
                    continue;
                }
                None => {
                    out.pending.insert(cell.id.clone());
                    continue;
                }
                Some(why) => why,
            },
        };
        let path = dir.result_path();
        std::fs::remove_file(&path).map_err(|source| ArchiveError::Io { path: path.clone(), source })?;
        out.rejected.push((cell.id.clone(), why));
    }
    Ok(out)
}

/// The first dependency of `cell` that is finished (`finished`: id -> the digests it may
/// have been consumed at) with other files than the cell consumed (`inputs`), described.
fn stale_input(
    cell: &Cell,
    inputs: &BTreeMap<String, String>,
    finished: &BTreeMap<String, Vec<String>>,
) -> Option<String> {
    cell.dependencies.iter().find_map(|d| {
        let (had, now) = (inputs.get(&d.id)?, finished.get(&d.id)?);
        (!now.contains(had)).then(|| {
            format!("it was computed from dependency {} as it was before; that has other files now", d.id)
        })
    })
}

/// The finished cells of `plan` whose artifacts must be computed again before `to_run` can
/// run: a dependency of a cell that runs (or is rebuilt) whose files a light archive pruned
/// and that has no rebuilt copy yet. Cheap (the manifest's record of pruned files, no
/// checksums): what `plan` shows as `rebuild`.
pub fn rebuilds(archive: &Archive, plan: &Plan, to_run: &BTreeSet<String>) -> BTreeSet<String> {
    rebuilds_lacking(archive, plan, to_run, &BTreeSet::new())
}

/// [`rebuilds`], where the cells of `lacking` (light copies a run would make, whose sources
/// pruned their artifacts: [`Borrowed::lacks_artifacts`]) lack theirs too: what `plan`
/// shows before the copy.
pub fn rebuilds_lacking(
    archive: &Archive,
    plan: &Plan,
    to_run: &BTreeSet<String>,
    lacking: &BTreeSet<String>,
) -> BTreeSet<String> {
    let m = archive.read_manifest().ok();
    let none = BTreeMap::new();
    let pruned = m.as_ref().map_or(&none, |m| &m.pruned);
    if pruned.is_empty() && lacking.is_empty() {
        return BTreeSet::new();
    }
    // What a dependent reads is the dependency's folder (a model's `model.safetensors`, a
    // demo cell's files); the `models/` copy of its weights only serves reuse by training id.
    let lacks = |id: &str| {
        if lacking.contains(id) {
            return true;
        }
        let Ok(r) = archive.cell(id).read_result() else { return false };
        let lacks = r
            .files
            .keys()
            .map(|n| format!("cells/{id}/{n}"))
            .any(|p| pruned.contains_key(&p) && !archive.root.join(&p).exists());
        lacks && archive.read_rebuilt(id, pruned, true).is_none()
    };
    let mut need = BTreeSet::new();
    // Dependents come after their dependencies: from the back, each cell that will run
    // adds the dependencies it lacks before they are reached.
    for cell in plan.cells.iter().rev() {
        if !(to_run.contains(&cell.id) || need.contains(&cell.id)) {
            continue;
        }
        for d in &cell.dependencies {
            if !to_run.contains(&d.id) && !need.contains(&d.id) && lacks(&d.id) {
                need.insert(d.id.clone());
            }
        }
    }
    need
}

/// Runs the one cell `cell` of `plan` into `archive` (the Slurm worker's path: its
/// dependencies were attempted by earlier jobs), recording a failure or a skip in its
/// folder as a local run does.
pub fn run_single(
    archive: &Archive,
    plan: &Plan,
    registry: &Registry,
    cell: &Cell,
    compute: &Compute,
) -> Outcome {
    let suite = registry.get(plan.suite).expect("a plan's suite is registered");
    let pruned = archive.read_manifest().map(|m| m.pruned).unwrap_or_default();
    let outcome = run_one(archive, plan, suite, cell, compute, &pruned);
    let status = match &outcome {
        Outcome::Failed(r) => Some(("failed", r)),
        Outcome::Skipped(r) => Some(("skipped", r)),
        _ => None,
    };
    if let Some((status, reason)) = status
        && let Err(e) = archive.cell(&cell.id).fail(status, reason)
    {
        return Outcome::Disk(e);
    }
    outcome
}

/// What [`check_and_import`] found.
pub struct Prepared {
    /// Cells finished and checked, with the digests they may have been consumed at.
    pub finished: BTreeMap<String, Vec<String>>,
    pub imported: usize,
    /// The files light copies came without ([`Imported::pruned`]): in the manifest already
    /// where the archive had one, else for the first tables to record.
    pub pruned: BTreeMap<String, super::archive::PrunedFile>,
}

/// Checks the finished cells of `plan` ([`check_finished`], saying on stderr which were
/// rejected and why), copies finished cells of `sources` that are not here (with `light`,
/// light copies too: [`source_of`]), and checks again: what a run and a Slurm submission
/// start from.
pub fn check_and_import(
    archive: &Archive,
    plan: &Plan,
    sources: &[PathBuf],
    light: bool,
) -> Result<Prepared, ArchiveError> {
    let first = check_finished(archive, plan)?;
    // Finished cells of other archives with the same id (same inputs, same code version):
    // copied in, after their checksums are checked, instead of being run again.
    let imported = import_finished(archive, plan, sources, light)?;
    for (src, n) in &imported.per_source {
        eprintln!("{n} finished cells copied from {src} (same ids: same inputs and code)");
    }
    let lacking = imported.ids.iter().filter(|id| lacks_own_files(id, &imported.pruned)).count();
    if lacking > 0 {
        eprintln!(
            "{lacking} of them light (their source pruned their artifacts): recorded as pruned \
             here, computed again only where a cell that runs reads them"
        );
    }
    archive.record_pruned(&imported.pruned)?;
    let copied = imported.ids;
    // With nothing copied the first check stands: a cell it rejected is gone already, and
    // its dependents, after it in plan order, were judged without it.
    let again =
        if copied.is_empty() { None } else { Some(check_cells(archive, plan, &copied, &imported.pruned)?) };
    let rejected = first.rejected.iter().chain(again.iter().flat_map(|c| &c.rejected));
    for (id, why) in rejected {
        let what = plan.cell(id).map(describe).unwrap_or_default();
        eprintln!("not finished: {what} [{id}]: {why}; it runs again");
    }
    let finished = again.map_or(first.finished, |c| c.finished);
    Ok(Prepared { finished, imported: imported.per_source.values().sum(), pruned: imported.pruned })
}

/// Before a run (under the archive's lock): [`check_and_import`], then the tables and
/// manifest of what is finished, so that an archive interrupted from here on is still an
/// archive (`status`, `verify`, `report`).
pub fn prepare(
    archive: &Archive,
    spec: &Spec,
    plan: &Plan,
    suite: &dyn Suite,
    sources: &[PathBuf],
) -> Result<Prepared, ArchiveError> {
    let prepared = check_and_import(archive, plan, sources, true)?;
    archive.write_tables_recording(spec, plan, suite, &prepared.pruned)?;
    Ok(prepared)
}

/// Runs every unfinished cell of `plan` into `opts.out`, level by level of the DAG, at most
/// `opts.jobs` cells at once on a pool of `opts.jobs` threads, then writes the tables and
/// the manifest. Errors are the
/// archive's (disk); cell failures are in the summary.
pub fn run(
    spec: &Spec,
    plan: &Plan,
    registry: &Registry,
    opts: &RunOptions,
) -> Result<RunSummary, ArchiveError> {
    let suite = registry.get(plan.suite).expect("a plan's suite is registered");
    let started = Instant::now();
    let archive = Archive::new(&opts.out);
    let _lock = archive.lock()?;
    let checked = prepare(&archive, spec, plan, suite, &opts.reuse)?;
    let to_run: BTreeSet<String> =
        plan.cells.iter().filter(|c| !checked.finished.contains_key(&c.id)).map(|c| c.id.clone()).collect();
    // A light archive's finished cells whose pruned artifacts a cell that runs needs.
    let rebuild = rebuilds(&archive, plan, &to_run);
    let todo: Vec<&Cell> =
        plan.cells.iter().filter(|c| to_run.contains(&c.id) || rebuild.contains(&c.id)).collect();
    let pruned = archive.read_manifest().map(|m| m.pruned).unwrap_or_default();
    let mut summary = RunSummary {
        total: plan.cells.len(),
        cached: plan.cells.len() - to_run.len(),
        imported: checked.imported,
        ..Default::default()
    };
    if summary.cached > 0 {
        eprintln!(
            "{} of {} cells already finished in {}; skipping them",
            summary.cached,
            summary.total,
            opts.out.display()
        );
    }
    let progress = Progress::new(todo.len());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.jobs.max(1))
        .thread_name(|i| format!("cell-{i}"))
        .build()
        .map_err(|e| ArchiveError::Invalid {
            path: opts.out.clone(),
            message: format!("cannot start threads: {e}"),
        })?;
    let outcomes: Mutex<BTreeMap<String, Outcome>> = Mutex::new(BTreeMap::new());
    let queue = ReadyQueue::new(&todo);
    // `jobs` loops, spawned inside the pool, each take the most urgent ready cell until none
    // is left: at most `jobs` cells are in flight, one per loop, and a worker that waits
    // inside a cell's parallel work (burn, demo episodes) helps with the other cells' inner
    // work, since no cell is queued as a job of its own. (Cells as jobs of the pool nest: a
    // waiting worker starts the next cell, and every ready cell is begun before any
    // finishes.) A cell is ready once each of its dependencies has been attempted, so an
    // expert starts as soon as its own demos are done, not when every demo set is.
    pool.scope(|scope| {
        for _ in 0..opts.jobs.max(1).min(todo.len()) {
            scope.spawn(|_| {
                while let Some(i) = queue.take() {
                    // Marks the cell attempted however this iteration ends; a panic here
                    // (outside the cell, which is isolated) stops the run instead of leaving
                    // the other loops waiting for it.
                    let mut taken = Taken { queue: &queue, cell: i, stop: true };
                    let cell = todo[i];
                    let t0 = Instant::now();
                    let outcome = if rebuild.contains(&cell.id) {
                        run_rebuild(&archive, plan, suite, cell, &opts.compute, &pruned)
                    } else {
                        run_one(&archive, plan, suite, cell, &opts.compute, &pruned)
                    };
                    let label = match &outcome {
                        Outcome::Rebuilt(how) => {
                            eprintln!("{how}: {} [{}]", describe(cell), cell.id);
                            "rebuilt"
                        }
                        Outcome::Ran => "ok",
                        Outcome::Reused => "reused",
                        Outcome::Cached => "checked",
                        Outcome::Failed(reason) => {
                            let _ = archive.cell(&cell.id).fail("failed", reason);
                            "FAILED"
                        }
                        Outcome::Skipped(reason) => {
                            let _ = archive.cell(&cell.id).fail("skipped", reason);
                            "skipped"
                        }
                        Outcome::Disk(_) => "ERROR",
                    };
                    progress.finished(cell, label, t0.elapsed().as_secs_f64());
                    // A disk error stops the run: nothing new starts, the cells in flight end.
                    taken.stop = matches!(outcome, Outcome::Disk(_));
                    outcomes.lock().expect("lock").insert(cell.id.clone(), outcome);
                    drop(taken);
                }
            });
        }
    });
    {
        let mut o = outcomes.lock().expect("lock");
        let disk = o.iter().find(|(_, v)| matches!(v, Outcome::Disk(_))).map(|(k, _)| k.clone());
        if let Some(id) = disk
            && let Some(Outcome::Disk(e)) = o.remove(&id)
        {
            progress.end();
            return Err(e);
        }
    }
    progress.end();
    for cell in &todo {
        match outcomes.lock().expect("lock").remove(&cell.id) {
            Some(Outcome::Ran) => summary.ran += 1,
            Some(Outcome::Reused) => summary.reused += 1,
            Some(Outcome::Cached) => summary.cached += 1,
            Some(Outcome::Rebuilt(how)) => summary.rebuilt.push((describe(cell), cell.id.clone(), how)),
            Some(Outcome::Failed(r)) => summary.failed.push((describe(cell), cell.id.clone(), r)),
            Some(Outcome::Skipped(r)) => summary.skipped.push((describe(cell), cell.id.clone(), r)),
            Some(Outcome::Disk(_)) | None => {}
        }
    }
    archive.write_tables(spec, plan, suite)?;
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// The dependencies of `cell`, each checked against its record before anything reads it
/// (where a light archive pruned its files, its rebuilt copy, checked), and the digest of
/// what each gives ([`CellResult::inputs`](super::archive::CellResult::inputs)). `Err`: the
/// outcome of a cell that cannot run.
fn resolve<'p>(
    archive: &Archive,
    plan: &'p Plan,
    cell: &Cell,
    pruned: &BTreeMap<String, super::archive::PrunedFile>,
) -> Result<(Resolved<'p>, BTreeMap<String, String>), Outcome> {
    let mut deps = Resolved { dirs: Vec::new(), cells: Vec::new() };
    let mut inputs = BTreeMap::new();
    for dep in &cell.dependencies {
        let d = archive.cell(&dep.id);
        let dep_cell = plan.cell(&dep.id).expect("dependencies are in the plan");
        if !d.is_done() {
            let why = d.read_failure().map(|f| f.status).unwrap_or_else(|| "failed".into());
            return Err(Outcome::Skipped(format!(
                "its dependency {} [{}] {}",
                dep_cell.job.label(),
                dep.id,
                if why == "skipped" { "was skipped" } else { "failed" }
            )));
        }
        let (dir, digest) = match archive.check_dependency(&dep.id, pruned) {
            Ok((r, _)) => (d, r.artifact_digest()),
            Err(why) => {
                let rebuilt = archive.read_rebuilt(&dep.id, pruned, true);
                let recorded = archive.check_cell(&dep.id, None, pruned, false).ok();
                match (rebuilt, recorded) {
                    (Some(rb), Some((rec, _))) => {
                        (archive.rebuilt(&dep.id), archive.rebuilt_digest(&rec, &rb))
                    }
                    _ => {
                        return Err(Outcome::Failed(format!(
                            "its dependency {} [{}] cannot be used: {why}",
                            dep_cell.job.label(),
                            dep.id
                        )));
                    }
                }
            }
        };
        inputs.insert(dep.id.clone(), digest);
        deps.dirs.push(dir);
        deps.cells.push(dep_cell);
    }
    Ok((deps, inputs))
}

/// Computes again the pruned artifacts of the finished cell `cell` of a light archive, into
/// `rebuilt/<id>/` (same id, same seeds, its dependencies' files or their rebuilt copies), and
/// records in that folder's result how each compares with the recorded one. The cell's own
/// result (its metrics, its tables' rows) is not rewritten: the rebuilt result, with its own
/// evaluation, is kept beside it.
fn run_rebuild(
    archive: &Archive,
    plan: &Plan,
    suite: &dyn Suite,
    cell: &Cell,
    compute: &Compute,
    pruned: &BTreeMap<String, super::archive::PrunedFile>,
) -> Outcome {
    let recorded = match archive.check_cell(&cell.id, None, pruned, false) {
        Ok((r, _)) => r,
        Err(why) => return Outcome::Failed(format!("its record does not check: {why}")),
    };
    let (deps, inputs) = match resolve(archive, plan, cell, pruned) {
        Ok(r) => r,
        Err(o) => return o,
    };
    let dir = archive.rebuilt(&cell.id);
    let (out, segments) = match execute(suite, cell, &dir, deps, &inputs, None, compute) {
        Ok(r) => r,
        Err(Outcome::Failed(why)) => return Outcome::Failed(format!("rebuilding it: {why}")),
        Err(o) => return o,
    };
    let curve = out.trained.as_ref().map(|m| m.curve.clone()).unwrap_or_default();
    let (backend, threads) = backend_of(cell, compute);
    let rec = super::archive::Recorded {
        backend: backend.to_string(),
        threads,
        inputs,
        segments,
        ..Default::default()
    };
    let mut result = match dir.finish(&out, curve, rec) {
        Ok(r) => r,
        Err(e) => return Outcome::Disk(e),
    };
    let machine = |backend: &str, threads: Option<usize>, cpu: Option<&String>| -> BTreeMap<String, String> {
        [
            ("backend", backend.to_string()),
            ("threads", threads.map(|t| t.to_string()).unwrap_or_else(|| "-".into())),
            ("cpu", cpu.cloned().unwrap_or_else(|| "?".into())),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    };
    let recorded_cpu = archive.read_manifest().ok().and_then(|m| m.machine.get("cpu").cloned());
    let artifacts = recorded
        .files
        .iter()
        .filter(|(n, _)| super::archive::is_artifact(n))
        .map(|(n, h)| (n.clone(), (h.clone(), result.files.get(n).cloned().unwrap_or_default())))
        .collect();
    let rebuild = super::archive::Rebuild {
        artifacts,
        recorded: machine(&recorded.backend, recorded.threads, recorded_cpu.as_ref()),
        here: machine(backend, threads, super::provenance::machine().get("cpu")),
    };
    let how = rebuild.describe();
    result.rebuild = Some(rebuild);
    match super::archive::write_json(&dir.result_path(), &result) {
        Ok(()) => Outcome::Rebuilt(how),
        Err(e) => Outcome::Disk(e),
    }
}

/// Runs `cell`'s suite into `dir` (begun first) with its resolved dependencies, the weights
/// to reuse and its training checkpoints, isolated: the cell's output, and its training's
/// segments when it resumed from a checkpoint (else none). `Err`: the cell's outcome (a
/// failure, a metric that is not finite, or a disk error).
fn execute(
    suite: &dyn Suite,
    cell: &Cell,
    dir: &super::archive::CellDir,
    deps: Resolved<'_>,
    inputs: &BTreeMap<String, String>,
    reuse: Option<super::archive::TrainedModel>,
    compute: &Compute,
) -> Result<(super::suite::CellOutput, Vec<super::archive::Segment>), Outcome> {
    dir.begin(cell).map_err(Outcome::Disk)?;
    let checkpoints = train_checkpoints(cell, dir, inputs, compute).map_err(Outcome::Disk)?;
    let segments = if checkpoints.resume.is_some() { checkpoints.segments.clone() } else { Vec::new() };
    compute.bind_thread();
    let cx = CellContext { cell, dir, deps, reuse, compute, checkpoints };
    let out = isolate(|| suite.run_cell(&cx)).map_err(Outcome::Failed)?;
    // A result is finite or its cell failed: nothing writes a metric that cannot be read back.
    if let Some(why) = super::archive::non_finite(&out.metrics) {
        return Err(Outcome::Failed(why));
    }
    Ok((out, segments))
}

/// The backend and threads a cell's result records: data cells run no network.
fn backend_of<'c>(cell: &Cell, compute: &'c Compute) -> (&'c str, Option<usize>) {
    if cell.is_data() { ("none", None) } else { (compute.name(), Some(compute.threads())) }
}

/// The training checkpoints of `cell` (a model's; a data cell's save nothing): every
/// `checkpoint_every` steps, resuming from the cell's last checkpoint when that was trained
/// on the same inputs (`tag`); a checkpoint of other inputs, or one that does not check, is
/// removed with a note on stderr.
fn train_checkpoints<'a>(
    cell: &Cell,
    dir: &'a super::archive::CellDir,
    inputs: &BTreeMap<String, String>,
    compute: &Compute,
) -> Result<TrainCheckpoints<'a>, ArchiveError> {
    let every = cell.learning.as_ref().map_or(0, |l| l.checkpoint_every);
    let mut tag = blake3::Hasher::new();
    tag.update(cell.id.as_bytes());
    for (id, digest) in inputs {
        tag.update(format!("\n{id}\0{digest}").as_bytes());
    }
    let tag = tag.finalize().to_hex().to_string();
    let machine = super::provenance::machine();
    let segment = |from_step| super::archive::Segment {
        from_step,
        revision: super::provenance::revision(),
        backend: compute.name().to_string(),
        threads: compute.threads(),
        cpu: machine.get("cpu").cloned().unwrap_or_default(),
    };
    let (resume, segments) = match dir.read_train_checkpoint() {
        Ok(Some((h, state))) if h.tag == tag && !cell.is_data() => {
            eprintln!("{}: resuming its training at step {}", describe(cell), h.step);
            let mut segments = h.segments;
            segments.push(segment(h.step));
            (Some(state), segments)
        }
        Ok(None) => (None, vec![segment(0)]),
        found => {
            let why = match found {
                Err(why) => why,
                _ => "it was trained on other inputs than the cell has now".into(),
            };
            eprintln!(
                "{}: its training checkpoint is not used ({why}); training from the start",
                describe(cell)
            );
            let path = dir.train_checkpoint_path();
            std::fs::remove_file(&path).map_err(|source| ArchiveError::Io { path, source })?;
            (None, vec![segment(0)])
        }
    };
    Ok(TrainCheckpoints { every, resume, dir, tag, segments })
}

/// Runs one cell whose dependencies have all been attempted. Each dependency is checked
/// against its record before the suite reads it (one that does not match fails this cell,
/// naming it: never used); what it gives is recorded as this cell's input. `pruned`: the
/// archive's record of the files a light archive lacks.
fn run_one(
    archive: &Archive,
    plan: &Plan,
    suite: &dyn Suite,
    cell: &Cell,
    compute: &Compute,
    pruned: &BTreeMap<String, super::archive::PrunedFile>,
) -> Outcome {
    let dir = archive.cell(&cell.id);
    let (deps, inputs) = match resolve(archive, plan, cell, pruned) {
        Ok(r) => r,
        Err(o) => return o,
    };
    // Finished before a dependency ran again: still finished if it consumed what that gives.
    if dir.is_done() {
        match archive.check_cell(&cell.id, None, pruned, false) {
            Ok((r, _)) if r.inputs.iter().all(|(k, v)| inputs.get(k) == Some(v)) => return Outcome::Cached,
            _ => {
                if let Err(source) = std::fs::remove_file(dir.result_path()) {
                    return Outcome::Disk(ArchiveError::Io { path: dir.result_path(), source });
                }
            }
        }
    }
    // Only models have weights to reuse, and only weights that match their record and were
    // trained on these inputs, keyed by the dependencies' training ids (a cell that differs
    // only in evaluation has other dependency ids, the same trained inputs).
    let trained_on: BTreeMap<String, String> = inputs
        .iter()
        .map(|(id, digest)| {
            (plan.cell(id).map_or_else(|| id.clone(), |c| c.train_id.clone()), digest.clone())
        })
        .collect();
    let reuse = if cell.is_data() {
        None
    } else {
        match archive.read_model(&cell.train_id, &trained_on) {
            Ok(m) => m,
            Err(why) => {
                eprintln!("{}: its stored weights are not used ({why}); training again", describe(cell));
                None
            }
        }
    };
    let reused = reuse.is_some();
    let (out, segments) = match execute(suite, cell, &dir, deps, &inputs, reuse, compute) {
        Ok(r) => r,
        Err(o) => return o,
    };
    let curve = out.trained.as_ref().map(|m| m.curve.clone()).unwrap_or_default();
    let models = match &out.trained {
        None => Ok(BTreeMap::new()),
        Some(_) if reused => archive.model_digests(&cell.train_id),
        Some(m) => archive.write_model(&cell.train_id, m, &trained_on),
    };
    let models = match models {
        Ok(m) => m,
        Err(e) => return Outcome::Disk(e),
    };
    let (backend, threads) = backend_of(cell, compute);
    let rec = super::archive::Recorded { backend: backend.to_string(), threads, models, inputs, segments };
    match dir.finish(&out, curve, rec) {
        Ok(_) if reused => Outcome::Reused,
        Ok(_) => Outcome::Ran,
        Err(e) => Outcome::Disk(e),
    }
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
        assert_eq!(isolate(|| Ok::<_, CellError>(3)).unwrap(), 3);
        assert_eq!(isolate(|| Err::<(), _>(CellError::Other("nan".into()))).unwrap_err(), "nan");
    }

    #[test]
    fn a_live_lock_refuses_a_second_writer() {
        let dir = tempfile::tempdir().unwrap();
        let archive = Archive::new(dir.path());
        let _held = archive.lock().unwrap();
        assert!(archive.lock().is_err());
    }
}
