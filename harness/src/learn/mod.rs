//! What is learned: networks, objectives, samplers and the training loop, generic over the
//! velocity network and the device. Nothing here reads a spec or touches the disk.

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

/// Teacher velocities for every row of `batch`: the rows of task `k` go to `experts[k]`
/// (Eq. 5's `v_{theta_k(z1)}`). Experts see no conditioning.
pub fn teacher_velocity<N: VelocityNet>(experts: &[N], batch: &Batch) -> Tensor<2> {
    let parts: Vec<Tensor<2>> = batch
        .segments
        .iter()
        .map(|&(k, start, len)| {
            experts[k].forward(Batch::rows(&batch.zt, start, len), Batch::rows(&batch.t, start, len), None)
        })
        .collect();
    Tensor::cat(parts, 0)
}

/// Integrates Eq. 1 with `net` from `x0` (`n` rows of width `d`), conditioned on `cond`
/// (one `[C]` row for all, or none). Runs on `device` without autodiff.
pub fn sample_flow<N: VelocityNet>(
    net: &N,
    cfg: &SamplerConfig,
    x0: Vec<f32>,
    d: usize,
    cond: Option<&[f32]>,
    device: &Device,
    keep_states: bool,
) -> Integration {
    let n = x0.len() / d;
    let cond_t = cond.map(|c| {
        let rows: Vec<f32> = (0..n).flat_map(|_| c.iter().copied()).collect();
        Tensor::<2>::from_data(TensorData::new(rows, [n, c.len()]), device)
    });
    integrate(
        cfg,
        x0,
        |x, t| {
            let z = Tensor::<2>::from_data(TensorData::new(x.to_vec(), [n, d]), device);
            let tt = Tensor::<2>::full([n, 1], t as f32, device);
            net.forward(z, tt, cond_t.clone()).into_data().try_into_vec::<f32>().expect("f32 velocities")
        },
        keep_states,
    )
}
