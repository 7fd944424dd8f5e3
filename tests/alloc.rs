//! Issue 8, item 3 (in part): heap allocations on the steady-state per-frame path, counted by a
//! global allocator on this thread only (so parallel tests never mix their counts).
//! The single-branch network's input path (projection of P and Q into the virtual camera, then
//! the difference map) must not allocate once warm. The stages that still return owned buffers
//! (refine, infer, depth with tract, the average stage's intake) are held to the counts they
//! have today, so a change that adds allocations per frame fails here and says how many.

use dstcalib::calibrate::{CalibrateOptions, SensorFrame};
use dstcalib::dar::DarConfig;
use dstcalib::depth::DepthSource;
use dstcalib::diffmap::{difference_map, DiffMapConfig};
use dstcalib::geometry::{project_zbuffer, PinholeCamera, Se3, ZBuffer};
use dstcalib::stages::{
    rgb_view, DepthInput, DepthStage, FrameCloud, InferInput, InferStage, RefineInput, RefineStage, Stage,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the counter is a const-initialised thread-local
// Cell (no allocation to reach it).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = ALLOCS.with(Cell::get);
    let r = f();
    (r, ALLOCS.with(Cell::get) - before)
}

struct Prepared {
    frames: Vec<SensorFrame>,
    relative: Vec<Vec<f32>>,
}

fn prepared(n: usize) -> Prepared {
    let src = dstcalib::sources::open_source(&format!("synth:kitti-left,frames={n}"), None).unwrap();
    let mut depth = DepthStage::new(DepthSource::simulated("simulated:good", 0).unwrap());
    let frames: Vec<SensorFrame> = (0..n).map(|i| SensorFrame::load(src.as_ref(), i).unwrap()).collect();
    let relative = frames
        .iter()
        .map(|f| {
            depth
                .process(DepthInput { seq: f.seq, index: f.index, image: rgb_view(&f.image), truth: f.truth.as_ref() })
                .unwrap()
                .unwrap()
                .values
        })
        .collect();
    Prepared { frames, relative }
}

/// Catches: a z-buffer or difference-map buffer allocated per frame.
#[test]
fn the_difference_map_path_does_not_allocate_once_warm() {
    let p = prepared(3);
    let vc = PinholeCamera::virtual_camera();
    let (mut ldp, mut cdp) = (ZBuffer::for_camera(&vc), ZBuffer::for_camera(&vc));
    let mut out = vec![0.0f32; 3 * (vc.width * vc.height) as usize];
    let cfg = DiffMapConfig::default();
    let mut q = Vec::new();
    let run = |f: &SensorFrame, q: &[ipc_schemas::PointXYZI], ldp: &mut ZBuffer, cdp: &mut ZBuffer, out: &mut [f32]| {
        project_zbuffer(&f.points, &f.reference.unwrap(), &vc, ldp);
        project_zbuffer(q, &Se3::identity(), &vc, cdp);
        difference_map(&ldp.depth_m, &cdp.depth_m, &cfg, out);
    };
    // Warm: the first call may size the buffers.
    dstcalib::geometry::backproject_depth(&p.frames[0].truth.as_ref().unwrap().depth_m, &p.frames[0].camera, 4, &mut q);
    run(&p.frames[0], &q, &mut ldp, &mut cdp, &mut out);
    for f in &p.frames {
        let truth = f.truth.as_ref().unwrap();
        dstcalib::geometry::backproject_depth(&truth.depth_m, &f.camera, 4, &mut q);
        let ((), n) = allocations(|| run(f, &q, &mut ldp, &mut cdp, &mut out));
        assert_eq!(n, 0, "frame {}: the difference-map path allocated {n} times", f.index);
    }
}

/// Refine then infer one frame at `at`, with each stage's allocation count.
fn refine_and_infer(
    refine: &mut RefineStage,
    infer: &mut InferStage,
    f: &SensorFrame,
    relative: &[f32],
    at: Se3,
) -> (FrameCloud, usize, usize) {
    let input = RefineInput { seq: f.seq, points: &f.points, camera: &f.camera, relative, camera_from_lidar: at };
    let (metric, n_refine) = allocations(|| refine.process(input).unwrap().unwrap());
    let (cloud, n_infer) =
        allocations(|| infer.process(InferInput::of(&metric, &f.camera, &f.points, at)).unwrap().unwrap());
    (cloud, n_refine, n_infer)
}

/// Catches: new per-frame allocations in refine (robust DAR) or infer. Today: refine's maps
/// and its owned metric-depth output; infer's owned cloud.
#[test]
fn refine_and_infer_allocate_no_more_than_today_per_frame() {
    let p = prepared(3);
    let opts = CalibrateOptions::default();
    let mut refine = RefineStage::new(DarConfig::default());
    let mut infer = InferStage::new(opts.infer_config());
    let mut worst = (0usize, 0usize);
    for round in 0..2 {
        for (f, rel) in p.frames.iter().zip(&p.relative) {
            let (cloud, n_refine, n_infer) = refine_and_infer(&mut refine, &mut infer, f, rel, f.reference.unwrap());
            assert!(cloud.cloud.is_ok());
            if round == 1 {
                worst = (worst.0.max(n_refine), worst.1.max(n_infer));
            }
        }
    }
    eprintln!("allocations per frame, steady state: refine {}, infer {}", worst.0, worst.1);
    assert!(worst.0 <= REFINE_ALLOCS, "refine allocated {} times in a frame (limit {REFINE_ALLOCS})", worst.0);
    assert!(worst.1 <= INFER_ALLOCS, "infer allocated {} times in a frame (limit {INFER_ALLOCS})", worst.1);
}

/// Measured on these frames (2026-12-14): the maps robust DAR keeps (five folds' chains and
/// the refit's, the blend's boxes) and the metric-depth output; its buffers live in the stage
/// (`DarScratch`; 62 before they did).
const REFINE_ALLOCS: usize = 8;
/// The cloud (the stage's owned output), allocated once at its full size.
const INFER_ALLOCS: usize = 1;

/// Catches: new per-frame allocations in the depth stage running the shipped network on
/// tract (resample, inference, percentiles, upsample) or in the average stage's intake
/// (the window's frame: Q's k-d tree and normals, the check frame's grey and edge maps).
#[test]
fn depth_and_window_intake_allocate_no_more_than_today_per_frame() {
    let p = prepared(3);
    let mut depth = DepthStage::new(DepthSource::Model(Box::new(dstcalib::depth::DepthModel::shipped().unwrap())));
    let opts = CalibrateOptions::default();
    let mut refine = RefineStage::new(DarConfig::default());
    let mut infer = InferStage::new(opts.infer_config());
    let init = p.frames[0].reference.unwrap();
    let mut avg = dstcalib::stages::AverageStage::new(opts.window_config(100), init, "test".into(), "shipped".into());
    let mut worst = (0usize, 0usize);
    for round in 0..2 {
        for (f, rel) in p.frames.iter().zip(&p.relative) {
            let input = DepthInput { seq: f.seq, index: f.index, image: rgb_view(&f.image), truth: f.truth.as_ref() };
            let (_, n_depth) = allocations(|| depth.process(input).unwrap().unwrap());
            // The window's frame from the prepared relative depth (refine and infer are
            // counted above).
            let (cloud, _, _) = refine_and_infer(&mut refine, &mut infer, f, rel, init);
            let ((), n_push) = allocations(|| avg.push(f.average_input(&cloud)).unwrap());
            if round == 1 {
                worst = (worst.0.max(n_depth), worst.1.max(n_push));
            }
        }
    }
    eprintln!("allocations per frame, steady state: depth {}, window intake {}", worst.0, worst.1);
    assert!(worst.0 <= DEPTH_ALLOCS, "the depth stage allocated {} times in a frame (limit {DEPTH_ALLOCS})", worst.0);
    assert!(worst.1 <= PUSH_ALLOCS, "the window intake allocated {} times in a frame (limit {PUSH_ALLOCS})", worst.1);
}

/// Measured on these frames (2026-12-15): almost all tract's (every node's output tensor; an
/// allocation-free tract run would need tract's own buffer reuse, which 0.23 does not offer
/// for plain plans); ours are the input tensor, the output and the upsampled map. 115 measured
/// (121 while each run built a new tract state; `nn::Network` now keeps one); the
/// limit leaves 4 for tract's kernel choice on another CPU (its packing scratch), so a few
/// allocations added in our code may pass here.
const DEPTH_ALLOCS: usize = 119;
/// Measured on these frames (2026-12-14): the window frame's owned buffers, kept until the
/// window is solved (the scan's stride, Q and its k-d tree, Q's normals, the check frame's
/// grey and edge maps, LiDAR ranges and edge points, the scan copy for MI).
const PUSH_ALLOCS: usize = 46;
