//! What is learned: networks, objectives, samplers and the training loop, generic over the
//! velocity network and the device. Nothing here reads a spec or touches the disk.
//!
//! Conditioning has two parts: the observation `s` (a batch of flat rows `[B, O]`, none for
//! the toy), which a net turns into its condition vector once per sample with
//! [`VelocityNet::encode`], and, for students that are given it, the task id (one-hot
//! `[B, K]`). Experts see the observation only.

pub mod amalgam;
pub mod fused;
pub mod lambda;
pub mod loss;
pub mod methods;
pub mod net;
pub mod pfp;
pub mod sampler;
pub mod train;

use burn::tensor::{Device, Tensor, TensorData};

use self::net::VelocityNet;
use self::sampler::{Integration, SamplerConfig, integrate};
use self::train::Batch;

pub use self::net::NetError;

/// Bumped whenever the learning core (losses, training loop, samplers, networks) would give
/// other numbers for the same settings: part of every cell's hash.
pub const LEARN_VERSION: &str = "learn-7";

/// A seed for one purpose, derived from a cell's seed: every random stream of a cell is a
/// function of `(seed, purpose)`, so the same data reaches an expert and its students.
pub fn derive_seed(seed: u64, purpose: &str) -> u64 {
    let mut h = blake3::Hasher::new();
    h.update(&seed.to_le_bytes());
    h.update(purpose.as_bytes());
    u64::from_le_bytes(h.finalize().as_bytes()[..8].try_into().expect("8 bytes"))
}

/// The random stream of `(seed, purpose)`.
pub fn seeded(seed: u64, purpose: &str) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    rand_chacha::ChaCha8Rng::seed_from_u64(derive_seed(seed, purpose))
}

/// Which burn backend runs the networks. `flex` (pure Rust) is built everywhere; the
/// libtorch ones exist in a build with the `libtorch` feature, which `./flowdistill` makes
/// when `--backend libtorch` or `--backend libtorch-cuda` is asked for (it fetches the PyPI
/// `torch` wheel whose libtorch burn's `tch` crate expects, like MuJoCo).
///
/// Not part of a cell's id: the same cell on two backends gives the same result up to
/// floating-point rounding (tested: `backend` tests). Each cell records the backend it ran on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Backend {
    /// burn-flex on the CPU (the default).
    #[default]
    Flex,
    /// burn-tch, libtorch on the CPU.
    Libtorch,
    /// burn-tch, libtorch on CUDA device 0.
    LibtorchCuda,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::Libtorch => "libtorch",
            Backend::LibtorchCuda => "libtorch-cuda",
        }
    }
    /// Whether this binary was built with it.
    pub fn built(self) -> bool {
        match self {
            Backend::Flex => true,
            Backend::Libtorch | Backend::LibtorchCuda => cfg!(feature = "libtorch"),
        }
    }
}

/// The environment variables that choose libtorch's CPU kernels: ATen's own vectorised ops
/// (`ATEN_CPU_CAPABILITY`), MKL's BLAS (`MKL_ENABLE_INSTRUCTIONS`, the highest instruction
/// set it may dispatch to, and `MKL_CBWR`, its conditional numerical reproducibility) and
/// oneDNN's convolutions (`ONEDNN_MAX_CPU_ISA`). Unset, libtorch picks kernels by the CPU it
/// finds, and the bits of a result change with them (docs/backends.md),
/// so the manifest records their values beside the CPU's model, family and vector extensions.
/// The binary sets none of them; the launcher (`./flowdistill`) sets `ATEN_CPU_CAPABILITY=avx2
/// ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2` on a CPU with AVX-512 where they are
/// unset: measured there, they gave four expert cells the successes an unpinned AVX2 machine
/// had given. `MKL_CBWR` is not set: the pins with it changed the bits on an AVX2 machine.
pub const KERNEL_ENV: [&str; 4] =
    ["ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA"];

/// Where networks run: the one place the backend is chosen. Training uses the same device
/// with autodiff (burn's own autodiff on every backend, so the gradients are computed by the
/// same code everywhere).
#[derive(Debug, Clone)]
pub struct Compute {
    device: Device,
    backend: Backend,
    /// libtorch's intra-op threads per cell.
    threads: usize,
}

impl Default for Compute {
    fn default() -> Self {
        Self { device: Device::flex(), backend: Backend::Flex, threads: 1 }
    }
}

/// Keeps the memory a training step frees in the process for the next step to reuse.
///
/// glibc's `malloc` serves every buffer above its mmap threshold with a fresh `mmap` and
/// returns it with `munmap` when freed, and gives the kernel back whatever lies free at the top
/// of its heap above its trim threshold; a training step allocates and frees its activations
/// and gradients (up to 8 MiB each at the cpu profile) hundreds of times, so each came back as
/// fresh pages that the kernel faulted in and zeroed (the threads contending for the process's
/// memory map), about a hundred thousand faults in 40 steps. Raising the mmap threshold to its
/// largest (32 MiB on 64-bit) and the trim threshold out of reach keeps them in the heap
/// (measured: docs/decisions/0004-fused-ops.md). Larger buffers (the paper profile's) still go
/// through `mmap`. Once per process; a no-op off glibc.
pub fn keep_freed_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: mallopt only sets allocator parameters, and glibc takes its arena lock for
        // it, so allocations on other threads meanwhile are safe.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        }
    });
}

impl Compute {
    /// The device of `backend`. `threads` is how many threads one cell's network may use:
    /// libtorch's intra-op pool is sized to it (flex runs on the engine's pool already).
    /// Fails with the reason when this binary lacks the backend or CUDA is absent.
    pub fn new(backend: Backend, threads: usize) -> Result<Self, String> {
        keep_freed_memory();
        if !backend.built() {
            return Err(format!(
                "this binary was built without the {} backend; run it through ./flowdistill, \
                 which builds it (with the libtorch feature) when --backend {} is asked for",
                backend.name(),
                backend.name()
            ));
        }
        let device = match backend {
            Backend::Flex => Device::flex(),
            #[cfg(feature = "libtorch")]
            Backend::Libtorch => {
                tch::set_num_threads(threads.max(1) as i32);
                #[allow(deprecated)]
                // burn-tch is deprecated in 0.22; chosen by measurement (ARCHITECTURE.md)
                Device::libtorch()
            }
            #[cfg(feature = "libtorch")]
            Backend::LibtorchCuda => {
                if !cuda_available() {
                    return Err(
                        "--backend libtorch-cuda: libtorch finds no CUDA device on this machine".into()
                    );
                }
                tch::set_num_threads(threads.max(1) as i32);
                #[allow(deprecated)]
                Device::libtorch_cuda(0)
            }
            #[cfg(not(feature = "libtorch"))]
            _ => unreachable!("checked above: {threads}"),
        };
        Ok(Self { device, backend, threads: threads.max(1) })
    }
    /// Sizes libtorch's intra-op pool for ops called from this thread (OpenMP's thread count
    /// is a per-thread setting, so each engine worker calls this before its cell; a no-op for
    /// flex, which runs on the worker's rayon pool).
    pub fn bind_thread(&self) {
        #[cfg(feature = "libtorch")]
        if self.backend != Backend::Flex {
            tch::set_num_threads(self.threads as i32);
        }
    }
    /// The device without autodiff: data, teachers, evaluation.
    pub fn plain(&self) -> &Device {
        &self.device
    }
    /// The same device with autodiff, for the model being trained.
    pub fn autodiff(&self) -> Device {
        self.device.clone().autodiff()
    }
    /// Whether the network runs on a GPU (its memory is the device's, not the machine's).
    pub fn on_gpu(&self) -> bool {
        self.backend == Backend::LibtorchCuda
    }
    /// The threads one cell's network may use (libtorch's intra-op pool).
    pub fn threads(&self) -> usize {
        self.threads
    }
    /// The backend's name, for the archive.
    pub fn name(&self) -> &'static str {
        self.backend.name()
    }
}

/// Whether a CUDA device is usable through libtorch (false in a build without it).
pub fn cuda_available() -> bool {
    #[cfg(feature = "libtorch")]
    {
        tch::Cuda::is_available()
    }
    #[cfg(not(feature = "libtorch"))]
    {
        false
    }
}

/// The condition vector of a net: its encoding of the observation, then the task id when
/// given, concatenated (`[B, C]`), or none when both are absent.
pub fn condition(encoded: Option<Tensor<2>>, task: Option<Tensor<2>>) -> Option<Tensor<2>> {
    match (encoded, task) {
        (None, None) => None,
        (Some(x), None) | (None, Some(x)) => Some(x),
        (Some(a), Some(b)) => Some(Tensor::cat(vec![a, b], 1)),
    }
}

/// Rows `[start, start + len)` of an optional batch tensor.
fn rows_of(x: &Option<Tensor<2>>, start: usize, len: usize) -> Option<Tensor<2>> {
    x.as_ref().map(|x| Batch::rows(x, start, len))
}

/// Teacher velocities for every row of `batch`: the rows of task `k` go to `experts[k]`
/// (Eq. 5's `v_{theta_k(z1)}`), each seeing the rows' observation (never the task id).
pub fn teacher_velocity<N: VelocityNet>(experts: &[N], batch: &Batch) -> Tensor<2> {
    let parts: Vec<Tensor<2>> = batch
        .segments
        .iter()
        .map(|&(k, start, len)| {
            let e = &experts[k];
            let cond = e.encode(rows_of(&batch.obs, start, len));
            e.velocity(Batch::rows(&batch.zt, start, len), Batch::rows(&batch.t, start, len), cond)
        })
        .collect();
    Tensor::cat(parts, 0)
}

/// Integrates Eq. 1 with `net` from `x0` (`n` rows of width `d`), conditioned on `cond`
/// (one row per sample, `[n, C]`, already on `device`; none when unconditioned). The
/// condition is built once, outside the ODE steps. Runs without autodiff.
pub fn sample_flow<N: VelocityNet>(
    net: &N,
    cfg: &SamplerConfig,
    x0: Vec<f32>,
    d: usize,
    cond: Option<Tensor<2>>,
    device: &Device,
    keep_states: bool,
) -> Integration {
    let n = x0.len() / d;
    if let Some(c) = &cond {
        assert_eq!(c.dims()[0], n, "one condition row per sample");
    }
    integrate(
        cfg,
        x0,
        |x, t| {
            let z = Tensor::<2>::from_data(TensorData::new(x.to_vec(), [n, d]), device);
            let tt = Tensor::<2>::full([n, 1], t as f32, device);
            net.velocity(z, tt, cond.clone()).into_data().try_into_vec::<f32>().expect("f32 velocities")
        },
        keep_states,
    )
}

#[cfg(test)]
mod tests {
    use super::amalgam::{AmalgamStudent, CommonFeatureBlock, FeatureSite, amalgam_loss};
    use super::loss::DimWeights;
    use super::net::ToyMlpConfig;
    use super::train::{Batcher, TrainSet};
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// A batch of two tasks with a 2-D observation per row, and a one-hot task id.
    fn batch(device: &Device) -> Batch {
        let mut data = TrainSet::new(1, 2, 2);
        for i in 0..12 {
            let k = i % 2;
            let onehot = if k == 0 { [1.0, 0.0] } else { [0.0, 1.0] };
            data.push(k, &[k as f32 * 4.0 - 2.0], &[i as f32 * 0.1, -(i as f32) * 0.2], &onehot);
        }
        Batcher::new(&data, 12).next(&mut ChaCha8Rng::seed_from_u64(4), device)
    }

    fn expert(seed: u64, d_cond: usize, device: &Device) -> net::ToyMlp {
        ToyMlpConfig { d_action: 1, d_cond, hidden: 8, layers: 2, time_dim: 4, time_scale: 20.0 }
            .init(&mut ChaCha8Rng::seed_from_u64(seed), device)
    }

    /// Each row's teacher is its task's expert, fed that row's observation (not the task id).
    #[test]
    fn experts_see_the_observation_of_their_rows() {
        let dev = Device::flex();
        let b = batch(&dev);
        let experts = [expert(1, 2, &dev), expert(2, 2, &dev)];
        let got = values(teacher_velocity(&experts, &b));
        for &(k, start, len) in &b.segments {
            let obs = b.obs.as_ref().map(|o| Batch::rows(o, start, len));
            let e = &experts[k];
            let want = values(e.velocity(
                Batch::rows(&b.zt, start, len),
                Batch::rows(&b.t, start, len),
                e.encode(obs),
            ));
            assert_eq!(&got[start..start + len], &want[..], "task {k}");
            // Another observation gives another velocity: the observation is used.
            let zero = Some(Tensor::<2>::zeros([len, 2], &dev));
            let blind =
                values(e.velocity(Batch::rows(&b.zt, start, len), Batch::rows(&b.t, start, len), zero));
            assert_ne!(&got[start..start + len], &blind[..]);
        }
        // A student's condition is the encoded observation, then the task id.
        let student = expert(3, 4, &dev);
        let cond = values(b.condition(&student).unwrap());
        let (obs, id) = (values(b.obs.clone().unwrap()), values(b.task_id.clone().unwrap()));
        for r in 0..12 {
            assert_eq!(&cond[r * 4..r * 4 + 2], &obs[r * 2..r * 2 + 2]);
            assert_eq!(&cond[r * 4 + 2..r * 4 + 4], &id[r * 2..r * 2 + 2]);
        }
    }

    /// The common feature block can sit on the condition vector: its widths are the
    /// conditions' (the student's 4, the experts' 2), and the loss is finite on both sites.
    #[test]
    fn amalgamation_attaches_to_the_hidden_layer_or_the_condition() {
        let dev = Device::flex();
        let b = batch(&dev);
        let experts = [expert(1, 2, &dev), expert(2, 2, &dev)];
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (site, student_dim, expert_dim) in [(FeatureSite::Hidden, 8, 8), (FeatureSite::Condition, 4, 2)] {
            let student = AmalgamStudent {
                net: expert(3, 4, &dev),
                block: CommonFeatureBlock::new(&mut rng, student_dim, &[expert_dim, expert_dim], 4, &dev),
            };
            let l = amalgam_loss(&student, &experts, &b, site, &DimWeights::Uniform);
            for (what, x) in [("output", l.output), ("mmd", l.mmd), ("recon", l.recon)] {
                let v = x.into_scalar::<f32>();
                assert!(v.is_finite() && v >= 0.0, "{site:?} {what}: {v}");
            }
        }
    }
}

/// The same training on two backends: velocity distillation (Eq. 6, lambda 0.5, two
/// experts, each row routed to its own) of a small PointFlowMatch net for 50 AdamW steps,
/// from the same seeds and data. Initial weights are made on the host from seeded streams,
/// so both start equal; the losses then agree to within rounding: the first to
/// [`FIRST_TOL`], every one of the 50 to [`CURVE_TOL`] (relative).
#[cfg(test)]
mod backend_tests {
    use super::methods::{Method, Run, train_method};
    use super::pfp::{PfpConfig, tests::tiny};
    use super::sampler::{SamplerConfig, Solver, TimeGrid};
    use super::train::{OptimConfig, TrainSet};
    use super::*;
    use crate::learn::lambda::LambdaSchedule;
    use rand::Rng;

    const FIRST_TOL: f64 = 1e-5;
    const CURVE_TOL: f64 = 1e-4;

    fn losses(compute: &Compute) -> Vec<(usize, f64)> {
        let cfg = PfpConfig { points: 32, ..tiny() };
        let (plain, ad) = (compute.plain(), compute.autodiff());
        let teachers =
            [cfg.init(&mut seeded(7, "expert 0"), plain), cfg.init(&mut seeded(7, "expert 1"), plain)];
        let net = cfg.init(&mut seeded(7, "student"), &ad);
        let mut rng = seeded(7, "data");
        let mut data = TrainSet::new(cfg.flow_width(), cfg.obs_width(), 0);
        for i in 0..64 {
            let k = i % 2;
            let obs: Vec<f32> =
                (0..cfg.obs_width()).map(|_| rng.random_range(-0.5..0.5) + 0.2 * k as f32).collect();
            let act: Vec<f32> = (0..cfg.flow_width()).map(|_| rng.random_range(-0.5..0.5)).collect();
            data.push(k, &act, &obs, &[]);
        }
        let optim = OptimConfig {
            steps: 50,
            batch_size: 16,
            lr: 1e-3,
            weight_decay: 1e-6,
            beta1: 0.95,
            beta2: 0.999,
            eps: 1e-8,
            warmup_steps: 5,
            cosine: true,
            ema_decay: 0.99,
            ema_power: 0.75,
            divergence_threshold: 1e6,
            task_steps: Vec::new(),
        };
        let sampler = SamplerConfig { solver: Solver::Euler, grid: TimeGrid::Exp, steps: 4 };
        let weights = crate::learn::pfp::pfp_weights(cfg.horizon);
        let run = Run {
            teachers: &teachers,
            optim: &optim,
            sampler: &sampler,
            weights: &weights,
            log_every: 1,
            plain,
            autodiff: &ad,
            validation: &[],
            checkpoints: None,
        };
        let method = Method::Velocity { lambda: LambdaSchedule::Constant { value: 0.5 } };
        let (mut a, mut b, mut c) = (seeded(7, "init"), seeded(7, "train"), seeded(7, "gen"));
        train_method(&method, net, data, &run, &mut a, &mut b, &mut c, &mut Vec::new()).expect("trains").curve
    }

    fn agree(a: &[(usize, f64)], b: &[(usize, f64)], names: (&str, &str)) {
        assert_eq!(a.len(), 50, "one loss per step");
        assert_eq!(a.len(), b.len());
        let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(1e-12);
        let first = rel(a[0].1, b[0].1);
        let worst = a.iter().zip(b).map(|(x, y)| rel(x.1, y.1)).fold(0.0, f64::max);
        eprintln!(
            "{} vs {}: first loss {} vs {} (rel {first:.2e}), worst of 50 rel {worst:.2e}",
            names.0, names.1, a[0].1, b[0].1
        );
        assert!(first <= FIRST_TOL, "first loss differs by {first:.2e} (> {FIRST_TOL})");
        assert!(worst <= CURVE_TOL, "a loss differs by {worst:.2e} (> {CURVE_TOL})");
        assert!(a[49].1 < a[0].1, "it learns: {} -> {}", a[0].1, a[49].1);
    }

    /// Flex against itself on another thread count: the reference run is deterministic.
    #[test]
    fn backend_flex_is_deterministic() {
        let a = losses(&Compute::default());
        let b = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| losses(&Compute::default()));
        assert_eq!(a, b);
    }

    #[test]
    fn backend_agreement_flex_libtorch() {
        if !Backend::Libtorch.built() {
            eprintln!(
                "skipped: this build has no libtorch backend (FLOWDISTILL_BACKEND=libtorch ./flowdistill test backend runs it)"
            );
            return;
        }
        let flex = losses(&Compute::default());
        let torch = losses(&Compute::new(Backend::Libtorch, 1).unwrap());
        agree(&flex, &torch, ("flex", "libtorch"));
    }

    /// A backend this binary lacks is a clear error (the CLI: exit code 2), not a panic.
    #[test]
    fn backend_not_built_is_an_error_naming_the_flag() {
        for b in [Backend::Libtorch, Backend::LibtorchCuda] {
            if b.built() {
                continue;
            }
            let e = Compute::new(b, 1).unwrap_err();
            assert!(e.contains(&format!("--backend {}", b.name())), "{e}");
        }
    }

    /// The GPU smoke test: the same training on CUDA, where libtorch finds a CUDA device.
    #[test]
    fn backend_gpu_smoke_libtorch_cuda() {
        if !Backend::LibtorchCuda.built() {
            eprintln!("skipped: this build has no libtorch backend (README, \"GPU\")");
            return;
        }
        if !cuda_available() {
            eprintln!("skipped: libtorch finds no CUDA device on this machine");
            return;
        }
        let flex = losses(&Compute::default());
        let cuda = losses(&Compute::new(Backend::LibtorchCuda, 1).unwrap());
        agree(&flex, &cuda, ("flex", "libtorch-cuda"));
    }
}
