//! Spinning LiDAR models with their datasheet vertical angle tables, and sweep simulation by
//! ray casting (range noise, dropout, intensity from material and incidence).

use super::raycast::Tracer;
use ipc_schemas::PointXYZI;
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// The LiDARs the synthetic world simulates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LidarModel {
    /// Velodyne HDL-64E S2 (KITTI): 64 beams, +2.0° to -24.33°.
    #[serde(rename = "hdl-64e")]
    Hdl64e,
    /// Velodyne VLP-32C (Ultra Puck): 32 beams, +15° to -25°, dense near the horizon.
    #[serde(rename = "vlp-32c")]
    Vlp32c,
    /// Velodyne HDL-32E (nuScenes): 32 beams, +10.67° to -30.67° in 1.33° steps.
    #[serde(rename = "hdl-32e")]
    Hdl32e,
    /// Livox Mid-70-like solid-state LiDAR: a non-repetitive rosette from two counter-rotating
    /// prisms, 70.4° circular field of view, 100k points/s, frames of 100 ms integration.
    LivoxMid70,
}

impl LidarModel {
    pub const ALL: [LidarModel; 4] =
        [LidarModel::Hdl64e, LidarModel::Vlp32c, LidarModel::Hdl32e, LidarModel::LivoxMid70];

    pub fn name(&self) -> &'static str {
        match self {
            LidarModel::Hdl64e => "hdl-64e",
            LidarModel::Vlp32c => "vlp-32c",
            LidarModel::Hdl32e => "hdl-32e",
            LidarModel::LivoxMid70 => "livox-mid70",
        }
    }

    /// Vertical angles of the beams in degrees, from the top beam down.
    pub fn elevations_deg(&self) -> Vec<f32> {
        match self {
            // Upper block: 32 lasers from +2° to -8.33° (1/3° apart); lower block: 32 from
            // -8.83° to -24.33° (1/2° apart).
            LidarModel::Hdl64e => {
                (0..32).map(|i| 2.0 - i as f32 / 3.0).chain((0..32).map(|i| -8.83 - 0.5 * i as f32)).collect()
            }
            LidarModel::Vlp32c => vec![
                15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667, -1.0,
                -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333, -6.148, -7.254,
                -8.843, -11.31, -15.639, -25.0,
            ],
            LidarModel::Hdl32e => (0..32).map(|i| 10.67 - 1.3333 * i as f32).collect(),
            LidarModel::LivoxMid70 => Vec::new(),
        }
    }

    /// Firings per revolution at 10 Hz (HDL-64E S2: ~1.3 M points/s; VLP-32C 0.2°;
    /// HDL-32E 0.16°).
    pub fn azimuth_steps(&self) -> usize {
        match self {
            LidarModel::Hdl64e => 2083,
            LidarModel::Vlp32c => 1800,
            LidarModel::Hdl32e => 2170,
            LidarModel::LivoxMid70 => 0,
        }
    }

    pub fn max_range_m(&self) -> f32 {
        match self {
            LidarModel::Hdl64e => 120.0,
            LidarModel::Vlp32c => 200.0,
            LidarModel::Hdl32e => 100.0,
            LidarModel::LivoxMid70 => 90.0,
        }
    }

    /// 1-sigma range noise, metres.
    pub fn range_noise_m(&self) -> f32 {
        match self {
            LidarModel::Hdl64e => 0.02,
            LidarModel::Vlp32c => 0.03,
            LidarModel::Hdl32e => 0.02,
            LidarModel::LivoxMid70 => 0.02,
        }
    }
}

/// Pose of the LiDAR in the world for one sweep: position and heading about z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorPose {
    pub position: [f32; 3],
    pub heading_rad: f32,
}

/// Points per 100 ms frame of the Livox-like rosette (100k points/s).
pub const LIVOX_POINTS_PER_FRAME: usize = 10_000;

/// Beam directions of one frame in the LiDAR frame, with their ring index: one revolution
/// for spinning models; for the Livox-like model the rosette traced during the 100 ms from
/// `t_s` (two prisms deflecting 17.6° each, at 7294 and -4664 rpm, so the pattern never
/// repeats and coverage grows with integration time).
/// Each beam: direction, ring, and when it fires as a fraction of the frame period.
fn beam_directions(model: LidarModel, t_s: f32, out: &mut Vec<([f32; 3], u16, f32)>) {
    out.clear();
    if model == LidarModel::LivoxMid70 {
        let (w1, w2) = (std::f64::consts::TAU * 7294.0 / 60.0, -std::f64::consts::TAU * 4664.0 / 60.0);
        let a = 17.6f64.to_radians();
        for i in 0..LIVOX_POINTS_PER_FRAME {
            let t = f64::from(t_s) + 0.1 * i as f64 / LIVOX_POINTS_PER_FRAME as f64;
            let (th1, th2) = (w1 * t, w2 * t);
            let dy = a * (th1.cos() + th2.cos());
            let dz = a * (th1.sin() + th2.sin());
            let v = [1.0, dy.tan(), dz.tan()];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let frac = i as f32 / LIVOX_POINTS_PER_FRAME as f32;
            out.push(([(v[0] / n) as f32, (v[1] / n) as f32, (v[2] / n) as f32], 0, frac));
        }
        return;
    }
    let elev: Vec<(f32, f32)> = model.elevations_deg().iter().map(|e| e.to_radians().sin_cos()).collect();
    let steps = model.azimuth_steps();
    for a in 0..steps {
        let az = std::f32::consts::TAU * a as f32 / steps as f32;
        let (sa, ca) = az.sin_cos();
        let frac = a as f32 / steps as f32;
        for (ring, &(se, ce)) in elev.iter().enumerate() {
            out.push(([ce * ca, ce * sa, se], ring as u16, frac));
        }
    }
}

/// How the sensor moves during one frame.
pub struct SweepMotion<'a> {
    /// The sensor's pose at a time (seconds).
    pub pose_at: &'a dyn Fn(f32) -> SensorPose,
    /// Frame period, seconds (a revolution, or the Livox-like integration time).
    pub period_s: f32,
    /// Off (default): every beam fires from the pose at the frame's stamp. On: each beam
    /// fires from the pose at its own firing time and its point is expressed in the sensor
    /// frame of that instant, uncompensated, as raw LiDAR drivers deliver it. The scene's
    /// moving objects stay where they are at the frame's stamp.
    pub enabled: bool,
}

/// Simulates one frame at time `t_s`; points in the LiDAR frame (x forward, y left, z up),
/// intensity in 0..1 (KITTI-like). `rings` (if given) receives the beam index per point (0
/// for the Livox-like model).
pub fn simulate_sweep<R: Rng + ?Sized>(
    model: LidarModel,
    tracer: &mut Tracer,
    motion: &SweepMotion<'_>,
    t_s: f32,
    rng: &mut R,
    out: &mut Vec<PointXYZI>,
    mut rings: Option<&mut Vec<u16>>,
) {
    out.clear();
    if let Some(r) = rings.as_deref_mut() {
        r.clear();
    }
    let mut beams = Vec::new();
    beam_directions(model, t_s, &mut beams);
    let max_range = model.max_range_m();
    let noise = Normal::new(0.0f32, model.range_noise_m()).expect("valid sigma");
    let inten_noise = Normal::new(0.0f32, 0.02).expect("valid sigma");
    let mut pose = (motion.pose_at)(t_s);
    let (mut sh, mut ch) = pose.heading_rad.sin_cos();
    let mut last_frac = 0.0f32;
    for &(dl, ring, frac) in &beams {
        if motion.enabled && frac != last_frac {
            last_frac = frac;
            pose = (motion.pose_at)(t_s + frac * motion.period_s);
            (sh, ch) = pose.heading_rad.sin_cos();
        }
        let dw = [ch * dl[0] - sh * dl[1], sh * dl[0] + ch * dl[1], dl[2]];
        // Dropout: 2 % of returns lost, more at grazing incidence (below).
        if rng.gen::<f32>() < 0.02 {
            continue;
        }
        let Some(hit) = tracer.cast(pose.position, dw, max_range) else { continue };
        let cos_inc = -(hit.normal[0] * dw[0] + hit.normal[1] * dw[1] + hit.normal[2] * dw[2]);
        if cos_inc < 0.05 && rng.gen::<f32>() < 0.5 {
            continue;
        }
        let r = (hit.t + noise.sample(rng)).max(0.05);
        if r < 0.3 {
            continue;
        }
        let refl = if hit.paint { 0.75 } else { hit.material.reflectivity() };
        let intensity = (refl * cos_inc.abs().sqrt() + inten_noise.sample(rng)).clamp(0.0, 1.0);
        out.push(PointXYZI::new(r * dl[0], r * dl[1], r * dl[2], intensity));
        if let Some(rv) = rings.as_deref_mut() {
            rv.push(ring);
        }
    }
}
