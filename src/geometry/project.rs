//! Z-buffer projection of a point cloud into a camera: the nearest point per pixel wins.
//!
//! The buffers are allocated once ([`ZBuffer::new`]) and refilled per frame; projection
//! does not allocate. Depth is the camera-frame z in metres; 0 means "no point".

use super::{PinholeCamera, Se3};
use ipc_schemas::PointXYZI;

/// Points nearer than this (metres, along the optical axis) are not projected.
pub const MIN_DEPTH_M: f32 = 0.1;

/// A depth image with the index of the point that produced each pixel.
#[derive(Debug, Clone)]
pub struct ZBuffer {
    pub width: u32,
    pub height: u32,
    /// Depth in metres per pixel, row-major; 0 = empty.
    pub depth_m: Vec<f32>,
    /// Index into the projected cloud per pixel; `u32::MAX` = empty.
    pub index: Vec<u32>,
    /// The pixels [`project_zbuffer`] filled since the last clear, so that a clear resets
    /// only those (a KITTI frame fills ~20k of 466k pixels: the full reset was 3.7 MB of
    /// stores per projection). At most an eighth of the pixels (reserved once: projecting
    /// never allocates); beyond that, or after a direct write, `filled_complete` is false and
    /// the next clear resets everything.
    filled_pixels: Vec<u32>,
    filled_complete: bool,
}

impl ZBuffer {
    pub fn new(width: u32, height: u32) -> Self {
        let n = (width as usize) * (height as usize);
        Self {
            width,
            height,
            depth_m: vec![0.0; n],
            index: vec![u32::MAX; n],
            filled_pixels: Vec::with_capacity(Self::filled_limit(n)),
            filled_complete: true,
        }
    }

    pub fn for_camera(camera: &PinholeCamera) -> Self {
        Self::new(camera.width, camera.height)
    }

    /// Empties every pixel. Code that writes `depth_m` or `index` itself must call
    /// [`ZBuffer::forget_filled`] first, or this clear may miss its pixels.
    pub fn clear(&mut self) {
        if self.filled_complete {
            for &p in &self.filled_pixels {
                self.depth_m[p as usize] = 0.0;
                self.index[p as usize] = u32::MAX;
            }
        } else {
            self.depth_m.fill(0.0);
            self.index.fill(u32::MAX);
        }
        self.filled_pixels.clear();
        self.filled_complete = true;
    }

    /// Makes the next [`ZBuffer::clear`] reset every pixel (after writing pixels directly).
    pub fn forget_filled(&mut self) {
        self.filled_complete = false;
    }

    fn filled_limit(pixels: usize) -> usize {
        pixels / 8
    }

    /// Notes a pixel that went from empty to filled.
    #[inline]
    fn note_filled(&mut self, pix: usize) {
        if self.filled_complete {
            if self.filled_pixels.len() < Self::filled_limit(self.depth_m.len()) {
                self.filled_pixels.push(pix as u32);
            } else {
                self.filled_complete = false;
            }
        }
    }

    /// Number of non-empty pixels.
    pub fn filled(&self) -> usize {
        self.depth_m.iter().filter(|d| **d > 0.0).count()
    }

    /// Iterates over non-empty pixels as (pixel index, depth, point index).
    pub fn iter_filled(&self) -> impl Iterator<Item = (usize, f32, u32)> + '_ {
        // A projection fills a few percent of the pixels: skip 16 at a time where all are
        // empty (the OR of their bits vectorises; depths are >= 0, so empty is all-zero bits).
        const CHUNK: usize = 16;
        self.depth_m
            .chunks(CHUNK)
            .enumerate()
            .filter(|(_, c)| c.iter().fold(0u32, |acc, d| acc | d.to_bits()) != 0)
            .flat_map(move |(k, c)| {
                let base = k * CHUNK;
                c.iter().enumerate().filter(|(_, d)| **d > 0.0).map(move |(j, d)| (base + j, *d, self.index[base + j]))
            })
    }
}

/// The nearest pixel of a camera-frame point, in f32 without a libm call (x86-64 without
/// SSE4.1 has no inline floor; a `floor` per point was ~5 % of the refine stage). Pixel centres
/// are at integer coordinates: the nearest is floor(u + 0.5); the bounds test on u + 0.5 is the
/// same test as on its floor (width and height are integers), and after it truncation is floor.
#[derive(Debug, Clone, Copy)]
pub struct PixelRounding {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    w: f32,
    h: f32,
}

impl PixelRounding {
    pub fn new(camera: &PinholeCamera) -> Self {
        Self {
            fx: camera.fx as f32,
            fy: camera.fy as f32,
            cx: camera.cx as f32 + 0.5,
            cy: camera.cy as f32 + 0.5,
            w: camera.width as f32,
            h: camera.height as f32,
        }
    }

    /// (column, row) of the pixel nearest to (x, y) at inverse depth `inv_z`, or None outside
    /// the image (NaN and infinities included).
    #[inline(always)]
    pub fn nearest(&self, x: f32, y: f32, inv_z: f32) -> Option<(usize, usize)> {
        let u = self.fx * x * inv_z + self.cx;
        let v = self.fy * y * inv_z + self.cy;
        // Through i32: f32 -> u64 has no single instruction before AVX-512 (and u, v are
        // below the image size here).
        (u >= 0.0 && v >= 0.0 && u < self.w && v < self.h).then_some((u as i32 as usize, v as i32 as usize))
    }
}

/// Projects `points` (in frame `b`) through `camera_from_b` into a pinhole `camera` (no
/// distortion: undistort images first). Pixel centres are at integer coordinates: a point
/// lands in the pixel whose centre is nearest. Non-finite points are skipped.
/// Returns the number of points that landed in the image.
pub fn project_zbuffer(points: &[PointXYZI], camera_from_b: &Se3, camera: &PinholeCamera, out: &mut ZBuffer) -> usize {
    if out.width != camera.width || out.height != camera.height {
        *out = ZBuffer::for_camera(camera);
    } else {
        out.clear();
    }
    let m = camera_from_b.to_f32_3x4();
    let pixels = PixelRounding::new(camera);
    let width = camera.width as usize;
    let mut landed = 0;
    for (i, p) in points.iter().enumerate() {
        let z = m[8] * p.x + m[9] * p.y + m[10] * p.z + m[11];
        // Also false for NaN.
        if !(z >= MIN_DEPTH_M && z.is_finite()) {
            continue;
        }
        let x = m[0] * p.x + m[1] * p.y + m[2] * p.z + m[3];
        let y = m[4] * p.x + m[5] * p.y + m[6] * p.z + m[7];
        let Some((u, v)) = pixels.nearest(x, y, 1.0 / z) else { continue };
        landed += 1;
        let pix = v * width + u;
        let d = out.depth_m[pix];
        if d == 0.0 {
            out.depth_m[pix] = z;
            out.index[pix] = i as u32;
            out.note_filled(pix);
        } else if z < d {
            out.depth_m[pix] = z;
            out.index[pix] = i as u32;
        }
    }
    landed
}

/// Brute-force reference for tests: same semantics, in f64, one point at a time.
pub fn project_zbuffer_reference(points: &[PointXYZI], camera_from_b: &Se3, camera: &PinholeCamera) -> ZBuffer {
    let mut out = ZBuffer::for_camera(camera);
    for (i, p) in points.iter().enumerate() {
        if !p.is_finite() {
            continue;
        }
        let q = camera_from_b.transform_point(&nalgebra::Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z)));
        if q.z < f64::from(MIN_DEPTH_M) {
            continue;
        }
        let u = (camera.fx * q.x / q.z + camera.cx).round();
        let v = (camera.fy * q.y / q.z + camera.cy).round();
        if u < 0.0 || v < 0.0 || u >= f64::from(camera.width) || v >= f64::from(camera.height) {
            continue;
        }
        let pix = v as usize * camera.width as usize + u as usize;
        let z = q.z as f32;
        if out.depth_m[pix] == 0.0 || z < out.depth_m[pix] {
            out.depth_m[pix] = z;
            out.index[pix] = i as u32;
        }
    }
    out
}

/// How a camera depth cloud Q is sampled from a metric depth image: the stages' and the
/// learned module's (`dstcalib.sb.camera_cloud`) contract.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraCloudConfig {
    /// The camera depth cloud takes every `q_stride`-th pixel in both directions.
    pub q_stride: usize,
    /// Camera depth farther than this is left out of Q, metres.
    pub max_depth_m: f32,
}

/// The camera depth cloud of `depth_m` sampled by `config` into `out` (cleared first):
/// [`backproject_depth`] without the points beyond `config.max_depth_m`.
pub fn camera_cloud(depth_m: &[f32], camera: &PinholeCamera, config: &CameraCloudConfig, out: &mut Vec<PointXYZI>) {
    backproject_depth(depth_m, camera, config.q_stride, out);
    let max = config.max_depth_m;
    out.retain(|p| p.z < max);
}

/// Back-projects a metric depth image (z in metres, 0 = none) seen through an undistorted
/// `camera` into a camera-frame cloud, taking every `stride`-th pixel in both directions.
/// Clears `out` first; intensity is 0.
pub fn backproject_depth(depth_m: &[f32], camera: &PinholeCamera, stride: usize, out: &mut Vec<PointXYZI>) {
    out.clear();
    let stride = stride.max(1);
    let (w, h) = (camera.width as usize, camera.height as usize);
    let (ifx, ify) = (1.0 / camera.fx as f32, 1.0 / camera.fy as f32);
    let (cx, cy) = (camera.cx as f32, camera.cy as f32);
    for v in (0..h).step_by(stride) {
        for u in (0..w).step_by(stride) {
            let z = depth_m[v * w + u];
            if z > 0.0 && z.is_finite() {
                out.push(PointXYZI::new((u as f32 - cx) * ifx * z, (v as f32 - cy) * ify * z, z, 0.0));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};

    /// Differential test against the f64 reference: catches off-by-half-pixel rounding,
    /// a z-test that keeps the farthest point, or a row/column swap.
    #[test]
    fn zbuffer_matches_reference() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let cam = PinholeCamera::new(160, 90, 120.0, 118.0, 80.3, 44.7);
        let pts: Vec<PointXYZI> = (0..20_000)
            .map(|_| {
                PointXYZI::new(rng.gen_range(-20.0..20.0), rng.gen_range(-20.0..20.0), rng.gen_range(-5.0..40.0), 0.5)
            })
            .collect();
        let t = Se3::from_euler_zyx_deg([3.0, -2.0, 1.0], Vector3::new(0.1, -0.2, 0.3));
        let mut zb = ZBuffer::new(1, 1);
        project_zbuffer(&pts, &t, &cam, &mut zb);
        let reference = project_zbuffer_reference(&pts, &t, &cam);
        let mut mismatches = 0;
        for i in 0..zb.depth_m.len() {
            if (zb.depth_m[i] - reference.depth_m[i]).abs() > 1e-3 {
                mismatches += 1;
            }
        }
        // f32 vs f64 may move a point sitting exactly on a pixel border: allow a handful.
        assert!(mismatches < 5, "{mismatches} pixels differ");
        assert!(zb.filled() > 1000);
    }

    /// A reused buffer (cleared sparsely after a sparse projection, fully after a dense one or
    /// after `forget_filled`) holds exactly what a fresh one does: catches a stale pixel from
    /// an earlier frame.
    #[test]
    fn a_reused_zbuffer_equals_a_fresh_one() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let cam = PinholeCamera::new(160, 90, 120.0, 118.0, 80.3, 44.7);
        let mut zb = ZBuffer::new(1, 1);
        // Dense, sparse, sparse elsewhere, dense, sparse, then a direct write the buffer is told of.
        for (k, n) in [20_000usize, 300, 300, 20_000, 50, 300].into_iter().enumerate() {
            let pts: Vec<PointXYZI> = (0..n)
                .map(|_| {
                    PointXYZI::new(
                        rng.gen_range(-20.0..20.0),
                        rng.gen_range(-10.0..10.0),
                        rng.gen_range(1.0..40.0),
                        0.0,
                    )
                })
                .collect();
            let t = Se3::from_euler_zyx_deg([k as f64, 0.0, 0.0], Vector3::zeros());
            if k == 5 {
                zb.depth_m[7] = 3.0;
                zb.forget_filled();
            }
            let landed = project_zbuffer(&pts, &t, &cam, &mut zb);
            let mut fresh = ZBuffer::new(1, 1);
            assert_eq!(project_zbuffer(&pts, &t, &cam, &mut fresh), landed);
            assert!(
                zb.depth_m == fresh.depth_m && zb.index == fresh.index,
                "projection {k} ({n} points) left stale pixels"
            );
        }
    }

    /// `iter_filled` (which skips empty runs of 16 pixels) lists exactly the pixels a plain
    /// scan finds, in order, on a buffer whose size is not a multiple of 16 and whose filled
    /// pixels sit at chunk borders and at the very end: catches a chunk's offset applied
    /// wrongly or a short last chunk dropped.
    #[test]
    fn iter_filled_lists_every_filled_pixel_in_order() {
        let mut zb = ZBuffer::new(37, 5);
        let n = zb.depth_m.len();
        for (k, pix) in [0usize, 15, 16, 17, 31, 32, 100, n - 2, n - 1].into_iter().enumerate() {
            zb.depth_m[pix] = 1.0 + k as f32;
            zb.index[pix] = 1000 + k as u32;
        }
        let plain: Vec<(usize, f32, u32)> =
            (0..n).filter(|&i| zb.depth_m[i] > 0.0).map(|i| (i, zb.depth_m[i], zb.index[i])).collect();
        assert_eq!(zb.iter_filled().collect::<Vec<_>>(), plain);
        assert_eq!(plain.len(), 9);
    }

    /// Back-projecting a rendered depth image and projecting again gives the same image.
    #[test]
    fn backprojection_inverts_projection() {
        let cam = PinholeCamera::new(64, 48, 50.0, 50.0, 32.0, 24.0);
        let depth: Vec<f32> = (0..64 * 48).map(|i| 2.0 + (i % 7) as f32).collect();
        let mut cloud = Vec::new();
        backproject_depth(&depth, &cam, 1, &mut cloud);
        assert_eq!(cloud.len(), 64 * 48);
        let mut zb = ZBuffer::for_camera(&cam);
        project_zbuffer(&cloud, &Se3::identity(), &cam, &mut zb);
        for (a, b) in zb.depth_m.iter().zip(&depth) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn nearest_point_wins_and_nan_is_skipped() {
        let cam = PinholeCamera::new(10, 10, 10.0, 10.0, 5.0, 5.0);
        let pts = [
            PointXYZI::new(0.0, 0.0, 5.0, 0.0),
            PointXYZI::new(0.0, 0.0, 2.0, 0.0),
            PointXYZI::new(0.0, 0.0, 9.0, 0.0),
            PointXYZI::new(f32::NAN, 0.0, 1.0, 0.0),
            PointXYZI::new(0.0, 0.0, -3.0, 0.0),
        ];
        let mut zb = ZBuffer::for_camera(&cam);
        let landed = project_zbuffer(&pts, &Se3::identity(), &cam, &mut zb);
        assert_eq!(landed, 3);
        assert_eq!(zb.depth_m[5 * 10 + 5], 2.0);
        assert_eq!(zb.index[5 * 10 + 5], 1);
        assert_eq!(zb.filled(), 1);
    }
}
