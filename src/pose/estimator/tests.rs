//! The estimator against its earlier two-pass form, on a box-shaped scene.

use super::*;
use crate::geometry::Perturbation;
use rand::{Rng, SeedableRng};

// The estimator as it was before the one-pass linearisation: a Gauss-Newton
// system from 3x6 Jacobians at the iterate, then a separate loss pass per candidate.
fn estimate_two_pass(frames: &[PeFrame], init: &Se3, cfg: &PeConfig) -> PeResult {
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
            let Ok(tree) = PointTree::new_from_slice(&buf) else { continue };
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
        let (hp, gp) = translation_prior_terms(&t, &t_init, cfg.translation_prior);
        h += hp;
        g += gp;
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
                    return PeResult { camera_from_lidar: t, loss_initial, loss_final: loss, iterations, passes: 0 };
                }
                break;
            }
            mu *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    PeResult { camera_from_lidar: t, loss_initial, loss_final: loss, iterations, passes: 0 }
}

/// Three frames of a box-shaped scene: LiDAR points on the walls and floor, Q the same
/// surfaces sampled elsewhere (in the camera frame at the truth).
fn frames(truth: &Se3, seed: u64) -> Vec<PeFrame> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let camera = PinholeCamera::new(640, 240, 300.0, 300.0, 320.0, 120.0);
    (0..3)
        .map(|k| {
            let mut surface = |n: usize| -> Vec<[f32; 3]> {
                (0..n)
                    .map(|i| {
                        let (a, b): (f32, f32) = (rng.gen_range(-1.0..1.0), rng.gen_range(0.0..1.0));
                        match i % 3 {
                            0 => [-4.0 - k as f32, 2.0 * a, 5.0 + 20.0 * b],
                            1 => [4.0 * a, 1.6, 5.0 + 20.0 * b],
                            _ => [6.0 * a, -2.0 + 3.0 * b, 25.0 + 0.5 * k as f32],
                        }
                    })
                    .collect()
            };
            let q = surface(3000);
            let inv = truth.inverse();
            let lidar = surface(4000)
                .into_iter()
                .map(|p| {
                    let v = inv.transform_point(&Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])));
                    PointXYZI::new(v.x as f32, v.y as f32, v.z as f32, 0.0)
                })
                .collect();
            let cloud = CameraCloud::new(q).unwrap();
            let normals = vec![[0.0; 3]; cloud.points.len()];
            PeFrame { lidar, cloud, camera, normals }
        })
        .collect()
}

/// Differential: the one-pass estimator takes the same steps as the two-pass one (catches
/// a sign or block error in the closed-form normal equations, or a loss that differs from
/// [`window_loss`]).
#[test]
fn one_pass_estimator_matches_the_two_pass_reference() {
    let truth =
        Perturbation { yaw_deg: 1.0, pitch_deg: -2.0, roll_deg: 0.5, translation_m: [0.1, -0.2, 0.05] }.to_se3();
    for (seed, prior) in [(1u64, 0.0), (2, 1.0)] {
        let fr = frames(&truth, seed);
        let init = Perturbation { yaw_deg: 2.0, pitch_deg: 1.0, roll_deg: -1.0, translation_m: [0.2, 0.1, -0.1] }
            .to_se3()
            * truth;
        // All correspondences and the old stopping rule: the two must take the same steps.
        let cfg = PeConfig {
            truncate_m: Some(1.0),
            translation_prior: prior,
            max_iterations: 12,
            max_correspondences: 0,
            step_tolerance: 0.0,
            // The reference is the plain point-to-point estimator.
            point_to_plane: false,
            extrapolate: false,
            loss_tolerance: 0.0,
            ..Default::default()
        };
        let a = estimate(&fr, &init, &cfg);
        let b = estimate_two_pass(&fr, &init, &cfg);
        assert_eq!(a.iterations, b.iterations, "seed {seed}");
        assert!((a.loss_initial - b.loss_initial).abs() < 1e-9 * b.loss_initial.max(1.0), "seed {seed}");
        assert!((a.loss_final - b.loss_final).abs() < 1e-7 * b.loss_final.max(1.0), "seed {seed}: {a:?} {b:?}");
        let d = a.camera_from_lidar.inverse() * b.camera_from_lidar;
        assert!(d.translation().norm() < 1e-6 && d.rotation().angle() < 1e-7, "seed {seed}: {a:?} vs {b:?}");
        assert!(a.loss_final < a.loss_initial);
        // Frames on two threads: the same steps (sums in another order).
        let c = estimate(&fr, &init, &PeConfig { threads: 2, ..cfg });
        assert_eq!(a.iterations, c.iterations, "seed {seed}");
        let d = a.camera_from_lidar.inverse() * c.camera_from_lidar;
        assert!(d.translation().norm() < 1e-9 && d.rotation().angle() < 1e-9, "seed {seed}: {a:?} vs {c:?}");
        // Per-frame refinements on two threads: the same estimates in the same order.
        let one = per_frame_estimates(&fr, &a.camera_from_lidar, &cfg);
        let two = per_frame_estimates(&fr, &a.camera_from_lidar, &PeConfig { threads: 2, ..cfg });
        assert_eq!(one.len(), fr.len());
        assert_eq!(one, two, "seed {seed}");
        // The window and its refinements in one call (each refinement starting from the
        // window's last pass): the same window result and estimates to the bit, on one thread
        // and on two (catches a frame's terms handed to another frame's refinement, or a
        // start that leaves out the priors).
        for threads in [1, 2] {
            let c = PeConfig { threads, ..cfg };
            let (w, est) = estimate_window(&fr, &init, &c);
            assert_eq!(w.camera_from_lidar, estimate(&fr, &init, &c).camera_from_lidar, "seed {seed}");
            assert_eq!(est, one, "seed {seed}, {threads} threads");
        }
    }
}

/// The L_eva' prior's Gauss-Newton gradient equals the numeric gradient of its loss under a
/// left update (catches the rotation residual's sign or the 0.1-per-degree scale applied once
/// instead of squared), and its minimum is the module's estimate.
#[test]
fn eva_prior_terms_match_the_numeric_gradient() {
    let target =
        Perturbation { yaw_deg: 1.0, pitch_deg: -2.0, roll_deg: 0.5, translation_m: [0.1, -0.2, 0.3] }.to_se3();
    let t = Perturbation { yaw_deg: -1.5, pitch_deg: 0.7, roll_deg: 2.0, translation_m: [-0.3, 0.1, 0.2] }.to_se3()
        * target;
    for p in [
        EvaPrior { target, weight: 0.7, translation_weight: 0.7 },
        EvaPrior { target, weight: 0.7, translation_weight: 0.2 },
    ] {
        let (h, g) = p.terms(&t);
        let eps = 1e-6;
        for k in 0..6 {
            let mut xi = Vector6::zeros();
            xi[k] = eps;
            let numeric = (p.loss(&apply_left(&xi, &t)) - p.loss(&apply_left(&(-xi), &t))) / (2.0 * eps);
            // The loss is weight * |r|² and g = weight * Jᵀ r: the gradient is 2g.
            assert!(
                (numeric - 2.0 * g[k]).abs() < 1e-3 * numeric.abs().max(1e-3),
                "axis {k}: {numeric} vs {}",
                2.0 * g[k]
            );
        }
        assert!(h.symmetric_eigenvalues().min() > 0.0);
        assert!(p.loss(&target) < 1e-20);
    }
    // A prior on the rotation only: moving the translation alone costs nothing.
    let rot_only = EvaPrior { target, weight: 0.7, translation_weight: 0.0 };
    let moved = Se3::from_parts(target.rotation(), target.translation() + Vector3::new(0.3, -0.2, 0.1));
    assert!(rot_only.loss(&moved) < 1e-20 && rot_only.terms(&moved).1.norm() < 1e-12);
}
