//! Independent checks that need no depth network (beyond the paper): an
//! edge-alignment score (LiDAR range discontinuities against image gradients) and mutual
//! information between LiDAR reflectance and image intensity (Pandey et al.).

use crate::geometry::{PinholeCamera, PixelRounding, Se3};
use ipc_schemas::PointXYZI;

/// Per-frame data of the checks: the image's smoothed edge map and grey levels, and the
/// LiDAR points with their discontinuity weights.
#[derive(Clone)]
pub struct CheckFrame {
    pub camera: PinholeCamera,
    edges: Vec<f32>,
    grey: Vec<u8>,
    /// LiDAR points with a range discontinuity, and its weight.
    edge_points: Vec<(PointXYZI, f32)>,
    points: Vec<PointXYZI>,
    /// The largest reflectance in `points` (MI's reflectance scale).
    max_intensity: f32,
}

/// Minimum range jump to a neighbour in scan order that makes a point an edge, metres.
pub const EDGE_JUMP_M: f32 = 0.3;

impl CheckFrame {
    /// `image` must be undistorted and seen through `camera`; `points` in scan order (as
    /// every supported reader delivers them: neighbours along a ring are neighbours here).
    pub fn new<C: std::ops::Deref<Target = [u8]>>(
        points: &[PointXYZI],
        image: &image::ImageBuffer<image::Rgb<u8>, C>,
        camera: &PinholeCamera,
    ) -> Self {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let raw: &[u8] = image.as_raw();
        let grey: Vec<u8> = raw[..3 * w * h]
            .chunks_exact(3)
            .map(|p| ((u32::from(p[0]) * 77 + u32::from(p[1]) * 150 + u32::from(p[2]) * 29) >> 8) as u8)
            .collect();
        // Sobel magnitude, then two box blurs (radius 2) so the score is smooth in the pose.
        // Row slices of known length, so the inner loop has no bounds checks and vectorises
        // (the sums are of small integers: exact in f32 in any order).
        let mut edges = vec![0.0f32; w * h];
        for y in 1..h.saturating_sub(1) {
            let (a, b, c) = (&grey[(y - 1) * w..y * w], &grey[y * w..(y + 1) * w], &grey[(y + 1) * w..(y + 2) * w]);
            let out = &mut edges[y * w + 1..(y + 1) * w - 1];
            for (x, o) in out.iter_mut().enumerate() {
                // Pixel x + 1 of the row: its left neighbour is at x, its right at x + 2.
                let f = |r: &[u8], i: usize| f32::from(r[i]);
                let gx = f(a, x + 2) + 2.0 * f(b, x + 2) + f(c, x + 2) - f(a, x) - 2.0 * f(b, x) - f(c, x);
                let gy = f(c, x) + 2.0 * f(c, x + 1) + f(c, x + 2) - f(a, x) - 2.0 * f(a, x + 1) - f(a, x + 2);
                *o = (gx * gx + gy * gy).sqrt();
            }
        }
        let mut tmp = vec![0.0f32; w * h];
        for _ in 0..2 {
            box_blur(&mut edges, &mut tmp, w, h, 2);
        }
        let max = edges.iter().copied().fold(0.0f32, f32::max).max(1e-6);
        edges.iter_mut().for_each(|e| *e /= max);
        let range: Vec<f32> = points.iter().map(|p| (p.x * p.x + p.y * p.y + p.z * p.z).sqrt()).collect();
        let mut edge_points = Vec::new();
        for i in 1..points.len().saturating_sub(1) {
            let r = range[i];
            let jump = (range[i - 1] - r).max(range[i + 1] - r);
            // The nearer side of a discontinuity is the object's edge.
            if jump > EDGE_JUMP_M {
                edge_points.push((points[i], jump.min(10.0).sqrt()));
            }
        }
        let max_intensity = points.iter().map(|p| p.intensity).fold(0.0f32, f32::max);
        Self { camera: *camera, edges, grey, edge_points, points: points.to_vec(), max_intensity }
    }

    /// Edge points of this frame.
    pub fn edge_point_count(&self) -> usize {
        self.edge_points.len()
    }
}

/// Box blur of radius `r` (a window of 2r + 1, shrunk at the borders), rows then columns;
/// `tmp` is scratch of the image's size. The column pass runs along rows, one running sum per
/// column, in the same order of additions per column as a column-by-column pass.
fn box_blur(v: &mut [f32], tmp: &mut [f32], w: usize, h: usize, r: usize) {
    // The row pass is a running sum along each row: a chain of dependent additions. Eight rows
    // advance side by side so that their chains overlap in the CPU (each row's additions
    // stay in their order: the same values to the bit).
    const ROWS: usize = 8;
    for y0 in (0..h).step_by(ROWS) {
        let rows = ROWS.min(h - y0);
        let mut acc = [0.0f32; ROWS];
        for (k, acc) in acc.iter_mut().enumerate().take(rows) {
            let row = &v[(y0 + k) * w..(y0 + k + 1) * w];
            *acc = row[..(r + 1).min(w)].iter().sum();
        }
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            let n = (b - a + 1) as f32;
            for (k, acc) in acc.iter_mut().enumerate().take(rows) {
                let at = (y0 + k) * w;
                tmp[at + x] = *acc / n;
                if x + r + 1 < w {
                    *acc += v[at + x + r + 1];
                }
                if x >= r {
                    *acc -= v[at + x - r];
                }
            }
        }
    }
    let mut acc = vec![0.0f32; w];
    for y in 0..(r + 1).min(h) {
        acc.iter_mut().zip(&tmp[y * w..(y + 1) * w]).for_each(|(a, t)| *a += t);
    }
    for y in 0..h {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        let n = (b - a + 1) as f32;
        v[y * w..(y + 1) * w].iter_mut().zip(&acc).for_each(|(o, a)| *o = a / n);
        if y + r + 1 < h {
            let add = &tmp[(y + r + 1) * w..(y + r + 2) * w];
            acc.iter_mut().zip(add).for_each(|(a, t)| *a += t);
        }
        if y >= r {
            let sub = &tmp[(y - r) * w..(y - r + 1) * w];
            acc.iter_mut().zip(sub).for_each(|(a, t)| *a -= t);
        }
    }
}

/// The pixel (row-major index) a LiDAR point lands in, as [`crate::geometry::project_zbuffer`]
/// rounds it (no libm `round` per point: x86-64 without SSE4.1 has no inline one).
#[inline(always)]
fn project(px: &PixelRounding, width: usize, m: &[f32; 12], p: &PointXYZI) -> Option<usize> {
    let z = m[8] * p.x + m[9] * p.y + m[10] * p.z + m[11];
    if z < 0.5 {
        return None;
    }
    let x = m[0] * p.x + m[1] * p.y + m[2] * p.z + m[3];
    let y = m[4] * p.x + m[5] * p.y + m[6] * p.z + m[7];
    px.nearest(x, y, 1.0 / z).map(|(u, v)| v * width + u)
}

/// The edge-alignment score over a window: mean over frames of the weighted mean edge
/// strength under the projected LiDAR edge points (0..1, higher = better aligned). Frames
/// where fewer than 50 edge points land in the image are skipped; None if all are.
pub fn edge_score(frames: &[CheckFrame], camera_from_lidar: &Se3) -> Option<f64> {
    let m = camera_from_lidar.to_f32_3x4();
    let mut total = 0.0;
    let mut used = 0;
    for f in frames {
        let (mut s, mut wsum, mut n) = (0.0f64, 0.0f64, 0usize);
        let (px, width) = (PixelRounding::new(&f.camera), f.camera.width as usize);
        for (p, w) in &f.edge_points {
            if let Some(pix) = project(&px, width, &m, p) {
                s += f64::from(w * f.edges[pix]);
                wsum += f64::from(*w);
                n += 1;
            }
        }
        if n >= 50 && wsum > 0.0 {
            total += s / wsum;
            used += 1;
        }
    }
    (used > 0).then(|| total / used as f64)
}

/// Both checks as one score: the edge score and MI, each relative to its value `edge0`, `mi0`
/// at a reference pose (the polish's start), summed. Each check's optimum can sit off the
/// truth (the edge score's by 0.15-0.35° on the synthetic rigs, MI's by 0.95° in pitch on the
/// real KITTI drive), but mostly on axes where it is flat, while the other check is sharp
/// there: in the sum the sharper check decides each axis (`examples/check_landscape`). None
/// where either check is.
pub fn checks_combined(frames: &[CheckFrame], camera_from_lidar: &Se3, edge0: f64, mi0: f64) -> Option<f64> {
    Some(edge_score(frames, camera_from_lidar)? / edge0 + mutual_information(frames, camera_from_lidar)? / mi0)
}

/// Mutual information (nats) between LiDAR reflectance and image grey level at the projected
/// points, one 32x32 joint histogram over the window. None below 1000 points (MI on a
/// handful of points latches onto noise, docs/method.md §7).
pub fn mutual_information(frames: &[CheckFrame], camera_from_lidar: &Se3) -> Option<f64> {
    mutual_information_sampled(frames, camera_from_lidar, usize::MAX)
}

/// [`mutual_information`] over an even sample (every k-th point in scan order) of at most
/// `max_points` points per frame: the score of searches that compare nearby poses (about the
/// same number of points in view, so no bias correction is needed), at a fraction of the
/// cost. With all points, `mutual_information` itself.
pub fn mutual_information_sampled(frames: &[CheckFrame], camera_from_lidar: &Se3, max_points: usize) -> Option<f64> {
    mi_histogram(frames, camera_from_lidar, max_points).map(|(mi, _)| mi)
}

/// [`mutual_information`] over an even sample of at most `max_points` points per frame, less
/// its small-sample bias (Miller-Madow: each entropy estimate is low by (occupied bins - 1)
/// / 2N): the score of the global rotation search, which compares rotations that put very
/// different numbers of points into the image. Independent signals read 0.37 nats from a
/// 32x32 histogram of 1500 points (0.13 corrected: the first-order correction takes most,
/// not all, of a sparse histogram's bias; test `corrected_mi_of_independent_signals_is_near_zero`).
pub fn mutual_information_corrected(frames: &[CheckFrame], camera_from_lidar: &Se3, max_points: usize) -> Option<f64> {
    mi_histogram(frames, camera_from_lidar, max_points).map(|(mi, bias)| mi - bias)
}

/// MI of the joint histogram over (a sample of) the window's points, and its Miller-Madow
/// bias.
fn mi_histogram(frames: &[CheckFrame], camera_from_lidar: &Se3, max_points: usize) -> Option<(f64, f64)> {
    const BINS: usize = 32;
    let m = camera_from_lidar.to_f32_3x4();
    // Reflectance scale: KITTI 0..1, others 0..255.
    let max_i = frames.iter().map(|f| f.max_intensity).fold(0.0f32, f32::max).max(1e-6);
    let mut joint = [0u32; BINS * BINS];
    let mut n = 0u32;
    for f in frames {
        let stride = f.points.len().div_ceil(max_points.max(1)).max(1);
        let (px, width) = (PixelRounding::new(&f.camera), f.camera.width as usize);
        for p in f.points.iter().step_by(stride) {
            if let Some(pix) = project(&px, width, &m, p) {
                // Rounded as floor(a + 0.5) (a >= 0 here), without a libm call.
                let a = ((p.intensity / max_i).clamp(0.0, 1.0) * (BINS as f32 - 1.0) + 0.5) as i32 as usize;
                let b = usize::from(f.grey[pix]) * BINS / 256;
                joint[a * BINS + b] += 1;
                n += 1;
            }
        }
    }
    if n < 1000 {
        return None;
    }
    let nf = f64::from(n);
    let mut pa = [0.0f64; BINS];
    let mut pb = [0.0f64; BINS];
    for a in 0..BINS {
        for b in 0..BINS {
            let c = f64::from(joint[a * BINS + b]) / nf;
            pa[a] += c;
            pb[b] += c;
        }
    }
    let mut mi = 0.0;
    for a in 0..BINS {
        for b in 0..BINS {
            let c = f64::from(joint[a * BINS + b]) / nf;
            if c > 0.0 {
                mi += c * (c / (pa[a] * pb[b])).ln();
            }
        }
    }
    let occupied = |v: &[f64]| v.iter().filter(|&&c| c > 0.0).count() as f64;
    let m_ab = joint.iter().filter(|&&c| c > 0).count() as f64;
    // MI = H_a + H_b - H_ab; each plug-in entropy is low by (m - 1) / 2N.
    let bias = (m_ab - occupied(&pa) - occupied(&pb) + 1.0) / (2.0 * nf);
    Some((mi, bias))
}

/// Rotation-only refinement that maximises mutual information over the window: coordinate
/// search over yaw, pitch and roll (camera axes, rotating about the camera centre) with
/// steps from `start_step_deg` halving down to `min_step_deg`. Translation is kept: MI does
/// not constrain it (docs/method.md §7: 1.92° -> 0.82° in rotation, translation not improved).
pub fn refine_rotation_mi(frames: &[CheckFrame], init: &Se3, start_step_deg: f64, min_step_deg: f64) -> Se3 {
    refine_rotation(frames, init, mutual_information, start_step_deg, min_step_deg)
}

/// Rotation-only refinement that maximises the edge-alignment score over the window (the
/// same coordinate search as [`refine_rotation_mi`]); translation is kept.
pub fn refine_rotation_edges(frames: &[CheckFrame], init: &Se3, start_step_deg: f64, min_step_deg: f64) -> Se3 {
    refine_rotation(frames, init, edge_score, start_step_deg, min_step_deg)
}

/// Coordinate search over all six degrees of freedom maximising `score`: yaw, pitch, roll
/// about the camera centre in steps from `start_step_deg`, and the camera-frame translation
/// in steps from `start_step_m`, both halved until the rotation step is below
/// `min_step_deg`. Used with MI for the translation candidate of large-error runs (see
/// `WindowConfig::mi_translation`).
pub fn refine_pose(
    frames: &[CheckFrame],
    init: &Se3,
    score: impl Fn(&[CheckFrame], &Se3) -> Option<f64>,
    start_step_deg: f64,
    start_step_m: f64,
    min_step_deg: f64,
) -> Se3 {
    coordinate_search(frames, init, score, start_step_deg, Some(start_step_m), min_step_deg, f64::INFINITY)
}

/// `t` turned by yaw, pitch and roll (camera axes, degrees) about its camera centre: the
/// translation vector changes, the camera centre does not.
pub fn turned_about_camera_centre(t: &Se3, yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> Se3 {
    let d = crate::geometry::Perturbation { yaw_deg, pitch_deg, roll_deg, translation_m: [0.0; 3] }.to_se3();
    let centre = -(t.rotation().inverse() * t.translation());
    let r = d.rotation() * t.rotation();
    Se3::from_parts(r, -(r * centre))
}

/// The coordinate search of [`refine_pose`] (translation steps when `start_step_m` is set)
/// and [`refine_rotation_bounded`] (rotation only, at most `max_deg` from `init`).
fn coordinate_search(
    frames: &[CheckFrame],
    init: &Se3,
    score: impl Fn(&[CheckFrame], &Se3) -> Option<f64>,
    start_step_deg: f64,
    start_step_m: Option<f64>,
    min_step_deg: f64,
    max_deg: f64,
) -> Se3 {
    let Some(mut best) = score(frames, init) else { return *init };
    let mut t = *init;
    let (mut rs, mut ts) = (start_step_deg, start_step_m.unwrap_or(0.0));
    let axes = if start_step_m.is_some() { 6 } else { 3 };
    while rs >= min_step_deg {
        let mut improved = true;
        while improved {
            improved = false;
            for axis in 0..axes {
                for sign in [-1.0, 1.0] {
                    let candidate = match axis {
                        0 => turned_about_camera_centre(&t, sign * rs, 0.0, 0.0),
                        1 => turned_about_camera_centre(&t, 0.0, sign * rs, 0.0),
                        2 => turned_about_camera_centre(&t, 0.0, 0.0, sign * rs),
                        k => {
                            let mut v = nalgebra::Vector3::zeros();
                            v[k - 3] = sign * ts;
                            Se3::from_parts(t.rotation(), t.translation() + v)
                        }
                    };
                    if candidate.rotation().angle_to(&init.rotation()).to_degrees() > max_deg {
                        continue;
                    }
                    if let Some(s) = score(frames, &candidate) {
                        if s > best {
                            best = s;
                            t = candidate;
                            improved = true;
                        }
                    }
                }
            }
        }
        rs /= 2.0;
        ts /= 2.0;
    }
    t
}

/// Coordinate search over yaw, pitch, roll about the camera centre maximising `score`.
pub fn refine_rotation(
    frames: &[CheckFrame],
    init: &Se3,
    score: impl Fn(&[CheckFrame], &Se3) -> Option<f64>,
    start_step_deg: f64,
    min_step_deg: f64,
) -> Se3 {
    refine_rotation_bounded(frames, init, score, start_step_deg, min_step_deg, f64::INFINITY)
}

/// [`refine_rotation`] that never moves farther than `max_deg` (geodesic) from `init`: the
/// checks have spurious optima a few degrees away on real scenes (measured in
/// `examples/check_refine.rs`), so used after the pose estimator it is a local polish.
pub fn refine_rotation_bounded(
    frames: &[CheckFrame],
    init: &Se3,
    score: impl Fn(&[CheckFrame], &Se3) -> Option<f64>,
    start_step_deg: f64,
    min_step_deg: f64,
    max_deg: f64,
) -> Se3 {
    coordinate_search(frames, init, score, start_step_deg, None, min_step_deg, max_deg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The edge map as first written (3x3 Sobel by pixel, a column-by-column blur): the
    /// reference the row-wise version must equal to the bit.
    fn edges_reference(grey: &[u8], w: usize, h: usize) -> Vec<f32> {
        let mut edges = vec![0.0f32; w * h];
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let g =
                    |dx: isize, dy: isize| f32::from(grey[(y as isize + dy) as usize * w + (x as isize + dx) as usize]);
                let gx = g(1, -1) + 2.0 * g(1, 0) + g(1, 1) - g(-1, -1) - 2.0 * g(-1, 0) - g(-1, 1);
                let gy = g(-1, 1) + 2.0 * g(0, 1) + g(1, 1) - g(-1, -1) - 2.0 * g(0, -1) - g(1, -1);
                edges[y * w + x] = (gx * gx + gy * gy).sqrt();
            }
        }
        let r = 2;
        for _ in 0..2 {
            let mut tmp = vec![0.0f32; edges.len()];
            for y in 0..h {
                let row = &edges[y * w..(y + 1) * w];
                let mut acc: f32 = row[..(r + 1).min(w)].iter().sum();
                for x in 0..w {
                    let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
                    tmp[y * w + x] = acc / (b - a + 1) as f32;
                    if x + r + 1 < w {
                        acc += row[x + r + 1];
                    }
                    if x >= r {
                        acc -= row[x - r];
                    }
                }
            }
            for x in 0..w {
                let mut acc = 0.0f32;
                for y in 0..(r + 1).min(h) {
                    acc += tmp[y * w + x];
                }
                for y in 0..h {
                    let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
                    edges[y * w + x] = acc / (b - a + 1) as f32;
                    if y + r + 1 < h {
                        acc += tmp[(y + r + 1) * w + x];
                    }
                    if y >= r {
                        acc -= tmp[(y - r) * w + x];
                    }
                }
            }
        }
        let max = edges.iter().copied().fold(0.0f32, f32::max).max(1e-6);
        edges.iter_mut().for_each(|e| *e /= max);
        edges
    }

    /// Differential: the check frame's edge map equals the pixel-by-pixel reference to the bit
    /// on random images of awkward sizes (catches a Sobel tap off by one, a row pass that
    /// drops the last column, or a column pass that adds rows in another order).
    #[test]
    fn the_edge_map_equals_the_pixel_by_pixel_reference() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (w, h) in [(37u32, 23u32), (64, 3), (5, 40), (2, 2)] {
            let raw: Vec<u8> = (0..3 * w * h).map(|_| rng.gen()).collect();
            let image = image::RgbImage::from_raw(w, h, raw).unwrap();
            let cam = PinholeCamera::new(w, h, 30.0, 30.0, w as f64 / 2.0, h as f64 / 2.0);
            let f = CheckFrame::new(&[], &image, &cam);
            let expected = edges_reference(&f.grey, w as usize, h as usize);
            assert_eq!(f.edges.len(), expected.len());
            for (i, (a, b)) in f.edges.iter().zip(&expected).enumerate() {
                assert_eq!(a.to_bits(), b.to_bits(), "{w}x{h} pixel {i}: {a} vs {b}");
            }
        }
    }
}
