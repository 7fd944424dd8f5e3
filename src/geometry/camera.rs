//! Pinhole cameras with OpenCV distortion, and image undistortion.
//!
//! Pixels are (u, v) = (column, row), origin at the top-left pixel's centre: a point on the
//! optical axis lands at (cx, cy). Distortion follows OpenCV's five-parameter model
//! (k1, k2, p1, p2, k3).

use image::RgbImage;
use serde::{Deserialize, Serialize};

/// Height and width of the virtual camera every network input is rendered in (docs/method.md §0).
pub const VIRTUAL_HEIGHT: u32 = 256;
pub const VIRTUAL_WIDTH: u32 = 512;
pub const VIRTUAL_FOCAL_PX: f64 = 600.0;

/// A pinhole camera. `distortion` is OpenCV's (k1, k2, p1, p2, k3); all zero = none.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub distortion: [f64; 5],
}

/// Why intrinsics are refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum IntrinsicsError {
    #[error("image size {width}x{height} is empty or larger than 16384 px")]
    BadSize { width: u32, height: u32 },
    #[error("focal lengths fx = {fx}, fy = {fy} must be finite and positive")]
    BadFocal { fx: f64, fy: f64 },
    #[error("focal length {f:.1} px gives a field of view of {fov_deg:.1}° across {width} px: expected 5°-175° (is the focal length in mm or for another resolution?)")]
    AbsurdFieldOfView { f: f64, width: u32, fov_deg: f64 },
    #[error("fx/fy = {ratio:.3}: pixels this far from square are not plausible (expected 0.5-2)")]
    AbsurdAspect { ratio: f64 },
    #[error(
        "principal point ({cx:.1}, {cy:.1}) lies outside the {width}x{height} image (is it for another resolution?)"
    )]
    PrincipalPointOutside { cx: f64, cy: f64, width: u32, height: u32 },
    #[error("distortion coefficient {name} = {value} is not finite or beyond ±50")]
    BadDistortion { name: &'static str, value: f64 },
}

impl PinholeCamera {
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { width, height, fx, fy, cx, cy, distortion: [0.0; 5] }
    }

    /// The virtual camera of docs/method.md §0: 256 x 512, f = 600 px, principal point at the centre.
    pub fn virtual_camera() -> Self {
        Self::new(
            VIRTUAL_WIDTH,
            VIRTUAL_HEIGHT,
            VIRTUAL_FOCAL_PX,
            VIRTUAL_FOCAL_PX,
            f64::from(VIRTUAL_WIDTH) / 2.0,
            f64::from(VIRTUAL_HEIGHT) / 2.0,
        )
    }

    pub fn with_distortion(mut self, d: [f64; 5]) -> Self {
        self.distortion = d;
        self
    }

    pub fn has_distortion(&self) -> bool {
        self.distortion.iter().any(|v| *v != 0.0)
    }

    /// The same camera without distortion: what an undistorted image is seen through.
    pub fn undistorted(&self) -> Self {
        Self { distortion: [0.0; 5], ..*self }
    }

    /// Checks that the intrinsics describe a plausible camera.
    pub fn validate(&self) -> Result<(), IntrinsicsError> {
        let (w, h) = (self.width, self.height);
        if w == 0 || h == 0 || w > 16384 || h > 16384 {
            return Err(IntrinsicsError::BadSize { width: w, height: h });
        }
        if !(self.fx.is_finite() && self.fy.is_finite() && self.fx > 0.0 && self.fy > 0.0) {
            return Err(IntrinsicsError::BadFocal { fx: self.fx, fy: self.fy });
        }
        let fov_deg = 2.0 * (f64::from(w) / (2.0 * self.fx)).atan().to_degrees();
        if !(5.0..=175.0).contains(&fov_deg) {
            return Err(IntrinsicsError::AbsurdFieldOfView { f: self.fx, width: w, fov_deg });
        }
        let ratio = self.fx / self.fy;
        if !(0.5..=2.0).contains(&ratio) {
            return Err(IntrinsicsError::AbsurdAspect { ratio });
        }
        let inside = self.cx.is_finite()
            && self.cy.is_finite()
            && (0.0..=f64::from(w)).contains(&self.cx)
            && (0.0..=f64::from(h)).contains(&self.cy);
        if !inside {
            return Err(IntrinsicsError::PrincipalPointOutside { cx: self.cx, cy: self.cy, width: w, height: h });
        }
        for (name, value) in ["k1", "k2", "p1", "p2", "k3"].into_iter().zip(self.distortion) {
            if !value.is_finite() || value.abs() > 50.0 {
                return Err(IntrinsicsError::BadDistortion { name, value });
            }
        }
        Ok(())
    }

    /// Applies the distortion model to normalised coordinates (x, y) = (X/Z, Y/Z).
    pub fn distort_normalized(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        (xd, yd)
    }

    /// Projects a camera-frame point to pixels, with distortion. None behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        if p[2] <= 1e-6 {
            return None;
        }
        let (x, y) = (p[0] / p[2], p[1] / p[2]);
        let (xd, yd) = if self.has_distortion() { self.distort_normalized(x, y) } else { (x, y) };
        Some((self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// Normalised undistorted coordinates of a *distorted* pixel (OpenCV's fixed-point
    /// iteration, 20 steps: converges for the distortions of real lenses).
    pub fn undistort_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        let (xd, yd) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        if !self.has_distortion() {
            return (xd, yd);
        }
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            x = (xd - dx) / radial;
            y = (yd - dy) / radial;
        }
        (x, y)
    }

    /// The ray (normalised coordinates, z = 1) through an undistorted pixel.
    pub fn unproject_undistorted(&self, u: f64, v: f64) -> (f64, f64) {
        ((u - self.cx) / self.fx, (v - self.cy) / self.fy)
    }

    /// Horizontal field of view in degrees.
    pub fn hfov_deg(&self) -> f64 {
        2.0 * (f64::from(self.width) / (2.0 * self.fx)).atan().to_degrees()
    }

    /// A copy scaled to another resolution (the principal point and focal lengths follow).
    pub fn scaled_to(&self, width: u32, height: u32) -> Self {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            distortion: self.distortion,
        }
    }
}

/// A precomputed map from undistorted output pixels to distorted source pixels: build once
/// per camera, apply per frame without allocation.
#[derive(Debug, Clone)]
pub struct UndistortMap {
    width: u32,
    height: u32,
    /// Source (u, v) per output pixel, row-major; NaN where the source falls outside.
    map: Vec<(f32, f32)>,
}

impl UndistortMap {
    /// The map for `camera`; the output keeps the same K, without distortion.
    pub fn new(camera: &PinholeCamera) -> Self {
        let (w, h) = (camera.width, camera.height);
        let mut map = Vec::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                let (x, y) = camera.unproject_undistorted(f64::from(u), f64::from(v));
                let (xd, yd) = camera.distort_normalized(x, y);
                let su = camera.fx * xd + camera.cx;
                let sv = camera.fy * yd + camera.cy;
                let inside = su >= 0.0 && sv >= 0.0 && su <= f64::from(w - 1) && sv <= f64::from(h - 1);
                map.push(if inside { (su as f32, sv as f32) } else { (f32::NAN, f32::NAN) });
            }
        }
        Self { width: w, height: h, map }
    }

    /// Nearest-neighbour resampling of any per-pixel values (depth, ids) from the distorted
    /// grid to the undistorted one; `outside` where the source falls outside the image.
    pub fn remap_nearest<T: Copy>(&self, src: &[T], outside: T, dst: &mut Vec<T>) {
        dst.clear();
        let w = self.width as usize;
        dst.extend(self.map.iter().map(|&(su, sv)| {
            if su.is_nan() {
                outside
            } else {
                src[sv.round() as usize * w + su.round() as usize]
            }
        }));
    }

    /// Bilinear resampling of `src` (which must have the camera's size) into `dst`.
    pub fn apply(&self, src: &RgbImage, dst: &mut RgbImage) -> Result<(), String> {
        if src.dimensions() != (self.width, self.height) {
            return Err(format!(
                "image is {}x{}, the camera's intrinsics are for {}x{}",
                src.width(),
                src.height(),
                self.width,
                self.height
            ));
        }
        if dst.dimensions() != (self.width, self.height) {
            *dst = RgbImage::new(self.width, self.height);
        }
        let w = self.width as usize;
        let raw = src.as_raw();
        for (i, (px, &(su, sv))) in dst.pixels_mut().zip(self.map.iter()).enumerate() {
            let _ = i;
            if su.is_nan() {
                px.0 = [0, 0, 0];
                continue;
            }
            let u0 = su.floor() as usize;
            let v0 = sv.floor() as usize;
            let u1 = (u0 + 1).min(w - 1);
            let v1 = (v0 + 1).min(self.height as usize - 1);
            let (fu, fv) = (su - u0 as f32, sv - v0 as f32);
            for ch in 0..3 {
                let p = |uu: usize, vv: usize| f32::from(raw[(vv * w + uu) * 3 + ch]);
                let top = p(u0, v0) * (1.0 - fu) + p(u1, v0) * fu;
                let bottom = p(u0, v1) * (1.0 - fu) + p(u1, v1) * fu;
                px.0[ch] = (top * (1.0 - fv) + bottom * fv).round().clamp(0.0, 255.0) as u8;
            }
        }
        Ok(())
    }
}

/// Undistorts an image once (allocates; use [`UndistortMap`] per frame).
pub fn undistort_image(camera: &PinholeCamera, src: &RgbImage) -> Result<RgbImage, String> {
    if !camera.has_distortion() {
        return Ok(src.clone());
    }
    let mut dst = RgbImage::new(camera.width, camera.height);
    UndistortMap::new(camera).apply(src, &mut dst)?;
    Ok(dst)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitti() -> PinholeCamera {
        PinholeCamera::new(1242, 375, 721.5377, 721.5377, 609.5593, 172.854)
    }

    #[test]
    fn kitti_and_virtual_intrinsics_are_plausible() {
        kitti().validate().unwrap();
        PinholeCamera::virtual_camera().validate().unwrap();
        assert!((PinholeCamera::virtual_camera().hfov_deg() - 46.2).abs() < 0.1);
    }

    /// Catches intrinsics for the wrong resolution or in the wrong unit.
    #[test]
    fn absurd_intrinsics_are_refused_with_reason() {
        let mm = PinholeCamera { fx: 4.0, fy: 4.0, ..kitti() };
        let e = mm.validate().unwrap_err();
        assert!(matches!(e, IntrinsicsError::AbsurdFieldOfView { .. }), "{e}");
        assert!(e.to_string().contains("mm"));
        let outside = PinholeCamera { cx: 2000.0, ..kitti() };
        assert!(matches!(outside.validate(), Err(IntrinsicsError::PrincipalPointOutside { .. })));
        let nan = PinholeCamera { fy: f64::NAN, ..kitti() };
        assert!(matches!(nan.validate(), Err(IntrinsicsError::BadFocal { .. })));
        let d = kitti().with_distortion([f64::INFINITY, 0.0, 0.0, 0.0, 0.0]);
        assert!(matches!(d.validate(), Err(IntrinsicsError::BadDistortion { name: "k1", .. })));
    }

    /// A known value of OpenCV's model (checked by hand): catches p1/p2 swapped.
    #[test]
    fn distortion_matches_opencv_formula() {
        let cam = kitti().with_distortion([-0.1, 0.05, 0.001, -0.002, 0.01]);
        let (x, y) = (0.3, -0.2);
        let r2: f64 = 0.13;
        let radial = 1.0 - 0.1 * r2 + 0.05 * r2 * r2 + 0.01 * r2 * r2 * r2;
        let xd = x * radial + 2.0 * 0.001 * x * y + (-0.002) * (r2 + 2.0 * x * x);
        let yd = y * radial + 0.001 * (r2 + 2.0 * y * y) + 2.0 * (-0.002) * x * y;
        let (gx, gy) = cam.distort_normalized(x, y);
        assert!((gx - xd).abs() < 1e-15 && (gy - yd).abs() < 1e-15);
    }

    /// undistort_pixel inverts the distortion model (catches a sign error in the iteration).
    #[test]
    fn undistort_pixel_inverts_distortion() {
        let cam = kitti().with_distortion([-0.3, 0.12, 0.001, -0.0008, -0.02]);
        for p in [[0.3, -0.1, 1.0], [-0.5, 0.2, 1.0], [0.0, 0.0, 1.0]] {
            let (u, v) = cam.project(p).unwrap();
            let (x, y) = cam.undistort_pixel(u, v);
            assert!((x - p[0]).abs() < 1e-6 && (y - p[1]).abs() < 1e-6, "{x} {y} vs {p:?}");
        }
    }

    /// Undistorting an image whose pixel was placed at the distorted position of a point
    /// brings it back to the pinhole position of that point.
    #[test]
    fn undistortion_moves_pixels_back_to_pinhole_positions() {
        let cam = PinholeCamera::new(320, 200, 300.0, 300.0, 160.0, 100.0).with_distortion([-0.3, 0.1, 0.0, 0.0, 0.0]);
        let p = [0.4, 0.2, 1.0];
        let (ud, vd) = cam.project(p).unwrap();
        let (up, vp) = cam.undistorted().project(p).unwrap();
        assert!((ud - up).abs() > 5.0, "test needs visible distortion");
        let mut img = RgbImage::new(320, 200);
        for dv in -2i32..=2 {
            for du in -2i32..=2 {
                img.put_pixel(
                    (ud.round() as i32 + du) as u32,
                    (vd.round() as i32 + dv) as u32,
                    image::Rgb([255, 255, 255]),
                );
            }
        }
        let out = undistort_image(&cam, &img).unwrap();
        assert_eq!(out.get_pixel(up.round() as u32, vp.round() as u32).0[0], 255);
        assert!(undistort_image(&cam, &RgbImage::new(10, 10)).is_err());
    }
}
