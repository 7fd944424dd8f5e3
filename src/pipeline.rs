//! The stages on threads joined by bounded crossbeam channels (ARCHITECTURE.md,
//! `--single-process`): ingest -> depth -> refine -> infer -> average, with the published
//! estimate ([`WindowPublisher`], the same policy as the `average` process's) fed back to
//! refine as the current extrinsic. The same stage structs run sequentially in
//! [`crate::calibrate::calibrate`] and as processes over iceoryx2.

use crate::calibrate::{CalibrateOptions, CalibrationReport, SensorFrame};
use crate::dar::DarConfig;
use crate::depth::{DepthSource, RelativeDepth};
use crate::geometry::Se3;
use crate::sources::Source;
use crate::stages::{
    AverageStage, DepthStage, FrameCloud, InferInput, InferStage, MetricDepth, Published, RefineInput, RefineStage,
    WindowPublisher,
};
use crate::transport::{channel, drive, drive_then, Outbox, Policy, StageStats};
use std::sync::{Arc, Mutex};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PipelineConfig {
    /// Frames per window; each window ends in a result.
    pub window_frames: usize,
    pub policy: Policy,
    /// Queue length between stages.
    pub capacity: usize,
    /// Decide each window as the streaming average stage does (`WindowConfig::streaming`: the
    /// translation from the MI consensus over windows) instead of as `calibrate` does.
    pub streaming: bool,
    /// Lockstep: ingest sends a frame only once the previous one is through the average
    /// stage (and its window, if it completed one, solved and fed back), so that which frames
    /// make a window and which extrinsic refines them do not depend on timing (`ingest
    /// --lockstep` does the same over iceoryx2).
    pub lockstep: bool,
}

/// The learned path of a threaded run: the module the infer stage runs on every frame at the
/// current estimate, and how the average stage solves its windows with it.
pub struct LearnedPath {
    pub module: crate::sb::EvalModule,
    pub pathway: crate::sb::Pathway,
    pub sb: crate::sb::SbOptions,
}

/// How long a lockstep ingest waits for a frame to come through before it goes on.
const LOCKSTEP_WAIT: std::time::Duration = std::time::Duration::from_secs(120);

/// What a threaded run produced.
pub struct PipelineRun {
    /// One report per window, in order.
    pub reports: Vec<CalibrationReport>,
    /// What each window published (the stream's estimate after it), in order.
    pub published: Vec<Published>,
    /// Per stage, ingest first.
    pub stages: Vec<StageStats>,
}

/// Runs the pipeline over `frames` of `source` from `init`, with the learned path when given;
/// `on_report` sees each window's result as it is published.
#[allow(clippy::too_many_arguments)]
pub fn run_threads(
    source: &dyn Source,
    frames: &[usize],
    init: &Se3,
    depth: DepthSource,
    opts: &CalibrateOptions,
    cfg: &PipelineConfig,
    learned: Option<LearnedPath>,
    mut on_report: impl FnMut(&CalibrationReport) + Send,
) -> anyhow::Result<PipelineRun> {
    let reference = frames.iter().find_map(|&i| source.frame(i).ok().and_then(|f| f.reference));
    let current = Arc::new(Mutex::new(*init));
    let (cap, policy) = (cfg.capacity, cfg.policy);
    let (mut to_depth, mut depth_in) = channel::<Arc<SensorFrame>>(cap, policy);
    let (mut to_refine, mut refine_in) = channel::<(Arc<SensorFrame>, RelativeDepth)>(cap, policy);
    let (mut to_infer, mut infer_in) = channel::<(Arc<SensorFrame>, MetricDepth)>(cap, policy);
    let (mut to_average, mut average_in) = channel::<(Arc<SensorFrame>, FrameCloud)>(cap, policy);
    // Results are never dropped.
    let (mut to_main, results) = channel::<(CalibrationReport, Published)>(16, Policy::Lossless);
    let mut policy = WindowPublisher::new(*init);
    let depth_id = depth.id();
    let mut depth_stage = DepthStage::new(depth);
    let mut refine = RefineStage::new(DarConfig::default());
    let mut window = opts.window_config(cfg.window_frames);
    if cfg.streaming {
        window = window.streaming();
    }
    let mut module_name = None;
    let mut infer = match learned {
        Some(l) => {
            (window.pathway, window.sb) = (l.pathway, l.sb);
            module_name = Some(l.module.path.display().to_string());
            InferStage::with_module(opts.infer_config(), l.module, &l.sb)
        }
        None => InferStage::new(opts.infer_config()),
    };
    let mut avg = AverageStage::new(window, *init, source.describe(), depth_id);
    avg.module = module_name;
    avg.reference = reference.map(|r| r.camera_from_lidar);
    let feedback = current.clone();
    // Where the learned module evaluates frames (`learned_evaluation_point`).
    let evaluate_at = Arc::new(Mutex::new(*init));
    let at_infer = evaluate_at.clone();
    // Lockstep: the average stage acknowledges every frame it has handled.
    let (ack_tx, ack_rx) = crossbeam_channel::bounded::<()>(frames.len().max(1));
    let lockstep = cfg.lockstep;
    std::thread::scope(|s| {
        let ingest = s.spawn(move || {
            let mut stats = StageStats { name: "ingest".into(), ..Default::default() };
            for &i in frames {
                match SensorFrame::load(source, i) {
                    Ok(f) => {
                        stats.received += 1;
                        if !to_depth.send(Arc::new(f)) {
                            break;
                        }
                        stats.sent += 1;
                        // A frame a stage before average rejects is never acknowledged.
                        if lockstep && ack_rx.recv_timeout(LOCKSTEP_WAIT).is_err() {
                            stats
                                .last_rejects
                                .push(format!("frame {i}: lockstep: not through within {LOCKSTEP_WAIT:?}"));
                        }
                    }
                    Err(e) => {
                        stats.rejected += 1;
                        tracing::warn!(frame = i, "{e:#}");
                        stats.last_rejects.push(format!("frame {i}: {e:#}"));
                    }
                }
            }
            stats.dropped = to_depth.dropped();
            stats
        });
        let depth = s.spawn(move || {
            drive(&mut depth_stage, &mut depth_in, &mut to_refine, |f| f.depth_input(), |f, rel| (f, rel))
        });
        let refine = s.spawn(move || {
            drive(
                &mut refine,
                &mut refine_in,
                &mut to_infer,
                |(f, rel)| RefineInput {
                    seq: f.seq,
                    points: &f.points,
                    camera: &f.camera,
                    relative: &rel.values,
                    camera_from_lidar: *current.lock().expect("extrinsic lock"),
                },
                |(f, _), metric| (f, metric),
            )
        });
        let infer = s.spawn(move || {
            drive(
                &mut infer,
                &mut infer_in,
                &mut to_average,
                |(f, metric)| InferInput::of(metric, &f.camera, &f.points, *at_infer.lock().expect("extrinsic lock")),
                |(f, _), cloud| (f, cloud),
            )
        });
        let average = s.spawn(move || {
            drive_then(
                &mut avg,
                &mut average_in,
                &mut to_main,
                |(f, cloud)| f.average_input(cloud),
                |_, report| {
                    let published = policy.publish(&report);
                    if published.has_estimate() {
                        *feedback.lock().expect("extrinsic lock") = published.estimate;
                    }
                    *evaluate_at.lock().expect("extrinsic lock") =
                        crate::stages::learned_evaluation_point(&report, &published);
                    (report, published)
                },
                || {
                    if lockstep {
                        let _ = ack_tx.try_send(());
                    }
                },
            )
        });
        let (mut reports, mut published) = (Vec::new(), Vec::new());
        let mut results = results;
        while let Some((r, p)) = crate::transport::Inbox::recv(&mut results) {
            on_report(&r);
            reports.push(r);
            published.push(p);
        }
        let mut stages = Vec::new();
        for h in [ingest, depth, refine, infer, average] {
            stages.push(h.join().map_err(|_| anyhow::anyhow!("a pipeline stage thread panicked"))?);
        }
        Ok(PipelineRun { reports, published, stages })
    })
}
