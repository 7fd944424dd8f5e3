//! The self-supervised pose estimator (docs/method.md §7): one extrinsic for a window of frames
//! minimising `L_CD` (+ a translation prior towards the initial guess), by Gauss-Newton /
//! Levenberg-Marquardt on se(3) with nearest-neighbour correspondences (kiddo) recomputed
//! every iteration, in both directions. Optional truncation of far correspondences and a
//! coarse rotation search for large initial errors.

use super::chamfer::{chamfer, points_in_view, CameraCloud};
use super::normals::grid_normals;
use crate::geometry::{PinholeCamera, Se3};
use crate::pose::chamfer::PointTree;
use ipc_schemas::PointXYZI;
use kiddo::SquaredEuclidean;
use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};
use sums::{NormalSums, PlaneSums};

mod sums;

/// One frame of the window: LiDAR points (LiDAR frame) and the camera depth cloud Q.
#[derive(Clone)]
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
    /// translation 3.7 cm off; BENCHMARKS.md).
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
    /// Damped retries of a rejected step (Levenberg-Marquardt: each one is a pass) before the
    /// estimator gives up.
    pub max_attempts: usize,
    /// [`PeConfig::max_attempts`] of each frame's own refinement. 4: a frame already near its
    /// optimum (it starts from the window's result) spent up to 12 passes on 3 iterations with
    /// 8. `eval --source synth:kitti-left,seed=1 --depth simulated:good --init-range 5,0.5
    /// --double --trials 16 --window 10 --seed 10`: mean 1.034° / 0.322 m with 8 and with 3,
    /// 1.044° / 0.364 m with 2; `bench`'s window: the kept estimates' spread 0.454° with 8 and
    /// 4, 0.518° with 3 (over the 0.5° limit), per-frame refinements 264 -> 205 ms.
    pub frame_attempts: usize,
    /// L_eva' (docs/method.md §7): a pull towards the evaluation module's estimate (PE+SB*).
    pub eva_prior: Option<EvaPrior>,
}

/// The evaluation module's estimate as a prior of the pose estimator: weight (a |ω|)² +
/// translation_weight |t - t_eva|² with ω = log(R R_evaᵀ) in degrees and a = 0.1 (1° ~ 0.1 m),
/// docs/method.md §7's L_eva' squared so Gauss-Newton sees it (the paper's is the plain norms, one
/// weight for both: translation_weight = weight).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvaPrior {
    pub target: Se3,
    pub weight: f64,
    pub translation_weight: f64,
}

/// Metres per radian of the L_eva' prior: a = 0.1 per degree.
const EVA_M_PER_RAD: f64 = 0.1 * 180.0 / std::f64::consts::PI;

impl EvaPrior {
    /// The prior's loss at `t`.
    pub fn loss(&self, t: &Se3) -> f64 {
        let w = (t.rotation() * self.target.rotation().inverse()).scaled_axis();
        self.weight * (EVA_M_PER_RAD * w.norm()).powi(2)
            + self.translation_weight * (t.translation() - self.target.translation()).norm_squared()
    }

    /// Its Gauss-Newton terms at `t` under a left update (v, ω): the translation part as
    /// [`translation_prior_terms`], the rotation residual log(exp(ω) R R_evaᵀ) ≈ r0 + ω.
    fn terms(&self, t: &Se3) -> (Matrix6<f64>, Vector6<f64>) {
        let (mut h, mut g) = translation_prior_terms(t, &self.target.translation(), self.translation_weight);
        let r0 = (t.rotation() * self.target.rotation().inverse()).scaled_axis();
        let k = self.weight * EVA_M_PER_RAD * EVA_M_PER_RAD;
        for i in 0..3 {
            h[(3 + i, 3 + i)] += k;
            g[3 + i] += k * r0[i];
        }
        (h, g)
    }
}

fn eva_loss(cfg: &PeConfig, t: &Se3) -> f64 {
    cfg.eva_prior.map_or(0.0, |p| p.loss(t))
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
            max_attempts: 8,
            frame_attempts: 4,
            eva_prior: None,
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
    total / used as f64 + cfg.translation_prior * (t.translation() - t_init).norm_squared() + eva_loss(cfg, t)
}

struct Linearised {
    loss: f64,
    h: Matrix6<f64>,
    g: Vector6<f64>,
    used: usize,
    /// Each frame's own terms at this pose.
    each: Vec<Option<FrameTerms>>,
}

/// One frame's Chamfer terms at a pose: its loss and Gauss-Newton system (before the window
/// mean and the priors), None where no LiDAR point is in view.
#[derive(Debug, Clone, Copy)]
struct FrameTerms {
    loss: f64,
    h: Matrix6<f64>,
    g: Vector6<f64>,
}

/// Chamfer sums of a run of frames: (loss total, h, g, frames used), and each frame's own
/// terms (what its refinement in [`per_frame_estimates`] starts from at this pose).
fn frames_terms(
    frames: &[PeFrame],
    t: &Se3,
    cfg: &PeConfig,
    buf: &mut Vec<[f32; 3]>,
    each: &mut Vec<Option<FrameTerms>>,
) -> (f64, Matrix6<f64>, Vector6<f64>, usize) {
    let cap32 = cfg.truncate_m.map_or(f32::INFINITY, |v| v * v);
    let mut h = Matrix6::<f64>::zeros();
    let mut g = Vector6::<f64>::zeros();
    let mut total = 0.0;
    let mut used = 0usize;
    for f in frames {
        points_in_view(&f.lidar, t, &f.camera, cfg.max_depth_m, buf);
        let Some(tree) = (!buf.is_empty()).then(|| PointTree::new_from_slice(buf).ok()).flatten() else {
            each.push(None);
            continue;
        };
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
        let mut one = FrameTerms { loss: wf * fwd_loss + wb * bwd_loss, h: Matrix6::zeros(), g: Vector6::zeros() };
        fwd.add_to(wf, &mut one.h, &mut one.g);
        bwd.add_to(wb, &mut one.h, &mut one.g);
        one.h += plane.h;
        one.g += plane.g;
        total += one.loss;
        h += one.h;
        g += one.g;
        each.push(Some(one));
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
    let mut each = Vec::with_capacity(frames.len());
    let (total, h, g, used) = if threads == 1 {
        frames_terms(frames, t, cfg, buf, &mut each)
    } else {
        on_threads(frames, threads, |_, run| {
            let mut each = Vec::with_capacity(run.len());
            let sums = frames_terms(run, t, cfg, &mut Vec::new(), &mut each);
            (sums, each)
        })
        .into_iter()
        .fold((0.0, Matrix6::zeros(), Vector6::zeros(), 0), |acc, (x, e)| {
            each.extend(e);
            (acc.0 + x.0, acc.1 + x.1, acc.2 + x.2, acc.3 + x.3)
        })
    };
    with_priors((total, h, g, used), t, t_init, cfg, each)
}

/// The window's mean Chamfer terms (the sums of [`frames_terms`]) plus the translation prior
/// and L_eva' at `t`.
fn with_priors(
    (total, mut h, mut g, used): (f64, Matrix6<f64>, Vector6<f64>, usize),
    t: &Se3,
    t_init: &Vector3<f64>,
    cfg: &PeConfig,
    each: Vec<Option<FrameTerms>>,
) -> Linearised {
    if used == 0 {
        return Linearised { loss: f64::INFINITY, h, g, used, each };
    }
    let n = used as f64;
    h /= n;
    g /= n;
    let (mut hp, mut gp) = translation_prior_terms(t, t_init, cfg.translation_prior);
    if let Some(p) = &cfg.eva_prior {
        let (he, ge) = p.terms(t);
        hp += he;
        gp += ge;
    }
    let loss = total / n + cfg.translation_prior * (t.translation() - t_init).norm_squared() + eva_loss(cfg, t);
    Linearised { loss, h: h + hp, g: g + gp, used, each }
}

/// The Gauss-Newton terms (H, g) of the translation prior λ|t - t0|² at `t`: t' = t + v +
/// ω x t under a left update, so J = [I | -[t]x].
fn translation_prior_terms(t: &Se3, t_init: &Vector3<f64>, lambda: f64) -> (Matrix6<f64>, Vector6<f64>) {
    let tt = t.translation();
    let mut jp = nalgebra::Matrix3x6::<f64>::zeros();
    jp.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
    jp.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&tt)));
    (lambda * jp.transpose() * jp, lambda * jp.transpose() * (tt - t_init))
}

/// Minimises the window loss from `init` by Levenberg-Marquardt. One pass over the window's
/// correspondences per tried step: the pass that scores a candidate also linearises there, so
/// an accepted step needs no second pass. The losses in the result are on the estimator's
/// correspondence sample ([`PeConfig::max_correspondences`]); [`window_loss`] uses all.
pub fn estimate(frames: &[PeFrame], init: &Se3, cfg: &PeConfig) -> PeResult {
    estimate_from(frames, init, cfg, None).0
}

/// The window estimate and the per-frame refinements from its result
/// ([`per_frame_estimates`]): the same results as calling the two one after the other, with
/// one pass over the window fewer (each frame's refinement starts from its terms of the
/// window's last pass, at the same pose).
pub fn estimate_window(frames: &[PeFrame], init: &Se3, cfg: &PeConfig) -> (PeResult, Vec<super::FrameEstimate>) {
    let (window, at) = estimate_from(frames, init, cfg, None);
    let estimates = per_frame_from(frames, &window.camera_from_lidar, cfg, Some(&at.each));
    (window, estimates)
}

/// [`estimate`] from `start`, the linearisation at `init` when the caller has it; also returns
/// the linearisation at the result.
fn estimate_from(frames: &[PeFrame], init: &Se3, cfg: &PeConfig, start: Option<Linearised>) -> (PeResult, Linearised) {
    let t_init = init.translation();
    let mut t = *init;
    let mut buf = Vec::new();
    let (mut at, mut passes) = match start {
        Some(at) => (at, 0),
        None => (linearise(frames, &t, &t_init, cfg, &mut buf), 1),
    };
    let loss_initial = at.loss;
    let mut mu = 1e-3;
    let mut iterations = 0;
    // The last accepted step and the extrapolation factor (see `PeConfig::extrapolate`).
    let mut prev: Option<Vector6<f64>> = None;
    let mut boost = 2.0f64;
    let done = |t: Se3, at: Linearised, iterations, passes| {
        (PeResult { camera_from_lidar: t, loss_initial, loss_final: at.loss, iterations, passes }, at)
    };
    for _ in 0..cfg.max_iterations {
        iterations += 1;
        if at.used == 0 {
            break;
        }
        let (h, g) = (at.h, at.g);
        // Levenberg-Marquardt: damp, accept only a decrease.
        let mut accepted = false;
        for attempt in 0..cfg.max_attempts.max(1) {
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
                    return done(t, at, iterations, passes);
                }
                break;
            }
            // Rejected, but by less than the tolerance: the loss is flat here (at its minimum, a
            // damped retry would only repeat that; at the optimum 8 retries were 8 wasted passes).
            if next.loss - at.loss < cfg.loss_tolerance * at.loss {
                return done(t, at, iterations, passes);
            }
            prev = None;
            mu *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    done(t, at, iterations, passes)
}

/// `work(offset, run)` on contiguous runs of the window's frames (they are independent), one
/// scoped thread per run; the results in frame order.
fn on_threads<T: Send>(frames: &[PeFrame], threads: usize, work: impl Fn(usize, &[PeFrame]) -> T + Sync) -> Vec<T> {
    let chunk = frames.len().div_ceil(threads.max(1)).max(1);
    let work = &work;
    std::thread::scope(|s| {
        let handles: Vec<_> =
            frames.chunks(chunk).enumerate().map(|(k, run)| s.spawn(move || work(k * chunk, run))).collect();
        handles.into_iter().map(|j| j.join().expect("a pose-estimator thread panicked")).collect()
    })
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
/// scored by exp(-L_CD) at its result: what the top-x averaging of docs/method.md §8 takes. L_CD is
/// the loss the frame's estimator ended at (the Chamfer loss of [`PeConfig`]: point-to-plane
/// when set, on the correspondence sample; the translation prior taken out), so no extra pass
/// scores it. A frame whose refined pose sees no LiDAR point gives none.
pub fn per_frame_estimates(frames: &[PeFrame], from: &Se3, cfg: &PeConfig) -> Vec<super::FrameEstimate> {
    per_frame_from(frames, from, cfg, None)
}

/// [`per_frame_estimates`], each frame's refinement starting from its terms at `from` where
/// given (`each[i]` for `frames[i]`).
fn per_frame_from(
    frames: &[PeFrame],
    from: &Se3,
    cfg: &PeConfig,
    each: Option<&[Option<FrameTerms>]>,
) -> Vec<super::FrameEstimate> {
    let threads = cfg.threads.clamp(1, frames.len().max(1));
    if threads > 1 {
        // Concatenated in frame order: the same estimates as on one thread.
        let one = PeConfig { threads: 1, ..*cfg };
        return on_threads(frames, threads, |at, run| {
            per_frame_from(run, from, &one, each.map(|e| &e[at..at + run.len()]))
        })
        .into_iter()
        .flatten()
        .collect();
    }
    let per_frame = PeConfig { max_iterations: cfg.frame_iterations, max_attempts: cfg.frame_attempts, ..*cfg };
    let t_init = from.translation();
    frames
        .iter()
        .enumerate()
        .filter_map(|(i, f)| {
            // The frame's linearisation at `from`, as `linearise` over this frame alone gives it.
            let start = each.map(|e| match e[i] {
                Some(one) => with_priors((one.loss, one.h, one.g, 1), from, &t_init, &per_frame, vec![Some(one)]),
                None => {
                    with_priors((0.0, Matrix6::zeros(), Vector6::zeros(), 0), from, &t_init, &per_frame, vec![None])
                }
            });
            let r = estimate_from(std::slice::from_ref(f), from, &per_frame, start).0;
            let prior = cfg.translation_prior * (r.camera_from_lidar.translation() - from.translation()).norm_squared()
                + eva_loss(cfg, &r.camera_from_lidar);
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
mod tests;
