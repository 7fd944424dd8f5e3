//! The synthetic world for one rig: a seeded street, the ego driving along it, and frame
//! generation (LiDAR sweep, camera image, exact depth). Deterministic by seed.

use super::indoor::generate_indoor;
use super::lidar::{simulate_sweep, SensorPose, SweepMotion};
use super::raycast::Tracer;
use super::render::{render, SyntheticTruth};
use super::rig::Rig;
use super::scene::{generate_street, Scene, SceneKind, StreetParams};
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
        let scene = match rig.scene {
            SceneKind::Street => {
                generate_street(seed, StreetParams { curvature_per_m: rig.road_curvature_per_m, ..Default::default() })
            }
            SceneKind::Indoor => generate_indoor(seed),
        };
        Self { scene, rig, seed }
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The LiDAR's pose in the world at time `t_s`: on the ego's path, heading along it.
    pub fn lidar_pose_at(&self, t_s: f32) -> SensorPose {
        let (x, y, heading) = self.scene.road().to_world(self.rig.ego_speed_mps * t_s, self.scene.ego_lateral_m());
        SensorPose { position: [x, y, self.rig.lidar_height_m], heading_rad: heading }
    }

    /// The LiDAR's pose at frame `index`.
    pub fn lidar_pose(&self, index: usize) -> SensorPose {
        self.lidar_pose_at(self.time_of(index))
    }

    fn time_of(&self, index: usize) -> f32 {
        index as f32 / self.rig.rate_hz
    }

    /// Generates frame `index` into `out` (buffers reused). The camera exposes
    /// `rig.time_offset_s` after the sweep: with moving cars and a moving ego, the two
    /// sensors then see the world at different times, as unsynchronised rigs do.
    pub fn frame(&self, index: usize, out: &mut SynthFrame) {
        let t = self.time_of(index);
        let mut tracer = self.tracer_at(t);
        self.sweep(index, t, &mut tracer, out);
        if self.rig.time_offset_s != 0.0 {
            tracer = self.tracer_at(t + self.rig.time_offset_s);
        }
        self.render(t + self.rig.time_offset_s, &mut tracer, out);
        out.stamp_ns = (f64::from(t) * 1e9).round() as i64;
    }

    /// Only the LiDAR sweep of frame `index` (for benchmarks).
    pub fn sweep_only(&self, index: usize, out: &mut SynthFrame) {
        let t = self.time_of(index);
        let mut tracer = self.tracer_at(t);
        self.sweep(index, t, &mut tracer, out);
    }

    /// Only the camera image and exact depth of frame `index` (for benchmarks).
    pub fn render_only(&self, index: usize, out: &mut SynthFrame) {
        let t = self.time_of(index);
        let mut tracer = self.tracer_at(t);
        self.render(t, &mut tracer, out);
    }

    /// The camera image and exact depth at time `t_s` (a camera running at its own rate).
    pub fn render_at_time(&self, t_s: f32, out: &mut SynthFrame) {
        let mut tracer = self.tracer_at(t_s);
        self.render(t_s, &mut tracer, out);
    }

    fn tracer_at(&self, t_s: f32) -> Tracer {
        Tracer::new(self.scene.at_time(t_s), self.scene.ground())
    }

    fn sweep(&self, index: usize, t_s: f32, tracer: &mut Tracer, out: &mut SynthFrame) {
        let pose_at = |t: f32| self.lidar_pose_at(t);
        let motion =
            SweepMotion { pose_at: &pose_at, period_s: 1.0 / self.rig.rate_hz, enabled: self.rig.sweep_motion };
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(self.seed.wrapping_mul(0x9E37_79B9).wrapping_add(index as u64));
        simulate_sweep(self.rig.lidar, tracer, &motion, t_s, &mut rng, &mut out.points, Some(&mut out.rings));
    }

    fn render(&self, t_s: f32, tracer: &mut Tracer, out: &mut SynthFrame) {
        let pose = self.lidar_pose_at(t_s);
        let world_from_lidar = Se3::from_parts(
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f64::from(pose.heading_rad)),
            Vector3::new(f64::from(pose.position[0]), f64::from(pose.position[1]), f64::from(pose.position[2])),
        );
        let world_from_camera = world_from_lidar * self.rig.camera_from_lidar().inverse();
        render(tracer, &self.rig.camera, &world_from_camera, &mut out.image, &mut out.truth);
    }
}
