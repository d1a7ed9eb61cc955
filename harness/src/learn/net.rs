//! Velocity networks and their seeded initialisation.
//!
//! Every network here is initialised from a caller-owned RNG, never from the backend's
//! global one: cells train in parallel, and a cell's weights must be a function of its seed
//! alone.

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;

/// Why a network could not be built or restored.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("cannot serialise the checkpoint: {0}")]
    Save(String),
    #[error("cannot load the checkpoint: {0}")]
    Load(String),
    #[error("the checkpoint does not fit the network: {0}")]
    Mismatch(String),
}

/// A conditional velocity field `v_theta(z_t, t | s)`, in two stages: [`encode`]
/// (observation -> condition vector, once per sample) and [`velocity`] (once per ODE step).
///
/// Shapes: the observation is `[B, O]` or `None`; `encode` returns `[B, C_obs]` or `None`.
/// `z` is `[B, D]` (the flow variable: an action, flattened), `t` is `[B, 1]`, `cond` is
/// `[B, C]` (the encoded observation, then the task id if the student is given it) or
/// `None`. [`velocity_features`] returns the velocity `[B, D]` and the features of the last
/// hidden layer `[B, H]` (where knowledge amalgamation attaches; it may attach to the
/// condition vector instead).
///
/// [`encode`]: Self::encode
/// [`velocity`]: Self::velocity
/// [`velocity_features`]: Self::velocity_features
pub trait VelocityNet: Module + burn::module::ModuleDisplay + Clone + Send + std::fmt::Debug {
    fn encode(&self, obs: Option<Tensor<2>>) -> Option<Tensor<2>>;

    fn velocity_features(
        &self,
        z: Tensor<2>,
        t: Tensor<2>,
        cond: Option<Tensor<2>>,
    ) -> (Tensor<2>, Tensor<2>);

    fn velocity(&self, z: Tensor<2>, t: Tensor<2>, cond: Option<Tensor<2>>) -> Tensor<2> {
        self.velocity_features(z, t, cond).0
    }

    /// `H`, the width of the features [`velocity_features`](Self::velocity_features) returns.
    fn feature_dim(&self) -> usize;
}

/// An empty in-memory safetensors store to save a checkpoint into. Its metadata is one
/// entry: burn's default three sit in a `HashMap`, whose order (and so the file's bytes)
/// changes from run to run although the weights do not.
pub fn checkpoint_store() -> burn::store::SafetensorsStore {
    burn::store::SafetensorsStore::from_bytes(None)
        .clear_metadata()
        .metadata("producer", "flowdistill (burn 0.22.1)")
}

/// `n` draws uniform in `+-1/sqrt(fan_in)`: PyTorch's default init of linear and conv
/// weights and biases.
pub fn pytorch_uniform<R: Rng + ?Sized>(rng: &mut R, n: usize, fan_in: usize) -> Vec<f32> {
    let bound = 1.0 / (fan_in as f32).sqrt();
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

/// A `Linear` layer initialised like PyTorch's default (uniform in `+-1/sqrt(d_in)` for
/// weights and biases), from `rng`.
pub fn seeded_linear<R: Rng + ?Sized>(rng: &mut R, d_in: usize, d_out: usize, device: &Device) -> Linear {
    let w = pytorch_uniform(rng, d_in * d_out, d_in);
    let b = pytorch_uniform(rng, d_out, d_in);
    Linear {
        weight: Param::from_tensor(Tensor::from_data(TensorData::new(w, [d_in, d_out]), device)),
        bias: Some(Param::from_tensor(Tensor::from_data(TensorData::new(b, [d_out]), device))),
    }
}

/// Sinusoidal embedding of `t` (`[B, 1]` -> `[B, dim]`), as in Diffusion Policy / PFP:
/// `[sin(s t f_i), cos(s t f_i)]` with `f_i = 10000^(-i / (dim/2 - 1))`.
pub fn sinusoidal_embedding(t: Tensor<2>, dim: usize, scale: f32) -> Tensor<2> {
    let half = dim / 2;
    let denom = (half.max(2) - 1) as f32;
    let freqs: Vec<f32> = (0..half).map(|i| (-(10000f32).ln() * i as f32 / denom).exp() * scale).collect();
    let device = t.device();
    let f = Tensor::<2>::from_data(TensorData::new(freqs, [1, half]), &device);
    let arg = t.matmul(f);
    Tensor::cat(vec![arg.clone().sin(), arg.cos()], 1)
}

/// Configuration of [`ToyMlp`].
#[derive(Debug, Clone, PartialEq)]
pub struct ToyMlpConfig {
    /// Width of the flow variable `D` (1 for the toy).
    pub d_action: usize,
    /// Width of the condition vector `C` (observation and task id; 0: unconditioned).
    pub d_cond: usize,
    pub hidden: usize,
    pub layers: usize,
    pub time_dim: usize,
    pub time_scale: f32,
}

impl ToyMlpConfig {
    pub fn init<R: Rng + ?Sized>(&self, rng: &mut R, device: &Device) -> ToyMlp {
        let mut hidden = Vec::with_capacity(self.layers);
        let mut d_in = self.d_action + self.time_dim + self.d_cond;
        for _ in 0..self.layers {
            hidden.push(seeded_linear(rng, d_in, self.hidden, device));
            d_in = self.hidden;
        }
        let out = seeded_linear(rng, self.hidden, self.d_action, device);
        ToyMlp { hidden, out, time_dim: self.time_dim, time_scale: self.time_scale, width: self.hidden }
    }

    /// Bytes a training step of a net of `params` parameters at `batch` may hold at its
    /// peak, with `frozen` parameters of teachers beside it: five copies of the weights
    /// (gradients, AdamW's moments, the EMA) and the teachers', and per example twice its
    /// input and every hidden layer's output before and after SiLU.
    pub fn training_peak_bytes(&self, params: usize, frozen: usize, batch: usize) -> u64 {
        let per_example =
            2 * (self.d_action + self.time_dim + self.d_cond + 2 * self.hidden * self.layers) + 8;
        4 * (5 * params as u64 + frozen as u64 + (batch as u64).saturating_mul(per_example as u64))
    }
}

/// The toy's velocity net: an MLP on `(z, sinusoidal(t)[, cond])` with SiLU activations.
#[derive(Module, Debug)]
pub struct ToyMlp {
    hidden: Vec<Linear>,
    out: Linear,
    #[module(skip)]
    time_dim: usize,
    #[module(skip)]
    time_scale: f32,
    #[module(skip)]
    width: usize,
}

impl VelocityNet for ToyMlp {
    /// The toy's observation (none in the paper's toy) is its own condition vector.
    fn encode(&self, obs: Option<Tensor<2>>) -> Option<Tensor<2>> {
        obs
    }

    fn velocity_features(
        &self,
        z: Tensor<2>,
        t: Tensor<2>,
        cond: Option<Tensor<2>>,
    ) -> (Tensor<2>, Tensor<2>) {
        let temb = sinusoidal_embedding(t, self.time_dim, self.time_scale);
        let mut parts = vec![z, temb];
        parts.extend(cond);
        let mut h = Tensor::cat(parts, 1);
        for layer in &self.hidden {
            h = silu(layer.forward(h));
        }
        (self.out.forward(h.clone()), h)
    }

    fn feature_dim(&self) -> usize {
        self.width
    }
}
