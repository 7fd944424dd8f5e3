//! Global rotation search for large initial errors (beyond the paper): mutual information
//! between LiDAR reflectance and image grey level (Pandey et al.) over a grid of rotations
//! about the camera centre, the best few refined by coordinate search. It runs before DAR,
//! whose anchors pair the wrong pixels with the wrong points when the initial rotation is
//! tens of degrees off (METHOD §3's circularity), and needs neither depth nor a network.
//!
//! Why MI and not the edge score: on synthetic kitti-left the edge score (and an edge-minus-
//! smooth-surface contrast on wide-blurred edge maps) has optima 10-14° off that outscore the
//! reference, while MI peaks at the reference and is below 75 % of that peak everywhere
//! beyond 3° (`cargo run --release --example global_landscape`). MI's own optimum sits up to
//! ~1° off on real frames (METHOD §7): the search only has to land in the pose estimator's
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
    /// Covers the paper's 2*[±30°, ±0.5 m] with METHOD §0's axis weights (yaw up to ±36°,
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
const CANDIDATES: usize = 6;

/// Searches `bx` around `init` on `frames`; None when no rotation puts enough LiDAR
/// points into the image to score (no structure, or no overlap anywhere in the box).
pub fn global_rotation_search(frames: &[CheckFrame], init: &Se3, bx: SearchBox) -> Option<GlobalSearch> {
    let axis = |half: f64| -> Vec<f64> {
        let n = (half / bx.step_deg).floor() as i64;
        (-n..=n).map(|k| k as f64 * bx.step_deg).collect()
    };
    let (yaws, pitches, rolls) = (axis(bx.yaw_deg), axis(bx.pitch_deg), axis(bx.roll_deg));
    let mut grid: Vec<(f64, [usize; 3])> = Vec::with_capacity(yaws.len() * pitches.len() * rolls.len());
    for (i, &y) in yaws.iter().enumerate() {
        for (j, &p) in pitches.iter().enumerate() {
            for (k, &r) in rolls.iter().enumerate() {
                if let Some(s) =
                    mutual_information_corrected(frames, &turned_about_camera_centre(init, y, p, r), GRID_POINTS)
                {
                    grid.push((s, [i, j, k]));
                }
            }
        }
    }
    let hypotheses = yaws.len() * pitches.len() * rolls.len();
    grid.sort_by(|a, b| b.0.total_cmp(&a.0));
    // The best grid cells that are not within 2 cells of a better one.
    let mut picked: Vec<[usize; 3]> = Vec::new();
    for (_, c) in &grid {
        if picked.iter().all(|q| (0..3).any(|a| c[a].abs_diff(q[a]) > 2)) {
            picked.push(*c);
            if picked.len() == CANDIDATES {
                break;
            }
        }
    }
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
