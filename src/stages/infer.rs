//! The infer stage: the frame's camera depth cloud Q, the metric depth back-projected and
//! subsampled (docs/method.md §7), and, with a learned evaluation module loaded, the module's
//! per-frame estimate at the current extrinsic and its self-consistency score (docs/method.md §6, §8),
//! which the average stage's SB* and PE+SB* take.

use super::{InferConfig, Reject, Seq, Stage};
use crate::geometry::{backproject_depth, camera_cloud, PinholeCamera, Se3};
use crate::sb::{EvalModule, SbOptions, SbTranslation};
use ipc_schemas::PointXYZI;

pub struct InferStage {
    pub config: InferConfig,
    learned: Option<Learned>,
}

/// The learned module as the infer stage runs it, with its own camera depth cloud buffer (the
/// module reads Q as it was trained on: `EvalModule::camera_cloud`).
struct Learned {
    module: EvalModule,
    iterations: usize,
    translation: SbTranslation,
    q: Vec<PointXYZI>,
    /// The last camera the module was checked against, and the answer.
    fits: Option<(PinholeCamera, Result<(), String>)>,
}

/// One frame's learned estimate: SB's T* = ΔT * T_at from the extrinsic `at` it was rendered
/// at, its self-consistency score (1: the module asks for no further correction at T*), and
/// the module's time on the frame (rendering, network, score).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnedEstimate {
    pub at: Se3,
    pub estimate: Se3,
    pub score: f64,
    pub seconds: f64,
}

pub struct InferInput<'a> {
    pub seq: Seq,
    pub camera: &'a PinholeCamera,
    /// Metric depth (row-major, the camera's size), or why the frame has none.
    pub metres: Result<&'a [f32], &'a str>,
    pub points_in_view: usize,
    pub heldout_abs_rel: f64,
    /// The frame's scan (LiDAR frame), for the learned module's LiDAR depth projection.
    pub scan: &'a [PointXYZI],
    /// The extrinsic the learned module evaluates the frame at (the currently published one).
    pub at: Se3,
}

impl<'a> InferInput<'a> {
    /// The infer input of a refine output, for the frame's `scan` at extrinsic `at`.
    pub fn of(m: &'a super::MetricDepth, camera: &'a PinholeCamera, scan: &'a [PointXYZI], at: Se3) -> Self {
        Self {
            seq: m.seq,
            camera,
            metres: m.metres.as_deref().map_err(String::as_str),
            points_in_view: m.points_in_view,
            heldout_abs_rel: m.heldout_abs_rel,
            scan,
            at,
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
    /// The learned module's estimate, or why the frame has none; None without a module.
    pub learned: Option<Result<LearnedEstimate, String>>,
}

impl InferStage {
    pub fn new(config: InferConfig) -> Self {
        Self { config, learned: None }
    }

    /// The stage with the learned module: each frame also gets SB's estimate (`sb.iterations`
    /// rounds, `sb.translation`'s rule) and its self-consistency score.
    pub fn with_module(config: InferConfig, module: EvalModule, sb: &SbOptions) -> Self {
        let learned = Learned {
            module,
            iterations: sb.iterations.max(1),
            translation: sb.translation,
            q: Vec::new(),
            fits: None,
        };
        Self { config, learned: Some(learned) }
    }

    /// The loaded module, if any.
    pub fn module(&self) -> Option<&EvalModule> {
        self.learned.as_ref().map(|l| &l.module)
    }
}

impl Learned {
    /// SB on one frame with metric depth `metres` (the real camera `cam`'s) at `at`.
    fn estimate(
        &mut self,
        metres: &[f32],
        cam: &PinholeCamera,
        scan: &[PointXYZI],
        at: &Se3,
    ) -> Result<LearnedEstimate, String> {
        let t = std::time::Instant::now();
        let fits = match &self.fits {
            Some((c, fits)) if c == cam => fits.clone(),
            _ => {
                let fits = self.module.fits_camera(cam);
                self.fits = Some((*cam, fits.clone()));
                fits
            }
        };
        fits?;
        if scan.is_empty() {
            return Err("no LiDAR points for the learned module".into());
        }
        camera_cloud(metres, cam, &self.module.camera_cloud, &mut self.q);
        if self.q.is_empty() {
            return Err("no camera depth for the learned module".into());
        }
        let m = &mut self.module;
        let estimate = m
            .estimate(scan, &self.q, at, self.iterations, self.translation, 0)
            .map_err(|e| format!("learned module: {e}"))?;
        let score = m.self_consistency(scan, &self.q, &estimate).map_err(|e| format!("learned module: {e}"))?;
        Ok(LearnedEstimate { at: *at, estimate, score, seconds: t.elapsed().as_secs_f64() })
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
        let learned = self.learned.as_mut().map(|l| match input.metres {
            Err(why) => Err(why.to_string()),
            Ok(metres) => l.estimate(metres, cam, input.scan, &input.at),
        });
        Ok(Some(FrameCloud {
            seq: input.seq,
            points_in_view: input.points_in_view,
            heldout_abs_rel: input.heldout_abs_rel,
            cloud,
            learned,
        }))
    }
}
