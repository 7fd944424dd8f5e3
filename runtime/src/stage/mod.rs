//! The stage processes `dstcalib ingest|depth|refine|infer|average` over iceoryx2: each
//! sleeps on a WaitSet, takes the newest data (counting what it skips), pairs frames by
//! `seq` with the samples it holds back (`heapless` deques, no copies), runs the same stage
//! struct as `calibrate` and the threaded pipeline, and writes its counters to
//! `<status-dir>/<stage>.json` every second (the heartbeat `run` and `status` read). One
//! file per stage; this one holds what they share and the stages' command lines.

use crate::args::DepthArgs;
use crate::stage_name::StageName;
use crate::status_file::{AgePercentiles, StatusFile};
use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::calibrate::{CalibrateOptions, SensorFrame};
use dstcalib::geometry::{PinholeCamera, Se3};
use dstcalib::stages::{
    AverageInput, AverageStage, DepthInput, DepthStage, InferInput, InferStage, RefineInput, RefineStage, Reject,
    RgbView, Stage, WindowConfig,
};
use dstcalib::synth::SyntheticTruth;
use dstcalib::transport::StageStats;
use dstcalib_ipc::{IpcNode, SliceSubscriber};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use ipc_schemas::{
    reason_text, set_reason, CloudHeader, DepthHeader, Extrinsic, ImageHeader, PointXYZI, ScanHeader, Stream,
    DEPTH_METRIC, DEPTH_RELATIVE, DEPTH_TRUTH, PENDING_FRAMES, SCHEMA_VERSION, STATE_CONVERGED, STATE_DEGRADED,
    STATE_REFUSED, STATUS_OK, STATUS_UNUSABLE,
};
use std::path::PathBuf;
use std::time::{Duration, Instant};

mod average;
mod depth;
mod driver;
mod infer;
mod ingest;
mod refine;

pub use average::{average, AverageArgs};
pub use depth::{depth, DepthStageArgs};
use driver::{run_stage, Flow, Wakeups};
pub use infer::{infer, load_module, InferArgs};
pub use ingest::{ingest, IngestArgs};
pub use refine::{refine, RefineArgs};

/// The stage processes' command lines (`dstcalib <stage> ...`): what the supervisor starts,
/// and what a deploy file's `args` are checked against before anything starts.
#[derive(Debug, clap::Subcommand)]
pub enum StageCommand {
    /// Stage process: play a recording or synthetic stream into shared memory.
    Ingest(IngestArgs),
    /// Stage process: camera image -> relative depth.
    Depth(DepthStageArgs),
    /// Stage process: relative -> metric depth (robust DAR) at the current extrinsic.
    Refine(RefineArgs),
    /// Stage process: metric depth -> camera depth cloud.
    Infer(InferArgs),
    /// Stage process: window pose estimator, averaging, checks, verdict -> calib/extrinsic.
    Average(AverageArgs),
}

impl StageCommand {
    /// Runs the stage until SIGINT/SIGTERM (or, for a replay without `--loop`, its end).
    pub fn run(&self) -> Result<()> {
        match self {
            StageCommand::Ingest(a) => ingest(a),
            StageCommand::Depth(a) => depth(a),
            StageCommand::Refine(a) => refine(a),
            StageCommand::Infer(a) => infer(a),
            StageCommand::Average(a) => average(a),
        }
    }
}

/// One stage's command line on its own (`dstcalib <stage> FLAGS`), as a deploy file's check
/// parses it.
#[derive(Debug, clap::Parser)]
#[command(name = "dstcalib")]
pub struct StageLine {
    #[command(subcommand)]
    pub command: StageCommand,
}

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

/// The sequence number of a header (frames are paired and gaps counted by it).
trait HasSeq {
    fn seq(&self) -> u64;
    /// CLOCK_MONOTONIC ns when ingest made the frame (carried down the pipeline).
    fn stamp_ns(&self) -> i64;
}

macro_rules! has_seq {
    ($($t:ty),*) => { $(impl HasSeq for $t {
        fn seq(&self) -> u64 { self.seq }
        fn stamp_ns(&self) -> i64 { self.stamp_ns }
    })* };
}
has_seq!(ScanHeader, ImageHeader, DepthHeader, CloudHeader, ipc_schemas::LearnedHeader);

/// Counters and the heartbeat file.
struct Status {
    stats: StageStats,
    /// The last seq seen per input stream, for counting samples overwritten in the queue
    /// before this stage took them (`StageStats::lost`).
    last_seq: std::collections::HashMap<Stream, u64>,
    path: Option<PathBuf>,
    last: Instant,
    started: Instant,
    /// Age of the last inputs at arrival per stream (ms since ingest stamped them), for
    /// `status`.
    ages_ms: Vec<(Stream, heapless::HistoryBuffer<f32, 256>)>,
    /// Samples whose header failed validation, per input stream (a soak's accounting of the
    /// bad samples it sent).
    header_rejects: std::collections::BTreeMap<&'static str, u64>,
    /// The infer stage's learned module, and its last 256 times per frame (ms).
    learned: Option<(crate::status_file::LearnedStatus, heapless::HistoryBuffer<f32, 256>)>,
}

impl Status {
    fn new(common: &Common, name: StageName) -> Result<Self> {
        let path = match &common.status_dir {
            Some(d) => {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
                Some(StatusFile::path(d, name))
            }
            None => None,
        };
        let now = Instant::now();
        let mut s = Self {
            stats: StageStats { name: name.to_string(), ..Default::default() },
            last_seq: std::collections::HashMap::new(),
            path,
            last: now - Duration::from_secs(10),
            started: now,
            ages_ms: Vec::new(),
            header_rejects: std::collections::BTreeMap::new(),
            learned: None,
        };
        s.beat(true);
        Ok(s)
    }

    /// Notes a sample's seq: a jump forward counts the samples in between as lost (the
    /// subscriber queue overflowed while the stage was busy); a jump back (a replay
    /// restarting, a restarted publisher) starts over.
    fn saw(&mut self, stream: Stream, seq: u64, stamp_ns: i64) {
        let age = crate::sys::monotonic_ns() - stamp_ns;
        // Only stamps from this machine's monotonic clock mean anything here (an external
        // publisher may stamp with sensor time).
        if (0..60_000_000_000).contains(&age) {
            let i = match self.ages_ms.iter().position(|(s, _)| *s == stream) {
                Some(i) => i,
                None => {
                    self.ages_ms.push((stream, heapless::HistoryBuffer::new()));
                    self.ages_ms.len() - 1
                }
            };
            self.ages_ms[i].1.write(age as f32 * 1e-6);
        }
        if let Some(last) = self.last_seq.insert(stream, seq) {
            if seq > last + 1 {
                self.stats.lost += seq - last - 1;
            }
        }
    }

    fn reject(&mut self, e: &Reject) {
        self.stats.count_reject(e);
    }

    fn age_percentiles(&self) -> std::collections::BTreeMap<String, AgePercentiles> {
        let mut m = std::collections::BTreeMap::new();
        for (stream, h) in &self.ages_ms {
            let mut v: Vec<f32> = h.as_slice().to_vec();
            if v.is_empty() {
                continue;
            }
            v.sort_by(f32::total_cmp);
            let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
            m.insert(stream.name().into(), AgePercentiles { p50: at(0.5), p99: at(0.99), n: v.len() });
        }
        m
    }

    /// Writes the status file if a second has passed (or `force`).
    fn beat(&mut self, force: bool) {
        if !force && self.last.elapsed() < Duration::from_secs(1) {
            return;
        }
        self.last = Instant::now();
        if let Some(p) = &self.path {
            let file = StatusFile {
                stage: self.stats.clone(),
                pid: std::process::id(),
                uptime_s: self.started.elapsed().as_secs_f64(),
                heartbeat_ns: crate::sys::monotonic_ns(),
                input_age_ms: self.age_percentiles(),
                header_rejects: self.header_rejects.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
                rss_kb: rss_kb(),
                rss_anon_kb: rss_anon_kb(),
                learned: self.learned.as_ref().map(|(l, ms)| {
                    let mut v: Vec<f32> = ms.as_slice().to_vec();
                    v.sort_by(f32::total_cmp);
                    let at =
                        |q: f64| v.get(((v.len().max(1) - 1) as f64 * q).round() as usize).copied().unwrap_or(f32::NAN);
                    crate::status_file::LearnedStatus { ms_p50: at(0.5), ms_p99: at(0.99), ..l.clone() }
                }),
            };
            let text = serde_json::to_string(&file).expect("a status file serialises");
            if let Err(e) = crate::write_atomic(p, text.as_bytes()) {
                tracing::warn!("status file {}: {e:#}", p.display());
            }
        }
    }
}

/// This process's resident set (KiB), from /proc/self/statm.
pub fn rss_kb() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * crate::sys::page_size() / 1024)
}

/// The private (anonymous) part of the resident set, KiB (`RssAnon` of /proc/self/status):
/// the heap and stacks, what a leak grows. The total also counts the shared-memory pages the
/// process has touched (`RssShmem`), which rise as a subscriber reads samples from slots of
/// the publishers' preallocated pools it had not read before (after a backlog, say) and are
/// bounded by those pools: not a leak, and not this process's to free.
pub fn rss_anon_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("RssAnon:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

type Slice<H, T> = Sample<ipc::Service, [T], H>;

/// Held-back samples of one stream, oldest first, matched by `seq`.
struct Pending<H: std::fmt::Debug + ZeroCopySend + 'static, T: std::fmt::Debug + ZeroCopySend + 'static> {
    q: heapless::Deque<Slice<H, T>, PENDING_FRAMES>,
    expired: u64,
}

impl<H, T> Pending<H, T>
where
    H: std::fmt::Debug + ZeroCopySend + Default + Copy + HasSeq + 'static,
    T: std::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn new() -> Self {
        Self { q: heapless::Deque::new(), expired: 0 }
    }

    /// Holds `s`. A seq older than the newest held one means the publisher started over (a
    /// restarted ingest, a replay from the top): what is held belongs to the old run and can
    /// never pair again, so it is let go.
    fn push(&mut self, s: Slice<H, T>) {
        if self.q.back().is_some_and(|b| b.user_header().seq() > s.user_header().seq()) {
            self.q.clear();
        }
        if push_newest(&mut self.q, s) {
            self.expired += 1;
        }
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

/// Appends `s`, dropping the oldest when full; true when one was dropped.
fn push_newest<S, const N: usize>(q: &mut heapless::Deque<S, N>, s: S) -> bool {
    let full = q.is_full();
    if full {
        q.pop_front();
    }
    let _ = q.push_back(s);
    full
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
                status.saw(sub.stream, s.user_header().seq(), s.user_header().stamp_ns());
                if keep(s) {
                    status.stats.skipped += 1;
                }
            }
            Err(e) => {
                *status.header_rejects.entry(sub.stream.name()).or_default() += 1;
                status.reject(&Reject::BadInput(format!("{}: {e}", sub.stream.name())));
            }
        }
    }
    Ok(())
}

/// Receives everything queued on `sub` into `pending` (held back until its pair arrives).
fn receive_pending<H, T>(
    sub: &SliceSubscriber<H, T>,
    status: &mut Status,
    validate: impl Fn(&H, usize) -> Result<(), ipc_schemas::HeaderError>,
    pending: &mut Pending<H, T>,
) -> Result<()>
where
    H: std::fmt::Debug + ZeroCopySend + Default + Copy + HasSeq + 'static,
    T: std::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    receive_all(sub, status, validate, |s| {
        pending.push(s);
        false
    })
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

pub(crate) fn camera_of_image(h: &ImageHeader) -> Result<PinholeCamera, Reject> {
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

pub(crate) fn camera_of_depth(h: &DepthHeader) -> Result<PinholeCamera, Reject> {
    let cam = PinholeCamera::new(h.width, h.height, h.fx, h.fy, h.cx, h.cy);
    cam.validate().map_err(|e| Reject::BadInput(format!("depth intrinsics: {e}")))?;
    Ok(cam)
}

pub(crate) fn image_view<'a>(h: &ImageHeader, payload: &'a [u8]) -> RgbView<'a> {
    RgbView::from_raw(h.width, h.height, payload).expect("validated: stride * height bytes with stride = 3 * width")
}

pub fn read_init(path: &std::path::Path) -> Result<Se3> {
    dstcalib::extrinsic_file::read_extrinsic(path).context("--init")
}

/// The extrinsic a stage works at: the initial guess until the average stage publishes a
/// converged (or degraded: the last converged) estimate, then that, with its window seq.
struct CurrentExtrinsic {
    pose: Se3,
    seq: u64,
}

impl CurrentExtrinsic {
    fn new(init: Se3) -> Self {
        Self { pose: init, seq: 0 }
    }

    /// Takes the newest `calib/extrinsic` sample, if any: a valid estimate becomes current, a
    /// malformed one is counted as a bad input.
    fn update(&mut self, sub: &dstcalib_ipc::ValueSubscriber<Extrinsic>, status: &mut Status) -> Result<()> {
        if let Some(e) = sub.latest()? {
            match e.validate() {
                Ok(()) if e.state == STATE_CONVERGED || e.state == STATE_DEGRADED => {
                    self.pose = extrinsic_se3(&e);
                    self.seq = e.seq;
                }
                Ok(()) => {}
                Err(err) => status.reject(&Reject::BadInput(format!("calib/extrinsic: {err}"))),
            }
        }
        Ok(())
    }
}

/// The `camera_from_lidar` an `Extrinsic` sample carries.
pub fn extrinsic_se3(e: &Extrinsic) -> Se3 {
    Se3::from_quaternion_wxyz(e.quaternion_wxyz, nalgebra::Vector3::from(e.translation_m))
}
