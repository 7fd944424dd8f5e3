//! The rotation polish by the depth-free checks: MI (a wide, reliable basin), then both checks
//! together. Each check alone has an optimum off the truth on some recordings (the edge score
//! on the synthetic rigs, by an amount that grows with the camera-LiDAR baseline; MI in pitch
//! on the real KITTI drive): BENCHMARKS.md, "The rotation polish by both checks".

use crate::geometry::Se3;
use crate::pose::{checks_combined, edge_score, mutual_information, refine_rotation_bounded, CheckFrame};

/// Trust regions of the rotation polish: MI at most this far from the estimate, degrees ...
pub const POLISH_MI_DEG: f64 = 2.0;
/// ... then both checks together ([`crate::pose::checks_combined`]: the edge score alone has
/// an optimum 0.15-0.35° off on synthetic rigs, MI alone 0.95° off in pitch on the real KITTI
/// drive) at most this far from MI's result.
pub const POLISH_EDGE_DEG: f64 = 1.0;

/// `from`'s rotation polished on `frames`: MI within [`POLISH_MI_DEG`], then the sum of both
/// checks, each relative to its value at MI's result ([`checks_combined`]), within
/// [`POLISH_EDGE_DEG`] (the edge score alone where MI cannot be measured).
pub fn polish_rotation(frames: &[CheckFrame], from: &Se3) -> Se3 {
    let mi = refine_rotation_bounded(frames, from, mutual_information, 0.5, 0.05, POLISH_MI_DEG);
    match (edge_score(frames, &mi), mutual_information(frames, &mi)) {
        (Some(e0), Some(m0)) if e0 > 0.0 && m0 > 0.0 => {
            let both = |f: &[CheckFrame], t: &Se3| checks_combined(f, t, e0, m0);
            refine_rotation_bounded(frames, &mi, both, 0.25, 0.05, POLISH_EDGE_DEG)
        }
        _ => refine_rotation_bounded(frames, &mi, edge_score, 0.25, 0.05, POLISH_EDGE_DEG),
    }
}
