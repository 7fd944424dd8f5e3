//! The learned pathways over a window of a recording, offline (`calibrate` and `eval`): SB and
//! SB* ([`calibrate_sb`]), PE+SB* ([`calibrate_pe_sb_star`]) and SB*'s report. The stream runs
//! the same module per frame in the infer stage and the same window rules in the average stage.

use crate::geometry::Se3;
use crate::pose::{average, Averaged, FrameEstimate, Weighting};
use crate::sb::{EvalModule, SbOptions};

/// What SB or SB* found over a window.
pub struct SbReport {
    pub estimate: Se3,
    /// Each frame's SB estimate and its self-consistency score.
    pub per_frame: Vec<FrameEstimate>,
    /// The averaged estimates' indices and per-axis spread (SB*), or None for one frame.
    pub averaged: Option<Averaged>,
    /// Frames the front stages could not prepare (no camera depth).
    pub skipped: usize,
    pub seconds: f64,
    /// The recording's reference extrinsic, where it has one (from the first frame).
    pub reference: Option<Se3>,
    /// The depth-free check frames of the window ([`crate::calibrate::check_frame_indices`]),
    /// built while the frames were loaded, for [`crate::calibrate::edge_check`].
    pub checks: Vec<crate::pose::CheckFrame>,
}

/// SB over `frames` of `source` from `init`: each frame's camera depth refined at `init` (the
/// front stages, as in the pipeline), then the module per frame with `sb.iterations` rounds.
/// With one frame the result is that frame's (SB); with more, the top `sb.keep_fraction` by
/// self-consistency averaged (SB*). With `sb.passes` > 1 the window is run again from each
/// pass's result (the report is the last pass's, its time all of them).
pub fn calibrate_sb(
    source: &dyn crate::sources::Source,
    frames: &[usize],
    init: &Se3,
    depth: &mut crate::depth::DepthSource,
    module: &mut EvalModule,
    sb: &SbOptions,
) -> anyhow::Result<SbReport> {
    let mut report = sb_pass(source, frames, init, depth, module, sb, 0)?;
    for pass in 1..sb.passes {
        let next = sb_pass(source, frames, &report.estimate, depth, module, sb, pass)?;
        report = SbReport { seconds: report.seconds + next.seconds, ..next };
    }
    Ok(report)
}

/// Pass `pass` (0-based) of [`calibrate_sb`], from `init`.
fn sb_pass(
    source: &dyn crate::sources::Source,
    frames: &[usize],
    init: &Se3,
    depth: &mut crate::depth::DepthSource,
    module: &mut EvalModule,
    sb: &SbOptions,
    pass: usize,
) -> anyhow::Result<SbReport> {
    use crate::calibrate::{check_frame_indices, front_stages, SensorFrame};
    use crate::stages::{DepthStage, InferStage, RefineStage};
    let (iterations, keep_fraction) = (sb.iterations, sb.keep_fraction);
    let start = std::time::Instant::now();
    let check_at = check_frame_indices(frames);
    let (mut checks, mut reference) = (Vec::new(), None);
    let mut depth = DepthStage::new(depth);
    let mut refine = RefineStage::new(crate::dar::DarConfig::default());
    let mut infer = InferStage::new(module.camera_cloud);
    let (mut per_frame, mut skipped) = (Vec::new(), 0);
    for &i in frames {
        let f = SensorFrame::load(source, i)?;
        reference = reference.or(f.reference);
        if check_at.contains(&i) {
            checks.push(crate::pose::CheckFrame::new(&f.points, &f.image, &f.camera));
        }
        let q = match front_stages(&f, init, &mut depth, &mut refine, &mut infer).map(|c| c.cloud) {
            Ok(Ok(q)) if !q.is_empty() => q,
            Ok(Ok(_)) => {
                tracing::warn!(frame = i, "no camera depth cloud: frame left out");
                skipped += 1;
                continue;
            }
            Ok(Err(why)) => {
                tracing::warn!(frame = i, "{why}: frame left out");
                skipped += 1;
                continue;
            }
            Err(e) => {
                tracing::warn!(frame = i, "{e}: frame left out");
                skipped += 1;
                continue;
            }
        };
        let t = module.estimate(&f.points, &q, init, iterations, sb.translation, pass)?;
        let score = if frames.len() > 1 { module.self_consistency(&f.points, &q, &t)? } else { 1.0 };
        per_frame.push(FrameEstimate { camera_from_lidar: t, score });
    }
    if per_frame.is_empty() {
        anyhow::bail!("no frame of the window had camera depth: nothing to evaluate");
    }
    let averaged = (per_frame.len() > 1).then(|| average(&per_frame, keep_fraction, Weighting::Score)).flatten();
    let estimate = averaged.as_ref().map_or(per_frame[0].camera_from_lidar, |a| a.camera_from_lidar);
    Ok(SbReport { estimate, per_frame, averaged, skipped, seconds: start.elapsed().as_secs_f64(), reference, checks })
}

/// What PE+SB* found: SB* over the window, then the pose estimator started at SB*'s result
/// with L_eva' pulling towards it (docs/method.md §7), with the estimator's checks and verdict.
pub struct PeSbStarReport {
    pub sb_star: SbReport,
    pub calibration: crate::calibrate::CalibrationReport,
}

/// PE+SB* over `frames` from `init`. `opts` are the pose estimator's; its `eva_prior` is set
/// here from SB*'s result and `sb.prior_weight`.
#[allow(clippy::too_many_arguments)]
pub fn calibrate_pe_sb_star(
    source: &dyn crate::sources::Source,
    frames: &[usize],
    init: &Se3,
    depth: &mut crate::depth::DepthSource,
    module: &mut EvalModule,
    sb: &SbOptions,
    opts: &crate::calibrate::CalibrateOptions,
    progress: impl FnMut(usize),
) -> anyhow::Result<PeSbStarReport> {
    // SB is trained within [±5°, ±0.5 m] of the truth. With `pe_first` the pose estimator runs
    // first (after the coarse search, when asked) and SB* starts at its result; otherwise, for
    // large errors, SB* starts at the coarse search's rotation.
    let first_opts = crate::calibrate::CalibrateOptions {
        candidates: crate::stages::TranslationCandidates { mi_rank: true, ..opts.candidates },
        ..*opts
    };
    let first = if sb.pe_first {
        Some(crate::calibrate::calibrate(source, frames, init, depth, &first_opts, |_| {})?)
    } else {
        None
    };
    let start = match &first {
        Some(pe) => Some(pe.final_se3),
        None if opts.coarse_search => crate::calibrate::coarse_rotation(source, frames, init)?,
        None => None,
    };
    let sb_star = calibrate_sb(source, frames, start.as_ref().unwrap_or(init), depth, module, sb)?;
    // The second estimator window starts at SB*'s estimate, and L_eva' pulls towards it (from
    // the first window's translation instead, kitti-right came out 0.344° / 0.161 m against
    // 0.281° / 0.139 m; models/EXPERIMENTS.md).
    let anchor = sb_star.estimate;
    let mut o = *opts;
    // SB* replaced the coarse rotation search; its 6-DoF MI translation search stays (SB*'s
    // translation is the start's, models/EXPERIMENTS.md "Session 22").
    o.mi_translation = opts.coarse_search || opts.mi_translation;
    o.coarse_search = false;
    o.polish = sb.polish;
    // With `pe_first` the window's check holds the result to where the first window started
    // (the coarse search's rotation, or the user's guess), not to the anchor: that sits near
    // the first window's polished result, an optimum of the edge score itself, which a better
    // result cannot beat (`WindowConfig::check_against`).
    o.check_against = first.as_ref().map(|pe| pe.coarse_search.as_ref().map_or(*init, |c| c.found_se3));
    // The second window's vote holds its translations, SB*'s among them, to the first
    // window's, which goes out when none wins: published unchecked, SB*'s made two real-KITTI
    // results 0.6-5.7 cm worse than the user's.
    o.given_translation = first.as_ref().map(|pe| pe.final_se3.translation());
    if o.given_translation.is_some() {
        o.candidates = crate::stages::TranslationCandidates::held_to_given();
    }
    o.pe.eva_prior = Some(crate::pose::EvaPrior {
        target: anchor,
        weight: sb.prior_weight,
        translation_weight: sb.prior_weight * sb.prior_translation,
    });
    let mut calibration = crate::calibrate::calibrate(source, frames, &anchor, depth, &o, progress)?;
    if first.as_ref().is_some_and(|pe| pe.translation_updated) && !calibration.translation_updated {
        // The camera centre did move from the user's: in the first window.
        calibration.translation_updated = true;
        calibration
            .reason
            .push_str("; the translation is the first pose-estimator window's, which its edge vote supported");
    }
    // The window started at the anchor, which the coarse search or SB* may have sent the
    // wrong way: the result must beat the user's guess (SB* is reported beside it).
    let init_score = crate::pose::edge_score(&sb_star.checks, init).unwrap_or(f64::NAN);
    crate::calibrate::hold_to_initial_guess(&mut calibration, &sb_star.checks, init, init_score, sb_star.reference);
    Ok(PeSbStarReport { sb_star, calibration })
}

/// The report of `--pathway sb-star`: SB*'s average, published by [`sb_star_verdict`]
/// (`edges`: the edge-alignment score at the initial guess and at SB*'s result).
pub fn sb_star_report(
    source: &str,
    depth: &crate::depth::DepthSource,
    first: &crate::sources::Frame,
    init: &Se3,
    sb: &SbReport,
    edges: (f64, f64),
) -> crate::calibrate::CalibrationReport {
    let spread = sb.averaged.as_ref().map(|a| a.spread).unwrap_or_default();
    let kept = sb.averaged.as_ref().map_or(0, |a| a.kept.len());
    let (verdict, reason) = crate::sb::sb_star_verdict(sb.per_frame.len(), kept, &spread, edges);
    let reference = first.reference.as_ref().map(|r| r.camera_from_lidar);
    crate::calibrate::CalibrationReport {
        source: source.to_string(),
        depth: depth.id(),
        camera_from_lidar: (&sb.estimate).into(),
        lidar_from_camera: (&sb.estimate.inverse()).into(),
        initial_camera_from_lidar: init.into(),
        verdict,
        reason,
        spread,
        frames_used: sb.per_frame.len(),
        frames_skipped: sb.skipped,
        depth_quality_abs_rel: f64::NAN,
        edge_score_initial: edges.0,
        edge_score_final: edges.1,
        check_gain: edges.1 - edges.0,
        mi_initial: f64::NAN,
        mi_final: f64::NAN,
        pe_loss_initial: f64::NAN,
        pe_loss_final: f64::NAN,
        error_vs_reference: reference.map(|r| crate::metrics::extrinsic_error(&sb.estimate, &r)),
        initial_error_vs_reference: reference.map(|r| crate::metrics::extrinsic_error(init, &r)),
        seconds: sb.seconds,
        translation_updated: true,
        coarse_search: None,
        learned: None,
        final_se3: sb.estimate,
    }
}
