//! Procedural scenes: seeded streets (road with lane markings, curbs, sidewalks, buildings,
//! parked and moving cars, poles and signs, trees, pedestrians, walls) built from a few
//! analytic primitives. World frame: x along the road, y left, z up, ground at z = 0.

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Surface kinds; each has a colour pattern and a LiDAR reflectivity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Material {
    Asphalt,
    Sidewalk,
    Curb,
    Facade {
        hue: u8,
    },
    CarBody {
        hue: u8,
    },
    Pole,
    SignFace,
    Trunk,
    Foliage,
    Person {
        hue: u8,
    },
    Concrete,
    /// Indoor floor (the ground plane indoors).
    Floor,
    /// Indoor furniture.
    Wood {
        hue: u8,
    },
}

impl Material {
    /// Diffuse reflectivity seen by the LiDAR (0..1); lane paint is handled on the ground.
    pub fn reflectivity(&self) -> f32 {
        match self {
            Material::Asphalt => 0.10,
            Material::Sidewalk => 0.25,
            Material::Curb => 0.35,
            Material::Facade { .. } => 0.30,
            Material::CarBody { .. } => 0.45,
            Material::Pole => 0.40,
            Material::SignFace => 0.90,
            Material::Trunk => 0.20,
            Material::Foliage => 0.35,
            Material::Person { .. } => 0.25,
            Material::Concrete => 0.30,
            Material::Floor => 0.30,
            Material::Wood { .. } => 0.40,
        }
    }
}

/// An analytic shape. Boxes turn about z only.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Centre, half extents (along the box's own x, y, z), heading about z (radians).
    Box {
        centre: [f32; 3],
        half: [f32; 3],
        yaw: f32,
    },
    /// Vertical cylinder: centre of the base, radius, height.
    Cylinder {
        base: [f32; 3],
        radius: f32,
        height: f32,
    },
    Sphere {
        centre: [f32; 3],
        radius: f32,
    },
}

impl Shape {
    /// Vertical extent: (bottom, top).
    pub fn bounds_z(&self) -> (f32, f32) {
        match *self {
            Shape::Box { centre, half, .. } => (centre[2] - half[2], centre[2] + half[2]),
            Shape::Cylinder { base, height, .. } => (base[2], base[2] + height),
            Shape::Sphere { centre, radius } => (centre[2] - radius, centre[2] + radius),
        }
    }

    /// Axis-aligned bounds in x, y: (min_x, min_y, max_x, max_y).
    pub fn bounds_xy(&self) -> [f32; 4] {
        match *self {
            Shape::Box { centre, half, yaw } => {
                let (s, c) = yaw.sin_cos();
                let ex = (half[0] * c).abs() + (half[1] * s).abs();
                let ey = (half[0] * s).abs() + (half[1] * c).abs();
                [centre[0] - ex, centre[1] - ey, centre[0] + ex, centre[1] + ey]
            }
            Shape::Cylinder { base, radius, .. } => {
                [base[0] - radius, base[1] - radius, base[0] + radius, base[1] + radius]
            }
            Shape::Sphere { centre, radius } => {
                [centre[0] - radius, centre[1] - radius, centre[0] + radius, centre[1] + radius]
            }
        }
    }
}

/// One object of the scene. `object_id` groups primitives of the same thing (a tree's trunk
/// and crown), so that simulated monocular depth can misjudge it as a whole.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Primitive {
    pub shape: Shape,
    pub material: Material,
    pub object_id: u16,
    /// Speed along x in m/s (moving cars); the shape is where it is at t = 0.
    pub speed_mps: f32,
}

/// Half width of the four driving lanes; beyond it, up to the curb, cars park.
pub const LANES_HALF_WIDTH: f32 = 7.0;

/// The y of the ego lane's centre line.
pub const EGO_LANE_Y: f32 = -1.75;

/// What kind of place.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SceneKind {
    Street,
    Indoor,
}

/// Parameters of a generated street.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StreetParams {
    /// Road extent along x, metres (from `-x_behind` to `x_ahead`).
    pub x_behind: f32,
    pub x_ahead: f32,
    /// Half width of the carriageway (curb line), metres: four 3.5 m lanes out to
    /// [`LANES_HALF_WIDTH`], then a parking strip.
    pub road_half_width: f32,
    pub sidewalk_width: f32,
    /// Curvature of the road, 1/m (0 = straight, > 0 bends left).
    pub curvature_per_m: f32,
}

impl Default for StreetParams {
    fn default() -> Self {
        Self { x_behind: 60.0, x_ahead: 260.0, road_half_width: 8.8, sidewalk_width: 3.5, curvature_per_m: 0.0 }
    }
}

/// The road's centre line: straight along x, or an arc of constant curvature starting at
/// the origin heading along x. Scenes are generated in road coordinates (s along the centre
/// line, l to its left) and mapped to the world here.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RoadGeometry {
    pub curvature_per_m: f32,
}

impl RoadGeometry {
    /// World (x, y) and heading of the road point (s, l).
    pub fn to_world(&self, s: f32, l: f32) -> (f32, f32, f32) {
        let k = self.curvature_per_m;
        if k.abs() < 1e-7 {
            return (s, l, 0.0);
        }
        let r = 1.0 / k;
        let th = k * s;
        let (sn, cs) = th.sin_cos();
        ((r - l) * sn, r - (r - l) * cs, th)
    }

    /// Road coordinates (s, l) of the world point (x, y).
    pub fn to_road(&self, x: f32, y: f32) -> (f32, f32) {
        let k = self.curvature_per_m;
        if k.abs() < 1e-7 {
            return (x, y);
        }
        let r = 1.0 / k;
        let (dx, dy) = (x, y - r);
        let dist = (dx * dx + dy * dy).sqrt();
        let l = r - r.signum() * dist;
        let rl = r - l;
        let th = (dx / rl).atan2(-dy / rl);
        (th * r, l)
    }

    /// Maps a primitive from road to world coordinates.
    pub fn place(&self, p: &Primitive) -> Primitive {
        let mut p = *p;
        match &mut p.shape {
            Shape::Box { centre, yaw, .. } => {
                let (x, y, th) = self.to_world(centre[0], centre[1]);
                *centre = [x, y, centre[2]];
                *yaw += th;
            }
            Shape::Cylinder { base, .. } => {
                let (x, y, _) = self.to_world(base[0], base[1]);
                *base = [x, y, base[2]];
            }
            Shape::Sphere { centre, .. } => {
                let (x, y, _) = self.to_world(centre[0], centre[1]);
                *centre = [x, y, centre[2]];
            }
        }
        p
    }
}

/// A generated scene.
#[derive(Debug, Clone)]
pub struct Scene {
    pub primitives: Vec<Primitive>,
    pub params: StreetParams,
    pub seed: u64,
    pub kind: SceneKind,
}

impl Scene {
    pub fn road(&self) -> RoadGeometry {
        RoadGeometry { curvature_per_m: self.params.curvature_per_m }
    }

    /// What the ground plane is for the tracer.
    pub fn ground(&self) -> Ground {
        match self.kind {
            SceneKind::Street => Ground::Road { half_width: self.params.road_half_width, road: self.road() },
            SceneKind::Indoor => Ground::Floor,
        }
    }

    /// Lateral position (road coordinate l) of the ego's path.
    pub fn ego_lateral_m(&self) -> f32 {
        match self.kind {
            SceneKind::Street => EGO_LANE_Y,
            SceneKind::Indoor => 0.0,
        }
    }

    /// The world at time `t_s`: moving primitives advanced along the road, everything
    /// mapped from road to world coordinates.
    pub fn at_time(&self, t_s: f32) -> Vec<Primitive> {
        let road = self.road();
        self.primitives
            .iter()
            .map(|p| {
                let mut p = *p;
                if p.speed_mps != 0.0 {
                    let dx = p.speed_mps * t_s;
                    match &mut p.shape {
                        Shape::Box { centre, .. } => centre[0] += dx,
                        Shape::Cylinder { base, .. } => base[0] += dx,
                        Shape::Sphere { centre, .. } => centre[0] += dx,
                    }
                }
                road.place(&p)
            })
            .collect()
    }
}

/// Generates a street scene from a seed.
pub fn generate_street(seed: u64, params: StreetParams) -> Scene {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_57EE7);
    let mut prims = Vec::new();
    let mut next_id: u16 = 1;
    let mut id = || {
        let v = next_id;
        next_id = next_id.wrapping_add(1).max(1);
        v
    };
    let (x0, x1) = (-params.x_behind, params.x_ahead);
    let w = params.road_half_width;
    let sw = params.sidewalk_width;
    let len = x1 - x0;
    let xc = (x0 + x1) / 2.0;
    // Curbs and sidewalks on both sides: one long box each on a straight road, 4 m
    // segments that follow a bend.
    let pieces: Vec<(f32, f32)> = if params.curvature_per_m.abs() < 1e-7 {
        vec![(xc, len / 2.0)]
    } else {
        let n = (len / 4.0).ceil() as usize;
        (0..n).map(|i| (x0 + (i as f32 + 0.5) * len / n as f32, len / n as f32 / 2.0 + 0.05)).collect()
    };
    for side in [-1.0f32, 1.0] {
        let (curb_id, walk_id) = (id(), id());
        for &(c, half) in &pieces {
            prims.push(Primitive {
                shape: Shape::Box { centre: [c, side * (w + 0.1), 0.075], half: [half, 0.1, 0.075], yaw: 0.0 },
                material: Material::Curb,
                object_id: curb_id,
                speed_mps: 0.0,
            });
            prims.push(Primitive {
                shape: Shape::Box {
                    centre: [c, side * (w + 0.2 + sw / 2.0), 0.06],
                    half: [half, sw / 2.0, 0.06],
                    yaw: 0.0,
                },
                material: Material::Sidewalk,
                object_id: walk_id,
                speed_mps: 0.0,
            });
        }
    }
    // Buildings and walls behind the sidewalks, with gaps.
    let back = w + 0.2 + sw;
    for side in [-1.0f32, 1.0] {
        let mut x = x0;
        while x < x1 {
            let width = rng.gen_range(8.0..26.0);
            let gap = if rng.gen_bool(0.25) { rng.gen_range(3.0..12.0) } else { 0.0 };
            if rng.gen_bool(0.15) {
                // A wall: long, low, thin.
                prims.push(Primitive {
                    shape: Shape::Box {
                        centre: [x + width / 2.0, side * (back + 0.8), 1.2],
                        half: [width / 2.0, 0.15, 1.2],
                        yaw: 0.0,
                    },
                    material: Material::Concrete,
                    object_id: id(),
                    speed_mps: 0.0,
                });
            } else {
                let depth = rng.gen_range(8.0..18.0);
                let height = rng.gen_range(6.0..24.0);
                let setback = rng.gen_range(0.5..3.0);
                prims.push(Primitive {
                    shape: Shape::Box {
                        centre: [x + width / 2.0, side * (back + setback + depth / 2.0), height / 2.0],
                        half: [width / 2.0 - 0.3, depth / 2.0, height / 2.0],
                        yaw: 0.0,
                    },
                    material: Material::Facade { hue: rng.gen() },
                    object_id: id(),
                    speed_mps: 0.0,
                });
            }
            x += width + gap;
        }
    }
    // Poles with signs, trees, pedestrians on the sidewalks.
    for side in [-1.0f32, 1.0] {
        let mut x = x0 + rng.gen_range(0.0..10.0);
        while x < x1 {
            let y = side * (w + 0.2 + rng.gen_range(0.4..1.0));
            match rng.gen_range(0..10) {
                0..=3 => {
                    let oid = id();
                    let h = rng.gen_range(3.0..8.0);
                    prims.push(Primitive {
                        shape: Shape::Cylinder { base: [x, y, 0.0], radius: 0.08, height: h },
                        material: Material::Pole,
                        object_id: oid,
                        speed_mps: 0.0,
                    });
                    if rng.gen_bool(0.5) {
                        prims.push(Primitive {
                            shape: Shape::Box { centre: [x, y, h - 0.5], half: [0.04, 0.4, 0.4], yaw: 0.0 },
                            material: Material::SignFace,
                            object_id: oid,
                            speed_mps: 0.0,
                        });
                    }
                }
                4..=7 => {
                    let oid = id();
                    let trunk = rng.gen_range(1.8..3.5);
                    let crown = rng.gen_range(1.2..2.8);
                    let ty = side * (w + 0.2 + sw * 0.6);
                    prims.push(Primitive {
                        shape: Shape::Cylinder {
                            base: [x, ty, 0.0],
                            radius: rng.gen_range(0.12..0.3),
                            height: trunk + crown * 0.5,
                        },
                        material: Material::Trunk,
                        object_id: oid,
                        speed_mps: 0.0,
                    });
                    prims.push(Primitive {
                        shape: Shape::Sphere { centre: [x, ty, trunk + crown * 0.7], radius: crown },
                        material: Material::Foliage,
                        object_id: oid,
                        speed_mps: 0.0,
                    });
                }
                _ => {
                    prims.push(Primitive {
                        shape: Shape::Cylinder {
                            base: [x, side * (w + 0.2 + rng.gen_range(0.5..sw - 0.5)), 0.0],
                            radius: 0.25,
                            height: rng.gen_range(1.5..1.9),
                        },
                        material: Material::Person { hue: rng.gen() },
                        object_id: id(),
                        speed_mps: 0.0,
                    });
                }
            }
            x += rng.gen_range(6.0..20.0);
        }
    }
    // Parked cars along the curbs and moving cars in the lanes (not in the ego lane near
    // the start, so the view ahead is not blocked).
    let car = |rng: &mut rand_chacha::ChaCha8Rng, x: f32, y: f32, speed: f32, oid: u16| {
        let l = rng.gen_range(3.8..5.2);
        let wdt = rng.gen_range(1.7..2.0);
        let h = rng.gen_range(1.4..1.9);
        let yaw = rng.gen_range(-0.03..0.03);
        let hue = rng.gen();
        [
            Primitive {
                shape: Shape::Box { centre: [x, y, 0.2 + h * 0.3], half: [l / 2.0, wdt / 2.0, h * 0.3], yaw },
                material: Material::CarBody { hue },
                object_id: oid,
                speed_mps: speed,
            },
            Primitive {
                shape: Shape::Box {
                    centre: [x - 0.2, y, 0.2 + h * 0.8],
                    half: [l * 0.3, wdt / 2.0 - 0.08, h * 0.2],
                    yaw,
                },
                material: Material::CarBody { hue },
                object_id: oid,
                speed_mps: speed,
            },
        ]
    };
    for side in [-1.0f32, 1.0] {
        let mut x = x0 + rng.gen_range(0.0..8.0);
        while x < x1 {
            if rng.gen_bool(0.6) {
                let oid = id();
                prims.extend(car(&mut rng, x, side * (LANES_HALF_WIDTH + w) / 2.0, 0.0, oid));
            }
            x += rng.gen_range(6.0..14.0);
        }
    }
    // Lanes: the ego drives along +x in the lane at y = EGO_LANE_Y; the lanes at y < 0 go
    // with it, those at y > 0 against it. The ego lane is kept free for its first 100 m.
    for lane_y in [-5.25f32, EGO_LANE_Y, 1.75, 5.25] {
        let mut x = x0 + rng.gen_range(0.0..20.0);
        while x < x1 {
            if !(lane_y == EGO_LANE_Y && x < 100.0) {
                let oid = id();
                let speed = if lane_y < 0.0 { rng.gen_range(6.0..12.0) } else { rng.gen_range(-12.0..-6.0) };
                prims.extend(car(&mut rng, x, lane_y, speed, oid));
            }
            x += rng.gen_range(15.0..45.0);
        }
    }
    Scene { primitives: prims, params, seed, kind: SceneKind::Street }
}

/// What the plane z = 0 is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ground {
    /// A road with lane paint, carriageway out to `half_width` around `road`'s centre line.
    Road { half_width: f32, road: RoadGeometry },
    /// An indoor floor.
    Floor,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Road coordinates round-trip through the world on both bends and straight.
    #[test]
    fn road_geometry_round_trips() {
        for k in [0.0f32, 1.0 / 150.0, -1.0 / 60.0] {
            let road = RoadGeometry { curvature_per_m: k };
            for (s, l) in [(0.0f32, 0.0f32), (40.0, -1.75), (120.0, 9.0), (-30.0, 3.0)] {
                let (x, y, _) = road.to_world(s, l);
                let (s2, l2) = road.to_road(x, y);
                assert!((s - s2).abs() < 2e-3 && (l - l2).abs() < 2e-3, "k {k}: ({s}, {l}) -> ({s2}, {l2})");
            }
        }
    }

    #[test]
    fn same_seed_same_scene() {
        let a = generate_street(9, StreetParams::default());
        let b = generate_street(9, StreetParams::default());
        assert_eq!(a.primitives, b.primitives);
        assert!(a.primitives.len() > 100);
        assert_ne!(generate_street(10, StreetParams::default()).primitives, a.primitives);
    }
}
