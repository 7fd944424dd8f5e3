//! Global rotation search for large initial errors (beyond the paper): mutual information
//! between LiDAR reflectance and image grey level (Pandey et al.) over a grid of rotations
//! about the camera centre, the best few refined by coordinate search. It runs before DAR,
//! whose anchors pair the wrong pixels with the wrong points when the initial rotation is
//! tens of degrees off (docs/method.md §3's circularity), and needs neither depth nor a network.
//!
//! Why MI and not the edge score: on synthetic kitti-left the edge score (and an edge-minus-
//! smooth-surface contrast on wide-blurred edge maps) has optima 10-14° off that outscore the
//! reference, while MI peaks at the reference and is below 75 % of that peak everywhere
//! beyond 3° (`cargo run --release --example global_landscape`). MI's own optimum sits up to
//! ~1° off on real frames (docs/method.md §7): the search only has to land in the pose estimator's
//! basin, which the later stages and the polish then refine.

use super::check::{mutual_information_corrected, refine_rotation_bounded, turned_about_camera_centre, CheckFrame};
use crate::geometry::Se3;

/// The rotations searched: a box of yaw (about the camera's y, panning), pitch (about x) and
/// roll (about z) around the initial rotation, in `step_deg` steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchBox {
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub step_deg: f64,
}

impl Default for SearchBox {
    /// Covers the paper's 2*[±30°, ±0.5 m] with docs/method.md §0's axis weights (yaw up to ±36°,
    /// pitch and roll up to ±12°), with margin.
    fn default() -> Self {
        Self { yaw_deg: 40.0, pitch_deg: 15.0, roll_deg: 15.0, step_deg: 2.0 }
    }
}

/// What the search found.
#[derive(Debug, Clone, Copy)]
pub struct GlobalSearch {
    /// The best rotation with the initial translation vector (the translation is not searched).
    pub camera_from_lidar: Se3,
    /// Bias-corrected MI over all points there, and at the initial extrinsic.
    pub score: f64,
    pub initial_score: f64,
    /// The best refined candidate at least `2 * step_deg` away from the winner: how
    /// distinct the winning optimum is.
    pub runner_up_score: f64,
    pub runner_up_deg: f64,
    /// Grid rotations scored.
    pub hypotheses: usize,
}

/// LiDAR points per frame sampled on the grid (the refinement uses all).
const GRID_POINTS: usize = 8000;
/// Grid maxima refined.
const CANDIDATES: usize = 10;

/// Searches `bx` around `init` on `frames`; None when no rotation puts enough LiDAR
/// points into the image to score (no structure, or no overlap anywhere in the box).
pub fn global_rotation_search(frames: &[CheckFrame], init: &Se3, bx: SearchBox) -> Option<GlobalSearch> {
    let axis = |half: f64| -> Vec<f64> {
        let n = (half / bx.step_deg).floor() as i64;
        (-n..=n).map(|k| k as f64 * bx.step_deg).collect()
    };
    let (yaws, pitches, rolls) = (axis(bx.yaw_deg), axis(bx.pitch_deg), axis(bx.roll_deg));
    let dims = [yaws.len(), pitches.len(), rolls.len()];
    let at = |c: [usize; 3]| (c[0] * dims[1] + c[1]) * dims[2] + c[2];
    // NaN where no rotation could be scored.
    let mut scores = vec![f64::NAN; dims[0] * dims[1] * dims[2]];
    for (i, &y) in yaws.iter().enumerate() {
        for (j, &p) in pitches.iter().enumerate() {
            for (k, &r) in rolls.iter().enumerate() {
                if let Some(s) =
                    mutual_information_corrected(frames, &turned_about_camera_centre(init, y, p, r), GRID_POINTS)
                {
                    scores[at([i, j, k])] = s;
                }
            }
        }
    }
    let hypotheses = scores.len();
    let picked = grid_candidates(&scores, dims, CANDIDATES);
    let full = |f: &[CheckFrame], t: &Se3| mutual_information_corrected(f, t, usize::MAX);
    let mut refined: Vec<(f64, Se3)> = picked
        .iter()
        .filter_map(|c| {
            let start = turned_about_camera_centre(init, yaws[c[0]], pitches[c[1]], rolls[c[2]]);
            let fine = refine_rotation_bounded(frames, &start, full, bx.step_deg / 2.0, 0.25, 1.5 * bx.step_deg);
            Some((full(frames, &fine)?, fine))
        })
        .collect();
    refined.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (score, best) = *refined.first()?;
    let (runner_up_score, runner_up_deg) = refined
        .iter()
        .map(|(s, t)| (*s, t.rotation().angle_to(&best.rotation()).to_degrees()))
        .find(|(_, d)| *d > 2.0 * bx.step_deg)
        .unwrap_or((f64::NAN, f64::NAN));
    Some(GlobalSearch {
        camera_from_lidar: Se3::from_parts(best.rotation(), init.translation()),
        score,
        initial_score: full(frames, init).unwrap_or(f64::NAN),
        runner_up_score,
        runner_up_deg,
        hypotheses,
    })
}

/// The grid cells the refinement starts from: the `n` best local maxima (no scored neighbour
/// within one cell on every axis scores higher) that are more than two cells apart on some
/// axis. Local maxima, not merely the best cells: a broad wrong optimum fills the top of the
/// ranking with its own cells, while the true optimum is sharp and its nearest cell can sit a
/// half step off its peak (on a 1600-px nuScenes camera 1° is ~22 px), scoring below that
/// plateau (`examples/global_probe.rs`).
fn grid_candidates(scores: &[f64], dims: [usize; 3], n: usize) -> Vec<[usize; 3]> {
    let at = |c: [usize; 3]| (c[0] * dims[1] + c[1]) * dims[2] + c[2];
    let near = |v: usize, d: usize| v.saturating_sub(1)..=(v + 1).min(d - 1);
    let mut maxima: Vec<(f64, [usize; 3])> = Vec::new();
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                let s = scores[at([i, j, k])];
                if s.is_nan() {
                    continue;
                }
                let higher = near(i, dims[0])
                    .any(|a| near(j, dims[1]).any(|b| near(k, dims[2]).any(|c| scores[at([a, b, c])] > s)));
                if !higher {
                    maxima.push((s, [i, j, k]));
                }
            }
        }
    }
    maxima.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut picked: Vec<[usize; 3]> = Vec::new();
    for (_, c) in maxima {
        if picked.iter().all(|q| (0..3).any(|a| c[a].abs_diff(q[a]) > 2)) {
            picked.push(c);
            if picked.len() == n {
                break;
            }
        }
    }
    picked
}

#[cfg(test)]
mod tests {
    use super::grid_candidates;

    /// A broad optimum (scores falling slowly around yaw cell 5) beside a sharp one at yaw
    /// cell 15 whose best cell scores below the broad one's top dozen cells: the sharp optimum
    /// must be a candidate. Catches candidates taken as the best-scoring cells (the broad
    /// optimum's own cells, three apart, took every slot: nuScenes-front's wrong turns).
    #[test]
    fn a_sharp_optimum_below_a_broad_one_is_still_a_candidate() {
        let dims = [21, 7, 7];
        let at = |c: [usize; 3]| (c[0] * dims[1] + c[1]) * dims[2] + c[2];
        let mut scores = vec![0.0; dims[0] * dims[1] * dims[2]];
        for i in 0..dims[0] {
            for j in 0..dims[1] {
                for k in 0..dims[2] {
                    let d2 =
                        |c: [f64; 3]| (i as f64 - c[0]).powi(2) + (j as f64 - c[1]).powi(2) + (k as f64 - c[2]).powi(2);
                    let broad = 0.47 - 0.001 * d2([5.0, 3.0, 3.0]);
                    let sharp = 0.45 - 0.05 * d2([15.0, 3.0, 3.0]);
                    scores[at([i, j, k])] = broad.max(sharp);
                }
            }
        }
        // Unscorable cells (no points in view) are never candidates.
        scores[at([0, 0, 0])] = f64::NAN;
        let picked = grid_candidates(&scores, dims, 3);
        assert_eq!(picked[0], [5, 3, 3], "the best local maximum comes first");
        assert!(picked.contains(&[15, 3, 3]), "the sharp optimum is missing: {picked:?}");
        // What the candidates were before: the best cells more than two apart.
        let mut ranked: Vec<(f64, [usize; 3])> = (0..dims[0])
            .flat_map(|i| (0..dims[1]).flat_map(move |j| (0..dims[2]).map(move |k| [i, j, k])))
            .map(|c| (scores[at(c)], c))
            .filter(|(s, _)| !s.is_nan())
            .collect();
        ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut best_cells: Vec<[usize; 3]> = Vec::new();
        for (_, c) in ranked {
            if best_cells.len() < 3 && best_cells.iter().all(|q| (0..3).any(|a| c[a].abs_diff(q[a]) > 2)) {
                best_cells.push(c);
            }
        }
        assert!(!best_cells.contains(&[15, 3, 3]), "the test no longer shows the failure it guards against");
    }

    /// Candidates are local maxima more than two cells apart, at most `n` of them, and none
    /// on a cell that could not be scored.
    #[test]
    fn candidates_are_separated_scored_local_maxima() {
        let dims = [9, 5, 5];
        let at = |c: [usize; 3]| (c[0] * dims[1] + c[1]) * dims[2] + c[2];
        // A noisy landscape from a fixed hash.
        let scores: Vec<f64> = (0..dims[0] * dims[1] * dims[2])
            .map(|n| if n % 17 == 3 { f64::NAN } else { ((n as u64).wrapping_mul(2654435761) % 1000) as f64 / 1000.0 })
            .collect();
        let picked = grid_candidates(&scores, dims, 4);
        assert!(!picked.is_empty() && picked.len() <= 4);
        for (m, c) in picked.iter().enumerate() {
            let s = scores[at(*c)];
            assert!(!s.is_nan());
            for (a, b, k) in (c[0].saturating_sub(1)..=(c[0] + 1).min(8))
                .flat_map(|a| (c[1].saturating_sub(1)..=(c[1] + 1).min(4)).map(move |b| (a, b)))
                .flat_map(|(a, b)| (c[2].saturating_sub(1)..=(c[2] + 1).min(4)).map(move |k| (a, b, k)))
            {
                let n = scores[at([a, b, k])];
                assert!(n.is_nan() || n <= s, "{c:?} is not a local maximum");
            }
            for q in &picked[..m] {
                assert!((0..3).any(|a| c[a].abs_diff(q[a]) > 2), "{c:?} and {q:?} are too close");
            }
        }
    }
}
