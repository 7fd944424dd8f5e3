//! A generic folder: `calib.toml`, scans in `lidar/` (`.bin` float32 x4 or `.pcd`) and
//! images in `images/` (`.png` or `.jpg`), paired by file stem.
//!
//! ```toml
//! # calib.toml
//! lidar-dir = "lidar"      # optional, default "lidar"
//! image-dir = "images"     # optional, default "images"
//!
//! [camera]                 # intrinsics of the stored images
//! width = 1242
//! height = 375
//! fx = 721.5377
//! fy = 721.5377
//! cx = 609.5593
//! cy = 172.854
//! distortion = [0.0, 0.0, 0.0, 0.0, 0.0]   # optional: k1 k2 p1 p2 k3 (OpenCV)
//!
//! [reference]              # optional: the known camera_from_lidar
//! camera-from-lidar = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
//! convention = "survey 2026-01"   # optional, free text
//! ```

use super::pcd::read_pcd;
use super::{
    check_image_size, list_files, load_rgb, pair_by_stem, read_kitti_bin, Frame, Reference, Source, SourceError,
};
use crate::geometry::{PinholeCamera, Se3};
use nalgebra::Matrix4;
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct FolderCalib {
    #[serde(default = "default_lidar_dir")]
    pub lidar_dir: String,
    #[serde(default = "default_image_dir")]
    pub image_dir: String,
    pub camera: PinholeCamera,
    pub reference: Option<FolderReference>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct FolderReference {
    pub camera_from_lidar: [[f64; 4]; 4],
    pub convention: Option<String>,
}

fn default_lidar_dir() -> String {
    "lidar".into()
}
fn default_image_dir() -> String {
    "images".into()
}

pub struct FolderSource {
    dir: PathBuf,
    frames: Vec<(String, PathBuf, PathBuf)>,
    camera: PinholeCamera,
    reference: Option<Reference>,
}

impl FolderSource {
    pub fn open(dir: &Path, camera: Option<&str>) -> Result<Self, SourceError> {
        if let Some(name) = camera {
            return Err(SourceError::UnknownCamera {
                name: name.to_string(),
                available: vec!["(one camera; leave --camera out)".into()],
            });
        }
        let path = dir.join("calib.toml");
        let text = std::fs::read_to_string(&path).map_err(|e| SourceError::io(&path, &e))?;
        let calib: FolderCalib =
            toml::from_str(&text).map_err(|e| SourceError::Toml { path: path.clone(), detail: e.to_string() })?;
        calib.camera.validate().map_err(|source| SourceError::Intrinsics { path: path.clone(), source })?;
        let reference = match &calib.reference {
            Some(r) => {
                let m = Matrix4::from_fn(|i, j| r.camera_from_lidar[i][j]);
                let t = Se3::from_matrix4(&m).map_err(|source| SourceError::Extrinsic {
                    path: path.clone(),
                    what: "reference.camera-from-lidar".into(),
                    source,
                })?;
                Some(Reference {
                    camera_from_lidar: t,
                    convention: r.convention.clone().unwrap_or_else(|| "folder calib.toml".into()),
                    alternatives: vec![],
                })
            }
            None => None,
        };
        let lidar = list_files(&dir.join(&calib.lidar_dir), &["bin", "pcd"])?;
        let images = list_files(&dir.join(&calib.image_dir), &["png", "jpg", "jpeg"])?;
        let frames = pair_by_stem(dir, &lidar, &images)?;
        Ok(Self { dir: dir.to_path_buf(), frames, camera: calib.camera, reference })
    }
}

impl Source for FolderSource {
    fn describe(&self) -> String {
        format!("folder:{}", self.dir.display())
    }
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        let (name, scan, img) =
            self.frames.get(index).ok_or(SourceError::FrameOutOfRange { index, len: self.frames.len() })?;
        let is_pcd = scan.extension().is_some_and(|e| e.eq_ignore_ascii_case("pcd"));
        let (points, dropped_nonfinite) = if is_pcd { read_pcd(scan)? } else { read_kitti_bin(scan)? };
        let image = load_rgb(img)?;
        check_image_size(img, &image, &self.camera)?;
        Ok(Frame {
            index,
            name: name.clone(),
            points,
            dropped_nonfinite,
            image,
            camera: self.camera,
            reference: self.reference.clone(),
            lidar_stamp_ns: None,
            camera_stamp_ns: None,
            synthetic: None,
        })
    }
}
