//! `report`, `compare`, `verify` and `prune`: reading archives back, checking them, and
//! making light ones.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::{Failure, default_report_dir};
use crate::core::archive::{Archive, ArchiveError};
use crate::core::suite::Registry;
use crate::core::{compare, report};

pub(super) fn report(
    archive: &Path,
    out: Option<PathBuf>,
    force: bool,
    registry: &Registry,
) -> Result<ExitCode, Failure> {
    let out = out.unwrap_or_else(|| default_report_dir(archive));
    let files = report::write(&Archive::new(archive), &out, registry, force).map_err(Failure::archive)?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(ExitCode::SUCCESS)
}

pub(super) fn compare(a: &Path, b: &Path, json: bool) -> Result<ExitCode, Failure> {
    let c = compare::compare(&Archive::new(a), &Archive::new(b)).map_err(Failure::archive)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&c).expect("comparisons serialise"));
    } else {
        print!("{}", c.text());
    }
    Ok(ExitCode::SUCCESS)
}

pub(super) fn verify(archive: &Path) -> Result<ExitCode, Failure> {
    let a = Archive::new(archive);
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

pub(super) fn prune(archive: &Path, keep_checkpoints: bool) -> Result<ExitCode, Failure> {
    let a = Archive::new(archive);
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
