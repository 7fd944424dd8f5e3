//! `dstcalib average`: depth/cloud + lidar/scan + camera/image -> calib/extrinsic.

use super::*;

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
    /// Publish a new translation on one window's evidence (as `calibrate` does) instead of
    /// waiting for the next window to confirm it.
    #[arg(long)]
    pub single_window_translation: bool,
}

pub fn average(a: &AverageArgs) -> Result<()> {
    let init = read_init(&a.init)?;
    let opts = CalibrateOptions { coarse_search: a.coarse_search, ..Default::default() };
    let config = WindowConfig { confirm_translation: !a.single_window_translation, ..opts.window_config(a.window) };
    let mut stage = AverageStage::new(config, init, format!("ipc:{}", a.common.rig), "ipc".into());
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
        receive_all(&clouds, &mut status, |h, n| h.validate(n), |s| push_newest(&mut queue, s))?;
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
                stamp_ns: crate::cli::bench::monotonic_ns(),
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
                crate::cli::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())?;
            }
            tracing::info!(window = windows, verdict = ?report.verdict, "{}", report.reason);
        }
    }
    status.beat(true);
    Ok(())
}
