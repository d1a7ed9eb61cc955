//! The Panda suite's costs: raw physics, a control step, a point cloud, an observation, a
//! whole expert episode, and the evaluator's throughput (100 lock-step episodes with clouds,
//! 1 and 2 threads). `cargo bench -p flowdistill-tasks --bench sim`; ratios against the raw
//! `mj_step` of the same scene are printed at the end (machines are noisy; compare
//! within one run).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use tasks::sim::camera::{voxel_centroids, voxel_centroids_by_map};
use tasks::sim::{Action, CameraRig, CloudConfig, SUBSTEPS};
use tasks::suite::eval::{EvalConfig, evaluate};
use tasks::suite::obs::observe;
use tasks::suite::policy::Expert;
use tasks::suite::{self, Episode};

fn scene() -> Episode {
    Episode::reset(suite::find("open_fridge").expect("task"), 3).expect("reset")
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("panda");
    g.measurement_time(Duration::from_secs(4)).sample_size(20);

    let mut ep = scene();
    g.bench_function("mj_step x25 (one control step of raw physics)", |b| {
        b.iter(|| {
            for _ in 0..SUBSTEPS {
                ep.sim.data.step();
            }
        })
    });

    let mut ep = scene();
    let hold = Action { pose: ep.sim.tcp(), gripper: 1.0 };
    let mut k = 0usize;
    g.bench_function("control step (IK + 25 substeps)", |b| {
        b.iter(|| {
            // Small moves back and forth so the IK has work every step.
            k += 1;
            let mut a = hold;
            a.pose.pos.y += if k.is_multiple_of(2) { 0.005 } else { -0.005 };
            ep.sim.step(black_box(&a));
        })
    });

    let mut ep = scene();
    let rig = CameraRig::default();
    let cfg = CloudConfig::default();
    g.bench_function("point cloud (5 cameras 128x128, 4096 points)", |b| {
        b.iter(|| black_box(rig.cloud(&mut ep.sim, &cfg, 0)))
    });
    let small = CloudConfig { resolution: 48, points: 512, ..Default::default() };
    g.bench_function("point cloud (smoke: 5 cameras 48x48, 512 points)", |b| {
        b.iter(|| black_box(rig.cloud(&mut ep.sim, &small, 0)))
    });

    // The cpu profile's clouds (256 points above the table top) at its camera resolution and
    // at the one before it, and the voxel grid by sorting against the map it replaced.
    let cpu = |resolution| {
        let mut c = CloudConfig { resolution, points: 256, ..Default::default() };
        c.crop_min[2] = 0.005;
        c
    };
    for res in [48, 64] {
        let c = cpu(res);
        g.bench_function(format!("point cloud (cpu profile: 5 cameras {res}x{res}, 256 points)"), |b| {
            b.iter(|| black_box(rig.cloud(&mut ep.sim, &c, 0)))
        });
    }
    let raw_cpu = rig.raw_points(&mut ep.sim, &cpu(48));
    g.bench_function("voxel grid of a cpu-profile cloud, sorted", |b| {
        b.iter(|| black_box(voxel_centroids(black_box(&raw_cpu), 0.01)))
    });
    g.bench_function("voxel grid of a cpu-profile cloud, hash map (before)", |b| {
        b.iter(|| black_box(voxel_centroids_by_map(black_box(&raw_cpu), 0.01)))
    });

    let mut ep = scene();
    g.bench_function("observation (cloud 5 x 128x128 -> 4096 points + proprioception)", |b| {
        b.iter(|| black_box(observe(&mut ep.sim, &rig, Some(&cfg), 3, 0)))
    });

    let task = suite::find("close_door").expect("task");
    let one = |seed: u64| {
        let mut expert = Expert::default();
        black_box(evaluate(task, &[(0, seed)], &mut expert, &EvalConfig::default()).expect("run"))
    };
    g.bench_function("expert episode close_door (reset + run, no clouds)", |b| b.iter(|| one(17)));
    g.finish();

    // Ratios in this process, from a plain timing loop over the same work.
    let time = |n: usize, f: &mut dyn FnMut()| {
        let t0 = Instant::now();
        for _ in 0..n {
            f();
        }
        t0.elapsed().as_secs_f64() / n as f64
    };
    let mut ep = scene();
    let raw = time(400, &mut || {
        for _ in 0..SUBSTEPS {
            ep.sim.data.step();
        }
    });
    let mut ep = scene();
    let a = Action { pose: ep.sim.tcp(), gripper: 1.0 };
    let ctl = time(400, &mut || ep.sim.step(&a));
    let mut ep = scene();
    let cloud = time(40, &mut || {
        black_box(rig.cloud(&mut ep.sim, &cfg, 0));
    });
    let episode = time(10, &mut || {
        one(17);
    });
    println!(
        "\nratios to 25 raw mj_step ({:.1} us): control step {:.2}x, point cloud {:.1}x, close_door expert episode {:.1}x",
        raw * 1e6,
        ctl / raw,
        cloud / raw,
        episode / raw
    );
    let [c48, c64] = [48, 64].map(|res| {
        let c = cpu(res);
        time(100, &mut || {
            black_box(rig.cloud(&mut ep.sim, &c, 0));
        })
    });
    let sorted = time(400, &mut || {
        black_box(voxel_centroids(&raw_cpu, 0.01));
    });
    let map = time(400, &mut || {
        black_box(voxel_centroids_by_map(&raw_cpu, 0.01));
    });
    println!(
        "cpu-profile cloud: 48 px {:.2} ms, 64 px {:.2} ms ({:.2}x); voxel grid of {} points: sorted {:.0} us, map {:.0} us ({:.2}x faster)",
        c48 * 1e3,
        c64 * 1e3,
        c64 / c48,
        raw_cpu.len(),
        sorted * 1e6,
        map * 1e6,
        map / sorted
    );

    // The evaluator's throughput: 100 lock-step expert episodes of close_door with
    // PointFlowMatch-size clouds at every step, on 1 and on 2 threads.
    let seeds: Vec<(u64, u64)> = (0..100).map(|i| (i, suite::eval_seed(0, i))).collect();
    let mut eps = Vec::new();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        let t0 = Instant::now();
        let runs = pool.install(|| {
            let mut expert = Expert::with_clouds();
            evaluate(task, &seeds, &mut expert, &EvalConfig::default()).expect("evaluate")
        });
        let secs = t0.elapsed().as_secs_f64();
        let steps: usize = runs.iter().map(|r| r.record.steps).sum();
        eps.push(100.0 / secs);
        println!(
            "evaluator, 100 lock-step close_door expert episodes with 4096-point clouds, {threads} thread(s): {secs:.1} s, {:.2} episodes/s, {:.0} steps/s",
            100.0 / secs,
            steps as f64 / secs
        );
    }
    println!("evaluator speed-up of 2 threads over 1: {:.2}x", eps[1] / eps[0]);
}

criterion_group!(benches, bench);
criterion_main!(benches);
