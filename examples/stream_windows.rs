//! The streaming average stage window by window on the threaded pipeline (lossless, so every
//! run sees the same windows): for each seed an initial guess `reference+perturb:DEG,M` (as
//! `--init` draws it), then how many windows were refused before the first converged one,
//! the error of the first converged and of the last published estimate, and how many windows
//! published the state "degraded" after the first converged one (`stages::window_state`;
//! "inconclusive" windows publish "converged": the estimate stands). A deterministic
//! way to compare two versions of the stage's decisions (the multi-process `run` puts
//! different frames into its windows run to run).
//!
//! `cargo run --release --example stream_windows -- [SEEDS] [FRAMES] [DEG] [M] [DEPTH_SEED]`
//! (defaults 8 seeds, 60 frames, 3°, 0.05 m, depth seed 2: the launch tests' drive).

use dstcalib::calibrate::CalibrateOptions;
use dstcalib::depth::DepthSource;
use dstcalib::geometry::{sample_perturbation, PerturbRange};
use dstcalib::pipeline::{run_threads, PipelineConfig};
use dstcalib::pose::Verdict;
use dstcalib::sources::open_source;
use dstcalib::stages::{window_state, WindowState};
use dstcalib::transport::Policy;
use rand::SeedableRng;

fn main() -> anyhow::Result<()> {
    // As every dstcalib process does (the allocator keeps freed memory; tract's kernels).
    dstcalib::tune_process();
    let arg = |i: usize, d: f64| std::env::args().nth(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (seeds, frames, deg, m, depth_seed) =
        (arg(1, 8.0) as u64, arg(2, 60.0) as usize, arg(3, 3.0), arg(4, 0.05), arg(5, 2.0) as u64);
    let source = open_source(&format!("synth:kitti-left,frames={frames}"), None)?;
    let reference = source.frame(0)?.reference.expect("synthetic frames carry their reference").camera_from_lidar;
    let range = PerturbRange::parse(&format!("{deg},{m}")).map_err(anyhow::Error::msg)?;
    let cfg =
        PipelineConfig { window_frames: 10, policy: Policy::Lossless, capacity: 2, streaming: true, lockstep: false };
    let opts = CalibrateOptions::default();
    let order: Vec<usize> = (0..frames).collect();
    let (mut refused_total, mut never, mut degraded_total, mut inconclusive_total) = (0, 0, 0, 0);
    println!(
        "seed | start e_r / e_t | refused before the first converged | first converged | last published | verdicts | degraded / inconclusive after it"
    );
    for seed in 0..seeds {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let init = sample_perturbation(&mut rng, range).apply(&reference);
        let depth = DepthSource::simulated("simulated:good", depth_seed).map_err(anyhow::Error::msg)?;
        let run = run_threads(source.as_ref(), &order, &init, depth, &opts, &cfg, None, |_| {})?;
        let e0 = dstcalib::metrics::extrinsic_error(&init, &reference);
        let first = run.reports.iter().position(|r| r.verdict == Verdict::Converged);
        let last = run.reports.iter().rev().find(|r| r.verdict == Verdict::Converged);
        let verdicts: String = run
            .reports
            .iter()
            .map(|r| match r.verdict {
                Verdict::Converged => 'C',
                Verdict::SpreadTooLarge => 's',
                Verdict::FailedIndependentCheck => 'x',
                _ => '?',
            })
            .collect();
        // The published state of each window, as the average stage's process decides it.
        let states: Vec<WindowState> = run
            .reports
            .iter()
            .scan(false, |converged_before, r| {
                let s = window_state(r, *converged_before);
                *converged_before |= r.verdict == Verdict::Converged;
                Some(s)
            })
            .collect();
        let degraded = states.iter().filter(|s| **s == WindowState::Degraded).count();
        let inconclusive = states.iter().filter(|s| **s == WindowState::Inconclusive).count();
        degraded_total += degraded;
        inconclusive_total += inconclusive;
        let fmt = |r: Option<&dstcalib::calibrate::CalibrationReport>| {
            r.and_then(|r| r.error_vs_reference)
                .map_or("-".to_string(), |e| format!("{:.3}° / {:.3} m", e.e_r_deg, e.e_t_m))
        };
        if std::env::var_os("STREAM_WINDOWS_DETAIL").is_some() {
            for (k, r) in run.reports.iter().enumerate() {
                let m = r.initial_camera_from_lidar.matrix;
                let from = dstcalib::geometry::Se3::from_matrix4(&nalgebra::Matrix4::from_fn(|i, j| m[i][j]))?;
                let moved = dstcalib::metrics::extrinsic_error(&r.final_se3, &from);
                println!(
                    "  window {} {:?} ({:?}): moved {:.3}° / {:.1} cm, edge {:+.5}, check {:+.5}, spread {:.2}°",
                    k + 1,
                    r.verdict,
                    states[k],
                    moved.e_r_deg,
                    moved.e_t_m * 100.0,
                    r.edge_score_final - r.edge_score_initial,
                    r.check_gain,
                    r.spread.max_rotation_deg()
                );
            }
        }
        match first {
            Some(k) => refused_total += k,
            None => never += 1,
        }
        println!(
            "{seed} | {:.3}° / {:.3} m | {} | {} | {} | {verdicts} | {degraded} / {inconclusive}",
            e0.e_r_deg,
            e0.e_t_m,
            first.map_or("never".to_string(), |k| k.to_string()),
            fmt(first.map(|k| &run.reports[k])),
            fmt(last),
        );
    }
    println!(
        "windows refused before the first converged, summed over seeds: {refused_total}; never converged: {never}; \
         published degraded after converging: {degraded_total} (inconclusive, published converged: {inconclusive_total})"
    );
    Ok(())
}
