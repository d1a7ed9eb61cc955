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
pub mod net;
pub mod sampler;
pub mod train;

use burn::tensor::{Device, Tensor, TensorData};

use self::net::VelocityNet;
use self::sampler::{Integration, SamplerConfig, integrate};
use self::train::Batch;

pub use self::net::NetError;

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
