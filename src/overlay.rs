//! Drawing LiDAR points on an image, coloured by depth: how people check a calibration.

use crate::geometry::{project_zbuffer, PinholeCamera, Se3, ZBuffer};
use image::{Rgb, RgbImage};
use ipc_schemas::PointXYZI;

/// A perceptual colour map (Turbo, polynomial approximation by Mikhailov, 2019), t in [0, 1].
pub fn turbo(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = 0.135_721_3 + t * (4.615_392_6 + t * (-42.660_324 + t * (132.131_08 + t * (-152.942_4 + t * 59.286_38))));
    let g =
        0.091_402_61 + t * (2.194_188_4 + t * (4.842_966_6 + t * (-14.185_033 + t * (4.277_298_6 + t * 2.829_566))));
    let b = 0.106_673_3 + t * (12.641_946 + t * (-60.582_05 + t * (110.362_77 + t * (-89.903_11 + t * 27.348_25))));
    [r, g, b].map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// What the overlay drew.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OverlayStats {
    pub points_in_view: usize,
    pub pixels_drawn: usize,
}

/// Draws `points` (LiDAR frame) on `image` (undistorted, seen through `camera`) with
/// `camera_from_lidar`; near points red, far points blue (turbo over 0..`max_depth_m`).
pub fn draw_points(
    image: &mut RgbImage,
    points: &[PointXYZI],
    camera_from_lidar: &Se3,
    camera: &PinholeCamera,
    max_depth_m: f32,
) -> OverlayStats {
    let mut zb = ZBuffer::for_camera(camera);
    let points_in_view = project_zbuffer(points, camera_from_lidar, camera, &mut zb);
    // Dots of 2x2 px on KITTI-sized images, 3x3 on larger ones.
    let (lo, hi): (i64, i64) = if camera.width > 1500 { (-1, 1) } else { (0, 1) };
    let (w, h) = (i64::from(camera.width), i64::from(camera.height));
    let mut drawn = 0;
    for (pix, d, _) in zb.iter_filled() {
        let (u, v) = ((pix as i64) % w, (pix as i64) / w);
        let c = turbo(1.0 - (d / max_depth_m).sqrt());
        for dv in lo..=hi {
            for du in lo..=hi {
                let (x, y) = (u + du, v + dv);
                if x >= 0 && y >= 0 && x < w && y < h {
                    image.put_pixel(x as u32, y as u32, Rgb(c));
                }
            }
        }
        drawn += 1;
    }
    OverlayStats { points_in_view, pixels_drawn: drawn }
}

/// Stacks images vertically with a 6-pixel white gap.
pub fn stack_vertically(images: &[RgbImage]) -> RgbImage {
    let w = images.iter().map(RgbImage::width).max().unwrap_or(1);
    let gap = 6;
    let h = images.iter().map(RgbImage::height).sum::<u32>() + gap * images.len().saturating_sub(1) as u32;
    let mut out = RgbImage::from_pixel(w, h.max(1), Rgb([255, 255, 255]));
    let mut y = 0;
    for img in images {
        image::imageops::replace(&mut out, img, 0, i64::from(y));
        y += img.height() + gap;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_runs_red_to_blue() {
        let near = turbo(1.0);
        let far = turbo(0.2);
        assert!(near[0] > near[2] && far[2] > far[0]);
    }

    #[test]
    fn points_are_drawn_where_they_project() {
        let cam = PinholeCamera::new(100, 50, 50.0, 50.0, 50.0, 25.0);
        let mut img = RgbImage::new(100, 50);
        let s = draw_points(&mut img, &[PointXYZI::new(0.0, 0.0, 10.0, 0.0)], &Se3::identity(), &cam, 80.0);
        assert_eq!(s.points_in_view, 1);
        assert_ne!(img.get_pixel(50, 25).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(10, 10).0, [0, 0, 0]);
    }
}
