//! Surface normals of the camera depth cloud Q, from its pixel grid (the point-to-plane
//! Chamfer of the pose estimator, [`super::PeConfig::point_to_plane`]).

use crate::geometry::{PinholeCamera, PixelRounding};

/// Surface normals of a camera depth cloud from its pixel grid: Q is a back-projected depth
/// image (every k-th pixel), so each point's image neighbours are found by projecting it
/// again; the normal is the cross product of the horizontal and vertical differences, each
/// taken towards the neighbour with the smaller depth step (so a depth edge does not bend
/// it). The grid step k is read off the points (the smallest column step within a row). Zero
/// where a point has no neighbour within two grid steps on either axis, or where both
/// neighbours on an axis jump by more than 30 % of the depth (an edge, not a surface). O(|Q|);
/// no k-d tree queries.
pub fn grid_normals(q: &[[f32; 3]], camera: &PinholeCamera) -> Vec<[f32; 3]> {
    const REACH: i64 = 2;
    const MAX_JUMP: f32 = 0.3;
    let (w, h) = (i64::from(camera.width), i64::from(camera.height));
    let rounding = PixelRounding::new(camera);
    let pixels: Vec<Option<(i64, i64)>> = q
        .iter()
        .map(|p| {
            let (u, v) = if p[2] > 0.0 { rounding.nearest(p[0], p[1], 1.0 / p[2])? } else { return None };
            Some((u as i64, v as i64))
        })
        .collect();
    let step = pixels
        .windows(2)
        .filter_map(|x| match (x[0], x[1]) {
            (Some(a), Some(b)) if a.1 == b.1 && b.0 > a.0 => Some(b.0 - a.0),
            _ => None,
        })
        .min()
        .unwrap_or(1);
    // One cell per grid step (a point off the grid shares its cell; the last one wins).
    let (gw, gh) = ((w + step - 1) / step, (h + step - 1) / step);
    let mut grid = vec![u32::MAX; (gw * gh).max(0) as usize];
    let cell = |(u, v): (i64, i64)| (u / step, v / step);
    for (i, px) in pixels.iter().enumerate() {
        if let Some(px) = px {
            let (gu, gv) = cell(*px);
            grid[(gv * gw + gu) as usize] = i as u32;
        }
    }
    let at = |u: i64, v: i64| -> Option<usize> {
        (u >= 0 && v >= 0 && u < gw && v < gh)
            .then(|| grid[(v * gw + u) as usize])
            .filter(|&k| k != u32::MAX)
            .map(|k| k as usize)
    };
    let sub = |a: &[f32; 3], b: &[f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let neg = |d: [f32; 3]| [-d[0], -d[1], -d[2]];
    // The difference along one image axis (du, dv), towards the calmer side.
    let tangent = |i: usize, u: i64, v: i64, du: i64, dv: i64| -> Option<[f32; 3]> {
        let p = &q[i];
        let side = |s: i64| (1..=REACH).find_map(|k| at(u + s * k * du, v + s * k * dv)).map(|j| sub(&q[j], p));
        let jump = |d: &[f32; 3]| d[2].abs() / p[2];
        let best = match (side(1), side(-1)) {
            (Some(a), Some(b)) => {
                if jump(&a) <= jump(&b) {
                    a
                } else {
                    neg(b)
                }
            }
            (Some(a), None) => a,
            (None, Some(b)) => neg(b),
            (None, None) => return None,
        };
        (jump(&best) <= MAX_JUMP).then_some(best)
    };
    q.iter()
        .zip(&pixels)
        .enumerate()
        .map(|(i, (p, px))| {
            let Some((u, v)) = px.map(cell) else { return [0.0; 3] };
            let (Some(a), Some(b)) = (tangent(i, u, v, 1, 0), tangent(i, u, v, 0, 1)) else { return [0.0; 3] };
            let n = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if !(len > 0.0 && len.is_finite()) {
                return [0.0; 3];
            }
            // Facing the camera: n . p < 0.
            let s = if n[0] * p[0] + n[1] * p[1] + n[2] * p[2] > 0.0 { -1.0 / len } else { 1.0 / len };
            [n[0] * s, n[1] * s, n[2] * s]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// Q of a depth image, as the infer stage builds it (every `stride`-th pixel).
    fn q_of(depth: impl Fn(f32, f32) -> f32, cam: &PinholeCamera, stride: usize) -> Vec<[f32; 3]> {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let img: Vec<f32> = (0..w * h).map(|i| depth((i % w) as f32, (i / w) as f32)).collect();
        let mut q = Vec::new();
        crate::geometry::backproject_depth(&img, cam, stride, &mut q);
        q.iter().map(|p| [p.x, p.y, p.z]).collect()
    }

    /// Normals of a tilted plane match its analytic normal (facing the camera) at every
    /// point; across a depth edge each side keeps its own surface's normal (catches a cross
    /// product in the wrong order, a flipped orientation, or differences taken across edges).
    #[test]
    fn grid_normals_follow_the_surface_and_not_its_edges() {
        let cam = PinholeCamera::new(64, 48, 50.0, 50.0, 32.0, 24.0);
        let a = Vector3::new(0.02f32, 0.05, 0.1);
        for stride in [1usize, 2, 4] {
            let plane = |u: f32, v: f32| 1.0 / a.dot(&Vector3::new((u - 32.0) / 50.0, (v - 24.0) / 50.0, 1.0));
            let q = q_of(plane, &cam, stride);
            let n = grid_normals(&q, &cam);
            let want = -a.normalize();
            for (p, n) in q.iter().zip(&n) {
                let got = Vector3::new(n[0], n[1], n[2]);
                assert!((got - want).norm() < 1e-3, "stride {stride} at {p:?}: {got:?} vs {want:?}");
            }
            // A step from 5 m to 10 m halfway across: fronto-parallel on both sides.
            let q = q_of(|u, _| if u < 32.0 { 5.0 } else { 10.0 }, &cam, stride);
            for (p, n) in q.iter().zip(&grid_normals(&q, &cam)) {
                assert!((n[2] + 1.0).abs() < 1e-4 && n[0].abs() < 1e-2, "stride {stride} at {p:?}: {n:?}");
            }
        }
        // A pole 3 grid cells wide at 5 m before a 10 m wall (stride 4): the pole's own points
        // are its neighbours, so every point has the fronto-parallel normal (catches a search
        // that steps over the pole, in pixels instead of grid cells).
        let q = q_of(|u, _| if (24.0..36.0).contains(&u) { 5.0 } else { 10.0 }, &cam, 4);
        for (p, n) in q.iter().zip(&grid_normals(&q, &cam)) {
            assert!((n[2] + 1.0).abs() < 1e-4, "pole at {p:?}: {n:?}");
        }
        // A lone point has no neighbours: no normal.
        assert_eq!(grid_normals(&[[0.0, 0.0, 10.0]], &cam), vec![[0.0; 3]]);
    }
}
