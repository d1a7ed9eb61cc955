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

use burn::backend::autodiff::{
    Autodiff,
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Dispatch, backend_extension};
use burn::nn::{BatchNorm, GroupNorm};
use burn::tensor::Tensor;

/// The kernels each execution backend provides: forward and backward of every fused op on
/// that backend's primitives. [`FusedOps`] routes to them, through autodiff when training.
pub trait Kernels: burn::backend::Backend {
    fn mish(x: FloatTensor<Self>) -> FloatTensor<Self>;
    fn mish_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `x` `[P, C]`: each channel normalised by its mean and biased variance over the `P`
    /// rows, then `* gamma + beta`, then ReLU when `relu`.
    fn batch_norm_rows(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu: bool,
    ) -> FloatTensor<Self>;
    /// Gradients of [`Kernels::batch_norm_rows`] for `x`, `gamma` and `beta`.
    fn batch_norm_rows_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
        relu: bool,
    ) -> [FloatTensor<Self>; 3];
    /// `x` `[P, C]` -> `[2, C]`: each channel's mean and biased variance over the rows.
    fn row_stats(x: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `x` `[B, C, L]`: GroupNorm over `groups` groups of channels (per sample), the
    /// per-channel affine, then Mish.
    fn group_norm_mish(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        groups: usize,
        epsilon: f64,
    ) -> FloatTensor<Self>;
    /// Gradients of [`Kernels::group_norm_mish`] for `x`, `gamma` and `beta`.
    fn group_norm_mish_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        groups: usize,
        epsilon: f64,
    ) -> [FloatTensor<Self>; 3];
}

/// The fused ops as burn sees them: routed by the tensors' backend (flex, libtorch, and
/// autodiff over either).
#[allow(deprecated)] // the LibTorch selector names burn-tch, deprecated in 0.22
#[backend_extension(Flex, LibTorch: cfg(feature = "libtorch"), Autodiff)]
pub trait FusedOps: burn::backend::Backend {
    fn fused_mish(x: FloatTensor<Self>) -> FloatTensor<Self>;
    fn fused_batch_norm_rows(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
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
                gamma: FloatTensor<Self>,
                beta: FloatTensor<Self>,
                epsilon: f64,
                relu: bool,
            ) -> FloatTensor<Self> {
                <$b as Kernels>::batch_norm_rows(x, gamma, beta, epsilon, relu)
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
                <$b as Kernels>::group_norm_mish(x, gamma, beta, groups, epsilon)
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

/// Registers the gradients of a three-input op (`x`, `gamma`, `beta`) for the inputs that
/// are tracked (autodiff's node type has no public name, so a macro).
macro_rules! register3 {
    ($b:ty, $parents:expr, $grads:expr, $values:expr) => {
        for (parent, value) in $parents.into_iter().zip($values) {
            if let Some(node) = parent {
                $grads.register::<$b>(node.id, value);
            }
        }
    };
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
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu: bool,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct BatchNormRowsBackward;
        impl<B: Kernels> Backward<B, 3> for BatchNormRowsBackward {
            type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, f64, bool);
            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
                let grad = grads.consume::<B>(&ops.node);
                let (x, gamma, beta, epsilon, relu) = ops.state;
                let values = B::batch_norm_rows_backward(x, gamma, beta, grad, epsilon, relu);
                register3!(B, ops.parents, grads, values);
            }
        }
        let nodes = [x.node(), gamma.node(), beta.node()];
        let (x, gamma, beta) = (x.into_primitive(), gamma.into_primitive(), beta.into_primitive());
        match BatchNormRowsBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = B::batch_norm_rows(x.clone(), gamma.clone(), beta.clone(), epsilon, relu);
                prep.finish((x, gamma, beta, epsilon, relu), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::batch_norm_rows(x, gamma, beta, epsilon, relu)),
        }
    }

    fn fused_row_stats(x: FloatTensor<Self>) -> FloatTensor<Self> {
        // Statistics for the running averages: not differentiated.
        #[derive(Debug)]
        struct NoBackward;
        impl<B: Kernels> Backward<B, 0> for NoBackward {
            type State = ();
            fn backward(self, _: Ops<(), 0>, _: &mut Gradients, _: &mut Checkpointer) {}
        }
        match NoBackward.prepare::<C>([]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish((), B::row_stats(x.into_primitive())),
            OpsKind::UnTracked(prep) => prep.finish(B::row_stats(x.into_primitive())),
        }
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
                let values = B::group_norm_mish_backward(x, gamma, beta, grad, groups, epsilon);
                register3!(B, ops.parents, grads, values);
            }
        }
        let nodes = [x.node(), gamma.node(), beta.node()];
        let (x, gamma, beta) = (x.into_primitive(), gamma.into_primitive(), beta.into_primitive());
        match GroupNormMishBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let out = B::group_norm_mish(x.clone(), gamma.clone(), beta.clone(), groups, epsilon);
                prep.finish((x, gamma, beta, groups, epsilon), out)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::group_norm_mish(x, gamma, beta, groups, epsilon))
            }
        }
    }
}

/// Mish, `x tanh(softplus(x))`, as one op.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(Dispatch::fused_mish(x.into_dispatch()))
}

/// `bn` applied to rows `[P, C]` (channels last: the P rows are its batch), then ReLU when
/// `relu`. In training (an autodiff device and the layer's training flag) the batch's
/// statistics normalise and the running ones move by `bn.momentum`, as
/// `BatchNorm::forward`; otherwise the running statistics normalise.
pub fn batch_norm_rows(x: Tensor<2>, bn: &BatchNorm, relu: bool) -> Tensor<2> {
    if !(x.device().is_autodiff() && bn.training.is_enabled()) {
        let [c] = bn.gamma.dims();
        let mean = bn.running_mean.value().reshape([1, c]);
        let var = bn.running_var.value().reshape([1, c]);
        let scale = bn.gamma.val().reshape([1, c]) / (var + bn.epsilon).sqrt();
        let y = (x - mean) * scale + bn.beta.val().reshape([1, c]);
        return if relu { burn::tensor::activation::relu(y) } else { y };
    }
    let stats: Tensor<2> =
        Tensor::from_dispatch(Dispatch::fused_row_stats(x.clone().detach().into_dispatch())).detach();
    let c = stats.dims()[1];
    let m = bn.momentum;
    let mean: Tensor<1> = stats.clone().narrow(0, 0, 1).reshape([c]);
    let var: Tensor<1> = stats.narrow(0, 1, 1).reshape([c]);
    let running_mean = bn.running_mean.value_sync().mul_scalar(1.0 - m).add(mean.mul_scalar(m));
    let running_var = bn.running_var.value_sync().mul_scalar(1.0 - m).add(var.mul_scalar(m));
    bn.running_mean.update(running_mean.detach());
    bn.running_var.update(running_var.detach());
    Tensor::from_dispatch(Dispatch::fused_batch_norm_rows(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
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

/// Mish and its derivative at `x`, from one exponential: with `e = exp x` and
/// `n = e (e + 2)`, `tanh(softplus x) = n / (n + 2)`, and its derivative is
/// `(1 - tanh^2) sigmoid(x)`. Above 20, `tanh(softplus x)` is 1 in f32.
#[inline]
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

/// The flex kernels: loops over contiguous `f32` buffers.
pub mod flex_kernels {
    use super::{Kernels, mish_and_grad};
    use burn::backend::flex::{Flex, FlexTensor};
    use burn::backend::tensor::FloatTensor;
    use burn::tensor::{DType, Shape, TensorData};
    use rayon::prelude::*;
    use std::borrow::Cow;

    /// Rows per parallel chunk of a `[P, C]` pass.
    const ROWS: usize = 512;

    fn values(t: &FlexTensor) -> Cow<'_, [f32]> {
        assert_eq!(t.dtype(), DType::F32, "fused ops run on f32 tensors");
        match t.as_slice::<f32>() {
            Some(s) if s.len() == t.layout().num_elements() => Cow::Borrowed(s),
            _ => Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("contiguous").to_vec()),
        }
    }

    fn tensor(v: Vec<f32>, shape: Shape) -> FlexTensor {
        FlexTensor::from_data(TensorData::new(v, shape))
    }

    fn dims2(t: &FlexTensor) -> (usize, usize) {
        let s = t.layout().shape();
        assert_eq!(s.num_dims(), 2, "batch_norm_rows takes [P, C]");
        (s[0], s[1])
    }

    /// Per-channel sums of `x` and `x^2` over the rows, in f64.
    fn row_sums(x: &[f32], c: usize) -> (Vec<f64>, Vec<f64>) {
        x.par_chunks(ROWS * c)
            .map(|chunk| {
                let (mut s1, mut s2) = (vec![0f64; c], vec![0f64; c]);
                for row in chunk.chunks_exact(c) {
                    for ((a, b), &v) in s1.iter_mut().zip(s2.iter_mut()).zip(row) {
                        let v = v as f64;
                        *a += v;
                        *b += v * v;
                    }
                }
                (s1, s2)
            })
            .reduce(|| (vec![0f64; c], vec![0f64; c]), add_pair)
    }

    fn add_pair(mut a: (Vec<f64>, Vec<f64>), b: (Vec<f64>, Vec<f64>)) -> (Vec<f64>, Vec<f64>) {
        a.0.iter_mut().zip(&b.0).for_each(|(x, y)| *x += y);
        a.1.iter_mut().zip(&b.1).for_each(|(x, y)| *x += y);
        a
    }

    /// Means and biased variances per channel.
    fn row_moments(x: &[f32], p: usize, c: usize) -> (Vec<f64>, Vec<f64>) {
        let (s1, s2) = row_sums(x, c);
        let n = p.max(1) as f64;
        let mean: Vec<f64> = s1.iter().map(|s| s / n).collect();
        let var = s2.iter().zip(&mean).map(|(s, m)| (s / n - m * m).max(0.0)).collect();
        (mean, var)
    }

    impl Kernels for Flex {
        fn mish(x: FloatTensor<Self>) -> FloatTensor<Self> {
            let shape = x.layout().shape().clone();
            let v = values(&x);
            let mut out = vec![0f32; v.len()];
            out.par_chunks_mut(1 << 14)
                .zip(v.par_chunks(1 << 14))
                .for_each(|(o, i)| o.iter_mut().zip(i).for_each(|(o, &x)| *o = mish_and_grad(x).0));
            tensor(out, shape)
        }

        fn mish_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
            let shape = x.layout().shape().clone();
            let (v, g) = (values(&x), values(&grad));
            let mut out = vec![0f32; v.len()];
            out.par_chunks_mut(1 << 14).zip(v.par_chunks(1 << 14).zip(g.par_chunks(1 << 14))).for_each(
                |(o, (i, g))| {
                    for ((o, &x), &g) in o.iter_mut().zip(i).zip(g) {
                        *o = g * mish_and_grad(x).1;
                    }
                },
            );
            tensor(out, shape)
        }

        fn batch_norm_rows(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            epsilon: f64,
            relu: bool,
        ) -> FloatTensor<Self> {
            let (p, c) = dims2(&x);
            let (v, g, b) = (values(&x), values(&gamma), values(&beta));
            let (mean, var) = row_moments(&v, p, c);
            let scale: Vec<f32> =
                (0..c).map(|j| (g[j] as f64 / (var[j] + epsilon).sqrt()) as f32).collect();
            let shift: Vec<f32> = (0..c).map(|j| b[j] - (mean[j] as f32) * scale[j]).collect();
            let mut out = vec![0f32; v.len()];
            out.par_chunks_mut(ROWS * c).zip(v.par_chunks(ROWS * c)).for_each(|(o, i)| {
                for (orow, irow) in o.chunks_exact_mut(c).zip(i.chunks_exact(c)) {
                    for (((o, &x), &s), &t) in orow.iter_mut().zip(irow).zip(&scale).zip(&shift) {
                        let y = x * s + t;
                        *o = if relu && y < 0.0 { 0.0 } else { y };
                    }
                }
            });
            tensor(out, Shape::new([p, c]))
        }

        fn batch_norm_rows_backward(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            epsilon: f64,
            relu: bool,
        ) -> [FloatTensor<Self>; 3] {
            let (p, c) = dims2(&x);
            let (v, g, b, dy) = (values(&x), values(&gamma), values(&beta), values(&grad));
            let (mean, var) = row_moments(&v, p, c);
            // Per channel: xhat = x is + k0 and the pre-ReLU output z = x scale + shift.
            let is: Vec<f32> = var.iter().map(|v| (1.0 / (v + epsilon).sqrt()) as f32).collect();
            let k0: Vec<f32> = (0..c).map(|j| -(mean[j] as f32) * is[j]).collect();
            let scale: Vec<f32> = (0..c).map(|j| g[j] * is[j]).collect();
            let shift: Vec<f32> = (0..c).map(|j| b[j] + g[j] * k0[j]).collect();
            // The gradient through the ReLU (where the output was positive) and xhat, per row;
            // written as selects over whole rows so that the loops vectorise.
            let row = |irow: &[f32], drow: &[f32], dz: &mut [f32], xh: &mut [f32]| {
                for (((((dz, xh), &x), &d), (&s, &t)), (&i, &k)) in dz
                    .iter_mut()
                    .zip(xh.iter_mut())
                    .zip(irow)
                    .zip(drow)
                    .zip(scale.iter().zip(&shift))
                    .zip(is.iter().zip(&k0))
                {
                    let z = x * s + t;
                    *dz = if !relu || z > 0.0 { d } else { 0.0 };
                    *xh = x * i + k;
                }
            };
            let (sdz, sdzx) = v
                .par_chunks(ROWS * c)
                .zip(dy.par_chunks(ROWS * c))
                .map(|(i, d)| {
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
                .reduce(|| (vec![0f64; c], vec![0f64; c]), add_pair);
            let n = p.max(1) as f64;
            let mdz: Vec<f32> = sdz.iter().map(|s| (s / n) as f32).collect();
            let mdzx: Vec<f32> = sdzx.iter().map(|s| (s / n) as f32).collect();
            let mut dx = vec![0f32; v.len()];
            dx.par_chunks_mut(ROWS * c).zip(v.par_chunks(ROWS * c).zip(dy.par_chunks(ROWS * c))).for_each(
                |(o, (i, d))| {
                    let mut xh = vec![0f32; c];
                    for ((orow, irow), drow) in o.chunks_exact_mut(c).zip(i.chunks_exact(c)).zip(d.chunks_exact(c))
                    {
                        row(irow, drow, orow, &mut xh);
                        for ((((o, &xh), &k), &m1), &m2) in
                            orow.iter_mut().zip(&xh).zip(&scale).zip(&mdz).zip(&mdzx)
                        {
                            *o = k * (*o - m1 - xh * m2);
                        }
                    }
                },
            );
            let to32 = |s: Vec<f64>| s.into_iter().map(|v| v as f32).collect::<Vec<f32>>();
            [tensor(dx, Shape::new([p, c])), tensor(to32(sdzx), Shape::new([c])), tensor(to32(sdz), Shape::new([c]))]
        }

        fn row_stats(x: FloatTensor<Self>) -> FloatTensor<Self> {
            let (p, c) = dims2(&x);
            let (mean, var) = row_moments(&values(&x), p, c);
            let out: Vec<f32> = mean.iter().chain(&var).map(|&v| v as f32).collect();
            tensor(out, Shape::new([2, c]))
        }

        fn group_norm_mish(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            groups: usize,
            epsilon: f64,
        ) -> FloatTensor<Self> {
            let shape = x.layout().shape().clone();
            let (bsz, c, l) = dims3(&shape, groups);
            let (v, g, b) = (values(&x), values(&gamma), values(&beta));
            let cg = c / groups;
            let span = cg * l;
            let mut out = vec![0f32; v.len()];
            out.par_chunks_mut(span).zip(v.par_chunks(span)).enumerate().for_each(|(k, (o, i))| {
                let c0 = (k % groups) * cg;
                let (mean, invstd) = moments(i, epsilon);
                for (ch, (orow, irow)) in o.chunks_exact_mut(l).zip(i.chunks_exact(l)).enumerate() {
                    let s = g[c0 + ch] * invstd;
                    let t = b[c0 + ch] - mean * s;
                    for (o, &x) in orow.iter_mut().zip(irow) {
                        *o = mish_and_grad(x * s + t).0;
                    }
                }
            });
            debug_assert_eq!(out.len(), bsz * c * l);
            tensor(out, shape)
        }

        fn group_norm_mish_backward(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            groups: usize,
            epsilon: f64,
        ) -> [FloatTensor<Self>; 3] {
            let shape = x.layout().shape().clone();
            let (_, c, l) = dims3(&shape, groups);
            let (v, g, b, dy) = (values(&x), values(&gamma), values(&beta), values(&grad));
            let cg = c / groups;
            let span = cg * l;
            let n = span as f32;
            let mut dx = vec![0f32; v.len()];
            // Per group: its channels' (d gamma, d beta), summed over the batch afterwards.
            let partial: Vec<(usize, Vec<f32>, Vec<f32>)> = dx
                .par_chunks_mut(span)
                .zip(v.par_chunks(span).zip(dy.par_chunks(span)))
                .enumerate()
                .map(|(k, (o, (i, d)))| {
                    let c0 = (k % groups) * cg;
                    let (mean, invstd) = moments(i, epsilon);
                    let (mut dg, mut db) = (vec![0f32; cg], vec![0f32; cg]);
                    let (mut s1, mut s2) = (0f64, 0f64);
                    // First pass: dz = dy * mish'(z) kept in `o`; the sums.
                    for ch in 0..cg {
                        let (gam, bet) = (g[c0 + ch], b[c0 + ch]);
                        let (mut a, mut bb) = (0f64, 0f64);
                        for t in ch * l..(ch + 1) * l {
                            let xhat = (i[t] - mean) * invstd;
                            let dz = d[t] * mish_and_grad(xhat * gam + bet).1;
                            o[t] = dz;
                            a += (dz * xhat) as f64;
                            bb += dz as f64;
                            let dxhat = dz * gam;
                            s1 += dxhat as f64;
                            s2 += (dxhat * xhat) as f64;
                        }
                        dg[ch] = a as f32;
                        db[ch] = bb as f32;
                    }
                    let (m1, m2) = ((s1 / n as f64) as f32, (s2 / n as f64) as f32);
                    for ch in 0..cg {
                        let gam = g[c0 + ch];
                        for t in ch * l..(ch + 1) * l {
                            let xhat = (i[t] - mean) * invstd;
                            o[t] = invstd * (o[t] * gam - m1 - xhat * m2);
                        }
                    }
                    (c0, dg, db)
                })
                .collect();
            let (mut dgamma, mut dbeta) = (vec![0f32; c], vec![0f32; c]);
            for (c0, dg, db) in partial {
                for ch in 0..cg {
                    dgamma[c0 + ch] += dg[ch];
                    dbeta[c0 + ch] += db[ch];
                }
            }
            [tensor(dx, shape), tensor(dgamma, Shape::new([c])), tensor(dbeta, Shape::new([c]))]
        }
    }

    fn dims3(shape: &Shape, groups: usize) -> (usize, usize, usize) {
        assert_eq!(shape.num_dims(), 3, "group_norm_mish takes [B, C, L]");
        let (b, c, l) = (shape[0], shape[1], shape[2]);
        assert!(groups > 0 && c % groups == 0, "{c} channels in {groups} groups");
        (b, c, l)
    }

    /// Mean and `1 / sqrt(var + eps)` of a slice (biased variance, f64 sums).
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
}

/// The libtorch kernels: libtorch's own where it has them, the backward passes in a few
/// libtorch ops (CPU and CUDA alike).
#[cfg(feature = "libtorch")]
#[allow(deprecated)] // burn-tch is deprecated in 0.22; chosen by measurement (ARCHITECTURE.md)
mod libtorch_kernels {
    use super::Kernels;
    use burn::backend::libtorch::{LibTorch, TchTensor};
    use burn::backend::tensor::FloatTensor;
    use tch::{Kind, Tensor};

    fn wrap(t: Tensor) -> TchTensor {
        TchTensor::new(t)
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

        fn mish_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
            wrap(x.tensor.mish_backward(&grad.tensor))
        }

        fn batch_norm_rows(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            epsilon: f64,
            relu: bool,
        ) -> FloatTensor<Self> {
            let (y, _, _) = x.tensor.native_batch_norm(
                Some(&gamma.tensor),
                Some(&beta.tensor),
                None::<&Tensor>,
                None::<&Tensor>,
                true,
                0.0,
                epsilon,
            );
            wrap(if relu { y.relu() } else { y })
        }

        fn batch_norm_rows_backward(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            epsilon: f64,
            relu: bool,
        ) -> [FloatTensor<Self>; 3] {
            let p = x.tensor.size()[0] as f64;
            let (xhat, invstd) = normalised(&x.tensor, &[0], epsilon);
            let g = gamma.tensor.unsqueeze(0);
            let dz = if relu {
                let open = (&xhat * &g + beta.tensor.unsqueeze(0)).gt(0.0);
                grad.tensor.where_scalarother(&open, 0.0)
            } else {
                grad.tensor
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
            wrap(y.mish())
        }

        fn group_norm_mish_backward(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            groups: usize,
            epsilon: f64,
        ) -> [FloatTensor<Self>; 3] {
            let s = x.tensor.size();
            let (b, c, l) = (s[0], s[1], s[2]);
            let g = groups as i64;
            let grouped = x.tensor.reshape([b, g, (c / g) * l]);
            let (xhat, invstd) = normalised(&grouped, &[2], epsilon);
            let xhat = xhat.reshape([b, c, l]);
            let (gam, bet) = (gamma.tensor.reshape([1, c, 1]), beta.tensor.reshape([1, c, 1]));
            let z = &xhat * &gam + bet;
            let dz = z.mish_backward(&grad.tensor);
            let dims = [0i64, 2];
            let dbeta = dz.sum_dim_intlist(Some(dims.as_slice()), false, None::<Kind>);
            let dgamma = (&dz * &xhat).sum_dim_intlist(Some(dims.as_slice()), false, None::<Kind>);
            let dxhat = (dz * gam).reshape([b, g, (c / g) * l]);
            let xg = xhat.reshape([b, g, (c / g) * l]);
            let m1 = dxhat.mean_dim(Some([2i64].as_slice()), true, None::<Kind>);
            let m2 = (&dxhat * &xg).mean_dim(Some([2i64].as_slice()), true, None::<Kind>);
            let dx = (invstd * (dxhat - m1 - xg * m2)).reshape([b, c, l]);
            [wrap(dx), wrap(dgamma), wrap(dbeta)]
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
        let w = random(x.dims(), 99, 1.0, device);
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
                    let bn = BatchNorm { gamma: burn::module::Param::from_tensor(g.clone()), beta: burn::module::Param::from_tensor(b.clone()), ..bn.clone() };
                    batch_norm_rows(x, &bn, relu)
                },
                |x, [g, b]| {
                    let mean = x.clone().mean_dim(0);
                    let var = (x.clone() - mean.clone()).powi_scalar(2).mean_dim(0);
                    let y = (x - mean) / (var + 1e-5).sqrt() * g.clone().reshape([1, c]) + b.clone().reshape([1, c]);
                    if relu { activation::relu(y) } else { y }
                },
                2e-5,
            );
        }
        let (groups, c) = (5, 20);
        let gn = GroupNormConfig::new(groups, c).init(&ad);
        agree(
            "group_norm_mish",
            &ad,
            random([3, c, 9], 7, 2.0, &ad).add_scalar(0.3),
            [ones(c, 8), random([c], 9, 0.5, &ad)],
            |x, [g, b]| {
                let gn = GroupNorm { gamma: Some(burn::module::Param::from_tensor(g.clone())), beta: Some(burn::module::Param::from_tensor(b.clone())), ..gn.clone() };
                group_norm_mish(x, &gn)
            },
            |x, [g, b]| {
                let gn = GroupNorm { gamma: Some(burn::module::Param::from_tensor(g.clone())), beta: Some(burn::module::Param::from_tensor(b.clone())), ..gn.clone() };
                activation::mish(gn.forward(x))
            },
            2e-5,
        );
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
            eprintln!("skipped: this build has no libtorch backend (FLOWDISTILL_BACKEND=libtorch ./flowdistill test backend runs it)");
            return;
        }
        fused_ops_match_composed(Compute::new(Backend::Libtorch, 1).unwrap().plain());
        if cuda_available() {
            fused_ops_match_composed(Compute::new(Backend::LibtorchCuda, 1).unwrap().plain());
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
        close("inference", values(batch_norm_rows(x.clone(), &a, true)), values(activation::relu(b.forward(x))), 1e-5);
    }
}
