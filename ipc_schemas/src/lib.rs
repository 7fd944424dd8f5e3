//! The wire contract of dstcalib (ARCHITECTURE.md, Messages).
//!
//! Every type here is `#[repr(C)]`, fixed size and free of pointers, so it can live in
//! iceoryx2 shared memory and be read by a C or C++ stack (`include/dstcalib.h`, kept in step
//! by a test that compiles a C file with gcc and compares sizes and offsets). A service
//! carries a fixed-size header (the iceoryx2 user header) and a slice payload. Layouts are
//! asserted at compile time: changing a field is a schema change and must bump
//! [`SCHEMA_VERSION`] and the `/vN` of every changed type name, so that an old process fails at
//! service open (`IncompatibleTypes`) instead of misreading a sample; each sample's
//! `schema_version` is checked again on receipt.

use core::mem::{align_of, offset_of, size_of};
use iceoryx2::prelude::ZeroCopySend;

mod qos;
mod validate;

pub use qos::{Qos, Stream, PENDING_FRAMES, STREAMS};
pub use validate::{HeaderError, MAX_EXTRINSIC_TRANSLATION_M};

/// Version of the wire contract. Checked when a service is opened (type names end in `/v1`)
/// and on every sample.
pub const SCHEMA_VERSION: u32 = 1;

/// Largest LiDAR scan a `lidar/scan` sample carries (an HDL-64E sweep is ~120k points; a
/// 128-beam sensor ~260k).
pub const MAX_SCAN_POINTS: usize = 300_000;
/// Largest image side, pixels.
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Largest image payload: 2048x1550 RGB8 (Argoverse-like), 9.5 MB.
pub const MAX_IMAGE_BYTES: usize = 3 * 2048 * 1550;
/// Largest depth map (pixels) on the depth streams.
pub const MAX_DEPTH_PIXELS: usize = 2048 * 1550;
/// Longest reason text in a header, bytes (UTF-8, NUL-padded).
pub const REASON_BYTES: usize = 160;

/// The service name of `stream` for `rig`: `dstcalib/<rig>/<stream>`, so several
/// LiDAR-camera pairs share a machine.
pub fn service_name(rig: &str, stream: Stream) -> String {
    format!("dstcalib/{rig}/{}", stream.name())
}

/// One LiDAR return in the LiDAR frame: metres, and the sensor's own intensity/reflectance
/// (KITTI: 0..1, nuScenes and most PCD files: 0..255).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dstcalib/PointXYZI/v1")]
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

/// `lidar/scan`: header of a `[PointXYZI]` payload of exactly `point_count` points.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dstcalib/ScanHeader/v1")]
pub struct ScanHeader {
    pub schema_version: u32,
    pub sensor_id: u32,
    /// Pairs the scan with the image of the same `seq` (a publisher of both sends equal seqs).
    pub seq: u64,
    pub stamp_ns: i64,
    pub point_count: u32,
    pub reserved: u32,
}

/// Pixel encodings of `camera/image`.
pub const ENCODING_RGB8: u32 = 1;

/// `camera/image`: header of a `[u8]` payload of `stride * height` bytes, with the
/// intrinsics of the image as sent (OpenCV k1 k2 p1 p2 k3; zeros = undistorted).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dstcalib/ImageHeader/v1")]
pub struct ImageHeader {
    pub schema_version: u32,
    pub sensor_id: u32,
    pub seq: u64,
    pub stamp_ns: i64,
    pub width: u32,
    pub height: u32,
    /// Bytes per row (>= 3 * width for RGB8).
    pub stride: u32,
    pub encoding: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: [f64; 5],
}

/// What a depth map on a depth stream holds.
pub const DEPTH_RELATIVE: u32 = 1;
/// Metres.
pub const DEPTH_METRIC: u32 = 2;
/// The synthetic world's exact depth (metres), for the simulated monocular depth.
pub const DEPTH_TRUTH: u32 = 3;

/// Status values of [`DepthHeader::status`] and [`CloudHeader::status`].
pub const STATUS_OK: u32 = 0;
/// The frame is valid but unusable; `reason` says why.
pub const STATUS_UNUSABLE: u32 = 1;

/// `depth/relative`, `depth/metric`, `sim/depth`: header of a `[f32]` payload of
/// `width * height` values (row-major) for the image of the same `seq`. `sim/depth` carries
/// `2 * width * height` values: the exact depth, then the object id of each pixel (exact in f32).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dstcalib/DepthHeader/v1")]
pub struct DepthHeader {
    pub schema_version: u32,
    pub sensor_id: u32,
    pub seq: u64,
    pub stamp_ns: i64,
    pub width: u32,
    pub height: u32,
    /// [`DEPTH_RELATIVE`], [`DEPTH_METRIC`] or [`DEPTH_TRUTH`].
    pub kind: u32,
    pub status: u32,
    /// DAR: anchors used and LiDAR points that landed in view at the current extrinsic.
    pub anchors: u32,
    pub points_in_view: u32,
    /// DAR's held-out AbsRel (the frame's depth quality; infinity when unfitted).
    pub heldout_abs_rel: f64,
    /// Monotonic id of the extrinsic the metric depth was refined at (0 = the initial guess).
    pub extrinsic_seq: u64,
    /// The undistorted pinhole camera of the map (the image's, distortion removed).
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// UTF-8, NUL-padded.
    pub reason: [u8; REASON_BYTES],
}

impl Default for DepthHeader {
    fn default() -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            sensor_id: 0,
            seq: 0,
            stamp_ns: 0,
            width: 0,
            height: 0,
            kind: 0,
            status: STATUS_OK,
            anchors: 0,
            points_in_view: 0,
            heldout_abs_rel: f64::INFINITY,
            extrinsic_seq: 0,
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            reason: [0; REASON_BYTES],
        }
    }
}

/// `depth/cloud`: the camera depth cloud Q of one frame (camera frame, metres; `intensity`
/// unused), `point_count` points, made by the infer stage for the average stage.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dstcalib/CloudHeader/v1")]
pub struct CloudHeader {
    pub schema_version: u32,
    pub sensor_id: u32,
    pub seq: u64,
    pub stamp_ns: i64,
    pub point_count: u32,
    pub status: u32,
    pub points_in_view: u32,
    pub reserved: u32,
    pub heldout_abs_rel: f64,
    pub reason: [u8; REASON_BYTES],
}

impl Default for CloudHeader {
    fn default() -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            sensor_id: 0,
            seq: 0,
            stamp_ns: 0,
            point_count: 0,
            status: STATUS_OK,
            points_in_view: 0,
            reserved: 0,
            heldout_abs_rel: f64::INFINITY,
            reason: [0; REASON_BYTES],
        }
    }
}

/// States of [`Extrinsic::state`].
pub const STATE_WARMING_UP: u32 = 0;
pub const STATE_CONVERGED: u32 = 1;
/// The last window did not converge; the estimate is the last converged one.
pub const STATE_DEGRADED: u32 = 2;
pub const STATE_REFUSED: u32 = 3;

/// The name of an [`Extrinsic::state`] code, as logs and JSON reports spell it (C:
/// `dstcalib_state_text` in `include/dstcalib.h`, the same words).
pub fn state_text(state: u32) -> &'static str {
    match state {
        STATE_WARMING_UP => "warming up",
        STATE_CONVERGED => "converged",
        STATE_DEGRADED => "degraded",
        STATE_REFUSED => "refused",
        _ => "unknown state",
    }
}

/// `calib/extrinsic` (fixed size, no slice): the current best camera_from_lidar, fed back to
/// refine and infer and read by other stacks.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dstcalib/Extrinsic/v1")]
pub struct Extrinsic {
    pub schema_version: u32,
    pub state: u32,
    /// Increments with every published window result.
    pub seq: u64,
    pub stamp_ns: i64,
    /// Rotation of camera_from_lidar, quaternion order w, x, y, z (w >= 0).
    pub quaternion_wxyz: [f64; 4],
    pub translation_m: [f64; 3],
    /// Per-axis spread of the kept estimates: rotation about x, y, z (degrees), translation.
    pub spread_rotation_deg: [f64; 3],
    pub spread_translation_m: [f64; 3],
    pub frames_used: u32,
    pub frames_skipped: u32,
    pub reason: [u8; REASON_BYTES],
}

impl Default for Extrinsic {
    fn default() -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            state: STATE_WARMING_UP,
            seq: 0,
            stamp_ns: 0,
            quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
            translation_m: [0.0; 3],
            spread_rotation_deg: [0.0; 3],
            spread_translation_m: [0.0; 3],
            frames_used: 0,
            frames_skipped: 0,
            reason: [0; REASON_BYTES],
        }
    }
}

/// `learned/frame` (the header of a sample with an empty payload): the learned evaluation
/// module's estimate for one frame, made by the infer stage beside the frame's camera depth
/// cloud (same `seq`) for the average stage's SB* and PE+SB*. Published only when a module is
/// loaded.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dstcalib/LearnedHeader/v1")]
pub struct LearnedHeader {
    pub schema_version: u32,
    /// [`STATUS_OK`], or [`STATUS_UNUSABLE`] with the reason (the module refused the frame).
    pub status: u32,
    pub seq: u64,
    pub stamp_ns: i64,
    /// The `calib/extrinsic` seq the frame was evaluated at (0: the initial guess).
    pub extrinsic_seq: u64,
    /// camera_from_lidar the module rendered the LiDAR at (w, x, y, z; metres).
    pub at_quaternion_wxyz: [f64; 4],
    pub at_translation_m: [f64; 3],
    /// The module's estimate T* = ΔT * T_at (camera_from_lidar).
    pub quaternion_wxyz: [f64; 4],
    pub translation_m: [f64; 3],
    /// Self-consistency score in (0, 1]: 1 when the module asks for no further correction at T*.
    pub score: f64,
    /// The module's time on the frame (rendering, network, score), milliseconds.
    pub inference_ms: f64,
    pub reason: [u8; REASON_BYTES],
}

impl Default for LearnedHeader {
    fn default() -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            status: STATUS_OK,
            seq: 0,
            stamp_ns: 0,
            extrinsic_seq: 0,
            at_quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
            at_translation_m: [0.0; 3],
            quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
            translation_m: [0.0; 3],
            score: 0.0,
            inference_ms: 0.0,
            reason: [0; REASON_BYTES],
        }
    }
}

/// [`PathEstimates::pathway`] and [`PathEstimates::published`]: the pose estimator alone ...
pub const PATH_PE: u32 = 0;
/// ... SB*, the average of the learned module's per-frame estimates ...
pub const PATH_SB_STAR: u32 = 1;
/// ... the pose estimator with L_eva' pulling towards SB*.
pub const PATH_PE_SB_STAR: u32 = 2;
/// [`PathEstimates::agreement`]: the paths were not compared (no SB* in the window) ...
pub const PATHS_NOT_COMPARED: u32 = 0;
/// ... their rotations agree within their spreads ...
pub const PATHS_AGREE: u32 = 1;
/// ... they do not (the window is not published as converged).
pub const PATHS_DISAGREE: u32 = 2;

/// The name of a path code, as dstcalib's JSON spells it.
pub fn path_text(path: u32) -> &'static str {
    match path {
        PATH_PE => "pe",
        PATH_SB_STAR => "sb-star",
        PATH_PE_SB_STAR => "pe-sb-star",
        _ => "unknown path",
    }
}

/// `calib/paths` (fixed size, no slice): one per window, beside `calib/extrinsic` (same `seq`):
/// what each path of the window found, how far apart they are, and which one the window's
/// result is. Published only when a learned module runs upstream.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dstcalib/PathEstimates/v1")]
pub struct PathEstimates {
    pub schema_version: u32,
    /// The deploy's pathway ([`PATH_PE`], [`PATH_SB_STAR`], [`PATH_PE_SB_STAR`]).
    pub pathway: u32,
    /// The window (`calib/extrinsic`'s seq).
    pub seq: u64,
    pub stamp_ns: i64,
    /// Which path the window's result is.
    pub published: u32,
    /// [`PATHS_NOT_COMPARED`], [`PATHS_AGREE`] or [`PATHS_DISAGREE`].
    pub agreement: u32,
    /// 1 when the SB* fields hold an estimate (two or more learned frames), else 0.
    pub sb_star_valid: u32,
    /// 1 when the geometric fields hold an estimate, else 0.
    pub geometric_valid: u32,
    pub sb_star_quaternion_wxyz: [f64; 4],
    pub sb_star_translation_m: [f64; 3],
    /// Spread of SB*'s kept estimates: rotation about x, y, z (degrees), translation (m).
    pub sb_star_spread_rotation_deg: [f64; 3],
    pub sb_star_spread_translation_m: [f64; 3],
    pub geometric_quaternion_wxyz: [f64; 4],
    pub geometric_translation_m: [f64; 3],
    pub geometric_spread_rotation_deg: [f64; 3],
    pub geometric_spread_translation_m: [f64; 3],
    /// |SB* - geometric|: rotation about x, y, z (degrees), translation (m).
    pub disagreement_rotation_deg: [f64; 3],
    pub disagreement_translation_m: [f64; 3],
    /// Where the infer stage's module evaluates the next frames (camera_from_lidar): the
    /// published estimate after a converged window, else this window's SB* (SB*'s next pass).
    pub evaluate_at_quaternion_wxyz: [f64; 4],
    pub evaluate_at_translation_m: [f64; 3],
    pub frames_estimated: u32,
    pub frames_refused: u32,
    /// The module's median time per frame, milliseconds.
    pub sb_ms_per_frame: f64,
    pub reason: [u8; REASON_BYTES],
}

impl Default for PathEstimates {
    fn default() -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            pathway: PATH_PE,
            seq: 0,
            stamp_ns: 0,
            published: PATH_PE,
            agreement: PATHS_NOT_COMPARED,
            sb_star_valid: 0,
            geometric_valid: 0,
            sb_star_quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
            sb_star_translation_m: [0.0; 3],
            sb_star_spread_rotation_deg: [0.0; 3],
            sb_star_spread_translation_m: [0.0; 3],
            geometric_quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
            geometric_translation_m: [0.0; 3],
            geometric_spread_rotation_deg: [0.0; 3],
            geometric_spread_translation_m: [0.0; 3],
            disagreement_rotation_deg: [0.0; 3],
            disagreement_translation_m: [0.0; 3],
            evaluate_at_quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
            evaluate_at_translation_m: [0.0; 3],
            frames_estimated: 0,
            frames_refused: 0,
            sb_ms_per_frame: 0.0,
            reason: [0; REASON_BYTES],
        }
    }
}

/// Writes `text` into a NUL-padded reason field, cut at a character boundary.
pub fn set_reason(field: &mut [u8; REASON_BYTES], text: &str) {
    *field = [0; REASON_BYTES];
    let mut end = text.len().min(REASON_BYTES - 1);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    field[..end].copy_from_slice(&text.as_bytes()[..end]);
}

/// The text of a reason field (up to the first NUL; invalid UTF-8 replaced).
pub fn reason_text(field: &[u8; REASON_BYTES]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(REASON_BYTES);
    String::from_utf8_lossy(&field[..end]).into_owned()
}

const _: () = assert!(size_of::<PointXYZI>() == 16);
const _: () = assert!(align_of::<PointXYZI>() == 4);
const _: () = assert!(offset_of!(PointXYZI, intensity) == 12);
const _: () = assert!(size_of::<ScanHeader>() == 32);
const _: () = assert!(offset_of!(ScanHeader, point_count) == 24);
const _: () = assert!(size_of::<ImageHeader>() == 112);
const _: () = assert!(offset_of!(ImageHeader, fx) == 40);
const _: () = assert!(offset_of!(ImageHeader, distortion) == 72);
const _: () = assert!(size_of::<DepthHeader>() == 256);
const _: () = assert!(offset_of!(DepthHeader, heldout_abs_rel) == 48);
const _: () = assert!(offset_of!(DepthHeader, fx) == 64);
const _: () = assert!(offset_of!(DepthHeader, reason) == 96);
const _: () = assert!(size_of::<CloudHeader>() == 208);
const _: () = assert!(offset_of!(CloudHeader, reason) == 48);
const _: () = assert!(size_of::<Extrinsic>() == 296);
const _: () = assert!(offset_of!(Extrinsic, quaternion_wxyz) == 24);
const _: () = assert!(offset_of!(Extrinsic, frames_used) == 128);
const _: () = assert!(offset_of!(Extrinsic, reason) == 136);
const _: () = assert!(size_of::<LearnedHeader>() == 320);
const _: () = assert!(offset_of!(LearnedHeader, quaternion_wxyz) == 88);
const _: () = assert!(offset_of!(LearnedHeader, reason) == 160);
const _: () = assert!(size_of::<PathEstimates>() == 528);
const _: () = assert!(offset_of!(PathEstimates, sb_star_quaternion_wxyz) == 40);
const _: () = assert!(offset_of!(PathEstimates, evaluate_at_quaternion_wxyz) == 296);
const _: () = assert!(offset_of!(PathEstimates, frames_estimated) == 352);
const _: () = assert!(offset_of!(PathEstimates, reason) == 368);

/// Every type's size and field offsets, by the C names of `include/dstcalib.h` (the layout
/// test compares these with what gcc computes).
pub fn layout_table() -> Vec<(&'static str, usize)> {
    macro_rules! t {
        ($v:ident, $ty:ty, $c:literal, [$($f:ident),*]) => {
            $v.push((concat!("sizeof(", $c, ")"), size_of::<$ty>()));
            $v.push((concat!("alignof(", $c, ")"), align_of::<$ty>()));
            $($v.push((concat!($c, ".", stringify!($f)), offset_of!($ty, $f)));)*
        };
    }
    let mut v = Vec::new();
    t!(v, PointXYZI, "dstcalib_point_xyzi", [x, y, z, intensity]);
    t!(v, ScanHeader, "dstcalib_scan_header", [schema_version, sensor_id, seq, stamp_ns, point_count, reserved]);
    t!(
        v,
        ImageHeader,
        "dstcalib_image_header",
        [schema_version, sensor_id, seq, stamp_ns, width, height, stride, encoding, fx, fy, cx, cy, distortion]
    );
    t!(
        v,
        DepthHeader,
        "dstcalib_depth_header",
        [
            schema_version,
            sensor_id,
            seq,
            stamp_ns,
            width,
            height,
            kind,
            status,
            anchors,
            points_in_view,
            heldout_abs_rel,
            extrinsic_seq,
            reason
        ]
    );
    t!(
        v,
        CloudHeader,
        "dstcalib_cloud_header",
        [
            schema_version,
            sensor_id,
            seq,
            stamp_ns,
            point_count,
            status,
            points_in_view,
            reserved,
            heldout_abs_rel,
            reason
        ]
    );
    t!(
        v,
        Extrinsic,
        "dstcalib_extrinsic",
        [
            schema_version,
            state,
            seq,
            stamp_ns,
            quaternion_wxyz,
            translation_m,
            spread_rotation_deg,
            spread_translation_m,
            frames_used,
            frames_skipped,
            reason
        ]
    );
    t!(
        v,
        LearnedHeader,
        "dstcalib_learned_header",
        [
            schema_version,
            status,
            seq,
            stamp_ns,
            extrinsic_seq,
            at_quaternion_wxyz,
            at_translation_m,
            quaternion_wxyz,
            translation_m,
            score,
            inference_ms,
            reason
        ]
    );
    t!(
        v,
        PathEstimates,
        "dstcalib_path_estimates",
        [
            schema_version,
            pathway,
            seq,
            stamp_ns,
            published,
            agreement,
            sb_star_valid,
            geometric_valid,
            sb_star_quaternion_wxyz,
            sb_star_translation_m,
            sb_star_spread_rotation_deg,
            sb_star_spread_translation_m,
            geometric_quaternion_wxyz,
            geometric_translation_m,
            geometric_spread_rotation_deg,
            geometric_spread_translation_m,
            disagreement_rotation_deg,
            disagreement_translation_m,
            evaluate_at_quaternion_wxyz,
            evaluate_at_translation_m,
            frames_estimated,
            frames_refused,
            sb_ms_per_frame,
            reason
        ]
    );
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Catches a state named by the wrong word: a warming-up estimate once printed as "refused".
    #[test]
    fn every_state_has_its_own_name() {
        let names = [STATE_WARMING_UP, STATE_CONVERGED, STATE_DEGRADED, STATE_REFUSED, 99].map(state_text);
        assert_eq!(names, ["warming up", "converged", "degraded", "refused", "unknown state"]);
    }

    #[test]
    fn non_finite_points_are_detected() {
        assert!(PointXYZI::new(1.0, 2.0, 3.0, 0.5).is_finite());
        assert!(!PointXYZI::new(f32::NAN, 2.0, 3.0, 0.5).is_finite());
        assert!(!PointXYZI::new(1.0, f32::INFINITY, 3.0, 0.5).is_finite());
        assert!(!PointXYZI::new(1.0, 2.0, 3.0, f32::NEG_INFINITY).is_finite());
    }

    #[test]
    fn reasons_round_trip_and_cut_at_char_boundaries() {
        let mut f = [0xffu8; REASON_BYTES];
        set_reason(&mut f, "too few anchors");
        assert_eq!(reason_text(&f), "too few anchors");
        let long = "é".repeat(100);
        set_reason(&mut f, &long);
        let back = reason_text(&f);
        assert!(back.len() < REASON_BYTES && long.starts_with(&back), "{back}");
    }

    #[test]
    fn service_names_follow_the_scheme() {
        assert_eq!(service_name("kitti-left", Stream::Scan), "dstcalib/kitti-left/lidar/scan");
        assert_eq!(service_name("r", Stream::Extrinsic), "dstcalib/r/calib/extrinsic");
    }
}
