//! Knowledge amalgamation (Luo et al. 2019, common feature learning), the paper's baseline,
//! adapted to velocity fields as `../shared/reference/pointflowmatch.md` describes:
//! the fully connected variant of the common feature block sits on features of the student
//! and of each frozen expert (their last hidden layer, or the condition vector their
//! encoders make of the observation: [`FeatureSite`]); the losses are the output
//! distillation (the student's velocity against its task's expert at the same
//! `(z_t, t, s)`), an MMD between the student's and each expert's common features (per task
//! batch) and the reconstruction of each expert's features from its common features.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::Device;
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use rand::Rng;

use super::loss::{DimWeights, distill_loss, l2_normalize_rows, mmd2};
use super::net::{VelocityNet, seeded_linear};
use super::train::Batch;

/// Kernel bandwidths of the multi-kernel MMD on unit-norm features (squared distances lie
/// in `[0, 4]`).
pub const MMD_BANDWIDTHS: [f32; 3] = [0.5, 1.0, 2.0];

/// At most this many rows of each task's batch enter its MMD (the MMD's cost grows with the
/// square of the rows; batch rows are already in random order).
pub const MMD_ROWS: usize = 64;

/// The common feature block: an alignment layer per expert and one for the student
/// (`Linear(H, 2h)` + ReLU), a shared extractor (`2h -> h -> h`, ReLU between), and a
/// decoder per expert (`Linear(h, H_k)`).
#[derive(Module, Debug)]
pub struct CommonFeatureBlock {
    align_student: Linear,
    align_experts: Vec<Linear>,
    extract1: Linear,
    extract2: Linear,
    decoders: Vec<Linear>,
}

impl CommonFeatureBlock {
    pub fn new<R: Rng + ?Sized>(
        rng: &mut R,
        student_dim: usize,
        expert_dims: &[usize],
        h: usize,
        device: &Device,
    ) -> Self {
        Self {
            align_student: seeded_linear(rng, student_dim, 2 * h, device),
            align_experts: expert_dims.iter().map(|&d| seeded_linear(rng, d, 2 * h, device)).collect(),
            extract1: seeded_linear(rng, 2 * h, h, device),
            extract2: seeded_linear(rng, h, h, device),
            decoders: expert_dims.iter().map(|&d| seeded_linear(rng, h, d, device)).collect(),
        }
    }

    fn extract(&self, aligned: Tensor<2>) -> Tensor<2> {
        self.extract2.forward(relu(self.extract1.forward(aligned)))
    }

    /// Common features of the student's hidden features `[N, H]`: `[N, h]`.
    pub fn student_common(&self, feats: Tensor<2>) -> Tensor<2> {
        self.extract(relu(self.align_student.forward(feats)))
    }

    /// Common features of expert `k`'s hidden features: `[N, h]`.
    pub fn expert_common(&self, k: usize, feats: Tensor<2>) -> Tensor<2> {
        self.extract(relu(self.align_experts[k].forward(feats)))
    }

    /// Expert `k`'s features reconstructed from its common features.
    pub fn decode(&self, k: usize, common: Tensor<2>) -> Tensor<2> {
        self.decoders[k].forward(common)
    }
}

/// The student network and its common feature block, trained together.
#[derive(Module, Debug)]
pub struct AmalgamStudent<N: VelocityNet> {
    pub net: N,
    pub block: CommonFeatureBlock,
}

/// The three terms of the amalgamation loss, each a scalar tensor.
pub struct AmalgamLoss {
    pub output: Tensor<1>,
    pub mmd: Tensor<1>,
    pub recon: Tensor<1>,
}

impl AmalgamLoss {
    /// `output + weight * (mmd + recon)` (the reference code's weighting is 10).
    pub fn total(self, weight: f64) -> Tensor<1> {
        self.output + (self.mmd + self.recon).mul_scalar(weight)
    }
}

/// Which features the common feature block aligns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureSite {
    /// The velocity net's last hidden layer (the toy: it has no observation encoder).
    Hidden,
    /// The condition vector the encoder makes of the observation (PointFlowMatch: the
    /// point-cloud feature and the proprioception).
    Condition,
}

/// The amalgamation loss on one batch; `experts[k]` is task `k`'s frozen expert (plain
/// device), fed the rows' observation (never the task id). The feature widths the block
/// was built for are those of `site`.
pub fn amalgam_loss<N: VelocityNet>(
    student: &AmalgamStudent<N>,
    experts: &[N],
    batch: &Batch,
    site: FeatureSite,
    weights: &DimWeights,
) -> AmalgamLoss {
    let cond = batch.condition(&student.net);
    let (v, hidden) = student.net.velocity_features(batch.zt.clone(), batch.t.clone(), cond.clone());
    let feats = match site {
        FeatureSite::Hidden => hidden,
        FeatureSite::Condition => cond.expect("amalgamation on the condition needs an observation"),
    };
    let mut teacher_v = Vec::new();
    let mut mmd: Option<Tensor<1>> = None;
    let mut recon: Option<Tensor<1>> = None;
    for &(k, start, len) in &batch.segments {
        let zt = Batch::rows(&batch.zt, start, len);
        let t = Batch::rows(&batch.t, start, len);
        let e = &experts[k];
        let econd = e.encode(batch.obs.as_ref().map(|o| Batch::rows(o, start, len)));
        let (vk, hk) = e.velocity_features(zt, t, econd.clone());
        let fk = match site {
            FeatureSite::Hidden => hk,
            FeatureSite::Condition => econd.expect("experts encode the observation"),
        };
        teacher_v.push(vk);
        let common_t = student.block.expert_common(k, fk.clone());
        let common_s = student.block.student_common(Batch::rows(&feats, start, len));
        let rows = len.min(MMD_ROWS);
        let m = mmd2(
            l2_normalize_rows(common_s.narrow(0, 0, rows)),
            l2_normalize_rows(common_t.clone().narrow(0, 0, rows)),
            &MMD_BANDWIDTHS,
        );
        let r = (student.block.decode(k, common_t) - fk).square().mean();
        mmd = Some(match mmd {
            None => m,
            Some(a) => a + m,
        });
        recon = Some(match recon {
            None => r,
            Some(a) => a + r,
        });
    }
    let n = batch.segments.len() as f64;
    AmalgamLoss {
        output: distill_loss(v, Tensor::cat(teacher_v, 0), weights),
        mmd: mmd.expect("a batch has at least one task").div_scalar(n),
        recon: recon.expect("a batch has at least one task").div_scalar(n),
    }
}
