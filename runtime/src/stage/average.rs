//! `dstcalib average`: depth/cloud + lidar/scan + camera/image -> calib/extrinsic.

use super::*;
use dstcalib::checkpoint::{AverageCheckpoint, StoredPose};
use dstcalib::sb::Pathway;
use dstcalib::stages::{state_name, LearnedEstimate, Published, WindowPublisher, WindowState};
use ipc_schemas::{LearnedHeader, PathEstimates};

#[derive(Debug, Args)]
pub struct AverageArgs {
    #[command(flatten)]
    pub common: Common,
    /// The initial extrinsic file (camera_from_lidar, 12 or 16 numbers or a result JSON); a checkpoint in the run folder takes precedence.
    #[arg(long)]
    pub init: PathBuf,
    /// Frames per window; each window publishes a result.
    #[arg(long, default_value_t = 30)]
    pub window: usize,
    /// The result file (JSON, replaced atomically after every window).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Search a rotation grid by the Chamfer loss before the estimator, in every window (weak:
    /// 18.6° -> 17.3° in `eval`; `calibrate --coarse` and `eval --coarse` run the MI search,
    /// which the stream does not have yet).
    #[arg(long)]
    pub coarse_search: bool,
    /// Publish a new translation on one window's evidence (as `calibrate` does) instead of
    /// waiting for the next window to confirm it.
    #[arg(long)]
    pub single_window_translation: bool,
    /// Take translations from the Chamfer estimator only, published on the per-frame edge vote
    /// and the next window's confirmation (from 0.2-0.5 m off this seldom publishes one). By
    /// default each window runs two six-degree-of-freedom MI searches and
    /// the translation is the median of the last windows' best ones once they agree
    /// (`dstcalib::stages::translation_consensus`).
    #[arg(long)]
    pub no_mi_translation: bool,
    /// Threads of the window solver's pose estimator (over the window's frames; the solver
    /// runs 10 nicer than its process, so extra threads only take what the sensor-rate stages leave).
    #[arg(long, default_value_t = 1)]
    pub pe_threads: usize,
    /// The checkpoint (JSON, replaced atomically after every window): read at start, so that a
    /// restarted stage (or pipeline) goes on from its last window instead of --init. One that
    /// is corrupt, from another rig or another release is set aside and reported.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// How a window is solved: `pe` (the pose estimator alone), `sb-star` (the average of the
    /// learned module's per-frame estimates, from the infer stage's `learned/frame`) or
    /// `pe-sb-star` (the pose estimator from SB*'s estimate with L_eva' pulling towards it, the
    /// two paths held to each other). A learned window with fewer than two learned estimates
    /// is solved by the pose estimator alone.
    #[arg(long, default_value = "pe", value_parser = parse_stream_pathway)]
    pub pathway: Pathway,
    /// The learned module the infer stage runs (its name, for the reports); setting it with
    /// `--pathway pe` reports SB* beside the estimator's result without publishing it.
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, value_name = "PATH|shipped")]
    pub sb_model: Option<String>,
    /// SB*: the fraction of per-frame estimates kept for the average (docs/method.md §8's x).
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, default_value_t = dstcalib::sb::SbOptions::default().keep_fraction)]
    pub sb_keep: f64,
    /// PE+SB*: weight of the L_eva' prior (squared; 1° counts as 0.1 m).
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, default_value_t = dstcalib::sb::SbOptions::default().prior_weight)]
    pub sb_prior: f64,
    /// PE+SB*: the share of that weight on SB*'s translation (0: the prior pulls on the
    /// rotation only).
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, default_value_t = dstcalib::sb::SbOptions::default().prior_translation)]
    pub sb_prior_translation: f64,
}

fn parse_stream_pathway(s: &str) -> Result<Pathway, String> {
    Pathway::parse(s, &crate::args::STREAM_PATHWAYS)
}

/// How much nicer than its process the window solver runs: the solve is background work, the
/// sensor-rate stages (ingest, depth, refine, infer, and this stage's own intake loop) must keep
/// the LiDAR's rate on a small machine (2 cores here: with the solver at the same priority the
/// frame age at this stage rose from 25.7 to 34.9 ms p50 once solves became frequent).
const SOLVER_NICER_BY: i32 = 10;

/// Lowers the solver thread's priority; failure only costs priority: logged, not fatal.
fn lower_this_threads_priority(by: i32) {
    if let Err(e) = crate::sys::lower_this_threads_priority(by) {
        tracing::warn!("could not lower the solver thread's priority: {e}");
    }
}

pub fn average(a: &AverageArgs) -> Result<()> {
    let init = read_init(&a.init)?;
    let resumed = match &a.checkpoint {
        Some(path) => match AverageCheckpoint::load(path, &a.common.rig) {
            Ok(c) => c,
            Err(e) => {
                tracing::error!("{e}");
                None
            }
        },
        None => None,
    };
    let current = resumed.as_ref().map_or(init, |c| c.current.se3());
    let candidate = resumed.as_ref().and_then(|c| c.translation_candidate).map(nalgebra::Vector3::from);
    let mi_history: Vec<nalgebra::Vector3<f64>> =
        resumed.as_ref().map_or(Vec::new(), |c| c.mi_translations.iter().map(|&t| t.into()).collect());
    let mut opts = CalibrateOptions::default();
    opts.pe.threads = a.pe_threads.max(1);
    if !(a.sb_keep > 0.0 && a.sb_keep <= 1.0) {
        bail!("--sb-keep {}: expected a fraction in (0, 1]", a.sb_keep);
    }
    if a.pathway.is_learned() && a.sb_model.is_none() {
        bail!("--pathway {} needs --sb-model (the module the infer stage runs)", a.pathway);
    }
    let config = WindowConfig {
        chamfer_grid: a.coarse_search,
        confirm_translation: !a.single_window_translation,
        mi_translation: !a.no_mi_translation,
        pathway: a.pathway,
        sb: dstcalib::sb::SbOptions {
            keep_fraction: a.sb_keep,
            prior_weight: a.sb_prior,
            prior_translation: a.sb_prior_translation,
            ..Default::default()
        },
        ..opts.window_config(a.window)
    };
    let module = a.sb_model.clone();
    // Frames are collected here (the stage's `push`: the zero-copy samples are read in place
    // and only the estimator's subsample and the check data are kept); a full window is
    // solved on its own thread, so this loop keeps beating, counting and answering SIGTERM
    // while a solve takes tens of seconds.
    let mut collector = AverageStage::new(config, current, format!("ipc:{}", a.common.rig), "ipc".into());
    let (jobs, job_rx) = crossbeam_channel::bounded::<dstcalib::stages::Window>(1);
    let (report_tx, reports) = crossbeam_channel::bounded::<Solved>(1);
    let rig = a.common.rig.clone();
    let solver = std::thread::Builder::new().name("solve".into()).spawn(move || {
        lower_this_threads_priority(SOLVER_NICER_BY);
        let mut stage = AverageStage::new(config, current, format!("ipc:{rig}"), "ipc".into());
        stage.module = module;
        stage.set_translation_candidate(candidate);
        stage.set_mi_history(mi_history);
        for w in job_rx {
            let t0 = Instant::now();
            stage.put_window(w);
            let report = stage.solve();
            let solved = Solved {
                report,
                secs: t0.elapsed().as_secs_f64(),
                current: stage.current,
                candidate: stage.translation_candidate(),
                mi_history: stage.mi_history().iter().map(|t| [t.x, t.y, t.z]).collect(),
            };
            if report_tx.send(solved).is_err() {
                break;
            }
        }
    })?;
    let mut solving = false;
    let node = IpcNode::for_process(&a.common.prefix, StageName::Average.as_str(), &a.common.rig)?;
    let mut status = Status::new(&a.common, StageName::Average)?;
    let clouds = node.subscriber::<CloudHeader, PointXYZI>(Stream::Cloud, 0)?;
    let scans = node.subscriber::<ScanHeader, PointXYZI>(Stream::Scan, 0)?;
    let images = node.subscriber::<ImageHeader, u8>(Stream::Image, 0)?;
    let publisher = node.value_publisher::<Extrinsic>(Stream::Extrinsic)?;
    let learned_on = a.sb_model.is_some();
    let learned = learned_on.then(|| node.subscriber::<LearnedHeader, u8>(Stream::Learned, 1)).transpose()?;
    let paths = learned_on.then(|| node.value_publisher::<PathEstimates>(Stream::Paths)).transpose()?;
    let mut pending_learned = Pending::<LearnedHeader, u8>::new();
    let mut pending_scans = Pending::<ScanHeader, PointXYZI>::new();
    let mut pending_images = Pending::<ImageHeader, u8>::new();
    let mut queue: heapless::Deque<Slice<CloudHeader, PointXYZI>, PENDING_FRAMES> = heapless::Deque::new();
    let mut results = Results {
        publisher: &publisher,
        paths: paths.as_ref(),
        out: a.out.as_deref(),
        checkpoint: a.checkpoint.as_deref(),
        rig: &a.common.rig,
        policy: WindowPublisher::new(init),
    };
    if let Some(c) = &resumed {
        results.resume(c, &mut status)?;
    }
    let mut listeners = vec![&clouds.listener, &scans.listener, &images.listener];
    listeners.extend(learned.as_ref().map(|l| &l.listener));
    run_stage(&mut status, Wakeups::on(listeners), |status| {
        if let Some(l) = &learned {
            receive_pending(l, status, |h, n| h.validate(n), &mut pending_learned)?;
        }
        receive_pending(&scans, status, |h, n| h.validate(n), &mut pending_scans)?;
        receive_pending(&images, status, |h, n| h.validate(n), &mut pending_images)?;
        receive_all(&clouds, status, |h, n| h.validate(n), |s| push_newest(&mut queue, s))?;
        while let Some(c) = queue.pop_front() {
            let h = *c.user_header();
            let (Some(scan), Some(img)) = (pending_scans.find(|s| s.seq, h.seq), pending_images.find(|s| s.seq, h.seq))
            else {
                status.reject(&Reject::Unusable(format!("scan or image {} no longer held for its cloud", h.seq)));
                continue;
            };
            let ih = *img.user_header();
            let cam = match camera_of_image(&ih) {
                Ok(c) => c,
                Err(e) => {
                    status.reject(&e);
                    continue;
                }
            };
            let why = reason_text(&h.reason);
            // The module's estimate for this frame (published by infer just before its cloud).
            let learned_why;
            let learned_frame = match (learned_on, pending_learned.find(|s| s.seq, h.seq)) {
                (false, _) => None,
                (true, None) => {
                    learned_why = format!("no learned estimate for frame {}", h.seq);
                    Some(Err(learned_why.as_str()))
                }
                (true, Some(l)) => {
                    let lh = *l.user_header();
                    if lh.status == STATUS_OK {
                        Some(Ok(learned_estimate(&lh)))
                    } else {
                        learned_why = reason_text(&lh.reason);
                        Some(Err(learned_why.as_str()))
                    }
                }
            };
            let input = AverageInput {
                seq: h.seq,
                points_in_view: h.points_in_view as usize,
                heldout_abs_rel: h.heldout_abs_rel,
                cloud: if h.status == STATUS_OK { Ok(c.payload()) } else { Err(why.as_str()) },
                points: scan.payload(),
                image: image_view(&ih, img.payload()),
                camera: &cam,
                learned: learned_frame,
            };
            let done = if solving {
                // The previous window is still being solved: this frame would join a window
                // that starts before its result is fed back (counted, as a newest-wins skip).
                status.stats.skipped += 1;
                None
            } else {
                process_push(&mut collector, status, input)
            };
            pending_scans.drop_older(|s| s.seq, h.seq);
            pending_images.drop_older(|s| s.seq, h.seq);
            pending_learned.drop_older(|s| s.seq, h.seq);
            if done.is_some() {
                jobs.send(collector.take_window()).map_err(|_| anyhow::anyhow!("the solver thread died"))?;
                solving = true;
            }
        }
        match reports.try_recv() {
            Ok(solved) => {
                solving = false;
                results.publish(solved, status)?;
            }
            // The solver panicked: exit (non-zero) so that the supervisor restarts the stage,
            // instead of beating on without ever publishing again.
            Err(crossbeam_channel::TryRecvError::Disconnected) => bail!("the window solver thread died (see above)"),
            Err(crossbeam_channel::TryRecvError::Empty) => {}
        }
        Ok(Flow::Continue)
    })?;
    // SIGTERM during a solve: the supervisor's grace period lets it finish and be published.
    if solving {
        match reports.recv_timeout(Duration::from_secs(25)) {
            Ok(solved) => results.publish(solved, &mut status)?,
            Err(_) => {
                // Still solving: leave it (the process exit ends the thread).
                tracing::warn!("stopping with a window solve unfinished; its result is dropped");
                status.beat(true);
                return Ok(());
            }
        }
    }
    drop(jobs);
    if solver.join().is_err() {
        bail!("the window solver thread panicked");
    }
    status.beat(true);
    Ok(())
}

/// Where window results go: `calib/extrinsic` (the last converged estimate when a window did
/// not converge) and the report file.
struct Results<'a> {
    publisher: &'a dstcalib_ipc::ValuePublisher<Extrinsic>,
    /// `calib/paths`, with a learned module upstream.
    paths: Option<&'a dstcalib_ipc::ValuePublisher<PathEstimates>>,
    out: Option<&'a std::path::Path>,
    checkpoint: Option<&'a std::path::Path>,
    rig: &'a str,
    /// What each window makes of the published estimate (the same policy as the threaded
    /// pipeline's).
    policy: WindowPublisher,
}

impl Results<'_> {
    /// Goes on from a checkpoint: its window count and last converged estimate, which is
    /// published again (same seq and stamp: the supervisor knows it) so that refine, infer and
    /// a restarted supervisor start from it.
    fn resume(&mut self, c: &AverageCheckpoint, status: &mut Status) -> Result<()> {
        let recent = c.recent_converged.iter().map(|p| p.se3()).collect();
        let last = c.last_converged.map(|p| p.se3());
        self.policy = WindowPublisher::resume(self.policy.init(), c.windows, last, recent);
        // At warn: the operator reading this log must see that --init was not used.
        tracing::warn!("resumed from the checkpoint after window {} (--init not used)", c.windows);
        let Some(t) = last else { return Ok(()) };
        let v = t.translation();
        let mut e = Extrinsic {
            state: STATE_CONVERGED,
            seq: c.windows,
            stamp_ns: c.published_stamp_ns,
            quaternion_wxyz: t.quaternion_wxyz(),
            translation_m: [v.x, v.y, v.z],
            ..Default::default()
        };
        set_reason(&mut e.reason, &format!("resumed from the checkpoint after window {}", c.windows));
        self.publisher.publish(e)?;
        status.stats.sent += 1;
        Ok(())
    }

    /// Publishes one solved window (its solve time counted as busy), then checkpoints.
    fn publish(&mut self, solved: Solved, status: &mut Status) -> Result<()> {
        let Solved { report, secs, current, candidate, mi_history } = solved;
        status.stats.busy_s += secs;
        let published_window = self.policy.publish(&report);
        let Published { window, state, estimate: published, ref reason } = published_window;
        let v = published.translation();
        let s = &report.spread;
        let mut e = Extrinsic {
            state: match state {
                WindowState::Converged | WindowState::Inconclusive => STATE_CONVERGED,
                WindowState::Degraded => STATE_DEGRADED,
                WindowState::Refused => STATE_REFUSED,
            },
            seq: window,
            stamp_ns: crate::sys::monotonic_ns(),
            quaternion_wxyz: published.quaternion_wxyz(),
            translation_m: [v.x, v.y, v.z],
            spread_rotation_deg: s.rotation_xyz_deg(),
            spread_translation_m: s.translation_xyz_m(),
            frames_used: report.frames_used as u32,
            frames_skipped: report.frames_skipped as u32,
            ..Default::default()
        };
        set_reason(&mut e.reason, reason);
        self.publisher.publish(e)?;
        status.stats.sent += 1;
        if let (Some(p), Some(l)) = (self.paths, &report.learned) {
            let mut m = path_estimates(window, e.stamp_ns, &report, l);
            let at = dstcalib::stages::learned_evaluation_point(&report, &published_window);
            let t = at.translation();
            m.evaluate_at_quaternion_wxyz = at.quaternion_wxyz();
            m.evaluate_at_translation_m = [t.x, t.y, t.z];
            p.publish(m)?;
        }
        if let Some(path) = self.checkpoint {
            let mut c =
                AverageCheckpoint::new(self.rig, window, &current, self.policy.last_converged().as_ref(), e.stamp_ns);
            c.translation_candidate = candidate.map(|t| [t.x, t.y, t.z]);
            c.mi_translations = mi_history;
            c.recent_converged = self.policy.recent().iter().map(StoredPose::of).collect();
            // A full disk or a read-only folder: logged, the stage goes on (the next window
            // tries again); the old checkpoint stays whole.
            if let Err(err) = c.save(path) {
                tracing::warn!("{err}");
            }
        }
        if let Some(path) = self.out {
            // The published state and reason beside the window's own verdict: an inconclusive
            // window's report says "not published", the wire says the estimate stands.
            let json = serde_json::json!({
                "window": window,
                "state": state_name(state),
                "published_reason": reason,
                "report": report,
            });
            if let Err(err) = crate::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes()) {
                tracing::warn!("the window report was not written: {err:#}");
            }
        }
        tracing::info!(window, state = state_name(state), verdict = ?report.verdict, "{reason}");
        status.beat(true);
        Ok(())
    }
}

/// The learned estimate a `learned/frame` header carries (validated).
fn learned_estimate(h: &LearnedHeader) -> LearnedEstimate {
    let pose = |q: [f64; 4], t: [f64; 3]| Se3::from_quaternion_wxyz(q, t.into());
    LearnedEstimate {
        at: pose(h.at_quaternion_wxyz, h.at_translation_m),
        estimate: pose(h.quaternion_wxyz, h.translation_m),
        score: h.score,
        seconds: h.inference_ms * 1e-3,
    }
}

/// The `calib/paths` message of window `window`.
fn path_estimates(
    window: u64,
    stamp_ns: i64,
    report: &dstcalib::calibrate::CalibrationReport,
    l: &dstcalib::report::LearnedReport,
) -> PathEstimates {
    use ipc_schemas::{PATHS_AGREE, PATHS_DISAGREE, PATHS_NOT_COMPARED, PATH_PE, PATH_PE_SB_STAR, PATH_SB_STAR};
    let code = |p: &str| match p {
        "sb-star" => PATH_SB_STAR,
        "pe-sb-star" => PATH_PE_SB_STAR,
        _ => PATH_PE,
    };
    let mut m = PathEstimates {
        pathway: code(l.pathway.as_str()),
        seq: window,
        stamp_ns,
        published: code(&l.published),
        frames_estimated: l.frames_estimated as u32,
        frames_refused: l.frames_refused as u32,
        sb_ms_per_frame: if l.sb_ms_per_frame.is_finite() { l.sb_ms_per_frame } else { 0.0 },
        ..Default::default()
    };
    if let Some(sb) = &l.sb_star {
        m.sb_star_valid = 1;
        m.sb_star_quaternion_wxyz = sb.quaternion_wxyz;
        m.sb_star_translation_m = sb.translation_m;
        m.sb_star_spread_rotation_deg = l.sb_star_spread.rotation_xyz_deg();
        m.sb_star_spread_translation_m = l.sb_star_spread.translation_xyz_m();
    }
    if let Some(g) = &l.geometric {
        m.geometric_valid = 1;
        m.geometric_quaternion_wxyz = g.quaternion_wxyz;
        m.geometric_translation_m = g.translation_m;
        m.geometric_spread_rotation_deg = report.spread.rotation_xyz_deg();
        m.geometric_spread_translation_m = report.spread.translation_xyz_m();
    }
    if let Some(d) = &l.disagreement {
        m.disagreement_rotation_deg = d.rotation_xyz_deg();
        m.disagreement_translation_m = d.translation_xyz_m();
    }
    m.agreement = match (&l.allowed, report.verdict) {
        (None, _) => PATHS_NOT_COMPARED,
        (Some(_), dstcalib::pose::Verdict::PathsDisagree) => PATHS_DISAGREE,
        (Some(_), _) => PATHS_AGREE,
    };
    set_reason(&mut m.reason, &l.why);
    m
}

/// A solved window: the report, its solve time in seconds, and the solver's state after it.
struct Solved {
    report: dstcalib::calibrate::CalibrationReport,
    secs: f64,
    current: Se3,
    candidate: Option<nalgebra::Vector3<f64>>,
    mi_history: Vec<[f64; 3]>,
}

/// Adds a frame to the collecting window (timed; a reject is counted and logged); Some when
/// the window is full.
fn process_push(stage: &mut AverageStage, status: &mut Status, input: AverageInput<'_>) -> Option<()> {
    let t0 = Instant::now();
    let r = stage.push(input);
    status.stats.busy_s += t0.elapsed().as_secs_f64();
    if let Err(e) = r {
        status.reject(&e);
    }
    (stage.pending() >= stage.config.frames.max(1)).then_some(())
}
