//! `dar-eval`: depth metrics of DAR against the baselines over a recording.
//!
//! Per frame: the depth network gives d^C; LiDAR pixels are split by a checkerboard — the
//! "white" half gives anchors (projected at the extrinsic under test), the "black" half,
//! projected at the reference, is the ground truth. Methods: (a) least-squares scale+shift
//! in disparity, (b) median scaling, (c) paper-exact DAR, (d) robust DAR. Conditions: at the
//! reference extrinsic, and at a seeded perturbation 2*[±5°, ±0.5 m] (two draws within
//! [±5°, ±0.5 m] composed, as the double-sided test setting).

use crate::dar::{
    collect_anchors, fit_dar, fit_disparity_lsq, fit_median_scale, fit_robust, Anchor, DarConfig, DepthMapping,
};
use crate::depth::RelativeDepth;
use crate::geometry::{project_zbuffer, sample_perturbation, PerturbRange, PinholeCamera, Se3, ZBuffer};
use crate::metrics::{mean_depth_metrics, DepthMetrics, DepthMetricsAcc};
use ipc_schemas::PointXYZI;
use rand::SeedableRng;
use serde::Serialize;
use std::time::Instant;

/// The methods compared, in table order.
pub const METHODS: [&str; 4] = ["affine", "median", "dar", "dar_robust"];

/// Mean metrics of one method plus its cost.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct MethodResult {
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub rmse_log: f64,
    pub mae: f64,
    pub delta1: f64,
    pub delta2: f64,
    pub delta3: f64,
    /// Fit plus applying the map to the whole image, milliseconds per frame.
    pub ms_per_frame: f64,
    /// Frames where the method could not fit (degenerate), not counted in the means.
    pub failed_frames: usize,
}

/// Results per method for one condition.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ConditionResult {
    pub affine: MethodResult,
    pub median: MethodResult,
    pub dar: MethodResult,
    pub dar_robust: MethodResult,
}

impl ConditionResult {
    pub fn get(&self, name: &str) -> &MethodResult {
        match name {
            "affine" => &self.affine,
            "median" => &self.median,
            "dar" => &self.dar,
            _ => &self.dar_robust,
        }
    }
}

/// Per-frame AbsRel, for looking at the spread.
#[derive(Debug, Clone, Serialize)]
pub struct FrameRow {
    pub frame: String,
    pub at_reference_abs_rel: [f64; 4],
    pub perturbed_abs_rel: [f64; 4],
    pub robust_choice: Option<crate::dar::RobustChoice>,
    pub robust_quality: f64,
}

/// The whole report, as written by `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct DarEvalReport {
    pub frames: usize,
    pub source: String,
    pub depth: String,
    pub seed: u64,
    pub perturbation: String,
    pub at_reference: ConditionResult,
    pub perturbed: ConditionResult,
    pub depth_ms_per_frame: f64,
    pub per_frame: Vec<FrameRow>,
}

/// Accumulates one method over frames.
#[derive(Default)]
struct MethodAcc {
    metrics: Vec<DepthMetrics>,
    ms: Vec<f64>,
    failed: usize,
}

impl MethodAcc {
    fn finish(&self) -> MethodResult {
        let m = mean_depth_metrics(&self.metrics);
        MethodResult {
            abs_rel: m.abs_rel,
            sq_rel: m.sq_rel,
            rmse: m.rmse,
            rmse_log: m.rmse_log,
            mae: m.mae,
            delta1: m.delta1,
            delta2: m.delta2,
            delta3: m.delta3,
            ms_per_frame: if self.ms.is_empty() { 0.0 } else { self.ms.iter().sum::<f64>() / self.ms.len() as f64 },
            failed_frames: self.failed,
        }
    }
}

/// Reusable per-frame state.
pub struct DarEvaluator {
    pub config: DarConfig,
    truth: ZBuffer,
    init: ZBuffer,
    anchors: Vec<Anchor>,
    metric: Vec<f32>,
    acc: [[MethodAcc; 4]; 2],
    rows: Vec<FrameRow>,
}

/// Checkerboard split: anchors from "white" pixels, truth on "black" ones.
fn is_anchor_pixel(pixel: u32, width: u32) -> bool {
    let (u, v) = (pixel % width, pixel / width);
    (u + v) % 2 == 0
}

impl DarEvaluator {
    pub fn new(config: DarConfig) -> Self {
        Self {
            config,
            truth: ZBuffer::new(1, 1),
            init: ZBuffer::new(1, 1),
            anchors: Vec::new(),
            metric: Vec::new(),
            acc: Default::default(),
            rows: Vec::new(),
        }
    }

    /// Evaluates one frame: `points` in the LiDAR frame, `relative` the d^C map of the
    /// undistorted image seen through `camera`, `reference` the true extrinsic and
    /// `perturbed` the extrinsic of the perturbed condition.
    pub fn add_frame(
        &mut self,
        name: &str,
        points: &[PointXYZI],
        relative: &RelativeDepth,
        camera: &PinholeCamera,
        reference: &Se3,
        perturbed: &Se3,
    ) {
        project_zbuffer(points, reference, camera, &mut self.truth);
        let width = camera.width;
        let mut abs = [[f64::NAN; 4]; 2];
        let mut robust_choice = None;
        let mut robust_quality = f64::INFINITY;
        for (ci, t_init) in [reference, perturbed].into_iter().enumerate() {
            project_zbuffer(points, t_init, camera, &mut self.init);
            collect_anchors(&relative.values, &self.init, |p| is_anchor_pixel(p, width), &mut self.anchors);
            for (mi, _) in METHODS.iter().enumerate() {
                let start = Instant::now();
                let mapping: Option<DepthMapping> = match mi {
                    0 => fit_disparity_lsq(&self.anchors).ok(),
                    1 => fit_median_scale(&self.anchors).ok(),
                    2 => fit_dar(&self.anchors, &self.config).mapping,
                    _ => {
                        let r = fit_robust(&self.anchors, &self.config);
                        if ci == 0 {
                            robust_choice = r.choice;
                            robust_quality = r.heldout_abs_rel;
                        }
                        r.mapping
                    }
                };
                let acc = &mut self.acc[ci][mi];
                let Some(mapping) = mapping else {
                    acc.failed += 1;
                    continue;
                };
                self.metric.resize(relative.values.len(), 0.0);
                mapping.apply(&relative.values, &mut self.metric);
                acc.ms.push(start.elapsed().as_secs_f64() * 1e3);
                let mut m = DepthMetricsAcc::default();
                for (pix, d, _) in self.truth.iter_filled() {
                    if !is_anchor_pixel(pix as u32, width) {
                        m.add(f64::from(self.metric[pix]), f64::from(d));
                    }
                }
                let m = m.finish();
                abs[ci][mi] = m.abs_rel;
                acc.metrics.push(m);
            }
        }
        self.rows.push(FrameRow {
            frame: name.to_string(),
            at_reference_abs_rel: abs[0],
            perturbed_abs_rel: abs[1],
            robust_choice,
            robust_quality,
        });
    }

    pub fn finish(&self) -> (ConditionResult, ConditionResult, Vec<FrameRow>) {
        let cond = |c: usize| ConditionResult {
            affine: self.acc[c][0].finish(),
            median: self.acc[c][1].finish(),
            dar: self.acc[c][2].finish(),
            dar_robust: self.acc[c][3].finish(),
        };
        (cond(0), cond(1), self.rows.clone())
    }
}

/// The perturbed extrinsic for frame `index`: two draws within `range` composed, seeded by
/// (seed, index) so a frame's draw does not depend on how many frames run.
pub fn perturbed_extrinsic(reference: &Se3, range: PerturbRange, seed: u64, index: usize) -> Se3 {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1_000_003).wrapping_add(index as u64));
    let a = sample_perturbation(&mut rng, range).to_se3();
    let b = sample_perturbation(&mut rng, range).to_se3();
    b * a * *reference
}

/// The table `dar-eval` prints.
pub fn format_table(report: &DarEvalReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "dar-eval: {} frames of {}, depth {} ({:.0} ms/frame), perturbed = {}\n",
        report.frames, report.source, report.depth, report.depth_ms_per_frame, report.perturbation
    ));
    for (title, c) in
        [("at the reference extrinsic", &report.at_reference), ("at perturbed extrinsics", &report.perturbed)]
    {
        s.push_str(&format!("\n{title}\n"));
        s.push_str(&format!(
            "{:<11} {:>7} {:>7} {:>7} {:>8} {:>7} {:>6} {:>6} {:>6} {:>8} {:>6}\n",
            "method", "AbsRel", "SqRel", "RMSE", "RMSElog", "MAE", "d1", "d2", "d3", "ms/frame", "failed"
        ));
        for name in METHODS {
            let m = c.get(name);
            s.push_str(&format!(
                "{:<11} {:>7.3} {:>7.3} {:>7.3} {:>8.3} {:>7.3} {:>6.3} {:>6.3} {:>6.3} {:>8.2} {:>6}\n",
                name,
                m.abs_rel,
                m.sq_rel,
                m.rmse,
                m.rmse_log,
                m.mae,
                m.delta1,
                m.delta2,
                m.delta3,
                m.ms_per_frame,
                m.failed_frames
            ));
        }
    }
    s
}
