//! Where a result came from: the source revision, the versions and the machine.

use std::collections::BTreeMap;
use std::process::Command;

/// `git` revision of the checkout this binary was built from (not of the current folder),
/// with `-dirty` when it has uncommitted changes to tracked files; `unknown` when that
/// checkout is gone or git is missing.
pub fn revision() -> String {
    let source = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let out = |args: &[&str]| {
        Command::new("git")
            .arg("-C")
            .arg(source)
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match out(&["rev-parse", "HEAD"]) {
        None => "unknown".into(),
        Some(rev) => {
            let dirty =
                out(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty { format!("{rev}-dirty") } else { rev }
        }
    }
}

pub fn versions(suite: &dyn super::suite::Suite) -> BTreeMap<String, String> {
    [
        ("flowdistill", env!("CARGO_PKG_VERSION")),
        ("learn_version", super::plan::LEARN_VERSION),
        ("suite_version", suite.version()),
        // Which backends this binary has; each cell's own is in the `cells` table.
        ("backends", if cfg!(feature = "libtorch") { "flex, libtorch (torch 2.9.0)" } else { "flex" }),
        ("rustc", env!("FLOWDISTILL_RUSTC")),
        ("burn", "0.22.1"),
        ("polars", "0.55"),
        ("profile", if cfg!(debug_assertions) { "debug" } else { "release" }),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

pub fn machine() -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("os".into(), std::env::consts::OS.into());
    m.insert("arch".into(), std::env::consts::ARCH.into());
    m.insert(
        "cpus".into(),
        std::thread::available_parallelism().map(|n| n.get().to_string()).unwrap_or_else(|_| "?".into()),
    );
    if let Ok(h) = std::fs::read_to_string("/etc/hostname") {
        m.insert("hostname".into(), h.trim().into());
    }
    m
}
