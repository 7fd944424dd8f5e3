//! One calibration over a window of frames: depth -> robust DAR -> camera depth cloud ->
//! pose estimator over the window -> per-frame refinements -> top-x averaging -> the
//! depth-free checks at the initial and final extrinsic -> verdict (docs/method.md §2-§8).

use crate::dar::DarConfig;
use crate::depth::DepthSource;
use crate::geometry::{PinholeCamera, Se3};
use crate::pose::{
    edge_score, global_rotation_search, CheckFrame, GlobalSearch, PeConfig, SearchBox, Verdict, VerdictLimits,
};
use crate::sources::Source;
use crate::stages::{
    rgb_view, AverageInput, AverageStage, DepthInput, DepthStage, FrameCloud, InferConfig, InferInput, InferStage,
    RefineInput, RefineStage, Reject, Stage, WindowConfig,
};
use crate::synth::SyntheticTruth;
use image::RgbImage;
use ipc_schemas::PointXYZI;

pub use crate::report::{CalibrationReport, CoarseSearchReport, TransformOut};

/// Options of a calibration run.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateOptions {
    /// Every `lidar_stride`-th LiDAR point goes into the pose estimator.
    pub lidar_stride: usize,
    /// The camera depth cloud takes every `q_stride`-th pixel in both directions.
    pub q_stride: usize,
    pub pe: PeConfig,
    /// Search rotations by mutual information (±40° yaw, ±15° pitch/roll, `SearchBox`)
    /// before the depth stages; the window starts from the result.
    pub coarse_search: bool,
    pub keep_fraction: f64,
    pub limits: VerdictLimits,
    /// The edge score must rise by more than this for a moved camera centre to be published.
    pub translation_check_margin: f64,
    /// Polish the pose estimator's rotation by MI then the edge score (`WindowConfig::polish`;
    /// PE+SB* turns it off). With depth too poor for the estimator the polish is the whole
    /// rotation and runs either way.
    pub polish: bool,
    /// A 6-DoF MI search proposes a translation next to the estimator's (on with
    /// `coarse_search`; PE+SB* keeps it when its SB* replaces the coarse rotation search).
    pub mi_translation: bool,
    /// What the independent check holds the result against (`WindowConfig::check_against`;
    /// None: the window's start).
    pub check_against: Option<Se3>,
    /// The translation the window's vote holds candidates to, published when none wins it
    /// (`WindowConfig::given_translation`; None: the window start's).
    pub given_translation: Option<nalgebra::Vector3<f64>>,
    /// What competes in the window's translation vote (`WindowConfig::candidates`).
    pub candidates: crate::stages::TranslationCandidates,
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
            polish: true,
            mi_translation: false,
            check_against: None,
            given_translation: None,
            candidates: Default::default(),
        }
    }
}

impl CalibrateOptions {
    pub fn infer_config(&self) -> InferConfig {
        InferConfig { q_stride: self.q_stride, max_depth_m: self.pe.max_depth_m }
    }

    pub fn window_config(&self, frames: usize) -> WindowConfig {
        WindowConfig {
            frames,
            lidar_stride: self.lidar_stride,
            pe: self.pe,
            chamfer_grid: false,
            keep_fraction: self.keep_fraction,
            limits: self.limits,
            translation_check_margin: self.translation_check_margin,
            polish: self.polish,
            mi_translation: self.coarse_search || self.mi_translation,
            confirm_translation: false,
            check_against: self.check_against,
            given_translation: self.given_translation,
            candidates: self.candidates,
            pathway: crate::sb::Pathway::Pe,
            sb: crate::sb::SbOptions::default(),
        }
    }
}

/// A frame as the stages see it: the undistorted camera and image, the scan, and the
/// synthetic truth (for simulated depth).
pub struct SensorFrame {
    pub seq: u64,
    pub index: usize,
    pub points: Vec<PointXYZI>,
    pub image: RgbImage,
    pub camera: PinholeCamera,
    pub truth: Option<SyntheticTruth>,
    pub reference: Option<Se3>,
}

impl SensorFrame {
    /// Loads frame `index` of `source` and undistorts it.
    pub fn load(source: &dyn Source, index: usize) -> anyhow::Result<Self> {
        let frame = source.frame(index)?;
        let (camera, image, truth) = frame.undistorted().map_err(anyhow::Error::msg)?;
        Ok(Self {
            seq: index as u64,
            index,
            reference: frame.reference.as_ref().map(|r| r.camera_from_lidar),
            points: frame.points,
            image,
            camera,
            truth,
        })
    }
}

/// The front stages (depth -> refine -> infer) on one frame, on the calling thread.
pub fn front_stages(
    f: &SensorFrame,
    current: &Se3,
    depth: &mut DepthStage<impl std::borrow::BorrowMut<DepthSource>>,
    refine: &mut RefineStage,
    infer: &mut InferStage,
) -> Result<FrameCloud, Reject> {
    front_stages_timed(f, current, depth, refine, infer, &mut [std::time::Duration::ZERO; 3])
}

/// [`front_stages`], writing each stage's time into `times` (depth, refine, infer).
pub fn front_stages_timed(
    f: &SensorFrame,
    current: &Se3,
    depth: &mut DepthStage<impl std::borrow::BorrowMut<DepthSource>>,
    refine: &mut RefineStage,
    infer: &mut InferStage,
    times: &mut [std::time::Duration; 3],
) -> Result<FrameCloud, Reject> {
    let t = std::time::Instant::now();
    let rel = depth.process(f.depth_input())?.ok_or_else(|| Reject::Failed("stage produced no output".into()))?;
    times[0] = t.elapsed();
    let [_, after @ ..] = times;
    refine_and_infer(f, &rel.values, current, refine, infer, after)
}

/// The stages after the depth network: DAR with the scan at `current` on the relative depth
/// `relative` (the depth stage's output for `f`), then the camera depth cloud, writing each
/// stage's time into `times` (refine, infer). The dataset runs it once per pair on one frame's
/// depth, the DAR anchored where that pair starts.
pub fn refine_and_infer(
    f: &SensorFrame,
    relative: &[f32],
    current: &Se3,
    refine: &mut RefineStage,
    infer: &mut InferStage,
    times: &mut [std::time::Duration; 2],
) -> Result<FrameCloud, Reject> {
    let none = || Reject::Failed("stage produced no output".into());
    let t = std::time::Instant::now();
    let metric = refine
        .process(RefineInput {
            seq: f.seq,
            points: &f.points,
            camera: &f.camera,
            relative,
            camera_from_lidar: *current,
        })?
        .ok_or_else(none)?;
    times[0] = t.elapsed();
    let t = std::time::Instant::now();
    let cloud = infer.process(InferInput::of(&metric, &f.camera, &f.points, *current))?.ok_or_else(none);
    times[1] = t.elapsed();
    cloud
}

impl SensorFrame {
    /// The depth stage's input for this frame.
    pub fn depth_input(&self) -> DepthInput<'_> {
        DepthInput { seq: self.seq, index: self.index, image: rgb_view(&self.image), truth: self.truth.as_ref() }
    }

    /// The average stage's input for this frame with its camera depth cloud.
    pub fn average_input<'a>(&'a self, c: &'a FrameCloud) -> AverageInput<'a> {
        AverageInput {
            seq: self.seq,
            points_in_view: c.points_in_view,
            heldout_abs_rel: c.heldout_abs_rel,
            cloud: c.cloud.as_deref().map_err(String::as_str),
            points: &self.points,
            image: rgb_view(&self.image),
            camera: &self.camera,
            learned: c.learned.as_ref().map(|l| l.as_ref().copied().map_err(String::as_str)),
        }
    }
}

/// Calibrates over `frames` of `source` from `init`, running the stages one after another on
/// this thread (one window of all the frames). `on_frame` is called after each frame is
/// prepared (for a progress bar).
pub fn calibrate(
    source: &dyn Source,
    frames: &[usize],
    init: &Se3,
    depth: &mut DepthSource,
    opts: &CalibrateOptions,
    mut on_frame: impl FnMut(usize),
) -> anyhow::Result<CalibrationReport> {
    let id = depth.id();
    // The search's frames are loaded once: the window takes them as it reaches them.
    let mut loaded = Vec::new();
    let coarse = if opts.coarse_search { coarse_search(source, frames, init, &mut loaded)? } else { None };
    let start = coarse.as_ref().map_or(*init, |c| c.found);
    let mut depth = DepthStage::new(depth);
    let mut refine = RefineStage::new(DarConfig::default());
    let mut infer = InferStage::new(opts.infer_config());
    let mut avg = AverageStage::new(opts.window_config(frames.len()), start, source.describe(), id);
    for &i in frames {
        let f = match loaded.iter().position(|f: &SensorFrame| f.index == i) {
            Some(k) => loaded.swap_remove(k),
            None => SensorFrame::load(source, i)?,
        };
        avg.reference = avg.reference.or(f.reference);
        match front_stages(&f, &start, &mut depth, &mut refine, &mut infer).and_then(|c| avg.push(f.average_input(&c)))
        {
            Ok(()) => {}
            Err(Reject::Failed(why)) => anyhow::bail!("frame {i}: {why}"),
            Err(other) => {
                tracing::warn!(frame = i, "{other}");
                avg.skip();
            }
        }
        on_frame(i);
    }
    let mut report = avg.solve();
    if let Some(mut c) = coarse {
        // The window's checks compared the result with the search's rotation.
        c.edge_score_final = hold_to_initial_guess(&mut report, &c.frames, init, c.edge_score_initial, avg.reference);
        report.coarse_search = Some(c.summary());
    }
    Ok(report)
}

/// For a window that started somewhere other than the user's initial guess `init` (the coarse
/// search's rotation, SB*'s estimate): the report speaks of `init`, and a converged result
/// must also beat `init` on the edge score over `checks` (`init_score` there), or it is not
/// published. The window's own checks only compared the result with where it started, which
/// may itself be far off. Returns the result's edge score on `checks`.
pub fn hold_to_initial_guess(
    report: &mut CalibrationReport,
    checks: &[CheckFrame],
    init: &Se3,
    init_score: f64,
    reference: Option<Se3>,
) -> f64 {
    let final_score = edge_score(checks, &report.final_se3).unwrap_or(f64::NAN);
    report.initial_camera_from_lidar = init.into();
    report.initial_error_vs_reference = reference.map(|r| crate::metrics::extrinsic_error(init, &r));
    if report.verdict == Verdict::Converged && !beats_initial(init_score, final_score) {
        report.verdict = Verdict::FailedIndependentCheck;
        report.reason = format!(
            "the result lowers the edge-alignment score against the initial guess ({init_score:.4} -> {final_score:.4}) \
             on {} frames spread over the window: not published",
            checks.len()
        );
    }
    final_score
}

/// Whether a result scoring `final_score` on the edge score beats an initial guess scoring
/// `init_score`. A result the score cannot see (NaN: no edge point in view) beats nothing; an
/// initial guess it cannot see is beaten by any result it can.
fn beats_initial(init_score: f64, final_score: f64) -> bool {
    final_score.is_finite() && !(init_score.is_finite() && final_score <= init_score)
}

/// The coarse rotation search alone (what `--coarse` runs before the depth stages): the
/// rotation it found with `init`'s camera centre, or None when it found nothing better.
pub fn coarse_rotation(source: &dyn Source, frames: &[usize], init: &Se3) -> anyhow::Result<Option<Se3>> {
    Ok(coarse_search(source, frames, init, &mut Vec::new())?.map(|c| c.found))
}

/// The depth-free edge-alignment scores (higher = LiDAR edges on image edges) of `a` and of
/// `b` on `checks`: the independent check of a result that did not come from the pose
/// estimator (SB*, whose report carries the check frames of its window).
pub fn edge_check(checks: &[CheckFrame], a: &Se3, b: &Se3) -> (f64, f64) {
    (edge_score(checks, a).unwrap_or(f64::NAN), edge_score(checks, b).unwrap_or(f64::NAN))
}

/// The frames of `frames` the depth-free checks score: up to six, spread over the window.
pub fn check_frame_indices(frames: &[usize]) -> Vec<usize> {
    let n = frames.len().min(COARSE_SEARCH_FRAMES);
    (0..n).map(|k| frames[k * frames.len() / n]).collect()
}

/// Frames the coarse search scores, spread over the window.
const COARSE_SEARCH_FRAMES: usize = 6;

/// The coarse rotation search's frames and result.
struct CoarseRun {
    frames: Vec<CheckFrame>,
    found: Se3,
    search: GlobalSearch,
    edge_score_initial: f64,
    edge_score_found: f64,
    edge_score_final: f64,
    seconds: f64,
}

impl CoarseRun {
    fn summary(&self) -> CoarseSearchReport {
        CoarseSearchReport {
            found: (&self.found).into(),
            frames: self.frames.len(),
            hypotheses: self.search.hypotheses,
            mi_initial: self.search.initial_score,
            mi_found: self.search.score,
            mi_runner_up: self.search.runner_up_score,
            runner_up_deg: self.search.runner_up_deg,
            edge_score_initial: self.edge_score_initial,
            edge_score_found: self.edge_score_found,
            edge_score_final: self.edge_score_final,
            seconds: self.seconds,
            found_se3: self.found,
        }
    }
}

/// The global rotation search ([`global_rotation_search`]) on up to
/// [`COARSE_SEARCH_FRAMES`] frames spread over `frames`; None when it finds nothing to score
/// (the window then starts from `init`, and its own verdict says why it cannot calibrate).
/// The frames it loads go into `loaded`.
fn coarse_search(
    source: &dyn Source,
    frames: &[usize],
    init: &Se3,
    loaded: &mut Vec<SensorFrame>,
) -> anyhow::Result<Option<CoarseRun>> {
    let t = std::time::Instant::now();
    let mut checks = Vec::new();
    for i in check_frame_indices(frames) {
        let f = SensorFrame::load(source, i)?;
        checks.push(CheckFrame::new(&f.points, &f.image, &f.camera));
        loaded.push(f);
    }
    let Some(search) = global_rotation_search(&checks, init, SearchBox::default()) else {
        tracing::warn!("coarse rotation search: no rotation in the search box puts enough LiDAR points into the image");
        return Ok(None);
    };
    let found = search.camera_from_lidar;
    tracing::info!(
        mi_initial = search.initial_score,
        mi_found = search.score,
        turned_deg = found.rotation().angle_to(&init.rotation()).to_degrees(),
        "coarse rotation search"
    );
    Ok(Some(CoarseRun {
        edge_score_initial: edge_score(&checks, init).unwrap_or(f64::NAN),
        edge_score_found: edge_score(&checks, &found).unwrap_or(f64::NAN),
        edge_score_final: f64::NAN,
        frames: checks,
        found,
        search,
        seconds: t.elapsed().as_secs_f64(),
    }))
}

#[cfg(test)]
mod tests {
    use super::beats_initial;

    /// Catches a result published against an initial guess it does not beat (PE+SB* once
    /// published a 26° result whose window had only been compared with SB*'s estimate), and a
    /// result the edge score cannot see being taken as better.
    #[test]
    fn a_result_must_score_above_the_initial_guess() {
        assert!(beats_initial(0.049, 0.050));
        assert!(!beats_initial(0.049, 0.046), "lower than the initial guess");
        assert!(!beats_initial(0.049, 0.049), "no better than the initial guess");
        assert!(!beats_initial(0.049, f64::NAN), "the result cannot be scored");
        assert!(beats_initial(f64::NAN, 0.01), "the initial guess cannot be scored");
        assert!(!beats_initial(f64::NAN, f64::NAN));
    }
}
