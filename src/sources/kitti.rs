//! KITTI readers: raw drives, odometry sequences and the object benchmark.

use super::kitti_calib::{rect_offsets, CalibFile};
use super::{
    check_image_size, list_files, load_rgb, pair_by_stem, read_kitti_bin, Frame, Reference, Source, SourceError,
};
use crate::geometry::{PinholeCamera, Se3};
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

/// Convention names for the rectified colour cameras.
pub const KITTI_FULL_OFFSET: &str = "kitti-rect-full-offset: [I | K^-1 P[:,3]] * R_rect * velo_to_cam";
pub const KITTI_FX_ONLY: &str = "kitti-rect-fx-only: [I | (P[0,3]/fx, 0, 0)] * R_rect * velo_to_cam";

fn camera_from_p(p: &[f64; 12], width: u32, height: u32) -> PinholeCamera {
    PinholeCamera::new(width, height, p[0], p[5], p[2], p[6])
}

/// The reference for a rectified camera with projection `p`, given `rect_from_velo`
/// (rectified camera 0 from LiDAR).
fn rectified_reference(p: &[f64; 12], rect_from_velo: &Se3) -> Reference {
    let (full, fx_only) = rect_offsets(p);
    let offset = |t: Vector3<f64>| Se3::from_parts(nalgebra::UnitQuaternion::identity(), t);
    Reference {
        camera_from_lidar: offset(full) * *rect_from_velo,
        convention: KITTI_FULL_OFFSET.to_string(),
        alternatives: vec![(KITTI_FX_ONLY.to_string(), offset(fx_only) * *rect_from_velo)],
    }
}

fn pick_camera(camera: Option<&str>, options: &[(&str, &[&str])]) -> Result<String, SourceError> {
    let Some(name) = camera else {
        return Ok(options[0].0.to_string());
    };
    for (canonical, aliases) in options {
        if name == *canonical || aliases.contains(&name) {
            return Ok(canonical.to_string());
        }
    }
    Err(SourceError::UnknownCamera {
        name: name.to_string(),
        available: options.iter().map(|(c, _)| c.to_string()).collect(),
    })
}

fn load_frame(
    index: usize,
    name: &str,
    bin: &Path,
    png: &Path,
    camera: PinholeCamera,
    reference: Reference,
) -> Result<Frame, SourceError> {
    let (points, dropped_nonfinite) = read_kitti_bin(bin)?;
    let image = load_rgb(png)?;
    check_image_size(png, &image, &camera)?;
    Ok(Frame {
        index,
        name: name.to_string(),
        points,
        dropped_nonfinite,
        image,
        camera,
        reference: Some(reference),
        lidar_stamp_ns: None,
        camera_stamp_ns: None,
        synthetic: None,
    })
}

/// A KITTI raw drive folder (`.../2011_09_26_drive_0001_sync`): `image_02/data/*.png`,
/// `velodyne_points/data/*.bin`, and the calibration in `calib/`, the folder itself or its
/// parent (the date folder, as KITTI ships it).
pub struct KittiRaw {
    dir: PathBuf,
    camera_name: String,
    frames: Vec<(String, PathBuf, PathBuf)>,
    camera: PinholeCamera,
    reference: Reference,
}

impl KittiRaw {
    pub fn open(dir: &Path, camera: Option<&str>) -> Result<Self, SourceError> {
        let camera_name =
            pick_camera(camera, &[("image_02", &["cam2", "2", "left"]), ("image_03", &["cam3", "3", "right"])])?;
        let cam_idx = &camera_name[6..];
        let calib_dir = [dir.join("calib"), dir.to_path_buf(), dir.parent().map(Path::to_path_buf).unwrap_or_default()]
            .into_iter()
            .find(|d| d.join("calib_velo_to_cam.txt").is_file())
            .ok_or_else(|| SourceError::Io {
                path: dir.join("calib/calib_velo_to_cam.txt"),
                detail: "not found (looked in calib/, the drive folder and its parent)".into(),
            })?;
        let velo = CalibFile::read(&calib_dir.join("calib_velo_to_cam.txt"))?;
        let c2c = CalibFile::read(&calib_dir.join("calib_cam_to_cam.txt"))?;
        let cam0_from_velo = velo.se3_r_t("R", "T")?;
        let rect = c2c.rotation("R_rect_00")?;
        let p = c2c.mat3x4(&format!("P_rect_{cam_idx}"))?;
        let size = c2c.numbers(&format!("S_rect_{cam_idx}"), 2)?;
        let cam = camera_from_p(&p, size[0].round() as u32, size[1].round() as u32);
        cam.validate().map_err(|source| SourceError::Intrinsics { path: c2c.path().to_path_buf(), source })?;
        let reference = rectified_reference(&p, &(rect * cam0_from_velo));
        let lidar = list_files(&dir.join("velodyne_points/data"), &["bin"])?;
        let images = list_files(&dir.join(format!("{camera_name}/data")), &["png"])?;
        let frames = pair_by_stem(dir, &lidar, &images)?;
        Ok(Self { dir: dir.to_path_buf(), camera_name, frames, camera: cam, reference })
    }
}

impl Source for KittiRaw {
    fn describe(&self) -> String {
        format!("kitti-raw:{} ({})", self.dir.display(), self.camera_name)
    }
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        let (name, bin, png) =
            self.frames.get(index).ok_or(SourceError::FrameOutOfRange { index, len: self.frames.len() })?;
        let mut frame = load_frame(index, name, bin, png, self.camera, self.reference.clone())?;
        // A folder written by `dstcalib synth` also carries the exact depth.
        frame.synthetic = super::read_synthetic_truth(&self.dir, name, self.camera.width, self.camera.height)?;
        Ok(frame)
    }
}

/// A KITTI odometry sequence folder: `calib.txt` (P0..P3, Tr), `image_2/`, `image_3/`,
/// `velodyne/`.
pub struct KittiOdometry {
    dir: PathBuf,
    camera_name: String,
    frames: Vec<(String, PathBuf, PathBuf)>,
    p: [f64; 12],
    calib_path: PathBuf,
    reference: Reference,
}

impl KittiOdometry {
    pub fn open(dir: &Path, camera: Option<&str>) -> Result<Self, SourceError> {
        let camera_name = pick_camera(
            camera,
            &[("image_2", &["cam2", "2", "left", "image_02"]), ("image_3", &["cam3", "3", "right", "image_03"])],
        )?;
        let calib = CalibFile::read(&dir.join("calib.txt"))?;
        let p = calib.mat3x4(&format!("P{}", &camera_name[6..]))?;
        let rect_from_velo = calib.se3_3x4("Tr")?;
        let reference = rectified_reference(&p, &rect_from_velo);
        let lidar = list_files(&dir.join("velodyne"), &["bin"])?;
        let images = list_files(&dir.join(&camera_name), &["png"])?;
        let frames = pair_by_stem(dir, &lidar, &images)?;
        Ok(Self { dir: dir.to_path_buf(), camera_name, frames, p, calib_path: calib.path().to_path_buf(), reference })
    }
}

impl Source for KittiOdometry {
    fn describe(&self) -> String {
        format!("kitti-odometry:{} ({})", self.dir.display(), self.camera_name)
    }
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        let (name, bin, png) =
            self.frames.get(index).ok_or(SourceError::FrameOutOfRange { index, len: self.frames.len() })?;
        // The calibration has no image size: take it from the image.
        let (w, h) = image::image_dimensions(png)
            .map_err(|e| SourceError::Image { path: png.clone(), detail: e.to_string() })?;
        let cam = camera_from_p(&self.p, w, h);
        cam.validate().map_err(|source| SourceError::Intrinsics { path: self.calib_path.clone(), source })?;
        load_frame(index, name, bin, png, cam, self.reference.clone())
    }
}

/// The KITTI object layout: `calib/N.txt` (P0..P3, R0_rect, Tr_velo_to_cam), `image_2/`,
/// `velodyne/`; every frame has its own calibration and image size.
pub struct KittiObject {
    dir: PathBuf,
    camera_name: String,
    frames: Vec<(String, PathBuf, PathBuf)>,
}

impl KittiObject {
    pub fn open(dir: &Path, camera: Option<&str>) -> Result<Self, SourceError> {
        let camera_name = pick_camera(
            camera,
            &[("image_2", &["cam2", "2", "left", "image_02"]), ("image_3", &["cam3", "3", "right", "image_03"])],
        )?;
        let lidar = list_files(&dir.join("velodyne"), &["bin"])?;
        let images = list_files(&dir.join(&camera_name), &["png"])?;
        let frames = pair_by_stem(dir, &lidar, &images)?;
        Ok(Self { dir: dir.to_path_buf(), camera_name, frames })
    }
}

impl Source for KittiObject {
    fn describe(&self) -> String {
        format!("kitti-object:{} ({})", self.dir.display(), self.camera_name)
    }
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        let (name, bin, png) =
            self.frames.get(index).ok_or(SourceError::FrameOutOfRange { index, len: self.frames.len() })?;
        let calib = CalibFile::read(&self.dir.join("calib").join(format!("{name}.txt")))?;
        let (w, h) = image::image_dimensions(png)
            .map_err(|e| SourceError::Image { path: png.clone(), detail: e.to_string() })?;
        let (cam, reference) = object_calib(&calib, &self.camera_name, w, h)?;
        load_frame(index, name, bin, png, cam, reference)
    }
}

/// The camera (`w` x `h` pixels) and reference extrinsic of a KITTI object calib file for
/// `camera_name` (`image_2` or `image_3`): `P2|P3`, `R0_rect`, `Tr_velo_to_cam`.
pub fn object_calib(
    calib: &CalibFile,
    camera_name: &str,
    w: u32,
    h: u32,
) -> Result<(PinholeCamera, Reference), SourceError> {
    let p = calib.mat3x4(&format!("P{}", camera_name.get(6..).unwrap_or("2")))?;
    let rect = calib.rotation("R0_rect")?;
    let velo = calib.se3_3x4("Tr_velo_to_cam")?;
    let cam = camera_from_p(&p, w, h);
    cam.validate().map_err(|source| SourceError::Intrinsics { path: calib.path().to_path_buf(), source })?;
    Ok((cam, rectified_reference(&p, &(rect * velo))))
}
