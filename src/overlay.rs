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

/// The colour of a point `depth_m` away, for a map that ends at `max_depth_m` (near red, far
/// blue).
fn depth_colour(depth_m: f32, max_depth_m: f32) -> [u8; 3] {
    turbo(1.0 - (depth_m / max_depth_m).sqrt())
}

/// The dot size for an image `width` pixels wide when none is given: 2 px on KITTI-sized
/// images, 3 on larger ones.
pub fn default_point_size(width: u32) -> u32 {
    if width > 1500 {
        3
    } else {
        2
    }
}

/// Draws `points` (LiDAR frame) on `image` (undistorted, seen through `camera`) with
/// `camera_from_lidar` as dots of `point_size` px; near points red, far points blue (turbo
/// over 0..`max_depth_m`). Points beyond `max_depth_m` are left out (counted in view, not drawn).
pub fn draw_points(
    image: &mut RgbImage,
    points: &[PointXYZI],
    camera_from_lidar: &Se3,
    camera: &PinholeCamera,
    max_depth_m: f32,
    point_size: u32,
) -> OverlayStats {
    let mut zb = ZBuffer::for_camera(camera);
    let points_in_view = project_zbuffer(points, camera_from_lidar, camera, &mut zb);
    let size = i64::from(point_size.max(1));
    let (lo, hi): (i64, i64) = (-(size - 1) / 2, size / 2);
    let (w, h) = (i64::from(camera.width), i64::from(camera.height));
    let mut drawn = 0;
    for (pix, d, _) in zb.iter_filled() {
        if d > max_depth_m {
            continue;
        }
        let (u, v) = ((pix as i64) % w, (pix as i64) / w);
        let c = depth_colour(d, max_depth_m);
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

/// Text in the 8x8 public-domain VGA font (ASCII; other characters as `?`), `scale` pixels per
/// font pixel, its top-left corner at (`x`, `y`).
pub fn draw_text(image: &mut RgbImage, text: &str, x: u32, y: u32, scale: u32, colour: [u8; 3]) {
    let scale = scale.max(1);
    for (k, ch) in text.chars().enumerate() {
        let code = if ch.is_ascii() { ch as usize } else { '?' as usize };
        let glyph = font8x8::legacy::BASIC_LEGACY[code];
        let x0 = x + k as u32 * 8 * scale;
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8u32 {
                if bits & (1 << col) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let (px, py) = (x0 + col * scale + dx, y + row as u32 * scale + dy);
                        if px < image.width() && py < image.height() {
                            image.put_pixel(px, py, Rgb(colour));
                        }
                    }
                }
            }
        }
    }
}

/// The font scale for an image `width` pixels wide: 2 (16-px letters) from 640 px, else 1.
fn text_scale(width: u32) -> u32 {
    if width >= 640 {
        2
    } else {
        1
    }
}

/// `image` under a dark title bar that reads `title`.
pub fn titled(image: &RgbImage, title: &str) -> RgbImage {
    let scale = text_scale(image.width());
    let bar = 8 * scale + 8;
    let mut out = RgbImage::from_pixel(image.width(), image.height() + bar, Rgb([32, 32, 32]));
    draw_text(&mut out, title, 4, 4, scale, [255, 255, 255]);
    image::imageops::replace(&mut out, image, 0, i64::from(bar));
    out
}

/// A colour bar `width` px wide for a map that ends at `max_depth_m`, with ticks in metres and
/// a caption: the legend of [`draw_points`].
pub fn colour_bar(width: u32, max_depth_m: f32) -> RgbImage {
    let scale = text_scale(width);
    let (margin, bar_h, text_h) = (8 * scale, 6 * scale + 6, 8 * scale);
    let h = 4 + bar_h + 4 + text_h + 4 + text_h + 4;
    let mut out = RgbImage::from_pixel(width, h, Rgb([255, 255, 255]));
    let span = width.saturating_sub(2 * margin).max(1);
    for x in 0..span {
        let d = max_depth_m * x as f32 / span as f32;
        let c = depth_colour(d, max_depth_m);
        for y in 4..4 + bar_h {
            out.put_pixel(margin + x, y, Rgb(c));
        }
    }
    let ticks = 6;
    for k in 0..=ticks {
        let d = max_depth_m * k as f32 / ticks as f32;
        let x = margin + (span as f32 * k as f32 / ticks as f32) as u32;
        let label = format!("{d:.0}");
        let lx =
            x.saturating_sub(label.len() as u32 * 4 * scale).min(width.saturating_sub(label.len() as u32 * 8 * scale));
        draw_text(&mut out, &label, lx, 4 + bar_h + 4, scale, [0, 0, 0]);
    }
    let caption = format!("LiDAR point depth in metres (near red, far blue); beyond {max_depth_m:.0} m not drawn");
    draw_text(&mut out, &caption, margin, 4 + bar_h + 4 + text_h + 4, scale, [0, 0, 0]);
    out
}

/// The title of a panel drawn with `extrinsic`: its `name`, and its error against the
/// recording's `reference` when there is one (e_r, e_t, and the camera-centre error).
pub fn panel_title(name: &str, extrinsic: &Se3, reference: Option<&Se3>) -> String {
    match reference {
        Some(r) => {
            let e = crate::metrics::extrinsic_error(extrinsic, r);
            format!("{name}: e_r {:.2} deg, e_t {:.3} m, centre {:.3} m", e.e_r_deg, e.e_t_m, e.camera_centre_m)
        }
        None => name.to_string(),
    }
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
        let s = draw_points(&mut img, &[PointXYZI::new(0.0, 0.0, 10.0, 0.0)], &Se3::identity(), &cam, 80.0, 2);
        assert_eq!(s.points_in_view, 1);
        assert_ne!(img.get_pixel(50, 25).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(10, 10).0, [0, 0, 0]);
    }

    /// Bug caught: points beyond the colour map's end drawn as dark dirt (the map clamped to
    /// its far end), and a point size that is not the one asked for.
    #[test]
    fn far_points_are_left_out_and_the_dot_has_the_size_asked() {
        let cam = PinholeCamera::new(100, 50, 50.0, 50.0, 50.0, 25.0);
        let far = [PointXYZI::new(0.0, 0.0, 90.0, 0.0)];
        let mut img = RgbImage::new(100, 50);
        let s = draw_points(&mut img, &far, &Se3::identity(), &cam, 60.0, 2);
        assert_eq!((s.points_in_view, s.pixels_drawn), (1, 0));
        assert!(img.pixels().all(|p| p.0 == [0, 0, 0]));
        let near = [PointXYZI::new(0.0, 0.0, 10.0, 0.0)];
        for size in [1u32, 3, 5] {
            let mut img = RgbImage::new(100, 50);
            draw_points(&mut img, &near, &Se3::identity(), &cam, 60.0, size);
            let lit = img.pixels().filter(|p| p.0 != [0, 0, 0]).count() as u32;
            assert_eq!(lit, size * size, "size {size}");
        }
    }

    /// The legend and the titles are drawn, within the image, in their colours.
    #[test]
    fn titles_and_the_colour_bar_are_drawn() {
        let img = RgbImage::from_pixel(700, 40, Rgb([0, 0, 0]));
        let t = titled(&img, "result: e_r 0.18 deg");
        assert_eq!((t.width(), t.height()), (700, 40 + 24));
        assert!(t.pixels().any(|p| p.0 == [255, 255, 255]), "the title's letters");
        let bar = colour_bar(700, 60.0);
        // 0 m and ~45 m along the bar (its far end, turbo's start, is nearly black).
        let (near, far) = (bar.get_pixel(16, 8).0, bar.get_pixel(16 + 3 * (700 - 32) / 4, 8).0);
        assert!(near[0] > near[2] && far[2] > far[0], "red to blue: {near:?} {far:?}");
        assert!(bar.pixels().any(|p| p.0 == [0, 0, 0]), "the tick labels");
        let r = Se3::identity();
        assert!(panel_title("initial", &r, Some(&r)).contains("e_r 0.00 deg"));
        assert_eq!(panel_title("initial", &r, None), "initial");
    }
}
