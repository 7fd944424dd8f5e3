//! Ray casting against a scene: a uniform 2D grid over the ground plane (4 m cells, traversed
//! with Amanatides-Woo DDA) and analytic intersections. One tracer per thread; it keeps a
//! mailbox so a primitive spanning several cells is tested once per ray.

use super::scene::{Ground, Material, Primitive, Shape};

/// Where a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray, metres.
    pub t: f32,
    pub point: [f32; 3],
    pub normal: [f32; 3],
    pub material: Material,
    /// 0 for the ground.
    pub object_id: u16,
    /// Lane paint on the road.
    pub paint: bool,
}

const CELL_M: f32 = 4.0;

/// A shape with what its intersection needs precomputed (the box heading's sin/cos; an
/// axis-aligned fast path for unrotated boxes, most of a street).
#[derive(Debug, Clone, Copy)]
enum Prepared {
    Aabb {
        min: [f32; 3],
        max: [f32; 3],
    },
    /// Shape, sin and cos of its heading, and its axis-aligned bounds for a cheap pre-test.
    Other(Shape, f32, f32, [f32; 3], [f32; 3]),
}

/// Entry distance of the ray into an axis-aligned box, if it enters before `t_max`.
#[inline]
fn slab_entry(min: &[f32; 3], max: &[f32; 3], o: [f32; 3], inv: [f32; 3], t_max: f32) -> Option<(f32, usize)> {
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = t_max;
    let mut axis = 0;
    for k in 0..3 {
        let mut t1 = (min[k] - o[k]) * inv[k];
        let mut t2 = (max[k] - o[k]) * inv[k];
        if t1.is_nan() || t2.is_nan() {
            // d[k] == 0 with the origin on a slab plane: treat as a miss.
            return None;
        }
        if t1 > t2 {
            std::mem::swap(&mut t1, &mut t2);
        }
        if t1 > t_near {
            t_near = t1;
            axis = k;
        }
        t_far = t_far.min(t2);
    }
    (t_near <= t_far && t_far > 1e-4).then_some((t_near, axis))
}

impl Prepared {
    fn new(shape: &Shape) -> Self {
        match *shape {
            Shape::Box { centre, half, yaw: 0.0 } => Prepared::Aabb {
                min: [centre[0] - half[0], centre[1] - half[1], centre[2] - half[2]],
                max: [centre[0] + half[0], centre[1] + half[1], centre[2] + half[2]],
            },
            _ => {
                let (s, c) = match shape {
                    Shape::Box { yaw, .. } => yaw.sin_cos(),
                    _ => (0.0, 1.0),
                };
                let b = shape.bounds_xy();
                let (z0, z1) = shape.bounds_z();
                Prepared::Other(*shape, s, c, [b[0], b[1], z0], [b[2], b[3], z1])
            }
        }
    }

    /// Nearest hit before `t_max`.
    #[inline]
    fn intersect(&self, o: [f32; 3], d: [f32; 3], inv: [f32; 3], t_max: f32) -> Option<(f32, [f32; 3])> {
        match self {
            Prepared::Aabb { min, max } => {
                let (t, axis) = slab_entry(min, max, o, inv, t_max)?;
                if t <= 1e-4 {
                    return None;
                }
                let mut n = [0.0f32; 3];
                n[axis] = -d[axis].signum();
                Some((t, n))
            }
            Prepared::Other(shape, s, c, min, max) => {
                slab_entry(min, max, o, inv, t_max)?;
                intersect_with(shape, o, d, *s, *c)
            }
        }
    }
}

pub struct Tracer {
    prepared: Vec<Prepared>,
    prims: Vec<Primitive>,
    origin: [f32; 2],
    nx: usize,
    ny: usize,
    cell_start: Vec<u32>,
    cell_items: Vec<u32>,
    stamp: Vec<u32>,
    ray: u32,
    ground: Ground,
    /// Top of the highest primitive: a rising ray above it can hit nothing more.
    max_z: f32,
}

impl Tracer {
    pub fn new(prims: Vec<Primitive>, ground: Ground) -> Self {
        let mut b = [f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY];
        for p in &prims {
            let q = p.shape.bounds_xy();
            b = [b[0].min(q[0]), b[1].min(q[1]), b[2].max(q[2]), b[3].max(q[3])];
        }
        if prims.is_empty() {
            b = [-1.0, -1.0, 1.0, 1.0];
        }
        let origin = [b[0] - 1.0, b[1] - 1.0];
        let nx = (((b[2] - origin[0]) / CELL_M).ceil() as usize + 1).max(1);
        let ny = (((b[3] - origin[1]) / CELL_M).ceil() as usize + 1).max(1);
        let mut counts = vec![0u32; nx * ny + 1];
        let cells_of = |p: &Primitive| {
            let q = p.shape.bounds_xy();
            let cx0 = ((q[0] - origin[0]) / CELL_M).floor().max(0.0) as usize;
            let cy0 = ((q[1] - origin[1]) / CELL_M).floor().max(0.0) as usize;
            let cx1 = (((q[2] - origin[0]) / CELL_M).floor() as usize).min(nx - 1);
            let cy1 = (((q[3] - origin[1]) / CELL_M).floor() as usize).min(ny - 1);
            (cx0, cy0, cx1, cy1)
        };
        for p in &prims {
            let (cx0, cy0, cx1, cy1) = cells_of(p);
            for cy in cy0..=cy1 {
                for cx in cx0..=cx1 {
                    counts[cy * nx + cx + 1] += 1;
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; *counts.last().unwrap_or(&0) as usize];
        for (i, p) in prims.iter().enumerate() {
            let (cx0, cy0, cx1, cy1) = cells_of(p);
            for cy in cy0..=cy1 {
                for cx in cx0..=cx1 {
                    let c = cy * nx + cx;
                    items[fill[c] as usize] = i as u32;
                    fill[c] += 1;
                }
            }
        }
        let n = prims.len();
        let max_z = prims.iter().map(|p| p.shape.bounds_z().1).fold(0.0f32, f32::max);
        Self {
            max_z,
            prepared: prims.iter().map(|p| Prepared::new(&p.shape)).collect(),
            prims,
            origin,
            nx,
            ny,
            cell_start: counts,
            cell_items: items,
            stamp: vec![0; n],
            ray: 0,
            ground,
        }
    }

    /// The nearest hit of the ray `o + t d` (d unit length) with t in (0, max_t].
    pub fn cast(&mut self, o: [f32; 3], d: [f32; 3], max_t: f32) -> Option<Hit> {
        self.ray = self.ray.wrapping_add(1);
        if self.ray == 0 {
            self.stamp.fill(0);
            self.ray = 1;
        }
        let mut best_t = max_t;
        let mut best: Option<(usize, [f32; 3])> = None;
        // The ground.
        let mut ground = false;
        if d[2] < -1e-6 {
            let t = -o[2] / d[2];
            if t > 0.0 && t < best_t {
                best_t = t;
                ground = true;
            }
        }
        // Grid traversal in x, y.
        let gx = (o[0] - self.origin[0]) / CELL_M;
        let gy = (o[1] - self.origin[1]) / CELL_M;
        let mut cx = fast_floor(gx) as i64;
        let mut cy = fast_floor(gy) as i64;
        let step_x: i64 = if d[0] >= 0.0 { 1 } else { -1 };
        let step_y: i64 = if d[1] >= 0.0 { 1 } else { -1 };
        let inv_dx = if d[0].abs() > 1e-9 { 1.0 / d[0] } else { f32::INFINITY };
        let inv_dy = if d[1].abs() > 1e-9 { 1.0 / d[1] } else { f32::INFINITY };
        let next_x = if step_x > 0 { (cx + 1) as f32 } else { cx as f32 };
        let next_y = if step_y > 0 { (cy + 1) as f32 } else { cy as f32 };
        let mut t_max_x = if inv_dx.is_finite() { (next_x - gx) * CELL_M * inv_dx } else { f32::INFINITY };
        let mut t_max_y = if inv_dy.is_finite() { (next_y - gy) * CELL_M * inv_dy } else { f32::INFINITY };
        let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
        let t_delta_x = (CELL_M * inv_dx).abs();
        let t_delta_y = (CELL_M * inv_dy).abs();
        loop {
            let inside = cx >= 0 && cy >= 0 && (cx as usize) < self.nx && (cy as usize) < self.ny;
            if inside {
                let c = cy as usize * self.nx + cx as usize;
                let (a, b) = (self.cell_start[c] as usize, self.cell_start[c + 1] as usize);
                for k in a..b {
                    let i = self.cell_items[k] as usize;
                    if self.stamp[i] == self.ray {
                        continue;
                    }
                    self.stamp[i] = self.ray;
                    if let Some((t, n)) = self.prepared[i].intersect(o, d, inv, best_t) {
                        if t < best_t {
                            best_t = t;
                            best = Some((i, n));
                            ground = false;
                        }
                    }
                }
            } else {
                // Outside the grid and moving away from it: nothing more to hit.
                let leaving = (cx < 0 && step_x < 0)
                    || (cy < 0 && step_y < 0)
                    || (cx >= self.nx as i64 && step_x > 0)
                    || (cy >= self.ny as i64 && step_y > 0);
                if leaving {
                    break;
                }
            }
            let t_exit = t_max_x.min(t_max_y);
            if t_exit >= best_t || !t_exit.is_finite() {
                break;
            }
            if d[2] > 0.0 && o[2] + t_exit * d[2] > self.max_z {
                break;
            }
            if t_max_x < t_max_y {
                t_max_x += t_delta_x;
                cx += step_x;
            } else {
                t_max_y += t_delta_y;
                cy += step_y;
            }
        }
        let point = [o[0] + best_t * d[0], o[1] + best_t * d[1], o[2] + best_t * d[2]];
        if let Some((i, normal)) = best {
            let p = &self.prims[i];
            return Some(Hit { t: best_t, point, normal, material: p.material, object_id: p.object_id, paint: false });
        }
        if ground {
            let (material, paint) = match self.ground {
                Ground::Road { half_width, road } => {
                    let (s, l) = road.to_road(point[0], point[1]);
                    (Material::Asphalt, lane_paint(s, l, half_width))
                }
                Ground::Floor => (Material::Floor, false),
            };
            return Some(Hit { t: best_t, point, normal: [0.0, 0.0, 1.0], material, object_id: 0, paint });
        }
        None
    }
}

/// Lane markings at road coordinates (s, l): dashed lines between lanes (3 m of every
/// 9 m), solid edge lines at the outer lanes' edge, a solid centre line; 12-15 cm wide.
pub fn lane_paint(s: f32, l: f32, road_half_width: f32) -> bool {
    let (x, ay) = (s, l.abs());
    let near = |c: f32, w: f32| (ay - c).abs() < w;
    let edge = super::scene::LANES_HALF_WIDTH.min(road_half_width);
    if near(0.0, 0.075) || near(edge, 0.075) {
        return true;
    }
    near(3.5, 0.06) && x.rem_euclid(9.0) < 3.0
}

/// Ray-shape intersection: (t, outward normal) for the nearest t > 1e-4.
pub fn intersect(shape: &Shape, o: [f32; 3], d: [f32; 3]) -> Option<(f32, [f32; 3])> {
    let (s, c) = match shape {
        Shape::Box { yaw, .. } => yaw.sin_cos(),
        _ => (0.0, 1.0),
    };
    intersect_with(shape, o, d, s, c)
}

/// [`intersect`] with the box heading's sin and cos given.
fn intersect_with(shape: &Shape, o: [f32; 3], d: [f32; 3], s: f32, c: f32) -> Option<(f32, [f32; 3])> {
    const EPS: f32 = 1e-4;
    match *shape {
        Shape::Box { centre, half, .. } => {
            let p = [o[0] - centre[0], o[1] - centre[1], o[2] - centre[2]];
            let lo = [c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2]];
            let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
            let inv = [1.0 / ld[0], 1.0 / ld[1], 1.0 / ld[2]];
            let (t_near, axis) = slab_entry(&[-half[0], -half[1], -half[2]], &half, lo, inv, f32::INFINITY)?;
            if t_near <= EPS {
                return None;
            }
            let mut ln = [0.0f32; 3];
            ln[axis] = -ld[axis].signum();
            Some((t_near, [c * ln[0] - s * ln[1], s * ln[0] + c * ln[1], ln[2]]))
        }
        Shape::Cylinder { base, radius, height } => {
            let p = [o[0] - base[0], o[1] - base[1], o[2] - base[2]];
            let mut best: Option<(f32, [f32; 3])> = None;
            let a = d[0] * d[0] + d[1] * d[1];
            if a > 1e-12 {
                let b = 2.0 * (p[0] * d[0] + p[1] * d[1]);
                let cc = p[0] * p[0] + p[1] * p[1] - radius * radius;
                let disc = b * b - 4.0 * a * cc;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / (2.0 * a);
                    let z = p[2] + t * d[2];
                    if t > EPS && (0.0..=height).contains(&z) {
                        let hx = p[0] + t * d[0];
                        let hy = p[1] + t * d[1];
                        best = Some((t, [hx / radius, hy / radius, 0.0]));
                    }
                }
            }
            if d[2].abs() > 1e-12 {
                let t = (height - p[2]) / d[2];
                if t > EPS && best.is_none_or(|(bt, _)| t < bt) {
                    let hx = p[0] + t * d[0];
                    let hy = p[1] + t * d[1];
                    if hx * hx + hy * hy <= radius * radius {
                        best = Some((t, [0.0, 0.0, 1.0]));
                    }
                }
            }
            best
        }
        Shape::Sphere { centre, radius } => {
            let p = [o[0] - centre[0], o[1] - centre[1], o[2] - centre[2]];
            let b = p[0] * d[0] + p[1] * d[1] + p[2] * d[2];
            let cc = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - radius * radius;
            let disc = b * b - cc;
            if disc < 0.0 {
                return None;
            }
            let t = -b - disc.sqrt();
            if t <= EPS {
                return None;
            }
            let h = [p[0] + t * d[0], p[1] + t * d[1], p[2] + t * d[2]];
            Some((t, [h[0] / radius, h[1] / radius, h[2] / radius]))
        }
    }
}

/// floor without a libm call (baseline x86-64 has no SSE4.1 `roundss`); |x| < 2^31.
#[inline]
pub(crate) fn fast_floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prim(shape: Shape) -> Primitive {
        Primitive { shape, material: Material::Concrete, object_id: 7, speed_mps: 0.0 }
    }

    /// The grid tracer agrees with testing every primitive (catches DDA cells skipped).
    #[test]
    fn grid_matches_brute_force() {
        use rand::{Rng, SeedableRng};
        let scene = super::super::scene::generate_street(3, Default::default());
        let prims = scene.primitives.clone();
        let mut tracer =
            Tracer::new(prims.clone(), Ground::Road { half_width: scene.params.road_half_width, road: scene.road() });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..3000 {
            let o = [rng.gen_range(-20.0..100.0), rng.gen_range(-6.0..6.0), rng.gen_range(0.5..2.5)];
            let mut d: [f32; 3] = [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-0.4..0.2)];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            d = [d[0] / n, d[1] / n, d[2] / n];
            let got = tracer.cast(o, d, 150.0).map(|h| h.t);
            let mut best = if d[2] < 0.0 { Some(-o[2] / d[2]).filter(|t| *t <= 150.0) } else { None };
            for p in &prims {
                if let Some((t, _)) = intersect(&p.shape, o, d) {
                    if t <= 150.0 && best.is_none_or(|b| t < b) {
                        best = Some(t);
                    }
                }
            }
            match (got, best) {
                (Some(a), Some(b)) => assert!((a - b).abs() < 1e-3, "{a} vs {b} from {o:?} along {d:?}"),
                (None, None) => {}
                other => panic!("{other:?} from {o:?} along {d:?}"),
            }
        }
    }

    #[test]
    fn shapes_hit_where_expected() {
        let b = Shape::Box { centre: [10.0, 0.0, 1.0], half: [1.0, 1.0, 1.0], yaw: 0.3 };
        let (t, n) = intersect(&b, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]).unwrap();
        assert!(t > 8.5 && t < 9.0 && n[0] < -0.9, "{t} {n:?}");
        let c = Shape::Cylinder { base: [5.0, 0.0, 0.0], radius: 0.5, height: 3.0 };
        let (t, _) = intersect(&c, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]).unwrap();
        assert!((t - 4.5).abs() < 1e-4);
        assert!(intersect(&c, [0.0, 0.0, 4.0], [1.0, 0.0, 0.0]).is_none());
        let s = Shape::Sphere { centre: [0.0, 6.0, 0.0], radius: 1.0 };
        let (t, _) = intersect(&s, [0.0, 0.0, 0.0], [0.0, 1.0, 0.0]).unwrap();
        assert!((t - 5.0).abs() < 1e-4);
        let mut tr = Tracer::new(vec![prim(b)], Ground::Floor);
        assert_eq!(tr.cast([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 100.0).unwrap().object_id, 7);
        let g = tr.cast([0.0, 0.0, 1.0], [0.0, 0.6, -0.8], 100.0).unwrap();
        assert_eq!(g.object_id, 0);
        assert!((g.t - 1.25).abs() < 1e-5);
    }
}
