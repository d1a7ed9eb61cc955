//! The command line: raw flags (clap, no I/O), then each command resolves its inputs and
//! calls the library. Exit codes: 0 ok, 1 some cells failed (or an archive does not verify),
//! 2 bad input (a spec, a path, a flag).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::archive::Archive;
use crate::engine::{self, RunOptions};
use crate::{compare, plan, report, spec};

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
    },
    /// Train and evaluate every cell of a spec (finished cells are skipped), write the
    /// archive, then the report.
    Run {
        spec: PathBuf,
        /// Archive folder [default: results/<spec name>]
        #[arg(long)]
        out: Option<PathBuf>,
        /// Cells trained at once [default: all cores]
        #[arg(long)]
        jobs: Option<usize>,
        /// Do not write the report after the run.
        #[arg(long)]
        no_report: bool,
    },
    /// Regenerate tables and figures from an archive.
    Report {
        archive: PathBuf,
        /// Output folder [default: reports/<archive name>]
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Compare two archives cell by cell and metric by metric.
    Compare { a: PathBuf, b: PathBuf },
    /// Check an archive's tables against the checksums in its manifest.
    Verify { archive: PathBuf },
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
}

pub fn main_with(cli: Cli) -> ExitCode {
    match dispatch(cli) {
        Ok(code) => code,
        Err(f) => {
            eprintln!("error: {}", f.message);
            ExitCode::from(f.code)
        }
    }
}

fn load_spec(path: &Path) -> Result<spec::Spec, Failure> {
    spec::load(path).map_err(Failure::input)
}

fn default_report_dir(archive: &Path) -> PathBuf {
    let name = archive
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "archive".into());
    PathBuf::from("reports").join(name)
}

fn dispatch(cli: Cli) -> Result<ExitCode, Failure> {
    match cli.command {
        Command::Validate { spec } => {
            let s = load_spec(&spec)?;
            let p = plan::plan(&s);
            println!("{}: ok ({} cells)", spec.display(), p.cells.len());
            Ok(ExitCode::SUCCESS)
        }
        Command::Plan { spec, json } => {
            let s = load_spec(&spec)?;
            let p = plan::plan(&s);
            if json {
                println!("{}", serde_json::to_string_pretty(&p).expect("plans serialise"));
            } else {
                print!("{}", render_plan(&p));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Run { spec, out, jobs, no_report } => {
            let s = load_spec(&spec)?;
            if jobs == Some(0) {
                return Err(Failure::input("--jobs must be at least 1"));
            }
            let p = plan::plan(&s);
            let out = out.unwrap_or_else(|| PathBuf::from("results").join(&s.name));
            let jobs =
                jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
            let summary =
                engine::run(&s, &p, &RunOptions { out: out.clone(), jobs }).map_err(Failure::input)?;
            eprintln!(
                "{}: {} cells ({} trained, {} evaluated with reused weights, {} already finished, {} failed) in {:.1} s",
                out.display(),
                summary.total,
                summary.trained,
                summary.reused,
                summary.cached,
                summary.failed.len(),
                summary.seconds
            );
            if !no_report {
                let dir = default_report_dir(&out);
                let files = report::write(&Archive::new(&out), &dir).map_err(Failure::input)?;
                eprintln!("report: {} files in {}", files.len(), dir.display());
            }
            if summary.failed.is_empty() {
                Ok(ExitCode::SUCCESS)
            } else {
                for (what, id, reason) in &summary.failed {
                    eprintln!("failed: {what} [{id}]: {reason}");
                }
                Ok(ExitCode::from(1))
            }
        }
        Command::Report { archive, out } => {
            let out = out.unwrap_or_else(|| default_report_dir(&archive));
            let files = report::write(&Archive::new(&archive), &out).map_err(Failure::input)?;
            for f in files {
                println!("{}", f.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare { a, b } => {
            let text = compare::compare(&Archive::new(&a), &Archive::new(&b)).map_err(Failure::input)?;
            print!("{text}");
            Ok(ExitCode::SUCCESS)
        }
        Command::Verify { archive } => {
            let problems = Archive::new(&archive).verify().map_err(Failure::input)?;
            if problems.is_empty() {
                println!("{}: ok", archive.display());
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

/// The plan as a table for people.
pub fn render_plan(p: &plan::Plan) -> String {
    let mut s = format!("spec {}: {} cells\n", p.spec, p.cells.len());
    s.push_str(&format!(
        "{:<16}  {:<22} {:<10} {:>4}  {:<10} deps\n",
        "cell", "method", "tasks", "seed", "variant"
    ));
    for c in &p.cells {
        let mut method = c.method.label();
        if !c.aliases.is_empty() {
            method.push_str(&format!(" (= {})", c.aliases.join(", ")));
        }
        s.push_str(&format!(
            "{:<16}  {:<22} {:<10} {:>4}  {:<10} {}\n",
            c.id,
            method,
            c.task_names(),
            c.seed,
            if c.variant_label.is_empty() { "-" } else { &c.variant_label },
            if c.deps.is_empty() { "-".to_string() } else { c.deps.join(",") }
        ));
    }
    for n in &p.notes {
        s.push_str(&format!("note: {n}\n"));
    }
    s
}
