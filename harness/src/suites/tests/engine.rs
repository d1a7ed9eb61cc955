//! `core::engine` through the real registry (moved from its own test module, which may not name a suite).

use std::path::PathBuf;

use crate::core::archive::Archive;
use crate::core::engine::*;
use crate::core::plan::{Cell, Plan};
use crate::core::spec::Spec;
use crate::learn::Compute;
use crate::suites::registry;

fn opts(out: PathBuf) -> RunOptions {
    RunOptions { out, jobs: 2, compute: Compute::default(), reuse: Vec::new() }
}

fn tiny() -> (Spec, Plan) {
    let text = "name: resume\nprofile: smoke\nmethods: [velocity]\nlambda: [1]\nseeds: [0]\n\
                settings: {steps: 30, n_data: 64, n_eval: 100, sample_steps: 4, batch_size: 32}\n";
    let spec = crate::core::specfile::parse(text, std::path::Path::new("r.yaml"), &registry()).unwrap();
    let plan = registry().plan(&spec);
    (spec, plan)
}

#[test]
fn resume_after_a_simulated_crash_trains_only_the_lost_cell() {
    let dir = tempfile::tempdir().unwrap();
    let (spec, plan) = tiny();
    let opts = opts(dir.path().join("a"));
    let first = run(&spec, &plan, &registry(), &opts).unwrap();
    assert_eq!((first.ran, first.cached, first.failed.len()), (3, 0, 0));
    let archive = Archive::new(&opts.out);
    // A crash while the student was being written: its result never landed, a
    // temporary file and a stale lock were left behind.
    let student = plan.cells.iter().find(|c| !c.dependencies.is_empty()).unwrap();
    let dir_s = archive.cell(&student.id);
    std::fs::remove_file(dir_s.result_path()).unwrap();
    std::fs::remove_file(opts.out.join("models").join(format!("{}.json", student.train_id))).unwrap();
    std::fs::write(dir_s.0.join(".tmp-half-written"), b"partial").unwrap();
    std::fs::write(opts.out.join(".lock"), b"999999999\n").unwrap();
    let before = std::fs::read(archive.cell(&plan.cells[0].id).checkpoint_path()).unwrap();
    let second = run(&spec, &plan, &registry(), &opts).unwrap();
    assert_eq!((second.ran, second.reused, second.cached), (1, 0, 2));
    assert!(dir_s.is_done());
    assert!(!dir_s.0.join(".tmp-half-written").exists());
    // The experts were not trained again.
    assert_eq!(before, std::fs::read(archive.cell(&plan.cells[0].id).checkpoint_path()).unwrap());
    assert!(archive.verify().unwrap().is_empty());
    // A crash after its weights were stored: the cell is only evaluated again.
    std::fs::remove_file(dir_s.result_path()).unwrap();
    let third = run(&spec, &plan, &registry(), &opts).unwrap();
    assert_eq!((third.ran, third.reused, third.cached), (0, 1, 2));
    assert!(dir_s.is_done());
}

#[test]
fn the_ready_queue_runs_what_others_wait_on_first_and_naive_last() {
    let text = "name: x\nsuite: panda\nprofile: smoke\ntask_sets: [[close_door, open_box]]\n\
                methods: [expert, naive, amalgamation, target, velocity]\nlambda: [0.5]\nseeds: [0]\n";
    let spec = crate::core::specfile::parse(text, std::path::Path::new("x.yaml"), &registry()).unwrap();
    let plan = registry().plan(&spec);
    let todo: Vec<&Cell> = plan.cells.iter().collect();
    let queue = ReadyQueue::new(&todo);
    // One loop: cells in the order they are taken.
    let mut order = Vec::new();
    while let Some(i) = queue.take() {
        order.push(todo[i].job.name());
        queue.done(i, false);
    }
    assert_eq!(order, ["demos", "demos", "expert", "expert", "amalgamation", "target", "velocity", "naive"]);
    // Two cells in flight: the second demo set is taken before the first expert is ready.
    let queue = ReadyQueue::new(&todo);
    let (a, b) = (queue.take().unwrap(), queue.take().unwrap());
    assert_eq!((todo[a].job.name(), todo[b].job.name()), ("demos", "demos"));
    queue.done(a, false);
    let c = queue.take().unwrap();
    assert_eq!(todo[c].job.name(), "expert");
    assert!(todo[c].dependencies.iter().any(|d| d.id == todo[a].id));
    // A stop (a disk error) starts nothing more.
    queue.done(b, true);
    assert_eq!(queue.take(), None);
}
