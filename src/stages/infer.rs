//! The infer stage: the frame's camera depth cloud Q, the metric depth back-projected and
//! subsampled (METHOD §7). The learned evaluation module is meant to plug in here, adding a
//! supervised per-frame estimate to [`FrameCloud`]; today it runs only in `calibrate` and `eval`.

use super::{Reject, Seq, Stage};
use crate::geometry::{backproject_depth, PinholeCamera};
use ipc_schemas::PointXYZI;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InferConfig {
    /// The camera depth cloud takes every `q_stride`-th pixel in both directions.
    pub q_stride: usize,
    /// Camera depth farther than this is left out of Q, metres.
    pub max_depth_m: f32,
}

pub struct InferStage {
    pub config: InferConfig,
}

pub struct InferInput<'a> {
    pub seq: Seq,
    pub camera: &'a PinholeCamera,
    /// Metric depth (row-major, the camera's size), or why the frame has none.
    pub metres: Result<&'a [f32], &'a str>,
    pub points_in_view: usize,
    pub heldout_abs_rel: f64,
}

impl<'a> InferInput<'a> {
    /// The infer input of a refine output.
    pub fn of(m: &'a super::MetricDepth, camera: &'a PinholeCamera) -> Self {
        Self {
            seq: m.seq,
            camera,
            metres: m.metres.as_deref().map_err(String::as_str),
            points_in_view: m.points_in_view,
            heldout_abs_rel: m.heldout_abs_rel,
        }
    }
}

/// One frame's camera depth cloud (camera frame, metres; intensity 0), or why it has none.
#[derive(Debug, Clone)]
pub struct FrameCloud {
    pub seq: Seq,
    pub points_in_view: usize,
    pub heldout_abs_rel: f64,
    pub cloud: Result<Vec<PointXYZI>, String>,
}

impl InferStage {
    pub fn new(config: InferConfig) -> Self {
        Self { config }
    }
}

impl Stage for InferStage {
    type In<'a> = InferInput<'a>;
    type Out = FrameCloud;

    fn name(&self) -> &'static str {
        "infer"
    }

    fn process(&mut self, input: InferInput<'_>) -> Result<Option<FrameCloud>, Reject> {
        let cam = input.camera;
        if let Ok(m) = input.metres {
            if m.len() != cam.width as usize * cam.height as usize {
                return Err(Reject::BadInput(format!(
                    "metric depth has {} values but the camera is {}x{}",
                    m.len(),
                    cam.width,
                    cam.height
                )));
            }
        }
        let cloud = match input.metres {
            Err(why) => Err(why.to_string()),
            Ok(metres) => {
                // One allocation per frame: the cloud is this frame's output (sized for every
                // sampled pixel; tests/alloc.rs counts it).
                let stride = self.config.q_stride.max(1);
                let sampled = (cam.width as usize).div_ceil(stride) * (cam.height as usize).div_ceil(stride);
                let mut q = Vec::with_capacity(sampled);
                backproject_depth(metres, cam, self.config.q_stride, &mut q);
                let max = self.config.max_depth_m;
                q.retain(|p| p.z < max);
                if q.is_empty() {
                    Err(format!("no camera depth closer than {max} m"))
                } else {
                    Ok(q)
                }
            }
        };
        Ok(Some(FrameCloud {
            seq: input.seq,
            points_in_view: input.points_in_view,
            heldout_abs_rel: input.heldout_abs_rel,
            cloud,
        }))
    }
}
