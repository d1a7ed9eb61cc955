//! PointFlowMatch benchmarks: one training step of the `cpu` profile's policy (and, with
//! `FLOWDISTILL_BENCH_PAPER=1`, of the paper-size policy at `FLOWDISTILL_BENCH_PAPER_BATCH`,
//! default 8) on every backend this build has, beside the same step in PyTorch run by
//! `scripts/bench_torch.py --serve` in a child process (same net, widths, batch, optimiser
//! and thread count), then a table of ratios against PyTorch; and one evaluation decision
//! for 100 episodes as one batched call against 100 calls of one episode each.
//!
//! Run: `cargo bench -p flowdistill --bench pfp` (flex only), or
//! `FLOWDISTILL_BACKEND=libtorch ./flowdistill bench` for flex and libtorch (README, "Speed").
//! Threads: `FLOWDISTILL_BENCH_THREADS` (default: all cores). PyTorch's interpreter:
//! `FLOWDISTILL_TORCH_PYTHON`, else `.cache/libtorch/bin/python` (torch 2.9.0, the libtorch the
//! `libtorch` backend links), else `.cache/torch/bin/python`; none: PyTorch is skipped, said so.

use std::collections::BTreeMap;
use std::hint::black_box;
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use burn::tensor::Device;
use criterion::{Criterion, criterion_group, criterion_main};
use harness::core::settings::Settings;
use harness::learn::pfp::PfpConfig;
use harness::learn::train::{OptimConfig, TrainSet};
use harness::learn::{Backend, Compute};
use harness::suites::panda::model::{
    Learned, eval_config, net_config, profile_settings, random_windows, time_steps,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tasks::suite::eval::evaluate;
use tasks::suite::obs::Observation;
use tasks::suite::policy::{Policy, Query};

/// The settings of a Panda profile.
fn profile(name: &str) -> Settings {
    profile_settings(name).expect("a panda profile")
}

fn random_set(cfg: &PfpConfig, n: usize) -> TrainSet {
    random_windows(cfg, n, &mut ChaCha8Rng::seed_from_u64(1))
}

/// Seconds per step, per benchmark id: every call's mean (criterion's warm-up calls first,
/// then its 10 samples), for the ratio table.
static SAMPLES: Mutex<BTreeMap<String, Vec<f64>>> = Mutex::new(BTreeMap::new());

/// Counted floating-point operations of one training step, per size (`2 x` the multiply-adds
/// of [`PfpConfig::forward_macs`] times 3 for forward and backward, times the batch).
static FLOPS: Mutex<BTreeMap<String, f64>> = Mutex::new(BTreeMap::new());

/// The machine's fp32 peak over `threads` cores, in GFLOP/s, and how it was derived: the
/// clock `/proc/cpuinfo` gives (its first `cpu MHz`) times the FLOPs a core can issue per
/// cycle by its vector extensions (two FMA pipes: 64 with AVX-512F, 32 with AVX2 and FMA,
/// 8 with SSE only, two 4-wide pipes without FMA). An estimate: the clock boosts or is
/// throttled, and AMD's Zen 4 runs AVX-512 at 32 per cycle.
fn fp32_peak(threads: usize) -> Option<(f64, String)> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let mhz: f64 =
        info.lines().find_map(|l| l.strip_prefix("cpu MHz")?.split(':').nth(1)?.trim().parse().ok())?;
    let flags = info.lines().find_map(|l| l.strip_prefix("flags")).unwrap_or("");
    let has = |f: &str| flags.split_whitespace().any(|x| x == f);
    let (per_cycle, why) = if has("avx512f") {
        (64.0, "AVX-512F: 2 x 16 lanes x FMA")
    } else if has("avx2") && has("fma") {
        (32.0, "AVX2+FMA: 2 x 8 lanes x FMA")
    } else {
        (8.0, "SSE: 2 x 4 lanes")
    };
    let peak = threads as f64 * mhz / 1000.0 * per_cycle;
    Some((peak, format!("{threads} cores x {mhz:.0} MHz x {per_cycle} FLOP/cycle ({why})")))
}

fn record(id: &str, d: Duration, iters: u64) {
    let per = d.as_secs_f64() / iters.max(1) as f64;
    SAMPLES.lock().unwrap().entry(id.to_string()).or_default().push(per);
}

fn threads() -> usize {
    std::env::var("FLOWDISTILL_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// PyTorch's step in a child process (`scripts/bench_torch.py --serve`): one line with a step
/// count in, one line with the seconds those steps took out.
struct Torch {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

fn torch_python() -> Option<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    std::env::var_os("FLOWDISTILL_TORCH_PYTHON")
        .map(PathBuf::from)
        .into_iter()
        .chain([".cache/libtorch/bin/python", ".cache/torch/bin/python"].map(|p| root.join(p)))
        .find(|p| p.is_file())
}

impl Torch {
    fn start(s: &Settings, batch: usize, threads: usize, warmup: usize) -> Result<Self, String> {
        let py = torch_python().ok_or("no python with torch (README, \"Speed\": scripts/libtorch-env)")?;
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/bench_torch.py");
        let json = serde_json::to_string(s).expect("settings serialise");
        let mut child = Command::new(&py)
            .arg(script)
            .args(["--serve", "--settings-json", &json, "--batch", &batch.to_string()])
            .args(["--threads", &threads.to_string(), "--warmup", &warmup.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("{}: {e}", py.display()))?;
        let stdin = child.stdin.take().expect("piped");
        let mut stdout = BufReader::new(child.stdout.take().expect("piped"));
        let mut ready = String::new();
        stdout.read_line(&mut ready).map_err(|e| e.to_string())?;
        if !ready.starts_with("ready") {
            return Err(format!("bench_torch.py did not start: {ready:?}"));
        }
        eprintln!("pytorch: {}", ready.trim());
        Ok(Self { child, stdin, stdout })
    }
    fn steps(&mut self, n: u64) -> Duration {
        writeln!(self.stdin, "{n}").expect("bench_torch.py reads");
        let mut line = String::new();
        self.stdout.read_line(&mut line).expect("bench_torch.py answers");
        Duration::from_secs_f64(line.trim().parse().expect("seconds"))
    }
}

impl Drop for Torch {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "0");
        let _ = self.child.wait();
    }
}

/// The backends this build has.
fn backends() -> Vec<Backend> {
    [Backend::Libtorch, Backend::Flex].into_iter().filter(|b| b.built()).collect()
}

/// One size: each backend's step and PyTorch's, under `group/size/...`.
fn bench_size(c: &mut Criterion, size: &str, s: &Settings, cfg: &PfpConfig, batch: usize, warmup: usize) {
    let n = threads();
    let mut g = c.benchmark_group("pfp_train_step");
    g.sample_size(10);
    let optim = OptimConfig { batch_size: batch, ..harness::core::learning::expert_optim(s) };
    let (encoder, unet) = cfg.forward_macs();
    FLOPS.lock().unwrap().insert(size.to_string(), 2.0 * 3.0 * batch as f64 * (encoder + unet) as f64);
    let data = random_set(cfg, 2 * batch);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().expect("a pool");
    for backend in backends() {
        let compute = Compute::new(backend, n).expect("built");
        // libtorch runs its first steps in a process at half speed or less (measured: 0.28-0.30
        // s a step for criterion's first 10 s, 0.14 s after), so every backend gets the same
        // untimed warm-up first (40 steps of the cpu net, 2 of the paper-size one); PyTorch's
        // child warms up likewise.
        pool.install(|| {
            compute.bind_thread();
            time_steps(cfg, &optim, &data, &compute, warmup)
        });
        let id = format!("{size}/{}", backend.name());
        g.bench_function(&id, |b| {
            b.iter_custom(|iters| {
                let d = pool.install(|| {
                    compute.bind_thread();
                    time_steps(cfg, &optim, &data, &compute, iters as usize)
                });
                record(&id, d, iters);
                d
            })
        });
    }
    match Torch::start(s, batch, n, warmup) {
        Ok(mut torch) => {
            let id = format!("{size}/pytorch");
            g.bench_function(&id, |b| {
                b.iter_custom(|iters| {
                    let d = torch.steps(iters);
                    record(&id, d, iters);
                    d
                })
            });
        }
        Err(why) => eprintln!("pytorch: skipped: {why}"),
    }
    g.finish();
}

fn training(c: &mut Criterion) {
    let s = profile("cpu");
    let cfg = net_config(&s, false, 0);
    bench_size(c, "cpu_profile", &s, &cfg, s.get(harness::core::settings::key::BATCH_SIZE), 40);
    if std::env::var_os("FLOWDISTILL_BENCH_PAPER").is_some() {
        let s = profile("paper");
        let cfg = net_config(&s, false, 0);
        let batch =
            std::env::var("FLOWDISTILL_BENCH_PAPER_BATCH").ok().and_then(|v| v.parse().ok()).unwrap_or(8);
        bench_size(c, &format!("paper_size_batch{batch}"), &s, &cfg, batch, 2);
    }
    ratios();
}

/// Each backend's median seconds per step against PyTorch's of the same size, as
/// `0.85x PyTorch` (its speed relative to PyTorch's).
fn ratios() {
    let samples = SAMPLES.lock().unwrap();
    // The last 10 calls are criterion's samples.
    let median = |v: &Vec<f64>| {
        let mut v = v[v.len().saturating_sub(10)..].to_vec();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    if samples.is_empty() {
        return; // filtered out
    }
    let mut sizes: Vec<&str> = samples.keys().filter_map(|k| k.split_once('/').map(|p| p.0)).collect();
    sizes.dedup();
    let peak = fp32_peak(threads());
    println!("\npfp_train_step, {} threads: median seconds per step, speed relative to PyTorch", threads());
    match &peak {
        Some((p, how)) => println!("  fp32 peak {p:.0} GFLOP/s = {how}"),
        None => println!("  fp32 peak unknown (no /proc/cpuinfo)"),
    }
    let flops = FLOPS.lock().unwrap();
    for size in sizes {
        let torch = samples.get(&format!("{size}/pytorch")).map(median);
        let counted = flops.get(size).copied();
        if let Some(f) = counted {
            println!(
                "  {size}: {:.2} GFLOP a step (counted multiply-adds x 2, forward and backward)",
                f / 1e9
            );
        }
        for (k, v) in samples.iter().filter(|(k, _)| k.starts_with(&format!("{size}/"))) {
            let m = median(v);
            let rate = match (counted, &peak) {
                (Some(f), Some((p, _))) => {
                    format!("  {:6.1} GFLOP/s = {:4.1}% of peak", f / m / 1e9, 100.0 * f / m / 1e9 / p)
                }
                (Some(f), None) => format!("  {:6.1} GFLOP/s", f / m / 1e9),
                _ => String::new(),
            };
            match torch {
                Some(t) if !k.ends_with("/pytorch") => {
                    println!("  {k:<36} {m:>9.4} s  {:.2}x PyTorch{rate}", t / m)
                }
                _ => println!("  {k:<36} {m:>9.4} s  {:>13}{rate}", ""),
            }
        }
    }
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
    let hist = observations(&cfg, 100);
    let n = threads();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().expect("a pool");
    for backend in backends() {
        let compute = Compute::new(backend, n).expect("built");
        let plain: Device = compute.plain().clone();
        let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(0), &plain);
        let mut policy = Learned::new(
            &net,
            harness::core::learning::sampler(&s),
            Vec::new(),
            plain.clone(),
            "bench".into(),
        );
        for i in 0..100 {
            policy.seed_slot(i, i as u64);
        }
        let queries: Vec<Query<'_>> =
            hist.iter().enumerate().map(|(slot, h)| Query { slot, step: 9, history: h }).collect();
        let name = backend.name();
        g.bench_function(format!("batch_100/{name}"), |b| {
            b.iter(|| {
                pool.install(|| {
                    compute.bind_thread();
                    black_box(policy.act(&queries))
                })
            })
        });
        g.bench_function(format!("batch_1_x100/{name}"), |b| {
            b.iter(|| {
                pool.install(|| {
                    compute.bind_thread();
                    for q in &queries {
                        black_box(policy.act(std::slice::from_ref(q)));
                    }
                })
            })
        });
    }
    g.finish();
}

/// Whole evaluation episodes: 8 close_door episodes of a freshly initialised cpu-profile
/// policy in lock-step (physics and clouds on the pool, one batched policy call per
/// decision; an untrained policy runs each episode to the task's 200-step limit), on each
/// backend. Prints episodes per second.
fn episodes(c: &mut Criterion) {
    let mut g = c.benchmark_group("pfp_eval_episodes");
    g.sample_size(10);
    let s = profile("cpu");
    let cfg = net_config(&s, false, 0);
    let task = tasks::suite::find("close_door").expect("a task");
    let eps: Vec<(u64, u64)> = (0..8).map(|i| (i, tasks::suite::eval_seed(0, i))).collect();
    let n = threads();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().expect("a pool");
    let mut rates = Vec::new();
    for backend in backends() {
        let compute = Compute::new(backend, n).expect("built");
        let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(0), compute.plain());
        let id = format!("close_door_8/{}", backend.name());
        g.bench_function(&id, |b| {
            b.iter_custom(|iters| {
                let start = Instant::now();
                for _ in 0..iters {
                    let mut policy = Learned::new(
                        &net,
                        harness::core::learning::sampler(&s),
                        Vec::new(),
                        compute.plain().clone(),
                        "bench".into(),
                    );
                    pool.install(|| {
                        compute.bind_thread();
                        black_box(evaluate(task, &eps, &mut policy, &eval_config(&s)).expect("runs"))
                    });
                }
                let d = start.elapsed();
                record(&id, d, iters);
                d
            })
        });
        rates.push(id);
    }
    g.finish();
    let samples = SAMPLES.lock().unwrap();
    if rates.iter().all(|id| !samples.contains_key(id)) {
        return;
    }
    println!("\npfp_eval_episodes, {n} threads: episodes per second (8 lock-step episodes of 200 steps)");
    for id in rates {
        let Some(v) = samples.get(&id) else { continue }; // filtered out
        let mut v = v.clone();
        v.sort_by(f64::total_cmp);
        println!("  {id:<36} {:>7.2} episodes/s", 8.0 / v[v.len() / 2]);
    }
}

criterion_group!(benches, training, evaluation, episodes);
criterion_main!(benches);
