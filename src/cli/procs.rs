//! The stage processes `dstcalib ingest|depth|refine|infer|average` over iceoryx2: each
//! sleeps on a WaitSet, takes the newest data (counting what it skips), pairs frames by
//! `seq` with the samples it holds back (`heapless` deques, no copies), runs the same stage
//! struct as `calibrate` and the threaded pipeline, and writes its counters to
//! `<status-dir>/<stage>.json` every second (the heartbeat `run` and `status` read).

use super::DepthArgs;
use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::calibrate::{CalibrateOptions, SensorFrame};
use dstcalib::geometry::{PinholeCamera, Se3};
use dstcalib::pose::Verdict;
use dstcalib::stages::{
    AverageInput, AverageStage, DepthInput, DepthStage, InferInput, InferStage, RefineInput, RefineStage, Reject,
    RgbView, Stage,
};
use dstcalib::synth::SyntheticTruth;
use dstcalib::transport::ipc::{IpcNode, SliceSubscriber};
use dstcalib::transport::StageStats;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::WaitSetRunResult;
use ipc_schemas::{
    reason_text, set_reason, CloudHeader, DepthHeader, Extrinsic, ImageHeader, PointXYZI, ScanHeader, Stream,
    DEPTH_METRIC, DEPTH_RELATIVE, DEPTH_TRUTH, ENCODING_RGB8, PENDING_FRAMES, SCHEMA_VERSION, STATE_CONVERGED,
    STATE_DEGRADED, STATE_REFUSED, STATUS_OK, STATUS_UNUSABLE,
};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// What every stage process takes.
#[derive(Debug, Clone, Args)]
pub struct Common {
    /// iceoryx2 prefix: isolates this pipeline's shared memory from every other user.
    #[arg(long, default_value = "dstcalib_")]
    pub prefix: String,
    /// Rig name in the service names `dstcalib/<rig>/<stream>`.
    #[arg(long, default_value = "default")]
    pub rig: String,
    /// Where the stage writes `<stage>.json` (counters, heartbeat) every second.
    #[arg(long)]
    pub status_dir: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct IngestArgs {
    #[command(flatten)]
    pub common: Common,
    /// The recording or synthetic rig to play (see `dstcalib --help` for specs).
    #[arg(long)]
    pub source: String,
    #[arg(long)]
    pub camera: Option<String>,
    /// Frames per second (LiDAR rate).
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Play the first N frames (default: all).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Start again at the first frame after the last (soak runs, `run`).
    #[arg(long)]
    pub r#loop: bool,
    /// Also publish the exact depth (`sim/depth`) for the simulated monocular depth.
    #[arg(long)]
    pub truth: bool,
}

#[derive(Debug, Args)]
pub struct DepthStageArgs {
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub depth: DepthArgs,
    /// Seed of the simulated monocular depth.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, Args)]
pub struct RefineArgs {
    #[command(flatten)]
    pub common: Common,
    /// The initial camera_from_lidar (a file `calibrate --init file:` reads), until the
    /// average stage publishes an estimate.
    #[arg(long)]
    pub init: PathBuf,
}

#[derive(Debug, Args)]
pub struct InferArgs {
    #[command(flatten)]
    pub common: Common,
}

#[derive(Debug, Args)]
pub struct AverageArgs {
    #[command(flatten)]
    pub common: Common,
    #[arg(long)]
    pub init: PathBuf,
    /// Frames per window; each window publishes a result.
    #[arg(long, default_value_t = 30)]
    pub window: usize,
    /// The result file (JSON, replaced atomically after every window).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Search a rotation grid before the estimator in the first window.
    #[arg(long)]
    pub coarse_search: bool,
}

/// The sequence number of a header (frames are paired and gaps counted by it).
trait HasSeq {
    fn seq(&self) -> u64;
}

macro_rules! has_seq {
    ($($t:ty),*) => { $(impl HasSeq for $t { fn seq(&self) -> u64 { self.seq } })* };
}
has_seq!(ScanHeader, ImageHeader, DepthHeader, CloudHeader);

/// Counters and the heartbeat file.
struct Status {
    stats: StageStats,
    /// The last seq seen per input stream, for counting samples overwritten in the queue
    /// before this stage took them (`StageStats::lost`).
    last_seq: std::collections::HashMap<Stream, u64>,
    path: Option<PathBuf>,
    last: Instant,
    started: Instant,
}

impl Status {
    fn new(common: &Common, name: &str) -> Result<Self> {
        let path = match &common.status_dir {
            Some(d) => {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
                Some(d.join(format!("{name}.json")))
            }
            None => None,
        };
        let now = Instant::now();
        let mut s = Self {
            stats: StageStats { name: name.into(), ..Default::default() },
            last_seq: std::collections::HashMap::new(),
            path,
            last: now - Duration::from_secs(10),
            started: now,
        };
        s.beat(true);
        Ok(s)
    }

    /// Notes a sample's seq: a jump forward counts the samples in between as lost (the
    /// subscriber queue overflowed while the stage was busy); a jump back (a replay
    /// restarting, a restarted publisher) starts over.
    fn saw(&mut self, stream: Stream, seq: u64) {
        if let Some(last) = self.last_seq.insert(stream, seq) {
            if seq > last + 1 {
                self.stats.lost += seq - last - 1;
            }
        }
    }

    fn reject(&mut self, e: &Reject) {
        match e {
            Reject::BadInput(_) => self.stats.rejected += 1,
            Reject::Unusable(_) | Reject::Failed(_) => self.stats.failed += 1,
        }
        tracing::warn!(stage = %self.stats.name, "{e}");
        if self.stats.last_rejects.len() == 8 {
            self.stats.last_rejects.remove(0);
        }
        self.stats.last_rejects.push(e.to_string());
    }

    /// Writes the status file if a second has passed (or `force`).
    fn beat(&mut self, force: bool) {
        if !force && self.last.elapsed() < Duration::from_secs(1) {
            return;
        }
        self.last = Instant::now();
        if let Some(p) = &self.path {
            let v = serde_json::json!({
                "stage": self.stats,
                "pid": std::process::id(),
                "uptime_s": self.started.elapsed().as_secs_f64(),
                "heartbeat_ns": super::bench::monotonic_ns(),
            });
            if let Err(e) = super::write_atomic(p, v.to_string().as_bytes()) {
                tracing::warn!("status file {}: {e:#}", p.display());
            }
        }
    }
}

fn waitset() -> Result<WaitSet<ipc::Service>> {
    WaitSetBuilder::new().create::<ipc::Service>().map_err(|e| anyhow::anyhow!("creating the WaitSet: {e:?}"))
}

/// Sleeps until a listener fires or a second passes; false on SIGINT/SIGTERM.
fn wait(ws: &WaitSet<ipc::Service>) -> Result<bool> {
    match ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, Duration::from_secs(1)) {
        Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => Ok(false),
        Ok(_) => Ok(true),
        Err(e) => bail!("WaitSet: {e:?}"),
    }
}

type Slice<H, T> = Sample<ipc::Service, [T], H>;

/// Held-back samples of one stream, oldest first, matched by `seq`.
struct Pending<H: std::fmt::Debug + ZeroCopySend + 'static, T: std::fmt::Debug + ZeroCopySend + 'static> {
    q: heapless::Deque<Slice<H, T>, PENDING_FRAMES>,
    expired: u64,
}

impl<H, T> Pending<H, T>
where
    H: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static,
    T: std::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn new() -> Self {
        Self { q: heapless::Deque::new(), expired: 0 }
    }

    fn push(&mut self, s: Slice<H, T>) {
        if self.q.is_full() {
            self.q.pop_front();
            self.expired += 1;
        }
        let _ = self.q.push_back(s);
    }

    fn find(&self, seq: impl Fn(&H) -> u64, want: u64) -> Option<&Slice<H, T>> {
        self.q.iter().find(|s| seq(s.user_header()) == want)
    }

    /// Whether a sample of `want` may still arrive (it is newer than everything held).
    fn may_arrive(&self, seq: impl Fn(&H) -> u64, want: u64) -> bool {
        self.q.back().is_none_or(|s| seq(s.user_header()) < want)
    }

    /// Drops what is older than `seq` (frames that can no longer pair).
    fn drop_older(&mut self, seq: impl Fn(&H) -> u64, want: u64) {
        while self.q.front().is_some_and(|s| seq(s.user_header()) < want) {
            self.q.pop_front();
        }
    }
}

/// Receives everything queued on `sub`; a header that fails validation is counted and dropped.
/// `keep` returns true when taking the sample made it drop an older one unseen (a skip).
fn receive_all<H, T>(
    sub: &SliceSubscriber<H, T>,
    status: &mut Status,
    validate: impl Fn(&H, usize) -> Result<(), ipc_schemas::HeaderError>,
    mut keep: impl FnMut(Slice<H, T>) -> bool,
) -> Result<()>
where
    H: std::fmt::Debug + ZeroCopySend + Default + Copy + HasSeq + 'static,
    T: std::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    sub.drain_events();
    while let Some(s) = sub.receive()? {
        status.stats.received += 1;
        match validate(s.user_header(), s.payload().len()) {
            Ok(()) => {
                status.saw(sub.stream, s.user_header().seq());
                if keep(s) {
                    status.stats.skipped += 1;
                }
            }
            Err(e) => status.reject(&Reject::BadInput(format!("{}: {e}", sub.stream.name()))),
        }
    }
    Ok(())
}

/// Runs one input through `stage`, timing it; a reject is counted and logged (None).
fn process<S: Stage>(stage: &mut S, status: &mut Status, input: S::In<'_>) -> Option<S::Out> {
    let t0 = Instant::now();
    let result = stage.process(input);
    status.stats.busy_s += t0.elapsed().as_secs_f64();
    match result {
        Ok(out) => out,
        Err(e) => {
            status.reject(&e);
            None
        }
    }
}

/// A depth-stream header for a map seen through `cam`.
fn depth_header(seq: u64, stamp_ns: i64, cam: &PinholeCamera, kind: u32) -> DepthHeader {
    DepthHeader {
        seq,
        stamp_ns,
        width: cam.width,
        height: cam.height,
        kind,
        fx: cam.fx,
        fy: cam.fy,
        cx: cam.cx,
        cy: cam.cy,
        ..Default::default()
    }
}

fn camera_of_image(h: &ImageHeader) -> Result<PinholeCamera, Reject> {
    if h.distortion.iter().any(|&d| d != 0.0) {
        return Err(Reject::BadInput(
            "camera/image carries distortion: publish undistorted images (distortion all zero)".into(),
        ));
    }
    if h.stride != 3 * h.width {
        return Err(Reject::BadInput(format!("image rows are padded (stride {} for width {})", h.stride, h.width)));
    }
    let cam = PinholeCamera::new(h.width, h.height, h.fx, h.fy, h.cx, h.cy);
    cam.validate().map_err(|e| Reject::BadInput(format!("camera/image intrinsics: {e}")))?;
    Ok(cam)
}

fn camera_of_depth(h: &DepthHeader) -> Result<PinholeCamera, Reject> {
    let cam = PinholeCamera::new(h.width, h.height, h.fx, h.fy, h.cx, h.cy);
    cam.validate().map_err(|e| Reject::BadInput(format!("depth intrinsics: {e}")))?;
    Ok(cam)
}

fn image_view<'a>(h: &ImageHeader, payload: &'a [u8]) -> RgbView<'a> {
    RgbView::from_raw(h.width, h.height, payload).expect("validated: stride * height bytes with stride = 3 * width")
}

pub fn read_init(path: &std::path::Path) -> Result<Se3> {
    dstcalib::extrinsic_file::read_extrinsic(path).context("--init")
}

fn extrinsic_se3(e: &Extrinsic) -> Se3 {
    Se3::from_quaternion_wxyz(e.quaternion_wxyz, nalgebra::Vector3::from(e.translation_m))
}

// ---------------------------------------------------------------------------------------

pub fn ingest(a: &IngestArgs) -> Result<()> {
    let source = dstcalib::sources::open_source(&a.source, a.camera.as_deref())?;
    let n = a.frames.unwrap_or(source.len()).min(source.len());
    if n == 0 {
        bail!("{} has no frames", source.describe());
    }
    let node = IpcNode::for_process(&a.common.prefix, "ingest", &a.common.rig)?;
    let mut status = Status::new(&a.common, "ingest")?;
    let first = SensorFrame::load(source.as_ref(), 0)?;
    let (w, h) = (first.camera.width as usize, first.camera.height as usize);
    let max_points = (first.points.len() * 2).clamp(1, ipc_schemas::MAX_SCAN_POINTS);
    let scans = node.publisher::<ScanHeader, PointXYZI>(Stream::Scan, max_points)?;
    let images = node.publisher::<ImageHeader, u8>(Stream::Image, 3 * w * h)?;
    let truths = if a.truth { Some(node.publisher::<DepthHeader, f32>(Stream::TruthDepth, 2 * w * h)?) } else { None };
    drop(first);
    let period = Duration::from_secs_f64(1.0 / a.rate_hz.max(0.01));
    let mut next = Instant::now();
    let mut seq = 0u64;
    'play: loop {
        for i in 0..n {
            // The reader decodes (or the world renders) into its own buffers; each is copied
            // once into its loaned sample below: the ingest is where data enters shared memory.
            let f = match SensorFrame::load(source.as_ref(), i) {
                Ok(f) => f,
                Err(e) => {
                    status.reject(&Reject::BadInput(format!("frame {i}: {e:#}")));
                    continue;
                }
            };
            let stamp = super::bench::monotonic_ns();
            let cam = f.camera;
            if f.points.len() > scans.max_slice_len || (cam.width as usize, cam.height as usize) != (w, h) {
                status.reject(&Reject::BadInput(format!(
                    "frame {i}: {} points / {}x{} image exceed the stream's capacity ({} points, {w}x{h})",
                    f.points.len(),
                    cam.width,
                    cam.height,
                    scans.max_slice_len
                )));
                continue;
            }
            if let (Some(tp), Some(t)) = (&truths, &f.truth) {
                tp.publish(2 * w * h, |hd, out| {
                    *hd = depth_header(seq, stamp, &cam, DEPTH_TRUTH);
                    let (d, ids) = out.split_at_mut(w * h);
                    for (o, v) in d.iter_mut().zip(&t.depth_m) {
                        o.write(*v);
                    }
                    for (o, v) in ids.iter_mut().zip(&t.object_id) {
                        o.write(f32::from(*v));
                    }
                })?;
            }
            scans.publish(f.points.len(), |hd, out| {
                *hd = ScanHeader {
                    schema_version: SCHEMA_VERSION,
                    seq,
                    stamp_ns: stamp,
                    point_count: f.points.len() as u32,
                    ..Default::default()
                };
                for (o, p) in out.iter_mut().zip(&f.points) {
                    o.write(*p);
                }
            })?;
            images.publish(3 * w * h, |hd, out| {
                *hd = ImageHeader {
                    schema_version: SCHEMA_VERSION,
                    seq,
                    stamp_ns: stamp,
                    width: cam.width,
                    height: cam.height,
                    stride: 3 * cam.width,
                    encoding: ENCODING_RGB8,
                    fx: cam.fx,
                    fy: cam.fy,
                    cx: cam.cx,
                    cy: cam.cy,
                    distortion: [0.0; 5],
                    ..Default::default()
                };
                for (o, b) in out.iter_mut().zip(f.image.as_raw()) {
                    o.write(*b);
                }
            })?;
            status.stats.sent += 1;
            seq += 1;
            status.beat(false);
            next += period;
            let now = Instant::now();
            if next > now {
                if node.node.wait(next - now).is_err() {
                    break 'play;
                }
            } else {
                // Behind the sensor rate (frame generation is slower than the period).
                next = now;
                if node.node.wait(Duration::ZERO).is_err() {
                    break 'play;
                }
            }
        }
        if !a.r#loop {
            break;
        }
    }
    status.beat(true);
    Ok(())
}

pub fn depth(a: &DepthStageArgs) -> Result<()> {
    let source = a.depth.open(a.seed)?;
    let simulated = matches!(source, dstcalib::depth::DepthSource::Simulated { .. });
    let mut stage = DepthStage::new(source);
    let node = IpcNode::for_process(&a.common.prefix, "depth", &a.common.rig)?;
    let mut status = Status::new(&a.common, "depth")?;
    let images = node.subscriber::<ImageHeader, u8>(Stream::Image, 0)?;
    let truths = if simulated { Some(node.subscriber::<DepthHeader, f32>(Stream::TruthDepth, 0)?) } else { None };
    let mut out: Option<dstcalib::transport::ipc::SlicePublisher<DepthHeader, f32>> = None;
    let ws = waitset()?;
    let _g1 = ws.attach_notification(&images.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _g2 = match &truths {
        Some(t) => Some(ws.attach_notification(&t.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?),
        None => None,
    };
    let mut newest: Option<Slice<ImageHeader, u8>> = None;
    let mut pending_truth = Pending::<DepthHeader, f32>::new();
    while wait(&ws)? {
        if let Some(t) = &truths {
            receive_all(
                t,
                &mut status,
                |h, n| h.validate(n, DEPTH_TRUTH),
                |s| {
                    pending_truth.push(s);
                    false
                },
            )?;
        }
        receive_all(&images, &mut status, |h, n| h.validate(n), |s| newest.replace(s).is_some())?;
        status.beat(false);
        let Some(img) = newest.take() else { continue };
        let h = *img.user_header();
        let cam = match camera_of_image(&h) {
            Ok(c) => c,
            Err(e) => {
                status.reject(&e);
                continue;
            }
        };
        // The simulated depth needs the frame's exact depth (published just before the image).
        let truth = match &truths {
            None => None,
            Some(_) => match pending_truth.find(|t| t.seq, h.seq) {
                // Copied into the struct the simulator takes (this path stands in for a
                // network; a real depth model reads only the image, in place).
                Some(t) => {
                    let n = (t.user_header().width * t.user_header().height) as usize;
                    let p = t.payload();
                    Some(SyntheticTruth {
                        width: t.user_header().width,
                        height: t.user_header().height,
                        depth_m: p[..n].to_vec(),
                        object_id: p[n..].iter().map(|&v| v as u16).collect(),
                    })
                }
                None if pending_truth.may_arrive(|t| t.seq, h.seq) => {
                    newest = Some(img);
                    continue;
                }
                None => {
                    status.reject(&Reject::Unusable(format!("no sim/depth for image {}", h.seq)));
                    continue;
                }
            },
        };
        pending_truth.drop_older(|t| t.seq, h.seq);
        let input = DepthInput {
            seq: h.seq,
            index: h.seq as usize,
            image: image_view(&h, img.payload()),
            truth: truth.as_ref(),
        };
        let Some(rel) = process(&mut stage, &mut status, input) else { continue };
        drop(img);
        let n = rel.values.len();
        if out.as_ref().is_none_or(|p| p.max_slice_len < n) {
            out = Some(node.publisher::<DepthHeader, f32>(Stream::RelativeDepth, n)?);
        }
        out.as_ref().expect("created above").publish(n, |hd, o| {
            *hd = depth_header(h.seq, h.stamp_ns, &cam, DEPTH_RELATIVE);
            // The stage's output, written once into the loan.
            for (d, v) in o.iter_mut().zip(&rel.values) {
                d.write(*v);
            }
        })?;
        status.stats.sent += 1;
    }
    status.beat(true);
    Ok(())
}

pub fn refine(a: &RefineArgs) -> Result<()> {
    let mut current = read_init(&a.init)?;
    let mut extrinsic_seq = 0u64;
    let mut stage = RefineStage::default();
    let node = IpcNode::for_process(&a.common.prefix, "refine", &a.common.rig)?;
    let mut status = Status::new(&a.common, "refine")?;
    let rels = node.subscriber::<DepthHeader, f32>(Stream::RelativeDepth, 0)?;
    let scans = node.subscriber::<ScanHeader, PointXYZI>(Stream::Scan, 0)?;
    let estimates = node.value_subscriber::<Extrinsic>(Stream::Extrinsic)?;
    let mut out: Option<dstcalib::transport::ipc::SlicePublisher<DepthHeader, f32>> = None;
    let ws = waitset()?;
    let _g = [&rels.listener, &scans.listener, &estimates.listener]
        .map(|l| ws.attach_notification(l).map_err(|e| anyhow::anyhow!("{e:?}")))
        .into_iter()
        .collect::<Result<Vec<_>>>()?;
    let mut pending_scans = Pending::<ScanHeader, PointXYZI>::new();
    let mut newest: Option<Slice<DepthHeader, f32>> = None;
    while wait(&ws)? {
        if let Some(e) = estimates.latest()? {
            if e.schema_version == SCHEMA_VERSION && (e.state == STATE_CONVERGED || e.state == STATE_DEGRADED) {
                current = extrinsic_se3(&e);
                extrinsic_seq = e.seq;
            }
        }
        receive_all(
            &scans,
            &mut status,
            |h, n| h.validate(n),
            |s| {
                pending_scans.push(s);
                false
            },
        )?;
        receive_all(&rels, &mut status, |h, n| h.validate(n, DEPTH_RELATIVE), |s| newest.replace(s).is_some())?;
        status.beat(false);
        let Some(rel) = newest.take() else { continue };
        let h = *rel.user_header();
        let Some(scan) = pending_scans.find(|s| s.seq, h.seq) else {
            if pending_scans.may_arrive(|s| s.seq, h.seq) {
                newest = Some(rel);
            } else {
                status.reject(&Reject::Unusable(format!("no scan {} held for its depth (it expired)", h.seq)));
            }
            continue;
        };
        let cam = match camera_of_depth(&h) {
            Ok(c) => c,
            Err(e) => {
                status.reject(&e);
                continue;
            }
        };
        let input = RefineInput {
            seq: h.seq,
            points: scan.payload(),
            camera: &cam,
            relative: rel.payload(),
            camera_from_lidar: current,
        };
        let Some(m) = process(&mut stage, &mut status, input) else { continue };
        pending_scans.drop_older(|s| s.seq, h.seq);
        let n = m.metres.as_ref().map_or(0, Vec::len);
        let cap = (cam.width * cam.height) as usize;
        if out.as_ref().is_none_or(|p| p.max_slice_len < cap) {
            out = Some(node.publisher::<DepthHeader, f32>(Stream::MetricDepth, cap)?);
        }
        out.as_ref().expect("created above").publish(n, |hd, o| {
            let mut header = DepthHeader {
                status: if m.metres.is_ok() { STATUS_OK } else { STATUS_UNUSABLE },
                anchors: m.anchors as u32,
                points_in_view: m.points_in_view as u32,
                heldout_abs_rel: m.heldout_abs_rel,
                extrinsic_seq,
                ..depth_header(h.seq, h.stamp_ns, &cam, DEPTH_METRIC)
            };
            if let Err(why) = &m.metres {
                set_reason(&mut header.reason, why);
            }
            *hd = header;
            if let Ok(v) = &m.metres {
                for (d, x) in o.iter_mut().zip(v) {
                    d.write(*x);
                }
            }
        })?;
        status.stats.sent += 1;
    }
    status.beat(true);
    Ok(())
}

pub fn infer(a: &InferArgs) -> Result<()> {
    let mut stage = InferStage::new(CalibrateOptions::default().infer_config());
    let node = IpcNode::for_process(&a.common.prefix, "infer", &a.common.rig)?;
    let mut status = Status::new(&a.common, "infer")?;
    let metrics = node.subscriber::<DepthHeader, f32>(Stream::MetricDepth, 0)?;
    let mut out: Option<dstcalib::transport::ipc::SlicePublisher<CloudHeader, PointXYZI>> = None;
    let ws = waitset()?;
    let _g = ws.attach_notification(&metrics.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let mut queue: heapless::Deque<Slice<DepthHeader, f32>, PENDING_FRAMES> = heapless::Deque::new();
    while wait(&ws)? {
        receive_all(
            &metrics,
            &mut status,
            |h, n| h.validate(n, DEPTH_METRIC),
            |s| {
                let full = queue.is_full();
                if full {
                    queue.pop_front();
                }
                let _ = queue.push_back(s);
                full
            },
        )?;
        status.beat(false);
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
            let done = process(
                &mut stage,
                &mut status,
                InferInput {
                    seq: h.seq,
                    camera: &cam,
                    metres,
                    points_in_view: h.points_in_view as usize,
                    heldout_abs_rel: h.heldout_abs_rel,
                },
            );
            let Some(c) = done else { continue };
            let n = c.cloud.as_ref().map_or(0, Vec::len);
            // Q takes every q_stride-th pixel in both directions: size the service for that.
            let q = stage.config.q_stride.max(1) as u32;
            let cap = (cam.width.div_ceil(q) * cam.height.div_ceil(q)) as usize;
            if out.as_ref().is_none_or(|p| p.max_slice_len < cap) {
                out = Some(node.publisher::<CloudHeader, PointXYZI>(Stream::Cloud, cap)?);
            }
            out.as_ref().expect("created above").publish(n, |hd, o| {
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
                    for (d, p) in o.iter_mut().zip(q) {
                        d.write(*p);
                    }
                }
            })?;
            status.stats.sent += 1;
        }
    }
    status.beat(true);
    Ok(())
}

pub fn average(a: &AverageArgs) -> Result<()> {
    let init = read_init(&a.init)?;
    let opts = CalibrateOptions { coarse_search: a.coarse_search, ..Default::default() };
    let mut stage =
        AverageStage::new(opts.window_config(a.window), init, format!("ipc:{}", a.common.rig), "ipc".into());
    let node = IpcNode::for_process(&a.common.prefix, "average", &a.common.rig)?;
    let mut status = Status::new(&a.common, "average")?;
    let clouds = node.subscriber::<CloudHeader, PointXYZI>(Stream::Cloud, 0)?;
    let scans = node.subscriber::<ScanHeader, PointXYZI>(Stream::Scan, 0)?;
    let images = node.subscriber::<ImageHeader, u8>(Stream::Image, 0)?;
    let publisher = node.value_publisher::<Extrinsic>(Stream::Extrinsic)?;
    let ws = waitset()?;
    let _g = [&clouds.listener, &scans.listener, &images.listener]
        .map(|l| ws.attach_notification(l).map_err(|e| anyhow::anyhow!("{e:?}")))
        .into_iter()
        .collect::<Result<Vec<_>>>()?;
    let mut pending_scans = Pending::<ScanHeader, PointXYZI>::new();
    let mut pending_images = Pending::<ImageHeader, u8>::new();
    let mut queue: heapless::Deque<Slice<CloudHeader, PointXYZI>, PENDING_FRAMES> = heapless::Deque::new();
    let mut windows = 0u64;
    let mut last_converged: Option<Se3> = None;
    while wait(&ws)? {
        receive_all(
            &scans,
            &mut status,
            |h, n| h.validate(n),
            |s| {
                pending_scans.push(s);
                false
            },
        )?;
        receive_all(
            &images,
            &mut status,
            |h, n| h.validate(n),
            |s| {
                pending_images.push(s);
                false
            },
        )?;
        receive_all(
            &clouds,
            &mut status,
            |h, n| h.validate(n),
            |s| {
                let full = queue.is_full();
                if full {
                    queue.pop_front();
                }
                let _ = queue.push_back(s);
                full
            },
        )?;
        status.beat(false);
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
            let input = AverageInput {
                seq: h.seq,
                points_in_view: h.points_in_view as usize,
                heldout_abs_rel: h.heldout_abs_rel,
                cloud: if h.status == STATUS_OK { Ok(c.payload()) } else { Err(why.as_str()) },
                points: scan.payload(),
                image: image_view(&ih, img.payload()),
                camera: &cam,
            };
            let done = process(&mut stage, &mut status, input);
            pending_scans.drop_older(|s| s.seq, h.seq);
            pending_images.drop_older(|s| s.seq, h.seq);
            let Some(report) = done else { continue };
            windows += 1;
            let converged = report.verdict == Verdict::Converged;
            if converged {
                last_converged = Some(report.final_se3);
            }
            let published = if converged { report.final_se3 } else { last_converged.unwrap_or(init) };
            let v = published.translation();
            let s = &report.spread;
            let mut e = Extrinsic {
                state: match (converged, last_converged.is_some()) {
                    (true, _) => STATE_CONVERGED,
                    (false, true) => STATE_DEGRADED,
                    (false, false) => STATE_REFUSED,
                },
                seq: windows,
                stamp_ns: super::bench::monotonic_ns(),
                quaternion_wxyz: published.quaternion_wxyz(),
                translation_m: [v.x, v.y, v.z],
                spread_rotation_deg: [s.roll_deg, s.pitch_deg, s.yaw_deg],
                spread_translation_m: [s.x_m, s.y_m, s.z_m],
                frames_used: report.frames_used as u32,
                frames_skipped: report.frames_skipped as u32,
                ..Default::default()
            };
            set_reason(&mut e.reason, &report.reason);
            publisher.publish(e)?;
            status.stats.sent += 1;
            if let Some(path) = &a.out {
                let json = serde_json::json!({ "window": windows, "report": report });
                super::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())?;
            }
            tracing::info!(window = windows, verdict = ?report.verdict, "{}", report.reason);
        }
    }
    status.beat(true);
    Ok(())
}
