//! Seeded perturbations of an extrinsic (docs/method.md §0).
//!
//! A range `[±r deg, ±t m]` is per axis and uniform, scaled by the axis weights
//! [0.6, 0.2, 0.2]: rotation (yaw about y, pitch about x, roll about z) and translation
//! (x, y, z) in camera axes. The perturbation is applied on the left:
//! `camera_from_lidar_init = delta * reference`, with `R_delta = Rz(roll) Ry(yaw) Rx(pitch)`.

use super::Se3;
use nalgebra::Vector3;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Axis weights of docs/method.md §0: the first axis (yaw; x) gets 60 % of the range.
pub const AXIS_WEIGHTS: [f64; 3] = [0.6, 0.2, 0.2];

/// A perturbation range `[±rotation_deg, ±translation_m]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PerturbRange {
    pub rotation_deg: f64,
    pub translation_m: f64,
}

impl PerturbRange {
    pub const fn new(rotation_deg: f64, translation_m: f64) -> Self {
        Self { rotation_deg, translation_m }
    }

    pub const ZERO: Self = Self::new(0.0, 0.0);

    /// Parses `DEG,M`, for example `5,0.5`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let [r, t] = parts.as_slice() else {
            return Err(format!("expected DEG,M (for example 5,0.5), got {s:?}"));
        };
        let r: f64 = r.parse().map_err(|_| format!("rotation {r:?} in {s:?} is not a number"))?;
        let t: f64 = t.parse().map_err(|_| format!("translation {t:?} in {s:?} is not a number"))?;
        if !(0.0..=180.0).contains(&r) || !(0.0..=100.0).contains(&t) {
            return Err(format!("range {s:?} out of bounds: degrees 0-180, metres 0-100"));
        }
        Ok(Self::new(r, t))
    }

    /// Per-axis limits: (yaw, pitch, roll) in degrees and (x, y, z) in metres.
    pub fn limits(&self) -> ([f64; 3], [f64; 3]) {
        let r = AXIS_WEIGHTS.map(|w| w * self.rotation_deg);
        let t = AXIS_WEIGHTS.map(|w| w * self.translation_m);
        (r, t)
    }
}

/// A perturbation in camera axes: angles in degrees, translation in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Perturbation {
    pub yaw_deg: f64,
    pub pitch_deg: f64,
    pub roll_deg: f64,
    pub translation_m: [f64; 3],
}

impl Perturbation {
    /// The transform `delta` with `R = Rz(roll) Ry(yaw) Rx(pitch)`.
    pub fn to_se3(&self) -> Se3 {
        Se3::from_euler_zyx_deg([self.roll_deg, self.yaw_deg, self.pitch_deg], Vector3::from(self.translation_m))
    }

    /// From an LCCNet-style row: tx, ty, tz (m), rx = pitch, ry = yaw, rz = roll (radians).
    pub fn from_lccnet(t: [f64; 3], r_rad: [f64; 3]) -> Self {
        Self {
            pitch_deg: r_rad[0].to_degrees(),
            yaw_deg: r_rad[1].to_degrees(),
            roll_deg: r_rad[2].to_degrees(),
            translation_m: t,
        }
    }

    /// Applies the perturbation on the left of `reference`.
    pub fn apply(&self, reference: &Se3) -> Se3 {
        self.to_se3() * *reference
    }
}

/// Draws a perturbation uniformly within `range` (per axis, with [`AXIS_WEIGHTS`]).
pub fn sample_perturbation<R: Rng + ?Sized>(rng: &mut R, range: PerturbRange) -> Perturbation {
    let (r, t) = range.limits();
    let mut u = |lim: f64| if lim > 0.0 { rng.gen_range(-lim..=lim) } else { 0.0 };
    Perturbation { yaw_deg: u(r[0]), pitch_deg: u(r[1]), roll_deg: u(r[2]), translation_m: [u(t[0]), u(t[1]), u(t[2])] }
}

/// A perturbation of an exact size in a seeded direction: rotation of `angle_deg` about a
/// random axis and a translation of norm `translation_m`. Used to show what a known error
/// looks like (`overlay --perturb`).
pub fn perturbation_of_size<R: Rng + ?Sized>(rng: &mut R, angle_deg: f64, translation_m: f64) -> Se3 {
    let mut unit = || loop {
        let v = Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0));
        let n: f64 = v.norm();
        if n > 0.1 && n <= 1.0 {
            return v / n;
        }
    };
    let axis = unit();
    let dir = unit();
    Se3::from_rotation_vector(axis * angle_deg.to_radians(), dir * translation_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Catches a lost axis weight or a sampler that ignores its bounds.
    #[test]
    fn samples_respect_per_axis_limits() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let range = PerturbRange::new(5.0, 0.5);
        let (mut max_yaw, mut max_pitch, mut max_x, mut max_z) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for _ in 0..2000 {
            let p = sample_perturbation(&mut rng, range);
            max_yaw = max_yaw.max(p.yaw_deg.abs());
            max_pitch = max_pitch.max(p.pitch_deg.abs());
            max_x = max_x.max(p.translation_m[0].abs());
            max_z = max_z.max(p.translation_m[2].abs());
        }
        assert!(max_yaw <= 3.0 && max_yaw > 2.9, "{max_yaw}");
        assert!(max_pitch <= 1.0 && max_pitch > 0.95, "{max_pitch}");
        assert!(max_x <= 0.3 && max_x > 0.29, "{max_x}");
        assert!(max_z <= 0.1 && max_z > 0.095, "{max_z}");
    }

    /// Same seed, same draws: evaluations must be reproducible.
    #[test]
    fn sampling_is_deterministic_by_seed() {
        let draw = |seed| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            sample_perturbation(&mut rng, PerturbRange::new(10.0, 1.0))
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
    }

    /// Yaw is about the camera's y axis: a pure yaw moves a point ahead sideways.
    #[test]
    fn yaw_is_about_camera_y() {
        let p = Perturbation { yaw_deg: 10.0, pitch_deg: 0.0, roll_deg: 0.0, translation_m: [0.0; 3] };
        let q = p.to_se3().transform_point(&Vector3::new(0.0, 0.0, 10.0));
        assert!(q.x.abs() > 1.0 && q.y.abs() < 1e-9);
        let lcc = Perturbation::from_lccnet([0.0; 3], [0.0, 10f64.to_radians(), 0.0]);
        assert!((lcc.yaw_deg - 10.0).abs() < 1e-12);
    }

    #[test]
    fn exact_size_perturbation_has_that_size() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let d = perturbation_of_size(&mut rng, 2.0, 0.1);
        assert!((d.angle_deg() - 2.0).abs() < 1e-9);
        assert!((d.translation().norm() - 0.1).abs() < 1e-12);
        assert!(PerturbRange::parse("5,0.5").is_ok());
        assert!(PerturbRange::parse("5").unwrap_err().contains("DEG,M"));
    }
}
