//! What is learned: networks, objectives, samplers and the training loop, generic over the
//! velocity network and the device. Nothing here reads a spec or touches the disk.
//!
//! Conditioning has two parts: the observation `s` (a batch of flat rows `[B, O]`, none for
//! the toy), which a net turns into its condition vector once per sample with
//! [`VelocityNet::encode`], and, for students that are given it, the task id (one-hot
//! `[B, K]`). Experts see the observation only.

pub mod amalgam;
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

/// Where networks run: the one place the backend is chosen. Today burn's `flex` CPU
/// backend; training uses the same device with autodiff.
#[derive(Debug, Clone)]
pub struct Compute {
    device: Device,
}

impl Default for Compute {
    fn default() -> Self {
        Self { device: Device::flex() }
    }
}

impl Compute {
    /// The device without autodiff: data, teachers, evaluation.
    pub fn plain(&self) -> &Device {
        &self.device
    }
    /// The same device with autodiff, for the model being trained.
    pub fn autodiff(&self) -> Device {
        self.device.clone().autodiff()
    }
    /// The backend's name, for the manifest.
    pub fn name(&self) -> &'static str {
        "flex"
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
