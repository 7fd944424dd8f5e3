//! The self-supervised pose estimator (METHOD §7): one extrinsic for a window of frames
//! minimising `L_CD` (+ a translation prior towards the initial guess), by Gauss-Newton /
//! Levenberg-Marquardt on se(3) with nearest-neighbour correspondences (kiddo) recomputed
//! every iteration, in both directions. Optional truncation of far correspondences and a
//! coarse rotation search for large initial errors.

use super::chamfer::{chamfer, points_in_view, CameraCloud};
use crate::geometry::{PinholeCamera, Se3};
use ipc_schemas::PointXYZI;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};

/// One frame of the window: LiDAR points (LiDAR frame) and the camera depth cloud Q.
pub struct PeFrame {
    pub lidar: Vec<PointXYZI>,
    pub cloud: CameraCloud,
    pub camera: PinholeCamera,
    /// Unit surface normal of each point of Q (camera frame, facing the camera), or zero where
    /// none could be estimated ([`grid_normals`]).
    pub normals: Vec<[f32; 3]>,
}

impl PeFrame {
    /// A window frame from a scan (every `lidar_stride`-th point goes in) and the camera depth
    /// cloud Q (its k-d tree and its normals built here, once). None when Q is empty.
    pub fn new(points: &[PointXYZI], q: &[PointXYZI], camera: PinholeCamera, lidar_stride: usize) -> Option<Self> {
        let cloud = CameraCloud::new(q.iter().map(|p| [p.x, p.y, p.z]).collect())?;
        let normals = grid_normals(&cloud.points, &camera);
        Some(Self { lidar: points.iter().step_by(lidar_stride.max(1)).copied().collect(), cloud, camera, normals })
    }
}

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
    let (fx, fy, cx, cy) = (camera.fx as f32, camera.fy as f32, camera.cx as f32, camera.cy as f32);
    // Nearest pixel (+0.5 then truncation: no libm call; negatives are outside anyway).
    let pixel = |p: &[f32; 3]| -> Option<(i64, i64)> {
        if p[2] <= 0.0 {
            return None;
        }
        let (u, v) = (fx * p[0] / p[2] + cx + 0.5, fy * p[1] / p[2] + cy + 0.5);
        if !(u >= 0.0 && v >= 0.0) {
            return None;
        }
        let (u, v) = (u as i64, v as i64);
        (u < w && v < h).then_some((u, v))
    };
    let pixels: Vec<Option<(i64, i64)>> = q.iter().map(pixel).collect();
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

/// Parameters of the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeConfig {
    pub alpha: f64,
    pub beta: f64,
    /// Correspondences farther than this (metres) get no weight (and cap the loss).
    pub truncate_m: Option<f32>,
    /// Weight of `|t - t_init|²` (the paper's L_tini, squared so Gauss-Newton sees it).
    pub translation_prior: f64,
    pub max_iterations: usize,
    /// LiDAR points farther than this are not used, metres.
    pub max_depth_m: f32,
    /// At most this many correspondences per direction and frame (an even stride over P̂ and
    /// over Q; 0: all). The backward queries still search all of P̂. Both terms are means, so
    /// a stride estimates the same loss with a fraction of the queries (~8k P̂, ~29k Q points
    /// on a KITTI-like frame). Default 1024 with the point-to-plane loss: `eval --source
    /// synth:kitti-left,seed=1 --depth simulated:good --init-range 5,0.5 --double --trials 8
    /// --window 10 --seed 10` mean e_r / e_t 0.718° / 0.206 m at 1024, 0.716° / 0.220 m at 2048,
    /// 0.692° / 0.270 m with all (and 8 frame iterations); the CI soak keeps its 0.3° / 3 cm
    /// recovery bounds (with the point-to-point loss, 8192 had let the soak confirm a
    /// translation 3.7 cm off; BENCHMARKS.md, issue 8).
    pub max_correspondences: usize,
    /// Stop once a step turns by less than this (radians) and moves by less than this (metres).
    pub step_tolerance: f64,
    /// Threads over the window's frames (1: the calling thread only).
    pub threads: usize,
    /// Point-to-plane Chamfer: each correspondence (nearest neighbours as before, both
    /// directions, the same truncation) counts its residual along the normal of its point of Q
    /// ([`PeFrame::normals`]) instead of the full distance; point-to-point where Q has no
    /// normal. The loss the estimator minimises and its Gauss-Newton steps both change.
    pub point_to_plane: bool,
    /// Try each step extrapolated (x2, x4, .. x16) first while successive steps agree.
    pub extrapolate: bool,
    /// Stop once an accepted (not extrapolated) step lowers the loss by less than this
    /// fraction of it, or a rejected one raises it by less.
    pub loss_tolerance: f64,
    /// Iterations of each frame's own refinement ([`per_frame_estimates`]).
    pub frame_iterations: usize,
}

impl Default for PeConfig {
    fn default() -> Self {
        Self {
            alpha: 0.5,
            beta: 0.5,
            truncate_m: None,
            translation_prior: 1.0,
            max_iterations: 30,
            max_depth_m: 60.0,
            max_correspondences: 1024,
            step_tolerance: 1e-5,
            threads: 1,
            point_to_plane: true,
            extrapolate: true,
            loss_tolerance: 1e-3,
            frame_iterations: 3,
        }
    }
}

/// The estimator's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeResult {
    pub camera_from_lidar: Se3,
    pub loss_initial: f64,
    pub loss_final: f64,
    pub iterations: usize,
    /// Passes over the window's correspondences (each tried step is one).
    pub passes: usize,
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// `exp(ξ) * t` with ξ = (v, ω), the left perturbation.
fn apply_left(xi: &Vector6<f64>, t: &Se3) -> Se3 {
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(xi[3], xi[4], xi[5]));
    Se3::from_parts(rot, Vector3::new(xi[0], xi[1], xi[2])) * *t
}

/// The window loss: mean over frames of the Chamfer loss plus the translation prior.
pub fn window_loss(frames: &[PeFrame], t: &Se3, t_init: &Vector3<f64>, cfg: &PeConfig) -> f64 {
    let mut buf = Vec::new();
    let mut total = 0.0;
    let mut used = 0;
    for f in frames {
        points_in_view(&f.lidar, t, &f.camera, cfg.max_depth_m, &mut buf);
        if let Some(c) = chamfer(&buf, &f.cloud, cfg.alpha, cfg.beta, cfg.truncate_m) {
            total += c;
            used += 1;
        }
    }
    if used == 0 {
        return f64::INFINITY;
    }
    total / used as f64 + cfg.translation_prior * (t.translation() - t_init).norm_squared()
}

/// Sums of one side's correspondences (p, q) with weights w, e = p - q, from which the
/// Gauss-Newton system of `Σ w |exp(ξ) p - q|²` follows in closed form: with
/// J = [I | -[p]x], JᵀJ = [[I, -[p]x], [[p]x, |p|²I - ppᵀ]] and Jᵀe = [e; p x e]. Thirty
/// multiply-adds per correspondence instead of the 3x6 matrix products.
#[derive(Debug, Clone, Copy, Default)]
struct NormalSums {
    w: f64,
    p: Vector3<f64>,
    ppt: Matrix3<f64>,
    pp: f64,
    e: Vector3<f64>,
    pxe: Vector3<f64>,
}

impl NormalSums {
    #[inline]
    fn add(&mut self, p: &[f32; 3], q: &[f32; 3], w: f64) {
        let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let e = p - Vector3::new(f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
        self.w += w;
        self.p += w * p;
        self.ppt += w * p * p.transpose();
        self.pp += w * p.norm_squared();
        self.e += w * e;
        self.pxe += w * p.cross(&e);
    }

    /// Adds this side's system, scaled by `s`, to (h, g).
    fn add_to(&self, s: f64, h: &mut Matrix6<f64>, g: &mut Vector6<f64>) {
        let px = skew(&self.p);
        let mut blk = Matrix6::<f64>::zeros();
        blk.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() * self.w));
        blk.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-px));
        blk.fixed_view_mut::<3, 3>(3, 0).copy_from(&px);
        blk.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * self.pp - self.ppt));
        *h += s * blk;
        g.fixed_rows_mut::<3>(0).axpy(s, &self.e, 1.0);
        g.fixed_rows_mut::<3>(3).axpy(s, &self.pxe, 1.0);
    }
}

/// The Gauss-Newton system of point-to-plane residuals `r = n · (exp(ξ) p - q)`:
/// J = [n; p x n].
#[derive(Debug, Clone, Copy, Default)]
struct PlaneSums {
    h: Matrix6<f64>,
    g: Vector6<f64>,
}

impl PlaneSums {
    /// Adds one correspondence with weight `w`; returns its squared residual r².
    #[inline]
    fn add(&mut self, p: &[f32; 3], q: &[f32; 3], n: &[f32; 3], w: f64) -> f64 {
        let v = |a: &[f32; 3]| Vector3::new(f64::from(a[0]), f64::from(a[1]), f64::from(a[2]));
        let (p, n) = (v(p), v(n));
        let r = n.dot(&(p - v(q)));
        let c = p.cross(&n);
        let j = Vector6::new(n.x, n.y, n.z, c.x, c.y, c.z);
        self.h.ger(w, &j, &j, 1.0);
        self.g.axpy(w * r, &j, 1.0);
        r * r
    }
}

struct Linearised {
    loss: f64,
    h: Matrix6<f64>,
    g: Vector6<f64>,
    used: usize,
}

/// Chamfer sums of a run of frames: (loss total, h, g, frames used).
fn frames_terms(
    frames: &[PeFrame],
    t: &Se3,
    cfg: &PeConfig,
    buf: &mut Vec<[f32; 3]>,
) -> (f64, Matrix6<f64>, Vector6<f64>, usize) {
    let cap32 = cfg.truncate_m.map_or(f32::INFINITY, |v| v * v);
    let mut h = Matrix6::<f64>::zeros();
    let mut g = Vector6::<f64>::zeros();
    let mut total = 0.0;
    let mut used = 0usize;
    for f in frames {
        points_in_view(&f.lidar, t, &f.camera, cfg.max_depth_m, buf);
        if buf.is_empty() {
            continue;
        }
        let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(buf) else { continue };
        used += 1;
        // Forward: each p in P̂ to its nearest q; backward: each q to its nearest p (strided
        // down to the correspondence budget).
        let stride =
            |n: usize| if cfg.max_correspondences == 0 { 1 } else { n.div_ceil(cfg.max_correspondences).max(1) };
        let (fs, bs) = (stride(buf.len()), stride(f.cloud.points.len()));
        let (nf, nb) = (buf.len().div_ceil(fs), f.cloud.points.len().div_ceil(bs));
        let (wf, wb) = (cfg.alpha / nf as f64, cfg.beta / nb as f64);
        // Point-to-point sums (all of them, or where Q has no normal) and point-to-plane sums.
        let (mut fwd, mut bwd, mut plane) = (NormalSums::default(), NormalSums::default(), PlaneSums::default());
        let normal = |k: usize| if cfg.point_to_plane { f.normals.get(k).filter(|n| **n != [0.0f32; 3]) } else { None };
        let mut fwd_loss = 0.0f64;
        for p in buf.iter().step_by(fs) {
            let nn = f.cloud.nearest_one(p);
            if nn.1 > cap32 {
                fwd_loss += f64::from(cap32);
                continue;
            }
            let q = &f.cloud.points[nn.0];
            fwd_loss += match normal(nn.0) {
                Some(n) => plane.add(p, q, n, wf),
                None => {
                    fwd.add(p, q, 1.0);
                    f64::from(nn.1)
                }
            };
        }
        let mut bwd_loss = 0.0f64;
        for (k, q) in f.cloud.points.iter().enumerate().step_by(bs) {
            let nn = tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
            if nn.distance > cap32 {
                bwd_loss += f64::from(cap32);
                continue;
            }
            let p = &buf[nn.item as usize];
            bwd_loss += match normal(k) {
                Some(n) => plane.add(p, q, n, wb),
                None => {
                    bwd.add(p, q, 1.0);
                    f64::from(nn.distance)
                }
            };
        }
        total += wf * fwd_loss + wb * bwd_loss;
        fwd.add_to(wf, &mut h, &mut g);
        bwd.add_to(wb, &mut h, &mut g);
        h += plane.h;
        g += plane.g;
    }
    (total, h, g, used)
}

/// The window at pose `t`: its loss (as [`window_loss`]) and the Gauss-Newton system of the
/// Chamfer terms, from one set of nearest-neighbour queries per frame.
fn linearise(
    frames: &[PeFrame],
    t: &Se3,
    t_init: &Vector3<f64>,
    cfg: &PeConfig,
    buf: &mut Vec<[f32; 3]>,
) -> Linearised {
    let threads = cfg.threads.clamp(1, frames.len().max(1));
    let (total, mut h, mut g, used) = if threads == 1 {
        frames_terms(frames, t, cfg, buf)
    } else {
        // Frames are independent: contiguous runs on scoped threads, summed in order.
        let chunk = frames.len().div_ceil(threads);
        std::thread::scope(|s| {
            let handles: Vec<_> =
                frames.chunks(chunk).map(|run| s.spawn(move || frames_terms(run, t, cfg, &mut Vec::new()))).collect();
            handles
                .into_iter()
                .map(|j| j.join().expect("a pose-estimator thread panicked"))
                .fold((0.0, Matrix6::zeros(), Vector6::zeros(), 0), |acc, x| {
                    (acc.0 + x.0, acc.1 + x.1, acc.2 + x.2, acc.3 + x.3)
                })
        })
    };
    if used == 0 {
        return Linearised { loss: f64::INFINITY, h, g, used };
    }
    let n = used as f64;
    h /= n;
    g /= n;
    // Translation prior λ|t - t0|²: t' = t + v + ω x t, so J = [I | -[t]x].
    let tt = t.translation();
    let mut jp = nalgebra::Matrix3x6::<f64>::zeros();
    jp.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
    jp.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&tt)));
    h += cfg.translation_prior * jp.transpose() * jp;
    g += cfg.translation_prior * jp.transpose() * (tt - t_init);
    let loss = total / n + cfg.translation_prior * (tt - t_init).norm_squared();
    Linearised { loss, h, g, used }
}

/// Minimises the window loss from `init` by Levenberg-Marquardt. One pass over the window's
/// correspondences per tried step: the pass that scores a candidate also linearises there, so
/// an accepted step needs no second pass. The losses in the result are on the estimator's
/// correspondence sample ([`PeConfig::max_correspondences`]); [`window_loss`] uses all.
pub fn estimate(frames: &[PeFrame], init: &Se3, cfg: &PeConfig) -> PeResult {
    let t_init = init.translation();
    let mut t = *init;
    let mut buf = Vec::new();
    let mut at = linearise(frames, &t, &t_init, cfg, &mut buf);
    let loss_initial = at.loss;
    let mut passes = 1;
    let mut mu = 1e-3;
    let mut iterations = 0;
    // The last accepted step and the extrapolation factor (see `PeConfig::extrapolate`).
    let mut prev: Option<Vector6<f64>> = None;
    let mut boost = 2.0f64;
    let done = |t: Se3, at: &Linearised, iterations, passes| PeResult {
        camera_from_lidar: t,
        loss_initial,
        loss_final: at.loss,
        iterations,
        passes,
    };
    for _ in 0..cfg.max_iterations {
        iterations += 1;
        if at.used == 0 {
            break;
        }
        let (h, g) = (at.h, at.g);
        // Levenberg-Marquardt: damp, accept only a decrease.
        let mut accepted = false;
        for attempt in 0..8 {
            let mut damped = h;
            for k in 0..6 {
                damped[(k, k)] += mu * h[(k, k)].max(1e-9);
            }
            let Some(xi) = damped.lu().solve(&(-g)) else { break };
            // Nearest-neighbour correspondences make each Gauss-Newton step fall short, so
            // successive steps point the same way (ICP's crawl): then try the step times
            // `boost` first (Besl-McKay's extrapolation along the agreeing direction).
            if cfg.extrapolate && attempt == 0 && prev.is_some_and(|p| aligned(&p, &xi)) {
                let big = xi * boost;
                let candidate = apply_left(&big, &t);
                let next = linearise(frames, &candidate, &t_init, cfg, &mut buf);
                passes += 1;
                tracing::trace!(iterations, boost, loss = at.loss, candidate = next.loss, "extrapolated step");
                // (A small gain here says the boost overshot, not that the loss is flat: the
                // loss tolerance is judged on plain steps only.)
                if next.loss < at.loss {
                    t = candidate;
                    at = next;
                    prev = Some(big);
                    boost = (boost * 2.0).min(MAX_BOOST);
                    accepted = true;
                    break;
                }
                boost = 2.0;
            }
            let candidate = apply_left(&xi, &t);
            let next = linearise(frames, &candidate, &t_init, cfg, &mut buf);
            passes += 1;
            tracing::trace!(
                iterations,
                mu,
                step_rad = xi.fixed_rows::<3>(3).norm(),
                step_m = xi.fixed_rows::<3>(0).norm(),
                loss = at.loss,
                candidate = next.loss,
                "pose estimator step"
            );
            if next.loss < at.loss {
                let small = (xi.norm() < 1e-7)
                    || (xi.fixed_rows::<3>(0).norm() < cfg.step_tolerance
                        && xi.fixed_rows::<3>(3).norm() < cfg.step_tolerance)
                    || at.loss - next.loss < cfg.loss_tolerance * at.loss;
                if !prev.is_some_and(|p| aligned(&p, &xi)) {
                    boost = 2.0;
                }
                t = candidate;
                at = next;
                prev = Some(xi);
                mu = (mu * 0.3).max(1e-7);
                accepted = true;
                if small {
                    return done(t, &at, iterations, passes);
                }
                break;
            }
            // Rejected, but by less than the tolerance: the loss is flat here (at its minimum, a
            // damped retry would only repeat that; at the optimum 8 retries were 8 wasted passes).
            if next.loss - at.loss < cfg.loss_tolerance * at.loss {
                return done(t, &at, iterations, passes);
            }
            prev = None;
            mu *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    done(t, &at, iterations, passes)
}

/// Largest extrapolation factor of a step.
const MAX_BOOST: f64 = 16.0;

/// Two steps point the same way: cosine > 0.9 with rotation weighted 10 m per radian.
fn aligned(a: &Vector6<f64>, b: &Vector6<f64>) -> bool {
    let w = |x: &Vector6<f64>| Vector6::new(x[0], x[1], x[2], 10.0 * x[3], 10.0 * x[4], 10.0 * x[5]);
    let (a, b) = (w(a), w(b));
    let n = a.norm() * b.norm();
    n > 0.0 && a.dot(&b) > 0.9 * n
}

/// One estimate per frame, each refined alone from `from` ([`PeConfig::frame_iterations`]),
/// scored by exp(-L_CD) at its result: what the top-x averaging of METHOD §8 takes. L_CD is
/// the loss the frame's estimator ended at (the Chamfer loss of [`PeConfig`]: point-to-plane
/// when set, on the correspondence sample; the translation prior taken out), so no extra pass
/// scores it. A frame whose refined pose sees no LiDAR point gives none.
pub fn per_frame_estimates(frames: &[PeFrame], from: &Se3, cfg: &PeConfig) -> Vec<super::FrameEstimate> {
    let threads = cfg.threads.clamp(1, frames.len().max(1));
    if threads > 1 {
        // Frames are independent: contiguous runs on scoped threads, concatenated in order
        // (the same estimates as on one thread).
        let chunk = frames.len().div_ceil(threads);
        let one = PeConfig { threads: 1, ..*cfg };
        return std::thread::scope(|s| {
            let handles: Vec<_> =
                frames.chunks(chunk).map(|run| s.spawn(move || per_frame_estimates(run, from, &one))).collect();
            handles.into_iter().flat_map(|j| j.join().expect("a per-frame estimator thread panicked")).collect()
        });
    }
    let per_frame = PeConfig { max_iterations: cfg.frame_iterations, ..*cfg };
    frames
        .iter()
        .filter_map(|f| {
            let r = estimate(std::slice::from_ref(f), from, &per_frame);
            let prior = cfg.translation_prior * (r.camera_from_lidar.translation() - from.translation()).norm_squared();
            let c = r.loss_final - prior;
            c.is_finite().then(|| super::FrameEstimate {
                camera_from_lidar: r.camera_from_lidar,
                score: super::self_supervised_score(c.max(0.0)),
            })
        })
        .collect()
}

/// Coarse rotation search: evaluates rotations of `init` on a grid of yaw, pitch and roll
/// (degrees, camera axes) with the truncated loss and returns the best start.
pub fn coarse_rotation_search(
    frames: &[PeFrame],
    init: &Se3,
    cfg: &PeConfig,
    yaw_deg: &[f64],
    pitch_deg: &[f64],
    roll_deg: &[f64],
) -> Se3 {
    let t_init = init.translation();
    let mut best = (window_loss(frames, init, &t_init, cfg), *init);
    for &y in yaw_deg {
        for &p in pitch_deg {
            for &r in roll_deg {
                let d =
                    crate::geometry::Perturbation { yaw_deg: y, pitch_deg: p, roll_deg: r, translation_m: [0.0; 3] }
                        .to_se3();
                // Rotate about the camera centre: keep the translation.
                let rotated = Se3::from_parts(d.rotation() * init.rotation(), init.translation());
                let l = window_loss(frames, &rotated, &t_init, cfg);
                if l < best.0 {
                    best = (l, rotated);
                }
            }
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Perturbation;
    use rand::{Rng, SeedableRng};

    // The estimator as it was before the one-pass linearisation (issue 8): a Gauss-Newton
    // system from 3x6 Jacobians at the iterate, then a separate loss pass per candidate.
    fn estimate_two_pass(frames: &[PeFrame], init: &Se3, cfg: &PeConfig) -> PeResult {
        let t_init = init.translation();
        let mut t = *init;
        let loss_initial = window_loss(frames, &t, &t_init, cfg);
        let mut loss = loss_initial;
        let mut mu = 1e-3;
        let mut buf = Vec::new();
        let mut iterations = 0;
        let cap = cfg.truncate_m.map_or(f64::INFINITY, |v| f64::from(v * v));
        for _ in 0..cfg.max_iterations {
            iterations += 1;
            let mut h = Matrix6::<f64>::zeros();
            let mut g = Vector6::<f64>::zeros();
            let mut used = 0usize;
            for f in frames {
                points_in_view(&f.lidar, &t, &f.camera, cfg.max_depth_m, &mut buf);
                if buf.is_empty() {
                    continue;
                }
                used += 1;
                let mut add = |p: &[f32; 3], q: &[f32; 3], w: f64| {
                    let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                    let e = p - Vector3::new(f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
                    if e.norm_squared() > cap {
                        return;
                    }
                    // d(exp(ξ) p)/dξ at 0 = [I | -[p]x].
                    let mut j = nalgebra::Matrix3x6::<f64>::zeros();
                    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
                    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&p)));
                    h += w * j.transpose() * j;
                    g += w * j.transpose() * e;
                };
                let wf = cfg.alpha / buf.len() as f64;
                for p in &buf {
                    let nn = f.cloud.nearest(p);
                    add(p, &f.cloud.points[nn], wf);
                }
                let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&buf) else { continue };
                let wb = cfg.beta / f.cloud.points.len() as f64;
                for q in &f.cloud.points {
                    let nn = tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute().item as usize;
                    add(&buf[nn], q, wb);
                }
            }
            if used == 0 {
                break;
            }
            let n = used as f64;
            h /= n;
            g /= n;
            // Translation prior λ|t - t0|²: t' = t + v + ω x t, so J = [I | -[t]x].
            let tt = t.translation();
            let mut jp = nalgebra::Matrix3x6::<f64>::zeros();
            jp.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
            jp.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&tt)));
            h += cfg.translation_prior * jp.transpose() * jp;
            g += cfg.translation_prior * jp.transpose() * (tt - t_init);
            // Levenberg-Marquardt: damp, accept only a decrease.
            let mut accepted = false;
            for _ in 0..8 {
                let mut damped = h;
                for k in 0..6 {
                    damped[(k, k)] += mu * h[(k, k)].max(1e-9);
                }
                let Some(xi) = damped.lu().solve(&(-g)) else { break };
                let candidate = apply_left(&xi, &t);
                let l = window_loss(frames, &candidate, &t_init, cfg);
                if l < loss {
                    let small = xi.norm() < 1e-7;
                    t = candidate;
                    loss = l;
                    mu = (mu * 0.3).max(1e-7);
                    accepted = true;
                    if small {
                        return PeResult {
                            camera_from_lidar: t,
                            loss_initial,
                            loss_final: loss,
                            iterations,
                            passes: 0,
                        };
                    }
                    break;
                }
                mu *= 10.0;
            }
            if !accepted {
                break;
            }
        }
        PeResult { camera_from_lidar: t, loss_initial, loss_final: loss, iterations, passes: 0 }
    }

    /// Three frames of a box-shaped scene: LiDAR points on the walls and floor, Q the same
    /// surfaces sampled elsewhere (in the camera frame at the truth).
    fn frames(truth: &Se3, seed: u64) -> Vec<PeFrame> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let camera = PinholeCamera::new(640, 240, 300.0, 300.0, 320.0, 120.0);
        (0..3)
            .map(|k| {
                let mut surface = |n: usize| -> Vec<[f32; 3]> {
                    (0..n)
                        .map(|i| {
                            let (a, b): (f32, f32) = (rng.gen_range(-1.0..1.0), rng.gen_range(0.0..1.0));
                            match i % 3 {
                                0 => [-4.0 - k as f32, 2.0 * a, 5.0 + 20.0 * b],
                                1 => [4.0 * a, 1.6, 5.0 + 20.0 * b],
                                _ => [6.0 * a, -2.0 + 3.0 * b, 25.0 + 0.5 * k as f32],
                            }
                        })
                        .collect()
                };
                let q = surface(3000);
                let inv = truth.inverse();
                let lidar = surface(4000)
                    .into_iter()
                    .map(|p| {
                        let v = inv.transform_point(&Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])));
                        PointXYZI::new(v.x as f32, v.y as f32, v.z as f32, 0.0)
                    })
                    .collect();
                let cloud = CameraCloud::new(q).unwrap();
                let normals = vec![[0.0; 3]; cloud.points.len()];
                PeFrame { lidar, cloud, camera, normals }
            })
            .collect()
    }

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

    /// Differential: the one-pass estimator takes the same steps as the two-pass one (catches
    /// a sign or block error in the closed-form normal equations, or a loss that differs from
    /// [`window_loss`]).
    #[test]
    fn one_pass_estimator_matches_the_two_pass_reference() {
        let truth =
            Perturbation { yaw_deg: 1.0, pitch_deg: -2.0, roll_deg: 0.5, translation_m: [0.1, -0.2, 0.05] }.to_se3();
        for (seed, prior) in [(1u64, 0.0), (2, 1.0)] {
            let fr = frames(&truth, seed);
            let init = Perturbation { yaw_deg: 2.0, pitch_deg: 1.0, roll_deg: -1.0, translation_m: [0.2, 0.1, -0.1] }
                .to_se3()
                * truth;
            // All correspondences and the old stopping rule: the two must take the same steps.
            let cfg = PeConfig {
                truncate_m: Some(1.0),
                translation_prior: prior,
                max_iterations: 12,
                max_correspondences: 0,
                step_tolerance: 0.0,
                // The reference is the plain point-to-point estimator.
                point_to_plane: false,
                extrapolate: false,
                loss_tolerance: 0.0,
                ..Default::default()
            };
            let a = estimate(&fr, &init, &cfg);
            let b = estimate_two_pass(&fr, &init, &cfg);
            assert_eq!(a.iterations, b.iterations, "seed {seed}");
            assert!((a.loss_initial - b.loss_initial).abs() < 1e-9 * b.loss_initial.max(1.0), "seed {seed}");
            assert!((a.loss_final - b.loss_final).abs() < 1e-7 * b.loss_final.max(1.0), "seed {seed}: {a:?} {b:?}");
            let d = a.camera_from_lidar.inverse() * b.camera_from_lidar;
            assert!(d.translation().norm() < 1e-6 && d.rotation().angle() < 1e-7, "seed {seed}: {a:?} vs {b:?}");
            assert!(a.loss_final < a.loss_initial);
            // Frames on two threads: the same steps (sums in another order).
            let c = estimate(&fr, &init, &PeConfig { threads: 2, ..cfg });
            assert_eq!(a.iterations, c.iterations, "seed {seed}");
            let d = a.camera_from_lidar.inverse() * c.camera_from_lidar;
            assert!(d.translation().norm() < 1e-9 && d.rotation().angle() < 1e-9, "seed {seed}: {a:?} vs {c:?}");
            // Per-frame refinements on two threads: the same estimates in the same order.
            let one = per_frame_estimates(&fr, &a.camera_from_lidar, &cfg);
            let two = per_frame_estimates(&fr, &a.camera_from_lidar, &PeConfig { threads: 2, ..cfg });
            assert_eq!(one.len(), fr.len());
            assert_eq!(one, two, "seed {seed}");
        }
    }
}
