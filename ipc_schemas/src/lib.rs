//! The wire contract of dstcalib.
//!
//! Every type here is `#[repr(C)]`, fixed size and free of pointers, so that it can live in
//! iceoryx2 shared memory and be read by a C or C++ stack (see ARCHITECTURE.md, Messages).
//! This crate starts with the point type that the whole project shares; the headers of the
//! services (`ScanHeader`, `ImageHeader`, ...) and the iceoryx2 `ZeroCopySend` derive are
//! added by the pipeline work. Layouts are asserted at compile time: changing a field is a
//! schema change and must bump [`SCHEMA_VERSION`].

#![forbid(unsafe_code)]

use core::mem::{align_of, offset_of, size_of};

/// Version of the wire contract. Checked when a service is opened and on every sample.
pub const SCHEMA_VERSION: u32 = 1;

/// Largest LiDAR scan a `lidar/scan` sample carries (an HDL-64E sweep is ~120k points; a
/// 128-beam sensor ~260k).
pub const MAX_SCAN_POINTS: usize = 300_000;

/// One LiDAR return in the LiDAR frame: metres, and the sensor's own intensity/reflectance
/// (KITTI: 0..1, nuScenes and most PCD files: 0..255).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PointXYZI {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub intensity: f32,
}

impl PointXYZI {
    pub const fn new(x: f32, y: f32, z: f32, intensity: f32) -> Self {
        Self { x, y, z, intensity }
    }

    /// True when all four values are finite (NaN and infinities are never propagated).
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite() && self.intensity.is_finite()
    }
}

const _: () = assert!(size_of::<PointXYZI>() == 16);
const _: () = assert!(align_of::<PointXYZI>() == 4);
const _: () = assert!(offset_of!(PointXYZI, intensity) == 12);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_points_are_detected() {
        assert!(PointXYZI::new(1.0, 2.0, 3.0, 0.5).is_finite());
        assert!(!PointXYZI::new(f32::NAN, 2.0, 3.0, 0.5).is_finite());
        assert!(!PointXYZI::new(1.0, f32::INFINITY, 3.0, 0.5).is_finite());
        assert!(!PointXYZI::new(1.0, 2.0, 3.0, f32::NEG_INFINITY).is_finite());
    }
}
