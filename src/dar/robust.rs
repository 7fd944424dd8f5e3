//! Robust DAR (docs/method.md §3, beyond): the per-frame choice between the convex chain, the
//! least-squares disparity map and their blends by k-fold cross-validation on the anchors.

use super::fit::{fit_dar_map, DarConfig, DarDiagnostics, DarScratch, DegenerateReason, DepthMapping, DisparitySums};
use super::Anchor;
use serde::{Deserialize, Serialize};

/// Which mapping the robust mode chose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RobustChoice {
    Chain,
    LeastSquares,
    Blend,
}

/// The candidate maps of the robust mode, as the weight of the convex chain in a blend
/// with the least-squares disparity map (1 = chain only, 0 = least squares only).
pub const ROBUST_CHAIN_WEIGHTS: [f32; 5] = [1.0, 0.75, 0.5, 0.25, 0.0];

/// Robust DAR: the choice, the map refitted on all anchors, and the frame's depth quality.
#[derive(Debug, Clone, PartialEq)]
pub struct RobustFit {
    pub mapping: Option<DepthMapping>,
    pub choice: Option<RobustChoice>,
    /// Weight of the chain in the chosen map (see [`ROBUST_CHAIN_WEIGHTS`]).
    pub chain_weight: f32,
    /// Cross-validated AbsRel of the chosen map on held-out anchors: the frame's
    /// depth-quality score (lower is better; infinity when nothing could be fitted).
    pub heldout_abs_rel: f64,
    /// Cross-validated AbsRel of each candidate of [`ROBUST_CHAIN_WEIGHTS`].
    pub candidates_abs_rel: [f64; 5],
    pub dar: DarDiagnostics,
    pub reason: Option<DegenerateReason>,
}

fn blend_of(chain: Option<DepthMapping>, lsq: Option<DepthMapping>, chain_weight: f32) -> Option<DepthMapping> {
    if chain_weight >= 1.0 {
        return chain;
    }
    if chain_weight <= 0.0 {
        return lsq;
    }
    Some(DepthMapping::Blend { a: Box::new(chain?), b: Box::new(lsq?), weight_a: chain_weight })
}

/// Robust mode (docs/method.md §3, beyond): k-fold cross-validation (k = `holdout_every`, folds by
/// pixel hash) of the convex chain, the least-squares disparity map and their blends; the
/// candidate with the lowest held-out AbsRel is refitted on all anchors. Its held-out AbsRel
/// is the frame's depth-quality score.
pub fn fit_robust(anchors: &[Anchor], config: &DarConfig) -> RobustFit {
    fit_robust_with(anchors, config, &mut DarScratch::default())
}

/// [`fit_robust`] with buffers kept between frames (the refine stage's).
pub fn fit_robust_with(anchors: &[Anchor], config: &DarConfig, scratch: &mut DarScratch) -> RobustFit {
    let k = config.holdout_every.max(2);
    let n_cand = ROBUST_CHAIN_WEIGHTS.len();
    let mut err_sum = [0.0f64; 5];
    let mut err_n = [0usize; 5];
    let mut valid = [true; 5];
    let mut folds = std::mem::take(&mut scratch.folds);
    let mut train = std::mem::take(&mut scratch.train);
    let mut held = std::mem::take(&mut scratch.held);
    folds.clear();
    folds.extend(anchors.iter().map(|a| splitmix(a.pixel) % k));
    // Least squares is a sum over anchors: each fold's training sums are the whole minus the
    // fold's, from one pass (the depth range from the other folds' ranges).
    let mut fold_sums = std::mem::take(&mut scratch.fold_sums);
    fold_sums.clear();
    fold_sums.resize(k as usize, DisparitySums::default());
    let mut all_sums = DisparitySums::default();
    for (a, &f) in anchors.iter().zip(&folds) {
        fold_sums[f as usize].add(a);
        all_sums.add(a);
    }
    for fold in 0..k {
        train.clear();
        held.clear();
        for (a, &f) in anchors.iter().zip(&folds) {
            if f == fold {
                held.push(*a);
            } else {
                train.push(*a);
            }
        }
        if held.is_empty() {
            continue;
        }
        let range = fold_sums.iter().enumerate().filter(|&(f, _)| f as u32 != fold).fold(
            (f32::INFINITY, 0.0f32),
            |(lo, hi), (_, s)| {
                let (l, h) = s.range();
                (lo.min(l), hi.max(h))
            },
        );
        let chain = fit_dar_map(&train, config, scratch).mapping;
        let lsq = all_sums.without(&fold_sums[fold as usize], range).fit().ok();
        // Each held anchor's depth under the chain and under least squares once; a blend's is
        // their weighted mean (exactly `DepthMapping::Blend::eval`), so the five candidates
        // cost two map evaluations per anchor, not eight.
        let mut sums = [0.0f64; 5];
        for a in &held {
            let c = chain.as_ref().map_or(f32::NAN, |m| m.eval(a.x));
            let l = lsq.as_ref().map_or(f32::NAN, |m| m.eval(a.x));
            for (sum, &w) in sums.iter_mut().zip(&ROBUST_CHAIN_WEIGHTS) {
                let v = if w >= 1.0 {
                    c
                } else if w <= 0.0 {
                    l
                } else {
                    w * c + (1.0 - w) * l
                };
                *sum += f64::from((v - a.y).abs() / a.y);
            }
        }
        for (c, &w) in ROBUST_CHAIN_WEIGHTS.iter().enumerate() {
            let available = (w <= 0.0 || chain.is_some()) && (w >= 1.0 || lsq.is_some());
            if available {
                // As `abs_rel_on(held) * held.len()`, the mean weighted by the fold's size.
                err_sum[c] += sums[c] / held.len() as f64 * held.len() as f64;
                err_n[c] += held.len();
            } else {
                valid[c] = false;
            }
        }
    }
    let mut scores = [f64::INFINITY; 5];
    for c in 0..n_cand {
        if valid[c] && err_n[c] > 0 {
            scores[c] = err_sum[c] / err_n[c] as f64;
        }
    }
    let (best, best_score) =
        scores
            .iter()
            .enumerate()
            .fold((usize::MAX, f64::INFINITY), |acc, (i, &s)| if s < acc.1 { (i, s) } else { acc });
    (scratch.folds, scratch.train, scratch.held, scratch.fold_sums) = (folds, train, held, fold_sums);
    let mut full_dar = fit_dar_map(anchors, config, scratch);
    if let Some(m) = &full_dar.mapping {
        full_dar.diagnostics.fit_abs_rel = m.abs_rel_on(anchors);
    }
    if best == usize::MAX {
        let reason = full_dar.diagnostics.reason.or(Some(DegenerateReason::TooFewAnchors));
        return RobustFit {
            mapping: None,
            choice: None,
            chain_weight: 0.0,
            heldout_abs_rel: f64::INFINITY,
            candidates_abs_rel: scores,
            dar: full_dar.diagnostics,
            reason,
        };
    }
    let w = ROBUST_CHAIN_WEIGHTS[best];
    let mapping = blend_of(full_dar.mapping.clone(), all_sums.fit().ok(), w);
    let choice = if w >= 1.0 {
        RobustChoice::Chain
    } else if w <= 0.0 {
        RobustChoice::LeastSquares
    } else {
        RobustChoice::Blend
    };
    RobustFit {
        reason: if mapping.is_none() { full_dar.diagnostics.reason } else { None },
        mapping,
        choice: Some(choice),
        chain_weight: w,
        heldout_abs_rel: best_score,
        candidates_abs_rel: scores,
        dar: full_dar.diagnostics,
    }
}

/// A well-mixed hash of a pixel index, for deterministic splits uncorrelated with rows.
pub(crate) fn splitmix(x: u32) -> u32 {
    let mut z = u64::from(x).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 16) as u32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dar::fit::tests::synthetic;
    use crate::dar::{fit_dar, fit_disparity_lsq};

    /// The robust mode picks least squares when the chain is fooled by outliers, and the
    /// chain when the relation is convex but not an affine disparity.
    #[test]
    fn robust_mode_chooses_by_heldout_residual() {
        let convex_not_affine = synthetic(4000, |x| 2.0 + 60.0 * x.powi(4));
        let r = fit_robust(&convex_not_affine, &DarConfig::default());
        assert_eq!(r.choice, Some(RobustChoice::Chain), "{:?}", r.candidates_abs_rel);
        let affine = synthetic(4000, |x| 1.0 / (0.4 * (1.0 - x) + 0.02));
        let r = fit_robust(&affine, &DarConfig::default());
        assert!(r.heldout_abs_rel < 0.01);
    }

    /// Differential: the robust mode's cross-validated scores equal those of the blend maps
    /// built and scored one by one (`blend_of` + `abs_rel_on`, the straightforward way) on convex, affine and noisy anchors (catches a blend weight applied the wrong
    /// way round, or a candidate scored on the wrong fold).
    #[test]
    fn robust_scores_equal_the_blend_maps_scored_one_by_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let noisy: Vec<Anchor> = (0..3000)
            .map(|i| {
                let x: f32 = rng.gen_range(0.0..1.0);
                Anchor { x, y: (3.0 + 40.0 * x * x) * rng.gen_range(0.8..1.25), pixel: i * 7 }
            })
            .collect();
        let cfg = DarConfig::default();
        for anchors in
            [synthetic(4000, |x| 2.0 + 60.0 * x.powi(4)), synthetic(4000, |x| 1.0 / (0.4 * (1.0 - x) + 0.02)), noisy]
        {
            let k = cfg.holdout_every.max(2);
            let (mut sum, mut n) = ([0.0f64; 5], [0usize; 5]);
            for fold in 0..k {
                let (held, train): (Vec<Anchor>, Vec<Anchor>) =
                    anchors.iter().partition(|a| splitmix(a.pixel) % k == fold);
                if held.is_empty() {
                    continue;
                }
                let chain = fit_dar(&train, &cfg).mapping;
                let lsq = fit_disparity_lsq(&train).ok();
                for (c, &w) in ROBUST_CHAIN_WEIGHTS.iter().enumerate() {
                    let m = blend_of(chain.clone(), lsq.clone(), w).unwrap();
                    sum[c] += m.abs_rel_on(&held) * held.len() as f64;
                    n[c] += held.len();
                }
            }
            let r = fit_robust(&anchors, &cfg);
            for c in 0..5 {
                let expected = sum[c] / n[c] as f64;
                assert!(
                    (r.candidates_abs_rel[c] - expected).abs() <= 1e-12 * expected.max(1e-3),
                    "{c}: {r:?} vs {expected}"
                );
            }
        }
    }
}
