//! The objectives of the paper, as tensor functions (autodiff flows through them).
//!
//! Shapes: velocities and flow variables are `[B, D]`; per-sample weights are `[B, 1]`;
//! per-dimension weights `[D]`. A squared error is weighted per dimension and averaged over
//! `D` and `B` (PointFlowMatch's weighted MSE: xyz 10, rot6d 10, gripper 1); with unit
//! weights and `D = 1` (the toy) it is Eq. 4's squared norm averaged over the batch.

use burn::tensor::{Tensor, TensorData};

/// Weights of the action dimensions in every squared error.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum DimWeights {
    /// Every dimension weighs 1.
    #[default]
    Uniform,
    /// One weight per dimension.
    PerDim(Vec<f32>),
}

impl DimWeights {
    /// PointFlowMatch's weights for its 10-D action: xyz 10, rot6d 10, gripper 1.
    pub fn pfp() -> Self {
        let mut w = vec![10.0; 9];
        w.push(1.0);
        DimWeights::PerDim(w)
    }
}

/// The weighted mean squared error per row: `[B, D] -> [B, 1]`.
pub fn sq_err_rows(a: Tensor<2>, b: Tensor<2>, w: &DimWeights) -> Tensor<2> {
    let e = (a - b).square();
    let e = match w {
        DimWeights::Uniform => e,
        DimWeights::PerDim(ws) => {
            let device = e.device();
            e * Tensor::<2>::from_data(TensorData::new(ws.clone(), [1, ws.len()]), &device)
        }
    };
    e.mean_dim(1)
}

/// Eq. 2: `z_t = (1 - t) z0 + t z1` with `t` `[B, 1]`.
pub fn interpolate(z0: Tensor<2>, z1: Tensor<2>, t: Tensor<2>) -> Tensor<2> {
    let one_minus = t.clone().neg().add_scalar(1.0);
    z0 * one_minus + z1 * t
}

/// Eq. 4: `E ||v_theta(z_t, t) - (z1 - z0)||^2`, given the prediction `v` at `z_t`.
pub fn cfm_loss(v: Tensor<2>, z0: Tensor<2>, z1: Tensor<2>, w: &DimWeights) -> Tensor<1> {
    sq_err_rows(v, z1 - z0, w).mean()
}

/// Eq. 5: `E ||v_theta(z_t, t) - v_teacher(z_t, t)||^2`, the teacher chosen by each row's task.
pub fn distill_loss(v: Tensor<2>, v_teacher: Tensor<2>, w: &DimWeights) -> Tensor<1> {
    sq_err_rows(v, v_teacher, w).mean()
}

/// Eq. 6 with a per-sample weight: `E[(1 - lambda(t)) ||v - u||^2 + lambda(t) ||v - v_T||^2]`,
/// `u = z1 - z0`. With a constant `lambda` it is `(1 - lambda) L_CFM + lambda L_distill`.
pub fn combined_loss(
    v: Tensor<2>,
    z0: Tensor<2>,
    z1: Tensor<2>,
    v_teacher: Tensor<2>,
    lambda: Tensor<2>,
    w: &DimWeights,
) -> Tensor<1> {
    let cfm = sq_err_rows(v.clone(), z1 - z0, w);
    let dist = sq_err_rows(v, v_teacher, w);
    let w_cfm = lambda.clone().neg().add_scalar(1.0);
    (cfm * w_cfm + dist * lambda).mean()
}

/// Rows scaled to unit L2 norm (`[N, H]`), as the amalgamation MMD expects.
pub fn l2_normalize_rows(x: Tensor<2>) -> Tensor<2> {
    let norm = x.clone().square().sum_dim(1).add_scalar(1e-12).sqrt();
    x / norm
}

/// Squared distances between the rows of `x` `[N, H]` and `y` `[M, H]`: `[N, M]`.
fn pairwise_sq_dist(x: Tensor<2>, y: Tensor<2>) -> Tensor<2> {
    let xx = x.clone().square().sum_dim(1); // [N, 1]
    let yy = y.clone().square().sum_dim(1).transpose(); // [1, M]
    let xy = x.matmul(y.transpose()); // [N, M]
    (xx + yy - xy.mul_scalar(2.0)).clamp_min(0.0)
}

/// Biased estimate of the squared maximum mean discrepancy between the row sets `x` and
/// `y`, with a sum of Gaussian kernels `exp(-d^2 / (2 s^2))` over `bandwidths` `s`:
/// `mean k(x, x') + mean k(y, y') - 2 mean k(x, y)`.
pub fn mmd2(x: Tensor<2>, y: Tensor<2>, bandwidths: &[f32]) -> Tensor<1> {
    let kernel = |d: Tensor<2>| -> Tensor<1> {
        let mut total: Option<Tensor<2>> = None;
        for &s in bandwidths {
            let k = d.clone().mul_scalar(-1.0 / (2.0 * s * s)).exp();
            total = Some(match total {
                None => k,
                Some(acc) => acc + k,
            });
        }
        total.expect("at least one bandwidth").mean()
    };
    let kxx = kernel(pairwise_sq_dist(x.clone(), x.clone()));
    let kyy = kernel(pairwise_sq_dist(y.clone(), y.clone()));
    let kxy = kernel(pairwise_sq_dist(x, y));
    kxx + kyy - kxy.mul_scalar(2.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn t2(rows: &[&[f32]]) -> Tensor<2> {
        let d = rows[0].len();
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Tensor::from_data(TensorData::new(flat, [rows.len(), d]), &Device::flex())
    }

    fn scalar(x: Tensor<1>) -> f32 {
        x.into_scalar::<f32>()
    }

    #[test]
    fn interpolation_is_eq2() {
        let z = interpolate(t2(&[&[0.0], &[2.0]]), t2(&[&[4.0], &[-2.0]]), t2(&[&[0.25], &[1.0]]));
        assert_eq!(z.into_data().try_to_vec::<f32>().unwrap(), vec![1.0, -2.0]);
        // The batches training draws follow it: `train::tests::batches_interpolate_by_eq2`.
    }

    const U: DimWeights = DimWeights::Uniform;

    #[test]
    fn cfm_loss_by_hand() {
        // u = z1 - z0 = [[1, 2], [0, -1]]; v - u = [[0, -1], [3, 1]];
        // squared errors [[0, 1], [9, 1]]; mean over D and B = 11 / 4.
        let v = t2(&[&[1.0, 1.0], &[3.0, 0.0]]);
        let z0 = t2(&[&[0.0, 0.0], &[1.0, 1.0]]);
        let z1 = t2(&[&[1.0, 2.0], &[1.0, 0.0]]);
        assert!((scalar(cfm_loss(v.clone(), z0.clone(), z1.clone(), &U)) - 2.75).abs() < 1e-6);
        // Weights (10, 1): ((0 + 1) + (90 + 1)) / 4 = 23.
        let w = DimWeights::PerDim(vec![10.0, 1.0]);
        assert!((scalar(cfm_loss(v, z0, z1, &w)) - 23.0).abs() < 1e-5);
    }

    #[test]
    fn pfp_weights_xyz_and_rotation_ten_gripper_one() {
        let DimWeights::PerDim(w) = DimWeights::pfp() else { panic!() };
        assert_eq!(w.len(), 10);
        assert!(w[..9].iter().all(|&x| x == 10.0) && w[9] == 1.0);
    }

    #[test]
    fn distill_loss_by_hand() {
        let v = t2(&[&[1.0], &[-1.0], &[0.5]]);
        let vt = t2(&[&[0.0], &[1.0], &[0.5]]);
        // (1 + 4 + 0) / 3
        assert!((scalar(distill_loss(v, vt, &U)) - 5.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn combined_loss_by_hand_and_at_its_ends() {
        // Row 0: cfm err^2 = (2 - 1)^2 = 1, distill err^2 = (2 - 0)^2 = 4.
        // Row 1: cfm err^2 = (0 - 3)^2 = 9, distill err^2 = (0 - 1)^2 = 1.
        let v = t2(&[&[2.0], &[0.0]]);
        let z0 = t2(&[&[0.0], &[-1.0]]);
        let z1 = t2(&[&[1.0], &[2.0]]);
        let vt = t2(&[&[0.0], &[1.0]]);
        let at = |l0: f32, l1: f32| {
            scalar(combined_loss(v.clone(), z0.clone(), z1.clone(), vt.clone(), t2(&[&[l0], &[l1]]), &U))
        };
        // lambda = 0.25: (0.75 * 1 + 0.25 * 4 + 0.75 * 9 + 0.25 * 1) / 2 = 4.375
        assert!((at(0.25, 0.25) - 4.375).abs() < 1e-6);
        // lambda = 0 is Eq. 4, lambda = 1 is Eq. 5.
        assert!((at(0.0, 0.0) - scalar(cfm_loss(v.clone(), z0.clone(), z1.clone(), &U))).abs() < 1e-6);
        assert!((at(1.0, 1.0) - scalar(distill_loss(v.clone(), vt.clone(), &U))).abs() < 1e-6);
        // A per-row lambda: (1 * 4 + 1 * 9) / 2 = 6.5
        assert!((at(1.0, 0.0) - 6.5).abs() < 1e-6);
    }

    #[test]
    fn mmd_by_hand() {
        // x = {0}, y = {1} in 1-D, one bandwidth s = 1:
        // k(x,x) = k(y,y) = 1, k(x,y) = exp(-1/2); MMD^2 = 2 - 2 exp(-0.5).
        let m = scalar(mmd2(t2(&[&[0.0]]), t2(&[&[1.0]]), &[1.0]));
        assert!((m - (2.0 - 2.0 * (-0.5f32).exp())).abs() < 1e-6, "{m}");
        // Identical sets have zero discrepancy.
        let x = t2(&[&[0.0, 1.0], &[1.0, 0.0]]);
        assert!(scalar(mmd2(x.clone(), x, &[0.5, 2.0])).abs() < 1e-6);
    }

    #[test]
    fn normalized_rows_have_unit_norm() {
        let n = l2_normalize_rows(t2(&[&[3.0, 4.0]]));
        let v = n.into_data().try_to_vec::<f32>().unwrap();
        assert!((v[0] - 0.6).abs() < 1e-6 && (v[1] - 0.8).abs() < 1e-6);
    }
}
