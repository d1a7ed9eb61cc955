//! PointFlowMatch benchmarks: one training step of the `cpu` profile's policy (and, with
//! `FLOWDISTILL_BENCH_PAPER=1`, of the paper-size policy at a batch that fits this
//! machine's memory), and one evaluation decision for 100 episodes as one batched call
//! against 100 calls of one episode each (the in-process baseline).
//!
//! Run: `cargo bench -p flowdistill --bench pfp`. Report ratios, not seconds; PyTorch's
//! time for the same step comes from `scripts/bench_torch.py` (README).

use std::hint::black_box;

use burn::tensor::Device;
use criterion::{Criterion, criterion_group, criterion_main};
use harness::core::settings::{Settings, Table};
use harness::core::suite::Suite;
use harness::learn::methods::cfm_objective;
use harness::learn::pfp::PfpConfig;
use harness::learn::train::{OptimConfig, TrainSet, train};
use harness::suites::panda::PANDA;
use harness::suites::panda::model::{Learned, net_config, pfp_weights};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tasks::suite::obs::Observation;
use tasks::suite::policy::{Policy, Query};

/// The settings of a Panda profile.
pub fn profile(name: &str) -> Settings {
    let p = PANDA.profiles().iter().find(|p| p.name == name).expect("a panda profile");
    Settings::of_profile(Table { learning: true, suite: PANDA.settings() }, p)
}

fn random_set(cfg: &PfpConfig, n: usize) -> TrainSet {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut set = TrainSet::new(cfg.flow_width(), cfg.obs_width(), 0);
    for i in 0..n {
        let obs: Vec<f32> = (0..cfg.obs_width()).map(|_| rng.random_range(-0.5..0.5)).collect();
        let act: Vec<f32> = (0..cfg.flow_width()).map(|_| rng.random_range(-0.5..0.5)).collect();
        set.push(i % 2, &act, &obs, &[]);
    }
    set
}

/// `steps` optimiser steps (AdamW, EMA as the profile has it) of a fresh net.
fn train_steps(cfg: &PfpConfig, optim: &OptimConfig, data: &TrainSet, steps: usize) {
    let plain = Device::flex();
    let ad = plain.clone().autodiff();
    let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(0), &ad);
    let w = pfp_weights(cfg.horizon);
    let o = OptimConfig { steps, warmup_steps: 1, ..optim.clone() };
    let t = train(
        net,
        &o,
        data,
        &mut ChaCha8Rng::seed_from_u64(2),
        &plain,
        steps,
        |m, b| cfm_objective(m, b, &w),
        |_, _| {},
    );
    black_box(t.ok().map(|t| t.curve));
}

fn training(c: &mut Criterion) {
    let mut g = c.benchmark_group("pfp_train_step");
    g.sample_size(10);
    let s = profile("cpu");
    let cfg = net_config(&s, false, 0);
    let optim = s.optim();
    let data = random_set(&cfg, 256);
    // Baseline in the same process: 2 steps against 1 (the step's own cost is the difference).
    g.bench_function("cpu_profile_1_step", |b| b.iter(|| train_steps(&cfg, &optim, &data, 1)));
    g.bench_function("cpu_profile_3_steps", |b| b.iter(|| train_steps(&cfg, &optim, &data, 3)));
    if std::env::var_os("FLOWDISTILL_BENCH_PAPER").is_some() {
        let s = profile("paper");
        let cfg = PfpConfig { points: s.count("cloud_points"), ..net_config(&s, false, 0) };
        let batch =
            std::env::var("FLOWDISTILL_BENCH_PAPER_BATCH").ok().and_then(|v| v.parse().ok()).unwrap_or(8);
        let optim = OptimConfig { batch_size: batch, ..s.optim() };
        let data = random_set(&cfg, 2 * batch);
        g.bench_function(format!("paper_size_batch{batch}_1_step"), |b| {
            b.iter(|| train_steps(&cfg, &optim, &data, 1))
        });
    }
    g.finish();
}

fn observations(cfg: &PfpConfig, n: usize) -> Vec<Vec<Observation>> {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    (0..n)
        .map(|_| {
            (0..cfg.obs_steps)
                .map(|_| {
                    let cloud = (0..cfg.points)
                        .map(|_| {
                            [
                                rng.random_range(0.1..1.0),
                                rng.random_range(-0.6..0.6),
                                rng.random_range(0.0..0.6),
                            ]
                        })
                        .collect();
                    let mut proprio = [0.0f32; 10];
                    proprio[..3].copy_from_slice(&[0.5, 0.0, 0.4]);
                    proprio[3] = 1.0;
                    proprio[7] = -1.0;
                    proprio[9] = 1.0;
                    Observation { cloud, proprio }
                })
                .collect()
        })
        .collect()
}

fn evaluation(c: &mut Criterion) {
    let mut g = c.benchmark_group("pfp_eval_decision");
    g.sample_size(10);
    let s = profile("cpu");
    let cfg = net_config(&s, false, 0);
    let plain = Device::flex();
    let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(0), &plain);
    let hist = observations(&cfg, 100);
    let mut policy = Learned::new(&net, s.sampler(), Vec::new(), plain.clone(), "bench".into());
    for i in 0..100 {
        policy.seed_slot(i, i as u64);
    }
    let queries: Vec<Query<'_>> =
        hist.iter().enumerate().map(|(slot, h)| Query { slot, step: 9, history: h }).collect();
    g.bench_function("batch_100", |b| b.iter(|| black_box(policy.act(&queries))));
    g.bench_function("batch_1_x100", |b| {
        b.iter(|| {
            for q in &queries {
                black_box(policy.act(std::slice::from_ref(q)));
            }
        })
    });
    g.finish();
}

criterion_group!(benches, training, evaluation);
criterion_main!(benches);
