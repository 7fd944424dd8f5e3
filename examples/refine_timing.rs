//! The refine stage (robust DAR) on synthetic frames in a loop, for profiling: where the
//! per-frame DAR time of `dstcalib bench` goes. `cargo run --release --example refine_timing [RUNS]`.

use dstcalib::calibrate::SensorFrame;
use dstcalib::dar::DarConfig;
use dstcalib::depth::DepthSource;
use dstcalib::stages::{rgb_view, DepthInput, DepthStage, RefineInput, RefineStage, Stage};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    // As every dstcalib process does (the allocator keeps freed memory; tract's kernels).
    dstcalib::tune_process();
    let runs: usize = std::env::args().nth(1).map_or(Ok(100), |s| s.parse())?;
    let src = dstcalib::sources::open_source("synth:kitti-left,frames=5", None)?;
    let mut depth = DepthStage::new(DepthSource::simulated("simulated:good", 0)?);
    let mut frames = Vec::new();
    for i in 0..5 {
        let f = SensorFrame::load(src.as_ref(), i)?;
        let rel = depth
            .process(DepthInput { seq: f.seq, index: i, image: rgb_view(&f.image), truth: f.truth.as_ref() })
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .expect("depth");
        frames.push((f, rel));
    }
    let mut refine = RefineStage::new(DarConfig::default());
    let mut ms = Vec::new();
    for k in 0..runs {
        let (f, rel) = &frames[k % frames.len()];
        let t = Instant::now();
        let out = refine
            .process(RefineInput {
                seq: f.seq,
                points: &f.points,
                camera: &f.camera,
                relative: &rel.values,
                camera_from_lidar: f.reference.expect("synthetic reference"),
            })
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        std::hint::black_box(out);
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    println!("refine (robust DAR): median {:.2} ms over {runs} runs", ms[ms.len() / 2]);
    Ok(())
}
