//! The average stage's learned pathways (`sb-star`, `pe-sb-star`): SB* over the window's
//! learned estimates, the two paths held to each other, and PE+SB*'s second window. The
//! dispatch by pathway is [`AverageStage::solve`].

use super::{median, AverageStage, Window};
use crate::geometry::Se3;
use crate::pose::{edge_score, mutual_information, CheckFrame, Spread, Verdict};
use crate::report::{CalibrationReport, LearnedReport};

/// A window's learned path and its geometric one agree when, on every rotation axis, they are
/// within this many times their combined spread (the root sum of squares) ...
pub const PATHS_AGREE_SIGMAS: f64 = 3.0;
/// ... plus this floor, degrees. Their translations are compared and reported, not held to a
/// limit: the shipped module does not learn translation (models/EXPERIMENTS.md), and the
/// stream's translation comes from the MI consensus and the edge checks.
pub const PATHS_AGREE_FLOOR_DEG: f64 = 0.3;

/// The two paths' rotations are compared only when SB*'s translation is within this of the
/// estimator's, metres (`AverageStage::solve`'s `pe-sb-star`).
pub const PATHS_COMPARE_WITHIN_M: f64 = 0.05;

impl AverageStage {
    /// `pe-sb-star` (`evaluated_at`: the mean translation the window's learned estimates were
    /// rendered at): the geometric path first (the pose estimator from the window's start, as
    /// `pe`), held to SB*'s estimate `sb` ([`paths_agreement`]); when both agree and the
    /// estimator converged, the window again from SB*'s estimate with L_eva' pulling towards it
    /// (docs/method.md §7; `calibrate --pathway pe-sb-star`'s second window), published when it
    /// converges and still agrees with SB*, else the estimator's result. The stage's translation
    /// state (the MI history, a candidate awaiting confirmation) is the published solve's.
    pub(super) fn solve_pe_sb_star(
        &mut self,
        collected: Window,
        init: Se3,
        sb: &crate::pose::Averaged,
        evaluated_at: nalgebra::Vector3<f64>,
        info: &mut LearnedReport,
    ) -> CalibrationReport {
        let before = (self.mi_history.clone(), self.translation_candidate);
        let mut pe = self.solve_window(collected.clone(), init, self.config);
        let (d, allowed, agree) = paths_agreement(&sb.camera_from_lidar, &sb.spread, &pe.final_se3, &pe.spread);
        info.geometric = Some((&pe.final_se3).into());
        info.disagreement = Some(d);
        info.allowed = Some(allowed);
        info.published = "pe".into();
        if pe.verdict != Verdict::Converged {
            info.why = format!("the pose estimator's window did not converge ({:?}): nothing to refine", pe.verdict);
            return pe;
        }
        // SB*'s rotation answers for the translation it was evaluated at: where the estimator
        // has moved the camera centre away from it (the MI consensus), the rotations differ for
        // that reason alone, and holding one to the other would refuse every window until SB*
        // learned translation. Not compared: the estimator's result goes out on its own checks,
        // and the next frames are evaluated at it.
        let apart = (evaluated_at - pe.final_se3.translation()).norm();
        if apart > PATHS_COMPARE_WITHIN_M {
            info.allowed = None;
            info.why = format!(
                "SB* was evaluated {:.1} cm from the estimator's translation: rotations not compared, the estimator's result",
                apart * 100.0
            );
            pe.reason = format!("pe (SB* at another translation): {}", pe.reason);
            return pe;
        }
        if !agree {
            info.why = format!(
                "SB* and the pose estimator disagree: yaw/pitch/roll {:.2}/{:.2}/{:.2}°, allowed {:.2}/{:.2}/{:.2}°",
                d.yaw_deg, d.pitch_deg, d.roll_deg, allowed.yaw_deg, allowed.pitch_deg, allowed.roll_deg
            );
            pe.verdict = Verdict::PathsDisagree;
            pe.reason = info.why.clone();
            self.translation_candidate = None;
            return pe;
        }
        // The translation stays the geometric path's decision (the MI consensus and the edge
        // checks): the module does not learn it. The second window refines the rotation only,
        // from SB*'s rotation at that translation, without MI searches of its own.
        let after_pe = (self.mi_history.clone(), self.translation_candidate);
        (self.mi_history, self.translation_candidate) = before;
        let translation = pe.final_se3.translation();
        let anchor = Se3::from_parts(sb.camera_from_lidar.rotation(), translation);
        let mut o = self.config;
        o.polish = self.config.sb.polish;
        o.mi_translation = false;
        // No candidate translation wins the vote: the given one (the estimator's) goes out.
        o.translation_check_margin = f64::INFINITY;
        // Held to the stream's initial guess, as `calibrate` holds its second window to the
        // user's: the window's start is a converged, polished estimate, an optimum of the edge
        // score itself that an unpolished better result cannot beat.
        o.check_against = Some(self.start);
        o.given_translation = Some(translation);
        o.pe.eva_prior = Some(crate::pose::EvaPrior {
            target: anchor,
            weight: self.config.sb.prior_weight,
            translation_weight: self.config.sb.prior_weight * self.config.sb.prior_translation,
        });
        let mut both = self.solve_window(collected, anchor, o);
        (self.mi_history, self.translation_candidate) = after_pe;
        both.initial_camera_from_lidar = (&init).into();
        both.initial_error_vs_reference = self.reference.map(|t| crate::metrics::extrinsic_error(&init, &t));
        both.translation_updated = pe.translation_updated;
        let (d2, allowed2, agree2) = paths_agreement(&anchor, &sb.spread, &both.final_se3, &both.spread);
        // And to the estimator alone: the prior must not drag the result off what the
        // geometry supports.
        let (d3, _, agree3) = paths_agreement(&pe.final_se3, &pe.spread, &both.final_se3, &both.spread);
        // The depth-free check decides between the two: PE+SB* goes out only where the window's
        // held-out frames score its result at least as high as the estimator's alone (a prior
        // towards an SB* less accurate than the geometry would otherwise cost accuracy).
        let better = both.edge_score_final >= pe.edge_score_final;
        if both.verdict == Verdict::Converged && agree2 && agree3 && better {
            info.published = "pe-sb-star".into();
            info.why = format!(
                "PE+SB*: the estimator from SB*'s rotation with L_eva'; held-out edge score {:.4} (estimator alone {:.4}); SB* agrees within {:.2}° (off by {:.2}°, and {:.2}° from the estimator alone)",
                both.edge_score_final,
                pe.edge_score_final,
                allowed2.max_rotation_deg(),
                d2.max_rotation_deg(),
                d.max_rotation_deg()
            );
            // The path first: the wire's reason holds 160 bytes.
            both.reason = format!(
                "pe-sb-star (held-out edge {:.4} vs {:.4} alone): {}",
                both.edge_score_final, pe.edge_score_final, both.reason
            );
            return both;
        }
        info.why = if both.verdict == Verdict::Converged && agree2 && agree3 {
            format!(
                "PE+SB* scores lower on the held-out frames ({:.4} against {:.4}): the estimator's result, which SB* supports",
                both.edge_score_final, pe.edge_score_final
            )
        } else if both.verdict == Verdict::Converged {
            format!(
                "PE+SB* ended {:.2}° from SB* and {:.2}° from the estimator alone: the estimator's result, which SB* supports",
                d2.max_rotation_deg(),
                d3.max_rotation_deg()
            )
        } else {
            format!("PE+SB* did not converge ({:?}): the estimator's result, which SB* supports", both.verdict)
        };
        pe.reason = format!("pe ({}): {}", short_why(&both, &pe, agree2 && agree3), pe.reason);
        pe
    }

    /// `sb-star`: SB*'s average `sb` published on its own verdict, the edge score over all the
    /// window's frames held to the window's start `init`.
    pub(super) fn solve_sb_star(
        &mut self,
        mut collected: Window,
        init: Se3,
        sb: &crate::pose::Averaged,
        estimates: usize,
    ) -> CalibrationReport {
        let frames = std::mem::take(&mut collected.frames);
        let checks: Vec<CheckFrame> = frames.into_iter().map(|(_, c)| c).collect();
        let est = sb.camera_from_lidar;
        let edges = (edge_score(&checks, &init).unwrap_or(f64::NAN), edge_score(&checks, &est).unwrap_or(f64::NAN));
        let (verdict, reason) = crate::sb::sb_star_verdict(estimates, sb.kept.len(), &sb.spread, edges);
        CalibrationReport {
            source: self.source.clone(),
            depth: self.depth.clone(),
            camera_from_lidar: (&est).into(),
            lidar_from_camera: (&est.inverse()).into(),
            initial_camera_from_lidar: (&init).into(),
            verdict,
            reason,
            spread: sb.spread,
            frames_used: sb.kept.len(),
            frames_skipped: collected.skipped,
            depth_quality_abs_rel: median(std::mem::take(&mut collected.qualities)),
            edge_score_initial: edges.0,
            edge_score_final: edges.1,
            check_gain: edges.1 - edges.0,
            mi_initial: mutual_information(&checks, &init).unwrap_or(f64::NAN),
            mi_final: mutual_information(&checks, &est).unwrap_or(f64::NAN),
            pe_loss_initial: f64::NAN,
            pe_loss_final: f64::NAN,
            error_vs_reference: self.reference.map(|r| crate::metrics::extrinsic_error(&est, &r)),
            initial_error_vs_reference: self.reference.map(|r| crate::metrics::extrinsic_error(&init, &r)),
            seconds: collected.started.elapsed().as_secs_f64(),
            translation_updated: true,
            coarse_search: None,
            learned: None,
            final_se3: est,
        }
    }
}

/// Why `pe-sb-star` published the estimator's result `pe` rather than PE+SB*'s `both`, in a
/// few words (the wire's reason holds 160 bytes; `calib/paths` and the report say it in full).
fn short_why(both: &CalibrationReport, pe: &CalibrationReport, agree: bool) -> String {
    match (both.verdict, agree) {
        (Verdict::Converged, true) => {
            format!("PE+SB* held-out edge {:.4} below {:.4}", both.edge_score_final, pe.edge_score_final)
        }
        (Verdict::Converged, false) => "PE+SB* left SB* or the estimator".into(),
        (v, _) => format!("PE+SB* {v:?}"),
    }
}

/// How far the learned path's estimate `sb` (spread `sb_spread`) is from the geometric one
/// `geo` (`geo_spread`), per axis; what is allowed (rotation: [`PATHS_AGREE_SIGMAS`] times the
/// root sum of squares of the spreads plus [`PATHS_AGREE_FLOOR_DEG`]; translation: no limit,
/// infinite); and whether the rotations agree.
pub fn paths_agreement(sb: &Se3, sb_spread: &Spread, geo: &Se3, geo_spread: &Spread) -> (Spread, Spread, bool) {
    let d = Spread::between(sb, geo);
    let allow = |x: f64, y: f64| PATHS_AGREE_SIGMAS * x.hypot(y) + PATHS_AGREE_FLOOR_DEG;
    let allowed = Spread {
        yaw_deg: allow(sb_spread.yaw_deg, geo_spread.yaw_deg),
        pitch_deg: allow(sb_spread.pitch_deg, geo_spread.pitch_deg),
        roll_deg: allow(sb_spread.roll_deg, geo_spread.roll_deg),
        x_m: f64::INFINITY,
        y_m: f64::INFINITY,
        z_m: f64::INFINITY,
    };
    let agree = d.yaw_deg <= allowed.yaw_deg && d.pitch_deg <= allowed.pitch_deg && d.roll_deg <= allowed.roll_deg;
    (d, allowed, agree)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn turned(yaw_deg: f64, x_m: f64) -> Se3 {
        Se3::from_euler_zyx_deg([yaw_deg, 0.0, 0.0], nalgebra::Vector3::new(x_m, 0.0, 0.0))
    }

    /// Catches a cross-check that lets two paths 1° apart through with tight spreads, one that
    /// refuses paths within the floor, one that ignores the spreads, and one that refuses for a
    /// translation the module does not learn.
    #[test]
    fn the_paths_are_held_to_each_other_by_rotation_within_their_spreads() {
        let tight = Spread { yaw_deg: 0.02, pitch_deg: 0.02, roll_deg: 0.02, ..Default::default() };
        let (d, allowed, agree) = paths_agreement(&turned(1.0, 0.0), &tight, &turned(0.0, 0.0), &tight);
        assert!(!agree && (d.max_rotation_deg() - 1.0).abs() < 1e-6, "{d:?} {allowed:?}");
        assert!(paths_agreement(&turned(0.2, 0.0), &tight, &turned(0.0, 0.0), &tight).2, "within the floor");
        let wide = Spread { yaw_deg: 0.3, pitch_deg: 0.3, roll_deg: 0.3, ..Default::default() };
        // 3 * hypot(0.3, 0.3) + 0.3 = 1.57°.
        assert!(paths_agreement(&turned(1.0, 0.0), &wide, &turned(0.0, 0.0), &wide).2, "within the spreads");
        assert!(!paths_agreement(&turned(1.7, 0.0), &wide, &turned(0.0, 0.0), &wide).2);
        let (d, _, agree) = paths_agreement(&turned(0.0, 0.4), &tight, &turned(0.0, 0.0), &tight);
        assert!(agree && (d.max_translation_m() - 0.4).abs() < 1e-9, "translation is reported, not held: {d:?}");
    }
}
