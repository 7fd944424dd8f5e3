//! One calibration over a window of frames: depth -> robust DAR -> camera depth cloud ->
//! pose estimator over the window -> per-frame refinements -> top-x averaging -> the
//! depth-free checks at the initial and final extrinsic -> verdict (METHOD §2-§8).

use crate::dar::{collect_anchors, fit_robust, DarConfig};
use crate::depth::{DepthSource, RelativeDepth};
use crate::geometry::{backproject_depth, project_zbuffer, Se3, ZBuffer};
use crate::pose::{
    average, chamfer, coarse_rotation_search, decide, edge_score, estimate, mutual_information, points_in_view,
    self_supervised_score, CameraCloud, CheckFrame, FrameEstimate, PeConfig, PeFrame, Spread, Verdict, VerdictInputs,
    VerdictLimits, Weighting,
};
use crate::sources::Source;
use serde::Serialize;

/// Options of a calibration run.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateOptions {
    /// Every `lidar_stride`-th LiDAR point goes into the pose estimator.
    pub lidar_stride: usize,
    /// The camera depth cloud takes every `q_stride`-th pixel in both directions.
    pub q_stride: usize,
    pub pe: PeConfig,
    /// Search a rotation grid (±30° yaw, ±6° pitch/roll) before the estimator.
    pub coarse_search: bool,
    pub keep_fraction: f64,
    pub limits: VerdictLimits,
    /// The edge score must rise by more than this for a moved camera centre to be published.
    pub translation_check_margin: f64,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self {
            lidar_stride: 3,
            q_stride: 4,
            pe: PeConfig { truncate_m: Some(0.5), translation_prior: 0.0, ..Default::default() },
            coarse_search: false,
            keep_fraction: 0.3,
            limits: VerdictLimits::default(),
            translation_check_margin: 0.0005,
        }
    }
}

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
    #[serde(skip)]
    pub final_se3: Se3,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Calibrates over `frames` of `source` from `init`. `on_frame` is called after each frame
/// is prepared (for a progress bar).
pub fn calibrate(
    source: &dyn Source,
    frames: &[usize],
    init: &Se3,
    depth: &mut DepthSource,
    opts: &CalibrateOptions,
    mut on_frame: impl FnMut(usize),
) -> anyhow::Result<CalibrationReport> {
    let start = std::time::Instant::now();
    let mut pe_frames = Vec::new();
    let mut checks = Vec::new();
    let mut qualities = Vec::new();
    let mut in_view = Vec::new();
    let mut skipped = 0;
    let mut reference = None;
    let (mut rel, mut zb, mut anchors, mut metric, mut q) =
        (RelativeDepth::default(), ZBuffer::new(1, 1), Vec::new(), Vec::new(), Vec::new());
    for &i in frames {
        let frame = source.frame(i)?;
        reference = reference.or(frame.reference.as_ref().map(|r| r.camera_from_lidar));
        let (camera, image, truth) = frame.undistorted().map_err(anyhow::Error::msg)?;
        depth.relative_depth(i, &image, truth.as_ref(), &mut rel)?;
        let landed = project_zbuffer(&frame.points, init, &camera, &mut zb);
        in_view.push(landed as f64);
        collect_anchors(&rel.values, &zb, |_| true, &mut anchors);
        let fit = fit_robust(&anchors, &DarConfig::default());
        on_frame(i);
        let Some(mapping) = fit.mapping else {
            skipped += 1;
            continue;
        };
        qualities.push(fit.heldout_abs_rel);
        metric.resize(rel.values.len(), 0.0);
        mapping.apply(&rel.values, &mut metric);
        backproject_depth(&metric, &camera, opts.q_stride, &mut q);
        let pts: Vec<[f32; 3]> = q.iter().filter(|p| p.z < opts.pe.max_depth_m).map(|p| [p.x, p.y, p.z]).collect();
        let Some(cloud) = CameraCloud::new(pts) else {
            skipped += 1;
            continue;
        };
        checks.push(CheckFrame::new(&frame.points, &image, &camera));
        pe_frames.push(PeFrame {
            lidar: frame.points.iter().step_by(opts.lidar_stride.max(1)).copied().collect(),
            cloud,
            camera,
        });
    }
    let t_init = init.translation();
    let start_pose = if opts.coarse_search && !pe_frames.is_empty() {
        let yaw: Vec<f64> = (-10..=10).map(|k| 3.0 * f64::from(k)).collect();
        let small = [-6.0, -3.0, 0.0, 3.0, 6.0];
        coarse_rotation_search(&pe_frames, init, &opts.pe, &yaw, &small, &small)
    } else {
        *init
    };
    let window = if pe_frames.is_empty() { None } else { Some(estimate(&pe_frames, &start_pose, &opts.pe)) };
    // Per-frame refinements from the window's result, scored by exp(-L_CD).
    let mut estimates = Vec::new();
    let mut buf = Vec::new();
    if let Some(w) = &window {
        let per_frame = PeConfig { max_iterations: 8, ..opts.pe };
        for f in &pe_frames {
            let one = std::slice::from_ref(f);
            let r = estimate(one, &w.camera_from_lidar, &per_frame);
            points_in_view(&f.lidar, &r.camera_from_lidar, &f.camera, opts.pe.max_depth_m, &mut buf);
            if let Some(c) = chamfer(&buf, &f.cloud, opts.pe.alpha, opts.pe.beta, opts.pe.truncate_m) {
                estimates
                    .push(FrameEstimate { camera_from_lidar: r.camera_from_lidar, score: self_supervised_score(c) });
            }
        }
    }
    let averaged = average(&estimates, opts.keep_fraction, Weighting::Score);
    let estimated = averaged.as_ref().map_or(*init, |a| a.camera_from_lidar);
    // Translation is what the Chamfer estimator gets wrong (issue 4 note): publish a moved
    // camera centre only if the depth-free edge check prefers it to the same rotation with
    // the initial camera centre; otherwise keep the initial centre.
    let init_centre = -(init.rotation().inverse() * init.translation());
    let rotation_only = Se3::from_parts(estimated.rotation(), -(estimated.rotation() * init_centre));
    let translation_updated = match (edge_score(&checks, &estimated), edge_score(&checks, &rotation_only)) {
        (Some(full), Some(rot)) => full > rot + opts.translation_check_margin,
        _ => false,
    };
    let final_se3 = if translation_updated { estimated } else { rotation_only };
    let spread = averaged.as_ref().map(|a| a.spread).unwrap_or_default();
    let edge_i = edge_score(&checks, init).unwrap_or(f64::NAN);
    let edge_f = edge_score(&checks, &final_se3).unwrap_or(f64::NAN);
    let inputs = VerdictInputs {
        frames_used: estimates.len(),
        spread,
        depth_abs_rel: median(qualities.clone()),
        points_in_view: median(in_view) as usize,
        check_gain: if edge_i.is_finite() && edge_f.is_finite() { edge_f - edge_i } else { f64::NEG_INFINITY },
    };
    let (mut verdict, mut reason) = decide(&inputs, &opts.limits);
    if averaged.is_none() && verdict == Verdict::Converged {
        (verdict, reason) = (Verdict::DegenerateScene, "no frame gave a usable camera depth cloud".into());
    }
    let _ = t_init;
    Ok(CalibrationReport {
        source: source.describe(),
        depth: depth.id(),
        camera_from_lidar: (&final_se3).into(),
        lidar_from_camera: (&final_se3.inverse()).into(),
        initial_camera_from_lidar: init.into(),
        verdict,
        reason,
        spread,
        frames_used: estimates.len(),
        frames_skipped: skipped,
        depth_quality_abs_rel: inputs.depth_abs_rel,
        edge_score_initial: edge_i,
        edge_score_final: edge_f,
        mi_initial: mutual_information(&checks, init).unwrap_or(f64::NAN),
        mi_final: mutual_information(&checks, &final_se3).unwrap_or(f64::NAN),
        pe_loss_initial: window.map_or(f64::NAN, |w| w.loss_initial),
        pe_loss_final: window.map_or(f64::NAN, |w| w.loss_final),
        error_vs_reference: reference.map(|r| crate::metrics::extrinsic_error(&final_se3, &r)),
        initial_error_vs_reference: reference.map(|r| crate::metrics::extrinsic_error(init, &r)),
        seconds: start.elapsed().as_secs_f64(),
        translation_updated,
        final_se3,
    })
}
