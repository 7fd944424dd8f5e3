//! Rigs: a LiDAR and a camera mounted on a vehicle, named after real setups. Each rig has
//! its ground-truth `camera_from_lidar`.

use super::lidar::LidarModel;
use super::mono::MonoSimParams;
use super::scene::SceneKind;
use crate::geometry::{PinholeCamera, Se3};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A camera mount relative to the LiDAR (LiDAR frame: x forward, y left, z up).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct CameraMount {
    /// Camera centre in the LiDAR frame, metres.
    pub position_m: [f64; 3],
    /// Where the camera looks: yaw about the LiDAR's z (0 = forward, 90 = left), degrees.
    pub yaw_deg: f64,
    /// Tilt down (positive) about the camera's x axis, degrees.
    pub pitch_down_deg: f64,
    /// Roll about the camera's optical axis, degrees.
    pub roll_deg: f64,
}

impl CameraMount {
    /// `camera_from_lidar` for this mount.
    pub fn camera_from_lidar(&self) -> Se3 {
        // Camera axes (x right, y down, z forward) in the LiDAR frame for a forward camera.
        let base = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_deg.to_radians());
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -self.pitch_down_deg.to_radians())
            * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.roll_deg.to_radians());
        let r = yaw.to_rotation_matrix().into_inner() * base * tilt.to_rotation_matrix().into_inner();
        let lidar_from_camera = Se3::from_rt(&r, &Vector3::from(self.position_m)).expect("a rotation");
        lidar_from_camera.inverse()
    }
}

/// A complete synthetic rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Rig {
    pub name: String,
    pub lidar: LidarModel,
    /// LiDAR height above the ground, metres.
    pub lidar_height_m: f32,
    pub camera: PinholeCamera,
    pub mount: CameraMount,
    pub scene: SceneKind,
    /// Ego speed, m/s (5-15 outdoors).
    pub ego_speed_mps: f32,
    /// LiDAR and camera rate, Hz.
    pub rate_hz: f32,
    /// The camera exposes this long after the LiDAR sweep's stamp, seconds (0 = in sync).
    #[serde(default)]
    pub time_offset_s: f32,
    /// Road curvature, 1/m (0 = straight; 0.01 = a 100 m radius bend to the left).
    #[serde(default)]
    pub road_curvature_per_m: f32,
    /// Simulate the ego's motion during a sweep (off by default): each beam fires from the
    /// pose at its own time, points uncompensated in the sensor frame of that instant.
    #[serde(default)]
    pub sweep_motion: bool,
    /// This rig's own simulated monocular depth (`--depth simulated:FILE.toml` uses it);
    /// presets leave it unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulated_depth: Option<MonoSimParams>,
}

/// Why a rig file is refused.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("{path}: {detail}")]
    Read { path: String, detail: String },
    #[error("{path}: {detail}")]
    Parse { path: String, detail: String },
    #[error("{path}: {key} = {value}: {expected}")]
    Invalid { path: String, key: &'static str, value: String, expected: &'static str },
    #[error("{path}: camera: {source}")]
    Camera { path: String, source: crate::geometry::IntrinsicsError },
}

impl Rig {
    pub fn camera_from_lidar(&self) -> Se3 {
        self.mount.camera_from_lidar()
    }

    /// Reads a TOML rig file (format in `dstcalib synth --help`).
    pub fn read(path: &std::path::Path) -> Result<Self, RigError> {
        let p = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|e| RigError::Read { path: p.clone(), detail: e.to_string() })?;
        Self::parse(&p, &text)
    }

    /// A rig file's `text` (`path` names it in errors), checked.
    pub fn parse(path: &str, text: &str) -> Result<Self, RigError> {
        let rig: Rig =
            toml::from_str(text).map_err(|e| RigError::Parse { path: path.to_string(), detail: e.to_string() })?;
        rig.validate(path)?;
        Ok(rig)
    }

    pub fn validate(&self, path: &str) -> Result<(), RigError> {
        let bad = |key, value: f64, expected| {
            Err(RigError::Invalid { path: path.to_string(), key, value: value.to_string(), expected })
        };
        self.camera.validate().map_err(|source| RigError::Camera { path: path.to_string(), source })?;
        if !(0.2..=5.0).contains(&self.lidar_height_m) {
            return bad("lidar-height-m", f64::from(self.lidar_height_m), "expected 0.2-5 m above the ground");
        }
        if !(0.0..=40.0).contains(&self.ego_speed_mps) {
            return bad("ego-speed-mps", f64::from(self.ego_speed_mps), "expected 0-40 m/s");
        }
        if !(1.0..=100.0).contains(&self.rate_hz) {
            return bad("rate-hz", f64::from(self.rate_hz), "expected 1-100 Hz");
        }
        if !(-1.0..=1.0).contains(&self.time_offset_s) {
            return bad("time-offset-s", f64::from(self.time_offset_s), "expected -1 to 1 s");
        }
        if self.road_curvature_per_m.abs() > 0.05 {
            return bad(
                "road-curvature-per-m",
                f64::from(self.road_curvature_per_m),
                "expected |k| <= 0.05 (radius >= 20 m)",
            );
        }
        if let Some(p) = &self.simulated_depth {
            if let Err((key, value, expected)) = p.validate() {
                return Err(RigError::Invalid { path: path.to_string(), key, value: value.to_string(), expected });
            }
        }
        if self.mount.position_m.iter().any(|v| !v.is_finite() || v.abs() > 10.0) {
            return bad(
                "mount.position-m",
                self.mount.position_m[0],
                "expected finite offsets within 10 m of the LiDAR",
            );
        }
        Ok(())
    }

    /// A preset name or a path to a TOML rig file.
    pub fn from_name_or_file(name: &str) -> Result<Self, RigError> {
        if let Some(r) = rig_preset(name) {
            return Ok(r);
        }
        let path = std::path::Path::new(name);
        if path.extension().is_some_and(|e| e == "toml") || path.is_file() {
            return Self::read(path);
        }
        Err(RigError::Read {
            path: name.to_string(),
            detail: format!(
                "neither a rig preset ({}) nor a rig file",
                RIG_PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
            ),
        })
    }
}

/// Names of the presets, for help texts.
pub const RIG_PRESETS: &[(&str, &str)] = &[
    ("kitti-left", "HDL-64E at 1.73 m, 1242x375 f=721.5 forward camera (KITTI image_02)"),
    ("kitti-right", "as kitti-left, the camera 0.54 m to the right (KITTI image_03)"),
    ("nuscenes-front", "HDL-32E at 1.84 m, 1600x900 f=1266 forward camera 0.76 m ahead"),
    ("nuscenes-back-left", "HDL-32E, 1600x900 f=1257 camera looking back-left (yaw 108.6°)"),
    ("argoverse-side", "VLP-32C at 1.9 m, 2048x1550 f=1690 camera looking left (yaw 90°)"),
    ("argoverse-portrait", "VLP-32C, 1550x2048 f=1690 forward portrait camera"),
    ("rig-1200x800", "VLP-32C at 1.6 m, 1200x800 f=900 forward camera pitched 3° down"),
    ("kitti-curve", "kitti-left on a 150 m radius left bend"),
    ("rig-1920x1200-distorted", "VLP-32C, 1920x1200 f=2153 raw camera with OpenCalib-like distortion"),
    ("nuscenes-back", "HDL-32E, 1600x900 f=800 rear camera (yaw 180°), 1.0 m behind the LiDAR, 0.4 m lower"),
    ("right-side", "VLP-32C at 2.0 m, 1280x720 f=640 camera looking right (yaw -90°), mounted 0.6 m lower"),
    ("livox-mid70-indoor", "Livox Mid-70-like rosette at 1.0 m, 1200x800 f=700 camera, indoor corridor at 1 m/s"),
];

/// A preset rig by name.
pub fn rig_preset(name: &str) -> Option<Rig> {
    let cam = |w, h, f: f64| PinholeCamera::new(w, h, f, f, f64::from(w) / 2.0 - 0.5, f64::from(h) / 2.0 - 0.5);
    let mount = |p: [f64; 3], yaw| CameraMount { position_m: p, yaw_deg: yaw, pitch_down_deg: 0.0, roll_deg: 0.0 };
    let rig = |lidar, height, camera, mount| Rig {
        name: name.to_string(),
        lidar,
        lidar_height_m: height,
        camera,
        mount,
        scene: SceneKind::Street,
        ego_speed_mps: 10.0,
        rate_hz: 10.0,
        time_offset_s: 0.0,
        road_curvature_per_m: 0.0,
        sweep_motion: false,
        simulated_depth: None,
    };
    let kitti = PinholeCamera::new(1242, 375, 721.5377, 721.5377, 609.5593, 172.854);
    Some(match name {
        "kitti-left" => rig(LidarModel::Hdl64e, 1.73, kitti, mount([0.27, 0.06, -0.08], 0.0)),
        "kitti-right" => rig(LidarModel::Hdl64e, 1.73, kitti, mount([0.27, -0.48, -0.08], 0.0)),
        "nuscenes-front" => rig(LidarModel::Hdl32e, 1.84, cam(1600, 900, 1266.4), mount([0.76, 0.02, -0.33], 0.0)),
        "nuscenes-back-left" => {
            rig(LidarModel::Hdl32e, 1.84, cam(1600, 900, 1256.7), mount([0.09, 0.48, -0.25], 108.6))
        }
        "argoverse-side" => rig(LidarModel::Vlp32c, 1.9, cam(2048, 1550, 1690.0), mount([0.5, 0.8, -0.3], 90.0)),
        "argoverse-portrait" => rig(LidarModel::Vlp32c, 1.9, cam(1550, 2048, 1690.0), mount([1.0, 0.0, -0.4], 0.0)),
        "nuscenes-back" => rig(LidarModel::Hdl32e, 1.84, cam(1600, 900, 800.0), mount([-1.0, 0.0, -0.4], 180.0)),
        "right-side" => rig(LidarModel::Vlp32c, 2.0, cam(1280, 720, 640.0), mount([0.2, -0.9, -0.6], -90.0)),
        "rig-1920x1200-distorted" => {
            let c = PinholeCamera::new(1920, 1200, 2152.8, 2155.5, 971.3, 605.9)
                .with_distortion([-0.1192, 0.162, 0.00074, 0.0014, 0.0]);
            rig(LidarModel::Vlp32c, 1.9, c, mount([0.3, 0.0, -0.2], 0.0))
        }
        "kitti-curve" => {
            let mut r = rig(LidarModel::Hdl64e, 1.73, kitti, mount([0.27, 0.06, -0.08], 0.0));
            r.road_curvature_per_m = 1.0 / 150.0;
            r
        }
        "livox-mid70-indoor" => {
            let mut r = rig(LidarModel::LivoxMid70, 1.0, cam(1200, 800, 700.0), mount([0.05, 0.0, 0.08], 0.0));
            r.scene = SceneKind::Indoor;
            r.ego_speed_mps = 1.0;
            r
        }
        "rig-1200x800" => {
            let mut r = rig(LidarModel::Vlp32c, 1.6, cam(1200, 800, 900.0), mount([0.4, -0.1, -0.2], 0.0));
            r.mount.pitch_down_deg = 3.0;
            r
        }
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A forward camera's optical axis is the LiDAR's x: a point ahead lands on the axis.
    #[test]
    fn forward_mount_looks_along_lidar_x() {
        let m = CameraMount { position_m: [0.0; 3], yaw_deg: 0.0, pitch_down_deg: 0.0, roll_deg: 0.0 };
        let p = m.camera_from_lidar().transform_point(&Vector3::new(10.0, 0.0, 0.0));
        assert!((p - Vector3::new(0.0, 0.0, 10.0)).norm() < 1e-9, "{p}");
        // A point to the left (y+) is at negative camera x; up (z+) is negative camera y.
        let q = m.camera_from_lidar().transform_point(&Vector3::new(10.0, 1.0, 2.0));
        assert!(q.x < 0.0 && q.y < 0.0);
        // Yaw 90: looks left.
        let l = CameraMount { yaw_deg: 90.0, ..m }.camera_from_lidar().transform_point(&Vector3::new(0.0, 10.0, 0.0));
        assert!((l - Vector3::new(0.0, 0.0, 10.0)).norm() < 1e-9);
    }

    const RIG_TOML: &str = r#"
name = "custom"
lidar = "vlp-32c"
lidar-height-m = 1.8
scene = "street"
ego-speed-mps = 8.0
rate-hz = 10.0
time-offset-s = 0.02
[camera]
width = 1280
height = 720
fx = 1000.0
fy = 1000.0
cx = 640.0
cy = 360.0
[mount]
position-m = [0.5, 0.0, -0.3]
yaw-deg = 0.0
pitch-down-deg = 2.0
roll-deg = 0.0
"#;

    #[test]
    fn rig_files_parse_and_bad_values_name_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.toml");
        std::fs::write(&p, RIG_TOML).unwrap();
        let r = Rig::from_name_or_file(p.to_str().unwrap()).unwrap();
        assert_eq!(r.lidar, LidarModel::Vlp32c);
        assert_eq!(r.time_offset_s, 0.02);
        std::fs::write(&p, RIG_TOML.replace("rate-hz = 10.0", "rate-hz = 1000.0")).unwrap();
        let e = Rig::read(&p).unwrap_err().to_string();
        assert!(e.contains("rate-hz") && e.contains("r.toml"), "{e}");
        std::fs::write(&p, RIG_TOML.replace("fx = 1000.0", "fx = 1000.0\nskew = 0.0")).unwrap();
        assert!(Rig::read(&p).unwrap_err().to_string().contains("skew"));
        std::fs::write(&p, RIG_TOML.replace("lidar = \"vlp-32c\"", "lidar = \"os1-128\"")).unwrap();
        assert!(Rig::read(&p).unwrap_err().to_string().contains("os1-128"));
        let e = Rig::from_name_or_file("kitti-lft").unwrap_err().to_string();
        assert!(e.contains("kitti-left"), "{e}");
    }

    /// A rig file's `[simulated-depth]` table is what `--depth simulated:FILE.toml` simulates;
    /// a value out of range names its key, a file without the table says so.
    #[test]
    fn rig_file_simulated_depth_is_used_and_checked() {
        use crate::depth::DepthSource;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.toml");
        let table = "[simulated-depth]\nsmooth-amplitude = 0.1\nsmooth-cycles = 2.0\nobject-bias = 0.2\n\
                     flatten-beyond-m = 0.0\nnoise = 0.05\noutlier-fraction = 0.2\noutlier-amplitude = 0.7\n";
        std::fs::write(&p, format!("{RIG_TOML}{table}")).unwrap();
        let spec = format!("simulated:{}", p.display());
        match DepthSource::simulated(&spec, 1).unwrap() {
            DepthSource::Simulated { params, .. } => {
                assert_eq!((params.object_bias, params.outlier_fraction, params.edge_blur_px), (0.2, 0.2, 0));
            }
            DepthSource::Model(_) => unreachable!(),
        }
        std::fs::write(&p, format!("{RIG_TOML}{}", table.replace("noise = 0.05", "noise = -1.0"))).unwrap();
        let e = DepthSource::simulated(&spec, 1).err().unwrap().to_string();
        assert!(e.contains("simulated-depth.noise") && e.contains("r.toml"), "{e}");
        std::fs::write(&p, format!("{RIG_TOML}{}", table.replace("noise", "nosie"))).unwrap();
        assert!(DepthSource::simulated(&spec, 1).err().unwrap().to_string().contains("nosie"));
        std::fs::write(&p, RIG_TOML).unwrap();
        let e = DepthSource::simulated(&spec, 1).err().unwrap().to_string();
        assert!(e.contains("no [simulated-depth] table"), "{e}");
    }

    /// kitti-left's ground truth is close to the real KITTI reference (within a degree and
    /// a couple of centimetres).
    #[test]
    fn kitti_left_resembles_kitti() {
        let rig = rig_preset("kitti-left").unwrap();
        let t = rig.camera_from_lidar();
        let real = Se3::from_3x4_row_major(&[
            7.533745e-03,
            -9.999714e-01,
            -6.166020e-04,
            0.0559,
            1.480249e-02,
            7.280733e-04,
            -9.998902e-01,
            -0.0767,
            9.998621e-01,
            7.523790e-03,
            1.480755e-02,
            -0.2690,
        ])
        .unwrap();
        let e = crate::metrics::extrinsic_error(&t, &real);
        assert!(e.geodesic_deg < 1.5 && e.e_t_m < 0.03, "{e:?}");
        for (n, _) in RIG_PRESETS {
            let r = rig_preset(n).unwrap();
            r.camera.validate().unwrap();
        }
    }
}
