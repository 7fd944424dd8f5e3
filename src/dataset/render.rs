//! Training pairs rendered in the virtual camera (docs/method.md §4): the transforms of one
//! double-sided (or single-sided) draw, the two depth projections, and L_cloud's points, as
//! one [`PairRecord`] of the shard format ([`super`]).

use super::PairRecord;
use crate::diffmap::{render_training_pair, AugmentConfig, AugmentDraw};
use crate::geometry::{PinholeCamera, ZBuffer};
use ipc_schemas::PointXYZI;
use rand::Rng;

/// Renders training pairs of one rig's frames in the virtual camera (buffers reused).
pub struct PairRenderer {
    pub virtual_camera: PinholeCamera,
    pub augment: AugmentConfig,
    pub points_per_pair: usize,
    cdp: ZBuffer,
    ldp: ZBuffer,
}

impl PairRenderer {
    pub fn new(virtual_camera: PinholeCamera, augment: AugmentConfig, points_per_pair: usize) -> Self {
        Self {
            cdp: ZBuffer::for_camera(&virtual_camera),
            ldp: ZBuffer::for_camera(&virtual_camera),
            virtual_camera,
            augment,
            points_per_pair,
        }
    }

    /// One pair: `lidar_in_camera` = camera_from_lidar_gt * P and `camera_cloud` = Q, both in
    /// the real camera frame.
    pub fn render<R: Rng + ?Sized>(
        &mut self,
        rng: &mut R,
        lidar_in_camera: &[PointXYZI],
        camera_cloud: &[PointXYZI],
        frame: u32,
        pair: u32,
    ) -> PairRecord {
        let draw = AugmentDraw::sample(rng, &self.augment);
        self.render_drawn(rng, &draw, lidar_in_camera, camera_cloud, frame, pair)
    }

    /// [`PairRenderer::render`] with the pair's transforms drawn beforehand (the dataset draws
    /// them first when DAR is anchored at the pair's start); `rng` then draws L_cloud's points
    /// only, so `render` and `AugmentDraw::sample` + `render_drawn` give the same record.
    pub fn render_drawn<R: Rng + ?Sized>(
        &mut self,
        rng: &mut R,
        draw: &AugmentDraw,
        lidar_in_camera: &[PointXYZI],
        camera_cloud: &[PointXYZI],
        frame: u32,
        pair: u32,
    ) -> PairRecord {
        self.cdp.clear();
        self.ldp.clear();
        render_training_pair(
            draw,
            lidar_in_camera,
            camera_cloud,
            self.augment.mode,
            &self.virtual_camera,
            &mut self.cdp,
            &mut self.ldp,
        );
        let (mut pixels, mut ldp_m, mut cdp_m) = (Vec::new(), Vec::new(), Vec::new());
        for (p, d, _) in self.ldp.iter_filled() {
            pixels.push(p as u32);
            ldp_m.push(d);
            cdp_m.push(self.cdp.depth_m[p]);
        }
        // L_cloud's points: drawn from those in front of the camera (the loss measures how far
        // the correction moves what the camera sees), by rejection: no per-pair pass over the
        // scan (a 360° scan has about half its points in front; a scan without any gives none).
        let mut points = Vec::with_capacity(self.points_per_pair);
        if !lidar_in_camera.is_empty() {
            let mut tries = 0;
            while points.len() < self.points_per_pair && tries < 64 * self.points_per_pair {
                tries += 1;
                let p = &lidar_in_camera[rng.gen_range(0..lidar_in_camera.len())];
                if p.z > 1.0 && p.z.is_finite() {
                    points.push([p.x, p.y, p.z]);
                }
            }
        }
        PairRecord { frame, pair, t_cam: draw.t_cam, t_lidar: draw.t_lidar, pixels, ldp_m, cdp_m, points }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Drawing the transforms first and rendering them gives the record `render` gives for
    /// the same generator state (catches `render_drawn` drawing from the generator before
    /// L_cloud's points, which would give a dataset anchored at each pair's start other pairs
    /// than one anchored at the reference).
    #[test]
    fn rendering_a_drawn_pair_is_rendering_the_pair() {
        use rand::SeedableRng;
        let pts: Vec<PointXYZI> = (0..3000)
            .map(|i| PointXYZI::new((i % 50) as f32 - 25.0, ((i / 50) % 12) as f32 - 6.0, 4.0 + (i % 23) as f32, 0.0))
            .collect();
        let mut renderer = PairRenderer::new(PinholeCamera::virtual_camera(), AugmentConfig::default(), 16);
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut b = a.clone();
        for k in 0..4 {
            let whole = renderer.render(&mut a, &pts, &pts, 0, k);
            let draw = AugmentDraw::sample(&mut b, &renderer.augment);
            let drawn = renderer.render_drawn(&mut b, &draw, &pts, &pts, 0, k);
            assert_eq!(whole, drawn);
            assert!(whole.pixels.len() > 100 && whole.points.len() == 16);
        }
    }
}
