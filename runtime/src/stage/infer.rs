//! `dstcalib infer`: depth/metric -> depth/cloud; with a learned module (`--sb-model`), also
//! lidar/scan + calib/extrinsic -> learned/frame (the module's estimate for every frame at the
//! currently published extrinsic).

use super::*;
use crate::status_file::LearnedStatus;
use ipc_schemas::LearnedHeader;

#[derive(Debug, Args)]
pub struct InferArgs {
    #[command(flatten)]
    pub common: Common,
    /// The learned evaluation module to run on every frame: an ONNX file exported by
    /// models/trainer, or `shipped` (the module inside the binary). Without it the stage
    /// publishes the camera depth cloud only.
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, value_name = "PATH|shipped")]
    pub sb_model: Option<String>,
    /// The initial camera_from_lidar (a file `calibrate --init file:` reads): where the module
    /// evaluates frames until the average stage publishes an estimate. Needed with --sb-model.
    #[arg(long, requires = "sb_model")]
    pub init: Option<PathBuf>,
    /// Rounds of SB per frame (render again at the corrected extrinsic, correct again); each
    /// costs one more network run. The stream iterates across windows anyway: every window's
    /// published estimate is where the next frames are evaluated.
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=8))]
    pub sb_iterations: u64,
    /// Which of those rounds move the translation: every, first or last.
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, value_enum, default_value_t = dstcalib::sb::SbOptions::default().translation)]
    pub sb_translation: dstcalib::sb::SbTranslation,
}

/// The module named by `--sb-model` (`shipped` or a file), loaded and checked.
pub fn load_module(name: &str) -> Result<dstcalib::sb::EvalModule> {
    let path = (name != crate::args::SHIPPED_MODULE).then(|| std::path::Path::new(name));
    if let Some(p) = path {
        if !p.is_file() {
            bail!(
                "--sb-model {}: no such file (give an ONNX file exported by models/trainer, or `shipped`)",
                p.display()
            );
        }
    }
    dstcalib::sb::EvalModule::load_or_shipped(path)
        .with_context(|| format!("the learned module {name} is refused (--pathway pe calibrates without it)"))
}

pub fn infer(a: &InferArgs) -> Result<()> {
    let config = CalibrateOptions::default().infer_config();
    let mut stage = match &a.sb_model {
        Some(name) => {
            let sb = dstcalib::sb::SbOptions {
                iterations: a.sb_iterations as usize,
                translation: a.sb_translation,
                ..Default::default()
            };
            InferStage::with_module(config, load_module(name)?, &sb)
        }
        None => InferStage::new(config),
    };
    let mut current = CurrentExtrinsic::new(match &a.init {
        Some(p) => read_init(p)?,
        None if a.sb_model.is_some() => bail!("--sb-model needs --init (where frames are evaluated at first)"),
        None => Se3::identity(),
    });
    let node = IpcNode::for_process(&a.common.prefix, StageName::Infer.as_str(), &a.common.rig)?;
    let mut status = Status::new(&a.common, StageName::Infer)?;
    if let Some(m) = stage.module() {
        let module = a.sb_model.clone().unwrap_or_else(|| m.path.display().to_string());
        status.learned = Some((LearnedStatus { module, ..Default::default() }, heapless::HistoryBuffer::new()));
    }
    let learned_on = stage.module().is_some();
    let metrics = node.subscriber::<DepthHeader, f32>(Stream::MetricDepth, 0)?;
    // The scan and the estimate only matter to the module.
    let scans = learned_on.then(|| node.subscriber::<ScanHeader, PointXYZI>(Stream::Scan, 0)).transpose()?;
    let estimates = learned_on.then(|| node.value_subscriber::<Extrinsic>(Stream::Extrinsic)).transpose()?;
    // Where the average stage says the next frames are evaluated (SB*'s passes across windows).
    let paths = learned_on.then(|| node.value_subscriber::<ipc_schemas::PathEstimates>(Stream::Paths)).transpose()?;
    let learned_out = learned_on.then(|| node.publisher::<LearnedHeader, u8>(Stream::Learned, 1)).transpose()?;
    let mut out: Option<dstcalib_ipc::SlicePublisher<CloudHeader, PointXYZI>> = None;
    let mut pending_scans = Pending::<ScanHeader, PointXYZI>::new();
    let mut queue: heapless::Deque<Slice<DepthHeader, f32>, PENDING_FRAMES> = heapless::Deque::new();
    let mut listeners = vec![&metrics.listener];
    listeners.extend(scans.as_ref().map(|s| &s.listener));
    listeners.extend(estimates.as_ref().map(|e| &e.listener));
    listeners.extend(paths.as_ref().map(|p| &p.listener));
    run_stage(&mut status, Wakeups::on(listeners), |status| {
        if let Some(estimates) = &estimates {
            current.update(estimates, status)?;
        }
        // Where the average stage evaluates the next frames (after calib/extrinsic: the same
        // window publishes both, the extrinsic first).
        if let Some(p) = paths.as_ref().map(|p| p.latest()).transpose()?.flatten() {
            match p.validate() {
                Ok(()) => {
                    current.pose =
                        Se3::from_quaternion_wxyz(p.evaluate_at_quaternion_wxyz, p.evaluate_at_translation_m.into())
                }
                Err(err) => status.reject(&Reject::BadInput(format!("calib/paths: {err}"))),
            }
        }
        if let Some(scans) = &scans {
            receive_pending(scans, status, |h, n| h.validate(n), &mut pending_scans)?;
        }
        receive_all(&metrics, status, |h, n| h.validate(n, DEPTH_METRIC), |s| push_newest(&mut queue, s))?;
        while let Some(m) = queue.pop_front() {
            let h = *m.user_header();
            let cam = match camera_of_depth(&h) {
                Ok(c) => c,
                Err(e) => {
                    status.reject(&e);
                    continue;
                }
            };
            let why = reason_text(&h.reason);
            let metres = if h.status == STATUS_OK { Ok(m.payload()) } else { Err(why.as_str()) };
            // With the module, the frame's scan: one that expired leaves the frame without a
            // learned estimate (counted as refused), never without its cloud.
            let scan = pending_scans.find(|s| s.seq, h.seq);
            let have_scan = scan.is_some();
            let done = process(
                &mut stage,
                status,
                InferInput {
                    seq: h.seq,
                    camera: &cam,
                    metres,
                    points_in_view: h.points_in_view as usize,
                    heldout_abs_rel: h.heldout_abs_rel,
                    scan: scan.map_or(&[][..], |s| s.payload()),
                    at: current.pose,
                },
            );
            pending_scans.drop_older(|s| s.seq, h.seq);
            let Some(c) = done else { continue };
            if let (Some(publisher), Some(l)) = (&learned_out, &c.learned) {
                let l = match (have_scan, l) {
                    (false, _) => Err(format!("no scan {} held for the learned module (it expired)", h.seq)),
                    (true, l) => l.clone(),
                };
                let mut header = LearnedHeader {
                    seq: h.seq,
                    stamp_ns: h.stamp_ns,
                    extrinsic_seq: current.seq,
                    ..Default::default()
                };
                let (ls, ms) = status.learned.as_mut().expect("set with the module");
                match &l {
                    Ok(e) => {
                        let (at, t) = (e.at.translation(), e.estimate.translation());
                        header.at_quaternion_wxyz = e.at.quaternion_wxyz();
                        header.at_translation_m = [at.x, at.y, at.z];
                        header.quaternion_wxyz = e.estimate.quaternion_wxyz();
                        header.translation_m = [t.x, t.y, t.z];
                        header.score = e.score;
                        header.inference_ms = e.seconds * 1e3;
                        ls.frames_corrected += 1;
                        ms.write((e.seconds * 1e3) as f32);
                    }
                    Err(why) => {
                        header.status = STATUS_UNUSABLE;
                        set_reason(&mut header.reason, why);
                        ls.frames_refused += 1;
                        ls.last_refusal = Some(why.clone());
                    }
                }
                // Before the cloud: the average stage finds it when the cloud arrives.
                publisher.publish(0, |hd, _| *hd = header)?;
            }
            let n = c.cloud.as_ref().map_or(0, Vec::len);
            // Q takes every q_stride-th pixel in both directions: size the service for that.
            let q = stage.config.q_stride.max(1) as u32;
            let cap = (cam.width.div_ceil(q) * cam.height.div_ceil(q)) as usize;
            node.publisher_in(&mut out, Stream::Cloud, cap)?.publish(n, |hd, o| {
                let mut header = CloudHeader {
                    seq: h.seq,
                    stamp_ns: h.stamp_ns,
                    point_count: n as u32,
                    status: if c.cloud.is_ok() { STATUS_OK } else { STATUS_UNUSABLE },
                    points_in_view: c.points_in_view as u32,
                    heldout_abs_rel: c.heldout_abs_rel,
                    ..Default::default()
                };
                if let Err(why) = &c.cloud {
                    set_reason(&mut header.reason, why);
                }
                *hd = header;
                if let Ok(q) = &c.cloud {
                    o.extend_from_slice(q);
                }
            })?;
            status.stats.sent += 1;
        }
        Ok(Flow::Continue)
    })
}
