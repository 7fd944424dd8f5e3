//! Every stage's per-frame work on the synthetic stream (the embedded default: `synth:kitti-left`,
//! simulated `good` depth), run the way the pipeline runs it, on one thread: depth, robust DAR
//! (refine), the camera depth cloud Q (infer), the difference map in the virtual camera, the
//! average stage's per-frame intake; then over the window: the pose estimator, the per-frame
//! refinements and averaging, and the whole window solve.

use super::median_p90;
use dstcalib::calibrate::{front_stages_timed, refine_and_infer, CalibrateOptions, SensorFrame};
use dstcalib::dar::DarConfig;
use dstcalib::depth::DepthSource;
use dstcalib::diffmap::{difference_map, DiffMapConfig};
use dstcalib::geometry::{project_zbuffer, Perturbation, PinholeCamera, Se3, ZBuffer};
use dstcalib::metrics::extrinsic_error;
use dstcalib::pose::{average, estimate, estimate_window, PeConfig, PeFrame, PeResult, Weighting};
use dstcalib::stages::{AverageStage, DepthStage, InferStage, RefineStage};
use ipc_schemas::PointXYZI;
use serde_json::{json, Map, Value};
use std::time::Instant;

/// A fixed initial error of the size the issue budgets for (2° / 1.5° / 1° about the three
/// axes, 10 / 5 / 10 cm).
fn init_of(reference: &Se3) -> Se3 {
    let p = Perturbation { yaw_deg: 2.0, pitch_deg: 1.5, roll_deg: -1.0, translation_m: [0.1, -0.05, 0.1] };
    p.to_se3() * *reference
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

pub(super) fn run(frames: usize, threads: usize) -> anyhow::Result<Map<String, Value>> {
    let source = dstcalib::sources::open_source(&format!("synth:kitti-left,frames={frames}"), None)?;
    let mut opts = CalibrateOptions::default();
    opts.pe.threads = threads;
    let mut depth = DepthStage::new(DepthSource::Model(Box::new(dstcalib::depth::DepthModel::shipped()?)));
    let mut refine = RefineStage::new(DarConfig::default());
    let mut infer = InferStage::new(opts.infer_config());
    // The infer stage as the stream runs it with the learned module (one round of SB and the
    // self-consistency score per frame).
    let sb = dstcalib::sb::SbOptions { iterations: 1, ..Default::default() };
    let mut learned = InferStage::with_module(opts.infer_config(), dstcalib::sb::EvalModule::shipped()?, &sb);
    let mut t_infer_learned = Vec::new();
    let mut t_sb = Vec::new();
    let vc = PinholeCamera::virtual_camera();
    let (mut ldp, mut cdp) = (ZBuffer::for_camera(&vc), ZBuffer::for_camera(&vc));
    let mut diff = vec![0.0f32; 3 * (vc.width * vc.height) as usize];
    let dcfg = DiffMapConfig::default();
    let mut t_depth = Vec::new();
    let mut t_dar = Vec::new();
    let mut t_cloud = Vec::new();
    let mut t_diff = Vec::new();
    let mut t_push = Vec::new();
    let mut t_pe_frame = Vec::new();
    let mut pe_frames = Vec::new();
    let mut avg: Option<AverageStage> = None;
    let mut init = Se3::identity();
    let mut reference = Se3::identity();
    let bar = indicatif::ProgressBar::new(frames as u64).with_message("stages on synthetic frames");
    for i in 0..frames {
        let f = SensorFrame::load(source.as_ref(), i)?;
        if i == 0 {
            reference = f.reference.ok_or_else(|| anyhow::anyhow!("the synthetic stream has no reference"))?;
            init = init_of(&reference);
            avg = Some(AverageStage::new(opts.window_config(frames), init, source.describe(), "simulated:good".into()));
        }
        let mut times = [std::time::Duration::ZERO; 3];
        let cloud = front_stages_timed(&f, &init, &mut depth, &mut refine, &mut infer, &mut times)
            .map_err(|e| anyhow::anyhow!("frame {i}: {e}"))?;
        for (v, t) in [&mut t_depth, &mut t_dar, &mut t_cloud].into_iter().zip(times) {
            v.push(t.as_secs_f64() * 1e3);
        }
        // The same frame through the learned infer stage (refine again: its time is not counted).
        let rel = dstcalib::stages::Stage::process(&mut depth, f.depth_input())
            .map_err(|e| anyhow::anyhow!("frame {i}: {e}"))?
            .ok_or_else(|| anyhow::anyhow!("frame {i}: no depth"))?;
        let mut two = [std::time::Duration::ZERO; 2];
        let lc = refine_and_infer(&f, &rel.values, &init, &mut refine, &mut learned, &mut two)
            .map_err(|e| anyhow::anyhow!("frame {i}: {e}"))?;
        t_infer_learned.push(two[1].as_secs_f64() * 1e3);
        match lc.learned {
            Some(Ok(l)) => t_sb.push(l.seconds * 1e3),
            Some(Err(why)) => anyhow::bail!("frame {i}: the learned module refused it: {why}"),
            None => anyhow::bail!("frame {i}: the learned infer stage ran no module"),
        }
        let q: &[PointXYZI] = cloud.cloud.as_deref().map_err(|e| anyhow::anyhow!("frame {i}: {e}"))?;
        // The single-branch network's input: LDP = P at T_init and CDP = Q at identity, both
        // in the virtual camera, then D.
        let t = Instant::now();
        project_zbuffer(&f.points, &init, &vc, &mut ldp);
        project_zbuffer(q, &Se3::identity(), &vc, &mut cdp);
        difference_map(&ldp.depth_m, &cdp.depth_m, &dcfg, &mut diff);
        t_diff.push(ms(t));
        std::hint::black_box(&diff);
        let avg = avg.as_mut().expect("set at frame 0");
        let t = Instant::now();
        avg.push(f.average_input(&cloud)).map_err(|e| anyhow::anyhow!("frame {i}, average: {e}"))?;
        t_push.push(ms(t));
        let t = Instant::now();
        pe_frames.push(
            PeFrame::new(&f.points, q, f.camera, opts.lidar_stride)
                .ok_or_else(|| anyhow::anyhow!("frame {i}: empty Q"))?,
        );
        t_pe_frame.push(ms(t));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut out = Map::new();
    for (key, v) in [
        ("depth_default_stage_ms", &mut t_depth),
        ("dar_ms", &mut t_dar),
        ("cloud_ms", &mut t_cloud),
        ("infer_learned_ms", &mut t_infer_learned),
        ("sb_frame_ms", &mut t_sb),
        ("diffmap_ms", &mut t_diff),
        ("window_push_ms", &mut t_push),
        ("pe_frame_ms", &mut t_pe_frame),
    ] {
        let (m, p90) = median_p90(v);
        out.insert(key.into(), json!(m));
        out.insert(key.replace("_ms", "_p90_ms"), json!(p90));
    }
    out.insert("depth_default".into(), json!(dstcalib::shipped::DEPTH_NAME));

    // The window: the pose estimator over all frames, then per-frame refinements from its
    // result (what the average stage does), then the top-x average.
    eprintln!("bench: pose estimator over {frames} frames ...");
    let pe: PeConfig = opts.pe;
    let cold = timed_update(&pe_frames, &init, &pe, opts.keep_fraction);
    let window = cold.window;
    out.insert("pe_update_ms".into(), json!(cold.update_ms));
    out.insert("pe_window_ms".into(), json!(cold.window_ms));
    out.insert("pe_window_iterations".into(), json!(window.iterations));
    out.insert("pe_window_passes".into(), json!(window.passes));
    // Where the timed estimator got to (time alone would reward stopping early).
    let e0 = extrinsic_error(&init, &reference);
    let e1 = extrinsic_error(&window.camera_from_lidar, &reference);
    out.insert("pe_window_init_e_r_deg".into(), json!(e0.e_r_deg));
    out.insert("pe_window_init_e_t_m".into(), json!(e0.e_t_m));
    out.insert("pe_window_e_r_deg".into(), json!(e1.e_r_deg));
    out.insert("pe_window_e_t_m".into(), json!(e1.e_t_m));
    out.insert("pe_per_frame_refinements_ms".into(), json!(cold.update_ms - cold.window_ms));
    // The stream's case: each window starts from the previous window's result, near the
    // estimator's optimum. Same frames, started from the cold solve's result.
    let warm = timed_update(&pe_frames, &window.camera_from_lidar, &pe, opts.keep_fraction);
    out.insert("pe_update_warm_ms".into(), json!(warm.update_ms));
    out.insert("pe_window_warm_passes".into(), json!(warm.window.passes));
    let averaging = cold.averaging_ms;
    out.insert("averaging_ms".into(), json!(averaging));
    out.insert("pe_frames".into(), json!(frames));
    eprintln!("bench: the whole window solve (estimator, averaging, rotation polish, checks, verdict) ...");
    let mut avg = avg.expect("at least one frame");
    let t = Instant::now();
    let report = avg.solve();
    out.insert("window_solve_ms".into(), json!(ms(t)));
    out.insert("window_solve_verdict".into(), json!(format!("{:?}", report.verdict)));
    out.insert("window_solve_reason".into(), json!(report.reason));
    out.insert("window_solve_spread".into(), json!(report.spread));
    out.insert("window_solve_error".into(), json!(report.error_vs_reference));
    Ok(out)
}

/// The window update as the average stage runs it, timed: the estimator over the frames from
/// `from` and the per-frame refinements from its result (`estimate_window`), the top-x average.
struct TimedUpdate {
    window: PeResult,
    /// The estimator and the refinements together.
    update_ms: f64,
    /// The estimator alone (timed in a separate call).
    window_ms: f64,
    averaging_ms: f64,
}

/// [`TimedUpdate`], medians of three runs (the estimator is deterministic; this machine's
/// timing is not).
fn timed_update(frames: &[PeFrame], from: &Se3, pe: &PeConfig, keep_fraction: f64) -> TimedUpdate {
    let (mut tu, mut tw, mut ta) = (Vec::new(), Vec::new(), Vec::new());
    let mut window = None;
    for _ in 0..3 {
        let t = Instant::now();
        let (w, estimates) = estimate_window(frames, from, pe);
        tu.push(ms(t));
        let t = Instant::now();
        std::hint::black_box(average(&estimates, keep_fraction, Weighting::Score));
        ta.push(ms(t));
        let t = Instant::now();
        std::hint::black_box(estimate(frames, from, pe));
        tw.push(ms(t));
        window = Some(w);
    }
    TimedUpdate {
        window: window.expect("three runs"),
        update_ms: median_p90(&mut tu).0,
        window_ms: median_p90(&mut tw).0,
        averaging_ms: median_p90(&mut ta).0,
    }
}
