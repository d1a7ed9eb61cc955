//! The command line: raw flags (clap, no I/O), then each command resolves its inputs and
//! calls the library with the suites of [`crate::suites::registry`]. One module per group
//! of commands: [`sweep`] (validate, plan, run, settings), [`cluster`] (the Slurm worker's
//! `cell`, `finalize`, `status`) and [`archive`] (report, compare, verify, prune); a
//! suite's own commands come from the suite ([`crate::suites::SuiteCommand`]). Exit codes:
//! 0 ok; 1 some cells failed or were skipped, an archive does not match its checksums, or
//! the disk failed while writing (the message names the path); 2 bad input (a spec, a path
//! that is not an archive, a flag).

mod archive;
mod cluster;
mod sweep;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::core::specfile;
use crate::core::suite::Registry;

pub use sweep::render_plan;

/// An error for the user, with the exit code it maps to.
pub type Failure = crate::core::suite::CommandFailure;

#[derive(Debug, Parser)]
#[command(
    name = "flowdistill",
    version,
    about = "Sweeps of multi-task CFM distillation: plan, train, evaluate, archive, report."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Check a sweep spec; print nothing but errors.
    Validate { spec: PathBuf },
    /// Print the cells a spec expands into.
    Plan {
        spec: PathBuf,
        /// Print the plan as JSON.
        #[arg(long)]
        json: bool,
        /// Run at this profile instead of the spec's own (cpu, paper, smoke, ...).
        #[arg(long)]
        profile: Option<String>,
        /// The archive whose finished cells the status column shows [default:
        /// results/<spec name>]; cells finished in its sibling folders show as copied.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run every cell of a spec (finished cells are skipped) in dependency order, write the
    /// archive, then the report.
    Run(sweep::RunArgs),
    /// Run one cell of an archive that `run --launcher slurm` prepared (what each Slurm
    /// array task runs).
    Cell { archive: PathBuf, id: String },
    /// Write the tables, manifest and report of an archive whose cells ran on Slurm (the
    /// last job of a submission).
    Finalize { archive: PathBuf },
    /// Finished, failed (with the reason), running, queued and missing cells of an archive,
    /// from its folders and from Slurm (squeue, sacct).
    Status {
        archive: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Regenerate tables and figures from an archive (a light one too).
    Report {
        archive: PathBuf,
        /// Output folder [default: reports/<name> beside the results/ folder that holds the
        /// archive, else beside the archive]
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write over a folder that holds another archive's report.
        #[arg(long)]
        force: bool,
    },
    /// Compare two archives: success per task on paired episodes (exact McNemar, Holm, a
    /// paired bootstrap of the task average) and metrics paired by training seed (paired t).
    /// Exits 0 when the comparison ran, whatever it found.
    Compare {
        a: PathBuf,
        b: PathBuf,
        /// Print the comparison as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Check an archive's tables and cell files against their checksums (a light archive's
    /// pruned files against their record; an interrupted run's finished cells by their own).
    Verify { archive: PathBuf },
    /// Make a light archive: remove the heavy files (demo files, model weights, Slurm logs),
    /// recording each one's path, size and blake3 in the manifest. Tables, results, logs,
    /// loss curves and episodes stay, so report, compare, status and verify still work.
    Prune {
        archive: PathBuf,
        /// Keep the latest training checkpoint of each unfinished cell, and the weights of
        /// the finished cells an unfinished one reads (its teachers), so that the light
        /// archive carries those trainings on to another machine without rebuilding them.
        #[arg(long)]
        keep_checkpoints: bool,
    },
    /// Print the settings reference (every suite's rows, scopes and profile values) as
    /// Markdown: `docs/settings.md` is its output.
    Settings,
    /// A suite's own commands (the Panda suite's `tasks`, `render`, `step-cost`).
    #[command(flatten)]
    Suite(crate::suites::SuiteCommand),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Launcher {
    Local,
    Slurm,
}

/// `sbatch` options of `run --launcher slurm`.
#[derive(Debug, clap::Args)]
pub struct SlurmArgs {
    /// Slurm partition.
    #[arg(long)]
    partition: Option<String>,
    /// At most this many tasks of an array at once (`--array=...%N`).
    #[arg(long)]
    max_parallel: Option<usize>,
    /// Time limit per cell (`sbatch --time`).
    #[arg(long)]
    time: Option<String>,
    /// Memory per cell (`sbatch --mem`).
    #[arg(long)]
    mem: Option<String>,
    /// CPUs per cell; its network runs on this many threads.
    #[arg(long, default_value_t = 1)]
    cpus_per_task: usize,
    /// Any other `sbatch` option, as is (repeatable): `--sbatch-arg=--gres=gpu:1`.
    #[arg(long, allow_hyphen_values = true)]
    sbatch_arg: Vec<String>,
}

pub fn main_with(cli: Cli) -> ExitCode {
    match dispatch(cli, &crate::suites::registry()) {
        Ok(code) => code,
        Err(f) => {
            eprintln!("error: {}", f.message);
            ExitCode::from(f.code)
        }
    }
}

/// One line per command: its module does the work.
fn dispatch(cli: Cli, registry: &Registry) -> Result<ExitCode, Failure> {
    match cli.command {
        Command::Validate { spec } => sweep::validate(&spec, registry),
        Command::Settings => sweep::settings(registry),
        Command::Plan { spec, json, profile, out } => {
            sweep::plan(&spec, json, profile.as_deref(), out, registry)
        }
        Command::Run(args) => sweep::run(args, registry),
        Command::Cell { archive, id } => cluster::cell(&archive, &id, registry),
        Command::Finalize { archive } => {
            cluster::finalize(&crate::core::archive::Archive::new(&archive), registry)
        }
        Command::Status { archive, json } => cluster::status(&archive, json, registry),
        Command::Report { archive, out, force } => archive::report(&archive, out, force, registry),
        Command::Compare { a, b, json } => archive::compare(&a, &b, json),
        Command::Verify { archive } => archive::verify(&archive),
        Command::Prune { archive, keep_checkpoints } => archive::prune(&archive, keep_checkpoints),
        Command::Suite(command) => command.run(registry),
    }
}

fn load_spec(
    path: &Path,
    registry: &Registry,
    profile: Option<&str>,
) -> Result<crate::core::spec::Spec, Failure> {
    specfile::load_with_profile(path, registry, profile).map_err(Failure::input)
}

/// Where an archive's report goes by default: `reports/NAME` beside the `results/` folder
/// that holds `results/NAME`, else `reports/NAME` beside the archive itself, so that an
/// archive outside a checkout never writes into the checkout's `reports/`.
pub fn default_report_dir(archive: &Path) -> PathBuf {
    let full = std::path::absolute(archive).unwrap_or_else(|_| archive.to_path_buf());
    let full = full.canonicalize().unwrap_or(full);
    let name = full.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "archive".into());
    let parent = full.parent().unwrap_or(Path::new("."));
    let base = match parent.file_name() {
        Some(n) if n == "results" => parent.parent().unwrap_or(parent),
        _ => parent,
    };
    let dir = base.join("reports").join(name);
    // Shown relative to the current folder when it lies under it.
    let here = std::env::current_dir().ok().and_then(|c| c.canonicalize().ok());
    match here.and_then(|h| dir.strip_prefix(&h).ok().map(Path::to_path_buf)) {
        Some(rel) => rel,
        None => dir,
    }
}
