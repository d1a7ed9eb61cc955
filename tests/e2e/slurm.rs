//! The Slurm launcher against a real Slurm: a one-node cluster on localhost that
//! `scripts/slurm-cluster` installs (Debian's slurm-wlm and munge, when missing), starts
//! and stops. Where it cannot be started the test fails with the reason; it is never
//! skipped. `./flowdistill test slurm` runs it alone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use crate::support::*;

/// The cluster, stopped when dropped.
struct Cluster {
    dir: PathBuf,
    conf: String,
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/slurm-cluster")
}

impl Cluster {
    fn start(dir: PathBuf) -> Self {
        let o = Command::new(script()).arg("start").arg(&dir).output().expect("scripts/slurm-cluster runs");
        assert!(
            o.status.success(),
            "Slurm could not be started (scripts/slurm-cluster start): {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        let conf = String::from_utf8_lossy(&o.stdout)
            .lines()
            .find_map(|l| l.strip_prefix("SLURM_CONF=").map(str::to_string))
            .expect("the script prints SLURM_CONF");
        Self { dir, conf }
    }
    fn cmd(&self, program: &str, args: &[&str]) -> Output {
        Command::new(program).args(args).env("SLURM_CONF", &self.conf).output().expect("a Slurm command runs")
    }
    /// Waits until no job of ours is queued or running.
    fn drain(&self, what: &str, mut each: impl FnMut()) {
        let t0 = Instant::now();
        loop {
            let q = self.cmd("squeue", &["-h", "-o", "%i %T %r"]);
            if String::from_utf8_lossy(&q.stdout).trim().is_empty() {
                return;
            }
            each();
            assert!(
                t0.elapsed() < Duration::from_secs(600),
                "{what}: jobs still queued after 10 min: {}",
                stdout(&q)
            );
            std::thread::sleep(Duration::from_millis(300));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(script()).arg("stop").arg(&self.dir).output();
    }
}

fn run_in(sb: &Sandbox, c: &Cluster, args: &[&str]) -> Output {
    sb.command(args).env("SLURM_CONF", &c.conf).output().expect("the binary runs")
}

fn status(sb: &Sandbox, c: &Cluster, archive: &str) -> serde_json::Value {
    let o = run_in(sb, c, &["status", archive, "--json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    serde_json::from_str(&stdout(&o)).expect("status --json is JSON")
}

fn states(v: &serde_json::Value) -> BTreeMap<String, (String, String)> {
    v["cells"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["id"].as_str().unwrap().to_string(),
                (c["state"].as_str().unwrap().to_string(), c["reason"].as_str().unwrap_or("").to_string()),
            )
        })
        .collect()
}

fn array_ids(stderr: &str) -> Vec<String> {
    stderr
        .lines()
        .filter_map(|l| l.strip_prefix("submitted job array ").and_then(|r| r.split(':').next()))
        .map(str::to_string)
        .collect()
}

fn mtimes(dir: &Path) -> BTreeMap<PathBuf, std::time::SystemTime> {
    files_under(dir)
        .into_iter()
        .filter(|p| p.file_name().is_some_and(|n| n == "result.json"))
        .map(|p| {
            let t = std::fs::metadata(&p).unwrap().modified().unwrap();
            (p, t)
        })
        .collect()
}

#[test]
fn slurm_runs_toy_and_panda_sweeps_like_the_local_launcher() {
    let sb = Sandbox::new();
    let cluster = Cluster::start(sb.path("cluster"));

    // --- A toy sweep: local, then through Slurm with every task held at first.
    sb.write("toy.yaml", &tiny_spec("toy", "methods: [naive, velocity]\nlambda: [0.5, 1]\nseeds: [0, 1]\n"));
    let local = sb.run(&["run", "toy.yaml", "--out", "local", "--no-reuse"]);
    assert!(local.status.success(), "{}", stderr(&local));
    let sub = run_in(
        &sb,
        &cluster,
        &[
            "run",
            "toy.yaml",
            "--out",
            "sl",
            "--launcher",
            "slurm",
            "--no-reuse",
            "--max-parallel",
            "2",
            "--sbatch-arg=--hold",
        ],
    );
    assert_eq!(sub.status.code(), Some(0), "{}", stderr(&sub));
    let arrays = array_ids(&stderr(&sub));
    assert_eq!(arrays.len(), 2, "one array per level (experts and naive, then velocity): {}", stderr(&sub));
    // Held: every cell is queued.
    let st = status(&sb, &cluster, "sl");
    assert_eq!(st["counts"]["queued"], 10, "{st}");
    // Submitting again while they are queued submits nothing.
    let again =
        run_in(&sb, &cluster, &["run", "toy.yaml", "--out", "sl", "--launcher", "slurm", "--no-reuse"]);
    assert!(stderr(&again).contains("10 already queued or running, 0 submitted"), "{}", stderr(&again));
    // Cancel one expert, release the rest, let it drain.
    let first = std::fs::read_to_string(sb.path("sl/slurm/000-level0.cells")).unwrap();
    let cancelled_cell = first.lines().next().unwrap().to_string();
    let o = cluster.cmd("scancel", &[&format!("{}_0", arrays[0])]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Release the arrays and the finalize job (job ids, not task ids).
    let q = cluster.cmd("squeue", &["-h", "-o", "%F"]);
    let mut ids: Vec<String> =
        String::from_utf8_lossy(&q.stdout).split_whitespace().map(str::to_string).collect();
    ids.sort();
    ids.dedup();
    for id in &ids {
        let o = cluster.cmd("scontrol", &["release", id]);
        assert!(o.status.success(), "scontrol release {id}: {}", stderr(&o));
    }
    cluster.drain("toy", || {});
    let st = states(&status(&sb, &cluster, "sl"));
    let (state, reason) = &st[&cancelled_cell];
    // Slurm without accounting forgets a task cancelled before it started (sacct would say
    // CANCELLED): failed with Slurm's state, or missing, never finished.
    assert!(state == "failed" || state == "missing", "{st:?}");
    assert!(reason.contains("CANCELLED") || reason.contains("Slurm no longer knows"), "{reason}");
    let failed: Vec<&String> = st.iter().filter(|(_, (s, _))| s != "finished").map(|(k, _)| k).collect();
    assert!(failed.len() >= 2, "the cancelled expert and the students that need it: {st:?}");
    assert!(
        st.iter().any(|(_, (s, r))| s == "failed" && r.starts_with("skipped: its dependency")),
        "a dependent is skipped with the reason: {st:?}"
    );
    let finished_before = mtimes(&sb.path("sl/cells"));
    assert!(!finished_before.is_empty());
    // A finished cell lost (a user removed it) shows as missing.
    let removed = st.iter().find(|(_, (s, _))| s == "finished").map(|(k, _)| k.clone()).unwrap();
    std::fs::remove_dir_all(sb.path(&format!("sl/cells/{removed}"))).unwrap();
    let st2 = states(&status(&sb, &cluster, "sl"));
    assert_eq!(st2[&removed].0, "missing", "{st2:?}");
    // Resubmit: the cancelled, skipped and removed cells run, and the finished dependents of
    // the removed one are submitted to be checked against what it gives when it has run
    // again (the same bits: they stay finished, their results untouched, below).
    let re = run_in(&sb, &cluster, &["run", "toy.yaml", "--out", "sl", "--launcher", "slurm", "--no-reuse"]);
    assert_eq!(re.status.code(), Some(0), "{}", stderr(&re));
    let submitted: usize = stderr(&re)
        .split(" submitted)")
        .next()
        .and_then(|s| s.rsplit(", ").next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no count submitted: {}", stderr(&re)));
    assert!(submitted > failed.len(), "{}", stderr(&re));
    cluster.drain("toy resubmission", || {});
    let st = status(&sb, &cluster, "sl");
    assert_eq!(st["counts"]["finished"], 10, "{st}");
    let after = mtimes(&sb.path("sl/cells"));
    for (p, t) in &finished_before {
        if !p.to_string_lossy().contains(&removed) {
            assert_eq!(after.get(p), Some(t), "{} was recomputed", p.display());
        }
    }
    // The same tables as the local launcher's, to the byte, and the same report.
    assert_eq!(
        std::fs::read(sb.path("sl/metrics.parquet")).unwrap(),
        std::fs::read(sb.path("local/metrics.parquet")).unwrap()
    );
    assert_eq!(
        std::fs::read(sb.path("reports/sl/metrics.csv")).unwrap(),
        std::fs::read(sb.path("reports/local/metrics.csv")).unwrap()
    );
    assert!(sb.run(&["verify", "sl"]).status.success());

    // --- A Panda smoke sweep (demos, experts, every student), with a running training
    // cancelled after a checkpoint. The Slurm run saves checkpoints, the local one does not:
    // `checkpoint_every` is in no id, so they are the same cells.
    let spec = crate::panda::EVERY_METHOD.replace("seeds: [0]}", "seeds: [0], settings: {steps: 200}}");
    sb.write("x.yaml", &spec);
    sb.write("xs.yaml", &spec.replace("steps: 200}", "steps: 200, checkpoint_every: 10}"));
    let local = sb.run(&["run", "x.yaml", "--out", "plocal", "--no-reuse"]);
    assert!(local.status.success(), "{}", stderr(&local));
    let sub = run_in(&sb, &cluster, &["run", "xs.yaml", "--out", "psl", "--launcher", "slurm", "--no-reuse"]);
    assert_eq!(sub.status.code(), Some(0), "{}", stderr(&sub));
    assert_eq!(array_ids(&stderr(&sub)).len(), 3, "demos, experts, students: {}", stderr(&sub));
    // Kill a running training task (scancel) once it has saved a checkpoint: the cell is left
    // unfinished, with Slurm's reason, and its checkpoint.
    let t0 = Instant::now();
    let killed = loop {
        let v = status(&sb, &cluster, "psl");
        let running = v["cells"].as_array().unwrap().iter().find(|c| {
            c["state"] == "running"
                && sb.path(&format!("psl/cells/{}/train-checkpoint.bin", c["id"].as_str().unwrap())).is_file()
        });
        if let Some(c) = running.cloned() {
            let job = c["job"].as_str().unwrap().to_string();
            assert!(cluster.cmd("scancel", &[&job]).status.success());
            std::thread::sleep(Duration::from_millis(1500));
            let id = c["id"].as_str().unwrap().to_string();
            if !sb.path(&format!("psl/cells/{id}/result.json")).exists() {
                break id;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "no cell was seen running: {v}");
        std::thread::sleep(Duration::from_millis(100));
    };
    cluster.drain("panda", || {});
    let st = states(&status(&sb, &cluster, "psl"));
    let (state, reason) = &st[&killed];
    assert_eq!(state, "failed", "{st:?}");
    assert!(reason.contains("CANCELLED"), "Slurm's reason for the killed task: {reason}");
    assert!(
        !files_under(&sb.path(&format!("psl/cells/{killed}"))).iter().any(|p| p.ends_with("result.json"))
    );
    assert!(sb.path(&format!("psl/cells/{killed}/train-checkpoint.bin")).is_file());
    let re = run_in(&sb, &cluster, &["run", "xs.yaml", "--out", "psl", "--launcher", "slurm", "--no-reuse"]);
    assert_eq!(re.status.code(), Some(0), "{}", stderr(&re));
    cluster.drain("panda resubmission", || {});
    let st = status(&sb, &cluster, "psl");
    assert_eq!(st["counts"]["finished"], 8, "{st}");
    // The cancelled training resumed from its checkpoint (two segments) to the bits the
    // uninterrupted local run gave.
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(sb.path(&format!("psl/cells/{killed}/result.json"))).unwrap())
            .unwrap();
    let segments = r["training_segments"].as_array().map(Vec::len).unwrap_or(0);
    assert_eq!(segments, 2, "resumed once: {r}");
    assert_eq!(
        std::fs::read(sb.path(&format!("psl/cells/{killed}/model.safetensors"))).unwrap(),
        std::fs::read(sb.path(&format!("plocal/cells/{killed}/model.safetensors"))).unwrap(),
        "the resumed training's weights are the uninterrupted one's"
    );
    for f in ["success_table.csv", "success_table.md", "metrics.csv"] {
        assert_eq!(
            std::fs::read(sb.path(&format!("reports/psl/{f}"))).unwrap(),
            std::fs::read(sb.path(&format!("reports/plocal/{f}"))).unwrap(),
            "{f}"
        );
    }
    assert_eq!(
        std::fs::read(sb.path("psl/metrics.parquet")).unwrap(),
        std::fs::read(sb.path("plocal/metrics.parquet")).unwrap()
    );
}

#[test]
fn slurm_worker_and_status_refuse_what_is_not_theirs() {
    let sb = Sandbox::new();
    // `cell` on a folder no submission prepared: bad input, exit 2, naming the folder.
    std::fs::create_dir_all(sb.path("a/cells")).unwrap();
    let o = sb.run(&["cell", "a", "0123"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("run --launcher slurm"), "{}", stderr(&o));
    let o = sb.run(&["status", "nothing-here"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("nothing-here"), "{}", stderr(&o));
    // `status` of a local archive: every cell finished, no Slurm needed.
    sb.write("toy.yaml", &tiny_spec("toy", "methods: [naive]\nseeds: [0]\n"));
    assert!(sb.run(&["run", "toy.yaml", "--out", "l", "--no-report"]).status.success());
    let o = sb.run(&["status", "l", "--json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["counts"]["finished"], 1, "{v}");
}
