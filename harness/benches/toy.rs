//! Toy benchmarks: a training step of the toy MLP (against its forward pass as the
//! in-process baseline), one sampler integration (against the same solver on a closed-form
//! field), and one whole toy cell (default profile).
//!
//! Run: `cargo bench -p flowdistill --bench toy`. Report ratios, not seconds.

use std::hint::black_box;
use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use harness::core::settings::{Settings, Table};
use harness::learn::loss::{DimWeights, cfm_loss};
use harness::learn::net::{ToyMlp, ToyMlpConfig, VelocityNet};
use harness::learn::sample_flow;
use harness::learn::sampler::{SamplerConfig, Solver, TimeGrid, integrate};
use harness::learn::train::{Batch, Batcher, TrainSet, train};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn net(device: &Device) -> ToyMlp {
    ToyMlpConfig { d_action: 1, d_cond: 0, hidden: 64, layers: 3, time_dim: 16, time_scale: 20.0 }
        .init(&mut ChaCha8Rng::seed_from_u64(0), device)
}

fn data() -> TrainSet {
    let mut d = TrainSet::new(1, 0, 0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for (k, t) in tasks::ToyTask::paper_pair().iter().enumerate() {
        for x in t.sample(2000, &mut rng) {
            d.push(k, &[x], &[], &[]);
        }
    }
    d
}

fn training(c: &mut Criterion) {
    let plain = Device::flex();
    let ad = plain.clone().autodiff();
    let data = data();
    let optim = harness::core::learning::expert_optim(&Settings::profile(
        Table { learning: true, suite: &[] },
        false,
    ));
    let steps = 50;
    let mut g = c.benchmark_group("toy_train");
    g.throughput(Throughput::Elements(steps as u64));
    // Baseline: the inference forward pass and loss on the same batches (plain device).
    g.bench_function("forward_only_x50", |b| {
        let model = net(&plain);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut batcher = Batcher::new(&data, optim.batch_size);
        b.iter(|| {
            for _ in 0..steps {
                let batch = batcher.next(&mut rng, &plain);
                let v = model.velocity(batch.zt, batch.t, None);
                black_box(cfm_loss(v, batch.z0, batch.z1, &DimWeights::Uniform).into_scalar::<f32>());
            }
        })
    });
    g.bench_function("train_step_x50", |b| {
        let cfg = harness::learn::train::OptimConfig { steps, ema_decay: 0.0, ..optim.clone() };
        b.iter(|| {
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let out = train(
                net(&ad),
                &cfg,
                &data,
                &mut rng,
                &plain,
                steps,
                |m: &ToyMlp, b: &Batch| {
                    cfm_loss(
                        m.velocity(b.zt.clone(), b.t.clone(), None),
                        b.z0.clone(),
                        b.z1.clone(),
                        &DimWeights::Uniform,
                    )
                },
                |_, _| {},
            )
            .unwrap();
            black_box(out.curve);
        })
    });
    g.finish();
}

fn sampling(c: &mut Criterion) {
    let plain = Device::flex();
    let model = net(&plain);
    let cfg = SamplerConfig { solver: Solver::Euler, grid: TimeGrid::Exp, steps: 50 };
    let x0: Vec<f32> = (0..4000).map(|i| (i as f32 / 4000.0 - 0.5) * 6.0).collect();
    let mut g = c.benchmark_group("toy_sample");
    // Baseline: the same integration of a closed-form field (no network).
    g.bench_function("closed_form_4000x50", |b| {
        b.iter(|| {
            black_box(integrate(
                &cfg,
                x0.clone(),
                |x, t| x.iter().map(|&x| 5.0 - x * (1.0 - t as f32)).collect(),
                true,
            ))
        })
    });
    g.bench_function("mlp_4000x50", |b| {
        b.iter(|| black_box(sample_flow(&model, &cfg, x0.clone(), 1, None, &plain, true)))
    });
    // One network evaluation of the batch, for the per-step cost.
    g.bench_function("mlp_forward_4000", |b| {
        let z = Tensor::<2>::from_data(TensorData::new(x0.clone(), [4000, 1]), &plain);
        let t = Tensor::<2>::full([4000, 1], 0.5, &plain);
        b.iter(|| black_box(model.velocity(z.clone(), t.clone(), None).into_data()))
    });
    g.finish();
}

fn whole_cell(c: &mut Criterion) {
    let registry = harness::suites::registry();
    let spec = harness::core::specfile::parse(
        "name: bench\nmethods: [expert]\nseeds: [0]\n",
        Path::new("bench.yaml"),
        &registry,
    )
    .unwrap();
    let plan = registry.plan(&spec);
    let cell = plan.cells[0].clone();
    let compute = harness::learn::Compute::default();
    let mut g = c.benchmark_group("toy_cell");
    g.sample_size(10);
    g.bench_function("expert_default_profile", |b| {
        b.iter(|| {
            black_box(harness::suites::toy::run::evaluate_cell(&cell, &[], None, &compute, None).unwrap())
        })
    });
    g.finish();
}

criterion_group!(benches, training, sampling, whole_cell);
criterion_main!(benches);
