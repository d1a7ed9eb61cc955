//! Small geometry helpers on nalgebra types: the 6-D rotation encoding PointFlowMatch uses
//! (the first two columns of the rotation matrix), yaw rotations, rotation errors.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

/// The first two columns of `r`, column-major: (r00, r10, r20, r01, r11, r21).
pub fn rot6d(r: &Matrix3<f64>) -> [f64; 6] {
    [r[(0, 0)], r[(1, 0)], r[(2, 0)], r[(0, 1)], r[(1, 1)], r[(2, 1)]]
}

/// The rotation whose first two columns are closest to `v` (Gram-Schmidt, as in Zhou et al.).
/// Degenerate input (zero or parallel columns) gives the identity.
pub fn from_rot6d(v: &[f64]) -> Matrix3<f64> {
    let a1 = Vector3::new(v[0], v[1], v[2]);
    let a2 = Vector3::new(v[3], v[4], v[5]);
    let n1 = a1.norm();
    if !n1.is_finite() || n1 < 1e-9 {
        return Matrix3::identity();
    }
    let b1 = a1 / n1;
    let a2p = a2 - b1 * b1.dot(&a2);
    let n2 = a2p.norm();
    if !n2.is_finite() || n2 < 1e-9 {
        return Matrix3::identity();
    }
    let b2 = a2p / n2;
    let b3 = b1.cross(&b2);
    Matrix3::from_columns(&[b1, b2, b3])
}

/// Rotation about world z by `yaw` radians.
pub fn rot_z(yaw: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).matrix()
}

/// Rotation about `axis` by `angle` radians.
pub fn rot_axis(axis: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Unit::new_normalize(*axis), angle).matrix()
}

/// The axis-angle vector w (world frame) with exp([w]) * current = target.
pub fn rot_error(target: &Matrix3<f64>, current: &Matrix3<f64>) -> Vector3<f64> {
    // Re-orthonormalise: products of nearly orthonormal matrices drift, and the axis-angle
    // of a non-rotation can come out NaN near a half turn.
    let r = Rotation3::from_matrix_unchecked(from_rot6d(&rot6d(&(target * current.transpose()))));
    let w = r.scaled_axis();
    if w.iter().all(|x| x.is_finite()) { w } else { Vector3::zeros() }
}

/// Spherical interpolation between two rotations (s in [0, 1]).
/// Rotates along the geodesic, exp(s log(b a^T)) a, which stays defined at half turns
/// (where quaternion slerp is not).
pub fn slerp(a: &Matrix3<f64>, b: &Matrix3<f64>, s: f64) -> Matrix3<f64> {
    let w = rot_error(b, a);
    if !w.iter().all(|x| x.is_finite()) {
        return if s < 0.5 { *a } else { *b };
    }
    Rotation3::from_scaled_axis(w * s).matrix() * a
}

/// A MuJoCo 3x3 row-major matrix as nalgebra.
pub fn mat_from_mj(m: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::new(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8])
}

/// The top-down grasp orientation with the fingers' axis (the hand's y) at `yaw` about world z:
/// tcp z points down.
pub fn top_down(yaw: f64) -> Matrix3<f64> {
    // Hand x = (cos, sin, 0) rotated by yaw; y = x rotated 90 deg... with z = -world z.
    let x = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let z = Vector3::new(0.0, 0.0, -1.0);
    let y = z.cross(&x);
    Matrix3::from_columns(&[x, y, z])
}

/// A horizontal approach orientation: tcp z along `dir` (horizontal), fingers' axis (hand y)
/// horizontal too when `fingers_vertical` is false, vertical when true.
pub fn horizontal(dir_yaw: f64, fingers_vertical: bool) -> Matrix3<f64> {
    let z = Vector3::new(dir_yaw.cos(), dir_yaw.sin(), 0.0);
    let up = Vector3::new(0.0, 0.0, 1.0);
    let (x, y) = if fingers_vertical {
        // y = up (fingers close vertically), x = y cross z.
        let y = up;
        (y.cross(&z), y)
    } else {
        // x = up, y = z cross x (the hand pitched up from the home posture).
        let x = up;
        (x, z.cross(&x))
    };
    Matrix3::from_columns(&[x, y, z])
}

/// An approach orientation pitched down from horizontal: tcp z along the direction at
/// `dir_yaw` tilted `pitch` rad below the horizon, the fingers' axis (hand y) horizontal, so
/// the fingers close round a vertical bar. `pitch` 0 is [`horizontal`]`(dir_yaw, false)`.
pub fn pitched(dir_yaw: f64, pitch: f64) -> Matrix3<f64> {
    let z = Vector3::new(pitch.cos() * dir_yaw.cos(), pitch.cos() * dir_yaw.sin(), -pitch.sin());
    let y = z.cross(&Vector3::z()).normalize();
    let x = y.cross(&z);
    Matrix3::from_columns(&[x, y, z])
}

/// Smooth 0..1 ease (cosine), for waypoint interpolation.
pub fn ease(s: f64) -> f64 {
    0.5 - 0.5 * (std::f64::consts::PI * s.clamp(0.0, 1.0)).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rot6d_round_trips_and_orthonormalises() {
        let r = rot_axis(&Vector3::new(0.3, -0.5, 0.8), 1.2);
        let back = from_rot6d(&rot6d(&r));
        assert!((back - r).norm() < 1e-12);
        let noisy = [2.0, 0.1, 0.0, 0.3, 1.0, 0.0];
        let m = from_rot6d(&noisy);
        assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        assert_eq!(from_rot6d(&[0.0; 6]), Matrix3::identity());
    }

    #[test]
    fn grasp_frames_are_rotations() {
        assert!((pitched(0.3, 0.0) - horizontal(0.3, false)).norm() < 1e-12);
        for m in [top_down(0.7), horizontal(-0.4, true), horizontal(2.0, false), pitched(-0.5, 0.6)] {
            assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
            assert!((m.determinant() - 1.0).abs() < 1e-12);
        }
        let e = rot_error(&rot_z(0.3), &Matrix3::identity());
        assert!((e - Vector3::new(0.0, 0.0, 0.3)).norm() < 1e-12);
        // Half turns interpolate without NaN.
        let half = slerp(&Matrix3::identity(), &rot_z(std::f64::consts::PI), 0.5);
        assert!(half.iter().all(|x| x.is_finite()));
        assert!((half.transpose() * half - Matrix3::identity()).norm() < 1e-9);
        let mid = slerp(&Matrix3::identity(), &rot_z(1.0), 0.5);
        assert!((mid - rot_z(0.5)).norm() < 1e-12);
    }
}
