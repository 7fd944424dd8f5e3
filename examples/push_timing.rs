//! The average stage's per-frame intake (`window_push_ms` of `dstcalib bench`) in its parts,
//! for profiling: the pose estimator's frame (Q's k-d tree, Q's normals, the strided scan) and
//! the depth-free check frame (grey image, edges, LiDAR edge points); one pass of the
//! estimator over a frame in its parts; kiddo's tree layouts on Q.
//! `cargo run --release --example push_timing [RUNS]`.

use dstcalib::calibrate::{front_stages_timed, CalibrateOptions, SensorFrame};
use dstcalib::dar::DarConfig;
use dstcalib::depth::DepthSource;
use dstcalib::pose::{grid_normals, CameraCloud, CheckFrame, PeFrame};
use dstcalib::stages::{rgb_view, DepthStage, InferStage, RefineStage};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    // As every dstcalib process does (the allocator keeps freed memory; tract's kernels).
    dstcalib::tune_process();
    let runs: usize = std::env::args().nth(1).map_or(Ok(50), |s| s.parse())?;
    let src = dstcalib::sources::open_source("synth:kitti-left,frames=5", None)?;
    let opts = CalibrateOptions::default();
    let mut depth = DepthStage::new(DepthSource::simulated("simulated:good", 0)?);
    let mut refine = RefineStage::new(DarConfig::default());
    let mut infer = InferStage::new(opts.infer_config());
    let mut frames = Vec::new();
    for i in 0..5 {
        let f = SensorFrame::load(src.as_ref(), i)?;
        let init = f.reference.expect("synthetic reference");
        let mut times = [std::time::Duration::ZERO; 3];
        let c = front_stages_timed(&f, &init, &mut depth, &mut refine, &mut infer, &mut times)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let q = c.cloud.clone().map_err(|e| anyhow::anyhow!("{e}"))?;
        frames.push((f, q));
    }
    let mut t = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    for k in 0..runs {
        let (f, q) = &frames[k % frames.len()];
        let s = Instant::now();
        let cloud = CameraCloud::new(q.iter().map(|p| [p.x, p.y, p.z]).collect()).expect("Q");
        t[0].push(s.elapsed().as_secs_f64() * 1e3);
        let s = Instant::now();
        std::hint::black_box(grid_normals(&cloud.points, &f.camera));
        t[1].push(s.elapsed().as_secs_f64() * 1e3);
        let s = Instant::now();
        std::hint::black_box(PeFrame::new(&f.points, q, f.camera, opts.lidar_stride));
        t[2].push(s.elapsed().as_secs_f64() * 1e3);
        let s = Instant::now();
        std::hint::black_box(CheckFrame::new(&f.points, &rgb_view(&f.image), &f.camera));
        t[3].push(s.elapsed().as_secs_f64() * 1e3);
    }
    pe_pass_parts(&frames, runs);
    println!("Q: {} points, scan: {} points", frames[0].1.len(), frames[0].0.points.len());
    for (name, v) in ["k-d tree of Q", "normals of Q", "PeFrame::new (all)", "CheckFrame::new"].iter().zip(&mut t) {
        v.sort_by(f64::total_cmp);
        println!("{name:<22} median {:.2} ms", v[v.len() / 2]);
    }
    Ok(())
}

/// One pass of the pose estimator over one frame, in its parts (the scan in view, its k-d
/// tree, the forward and backward queries of `frames_terms`).
pub fn pe_pass_parts(frames: &[(SensorFrame, Vec<ipc_schemas::PointXYZI>)], runs: usize) {
    use kiddo::SquaredEuclidean;
    let opts = CalibrateOptions::default();
    let pe: Vec<PeFrame> =
        frames.iter().map(|(f, q)| PeFrame::new(&f.points, q, f.camera, opts.lidar_stride).expect("Q")).collect();
    let mut t = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    let mut buf = Vec::new();
    let mut sizes = (0, 0);
    for k in 0..runs {
        let (f, pf) = (&frames[k % frames.len()].0, &pe[k % frames.len()]);
        let init = f.reference.expect("reference");
        let s = Instant::now();
        dstcalib::pose::points_in_view(&pf.lidar, &init, &pf.camera, opts.pe.max_depth_m, &mut buf);
        t[0].push(s.elapsed().as_secs_f64() * 1e3);
        let s = Instant::now();
        let tree = dstcalib::pose::PointTree::new_from_slice(&buf).expect("P-hat");
        t[1].push(s.elapsed().as_secs_f64() * 1e3);
        let s = Instant::now();
        let fs = buf.len().div_ceil(1024).max(1);
        let mut acc = 0.0f32;
        for p in buf.iter().step_by(fs) {
            acc += pf.cloud.nearest_one(p).1;
        }
        t[2].push(s.elapsed().as_secs_f64() * 1e3);
        let s = Instant::now();
        let bs = pf.cloud.points.len().div_ceil(1024).max(1);
        for q in pf.cloud.points.iter().step_by(bs) {
            acc += tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute().distance;
        }
        t[3].push(s.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(acc);
        sizes = (buf.len(), pf.cloud.points.len());
    }
    println!("P-hat {} points, Q {} points", sizes.0, sizes.1);
    let (f, pf) = (&frames[0].0, &pe[0]);
    dstcalib::pose::points_in_view(&pf.lidar, &f.reference.expect("reference"), &pf.camera, 60.0, &mut buf);
    let fwd: Vec<[f32; 3]> = buf.iter().step_by(buf.len().div_ceil(1024)).copied().collect();
    trees(&pf.cloud.points, &fwd);
    trees2(&pf.cloud.points, &fwd);
    for (name, v) in
        ["points in view", "k-d tree of P-hat", "1024 forward queries", "1024 backward queries"].iter().zip(&mut t)
    {
        v.sort_by(f64::total_cmp);
        println!("{name:<22} median {:.3} ms", v[v.len() / 2]);
    }
}

macro_rules! try_tree {
    ($name:expr, $ty:ty, $pts:expr, $queries:expr) => {{
        use kiddo::SquaredEuclidean;
        let mut tb = Vec::new();
        let mut tq = Vec::new();
        let mut acc = 0.0f32;
        for _ in 0..30 {
            let s = Instant::now();
            let tree = <$ty>::new_from_slice($pts).expect("tree");
            tb.push(s.elapsed().as_secs_f64() * 1e3);
            let s = Instant::now();
            for q in $queries {
                acc += tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute().distance;
            }
            tq.push(s.elapsed().as_secs_f64() * 1e3);
        }
        tb.sort_by(f64::total_cmp);
        tq.sort_by(f64::total_cmp);
        println!("{:<28} build {:.3} ms, {} queries {:.3} ms ({acc:.1})", $name, tb[15], $queries.len(), tq[15]);
    }};
}

/// kiddo's tree layouts on Q, with the forward queries of one pass (why `PointTree` has flat
/// leaves of 32).
pub fn trees(q: &[[f32; 3]], queries: &[[f32; 3]]) {
    use kiddo::{Donnelly, Eytzinger, FlatVec, KdTree, VecOfArenas};
    try_tree!("immutable (eytz, arenas, 32)", kiddo::ImmutableKdTree<f32, 3>, q, queries);
    try_tree!("eytz, arenas, 16", KdTree<f32, u32, Eytzinger, VecOfArenas<f32, u32, 3, 16>, 3, 16>, q, queries);
    try_tree!("eytz, arenas, 8", KdTree<f32, u32, Eytzinger, VecOfArenas<f32, u32, 3, 8>, 3, 8>, q, queries);
    try_tree!("eytz, flatvec, 32", KdTree<f32, u32, Eytzinger, FlatVec<f32, u32, 3, 32>, 3, 32>, q, queries);
    try_tree!("eytz, flatvec, 16", KdTree<f32, u32, Eytzinger, FlatVec<f32, u32, 3, 16>, 3, 16>, q, queries);
    try_tree!("donnelly4, arenas, 32", KdTree<f32, u32, Donnelly<4>, VecOfArenas<f32, u32, 3, 32>, 3, 32>, q, queries);
    try_tree!("donnelly4, flatvec, 16", KdTree<f32, u32, Donnelly<4>, FlatVec<f32, u32, 3, 16>, 3, 16>, q, queries);
}
/// More layouts (see [`trees`]).
pub fn trees2(q: &[[f32; 3]], queries: &[[f32; 3]]) {
    use kiddo::{Donnelly, EytzingerNoPf, FlatVec, KdTree};
    try_tree!("eytz-nopf, flatvec, 32", KdTree<f32, u32, EytzingerNoPf, FlatVec<f32, u32, 3, 32>, 3, 32>, q, queries);
    try_tree!("eytz, flatvec, 64", KdTree<f32, u32, kiddo::Eytzinger, FlatVec<f32, u32, 3, 64>, 3, 64>, q, queries);
    try_tree!("donnelly3, flatvec, 32", KdTree<f32, u32, Donnelly<3>, FlatVec<f32, u32, 3, 32>, 3, 32>, q, queries);
}
