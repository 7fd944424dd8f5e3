//! Raw float32 point files: KITTI velodyne `.bin` (x, y, z, reflectance) and nuScenes
//! `.pcd.bin` (x, y, z, intensity, ring).

use super::{drop_nonfinite, SourceError};
use ipc_schemas::PointXYZI;
use std::path::Path;

/// Reads little-endian float32 records of `floats_per_point` values, taking the first four
/// as x, y, z, intensity. Returns the finite points and how many were dropped.
pub fn read_float_points(
    path: &Path,
    floats_per_point: usize,
    layout: &'static str,
) -> Result<(Vec<PointXYZI>, usize), SourceError> {
    let bytes = std::fs::read(path).map_err(|e| SourceError::io(path, &e))?;
    parse_float_points(path, &bytes, floats_per_point, layout)
}

/// [`read_float_points`] on bytes already read (`path` names them in errors).
pub fn parse_float_points(
    path: &Path,
    bytes: &[u8],
    floats_per_point: usize,
    layout: &'static str,
) -> Result<(Vec<PointXYZI>, usize), SourceError> {
    let record = 4 * floats_per_point;
    if !bytes.len().is_multiple_of(record) {
        return Err(SourceError::Truncated { path: path.to_path_buf(), len: bytes.len(), record, layout });
    }
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let mut points: Vec<PointXYZI> = bytes
        .chunks_exact(record)
        .map(|r| PointXYZI::new(f(&r[0..4]), f(&r[4..8]), f(&r[8..12]), f(&r[12..16])))
        .collect();
    let dropped = drop_nonfinite(&mut points);
    Ok((points, dropped))
}

/// A KITTI velodyne scan.
pub fn read_kitti_bin(path: &Path) -> Result<(Vec<PointXYZI>, usize), SourceError> {
    read_float_points(path, 4, "float32 x, y, z, reflectance")
}
