//! Camera rendering: RGB with procedural textures and simple sun shading, the exact depth
//! map (camera z, metres) and an object-id map, by casting one ray per pixel.

use super::raycast::{fast_floor, Hit, Tracer};
use super::scene::Material;
use crate::geometry::{PinholeCamera, Se3};
use image::RgbImage;

/// Object id of sky pixels.
pub const SKY_ID: u16 = u16::MAX;

/// What a rendered frame knows exactly.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SyntheticTruth {
    pub width: u32,
    pub height: u32,
    /// Camera-frame z per pixel, metres; 0 for sky.
    pub depth_m: Vec<f32>,
    /// Object per pixel: 0 ground, [`SKY_ID`] sky.
    pub object_id: Vec<u16>,
}

impl SyntheticTruth {
    /// The truth on the undistorted grid of `camera` (nearest neighbour), to go with an
    /// image undistorted by the same camera's map.
    pub fn undistorted(&self, map: &crate::geometry::UndistortMap) -> SyntheticTruth {
        let mut depth_m = Vec::new();
        let mut object_id = Vec::new();
        map.remap_nearest(&self.depth_m, 0.0, &mut depth_m);
        map.remap_nearest(&self.object_id, SKY_ID, &mut object_id);
        SyntheticTruth { width: self.width, height: self.height, depth_m, object_id }
    }

    /// Drops the LiDAR points the camera cannot see: those that land in the image at
    /// `camera_from_lidar` (the reference) behind the surface the camera sees there, by more
    /// than 0.3 m or 3 % of their depth. The LiDAR sits elsewhere than the camera, so near an
    /// occlusion edge it returns points the camera sees through (a parallax that has a side:
    /// the side of the mount's offset). `camera` is the grid of `self` (the frame's own
    /// camera, with its distortion). Points off the image or on sky are kept. An oracle for
    /// diagnostics (`eval --oracle-visible`): real recordings have no truth to ask. Returns how
    /// many points were dropped.
    pub fn drop_hidden_from_camera(
        &self,
        points: &mut Vec<ipc_schemas::PointXYZI>,
        camera: &PinholeCamera,
        camera_from_lidar: &Se3,
    ) -> usize {
        let before = points.len();
        let (w, h) = (self.width as f64, self.height as f64);
        points.retain(|p| {
            let c = camera_from_lidar.transform_point(&nalgebra::Vector3::new(
                f64::from(p.x),
                f64::from(p.y),
                f64::from(p.z),
            ));
            // Pixel centres at integer coordinates: the nearest pixel is floor(u + 0.5).
            let Some((u, v)) = camera.project([c.x, c.y, c.z]).map(|(u, v)| (u + 0.5, v + 0.5)) else { return true };
            if !(u >= 0.0 && v >= 0.0 && u < w && v < h) {
                return true;
            }
            let seen = f64::from(self.depth_m[v as usize * self.width as usize + u as usize]);
            seen <= 0.0 || c.z <= seen + (0.03 * c.z).max(0.3)
        });
        before - points.len()
    }
}

fn hash3(x: i32, y: i32, z: i32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ (z as u32).wrapping_mul(0xCB1A_B31F);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0xFFFF) as f32 / 65535.0
}

/// Smooth value noise in [0, 1] at a 3D point (lattice spacing 1).
fn value_noise(p: [f32; 3]) -> f32 {
    let (fx, fy, fz) = (fast_floor(p[0]), fast_floor(p[1]), fast_floor(p[2]));
    let (tx, ty, tz) = (p[0] - fx, p[1] - fy, p[2] - fz);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy, sz) = (s(tx), s(ty), s(tz));
    let (ix, iy, iz) = (fx as i32, fy as i32, fz as i32);
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let c = |dx, dy, dz| hash3(ix + dx, iy + dy, iz + dz);
    let x00 = lerp(c(0, 0, 0), c(1, 0, 0), sx);
    let x10 = lerp(c(0, 1, 0), c(1, 1, 0), sx);
    let x01 = lerp(c(0, 0, 1), c(1, 0, 1), sx);
    let x11 = lerp(c(0, 1, 1), c(1, 1, 1), sx);
    lerp(lerp(x00, x10, sy), lerp(x01, x11, sy), sz)
}

fn hue_rgb(hue: u8, sat: f32, val: f32) -> [f32; 3] {
    let h = f32::from(hue) / 255.0 * 6.0;
    let i = h.floor();
    let f = h - i;
    let (p, q, t) = (val * (1.0 - sat), val * (1.0 - sat * f), val * (1.0 - sat * (1.0 - f)));
    match i as i32 % 6 {
        0 => [val, t, p],
        1 => [q, val, p],
        2 => [p, val, t],
        3 => [p, q, val],
        4 => [t, p, val],
        _ => [val, p, q],
    }
}

/// Albedo (0..1 RGB) of a hit, with procedural texture.
fn albedo(hit: &Hit) -> [f32; 3] {
    let p = hit.point;
    let n = value_noise([p[0] * 3.0, p[1] * 3.0, p[2] * 3.0]);
    let grey = |v: f32| [v, v, v];
    match hit.material {
        Material::Asphalt => {
            if hit.paint {
                grey(0.88)
            } else {
                grey(0.22 + 0.08 * n + 0.04 * value_noise([p[0] * 0.3, p[1] * 0.3, 0.0]))
            }
        }
        Material::Sidewalk => {
            let joint = (p[0].rem_euclid(0.6) < 0.03) || (p[1].rem_euclid(0.6) < 0.03);
            grey(if joint { 0.35 } else { 0.55 + 0.08 * n })
        }
        Material::Curb => grey(0.62 + 0.05 * n),
        Material::Facade { hue } => {
            // Windows on vertical faces: a grid along the face and in height.
            let along = if hit.normal[0].abs() > hit.normal[1].abs() { p[1] } else { p[0] };
            let window =
                hit.normal[2].abs() < 0.5 && along.rem_euclid(3.0) < 1.6 && p[2].rem_euclid(3.2) > 1.0 && p[2] > 1.0;
            if window {
                [0.12, 0.15, 0.2]
            } else {
                let b = hue_rgb(hue, 0.25, 0.65);
                [b[0] * (0.9 + 0.1 * n), b[1] * (0.9 + 0.1 * n), b[2] * (0.9 + 0.1 * n)]
            }
        }
        Material::CarBody { hue } => {
            if p[2] > 1.1 && hit.normal[2].abs() < 0.5 {
                [0.1, 0.12, 0.15]
            } else {
                hue_rgb(hue, 0.7, 0.75)
            }
        }
        Material::Pole => grey(0.45),
        Material::SignFace => {
            if (p[2] * 4.0).rem_euclid(2.0) < 1.0 {
                [0.85, 0.1, 0.1]
            } else {
                grey(0.92)
            }
        }
        Material::Trunk => [0.3, 0.2, 0.12],
        Material::Foliage => [0.12 + 0.1 * n, 0.35 + 0.2 * n, 0.1],
        Material::Person { hue } => hue_rgb(hue, 0.6, 0.5),
        Material::Concrete => grey(0.6 + 0.1 * n),
        Material::Floor => {
            let tile = (fast_floor(p[0] / 0.5) as i32 + fast_floor(p[1] / 0.5) as i32) & 1 == 0;
            if tile {
                [0.55, 0.5, 0.45]
            } else {
                [0.4 + 0.05 * n, 0.36, 0.32]
            }
        }
        Material::Wood { hue } => {
            let grain = value_noise([p[0] * 8.0, p[1] * 8.0, p[2] * 0.5]);
            let b = hue_rgb(hue / 8 + 10, 0.55, 0.45 + 0.15 * grain);
            [b[0], b[1], b[2]]
        }
    }
}

const SUN: [f32; 3] = [0.40, 0.30, 0.866];

/// Renders `camera` at `world_from_camera`; with distortion the image (and the depth and ids)
/// are on the distorted pixel grid, as a raw camera delivers them.
pub fn render(
    tracer: &mut Tracer,
    camera: &PinholeCamera,
    world_from_camera: &Se3,
    image: &mut RgbImage,
    truth: &mut SyntheticTruth,
) {
    let (w, h) = (camera.width, camera.height);
    if image.dimensions() != (w, h) {
        *image = RgbImage::new(w, h);
    }
    truth.width = w;
    truth.height = h;
    let n = (w * h) as usize;
    truth.depth_m.resize(n, 0.0);
    truth.object_id.resize(n, SKY_ID);
    let distorted = camera.has_distortion();
    let m = world_from_camera.to_f32_3x4();
    let o = [m[3], m[7], m[11]];
    let (fx, fy, cx, cy) = (camera.fx as f32, camera.fy as f32, camera.cx as f32, camera.cy as f32);
    // sRGB-ish gamma through a table: powf per channel per pixel cost more than the ray.
    let gamma: Vec<u8> = (0..=1024).map(|i| ((i as f32 / 1024.0).powf(1.0 / 2.2) * 255.0).round() as u8).collect();
    let buf: &mut [u8] = image;
    for v in 0..h as usize {
        for u in 0..w as usize {
            let (x, y) = if distorted {
                let (x, y) = camera.undistort_pixel(u as f64, v as f64);
                (x as f32, y as f32)
            } else {
                ((u as f32 - cx) / fx, (v as f32 - cy) / fy)
            };
            let norm = (x * x + y * y + 1.0).sqrt();
            let dc = [x / norm, y / norm, 1.0 / norm];
            let d = [
                m[0] * dc[0] + m[1] * dc[1] + m[2] * dc[2],
                m[4] * dc[0] + m[5] * dc[1] + m[6] * dc[2],
                m[8] * dc[0] + m[9] * dc[1] + m[10] * dc[2],
            ];
            let i = v * w as usize + u;
            let rgb = match tracer.cast(o, d, 250.0) {
                Some(hit) => {
                    truth.depth_m[i] = hit.t * dc[2];
                    truth.object_id[i] = hit.object_id;
                    let a = albedo(&hit);
                    let lambert = (hit.normal[0] * SUN[0] + hit.normal[1] * SUN[1] + hit.normal[2] * SUN[2]).max(0.0);
                    let shade = 0.45 + 0.55 * lambert;
                    // Distance haze towards the sky colour.
                    let haze = (hit.t / 400.0).min(0.5);
                    [0, 1, 2].map(|k| a[k] * shade * (1.0 - haze) + [0.75, 0.82, 0.92][k] * haze)
                }
                None => {
                    truth.depth_m[i] = 0.0;
                    truth.object_id[i] = SKY_ID;
                    let e = d[2].clamp(0.0, 1.0);
                    [0.75 - 0.35 * e, 0.82 - 0.25 * e, 0.95 - 0.05 * e]
                }
            };
            for k in 0..3 {
                buf[i * 3 + k] = gamma[(rgb[k].clamp(0.0, 1.0) * 1024.0) as usize];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_schemas::PointXYZI;

    /// A wall the camera sees at 10 m: a LiDAR point on it and one in front of it stay, one 2 m
    /// behind it (seen past an edge by a LiDAR elsewhere) goes, and points off the image, on
    /// sky or behind the camera stay (bugs caught: the test the wrong way round, a tolerance
    /// so wide nothing goes, rows and columns swapped in the lookup).
    #[test]
    fn points_behind_the_seen_surface_are_dropped() {
        let camera = PinholeCamera::new(4, 2, 2.0, 2.0, 1.5, 0.5);
        // Column 3 of the top row is sky; the rest a wall at 10 m.
        let mut depth_m = vec![10.0f32; 8];
        depth_m[3] = 0.0;
        let truth = SyntheticTruth { width: 4, height: 2, depth_m, object_id: vec![1; 8] };
        // LiDAR frame = camera frame here; pixel (u, v) at depth z is ((u - 1.5) z / 2, (v - 0.5) z / 2, z).
        let at = |u: f32, v: f32, z: f32| PointXYZI::new((u - 1.5) * z / 2.0, (v - 0.5) * z / 2.0, z, 0.5);
        let mut points = vec![
            at(0.0, 0.0, 10.1), // on the wall (within 0.3 m)
            at(1.0, 1.0, 6.0),  // in front of it
            at(2.0, 1.0, 12.0), // behind it: hidden
            at(3.0, 0.0, 30.0), // on sky: kept
            at(9.0, 0.0, 12.0), // off the image: kept
            PointXYZI::new(0.0, 0.0, -5.0, 0.5),
        ];
        let dropped = truth.drop_hidden_from_camera(&mut points, &camera, &Se3::identity());
        assert_eq!(dropped, 1);
        assert_eq!(points.len(), 5);
        assert!(points.iter().all(|p| p.z != 12.0 || p.x > 5.0), "the hidden point went, the off-image one stayed");
    }
}
