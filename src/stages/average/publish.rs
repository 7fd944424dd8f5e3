//! The stream's publishing policy, one implementation for every runtime (the `average`
//! process and the threaded pipeline): what a solved window makes of the published estimate.
//! A converged window joins the mean of the last converged windows (a jump starts the mean
//! over); a refusal within the check's noise lets the estimate stand; anything else leaves the
//! last converged estimate published and says the window degraded it; before the first
//! convergence the initial guess is what stands.

use super::converged::{window_state, ConvergedWindows, WindowState, CHECK_NOISE};
use crate::geometry::Se3;
use crate::pose::Verdict;
use crate::report::CalibrationReport;

/// What one solved window publishes.
#[derive(Debug, Clone, PartialEq)]
pub struct Published {
    /// Windows solved so far, this one included (the wire's `seq`).
    pub window: u64,
    pub state: WindowState,
    /// The extrinsic to use now: the mean of the last converged windows, or the initial guess
    /// while nothing has converged.
    pub estimate: Se3,
    /// Why, in words (the window's own reason, with what the policy made of it).
    pub reason: String,
}

impl Published {
    /// Whether a converged estimate stands (what refine and infer take as the current
    /// extrinsic, and what the wire marks converged or degraded).
    pub fn has_estimate(&self) -> bool {
        self.state != WindowState::Refused
    }
}

/// The publishing policy's state: windows seen and the converged windows behind the mean.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowPublisher {
    init: Se3,
    windows: u64,
    last_converged: Option<Se3>,
    recent: ConvergedWindows,
}

impl WindowPublisher {
    /// Nothing published yet; `init` stands until a window converges.
    pub fn new(init: Se3) -> Self {
        Self { init, windows: 0, last_converged: None, recent: ConvergedWindows::default() }
    }

    /// Goes on from a checkpoint: the windows solved, the published estimate and the converged
    /// windows behind it.
    pub fn resume(init: Se3, windows: u64, last_converged: Option<Se3>, recent: Vec<Se3>) -> Self {
        Self { init, windows, last_converged, recent: ConvergedWindows::from_windows(recent) }
    }

    /// Takes one solved window and says what is published.
    pub fn publish(&mut self, report: &CalibrationReport) -> Published {
        self.windows += 1;
        let state = window_state(report, self.last_converged.is_some());
        let mut reason = report.reason.clone();
        if state == WindowState::Inconclusive {
            // Short: the wire's reason field holds 160 bytes.
            reason = format!(
                "estimate stands: this window's check is within noise (change {:+.5}, noise {CHECK_NOISE})",
                report.check_gain
            );
        }
        if report.verdict == Verdict::Converged {
            let jump = self.recent.push(report.final_se3);
            self.last_converged = self.recent.mean().or(Some(report.final_se3));
            let n = self.recent.windows().len();
            if jump {
                reason = format!("a change, mean reset; {reason}");
            } else if n > 1 {
                reason = format!("mean of {n} windows; {reason}");
            }
        }
        Published { window: self.windows, state, estimate: self.last_converged.unwrap_or(self.init), reason }
    }

    /// The initial guess (what stands before the first convergence).
    pub fn init(&self) -> Se3 {
        self.init
    }

    pub fn windows(&self) -> u64 {
        self.windows
    }

    /// The published converged estimate, if any window converged.
    pub fn last_converged(&self) -> Option<Se3> {
        self.last_converged
    }

    /// The converged windows behind the mean (for the checkpoint).
    pub fn recent(&self) -> &[Se3] {
        self.recent.windows()
    }
}

/// The learned chain goes back to the published estimate when SB*'s is farther than this from
/// it (degrees, metres): twice the module's training range, beyond which its answers mean
/// nothing.
pub const LEARNED_CHAIN_MAX: (f64, f64) = (10.0, 1.0);

/// Where the learned module evaluates the frames after a window: the published estimate once
/// any window has converged (SB starts from it, as `calibrate`'s SB* starts from the pose
/// estimator's result; on real KITTI an SB* chain followed past it drifted 3° off), else the
/// window's SB* rotation at the published translation (SB*'s next pass, one per window, as
/// `calibrate` runs passes), unless that is beyond [`LEARNED_CHAIN_MAX`] of the published
/// estimate or there is none. The same rule in every runtime.
pub fn learned_evaluation_point(report: &CalibrationReport, published: &Published) -> Se3 {
    let sb = report.learned.as_ref().and_then(|l| l.sb_star_se3);
    match sb {
        Some(s) if !published.has_estimate() => {
            let e = crate::metrics::extrinsic_error(&s, &published.estimate);
            if e.e_r_deg <= LEARNED_CHAIN_MAX.0 && e.e_t_m <= LEARNED_CHAIN_MAX.1 {
                // SB*'s rotation at the published translation: the module does not learn
                // translation, and its per-round drift must not accumulate pass after pass.
                Se3::from_parts(s.rotation(), published.estimate.translation())
            } else {
                published.estimate
            }
        }
        _ => published.estimate,
    }
}

/// The wire's and the report file's name of a window's state.
pub fn state_name(state: WindowState) -> &'static str {
    match state {
        WindowState::Converged => "converged",
        WindowState::Inconclusive => "converged (estimate stands)",
        WindowState::Degraded => "degraded",
        WindowState::Refused => "refused",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::Spread;
    use crate::report::TransformOut;

    fn yaw(deg: f64) -> Se3 {
        Se3::from_euler_zyx_deg([deg, 0.0, 0.0], nalgebra::Vector3::new(0.1, 0.0, 0.0))
    }

    /// Equal up to round-off (the mean of one window is that window through a quaternion
    /// average).
    fn same(a: Se3, b: Se3) -> bool {
        (a.inverse() * b).angle_deg() < 1e-9 && (a.translation() - b.translation()).norm() < 1e-12
    }

    fn report(verdict: Verdict, check_gain: f64, result: Se3) -> CalibrationReport {
        let t = TransformOut::from(&result);
        CalibrationReport {
            source: "test".into(),
            depth: "test".into(),
            camera_from_lidar: t.clone(),
            lidar_from_camera: t.clone(),
            initial_camera_from_lidar: t,
            verdict,
            reason: "why".into(),
            spread: Spread::default(),
            frames_used: 10,
            frames_skipped: 0,
            depth_quality_abs_rel: 0.0,
            edge_score_initial: 0.0,
            edge_score_final: check_gain,
            check_gain,
            mi_initial: 0.0,
            mi_final: 0.0,
            pe_loss_initial: 0.0,
            pe_loss_final: 0.0,
            error_vs_reference: None,
            initial_error_vs_reference: None,
            seconds: 0.0,
            translation_updated: false,
            coarse_search: None,
            learned: None,
            final_se3: result,
        }
    }

    /// The sequence a stream publishes, window by window: the initial guess while refused, the
    /// mean once converged, the mean kept through a degraded or an inconclusive window, and a
    /// new mean after a jump. Catches a runtime that feeds a window's own result back instead
    /// of the published mean, or publishes a refused window's result.
    #[test]
    fn the_published_sequence_follows_the_policy() {
        let init = yaw(3.0);
        let mut p = WindowPublisher::new(init);
        let fail = Verdict::FailedIndependentCheck;
        let a = p.publish(&report(Verdict::SpreadTooLarge, 0.0, yaw(9.0)));
        assert_eq!((a.window, a.state, a.estimate), (1, WindowState::Refused, init));
        assert!(!a.has_estimate());
        let b = p.publish(&report(Verdict::Converged, 0.02, yaw(0.2)));
        assert!(b.state == WindowState::Converged && same(b.estimate, yaw(0.2)), "{b:?}");
        let c = p.publish(&report(Verdict::Converged, 0.01, yaw(0.4)));
        assert!((c.estimate.euler_zyx_deg()[0] - 0.3).abs() < 1e-6, "{:?}", c.estimate.euler_zyx_deg());
        assert!(c.reason.starts_with("mean of 2 windows"), "{}", c.reason);
        let d = p.publish(&report(fail, -0.0005, yaw(5.0)));
        assert_eq!((d.state, d.estimate), (WindowState::Inconclusive, c.estimate));
        assert!(d.reason.starts_with("estimate stands"), "{}", d.reason);
        let e = p.publish(&report(fail, -0.05, yaw(5.0)));
        assert_eq!((e.state, e.estimate), (WindowState::Degraded, c.estimate));
        let f = p.publish(&report(Verdict::Converged, 0.03, yaw(2.5)));
        assert!(same(f.estimate, yaw(2.5)), "{f:?}");
        assert!(f.reason.starts_with("a change, mean reset"), "{}", f.reason);
        assert_eq!(p.windows(), 6);
        // A checkpoint's state goes on where it was.
        let mut q = WindowPublisher::resume(init, p.windows(), p.last_converged(), p.recent().to_vec());
        assert!(same(q.publish(&report(fail, -0.05, yaw(1.0))).estimate, yaw(2.5)));
        assert_eq!(q.windows(), 7);
    }

    /// Catches a learned chain that never iterates (SB evaluated at the unconverged initial
    /// guess window after window), one that keeps iterating past a converged estimate, and one
    /// that follows an SB* beyond the module's range.
    #[test]
    fn the_learned_module_evaluates_where_the_rule_says() {
        let init = yaw(3.0);
        let mut p = WindowPublisher::new(init);
        let with_sb = |verdict, sb: Se3| {
            let mut r = report(verdict, 0.01, yaw(0.5));
            r.learned = Some(crate::report::LearnedReport {
                pathway: crate::sb::Pathway::PeSbStar,
                module: "m".into(),
                frames_estimated: 10,
                frames_refused: 0,
                last_refusal: None,
                sb_ms_per_frame: 5.0,
                sb_star: Some((&sb).into()),
                sb_star_spread: Spread::default(),
                sb_star_kept: 3,
                sb_star_error_vs_reference: None,
                geometric: None,
                disagreement: None,
                allowed: None,
                published: "pe".into(),
                why: String::new(),
                sb_star_se3: Some(sb),
            });
            r
        };
        // Refused: SB*'s next pass starts at SB*'s estimate.
        let r = with_sb(
            Verdict::SpreadTooLarge,
            Se3::from_euler_zyx_deg([1.0, 0.0, 0.0], nalgebra::Vector3::new(0.3, 0.0, 0.0)),
        );
        // (its rotation, at the published translation)
        assert!(same(learned_evaluation_point(&r, &p.publish(&r)), yaw(1.0)));
        // An SB* beyond the module's range is not followed.
        let r = with_sb(Verdict::SpreadTooLarge, yaw(20.0));
        let published = p.publish(&r);
        assert!(same(learned_evaluation_point(&r, &published), published.estimate));
        // Converged: SB starts again from the published estimate ...
        let r = with_sb(Verdict::Converged, yaw(1.0));
        let published = p.publish(&r);
        assert!(same(learned_evaluation_point(&r, &published), published.estimate));
        // ... and stays there through a refused window (the chain is for before the first).
        let r = with_sb(Verdict::SpreadTooLarge, yaw(2.0));
        let published = p.publish(&r);
        assert!(same(learned_evaluation_point(&r, &published), published.estimate), "{published:?}");
        // No module: the published estimate.
        let r = report(Verdict::SpreadTooLarge, 0.0, yaw(9.0));
        let published = p.publish(&r);
        assert!(same(learned_evaluation_point(&r, &published), published.estimate));
    }
}
