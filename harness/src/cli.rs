//! The command line: raw flags (clap, no I/O), then each command resolves its inputs and
//! calls the library with the suites of [`crate::suites::registry`]. Exit codes: 0 ok; 1 some
//! cells failed or were skipped, an archive does not match its checksums, or the disk failed
//! while writing (the message names the path); 2 bad input (a spec, a path that is not an
//! archive, a flag).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::core::archive::{Archive, ArchiveError};
use crate::core::engine::{self, RunOptions};
use crate::core::suite::Registry;
use crate::core::{compare, plan, report, slurm, spec};
use crate::learn::{Backend, Compute};
use crate::suites::panda::files as panda;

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
    Run {
        spec: PathBuf,
        /// Archive folder [default: results/<spec name>]
        #[arg(long)]
        out: Option<PathBuf>,
        /// Cells run at once [default: all cores]
        #[arg(long)]
        jobs: Option<usize>,
        /// Do not write the report after the run.
        #[arg(long)]
        no_report: bool,
        /// Report folder [default: reports/<name> beside the results/ folder that holds
        /// the archive, else beside the archive]
        #[arg(long)]
        report: Option<PathBuf>,
        /// Write into an --out that holds another spec's or suite's archive (its tables are
        /// replaced), and over a report folder of another archive.
        #[arg(long)]
        force: bool,
        /// Which burn backend runs the networks (libtorch ones: see docs/backends.md)
        #[arg(long, value_enum, default_value_t = Backend::Flex)]
        backend: Backend,
        /// Run at this profile instead of the spec's own (cpu, paper, smoke, ...).
        #[arg(long)]
        profile: Option<String>,
        /// Copy finished cells with the same id from this archive instead of running them
        /// (repeatable) [default: every archive beside --out, e.g. results/*].
        #[arg(long)]
        reuse: Vec<PathBuf>,
        /// Copy no cell from other archives.
        #[arg(long, conflicts_with = "reuse")]
        no_reuse: bool,
        /// Run nothing: write the tables, manifest and report from the cells finished so far,
        /// here or (copied, as a run does) beside it; the unfinished cells show as not run.
        #[arg(long)]
        tables_only: bool,
        /// Where the cells run: this machine's thread pool, or Slurm job arrays (one per
        /// dependency level) over the same archive, which must be on a shared file system.
        #[arg(long, value_enum, default_value_t = Launcher::Local)]
        launcher: Launcher,
        #[command(flatten)]
        slurm: SlurmArgs,
    },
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
    /// Simulate one evaluation episode of a trained Panda model again (from a full archive:
    /// it needs the weights) and draw it: `--out F.gif` an animation of every `--every`-th
    /// step, `--out F.png` a strip of `--frames` frames; the step, the gripper and the
    /// outcome marked. Prints the outcome beside the one the archive recorded.
    Render {
        archive: PathBuf,
        /// The model cell (its id, as `plan` and `cells.parquet` give it).
        #[arg(long)]
        cell: String,
        /// One of the cell's tasks.
        #[arg(long)]
        task: String,
        /// The evaluation episode's index (0 .. eval_episodes).
        #[arg(long, default_value_t = 0)]
        episode: u64,
        #[arg(long)]
        out: PathBuf,
        /// An animation's step between frames.
        #[arg(long, default_value_t = 2)]
        every: usize,
        /// A strip's frames.
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Which burn backend runs the net (the cell's own gives its episode to the bit).
        #[arg(long, value_enum, default_value_t = Backend::Flex)]
        backend: Backend,
        /// Draw the observation clouds (as the report's strips are) even where MuJoCo's
        /// renderer runs.
        #[arg(long)]
        clouds: bool,
    },
    /// Time and peak memory of the Panda policy's training step at a profile's size, on random
    /// data: to choose a batch that fits a machine before a long run.
    StepCost {
        /// A Panda profile (cpu, paper, smoke).
        #[arg(long, default_value = "cpu")]
        profile: String,
        /// Examples per step [default: the profile's batch_size]
        #[arg(long)]
        batch: Option<usize>,
        /// Steps timed (after one untimed).
        #[arg(long, default_value_t = 3)]
        steps: usize,
        #[arg(long, value_enum, default_value_t = Backend::Flex)]
        backend: Backend,
        /// Threads for the network [default: all cores]
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Print the settings reference (every suite's rows, scopes and profile values) as
    /// Markdown: `docs/settings.md` is its output.
    Settings,
    /// The MuJoCo Franka Panda task suite: list, export, check and look at its tasks.
    Tasks {
        #[command(subcommand)]
        command: TasksCommand,
    },
}

#[derive(Debug, Subcommand)]
pub enum TasksCommand {
    /// List the tasks: name, what the scene holds, success condition.
    List {
        /// Print a JSON list of objects instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Write a task's randomised reset scene as standalone MJCF (with its reset keyframe).
    Show {
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run episodes of tasks (all when none is named) and count successes.
    Check {
        tasks: Vec<String>,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Evaluation seed: episode i is seeded eval_seed(seed, i), a stream no demo seed is in.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// expert, replay, idle or random; several, comma-separated, give a row each.
        #[arg(long, default_value = "expert", value_delimiter = ',')]
        policy: Vec<String>,
        /// Print a JSON list of objects (task, policy, episodes, successes, mean_steps, failed).
        #[arg(long)]
        json: bool,
        /// Episodes run at once [default: all cores]
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Draw what the policy sees at reset: the camera point cloud in 3-D, coloured by height.
    Snapshot {
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        cloud: CloudArgs,
    },
    /// Draw an episode of the scripted expert from its seed: `--out F.gif` an animation of
    /// every `--every`-th step, `--out F.png` a strip of `--frames` frames.
    Render {
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 2)]
        every: usize,
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Draw the observation clouds even where MuJoCo's renderer runs.
        #[arg(long)]
        clouds: bool,
        #[command(flatten)]
        cloud: CloudArgs,
    },
    /// Collect the expert's demos of a task into a folder (parquet + demos.json).
    Demos {
        task: String,
        /// Training demos.
        #[arg(long, default_value_t = 100)]
        n: usize,
        /// Validation demos, kept after the training ones.
        #[arg(long, default_value_t = 10)]
        validation: usize,
        /// Demo seed: attempt i is seeded demo_seed(seed, i).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        cloud: CloudArgs,
        #[arg(long)]
        jobs: Option<usize>,
    },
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

/// How the observation clouds are made (the defaults are PointFlowMatch's).
#[derive(Debug, clap::Args)]
pub struct CloudArgs {
    /// Points in each cloud.
    #[arg(long, default_value_t = 4096)]
    points: usize,
    /// Pixels per camera side.
    #[arg(long, default_value_t = 128)]
    resolution: usize,
}

/// An error for the user, with the exit code it maps to.
pub struct Failure {
    pub code: u8,
    pub message: String,
}

impl Failure {
    fn input(message: impl std::fmt::Display) -> Self {
        Self { code: 2, message: message.to_string() }
    }
    fn slurm(e: slurm::SlurmError) -> Self {
        match e {
            slurm::SlurmError::Archive(e) => Self::archive(e),
            slurm::SlurmError::Input(m) => Self::input(m),
            slurm::SlurmError::Slurm(m) => Self { code: 1, message: m },
        }
    }
    /// An archive error: bad input when the path is not an archive, else a failure (a
    /// damaged archive, a full disk, a permission).
    fn archive(e: ArchiveError) -> Self {
        let code =
            if matches!(e, ArchiveError::NotAnArchive { .. } | ArchiveError::Refused { .. }) { 2 } else { 1 };
        Self { code, message: e.to_string() }
    }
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

fn load_spec(path: &Path, registry: &Registry, profile: Option<&str>) -> Result<spec::Spec, Failure> {
    spec::load_with_profile(path, registry, profile).map_err(Failure::input)
}

/// The tables, manifest and report of an archive whose cells ran on Slurm: exit 0 when
/// every cell finished, 1 otherwise (the tables then say which failed).
fn finalize(a: &Archive, registry: &Registry) -> Result<ExitCode, Failure> {
    let sub = slurm::read_submission(a)
        .map_err(|e| Failure::input(format!("{e} (not an archive that `run --launcher slurm` prepared)")))?;
    let (s, p) = slurm::replan(&sub, registry).map_err(Failure::slurm)?;
    let suite = registry.get(p.suite).expect("a plan's suite is registered");
    let manifest = {
        let _lock = a.lock().map_err(Failure::archive)?;
        a.write_tables(&s, &p, suite).map_err(Failure::archive)?
    };
    let files = report::write(a, Path::new(&sub.report_dir), registry, false).map_err(Failure::archive)?;
    eprintln!(
        "{}: tables written; {} failed, {} skipped; report: {} files in {}",
        a.root.display(),
        manifest.failed.len(),
        manifest.skipped.len(),
        files.len(),
        sub.report_dir
    );
    Ok(if manifest.failed.is_empty() && manifest.skipped.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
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

fn dispatch(cli: Cli, registry: &Registry) -> Result<ExitCode, Failure> {
    match cli.command {
        Command::Validate { spec } => {
            let s = load_spec(&spec, registry, None)?;
            let p = plan::plan(&s, registry);
            println!("{}: ok ({} cells)", spec.display(), p.cells.len());
            Ok(ExitCode::SUCCESS)
        }
        Command::Settings => {
            print!("{}", crate::core::settings::reference(registry));
            Ok(ExitCode::SUCCESS)
        }
        Command::Plan { spec, json, profile, out } => {
            let s = load_spec(&spec, registry, profile.as_deref())?;
            let p = plan::plan(&s, registry);
            if json {
                println!("{}", serde_json::to_string_pretty(&p).expect("plans serialise"));
            } else {
                let out = out.unwrap_or_else(|| PathBuf::from("results").join(&s.name));
                let copy = engine::borrowable(&p, &out, &engine::default_sources(&out));
                let here = Archive::new(&out);
                let to_run = p
                    .cells
                    .iter()
                    .filter(|c| !here.cell(&c.id).is_done() && !copy.contains_key(&c.id))
                    .map(|c| c.id.clone())
                    .collect();
                let rebuild = engine::rebuilds(&here, &p, &to_run);
                print!("{}", render_plan(&p, registry, &out, &copy, &rebuild));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Run {
            spec,
            out,
            jobs,
            no_report,
            report: report_out,
            force,
            backend,
            profile,
            reuse,
            no_reuse,
            tables_only,
            launcher,
            slurm: sargs,
        } => {
            if jobs == Some(0) {
                return Err(Failure::input("--jobs must be at least 1"));
            }
            // The revision every cell of this run records is the one it starts from.
            let _ = crate::core::provenance::revision();
            let s = load_spec(&spec, registry, profile.as_deref())?;
            let p = plan::plan(&s, registry);
            let out = out.unwrap_or_else(|| PathBuf::from("results").join(&s.name));
            // Refused before anything runs: another spec's archive in --out, another
            // archive's report where this one's would go.
            Archive::new(&out).check_owner(p.suite, &s.name, force).map_err(Failure::archive)?;
            let report_dir = report_out.unwrap_or_else(|| default_report_dir(&out));
            if !no_report {
                report::check_target(&report_dir, p.suite, &s.name, force).map_err(Failure::archive)?;
            }
            let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
            let jobs = jobs.unwrap_or(cpus);
            let compute = Compute::new(backend, (cpus / jobs).max(1)).map_err(Failure::input)?;
            let reuse = match (no_reuse, reuse.is_empty()) {
                (true, _) => Vec::new(),
                (false, true) => engine::default_sources(&out),
                (false, false) => {
                    if let Some(bad) = reuse.iter().find(|r| !r.join("cells").is_dir()) {
                        return Err(Failure::input(format!(
                            "--reuse {}: not an archive (no cells/ folder)",
                            bad.display()
                        )));
                    }
                    reuse
                }
            };
            if tables_only {
                let a = Archive::new(&out);
                let suite = registry.get(p.suite).expect("a plan's suite is registered");
                let sources =
                    if no_reuse || !reuse.is_empty() { reuse.clone() } else { engine::default_sources(&out) };
                let m = {
                    let _lock = a.lock().map_err(Failure::archive)?;
                    // Checking and copying finished cells (from sibling archives) is not
                    // running them.
                    engine::prepare(&a, &s, &p, suite, &sources).map_err(Failure::archive)?;
                    a.read_manifest().map_err(Failure::archive)?
                };
                eprintln!(
                    "{}: tables of {} cells written ({} not finished)",
                    out.display(),
                    p.cells.len(),
                    m.failed.len() + m.skipped.len()
                );
                if !no_report {
                    let files = report::write(&a, &report_dir, registry, force).map_err(Failure::archive)?;
                    eprintln!("report: {} files in {}", files.len(), report_dir.display());
                }
                return Ok(ExitCode::SUCCESS);
            }
            if launcher == Launcher::Slurm {
                if sargs.max_parallel == Some(0) || sargs.cpus_per_task == 0 {
                    return Err(Failure::input("--max-parallel and --cpus-per-task must be at least 1"));
                }
                let report_dir = std::path::absolute(&report_dir).unwrap_or(report_dir);
                let opts = slurm::SlurmOptions {
                    partition: sargs.partition,
                    max_parallel: sargs.max_parallel,
                    time: sargs.time,
                    mem: sargs.mem,
                    cpus_per_task: sargs.cpus_per_task,
                    sbatch_args: sargs.sbatch_arg,
                    backend: backend.name().to_string(),
                    report_dir,
                };
                let r =
                    slurm::submit(&s, &p, &out, profile.as_deref(), &reuse, &opts).map_err(Failure::slurm)?;
                for (id, level, n) in &r.arrays {
                    eprintln!("submitted job array {id}: level {level}, {n} cells");
                }
                if let Some(id) = &r.finalize {
                    eprintln!("submitted job {id}: tables, manifest and report after the arrays");
                }
                eprintln!(
                    "{}: {} cells ({} finished ({} copied from other archives), {} already queued or running, {} submitted)",
                    out.display(),
                    r.total,
                    r.finished,
                    r.copied,
                    r.already_queued,
                    r.arrays.iter().map(|a| a.2).sum::<usize>()
                );
                if r.finalize.is_none() {
                    // Nothing left to run: the tables and report now.
                    finalize(&Archive::new(&out), registry)?;
                }
                return Ok(ExitCode::SUCCESS);
            }
            let opts = RunOptions { out: out.clone(), jobs, compute, reuse };
            let summary = engine::run(&s, &p, registry, &opts).map_err(Failure::archive)?;
            eprintln!(
                "{}: {} cells ({} run, {} evaluated with reused weights, {} already finished ({} copied from other archives), {} failed, {} skipped; {} rebuilt) in {:.1} s",
                out.display(),
                summary.total,
                summary.ran,
                summary.reused,
                summary.cached,
                summary.imported,
                summary.failed.len(),
                summary.skipped.len(),
                summary.rebuilt.len(),
                summary.seconds
            );
            if !no_report {
                let files = report::write(&Archive::new(&out), &report_dir, registry, force)
                    .map_err(Failure::archive)?;
                eprintln!("report: {} files in {}", files.len(), report_dir.display());
            }
            for (what, id, reason) in &summary.failed {
                eprintln!("failed: {what} [{id}]: {reason}");
            }
            for (what, id, reason) in &summary.skipped {
                eprintln!("skipped: {what} [{id}]: {reason}");
            }
            if summary.failed.is_empty() && summary.skipped.is_empty() {
                Ok(ExitCode::SUCCESS)
            } else {
                Ok(ExitCode::from(1))
            }
        }
        Command::Report { archive, out, force } => {
            let out = out.unwrap_or_else(|| default_report_dir(&archive));
            let files =
                report::write(&Archive::new(&archive), &out, registry, force).map_err(Failure::archive)?;
            for f in files {
                println!("{}", f.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare { a, b, json } => {
            let c = compare::compare(&Archive::new(&a), &Archive::new(&b)).map_err(Failure::archive)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&c).expect("comparisons serialise"));
            } else {
                print!("{}", c.text());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Tasks { command } => tasks_command(command),
        Command::StepCost { profile, batch, steps, backend, threads } => {
            for (flag, v) in [("--batch", batch), ("--steps", Some(steps)), ("--threads", threads)] {
                if v == Some(0) {
                    return Err(Failure::input(format!("{flag} must be at least 1")));
                }
            }
            let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
            let threads = threads.unwrap_or(cpus);
            let compute = Compute::new(backend, threads).map_err(Failure::input)?;
            let cost = crate::suites::panda::model::step_cost(&profile, batch, steps, &compute)
                .map_err(Failure::input)?;
            println!("{}", serde_json::to_string_pretty(&cost).expect("serialises"));
            Ok(ExitCode::SUCCESS)
        }
        Command::Cell { archive, id } => {
            let a = Archive::new(&archive);
            let sub = slurm::read_submission(&a).map_err(|e| {
                Failure::input(format!("{e} (not an archive that `run --launcher slurm` prepared)"))
            })?;
            let (_, p) = slurm::replan(&sub, registry).map_err(Failure::slurm)?;
            let cell = p
                .cell(&id)
                .ok_or_else(|| Failure::input(format!("{}: no cell {id} in its plan", archive.display())))?;
            let _lock = slurm::lock_cell(&a, &id).map_err(Failure::slurm)?;
            let threads = std::env::var("SLURM_CPUS_PER_TASK")
                .ok()
                .and_then(|t| t.parse().ok())
                .unwrap_or(sub.cpus_per_task)
                .max(1);
            let backend =
                <Backend as clap::ValueEnum>::from_str(&sub.backend, true).map_err(Failure::input)?;
            let compute = Compute::new(backend, threads).map_err(Failure::input)?;
            let t0 = std::time::Instant::now();
            let what = engine::describe(cell);
            match engine::run_single(&a, &p, registry, cell, &compute) {
                engine::Outcome::Cached => {
                    eprintln!("{what}: already finished");
                    Ok(ExitCode::SUCCESS)
                }
                engine::Outcome::Rebuilt(how) => {
                    eprintln!("{how}: {what} [{id}]");
                    Ok(ExitCode::SUCCESS)
                }
                engine::Outcome::Ran | engine::Outcome::Reused => {
                    eprintln!("ok: {what} [{id}] ({:.1} s)", t0.elapsed().as_secs_f64());
                    Ok(ExitCode::SUCCESS)
                }
                engine::Outcome::Failed(r) => {
                    eprintln!("failed: {what} [{id}]: {r}");
                    Ok(ExitCode::from(1))
                }
                engine::Outcome::Skipped(r) => {
                    eprintln!("skipped: {what} [{id}]: {r}");
                    Ok(ExitCode::from(1))
                }
                engine::Outcome::Disk(e) => Err(Failure::archive(e)),
            }
        }
        Command::Finalize { archive } => finalize(&Archive::new(&archive), registry),
        Command::Status { archive, json } => {
            let a = Archive::new(&archive);
            let cells = if a.manifest_path().is_file() || a.root.join("slurm/submission.json").is_file() {
                slurm::status(&a, registry).map_err(Failure::slurm)?
            } else if a.root.join("cells").is_dir() {
                // No manifest yet (a run interrupted before it wrote one): what the cell
                // folders say.
                cells_without_manifest(&a)
            } else {
                return Err(Failure::input(format!(
                    "{}: not an archive (no manifest.json, no cells/, and no Slurm submission)",
                    archive.display()
                )));
            };
            let mut counts: std::collections::BTreeMap<&str, usize> = Default::default();
            for c in &cells {
                *counts.entry(c.state.as_str()).or_default() += 1;
            }
            if json {
                let v = serde_json::json!({ "archive": archive.display().to_string(), "counts": counts, "cells": cells });
                println!("{}", serde_json::to_string_pretty(&v).expect("serialises"));
            } else {
                let w = cells.iter().map(|c| c.cell.chars().count()).max().unwrap_or(4);
                for c in &cells {
                    println!(
                        "{}  {:<w$}  {:<8}  {:<10}  {}",
                        c.id,
                        c.cell,
                        c.state,
                        c.job.as_deref().unwrap_or("-"),
                        c.reason.as_deref().unwrap_or("")
                    );
                }
                let line: Vec<String> = ["finished", "failed", "running", "queued", "missing"]
                    .iter()
                    .map(|s| format!("{} {s}", counts.get(s).copied().unwrap_or(0)))
                    .collect();
                println!("{}: {}", archive.display(), line.join(", "));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Render { archive, cell, task, episode, out, every, frames, backend, clouds } => {
            let picture = crate::suites::panda::rollout::Picture::for_path(&out, every, frames)
                .map_err(Failure::input)?;
            render(registry, &archive, (&cell, &task, episode), &out, picture, backend, clouds)
        }
        Command::Prune { archive, keep_checkpoints } => {
            let a = Archive::new(&archive);
            let before = crate::core::archive::dir_bytes(&a.root);
            let p = a.prune(keep_checkpoints).map_err(Failure::archive)?;
            println!(
                "{}: {} files pruned ({} bytes), {} of {} bytes left ({:.1}%){}",
                archive.display(),
                p.files,
                p.bytes,
                p.left,
                before,
                100.0 * p.left as f64 / before.max(1) as f64,
                match p.kept_weights {
                    0 => String::new(),
                    n => format!("; kept the weights of {n} finished cells that unfinished ones read"),
                }
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Verify { archive } => {
            let a = Archive::new(&archive);
            let problems = match a.verify() {
                Ok(p) => p,
                Err(ArchiveError::NotAnArchive { .. }) if a.root.join("cells").is_dir() => {
                    let (n, problems) = a.verify_cells();
                    if problems.is_empty() {
                        println!(
                            "{}: ok so far: no manifest.json yet (a run interrupted or still running); {n} finished cells match their records",
                            archive.display()
                        );
                        return Ok(ExitCode::SUCCESS);
                    }
                    problems
                }
                Err(e) => return Err(Failure::archive(e)),
            };
            if problems.is_empty() {
                let m = a.read_manifest().map_err(Failure::archive)?;
                let light = if m.pruned.is_empty() {
                    String::new()
                } else {
                    format!(" (light: {} files pruned, as recorded)", m.pruned.len())
                };
                println!("{}: ok{light}", archive.display());
                Ok(ExitCode::SUCCESS)
            } else {
                for p in problems {
                    println!("{p}");
                }
                Ok(ExitCode::from(1))
            }
        }
    }
}

/// The state of each cell folder of an archive that has no manifest: finished (its record
/// checks), failed (its `failed.json`), or begun and not finished (`missing`).
fn cells_without_manifest(a: &Archive) -> Vec<slurm::CellStatus> {
    let mut ids: Vec<String> = std::fs::read_dir(a.root.join("cells"))
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with('.'))
        .collect();
    ids.sort();
    let none = std::collections::BTreeMap::new();
    ids.into_iter()
        .map(|id| {
            let dir = a.cell(&id);
            let label = crate::core::archive::read_json::<serde_json::Value>(&dir.path("cell.json"))
                .ok()
                .and_then(|v| {
                    v.get("label").or_else(|| v.get("method")).and_then(|m| m.as_str()).map(str::to_string)
                })
                .unwrap_or_else(|| "?".into());
            let (state, reason) = if dir.is_done() {
                match a.check_cell(&id, None, &none, false) {
                    Ok(_) => ("finished", None),
                    Err(why) => ("failed", Some(format!("its record does not check: {why}"))),
                }
            } else if let Some(f) = dir.read_failure() {
                ("failed", Some(format!("{}: {}", f.status, f.reason)))
            } else {
                ("missing", Some("begun, not finished".to_string()))
            };
            slurm::CellStatus { id, cell: label, state: state.into(), reason, job: None }
        })
        .collect()
}

/// The plan as a table: one line per cell with its status against the archive `out`
/// (`done` there, `copy <archive>` when a sibling archive has it finished, else `run`); the
/// task list is last, since a student's is long.
/// A finished cell of a light archive whose pruned artifacts a cell to run needs shows as
/// `rebuild` (`rebuild`), and comes before them.
pub fn render_plan(
    p: &plan::Plan,
    registry: &Registry,
    out: &Path,
    copy: &std::collections::BTreeMap<String, PathBuf>,
    rebuild: &std::collections::BTreeSet<String>,
) -> String {
    let here = Archive::new(out);
    let mut s = format!(
        "spec {} ({} suite): {} cells; status against {}\n",
        p.spec,
        p.suite,
        p.cells.len(),
        out.display()
    );
    let suite = registry.get(p.suite);
    let rows: Vec<[String; 8]> = p
        .cells
        .iter()
        .map(|c| {
            let mut method = c.job.label();
            if !c.aliases.is_empty() {
                method.push_str(&format!(" (= {})", c.aliases.join(", ")));
            }
            let status = if rebuild.contains(&c.id) {
                "rebuild".to_string()
            } else if here.cell(&c.id).is_done() {
                "done".to_string()
            } else if let Some(src) = copy.get(&c.id) {
                format!("copy {}", src.display())
            } else {
                "run".to_string()
            };
            [
                c.id.clone(),
                method,
                c.seed.map(|s| s.to_string()).unwrap_or_else(|| "-".into()),
                if c.variant_label.is_empty() { "-".into() } else { c.variant_label.clone() },
                suite.and_then(|x| x.budget(c)).unwrap_or_else(|| "-".into()),
                c.dependencies.len().to_string(),
                status,
                c.task_names().replace(',', ", "),
            ]
        })
        .collect();
    let header = ["cell", "method", "seed", "variant", "steps", "deps", "status", "tasks"].map(String::from);
    let width: Vec<usize> = (0..8)
        .map(|i| rows.iter().chain([&header]).map(|r| r[i].chars().count()).max().unwrap_or(0))
        .collect();
    for r in std::iter::once(&header).chain(&rows) {
        let line: Vec<String> = r
            .iter()
            .enumerate()
            .map(|(i, v)| if i == 7 { v.clone() } else { format!("{v:<w$}", w = width[i]) })
            .collect();
        s.push_str(line.join("  ").trim_end());
        s.push('\n');
    }
    let (done, copied) = (
        rows.iter().filter(|r| r[6] == "done").count(),
        rows.iter().filter(|r| r[6].starts_with("copy")).count(),
    );
    let rebuilt = rows.iter().filter(|r| r[6] == "rebuild").count();
    s.push_str(&format!(
        "{done} done, {copied} to copy, {} to run{}\n",
        rows.len() - done - copied - rebuilt,
        if rebuilt > 0 {
            format!(", {rebuilt} to rebuild (done, their pruned artifacts computed again)")
        } else {
            String::new()
        }
    ));
    for n in &p.notes {
        s.push_str(&format!("note: {n}\n"));
    }
    s
}

fn find_task(name: &str) -> Result<&'static dyn tasks::suite::Task, Failure> {
    tasks::suite::find(name).map_err(Failure::input)
}

fn pool(jobs: Option<usize>) -> Result<rayon::ThreadPool, Failure> {
    if jobs == Some(0) {
        return Err(Failure::input("--jobs must be at least 1"));
    }
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(j) = jobs {
        b = b.num_threads(j);
    }
    b.build().map_err(|e| Failure { code: 1, message: format!("cannot start the worker threads: {e}") })
}

fn cloud_config(&CloudArgs { points, resolution }: &CloudArgs) -> Result<tasks::sim::CloudConfig, Failure> {
    if points == 0 {
        return Err(Failure::input("--points must be at least 1"));
    }
    if !(8..=1024).contains(&resolution) {
        return Err(Failure::input(format!("--resolution must be between 8 and 1024, got {resolution}")));
    }
    Ok(tasks::sim::CloudConfig { points, resolution, ..Default::default() })
}

/// Says that MuJoCo's renderer did not open and the clouds were drawn instead.
fn say_fallback(why: Option<String>) {
    if let Some(why) = why {
        eprintln!("MuJoCo's renderer is not available here ({why}): drawing the observation clouds");
    }
}

/// "success in 41 control steps", "failure after 200 control steps".
fn outcome(success: bool, steps: usize) -> String {
    if success {
        format!("success in {steps} control steps")
    } else {
        format!("failure after {steps} control steps")
    }
}

/// `render`: the cell from the archive's plan, its weights (checked against their record),
/// the episode simulated again and drawn.
fn render(
    registry: &Registry,
    archive: &Path,
    (id, task, episode): (&str, &str, u64),
    out: &Path,
    picture: crate::suites::panda::rollout::Picture,
    backend: Backend,
    clouds: bool,
) -> Result<ExitCode, Failure> {
    use crate::suites::panda::{model, rollout};
    let a = Archive::new(archive);
    let m = a.open_verified().map_err(Failure::archive)?;
    let (_, p) = slurm::replan(&slurm::Submission::of_manifest(&m), registry).map_err(Failure::slurm)?;
    let cell = p
        .cell(id)
        .ok_or_else(|| Failure::input(format!("{}: no cell {id} in its plan", archive.display())))?;
    if cell.suite != "panda" || cell.is_data() {
        return Err(Failure::input(format!("{id} is not a Panda model cell: {}", engine::describe(cell))));
    }
    let n = cell.full_settings.count("eval_episodes") as u64;
    if episode >= n {
        return Err(Failure::input(format!(
            "--episode {episode}: the cell evaluated episodes 0 to {}",
            n - 1
        )));
    }
    let trained = a.read_trained(&cell.train_id).map_err(Failure::input)?.ok_or_else(|| {
        Failure::input(format!(
            "{}: the weights of {id} (models/{}.safetensors) are not there; a light archive keeps none, run its spec again",
            archive.display(),
            cell.train_id
        ))
    })?;
    let compute = Compute::new(backend, 1).map_err(Failure::input)?;
    let run = model::rerun_episode(cell, &trained.checkpoint, task, episode, &compute)
        .map_err(|e| Failure { code: 1, message: e.to_string() })?;
    let recorded = rollout::recorded(&a, id, task, episode).map_err(Failure::archive)?;
    eprintln!(
        "{} on {task}, episode {episode}: {} (recorded: {})",
        cell.job.label(),
        outcome(run.record.success, run.record.steps),
        recorded.map_or("none".into(), |(ok, steps)| outcome(ok, steps as usize))
    );
    let d = rollout::Drawn {
        seed: run.record.seed,
        index: episode,
        success: run.record.success,
        states: &run.states,
    };
    let title = format!("{}: {task}, episode {episode}", cell.job.label());
    let cfg = crate::suites::panda::cloud_config(&cell.full_settings);
    let t = tasks::suite::find(task).map_err(Failure::input)?;
    let (bytes, fallback) = rollout::draw(t, &title, &d, picture, &cfg, !clouds)
        .map_err(|e| Failure { code: 1, message: e.to_string() })?;
    say_fallback(fallback);
    write_out(out, &bytes)?;
    eprintln!("wrote {}", out.display());
    Ok(ExitCode::SUCCESS)
}

fn write_out(path: &Path, bytes: &[u8]) -> Result<(), Failure> {
    crate::core::archive::atomic_write(path, bytes).map_err(Failure::archive)
}

fn tasks_command(command: TasksCommand) -> Result<ExitCode, Failure> {
    use tasks::suite;
    match command {
        TasksCommand::List { json } => {
            if json {
                let rows: Vec<serde_json::Value> = suite::TASKS
                    .iter()
                    .map(|t| {
                        serde_json::json!({
                            "task": t.name(),
                            "holds": t.holds(),
                            "success": t.success_condition(),
                            "max_steps": t.max_steps(),
                            "yaw_range": t.spawn().yaw,
                        })
                    })
                    .collect();
                println!("{}", serde_json::to_string_pretty(&rows).expect("json"));
            } else {
                for t in suite::TASKS {
                    println!("{}\n  holds:   {}\n  success: {}", t.name(), t.holds(), t.success_condition());
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        TasksCommand::Show { task, seed, out } => {
            let t = find_task(&task)?;
            let xml = panda::scene_xml(t, seed).map_err(|e| Failure { code: 1, message: e.to_string() })?;
            write_out(&out, xml.as_bytes())?;
            eprintln!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        TasksCommand::Check { tasks: names, episodes, seed, policy, json, jobs } => {
            for p in &policy {
                suite::policy::known(p).map_err(Failure::input)?;
            }
            if episodes == 0 {
                return Err(Failure::input("--episodes must be at least 1"));
            }
            let list: Vec<&'static dyn suite::Task> = if names.is_empty() {
                suite::TASKS.to_vec()
            } else {
                names.iter().map(|n| find_task(n)).collect::<Result<_, _>>()?
            };
            let pool = pool(jobs)?;
            let mut rows = Vec::new();
            for (t, p) in list.iter().flat_map(|t| policy.iter().map(move |p| (*t, p))) {
                let mut pol =
                    suite::policy::scripted(p, t).map_err(|message| Failure { code: 1, message })?;
                let r = pool
                    .install(|| suite::check(t, episodes, seed, pol.as_mut()))
                    .map_err(|e| Failure { code: 1, message: format!("{}: {e}", t.name()) })?;
                if !json {
                    eprint!(
                        "{}",
                        panda::check_table(std::slice::from_ref(&r))
                            .lines()
                            .nth(1)
                            .map(|l| format!("{l}\n"))
                            .unwrap_or_default()
                    );
                }
                rows.push(r);
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&rows).expect("json"));
            } else {
                print!("{}", panda::check_table(&rows));
            }
            Ok(ExitCode::SUCCESS)
        }
        TasksCommand::Snapshot { task, seed, out, cloud } => {
            let t = find_task(&task)?;
            let cfg = cloud_config(&cloud)?;
            let png = panda::snapshot_png(t, seed, &cfg, (480, 380))
                .map_err(|e| Failure { code: 1, message: e.to_string() })?;
            write_out(&out, &png)?;
            eprintln!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        TasksCommand::Render { task, seed, out, every, frames, clouds, cloud } => {
            use crate::suites::panda::rollout;
            let t = find_task(&task)?;
            let cfg = cloud_config(&cloud)?;
            let picture = rollout::Picture::for_path(&out, every, frames).map_err(Failure::input)?;
            let drawing = || -> Result<Vec<u8>, panda::FilesError> {
                let run = rollout::scripted_episode(t, seed)?;
                let d = rollout::Drawn { seed, index: 0, success: run.record.success, states: &run.states };
                eprintln!(
                    "{task} seed {seed}, scripted expert: {}",
                    outcome(run.record.success, run.record.steps)
                );
                let (bytes, fallback) = rollout::draw(
                    t,
                    &format!("scripted expert: {task}, seed {seed}"),
                    &d,
                    picture,
                    &cfg,
                    !clouds,
                )?;
                say_fallback(fallback);
                Ok(bytes)
            };
            let bytes = drawing().map_err(|e| Failure { code: 1, message: e.to_string() })?;
            write_out(&out, &bytes)?;
            eprintln!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        TasksCommand::Demos { task, n, validation, seed, out, cloud, jobs } => {
            let t = find_task(&task)?;
            if n == 0 {
                return Err(Failure::input("--n must be at least 1"));
            }
            let cfg = tasks::suite::demos::DemoConfig { n, validation, seed, cloud: cloud_config(&cloud)? };
            let pool = pool(jobs)?;
            let bar = indicatif::ProgressBar::new((n + validation) as u64);
            let t0 = std::time::Instant::now();
            let set = pool
                .install(|| tasks::suite::demos::collect(t, &cfg, &|k| bar.inc(k)))
                .map_err(|e| Failure { code: 1, message: e.to_string() })?;
            bar.finish_and_clear();
            panda::write_demos(&out, &set).map_err(|e| Failure { code: 1, message: e.to_string() })?;
            let steps: usize = set.episodes.iter().map(|e| e.steps.len()).sum();
            eprintln!(
                "{}: kept {} demos ({steps} steps), {} failed attempts, {:.1} s -> {}",
                t.name(),
                set.episodes.len(),
                set.failed.len(),
                t0.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
