//! The synthetic world for one rig: a seeded street, the ego driving along it, and frame
//! generation (LiDAR sweep, camera image, exact depth). Deterministic by seed.

use super::lidar::{simulate_sweep, SensorPose};
use super::raycast::Tracer;
use super::render::{render, SyntheticTruth};
use super::rig::Rig;
use super::scene::{generate_street, Scene, StreetParams, EGO_LANE_Y};
use crate::geometry::Se3;
use image::RgbImage;
use ipc_schemas::PointXYZI;
use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;

/// One generated frame.
#[derive(Debug, Clone, Default)]
pub struct SynthFrame {
    pub points: Vec<PointXYZI>,
    pub rings: Vec<u16>,
    pub image: RgbImage,
    pub truth: SyntheticTruth,
    pub stamp_ns: i64,
}

/// Generates frames of one rig in one scene.
pub struct World {
    pub rig: Rig,
    pub seed: u64,
    scene: Scene,
}

impl World {
    pub fn new(rig: Rig, seed: u64) -> Self {
        let params = StreetParams::default();
        Self { scene: generate_street(seed, params), rig, seed }
    }

    /// The LiDAR's pose in the world at frame `index` (straight road, ego lane).
    pub fn lidar_pose(&self, index: usize) -> SensorPose {
        let t = index as f32 / self.rig.rate_hz;
        SensorPose { position: [self.rig.ego_speed_mps * t, EGO_LANE_Y, self.rig.lidar_height_m], heading_rad: 0.0 }
    }

    /// Generates frame `index` into `out` (buffers reused).
    pub fn frame(&self, index: usize, out: &mut SynthFrame) {
        let mut tracer = self.tracer_at(index);
        self.sweep(index, &mut tracer, out);
        self.render(index, &mut tracer, out);
        out.stamp_ns = (f64::from(index as f32 / self.rig.rate_hz) * 1e9).round() as i64;
    }

    /// Only the LiDAR sweep of frame `index` (for benchmarks).
    pub fn sweep_only(&self, index: usize, out: &mut SynthFrame) {
        let mut tracer = self.tracer_at(index);
        self.sweep(index, &mut tracer, out);
    }

    /// Only the camera image and exact depth of frame `index` (for benchmarks).
    pub fn render_only(&self, index: usize, out: &mut SynthFrame) {
        let mut tracer = self.tracer_at(index);
        self.render(index, &mut tracer, out);
    }

    fn tracer_at(&self, index: usize) -> Tracer {
        let t = index as f32 / self.rig.rate_hz;
        Tracer::new(self.scene.at_time(t), self.scene.params.road_half_width)
    }

    fn sweep(&self, index: usize, tracer: &mut Tracer, out: &mut SynthFrame) {
        let pose = self.lidar_pose(index);
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(self.seed.wrapping_mul(0x9E37_79B9).wrapping_add(index as u64));
        simulate_sweep(self.rig.lidar, tracer, pose, &mut rng, &mut out.points, Some(&mut out.rings));
    }

    fn render(&self, index: usize, tracer: &mut Tracer, out: &mut SynthFrame) {
        let pose = self.lidar_pose(index);
        let world_from_lidar = Se3::from_parts(
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f64::from(pose.heading_rad)),
            Vector3::new(f64::from(pose.position[0]), f64::from(pose.position[1]), f64::from(pose.position[2])),
        );
        let world_from_camera = world_from_lidar * self.rig.camera_from_lidar().inverse();
        render(tracer, &self.rig.camera, &world_from_camera, &mut out.image, &mut out.truth);
    }
}
