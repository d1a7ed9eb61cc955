//! `validate`, `plan`, `run` and `settings`: a sweep from its spec to its archive.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::{Failure, Launcher, SlurmArgs, default_report_dir, load_spec};
use crate::core::archive::Archive;
use crate::core::engine::{self, RunOptions};
use crate::core::suite::Registry;
use crate::core::{plan, report, slurm, spec};
use crate::learn::{Backend, Compute};

/// `run`'s flags.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    pub spec: PathBuf,
    /// Archive folder [default: results/<spec name>]
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Cells run at once [default: all cores]
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Do not write the report after the run.
    #[arg(long)]
    pub no_report: bool,
    /// Report folder [default: reports/<name> beside the results/ folder that holds
    /// the archive, else beside the archive]
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Write into an --out that holds another spec's or suite's archive (its tables are
    /// replaced), and over a report folder of another archive.
    #[arg(long)]
    pub force: bool,
    /// Which burn backend runs the networks (libtorch ones: see docs/backends.md)
    #[arg(long, value_enum, default_value_t = Backend::Flex)]
    pub backend: Backend,
    /// Run at this profile instead of the spec's own (cpu, paper, smoke, ...).
    #[arg(long)]
    pub profile: Option<String>,
    /// Copy finished cells with the same id from this archive instead of running them
    /// (repeatable) [default: every archive beside --out, e.g. results/*].
    #[arg(long)]
    pub reuse: Vec<PathBuf>,
    /// Copy no cell from other archives.
    #[arg(long, conflicts_with = "reuse")]
    pub no_reuse: bool,
    /// Run nothing: write the tables, manifest and report from the cells finished so far,
    /// here or (copied, as a run does) beside it; the unfinished cells show as not run.
    #[arg(long)]
    pub tables_only: bool,
    /// Where the cells run: this machine's thread pool, or Slurm job arrays (one per
    /// dependency level) over the same archive, which must be on a shared file system.
    #[arg(long, value_enum, default_value_t = Launcher::Local)]
    pub launcher: Launcher,
    #[command(flatten)]
    pub slurm: SlurmArgs,
}

pub(super) fn validate(spec: &Path, registry: &Registry) -> Result<ExitCode, Failure> {
    let s = load_spec(spec, registry, None)?;
    let p = registry.plan(&s);
    println!("{}: ok ({} cells)", spec.display(), p.cells.len());
    Ok(ExitCode::SUCCESS)
}

pub(super) fn settings(registry: &Registry) -> Result<ExitCode, Failure> {
    print!("{}", registry.settings_reference());
    Ok(ExitCode::SUCCESS)
}

pub(super) fn plan(
    spec: &Path,
    json: bool,
    profile: Option<&str>,
    out: Option<PathBuf>,
    registry: &Registry,
) -> Result<ExitCode, Failure> {
    let s = load_spec(spec, registry, profile)?;
    let p = registry.plan(&s);
    if json {
        println!("{}", serde_json::to_string_pretty(&p).expect("plans serialise"));
    } else {
        let out = out.unwrap_or_else(|| PathBuf::from("results").join(&s.name));
        let copy = engine::borrowable(&p, &out, &engine::default_sources(&out), true);
        let here = Archive::new(&out);
        let to_run = p
            .cells
            .iter()
            .filter(|c| !here.cell(&c.id).is_done() && !copy.contains_key(&c.id))
            .map(|c| c.id.clone())
            .collect();
        // A light copy that lacks its artifacts is rebuilt as this archive's own would be.
        let lacking: std::collections::BTreeSet<String> =
            copy.iter().filter(|(_, b)| b.lacks_artifacts).map(|(id, _)| id.clone()).collect();
        let rebuild = engine::rebuilds_lacking(&here, &p, &to_run, &lacking);
        print!("{}", render_plan(&p, &out, &copy, &rebuild));
    }
    Ok(ExitCode::SUCCESS)
}

/// What every way of running a spec resolves first: the spec and plan, the archive and
/// report folders (refused before anything runs when they hold another's), the network's
/// threads and the archives to copy finished cells from.
struct Prepared {
    spec: spec::Spec,
    plan: plan::Plan,
    out: PathBuf,
    report_dir: PathBuf,
    jobs: usize,
    compute: Compute,
    reuse: Vec<PathBuf>,
}

fn prepare(a: &RunArgs, registry: &Registry) -> Result<Prepared, Failure> {
    if a.jobs == Some(0) {
        return Err(Failure::input("--jobs must be at least 1"));
    }
    // The revision every cell of this run records is the one it starts from.
    let _ = crate::core::provenance::revision();
    let s = load_spec(&a.spec, registry, a.profile.as_deref())?;
    let p = registry.plan(&s);
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from("results").join(&s.name));
    // Refused before anything runs: another spec's archive in --out, another archive's
    // report where this one's would go.
    Archive::new(&out).check_owner(p.suite, &s.name, a.force).map_err(Failure::archive)?;
    let report_dir = a.report.clone().unwrap_or_else(|| default_report_dir(&out));
    if !a.no_report {
        report::check_target(&report_dir, p.suite, &s.name, a.force).map_err(Failure::archive)?;
    }
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let jobs = a.jobs.unwrap_or(cpus);
    let compute = Compute::new(a.backend, (cpus / jobs).max(1)).map_err(Failure::input)?;
    let reuse = match (a.no_reuse, a.reuse.is_empty()) {
        (true, _) => Vec::new(),
        (false, true) => engine::default_sources(&out),
        (false, false) => {
            if let Some(bad) = a.reuse.iter().find(|r| !r.join("cells").is_dir()) {
                return Err(Failure::input(format!(
                    "--reuse {}: not an archive (no cells/ folder)",
                    bad.display()
                )));
            }
            a.reuse.clone()
        }
    };
    Ok(Prepared { spec: s, plan: p, out, report_dir, jobs, compute, reuse })
}

pub(super) fn run(args: RunArgs, registry: &Registry) -> Result<ExitCode, Failure> {
    let prep = prepare(&args, registry)?;
    if args.tables_only {
        return tables_only(&args, &prep, registry);
    }
    if args.launcher == Launcher::Slurm {
        return submit(&args.slurm, args.backend, args.profile.as_deref(), prep, registry);
    }
    run_local(&args, prep, registry)
}

/// `run --tables-only`: the tables, manifest and report of the cells finished so far.
fn tables_only(args: &RunArgs, prep: &Prepared, registry: &Registry) -> Result<ExitCode, Failure> {
    let Prepared { spec: s, plan: p, out, report_dir, reuse, .. } = prep;
    let a = Archive::new(out);
    let suite = registry.get(p.suite).expect("a plan's suite is registered");
    let sources =
        if args.no_reuse || !reuse.is_empty() { reuse.clone() } else { engine::default_sources(out) };
    let m = {
        let _lock = a.lock().map_err(Failure::archive)?;
        // Checking and copying finished cells (from sibling archives) is not running them.
        engine::prepare(&a, s, p, suite, &sources).map_err(Failure::archive)?;
        a.read_manifest().map_err(Failure::archive)?
    };
    eprintln!(
        "{}: tables of {} cells written ({} not finished)",
        out.display(),
        p.cells.len(),
        m.failed.len() + m.skipped.len()
    );
    if !args.no_report {
        let files = report::write(&a, report_dir, registry, args.force).map_err(Failure::archive)?;
        eprintln!("report: {} files in {}", files.len(), report_dir.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// `run --launcher slurm`: one job array per dependency level, then the finalize job.
fn submit(
    sargs: &SlurmArgs,
    backend: Backend,
    profile: Option<&str>,
    prep: Prepared,
    registry: &Registry,
) -> Result<ExitCode, Failure> {
    if sargs.max_parallel == Some(0) || sargs.cpus_per_task == 0 {
        return Err(Failure::input("--max-parallel and --cpus-per-task must be at least 1"));
    }
    let Prepared { spec: s, plan: p, out, report_dir, reuse, .. } = prep;
    let report_dir = std::path::absolute(&report_dir).unwrap_or(report_dir);
    let opts = slurm::SlurmOptions {
        partition: sargs.partition.clone(),
        max_parallel: sargs.max_parallel,
        time: sargs.time.clone(),
        mem: sargs.mem.clone(),
        cpus_per_task: sargs.cpus_per_task,
        sbatch_args: sargs.sbatch_arg.clone(),
        backend: backend.name().to_string(),
        report_dir,
    };
    let r = slurm::submit(&s, &p, &out, profile, &reuse, &opts).map_err(Failure::slurm)?;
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
        super::cluster::finalize(&Archive::new(&out), registry)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// `run` on this machine's pool, then the report.
fn run_local(args: &RunArgs, prep: Prepared, registry: &Registry) -> Result<ExitCode, Failure> {
    let Prepared { spec: s, plan: p, out, report_dir, jobs, compute, reuse } = prep;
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
    if !args.no_report {
        let files = report::write(&Archive::new(&out), &report_dir, registry, args.force)
            .map_err(Failure::archive)?;
        eprintln!("report: {} files in {}", files.len(), report_dir.display());
    }
    for (what, id, reason) in &summary.failed {
        eprintln!("failed: {what} [{id}]: {reason}");
    }
    for (what, id, reason) in &summary.skipped {
        eprintln!("skipped: {what} [{id}]: {reason}");
    }
    Ok(if summary.failed.is_empty() && summary.skipped.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// The plan as a table: one line per cell with its status against the archive `out`
/// (`done` there, `copy <archive>` when a sibling archive has it finished, else `run`); the
/// task list is last, since a student's is long.
/// A finished cell of a light archive whose pruned artifacts a cell to run needs shows as
/// `rebuild` (`rebuild`), and comes before them.
pub fn render_plan(
    p: &plan::Plan,
    out: &Path,
    copy: &std::collections::BTreeMap<String, engine::Borrowed>,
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
    let rows: Vec<[String; 8]> = p
        .cells
        .iter()
        .map(|c| {
            let mut method = c.job.label();
            if !c.aliases.is_empty() {
                method.push_str(&format!(" (= {})", c.aliases.join(", ")));
            }
            let status = if let Some(b) = copy.get(&c.id) {
                match (b.light, rebuild.contains(&c.id)) {
                    (false, _) => format!("copy {}", b.from.display()),
                    (true, false) => format!("copy light {}", b.from.display()),
                    (true, true) => format!("copy light {}, rebuild", b.from.display()),
                }
            } else if rebuild.contains(&c.id) {
                "rebuild".to_string()
            } else if here.cell(&c.id).is_done() {
                "done".to_string()
            } else {
                "run".to_string()
            };
            [
                c.id.clone(),
                method,
                c.seed.map(|s| s.to_string()).unwrap_or_else(|| "-".into()),
                if c.variant_label.is_empty() { "-".into() } else { c.variant_label.clone() },
                c.learning.as_ref().map(|l| l.budget.label()).unwrap_or_else(|| "-".into()),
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
    // Of the cells to rebuild, those not also copied (a light copy rebuilt is counted as a copy).
    let rebuilt = rows.iter().filter(|r| r[6] == "rebuild").count();
    let light = copy.values().filter(|b| b.light).count();
    s.push_str(&format!(
        "{done} done, {copied} to copy{}, {} to run{}\n",
        if light > 0 {
            format!(" ({light} light: their source pruned their artifacts)")
        } else {
            String::new()
        },
        rows.len() - done - copied - rebuilt,
        if !rebuild.is_empty() {
            format!(", {} to rebuild (done, their pruned artifacts computed again)", rebuild.len())
        } else {
            String::new()
        }
    ));
    for n in &p.notes {
        s.push_str(&format!("note: {n}\n"));
    }
    s
}
