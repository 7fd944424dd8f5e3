//! `dstcalib refine`: depth/relative + lidar/scan + calib/extrinsic -> depth/metric.

use super::*;

#[derive(Debug, Args)]
pub struct RefineArgs {
    #[command(flatten)]
    pub common: Common,
    /// The initial camera_from_lidar (a file `calibrate --init file:` reads), until the
    /// average stage publishes an estimate.
    #[arg(long)]
    pub init: PathBuf,
}

pub fn refine(a: &RefineArgs) -> Result<()> {
    let mut current = CurrentExtrinsic::new(read_init(&a.init)?);
    let mut stage = RefineStage::default();
    let node = IpcNode::for_process(&a.common.prefix, StageName::Refine.as_str(), &a.common.rig)?;
    let mut status = Status::new(&a.common, StageName::Refine)?;
    let rels = node.subscriber::<DepthHeader, f32>(Stream::RelativeDepth, 0)?;
    let scans = node.subscriber::<ScanHeader, PointXYZI>(Stream::Scan, 0)?;
    let estimates = node.value_subscriber::<Extrinsic>(Stream::Extrinsic)?;
    let mut out: Option<dstcalib_ipc::SlicePublisher<DepthHeader, f32>> = None;
    let mut pending_scans = Pending::<ScanHeader, PointXYZI>::new();
    let mut newest: Option<Slice<DepthHeader, f32>> = None;
    let wakeups = Wakeups::on([&rels.listener, &scans.listener, &estimates.listener]);
    run_stage(&mut status, wakeups, |status| {
        current.update(&estimates, status)?;
        receive_pending(&scans, status, |h, n| h.validate(n), &mut pending_scans)?;
        receive_all(&rels, status, |h, n| h.validate(n, DEPTH_RELATIVE), |s| newest.replace(s).is_some())?;
        let Some(rel) = newest.take() else { return Ok(Flow::Continue) };
        let h = *rel.user_header();
        let Some(scan) = pending_scans.find(|s| s.seq, h.seq) else {
            if pending_scans.may_arrive(|s| s.seq, h.seq) {
                newest = Some(rel);
            } else {
                status.reject(&Reject::Unusable(format!("no scan {} held for its depth (it expired)", h.seq)));
            }
            return Ok(Flow::Continue);
        };
        let cam = match camera_of_depth(&h) {
            Ok(c) => c,
            Err(e) => {
                status.reject(&e);
                return Ok(Flow::Continue);
            }
        };
        let input = RefineInput {
            seq: h.seq,
            points: scan.payload(),
            camera: &cam,
            relative: rel.payload(),
            camera_from_lidar: current.pose,
        };
        let Some(m) = process(&mut stage, status, input) else { return Ok(Flow::Continue) };
        pending_scans.drop_older(|s| s.seq, h.seq);
        let n = m.metres.as_ref().map_or(0, Vec::len);
        let cap = (cam.width * cam.height) as usize;
        node.publisher_in(&mut out, Stream::MetricDepth, cap)?.publish(n, |hd, o| {
            let mut header = DepthHeader {
                status: if m.metres.is_ok() { STATUS_OK } else { STATUS_UNUSABLE },
                anchors: m.anchors as u32,
                points_in_view: m.points_in_view as u32,
                heldout_abs_rel: m.heldout_abs_rel,
                extrinsic_seq: current.seq,
                ..depth_header(h.seq, h.stamp_ns, &cam, DEPTH_METRIC)
            };
            if let Err(why) = &m.metres {
                set_reason(&mut header.reason, why);
            }
            *hd = header;
            if let Ok(v) = &m.metres {
                o.extend_from_slice(v);
            }
        })?;
        status.stats.sent += 1;
        Ok(Flow::Continue)
    })
}
