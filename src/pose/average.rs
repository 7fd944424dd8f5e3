//! Multi-frame optimisation (docs/method.md §8): scores, top-x selection, the weighted translation
//! mean and the weighted quaternion eigen-average, the spread of the kept estimates as the
//! confidence, and the verdict.

use crate::geometry::Se3;
use nalgebra::{Matrix4, SymmetricEigen, UnitQuaternion, Vector3, Vector4};
use serde::{Deserialize, Serialize};

/// One frame's (or window's) extrinsic with its score (higher is better, > 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameEstimate {
    pub camera_from_lidar: Se3,
    pub score: f64,
}

/// The supervised score: `exp(-(a ||e' - e|| + ||t' - t||))` where T' is the evaluation
/// module's output when its input is rendered at T (self-consistency); e in degrees, a = 0.1.
pub fn supervised_score(estimate: &Se3, re_estimate: &Se3) -> f64 {
    let e = crate::metrics::extrinsic_error(re_estimate, estimate);
    (-(0.1 * e.e_r_deg + e.e_t_m)).exp()
}

/// The self-supervised score: `exp(-L_CD)`.
pub fn self_supervised_score(chamfer: f64) -> f64 {
    (-chamfer).exp()
}

/// How the kept estimates are weighted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Weighting {
    /// w_j = s_j / Σ s.
    Score,
    Uniform,
}

/// Per-axis spread of the kept estimates around the mean (weighted standard deviations):
/// yaw, pitch, roll in degrees (camera axes), x, y, z in metres.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Spread {
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
}

impl Spread {
    /// Rotation about x, y, z (roll, pitch, yaw), degrees: the wire's `*_rotation_deg` order.
    pub fn rotation_xyz_deg(&self) -> [f64; 3] {
        [self.roll_deg, self.pitch_deg, self.yaw_deg]
    }

    /// Translation along x, y, z, metres.
    pub fn translation_xyz_m(&self) -> [f64; 3] {
        [self.x_m, self.y_m, self.z_m]
    }

    pub fn max_rotation_deg(&self) -> f64 {
        self.yaw_deg.max(self.pitch_deg).max(self.roll_deg)
    }
    pub fn max_translation_m(&self) -> f64 {
        self.x_m.max(self.y_m).max(self.z_m)
    }

    /// How far two estimates of one extrinsic are apart, per axis: the ZYX Euler angles of
    /// `a b^-1` (camera axes: roll about z, yaw about y, pitch about x) and the camera-frame
    /// translation difference, as absolute values.
    pub fn between(a: &Se3, b: &Se3) -> Self {
        let d = Se3::from_parts(a.rotation() * b.rotation().inverse(), Vector3::zeros()).euler_zyx_deg();
        let t = a.translation() - b.translation();
        Self {
            yaw_deg: d[1].abs(),
            pitch_deg: d[2].abs(),
            roll_deg: d[0].abs(),
            x_m: t.x.abs(),
            y_m: t.y.abs(),
            z_m: t.z.abs(),
        }
    }

    /// The larger of two spreads, axis by axis.
    pub fn max(self, o: Self) -> Self {
        Self {
            yaw_deg: self.yaw_deg.max(o.yaw_deg),
            pitch_deg: self.pitch_deg.max(o.pitch_deg),
            roll_deg: self.roll_deg.max(o.roll_deg),
            x_m: self.x_m.max(o.x_m),
            y_m: self.y_m.max(o.y_m),
            z_m: self.z_m.max(o.z_m),
        }
    }
}

/// The averaged extrinsic.
#[derive(Debug, Clone, PartialEq)]
pub struct Averaged {
    pub camera_from_lidar: Se3,
    /// Indices of the kept estimates, best first.
    pub kept: Vec<usize>,
    pub weights: Vec<f64>,
    pub spread: Spread,
}

/// Weighted average rotation of unit quaternions: the eigenvector of the largest eigenvalue
/// of `Σ w_i q_i q_i^T`, normalised, with w >= 0. Insensitive to each q's sign.
pub fn quaternion_average(rotations: &[UnitQuaternion<f64>], weights: &[f64]) -> Option<UnitQuaternion<f64>> {
    if rotations.is_empty() || rotations.len() != weights.len() {
        return None;
    }
    let mut c = Matrix4::<f64>::zeros();
    for (q, &w) in rotations.iter().zip(weights) {
        let v = Vector4::new(q.w, q.i, q.j, q.k);
        c += w * v * v.transpose();
    }
    let eig = SymmetricEigen::new(c);
    let (imax, _) =
        eig.eigenvalues.iter().enumerate().fold((0, f64::NEG_INFINITY), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
    let v = eig.eigenvectors.column(imax);
    let s = if v[0] < 0.0 { -1.0 } else { 1.0 };
    let q = nalgebra::Quaternion::new(s * v[0], s * v[1], s * v[2], s * v[3]);
    (q.norm() > 1e-12).then(|| UnitQuaternion::from_quaternion(q))
}

/// Keeps the best `ceil(keep_fraction * n)` estimates by score and averages them.
pub fn average(estimates: &[FrameEstimate], keep_fraction: f64, weighting: Weighting) -> Option<Averaged> {
    if estimates.is_empty() {
        return None;
    }
    let mut order: Vec<usize> = (0..estimates.len()).collect();
    order.sort_by(|&a, &b| estimates[b].score.total_cmp(&estimates[a].score).then(a.cmp(&b)));
    let k = ((keep_fraction.clamp(1e-9, 1.0) * estimates.len() as f64).ceil() as usize).clamp(1, estimates.len());
    let kept: Vec<usize> = order[..k].to_vec();
    let raw: Vec<f64> = kept
        .iter()
        .map(|&i| match weighting {
            Weighting::Score => estimates[i].score.max(0.0),
            Weighting::Uniform => 1.0,
        })
        .collect();
    let total: f64 = raw.iter().sum();
    let weights: Vec<f64> = if total > 0.0 { raw.iter().map(|w| w / total).collect() } else { vec![1.0 / k as f64; k] };
    let t: Vector3<f64> =
        kept.iter().zip(&weights).map(|(&i, w)| *w * estimates[i].camera_from_lidar.translation()).sum();
    let rots: Vec<UnitQuaternion<f64>> = kept.iter().map(|&i| estimates[i].camera_from_lidar.rotation()).collect();
    let q = quaternion_average(&rots, &weights)?;
    let mean = Se3::from_parts(q, t);
    let mut acc = [0.0f64; 6];
    for (&i, w) in kept.iter().zip(&weights) {
        let e = crate::metrics::extrinsic_error(&estimates[i].camera_from_lidar, &mean);
        for (a, v) in acc.iter_mut().zip([e.yaw_deg, e.pitch_deg, e.roll_deg, e.x_m, e.y_m, e.z_m]) {
            *a += w * v * v;
        }
    }
    let s = acc.map(f64::sqrt);
    Some(Averaged {
        camera_from_lidar: mean,
        kept,
        weights,
        spread: Spread { yaw_deg: s[0], pitch_deg: s[1], roll_deg: s[2], x_m: s[3], y_m: s[4], z_m: s[5] },
    })
}

/// Whether a result may be published, and why not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    Converged,
    NotEnoughFrames,
    SpreadTooLarge,
    DepthTooPoor,
    DegenerateScene,
    FailedIndependentCheck,
    /// The learned path (SB*) and the geometric one (the pose estimator) found rotations
    /// farther apart than their spreads allow (`pe-sb-star` in the stream).
    PathsDisagree,
}

/// Thresholds of the verdict.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VerdictLimits {
    pub min_frames: usize,
    pub max_spread_deg: f64,
    pub max_spread_m: f64,
    /// Largest acceptable depth-quality score (robust DAR held-out AbsRel).
    pub max_depth_abs_rel: f64,
}

impl Default for VerdictLimits {
    fn default() -> Self {
        Self { min_frames: 5, max_spread_deg: 0.5, max_spread_m: 0.05, max_depth_abs_rel: 0.25 }
    }
}

/// What the verdict looks at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerdictInputs {
    pub frames_used: usize,
    pub spread: Spread,
    /// Median depth-quality score of the frames (lower is better).
    pub depth_abs_rel: f64,
    /// Median LiDAR points in the camera's view per frame.
    pub points_in_view: usize,
    /// The independent check's score at the final extrinsic minus at the initial one
    /// (higher = better aligned).
    pub check_gain: f64,
    /// The same for MI on the same frames (NaN: not measured). A result whose edge score is
    /// within [`EDGE_CHECK_TIE`] below the start's passes when MI rose: the polish maximises
    /// both checks together, and on an axis where the edge score is flat and off the truth it
    /// gives a little of it up for MI.
    pub mi_gain: f64,
    /// Whether the result has a new translation. When it does not (the edge check did not
    /// support the estimator's translation), the translation spread of the per-frame
    /// estimates says nothing about the published result and is not held against it.
    pub translation_published: bool,
}

/// An edge-score fall smaller than this is a tie that MI decides ([`VerdictInputs::mi_gain`]):
/// the check's own noise between windows of one stream (`stages::CHECK_NOISE`).
pub const EDGE_CHECK_TIE: f64 = 0.001;

/// The verdict and a reason a user can act on.
pub fn decide(inputs: &VerdictInputs, limits: &VerdictLimits) -> (Verdict, String) {
    if inputs.points_in_view < 500 {
        return (
            Verdict::DegenerateScene,
            format!("only {} LiDAR points land in the camera's view per frame (need 500): check the initial extrinsic and that the sensors overlap", inputs.points_in_view),
        );
    }
    if inputs.frames_used < limits.min_frames {
        return (
            Verdict::NotEnoughFrames,
            format!("{} usable frames, need {}: drive on and keep collecting", inputs.frames_used, limits.min_frames),
        );
    }
    if inputs.depth_abs_rel.is_nan() || inputs.depth_abs_rel > limits.max_depth_abs_rel {
        return (
            Verdict::DepthTooPoor,
            format!(
                "the camera depth agrees with the LiDAR only to AbsRel {:.2} (limit {:.2}): the depth model is too weak for this scene",
                inputs.depth_abs_rel, limits.max_depth_abs_rel
            ),
        );
    }
    // Before the spread: on a scene with nothing to verify against (a blank wall), the
    // estimates wander along the unconstrained directions, and "drive on to structure" is
    // what the user can act on, not "wait for the spread".
    if !inputs.check_gain.is_finite() {
        return (
            Verdict::DegenerateScene,
            "the depth-free check found no LiDAR range discontinuities landing on image edges (a blank wall, an empty road, a textureless view): nothing to verify a result against; drive on to a scene with structure".into(),
        );
    }
    let s = &inputs.spread;
    let translation_spread = if inputs.translation_published { s.max_translation_m() } else { 0.0 };
    if s.max_rotation_deg() > limits.max_spread_deg || translation_spread > limits.max_spread_m {
        return (
            Verdict::SpreadTooLarge,
            format!(
                "the kept estimates disagree by up to {:.2}° / {:.3} m (limits {:.2}° / {:.3} m): not a trustworthy result yet",
                s.max_rotation_deg(),
                s.max_translation_m(),
                limits.max_spread_deg,
                limits.max_spread_m
            ),
        );
    }
    let tie_won_by_mi = inputs.check_gain > -EDGE_CHECK_TIE && inputs.mi_gain > 0.0;
    if inputs.check_gain < 0.0 && !tie_won_by_mi {
        return (
            Verdict::FailedIndependentCheck,
            format!("the result aligns LiDAR edges with image edges worse than the initial guess did (change {:.4}): not published", inputs.check_gain),
        );
    }
    let reason = if inputs.translation_published {
        format!(
            "{} frames agree within {:.2}° / {:.3} m",
            inputs.frames_used,
            s.max_rotation_deg(),
            s.max_translation_m()
        )
    } else {
        format!(
            "{} frames agree on the rotation within {:.2}°; the translation is returned as given",
            inputs.frames_used,
            s.max_rotation_deg()
        )
    };
    (Verdict::Converged, reason)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(rotvec: [f64; 3], t: [f64; 3], score: f64) -> FrameEstimate {
        FrameEstimate { camera_from_lidar: Se3::from_rotation_vector(Vector3::from(rotvec), Vector3::from(t)), score }
    }

    #[test]
    fn identical_estimates_average_to_themselves_with_zero_spread() {
        let e = est([0.1, -0.2, 0.3], [0.5, 0.1, -0.2], 0.7);
        let a = average(&[e, e, e], 1.0, Weighting::Score).unwrap();
        assert!((a.camera_from_lidar.to_matrix4() - e.camera_from_lidar.to_matrix4()).abs().max() < 1e-12);
        assert!(a.spread.max_rotation_deg() < 1e-6 && a.spread.max_translation_m() < 1e-12);
    }

    /// Two rotations about one axis by ±θ, equal weights: the mean is the identity, exactly.
    #[test]
    fn two_rotations_have_their_midpoint_as_mean() {
        let a = average(
            &[est([0.0, 0.3, 0.0], [1.0, 0.0, 0.0], 1.0), est([0.0, -0.3, 0.0], [3.0, 0.0, 0.0], 1.0)],
            1.0,
            Weighting::Uniform,
        )
        .unwrap();
        assert!(a.camera_from_lidar.angle_deg() < 1e-9);
        assert!((a.camera_from_lidar.translation().x - 2.0).abs() < 1e-12);
        // Spread: each is 0.3 rad = 17.19° from the mean, about the camera y axis = yaw.
        assert!((a.spread.yaw_deg - 0.3f64.to_degrees()).abs() < 1e-6, "{:?}", a.spread);
        assert!((a.spread.x_m - 1.0).abs() < 1e-12);
    }

    /// q and -q are the same rotation: a naive component mean would cancel them.
    #[test]
    fn sign_flipped_quaternions_do_not_cancel() {
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(0.2, 0.1, -0.4));
        let flipped = UnitQuaternion::new_unchecked(-q.into_inner());
        let m = quaternion_average(&[q, flipped, q], &[1.0, 1.0, 1.0]).unwrap();
        assert!(m.angle_to(&q) < 1e-9);
        assert!(m.w >= 0.0);
    }

    /// Weights: a zero-weight estimate has no influence; a dominant one pulls the mean.
    #[test]
    fn weights_and_top_x_selection() {
        let good = est([0.0, 0.0, 0.01], [0.0, 0.0, 0.0], 0.9);
        let bad = est([0.0, 0.0, 0.5], [1.0, 0.0, 0.0], 0.1);
        let m = quaternion_average(&[good.camera_from_lidar.rotation(), bad.camera_from_lidar.rotation()], &[1.0, 0.0])
            .unwrap();
        assert!(m.angle_to(&good.camera_from_lidar.rotation()) < 1e-9);
        // Top 30 % of 10 estimates keeps 3: the three best scores.
        let mut v: Vec<FrameEstimate> =
            (0..10).map(|i| est([0.0, 0.0, 0.01 * i as f64], [0.0; 3], 1.0 - 0.05 * i as f64)).collect();
        v.swap(0, 9);
        let a = average(&v, 0.3, Weighting::Score).unwrap();
        let mut kept = a.kept.clone();
        kept.sort();
        assert_eq!(kept, vec![1, 2, 9]);
        assert!((a.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(a.weights[0] > a.weights[2]);
    }

    #[test]
    fn scores_fall_with_disagreement() {
        let t = Se3::from_euler_zyx_deg([-90.0, 0.0, -90.0], Vector3::new(0.0, -0.08, -0.27));
        assert!((supervised_score(&t, &t) - 1.0).abs() < 1e-12);
        let off = crate::geometry::Perturbation {
            yaw_deg: 1.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
            translation_m: [0.1, 0.0, 0.0],
        }
        .apply(&t);
        let s = supervised_score(&t, &off);
        assert!(s < 0.85 && s > 0.75, "{s}");
        assert!(self_supervised_score(0.5) > self_supervised_score(2.0));
    }

    #[test]
    fn verdicts_name_their_reason() {
        let ok = VerdictInputs {
            frames_used: 20,
            spread: Spread::default(),
            depth_abs_rel: 0.1,
            points_in_view: 5000,
            check_gain: 0.01,
            mi_gain: f64::NAN,
            translation_published: true,
        };
        let l = VerdictLimits::default();
        // An edge tie within EDGE_CHECK_TIE passes only when MI rose.
        let tie = VerdictInputs { check_gain: -0.0005, ..ok };
        assert_eq!(decide(&tie, &l).0, Verdict::FailedIndependentCheck);
        assert_eq!(decide(&VerdictInputs { mi_gain: 0.002, ..tie }, &l).0, Verdict::Converged);
        assert_eq!(decide(&VerdictInputs { mi_gain: -0.002, ..tie }, &l).0, Verdict::FailedIndependentCheck);
        assert_eq!(
            decide(&VerdictInputs { check_gain: -0.002, mi_gain: 0.01, ..ok }, &l).0,
            Verdict::FailedIndependentCheck
        );
        assert_eq!(decide(&ok, &l).0, Verdict::Converged);
        assert_eq!(decide(&VerdictInputs { points_in_view: 30, ..ok }, &l).0, Verdict::DegenerateScene);
        assert_eq!(decide(&VerdictInputs { frames_used: 2, ..ok }, &l).0, Verdict::NotEnoughFrames);
        assert_eq!(decide(&VerdictInputs { depth_abs_rel: 0.6, ..ok }, &l).0, Verdict::DepthTooPoor);
        assert_eq!(decide(&VerdictInputs { depth_abs_rel: f64::NAN, ..ok }, &l).0, Verdict::DepthTooPoor);
        let wide = Spread { yaw_deg: 2.0, ..Spread::default() };
        let (v, why) = decide(&VerdictInputs { spread: wide, ..ok }, &l);
        assert_eq!(v, Verdict::SpreadTooLarge);
        assert!(why.contains("2.00°"));
        assert_eq!(decide(&VerdictInputs { check_gain: -0.1, ..ok }, &l).0, Verdict::FailedIndependentCheck);
        // No edges to check against at all: the scene, not the result, is the problem.
        assert_eq!(decide(&VerdictInputs { check_gain: f64::NEG_INFINITY, ..ok }, &l).0, Verdict::DegenerateScene);
        // A translation spread blocks a result that moves the camera centre, not one that
        // keeps it (and says so).
        let loose = Spread { x_m: 0.2, ..Spread::default() };
        assert_eq!(decide(&VerdictInputs { spread: loose, ..ok }, &l).0, Verdict::SpreadTooLarge);
        let (v, why) = decide(&VerdictInputs { spread: loose, translation_published: false, ..ok }, &l);
        assert_eq!(v, Verdict::Converged);
        assert!(why.contains("translation is returned as given"), "{why}");
    }
}
