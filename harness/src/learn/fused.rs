//! Fused operations of the PointFlowMatch net, as burn backend extensions: Mish, BatchNorm
//! over rows (with its affine and an optional ReLU) and GroupNorm (with its affine) followed
//! by Mish.
//!
//! Why: burn composes these from primitive ops (BatchNorm through a transpose and a copy of
//! the activation, Mish as `x tanh(softplus x)` with a mask, GroupNorm through reshapes and
//! four reductions) and its autodiff records and differentiates each primitive separately:
//! a profile of the cpu profile's training step put most of its time in those small ops and
//! their allocations (docs/decisions/0004-fused-ops.md). Here each is one forward kernel and
//! one backward kernel per backend:
//!
//! - `flex`: loops in Rust over contiguous `f32` buffers ([`flex_kernels`]), parallel over
//!   rows or groups on the caller's rayon pool, statistics accumulated in `f64`;
//! - `libtorch` (CPU and CUDA): libtorch's own kernels where it has them (`mish`,
//!   `mish_backward`, `native_batch_norm`, `native_group_norm`), the backward passes written
//!   out in a few libtorch ops.
//!
//! The backward passes are registered with burn's autodiff by hand ([`FusedOps`] for
//! `Autodiff<B>`), and every op is checked against the composed burn ops it replaces,
//! values and gradients, on every backend this build has (tests below and the `backend` e2e
//! tests).
//!
//! The public functions ([`mish`], [`batch_norm_rows`], [`group_norm_mish`]) take burn's
//! modules and keep their semantics: in training (an autodiff device and the layer's
//! training flag) BatchNorm normalises by the batch's statistics and moves its running
//! statistics by `momentum` (biased variance, as burn's own `BatchNorm` does); otherwise it
//! uses the running ones.

use burn::backend::Dispatch;
use burn::backend::autodiff::{
    Autodiff,
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::tensor::FloatTensor;
use burn::nn::conv::Conv1d;
use burn::nn::{BatchNorm, GroupNorm, PaddingConfig1d};
use burn::tensor::Tensor;

/// What [`Kernels::batch_norm_rows`] does after normalising.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormRows {
    pub epsilon: f64,
    /// Rows per max-pooled group (0: no pooling).
    pub pool: usize,
    pub relu: bool,
}

/// The kernels each execution backend provides: forward and backward of every fused op on
/// that backend's primitives. [`FusedOps`] routes to them, through autodiff when training.
pub trait Kernels: burn::backend::Backend {
    fn mish(x: FloatTensor<Self>) -> FloatTensor<Self>;
    fn mish_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `x` `[P, C]`: each channel normalised by `stats` (`[2, C]`: its mean and biased
    /// variance over the `P` rows, [`Kernels::row_stats`]), then `* gamma + beta`; then,
    /// when `pool` > 0, the maximum over each group of `pool` consecutive rows
    /// (`[P / pool, C]`: PointNet's max over a cloud's points); then ReLU when `relu`. The
    /// gradient treats `stats` as the function of `x` they are.
    fn batch_norm_rows(
        x: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mode: NormRows,
    ) -> FloatTensor<Self>;
    /// Gradients of [`Kernels::batch_norm_rows`] for `x`, `gamma` and `beta`.
    fn batch_norm_rows_backward(
        x: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        mode: NormRows,
    ) -> [FloatTensor<Self>; 3];
    /// `x` `[P, C]` -> `[2, C]`: each channel's mean and biased variance over the rows.
    fn row_stats(x: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `x` `[B, C, L]`: GroupNorm over `groups` groups of channels (per sample), the
    /// per-channel affine, then Mish; then, with `film` (`scale`, `shift`, each `[B, C]`),
    /// `* scale + shift` per sample and channel (the U-Net's FiLM).
    fn group_norm_mish(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        film: Option<[FloatTensor<Self>; 2]>,
        groups: usize,
        epsilon: f64,
    ) -> FloatTensor<Self>;
    /// Gradients of [`Kernels::group_norm_mish`] for `x`, `gamma`, `beta` and, with `film`,
    /// its scale and shift.
    fn group_norm_mish_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        film: Option<[FloatTensor<Self>; 2]>,
        grad: FloatTensor<Self>,
        groups: usize,
        epsilon: f64,
    ) -> Vec<FloatTensor<Self>>;
    /// `x` `[B, Ci, L]`, `weight` `[Co, Ci, K]`, `bias` `[Co]`: the convolution of stride 1
    /// with `padding` zeros on each side (`[B, Co, L + 2 padding - K + 1]`).
    fn conv1d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// Gradients of [`Kernels::conv1d`] for `x`, `weight` and `bias`.
    fn conv1d_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        padding: usize,
    ) -> [FloatTensor<Self>; 3];
    /// `x` `[P, Ci]`, `weight` `[Co, Ci]`, `bias` `[Co]`: `x weight^T + bias` (`[P, Co]`), a
    /// kernel-1 convolution over rows of points (PointNet's shared layers).
    fn linear_rows(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// Gradients of [`Kernels::linear_rows`]: for `x` only when `need_x` (PointNet's first
    /// layer takes the clouds, which need none), then for `weight` and `bias`.
    fn linear_rows_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        need_x: bool,
    ) -> (Option<FloatTensor<Self>>, FloatTensor<Self>, FloatTensor<Self>);
    /// One AdamW step of one parameter, element by element, in burn's order of `f32`
    /// operations (burn-optim 0.22.1 `AdamW` without AMSGrad): `m1 = m1 b1 + g (1 - b1)` and
    /// `m2 = m2 b2 + g^2 (1 - b2)` (`m1 = g (1 - b1)`, `m2 = g^2 (1 - b2)` at the first step,
    /// `moments` none), then `param keep - (m1 / c1) / (sqrt(m2 / c2) + eps) lr`. Gives
    /// `[param, m1, m2]`.
    fn adamw(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moments: Option<[FloatTensor<Self>; 2]>,
        step: AdamStep,
    ) -> [FloatTensor<Self>; 3];
    /// `ema keep + src take`, element by element (the EMA of the weights).
    fn ema_mix(ema: FloatTensor<Self>, src: FloatTensor<Self>, keep: f32, take: f32) -> FloatTensor<Self>;
}

/// The scalars of one [`Kernels::adamw`] step, each already the `f32` burn's `AdamW` uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamStep {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    /// `1 - beta_1^t` and `1 - beta_2^t` at step `t` (from 1).
    pub correction_1: f32,
    pub correction_2: f32,
    /// `1 - lr weight_decay` (1 without decay: burn then skips the product, and `x 1` is `x`).
    pub keep: f32,
    pub lr: f32,
}

impl AdamStep {
    /// `(1 - beta_1, 1 - beta_2)`.
    fn factors(self) -> (f32, f32) {
        (1.0 - self.beta_1, 1.0 - self.beta_2)
    }
}

pub use self::extension::FusedOps;

/// The extension in a module of its own: the code `backend_extension` generates names
/// burn-tch's `LibTorch` (deprecated in 0.22; chosen by measurement, ARCHITECTURE.md), and an
/// `allow` reaches generated items only through their module.
#[allow(deprecated)]
mod extension {
    use super::AdamStep;
    use burn::backend::backend_extension;
    use burn::backend::tensor::FloatTensor;

    /// The fused ops as burn sees them: routed by the tensors' backend (flex, libtorch, and
    /// autodiff over either).
    #[backend_extension(Flex, LibTorch: cfg(feature = "libtorch"), Autodiff)]
    pub trait FusedOps: burn::backend::Backend {
        fn fused_mish(x: FloatTensor<Self>) -> FloatTensor<Self>;
        fn fused_batch_norm_rows(
            x: FloatTensor<Self>,
            stats: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            epsilon: f64,
            pool: usize,
            relu: bool,
        ) -> FloatTensor<Self>;
        fn fused_row_stats(x: FloatTensor<Self>) -> FloatTensor<Self>;
        fn fused_group_norm_mish(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            groups: usize,
            epsilon: f64,
        ) -> FloatTensor<Self>;
        fn fused_group_norm_mish_film(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            scale: FloatTensor<Self>,
            shift: FloatTensor<Self>,
            groups: usize,
            epsilon: f64,
        ) -> FloatTensor<Self>;
        fn fused_conv1d(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            padding: usize,
        ) -> FloatTensor<Self>;
        fn fused_linear_rows(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
        ) -> FloatTensor<Self>;
        fn fused_adamw(
            param: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            moment_1: FloatTensor<Self>,
            moment_2: FloatTensor<Self>,
            step: AdamStep,
        ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
        /// [`FusedOps::fused_adamw`] at the first step (no moments yet).
        fn fused_adamw_first(
            param: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            step: AdamStep,
        ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
        fn fused_ema_mix(
            ema: FloatTensor<Self>,
            src: FloatTensor<Self>,
            keep: f32,
            take: f32,
        ) -> FloatTensor<Self>;
    }
}

/// An execution backend's [`FusedOps`]: its [`Kernels`].
macro_rules! direct {
    ($b:ty) => {
        impl FusedOps for $b {
            fn fused_mish(x: FloatTensor<Self>) -> FloatTensor<Self> {
                <$b as Kernels>::mish(x)
            }
            fn fused_batch_norm_rows(
                x: FloatTensor<Self>,
                stats: FloatTensor<Self>,
                gamma: FloatTensor<Self>,
                beta: FloatTensor<Self>,
                epsilon: f64,
                pool: usize,
                relu: bool,
            ) -> FloatTensor<Self> {
                <$b as Kernels>::batch_norm_rows(x, stats, gamma, beta, NormRows { epsilon, pool, relu })
            }
            fn fused_row_stats(x: FloatTensor<Self>) -> FloatTensor<Self> {
                <$b as Kernels>::row_stats(x)
            }
            fn fused_group_norm_mish(
                x: FloatTensor<Self>,
                gamma: FloatTensor<Self>,
                beta: FloatTensor<Self>,
                groups: usize,
                epsilon: f64,
            ) -> FloatTensor<Self> {
                <$b as Kernels>::group_norm_mish(x, gamma, beta, None, groups, epsilon)
            }
            fn fused_group_norm_mish_film(
                x: FloatTensor<Self>,
                gamma: FloatTensor<Self>,
                beta: FloatTensor<Self>,
                scale: FloatTensor<Self>,
                shift: FloatTensor<Self>,
                groups: usize,
                epsilon: f64,
            ) -> FloatTensor<Self> {
                <$b as Kernels>::group_norm_mish(x, gamma, beta, Some([scale, shift]), groups, epsilon)
            }
            fn fused_conv1d(
                x: FloatTensor<Self>,
                weight: FloatTensor<Self>,
                bias: FloatTensor<Self>,
                padding: usize,
            ) -> FloatTensor<Self> {
                <$b as Kernels>::conv1d(x, weight, bias, padding)
            }
            fn fused_linear_rows(
                x: FloatTensor<Self>,
                weight: FloatTensor<Self>,
                bias: FloatTensor<Self>,
            ) -> FloatTensor<Self> {
                <$b as Kernels>::linear_rows(x, weight, bias)
            }
            fn fused_adamw(
                param: FloatTensor<Self>,
                grad: FloatTensor<Self>,
                moment_1: FloatTensor<Self>,
                moment_2: FloatTensor<Self>,
                step: AdamStep,
            ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
                let [p, m1, m2] = <$b as Kernels>::adamw(param, grad, Some([moment_1, moment_2]), step);
                (p, m1, m2)
            }
            fn fused_adamw_first(
                param: FloatTensor<Self>,
                grad: FloatTensor<Self>,
                step: AdamStep,
            ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
                let [p, m1, m2] = <$b as Kernels>::adamw(param, grad, None, step);
                (p, m1, m2)
            }
            fn fused_ema_mix(
                ema: FloatTensor<Self>,
                src: FloatTensor<Self>,
                keep: f32,
                take: f32,
            ) -> FloatTensor<Self> {
                <$b as Kernels>::ema_mix(ema, src, keep, take)
            }
        }
    };
}
direct!(burn::backend::flex::Flex);
#[cfg(feature = "libtorch")]
#[allow(deprecated)]
mod libtorch_direct {
    use super::*;
    direct!(burn::backend::libtorch::LibTorch);
}

/// Registers an op's gradients (one per parent, in order) for the parents that are tracked (autodiff's node type has no public name, so a macro).
macro_rules! register_grads {
    ($b:ty, $parents:expr, $grads:expr, $values:expr) => {
        for (parent, value) in $parents.into_iter().zip($values) {
            if let Some(node) = parent {
                $grads.register::<$b>(node.id, value);
            }
        }
    };
}

/// An autodiff tensor of `t` that no gradient flows through.
fn untracked<B: Kernels, C: CheckpointStrategy>(t: FloatTensor<B>) -> FloatTensor<Autodiff<B, C>> {
    #[derive(Debug)]
    struct NoBackward;
    impl<B: Kernels> Backward<B, 0> for NoBackward {
        type State = ();
        fn backward(self, _: Ops<(), 0>, _: &mut Gradients, _: &mut Checkpointer) {}
    }
    match NoBackward.prepare::<C>([]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish((), t),
        OpsKind::UnTracked(prep) => prep.finish(t),
    }
}

impl<B: Kernels, C: CheckpointStrategy> FusedOps for Autodiff<B, C> {
    fn fused_mish(x: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct MishBackward;
        impl<B: Kernels> Backward<B, 1> for MishBackward {
            type State = FloatTensor<B>;
            fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
                let [parent] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                if let Some(node) = parent {
                    grads.register::<B>(node.id, B::mish_backward(ops.state, grad));
                }
            }
        }
        match MishBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let input = x.primitive().clone();
                prep.finish(input.clone(), B::mish(input))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::mish(x.into_primitive())),
        }
    }

    fn fused_batch_norm_rows(
        x: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        pool: usize,
        relu: bool,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct BatchNormRowsBackward;
        impl<B: Kernels> Backward<B, 3> for BatchNormRowsBackward {
            type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, NormRows);
            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
                let grad = grads.consume::<B>(&ops.node);
                let (x, stats, gamma, beta, mode) = ops.state;
                let values = B::batch_norm_rows_backward(x, stats, gamma, beta, grad, mode);
                register_grads!(B, ops.parents, grads, values);
            }
        }
        let mode = NormRows { epsilon, pool, relu };
        // The statistics are no parent: their dependence on `x` is in the backward formula.
        let stats = stats.into_primitive();
        let nodes = [x.node(), gamma.node(), beta.node()];
        let (x, gamma, beta) = (x.into_primitive(), gamma.into_primitive(), beta.into_primitive());
        match BatchNormRowsBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = B::batch_norm_rows(x.clone(), stats.clone(), gamma.clone(), beta.clone(), mode);
                prep.finish((x, stats, gamma, beta, mode), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::batch_norm_rows(x, stats, gamma, beta, mode)),
        }
    }

    fn fused_row_stats(x: FloatTensor<Self>) -> FloatTensor<Self> {
        // Statistics for the running averages: not differentiated.
        untracked::<B, C>(B::row_stats(x.into_primitive()))
    }

    fn fused_group_norm_mish(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        groups: usize,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct GroupNormMishBackward;
        impl<B: Kernels> Backward<B, 3> for GroupNormMishBackward {
            type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, usize, f64);
            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
                let grad = grads.consume::<B>(&ops.node);
                let (x, gamma, beta, groups, epsilon) = ops.state;
                let values = B::group_norm_mish_backward(x, gamma, beta, None, grad, groups, epsilon);
                register_grads!(B, ops.parents, grads, values);
            }
        }
        let nodes = [x.node(), gamma.node(), beta.node()];
        let (x, gamma, beta) = (x.into_primitive(), gamma.into_primitive(), beta.into_primitive());
        match GroupNormMishBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = B::group_norm_mish(x.clone(), gamma.clone(), beta.clone(), None, groups, epsilon);
                prep.finish((x, gamma, beta, groups, epsilon), out)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::group_norm_mish(x, gamma, beta, None, groups, epsilon))
            }
        }
    }

    fn fused_group_norm_mish_film(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        groups: usize,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct GroupNormMishFilmBackward;
        impl<B: Kernels> Backward<B, 5> for GroupNormMishFilmBackward {
            type State = ([FloatTensor<B>; 5], usize, f64);
            fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
                let grad = grads.consume::<B>(&ops.node);
                let ([x, gamma, beta, scale, shift], groups, epsilon) = ops.state;
                let values =
                    B::group_norm_mish_backward(x, gamma, beta, Some([scale, shift]), grad, groups, epsilon);
                register_grads!(B, ops.parents, grads, values);
            }
        }
        let nodes = [x.node(), gamma.node(), beta.node(), scale.node(), shift.node()];
        let p = [x, gamma, beta, scale, shift].map(|t| t.into_primitive());
        let run =
            |[x, g, b, s, t]: [FloatTensor<B>; 5]| B::group_norm_mish(x, g, b, Some([s, t]), groups, epsilon);
        match GroupNormMishFilmBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = run(p.clone());
                prep.finish((p, groups, epsilon), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(run(p)),
        }
    }

    fn fused_conv1d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        padding: usize,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct Conv1dBackward;
        impl<B: Kernels> Backward<B, 3> for Conv1dBackward {
            type State = (FloatTensor<B>, FloatTensor<B>, usize);
            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
                let grad = grads.consume::<B>(&ops.node);
                let (x, weight, padding) = ops.state;
                let values = <B as Kernels>::conv1d_backward(x, weight, grad, padding);
                register_grads!(B, ops.parents, grads, values);
            }
        }
        let nodes = [x.node(), weight.node(), bias.node()];
        let (x, weight, bias) = (x.into_primitive(), weight.into_primitive(), bias.into_primitive());
        match Conv1dBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = <B as Kernels>::conv1d(x.clone(), weight.clone(), bias, padding);
                prep.finish((x, weight, padding), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(<B as Kernels>::conv1d(x, weight, bias, padding)),
        }
    }

    fn fused_linear_rows(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct LinearRowsBackward;
        impl<B: Kernels> Backward<B, 3> for LinearRowsBackward {
            type State = (FloatTensor<B>, FloatTensor<B>);
            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
                let grad = grads.consume::<B>(&ops.node);
                let (x, weight) = ops.state;
                let [px, pw, pb] = ops.parents;
                let (dx, dw, db) = <B as Kernels>::linear_rows_backward(x, weight, grad, px.is_some());
                if let (Some(node), Some(dx)) = (px, dx) {
                    grads.register::<B>(node.id, dx);
                }
                if let Some(node) = pw {
                    grads.register::<B>(node.id, dw);
                }
                if let Some(node) = pb {
                    grads.register::<B>(node.id, db);
                }
            }
        }
        let nodes = [x.node(), weight.node(), bias.node()];
        let (x, weight, bias) = (x.into_primitive(), weight.into_primitive(), bias.into_primitive());
        match LinearRowsBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = <B as Kernels>::linear_rows(x.clone(), weight.clone(), bias);
                prep.finish((x, weight), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(<B as Kernels>::linear_rows(x, weight, bias)),
        }
    }

    // The optimiser's ops are never differentiated (burn steps the inner backend's tensors);
    // on autodiff tensors they run on the primitives and give untracked tensors.
    fn fused_adamw(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        step: AdamStep,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let moments = Some([moment_1.into_primitive(), moment_2.into_primitive()]);
        let [p, m1, m2] = B::adamw(param.into_primitive(), grad.into_primitive(), moments, step);
        (untracked::<B, C>(p), untracked::<B, C>(m1), untracked::<B, C>(m2))
    }

    fn fused_adamw_first(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        step: AdamStep,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let [p, m1, m2] = B::adamw(param.into_primitive(), grad.into_primitive(), None, step);
        (untracked::<B, C>(p), untracked::<B, C>(m1), untracked::<B, C>(m2))
    }

    fn fused_ema_mix(
        ema: FloatTensor<Self>,
        src: FloatTensor<Self>,
        keep: f32,
        take: f32,
    ) -> FloatTensor<Self> {
        untracked::<B, C>(B::ema_mix(ema.into_primitive(), src.into_primitive(), keep, take))
    }
}

/// Mish, `x tanh(softplus(x))`, as one op.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(Dispatch::fused_mish(x.into_dispatch()))
}

/// One AdamW step of a parameter ([`Kernels::adamw`]), one op: `(param, moment_1,
/// moment_2)`, `moments` none at the first step.
pub fn adamw<const D: usize>(
    param: Tensor<D>,
    grad: Tensor<D>,
    moments: Option<(Tensor<D>, Tensor<D>)>,
    step: AdamStep,
) -> (Tensor<D>, Tensor<D>, Tensor<D>) {
    let (param, grad) = (param.into_dispatch(), grad.into_dispatch());
    let (p, a, b) = match moments {
        Some((m1, m2)) => Dispatch::fused_adamw(param, grad, m1.into_dispatch(), m2.into_dispatch(), step),
        None => Dispatch::fused_adamw_first(param, grad, step),
    };
    (Tensor::from_dispatch(p), Tensor::from_dispatch(a), Tensor::from_dispatch(b))
}

/// `ema decay + src (1 - decay)`, one op, with the `f32` scalars burn's `mul_scalar` would
/// use (`decay` and `1 - decay` rounded from `f64`): the bits of
/// `ema.mul_scalar(decay) + src.mul_scalar(1.0 - decay)`.
pub fn ema_mix<const D: usize>(ema: Tensor<D>, src: Tensor<D>, decay: f64) -> Tensor<D> {
    Tensor::from_dispatch(Dispatch::fused_ema_mix(
        ema.into_dispatch(),
        src.into_dispatch(),
        decay as f32,
        (1.0 - decay) as f32,
    ))
}

/// `bn` applied to rows `[P, C]` (channels last: the P rows are its batch), then ReLU when
/// `relu`. In training (an autodiff device and the layer's training flag) the batch's
/// statistics normalise and the running ones move by `bn.momentum`, as
/// `BatchNorm::forward`; otherwise the running statistics normalise.
pub fn batch_norm_rows(x: Tensor<2>, bn: &BatchNorm, relu: bool) -> Tensor<2> {
    norm_rows(x, bn, 0, relu)
}

/// [`batch_norm_rows`] without ReLU, then the maximum over each group of `points`
/// consecutive rows: `[P, C] -> [P / points, C]` (PointNet's last layer and its max-pool,
/// one op: the normalised activation is never written out).
pub fn batch_norm_rows_max(x: Tensor<2>, bn: &BatchNorm, points: usize) -> Tensor<2> {
    norm_rows(x, bn, points, false)
}

fn norm_rows(x: Tensor<2>, bn: &BatchNorm, pool: usize, relu: bool) -> Tensor<2> {
    let [p, c] = x.dims();
    if !(x.device().is_autodiff() && bn.training.is_enabled()) {
        let mean = bn.running_mean.value().reshape([1, c]);
        let var = bn.running_var.value().reshape([1, c]);
        let scale = bn.gamma.val().reshape([1, c]) / (var + bn.epsilon).sqrt();
        let mut y = (x - mean) * scale + bn.beta.val().reshape([1, c]);
        if pool > 0 {
            y = y.reshape([p / pool, pool, c]).max_dim(1).reshape([p / pool, c]);
        }
        return if relu { burn::tensor::activation::relu(y) } else { y };
    }
    let stats: Tensor<2> =
        Tensor::from_dispatch(Dispatch::fused_row_stats(x.clone().detach().into_dispatch())).detach();
    let m = bn.momentum;
    let mean: Tensor<1> = stats.clone().narrow(0, 0, 1).reshape([c]);
    let var: Tensor<1> = stats.clone().narrow(0, 1, 1).reshape([c]);
    let running_mean = bn.running_mean.value_sync().mul_scalar(1.0 - m).add(mean.mul_scalar(m));
    let running_var = bn.running_var.value_sync().mul_scalar(1.0 - m).add(var.mul_scalar(m));
    bn.running_mean.update(running_mean.detach());
    bn.running_var.update(running_var.detach());
    Tensor::from_dispatch(Dispatch::fused_batch_norm_rows(
        x.into_dispatch(),
        stats.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
        pool,
        relu,
    ))
}

/// `mish(gn(x))` for `x` `[B, C, L]`, one op (the affine must be on: PFP's GroupNorms all
/// have it).
pub fn group_norm_mish(x: Tensor<3>, gn: &GroupNorm) -> Tensor<3> {
    let (Some(gamma), Some(beta)) = (&gn.gamma, &gn.beta) else {
        return burn::tensor::activation::mish(gn.forward(x));
    };
    Tensor::from_dispatch(Dispatch::fused_group_norm_mish(
        x.into_dispatch(),
        gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        gn.num_groups,
        gn.epsilon,
    ))
}

/// `mish(gn(x)) * scale + shift` for `x` `[B, C, L]`, `scale` and `shift` `[B, C]` (FiLM per
/// sample and channel), one op.
pub fn group_norm_mish_film(x: Tensor<3>, gn: &GroupNorm, scale: Tensor<2>, shift: Tensor<2>) -> Tensor<3> {
    let (Some(gamma), Some(beta)) = (&gn.gamma, &gn.beta) else {
        let [b, c] = scale.dims();
        return burn::tensor::activation::mish(gn.forward(x)) * scale.reshape([b, c, 1])
            + shift.reshape([b, c, 1]);
    };
    Tensor::from_dispatch(Dispatch::fused_group_norm_mish_film(
        x.into_dispatch(),
        gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        scale.into_dispatch(),
        shift.into_dispatch(),
        gn.num_groups,
        gn.epsilon,
    ))
}

/// `conv.forward(x)` for `x` `[B, C, L]`: one op (lowered to a matrix product over the whole
/// batch) for the convolutions PFP's U-Net has, stride 1, no dilation, one group, the same
/// padding on both sides and a bias; any other through burn's own.
pub fn conv1d(conv: &Conv1d, x: Tensor<3>) -> Tensor<3> {
    let padding = match conv.padding {
        PaddingConfig1d::Explicit(a, b) if a == b => Some(a),
        PaddingConfig1d::Valid => Some(0),
        _ => None,
    };
    match (padding, &conv.bias) {
        (Some(p), Some(bias)) if conv.stride == 1 && conv.dilation == 1 && conv.groups == 1 => {
            Tensor::from_dispatch(Dispatch::fused_conv1d(
                x.into_dispatch(),
                conv.weight.val().into_dispatch(),
                bias.val().into_dispatch(),
                p,
            ))
        }
        _ => conv.forward(x),
    }
}

/// `x` `[P, Ci]` through a kernel-1 `conv` as rows of points: `x W^T + b` (`[P, Co]`), one
/// op (one matrix product each way, the bias inside; PointNet's shared layers), or burn's
/// composed ops for a convolution without bias.
pub fn linear_rows(conv: &Conv1d, x: Tensor<2>) -> Tensor<2> {
    let w = conv.weight.val();
    let [o, i, k] = w.dims();
    assert_eq!(k, 1, "linear_rows takes a kernel-1 convolution");
    let w = w.reshape([o, i]);
    match &conv.bias {
        Some(b) => Tensor::from_dispatch(Dispatch::fused_linear_rows(
            x.into_dispatch(),
            w.into_dispatch(),
            b.val().into_dispatch(),
        )),
        None => x.matmul(w.transpose()),
    }
}

/// Mish and its derivative at `x`, from one exponential: with `e = exp x` and
/// `n = e (e + 2)`, `tanh(softplus x) = n / (n + 2)`, and its derivative is
/// `(1 - tanh^2) sigmoid(x)`. Above 20, `tanh(softplus x)` is 1 in f32.
#[inline(always)]
fn mish_and_grad(x: f32) -> (f32, f32) {
    if x > 20.0 {
        return (x, 1.0);
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    let t = n / (n + 2.0);
    let sig = e / (1.0 + e);
    (x * t, t + x * (1.0 - t * t) * sig)
}

/// Forces the baseline (SSE2) versions of flex's kernels where [`wide!`] made two (tests
/// compare the two bit for bit).
pub(crate) static BASELINE_ONLY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether this CPU runs the AVX2 + FMA versions of flex's kernels.
#[inline]
pub(crate) fn wide_cpu() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
            && !BASELINE_ONLY.load(std::sync::atomic::Ordering::Relaxed)
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// A function compiled twice: for the x86-64 baseline (SSE2, what the binary is built for, so
/// that it runs on every machine) and with AVX2 and FMA enabled, chosen at run time by the
/// CPU. The closures in its body (the per-chunk loops rayon runs) inherit the features, so
/// their loops vectorise 8 lanes wide instead of 4. Rust never contracts `a * b + c` into an
/// FMA nor reorders a floating-point sum, so both versions compute the same bits
/// (`wide_kernels_match_baseline_bit_for_bit`).
macro_rules! wide {
    ($(#[$meta:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        $(#[$meta])*
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                fn wide($($arg: $ty),*) -> $ret $body
                if $crate::learn::fused::wide_cpu() {
                    // SAFETY: the CPU has AVX2 and FMA, checked at run time just above.
                    return unsafe { wide($($arg),*) };
                }
            }
            fn base($($arg: $ty),*) -> $ret $body
            base($($arg),*)
        }
    };
}

/// The flex kernels: loops over contiguous `f32` buffers.
pub mod flex_kernels {
    use super::{AdamStep, Kernels, NormRows, mish_and_grad};
    use burn::backend::flex::{Flex, FlexTensor};
    use burn::tensor::{DType, Shape, TensorData};
    use rayon::prelude::*;
    use std::borrow::Cow;
    use std::mem::MaybeUninit;

    /// Rows per parallel chunk of a `[P, C]` pass.
    const ROWS: usize = 512;

    fn values(t: &FlexTensor) -> Cow<'_, [f32]> {
        assert_eq!(t.dtype(), DType::F32, "fused ops run on f32 tensors");
        match t.as_slice::<f32>() {
            Some(s) if s.len() == t.layout().num_elements() => Cow::Borrowed(s),
            _ => Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("contiguous").to_vec()),
        }
    }

    /// A buffer of `n` floats that `fill` initialises, every one, without zeroing it first
    /// (over the heap memory a step reuses, zeroing is a pass of its own: 6% of the cpu
    /// profile's step, `perf`).
    fn filled(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
        let mut v = Vec::with_capacity(n);
        fill(&mut v.spare_capacity_mut()[..n]);
        // SAFETY: `fill` wrote all `n` elements: each caller's loops cover its output whole
        // (and the tests compare every element of every output).
        unsafe { v.set_len(n) };
        v
    }

    fn tensor(v: Vec<f32>, shape: Shape) -> FlexTensor {
        FlexTensor::from_data(TensorData::new(v, shape))
    }

    fn dims2(t: &FlexTensor) -> (usize, usize) {
        let s = t.layout().shape();
        assert_eq!(s.num_dims(), 2, "rows ops take [P, C]");
        (s[0], s[1])
    }

    wide! {
    /// Per-channel sums of `x` and, when `squares`, of `x^2` over the rows, in f64.
    fn row_sums(x: &[f32], c: usize, squares: bool) -> (Vec<f64>, Vec<f64>) {
        let parts = x
            .par_chunks(ROWS * c)
            .map(|chunk| {
                let (mut s1, mut s2) = (vec![0f64; c], vec![0f64; c]);
                for row in chunk.chunks_exact(c) {
                    if squares {
                        for ((a, b), &v) in s1.iter_mut().zip(s2.iter_mut()).zip(row) {
                            let v = v as f64;
                            *a += v;
                            *b += v * v;
                        }
                    } else {
                        for (a, &v) in s1.iter_mut().zip(row) {
                            *a += v as f64;
                        }
                    }
                }
                (s1, s2)
            })
            .collect();
        in_order(parts, c)
    }
    }

    /// The per-chunk partial sums added in chunk order. Not rayon's `reduce`: it adds along
    /// its split tree, which the threads and their work stealing shape (cells that train at
    /// once share the engine's pool), and f64 addition is not associative, so the bits of a
    /// training could change from run to run.
    fn in_order(parts: Vec<(Vec<f64>, Vec<f64>)>, c: usize) -> (Vec<f64>, Vec<f64>) {
        parts.into_iter().fold((vec![0f64; c], vec![0f64; c]), |mut a, b| {
            a.0.iter_mut().zip(&b.0).for_each(|(x, y)| *x += y);
            a.1.iter_mut().zip(&b.1).for_each(|(x, y)| *x += y);
            a
        })
    }

    /// Means and biased variances per channel.
    fn row_moments(x: &[f32], p: usize, c: usize) -> (Vec<f64>, Vec<f64>) {
        let (s1, s2) = row_sums(x, c, true);
        let n = p.max(1) as f64;
        let mean: Vec<f64> = s1.iter().map(|s| s / n).collect();
        let var = s2.iter().zip(&mean).map(|(s, m)| (s / n - m * m).max(0.0)).collect();
        (mean, var)
    }

    /// A BatchNorm's per-channel affine from its statistics (`[mean.., var..]`): the output
    /// `z = x scale + shift` and the normalised input `xhat = x is + k0`.
    struct Affine {
        scale: Vec<f32>,
        shift: Vec<f32>,
        is: Vec<f32>,
        k0: Vec<f32>,
    }

    impl Affine {
        fn of(stats: &[f32], g: &[f32], b: &[f32], c: usize, epsilon: f64) -> Self {
            let (mean, var) = stats.split_at(c);
            let is: Vec<f32> = var.iter().map(|&v| (1.0 / (v as f64 + epsilon).sqrt()) as f32).collect();
            let k0: Vec<f32> = (0..c).map(|j| -mean[j] * is[j]).collect();
            let scale: Vec<f32> = (0..c).map(|j| g[j] * is[j]).collect();
            let shift: Vec<f32> = (0..c).map(|j| b[j] + g[j] * k0[j]).collect();
            Affine { scale, shift, is, k0 }
        }

        /// Per channel, the maximum of `z` over the rows of `group` into `out`.
        #[inline(always)]
        fn max_over(&self, group: &[f32], out: &mut [f32]) {
            out.fill(f32::NEG_INFINITY);
            for row in group.chunks_exact(out.len()) {
                for (((o, &x), &s), &t) in out.iter_mut().zip(row).zip(&self.scale).zip(&self.shift) {
                    let y = x * s + t;
                    *o = if y > *o { y } else { *o };
                }
            }
        }
    }

    impl Kernels for Flex {
        wide! {
            fn mish(x: FlexTensor) -> FlexTensor {
                let shape = x.layout().shape().clone();
                let v = values(&x);
                let out = filled(v.len(), |out| {
                    out.par_chunks_mut(1 << 14).zip(v.par_chunks(1 << 14)).for_each(|(o, i)| {
                        o.iter_mut().zip(i).for_each(|(o, &x)| {
                            o.write(mish_and_grad(x).0);
                        })
                    })
                });
                tensor(out, shape)
            }
        }

        wide! {
            fn mish_backward(x: FlexTensor, grad: FlexTensor) -> FlexTensor {
                let shape = x.layout().shape().clone();
                let (v, g) = (values(&x), values(&grad));
                let out = filled(v.len(), |out| {
                    out.par_chunks_mut(1 << 14).zip(v.par_chunks(1 << 14).zip(g.par_chunks(1 << 14))).for_each(
                        |(o, (i, g))| {
                            for ((o, &x), &g) in o.iter_mut().zip(i).zip(g) {
                                o.write(g * mish_and_grad(x).1);
                            }
                        },
                    )
                });
                tensor(out, shape)
            }
        }

        wide! {
            fn batch_norm_rows(
                x: FlexTensor,
                stats: FlexTensor,
                gamma: FlexTensor,
                beta: FlexTensor,
                mode: NormRows,
            ) -> FlexTensor {
                let (p, c) = dims2(&x);
                let (v, g, b, st) = (values(&x), values(&gamma), values(&beta), values(&stats));
                let a = Affine::of(&st, &g, &b, c, mode.epsilon);
                let relu = mode.relu;
                if mode.pool > 0 {
                    let pool = mode.pool;
                    assert_eq!(p % pool, 0, "{p} rows in groups of {pool}");
                    let mut out = vec![0f32; (p / pool) * c];
                    out.par_chunks_mut(c).zip(v.par_chunks(pool * c)).for_each(|(o, group)| {
                        a.max_over(group, o);
                        if relu {
                            o.iter_mut().for_each(|y| *y = y.max(0.0));
                        }
                    });
                    return tensor(out, Shape::new([p / pool, c]));
                }
                let out = filled(v.len(), |out| {
                    out.par_chunks_mut(ROWS * c).zip(v.par_chunks(ROWS * c)).for_each(|(o, i)| {
                        for (orow, irow) in o.chunks_exact_mut(c).zip(i.chunks_exact(c)) {
                            for (((o, &x), &s), &t) in orow.iter_mut().zip(irow).zip(&a.scale).zip(&a.shift) {
                                let y = x * s + t;
                                o.write(if relu && y < 0.0 { 0.0 } else { y });
                            }
                        }
                    })
                });
                tensor(out, Shape::new([p, c]))
            }
        }

        wide! {
            fn batch_norm_rows_backward(
                x: FlexTensor,
                stats: FlexTensor,
                gamma: FlexTensor,
                beta: FlexTensor,
                grad: FlexTensor,
                mode: NormRows,
            ) -> [FlexTensor; 3] {
                let (p, c) = dims2(&x);
                let (v, g, b, st, dy) =
                    (values(&x), values(&gamma), values(&beta), values(&stats), values(&grad));
                let a = Affine::of(&st, &g, &b, c, mode.epsilon);
                let relu = mode.relu;
                let n = p.max(1) as f64;
                let to32 = |s: Vec<f64>| s.into_iter().map(|v| v as f32).collect::<Vec<f32>>();
                if mode.pool > 0 {
                    // The gradient reaches each group's maximum only (the first, on a tie), then
                    // flows back through the normalisation: dense in dx through the statistics.
                    let pool = mode.pool;
                    let picks: Vec<(Vec<usize>, Vec<f32>)> = v
                        .par_chunks(pool * c)
                        .zip(dy.par_chunks(c))
                        .map(|(group, d)| {
                            let (mut best, mut at) = (vec![f32::NEG_INFINITY; c], vec![0usize; c]);
                            for (r, row) in group.chunks_exact(c).enumerate() {
                                for j in 0..c {
                                    let y = row[j] * a.scale[j] + a.shift[j];
                                    if y > best[j] {
                                        best[j] = y;
                                        at[j] = r;
                                    }
                                }
                            }
                            let dz = (0..c).map(|j| if !relu || best[j] > 0.0 { d[j] } else { 0.0 }).collect();
                            (at, dz)
                        })
                        .collect();
                    let (mut sdz, mut sdzx) = (vec![0f64; c], vec![0f64; c]);
                    for (m, (at, dz)) in picks.iter().enumerate() {
                        for j in 0..c {
                            let xv = v[(m * pool + at[j]) * c + j];
                            sdz[j] += dz[j] as f64;
                            sdzx[j] += (dz[j] * (xv * a.is[j] + a.k0[j])) as f64;
                        }
                    }
                    let mdz: Vec<f32> = sdz.iter().map(|s| (s / n) as f32).collect();
                    let mdzx: Vec<f32> = sdzx.iter().map(|s| (s / n) as f32).collect();
                    let dx = filled(v.len(), |dx| {
                        dx.par_chunks_mut(pool * c).zip(v.par_chunks(pool * c).zip(&picks)).for_each(
                            |(o, (i, (at, dz)))| {
                                for (r, (orow, irow)) in o.chunks_exact_mut(c).zip(i.chunks_exact(c)).enumerate() {
                                    for j in 0..c {
                                        let xh = irow[j] * a.is[j] + a.k0[j];
                                        let d = -a.scale[j] * (mdz[j] + xh * mdzx[j]);
                                        orow[j].write(if r == at[j] { d + a.scale[j] * dz[j] } else { d });
                                    }
                                }
                            },
                        )
                    });
                    return [
                        tensor(dx, Shape::new([p, c])),
                        tensor(to32(sdzx), Shape::new([c])),
                        tensor(to32(sdz), Shape::new([c])),
                    ];
                }
                // The gradient through the ReLU (where the output was positive) and xhat, per row;
                // written as selects over whole rows so that the loops vectorise. The closures
                // take slices by value (`move`): through a captured `&Vec` each length and
                // pointer was reloaded per element.
                let (scale, shift, is, k0) = (&a.scale[..], &a.shift[..], &a.is[..], &a.k0[..]);
                let row = move |irow: &[f32], drow: &[f32], dz: &mut [f32], xh: &mut [f32]| {
                    for (((((dz, xh), &x), &d), (&s, &t)), (&i, &k)) in dz
                        .iter_mut()
                        .zip(xh.iter_mut())
                        .zip(irow)
                        .zip(drow)
                        .zip(scale.iter().zip(shift))
                        .zip(is.iter().zip(k0))
                    {
                        let z = x * s + t;
                        *dz = if !relu || z > 0.0 { d } else { 0.0 };
                        *xh = x * i + k;
                    }
                };
                let parts = v
                    .par_chunks(ROWS * c)
                    .zip(dy.par_chunks(ROWS * c))
                    .map(move |(i, d)| {
                        let (mut s1, mut s2) = (vec![0f64; c], vec![0f64; c]);
                        let (mut dz, mut xh) = (vec![0f32; c], vec![0f32; c]);
                        for (irow, drow) in i.chunks_exact(c).zip(d.chunks_exact(c)) {
                            row(irow, drow, &mut dz, &mut xh);
                            for (((a, b), &dz), &xh) in s1.iter_mut().zip(s2.iter_mut()).zip(&dz).zip(&xh) {
                                *a += dz as f64;
                                *b += (dz * xh) as f64;
                            }
                        }
                        (s1, s2)
                    })
                    .collect();
                let (sdz, sdzx) = in_order(parts, c);
                let mdz: Vec<f32> = sdz.iter().map(|s| (s / n) as f32).collect();
                let mdzx: Vec<f32> = sdzx.iter().map(|s| (s / n) as f32).collect();
                let (mdz, mdzx) = (&mdz[..], &mdzx[..]);
                let dx = filled(v.len(), |dx| {
                    dx.par_chunks_mut(ROWS * c).zip(v.par_chunks(ROWS * c).zip(dy.par_chunks(ROWS * c))).for_each(
                        move |(o, (i, d))| {
                            let (mut dz, mut xh) = (vec![0f32; c], vec![0f32; c]);
                            for ((orow, irow), drow) in
                                o.chunks_exact_mut(c).zip(i.chunks_exact(c)).zip(d.chunks_exact(c))
                            {
                                row(irow, drow, &mut dz, &mut xh);
                                for (((((o, &dz), &xh), &k), &m1), &m2) in
                                    orow.iter_mut().zip(&dz).zip(&xh).zip(scale).zip(mdz).zip(mdzx)
                                {
                                    o.write(k * (dz - m1 - xh * m2));
                                }
                            }
                        },
                    )
                });
                [
                    tensor(dx, Shape::new([p, c])),
                    tensor(to32(sdzx), Shape::new([c])),
                    tensor(to32(sdz), Shape::new([c])),
                ]
            }
        }

        wide! {
            fn row_stats(x: FlexTensor) -> FlexTensor {
                let (p, c) = dims2(&x);
                let (mean, var) = row_moments(&values(&x), p, c);
                let out: Vec<f32> = mean.iter().chain(&var).map(|&v| v as f32).collect();
                tensor(out, Shape::new([2, c]))
            }
        }

        wide! {
            fn group_norm_mish(
                x: FlexTensor,
                gamma: FlexTensor,
                beta: FlexTensor,
                film: Option<[FlexTensor; 2]>,
                groups: usize,
                epsilon: f64,
            ) -> FlexTensor {
                let shape = x.layout().shape().clone();
                let (_, c, l) = dims3(&shape, groups);
                let (v, g, b) = (values(&x), values(&gamma), values(&beta));
                let film = film.as_ref().map(|[s, t]| (values(s), values(t)));
                let cg = c / groups;
                let span = cg * l;
                let out = filled(v.len(), |out| {
                    out.par_chunks_mut(span).zip(v.par_chunks(span)).enumerate().for_each(|(k, (o, i))| {
                        let c0 = (k % groups) * cg;
                        let bc0 = (k / groups) * c + c0;
                        let (mean, invstd) = moments(i, epsilon);
                        for (ch, (orow, irow)) in o.chunks_exact_mut(l).zip(i.chunks_exact(l)).enumerate() {
                            let s = g[c0 + ch] * invstd;
                            let t = b[c0 + ch] - mean * s;
                            let (fs, ft) =
                                film.as_ref().map_or((1.0, 0.0), |(fs, ft)| (fs[bc0 + ch], ft[bc0 + ch]));
                            for (o, &x) in orow.iter_mut().zip(irow) {
                                o.write(mish_and_grad(x * s + t).0 * fs + ft);
                            }
                        }
                    })
                });
                tensor(out, shape)
            }
        }

        wide! {
            fn group_norm_mish_backward(
                x: FlexTensor,
                gamma: FlexTensor,
                beta: FlexTensor,
                film: Option<[FlexTensor; 2]>,
                grad: FlexTensor,
                groups: usize,
                epsilon: f64,
            ) -> Vec<FlexTensor> {
                let shape = x.layout().shape().clone();
                let (bsz, c, l) = dims3(&shape, groups);
                let (v, g, b, dy) = (values(&x), values(&gamma), values(&beta), values(&grad));
                let fv = film.as_ref().map(|[s, _]| values(s));
                let cg = c / groups;
                let span = cg * l;
                let n = span as f32;
                let mut dx = vec![0f32; v.len()];
                // Per group: its channels' (d gamma, d beta, d scale, d shift); the first two
                // summed over the batch afterwards.
                let partial: Vec<(usize, [Vec<f32>; 4])> = dx
                    .par_chunks_mut(span)
                    .zip(v.par_chunks(span).zip(dy.par_chunks(span)))
                    .enumerate()
                    .map(|(k, (o, (i, d)))| {
                        let c0 = (k % groups) * cg;
                        let bc0 = (k / groups) * c + c0;
                        let (mean, invstd) = moments(i, epsilon);
                        let mut sums = [vec![0f32; cg], vec![0f32; cg], vec![0f32; cg], vec![0f32; cg]];
                        let (mut s1, mut s2) = (0f64, 0f64);
                        // First pass: dz = dy * scale * mish'(z) kept in `o`; the sums.
                        for ch in 0..cg {
                            let (gam, bet) = (g[c0 + ch], b[c0 + ch]);
                            let fs = fv.as_ref().map_or(1.0, |fs| fs[bc0 + ch]);
                            let (mut a, mut bb, mut ds, mut dt) = (0f64, 0f64, 0f64, 0f64);
                            for t in ch * l..(ch + 1) * l {
                                let xhat = (i[t] - mean) * invstd;
                                let (m, dm) = mish_and_grad(xhat * gam + bet);
                                ds += (d[t] * m) as f64;
                                dt += d[t] as f64;
                                let dz = d[t] * fs * dm;
                                o[t] = dz;
                                a += (dz * xhat) as f64;
                                bb += dz as f64;
                                let dxhat = dz * gam;
                                s1 += dxhat as f64;
                                s2 += (dxhat * xhat) as f64;
                            }
                            sums[0][ch] = a as f32;
                            sums[1][ch] = bb as f32;
                            sums[2][ch] = ds as f32;
                            sums[3][ch] = dt as f32;
                        }
                        let (m1, m2) = ((s1 / n as f64) as f32, (s2 / n as f64) as f32);
                        for ch in 0..cg {
                            let gam = g[c0 + ch];
                            for t in ch * l..(ch + 1) * l {
                                let xhat = (i[t] - mean) * invstd;
                                o[t] = invstd * (o[t] * gam - m1 - xhat * m2);
                            }
                        }
                        (k, sums)
                    })
                    .collect();
                let (mut dgamma, mut dbeta) = (vec![0f32; c], vec![0f32; c]);
                let (mut dscale, mut dshift) = (vec![0f32; bsz * c], vec![0f32; bsz * c]);
                for (k, [dg, db, ds, dt]) in partial {
                    let c0 = (k % groups) * cg;
                    let bc0 = (k / groups) * c + c0;
                    for ch in 0..cg {
                        dgamma[c0 + ch] += dg[ch];
                        dbeta[c0 + ch] += db[ch];
                        dscale[bc0 + ch] = ds[ch];
                        dshift[bc0 + ch] = dt[ch];
                    }
                }
                let mut out =
                    vec![tensor(dx, shape), tensor(dgamma, Shape::new([c])), tensor(dbeta, Shape::new([c]))];
                if film.is_some() {
                    out.push(tensor(dscale, Shape::new([bsz, c])));
                    out.push(tensor(dshift, Shape::new([bsz, c])));
                }
                out
            }
        }

        wide! {
            fn conv1d(
                x: FlexTensor,
                weight: FlexTensor,
                bias: FlexTensor,
                padding: usize,
            ) -> FlexTensor {
                let g = ConvGeom::of(&x, &weight, padding);
                let (v, w, bias) = (values(&x), values(&weight), values(&bias));
                let col = im2col(&g, &v);
                // Y [Co, B Lo] = W [Co, Ci K] x col [Ci K, B Lo]
                let yt = matmul_new((g.co, g.n, g.kc), (&w, g.kc as isize, 1), (&col, g.n as isize, 1));
                let (lo, n) = (g.lo, g.n);
                let out = filled(g.b * g.co * lo, |out| {
                    out.par_chunks_mut(g.co * lo).enumerate().for_each(|(bb, ob)| {
                        for (c, orow) in ob.chunks_exact_mut(lo).enumerate() {
                            for (o, &y) in orow.iter_mut().zip(&yt[c * n + bb * lo..][..lo]) {
                                o.write(y + bias[c]);
                            }
                        }
                    })
                });
                tensor(out, Shape::new([g.b, g.co, lo]))
            }
        }

        wide! {
            fn linear_rows(
                x: FlexTensor,
                weight: FlexTensor,
                bias: FlexTensor,
            ) -> FlexTensor {
                let ((p, ci), (co, wi)) = (dims2(&x), dims2(&weight));
                assert_eq!(wi, ci, "linear_rows: the weight's input width");
                let (v, w, b) = (values(&x), values(&weight), values(&bias));
                // Y [P, Co] = bias + X [P, Ci] x W^T [Ci, Co]
                let mut out = filled(p * co, |out| {
                    out.par_chunks_mut(ROWS * co).for_each(|o| {
                        o.chunks_exact_mut(co).for_each(|r| {
                            r.iter_mut().zip(b.iter()).for_each(|(d, &b)| {
                                d.write(b);
                            })
                        })
                    })
                });
                matmul_add(&mut out, (p, co, ci), (&v, ci as isize, 1), (&w, 1, ci as isize));
                tensor(out, Shape::new([p, co]))
            }
        }

        wide! {
            fn linear_rows_backward(
                x: FlexTensor,
                weight: FlexTensor,
                grad: FlexTensor,
                need_x: bool,
            ) -> (Option<FlexTensor>, FlexTensor, FlexTensor) {
                let ((p, ci), (co, _)) = (dims2(&x), dims2(&weight));
                let (v, w, dy) = (values(&x), values(&weight), values(&grad));
                // dW [Co, Ci] = dY^T [Co, P] x X [P, Ci]
                let dw = matmul_new((co, ci, p), (&dy, 1, co as isize), (&v, ci as isize, 1));
                let db: Vec<f32> = row_sums(&dy, co, false).0.into_iter().map(|s| s as f32).collect();
                let dx = need_x.then(|| {
                    // dX [P, Ci] = dY [P, Co] x W [Co, Ci]
                    let dx = matmul_new((p, ci, co), (&dy, co as isize, 1), (&w, ci as isize, 1));
                    tensor(dx, Shape::new([p, ci]))
                });
                (dx, tensor(dw, Shape::new([co, ci])), tensor(db, Shape::new([co])))
            }
        }

        wide! {
            fn adamw(
                param: FlexTensor,
                grad: FlexTensor,
                moments: Option<[FlexTensor; 2]>,
                step: AdamStep,
            ) -> [FlexTensor; 3] {
                const CHUNK: usize = 1 << 12;
                let shape = param.layout().shape().clone();
                let (p, g) = (values(&param), values(&grad));
                let n = p.len();
                assert_eq!(g.len(), n, "adamw: the gradient's size");
                let moments = moments.as_ref().map(|[a, b]| (values(a), values(b)));
                let (f1, f2) = step.factors();
                let (mut po, mut m1o, mut m2o) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
                let (pd, m1d, m2d) =
                    (&mut po.spare_capacity_mut()[..n], &mut m1o.spare_capacity_mut()[..n], &mut m2o.spare_capacity_mut()[..n]);
                // Every scalar a local copied into the loops (read through a reference, each
                // would be reloaded per element, and the loop would not vectorise).
                let AdamStep { beta_1: b1, beta_2: b2, epsilon: eps, correction_1: c1, correction_2: c2, keep, lr } =
                    step;
                let update = move |p: f32, a: f32, b: f32| p * keep - (a / c1) / ((b / c2).sqrt() + eps) * lr;
                let (p, g, moments) = (&*p, &*g, moments.as_ref().map(|(a, b)| (&**a, &**b)));
                pd.par_chunks_mut(CHUNK).zip(m1d.par_chunks_mut(CHUNK).zip(m2d.par_chunks_mut(CHUNK))).enumerate().for_each(
                    move |(k, (pd, (m1d, m2d)))| {
                        let r = k * CHUNK..k * CHUNK + pd.len();
                        let outs = pd.iter_mut().zip(m1d.iter_mut().zip(m2d.iter_mut()));
                        let ins = p[r.clone()].iter().zip(&g[r.clone()]);
                        // Zipped slices, no index: the loops vectorise (the operations are
                        // the same per element, so the bits are too).
                        match moments {
                            Some((m1, m2)) => {
                                let olds = m1[r.clone()].iter().zip(&m2[r]);
                                for ((po, (ao, bo)), ((&p, &g), (&a, &b))) in outs.zip(ins.zip(olds)) {
                                    let (a, b) = (a * b1 + g * f1, b * b2 + g * g * f2);
                                    po.write(update(p, a, b));
                                    ao.write(a);
                                    bo.write(b);
                                }
                            }
                            None => {
                                for ((po, (ao, bo)), (&p, &g)) in outs.zip(ins) {
                                    let (a, b) = (g * f1, g * g * f2);
                                    po.write(update(p, a, b));
                                    ao.write(a);
                                    bo.write(b);
                                }
                            }
                        }
                    },
                );
                // SAFETY: the loop above wrote all `n` elements of each buffer (its chunks
                // cover the three alike).
                unsafe {
                    po.set_len(n);
                    m1o.set_len(n);
                    m2o.set_len(n);
                }
                [tensor(po, shape.clone()), tensor(m1o, shape.clone()), tensor(m2o, shape)]
            }
        }

        wide! {
            fn ema_mix(ema: FlexTensor, src: FlexTensor, keep: f32, take: f32) -> FlexTensor {
                let shape = ema.layout().shape().clone();
                let (e, s) = (values(&ema), values(&src));
                assert_eq!(e.len(), s.len(), "ema_mix: the sizes");
                let out = filled(e.len(), |out| {
                    out.par_chunks_mut(1 << 14).zip(e.par_chunks(1 << 14).zip(s.par_chunks(1 << 14))).for_each(
                        |(o, (e, s))| {
                            for ((o, &e), &s) in o.iter_mut().zip(e).zip(s) {
                                o.write(e * keep + s * take);
                            }
                        },
                    )
                });
                tensor(out, shape)
            }
        }

        wide! {
            fn conv1d_backward(
                x: FlexTensor,
                weight: FlexTensor,
                grad: FlexTensor,
                padding: usize,
            ) -> [FlexTensor; 3] {
                let g = ConvGeom::of(&x, &weight, padding);
                let (v, w, dy) = (values(&x), values(&weight), values(&grad));
                let (lo, n, kc) = (g.lo, g.n, g.kc);
                // dY [Co, B Lo] from dy [B, Co, Lo]
                let dyt = filled(g.co * n, |dyt| {
                    dyt.par_chunks_mut(n).enumerate().for_each(|(c, row)| {
                        for bb in 0..g.b {
                            for (d, &s) in row[bb * lo..][..lo].iter_mut().zip(&dy[(bb * g.co + c) * lo..][..lo]) {
                                d.write(s);
                            }
                        }
                    })
                });
                let db: Vec<f32> =
                    dyt.par_chunks(n).map(|r| r.iter().map(|&v| v as f64).sum::<f64>() as f32).collect();
                let col = im2col(&g, &v);
                // dW [Co, Ci K] = dY [Co, B Lo] x col^T [B Lo, Ci K]
                let dw = matmul_new((g.co, kc, n), (&dyt, n as isize, 1), (&col, 1, n as isize));
                // dcol [Ci K, B Lo] = W^T [Ci K, Co] x dY [Co, B Lo]
                let dcol = matmul_new((kc, n, g.co), (&w, 1, kc as isize), (&dyt, n as isize, 1));
                let dx = col2im(&g, &dcol);
                [
                    tensor(dx, Shape::new([g.b, g.ci, g.l])),
                    tensor(dw, Shape::new([g.co, g.ci, g.k])),
                    tensor(db, Shape::new([g.co])),
                ]
            }
        }
    }

    /// The shapes of a stride-1 convolution and its lowering to matrix products: the
    /// columns `col [Ci K, B Lo]`, `col[(c K + j), b Lo + t] = x[b, c, t + j - padding]`.
    struct ConvGeom {
        b: usize,
        ci: usize,
        l: usize,
        co: usize,
        k: usize,
        p: usize,
        lo: usize,
        n: usize,
        kc: usize,
    }

    impl ConvGeom {
        fn of(x: &FlexTensor, w: &FlexTensor, p: usize) -> Self {
            let (xs, ws) = (x.layout().shape(), w.layout().shape());
            assert!(xs.num_dims() == 3 && ws.num_dims() == 3, "conv1d takes [B, Ci, L] and [Co, Ci, K]");
            let (b, ci, l, co, k) = (xs[0], xs[1], xs[2], ws[0], ws[2]);
            assert_eq!(ws[1], ci, "conv1d: the weight's input channels");
            assert!(l + 2 * p >= k, "conv1d: a kernel of {k} over {l} + 2 x {p}");
            let lo = l + 2 * p - k + 1;
            ConvGeom { b, ci, l, co, k, p, lo, n: b * lo, kc: ci * k }
        }

        /// The valid output positions `t` of kernel tap `j`: `0 <= t + j - p < l`.
        fn taps(&self, j: usize) -> std::ops::Range<usize> {
            let start = self.p.saturating_sub(j);
            let end = (self.l + self.p).saturating_sub(j).min(self.lo);
            start..end.max(start)
        }
    }

    wide! {
    fn im2col(g: &ConvGeom, x: &[f32]) -> Vec<f32> {
        filled(g.kc * g.n, |col| {
            col.par_chunks_mut(g.n).enumerate().for_each(|(r, row)| {
                let (c, j) = (r / g.k, r % g.k);
                let ts = g.taps(j);
                for bb in 0..g.b {
                    let src = &x[(bb * g.ci + c) * g.l..][..g.l];
                    let dst = &mut row[bb * g.lo..][..g.lo];
                    let s0 = ts.start + j - g.p;
                    // The padding's zeros, then the tap's inputs, then zeros.
                    dst[..ts.start].iter_mut().for_each(|d| {
                        d.write(0.0);
                    });
                    for (d, &s) in dst[ts.clone()].iter_mut().zip(&src[s0..s0 + ts.len()]) {
                        d.write(s);
                    }
                    dst[ts.end..].iter_mut().for_each(|d| {
                        d.write(0.0);
                    });
                }
            })
        })
    }
    }

    wide! {
    fn col2im(g: &ConvGeom, dcol: &[f32]) -> Vec<f32> {
        let mut dx = vec![0f32; g.b * g.ci * g.l];
        dx.par_chunks_mut(g.l).enumerate().for_each(|(r, row)| {
            let (bb, c) = (r / g.ci, r % g.ci);
            for j in 0..g.k {
                let ts = g.taps(j);
                let s0 = ts.start + j - g.p;
                let src = &dcol[(c * g.k + j) * g.n + bb * g.lo..][..g.lo];
                for (d, &v) in row[s0..s0 + ts.len()].iter_mut().zip(&src[ts]) {
                    *d += v;
                }
            }
        });
        dx
    }
    }

    /// `dst [m, n] += lhs [m, k] x rhs [k, n]`, each operand given with its (row, column)
    /// strides; `dst` row-major.
    fn matmul_add(
        dst: &mut [f32],
        (m, n, k): (usize, usize, usize),
        lhs: (&[f32], isize, isize),
        rhs: (&[f32], isize, isize),
    ) {
        assert_eq!(dst.len(), m * n);
        // SAFETY: `dst` holds the m x n floats gemm reads and writes.
        unsafe { gemm_raw(dst.as_mut_ptr(), (m, n, k), lhs, rhs, true) }
    }

    /// `lhs [m, k] x rhs [k, n]` into a new row-major buffer, written by gemm whole (it does
    /// not read its destination when not accumulating), so never zeroed first.
    fn matmul_new(
        (m, n, k): (usize, usize, usize),
        lhs: (&[f32], isize, isize),
        rhs: (&[f32], isize, isize),
    ) -> Vec<f32> {
        filled(m * n, |dst| {
            // SAFETY: `dst` has room for the m x n floats gemm writes; it reads none of them.
            unsafe { gemm_raw(dst.as_mut_ptr().cast(), (m, n, k), lhs, rhs, false) }
        })
    }

    /// `lhs x rhs` (`+=` when `accumulate`, as [`matmul_add`]) into `dst`, which must have room for `m x n` floats (initialised when
    /// `accumulate`).
    unsafe fn gemm_raw(
        dst: *mut f32,
        (m, n, k): (usize, usize, usize),
        lhs: (&[f32], isize, isize),
        rhs: (&[f32], isize, isize),
        accumulate: bool,
    ) {
        let parallel =
            if m * n * k >= 1 << 18 { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
        // SAFETY: every index the strides reach lies inside its slice: lhs (m-1) rs + (k-1) cs
        // and rhs (k-1) rs + (n-1) cs are within the matrices the callers lay out.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                dst,
                1,
                n as isize,
                accumulate,
                lhs.0.as_ptr(),
                lhs.2,
                lhs.1,
                rhs.0.as_ptr(),
                rhs.2,
                rhs.1,
                if accumulate { 1.0 } else { 0.0 },
                1.0,
                false,
                false,
                false,
                parallel,
            );
        }
    }

    fn dims3(shape: &Shape, groups: usize) -> (usize, usize, usize) {
        assert_eq!(shape.num_dims(), 3, "group_norm_mish takes [B, C, L]");
        let (b, c, l) = (shape[0], shape[1], shape[2]);
        assert!(groups > 0 && c % groups == 0, "{c} channels in {groups} groups");
        (b, c, l)
    }

    /// Mean and `1 / sqrt(var + eps)` of a slice (biased variance, f64 sums).
    #[inline(always)]
    fn moments(x: &[f32], epsilon: f64) -> (f32, f32) {
        let (mut s1, mut s2) = (0f64, 0f64);
        for &v in x {
            let v = v as f64;
            s1 += v;
            s2 += v * v;
        }
        let n = x.len().max(1) as f64;
        let mean = s1 / n;
        let var = (s2 / n - mean * mean).max(0.0);
        (mean as f32, (1.0 / (var + epsilon).sqrt()) as f32)
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        /// A `[chunks x ROWS, c]` input whose chunk `k` holds `parts[k]` in its first row and
        /// zeros below: each chunk's partial sum is exactly `parts[k]`.
        fn chunked(parts: &[f32], c: usize) -> FlexTensor {
            let mut v = vec![0f32; parts.len() * ROWS * c];
            for (k, &s) in parts.iter().enumerate() {
                v[k * ROWS * c..][..c].fill(s);
            }
            tensor(v, Shape::new([parts.len() * ROWS, c]))
        }

        /// Partial sums whose total depends on the order they are added in: `1 + B` is `B`
        /// in f64, so summed left to right they give 1 (only the last 1 survives), while
        /// any split into halves loses the 1s on both sides of `B` and `-B`.
        const PARTS: [f32; 8] = [1.0, B, 1.0, 1.0, 1.0, 1.0, -B, 1.0];
        /// 2^60, whose f64 spacing is 256.
        const B: f32 = 1_152_921_504_606_846_976.0;

        /// Per-channel sums are the same bits at every thread count (rayon's `reduce`, used
        /// before, added along its split tree and gave 0 here, not the in-order 1): the bits a
        /// training gives cannot depend on the threads, nor on the cells that share the pool.
        #[test]
        fn row_sums_add_in_chunk_order_at_any_thread_count() {
            let c = 3;
            let n = (PARTS.len() * ROWS) as f64;
            let in_order = PARTS.iter().fold(0f64, |s, &p| s + p as f64);
            assert_eq!(in_order, 1.0);
            for threads in [1, 2, 3, 5, 8] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let (stats, grads) = pool.install(|| {
                    let stats = <Flex as Kernels>::row_stats(chunked(&PARTS, c));
                    let ones = tensor(vec![1f32; c], Shape::new([c]));
                    let zeros = tensor(vec![0f32; c], Shape::new([c]));
                    let unit = tensor([vec![0f32; c], vec![1f32; c]].concat(), Shape::new([2, c]));
                    let mode = NormRows { epsilon: 0.0, pool: 0, relu: false };
                    let x = tensor(vec![0f32; PARTS.len() * ROWS * c], Shape::new([PARTS.len() * ROWS, c]));
                    let grads = <Flex as Kernels>::batch_norm_rows_backward(
                        x,
                        unit,
                        ones,
                        zeros,
                        chunked(&PARTS, c),
                        mode,
                    );
                    (stats, grads)
                });
                let stats = values(&stats).to_vec();
                assert_eq!(stats[..c], vec![(in_order / n) as f32; c][..], "means at {threads} threads");
                // beta's gradient is the sum of the output's gradient over the rows.
                assert_eq!(
                    values(&grads[2]).to_vec(),
                    vec![in_order as f32; c],
                    "d beta at {threads} threads"
                );
            }
        }
    }
}

/// The libtorch kernels: libtorch's own where it has them, the backward passes in a few
/// libtorch ops (CPU and CUDA alike).
#[cfg(feature = "libtorch")]
#[allow(deprecated)] // burn-tch is deprecated in 0.22; chosen by measurement (ARCHITECTURE.md)
mod libtorch_kernels {
    use super::{AdamStep, Kernels, NormRows};
    use burn::backend::libtorch::{LibTorch, TchTensor};
    use burn::backend::tensor::FloatTensor;
    use tch::{Kind, Tensor};

    fn wrap(t: Tensor) -> TchTensor {
        TchTensor::new(t)
    }

    /// The maximum over each group of `pool` rows of `y` `[P, C]` and where it was (`pool` 0:
    /// `y` itself).
    fn pool_rows(y: Tensor, pool: usize) -> (Tensor, Option<Tensor>) {
        if pool == 0 {
            return (y, None);
        }
        let c = y.size()[1];
        let (m, at) = y.reshape([-1, pool as i64, c]).max_dim(1, false);
        (m, Some(at))
    }

    /// `x` normalised per channel of dim 1 by the statistics over `dims`: `(xhat, invstd)`.
    fn normalised(x: &Tensor, dims: &[i64], epsilon: f64) -> (Tensor, Tensor) {
        let (var, mean) = x.var_mean_correction(Some(dims), 0i64, true);
        let invstd = (var + epsilon).rsqrt();
        ((x - mean) * &invstd, invstd)
    }

    impl Kernels for LibTorch {
        fn mish(x: FloatTensor<Self>) -> FloatTensor<Self> {
            wrap(x.tensor.mish())
        }

        fn adamw(
            param: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            moments: Option<[FloatTensor<Self>; 2]>,
            step: AdamStep,
        ) -> [FloatTensor<Self>; 3] {
            // The same operations as burn's AdamW on burn-tch, in its order.
            let (f1, f2) = step.factors();
            let g = &grad.tensor;
            let (m1, m2) = match moments {
                Some([a, b]) => (
                    &a.tensor * step.beta_1 as f64 + g * f1 as f64,
                    &b.tensor * step.beta_2 as f64 + (g * g) * f2 as f64,
                ),
                None => (g * f1 as f64, (g * g) * f2 as f64),
            };
            let delta = (&m1 / step.correction_1 as f64)
                / ((&m2 / step.correction_2 as f64).sqrt() + step.epsilon as f64);
            let p = &param.tensor * step.keep as f64 - delta * step.lr as f64;
            [wrap(p), wrap(m1), wrap(m2)]
        }

        fn ema_mix(
            ema: FloatTensor<Self>,
            src: FloatTensor<Self>,
            keep: f32,
            take: f32,
        ) -> FloatTensor<Self> {
            wrap(&ema.tensor * keep as f64 + &src.tensor * take as f64)
        }

        fn mish_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
            wrap(x.tensor.mish_backward(&grad.tensor))
        }

        fn batch_norm_rows(
            x: FloatTensor<Self>,
            stats: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            mode: NormRows,
        ) -> FloatTensor<Self> {
            // libtorch's own kernel, told the batch's statistics as its "running" ones.
            let (mean, var) = (stats.tensor.get(0), stats.tensor.get(1));
            let (y, _, _) = x.tensor.native_batch_norm(
                Some(&gamma.tensor),
                Some(&beta.tensor),
                Some(&mean),
                Some(&var),
                false,
                0.0,
                mode.epsilon,
            );
            let y = pool_rows(y, mode.pool).0;
            wrap(if mode.relu { y.relu() } else { y })
        }

        fn batch_norm_rows_backward(
            x: FloatTensor<Self>,
            stats: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            mode: NormRows,
        ) -> [FloatTensor<Self>; 3] {
            let x = &x.tensor;
            let p = x.size()[0] as f64;
            let (mean, var) = (stats.tensor.get(0).unsqueeze(0), stats.tensor.get(1).unsqueeze(0));
            let invstd = (var + mode.epsilon).rsqrt();
            let xhat = (x - mean) * &invstd;
            let g = gamma.tensor.unsqueeze(0);
            let z = &xhat * &g + beta.tensor.unsqueeze(0);
            let (zp, at) = pool_rows(z.shallow_clone(), mode.pool);
            let mut dy = grad.tensor;
            if mode.relu {
                dy = dy.where_scalarother(&zp.gt(0.0), 0.0);
            }
            let dz = match at {
                // The pooled gradient back to each group's maximum.
                Some(at) => {
                    let c = x.size()[1];
                    let pool = mode.pool as i64;
                    Tensor::zeros([x.size()[0] / pool, pool, c], (x.kind(), x.device()))
                        .scatter(1, &at.unsqueeze(1), &dy.unsqueeze(1))
                        .reshape([-1, c])
                }
                None => dy,
            };
            let dbeta = dz.sum_dim_intlist(Some([0i64].as_slice()), false, None::<Kind>);
            let dgamma = (&dz * &xhat).sum_dim_intlist(Some([0i64].as_slice()), false, None::<Kind>);
            let dx = (g * invstd) * (dz - dbeta.unsqueeze(0) / p - xhat * dgamma.unsqueeze(0) / p);
            [wrap(dx), wrap(dgamma), wrap(dbeta)]
        }

        fn row_stats(x: FloatTensor<Self>) -> FloatTensor<Self> {
            let (var, mean) = x.tensor.var_mean_correction(Some([0i64].as_slice()), 0i64, false);
            wrap(Tensor::stack(&[mean, var], 0))
        }

        fn group_norm_mish(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            film: Option<[FloatTensor<Self>; 2]>,
            groups: usize,
            epsilon: f64,
        ) -> FloatTensor<Self> {
            let s = x.tensor.size();
            let (y, _, _) = x.tensor.native_group_norm(
                Some(&gamma.tensor),
                Some(&beta.tensor),
                s[0],
                s[1],
                s[2],
                groups as i64,
                epsilon,
            );
            let y = y.mish();
            wrap(match film {
                Some([scale, shift]) => y * scale.tensor.unsqueeze(2) + shift.tensor.unsqueeze(2),
                None => y,
            })
        }

        fn group_norm_mish_backward(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            film: Option<[FloatTensor<Self>; 2]>,
            grad: FloatTensor<Self>,
            groups: usize,
            epsilon: f64,
        ) -> Vec<FloatTensor<Self>> {
            let s = x.tensor.size();
            let (b, c, l) = (s[0], s[1], s[2]);
            let g = groups as i64;
            let grouped = x.tensor.reshape([b, g, (c / g) * l]);
            let (xhat, invstd) = normalised(&grouped, &[2], epsilon);
            let xhat = xhat.reshape([b, c, l]);
            let (gam, bet) = (gamma.tensor.reshape([1, c, 1]), beta.tensor.reshape([1, c, 1]));
            let z = &xhat * &gam + bet;
            let mut extra = Vec::new();
            let dm = match &film {
                Some([scale, _]) => {
                    let last = Some([2i64].as_slice());
                    extra.push(wrap((&grad.tensor * z.mish()).sum_dim_intlist(last, false, None::<Kind>)));
                    extra.push(wrap(grad.tensor.sum_dim_intlist(last, false, None::<Kind>)));
                    &grad.tensor * scale.tensor.unsqueeze(2)
                }
                None => grad.tensor.shallow_clone(),
            };
            let dz = z.mish_backward(&dm);
            let dims = [0i64, 2];
            let dbeta = dz.sum_dim_intlist(Some(dims.as_slice()), false, None::<Kind>);
            let dgamma = (&dz * &xhat).sum_dim_intlist(Some(dims.as_slice()), false, None::<Kind>);
            let dxhat = (dz * gam).reshape([b, g, (c / g) * l]);
            let xg = xhat.reshape([b, g, (c / g) * l]);
            let m1 = dxhat.mean_dim(Some([2i64].as_slice()), true, None::<Kind>);
            let m2 = (&dxhat * &xg).mean_dim(Some([2i64].as_slice()), true, None::<Kind>);
            let dx = (invstd * (dxhat - m1 - xg * m2)).reshape([b, c, l]);
            let mut out = vec![wrap(dx), wrap(dgamma), wrap(dbeta)];
            out.extend(extra);
            out
        }

        fn conv1d(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            padding: usize,
        ) -> FloatTensor<Self> {
            let p = padding as i64;
            wrap(x.tensor.conv1d(&weight.tensor, Some(&bias.tensor), [1], [p], [1], 1))
        }

        fn conv1d_backward(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            padding: usize,
        ) -> [FloatTensor<Self>; 3] {
            let p = padding as i64;
            let (x, w, dy) = (&x.tensor, &weight.tensor, &grad.tensor);
            let dx = dy.conv_transpose1d(w, None::<&Tensor>, [1], [p], [0], 1, [1]);
            // dW[o, i, j] = sum_b,t dy[b, o, t] x[b, i, t + j - p]: a convolution over the batch.
            let dw = x
                .transpose(0, 1)
                .conv1d(&dy.transpose(0, 1), None::<&Tensor>, [1], [p], [1], 1)
                .transpose(0, 1);
            let db = dy.sum_dim_intlist(Some([0i64, 2].as_slice()), false, None::<Kind>);
            [wrap(dx), wrap(dw.contiguous()), wrap(db)]
        }

        fn linear_rows(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
        ) -> FloatTensor<Self> {
            wrap(x.tensor.linear(&weight.tensor, Some(&bias.tensor)))
        }

        fn linear_rows_backward(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            need_x: bool,
        ) -> (Option<FloatTensor<Self>>, FloatTensor<Self>, FloatTensor<Self>) {
            let dy = &grad.tensor;
            let dw = dy.transpose(0, 1).mm(&x.tensor);
            let db = dy.sum_dim_intlist(Some([0i64].as_slice()), false, None::<Kind>);
            (need_x.then(|| wrap(dy.mm(&weight.tensor))), wrap(dw), wrap(db))
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use burn::module::Module;
    use burn::nn::{BatchNormConfig, GroupNormConfig};
    use burn::tensor::activation;
    use burn::tensor::{Device, TensorData};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random<const D: usize>(shape: [usize; D], seed: u64, scale: f32, device: &Device) -> Tensor<D> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0) * scale).collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
    }

    /// Largest difference relative to the reference's largest magnitude.
    fn close(name: &str, got: Vec<f32>, want: Vec<f32>, tol: f32) {
        assert_eq!(got.len(), want.len(), "{name}: lengths");
        let scale = want.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max) / scale;
        assert!(worst <= tol, "{name}: fused and composed differ by {worst:e} (relative to {scale})");
        assert!(got.iter().all(|v| v.is_finite()), "{name}: not finite");
    }

    /// `bn` with these parameters (the tensors whose gradients a test reads).
    fn with_affine(bn: &BatchNorm, g: &Tensor<1>, b: &Tensor<1>) -> BatchNorm {
        BatchNorm {
            gamma: burn::module::Param::from_tensor(g.clone()),
            beta: burn::module::Param::from_tensor(b.clone()),
            ..bn.clone()
        }
    }

    /// `gn` with these parameters.
    fn gn_with(gn: &GroupNorm, g: &Tensor<1>, b: &Tensor<1>) -> GroupNorm {
        GroupNorm {
            gamma: Some(burn::module::Param::from_tensor(g.clone())),
            beta: Some(burn::module::Param::from_tensor(b.clone())),
            ..gn.clone()
        }
    }

    /// BatchNorm in training over the rows of `[P, C]`, in burn's primitive ops.
    fn composed_batch_norm(x: Tensor<2>, g: &Tensor<1>, b: &Tensor<1>) -> Tensor<2> {
        let c = x.dims()[1];
        let mean = x.clone().mean_dim(0);
        let var = (x.clone() - mean.clone()).powi_scalar(2).mean_dim(0);
        (x - mean) / (var + 1e-5).sqrt() * g.clone().reshape([1, c]) + b.clone().reshape([1, c])
    }

    /// Values and gradients (of `sum(f(x) * w)`, for the input and both parameters) of a
    /// fused op against the composed one, on `device` (an autodiff device).
    fn agree<const D: usize>(
        name: &str,
        device: &Device,
        x: Tensor<D>,
        params: [Tensor<1>; 2],
        fused: impl Fn(Tensor<D>, &[Tensor<1>; 2]) -> Tensor<D>,
        composed: impl Fn(Tensor<D>, &[Tensor<1>; 2]) -> Tensor<D>,
        tol: f32,
    ) {
        let w = random(fused(x.clone(), &params).dims(), 99, 1.0, device);
        let run = |f: &dyn Fn(Tensor<D>, &[Tensor<1>; 2]) -> Tensor<D>| {
            let x = x.clone().detach().require_grad();
            let p = params.clone().map(|p| p.detach().require_grad());
            let y = f(x.clone(), &p);
            let grads = (y.clone() * w.clone()).sum().backward();
            let gx = values(x.grad(&grads).expect("x's gradient"));
            let gp = p.map(|p| p.grad(&grads).map(values));
            (values(y), gx, gp)
        };
        let (y1, gx1, [g1, b1]) = run(&fused);
        let (y2, gx2, [g2, b2]) = run(&composed);
        close(&format!("{name}: value"), y1, y2, tol);
        close(&format!("{name}: d x"), gx1, gx2, tol);
        if let (Some(a), Some(b)) = (g1, g2) {
            close(&format!("{name}: d gamma"), a, b, tol);
        }
        if let (Some(a), Some(b)) = (b1, b2) {
            close(&format!("{name}: d beta"), a, b, tol);
        }
    }

    /// The fused ops against the composed burn ops they replace, values and gradients, on
    /// `device` (plain; its autodiff twin is used for the gradients). Inputs span the ranges
    /// the net sees: Mish beyond 20 and below -20, BatchNorm rows with a non-zero mean, a
    /// GroupNorm of odd sizes.
    pub fn fused_ops_match_composed(device: &Device) {
        let ad = device.clone().autodiff();
        let ones = |n, s| random([n], s, 0.5, &ad).add_scalar(1.0);
        agree(
            "mish",
            &ad,
            random([7, 300], 1, 25.0, &ad),
            [ones(1, 2), ones(1, 3)],
            |x, _| mish(x),
            |x, _| activation::mish(x),
            2e-6,
        );
        for relu in [false, true] {
            let (p, c) = (3000, 24);
            let bn = BatchNormConfig::new(c).init(&ad);
            agree(
                &format!("batch_norm_rows relu {relu}"),
                &ad,
                random([p, c], 4, 3.0, &ad).add_scalar(0.7),
                [ones(c, 5), random([c], 6, 0.5, &ad)],
                |x, [g, b]| {
                    let bn = with_affine(&bn, g, b);
                    batch_norm_rows(x, &bn, relu)
                },
                |x, [g, b]| {
                    let y = composed_batch_norm(x, g, b);
                    if relu { activation::relu(y) } else { y }
                },
                2e-5,
            );
        }
        {
            let (m, n, c) = (6, 50, 12);
            let bn = BatchNormConfig::new(c).init(&ad);
            agree(
                "batch_norm_rows_max",
                &ad,
                random([m * n, c], 15, 3.0, &ad).add_scalar(-0.4),
                // Some negative gammas: the maximum of the output is then at the input's minimum.
                [random([c], 16, 1.5, &ad), random([c], 17, 0.5, &ad)],
                |x, [g, b]| {
                    let bn = with_affine(&bn, g, b);
                    batch_norm_rows_max(x, &bn, n)
                },
                |x, [g, b]| {
                    let y = composed_batch_norm(x, g, b);
                    y.reshape([m, n, c]).max_dim(1).reshape([m, c])
                },
                2e-5,
            );
        }
        let (groups, c) = (5, 20);
        let gn = GroupNormConfig::new(groups, c).init(&ad);
        {
            let (groups, c, b) = (4, 8, 3);
            let gn = GroupNormConfig::new(groups, c).init(&ad);
            let (scale, shift) = (random([b, c], 20, 1.0, &ad), random([b, c], 21, 1.0, &ad));
            let with = |g: &Tensor<1>, bt: &Tensor<1>| gn_with(&gn, g, bt);
            // The FiLM inputs' gradients too: differentiate through them in a second pass.
            for film_grads in [false, true] {
                let (s0, t0) = (scale.clone().detach(), shift.clone().detach());
                let (s0, t0) = if film_grads { (s0.require_grad(), t0.require_grad()) } else { (s0, t0) };
                let x = random([b, c, 7], 22, 2.0, &ad);
                let w = random([b, c, 7], 23, 1.0, &ad);
                let (g, bt) = (ones(c, 24).require_grad(), random([c], 25, 0.5, &ad).require_grad());
                let xs = [x.clone().require_grad(), x.clone().require_grad()];
                let y1 = group_norm_mish_film(xs[0].clone(), &with(&g, &bt), s0.clone(), t0.clone());
                let y2 = activation::mish(with(&g, &bt).forward(xs[1].clone()))
                    * s0.clone().reshape([b, c, 1])
                    + t0.clone().reshape([b, c, 1]);
                close("group_norm_mish_film: value", values(y1.clone()), values(y2.clone()), 2e-5);
                let g1 = (y1 * w.clone()).sum().backward();
                let g2 = (y2 * w).sum().backward();
                close(
                    "group_norm_mish_film: d x",
                    values(xs[0].grad(&g1).unwrap()),
                    values(xs[1].grad(&g2).unwrap()),
                    2e-5,
                );
                if film_grads {
                    // Both graphs reach s0 and t0: the first backward's gradients, then the second's.
                    close(
                        "group_norm_mish_film: d scale",
                        values(s0.grad(&g1).unwrap()),
                        values(s0.grad(&g2).unwrap()),
                        2e-5,
                    );
                    close(
                        "group_norm_mish_film: d shift",
                        values(t0.grad(&g1).unwrap()),
                        values(t0.grad(&g2).unwrap()),
                        2e-5,
                    );
                }
                close(
                    "group_norm_mish_film: d gamma",
                    values(g.grad(&g1).unwrap()),
                    values(g.grad(&g2).unwrap()),
                    2e-5,
                );
            }
        }
        agree(
            "group_norm_mish",
            &ad,
            random([3, c, 9], 7, 2.0, &ad).add_scalar(0.3),
            [ones(c, 8), random([c], 9, 0.5, &ad)],
            |x, [g, b]| {
                let gn = gn_with(&gn, g, b);
                group_norm_mish(x, &gn)
            },
            |x, [g, b]| {
                let gn = gn_with(&gn, g, b);
                activation::mish(gn.forward(x))
            },
            2e-5,
        );
    }

    /// The fused convolution against burn's, for the U-Net's kernels (5 with padding 2, 1
    /// with none, and one of 3 with padding 1 over an odd length).
    pub fn conv1d_matches_burn(device: &Device) {
        use burn::nn::conv::Conv1dConfig;
        let ad = device.clone().autodiff();
        for (ci, co, k, p, l) in [(10, 16, 5, 2, 32), (12, 8, 1, 0, 8), (7, 9, 3, 1, 5)] {
            let conv = Conv1dConfig::new(ci, co, k).with_padding(PaddingConfig1d::Explicit(p, p)).init(&ad);
            let w = random([co, ci, k], 11, 0.5, &ad);
            let b = random([co], 12, 0.5, &ad);
            let make = |w: Tensor<3>, b: Tensor<1>| Conv1d {
                weight: burn::module::Param::from_tensor(w),
                bias: Some(burn::module::Param::from_tensor(b)),
                ..conv.clone()
            };
            let x = random([3, ci, l], 13, 1.0, &ad);
            let gy = random([3, co, l + 2 * p - k + 1], 14, 1.0, &ad);
            let run = |fused: bool| {
                let x = x.clone().detach().require_grad();
                let (w, b) = (w.clone().detach().require_grad(), b.clone().detach().require_grad());
                let c = make(w.clone(), b.clone());
                let y = if fused { conv1d(&c, x.clone()) } else { c.forward(x.clone()) };
                let grads = (y.clone() * gy.clone()).sum().backward();
                [
                    values(y.reshape([-1])),
                    values(x.grad(&grads).unwrap().reshape([-1])),
                    values(w.grad(&grads).unwrap().reshape([-1])),
                    values(b.grad(&grads).unwrap()),
                ]
            };
            let (a, z) = (run(true), run(false));
            for (name, (u, v)) in ["value", "d x", "d weight", "d bias"].iter().zip(a.into_iter().zip(z)) {
                close(&format!("conv1d {ci}->{co} k{k} p{p} L{l}: {name}"), u, v, 2e-5);
            }
        }
    }

    /// The fused kernel-1 convolution over rows against burn's matmul and bias, values and
    /// gradients; with the input untracked (PointNet's first layer), the parameters' gradients
    /// alone.
    pub fn linear_rows_matches_burn(device: &Device) {
        use burn::nn::conv::Conv1dConfig;
        let ad = device.clone().autodiff();
        for (p, ci, co) in [(700, 3, 16), (1030, 24, 40)] {
            let conv = Conv1dConfig::new(ci, co, 1).init(&ad);
            let w = random([co, ci, 1], 21, 0.5, &ad);
            let b = random([co], 22, 0.5, &ad);
            let x = random([p, ci], 23, 2.0, &ad).add_scalar(0.3);
            let gy = random([p, co], 24, 1.0, &ad);
            for track_x in [true, false] {
                let run = |fused: bool| {
                    let x = if track_x { x.clone().detach().require_grad() } else { x.clone().detach() };
                    let (w, b) = (w.clone().detach().require_grad(), b.clone().detach().require_grad());
                    let c = Conv1d {
                        weight: burn::module::Param::from_tensor(w.clone()),
                        bias: Some(burn::module::Param::from_tensor(b.clone())),
                        ..conv.clone()
                    };
                    let y = if fused {
                        linear_rows(&c, x.clone())
                    } else {
                        x.clone().matmul(w.clone().reshape([co, ci]).transpose()) + b.clone().reshape([1, co])
                    };
                    let grads = (y.clone() * gy.clone()).sum().backward();
                    assert_eq!(x.grad(&grads).is_some(), track_x, "linear_rows: d x only when x is tracked");
                    let mut out = vec![
                        values(y.reshape([-1])),
                        values(w.grad(&grads).unwrap().reshape([-1])),
                        values(b.grad(&grads).unwrap()),
                    ];
                    out.extend(x.grad(&grads).map(|g| values(g.reshape([-1]))));
                    out
                };
                let (a, z) = (run(true), run(false));
                for (name, (u, v)) in ["value", "d weight", "d bias", "d x"].iter().zip(a.into_iter().zip(z))
                {
                    close(&format!("linear_rows {p}x{ci}->{co} (x tracked {track_x}): {name}"), u, v, 2e-5);
                }
            }
        }
    }

    #[test]
    fn fused_linear_rows_matches_burn_on_flex() {
        linear_rows_matches_burn(&Device::flex());
    }

    /// The fused AdamW (`train::FusedAdamW`) against burn's `AdamW` over a few steps of a
    /// small net, with and without weight decay, and the fused EMA against burn's two
    /// `mul_scalar`s and an add: on flex the same bits, weights and optimiser records alike
    /// (a checkpoint's record stays burn's); on libtorch within 1e-6.
    pub fn adamw_and_ema_match_burn(device: &Device, exact: bool) {
        use crate::learn::train::FusedAdamW;
        use burn::nn::{Linear, LinearConfig};
        use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer, OptimizerRecord};
        let ad = device.clone().autodiff();
        let weights = |m: &Linear| {
            let mut v = values(m.weight.val().reshape([-1]));
            v.extend(values(m.bias.as_ref().unwrap().val()));
            v
        };
        let same = |what: &str, a: Vec<f32>, b: Vec<f32>| {
            if exact {
                let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
                assert_eq!(bits(a), bits(b), "{what}: fused and burn's differ in their bits");
            } else {
                close(what, a, b, 1e-6);
            }
        };
        for weight_decay in [1e-2f32, 0.0] {
            let (b1, b2, eps) = (0.95f32, 0.999f32, 1e-8f32);
            let mut theirs = AdamWConfig::new()
                .with_beta_1(b1)
                .with_beta_2(b2)
                .with_epsilon(eps)
                .with_weight_decay(weight_decay)
                .init();
            let mut ours =
                ModuleOptimizer::from(FusedAdamW { beta_1: b1, beta_2: b2, epsilon: eps, weight_decay });
            let start = LinearConfig::new(9, 5).init(&ad);
            let (mut a, mut b) = (start.clone(), start);
            for step in 0..6u64 {
                let x = random([4, 9], 40 + step, 1.5, &ad);
                let lr = 1e-2 * (1.0 + step as f64) / 3.0;
                let grads = |m: &Linear| {
                    GradientsParams::from_grads(m.forward(x.clone()).powi_scalar(2).sum().backward(), m)
                };
                let (ga, gb) = (grads(&a), grads(&b));
                a = theirs.step(lr, a, ga);
                b = ours.step(lr, b, gb);
                same(&format!("weights after step {step}, decay {weight_decay}"), weights(&b), weights(&a));
            }
            // Our optimiser's record, through its bytes, is a state burn's AdamW resumes from
            // (a checkpoint's record is read back so): one more step each, the same weights.
            let bytes = ours.to_record().into_bytes().unwrap();
            let record = OptimizerRecord::from_bytes(bytes).unwrap();
            let mut resumed = AdamWConfig::new()
                .with_beta_1(b1)
                .with_beta_2(b2)
                .with_epsilon(eps)
                .with_weight_decay(weight_decay)
                .init()
                .load_record(record);
            let x = random([4, 9], 60, 1.5, &ad);
            let grads = |m: &Linear| {
                GradientsParams::from_grads(m.forward(x.clone()).powi_scalar(2).sum().backward(), m)
            };
            let (ga, gb) = (grads(&b), grads(&b));
            let next_theirs = resumed.step(1e-2, b.clone(), ga);
            let next_ours = ours.step(1e-2, b, gb);
            same(
                &format!("a step after a record round trip, decay {weight_decay}"),
                weights(&next_ours),
                weights(&next_theirs),
            );
            drop((a, theirs));
        }
        let (e, m) = (random([3, 70], 50, 1.0, device), random([3, 70], 51, 1.0, device));
        for decay in [0.999, 0.9, 0.0] {
            let want = e.clone().mul_scalar(decay) + m.clone().mul_scalar(1.0 - decay);
            same(
                &format!("EMA at decay {decay}"),
                values(ema_mix(e.clone(), m.clone(), decay)),
                values(want),
            );
        }
    }

    #[test]
    fn fused_adamw_and_ema_give_burns_bits_on_flex() {
        adamw_and_ema_match_burn(&Device::flex(), true);
    }

    #[test]
    fn fused_conv1d_matches_burn_on_flex() {
        conv1d_matches_burn(&Device::flex());
    }

    #[test]
    fn fused_ops_match_composed_on_flex() {
        fused_ops_match_composed(&Device::flex());
    }

    /// The same on libtorch's CPU and, where libtorch finds one, CUDA (named `backend_` so
    /// that `FLOWDISTILL_BACKEND=libtorch ./flowdistill test backend` runs them in CI).
    #[test]
    fn backend_fused_ops_match_composed_libtorch() {
        use crate::learn::{Backend, Compute, cuda_available};
        if !Backend::Libtorch.built() {
            eprintln!(
                "skipped: this build has no libtorch backend (FLOWDISTILL_BACKEND=libtorch ./flowdistill test backend runs it)"
            );
            return;
        }
        fused_ops_match_composed(Compute::new(Backend::Libtorch, 1).unwrap().plain());
        conv1d_matches_burn(Compute::new(Backend::Libtorch, 1).unwrap().plain());
        linear_rows_matches_burn(Compute::new(Backend::Libtorch, 1).unwrap().plain());
        adamw_and_ema_match_burn(Compute::new(Backend::Libtorch, 1).unwrap().plain(), false);
        if cuda_available() {
            fused_ops_match_composed(Compute::new(Backend::LibtorchCuda, 1).unwrap().plain());
            conv1d_matches_burn(Compute::new(Backend::LibtorchCuda, 1).unwrap().plain());
            linear_rows_matches_burn(Compute::new(Backend::LibtorchCuda, 1).unwrap().plain());
            adamw_and_ema_match_burn(Compute::new(Backend::LibtorchCuda, 1).unwrap().plain(), false);
        } else {
            eprintln!("libtorch-cuda: skipped: libtorch finds no CUDA device on this machine");
        }
    }

    /// BatchNorm in training moves the running statistics as burn's `BatchNorm` does, and
    /// normalises by them outside training.
    #[test]
    fn batch_norm_rows_keeps_running_statistics_like_burn() {
        let ad = Device::flex().autodiff();
        let c = 6;
        let ours = BatchNormConfig::new(c).init(&ad);
        let theirs = ours.clone();
        for seed in 0..3 {
            let x = random([200, c], seed, 2.0, &ad).add_scalar(seed as f32);
            let _ = batch_norm_rows(x.clone(), &ours, false);
            let _ = theirs.forward(x);
        }
        let rm = |b: &BatchNorm| values(b.running_mean.value());
        let rv = |b: &BatchNorm| values(b.running_var.value());
        close("running mean", rm(&ours), rm(&theirs), 1e-5);
        close("running var", rv(&ours), rv(&theirs), 1e-5);
        let plain = Device::flex();
        let (a, b) = (ours.valid(), theirs.valid());
        let x = random([50, c], 9, 2.0, &plain);
        close(
            "inference",
            values(batch_norm_rows(x.clone(), &a, true)),
            values(activation::relu(b.forward(x))),
            1e-5,
        );
    }
}
