//! The infer stage: the frame's camera depth cloud Q (the metric depth back-projected,
//! subsampled) with its k-d tree, the subsampled LiDAR points for the pose estimator, and the
//! depth-free check data (edge map, grey levels). The learned evaluation module (issue 5)
//! plugs in here: it will add a supervised per-frame estimate to [`FrameFeatures`].

use super::{MetricDepth, Reject, Seq, Stage};
use crate::geometry::{backproject_depth, PinholeCamera};
use crate::pose::{CameraCloud, CheckFrame, PeFrame};
use image::RgbImage;
use ipc_schemas::PointXYZI;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InferConfig {
    /// Every `lidar_stride`-th LiDAR point goes into the pose estimator.
    pub lidar_stride: usize,
    /// The camera depth cloud takes every `q_stride`-th pixel in both directions.
    pub q_stride: usize,
    /// Camera depth farther than this is left out of Q, metres.
    pub max_depth_m: f32,
}

pub struct InferStage {
    pub config: InferConfig,
    q: Vec<PointXYZI>,
}

pub struct InferInput<'a> {
    pub seq: Seq,
    pub points: &'a [PointXYZI],
    pub camera: &'a PinholeCamera,
    pub image: &'a RgbImage,
    pub metric: &'a MetricDepth,
}

/// What the average stage needs of one frame.
pub struct FrameFeatures {
    pub seq: Seq,
    pub points_in_view: usize,
    pub heldout_abs_rel: f64,
    /// The pose-estimator and check data, or why this frame cannot be used.
    pub usable: Result<(PeFrame, CheckFrame), String>,
}

impl InferStage {
    pub fn new(config: InferConfig) -> Self {
        Self { config, q: Vec::new() }
    }
}

impl Stage for InferStage {
    type In<'a> = InferInput<'a>;
    type Out = FrameFeatures;

    fn name(&self) -> &'static str {
        "infer"
    }

    fn process(&mut self, input: InferInput<'_>) -> Result<Option<FrameFeatures>, Reject> {
        let (cam, m) = (input.camera, input.metric);
        if m.width != cam.width || m.height != cam.height {
            return Err(Reject::BadInput(format!(
                "metric depth is {}x{} but the camera is {}x{}",
                m.width, m.height, cam.width, cam.height
            )));
        }
        if input.image.width() != cam.width || input.image.height() != cam.height {
            return Err(Reject::BadInput(format!(
                "image is {}x{} but the camera is {}x{}",
                input.image.width(),
                input.image.height(),
                cam.width,
                cam.height
            )));
        }
        let usable = match &m.metres {
            Err(why) => Err(why.clone()),
            Ok(metres) => {
                backproject_depth(metres, cam, self.config.q_stride, &mut self.q);
                let max = self.config.max_depth_m;
                let pts: Vec<[f32; 3]> = self.q.iter().filter(|p| p.z < max).map(|p| [p.x, p.y, p.z]).collect();
                match CameraCloud::new(pts) {
                    None => Err(format!("no camera depth closer than {max} m")),
                    Some(cloud) => Ok((
                        PeFrame {
                            lidar: input.points.iter().step_by(self.config.lidar_stride.max(1)).copied().collect(),
                            cloud,
                            camera: *cam,
                        },
                        CheckFrame::new(input.points, input.image, cam),
                    )),
                }
            }
        };
        Ok(Some(FrameFeatures {
            seq: input.seq,
            points_in_view: m.points_in_view,
            heldout_abs_rel: m.heldout_abs_rel,
            usable,
        }))
    }
}
