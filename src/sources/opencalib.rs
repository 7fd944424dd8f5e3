//! OpenCalib recordings. Two layouts:
//! - `calib.txt` (`K:` 9 numbers, `D:` k1 k2 p1 p2 [k3], `T:` LiDAR -> camera 3x4 row-major)
//!   with `calib.pcd` and `calib.jpg|png`;
//! - JSON: `*-intrinsic.json` (`cam_K`, `cam_dist`), `*-extrinsic.json` (4x4
//!   `sensor_calib`), and frames `N.pcd` + `N.png|jpg`.
//!
//! Images are raw (distorted): the frame's camera carries the distortion.

use super::kitti_calib::CalibFile;
use super::pcd::read_pcd;
use super::{check_image_size, list_files, load_rgb, pair_by_stem, Frame, Reference, Source, SourceError};
use crate::geometry::{PinholeCamera, Se3};
use nalgebra::Matrix4;
use serde_json::Value;
use std::path::{Path, PathBuf};

pub const OPENCALIB_CONVENTION: &str = "opencalib: LiDAR -> camera as given by the recording";

pub struct OpenCalibSource {
    dir: PathBuf,
    frames: Vec<(String, PathBuf, PathBuf)>,
    /// Intrinsics without size (fx, fy, cx, cy) and distortion; the size comes from the image.
    intrinsics: [f64; 4],
    distortion: [f64; 5],
    calib_path: PathBuf,
    reference: Reference,
}

fn json_matrix(path: &Path, v: &Value, what: &str, rows: usize, cols: usize) -> Result<Vec<f64>, SourceError> {
    let err = |detail: String| SourceError::Json { path: path.to_path_buf(), detail };
    let data = v.get("data").and_then(Value::as_array).ok_or_else(|| err(format!("{what}: no \"data\" array")))?;
    let flat: Vec<f64> = data
        .iter()
        .flat_map(|r| r.as_array().cloned().unwrap_or_else(|| vec![r.clone()]))
        .map(|x| x.as_f64().unwrap_or(f64::NAN))
        .collect();
    if flat.len() < rows * cols || flat.iter().any(|x| !x.is_finite()) {
        return Err(err(format!("{what}: expected {rows}x{cols} finite numbers, found {} entries", flat.len())));
    }
    Ok(flat)
}

/// Finds a key anywhere below `v` (OpenCalib nests under the sensor name and "param").
fn find_key<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    match v {
        Value::Object(m) => m.get(key).or_else(|| m.values().find_map(|c| find_key(c, key))),
        _ => None,
    }
}

fn read_json(path: &Path) -> Result<Value, SourceError> {
    let text = std::fs::read_to_string(path).map_err(|e| SourceError::io(path, &e))?;
    serde_json::from_str(&text).map_err(|e| SourceError::Json { path: path.to_path_buf(), detail: e.to_string() })
}

impl OpenCalibSource {
    pub fn open(dir: &Path, camera: Option<&str>) -> Result<Self, SourceError> {
        if let Some(name) = camera {
            return Err(SourceError::UnknownCamera {
                name: name.to_string(),
                available: vec!["(one camera; leave --camera out)".into()],
            });
        }
        let txt = dir.join("calib.txt");
        let (intrinsics, distortion, calib_path, camera_from_lidar) =
            if txt.is_file() {
                let c = CalibFile::read(&txt)?;
                let k = c.numbers("K", 9)?;
                let d = c.numbers("D", 4).or_else(|_| c.numbers("D", 5))?;
                let t = c.se3_3x4("T")?;
                ([k[0], k[4], k[2], k[5]], [d[0], d[1], d[2], d[3], d.get(4).copied().unwrap_or(0.0)], txt.clone(), t)
            } else {
                let files = list_files(dir, &["json"])?;
                let intr = files.iter().find(|p| p.to_string_lossy().contains("intrinsic")).ok_or_else(|| {
                    SourceError::NoFrames {
                        dir: dir.to_path_buf(),
                        detail: "neither calib.txt nor an *-intrinsic.json file".into(),
                    }
                })?;
                let extr = files.iter().find(|p| p.to_string_lossy().contains("extrinsic")).ok_or_else(|| {
                    SourceError::NoFrames { dir: dir.to_path_buf(), detail: "no *-extrinsic.json file".into() }
                })?;
                let iv = read_json(intr)?;
                let k = json_matrix(intr, find_key(&iv, "cam_K").unwrap_or(&Value::Null), "cam_K", 3, 3)?;
                let dist =
                    find_key(&iv, "cam_dist").map_or(Ok(vec![0.0; 4]), |d| json_matrix(intr, d, "cam_dist", 1, 4))?;
                let ev = read_json(extr)?;
                let m = json_matrix(extr, find_key(&ev, "sensor_calib").unwrap_or(&Value::Null), "sensor_calib", 4, 4)?;
                let t = Se3::from_matrix4(&Matrix4::from_row_slice(&m[..16])).map_err(|source| {
                    SourceError::Extrinsic { path: extr.clone(), what: "sensor_calib".into(), source }
                })?;
                (
                    [k[0], k[4], k[2], k[5]],
                    [dist[0], dist[1], dist[2], dist[3], dist.get(4).copied().unwrap_or(0.0)],
                    intr.clone(),
                    t,
                )
            };
        let clouds = list_files(dir, &["pcd"])?;
        let images = list_files(dir, &["png", "jpg", "jpeg"])?;
        let frames = pair_by_stem(dir, &clouds, &images)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            frames,
            intrinsics,
            distortion,
            calib_path,
            reference: Reference { camera_from_lidar, convention: OPENCALIB_CONVENTION.into(), alternatives: vec![] },
        })
    }
}

impl Source for OpenCalibSource {
    fn describe(&self) -> String {
        format!("opencalib:{}", self.dir.display())
    }
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        let (name, pcd, img) =
            self.frames.get(index).ok_or(SourceError::FrameOutOfRange { index, len: self.frames.len() })?;
        let (points, dropped_nonfinite) = read_pcd(pcd)?;
        let image = load_rgb(img)?;
        let [fx, fy, cx, cy] = self.intrinsics;
        // The image size comes from the image: manual_0's JSON says 1080 rows for a
        // 1200-row image, and its K still aligns.
        let camera = PinholeCamera::new(image.width(), image.height(), fx, fy, cx, cy).with_distortion(self.distortion);
        camera.validate().map_err(|source| SourceError::Intrinsics { path: self.calib_path.clone(), source })?;
        check_image_size(img, &image, &camera)?;
        Ok(Frame {
            index,
            name: name.clone(),
            points,
            dropped_nonfinite,
            image,
            camera,
            reference: Some(self.reference.clone()),
            lidar_stamp_ns: None,
            camera_stamp_ns: None,
            synthetic: None,
        })
    }
}
