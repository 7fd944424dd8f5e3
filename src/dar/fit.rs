//! DAR fitting and the two baselines (least-squares disparity fit, median scaling); the
//! robust per-frame choice between them is in `robust.rs`.

use super::chain::{longest_convex_chain, ChainScratch};
use super::Anchor;
use crate::geometry::ZBuffer;
use serde::{Deserialize, Serialize};

/// DAR parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DarConfig {
    /// T: the target anchor count; Stage I uses B = 2T bins.
    pub target_anchors: usize,
    /// Robust mode: k of the k-fold cross-validation (each fold holds out 1/k of the
    /// anchors, by pixel hash).
    pub holdout_every: u32,
}

impl Default for DarConfig {
    fn default() -> Self {
        Self { target_anchors: 32, holdout_every: 5 }
    }
}

/// Why a fit could not be made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DegenerateReason {
    /// No LiDAR point landed in the image with a camera value.
    NoLidarInView,
    /// Fewer than two raw anchors.
    TooFewAnchors,
    /// Every anchor has the same relative depth (one Stage-I bin).
    SingleBin,
    /// The convex chain has fewer than two points.
    ChainTooShort,
    /// The least-squares disparity fit has a non-positive scale (the relative depth does
    /// not grow with distance here).
    NonIncreasingFit,
}

impl DegenerateReason {
    pub fn describe(&self) -> &'static str {
        match self {
            Self::NoLidarInView => "no LiDAR point lands in the image at this extrinsic",
            Self::TooFewAnchors => "fewer than two anchors (LiDAR pixels with a camera depth)",
            Self::SingleBin => "all anchors have the same relative depth",
            Self::ChainTooShort => "no convex chain of two or more anchors",
            Self::NonIncreasingFit => "the relative depth does not grow with LiDAR depth (fit scale <= 0)",
        }
    }
}

/// A monotone map from relative depth d^C to metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum DepthMapping {
    /// Piecewise linear through the anchors (x, y), constant outside them (DAR).
    Piecewise(Vec<(f32, f32)>),
    /// depth = 1 / (scale * (1 - d^C) + shift), clamped to [min_m, max_m].
    Disparity { scale: f64, shift: f64, min_m: f32, max_m: f32 },
    /// depth = scale * d^C, clamped to [min_m, max_m].
    Median { scale: f64, min_m: f32, max_m: f32 },
    /// Weighted mean of two mappings' depths.
    Blend { a: Box<DepthMapping>, b: Box<DepthMapping>, weight_a: f32 },
}

impl DepthMapping {
    /// Metric depth for one relative depth value.
    pub fn eval(&self, x: f32) -> f32 {
        match self {
            Self::Piecewise(pts) => piecewise(pts, x),
            Self::Disparity { scale, shift, min_m, max_m } => {
                let disp = scale * (1.0 - f64::from(x)) + shift;
                let d = if disp > 0.0 { (1.0 / disp) as f32 } else { *max_m };
                d.clamp(*min_m, *max_m)
            }
            Self::Median { scale, min_m, max_m } => ((scale * f64::from(x)) as f32).clamp(*min_m, *max_m),
            Self::Blend { a, b, weight_a } => weight_a * a.eval(x) + (1.0 - weight_a) * b.eval(x),
        }
    }

    /// Applies the map to a whole relative-depth image. d^C lives in [0, 1]; values outside
    /// are clamped to it, and NaN gives 0 (no depth). The map goes through a 4096-bin table
    /// with linear interpolation inside a bin: exact wherever the map is linear across the
    /// bin, and off by at most a bin's curvature near a knot (tested below). Branch-free so
    /// the loop vectorises: ~465k pixels of a KITTI image in well under a millisecond.
    pub fn apply(&self, relative: &[f32], out_m: &mut [f32]) {
        let lut = self.table();
        for (o, &x) in out_m.iter_mut().zip(relative) {
            *o = lut.lookup(x);
        }
    }

    /// [`DepthMapping::apply`] into a vector it fills (cleared first; no zeroing pass before the
    /// values are written).
    pub fn apply_into(&self, relative: &[f32], out_m: &mut Vec<f32>) {
        let lut = self.table();
        out_m.clear();
        out_m.extend(relative.iter().map(|&x| lut.lookup(x)));
    }

    fn table(&self) -> Lut {
        let mut bins = [[0.0f32; 2]; LUT_BINS + 1];
        let mut prev = self.eval(0.0);
        for (i, bin) in bins.iter_mut().take(LUT_BINS).enumerate() {
            let next = self.eval((i + 1) as f32 / LUT_BINS as f32);
            *bin = [prev, next - prev];
            prev = next;
        }
        // x = 1 exactly lands in the last bin's end: base = f(1), slope 0.
        bins[LUT_BINS] = [prev, 0.0];
        Lut { bins }
    }

    /// Mean |f(x) - y| / y over anchors (AbsRel on anchors).
    pub fn abs_rel_on(&self, anchors: &[Anchor]) -> f64 {
        if anchors.is_empty() {
            return f64::INFINITY;
        }
        anchors.iter().map(|a| f64::from((self.eval(a.x) - a.y).abs() / a.y)).sum::<f64>() / anchors.len() as f64
    }
}

const LUT_BINS: usize = 4096;

/// The map tabulated at 4097 knots: value and slope per bin, side by side (one cache line
/// holds both for eight bins; the image's neighbouring pixels mostly share bins).
struct Lut {
    bins: [[f32; 2]; LUT_BINS + 1],
}

impl Lut {
    #[inline(always)]
    fn lookup(&self, x: f32) -> f32 {
        // NaN.clamp is NaN, and NaN as i32 is 0: the select below zeroes it. The index goes
        // through i32 (f32 -> u64 has no single instruction before AVX-512; f32 -> i32 has:
        // the refine stage went 6.3 -> 5.8 ms with it). An AVX2 version with gathers was 5 %
        // faster still on this Intel (its gathers are slow), not worth its unsafe code.
        let f = (x * LUT_BINS as f32).clamp(0.0, LUT_BINS as f32);
        let i = (f as i32 as usize).min(LUT_BINS);
        let [base, slope] = self.bins[i];
        let v = base + slope * (f - i as f32);
        if x.is_nan() {
            0.0
        } else {
            v
        }
    }
}

fn piecewise(pts: &[(f32, f32)], x: f32) -> f32 {
    match pts {
        [] => 0.0,
        [only] => only.1,
        _ => {
            if x <= pts[0].0 {
                return pts[0].1;
            }
            let last = pts[pts.len() - 1];
            if x >= last.0 {
                return last.1;
            }
            // First point with px > x; x lies in [pts[i-1].0, pts[i].0).
            let i = pts.partition_point(|p| p.0 <= x);
            let (a, b) = (pts[i - 1], pts[i]);
            a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0)
        }
    }
}

/// Collects raw anchors: every pixel with a LiDAR depth and a finite camera value, for which
/// `keep(pixel)` is true. Clears `out` first.
pub fn collect_anchors(relative: &[f32], ldp: &ZBuffer, keep: impl Fn(u32) -> bool, out: &mut Vec<Anchor>) {
    out.clear();
    for (pix, d, _) in ldp.iter_filled() {
        let x = relative[pix];
        if x.is_finite() && keep(pix as u32) {
            out.push(Anchor { x, y: d, pixel: pix as u32 });
        }
    }
}

/// DAR Stage I: coverage-aware thinning into `bins` equal bins of the d^C range. Output is
/// sorted by x.
pub fn thin_stage1(anchors: &[Anchor], bins: usize, out: &mut Vec<Anchor>) {
    thin_stage1_with(anchors, bins, &mut Stage1Scratch::default(), out);
}

/// Reusable buffers of Stage I (per anchor: its bin; per bin: sums, line, best anchor).
#[derive(Debug, Default, Clone)]
pub(crate) struct Stage1Scratch {
    bin: Vec<u32>,
    sums: Vec<[f64; 5]>,
    lines: Vec<(f64, f64)>,
    best: Vec<(f64, Option<Anchor>)>,
}

pub(crate) fn thin_stage1_with(anchors: &[Anchor], bins: usize, scratch: &mut Stage1Scratch, out: &mut Vec<Anchor>) {
    out.clear();
    if anchors.is_empty() || bins == 0 {
        return;
    }
    let (lo, hi) = anchors.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), a| (lo.min(a.x), hi.max(a.x)));
    let width = (hi - lo) / bins as f32;
    let bin_of = |x: f32| if width > 0.0 { (((x - lo) / width) as i32 as usize).min(bins - 1) } else { 0 };
    let Stage1Scratch { bin, sums, lines, best } = scratch;
    // Per bin: n, Σx, Σy, Σxx, Σxy (first pass), then the closest anchor (second pass).
    bin.clear();
    bin.extend(anchors.iter().map(|a| bin_of(a.x) as u32));
    sums.clear();
    sums.resize(bins, [0.0; 5]);
    for (a, &b) in anchors.iter().zip(bin.iter()) {
        let s = &mut sums[b as usize];
        let (x, y) = (f64::from(a.x), f64::from(a.y));
        s[0] += 1.0;
        s[1] += x;
        s[2] += y;
        s[3] += x * x;
        s[4] += x * y;
    }
    lines.clear();
    lines.extend(sums.iter().map(|s| {
        let n = s[0];
        if n == 0.0 {
            return (0.0, 0.0);
        }
        let var = s[3] - s[1] * s[1] / n;
        if var <= 1e-18 * n {
            (0.0, s[2] / n)
        } else {
            let a = (s[4] - s[1] * s[2] / n) / var;
            (a, (s[2] - a * s[1]) / n)
        }
    }));
    // Per bin: the smallest residual and the anchor that has it (ties: the lower pixel).
    best.clear();
    best.resize(bins, (f64::INFINITY, None));
    for (a, &b) in anchors.iter().zip(bin.iter()) {
        let (slope, icpt) = lines[b as usize];
        let r = (f64::from(a.y) - (slope * f64::from(a.x) + icpt)).abs();
        let slot = &mut best[b as usize];
        if r < slot.0 || slot.1.is_none_or(|ba| r == slot.0 && a.pixel < ba.pixel) {
            *slot = (r, Some(*a));
        }
    }
    out.extend(best.iter().filter_map(|&(_, a)| a));
}

/// Reusable buffers of a DAR fit, so that the refine stage's steady state allocates only the
/// maps it keeps (robust DAR fits six times per frame).
#[derive(Debug, Default, Clone)]
pub struct DarScratch {
    stage1: Stage1Scratch,
    cands: Vec<Anchor>,
    chain: Vec<usize>,
    chain_dp: ChainScratch,
    kept: Vec<usize>,
    /// The robust mode's fold of each anchor and its training and held-out sets.
    pub(crate) folds: Vec<u32>,
    pub(crate) train: Vec<Anchor>,
    pub(crate) held: Vec<Anchor>,
    pub(crate) fold_sums: Vec<DisparitySums>,
}

/// What DAR did on a frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DarDiagnostics {
    pub raw_anchors: usize,
    pub candidates: usize,
    pub chain_length: usize,
    pub kept_anchors: usize,
    /// AbsRel of the map on all raw anchors.
    pub fit_abs_rel: f64,
    pub reason: Option<DegenerateReason>,
}

/// A DAR result: the map (None when degenerate) and diagnostics.
#[derive(Debug, Clone, PartialEq)]
pub struct DarFit {
    pub mapping: Option<DepthMapping>,
    pub diagnostics: DarDiagnostics,
}

/// Paper-exact DAR on raw anchors (docs/method.md §3, steps 2-5), with the exact chain DP.
pub fn fit_dar(anchors: &[Anchor], config: &DarConfig) -> DarFit {
    let mut fit = fit_dar_map(anchors, config, &mut DarScratch::default());
    if let Some(m) = &fit.mapping {
        fit.diagnostics.fit_abs_rel = m.abs_rel_on(anchors);
    }
    fit
}

/// [`fit_dar`] without the map's AbsRel on all anchors (a map evaluation per anchor; the
/// robust mode's folds score their maps on the held-out anchors instead): `fit_abs_rel` is 0.
pub(crate) fn fit_dar_map(anchors: &[Anchor], config: &DarConfig, scratch: &mut DarScratch) -> DarFit {
    let mut diag = DarDiagnostics { raw_anchors: anchors.len(), ..Default::default() };
    let degenerate = |mut diag: DarDiagnostics, reason| {
        diag.reason = Some(reason);
        DarFit { mapping: None, diagnostics: diag }
    };
    if anchors.is_empty() {
        return degenerate(diag, DegenerateReason::NoLidarInView);
    }
    if anchors.len() < 2 {
        return degenerate(diag, DegenerateReason::TooFewAnchors);
    }
    let t = config.target_anchors.max(2);
    let DarScratch { stage1, cands, chain, chain_dp, kept, .. } = scratch;
    thin_stage1_with(anchors, 2 * t, stage1, cands);
    diag.candidates = cands.len();
    if cands.len() < 2 {
        return degenerate(diag, DegenerateReason::SingleBin);
    }
    longest_convex_chain(cands, chain_dp, chain);
    diag.chain_length = chain.len();
    if chain.len() < 2 {
        return degenerate(diag, DegenerateReason::ChainTooShort);
    }
    subsample_uniform_x(cands, chain, t, kept);
    diag.kept_anchors = kept.len();
    let mapping = DepthMapping::Piecewise(kept.iter().map(|&i| (cands[i].x, cands[i].y)).collect());
    DarFit { mapping: Some(mapping), diagnostics: diag }
}

/// Step 4: at most `t` chain points, spread uniformly in x, both end points kept.
fn subsample_uniform_x(cands: &[Anchor], chain: &[usize], t: usize, kept: &mut Vec<usize>) {
    kept.clear();
    if chain.len() <= t {
        kept.extend_from_slice(chain);
        return;
    }
    let (x0, x1) = (cands[chain[0]].x, cands[chain[chain.len() - 1]].x);
    let mut pos = 0;
    for k in 0..t {
        let target = x0 + (x1 - x0) * k as f32 / (t - 1) as f32;
        // Nearest chain point at or after `pos`, leaving room for the remaining targets.
        let last_allowed = chain.len() - (t - k);
        let mut best = pos;
        for i in pos..=last_allowed {
            if (cands[chain[i]].x - target).abs() < (cands[chain[best]].x - target).abs() {
                best = i;
            }
        }
        kept.push(chain[best]);
        pos = best + 1;
    }
}

/// Baseline (a): least-squares scale + shift in disparity space, 1/y ≈ s (1 - x) + b.
pub fn fit_disparity_lsq(anchors: &[Anchor]) -> Result<DepthMapping, DegenerateReason> {
    let mut sums = DisparitySums::default();
    anchors.iter().for_each(|a| sums.add(a));
    sums.fit()
}

/// The sufficient statistics of [`fit_disparity_lsq`]: additive, so the robust mode's folds
/// get their training sets' sums as the whole minus the held-out fold.
#[derive(Debug, Clone, Copy)]
pub(crate) struct DisparitySums {
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    min_m: f32,
    max_m: f32,
}

impl Default for DisparitySums {
    fn default() -> Self {
        Self { n: 0.0, sx: 0.0, sy: 0.0, sxx: 0.0, sxy: 0.0, min_m: f32::INFINITY, max_m: 0.0 }
    }
}

impl DisparitySums {
    #[inline]
    pub(crate) fn add(&mut self, a: &Anchor) {
        let x = 1.0 - f64::from(a.x);
        let y = 1.0 / f64::from(a.y);
        self.n += 1.0;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.sxy += x * y;
        self.min_m = self.min_m.min(a.y);
        self.max_m = self.max_m.max(a.y);
    }

    /// The sums of all minus those of `part` (a subset); the depth range from `range`, the
    /// sums of the remaining parts merged.
    pub(crate) fn without(&self, part: &Self, range: (f32, f32)) -> Self {
        Self {
            n: self.n - part.n,
            sx: self.sx - part.sx,
            sy: self.sy - part.sy,
            sxx: self.sxx - part.sxx,
            sxy: self.sxy - part.sxy,
            min_m: range.0,
            max_m: range.1,
        }
    }

    pub(crate) fn range(&self) -> (f32, f32) {
        (self.min_m, self.max_m)
    }

    pub(crate) fn fit(&self) -> Result<DepthMapping, DegenerateReason> {
        let n = self.n;
        if n < 0.5 {
            return Err(DegenerateReason::NoLidarInView);
        }
        if n < 1.5 {
            return Err(DegenerateReason::TooFewAnchors);
        }
        let var = self.sxx - self.sx * self.sx / n;
        if var <= 1e-12 * n {
            return Err(DegenerateReason::SingleBin);
        }
        let scale = (self.sxy - self.sx * self.sy / n) / var;
        if scale <= 0.0 {
            return Err(DegenerateReason::NonIncreasingFit);
        }
        let shift = (self.sy - scale * self.sx) / n;
        Ok(DepthMapping::Disparity { scale, shift, min_m: self.min_m, max_m: self.max_m })
    }
}

/// Baseline (b): median scaling, depth = (median y / median x) * x.
pub fn fit_median_scale(anchors: &[Anchor]) -> Result<DepthMapping, DegenerateReason> {
    if anchors.is_empty() {
        return Err(DegenerateReason::NoLidarInView);
    }
    let mut xs: Vec<f32> = anchors.iter().map(|a| a.x).collect();
    let mut ys: Vec<f32> = anchors.iter().map(|a| a.y).collect();
    let mx = median(&mut xs);
    let my = median(&mut ys);
    if mx <= 0.0 {
        return Err(DegenerateReason::SingleBin);
    }
    let min_m = anchors.iter().map(|a| a.y).fold(f32::INFINITY, f32::min);
    let max_m = anchors.iter().map(|a| a.y).fold(0.0, f32::max);
    Ok(DepthMapping::Median { scale: f64::from(my) / f64::from(mx), min_m, max_m })
}

fn median(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f32::total_cmp).1
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::dar::fit_robust;

    pub(crate) fn synthetic(n: usize, f: impl Fn(f32) -> f32) -> Vec<Anchor> {
        (0..n)
            .map(|i| {
                let x = i as f32 / (n - 1) as f32;
                Anchor { x, y: f(x), pixel: i as u32 }
            })
            .collect()
    }

    /// With depth a convex function of d^C, DAR recovers it almost exactly.
    #[test]
    fn dar_recovers_a_convex_relation() {
        // disparity = 1/z affine in (1 - x): z = 1 / (0.5 (1 - x) + 0.01), 2 m .. 100 m.
        let f = |x: f32| 1.0 / (0.5 * (1.0 - x) + 0.01);
        let anchors = synthetic(5000, f);
        let fit = fit_dar(&anchors, &DarConfig::default());
        assert!(fit.diagnostics.reason.is_none());
        assert_eq!(fit.diagnostics.candidates, 64);
        assert_eq!(fit.diagnostics.kept_anchors, 32);
        assert!(fit.diagnostics.fit_abs_rel < 0.01, "{:?}", fit.diagnostics);
        let lsq = fit_disparity_lsq(&anchors).unwrap();
        assert!(lsq.abs_rel_on(&anchors) < 1e-4);
    }

    /// Degenerate input is a reason, not a panic.
    #[test]
    fn degenerate_inputs_give_reasons() {
        let cfg = DarConfig::default();
        assert_eq!(fit_dar(&[], &cfg).diagnostics.reason, Some(DegenerateReason::NoLidarInView));
        let one = [Anchor { x: 0.5, y: 3.0, pixel: 0 }];
        assert_eq!(fit_dar(&one, &cfg).diagnostics.reason, Some(DegenerateReason::TooFewAnchors));
        let same: Vec<Anchor> = (0..10).map(|i| Anchor { x: 0.5, y: 3.0 + i as f32, pixel: i }).collect();
        assert_eq!(fit_dar(&same, &cfg).diagnostics.reason, Some(DegenerateReason::SingleBin));
        // Depth falling with d^C: no chain longer than... (each pair has y decreasing)
        let falling = synthetic(100, |x| 50.0 - 40.0 * x);
        assert_eq!(fit_dar(&falling, &cfg).diagnostics.reason, Some(DegenerateReason::ChainTooShort));
        assert_eq!(fit_disparity_lsq(&falling), Err(DegenerateReason::NonIncreasingFit));
        let r = fit_robust(&falling, &cfg);
        assert!(r.mapping.is_none() && r.reason.is_some() && r.heldout_abs_rel.is_infinite());
    }

    /// Piecewise map: constant outside the anchors, linear between.
    #[test]
    fn piecewise_map_clamps_and_interpolates() {
        let m = DepthMapping::Piecewise(vec![(0.2, 2.0), (0.6, 4.0), (1.0, 12.0)]);
        assert_eq!(m.eval(0.0), 2.0);
        assert_eq!(m.eval(0.2), 2.0);
        assert!((m.eval(0.4) - 3.0).abs() < 1e-6);
        assert!((m.eval(0.8) - 8.0).abs() < 1e-6);
        assert_eq!(m.eval(1.5), 12.0);
    }

    /// The table-driven `apply` agrees with `eval` on every kind of map.
    #[test]
    fn apply_matches_eval() {
        let maps = [
            DepthMapping::Piecewise(vec![(0.05, 2.0), (0.3, 4.0), (0.61, 9.0), (0.97, 70.0)]),
            DepthMapping::Disparity { scale: 0.45, shift: 0.012, min_m: 2.0, max_m: 80.0 },
            DepthMapping::Median { scale: 40.0, min_m: 2.0, max_m: 80.0 },
        ];
        let xs: Vec<f32> =
            (0..=20_000).map(|i| i as f32 / 20_000.0).chain([1.5, -0.2, f32::NAN, f32::INFINITY]).collect();
        for m in maps {
            let mut out = vec![0.0; xs.len()];
            m.apply(&xs, &mut out);
            for (&x, &o) in xs.iter().zip(&out) {
                let e = if x.is_nan() { 0.0 } else { m.eval(x.clamp(0.0, 1.0)) };
                assert!((o - e).abs() <= 2e-3 * e.max(1.0), "{m:?} at {x}: {o} vs {e}");
            }
        }
    }

    #[test]
    fn stage1_keeps_one_anchor_per_nonempty_bin() {
        let anchors = synthetic(1000, |x| 1.0 + x);
        let mut out = Vec::new();
        thin_stage1(&anchors, 10, &mut out);
        assert_eq!(out.len(), 10);
        assert!(out.windows(2).all(|w| w[0].x < w[1].x));
    }
}
