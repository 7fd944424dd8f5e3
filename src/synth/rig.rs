//! Rigs: a LiDAR and a camera mounted on a vehicle, named after real setups. Each rig has
//! its ground-truth `camera_from_lidar`.

use super::lidar::LidarModel;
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
    /// Ego speed, m/s (5-15).
    pub ego_speed_mps: f32,
    /// LiDAR and camera rate, Hz.
    pub rate_hz: f32,
}

impl Rig {
    pub fn camera_from_lidar(&self) -> Se3 {
        self.mount.camera_from_lidar()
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
