//! `dstcalib ingest`: plays a recording or synthetic stream into shared memory.

use super::*;

#[derive(Debug, Args)]
pub struct IngestArgs {
    #[command(flatten)]
    pub common: Common,
    /// The recording or synthetic rig to play (see `dstcalib --help` for specs).
    #[arg(long)]
    pub source: String,
    /// The camera, where the recording has several (as `calibrate --camera`).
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
    /// Fault injection (`dstcalib soak`): when this file appears it is removed and the
    /// stream's clock steps back 5 s and its seq starts over at 0, as when a sensor driver
    /// restarts or its clock is corrected.
    #[arg(long, hide = true)]
    pub clock_step_file: Option<PathBuf>,
    /// Lossless, in-order replay (reproducible runs; the test that the threaded and the
    /// multi-process runtimes publish the same): publish a frame only once its camera depth
    /// cloud came out of `infer`, and the frame after every WINDOW usable frames only once that
    /// window's result is on calib/extrinsic. A wait that lasts over 120 s is given up, counted
    /// and logged.
    #[arg(long, value_name = "WINDOW")]
    pub lockstep: Option<usize>,
}

/// How long a lockstep wait may last before the frame is given up on.
const LOCKSTEP_WAIT: Duration = Duration::from_secs(120);

/// Ingest's side of a lockstep replay: what came out of the pipeline so far.
struct Lockstep {
    clouds: SliceSubscriber<CloudHeader, PointXYZI>,
    estimates: dstcalib_ipc::ValueSubscriber<Extrinsic>,
    window: usize,
    /// Frames whose cloud came out usable (what fills the average stage's windows).
    usable: usize,
    /// The newest window result seen.
    windows: u64,
}

impl Lockstep {
    fn new(node: &IpcNode, window: usize) -> Result<Self> {
        Ok(Self {
            clouds: node.subscriber::<CloudHeader, PointXYZI>(Stream::Cloud, 0)?,
            estimates: node.value_subscriber::<Extrinsic>(Stream::Extrinsic)?,
            window: window.max(1),
            usable: 0,
            windows: 0,
        })
    }

    /// Waits until frame `seq` is through the pipeline (and, when it completes a window, that
    /// window's result is out). False when the process was asked to stop meanwhile.
    fn after_frame(&mut self, node: &IpcNode, status: &mut Status, seq: u64) -> Result<bool> {
        let mut usable = None;
        let through = |l: &mut Self, usable: &mut Option<bool>| -> Result<bool> {
            while let Some(c) = l.clouds.receive()? {
                if c.user_header().seq == seq {
                    *usable = Some(c.user_header().status == STATUS_OK);
                }
            }
            Ok(usable.is_some())
        };
        if !self.wait_for(node, status, |l| through(l, &mut usable), &format!("the depth/cloud of frame {seq}"))? {
            return Ok(false);
        }
        if usable == Some(true) {
            self.usable += 1;
            if self.usable.is_multiple_of(self.window) {
                let want = (self.usable / self.window) as u64;
                let what = format!("the result of window {want}");
                let solved = |l: &mut Self| -> Result<bool> {
                    if let Some(e) = l.estimates.latest()? {
                        l.windows = l.windows.max(e.seq);
                    }
                    Ok(l.windows >= want)
                };
                return self.wait_for(node, status, solved, &what);
            }
        }
        Ok(true)
    }

    /// Polls `done` until it holds, beating meanwhile; gives up after [`LOCKSTEP_WAIT`]
    /// (counted as an unusable frame). False on SIGINT/SIGTERM.
    fn wait_for(
        &mut self,
        node: &IpcNode,
        status: &mut Status,
        mut done: impl FnMut(&mut Self) -> Result<bool>,
        what: &str,
    ) -> Result<bool> {
        let deadline = Instant::now() + LOCKSTEP_WAIT;
        while !done(self)? {
            if Instant::now() > deadline {
                status.reject(&Reject::Unusable(format!("lockstep: {what} did not come within {LOCKSTEP_WAIT:?}")));
                return Ok(true);
            }
            status.beat(false);
            if node.node.wait(Duration::from_millis(2)).is_err() {
                return Ok(false);
            }
        }
        Ok(true)
    }
}

pub fn ingest(a: &IngestArgs) -> Result<()> {
    let source = dstcalib::sources::open_source(&a.source, a.camera.as_deref())?;
    let n = a.frames.unwrap_or(source.len()).min(source.len());
    if n == 0 {
        bail!("{} has no frames", source.describe());
    }
    let node = IpcNode::for_process(&a.common.prefix, StageName::Ingest.as_str(), &a.common.rig)?;
    let mut status = Status::new(&a.common, StageName::Ingest)?;
    let first = SensorFrame::load(source.as_ref(), 0)?;
    let (w, h) = (first.camera.width as usize, first.camera.height as usize);
    let max_points = (first.points.len() * 2).clamp(1, ipc_schemas::MAX_SCAN_POINTS);
    let scans = node.publisher::<ScanHeader, PointXYZI>(Stream::Scan, max_points)?;
    let images = node.publisher::<ImageHeader, u8>(Stream::Image, 3 * w * h)?;
    let truths = if a.truth { Some(node.publisher::<DepthHeader, f32>(Stream::TruthDepth, 2 * w * h)?) } else { None };
    drop(first);
    let period = Duration::from_secs_f64(1.0 / a.rate_hz.max(0.01));
    let mut seq = 0u64;
    let mut clock_back_ns = 0i64;
    let mut lockstep = a.lockstep.map(|w| Lockstep::new(&node, w)).transpose()?;
    // The next frame to play.
    let mut i = 0usize;
    // One frame per tick of the sensor period; when frames take longer than the period to make,
    // the ticks are already due and ingest plays as fast as it can. A frame that cannot be read
    // or does not fit is counted and the next one is tried at once.
    run_stage(&mut status, Wakeups::every(period), |status| {
        for _ in 0..n {
            if i == n {
                if !a.r#loop {
                    return Ok(Flow::Stop);
                }
                i = 0;
            }
            let index = i;
            i += 1;
            // The reader decodes (or the world renders) into its own buffers; each is copied
            // once into its loaned sample below: the ingest is where data enters shared memory.
            let f = match SensorFrame::load(source.as_ref(), index) {
                Ok(f) => f,
                Err(e) => {
                    status.reject(&Reject::BadInput(format!("frame {index}: {e:#}")));
                    continue;
                }
            };
            if a.clock_step_file.as_ref().is_some_and(|p| std::fs::remove_file(p).is_ok()) {
                clock_back_ns += 5_000_000_000;
                seq = 0;
                tracing::warn!("clock stepped back 5 s and seq restarted (injected fault)");
            }
            let stamp = crate::sys::monotonic_ns() - clock_back_ns;
            let cam = f.camera;
            if f.points.len() > scans.max_slice_len || (cam.width as usize, cam.height as usize) != (w, h) {
                status.reject(&Reject::BadInput(format!(
                    "frame {index}: {} points / {}x{} image exceed the stream's capacity ({} points, {w}x{h})",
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
                    out.extend_from_slice(&t.depth_m);
                    for v in &t.object_id {
                        out.push(f32::from(*v));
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
                out.extend_from_slice(&f.points);
            })?;
            images.publish(3 * w * h, |hd, out| {
                *hd = ImageHeader {
                    seq,
                    stamp_ns: stamp,
                    ..ImageHeader::rgb8(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
                };
                out.extend_from_slice(f.image.as_raw());
            })?;
            status.stats.sent += 1;
            seq += 1;
            if let Some(l) = &mut lockstep {
                if !l.after_frame(&node, status, seq - 1)? {
                    return Ok(Flow::Stop);
                }
            }
            return Ok(Flow::Continue);
        }
        Ok(Flow::Continue)
    })
}
