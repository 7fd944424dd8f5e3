//! The stream's published estimate: the mean of the last converged windows.

use crate::geometry::Se3;
use crate::pose::Verdict;
use crate::report::CalibrationReport;

/// What a solved window says about the stream's published estimate (the wire's state).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WindowState {
    /// The window converged: its result joins the published mean.
    Converged,
    /// A converged estimate exists and this window's result failed the edge check by less than
    /// [`CHECK_NOISE`]: the check cannot tell the two apart, so the window neither confirms nor
    /// refutes the estimate, and the estimate stands (published as converged).
    Inconclusive,
    /// A converged estimate exists (it stays published) and this window refuted it or could
    /// not measure: the user should look.
    Degraded,
    /// Nothing has converged yet.
    Refused,
}

/// Edge-check changes smaller than this are the check's own noise near the optimum. Measured on
/// the synthetic stream after convergence (`STREAM_WINDOWS_DETAIL=1 cargo run --release
/// --example stream_windows`): windows whose result moves 0.03-0.25° from the estimate score
/// -0.0005..+0.0014; a 0.7-0.8° correction scores +0.017..+0.033.
pub const CHECK_NOISE: f64 = 0.001;

/// The state a solved window publishes, `has_estimate` when an earlier window converged.
pub fn window_state(report: &CalibrationReport, has_estimate: bool) -> WindowState {
    state_of(report.verdict, report.check_gain, has_estimate)
}

fn state_of(verdict: Verdict, check_gain: f64, has_estimate: bool) -> WindowState {
    match (verdict, has_estimate) {
        (Verdict::Converged, _) => WindowState::Converged,
        (_, false) => WindowState::Refused,
        // A failed check with a gain of 0 or more (one-window `calibrate` refuses ties) is not
        // the stream's noise case.
        (Verdict::FailedIndependentCheck, true) if (-CHECK_NOISE..0.0).contains(&check_gain) => {
            WindowState::Inconclusive
        }
        (_, true) => WindowState::Degraded,
    }
}

/// The stream's published estimate: the mean of the last [`ConvergedWindows::KEEP`] converged
/// windows (rotation by quaternion averaging, translation by the arithmetic mean). One
/// window's rotation scatters by 0.1-0.3° on the synthetic stream (`dstcalib soak`); the mean
/// of three is steadier. A window further than [`ConvergedWindows::JUMP_DEG`] or
/// [`ConvergedWindows::JUMP_M`] from the mean is a change (a bumped sensor), not scatter: the
/// mean starts over from it instead of lagging three windows behind.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConvergedWindows {
    recent: Vec<Se3>,
}

impl ConvergedWindows {
    pub const KEEP: usize = 3;
    pub const JUMP_DEG: f64 = 1.0;
    pub const JUMP_M: f64 = 0.05;

    pub fn from_windows(mut recent: Vec<Se3>) -> Self {
        let n = recent.len();
        recent.drain(..n.saturating_sub(Self::KEEP));
        Self { recent }
    }

    pub fn windows(&self) -> &[Se3] {
        &self.recent
    }

    /// Adds a converged window's result; true if it started the mean over (a jump).
    pub fn push(&mut self, t: Se3) -> bool {
        let jump = self.mean().is_some_and(|m| {
            let d = m.inverse().compose(&t);
            d.angle_deg() > Self::JUMP_DEG || (m.translation() - t.translation()).norm() > Self::JUMP_M
        });
        if jump {
            self.recent.clear();
        }
        self.recent.push(t);
        if self.recent.len() > Self::KEEP {
            self.recent.remove(0);
        }
        jump
    }

    pub fn mean(&self) -> Option<Se3> {
        let n = self.recent.len();
        if n == 0 {
            return None;
        }
        let q: Vec<_> = self.recent.iter().map(Se3::rotation).collect();
        let r = crate::pose::quaternion_average(&q, &vec![1.0; n])?;
        let t = self.recent.iter().map(Se3::translation).sum::<nalgebra::Vector3<f64>>() / n as f64;
        Some(Se3::from_parts(r, t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Catches: a window whose edge check failed by the check's noise, after the stream has
    /// converged, published as "degraded" (13 of 44 windows on four synthetic drives did); a
    /// clear refusal published as converged; anything before the first convergence, or a
    /// non-finite check (nothing scored), published as converged.
    #[test]
    fn only_a_refusal_within_the_checks_noise_keeps_the_estimate_converged() {
        let fail = Verdict::FailedIndependentCheck;
        assert_eq!(state_of(fail, -0.0005, true), WindowState::Inconclusive);
        assert_eq!(state_of(fail, -CHECK_NOISE, true), WindowState::Inconclusive);
        assert_eq!(state_of(fail, -0.01, true), WindowState::Degraded);
        assert_eq!(state_of(fail, 0.0005, true), WindowState::Degraded);
        assert_eq!(state_of(fail, f64::NEG_INFINITY, true), WindowState::Degraded);
        assert_eq!(state_of(fail, f64::NAN, true), WindowState::Degraded);
        assert_eq!(state_of(fail, -0.0005, false), WindowState::Refused);
        assert_eq!(state_of(Verdict::SpreadTooLarge, 0.01, true), WindowState::Degraded);
        assert_eq!(state_of(Verdict::DegenerateScene, 0.0, true), WindowState::Degraded);
        assert_eq!(state_of(Verdict::SpreadTooLarge, 0.01, false), WindowState::Refused);
        assert_eq!(state_of(Verdict::Converged, -1.0, false), WindowState::Converged);
    }

    fn yaw(deg: f64, x: f64) -> Se3 {
        Se3::from_euler_zyx_deg([deg, 0.0, 0.0], nalgebra::Vector3::new(x, 0.0, 0.0))
    }

    #[test]
    fn the_mean_of_the_last_three_windows_is_published_and_a_jump_starts_over() {
        let mut w = ConvergedWindows::default();
        assert!(w.mean().is_none());
        for (d, x) in [(0.1, 0.10), (0.2, 0.11), (0.3, 0.12)] {
            assert!(!w.push(yaw(d, x)));
        }
        let m = w.mean().unwrap();
        assert!((m.euler_zyx_deg()[0] - 0.2).abs() < 1e-6, "{:?}", m.euler_zyx_deg());
        assert!((m.translation().x - 0.11).abs() < 1e-12);
        // A fourth pushes the first out.
        w.push(yaw(0.4, 0.13));
        assert_eq!(w.windows().len(), 3);
        assert!((w.mean().unwrap().euler_zyx_deg()[0] - 0.3).abs() < 1e-6);
        // 2° away: a change, not scatter.
        assert!(w.push(yaw(2.4, 0.13)));
        assert_eq!(w.windows().len(), 1);
        assert!((w.mean().unwrap().euler_zyx_deg()[0] - 2.4).abs() < 1e-9);
        // 10 cm away in translation: also a change.
        assert!(w.push(yaw(2.4, 0.23)));
        assert_eq!(ConvergedWindows::from_windows(vec![yaw(0.0, 0.0); 5]).windows().len(), 3);
    }
}
