//! Where a result came from: the source revision, the versions and the machine.

use std::collections::BTreeMap;
use std::process::Command;

/// `git` revision of the checkout this binary was built from (not of the current folder),
/// with `-dirty` when it has uncommitted changes to tracked files; `unknown` when that
/// checkout is gone or git is missing. Read once, at the first call (the run's start): a
/// run of hours records the revision it started from, not a commit made while it ran.
pub fn revision() -> String {
    static REVISION: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    REVISION.get_or_init(read_revision).clone()
}

fn read_revision() -> String {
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

/// The versions an archive records: this build's, the learning core's and its suite's
/// (`suite_version`, [`crate::core::suite::Suite::version`]).
pub fn versions(suite_version: &str) -> BTreeMap<String, String> {
    [
        ("flowdistill", env!("CARGO_PKG_VERSION")),
        ("learn_version", crate::learn::LEARN_VERSION),
        ("suite_version", suite_version),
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

/// This host's name (`/proc/sys/kernel/hostname`), as locks record it.
pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_default()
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
    // What decides libtorch's kernels, and so the bits of its results (`learn::KERNEL_ENV`).
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    if let Some(model) = cpu_model(&cpuinfo) {
        m.insert("cpu".into(), model);
    }
    // Two CPUs of one `model name` ("AMD EPYC") may differ in the kernels they get.
    if let Some(id) = cpu_id(&cpuinfo) {
        m.insert("cpu_id".into(), id);
    }
    m.insert("simd".into(), simd());
    let env: Vec<String> = crate::learn::KERNEL_ENV
        .iter()
        .map(|k| format!("{k}={}", std::env::var(k).unwrap_or_else(|_| "unset".into())))
        .collect();
    m.insert("kernel_env".into(), env.join(" "));
    m
}

/// The first `model name` of a `/proc/cpuinfo`.
fn cpu_model(cpuinfo: &str) -> Option<String> {
    cpuinfo
        .lines()
        .find_map(|l| l.split_once(':').filter(|(k, _)| k.trim() == "model name"))
        .map(|(_, v)| v.trim().to_string())
}

/// The first processor's `vendor_id`, `cpu family`, `model` and `stepping` of a
/// `/proc/cpuinfo`, as "AuthenticAMD family 23 model 49 stepping 0"; `None` without a family.
fn cpu_id(cpuinfo: &str) -> Option<String> {
    let first = cpuinfo.split("\n\n").next().unwrap_or("");
    let field = |name: &str| {
        first.lines().find_map(|l| l.split_once(':').filter(|(k, _)| k.trim() == name)).map(|(_, v)| v.trim())
    };
    let family = field("cpu family")?;
    let mut id = format!("{} family {family}", field("vendor_id").unwrap_or("?"));
    for name in ["model", "stepping"] {
        if let Some(v) = field(name) {
            id.push_str(&format!(" {name} {v}"));
        }
    }
    Some(id)
}

/// The vector extensions this CPU has, of those that change which kernels run.
fn simd() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        let found = [
            ("avx512f", has!("avx512f")),
            ("avx2", has!("avx2")),
            ("fma", has!("fma")),
            ("avx", has!("avx")),
            ("sse4.2", has!("sse4.2")),
        ];
        let names: Vec<&str> = found.iter().filter(|(_, on)| *on).map(|(n, _)| *n).collect();
        if names.is_empty() { "none".into() } else { names.join(" ") }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH.into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_model_is_the_first_model_name_line() {
        let info = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\nflags\t: fpu\n\
                    processor\t: 1\nmodel name\t: other\n";
        assert_eq!(cpu_model(info).as_deref(), Some("AMD EPYC"));
        assert_eq!(cpu_model("processor\t: 0\n"), None);
    }

    #[test]
    fn the_cpu_id_is_the_first_processors_vendor_family_model_and_stepping() {
        let info = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n\
                    model name\t: AMD EPYC\nstepping\t: 1\n\nprocessor\t: 1\ncpu family\t: 23\n";
        assert_eq!(cpu_id(info).as_deref(), Some("AuthenticAMD family 26 model 2 stepping 1"));
        assert_eq!(cpu_id("processor\t: 0\nmodel name\t: AMD EPYC\n"), None);
    }

    #[test]
    fn the_machine_record_names_the_cpu_features_and_the_kernel_variables() {
        let m = machine();
        assert!(!m["simd"].is_empty());
        for k in crate::learn::KERNEL_ENV {
            assert!(m["kernel_env"].contains(&format!("{k}=")), "{k} missing in {}", m["kernel_env"]);
        }
    }
}
