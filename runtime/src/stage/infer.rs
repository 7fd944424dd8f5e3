//! `dstcalib infer`: depth/metric -> depth/cloud.

use super::*;

#[derive(Debug, Args)]
pub struct InferArgs {
    #[command(flatten)]
    pub common: Common,
}

pub fn infer(a: &InferArgs) -> Result<()> {
    let mut stage = InferStage::new(CalibrateOptions::default().infer_config());
    let node = IpcNode::for_process(&a.common.prefix, StageName::Infer.as_str(), &a.common.rig)?;
    let mut status = Status::new(&a.common, StageName::Infer)?;
    let metrics = node.subscriber::<DepthHeader, f32>(Stream::MetricDepth, 0)?;
    let mut out: Option<dstcalib_ipc::SlicePublisher<CloudHeader, PointXYZI>> = None;
    let mut queue: heapless::Deque<Slice<DepthHeader, f32>, PENDING_FRAMES> = heapless::Deque::new();
    run_stage(&mut status, Wakeups::on([&metrics.listener]), |status| {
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
            let done = process(
                &mut stage,
                status,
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
