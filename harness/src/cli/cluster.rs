//! `cell`, `finalize` and `status`: what a Slurm submission's jobs run, and what its
//! archive holds so far.

use std::path::Path;
use std::process::ExitCode;

use super::Failure;
use crate::core::archive::Archive;
use crate::core::suite::Registry;
use crate::core::{engine, report, slurm};
use crate::learn::{Backend, Compute};

/// `cell`: one cell of a prepared archive, as its Slurm array task runs it.
pub(super) fn cell(archive: &Path, id: &str, registry: &Registry) -> Result<ExitCode, Failure> {
    let a = Archive::new(archive);
    let sub = slurm::read_submission(&a)
        .map_err(|e| Failure::input(format!("{e} (not an archive that `run --launcher slurm` prepared)")))?;
    let (_, p) = slurm::replan(&sub, registry).map_err(Failure::slurm)?;
    let cell = p
        .cell(id)
        .ok_or_else(|| Failure::input(format!("{}: no cell {id} in its plan", archive.display())))?;
    let _lock = slurm::lock_cell(&a, id).map_err(Failure::slurm)?;
    let threads = std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(sub.cpus_per_task)
        .max(1);
    let backend = <Backend as clap::ValueEnum>::from_str(&sub.backend, true).map_err(Failure::input)?;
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

/// The tables, manifest and report of an archive whose cells ran on Slurm: exit 0 when
/// every cell finished, 1 otherwise (the tables then say which failed).
pub(super) fn finalize(a: &Archive, registry: &Registry) -> Result<ExitCode, Failure> {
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

/// `status`: every cell's state, from the archive's folders and from Slurm.
pub(super) fn status(archive: &Path, json: bool, registry: &Registry) -> Result<ExitCode, Failure> {
    let a = Archive::new(archive);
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
        let v =
            serde_json::json!({ "archive": archive.display().to_string(), "counts": counts, "cells": cells });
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
