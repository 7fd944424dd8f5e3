//! What a calibration produced: the report every pathway writes (`calibrate`, `eval`, each
//! window of the stream), and the transform in every form a result file gives. Plain data:
//! the stages fill it, the command line and the runtime write it.

use crate::geometry::Se3;
use crate::pose::{Spread, Verdict};
use serde::Serialize;

/// A transform in every form a result file gives.
#[derive(Debug, Clone, Serialize)]
pub struct TransformOut {
    pub matrix: [[f64; 4]; 4],
    pub quaternion_wxyz: [f64; 4],
    pub translation_m: [f64; 3],
    /// ZYX Euler angles (a, b, c), R = Rz(a) Ry(b) Rx(c), degrees.
    pub euler_zyx_deg: [f64; 3],
}

impl From<&Se3> for TransformOut {
    fn from(t: &Se3) -> Self {
        let v = t.translation();
        Self {
            matrix: t.to_rows(),
            quaternion_wxyz: t.quaternion_wxyz(),
            translation_m: [v.x, v.y, v.z],
            euler_zyx_deg: t.euler_zyx_deg(),
        }
    }
}

/// What a calibration produced.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationReport {
    pub source: String,
    pub depth: String,
    pub camera_from_lidar: TransformOut,
    pub lidar_from_camera: TransformOut,
    pub initial_camera_from_lidar: TransformOut,
    pub verdict: Verdict,
    pub reason: String,
    pub spread: Spread,
    pub frames_used: usize,
    pub frames_skipped: usize,
    /// Median robust-DAR held-out AbsRel of the used frames.
    pub depth_quality_abs_rel: f64,
    pub edge_score_initial: f64,
    pub edge_score_final: f64,
    /// What the verdict held against zero: the edge score at the result minus at the baseline
    /// it was compared with (the initial guess, or the initial rotation about a new camera
    /// centre); `-inf` when there was nothing to score.
    pub check_gain: f64,
    pub mi_initial: f64,
    pub mi_final: f64,
    pub pe_loss_initial: f64,
    pub pe_loss_final: f64,
    /// Errors against the recording's reference, where it has one.
    pub error_vs_reference: Option<crate::metrics::ExtrinsicError>,
    pub initial_error_vs_reference: Option<crate::metrics::ExtrinsicError>,
    pub seconds: f64,
    /// Whether the camera centre moved (false: the estimator's translation was not supported
    /// by the edge check and the initial camera centre was kept).
    pub translation_updated: bool,
    /// The coarse rotation search (`--coarse`), when it ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coarse_search: Option<CoarseSearchReport>,
    #[serde(skip)]
    pub final_se3: Se3,
}

/// What the report says of the coarse search.
#[derive(Debug, Clone, Serialize)]
pub struct CoarseSearchReport {
    /// Where the search put the rotation (translation as given), and the window started.
    pub found: TransformOut,
    pub frames: usize,
    pub hypotheses: usize,
    /// MI at the initial guess and at the search's result; the best distinct optimum.
    pub mi_initial: f64,
    pub mi_found: f64,
    pub mi_runner_up: f64,
    pub runner_up_deg: f64,
    /// The edge-alignment score on the search's frames at the initial guess, the search's
    /// result and the final result.
    pub edge_score_initial: f64,
    pub edge_score_found: f64,
    pub edge_score_final: f64,
    pub seconds: f64,
    #[serde(skip)]
    pub found_se3: Se3,
}
