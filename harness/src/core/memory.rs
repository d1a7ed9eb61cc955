//! How much memory a cell may still take on this machine, and the check a suite makes
//! before a cell trains: its estimated peak against the lower of the memory the kernel
//! calls available (`MemAvailable` in `/proc/meminfo`) and what the process's cgroup still
//! allows (its limit less its usage; Slurm's `--mem` is such a limit). A cell that cannot
//! fit fails with the estimate and the figure it was held to, instead of an allocation
//! failure that aborts the whole process (exit 134) half-way through a cell.
//!
//! Sizes are the running machine's question, never the spec's: a paper-profile spec is
//! validated on a laptop and run on a GPU node. Where none of these files can be read
//! (not Linux), nothing is checked.

use std::path::{Path, PathBuf};

/// Memory a cell may still take, and where that figure comes from.
#[derive(Debug, Clone, PartialEq)]
pub struct Available {
    pub bytes: u64,
    /// `MemAvailable` or the cgroup file whose limit is the lower one.
    pub source: String,
}

/// A limit at or above this is "no limit" (cgroup v1 writes 2^63 rounded to a page).
const NO_LIMIT: u64 = 1 << 60;

/// The memory available now: the lower of `MemAvailable` and the cgroup's headroom.
pub fn available() -> Option<Available> {
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| mem_available(&t))
        .map(|bytes| Available { bytes, source: "MemAvailable in /proc/meminfo".into() });
    let cgroup = std::fs::read_to_string("/proc/self/cgroup")
        .ok()
        .and_then(|t| cgroup_headroom(&t, Path::new("/sys/fs/cgroup")));
    match (mem, cgroup) {
        (Some(m), Some(c)) => Some(if c.bytes < m.bytes { c } else { m }),
        (m, c) => m.or(c),
    }
}

/// `MemAvailable` of a `/proc/meminfo` text, in bytes.
fn mem_available(meminfo: &str) -> Option<u64> {
    let kb = meminfo.lines().find_map(|l| l.strip_prefix("MemAvailable:"))?;
    kb.trim().trim_end_matches("kB").trim().parse::<u64>().ok().map(|k| k * 1024)
}

/// What the process's cgroup (`/proc/self/cgroup`'s text) still allows under `root`: v2's
/// `memory.max` less `memory.current`, or v1's `memory.limit_in_bytes` less
/// `memory.usage_in_bytes`, in the process's own group or, inside a container that mounts
/// its group at the root, there. None without a limit.
fn cgroup_headroom(proc_cgroup: &str, root: &Path) -> Option<Available> {
    let mut candidates: Vec<(PathBuf, &str, &str)> = Vec::new();
    for line in proc_cgroup.lines() {
        let mut parts = line.splitn(3, ':');
        let (_, controllers, path) = (parts.next()?, parts.next()?, parts.next()?);
        let rel = path.trim_start_matches('/');
        if controllers.is_empty() {
            for dir in [root.join(rel), root.to_path_buf()] {
                candidates.push((dir, "memory.max", "memory.current"));
            }
        } else if controllers.split(',').any(|c| c == "memory") {
            for dir in [root.join("memory").join(rel), root.join("memory")] {
                candidates.push((dir, "memory.limit_in_bytes", "memory.usage_in_bytes"));
            }
        }
    }
    candidates.into_iter().find_map(|(dir, limit_file, usage)| {
        let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok();
        let limit_text = read(limit_file)?;
        let limit_text = limit_text.trim();
        if limit_text == "max" {
            return None;
        }
        let limit: u64 = limit_text.parse().ok()?;
        if limit >= NO_LIMIT {
            return None;
        }
        let used: u64 = read(usage)?.trim().parse().ok()?;
        Some(Available {
            bytes: limit.saturating_sub(used),
            source: dir.join(limit_file).display().to_string(),
        })
    })
}

/// Gibibytes, for messages.
pub fn gib(bytes: u64) -> f64 {
    bytes as f64 / (1u64 << 30) as f64
}

/// Refuses `need` bytes (what `what` is estimated to take at its peak, beyond what the
/// process holds now) when it exceeds `available`; the message names both and where the
/// figure comes from. `None` available: nothing to check against.
pub fn check(what: &str, need: u64, available: Option<&Available>) -> Result<(), String> {
    match available {
        Some(a) if need > a.bytes => Err(format!(
            "{what} is estimated to need {:.2} GiB at its peak, more than the {:.2} GiB this machine \
             can still give it ({}); lower batch_size or eval_episodes, or run it where there is more memory",
            gib(need),
            gib(a.bytes),
            a.source
        )),
        _ => Ok(()),
    }
}

/// [`check`] of a cell's estimated peak against [`available`] now; a network on a GPU
/// (`on_gpu`) keeps its activations in the device's memory, which is not checked.
pub fn check_cell(on_gpu: bool, what: &str, need: u64) -> Result<(), String> {
    if on_gpu {
        return Ok(());
    }
    check(what, need, available().as_ref())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meminfo_available_in_bytes() {
        let t = "MemTotal:       24576000 kB\nMemFree:         100 kB\nMemAvailable:   23045628 kB\n";
        assert_eq!(mem_available(t), Some(23045628 * 1024));
        assert_eq!(mem_available("MemTotal: 5 kB\n"), None);
    }

    #[test]
    fn cgroup_v1_and_v2_headroom() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        // v1, the group mounted at the controller's root (a container).
        std::fs::create_dir_all(root.join("memory")).unwrap();
        std::fs::write(root.join("memory/memory.limit_in_bytes"), "1000\n").unwrap();
        std::fs::write(root.join("memory/memory.usage_in_bytes"), "400\n").unwrap();
        let v1 = "4:memory:/process_api/abc\n0::/\n";
        let a = cgroup_headroom(v1, root).unwrap();
        assert_eq!(a.bytes, 600);
        assert!(a.source.ends_with("memory.limit_in_bytes"), "{}", a.source);
        // No limit: nothing.
        std::fs::write(root.join("memory/memory.limit_in_bytes"), "9223372036854771712\n").unwrap();
        assert_eq!(cgroup_headroom(v1, root), None);
        // v2, in the process's own group (Slurm's job cgroup).
        std::fs::create_dir_all(root.join("job_7/step_0")).unwrap();
        std::fs::write(root.join("job_7/step_0/memory.max"), "2048\n").unwrap();
        std::fs::write(root.join("job_7/step_0/memory.current"), "48\n").unwrap();
        assert_eq!(cgroup_headroom("0::/job_7/step_0\n", root).unwrap().bytes, 2000);
        std::fs::write(root.join("job_7/step_0/memory.max"), "max\n").unwrap();
        assert_eq!(cgroup_headroom("0::/job_7/step_0\n", root), None);
    }

    #[test]
    fn check_names_the_estimate_and_the_limit() {
        let a = Available { bytes: 1 << 30, source: "MemAvailable in /proc/meminfo".into() };
        assert!(check("training", 1 << 29, Some(&a)).is_ok());
        let e = check("training", 3 << 30, Some(&a)).unwrap_err();
        assert!(e.contains("3.00 GiB") && e.contains("1.00 GiB") && e.contains("MemAvailable"), "{e}");
        assert!(check("training", u64::MAX, None).is_ok());
        // This machine answers (the tests run on Linux).
        assert!(available().is_some_and(|a| a.bytes > 0));
    }
}
