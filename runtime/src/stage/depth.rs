//! `dstcalib depth`: camera/image -> depth/relative.

use super::*;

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

pub fn depth(a: &DepthStageArgs) -> Result<()> {
    let source = a.depth.open(a.seed, "the depth stage's camera stream")?;
    let simulated = matches!(source, dstcalib::depth::DepthSource::Simulated { .. });
    let mut stage = DepthStage::new(source);
    let node = IpcNode::for_process(&a.common.prefix, StageName::Depth.as_str(), &a.common.rig)?;
    let mut status = Status::new(&a.common, StageName::Depth)?;
    let images = node.subscriber::<ImageHeader, u8>(Stream::Image, 0)?;
    let truths = if simulated { Some(node.subscriber::<DepthHeader, f32>(Stream::TruthDepth, 0)?) } else { None };
    let mut out: Option<dstcalib_ipc::SlicePublisher<DepthHeader, f32>> = None;
    let mut newest: Option<Slice<ImageHeader, u8>> = None;
    let mut pending_truth = Pending::<DepthHeader, f32>::new();
    let wakeups = Wakeups::on(std::iter::once(&images.listener).chain(truths.as_ref().map(|t| &t.listener)));
    run_stage(&mut status, wakeups, |status| {
        if let Some(t) = &truths {
            receive_pending(t, status, |h, n| h.validate(n, DEPTH_TRUTH), &mut pending_truth)?;
        }
        receive_all(&images, status, |h, n| h.validate(n), |s| newest.replace(s).is_some())?;
        let Some(img) = newest.take() else { return Ok(Flow::Continue) };
        let h = *img.user_header();
        let cam = match camera_of_image(&h) {
            Ok(c) => c,
            Err(e) => {
                status.reject(&e);
                return Ok(Flow::Continue);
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
                    return Ok(Flow::Continue);
                }
                None => {
                    status.reject(&Reject::Unusable(format!("no sim/depth for image {}", h.seq)));
                    return Ok(Flow::Continue);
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
        let Some(rel) = process(&mut stage, status, input) else { return Ok(Flow::Continue) };
        drop(img);
        let n = rel.values.len();
        node.publisher_in(&mut out, Stream::RelativeDepth, n)?.publish(n, |hd, o| {
            *hd = depth_header(h.seq, h.stamp_ns, &cam, DEPTH_RELATIVE);
            // The stage's output, written once into the loan.
            o.extend_from_slice(&rel.values);
        })?;
        status.stats.sent += 1;
        Ok(Flow::Continue)
    })
}
