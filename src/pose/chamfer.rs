//! The Chamfer loss of docs/method.md §7 with k-d trees (kiddo): LiDAR points P̂ = T P in the camera's
//! field of view against the camera depth cloud Q, both directions.

use crate::geometry::{PinholeCamera, Se3};
use ipc_schemas::PointXYZI;
use kiddo::{Eytzinger, FlatVec, KdTree, SquaredEuclidean};

/// The k-d tree of the pose estimator's clouds: kiddo's immutable tree with flat leaves of
/// 32 points. Nearest-neighbour queries into a KITTI-sized Q were ~30 % faster than with
/// kiddo's default `ImmutableKdTree` (arena leaves), build time the same
/// (`cargo run --release --example push_timing`), results identical (exact search either way).
pub type PointTree = KdTree<f32, u32, Eytzinger, FlatVec<f32, u32, 3, 32>, 3, 32>;

/// One frame's camera depth cloud Q, with its k-d tree built once.
pub struct CameraCloud {
    pub points: Vec<[f32; 3]>,
    tree: PointTree,
}

impl Clone for CameraCloud {
    /// The points copied and the tree built again (kiddo's flat leaves are not `Clone`).
    fn clone(&self) -> Self {
        Self::new(self.points.clone()).expect("a CameraCloud holds at least one point")
    }
}

impl CameraCloud {
    /// None when Q is empty.
    pub fn new(points: Vec<[f32; 3]>) -> Option<Self> {
        if points.is_empty() {
            return None;
        }
        let tree = PointTree::new_from_slice(&points).ok()?;
        Some(Self { points, tree })
    }

    /// Index of the nearest point of Q to `p`.
    pub fn nearest(&self, p: &[f32; 3]) -> usize {
        self.tree.query(p).nearest_one::<SquaredEuclidean<f32>>().execute().item as usize
    }

    /// Index of the nearest point of Q to `p` and its squared distance.
    #[inline]
    pub fn nearest_one(&self, p: &[f32; 3]) -> (usize, f32) {
        let nn = self.tree.query(p).nearest_one::<SquaredEuclidean<f32>>().execute();
        (nn.item as usize, nn.distance)
    }

    /// Squared distance from `p` to its nearest neighbour in Q.
    pub fn nearest_sq(&self, p: &[f32; 3]) -> f32 {
        self.tree.query(p).nearest_one::<SquaredEuclidean<f32>>().execute().distance
    }
}

/// LiDAR points moved by `camera_from_lidar` that land inside `camera`'s image with a
/// positive depth (P̂ of docs/method.md §7). Clears `out` first.
pub fn points_in_view(
    points: &[PointXYZI],
    camera_from_lidar: &Se3,
    camera: &PinholeCamera,
    max_depth_m: f32,
    out: &mut Vec<[f32; 3]>,
) {
    out.clear();
    let m = camera_from_lidar.to_f32_3x4();
    let (fx, fy, cx, cy) = (camera.fx as f32, camera.fy as f32, camera.cx as f32, camera.cy as f32);
    let (w, h) = (camera.width as f32 - 0.5, camera.height as f32 - 0.5);
    for p in points {
        let z = m[8] * p.x + m[9] * p.y + m[10] * p.z + m[11];
        if !(z > 0.5 && z < max_depth_m) {
            continue;
        }
        let x = m[0] * p.x + m[1] * p.y + m[2] * p.z + m[3];
        let y = m[4] * p.x + m[5] * p.y + m[6] * p.z + m[7];
        let (u, v) = (fx * x / z + cx, fy * y / z + cy);
        if u >= -0.5 && v >= -0.5 && u < w && v < h {
            out.push([x, y, z]);
        }
    }
}

/// `α/|P̂| Σ_p min_q |p-q|² + β/|Q| Σ_q min_p |q-p|²`; with `truncate_m`, each squared
/// distance is capped at truncate². None when either side is empty.
pub fn chamfer(p_hat: &[[f32; 3]], q: &CameraCloud, alpha: f64, beta: f64, truncate_m: Option<f32>) -> Option<f64> {
    if p_hat.is_empty() {
        return None;
    }
    let cap = truncate_m.map_or(f32::INFINITY, |t| t * t);
    let forward: f64 = p_hat.iter().map(|p| f64::from(q.nearest_sq(p).min(cap))).sum::<f64>() / p_hat.len() as f64;
    let p_tree = PointTree::new_from_slice(p_hat).ok()?;
    let backward: f64 = q
        .points
        .iter()
        .map(|x| f64::from(p_tree.query(x).nearest_one::<SquaredEuclidean<f32>>().execute().distance.min(cap)))
        .sum::<f64>()
        / q.points.len() as f64;
    Some(alpha * forward + beta * backward)
}

/// Brute force, for tests.
pub fn chamfer_brute(p_hat: &[[f32; 3]], q: &[[f32; 3]], alpha: f64, beta: f64) -> f64 {
    let d2 = |a: &[f32; 3], b: &[f32; 3]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2);
    let nearest = |a: &[f32; 3], set: &[[f32; 3]]| set.iter().map(|b| d2(a, b)).fold(f32::INFINITY, f32::min);
    let f: f64 = p_hat.iter().map(|p| f64::from(nearest(p, q))).sum::<f64>() / p_hat.len() as f64;
    let b: f64 = q.iter().map(|x| f64::from(nearest(x, p_hat))).sum::<f64>() / q.len() as f64;
    alpha * f + beta * b
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Differential test against brute force (prints the seed on failure).
    #[test]
    fn kd_tree_chamfer_matches_brute_force() {
        for seed in 0..5u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut pts = |n| {
                (0..n)
                    .map(|_| [rng.gen_range(-10.0..10.0), rng.gen_range(-3.0..3.0), rng.gen_range(2.0..40.0)])
                    .collect::<Vec<[f32; 3]>>()
            };
            let p = pts(700);
            let q = pts(900);
            let cloud = CameraCloud::new(q.clone()).unwrap();
            let fast = chamfer(&p, &cloud, 0.5, 0.5, None).unwrap();
            let slow = chamfer_brute(&p, &q, 0.5, 0.5);
            assert!((fast - slow).abs() < 1e-6 * slow.max(1.0), "seed {seed}: {fast} vs {slow}");
        }
    }

    /// A cloud with many identical points (more than a leaf holds) still builds and answers
    /// exactly: catches a tree layout that refuses an unsplittable leaf (kiddo's array leaves
    /// do: `UnsplittableBucket`), which would drop the frame from the estimator.
    #[test]
    fn the_point_tree_takes_duplicate_points() {
        let mut q = vec![[1.0f32, 2.0, 3.0]; 200];
        q.extend((0..500).map(|i| [i as f32 * 0.1, 0.0, 1.0]));
        let cloud = CameraCloud::new(q.clone()).expect("a cloud with 200 duplicates builds");
        for p in [[1.0f32, 2.0, 3.1], [7.33, 0.2, 1.0], [-4.0, 0.0, 0.0]] {
            let (k, d) = cloud.nearest_one(&p);
            let best =
                q.iter().map(|x| (0..3).map(|i| (x[i] - p[i]).powi(2)).sum::<f32>()).fold(f32::INFINITY, f32::min);
            assert!(
                (d - best).abs() <= 1e-6 * best.max(1.0)
                    && (d - (0..3).map(|i| (q[k][i] - p[i]).powi(2)).sum::<f32>()).abs() < 1e-5
            );
        }
    }

    #[test]
    fn truncation_caps_far_correspondences_and_empty_is_none() {
        let q = CameraCloud::new(vec![[0.0, 0.0, 10.0]]).unwrap();
        let c = chamfer(&[[0.0, 0.0, 20.0]], &q, 0.5, 0.5, Some(1.0)).unwrap();
        assert!((c - 1.0).abs() < 1e-9);
        assert!(chamfer(&[], &q, 0.5, 0.5, None).is_none());
        assert!(CameraCloud::new(vec![]).is_none());
    }
}
