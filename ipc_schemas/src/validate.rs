//! Every field of every incoming header is checked against the payload before use: a
//! sample from another stack (or a broken one) is rejected with a reason, never trusted.

use crate::{
    CloudHeader, DepthHeader, Extrinsic, ImageHeader, LearnedHeader, PathEstimates, ScanHeader, DEPTH_METRIC,
    DEPTH_RELATIVE, DEPTH_TRUTH, ENCODING_RGB8, MAX_DEPTH_PIXELS, MAX_IMAGE_BYTES, MAX_IMAGE_SIDE, MAX_SCAN_POINTS,
    SCHEMA_VERSION, STATE_CONVERGED, STATE_DEGRADED, STATE_REFUSED, STATE_WARMING_UP, STATUS_OK, STATUS_UNUSABLE,
};

/// Why a sample was rejected.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HeaderError {
    SchemaVersion { found: u32 },
    TooLarge { what: &'static str, count: usize, max: usize },
    LengthMismatch { what: &'static str, header: usize, payload: usize },
    BadField { what: &'static str, detail: String },
}

impl core::fmt::Display for HeaderError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            HeaderError::SchemaVersion { found } => write!(
                f,
                "schema_version {found}, this build speaks {SCHEMA_VERSION}: publisher and pipeline come from different dstcalib releases"
            ),
            HeaderError::TooLarge { what, count, max } => write!(f, "{what}: {count} exceeds the capacity {max}"),
            HeaderError::LengthMismatch { what, header, payload } => {
                write!(f, "{what}: the header says {header} but the payload holds {payload}")
            }
            HeaderError::BadField { what, detail } => write!(f, "{what}: {detail}"),
        }
    }
}

impl std::error::Error for HeaderError {}

fn version(v: u32) -> Result<(), HeaderError> {
    if v == SCHEMA_VERSION {
        Ok(())
    } else {
        Err(HeaderError::SchemaVersion { found: v })
    }
}

fn status(s: u32) -> Result<(), HeaderError> {
    if s == STATUS_OK || s == STATUS_UNUSABLE {
        Ok(())
    } else {
        Err(HeaderError::BadField { what: "status", detail: format!("unknown status {s}") })
    }
}

impl ScanHeader {
    /// Checks the header against a payload of `payload_len` points.
    pub fn validate(&self, payload_len: usize) -> Result<(), HeaderError> {
        version(self.schema_version)?;
        let n = self.point_count as usize;
        if n > MAX_SCAN_POINTS {
            return Err(HeaderError::TooLarge { what: "scan point_count", count: n, max: MAX_SCAN_POINTS });
        }
        if n != payload_len {
            return Err(HeaderError::LengthMismatch { what: "scan point_count", header: n, payload: payload_len });
        }
        Ok(())
    }
}

impl ImageHeader {
    /// The header of an undistorted RGB8 image of `width` x `height` (rows packed, stride
    /// 3 * width) with pinhole intrinsics, at the current schema version; seq, stamp and sensor
    /// id 0 (set them with struct update syntax).
    pub fn rgb8(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            width,
            height,
            stride: 3 * width,
            encoding: ENCODING_RGB8,
            fx,
            fy,
            cx,
            cy,
            ..Default::default()
        }
    }

    /// Checks the header (size, encoding, intrinsics) against a payload of `payload_len` bytes.
    pub fn validate(&self, payload_len: usize) -> Result<(), HeaderError> {
        version(self.schema_version)?;
        if self.encoding != ENCODING_RGB8 {
            return Err(HeaderError::BadField {
                what: "image encoding",
                detail: format!("{} is not RGB8 ({ENCODING_RGB8}), the only encoding supported", self.encoding),
            });
        }
        let (w, h) = (self.width, self.height);
        if w == 0 || h == 0 || w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
            return Err(HeaderError::BadField {
                what: "image size",
                detail: format!("{w}x{h} is outside 1..={MAX_IMAGE_SIDE} pixels per side"),
            });
        }
        if (self.stride as u64) < 3 * u64::from(w) {
            return Err(HeaderError::BadField {
                what: "image stride",
                detail: format!("{} bytes per row is less than 3 * width = {}", self.stride, 3 * u64::from(w)),
            });
        }
        let bytes = self.stride as usize * h as usize;
        if bytes > MAX_IMAGE_BYTES {
            return Err(HeaderError::TooLarge { what: "image bytes", count: bytes, max: MAX_IMAGE_BYTES });
        }
        if bytes != payload_len {
            return Err(HeaderError::LengthMismatch {
                what: "image stride * height",
                header: bytes,
                payload: payload_len,
            });
        }
        let intr = [self.fx, self.fy, self.cx, self.cy];
        if intr.iter().chain(&self.distortion).any(|v| !v.is_finite()) || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(HeaderError::BadField {
                what: "image intrinsics",
                detail: format!(
                    "fx {} fy {} cx {} cy {}: need finite values and positive focal lengths",
                    self.fx, self.fy, self.cx, self.cy
                ),
            });
        }
        Ok(())
    }
}

impl DepthHeader {
    /// Checks the header against a payload of `payload_len` values and the expected `kind`.
    pub fn validate(&self, payload_len: usize, kind: u32) -> Result<(), HeaderError> {
        version(self.schema_version)?;
        if ![DEPTH_RELATIVE, DEPTH_METRIC, DEPTH_TRUTH].contains(&self.kind) || self.kind != kind {
            return Err(HeaderError::BadField {
                what: "depth kind",
                detail: format!("{} on a stream that carries kind {kind}", self.kind),
            });
        }
        status(self.status)?;
        let n = self.width as usize * self.height as usize;
        if n > MAX_DEPTH_PIXELS {
            return Err(HeaderError::TooLarge { what: "depth pixels", count: n, max: MAX_DEPTH_PIXELS });
        }
        let intr = [self.fx, self.fy, self.cx, self.cy];
        if intr.iter().any(|v| !v.is_finite()) || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(HeaderError::BadField {
                what: "depth intrinsics",
                detail: format!("fx {} fy {}: need finite values and positive focal lengths", self.fx, self.fy),
            });
        }
        // An unusable metric frame may carry no values.
        let expected = match (self.status, self.kind) {
            (STATUS_UNUSABLE, _) => 0,
            (_, DEPTH_TRUTH) => 2 * n,
            _ => n,
        };
        if payload_len != expected {
            return Err(HeaderError::LengthMismatch {
                what: "depth width * height",
                header: expected,
                payload: payload_len,
            });
        }
        Ok(())
    }
}

impl CloudHeader {
    pub fn validate(&self, payload_len: usize) -> Result<(), HeaderError> {
        version(self.schema_version)?;
        status(self.status)?;
        let n = self.point_count as usize;
        if n > MAX_DEPTH_PIXELS {
            return Err(HeaderError::TooLarge { what: "cloud point_count", count: n, max: MAX_DEPTH_PIXELS });
        }
        if n != payload_len {
            return Err(HeaderError::LengthMismatch { what: "cloud point_count", header: n, payload: payload_len });
        }
        Ok(())
    }
}

/// The largest LiDAR-to-camera offset an estimate may carry (a sensor rig, not a fleet).
pub const MAX_EXTRINSIC_TRANSLATION_M: f64 = 100.0;

impl Extrinsic {
    /// Checks an estimate before it is used as the current extrinsic: known state, a finite
    /// unit quaternion (|q| within 1e-3 of 1), a finite translation within 100 m. A NaN here
    /// would poison every later projection of the stage that trusts it.
    pub fn validate(&self) -> Result<(), HeaderError> {
        version(self.schema_version)?;
        if ![STATE_WARMING_UP, STATE_CONVERGED, STATE_DEGRADED, STATE_REFUSED].contains(&self.state) {
            return Err(HeaderError::BadField {
                what: "extrinsic state",
                detail: format!("unknown state {}", self.state),
            });
        }
        let q = self.quaternion_wxyz;
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm.is_finite() && (norm - 1.0).abs() <= 1e-3) {
            return Err(HeaderError::BadField {
                what: "extrinsic quaternion",
                detail: format!("{q:?} has norm {norm}: need a finite unit quaternion (w, x, y, z)"),
            });
        }
        let t = self.translation_m;
        if t.iter().any(|v| !v.is_finite() || v.abs() > MAX_EXTRINSIC_TRANSLATION_M) {
            return Err(HeaderError::BadField {
                what: "extrinsic translation",
                detail: format!("{t:?} m: need finite values within {MAX_EXTRINSIC_TRANSLATION_M} m"),
            });
        }
        Ok(())
    }
}

/// A finite unit quaternion (|q| within 1e-3 of 1) and a finite translation within
/// [`MAX_EXTRINSIC_TRANSLATION_M`].
fn pose(what: &'static str, q: [f64; 4], t: [f64; 3]) -> Result<(), HeaderError> {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm.is_finite() && (norm - 1.0).abs() <= 1e-3) {
        return Err(HeaderError::BadField {
            what,
            detail: format!("quaternion {q:?} has norm {norm}: need a finite unit quaternion (w, x, y, z)"),
        });
    }
    if t.iter().any(|v| !v.is_finite() || v.abs() > MAX_EXTRINSIC_TRANSLATION_M) {
        return Err(HeaderError::BadField {
            what,
            detail: format!("translation {t:?} m: need finite values within {MAX_EXTRINSIC_TRANSLATION_M} m"),
        });
    }
    Ok(())
}

impl LearnedHeader {
    /// Checks a learned estimate before the average stage takes it: version, status, an empty
    /// payload, two valid poses and a score in [0, 1] on a usable frame.
    pub fn validate(&self, payload_len: usize) -> Result<(), HeaderError> {
        version(self.schema_version)?;
        status(self.status)?;
        if payload_len != 0 {
            return Err(HeaderError::LengthMismatch { what: "learned payload", header: 0, payload: payload_len });
        }
        if self.status != STATUS_OK {
            return Ok(());
        }
        pose("learned evaluation pose", self.at_quaternion_wxyz, self.at_translation_m)?;
        pose("learned estimate", self.quaternion_wxyz, self.translation_m)?;
        if !(0.0..=1.0).contains(&self.score) {
            return Err(HeaderError::BadField {
                what: "learned score",
                detail: format!("{}: a self-consistency score lies in [0, 1]", self.score),
            });
        }
        Ok(())
    }
}

impl PathEstimates {
    /// Checks a window's path estimates before a stage evaluates frames at `evaluate_at` or a
    /// reader shows them: version, known path and agreement codes, valid poses (the estimates'
    /// only where marked valid).
    pub fn validate(&self) -> Result<(), HeaderError> {
        version(self.schema_version)?;
        let paths = [crate::PATH_PE, crate::PATH_SB_STAR, crate::PATH_PE_SB_STAR];
        if !paths.contains(&self.pathway) || !paths.contains(&self.published) {
            return Err(HeaderError::BadField {
                what: "paths pathway",
                detail: format!("pathway {} / published {}: unknown path codes", self.pathway, self.published),
            });
        }
        if self.agreement > crate::PATHS_DISAGREE {
            return Err(HeaderError::BadField {
                what: "paths agreement",
                detail: format!("unknown code {}", self.agreement),
            });
        }
        pose("paths evaluate_at", self.evaluate_at_quaternion_wxyz, self.evaluate_at_translation_m)?;
        if self.sb_star_valid == 1 {
            pose("paths SB* estimate", self.sb_star_quaternion_wxyz, self.sb_star_translation_m)?;
        }
        if self.geometric_valid == 1 {
            pose("paths geometric estimate", self.geometric_quaternion_wxyz, self.geometric_translation_m)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: u32, h: u32) -> ImageHeader {
        ImageHeader::rgb8(w, h, 700.0, 700.0, w as f64 / 2.0, h as f64 / 2.0)
    }

    #[test]
    fn scan_headers_are_checked_against_their_payload() {
        let h = ScanHeader { schema_version: SCHEMA_VERSION, point_count: 10, ..Default::default() };
        assert_eq!(h.validate(10), Ok(()));
        assert!(matches!(h.validate(9), Err(HeaderError::LengthMismatch { .. })));
        let big = ScanHeader { point_count: MAX_SCAN_POINTS as u32 + 1, ..h };
        assert!(matches!(big.validate(MAX_SCAN_POINTS + 1), Err(HeaderError::TooLarge { .. })));
        let old = ScanHeader { schema_version: 0, ..h };
        assert!(old.validate(10).unwrap_err().to_string().contains("different dstcalib releases"));
    }

    #[test]
    fn image_headers_reject_every_bad_field() {
        assert_eq!(image(4, 2).validate(24), Ok(()));
        assert!(image(4, 2).validate(23).is_err());
        assert!(image(0, 2).validate(0).is_err());
        assert!(ImageHeader { stride: 11, ..image(4, 2) }.validate(22).is_err());
        assert!(ImageHeader { encoding: 7, ..image(4, 2) }.validate(24).is_err());
        assert!(ImageHeader { fx: f64::NAN, ..image(4, 2) }.validate(24).is_err());
        assert!(ImageHeader { fy: -1.0, ..image(4, 2) }.validate(24).is_err());
        // A padded stride is fine when the payload matches it.
        assert_eq!(ImageHeader { stride: 16, ..image(4, 2) }.validate(32), Ok(()));
        // stride * height overflowing the capacity is caught before anything is read.
        let huge = ImageHeader { stride: u32::MAX, ..image(8192, 8192) };
        assert!(matches!(huge.validate(0), Err(HeaderError::TooLarge { .. })));
    }

    #[test]
    fn depth_headers_check_kind_status_and_length() {
        let h = DepthHeader { width: 4, height: 2, kind: DEPTH_METRIC, fx: 5.0, fy: 5.0, ..Default::default() };
        assert_eq!(h.validate(8, DEPTH_METRIC), Ok(()));
        assert!(h.validate(8, DEPTH_RELATIVE).is_err());
        assert!(h.validate(7, DEPTH_METRIC).is_err());
        let unusable = DepthHeader { status: STATUS_UNUSABLE, ..h };
        assert_eq!(unusable.validate(0, DEPTH_METRIC), Ok(()));
        assert!(DepthHeader { status: 9, ..h }.validate(8, DEPTH_METRIC).is_err());
    }

    #[test]
    fn extrinsics_with_nan_or_unnormalised_rotation_are_rejected() {
        let good = Extrinsic { state: STATE_CONVERGED, ..Default::default() };
        assert_eq!(good.validate(), Ok(()));
        let nan = Extrinsic { quaternion_wxyz: [f64::NAN, 0.0, 0.0, 0.0], ..good };
        assert!(nan.validate().unwrap_err().to_string().contains("unit quaternion"));
        let zero = Extrinsic { quaternion_wxyz: [0.0; 4], ..good };
        assert!(zero.validate().is_err());
        let far = Extrinsic { translation_m: [0.0, 1e6, 0.0], ..good };
        assert!(far.validate().unwrap_err().to_string().contains("within 100 m"));
        let inf = Extrinsic { translation_m: [f64::INFINITY, 0.0, 0.0], ..good };
        assert!(inf.validate().is_err());
        let state = Extrinsic { state: 9, ..good };
        assert!(state.validate().unwrap_err().to_string().contains("unknown state 9"));
        let old = Extrinsic { schema_version: 7, ..good };
        assert!(matches!(old.validate(), Err(HeaderError::SchemaVersion { found: 7 })));
    }

    /// Catches a learned estimate that would poison the average (a NaN pose, a non-unit
    /// quaternion, a score outside [0, 1], a payload where there is none) and an unusable frame
    /// refused for the poses it does not carry.
    #[test]
    fn learned_headers_are_checked() {
        let ok = LearnedHeader { score: 0.8, ..Default::default() };
        assert_eq!(ok.validate(0), Ok(()));
        assert!(matches!(ok.validate(3), Err(HeaderError::LengthMismatch { .. })));
        let nan = LearnedHeader { translation_m: [f64::NAN, 0.0, 0.0], ..ok };
        assert!(matches!(nan.validate(0), Err(HeaderError::BadField { what: "learned estimate", .. })));
        let q = LearnedHeader { at_quaternion_wxyz: [2.0, 0.0, 0.0, 0.0], ..ok };
        assert!(matches!(q.validate(0), Err(HeaderError::BadField { what: "learned evaluation pose", .. })));
        assert!(LearnedHeader { score: 1.5, ..ok }.validate(0).is_err());
        let refused = LearnedHeader { status: STATUS_UNUSABLE, quaternion_wxyz: [0.0; 4], ..ok };
        assert_eq!(refused.validate(0), Ok(()));
        assert!(LearnedHeader { schema_version: 99, ..ok }.validate(0).is_err());
    }

    /// Catches a window message that would send the infer stage to a NaN pose or a reader to
    /// unknown codes, and one refused for the estimates it says it does not carry.
    #[test]
    fn path_estimates_are_checked() {
        let ok = PathEstimates::default();
        assert_eq!(ok.validate(), Ok(()));
        let nan = PathEstimates { evaluate_at_translation_m: [f64::NAN, 0.0, 0.0], ..ok };
        assert!(matches!(nan.validate(), Err(HeaderError::BadField { what: "paths evaluate_at", .. })));
        assert!(PathEstimates { published: 7, ..ok }.validate().is_err());
        assert!(PathEstimates { agreement: 9, ..ok }.validate().is_err());
        let no_sb = PathEstimates { sb_star_quaternion_wxyz: [0.0; 4], ..ok };
        assert_eq!(no_sb.validate(), Ok(()));
        assert!(PathEstimates { sb_star_valid: 1, ..no_sb }.validate().is_err());
    }
}
