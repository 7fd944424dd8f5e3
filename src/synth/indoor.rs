//! Indoor scenes for short-range solid-state LiDARs: a corridor with doorways, rooms on both
//! sides, furniture (tables, cabinets, chairs, columns), a ceiling. Seeded.

use super::scene::{Material, Primitive, Scene, SceneKind, Shape, StreetParams};
use rand::{Rng, SeedableRng};

/// Height of the ceiling, metres.
pub const CEILING_M: f32 = 3.0;

/// Generates an indoor scene: a corridor along x (|y| < 1.6) from -10 m to 80 m, rooms out
/// to |y| = 8 m.
pub fn generate_indoor(seed: u64) -> Scene {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x1D00_7000);
    let mut prims = Vec::new();
    let mut next: u16 = 1;
    let mut add = |prims: &mut Vec<Primitive>, shape, material| {
        prims.push(Primitive { shape, material, object_id: next, speed_mps: 0.0 });
        next += 1;
    };
    let (x0, x1) = (-10.0f32, 80.0f32);
    let boxed = |c: [f32; 3], h: [f32; 3]| Shape::Box { centre: c, half: h, yaw: 0.0 };
    // Ceiling and outer walls.
    add(&mut prims, boxed([(x0 + x1) / 2.0, 0.0, CEILING_M + 0.1], [(x1 - x0) / 2.0, 8.2, 0.1]), Material::Concrete);
    for side in [-1.0f32, 1.0] {
        add(
            &mut prims,
            boxed([(x0 + x1) / 2.0, side * 8.1, CEILING_M / 2.0], [(x1 - x0) / 2.0, 0.1, CEILING_M / 2.0]),
            Material::Concrete,
        );
    }
    add(&mut prims, boxed([x1 + 0.1, 0.0, CEILING_M / 2.0], [0.1, 8.2, CEILING_M / 2.0]), Material::Concrete);
    add(&mut prims, boxed([x0 - 0.1, 0.0, CEILING_M / 2.0], [0.1, 8.2, CEILING_M / 2.0]), Material::Concrete);
    // Corridor walls with doorways every few metres; room partitions.
    for side in [-1.0f32, 1.0] {
        let mut x = x0;
        while x < x1 {
            let seg = rng.gen_range(3.0..7.0f32).min(x1 - x);
            add(
                &mut prims,
                boxed([x + seg / 2.0, side * 1.7, CEILING_M / 2.0], [seg / 2.0, 0.08, CEILING_M / 2.0]),
                Material::Facade { hue: rng.gen() },
            );
            x += seg + 1.0; // a 1 m doorway
        }
        let mut x = x0 + rng.gen_range(4.0..8.0);
        while x < x1 {
            add(&mut prims, boxed([x, side * 4.9, CEILING_M / 2.0], [0.08, 3.1, CEILING_M / 2.0]), Material::Concrete);
            x += rng.gen_range(6.0..10.0);
        }
    }
    // Furniture in the rooms and a few things in the corridor.
    for side in [-1.0f32, 1.0] {
        let mut x = x0 + 1.0;
        while x < x1 - 1.0 {
            let y = side * rng.gen_range(2.6..7.2);
            let hue = rng.gen();
            match rng.gen_range(0..4) {
                0 => add(
                    &mut prims,
                    boxed([x, y, 0.375], [rng.gen_range(0.5..1.0), rng.gen_range(0.4..0.8), 0.375]),
                    Material::Wood { hue },
                ),
                1 => add(
                    &mut prims,
                    boxed([x, side * 7.6, 0.9], [rng.gen_range(0.4..1.0), 0.3, 0.9]),
                    Material::Wood { hue },
                ),
                2 => add(&mut prims, boxed([x, y, 0.45], [0.25, 0.25, 0.45]), Material::Wood { hue }),
                _ => add(
                    &mut prims,
                    Shape::Cylinder { base: [x, y, 0.0], radius: 0.25, height: CEILING_M },
                    Material::Concrete,
                ),
            }
            x += rng.gen_range(1.0..3.0);
        }
    }
    let mut x = x0 + 12.0;
    while x < x1 {
        if rng.gen_bool(0.5) {
            let y = rng.gen_range(-1.2..1.2f32);
            // Keep the ego's line (y = 0) clear: push objects to the side.
            let y = if y.abs() < 0.8 { 1.1 * y.signum().max(0.0) * 2.0 - 1.1 } else { y };
            add(&mut prims, boxed([x, y, 0.5], [0.3, 0.3, 0.5]), Material::Wood { hue: rng.gen() });
        }
        x += rng.gen_range(5.0..12.0);
    }
    Scene {
        primitives: prims,
        params: StreetParams { curvature_per_m: 0.0, ..Default::default() },
        seed,
        kind: SceneKind::Indoor,
    }
}
