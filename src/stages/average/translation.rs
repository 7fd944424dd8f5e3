//! A window's translation candidates and the edge vote between them: the Chamfer estimate,
//! the 6-DoF MI searches (`WindowConfig::mi_translation`) and, when the caller asks
//! ([`TranslationCandidates`]), the window start's translation. Each candidate is voted on
//! frame by frame against the same rotation at the given translation; of those that pass (the
//! vote, or the MI rules of [`TranslationCandidates`]), the one with the highest MI over the
//! window goes on.

use crate::geometry::Se3;
use crate::pose::{mutual_information, mutual_information_sampled, refine_pose, CheckFrame, Spread};
use nalgebra::Vector3;

/// Which poses, besides the Chamfer estimate and the MI searches' results, compete in a
/// window's vote, and how the MI candidates are formed. The default is what `calibrate` and
/// the stream use; PE+SB*'s second window uses [`TranslationCandidates::held_to_given`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TranslationCandidates {
    /// The MI candidates keep the estimator's rotation with MI's translation (false: MI's
    /// pose as found). PE+SB*'s estimator rotation is balanced against L_eva'; MI's own was
    /// 0.3-0.4° worse on two kitti-right trials (models/EXPERIMENTS.md).
    pub mi_with_estimator_rotation: bool,
    /// The window start's translation, at the estimator's rotation, is one more candidate:
    /// it goes out only if it wins the vote like the others. Meaningful when the vote holds
    /// candidates to a translation other than the start's (`WindowConfig::given_translation`).
    pub start_translation: bool,
    /// When the two MI searches, from different starts, land within [`MI_PAIR_AGREE_M`] of
    /// each other, the one with the higher window MI passes without the edge vote, provided
    /// its MI beats the given translation's. The edge score is nearly blind to a forward
    /// shift: on kitti-right it preferred a given translation 0.36 m off in z, on 29-30 of 30
    /// frames, to two MI translations 2.6 and 4.1 cm off that agreed within 2.6 cm.
    pub mi_pair: bool,
    /// Every candidate whose window MI beats the given translation's passes, whatever the
    /// edge vote says: MI, not the vote, ranks them (PE+SB*'s first window).
    pub mi_rank: bool,
}

/// Two MI searches agree when their translations are this close, metres: the verdict's
/// default translation spread limit (`VerdictLimits`), which the chosen search's even/odd
/// spread must then also meet.
pub const MI_PAIR_AGREE_M: f64 = 0.05;

impl TranslationCandidates {
    /// PE+SB*'s second window: it starts at SB*'s estimate, whose translation no check has
    /// seen, and its vote holds every candidate, SB*'s among them, to the first window's.
    pub fn held_to_given() -> Self {
        Self { mi_with_estimator_rotation: true, start_translation: true, mi_pair: true, mi_rank: false }
    }
}

/// The frame-by-frame edge vote: a frame votes for `t` when its edge score beats the same
/// rotation at the given translation by more than the margin.
pub(super) struct Vote<'a> {
    pub checks: &'a [CheckFrame],
    pub given: Vector3<f64>,
    pub margin: f64,
}

impl Vote<'_> {
    /// `t`'s rotation at the given translation (a rotation-only result as published).
    pub fn given(&self, t: &Se3) -> Se3 {
        Se3::from_parts(t.rotation(), self.given)
    }

    /// One vote per frame that can be scored.
    pub fn votes_for(&self, t: &Se3) -> Vec<bool> {
        self.checks
            .iter()
            .filter_map(|c| {
                let one = std::slice::from_ref(c);
                Some(crate::pose::edge_score(one, t)? > crate::pose::edge_score(one, &self.given(t))? + self.margin)
            })
            .collect()
    }
}

pub(super) fn count(v: &[bool]) -> usize {
    v.iter().filter(|&&b| b).count()
}

/// At least 80 % of the frames, and 4, prefer the candidate. A window-mean comparison let a
/// translation 2 cm worse through.
pub(super) fn passes(v: &[bool]) -> bool {
    v.len() >= 4 && count(v) * 5 >= v.len() * 4
}

/// Where the MI searches start and what they score.
pub(super) struct MiSearch<'a> {
    /// The second search's start (the first starts at the Chamfer estimate).
    pub second: Se3,
    /// Score every k-th point, at most this many per frame (`usize::MAX`: all).
    pub points: usize,
    /// The window's even and odd frames, for the chosen MI candidate's spread (None: no
    /// spread, as in a stream, whose MI consensus measures its own).
    pub halves: Option<(&'a [CheckFrame], &'a [CheckFrame])>,
    /// For the debug trace only.
    pub reference: Option<Se3>,
}

/// The vote's outcome.
pub(super) struct Chosen {
    pub pose: Se3,
    /// Whether it beat the given translation (the edge vote, or the MI pair's agreement).
    pub passed: bool,
    /// Why, when the MI pair's agreement and not the edge vote passed it.
    pub note: Option<String>,
    /// The chosen MI candidate's even/odd spread, when one was chosen and halves were given.
    pub mi_spread: Option<Spread>,
    /// The MI search result with the higher window MI, voted or not (the stream's history).
    pub best_mi_translation: Option<Vector3<f64>>,
}

/// The candidates (Chamfer first), their votes, and the choice: of those that pass (the vote,
/// or [`TranslationCandidates::mi_pair`]), the one with the highest MI over the window; none passing, the Chamfer estimate with its votes
/// (the caller then publishes its rotation at the given translation). The vote only says a
/// translation beats the given one: it passed Chamfer translations 0.26-0.33 m off on
/// synthetic kitti-left whose MI candidates were 3-5 cm off.
pub(super) fn choose(
    vote: &Vote<'_>,
    chamfer: Se3,
    start: Vector3<f64>,
    set: TranslationCandidates,
    s: &MiSearch<'_>,
) -> Chosen {
    let checks = vote.checks;
    let mut candidates = vec![(chamfer, vote.votes_for(&chamfer), None)];
    let mi_search = |fr: &[CheckFrame], t: &Se3| mutual_information_sampled(fr, t, s.points);
    for from in [chamfer, s.second] {
        let mut mi = refine_pose(checks, &from, mi_search, 0.8, 0.2, 0.05);
        if set.mi_with_estimator_rotation {
            mi = Se3::from_parts(chamfer.rotation(), mi.translation());
        }
        let v = vote.votes_for(&mi);
        candidates.push((mi, v, Some(from)));
    }
    if set.start_translation {
        let at_start = Se3::from_parts(chamfer.rotation(), start);
        candidates.push((at_start, vote.votes_for(&at_start), None));
    }
    // Each candidate's MI over the window, once (both choices below rank by it).
    let mi: Vec<f64> =
        candidates.iter().map(|(t, _, _)| mutual_information(checks, t).unwrap_or(f64::NEG_INFINITY)).collect();
    // The given translation's MI, only where a rule compares with it (the stream's windows
    // skip it).
    let mi_given = match set.mi_pair || set.mi_rank {
        true => mutual_information(checks, &vote.given(&chamfer)).unwrap_or(f64::INFINITY),
        false => f64::NAN,
    };
    for (k, (t, v, _)) in candidates.iter().enumerate() {
        tracing::debug!(
            candidate = k,
            votes = count(v),
            of = v.len(),
            mi = mi[k],
            mi_given,
            t = ?t.translation().as_slice(),
            e_t = s.reference.map(|r| crate::metrics::extrinsic_error(t, &r).e_t_m),
            "translation candidates (0: Chamfer, 1-2: MI, 3: the start's when asked for)"
        );
    }
    let highest_mi = |a: &(usize, _), b: &(usize, _)| mi[a.0].total_cmp(&mi[b.0]);
    // The better MI search (the greedy search stops in local optima: streaming from the
    // recent median it stayed 3-5 cm off while the other landed within 1 cm, with the higher MI).
    let best_mi = candidates.iter().enumerate().skip(1).take(2).max_by(highest_mi).map(|(k, _)| k);
    let best_mi_translation = best_mi.map(|k| candidates[k].0.translation());
    let apart = (candidates[1].0.translation() - candidates[2].0.translation()).norm();
    let pair = best_mi.filter(|&k| set.mi_pair && apart <= MI_PAIR_AGREE_M && mi[k] > mi_given);
    let chosen = candidates
        .iter()
        .enumerate()
        .filter(|(k, (_, v, _))| passes(v) || Some(*k) == pair || (set.mi_rank && mi[*k] > mi_given))
        .max_by(highest_mi)
        .map(|(k, _)| k);
    let note = match (chosen, pair) {
        (Some(k), Some(p)) if k == p && !passes(&candidates[k].1) => Some(format!(
            "two MI searches agree within {:.1} cm (edge vote {}/{})",
            apart * 100.0,
            count(&candidates[k].1),
            candidates[k].1.len()
        )),
        (Some(k), _) if !passes(&candidates[k].1) => Some(format!(
            "the highest window MI of {} candidates (edge vote {}/{})",
            candidates.len(),
            count(&candidates[k].1),
            candidates[k].1.len()
        )),
        _ => None,
    };
    let passed = chosen.is_some();
    let (pose, _, from) = candidates.swap_remove(chosen.unwrap_or(0));
    // An MI pose's confidence: how far the same search from the same start lands on the
    // window's even and odd frames (the Chamfer per-frame spread says nothing of it).
    let mi_spread = match (from, s.halves) {
        (Some(from), Some((even, odd))) => {
            let on = |half: &[CheckFrame]| refine_pose(half, &from, mutual_information, 0.8, 0.2, 0.05);
            Some(Spread::between(&on(even), &on(odd)))
        }
        _ => None,
    };
    Chosen { pose, passed, note, mi_spread, best_mi_translation }
}
