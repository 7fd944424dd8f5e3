//! The average stage: collects a window of frames, then runs the window pose estimator
//! (docs/method.md §7), the per-frame refinements from its result scored by exp(-L_CD), top-x
//! averaging (docs/method.md §8), the depth-free checks at the initial and final extrinsic, and the
//! verdict. After each window its result becomes the current estimate (fed back upstream).

use super::{Reject, Stage};
use crate::geometry::Se3;
use crate::pose::Spread;
use crate::pose::{
    average, coarse_rotation_search, decide, edge_score, estimate_window, mutual_information, CheckFrame, PeConfig,
    PeFrame, Verdict, VerdictInputs, VerdictLimits, Weighting,
};
use crate::report::{CalibrationReport, LearnedReport};
use crate::sb::{Pathway, SbOptions};

mod consensus;
mod converged;
mod intake;
mod learned;
mod polish;
mod publish;
mod translation;

use consensus::consensus_step;
pub use consensus::{translation_consensus, Consensus, MiHistory, MI_AGREE_M, MI_HISTORY, MI_MIN_AGREEING, MI_MOVE_M};
pub use converged::{window_state, ConvergedWindows, WindowState, CHECK_NOISE};
pub use intake::{AverageInput, Window};
pub use learned::{paths_agreement, PATHS_AGREE_FLOOR_DEG, PATHS_AGREE_SIGMAS, PATHS_COMPARE_WITHIN_M};
use polish::polish_rotation;
pub use publish::{learned_evaluation_point, state_name, Published, WindowPublisher, LEARNED_CHAIN_MAX};
pub use translation::TranslationCandidates;
use translation::{MiSearch, Vote};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowConfig {
    /// Frames per window (each window ends in a published result).
    pub frames: usize,
    /// Every `lidar_stride`-th LiDAR point goes into the pose estimator.
    pub lidar_stride: usize,
    pub pe: PeConfig,
    /// Search a rotation grid by the Chamfer loss (±30° yaw, ±6° pitch/roll) before the
    /// estimator, every window: the stream's `--coarse-search`. `calibrate --coarse` runs the
    /// MI search (`pose::global_rotation_search`) before the window instead.
    pub chamfer_grid: bool,
    pub keep_fraction: f64,
    pub limits: VerdictLimits,
    /// The edge score must rise by more than this for a moved camera centre to be published.
    pub translation_check_margin: f64,
    /// Polish the Chamfer estimate's rotation by MI then the edge score (see `solve`). Off for
    /// PE+SB*, whose estimate balances L_CD against L_eva' (the polish sees neither). With depth
    /// too poor for the estimator the polish is the whole rotation and runs either way.
    pub polish: bool,
    /// Large-error runs (`--coarse`): a 6-DoF MI search from the estimate proposes a second
    /// translation next to the Chamfer estimator's; the edge vote decides between them. With
    /// the translation 0.3-0.6 m off and kept, the rotation that fits best is off by ~1° with
    /// it (eval, BENCHMARKS.md).
    pub mi_translation: bool,
    /// Streaming (one window after another): a new translation is published only when the
    /// next window's estimate, from the same starting point, also passes the vote and lands
    /// within [`TRANSLATION_CONFIRM_M`] of it. Off for a single window (`calibrate`).
    pub confirm_translation: bool,
    /// The pose the independent check holds the result against (its edge score must rise
    /// from there); None: the window's start. PE+SB* starts the window at SB*'s estimate, and
    /// holds the result to where SB* started instead: the edge score's own optimum sits
    /// ~0.3° off on synthetic rigs (the polish's bias), so a start already near it cannot be
    /// beaten by a better result.
    pub check_against: Option<Se3>,
    /// The translation the vote holds candidates to, published when none wins it (None: the
    /// window start's). PE+SB* starts its second window at SB*'s estimate, whose translation
    /// no check has seen, and gives the first window's; SB*'s is then one more candidate.
    pub given_translation: Option<nalgebra::Vector3<f64>>,
    /// What competes in the vote besides the Chamfer estimate and the MI searches' results.
    pub candidates: TranslationCandidates,
    /// How the window is solved ([`AverageStage::solve`]): the pose estimator alone, SB* over
    /// the frames' learned estimates, or PE+SB*. The learned pathways fall back to the
    /// estimator alone in a window with fewer than two learned estimates.
    pub pathway: Pathway,
    /// The learned pathways' SB* and L_eva' options (`keep_fraction`, `prior_weight`,
    /// `prior_translation`, `polish`).
    pub sb: SbOptions,
}

impl WindowConfig {
    /// As the stream's average stage decides (`dstcalib average` without
    /// `--single-window-translation` / `--no-mi-translation`): translations from the MI
    /// consensus over windows ([`translation_consensus`]).
    pub fn streaming(self) -> Self {
        Self { mi_translation: true, confirm_translation: true, ..self }
    }
}

/// The stream's two 6-DoF MI searches a window score every k-th point in scan order, at most
/// this many per frame (a 120k-point HDL-64 sweep: every third). The candidates they return
/// are then ranked by MI over all points.
pub const MI_SEARCH_POINTS: usize = 40_000;

/// Two windows' translations confirm each other when they are this close, metres.
pub const TRANSLATION_CONFIRM_M: f64 = 0.02;

pub struct AverageStage {
    pub config: WindowConfig,
    /// The estimate the window starts from: the initial guess, then each window's result.
    pub current: Se3,
    /// The stream's initial guess (what `pe-sb-star`'s second window must beat on the edge
    /// score, as `calibrate`'s must beat the user's guess); [`AverageStage::new`]'s `init`.
    pub start: Se3,
    /// The recording's reference extrinsic, if any (for the report's errors only).
    pub reference: Option<Se3>,
    /// For the report: the source and the depth model.
    pub source: String,
    pub depth: String,
    /// For the report: the learned module's name, when one runs upstream.
    pub module: Option<String>,
    window: Window,
    /// A translation one window voted for, awaiting the next window's confirmation.
    translation_candidate: Option<nalgebra::Vector3<f64>>,
    /// Streaming with `mi_translation`: the last windows' MI translations, oldest first.
    mi_history: MiHistory,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

impl AverageStage {
    pub fn new(config: WindowConfig, init: Se3, source: String, depth: String) -> Self {
        Self {
            config,
            current: init,
            start: init,
            reference: None,
            source,
            depth,
            module: None,
            window: Window::new(),
            translation_candidate: None,
            mi_history: MiHistory::default(),
        }
    }

    /// The last windows' MI translations (streaming with `mi_translation`; kept in the
    /// checkpoint).
    pub fn mi_history(&self) -> &[nalgebra::Vector3<f64>] {
        self.mi_history.entries()
    }

    /// Restores the MI translations from a checkpoint (at most [`MI_HISTORY`], the newest).
    pub fn set_mi_history(&mut self, h: Vec<nalgebra::Vector3<f64>>) {
        self.mi_history = MiHistory::from_entries(h);
    }

    /// The translation one window voted for, awaiting the next window's confirmation (kept
    /// in the checkpoint).
    pub fn translation_candidate(&self) -> Option<nalgebra::Vector3<f64>> {
        self.translation_candidate
    }

    /// Restores a candidate from a checkpoint.
    pub fn set_translation_candidate(&mut self, t: Option<nalgebra::Vector3<f64>>) {
        self.translation_candidate = t;
    }

    /// Solves the collected window from `self.current`, empties the window, and makes the
    /// result the current estimate if it converged.
    ///
    /// Two pathways. With usable camera depth (median DAR held-out AbsRel within the limit):
    /// the window pose estimator, per-frame refinements scored by exp(-L_CD), top-x averaging,
    /// then the rotation polish by the depth-free checks. With depth too poor for the
    /// estimator (the shared PyDNet on KITTI): no Chamfer step; the rotation comes from the
    /// checks alone; the spread is the disagreement of the polish on the even and on the odd
    /// frames, and of the polish from the initial guess turned ±0.75°. Either way a translation the edge check does not support is returned as
    /// given, and the verdict's check is computed on frames the polish did not see.
    ///
    /// The learned pathways take the window's learned estimates: `sb-star` publishes SB*'s
    /// average on its own verdict ([`crate::sb::sb_star_verdict`]); `pe-sb-star` runs the
    /// window from SB*'s estimate with L_eva' pulling towards it (docs/method.md §7), the check held to
    /// the window's start, then holds the two paths to each other: a window whose SB* and
    /// pose-estimator rotations differ beyond their spreads ([`PATHS_AGREE_SIGMAS`]) is not
    /// published as converged. The report's `learned` says what each path found.
    pub fn solve(&mut self) -> CalibrationReport {
        let init = self.current;
        let mut collected = self.take_window();
        let learned = std::mem::take(&mut collected.learned);
        let sb_star =
            if learned.len() >= 2 { average(&learned, self.config.sb.keep_fraction, Weighting::Score) } else { None };
        let sb_ms = median(std::mem::take(&mut collected.learned_seconds)) * 1e3;
        let mut info = LearnedReport {
            pathway: self.config.pathway,
            module: self.module.clone().unwrap_or_default(),
            frames_estimated: learned.len(),
            frames_refused: collected.learned_refused,
            last_refusal: collected.learned_refusal.take(),
            sb_ms_per_frame: sb_ms,
            sb_star: sb_star.as_ref().map(|a| (&a.camera_from_lidar).into()),
            sb_star_spread: sb_star.as_ref().map(|a| a.spread).unwrap_or_default(),
            sb_star_kept: sb_star.as_ref().map_or(0, |a| a.kept.len()),
            sb_star_error_vs_reference: sb_star
                .as_ref()
                .and_then(|a| self.reference.map(|r| crate::metrics::extrinsic_error(&a.camera_from_lidar, &r))),
            geometric: None,
            disagreement: None,
            allowed: None,
            published: "pe".into(),
            why: String::new(),
            sb_star_se3: sb_star.as_ref().map(|a| a.camera_from_lidar),
        };
        let mut report = match (self.config.pathway, &sb_star) {
            (Pathway::SbStar | Pathway::Sb, Some(a)) => {
                info.published = "sb-star".into();
                info.why = "the pathway is sb-star".into();
                self.solve_sb_star(collected, init, a, learned.len())
            }
            (Pathway::PeSbStar, Some(a)) => {
                let at =
                    collected.learned_at.iter().sum::<nalgebra::Vector3<f64>>() / collected.learned_at.len() as f64;
                self.solve_pe_sb_star(collected, init, a, at, &mut info)
            }
            (Pathway::Pe, _) => {
                let r = self.solve_window(collected, init, self.config);
                info.why = "the pathway is pe".into();
                if let Some(a) = &sb_star {
                    // Reported beside the estimator's result, never published.
                    info.geometric = Some((&r.final_se3).into());
                    info.disagreement = Some(Spread::between(&a.camera_from_lidar, &r.final_se3));
                }
                r
            }
            (_, None) => {
                let mut r = self.solve_window(collected, init, self.config);
                info.why = format!(
                    "{} learned estimates in the window (SB* needs 2): the pose estimator alone",
                    info.frames_estimated
                );
                if r.verdict == Verdict::Converged {
                    r.reason = format!("{}; {}", r.reason, info.why);
                }
                r
            }
        };
        if report.verdict != Verdict::Converged {
            self.translation_candidate = None;
        } else {
            self.current = report.final_se3;
        }
        if self.module.is_some() || self.config.pathway.is_learned() {
            report.learned = Some(info);
        }
        report
    }

    /// The pose estimator's window (`solve`'s body) from `init` under `opts`; does not move
    /// `self.current`.
    fn solve_window(&mut self, mut collected: Window, init: Se3, opts: WindowConfig) -> CalibrationReport {
        let frames = std::mem::take(&mut collected.frames);
        let (pe_frames, checks): (Vec<PeFrame>, Vec<CheckFrame>) = frames.into_iter().unzip();
        let depth_abs_rel = median(std::mem::take(&mut collected.qualities));
        let depth_poor = depth_abs_rel.is_nan() || depth_abs_rel > opts.limits.max_depth_abs_rel;
        let checks_only = depth_poor && checks.len() >= 4;
        let polish = polish_rotation;
        let keep_t = |t: &Se3| Se3::from_parts(t.rotation(), init.translation());
        // A rotation-only result as published.
        let against = opts.check_against.unwrap_or(init);
        // The rotation the check compares with, turned about `t`'s camera centre: a check of
        // the rotation alone, when the translation was decided elsewhere (the MI consensus, or
        // the earlier window behind `check_against`, whose translation its own vote supported).
        let against_about = |t: &Se3| {
            let centre = -(t.rotation().inverse() * t.translation());
            Se3::from_parts(against.rotation(), -(against.rotation() * centre))
        };
        let split = checks.len() >= 4;
        // The window's even frames, then its odd ones: each half is a slice of the one window
        // (the polish fits one half, the verdict checks the other), and the whole is both.
        let checks: Vec<CheckFrame> = {
            let mut v: Vec<(usize, CheckFrame)> = checks.into_iter().enumerate().collect();
            v.sort_by_key(|(k, _)| (k % 2, *k));
            v.into_iter().map(|(_, c)| c).collect()
        };
        // The edge vote, and `vote.given(t)`: t's rotation at the given translation, a
        // rotation-only result as published.
        let vote = Vote {
            checks: &checks,
            given: opts.given_translation.unwrap_or(init.translation()),
            margin: opts.translation_check_margin,
        };
        let (even, odd) = checks.split_at(if split { checks.len().div_ceil(2) } else { checks.len() });
        let mut window = None;
        let mut frames_used;
        let (final_se3, spread, translation_updated, check_gain, edge_i, edge_f, mi_i, mi_f);
        // Streaming with MI translations: the translation comes from the recent windows'
        // consensus, not from one window's vote (see `translation_consensus`).
        let consensus = opts.mi_translation && opts.confirm_translation;
        // Why the translation is what it is, for the reason (given, or how it moved).
        let mut translation_note: Option<String> = None;
        let mut history = self.mi_history.clone();
        if checks_only {
            // No translation is estimated on this pathway: nothing to confirm later.
            self.translation_candidate = None;
            let a = keep_t(&polish(even, &init));
            let b = keep_t(&polish(odd, &init));
            let mut d = Spread::between(&a, &b);
            // Each half's result checked on the other half: the worse gain counts.
            let base = |t: &Se3| if opts.check_against.is_some() { against_about(t) } else { against };
            let gain = |fr: &[CheckFrame], t: &Se3| match (edge_score(fr, t), edge_score(fr, &base(t))) {
                (Some(f), Some(i)) => f - i,
                _ => f64::NEG_INFINITY,
            };
            check_gain = gain(odd, &a).min(gain(even, &b));
            let all = &checks[..];
            let polished = keep_t(&polish(all, &init));
            // Start-point sensitivity: the polish from the initial guess turned 0.75° about two
            // axes either way must land where the unturned one does. A real optimum in reach
            // attracts every start; a search stopped at its trust-region edge does not (at ±30°
            // a consistent but wrong optimum 11° off passed the halves test alone).
            for k in [1.0, -1.0] {
                let p = crate::geometry::Perturbation {
                    yaw_deg: 0.75 * k,
                    pitch_deg: 0.75 * k,
                    roll_deg: 0.0,
                    translation_m: [0.0; 3],
                };
                let start = Se3::from_parts(p.to_se3().rotation() * init.rotation(), init.translation());
                d = d.max(Spread::between(&polished, &keep_t(&polish(all, &start))));
            }
            final_se3 = vote.given(&polished);
            // Every result here keeps the given translation: the translation spread is 0.
            spread = d;
            translation_updated = false;
            frames_used = all.len();
            edge_i = edge_score(all, &against).unwrap_or(f64::NAN);
            edge_f = edge_score(all, &final_se3).unwrap_or(f64::NAN);
            mi_i = mutual_information(all, &against).unwrap_or(f64::NAN);
            mi_f = mutual_information(all, &final_se3).unwrap_or(f64::NAN);
        } else {
            let start_pose = if opts.chamfer_grid && !pe_frames.is_empty() {
                let yaw: Vec<f64> = (-10..=10).map(|k| 3.0 * f64::from(k)).collect();
                let small = [-6.0, -3.0, 0.0, 3.0, 6.0];
                coarse_rotation_search(&pe_frames, &init, &opts.pe, &yaw, &small, &small)
            } else {
                init
            };
            // The window's estimate, then per-frame refinements from its result, scored by
            // exp(-L_CD).
            let (w, estimates) = if pe_frames.is_empty() {
                (None, Vec::new())
            } else {
                let (w, e) = estimate_window(&pe_frames, &start_pose, &opts.pe);
                (Some(w), e)
            };
            window = w;
            frames_used = estimates.len();
            let averaged = average(&estimates, opts.keep_fraction, Weighting::Score);
            let chamfer = averaged.as_ref().map_or(init, |a| a.camera_from_lidar);
            // Translation is what the Chamfer estimator gets wrong (biased by the camera depth): publish a
            // new translation only if the depth-free edge check prefers it to the same rotation
            // with the given translation, frame by frame (`translation::Vote`); otherwise the
            // user's translation is returned unchanged (so an uncalibrated translation is never
            // made worse). Large initial errors: MI over six degrees of freedom proposes two more
            // poses, from the estimator's result and from its rotation with the initial
            // translation (the Chamfer translation can sit in MI's wrong basin).
            let mut mi_spread = None;
            let mut rule_note = None;
            let (estimated, voted) = match opts.mi_translation && averaged.is_some() {
                true => {
                    // Streaming, the second search starts from the recent windows' median
                    // translation rather than the current one: each window's search then
                    // starts closer, and the searches gather (from 0.51 m off, those from the
                    // current translation scattered 3-20 cm around the reference).
                    let second = match (consensus, self.mi_history.consensus()) {
                        (true, Some(c)) if c.total >= 2 => Se3::from_parts(chamfer.rotation(), c.median),
                        _ => keep_t(&chamfer),
                    };
                    let search = MiSearch {
                        second,
                        // Streaming, the searches sample the points (a window is solved every
                        // few seconds; calibrate's single window keeps them all).
                        points: if consensus { MI_SEARCH_POINTS } else { usize::MAX },
                        halves: (split && !consensus).then_some((even, odd)),
                        reference: self.reference,
                    };
                    let chosen = translation::choose(&vote, chamfer, init.translation(), opts.candidates, &search);
                    if consensus {
                        // Kept unless the window had nothing to measure (below).
                        if let Some(t) = chosen.best_mi_translation {
                            history.push(t);
                        }
                    }
                    mi_spread = chosen.mi_spread;
                    rule_note = chosen.note;
                    (chosen.pose, chosen.passed)
                }
                false => (chamfer, translation::passes(&vote.votes_for(&chamfer))),
            };
            let mut estimated = estimated;
            let rotation_only = vote.given(&estimated);
            // The polish (MI, a wide reliable basin, then MI and the edge score together) uses
            // the even frames; the verdict's check (and the consensus's MI check) the odd ones
            // (all when fewer than 4).
            let held_out = if split { odd } else { even };
            // In a stream, one window's vote is not enough: a biased Chamfer translation
            // passed it once in ten minutes and each later window started from it
            // (BENCHMARKS.md, "10 minutes"); the next window must agree.
            let t_new = estimated.translation();
            translation_updated = if consensus {
                self.translation_candidate = None;
                let (moved, note) = consensus_step(&history, &rotation_only, held_out);
                translation_note = Some(note);
                match moved {
                    Some((candidate, dev)) => {
                        estimated = candidate;
                        let s = averaged.as_ref().map(|a| a.spread).unwrap_or_default();
                        mi_spread = Some(Spread { x_m: dev[0], y_m: dev[1], z_m: dev[2], ..s });
                        true
                    }
                    None => false,
                }
            } else if !voted {
                self.translation_candidate = None;
                translation_note = Some("the edge check did not support the estimated one".into());
                false
            } else if !opts.confirm_translation {
                translation_note = rule_note;
                true
            } else if self.translation_candidate.is_some_and(|c| (c - t_new).norm() <= TRANSLATION_CONFIRM_M) {
                self.translation_candidate = None;
                true
            } else {
                self.translation_candidate = Some(t_new);
                // Short: the wire's reason field holds 160 bytes.
                translation_note = Some(format!(
                    "a new one {:.1} cm away awaits the next window's confirmation",
                    (t_new - init.translation()).norm() * 100.0
                ));
                false
            };
            let estimated_final = if translation_updated { estimated } else { rotation_only };
            final_se3 = if opts.polish && averaged.is_some() {
                let polished = polish(even, &estimated_final);
                if translation_updated {
                    polished
                } else {
                    vote.given(&polished)
                }
            } else {
                estimated_final
            };
            spread = mi_spread.unwrap_or_else(|| averaged.as_ref().map(|a| a.spread).unwrap_or_default());
            edge_i = edge_score(held_out, &against).unwrap_or(f64::NAN);
            edge_f = edge_score(held_out, &final_se3).unwrap_or(f64::NAN);
            // A translation from the MI consensus has passed MI on the held-out frames; the edge
            // score, too weakly sensitive to translation to vote on it (it preferred 0.2-0.4 m
            // Chamfer translations to 2-cm MI ones), checks the rotation: the initial rotation
            // about the new camera centre against the result. So with `check_against`, whose
            // translation differs from the result's (PE+SB*: nuScenes-front results 0.07° off
            // were refused against the coarse rotation at the user's translation).
            let baseline = if (consensus && translation_updated) || opts.check_against.is_some() {
                edge_score(held_out, &against_about(&final_se3)).unwrap_or(f64::NAN)
            } else {
                edge_i
            };
            check_gain = if baseline.is_finite() && edge_f.is_finite() { edge_f - baseline } else { f64::NEG_INFINITY };
            mi_i = mutual_information(held_out, &against).unwrap_or(f64::NAN);
            mi_f = mutual_information(held_out, &final_se3).unwrap_or(f64::NAN);
            if averaged.is_none() {
                frames_used = 0;
            }
        }
        let inputs = VerdictInputs {
            frames_used,
            spread,
            // The checks-only pathway does not use the camera depth.
            depth_abs_rel: if checks_only { 0.0 } else { depth_abs_rel },
            points_in_view: median(std::mem::take(&mut collected.in_view)) as usize,
            check_gain,
            // An edge tie that MI decides, in a stream too: the polish gives up a little of a
            // flat edge score for MI, and a stream that let every such window stand kept its
            // first converged estimate (0.44° off, where later windows were 0.1-0.2°).
            mi_gain: if mi_i.is_finite() && mi_f.is_finite() { mi_f - mi_i } else { f64::NAN },
            translation_published: translation_updated,
        };
        let (mut verdict, mut reason) = decide(&inputs, &opts.limits);
        // A window with nothing to measure (no structure, too few frames, depth too poor) does
        // not vote; one refused for its spread or its check does (the spread is the Chamfer
        // estimator's, large while the translation is far off: the MI search is its own).
        let no_evidence =
            matches!(verdict, Verdict::DegenerateScene | Verdict::NotEnoughFrames | Verdict::DepthTooPoor);
        if consensus && !no_evidence {
            self.mi_history = history;
        }
        if verdict != Verdict::Converged {
            // Only a proposal from a trusted window may be confirmed by the next one.
            self.translation_candidate = None;
        }
        if let (Some(note), Verdict::Converged) = (&translation_note, verdict) {
            // `decide` says whether the translation moved; the path that decided it says why.
            reason = if translation_updated {
                format!("{reason}; translation: {note}")
            } else {
                format!("{reason} ({note})")
            };
        }
        if checks_only && verdict == Verdict::Converged {
            reason = format!(
                "the camera depth is too poor for the pose estimator (AbsRel {depth_abs_rel:.2}, limit {:.2}): the rotation comes from the depth-free checks, whose even- and odd-frame results agree within {:.2}°; the translation is returned as given",
                opts.limits.max_depth_abs_rel,
                spread.max_rotation_deg()
            );
        }
        if !checks_only && frames_used == 0 && verdict == Verdict::Converged {
            (verdict, reason) = (Verdict::DegenerateScene, "no frame gave a usable camera depth cloud".into());
        }
        let skipped = collected.skipped;
        CalibrationReport {
            source: self.source.clone(),
            depth: self.depth.clone(),
            camera_from_lidar: (&final_se3).into(),
            lidar_from_camera: (&final_se3.inverse()).into(),
            initial_camera_from_lidar: (&init).into(),
            verdict,
            reason,
            spread,
            frames_used,
            frames_skipped: skipped,
            depth_quality_abs_rel: depth_abs_rel,
            edge_score_initial: edge_i,
            edge_score_final: edge_f,
            check_gain,
            mi_initial: mi_i,
            mi_final: mi_f,
            pe_loss_initial: window.map_or(f64::NAN, |w| w.loss_initial),
            pe_loss_final: window.map_or(f64::NAN, |w| w.loss_final),
            error_vs_reference: self.reference.map(|r| crate::metrics::extrinsic_error(&final_se3, &r)),
            initial_error_vs_reference: self.reference.map(|r| crate::metrics::extrinsic_error(&init, &r)),
            seconds: collected.started.elapsed().as_secs_f64(),
            translation_updated,
            coarse_search: None,
            learned: None,
            final_se3,
        }
    }
}

impl Stage for AverageStage {
    type In<'a> = AverageInput<'a>;
    type Out = CalibrationReport;

    fn name(&self) -> &'static str {
        "average"
    }

    /// Adds the frame; when the window is full, solves it.
    fn process(&mut self, input: AverageInput<'_>) -> Result<Option<CalibrationReport>, Reject> {
        self.push(input)?;
        Ok((self.window.seen >= self.config.frames.max(1)).then(|| self.solve()))
    }
}
