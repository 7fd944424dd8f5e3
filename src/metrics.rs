//! Accuracy metrics in the paper's units (docs/method.md §0, §3).

use crate::geometry::{wrap_deg, Se3};
use serde::{Deserialize, Serialize};

/// Extrinsic error of an estimate against a reference, both `camera_from_lidar`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExtrinsicError {
    /// The paper's e_r, degrees: the norm of the ZYX Euler angles of the error rotation
    /// `R* R_gt^T` (see [`extrinsic_error`] for why not of the difference of each one's angles).
    pub e_r_deg: f64,
    /// The paper's e_t: norm of the translation difference, metres.
    pub e_t_m: f64,
    /// Angle of `R* R_gt^T`, degrees.
    pub geodesic_deg: f64,
    /// `|| -R*^T t* + R_gt^T t_gt ||`: how far the camera centre is off, metres.
    pub camera_centre_m: f64,
    /// Per-axis angles of `R* R_gt^T` in camera axes (yaw about y, pitch about x, roll about z).
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    /// Camera-frame components of `t* - t_gt`, metres.
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
}

/// Errors of `estimate` against `reference`.
///
/// e_r: docs/method.md §0 literally subtracts the ZYX Euler angles of the two `camera_from_lidar`
/// rotations. For a LiDAR looking forward along x and an OpenCV camera that rotation has
/// b = -90° (R[2][0] = 1): ZYX is in gimbal lock there, and a 2° error reads as ~200°. So e_r
/// is the norm of the ZYX angles of the error rotation `R* R_gt^T` (the per-axis errors),
/// which matches the literal definition to first order near the identity orientation, and is
/// what LCCNet-style evaluations compute. [`euler_difference_deg`] keeps the literal form.
pub fn extrinsic_error(estimate: &Se3, reference: &Se3) -> ExtrinsicError {
    let dt = estimate.translation() - reference.translation();
    let delta_r = Se3::from_parts(estimate.rotation() * reference.rotation().inverse(), nalgebra::Vector3::zeros());
    // R = Rz(roll) Ry(yaw) Rx(pitch) in camera axes: ZYX angles are (roll, yaw, pitch).
    let [roll, yaw, pitch] = delta_r.euler_zyx_deg();
    let e_r_deg = (roll * roll + yaw * yaw + pitch * pitch).sqrt();
    let centre_est = -(estimate.rotation().inverse() * estimate.translation());
    let centre_ref = -(reference.rotation().inverse() * reference.translation());
    ExtrinsicError {
        e_r_deg,
        e_t_m: dt.norm(),
        geodesic_deg: delta_r.angle_deg(),
        camera_centre_m: (centre_est - centre_ref).norm(),
        yaw_deg: yaw,
        pitch_deg: pitch,
        roll_deg: roll,
        x_m: dt.x,
        y_m: dt.y,
        z_m: dt.z,
    }
}

/// The literal docs/method.md §0 e_r: norm of the wrapped differences of the two rotations' own ZYX
/// angles. Ill-defined near b = ±90° (every KITTI-like camera_from_lidar); for rigs away from
/// gimbal lock it approximates [`ExtrinsicError::e_r_deg`] for small errors.
pub fn euler_difference_deg(estimate: &Se3, reference: &Se3) -> f64 {
    let ea = estimate.euler_zyx_deg();
    let eb = reference.euler_zyx_deg();
    ea.iter().zip(eb.iter()).map(|(a, b)| wrap_deg(a - b).powi(2)).sum::<f64>().sqrt()
}

/// The standard depth metrics over pixels with a ground truth (docs/method.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DepthMetrics {
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub rmse_log: f64,
    pub mae: f64,
    pub delta1: f64,
    pub delta2: f64,
    pub delta3: f64,
    /// Pixels evaluated.
    pub count: usize,
}

/// Accumulates depth errors pixel by pixel; `finish` gives the metrics.
#[derive(Debug, Clone, Default)]
pub struct DepthMetricsAcc {
    n: usize,
    abs_rel: f64,
    sq_rel: f64,
    sq: f64,
    sq_log: f64,
    abs: f64,
    d1: usize,
    d2: usize,
    d3: usize,
}

impl DepthMetricsAcc {
    /// Adds one pixel. Ignored unless both depths are finite and positive.
    pub fn add(&mut self, predicted_m: f64, truth_m: f64) {
        if !(predicted_m > 0.0 && truth_m > 0.0 && predicted_m.is_finite() && truth_m.is_finite()) {
            return;
        }
        let diff = predicted_m - truth_m;
        self.n += 1;
        self.abs_rel += diff.abs() / truth_m;
        self.sq_rel += diff * diff / truth_m;
        self.sq += diff * diff;
        self.sq_log += (predicted_m.ln() - truth_m.ln()).powi(2);
        self.abs += diff.abs();
        let ratio = (predicted_m / truth_m).max(truth_m / predicted_m);
        self.d1 += usize::from(ratio < 1.25);
        self.d2 += usize::from(ratio < 1.25f64.powi(2));
        self.d3 += usize::from(ratio < 1.25f64.powi(3));
    }

    pub fn count(&self) -> usize {
        self.n
    }

    pub fn finish(&self) -> DepthMetrics {
        if self.n == 0 {
            return DepthMetrics::default();
        }
        let n = self.n as f64;
        DepthMetrics {
            abs_rel: self.abs_rel / n,
            sq_rel: self.sq_rel / n,
            rmse: (self.sq / n).sqrt(),
            rmse_log: (self.sq_log / n).sqrt(),
            mae: self.abs / n,
            delta1: self.d1 as f64 / n,
            delta2: self.d2 as f64 / n,
            delta3: self.d3 as f64 / n,
            count: self.n,
        }
    }
}

/// Depth metrics of `predicted` against `truth` over pixels where the truth is positive.
pub fn depth_metrics(predicted_m: &[f32], truth_m: &[f32]) -> DepthMetrics {
    let mut acc = DepthMetricsAcc::default();
    for (p, t) in predicted_m.iter().zip(truth_m) {
        acc.add(f64::from(*p), f64::from(*t));
    }
    acc.finish()
}

/// Mean of several metrics (each frame counts once, as in the paper's tables).
pub fn mean_depth_metrics(items: &[DepthMetrics]) -> DepthMetrics {
    let valid: Vec<&DepthMetrics> = items.iter().filter(|m| m.count > 0).collect();
    if valid.is_empty() {
        return DepthMetrics::default();
    }
    let n = valid.len() as f64;
    let mean = |f: fn(&DepthMetrics) -> f64| valid.iter().map(|m| f(m)).sum::<f64>() / n;
    DepthMetrics {
        abs_rel: mean(|m| m.abs_rel),
        sq_rel: mean(|m| m.sq_rel),
        rmse: mean(|m| m.rmse),
        rmse_log: mean(|m| m.rmse_log),
        mae: mean(|m| m.mae),
        delta1: mean(|m| m.delta1),
        delta2: mean(|m| m.delta2),
        delta3: mean(|m| m.delta3),
        count: valid.iter().map(|m| m.count).sum(),
    }
}

/// Spearman rank correlation (ties broken by order; fine for continuous data).
pub fn spearman(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let rank = |v: &[f64]| {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
        let mut r = vec![0.0; v.len()];
        for (k, &i) in idx.iter().enumerate() {
            r[i] = k as f64;
        }
        r
    };
    let (ra, rb) = (rank(a), rank(b));
    let n = a.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// A pure yaw error shows up as yaw, not pitch or roll, with e_r equal to its size.
    #[test]
    fn per_axis_errors_name_the_right_axis() {
        let reference = Se3::from_euler_zyx_deg([-90.0, 0.0, -90.0], Vector3::new(0.06, -0.08, -0.27));
        let delta = crate::geometry::Perturbation {
            yaw_deg: 2.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
            translation_m: [0.1, 0.0, 0.0],
        };
        let est = delta.apply(&reference);
        let e = extrinsic_error(&est, &reference);
        assert!((e.yaw_deg - 2.0).abs() < 1e-9, "{e:?}");
        assert!(e.pitch_deg.abs() < 1e-9 && e.roll_deg.abs() < 1e-9);
        assert!((e.geodesic_deg - 2.0).abs() < 1e-9);
        // t_est = R_d t_ref + t_d: the translation error includes the rotated reference.
        assert!(e.e_t_m > 0.09);
        let same = extrinsic_error(&reference, &reference);
        assert!(same.e_r_deg < 1e-9 && same.e_t_m < 1e-12 && same.camera_centre_m < 1e-12);
    }

    /// The literal form wraps each Euler difference: 179° vs -179° is 2° apart, not 358°.
    #[test]
    fn euler_differences_wrap() {
        let a = Se3::from_euler_zyx_deg([179.0, 0.0, 0.0], Vector3::zeros());
        let b = Se3::from_euler_zyx_deg([-179.0, 0.0, 0.0], Vector3::zeros());
        assert!((euler_difference_deg(&a, &b) - 2.0).abs() < 1e-9);
        assert!((extrinsic_error(&a, &b).e_r_deg - 2.0).abs() < 1e-9);
    }

    /// Regression: on the KITTI orientation (ZYX gimbal lock) a 2° error read as ~235°.
    #[test]
    fn e_r_is_sane_at_gimbal_lock() {
        let kitti = Se3::from_euler_zyx_deg([-90.0, -89.99, 0.0], Vector3::zeros());
        let delta =
            crate::geometry::Perturbation { yaw_deg: 1.2, pitch_deg: -1.0, roll_deg: 1.0, translation_m: [0.0; 3] };
        let e = extrinsic_error(&delta.apply(&kitti), &kitti);
        assert!(e.e_r_deg < 2.0 && e.e_r_deg > 1.5, "{e:?}");
        assert!(euler_difference_deg(&delta.apply(&kitti), &kitti) > 10.0);
    }

    /// For small errors on a near-identity orientation both forms agree (elsewhere they differ
    /// by the Euler-rate Jacobian: 6 % at (30°, 10°, -20°)).
    #[test]
    fn e_r_agrees_with_literal_form_away_from_gimbal_lock() {
        let r = Se3::from_euler_zyx_deg([3.0, 2.0, -1.0], Vector3::zeros());
        let delta =
            crate::geometry::Perturbation { yaw_deg: 0.2, pitch_deg: 0.1, roll_deg: -0.15, translation_m: [0.0; 3] };
        let est = delta.apply(&r);
        let a = extrinsic_error(&est, &r).e_r_deg;
        let b = euler_difference_deg(&est, &r);
        assert!((a - b).abs() < 0.05 * a, "{a} vs {b}");
    }

    #[test]
    fn spearman_of_monotone_and_reversed() {
        let a = [1.0, 2.0, 3.0, 4.0];
        assert!((spearman(&a, &[10.0, 20.0, 35.0, 90.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&a, &[4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
    }

    /// Values worked out by hand for two pixels.
    #[test]
    fn depth_metrics_known_values() {
        let m = depth_metrics(&[2.0, 10.0, 5.0], &[1.0, 10.0, 0.0]);
        assert_eq!(m.count, 2);
        assert!((m.abs_rel - 0.5).abs() < 1e-12);
        assert!((m.mae - 0.5).abs() < 1e-12);
        assert!((m.rmse - (0.5f64).sqrt()).abs() < 1e-12);
        assert!((m.delta1 - 0.5).abs() < 1e-12);
        assert!((m.delta3 - 0.5).abs() < 1e-12);
        assert!((m.rmse_log - ((2f64.ln().powi(2)) / 2.0).sqrt()).abs() < 1e-12);
    }
}
