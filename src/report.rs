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
    /// The learned path of a stream window (a learned module loaded in the infer stage).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub learned: Option<LearnedReport>,
    #[serde(skip)]
    pub final_se3: Se3,
}

/// A stream window's two paths: the learned module's (SB*, the average of its per-frame
/// estimates) and the geometric one (the pose estimator, with L_eva' pulling towards SB* on
/// `pe-sb-star`), how far apart they are, and which one the window published.
#[derive(Debug, Clone, Serialize)]
pub struct LearnedReport {
    /// The window's pathway (`pe`, `sb-star` or `pe-sb-star`).
    pub pathway: crate::sb::Pathway,
    /// The learned module's file (or `shipped:...`).
    pub module: String,
    /// Frames of the window with a learned estimate, and frames the module refused (and the
    /// last reason).
    pub frames_estimated: usize,
    pub frames_refused: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_refusal: Option<String>,
    /// The module's median time per frame (rendering, network, self-consistency score), ms.
    pub sb_ms_per_frame: f64,
    /// SB*'s estimate and the spread of its kept estimates (None: fewer than two estimates).
    pub sb_star: Option<TransformOut>,
    pub sb_star_spread: Spread,
    pub sb_star_kept: usize,
    pub sb_star_error_vs_reference: Option<crate::metrics::ExtrinsicError>,
    /// The geometric path's estimate (None on `sb-star`).
    pub geometric: Option<TransformOut>,
    /// |SB* - geometric| per axis, and what the window allowed (from the two spreads).
    pub disagreement: Option<Spread>,
    pub allowed: Option<Spread>,
    /// Which path's estimate the window's result is (`pe-sb-star`, `pe`, `sb-star`), and why.
    pub published: String,
    pub why: String,
    #[serde(skip)]
    pub sb_star_se3: Option<Se3>,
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
