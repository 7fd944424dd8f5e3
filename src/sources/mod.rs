//! Recordings: KITTI (raw, odometry, object), the nuScenes sample, OpenCalib, PCD files and a
//! generic folder layout. Every command names a recording by one spec, `KIND:PATH`.
//!
//! A reader returns frames: a LiDAR scan (non-finite points dropped and counted), the
//! camera image, its intrinsics and, where the recording has one, the reference
//! `camera_from_lidar` with its convention named.

mod error;
mod float_points;
mod folder;
mod image_io;
mod kitti;
mod kitti_calib;
pub mod lzf;
mod nuscenes;
mod opencalib;
pub mod pcd;
mod synth_source;

pub use error::SourceError;
pub use float_points::{parse_float_points, read_float_points, read_kitti_bin};
pub use folder::{FolderCalib, FolderSource};
pub use image_io::load_rgb;
pub use kitti::{object_calib, KittiObject, KittiOdometry, KittiRaw};
pub use kitti_calib::CalibFile;
pub use nuscenes::NuScenesSample;
pub use opencalib::OpenCalibSource;
pub use synth_source::{read_synthetic_truth, spearman_at_lidar_pixels, write_synthetic_truth, SynthSource};

use crate::geometry::{PinholeCamera, Se3};
use image::RgbImage;
use ipc_schemas::PointXYZI;
use std::path::{Path, PathBuf};

/// A reference extrinsic and how it was derived.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    pub camera_from_lidar: Se3,
    /// Which convention produced it, for example `kitti-rect-cam2-full-offset`.
    pub convention: String,
    /// Other conventions the same recording supports, by name.
    pub alternatives: Vec<(String, Se3)>,
}

/// One LiDAR scan and the camera image paired with it.
#[derive(Debug, Clone)]
pub struct Frame {
    pub index: usize,
    /// A short name (file stem), for messages and output files.
    pub name: String,
    pub points: Vec<PointXYZI>,
    /// Points dropped because a coordinate or the intensity was NaN or infinite.
    pub dropped_nonfinite: usize,
    pub image: RgbImage,
    /// The intrinsics of `image` as stored (distortion included when the image is raw).
    pub camera: PinholeCamera,
    pub reference: Option<Reference>,
    pub lidar_stamp_ns: Option<i64>,
    pub camera_stamp_ns: Option<i64>,
    /// Exact depth and object ids, for synthetic recordings (from `synth:` or a folder written
    /// by `dstcalib synth`).
    pub synthetic: Option<crate::synth::SyntheticTruth>,
}

impl Frame {
    /// The frame as an undistorted pinhole camera sees it: the camera without distortion, the
    /// image resampled, and the synthetic truth (if any) moved to the same grid. Frames
    /// without distortion come back unchanged (one copy of the image).
    pub fn undistorted(&self) -> Result<(PinholeCamera, RgbImage, Option<crate::synth::SyntheticTruth>), String> {
        let image = crate::geometry::undistort_image(&self.camera, &self.image)?;
        let truth = match &self.synthetic {
            Some(t) if self.camera.has_distortion() => {
                Some(t.undistorted(&crate::geometry::UndistortMap::new(&self.camera)))
            }
            other => other.clone(),
        };
        Ok((self.camera.undistorted(), image, truth))
    }
}

/// A recording that yields frames by index.
pub trait Source: Send + Sync {
    /// `KIND:PATH (camera)`, for messages.
    fn describe(&self) -> String;
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Loads frame `index` (0-based).
    fn frame(&self, index: usize) -> Result<Frame, SourceError>;
}

/// The kinds a source spec may name.
pub const SOURCE_KINDS: &[&str] =
    &["kitti-raw", "kitti-odometry", "kitti-object", "nuscenes", "opencalib", "folder", "synth"];

/// A parsed `KIND:PATH`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceSpec {
    pub kind: String,
    pub path: PathBuf,
}

impl SourceSpec {
    pub fn parse(spec: &str) -> Result<Self, SourceError> {
        let Some((kind, path)) = spec.split_once(':') else {
            return Err(SourceError::BadSpec {
                spec: spec.to_string(),
                detail: format!("expected KIND:PATH with KIND one of {}", SOURCE_KINDS.join(", ")),
            });
        };
        if !SOURCE_KINDS.contains(&kind) {
            return Err(SourceError::BadSpec {
                spec: spec.to_string(),
                detail: format!("unknown kind {kind:?}; known: {}", SOURCE_KINDS.join(", ")),
            });
        }
        if path.is_empty() {
            return Err(SourceError::BadSpec { spec: spec.to_string(), detail: "the path is empty".into() });
        }
        Ok(Self { kind: kind.to_string(), path: PathBuf::from(path) })
    }
}

/// Opens a recording from its spec; `camera` picks one of several cameras (for example
/// `image_03` on KITTI or `CAM_BACK_LEFT` on nuScenes).
pub fn open_source(spec: &str, camera: Option<&str>) -> Result<Box<dyn Source>, SourceError> {
    let spec = SourceSpec::parse(spec)?;
    if spec.kind == "synth" {
        return Ok(Box::new(SynthSource::open(&spec.path.to_string_lossy(), camera)?));
    }
    let path = spec.path.as_path();
    if !path.is_dir() {
        return Err(SourceError::Io { path: path.to_path_buf(), detail: "no such directory".into() });
    }
    Ok(match spec.kind.as_str() {
        "kitti-raw" => Box::new(KittiRaw::open(path, camera)?),
        "kitti-odometry" => Box::new(KittiOdometry::open(path, camera)?),
        "kitti-object" => Box::new(KittiObject::open(path, camera)?),
        "nuscenes" => Box::new(NuScenesSample::open(path, camera)?),
        "opencalib" => Box::new(OpenCalibSource::open(path, camera)?),
        "folder" => Box::new(FolderSource::open(path, camera)?),
        other => unreachable!("kind {other} passed SourceSpec::parse"),
    })
}

/// Files in `dir` with one of `extensions` (lower case, no dot), sorted by name.
pub(crate) fn list_files(dir: &Path, extensions: &[&str]) -> Result<Vec<PathBuf>, SourceError> {
    let entries = std::fs::read_dir(dir).map_err(|e| SourceError::io(dir, &e))?;
    let mut out: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                    let lower = n.to_ascii_lowercase();
                    extensions.iter().any(|ext| lower.ends_with(&format!(".{ext}")))
                })
        })
        .collect();
    out.sort();
    Ok(out)
}

/// The file name without any of the given extensions (`000001.pcd.bin` -> `000001`).
pub(crate) fn stem_of(path: &Path) -> String {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    name.split('.').next().unwrap_or(name).to_string()
}

/// Pairs scans with images of the same file stem: (stem, scan, image), in scan order.
/// None paired is an error that says what was found.
pub(crate) fn pair_by_stem(
    dir: &Path,
    lidar: &[PathBuf],
    images: &[PathBuf],
) -> Result<Vec<(String, PathBuf, PathBuf)>, SourceError> {
    let mut out = Vec::new();
    for l in lidar {
        let s = stem_of(l);
        if let Some(i) = images.iter().find(|i| stem_of(i) == s) {
            out.push((s, l.clone(), i.clone()));
        }
    }
    if out.is_empty() {
        return Err(SourceError::NoFrames {
            dir: dir.to_path_buf(),
            detail: format!("{} scans and {} images, none with the same file stem", lidar.len(), images.len()),
        });
    }
    if let Some(note) = unpaired_note(dir, lidar, images) {
        tracing::warn!("{note}");
    }
    Ok(out)
}

/// What pairing by file stem leaves out of a recording in `dir`: the scans without an image of
/// the same stem and the images without a scan, named (the first few of each); None when
/// every file has its pair.
pub(crate) fn unpaired_note(dir: &Path, lidar: &[PathBuf], images: &[PathBuf]) -> Option<String> {
    let stems = |v: &[PathBuf]| v.iter().map(|p| stem_of(p)).collect::<std::collections::HashSet<String>>();
    let (ls, is) = (stems(lidar), stems(images));
    let alone = |v: &[PathBuf], other: &std::collections::HashSet<String>| -> Vec<String> {
        v.iter().filter(|p| !other.contains(&stem_of(p))).map(|p| p.display().to_string()).collect()
    };
    let (scans, imgs) = (alone(lidar, &is), alone(images, &ls));
    if scans.is_empty() && imgs.is_empty() {
        return None;
    }
    let list = |v: &[String]| {
        let mut s = v.iter().take(3).cloned().collect::<Vec<_>>().join(", ");
        if v.len() > 3 {
            s.push_str(&format!(" and {} more", v.len() - 3));
        }
        s
    };
    let mut parts = Vec::new();
    if !scans.is_empty() {
        parts.push(format!("{} scan(s) without an image of the same file stem ({})", scans.len(), list(&scans)));
    }
    if !imgs.is_empty() {
        parts.push(format!("{} image(s) without a scan of the same file stem ({})", imgs.len(), list(&imgs)));
    }
    Some(format!(
        "{}: {}: left out; frames are a scan and an image with the same file stem (0042.bin with 0042.png)",
        dir.display(),
        parts.join(" and ")
    ))
}

/// Keeps finite points, counting the others.
pub(crate) fn drop_nonfinite(points: &mut Vec<PointXYZI>) -> usize {
    let before = points.len();
    points.retain(PointXYZI::is_finite);
    before - points.len()
}

/// Checks that an image has the size its intrinsics are for.
pub(crate) fn check_image_size(path: &Path, image: &RgbImage, camera: &PinholeCamera) -> Result<(), SourceError> {
    if image.dimensions() != (camera.width, camera.height) {
        return Err(SourceError::ImageSize {
            path: path.to_path_buf(),
            found: image.dimensions(),
            expected: (camera.width, camera.height),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_errors_name_the_known_kinds() {
        let e = SourceSpec::parse("kitti:/tmp").unwrap_err().to_string();
        assert!(e.contains("kitti-raw") && e.contains("unknown kind"), "{e}");
        let e = SourceSpec::parse("/tmp/x").unwrap_err().to_string();
        assert!(e.contains("KIND:PATH"), "{e}");
        assert_eq!(SourceSpec::parse("nuscenes:/a:b").unwrap().path, PathBuf::from("/a:b"));
        assert_eq!(SourceSpec::parse("synth:kitti-left").unwrap().kind, "synth");
    }

    /// Bug caught: 3 scans and 2 images opened as "2 frames" without a word of the third scan.
    #[test]
    fn unpaired_files_are_named() {
        let p = |v: &[&str]| v.iter().map(PathBuf::from).collect::<Vec<_>>();
        let (l, i) = (p(&["l/0001.bin", "l/0002.bin", "l/0003.bin"]), p(&["i/0001.png", "i/0002.png", "i/0009.png"]));
        let note = unpaired_note(Path::new("rec"), &l, &i).unwrap();
        assert!(note.contains("l/0003.bin") && note.contains("i/0009.png") && note.contains("1 scan(s)"), "{note}");
        assert!(unpaired_note(Path::new("rec"), &l[..2], &i[..2]).is_none());
        let many = p(&["a/1.bin", "a/2.bin", "a/3.bin", "a/4.bin", "a/5.bin"]);
        assert!(unpaired_note(Path::new("rec"), &many, &i).unwrap().contains("and 2 more"));
    }
}
