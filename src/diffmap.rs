//! The difference map, the single-branch network's input (docs/method.md §5), and the double-sided
//! augmentation sampler that renders training pairs (docs/method.md §4). Pure functions.

use crate::geometry::{project_zbuffer, sample_perturbation, PerturbRange, PinholeCamera, Se3, ZBuffer};
use ipc_schemas::PointXYZI;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Difference-map parameters; both are written into a model's metadata.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DiffMapConfig {
    /// e_tar, the target translation accuracy in metres (default 0.1).
    pub e_tar_m: f32,
    /// Per-channel scale so the network sees O(1) values (default 1/80 m each).
    pub channel_scale: [f32; 3],
    /// [Δ]+ clamped to ±this many metres before scaling (none: unclamped, as models trained
    /// before it existed). Occlusion edges and sky give |Δ| of tens of metres; unclamped they
    /// drown the decimetre differences that carry the translation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta_clip_m: Option<f32>,
}

impl Default for DiffMapConfig {
    fn default() -> Self {
        Self { e_tar_m: 0.1, channel_scale: [1.0 / 80.0; 3], delta_clip_m: None }
    }
}

/// `D = (L, [Δ]+, [Δ]-)` in channel-major order (3 x H x W) into `out`.
/// L = LDP, C = CDP (metres, 0 = no data), Δ = L - C where both are valid;
/// [Δ]+ = Δ where |Δ| > e_tar, [Δ]- = Δ where |Δ| <= e_tar. Pixels without a LiDAR point
/// are 0 in all channels.
pub fn difference_map(ldp_m: &[f32], cdp_m: &[f32], config: &DiffMapConfig, out: &mut [f32]) {
    let n = ldp_m.len();
    assert_eq!(cdp_m.len(), n, "LDP and CDP must have the same size");
    assert_eq!(out.len(), 3 * n, "output must be 3 x H x W");
    let (c0, rest) = out.split_at_mut(n);
    let (c1, c2) = rest.split_at_mut(n);
    for i in 0..n {
        [c0[i], c1[i], c2[i]] = difference_pixel(ldp_m[i], cdp_m[i], config);
    }
}

/// The three channels of D at one pixel (the rule of [`difference_map`]).
#[inline]
fn difference_pixel(l: f32, c: f32, config: &DiffMapConfig) -> [f32; 3] {
    let [s0, s1, s2] = config.channel_scale;
    if l <= 0.0 {
        return [0.0; 3];
    }
    if c <= 0.0 {
        return [l * s0, 0.0, 0.0];
    }
    let delta = l - c;
    if delta.abs() > config.e_tar_m {
        let clipped = match config.delta_clip_m {
            Some(c) => delta.clamp(-c, c),
            None => delta,
        };
        [l * s0, clipped * s1, 0.0]
    } else {
        [l * s0, 0.0, delta * s2]
    }
}

/// [`difference_map`] of a sparse LDP: `ldp_m[k]` and `cdp_m[k]` at pixel `pixels[k]` of a
/// `width` x `height` image, every other pixel empty (how the training data stores a pair).
pub fn difference_map_sparse(
    width: u32,
    height: u32,
    pixels: &[u32],
    ldp_m: &[f32],
    cdp_m: &[f32],
    config: &DiffMapConfig,
    out: &mut [f32],
) {
    let n = width as usize * height as usize;
    assert_eq!(out.len(), 3 * n, "output must be 3 x H x W");
    assert!(pixels.len() == ldp_m.len() && pixels.len() == cdp_m.len(), "one LDP and one CDP value per pixel");
    out.fill(0.0);
    for ((&p, &l), &c) in pixels.iter().zip(ldp_m).zip(cdp_m) {
        let p = p as usize;
        let [a, b, d] = difference_pixel(l, c, config);
        out[p] = a;
        out[n + p] = b;
        out[2 * n + p] = d;
    }
}

/// Which sides of a training pair are perturbed, and what the camera side is rendered from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AugmentMode {
    /// Both the virtual camera and the LiDAR perturbed (DST-Calib).
    DoubleSided,
    /// Only the LiDAR perturbed (c_cam = 0), the prior art.
    SingleSided,
    /// Double-sided, with the camera side rendered from the LiDAR too (upper bound).
    LdpLdp,
}

/// Ranges and mode of the augmentation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AugmentConfig {
    pub mode: AugmentMode,
    pub c_cam: PerturbRange,
    pub c_lidar: PerturbRange,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            mode: AugmentMode::DoubleSided,
            c_cam: PerturbRange::new(5.0, 0.5),
            c_lidar: PerturbRange::new(5.0, 0.5),
        }
    }
}

/// The transforms of one training pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentDraw {
    /// Virtual camera from real camera (ΔT_cam).
    pub t_cam: Se3,
    /// Virtual LiDAR view from real camera (ΔT_lidar * T_cam).
    pub t_lidar: Se3,
    /// The target: virtual camera from virtual LiDAR, T_cam * T_lidar^-1.
    pub t_gt: Se3,
}

impl AugmentDraw {
    /// The transforms of one training pair drawn from `config`'s ranges (t_cam, then t_lidar
    /// centred on it).
    pub fn sample<R: Rng + ?Sized>(rng: &mut R, config: &AugmentConfig) -> Self {
        let c_cam = if config.mode == AugmentMode::SingleSided { PerturbRange::ZERO } else { config.c_cam };
        let t_cam = sample_perturbation(rng, c_cam).to_se3();
        let t_lidar = sample_perturbation(rng, config.c_lidar).to_se3() * t_cam;
        Self { t_cam, t_lidar, t_gt: t_cam * t_lidar.inverse() }
    }

    /// The pair as a start in the real camera: camera_from_lidar at which the real camera sees
    /// the scan as misaligned as the virtual LiDAR view is from the virtual camera,
    /// T_cam^-1 * T_lidar * `reference`. It is the reference itself when the two sides agree.
    /// The run time anchors DAR at its start; a dataset that does the same anchors it here.
    pub fn start_in_real_camera(&self, reference: &Se3) -> Se3 {
        self.t_cam.inverse() * self.t_lidar * *reference
    }
}

/// Renders one training pair in `virtual_camera`.
/// `lidar_in_camera` = camera_from_lidar_gt * P and `camera_cloud` = Q, both in the real
/// camera frame. Writes CDP and LDP; returns the transforms.
pub fn sample_training_pair<R: Rng + ?Sized>(
    rng: &mut R,
    lidar_in_camera: &[PointXYZI],
    camera_cloud: &[PointXYZI],
    config: &AugmentConfig,
    virtual_camera: &PinholeCamera,
    cdp: &mut ZBuffer,
    ldp: &mut ZBuffer,
) -> AugmentDraw {
    let draw = AugmentDraw::sample(rng, config);
    render_training_pair(&draw, lidar_in_camera, camera_cloud, config.mode, virtual_camera, cdp, ldp);
    draw
}

/// Renders the pair `draw` (see [`sample_training_pair`]): CDP from the camera side at t_cam,
/// LDP from the scan at t_lidar.
pub fn render_training_pair(
    draw: &AugmentDraw,
    lidar_in_camera: &[PointXYZI],
    camera_cloud: &[PointXYZI],
    mode: AugmentMode,
    virtual_camera: &PinholeCamera,
    cdp: &mut ZBuffer,
    ldp: &mut ZBuffer,
) {
    let camera_side = if mode == AugmentMode::LdpLdp { lidar_in_camera } else { camera_cloud };
    project_zbuffer(camera_side, &draw.t_cam, virtual_camera, cdp);
    project_zbuffer(lidar_in_camera, &draw.t_lidar, virtual_camera, ldp);
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand::SeedableRng;

    #[test]
    fn channels_split_by_e_tar() {
        let ldp = [0.0, 10.0, 10.0, 10.0];
        let cdp = [5.0, 0.0, 10.05, 9.0];
        let cfg = DiffMapConfig { e_tar_m: 0.1, channel_scale: [1.0; 3], delta_clip_m: None };
        let mut out = [9.0f32; 12];
        difference_map(&ldp, &cdp, &cfg, &mut out);
        // No LiDAR: zero everywhere.
        assert_eq!([out[0], out[4], out[8]], [0.0, 0.0, 0.0]);
        // LiDAR without camera: only L.
        assert_eq!([out[1], out[5], out[9]], [10.0, 0.0, 0.0]);
        // Small difference goes to [Δ]-.
        assert_eq!(out[6], 0.0);
        assert!((out[10] + 0.05).abs() < 1e-5);
        // Large difference goes to [Δ]+.
        assert!((out[7] - 1.0).abs() < 1e-6 && out[11] == 0.0);
    }

    /// The clamp bounds [Δ]+ only (catches it applied to L, to [Δ]-, or before the e_tar
    /// split, which would move a clamped difference into [Δ]-).
    #[test]
    fn the_clip_bounds_only_the_large_differences() {
        let ldp = [30.0, 10.0, 10.0];
        let cdp = [5.0, 12.5, 10.05];
        let cfg = DiffMapConfig { e_tar_m: 0.1, channel_scale: [1.0; 3], delta_clip_m: Some(2.0) };
        let mut out = [9.0f32; 9];
        difference_map(&ldp, &cdp, &cfg, &mut out);
        assert_eq!(&out[..3], &[30.0, 10.0, 10.0], "L is never clamped");
        assert_eq!(&out[3..6], &[2.0, -2.0, 0.0], "[Δ]+ within ±2 m");
        assert!((out[8] + 0.05).abs() < 1e-5 && out[6] == 0.0 && out[7] == 0.0, "[Δ]- untouched: {out:?}");
        let legacy: DiffMapConfig = serde_json::from_str(r#"{"e_tar_m":0.1,"channel_scale":[1,1,1]}"#).unwrap();
        assert_eq!(legacy.delta_clip_m, None, "models without the key stay unclamped");
    }

    /// The sparse form the training data uses gives the dense map bit for bit (catches a
    /// channel offset or a pixel the sparse form forgets to clear).
    #[test]
    fn sparse_difference_map_equals_the_dense_one() {
        let (w, h) = (7u32, 5u32);
        let n = (w * h) as usize;
        let ldp: Vec<f32> = (0..n).map(|i| if i % 3 == 0 { 0.0 } else { 5.0 + i as f32 * 0.37 }).collect();
        let cdp: Vec<f32> =
            (0..n).map(|i| if i % 4 == 0 { 0.0 } else { ldp[i] + ((i % 5) as f32 - 2.0) * 0.04 }).collect();
        let cfg = DiffMapConfig::default();
        let mut dense = vec![0.0; 3 * n];
        difference_map(&ldp, &cdp, &cfg, &mut dense);
        let pix: Vec<u32> = (0..n as u32).filter(|&i| ldp[i as usize] > 0.0).collect();
        let l: Vec<f32> = pix.iter().map(|&i| ldp[i as usize]).collect();
        let c: Vec<f32> = pix.iter().map(|&i| cdp[i as usize]).collect();
        let mut sparse = vec![9.0; 3 * n];
        difference_map_sparse(w, h, &pix, &l, &c, &cfg, &mut sparse);
        assert_eq!(dense, sparse);
        assert!(dense[n..].iter().any(|v| *v != 0.0) && dense[2 * n..].iter().any(|v| *v != 0.0));
    }

    /// T_gt maps the virtual LiDAR view onto the virtual camera view: applied to the LiDAR
    /// side's points it reproduces the camera side's points (catches T_gt inverted).
    #[test]
    fn target_transform_aligns_the_two_sides() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let pts: Vec<PointXYZI> = (0..2000)
            .map(|i| PointXYZI::new((i % 40) as f32 - 20.0, ((i / 40) % 10) as f32 - 5.0, 5.0 + (i % 17) as f32, 0.0))
            .collect();
        let vc = PinholeCamera::virtual_camera();
        let (mut cdp, mut ldp) = (ZBuffer::for_camera(&vc), ZBuffer::for_camera(&vc));
        let draw = sample_training_pair(&mut rng, &pts, &pts, &AugmentConfig::default(), &vc, &mut cdp, &mut ldp);
        let p = Vector3::new(1.0, 2.0, 10.0);
        let in_lidar_view = draw.t_lidar.transform_point(&p);
        let in_camera_view = draw.t_cam.transform_point(&p);
        assert!((draw.t_gt.transform_point(&in_lidar_view) - in_camera_view).norm() < 1e-9);
        assert!(cdp.filled() > 100 && ldp.filled() > 100);
        let single = AugmentConfig { mode: AugmentMode::SingleSided, ..Default::default() };
        let d = sample_training_pair(&mut rng, &pts, &pts, &single, &vc, &mut cdp, &mut ldp);
        assert_eq!(d.t_cam, Se3::identity());
    }

    /// The pair's start in the real camera, moved into the virtual camera, is where the
    /// virtual LiDAR view puts the scan: t_cam * start = t_lidar * reference (catches the
    /// composition reversed or an inverse missing, which would anchor a dataset's DAR at a
    /// misalignment other than the pair's), and it is the reference when the sides agree.
    #[test]
    fn the_start_in_the_real_camera_is_the_pairs_misalignment() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let reference = Se3::from_rotation_vector(Vector3::new(1.2, -1.2, 1.2), Vector3::new(0.06, -0.08, -0.27));
        for _ in 0..20 {
            let draw = AugmentDraw::sample(&mut rng, &AugmentConfig::default());
            let start = draw.start_in_real_camera(&reference);
            for p in [Vector3::new(3.0, -1.0, 12.0), Vector3::new(-20.0, 4.0, 1.5)] {
                let via_start = draw.t_cam.transform_point(&start.transform_point(&p));
                let via_lidar_view = draw.t_lidar.transform_point(&reference.transform_point(&p));
                assert!((via_start - via_lidar_view).norm() < 1e-9);
            }
            let agree = AugmentDraw { t_cam: draw.t_cam, t_lidar: draw.t_cam, t_gt: Se3::identity() };
            let same = agree.start_in_real_camera(&reference);
            assert!((same.translation() - reference.translation()).norm() < 1e-12);
            assert!((same.rotation_vector() - reference.rotation_vector()).norm() < 1e-12);
        }
    }
}
