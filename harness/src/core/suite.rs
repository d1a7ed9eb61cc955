//! The seam between the core and the task suites.
//!
//! A suite (the toy, the Panda) is one module folder under `suites/` that implements
//! [`Suite`] and is listed once in `suites::registry()`. The core (spec, plan, engine,
//! archive, report, compare, verify) reaches suites only through this trait and a
//! [`Registry`]; it never names one (a test in `core/mod.rs` keeps it so).

use std::fmt;

use serde_saphyr::Spanned;

use super::archive::{ArchiveError, CellDir, CheckpointHeader, Segment, TrainedModel};
pub use super::archive::{CellOutput, Metric};
use super::method::MethodName;
pub use super::plan::DataKind;
use super::plan::{self, Cell, Plan, PlanBuilder};
pub use super::report::ReportView;
use super::report::{self, ReportFile};
use super::settings::{PROFILES, Profile, SettingDef, SuiteSettings, Table};
use super::spec::Spec;
pub use super::spec::{Ctx, SpecError, TaskDef, TaskEntry};
use crate::learn::Compute;

/// What a cell's dependencies resolved to, in the order of `cell.dependencies`.
pub struct Resolved<'a> {
    /// The finished cell folder of each dependency.
    pub dirs: Vec<CellDir>,
    /// The plan's cells for them.
    pub cells: Vec<&'a Cell>,
}

impl Resolved<'_> {
    /// Checkpoints of the model dependencies (the experts), in order.
    pub fn checkpoints(&self) -> Result<Vec<Vec<u8>>, ArchiveError> {
        self.cells
            .iter()
            .zip(&self.dirs)
            .filter(|(c, _)| c.job.method().is_some())
            .map(|(_, d)| d.read_checkpoint())
            .collect()
    }
    /// Folders of the data dependencies, in order.
    pub fn data_dirs(&self) -> Vec<&CellDir> {
        self.cells.iter().zip(&self.dirs).filter(|(c, _)| c.job.method().is_none()).map(|(_, d)| d).collect()
    }
}

/// Everything a suite needs to run one cell.
pub struct CellContext<'a> {
    pub cell: &'a Cell,
    /// The cell's own folder: a suite may write files there (atomically, through
    /// [`CellDir::put`]); every file written is checksummed in the cell's result.
    pub dir: &'a CellDir,
    pub deps: Resolved<'a>,
    /// The weights an earlier cell trained for this cell's training id: evaluate them
    /// instead of training.
    pub reuse: Option<TrainedModel>,
    pub compute: &'a Compute,
    /// Training checkpoints of a model cell: save them, and resume from the last one.
    pub checkpoints: TrainCheckpoints<'a>,
}

/// A model cell's training checkpoints as the engine hands them to its suite: how often to
/// save one (`checkpoint_every`; 0 never), the learner's state to continue from (the cell's
/// last checkpoint, when it was trained on the inputs the cell has now), and
/// [`TrainCheckpoints::save`], which writes one atomically into the cell's folder.
pub struct TrainCheckpoints<'a> {
    pub every: usize,
    pub resume: Option<Vec<u8>>,
    pub(crate) dir: &'a CellDir,
    /// What the state was trained on (the cell and its inputs' digests).
    pub(crate) tag: String,
    /// The training's segments so far, this one last.
    pub(crate) segments: Vec<Segment>,
}

impl TrainCheckpoints<'_> {
    /// Writes the learner's `state` after `step` steps as the cell's training checkpoint.
    pub fn save(&self, step: usize, state: &[u8]) -> Result<(), String> {
        let header = CheckpointHeader {
            tag: self.tag.clone(),
            step,
            segments: self.segments.clone(),
            blake3: blake3::hash(state).to_hex().to_string(),
        };
        self.dir.put_train_checkpoint(&header, state).map_err(|e| e.to_string())
    }

    /// Runs `f` with these checkpoints as the training loop takes them (none when the cell
    /// neither saves nor resumes).
    pub fn with<R>(&self, f: impl FnOnce(Option<&crate::learn::train::Checkpoints<'_>>) -> R) -> R {
        let save = |step: usize, state: &[u8]| self.save(step, state);
        let c =
            crate::learn::train::Checkpoints { every: self.every, resume: self.resume.clone(), save: &save };
        f((self.every > 0 || self.resume.is_some()).then_some(&c))
    }
}

/// Why a cell failed.
#[derive(Debug, thiserror::Error)]
pub enum CellError {
    #[error(transparent)]
    Train(#[from] crate::learn::train::TrainError),
    #[error(transparent)]
    Net(#[from] crate::learn::NetError),
    #[error(transparent)]
    Archive(#[from] ArchiveError),
    #[error("{0}")]
    Other(String),
}

/// A task suite. Implementations live in `suites/<name>/` and are listed once in
/// `suites::registry()`.
pub trait Suite: Send + Sync {
    /// The name a spec selects it by (`suite: NAME`) and every table row carries.
    fn name(&self) -> &'static str;
    /// Bumped whenever this suite's cells would give other numbers for the same settings:
    /// part of every cell id of the suite.
    fn version(&self) -> &'static str;
    /// The suite's own settings rows (documented in docs/settings.md, hashed like every other).
    fn settings(&self) -> &'static [SettingDef];
    /// Its profiles (`profile:` in a spec); the first is what a spec without one gets.
    fn profiles(&self) -> &'static [Profile] {
        PROFILES
    }
    /// The methods it trains; empty when it has only data cells so far.
    fn methods(&self) -> &'static [MethodName];
    /// Its tasks when a spec lists none.
    fn default_tasks(&self) -> Vec<TaskDef>;
    /// Reads one entry of `tasks:`; errors point at the entry.
    fn task(&self, entry: &Spanned<TaskEntry>, ctx: &Ctx<'_>) -> Result<TaskDef, SpecError>;
    /// The data cell the models of a task need, if any.
    fn data(&self) -> Option<DataKind>;
    /// How a spec's cells are planned from the common axes (tasks / task_sets / k, methods,
    /// lambdas, seeds, grid, zip). The default is the paper's shape, [`plan::standard`]:
    /// data cells, experts, students.
    fn plan(&self, spec: &Spec, b: &mut PlanBuilder<'_>) {
        plan::standard(spec, self.data(), b)
    }
    /// What its nets and data decide of its models' learning: each task's budget rule and
    /// where the amalgamation block sits (by default: `steps`, the last hidden layer).
    /// Resolved into each model cell's [`Learning`](super::learning::Learning) when it is
    /// planned.
    fn rules(&self) -> super::learning::Rules {
        super::learning::Rules::default()
    }
    /// Whether one point of a spec's settings can be built, checked when the spec is read
    /// (a constraint of the suite's nets, say); `Err` names the settings involved, the one
    /// to blame first, so that the message points at the line that sets it.
    fn check(&self, _settings: &super::settings::Settings) -> Result<(), SettingsConflict> {
        Ok(())
    }
    /// Runs one cell (a data cell or a model), given its resolved dependencies.
    fn run_cell(&self, cx: &CellContext<'_>) -> Result<CellOutput, CellError>;
    /// The names of the suite's own tables (each row also gets the common key columns).
    fn tables(&self) -> &'static [&'static str];
    /// The suite's pieces of a report, from the archive's tables alone.
    fn report(&self, view: &ReportView<'_>) -> Result<Vec<ReportFile>, ArchiveError>;
}

/// Settings that do not go together ([`Suite::check`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SettingsConflict {
    /// The settings involved, the first to blame first.
    pub names: Vec<&'static str>,
    pub message: String,
}

/// The suites a binary (or a test) knows.
#[derive(Clone)]
pub struct Registry {
    suites: Vec<&'static dyn Suite>,
}

impl Registry {
    pub fn new(suites: Vec<&'static dyn Suite>) -> Self {
        Self { suites }
    }
    /// This registry and one more suite.
    pub fn with(mut self, suite: &'static dyn Suite) -> Self {
        self.suites.push(suite);
        self
    }
    pub fn get(&self, name: &str) -> Option<&'static dyn Suite> {
        self.suites.iter().copied().find(|s| s.name() == name)
    }
    pub fn names(&self) -> Vec<&'static str> {
        self.suites.iter().map(|s| s.name()).collect()
    }
    pub fn all(&self) -> &[&'static dyn Suite] {
        &self.suites
    }
    /// Expands `spec` into its cells, the way its suite plans them ([`Suite::plan`]; most
    /// use [`plan::standard`]). The spec was validated against this registry, so its suite
    /// is here.
    pub fn plan(&self, spec: &Spec) -> Plan {
        let suite = self.get(spec.suite).expect("a validated spec names a registered suite");
        let mut b = PlanBuilder::new(spec, suite.name(), suite.version(), suite.rules());
        suite.plan(spec, &mut b);
        b.finish()
    }
    /// The settings reference of these suites ([`super::settings::reference`]).
    pub fn settings_reference(&self) -> String {
        let suites: Vec<SuiteSettings> = self
            .suites
            .iter()
            .map(|s| SuiteSettings {
                name: s.name(),
                table: Table { learning: !s.methods().is_empty(), suite: s.settings() },
                profiles: s.profiles(),
            })
            .collect();
        super::settings::reference(&suites)
    }
}

/// A command's failure for the user, with the exit code it maps to (2: bad input, 1: it
/// failed): what the command line's commands return, a suite's own commands included.
#[derive(Debug)]
pub struct CommandFailure {
    pub code: u8,
    pub message: String,
}

impl CommandFailure {
    /// Bad input (exit 2): a flag, a name, a path that is not what it should be.
    pub fn input(message: impl fmt::Display) -> Self {
        Self { code: 2, message: message.to_string() }
    }
    /// The command failed (exit 1): a simulation, a disk, a damaged file.
    pub fn failed(message: impl fmt::Display) -> Self {
        Self { code: 1, message: message.to_string() }
    }
    /// An archive error: bad input when the path is not an archive or the write was
    /// refused, else a failure (a damaged archive, a full disk, a permission).
    pub fn archive(e: ArchiveError) -> Self {
        let code =
            if matches!(e, ArchiveError::NotAnArchive { .. } | ArchiveError::Refused { .. }) { 2 } else { 1 };
        Self { code, message: e.to_string() }
    }
}

/// A report draws its suite's pieces through the registry ([`report::write`]).
impl report::SuiteReports for Registry {
    fn names(&self) -> Vec<&'static str> {
        Registry::names(self)
    }
    fn report(&self, suite: &str, view: &ReportView<'_>) -> Option<Result<Vec<ReportFile>, ArchiveError>> {
        self.get(suite).map(|s| s.report(view))
    }
}
