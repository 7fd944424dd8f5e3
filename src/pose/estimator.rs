//! The self-supervised pose estimator (METHOD §7): one extrinsic for a window of frames
//! minimising `L_CD` (+ a translation prior towards the initial guess), by Gauss-Newton /
//! Levenberg-Marquardt on se(3) with nearest-neighbour correspondences (kiddo) recomputed
//! every iteration, in both directions. Optional truncation of far correspondences and a
//! coarse rotation search for large initial errors.

use super::chamfer::{chamfer, points_in_view, CameraCloud};
use crate::geometry::{PinholeCamera, Se3};
use ipc_schemas::PointXYZI;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};

/// One frame of the window: LiDAR points (LiDAR frame) and the camera depth cloud Q.
pub struct PeFrame {
    pub lidar: Vec<PointXYZI>,
    pub cloud: CameraCloud,
    pub camera: PinholeCamera,
}

/// Parameters of the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeConfig {
    pub alpha: f64,
    pub beta: f64,
    /// Correspondences farther than this (metres) get no weight (and cap the loss).
    pub truncate_m: Option<f32>,
    /// Weight of `|t - t_init|²` (the paper's L_tini, squared so Gauss-Newton sees it).
    pub translation_prior: f64,
    pub max_iterations: usize,
    /// LiDAR points farther than this are not used, metres.
    pub max_depth_m: f32,
}

impl Default for PeConfig {
    fn default() -> Self {
        Self { alpha: 0.5, beta: 0.5, truncate_m: None, translation_prior: 1.0, max_iterations: 30, max_depth_m: 60.0 }
    }
}

/// The estimator's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeResult {
    pub camera_from_lidar: Se3,
    pub loss_initial: f64,
    pub loss_final: f64,
    pub iterations: usize,
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// `exp(ξ) * t` with ξ = (v, ω), the left perturbation.
fn apply_left(xi: &Vector6<f64>, t: &Se3) -> Se3 {
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(xi[3], xi[4], xi[5]));
    Se3::from_parts(rot, Vector3::new(xi[0], xi[1], xi[2])) * *t
}

/// The window loss: mean over frames of the Chamfer loss plus the translation prior.
pub fn window_loss(frames: &[PeFrame], t: &Se3, t_init: &Vector3<f64>, cfg: &PeConfig) -> f64 {
    let mut buf = Vec::new();
    let mut total = 0.0;
    let mut used = 0;
    for f in frames {
        points_in_view(&f.lidar, t, &f.camera, cfg.max_depth_m, &mut buf);
        if let Some(c) = chamfer(&buf, &f.cloud, cfg.alpha, cfg.beta, cfg.truncate_m) {
            total += c;
            used += 1;
        }
    }
    if used == 0 {
        return f64::INFINITY;
    }
    total / used as f64 + cfg.translation_prior * (t.translation() - t_init).norm_squared()
}

/// Minimises the window loss from `init`.
pub fn estimate(frames: &[PeFrame], init: &Se3, cfg: &PeConfig) -> PeResult {
    let t_init = init.translation();
    let mut t = *init;
    let loss_initial = window_loss(frames, &t, &t_init, cfg);
    let mut loss = loss_initial;
    let mut mu = 1e-3;
    let mut buf = Vec::new();
    let mut iterations = 0;
    let cap = cfg.truncate_m.map_or(f64::INFINITY, |v| f64::from(v * v));
    for _ in 0..cfg.max_iterations {
        iterations += 1;
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        let mut used = 0usize;
        for f in frames {
            points_in_view(&f.lidar, &t, &f.camera, cfg.max_depth_m, &mut buf);
            if buf.is_empty() {
                continue;
            }
            used += 1;
            let mut add = |p: &[f32; 3], q: &[f32; 3], w: f64| {
                let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                let e = p - Vector3::new(f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
                if e.norm_squared() > cap {
                    return;
                }
                // d(exp(ξ) p)/dξ at 0 = [I | -[p]x].
                let mut j = nalgebra::Matrix3x6::<f64>::zeros();
                j.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
                j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&p)));
                h += w * j.transpose() * j;
                g += w * j.transpose() * e;
            };
            let wf = cfg.alpha / buf.len() as f64;
            for p in &buf {
                let nn = f.cloud.nearest(p);
                add(p, &f.cloud.points[nn], wf);
            }
            let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&buf) else { continue };
            let wb = cfg.beta / f.cloud.points.len() as f64;
            for q in &f.cloud.points {
                let nn = tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute().item as usize;
                add(&buf[nn], q, wb);
            }
        }
        if used == 0 {
            break;
        }
        let n = used as f64;
        h /= n;
        g /= n;
        // Translation prior λ|t - t0|²: t' = t + v + ω x t, so J = [I | -[t]x].
        let tt = t.translation();
        let mut jp = nalgebra::Matrix3x6::<f64>::zeros();
        jp.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
        jp.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&tt)));
        h += cfg.translation_prior * jp.transpose() * jp;
        g += cfg.translation_prior * jp.transpose() * (tt - t_init);
        // Levenberg-Marquardt: damp, accept only a decrease.
        let mut accepted = false;
        for _ in 0..8 {
            let mut damped = h;
            for k in 0..6 {
                damped[(k, k)] += mu * h[(k, k)].max(1e-9);
            }
            let Some(xi) = damped.lu().solve(&(-g)) else { break };
            let candidate = apply_left(&xi, &t);
            let l = window_loss(frames, &candidate, &t_init, cfg);
            if l < loss {
                let small = xi.norm() < 1e-7;
                t = candidate;
                loss = l;
                mu = (mu * 0.3).max(1e-7);
                accepted = true;
                if small {
                    return PeResult { camera_from_lidar: t, loss_initial, loss_final: loss, iterations };
                }
                break;
            }
            mu *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    PeResult { camera_from_lidar: t, loss_initial, loss_final: loss, iterations }
}

/// Coarse rotation search: evaluates rotations of `init` on a grid of yaw, pitch and roll
/// (degrees, camera axes) with the truncated loss and returns the best start.
pub fn coarse_rotation_search(
    frames: &[PeFrame],
    init: &Se3,
    cfg: &PeConfig,
    yaw_deg: &[f64],
    pitch_deg: &[f64],
    roll_deg: &[f64],
) -> Se3 {
    let t_init = init.translation();
    let mut best = (window_loss(frames, init, &t_init, cfg), *init);
    for &y in yaw_deg {
        for &p in pitch_deg {
            for &r in roll_deg {
                let d =
                    crate::geometry::Perturbation { yaw_deg: y, pitch_deg: p, roll_deg: r, translation_m: [0.0; 3] }
                        .to_se3();
                // Rotate about the camera centre: keep the translation.
                let rotated = Se3::from_parts(d.rotation() * init.rotation(), init.translation());
                let l = window_loss(frames, &rotated, &t_init, cfg);
                if l < best.0 {
                    best = (l, rotated);
                }
            }
        }
    }
    best.1
}
