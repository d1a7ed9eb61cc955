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
    // What decides libtorch's kernels, and so the bits of its results (`learn::KERNEL_ENV`).
    if let Some(model) = std::fs::read_to_string("/proc/cpuinfo").ok().as_deref().and_then(cpu_model) {
        m.insert("cpu".into(), model);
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
    fn the_machine_record_names_the_cpu_features_and_the_kernel_variables() {
        let m = machine();
        assert!(!m["simd"].is_empty());
        for k in crate::learn::KERNEL_ENV {
            assert!(m["kernel_env"].contains(&format!("{k}=")), "{k} missing in {}", m["kernel_env"]);
        }
    }
}
