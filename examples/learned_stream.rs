//! The stream's pathways compared on the threaded pipeline (lossless, so every run sees the same
//! windows): per seed, the initial guess `reference+perturb2:DEG,M` (as `run --init` draws it),
//! the first window whose published estimate is within 0.3° / 0.05 m, the published estimate at
//! the end, and how many windows were published as converged while worse than the start.
//! Deterministic, so two versions of the average stage's rules can be compared window by window
//! (the multi-process `run` puts different frames into its windows run to run).
//!
//! `cargo run --release --example learned_stream -- RIG PATHWAY [SEEDS] [FRAMES] [SB_PRIOR]`
//! (PATHWAY pe | sb-star | pe-sb-star; defaults 5 seeds, 200 frames, prior 1.0).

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
    let (seeds, frames, prior) = (num(3, 5.0) as u64, num(4, 200.0) as usize, num(5, 1.0));
    let source = open_source(&format!("synth:{rig},frames={frames}"), None)?;
    let reference = source.frame(0)?.reference.expect("synthetic frames carry their reference").camera_from_lidar;
    let cfg =
        PipelineConfig { window_frames: 10, policy: Policy::Lossless, capacity: 2, streaming: true, lockstep: false };
    let order: Vec<usize> = (0..frames).collect();
    println!("rig {rig}, pathway {pathway}, prior {prior}, {frames} frames in windows of 10");
    println!("| seed | start | first within 0.3° / 0.05 m (window) | at the end | converged worse than start |");
    println!("|---|---|---|---|---|");
    for seed in 0..seeds {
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
        let run =
            run_threads(source.as_ref(), &order, &init, depth, &CalibrateOptions::default(), &cfg, learned, |_| {})?;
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
