//! PointFlowMatch's policy network (Chisari et al. 2024), in burn: a PointNet encoder
//! without T-nets and diffusion_policy's `ConditionalUnet1D` with FiLM, as the velocity field
//! of conditional flow matching over a sequence of future poses.
//!
//! Layer order and widths follow `pfp/backbones/pointnet.py` (`PointNetBackbone`) and
//! `diffusion_policy/model/diffusion/conditional_unet1d.py`; every width is a field of
//! [`PfpConfig`], so profiles can size the net ([`PfpConfig::paper`] is PFP's).
//!
//! Shapes. An observation row is `obs_steps` blocks of `[cloud: points x 3, proprio: 10]`,
//! flattened (`[B, S (3 N + 10)]`); [`VelocityNet::encode`] makes the condition
//! `[B, S (F + 10)]` (per step the cloud feature, then the proprioception, as PFP). The flow
//! variable is a pose sequence `[B, T x A]`, row-major over (time, action dimension); the
//! U-Net sees it as `[B, A, T]`. Inputs are expected already centred (PFP subtracts a fixed
//! point from every xyz and 0.5 from the gripper); that is the caller's.
//!
//! Checkpoints: [`checkpoint_bytes`] writes safetensors under PFP's PyTorch names
//! (`obs_encoder.backbone.0.conv1.weight`, `diffusion_net.down_modules.0.0.blocks.0.block.0.weight`,
//! ...) with PyTorch's layouts (Linear `[out, in]`, norms `weight`/`bias`), so a PyTorch
//! user can load them into PFP's `FMPolicy` (`strict=False`: BatchNorm's
//! `num_batches_tracked` is not written); [`load_checkpoint`] reads them back.

use super::fused::{
    batch_norm_rows, batch_norm_rows_max, conv1d, group_norm_mish, group_norm_mish_film, linear_rows, mish,
};
use burn::module::{Module, Param};
use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::nn::{BatchNorm, BatchNormConfig, GroupNorm, GroupNormConfig, Linear, PaddingConfig1d};
use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::net::{
    NetError, VelocityNet, checkpoint_store, pytorch_uniform, seeded_linear, sinusoidal_embedding,
};

/// Widths and shapes of a PFP net.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PfpConfig {
    /// Points per cloud `N`.
    pub points: usize,
    /// Observation steps `S` (PFP: 2).
    pub obs_steps: usize,
    /// Width of the proprioception (PFP: 10).
    pub proprio_dim: usize,
    /// Predicted poses `T` (PFP: 32; divisible by 4).
    pub horizon: usize,
    /// Width of a pose `A` (PFP: 10).
    pub action_dim: usize,
    /// PointNet's shared 1x1 convolutions (PFP: 64, 128, 1024).
    pub pointnet: [usize; 3],
    /// PointNet's head: Mish-Linear to `head[0]`, Mish-Linear to `head[1]` = the cloud
    /// feature `F` (PFP: 512, 256).
    pub head: [usize; 2],
    /// The U-Net's down dims (PFP: 256, 512, 1024).
    pub down_dims: Vec<usize>,
    pub kernel: usize,
    pub groups: usize,
    /// Width of the sinusoidal time embedding (PFP: 256; its MLP is `d -> 4d -> d`).
    pub time_dim: usize,
    /// `t` is multiplied by this before the embedding (PFP: 20).
    pub time_scale: f32,
    /// Extra condition width after the encoding (a student's one-hot task id; 0 otherwise).
    pub extra_cond: usize,
}

impl PfpConfig {
    /// PointFlowMatch's own sizes (73.7 M parameters at 4096 points).
    pub fn paper(points: usize) -> Self {
        PfpConfig {
            points,
            obs_steps: 2,
            proprio_dim: 10,
            horizon: 32,
            action_dim: 10,
            pointnet: [64, 128, 1024],
            head: [512, 256],
            down_dims: vec![256, 512, 1024],
            kernel: 5,
            groups: 8,
            time_dim: 256,
            time_scale: 20.0,
            extra_cond: 0,
        }
    }

    /// Width of one observation row.
    pub fn obs_width(&self) -> usize {
        self.obs_steps * (3 * self.points + self.proprio_dim)
    }
    /// Width of the encoded observation.
    pub fn encoded_width(&self) -> usize {
        self.obs_steps * (self.head[1] + self.proprio_dim)
    }
    /// Width of the flow variable.
    pub fn flow_width(&self) -> usize {
        self.horizon * self.action_dim
    }

    /// Multiply-adds of one forward pass, counted layer by layer (convolutions, matrix
    /// products, linear layers; norms, activations and additions, a few per element, are
    /// left out): `(encoder, per observation row, velocity U-Net, per sample)`. A training
    /// step of batch `B` costs about `3 B (encoder + unet)` multiply-adds (the backward pass
    /// twice the forward: the gradients of inputs and of weights).
    pub fn forward_macs(&self) -> (u64, u64) {
        let [c1, c2, c3] = self.pointnet.map(|c| c as u64);
        let [h0, h1] = self.head.map(|c| c as u64);
        let n = self.points as u64;
        let encoder = self.obs_steps as u64 * (n * (3 * c1 + c1 * c2 + c2 * c3) + c3 * h0 + h0 * h1);
        let (k, td) = (self.kernel as u64, self.time_dim as u64);
        let cond = td + self.encoded_width() as u64 + self.extra_cond as u64;
        let res = |i: u64, o: u64, l: u64| {
            (i * o + o * o) * k * l + cond * 2 * o + if i != o { i * o * l } else { 0 }
        };
        let mut unet = td * 4 * td * 2;
        let mut dims = vec![self.action_dim as u64];
        dims.extend(self.down_dims.iter().map(|&d| d as u64));
        let stages = dims.len() - 1;
        let mut l = self.horizon as u64;
        for (s, w) in dims.windows(2).enumerate() {
            unet += res(w[0], w[1], l) + res(w[1], w[1], l);
            if s + 1 < stages {
                l /= 2;
                unet += w[1] * w[1] * 3 * l;
            }
        }
        let mid = *dims.last().expect("down dims");
        unet += 2 * res(mid, mid, l);
        for (s, w) in dims[1..].windows(2).rev().enumerate() {
            let (di, dout) = (w[0], w[1]);
            unet += res(2 * dout, di, l) + res(di, di, l);
            if s + 1 < stages {
                unet += l * di * di * 4;
                l *= 2;
            }
        }
        let start = dims[1];
        unet += start * start * k * l + start * self.action_dim as u64 * l;
        (encoder, unet)
    }

    /// Floats one example's forward pass leaves behind for its backward (each layer's
    /// output, as autodiff keeps them): the encoder's two per point and channel of each
    /// shared layer (linear, then BatchNorm-ReLU), for every observation step, and about
    /// nine per channel and position of each U-Net residual block (two conv, norm and Mish
    /// triples, the FiLM, the residual and the sum).
    pub fn activations_per_example(&self) -> u64 {
        let [c1, c2, c3] = self.pointnet.map(|c| c as u64);
        let [h0, h1] = self.head.map(|c| c as u64);
        let s = self.obs_steps as u64;
        let encoder = s * (2 * self.points as u64 * (c1 + c2 + c3) + 2 * (h0 + h1));
        let mut dims = vec![self.action_dim as u64];
        dims.extend(self.down_dims.iter().map(|&d| d as u64));
        let (mut unet, mut l) = (0u64, self.horizon as u64);
        for w in dims.windows(2) {
            // Two blocks on the way down and two on the way up (at twice the width in).
            unet += 9 * 4 * w[1] * l + 2 * w[1] * l;
            l = (l / 2).max(1);
        }
        let mid = *dims.last().expect("down dims");
        unet += 9 * 2 * mid * l;
        encoder + unet + (self.flow_width() * 4) as u64
    }

    /// Bytes a training step of a net of `params` parameters at `batch` may hold at its
    /// peak beyond its data, with `frozen` parameters of teachers beside it: the weights,
    /// their gradients, AdamW's two moments and the EMA copy (five of each), the teachers',
    /// and 1.25 times [`Self::activations_per_example`] per example, the teachers' forward
    /// included. Calibrated on `step-cost` (docs/backends.md, "Memory"): above the measured
    /// peak by 17% at the paper's size and 47% at the cpu profile's.
    pub fn training_peak_bytes(&self, params: usize, frozen: usize, batch: usize) -> u64 {
        let per_example = self.activations_per_example() * 5 / 4
            + if frozen > 0 { self.activations_per_example() / 2 } else { 0 };
        4 * (5 * params as u64 + frozen as u64 + (batch as u64).saturating_mul(per_example))
    }

    /// Bytes an evaluation batch of `episodes` (one query each, no autodiff) may hold at its
    /// peak beyond its data: the weights and half the activations per episode (a forward
    /// keeps about two layers' outputs at once). Not calibrated separately.
    pub fn inference_peak_bytes(&self, params: usize, episodes: usize) -> u64 {
        4 * (params as u64 + (episodes as u64).saturating_mul(self.activations_per_example() / 2))
    }

    /// A net with PyTorch's default initialisation (uniform in `+-1/sqrt(fan_in)` for conv
    /// and linear weights and biases; norms at 1 and 0), drawn from `rng`.
    pub fn init<R: Rng + ?Sized>(&self, rng: &mut R, device: &Device) -> PfpNet {
        let [c1, c2, c3] = self.pointnet;
        let obs_encoder = PointNet {
            conv1: seeded_conv(rng, 3, c1, 1, 1, 0, device),
            conv2: seeded_conv(rng, c1, c2, 1, 1, 0, device),
            conv3: seeded_conv(rng, c2, c3, 1, 1, 0, device),
            bn1: BatchNormConfig::new(c1).init(device),
            bn2: BatchNormConfig::new(c2).init(device),
            bn3: BatchNormConfig::new(c3).init(device),
            fc1: seeded_linear(rng, c3, self.head[0], device),
            fc2: seeded_linear(rng, self.head[0], self.head[1], device),
        };
        let cond_dim = self.time_dim + self.encoded_width() + self.extra_cond;
        let (k, g) = (self.kernel, self.groups);
        let mut all = vec![self.action_dim];
        all.extend(&self.down_dims);
        let in_out: Vec<(usize, usize)> = all.windows(2).map(|w| (w[0], w[1])).collect();
        let res = |rng: &mut R, i: usize, o: usize| ResBlock::new(rng, i, o, cond_dim, k, g, device);
        let down_modules = in_out
            .iter()
            .enumerate()
            .map(|(i, &(di, dout))| DownStage {
                res1: res(rng, di, dout),
                res2: res(rng, dout, dout),
                down: (i + 1 < in_out.len())
                    .then(|| Resample { conv: seeded_conv(rng, dout, dout, 3, 2, 1, device) }),
            })
            .collect();
        let mid = *all.last().expect("down dims");
        let mid_modules = vec![res(rng, mid, mid), res(rng, mid, mid)];
        // diffusion_policy: `for ind, (dim_in, dim_out) in enumerate(reversed(in_out[1:]))`,
        // each stage upsampling (its `is_last` never holds for 3 stages).
        let up_modules = in_out[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(ind, &(di, dout))| UpStage {
                res1: res(rng, dout * 2, di),
                res2: res(rng, di, di),
                up: (ind < in_out.len() - 1)
                    .then(|| UpResample { conv: seeded_conv_transpose(rng, di, device) }),
            })
            .collect();
        let start = self.down_dims[0];
        let diffusion_net = Unet {
            time_fc1: seeded_linear(rng, self.time_dim, self.time_dim * 4, device),
            time_fc2: seeded_linear(rng, self.time_dim * 4, self.time_dim, device),
            down_modules,
            mid_modules,
            up_modules,
            final_block: ConvBlock::new(rng, start, start, k, g, device),
            final_out: seeded_conv(rng, start, self.action_dim, 1, 1, 0, device),
        };
        PfpNet { obs_encoder, diffusion_net, cfg: self.clone() }
    }
}

fn seeded_conv<R: Rng + ?Sized>(
    rng: &mut R,
    c_in: usize,
    c_out: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
    device: &Device,
) -> Conv1d {
    let fan_in = c_in * kernel;
    let w = pytorch_uniform(rng, c_out * c_in * kernel, fan_in);
    let b = pytorch_uniform(rng, c_out, fan_in);
    Conv1d {
        weight: Param::from_tensor(Tensor::from_data(TensorData::new(w, [c_out, c_in, kernel]), device)),
        bias: Some(Param::from_tensor(Tensor::from_data(TensorData::new(b, [c_out]), device))),
        stride,
        kernel_size: kernel,
        dilation: 1,
        groups: 1,
        padding: PaddingConfig1d::Explicit(pad, pad),
    }
}

/// diffusion_policy's `Upsample1d`: `ConvTranspose1d(dim, dim, 4, 2, 1)`.
fn seeded_conv_transpose<R: Rng + ?Sized>(rng: &mut R, dim: usize, device: &Device) -> ConvTranspose1d {
    // PyTorch's fan-in of a transposed conv's weight `[in, out, k]` is `out * k`.
    let fan_in = dim * 4;
    let w = pytorch_uniform(rng, dim * dim * 4, fan_in);
    let b = pytorch_uniform(rng, dim, fan_in);
    ConvTranspose1d {
        weight: Param::from_tensor(Tensor::from_data(TensorData::new(w, [dim, dim, 4]), device)),
        bias: Some(Param::from_tensor(Tensor::from_data(TensorData::new(b, [dim]), device))),
        stride: 2,
        kernel_size: 4,
        dilation: 1,
        groups: 1,
        padding: 1,
        padding_out: 0,
        channels: [dim, dim],
    }
}

/// PointNet without T-nets (`PointNetfeat` + Mish-Linear-Mish-Linear).
#[derive(Module, Debug)]
pub struct PointNet {
    conv1: Conv1d,
    conv2: Conv1d,
    conv3: Conv1d,
    bn1: BatchNorm,
    bn2: BatchNorm,
    bn3: BatchNorm,
    fc1: Linear,
    fc2: Linear,
}

impl PointNet {
    /// `[M, N, 3]` clouds (points major, as observations store them) -> `[M, F]` features.
    ///
    /// The 1x1 convolutions are computed as what they are, one matrix product over all
    /// `M * N` points (`[M N, c_in] x [c_in, c_out]`), and BatchNorm normalises each channel
    /// over the same `M * N` rows: the numbers of PFP's `Conv1d(k = 1)` + `BatchNorm1d` on
    /// `[M, 3, N]`, with a matmul's backward instead of a convolution's (a profile of the
    /// training step put the convolutions' weight gradients and layout copies at a fifth of
    /// it; docs/backends.md). BatchNorm and its ReLU are one fused op over those rows
    /// ([`batch_norm_rows`]: no transpose). The parameters stay `Conv1d`'s and `BatchNorm`'s,
    /// so checkpoints keep PFP's names and layouts.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let [m, n, _] = x.dims();
        let x = x.reshape([m * n, 3]);
        let x = batch_norm_rows(linear_rows(&self.conv1, x), &self.bn1, true);
        let x = batch_norm_rows(linear_rows(&self.conv2, x), &self.bn2, true);
        let x = batch_norm_rows_max(linear_rows(&self.conv3, x), &self.bn3, n);
        self.fc2.forward(mish(self.fc1.forward(mish(x))))
    }
}

/// `Conv1dBlock`: Conv1d (same padding) -> GroupNorm -> Mish.
#[derive(Module, Debug)]
pub struct ConvBlock {
    block0: Conv1d,
    block1: GroupNorm,
}

impl ConvBlock {
    fn new<R: Rng + ?Sized>(
        rng: &mut R,
        c_in: usize,
        c_out: usize,
        k: usize,
        g: usize,
        device: &Device,
    ) -> Self {
        ConvBlock {
            block0: seeded_conv(rng, c_in, c_out, k, 1, k / 2, device),
            block1: GroupNormConfig::new(g, c_out).init(device),
        }
    }
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        group_norm_mish(conv1d(&self.block0, x), &self.block1)
    }
    /// [`ConvBlock::forward`], then `* scale + shift` per sample and channel (`[B, C]`).
    fn forward_film(&self, x: Tensor<3>, scale: Tensor<2>, shift: Tensor<2>) -> Tensor<3> {
        group_norm_mish_film(conv1d(&self.block0, x), &self.block1, scale, shift)
    }
}

/// `ConditionalResidualBlock1D` with `cond_predict_scale`: FiLM scale and bias from the
/// global condition between its two conv blocks, and a 1x1 residual conv when the widths
/// differ.
#[derive(Module, Debug)]
pub struct ResBlock {
    blocks: Vec<ConvBlock>,
    cond_encoder: Linear,
    residual_conv: Option<Conv1d>,
    #[module(skip)]
    out_channels: usize,
}

impl ResBlock {
    fn new<R: Rng + ?Sized>(
        rng: &mut R,
        c_in: usize,
        c_out: usize,
        cond_dim: usize,
        k: usize,
        g: usize,
        device: &Device,
    ) -> Self {
        ResBlock {
            blocks: vec![
                ConvBlock::new(rng, c_in, c_out, k, g, device),
                ConvBlock::new(rng, c_out, c_out, k, g, device),
            ],
            cond_encoder: seeded_linear(rng, cond_dim, 2 * c_out, device),
            residual_conv: (c_in != c_out).then(|| seeded_conv(rng, c_in, c_out, 1, 1, 0, device)),
            out_channels: c_out,
        }
    }

    /// `x` `[B, C_in, L]`, `cond_mish` the global condition through its Mish `[B, cond_dim]`
    /// (diffusion_policy's `cond_encoder` is `Mish, Linear` in every block, of the same
    /// condition: [`Unet::forward`] takes the Mish once). FiLM's scale and bias are applied
    /// inside the first conv block's fused GroupNorm + Mish.
    fn forward(&self, x: Tensor<3>, cond_mish: &Tensor<2>) -> Tensor<3> {
        let [b, _] = cond_mish.dims();
        let c = self.out_channels;
        let embed = self.cond_encoder.forward(cond_mish.clone()).reshape([b, 2, c]);
        let scale: Tensor<2> = embed.clone().narrow(1, 0, 1).reshape([b, c]);
        let bias: Tensor<2> = embed.narrow(1, 1, 1).reshape([b, c]);
        let out = self.blocks[0].forward_film(x.clone(), scale, bias);
        let out = self.blocks[1].forward(out);
        let res = match &self.residual_conv {
            Some(c) => conv1d(c, x),
            None => x,
        };
        out + res
    }
}

/// `Downsample1d`: `Conv1d(dim, dim, 3, 2, 1)`.
#[derive(Module, Debug)]
pub struct Resample {
    conv: Conv1d,
}

/// `Upsample1d`: `ConvTranspose1d(dim, dim, 4, 2, 1)`.
#[derive(Module, Debug)]
pub struct UpResample {
    conv: ConvTranspose1d,
}

#[derive(Module, Debug)]
pub struct DownStage {
    res1: ResBlock,
    res2: ResBlock,
    down: Option<Resample>,
}

#[derive(Module, Debug)]
pub struct UpStage {
    res1: ResBlock,
    res2: ResBlock,
    up: Option<UpResample>,
}

/// diffusion_policy's `ConditionalUnet1D` (global condition only).
#[derive(Module, Debug)]
pub struct Unet {
    time_fc1: Linear,
    time_fc2: Linear,
    down_modules: Vec<DownStage>,
    mid_modules: Vec<ResBlock>,
    up_modules: Vec<UpStage>,
    final_block: ConvBlock,
    final_out: Conv1d,
}

impl Unet {
    /// `x` `[B, A, T]`, `temb` the sinusoidal embedding `[B, time_dim]`, `cond` `[B, C]`:
    /// the velocity `[B, A, T]` and the features after the final conv block, averaged over
    /// time (`[B, down_dims[0]]`).
    fn forward(&self, x: Tensor<3>, temb: Tensor<2>, cond: Option<Tensor<2>>) -> (Tensor<3>, Tensor<2>) {
        let t = self.time_fc2.forward(mish(self.time_fc1.forward(temb)));
        let global = mish(match cond {
            Some(c) => Tensor::cat(vec![t, c], 1),
            None => t,
        });
        let mut x = x;
        let mut h = Vec::new();
        for stage in &self.down_modules {
            x = stage.res1.forward(x, &global);
            x = stage.res2.forward(x, &global);
            h.push(x.clone());
            if let Some(d) = &stage.down {
                x = d.conv.forward(x);
            }
        }
        for m in &self.mid_modules {
            x = m.forward(x, &global);
        }
        for stage in &self.up_modules {
            let skip = h.pop().expect("a skip per up stage");
            x = Tensor::cat(vec![x, skip], 1);
            x = stage.res1.forward(x, &global);
            x = stage.res2.forward(x, &global);
            if let Some(u) = &stage.up {
                x = u.conv.forward(x);
            }
        }
        let feats = self.final_block.forward(x);
        let pooled: Tensor<2> = feats.clone().mean_dim(2).squeeze_dim(2);
        (conv1d(&self.final_out, feats), pooled)
    }
}

/// PointFlowMatch's policy: the observation encoder and the velocity U-Net.
#[derive(Module, Debug)]
pub struct PfpNet {
    obs_encoder: PointNet,
    diffusion_net: Unet,
    #[module(skip)]
    cfg: PfpConfig,
}

impl PfpNet {
    pub fn config(&self) -> &PfpConfig {
        &self.cfg
    }

    /// The encoder's condition for observation rows `[B, S (3 N + 10)]`: `[B, S (F + 10)]`.
    pub fn encode_obs(&self, obs: Tensor<2>) -> Tensor<2> {
        let c = &self.cfg;
        let [b, _] = obs.dims();
        let per = 3 * c.points + c.proprio_dim;
        let steps = obs.reshape([b * c.obs_steps, per]);
        let cloud = steps.clone().narrow(1, 0, 3 * c.points).reshape([b * c.obs_steps, c.points, 3]);
        let proprio = steps.narrow(1, 3 * c.points, c.proprio_dim);
        let feat = self.obs_encoder.forward(cloud);
        Tensor::cat(vec![feat, proprio], 1).reshape([b, c.obs_steps * (c.head[1] + c.proprio_dim)])
    }
}

impl VelocityNet for PfpNet {
    fn encode(&self, obs: Option<Tensor<2>>) -> Option<Tensor<2>> {
        obs.map(|o| self.encode_obs(o))
    }

    fn velocity_features(
        &self,
        z: Tensor<2>,
        t: Tensor<2>,
        cond: Option<Tensor<2>>,
    ) -> (Tensor<2>, Tensor<2>) {
        let c = &self.cfg;
        let [b, _] = z.dims();
        let x = z.reshape([b, c.horizon, c.action_dim]).swap_dims(1, 2);
        let temb = sinusoidal_embedding(t, c.time_dim, c.time_scale);
        let (v, feats) = self.diffusion_net.forward(x, temb, cond);
        (v.swap_dims(1, 2).reshape([b, c.horizon * c.action_dim]), feats)
    }

    fn feature_dim(&self) -> usize {
        self.cfg.down_dims[0]
    }
}

/// Burn's module paths -> PFP's PyTorch names (applied in order on save; their inverses on
/// load).
const TO_TORCH: &[(&str, &str)] = &[
    (r"^obs_encoder\.(conv|bn)", "obs_encoder.backbone.0.$1"),
    (r"^obs_encoder\.fc1\.", "obs_encoder.backbone.2."),
    (r"^obs_encoder\.fc2\.", "obs_encoder.backbone.4."),
    (r"^diffusion_net\.time_fc1\.", "diffusion_net.diffusion_step_encoder.1."),
    (r"^diffusion_net\.time_fc2\.", "diffusion_net.diffusion_step_encoder.3."),
    (r"\.res1\.", ".0."),
    (r"\.res2\.", ".1."),
    (r"\.(down|up)\.conv\.", ".2.conv."),
    (r"\.block0\.", ".block.0."),
    (r"\.block1\.", ".block.1."),
    (r"\.cond_encoder\.", ".cond_encoder.1."),
    (r"^diffusion_net\.final_block\.", "diffusion_net.final_conv.0."),
    (r"^diffusion_net\.final_out\.", "diffusion_net.final_conv.1."),
];

/// The reverse of [`TO_TORCH`], for loading.
const FROM_TORCH: &[(&str, &str)] = &[
    (r"^obs_encoder\.backbone\.0\.", "obs_encoder."),
    (r"^obs_encoder\.backbone\.2\.", "obs_encoder.fc1."),
    (r"^obs_encoder\.backbone\.4\.", "obs_encoder.fc2."),
    (r"^diffusion_net\.diffusion_step_encoder\.1\.", "diffusion_net.time_fc1."),
    (r"^diffusion_net\.diffusion_step_encoder\.3\.", "diffusion_net.time_fc2."),
    (r"^diffusion_net\.final_conv\.0\.", "diffusion_net.final_block."),
    (r"^diffusion_net\.final_conv\.1\.", "diffusion_net.final_out."),
    (r"\.block\.0\.", ".block0."),
    (r"\.block\.1\.", ".block1."),
    (r"\.cond_encoder\.1\.", ".cond_encoder."),
    (r"(down_modules\.\d+)\.2\.conv\.", "$1.down.conv."),
    (r"(up_modules\.\d+)\.2\.conv\.", "$1.up.conv."),
    (r"((?:down|up)_modules\.\d+)\.0\.", "$1.res1."),
    (r"((?:down|up)_modules\.\d+)\.1\.", "$1.res2."),
];

/// Module paths burn saves that PyTorch's state dict does not have (BatchNorm's training
/// flag).
fn keep_for_torch(path: &str, _container: &str) -> bool {
    !path.ends_with(".training")
}

/// PFP's loss weights (`xyz` 10, `rot6d` 10, `grip` 1 on the means of their dimensions),
/// as weights of the mean over the flattened pose sequence: each xyz dimension weighs
/// 10 x 10 / 3, each rot6d one 10 x 10 / 6, the gripper 10 x 1, so the mean over 10
/// dimensions equals PFP's `10 mse_xyz + 10 mse_rot6d + mse_grip`.
pub fn pfp_weights(horizon: usize) -> crate::learn::loss::DimWeights {
    let mut per = vec![100.0 / 3.0; 3];
    per.extend([100.0 / 6.0; 6]);
    per.push(10.0);
    crate::learn::loss::DimWeights::PerDim((0..horizon).flat_map(|_| per.iter().copied()).collect())
}

/// A PFP net's weights as safetensors under PFP's PyTorch names and layouts.
pub fn checkpoint_bytes(net: &PfpNet) -> Result<Vec<u8>, NetError> {
    let mut store = checkpoint_store().with_predicate(keep_for_torch).with_to_adapter(BurnToPyTorchAdapter);
    for (from, to) in TO_TORCH {
        store = store.with_key_remapping(*from, *to);
    }
    net.save_into(&mut store).map_err(|e| NetError::Save(e.to_string()))?;
    store.get_bytes().map_err(|e| NetError::Save(e.to_string()))
}

/// Restores a net of `cfg` from [`checkpoint_bytes`]; every tensor must be there.
pub fn load_checkpoint(cfg: &PfpConfig, bytes: &[u8], device: &Device) -> Result<PfpNet, NetError> {
    let mut net = cfg.init(&mut rand_chacha::ChaCha8Rng::seed_from_u64(0), device);
    let mut store = SafetensorsStore::from_bytes(Some(bytes.to_vec()))
        .with_predicate(keep_for_torch)
        .with_from_adapter(PyTorchToBurnAdapter);
    for (from, to) in FROM_TORCH {
        store = store.with_key_remapping(*from, *to);
    }
    let applied = net.load_from(&mut store).map_err(|e| NetError::Load(e.to_string()))?;
    let missing: Vec<_> = applied.missing.iter().filter(|(p, _)| !p.ends_with(".training")).collect();
    if !applied.errors.is_empty() || !missing.is_empty() || !applied.unused.is_empty() {
        return Err(NetError::Mismatch(format!(
            "errors {:?}, missing {missing:?}, unused {:?}",
            applied.errors, applied.unused
        )));
    }
    Ok(net)
}

use rand::SeedableRng;

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand_chacha::ChaCha8Rng;

    /// A small net: 16 points, widths 8-16-32, feature 16, U-Net [16, 32, 64], 4 groups.
    pub fn tiny() -> PfpConfig {
        PfpConfig {
            points: 16,
            pointnet: [8, 16, 32],
            head: [32, 16],
            down_dims: vec![16, 32, 64],
            groups: 4,
            time_dim: 16,
            ..PfpConfig::paper(16)
        }
    }

    fn rows(n: usize, w: usize, seed: u64, device: &Device) -> Tensor<2> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..n * w).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_data(TensorData::new(v, [n, w]), device)
    }

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn shapes_and_film_dependence() {
        let dev = Device::flex();
        let cfg = tiny();
        let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(1), &dev);
        let obs = rows(3, cfg.obs_width(), 2, &dev);
        let cond = net.encode(Some(obs)).unwrap();
        assert_eq!(cond.dims(), [3, cfg.encoded_width()]);
        let z = rows(3, cfg.flow_width(), 3, &dev);
        let t = Tensor::<2>::full([3, 1], 0.3, &dev);
        let (v, h) = net.velocity_features(z.clone(), t.clone(), Some(cond.clone()));
        assert_eq!(v.dims(), [3, 320]);
        assert_eq!(h.dims(), [3, 16]);
        // Another condition, another velocity (FiLM reads it); another t too.
        let other = net.encode(Some(rows(3, cfg.obs_width(), 4, &dev))).unwrap();
        let a = values(v);
        assert_ne!(a, values(net.velocity(z.clone(), t.clone(), Some(other))));
        assert_ne!(a, values(net.velocity(z.clone(), t.mul_scalar(2.0), Some(cond.clone()))));
        // Rows do not mix (inference: BatchNorm on running statistics).
        let first = values(net.velocity(
            z.narrow(0, 0, 1),
            Tensor::full([1, 1], 0.3, &dev),
            Some(cond.narrow(0, 0, 1)),
        ));
        for (x, y) in first.iter().zip(&a[..320]) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    }

    /// flex's kernels compiled for AVX2 + FMA compute the bits their baseline (SSE2) versions
    /// do: a training forward and backward of a small net (every fused op, PointNet's rows
    /// at more than one parallel chunk), its outputs and every parameter's gradient, both ways.
    #[test]
    fn wide_kernels_match_baseline_bit_for_bit() {
        use crate::learn::fused::BASELINE_ONLY;
        use burn::module::{ModuleVisitor, Param};
        use std::sync::atomic::Ordering;
        struct Grads<'a>(&'a burn::tensor::Gradients, Vec<f32>);
        impl ModuleVisitor for Grads<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                if let Some(g) = p.val().grad(self.0) {
                    self.1.extend(g.into_data().try_to_vec::<f32>().unwrap());
                }
            }
        }
        let dev = Device::flex().autodiff();
        let cfg = PfpConfig { points: 300, ..tiny() };
        let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(5), &dev);
        let run = |baseline: bool| {
            BASELINE_ONLY.store(baseline, Ordering::Relaxed);
            let obs = rows(6, cfg.obs_width(), 6, &dev);
            let z = rows(6, cfg.flow_width(), 7, &dev);
            let t = rows(6, 1, 8, &dev).abs();
            let cond = net.encode(Some(obs)).unwrap();
            let (v, h) = net.velocity_features(z, t, Some(cond));
            let grads = (v.clone().powi_scalar(2).sum() + h.clone().sum()).backward();
            let mut g = Grads(&grads, Vec::new());
            net.visit(&mut g);
            (values(v), values(h), g.1)
        };
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            assert!(crate::learn::fused::wide_cpu(), "this CPU runs the AVX2 kernels");
        }
        let (wide, base) = (run(false), run(true));
        BASELINE_ONLY.store(false, Ordering::Relaxed);
        assert!(!wide.2.is_empty(), "no gradients");
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&wide.0), bits(&base.0), "velocity");
        assert_eq!(bits(&wide.1), bits(&base.1), "features");
        assert_eq!(bits(&wide.2), bits(&base.2), "parameter gradients");
    }

    /// The multiply-add count of a small net, layer by layer by hand: PointNet 3-2-3-5 over 4
    /// points with head 6, 7 (4 (6 + 6 + 15) + 30 + 42 = 180), and a 2-stage U-Net [4, 8]
    /// over 8 poses of width 2, kernel 3, time embedding 4, condition 4 + 17 = 21: the time
    /// MLP 128; down 0 at length 8 (res 2->4: 576 + 168 + 64, res 4->4: 768 + 168, the
    /// stride-2 conv 192); down 1 at 4 (res 4->8: 1152 + 336 + 128, res 8->8: 1536 + 336);
    /// the middle, two res 8->8 at 4 (3744); up 0 at 4 (res 16->4: 960 + 168 + 256, res
    /// 4->4: 384 + 168, the transposed conv 256); the final conv block and 1x1 at 8 (384 + 64).
    #[test]
    fn forward_macs_count_every_layer() {
        let cfg = PfpConfig {
            points: 4,
            obs_steps: 1,
            pointnet: [2, 3, 5],
            head: [6, 7],
            horizon: 8,
            action_dim: 2,
            down_dims: vec![4, 8],
            kernel: 3,
            groups: 1,
            time_dim: 4,
            ..PfpConfig::paper(4)
        };
        assert_eq!(cfg.forward_macs(), (180, 11936));
        // PFP's own size: the encoder is 2 x 4096 points' PointNet, almost all of it.
        let (e, _) = PfpConfig::paper(4096).forward_macs();
        assert_eq!(e, 2 * (4096 * (3 * 64 + 64 * 128 + 128 * 1024) + 1024 * 512 + 512 * 256));
    }

    #[test]
    fn checkpoints_carry_pfp_names_and_load_back() {
        let dev = Device::flex();
        let cfg = tiny();
        let net = cfg.init(&mut ChaCha8Rng::seed_from_u64(5), &dev);
        let bytes = checkpoint_bytes(&net).unwrap();
        let names = safetensors_names(&bytes);
        for want in [
            "obs_encoder.backbone.0.conv1.weight",
            "obs_encoder.backbone.0.bn3.running_var",
            "obs_encoder.backbone.0.bn1.weight",
            "obs_encoder.backbone.2.weight",
            "obs_encoder.backbone.4.bias",
            "diffusion_net.diffusion_step_encoder.1.weight",
            "diffusion_net.diffusion_step_encoder.3.weight",
            "diffusion_net.down_modules.0.0.blocks.0.block.0.weight",
            "diffusion_net.down_modules.0.0.blocks.1.block.1.bias",
            "diffusion_net.down_modules.0.0.cond_encoder.1.weight",
            "diffusion_net.down_modules.0.0.residual_conv.weight",
            "diffusion_net.down_modules.1.2.conv.weight",
            "diffusion_net.mid_modules.1.blocks.1.block.0.bias",
            "diffusion_net.up_modules.0.0.residual_conv.weight",
            "diffusion_net.up_modules.1.2.conv.weight",
            "diffusion_net.final_conv.0.block.0.weight",
            "diffusion_net.final_conv.1.weight",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} missing from {names:?}");
        }
        assert!(
            !names.iter().any(|n| n.contains("down_modules.2.2")),
            "the last down stage keeps its length"
        );
        assert!(!names.iter().any(|n| n.contains("gamma") || n.contains("training")), "{names:?}");
        let back = load_checkpoint(&cfg, &bytes, &dev).unwrap();
        let obs = rows(2, cfg.obs_width(), 2, &dev);
        let z = rows(2, cfg.flow_width(), 3, &dev);
        let t = Tensor::<2>::full([2, 1], 0.7, &dev);
        let run = |n: &PfpNet| values(n.velocity(z.clone(), t.clone(), n.encode(Some(obs.clone()))));
        assert_eq!(run(&net), run(&back));
    }

    /// The NumPy reference forward (`scripts/pfp_reference.py`, PFP's modules written out in
    /// NumPy) reads the checkpoint under its PyTorch names and gives the same velocity to
    /// 1e-4. Needs the interpreter `./flowdistill test` makes (`FLOWDISTILL_PYTHON`).
    #[test]
    fn numpy_reference_forward_matches() {
        let python = std::env::var("FLOWDISTILL_PYTHON").unwrap_or_else(|_| {
            let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../.cache/py/bin/python");
            assert!(
                std::path::Path::new(p).exists(),
                "no NumPy venv: run the tests with `./flowdistill test` (it makes .cache/py)"
            );
            p.to_string()
        });
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/pfp_reference.py");
        let dev = Device::flex();
        // Non-trivial BatchNorm statistics and odd widths: a 2-stage U-Net, 5 groups.
        let cfg = PfpConfig {
            points: 24,
            pointnet: [8, 16, 40],
            head: [24, 12],
            down_dims: vec![10, 20],
            groups: 5,
            time_dim: 12,
            horizon: 8,
            ..PfpConfig::paper(24)
        };
        let mut net = cfg.init(&mut ChaCha8Rng::seed_from_u64(8), &dev);
        // One training-mode pass on the autodiff device moves the running statistics.
        {
            let ad = dev.clone().autodiff();
            let trained = net.clone().fork(&ad);
            let _ = trained.encode(Some(rows(6, cfg.obs_width(), 11, &ad).mul_scalar(3.0)));
            net = trained.valid();
        }
        let b = 3;
        let obs = rows(b, cfg.obs_width(), 12, &dev);
        let z = rows(b, cfg.flow_width(), 13, &dev);
        let tv = vec![0.05f32, 0.5, 0.93];
        let t = Tensor::<2>::from_data(TensorData::new(tv.clone(), [b, 1]), &dev);
        let want = values(net.velocity(z.clone(), t, net.encode(Some(obs.clone()))));
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("m.safetensors"), checkpoint_bytes(&net).unwrap()).unwrap();
        let config = serde_json::json!({
            "batch": b, "points": cfg.points, "obs_steps": cfg.obs_steps, "proprio_dim": cfg.proprio_dim,
            "horizon": cfg.horizon, "action_dim": cfg.action_dim, "time_dim": cfg.time_dim,
            "time_scale": cfg.time_scale, "groups": cfg.groups, "kernel": cfg.kernel,
        });
        std::fs::write(dir.path().join("c.json"), config.to_string()).unwrap();
        let mut input: Vec<f32> = values(obs);
        input.extend(values(z));
        input.extend(&tv);
        let bytes: Vec<u8> = input.iter().flat_map(|x| x.to_le_bytes()).collect();
        std::fs::write(dir.path().join("in.bin"), bytes).unwrap();
        let out = std::process::Command::new(&python)
            .arg(script)
            .args(["m.safetensors", "c.json", "in.bin", "out.bin"].map(|f| dir.path().join(f)))
            .output()
            .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let got: Vec<f32> = std::fs::read(dir.path().join("out.bin"))
            .unwrap()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(got.len(), want.len());
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "NumPy and burn differ by {worst}");
        assert!(want.iter().any(|v| v.abs() > 1e-2), "a degenerate output proves nothing");
    }

    /// Tensor names of a safetensors file (its JSON header).
    pub fn safetensors_names(bytes: &[u8]) -> Vec<String> {
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        header.as_object().unwrap().keys().filter(|k| *k != "__metadata__").cloned().collect()
    }
}
