//! The infer stage: the frame's camera depth cloud Q, the metric depth back-projected and
//! subsampled (METHOD §7). The learned evaluation module (issue 5) plugs in here: it will add
//! a supervised per-frame estimate to [`FrameCloud`].

use super::{MetricDepth, Reject, Seq, Stage};
use crate::geometry::{backproject_depth, PinholeCamera};
use ipc_schemas::PointXYZI;

#[derive(Debug, Clone, Copy, PartialEq)]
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
    pub metric: &'a MetricDepth,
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
        let (cam, m) = (input.camera, input.metric);
        if m.width != cam.width || m.height != cam.height {
            return Err(Reject::BadInput(format!(
                "metric depth is {}x{} but the camera is {}x{}",
                m.width, m.height, cam.width, cam.height
            )));
        }
        let cloud = match &m.metres {
            Err(why) => Err(why.clone()),
            Ok(metres) => {
                let mut q = Vec::new();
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
            points_in_view: m.points_in_view,
            heldout_abs_rel: m.heldout_abs_rel,
            cloud,
        }))
    }
}
