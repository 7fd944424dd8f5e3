//! The window's intake: one frame at a time, the pose estimator's data (LiDAR subsample, Q
//! with its k-d tree) and the depth-free checks' (edge map, grey levels) kept, the rest
//! counted; and the window handed between a collecting and a solving thread.

use super::super::{Reject, RgbView, Seq};
use super::AverageStage;
use crate::geometry::PinholeCamera;
use crate::pose::{CheckFrame, PeFrame};
use ipc_schemas::PointXYZI;

/// One frame for the window: its camera depth cloud (from infer), the scan and the image.
pub struct AverageInput<'a> {
    pub seq: Seq,
    pub points_in_view: usize,
    pub heldout_abs_rel: f64,
    /// Q in the camera frame, or why the frame has none.
    pub cloud: Result<&'a [PointXYZI], &'a str>,
    pub points: &'a [PointXYZI],
    pub image: RgbView<'a>,
    pub camera: &'a PinholeCamera,
    /// The learned module's estimate for the frame, or why it has none; None without a module.
    pub learned: Option<Result<crate::stages::LearnedEstimate, &'a str>>,
}

/// One window's collected frames: the stage's own window, and what moves from a collecting
/// to a solving thread ([`AverageStage::take_window`]).
#[derive(Clone)]
pub struct Window {
    pub(super) frames: Vec<(PeFrame, CheckFrame)>,
    pub(super) qualities: Vec<f64>,
    pub(super) in_view: Vec<f64>,
    pub(super) skipped: usize,
    pub(super) seen: usize,
    pub(super) started: std::time::Instant,
    /// The learned module's per-frame estimates (SB, scored by self-consistency), their times,
    /// and the frames it refused.
    pub(super) learned: Vec<crate::pose::FrameEstimate>,
    /// The translations the learned estimates were rendered at.
    pub(super) learned_at: Vec<nalgebra::Vector3<f64>>,
    pub(super) learned_seconds: Vec<f64>,
    pub(super) learned_refused: usize,
    pub(super) learned_refusal: Option<String>,
}

impl Window {
    pub(super) fn new() -> Self {
        Self {
            frames: Vec::new(),
            qualities: Vec::new(),
            in_view: Vec::new(),
            skipped: 0,
            seen: 0,
            started: std::time::Instant::now(),
            learned: Vec::new(),
            learned_at: Vec::new(),
            learned_seconds: Vec::new(),
            learned_refused: 0,
            learned_refusal: None,
        }
    }
}

impl AverageStage {
    /// Frames collected in the current window (usable or skipped).
    pub fn pending(&self) -> usize {
        self.window.seen
    }

    /// Hands the collected window over (to a solver on another thread) and starts a new one.
    pub fn take_window(&mut self) -> Window {
        std::mem::replace(&mut self.window, Window::new())
    }

    /// Takes a window collected elsewhere ([`AverageStage::take_window`]) as this stage's
    /// current one, to [`AverageStage::solve`] it here.
    pub fn put_window(&mut self, w: Window) {
        self.window = w;
    }

    /// Counts a frame that a stage rejected before it got here.
    pub fn skip(&mut self) {
        self.window.seen += 1;
        self.window.skipped += 1;
    }

    /// Adds a frame to the window: the pose estimator's data (LiDAR subsample, Q with its
    /// k-d tree) and the depth-free check data (edge map, grey levels).
    pub fn push(&mut self, f: AverageInput<'_>) -> Result<(), Reject> {
        if f.image.width() != f.camera.width || f.image.height() != f.camera.height {
            return Err(Reject::BadInput(format!(
                "image is {}x{} but the camera is {}x{}",
                f.image.width(),
                f.image.height(),
                f.camera.width,
                f.camera.height
            )));
        }
        self.window.seen += 1;
        self.window.in_view.push(f.points_in_view as f64);
        match f.learned {
            Some(Ok(l)) => {
                self.window.learned.push(crate::pose::FrameEstimate { camera_from_lidar: l.estimate, score: l.score });
                self.window.learned_at.push(l.at.translation());
                self.window.learned_seconds.push(l.seconds);
            }
            Some(Err(why)) => {
                self.window.learned_refused += 1;
                self.window.learned_refusal = Some(why.to_string());
            }
            None => {}
        }
        let frame = f.cloud.map_err(str::to_string).and_then(|q| {
            PeFrame::new(f.points, q, *f.camera, self.config.lidar_stride)
                .ok_or_else(|| "empty camera depth cloud".to_string())
        });
        match frame {
            Ok(frame) => {
                self.window.qualities.push(f.heldout_abs_rel);
                let check = CheckFrame::new(f.points, &f.image, f.camera);
                self.window.frames.push((frame, check));
            }
            Err(why) => {
                tracing::debug!(seq = f.seq, %why, "frame skipped");
                self.window.skipped += 1;
            }
        }
        Ok(())
    }
}
