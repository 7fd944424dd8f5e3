//! The stream's translation: the median of the last windows' MI searches once they agree
//! (`WindowConfig::mi_translation` with `confirm_translation`).

use super::median;
use crate::geometry::Se3;
use crate::pose::{mutual_information, CheckFrame};
use nalgebra::Vector3;

/// Streaming with `mi_translation`: the MI translations of the last windows (one a window)
/// that [`translation_consensus`] looks at ...
pub const MI_HISTORY: usize = 8;
/// ... of which at least this many, and two thirds, ...
pub const MI_MIN_AGREEING: usize = 4;
/// ... must lie this close to their per-axis median, metres (single windows' MI translations
/// were up to ~8 cm off).
pub const MI_AGREE_M: f64 = 0.06;
/// A consensus this close to the current translation confirms it rather than moving it.
pub const MI_MOVE_M: f64 = 0.005;

/// What the recent windows' MI translations say (see [`translation_consensus`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Consensus {
    /// Per-axis median of the history.
    pub median: Vector3<f64>,
    /// Entries within [`MI_AGREE_M`] of the median, of `total`.
    pub agreeing: usize,
    pub total: usize,
    /// The entries' robust standard deviation per axis (1.4826 median absolute deviations
    /// from the median), metres: the published translation spread.
    pub deviation_m: [f64; 3],
}

impl Consensus {
    /// At least [`MI_MIN_AGREEING`] entries and two thirds of them agree.
    pub fn agreed(&self) -> bool {
        self.agreeing >= MI_MIN_AGREEING && self.agreeing * 3 >= self.total * 2
    }
}

/// The translation the recent windows' MI searches agree on: the per-axis median of
/// `history`, trusted when [`Consensus::agreed`]. On synthetic kitti-left the single windows'
/// MI translations were 1-8 cm from the reference, while the Chamfer estimator's were 10-40 cm
/// off and the per-frame edge vote passed those and refused the MI ones (BENCHMARKS.md). `None` for an empty history.
pub fn translation_consensus(history: &[Vector3<f64>]) -> Option<Consensus> {
    if history.is_empty() {
        return None;
    }
    let axis_median = |k: usize| median(history.iter().map(|t| t[k]).collect());
    let m = Vector3::new(axis_median(0), axis_median(1), axis_median(2));
    let agreeing = history.iter().filter(|t| (*t - m).norm() <= MI_AGREE_M).count();
    // The entries' robust standard deviation per axis (1.4826 median absolute deviations).
    let dev = |k: usize| 1.4826 * median(history.iter().map(|t| (t[k] - m[k]).abs()).collect());
    Some(Consensus { median: m, agreeing, total: history.len(), deviation_m: [dev(0), dev(1), dev(2)] })
}

/// The last windows' MI translations, oldest first, at most [`MI_HISTORY`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MiHistory(Vec<Vector3<f64>>);

impl MiHistory {
    /// The newest [`MI_HISTORY`] of `entries` (oldest first): a checkpoint from a release that
    /// kept more must not outvote the new windows for ever.
    pub fn from_entries(entries: Vec<Vector3<f64>>) -> Self {
        let mut h = Self(entries);
        h.trim();
        h
    }

    /// Adds the newest entry, dropping the oldest beyond [`MI_HISTORY`].
    pub fn push(&mut self, t: Vector3<f64>) {
        self.0.push(t);
        self.trim();
    }

    fn trim(&mut self) {
        let skip = self.0.len().saturating_sub(MI_HISTORY);
        self.0.drain(..skip);
    }

    pub fn entries(&self) -> &[Vector3<f64>] {
        &self.0
    }

    pub fn consensus(&self) -> Option<Consensus> {
        translation_consensus(&self.0)
    }
}

/// One window's step of the stream's translation. `rotation_only` is the window's rotation
/// with the current translation. When `history` agrees ([`Consensus::agreed`]), the window's
/// held-out frames must too (MI with the consensus translation at least as high as with the
/// current one), and it must move the translation by more than [`MI_MOVE_M`]: then the pose
/// with the consensus translation and the entries' per-axis deviation. Always why, for the
/// verdict's reason.
pub(super) fn consensus_step(
    history: &MiHistory,
    rotation_only: &Se3,
    held_out: &[CheckFrame],
) -> (Option<(Se3, [f64; 3])>, String) {
    let c = match history.consensus() {
        Some(c) if c.agreed() => c,
        c => {
            let (a, n) = c.map_or((0, 0), |c| (c.agreeing, c.total));
            let why =
                format!("{a} of {n} MI searches agree within {:.0} cm, {MI_MIN_AGREEING} needed", MI_AGREE_M * 100.0);
            return (None, why);
        }
    };
    let d = (c.median - rotation_only.translation()).norm();
    let candidate = Se3::from_parts(rotation_only.rotation(), c.median);
    let mi_held = |p: &Se3| mutual_information(held_out, p).unwrap_or(f64::NEG_INFINITY);
    let n = c.total;
    if mi_held(&candidate) < mi_held(rotation_only) {
        (None, format!("the median of {n} MI searches lowers MI on held-out frames"))
    } else if d > MI_MOVE_M {
        (Some((candidate, c.deviation_m)), format!("the median of {n} MI searches, {:.1} cm moved", d * 100.0))
    } else {
        (None, format!("confirmed by the median of {n} MI searches"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn around(c: Vector3<f64>, offsets_cm: &[[f64; 3]]) -> Vec<Vector3<f64>> {
        offsets_cm.iter().map(|o| c + Vector3::new(o[0], o[1], o[2]) / 100.0).collect()
    }

    /// Bugs caught: a translation published on too few searches, on searches that scatter
    /// (the greedy MI search from a far start lands 10-50 cm apart), or pulled by the outliers
    /// a mean would follow (a median must not).
    #[test]
    fn the_consensus_needs_enough_agreeing_searches_and_ignores_outliers() {
        let truth = Vector3::new(0.06, -0.08, -0.27);
        let close = [[1.0, -1.0, 0.5], [-1.0, 0.5, 0.0], [0.5, 1.0, -1.0], [-0.5, -0.5, 1.0], [0.0, 0.0, -0.5]];
        // Three agreeing searches are not enough.
        assert!(!translation_consensus(&around(truth, &close[..3])).unwrap().agreed());
        // Scattered: every pair 20+ cm apart.
        let scattered = [
            [20.0, 0.0, 0.0],
            [-20.0, 0.0, 0.0],
            [0.0, 20.0, 0.0],
            [0.0, -20.0, 0.0],
            [0.0, 0.0, 20.0],
            [0.0, 0.0, -20.0],
        ];
        assert!(!translation_consensus(&around(truth, &scattered)).unwrap().agreed());
        // Five close, two 30 cm off in x: agreed, the median within a centimetre of the truth.
        let mut h = around(truth, &close);
        h.extend(around(truth, &[[30.0, 0.0, 0.0], [31.0, 1.0, 0.0]]));
        let c = translation_consensus(&h).unwrap();
        assert!(c.agreed(), "{c:?}");
        assert_eq!((c.agreeing, c.total), (5, 7));
        assert!((c.median - truth).norm() < 0.01, "{c:?}");
        // The robust spread ignores the outliers too: about a centimetre, not 10+.
        assert!(c.deviation_m.iter().all(|&d| d < 0.02), "{c:?}");
        // Half of them outliers: not two thirds agreeing.
        let mut h = around(truth, &close[..4]);
        h.extend(around(truth, &[[30.0, 0.0, 0.0], [31.0, 1.0, 0.0], [-30.0, 0.0, 0.0], [0.0, 30.0, 0.0]]));
        assert!(!translation_consensus(&h).unwrap().agreed());
        assert!(translation_consensus(&[]).is_none());
    }

    /// Bug caught: a restored history longer than the stage keeps (an old checkpoint, another
    /// release's constant) that would outvote the new windows for ever.
    #[test]
    fn a_restored_history_keeps_only_the_newest_entries() {
        let mut s = super::super::AverageStage::new(
            crate::calibrate::CalibrateOptions::default().window_config(10),
            crate::geometry::Se3::identity(),
            "test".into(),
            "test".into(),
        );
        let h: Vec<Vector3<f64>> = (0..MI_HISTORY + 3).map(|k| Vector3::new(k as f64, 0.0, 0.0)).collect();
        s.set_mi_history(h);
        assert_eq!(s.mi_history().len(), MI_HISTORY);
        assert_eq!(s.mi_history()[0].x, 3.0);
    }
}
