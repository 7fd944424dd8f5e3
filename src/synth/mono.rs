//! Simulated monocular depth: a stand-in depth model for soak tests and for the pipeline
//! without a network. From the exact depth it makes an affine-invariant disparity with a
//! random per-frame scale and shift, a smooth low-frequency distortion, per-object bias
//! (monocular networks misjudge isolated objects), far-range flattening, noise, and regions
//! that are badly wrong.
//! Presets are pinned by tests on the Spearman correlation with true inverse depth.

use super::render::{SyntheticTruth, SKY_ID};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Parameters of the simulated depth (all in disparity space, relative).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct MonoSimParams {
    /// Amplitude of the smooth multiplicative distortion (log-disparity units).
    pub smooth_amplitude: f32,
    /// Spatial frequency of the distortion, cycles across the image.
    pub smooth_cycles: f32,
    /// Standard deviation of the per-object multiplicative bias (log-disparity units).
    pub object_bias: f32,
    /// Beyond this depth (metres) disparity is compressed towards a constant: the network
    /// loses ordering far away. 0 = off.
    pub flatten_beyond_m: f32,
    /// Per-pixel multiplicative noise (log-disparity units), spatially smoothed over 8 px.
    pub noise: f32,
    /// Radius in pixels of a box blur of log-disparity: networks smear depth across
    /// occlusion edges, so pixels near an edge get a value between foreground and
    /// background. 0 = off.
    #[serde(default)]
    pub edge_blur_px: u32,
    /// Share of the image (0..1) covered by regions the network gets badly wrong (glass,
    /// reflections, shadows, textureless patches): soft-edged discs, 12-40 px in radius, whose
    /// log-disparity is offset as a whole. Real networks' errors are heavy-tailed like this:
    /// most pixels close, a few regions far off. 0 = off.
    #[serde(default)]
    pub outlier_fraction: f32,
    /// Size of those offsets (log-disparity units; each region draws its own magnitude in
    /// 0.5x..1.5x of this and its own sign).
    #[serde(default)]
    pub outlier_amplitude: f32,
}

/// The named presets, pinned by `tests/synth.rs`: `ideal` (Spearman with true inverse depth
/// 1.00), `good` (0.94, DAR AbsRel 0.095: small smooth errors plus 13 % of the image badly
/// wrong; Gaussian errors large enough to bring Spearman into 0.90-0.95 would put AbsRel after
/// any monotone fit near 0.15), `weak` (0.53, like the shared PyDNet on the shared KITTI drive).
pub const MONO_PRESETS: &[(&str, MonoSimParams)] = &[
    (
        "ideal",
        MonoSimParams {
            smooth_amplitude: 0.005,
            smooth_cycles: 0.7,
            object_bias: 0.0,
            flatten_beyond_m: 0.0,
            noise: 0.0,
            edge_blur_px: 0,
            outlier_fraction: 0.0,
            outlier_amplitude: 0.0,
        },
    ),
    (
        "good",
        MonoSimParams {
            smooth_amplitude: 0.01,
            smooth_cycles: 1.0,
            object_bias: 0.01,
            flatten_beyond_m: 0.0,
            noise: 0.005,
            edge_blur_px: 1,
            outlier_fraction: 0.13,
            outlier_amplitude: 0.55,
        },
    ),
    (
        "weak",
        MonoSimParams {
            smooth_amplitude: 0.45,
            smooth_cycles: 1.5,
            object_bias: 0.9,
            flatten_beyond_m: 14.0,
            noise: 0.6,
            edge_blur_px: 0,
            outlier_fraction: 0.0,
            outlier_amplitude: 0.0,
        },
    ),
];

impl MonoSimParams {
    /// Each parameter finite and in a range a simulated network can have; the key (as a rig
    /// file spells it), the value and what was expected otherwise.
    pub fn validate(&self) -> Result<(), (&'static str, f64, &'static str)> {
        let checks: [(&'static str, f32, f32, f32, &'static str); 7] = [
            ("simulated-depth.smooth-amplitude", self.smooth_amplitude, 0.0, 2.0, "expected 0-2 (log-disparity)"),
            ("simulated-depth.smooth-cycles", self.smooth_cycles, 0.0, 20.0, "expected 0-20 cycles across the image"),
            ("simulated-depth.object-bias", self.object_bias, 0.0, 3.0, "expected 0-3 (log-disparity)"),
            ("simulated-depth.flatten-beyond-m", self.flatten_beyond_m, 0.0, 400.0, "expected 0 (off) to 400 m"),
            ("simulated-depth.noise", self.noise, 0.0, 3.0, "expected 0-3 (log-disparity)"),
            ("simulated-depth.outlier-fraction", self.outlier_fraction, 0.0, 0.5, "expected 0-0.5 of the image"),
            ("simulated-depth.outlier-amplitude", self.outlier_amplitude, 0.0, 3.0, "expected 0-3 (log-disparity)"),
        ];
        for (key, v, lo, hi, expected) in checks {
            if !(lo..=hi).contains(&v) {
                return Err((key, f64::from(v), expected));
            }
        }
        if self.edge_blur_px > 32 {
            return Err(("simulated-depth.edge-blur-px", f64::from(self.edge_blur_px), "expected 0-32 px"));
        }
        Ok(())
    }
}

pub fn mono_preset(name: &str) -> Option<MonoSimParams> {
    MONO_PRESETS.iter().find(|(n, _)| *n == name).map(|(_, p)| *p)
}

fn hash_u64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The simulated network output: a relative disparity (bigger = nearer), defined up to
/// scale and shift, at every pixel of `truth`. Deterministic by `seed`.
pub fn simulate_disparity(truth: &SyntheticTruth, params: &MonoSimParams, seed: u64, out: &mut Vec<f32>) {
    let (w, h) = (truth.width as usize, truth.height as usize);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(hash_u64(seed));
    let scale = rng.gen_range(0.5f32..2.0);
    let shift = rng.gen_range(0.0f32..0.02);
    let phases: [f32; 4] = std::array::from_fn(|_| rng.gen_range(0.0..std::f32::consts::TAU));
    let dirs: [f32; 2] = std::array::from_fn(|_| rng.gen_range(0.0..std::f32::consts::PI));
    // Noise on a coarse 8-px lattice, bilinearly interpolated (networks are smooth).
    let (lw, lh) = (w / 8 + 2, h / 8 + 2);
    let normal = Normal::new(0.0f32, 1.0).expect("valid");
    let lattice: Vec<f32> = (0..lw * lh).map(|_| normal.sample(&mut rng)).collect();
    let regions = outlier_regions(&mut rng, w, h, params);
    let bias_of = |id: u16| -> f32 {
        if id == 0 || id == SKY_ID || params.object_bias == 0.0 {
            return 0.0;
        }
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(hash_u64(seed ^ (u64::from(id) << 32)));
        normal.sample(&mut r) * params.object_bias
    };
    let mut bias_cache = std::collections::HashMap::new();
    out.clear();
    out.reserve(w * h);
    let k = params.smooth_cycles * std::f32::consts::TAU / w.max(h) as f32;
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let z = truth.depth_m[i];
            let mut disp = if z > 0.0 { 1.0 / z } else { 1.0 / 400.0 };
            if params.flatten_beyond_m > 0.0 && (z > params.flatten_beyond_m || z == 0.0) {
                // Compress the far range: disparity approaches 1/(2 * flatten) slowly.
                let f = params.flatten_beyond_m;
                let zf = if z > 0.0 { z } else { 400.0 };
                disp = 1.0 / f * (0.5 + 0.5 * (f / zf).sqrt());
            }
            let (x, y) = (u as f32, v as f32);
            let s1 = (k * (x * dirs[0].cos() + y * dirs[0].sin()) + phases[0]).sin();
            let s2 = (k * 0.6 * (x * dirs[1].cos() + y * dirs[1].sin()) + phases[1]).sin();
            let smooth = params.smooth_amplitude * 0.5 * (s1 + s2);
            let id = truth.object_id[i];
            let bias = *bias_cache.entry(id).or_insert_with(|| bias_of(id));
            let noise = if params.noise > 0.0 {
                let (gx, gy) = (x / 8.0, y / 8.0);
                let (ix, iy) = (gx as usize, gy as usize);
                let (fx, fy) = (gx - ix as f32, gy - iy as f32);
                let l = |a: usize, b: usize| lattice[b * lw + a];
                let top = l(ix, iy) * (1.0 - fx) + l(ix + 1, iy) * fx;
                let bottom = l(ix, iy + 1) * (1.0 - fx) + l(ix + 1, iy + 1) * fx;
                params.noise * (top * (1.0 - fy) + bottom * fy)
            } else {
                0.0
            };
            out.push(disp.ln() + smooth + bias + noise);
        }
    }
    for r in &regions {
        r.apply(out, w, h);
    }
    if params.edge_blur_px > 0 {
        box_blur(out, w, h, params.edge_blur_px as usize);
    }
    for v in out.iter_mut() {
        *v = scale * v.exp() + shift * scale * 0.1;
    }
}

/// One region the simulated network gets wrong: a disc with a cosine-soft rim.
struct OutlierRegion {
    cx: f32,
    cy: f32,
    radius: f32,
    offset: f32,
}

impl OutlierRegion {
    fn apply(&self, log_disp: &mut [f32], w: usize, h: usize) {
        let rim = 0.3 * self.radius;
        let reach = self.radius + rim;
        let (x0, x1) = ((self.cx - reach).max(0.0) as usize, ((self.cx + reach).ceil() as usize).min(w));
        let (y0, y1) = ((self.cy - reach).max(0.0) as usize, ((self.cy + reach).ceil() as usize).min(h));
        for y in y0..y1 {
            for x in x0..x1 {
                let d = ((x as f32 - self.cx).powi(2) + (y as f32 - self.cy).powi(2)).sqrt();
                let weight = if d <= self.radius {
                    1.0
                } else if d < reach {
                    0.5 + 0.5 * (std::f32::consts::PI * (d - self.radius) / rim).cos()
                } else {
                    continue;
                };
                log_disp[y * w + x] += weight * self.offset;
            }
        }
    }
}

/// Discs covering about `outlier_fraction` of the image (overlaps aside).
fn outlier_regions(rng: &mut impl Rng, w: usize, h: usize, params: &MonoSimParams) -> Vec<OutlierRegion> {
    let mut regions = Vec::new();
    if params.outlier_fraction <= 0.0 || params.outlier_amplitude == 0.0 {
        return regions;
    }
    let target = f64::from(params.outlier_fraction.min(1.0)) * (w * h) as f64;
    let mut covered = 0.0f64;
    while covered < target {
        let radius = rng.gen_range(12.0f32..40.0);
        let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        regions.push(OutlierRegion {
            cx: rng.gen_range(0.0..w as f32),
            cy: rng.gen_range(0.0..h as f32),
            radius,
            offset: sign * params.outlier_amplitude * rng.gen_range(0.5f32..1.5),
        });
        // Area out to the middle of the rim.
        covered += std::f64::consts::PI * f64::from(1.15 * radius).powi(2);
    }
    regions
}

/// Separable box blur with clamped borders, in place (two passes of running sums).
fn box_blur(values: &mut [f32], w: usize, h: usize, r: usize) {
    let mut tmp = vec![0.0f32; values.len()];
    let mut line = vec![0.0f64; w.max(h) + 1];
    for y in 0..h {
        let row = &values[y * w..(y + 1) * w];
        line[0] = 0.0;
        for x in 0..w {
            line[x + 1] = line[x] + f64::from(row[x]);
        }
        for x in 0..w {
            let (a, b) = (x.saturating_sub(r), (x + r + 1).min(w));
            tmp[y * w + x] = ((line[b] - line[a]) / (b - a) as f64) as f32;
        }
    }
    for x in 0..w {
        line[0] = 0.0;
        for y in 0..h {
            line[y + 1] = line[y] + f64::from(tmp[y * w + x]);
        }
        for y in 0..h {
            let (a, b) = (y.saturating_sub(r), (y + r + 1).min(h));
            values[y * w + x] = ((line[b] - line[a]) / (b - a) as f64) as f32;
        }
    }
}
