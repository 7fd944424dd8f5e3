//! The nuScenes sample: `calib.json` (as exported from mmdetection3d's info file), a
//! `LIDAR_TOP` `.pcd.bin` (float32 x, y, z, intensity, ring) and six camera JPEGs.

use super::{check_image_size, load_rgb, read_float_points, Frame, Reference, Source, SourceError};
use crate::geometry::{PinholeCamera, Se3};
use nalgebra::Matrix4;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const NUSCENES_STATIC: &str = "nuscenes-static: inv(cam2ego) * lidar2ego";
pub const NUSCENES_MOTION: &str =
    "mmdet3d-lidar2cam: static extrinsic plus ego motion between the LiDAR and camera stamps";

#[derive(Debug, Deserialize)]
struct CalibJson {
    lidar_path: String,
    lidar_timestamp: f64,
    lidar2ego: [[f64; 4]; 4],
    cameras: BTreeMap<String, CameraJson>,
}

#[derive(Debug, Deserialize)]
struct CameraJson {
    img_path: String,
    timestamp: f64,
    cam2img: [[f64; 3]; 3],
    cam2ego: [[f64; 4]; 4],
    lidar2cam_mmdet3d_motion_compensated: Option<[[f64; 4]; 4]>,
}

pub struct NuScenesSample {
    dir: PathBuf,
    camera_name: String,
    lidar: PathBuf,
    image: PathBuf,
    lidar_stamp_ns: i64,
    camera_stamp_ns: i64,
    camera: PinholeCamera,
    reference: Reference,
}

fn mat(rows: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|r, c| rows[r][c])
}

impl NuScenesSample {
    pub fn open(dir: &Path, camera: Option<&str>) -> Result<Self, SourceError> {
        let path = dir.join("calib.json");
        let text = std::fs::read_to_string(&path).map_err(|e| SourceError::io(&path, &e))?;
        Self::parse(dir, &path, &text, camera, |image| {
            image::image_dimensions(image)
                .map_err(|e| SourceError::Image { path: image.to_path_buf(), detail: e.to_string() })
        })
    }

    /// The sample described by `calib.json`'s `text` (read from `path` in `dir`); `dims` gives
    /// an image's size (the file's header in [`NuScenesSample::open`]).
    pub fn parse(
        dir: &Path,
        path: &Path,
        text: &str,
        camera: Option<&str>,
        dims: impl Fn(&Path) -> Result<(u32, u32), SourceError>,
    ) -> Result<Self, SourceError> {
        let path = path.to_path_buf();
        let calib: CalibJson =
            serde_json::from_str(text).map_err(|e| SourceError::Json { path: path.clone(), detail: e.to_string() })?;
        let camera_name = camera.unwrap_or("CAM_FRONT").to_string();
        let Some(cam) = calib.cameras.get(&camera_name) else {
            return Err(SourceError::UnknownCamera {
                name: camera_name,
                available: calib.cameras.keys().cloned().collect(),
            });
        };
        let bad = |what: &str, source| SourceError::Extrinsic { path: path.clone(), what: what.to_string(), source };
        let ego_from_lidar = Se3::from_matrix4(&mat(&calib.lidar2ego)).map_err(|e| bad("lidar2ego", e))?;
        let ego_from_cam = Se3::from_matrix4(&mat(&cam.cam2ego)).map_err(|e| bad("cam2ego", e))?;
        let mut alternatives = Vec::new();
        if let Some(m) = &cam.lidar2cam_mmdet3d_motion_compensated {
            alternatives
                .push((NUSCENES_MOTION.to_string(), Se3::from_matrix4(&mat(m)).map_err(|e| bad("lidar2cam", e))?));
        }
        let reference = Reference {
            camera_from_lidar: ego_from_cam.inverse() * ego_from_lidar,
            convention: NUSCENES_STATIC.to_string(),
            alternatives,
        };
        let image = dir.join(&cam.img_path);
        let (w, h) = dims(&image)?;
        let k = cam.cam2img;
        let camera = PinholeCamera::new(w, h, k[0][0], k[1][1], k[0][2], k[1][2]);
        camera.validate().map_err(|source| SourceError::Intrinsics { path: path.clone(), source })?;
        Ok(Self {
            dir: dir.to_path_buf(),
            camera_name,
            lidar: dir.join(&calib.lidar_path),
            image,
            lidar_stamp_ns: (calib.lidar_timestamp * 1e9).round() as i64,
            camera_stamp_ns: (cam.timestamp * 1e9).round() as i64,
            camera,
            reference,
        })
    }
}

impl Source for NuScenesSample {
    fn describe(&self) -> String {
        format!("nuscenes:{} ({})", self.dir.display(), self.camera_name)
    }
    fn len(&self) -> usize {
        1
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        if index != 0 {
            return Err(SourceError::FrameOutOfRange { index, len: 1 });
        }
        let (points, dropped_nonfinite) = read_float_points(&self.lidar, 5, "float32 x, y, z, intensity, ring")?;
        let image = load_rgb(&self.image)?;
        check_image_size(&self.image, &image, &self.camera)?;
        Ok(Frame {
            index,
            name: self.camera_name.clone(),
            points,
            dropped_nonfinite,
            image,
            camera: self.camera,
            reference: Some(self.reference.clone()),
            lidar_stamp_ns: Some(self.lidar_stamp_ns),
            camera_stamp_ns: Some(self.camera_stamp_ns),
            synthetic: None,
        })
    }
}
