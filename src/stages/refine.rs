//! The refine stage: robust DAR (docs/method.md §3) turns the relative depth into metric depth with
//! the LiDAR points projected at the current extrinsic as anchors.

use super::{Reject, Seq, Stage};
use crate::dar::{collect_anchors, fit_robust_with, Anchor, DarConfig, DarScratch, RobustChoice};
use crate::geometry::{project_zbuffer, PinholeCamera, Se3, ZBuffer};
use ipc_schemas::PointXYZI;

pub struct RefineStage {
    pub config: DarConfig,
    zb: ZBuffer,
    anchors: Vec<Anchor>,
    scratch: DarScratch,
}

pub struct RefineInput<'a> {
    pub seq: Seq,
    /// The scan, in the LiDAR frame.
    pub points: &'a [PointXYZI],
    /// The undistorted camera the relative depth was computed on (its size is the map's).
    pub camera: &'a PinholeCamera,
    /// d^C, row-major, `camera.width * camera.height` values.
    pub relative: &'a [f32],
    /// The current estimate (the initial guess until a result is fed back).
    pub camera_from_lidar: Se3,
}

/// The refine stage's output. A frame whose depth could not be made metric still reports how
/// many LiDAR points landed in view (the verdict needs it).
#[derive(Debug, Clone)]
pub struct MetricDepth {
    pub seq: Seq,
    pub width: u32,
    pub height: u32,
    /// Metres per pixel, row-major; or why the frame has no metric depth.
    pub metres: Result<Vec<f32>, String>,
    /// Robust DAR's held-out AbsRel (the frame's depth-quality score; infinity when unfitted).
    pub heldout_abs_rel: f64,
    pub choice: Option<RobustChoice>,
    pub anchors: usize,
    /// LiDAR points that landed in the image at the current extrinsic.
    pub points_in_view: usize,
}

impl RefineStage {
    pub fn new(config: DarConfig) -> Self {
        Self { config, zb: ZBuffer::new(1, 1), anchors: Vec::new(), scratch: DarScratch::default() }
    }
}

impl Default for RefineStage {
    fn default() -> Self {
        Self::new(DarConfig::default())
    }
}

impl Stage for RefineStage {
    type In<'a> = RefineInput<'a>;
    type Out = MetricDepth;

    fn name(&self) -> &'static str {
        "refine"
    }

    fn process(&mut self, input: RefineInput<'_>) -> Result<Option<MetricDepth>, Reject> {
        let (cam, rel) = (input.camera, input.relative);
        if rel.len() != cam.width as usize * cam.height as usize {
            return Err(Reject::BadInput(format!(
                "relative depth has {} values but the camera is {}x{}: the depth stage ran on another image size",
                rel.len(),
                cam.width,
                cam.height
            )));
        }
        if let Some(i) = input.points.iter().position(|p| !p.is_finite()) {
            return Err(Reject::BadInput(format!("scan point {i} is not finite (NaN or infinite coordinate)")));
        }
        let landed = project_zbuffer(input.points, &input.camera_from_lidar, cam, &mut self.zb);
        collect_anchors(rel, &self.zb, |_| true, &mut self.anchors);
        let fit = fit_robust_with(&self.anchors, &self.config, &mut self.scratch);
        let metres = match &fit.mapping {
            Some(mapping) => {
                // One allocation: this frame's output (tests/alloc.rs counts it).
                let mut out = Vec::with_capacity(rel.len());
                mapping.apply_into(rel, &mut out);
                Ok(out)
            }
            None => Err(fit.reason.map_or("DAR could not fit a depth mapping".to_string(), |r| {
                format!("DAR could not fit a depth mapping: {}", r.describe())
            })),
        };
        Ok(Some(MetricDepth {
            seq: input.seq,
            width: cam.width,
            height: cam.height,
            metres,
            heldout_abs_rel: fit.heldout_abs_rel,
            choice: fit.choice,
            anchors: self.anchors.len(),
            points_in_view: landed,
        }))
    }
}
