//! Point clouds from simulated depth cameras, by ray casting against the scene
//! (`mj_multiRay`), placed like RLBench's five: front, left and right shoulder, overhead and
//! wrist. Points are in the world frame, cropped to PointFlowMatch's workspace box (the robot's
//! base out, the table top in), voxel-downsampled and then sampled to a fixed count, as PointFlowMatch
//! does with its RGB-D cameras.

use std::sync::OnceLock;

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Sim;

/// How clouds are made.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CloudConfig {
    /// Pixels per camera along each side (PointFlowMatch: 128).
    pub resolution: usize,
    /// Points per cloud after down-sampling (PointFlowMatch: 4096).
    pub points: usize,
    /// Voxel edge of the down-sampling (m; PointFlowMatch: 0.01).
    pub voxel: f64,
    /// Workspace box: min and max corner (m, world frame).
    pub crop_min: [f64; 3],
    pub crop_max: [f64; 3],
}

impl Default for CloudConfig {
    fn default() -> Self {
        CloudConfig {
            resolution: 128,
            points: 4096,
            voxel: 0.01,
            // PointFlowMatch's workspace (pfp/envs/rlbench_env.py), relative to the robot's
            // base at the origin on the table top: x from 0.1 m in front of the base to 1 m,
            // y within 0.65 m, z from 5 cm below the base (so the table top stays) to 2 m.
            crop_min: [0.1, -0.65, -0.05],
            crop_max: [1.0, 0.65, 2.0],
        }
    }
}

/// A point cloud: points in the world frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Cloud {
    pub points: Vec<[f32; 3]>,
}

/// One pinhole depth camera.
#[derive(Clone, Debug)]
pub struct Camera {
    pub name: &'static str,
    pub pos: Vector3<f64>,
    /// Columns: image right, image down, viewing direction.
    pub frame: Matrix3<f64>,
    /// Vertical field of view (rad).
    pub fovy: f64,
}

impl Camera {
    /// A camera at `pos` looking at `target` (image up roughly world z).
    pub fn looking_at(name: &'static str, pos: [f64; 3], target: [f64; 3], fovy_deg: f64) -> Camera {
        let pos = Vector3::from(pos);
        let fwd = (Vector3::from(target) - pos).normalize();
        let up = if fwd.z.abs() > 0.99 { Vector3::x() } else { Vector3::z() };
        let right = fwd.cross(&up).normalize();
        let down = fwd.cross(&right);
        Camera { name, pos, frame: Matrix3::from_columns(&[right, down, fwd]), fovy: fovy_deg.to_radians() }
    }

    /// Unit ray directions of a `res` x `res` image, row-major.
    pub fn rays(&self, res: usize) -> Vec<[f64; 3]> {
        let f = 1.0 / (self.fovy / 2.0).tan();
        let mut out = Vec::with_capacity(res * res);
        for v in 0..res {
            for u in 0..res {
                let x = (2.0 * (u as f64 + 0.5) / res as f64 - 1.0) / f;
                let y = (2.0 * (v as f64 + 0.5) / res as f64 - 1.0) / f;
                let d = (self.frame * Vector3::new(x, y, 1.0)).normalize();
                out.push([d.x, d.y, d.z]);
            }
        }
        out
    }
}

/// The five cameras; the wrist camera follows the hand.
#[derive(Clone, Debug)]
pub struct CameraRig {
    fixed: Vec<Camera>,
    /// The fixed cameras' ray directions at the last resolution asked for: they do not move,
    /// so a rig computes them once per resolution instead of once per cloud.
    fixed_rays: OnceLock<(usize, Vec<Vec<[f64; 3]>>)>,
}

impl Default for CameraRig {
    fn default() -> Self {
        CameraRig {
            fixed: vec![
                Camera::looking_at("front", [1.35, 0.0, 0.75], [0.45, 0.0, 0.15], 50.0),
                Camera::looking_at("left_shoulder", [-0.05, 0.55, 0.85], [0.5, 0.0, 0.1], 55.0),
                Camera::looking_at("right_shoulder", [-0.05, -0.55, 0.85], [0.5, 0.0, 0.1], 55.0),
                Camera::looking_at("overhead", [0.45, 0.0, 1.5], [0.45, 0.0, 0.0], 55.0),
            ],
            fixed_rays: OnceLock::new(),
        }
    }
}

impl CameraRig {
    /// The wrist camera now: on the hand, beside the fingers, looking along the tcp's z.
    pub fn wrist(sim: &Sim) -> Camera {
        let t = sim.tcp();
        let (x, y, z): (Vector3<f64>, Vector3<f64>, Vector3<f64>) =
            (t.rot.column(0).into(), t.rot.column(1).into(), t.rot.column(2).into());
        // 9 cm behind the tcp (at the hand), 5 cm off to the side of the hand's body.
        let pos = t.pos - z * 0.09 + x * 0.05;
        Camera { name: "wrist", pos, frame: Matrix3::from_columns(&[y, -x, z]), fovy: 70f64.to_radians() }
    }

    /// Every camera's hits, merged, cropped; before down-sampling.
    pub fn raw_points(&self, sim: &mut Sim, cfg: &CloudConfig) -> Vec<[f64; 3]> {
        let res = cfg.resolution;
        let cached = self.fixed_rays.get_or_init(|| (res, self.fixed.iter().map(|c| c.rays(res)).collect()));
        let fresh;
        let fixed_rays = if cached.0 == res {
            &cached.1
        } else {
            fresh = self.fixed.iter().map(|c| c.rays(res)).collect::<Vec<_>>();
            &fresh
        };
        let wrist = Self::wrist(sim);
        let wrist_rays = wrist.rays(res);
        let cams = self.fixed.iter().zip(fixed_rays).chain(std::iter::once((&wrist, &wrist_rays)));
        let mut pts = Vec::new();
        for (cam, dirs) in cams {
            let pnt = [cam.pos.x, cam.pos.y, cam.pos.z];
            let (geoms, dist) = sim.data.multi_ray(&pnt, dirs, None, true, None, 4.0, None);
            for ((g, d), dir) in geoms.iter().zip(&dist).zip(dirs) {
                if g.is_none() || *d < 0.0 {
                    continue;
                }
                let p = [pnt[0] + d * dir[0], pnt[1] + d * dir[1], pnt[2] + d * dir[2]];
                if (0..3).all(|k| p[k] >= cfg.crop_min[k] && p[k] <= cfg.crop_max[k]) {
                    pts.push(p);
                }
            }
        }
        pts
    }

    /// The observation cloud: cropped, voxel-downsampled (one point per voxel: the centroid)
    /// and sampled to `cfg.points` points with `seed` (with replacement only when fewer voxels
    /// than points remain). Deterministic in the state and the seed.
    pub fn cloud(&self, sim: &mut Sim, cfg: &CloudConfig, seed: u64) -> Cloud {
        let raw = self.raw_points(sim, cfg);
        Cloud { points: downsample(&raw, cfg.voxel, cfg.points, seed) }
    }
}

/// Voxel-grid centroids in a fixed order (sorted by voxel index), then `n` of them drawn
/// without replacement (or all of them plus draws with replacement when there are fewer).
/// The centroids are [`voxel_centroids`]'s.
pub fn downsample(raw: &[[f64; 3]], voxel: f64, n: usize, seed: u64) -> Vec<[f32; 3]> {
    let centroids = voxel_centroids(raw, voxel);
    if centroids.is_empty() || n == 0 {
        return vec![[0.0; 3]; n];
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut idx: Vec<usize> = (0..centroids.len()).collect();
    // Partial Fisher-Yates: the first min(n, len) are a uniform sample without replacement.
    let take = n.min(idx.len());
    for i in 0..take {
        let j = rng.random_range(i..idx.len());
        idx.swap(i, j);
    }
    let mut out: Vec<[f32; 3]> = idx[..take].iter().map(|&i| centroids[i]).collect();
    while out.len() < n {
        out.push(centroids[rng.random_range(0..centroids.len())]);
    }
    out
}

/// The voxel of a point: its cell index along each axis.
fn voxel_key(p: &[f64; 3], voxel: f64) -> [i64; 3] {
    [0, 1, 2].map(|k| (p[k] / voxel).floor() as i64)
}

/// One centroid per occupied voxel, in ascending voxel order, each the mean of its points
/// taken in input order. When the voxels' spans fit in 32 bits (per-axis offsets from the
/// minimum; a workspace box at 1 cm needs about 23), voxel and point index are packed into
/// one `u64` and the sort is a sort of integers; otherwise (voxel, index) pairs are sorted.
pub fn voxel_centroids(raw: &[[f64; 3]], voxel: f64) -> Vec<[f32; 3]> {
    let keys: Vec<[i64; 3]> = raw.iter().map(|p| voxel_key(p, voxel)).collect();
    if keys.is_empty() {
        return Vec::new();
    }
    let lo = [0, 1, 2].map(|k| keys.iter().map(|v| v[k]).min().unwrap_or(0));
    let hi = [0, 1, 2].map(|k| keys.iter().map(|v| v[k]).max().unwrap_or(0));
    let bits = [0, 1, 2].map(|k| 64 - hi[k].abs_diff(lo[k]).leading_zeros());
    let order: Vec<usize> = if bits.iter().sum::<u32>() <= 32 && raw.len() <= u32::MAX as usize {
        let mut packed: Vec<u64> = keys
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let key = (0..3).fold(0u64, |key, k| (key << bits[k]) | v[k].abs_diff(lo[k]));
                (key << 32) | i as u64
            })
            .collect();
        packed.sort_unstable();
        packed.into_iter().map(|x| (x & u64::from(u32::MAX)) as usize).collect()
    } else {
        let mut pairs: Vec<([i64; 3], usize)> = keys.iter().copied().zip(0..).collect();
        pairs.sort_unstable();
        pairs.into_iter().map(|(_, i)| i).collect()
    };
    let mut out = Vec::new();
    let mut i = 0;
    while i < order.len() {
        let key = keys[order[i]];
        let (mut sum, mut count) = ([0.0f64; 3], 0usize);
        while i < order.len() && keys[order[i]] == key {
            let p = &raw[order[i]];
            for k in 0..3 {
                sum[k] += p[k];
            }
            count += 1;
            i += 1;
        }
        out.push([0, 1, 2].map(|k| (sum[k] / count as f64) as f32));
    }
    out
}

/// [`voxel_centroids`] as it was first written, with a map filled point by point: the
/// reference the tests hold the sorting version to, bit for bit, and the baseline of
/// `cargo bench --bench sim`.
#[doc(hidden)]
pub fn voxel_centroids_by_map(raw: &[[f64; 3]], voxel: f64) -> Vec<[f32; 3]> {
    let mut cells: std::collections::HashMap<[i64; 3], ([f64; 3], usize)> = Default::default();
    for p in raw {
        let e = cells.entry(voxel_key(p, voxel)).or_insert(([0.0; 3], 0));
        for k in 0..3 {
            e.0[k] += p[k];
        }
        e.1 += 1;
    }
    let mut keys: Vec<_> = cells.keys().copied().collect();
    keys.sort_unstable();
    keys.iter()
        .map(|k| {
            let (s, c) = cells[k];
            [0, 1, 2].map(|i| (s[i] / c as f64) as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` points spread over `span` metres around `centre`, many sharing voxels.
    fn points(n: usize, centre: f64, span: f64, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| [0, 1, 2].map(|_| centre + span * (rng.random::<f64>() - 0.5))).collect()
    }

    #[test]
    fn sorted_voxels_equal_the_map_bit_for_bit() {
        let cases = [
            (points(20_000, 0.4, 0.2, 1), 0.01), // 2.5 points a voxel: packed keys
            (points(500, -3.0, 0.05, 2), 0.01),  // negative, a few voxels
            (points(200, 0.0, 1e12, 3), 0.01),   // spans past 32 bits: the pair sort
            (vec![[0.123, -0.5, 1.0]; 7], 0.01), // one voxel
            (Vec::new(), 0.01),
        ];
        for (raw, voxel) in &cases {
            let (a, b) = (voxel_centroids(raw, *voxel), voxel_centroids_by_map(raw, *voxel));
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(&b) {
                assert_eq!(x.map(f32::to_bits), y.map(f32::to_bits));
            }
        }
    }

    #[test]
    fn a_voxels_centroid_is_the_mean_of_its_points_and_voxels_come_in_order() {
        let raw = [[0.011, 0.0, 0.0], [0.019, 0.0, 0.0], [-0.005, 0.0, 0.0], [0.0, 0.0, 0.025]];
        let c = voxel_centroids(&raw, 0.01);
        assert_eq!(c, vec![[-0.005, 0.0, 0.0], [0.0, 0.0, 0.025], [0.015, 0.0, 0.0]]);
    }

    #[test]
    fn downsampling_draws_without_replacement_until_the_voxels_run_out() {
        let raw = points(4000, 0.5, 0.5, 4);
        let voxels = voxel_centroids(&raw, 0.1).len();
        let few = downsample(&raw, 0.1, voxels / 2, 9);
        let mut distinct: Vec<_> = few.iter().map(|p| p.map(f32::to_bits)).collect();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), voxels / 2);
        assert_eq!(downsample(&raw, 0.1, voxels * 2, 9).len(), voxels * 2);
        assert_eq!(downsample(&[], 0.1, 3, 9), vec![[0.0; 3]; 3]);
        assert_eq!(downsample(&raw, 0.1, 5, 9), downsample(&raw, 0.1, 5, 9));
    }
}
