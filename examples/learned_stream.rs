//! The stream's pathways compared on the threaded pipeline (lossless, so every run sees the same
//! windows): per seed, the initial guess `reference+perturb2:DEG,M` (as `run --init` draws it),
//! the first window whose published estimate is within 0.3° / 0.05 m, the published estimate at
//! the end, and how many windows were published as converged while worse than the start.
//! Deterministic, so two versions of the average stage's rules can be compared window by window
//! (the multi-process `run` puts different frames into its windows run to run).
//!
//! `cargo run --release --example learned_stream -- RIG PATHWAY [SEEDS] [FRAMES] [SB_PRIOR]`
//! (PATHWAY pe | sb-star | pe-sb-star; defaults 5 seeds, 200 frames, prior 1.0). SEEDS is a
//! count (seeds 0..SEEDS) or a comma-separated list; `LEARNED_STREAM_WINDOWS=1` prints every
//! window: what was published, each path's error and why.

use dstcalib::calibrate::CalibrateOptions;
use dstcalib::depth::DepthSource;
use dstcalib::metrics::extrinsic_error;
use dstcalib::pipeline::{run_threads, LearnedPath, PipelineConfig};
use dstcalib::pose::Verdict;
use dstcalib::sb::{EvalModule, Pathway, SbOptions};
use dstcalib::sources::open_source;
use dstcalib::transport::Policy;

fn main() -> anyhow::Result<()> {
    dstcalib::tune_process();
    let args: Vec<String> = std::env::args().collect();
    let rig = args.get(1).cloned().unwrap_or("kitti-left".into());
    let pathway =
        Pathway::parse(args.get(2).map_or("pe-sb-star", String::as_str), &Pathway::ALL).map_err(anyhow::Error::msg)?;
    let num = |i: usize, d: f64| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let seeds: Vec<u64> = match args.get(3) {
        Some(s) if s.contains(',') => {
            s.split(',').filter(|v| !v.is_empty()).map(str::parse).collect::<Result<_, _>>()?
        }
        _ => (0..num(3, 5.0) as u64).collect(),
    };
    let (frames, prior) = (num(4, 200.0) as usize, num(5, 1.0));
    let per_window = std::env::var_os("LEARNED_STREAM_WINDOWS").is_some();
    // `LEARNED_STREAM_POLISH=0`: the estimator's result without the rotation polish.
    let options = CalibrateOptions {
        polish: std::env::var("LEARNED_STREAM_POLISH").map_or(true, |v| v != "0"),
        ..Default::default()
    };
    let source = open_source(&format!("synth:{rig},frames={frames}"), None)?;
    let reference = source.frame(0)?.reference.expect("synthetic frames carry their reference").camera_from_lidar;
    let cfg =
        PipelineConfig { window_frames: 10, policy: Policy::Lossless, capacity: 2, streaming: true, lockstep: false };
    let order: Vec<usize> = (0..frames).collect();
    println!("rig {rig}, pathway {pathway}, prior {prior}, {frames} frames in windows of 10");
    println!("| seed | start | first within 0.3° / 0.05 m (window) | at the end | converged worse than start |");
    println!("|---|---|---|---|---|");
    for seed in seeds {
        let init = dstcalib::extrinsic_file::parse_init("reference+perturb2:5,0.5", Some(reference), seed)?;
        let depth = DepthSource::Model(Box::new(dstcalib::depth::DepthModel::shipped()?));
        let learned = pathway.is_learned().then(|| -> anyhow::Result<LearnedPath> {
            Ok(LearnedPath {
                module: EvalModule::shipped()?,
                pathway,
                sb: SbOptions { iterations: 1, prior_weight: prior, ..Default::default() },
            })
        });
        let learned = learned.transpose()?;
        let run = run_threads(source.as_ref(), &order, &init, depth, &options, &cfg, learned, |_| {})?;
        let e0 = extrinsic_error(&init, &reference);
        let errors: Vec<_> = run.published.iter().map(|p| extrinsic_error(&p.estimate, &reference)).collect();
        let first = errors.iter().position(|e| e.e_r_deg <= 0.3 && e.e_t_m <= 0.05);
        let worse = run
            .reports
            .iter()
            .zip(&errors)
            .filter(|(r, e)| r.verdict == Verdict::Converged && (e.e_r_deg > e0.e_r_deg || e.e_t_m > e0.e_t_m))
            .count();
        let end = errors.last().copied().unwrap_or(e0);
        if per_window {
            for (k, (r, e)) in run.reports.iter().zip(&errors).enumerate() {
                let l = r.learned.as_ref();
                let err = |t: Option<dstcalib::geometry::Se3>| {
                    t.map_or("-".to_string(), |t| {
                        let e = extrinsic_error(&t, &reference);
                        format!("{:.3}° ({:+.2}/{:+.2}/{:+.2})", e.e_r_deg, e.yaw_deg, e.pitch_deg, e.roll_deg)
                    })
                };
                let w = extrinsic_error(&r.final_se3, &reference);
                println!(
                    "  window {:>2} {:?} published {:.3}° / {:.3} m; window {:.3}° (yaw/pitch/roll {:+.2}/{:+.2}/{:+.2}); SB* {}; why: {}",
                    k + 1,
                    r.verdict,
                    e.e_r_deg,
                    e.e_t_m,
                    w.e_r_deg,
                    w.yaw_deg,
                    w.pitch_deg,
                    w.roll_deg,
                    err(l.and_then(|l| l.sb_star_se3)),
                    l.map_or("", |l| l.why.as_str())
                );
            }
        }
        println!(
            "| {seed} | {:.3}° / {:.3} m | {} | {:.3}° / {:.3} m | {worse} |",
            e0.e_r_deg,
            e0.e_t_m,
            first.map_or("never".into(), |k| format!("{}", k + 1)),
            end.e_r_deg,
            end.e_t_m
        );
    }
    Ok(())
}
