//! The global rotation search on synthetic frames from 2*[±30°, ±0.5 m] starts: where it
//! lands against the reference, and how long it takes.
//!
//! `cargo run --release --example global_probe -- [TRIALS] [WINDOW] [SOURCE] [SEED]`
//!
//! Trial k draws its start as `dstcalib eval --seed SEED --init-range 30,0.5 --double` does
//! (seed SEED + k, the second draw composed on the first), and the search scores the frames
//! `calibrate --coarse` scores over a window of WINDOW frames.

use dstcalib::calibrate::SensorFrame;
use dstcalib::geometry::Se3;
use dstcalib::geometry::{sample_perturbation, PerturbRange};
use dstcalib::metrics::extrinsic_error;
use dstcalib::pose::{edge_score, global_rotation_search, mutual_information, CheckFrame, SearchBox};
use dstcalib::sources::open_source;
use rand::SeedableRng;

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let trials: u64 = a.first().map_or(10, |s| s.parse().unwrap());
    let window: usize = a.get(1).map_or(30, |s| s.parse().unwrap());
    let spec = a.get(2).cloned().unwrap_or_else(|| "synth:kitti-left,seed=1".into());
    let seed: u64 = a.get(3).map_or(0, |s| s.parse().unwrap());
    let source = open_source(&spec, None).unwrap();
    let window: Vec<usize> = (0..window.min(source.len())).collect();
    let frames: Vec<SensorFrame> = dstcalib::calibrate::check_frame_indices(&window)
        .into_iter()
        .map(|i| SensorFrame::load(source.as_ref(), i).unwrap())
        .collect();
    let reference = frames[0].reference.unwrap();
    let checks: Vec<CheckFrame> = frames.iter().map(|f| CheckFrame::new(&f.points, &f.image, &f.camera)).collect();
    let range = PerturbRange::new(30.0, 0.5);
    let mut errs = Vec::new();
    for k in 0..trials {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed.wrapping_add(k));
        let d = sample_perturbation(&mut rng, range).to_se3();
        let init = sample_perturbation(&mut rng, range).to_se3() * d * reference;
        let t = std::time::Instant::now();
        let g = global_rotation_search(&checks, &init, SearchBox::default()).unwrap();
        let e0 = extrinsic_error(&init, &reference);
        let e = extrinsic_error(&g.camera_from_lidar, &reference);
        println!(
            "trial {k}: {:.2}° -> {:.2}° ({:.2} s)  score {:.3} (init {:.3}, runner-up {:.3} at {:.1}°)  e_t {:.3} m",
            e0.e_r_deg,
            e.e_r_deg,
            t.elapsed().as_secs_f64(),
            g.score,
            g.initial_score,
            g.runner_up_score,
            g.runner_up_deg,
            e.e_t_m
        );
        let at_ref_rot = Se3::from_parts(reference.rotation(), init.translation());
        let found = Se3::from_parts(g.camera_from_lidar.rotation(), init.translation());
        println!(
            "   edge score: initial {:.3}, reference {:.3}, reference rotation + initial translation {:.3}, found {:.3}; MI {:.3} / {:.3} / {:.3}",
            edge_score(&checks, &init).unwrap_or(f64::NAN),
            edge_score(&checks, &reference).unwrap_or(f64::NAN),
            edge_score(&checks, &at_ref_rot).unwrap_or(f64::NAN),
            edge_score(&checks, &found).unwrap_or(f64::NAN),
            mutual_information(&checks, &reference).unwrap_or(f64::NAN),
            mutual_information(&checks, &at_ref_rot).unwrap_or(f64::NAN),
            mutual_information(&checks, &found).unwrap_or(f64::NAN),
        );
        let corrected =
            |t: &Se3| dstcalib::pose::mutual_information_corrected(&checks, t, usize::MAX).unwrap_or(f64::NAN);
        println!(
            "   corrected MI (the search's score): reference rotation + initial translation {:.3}, found {:.3}",
            corrected(&at_ref_rot),
            corrected(&found)
        );
        // The grid's score (8000 points a frame) within a grid half-cell of the reference
        // rotation: what the grid can see of the true optimum.
        let grid = |t: &Se3| dstcalib::pose::mutual_information_corrected(&checks, t, 8000).unwrap_or(f64::NAN);
        let near: Vec<f64> = [-1.0, 0.0, 1.0]
            .iter()
            .flat_map(|&y| [-1.0, 0.0, 1.0].map(move |p| (y, p)))
            .flat_map(|(y, p)| [-1.0, 0.0, 1.0].map(move |r| (y, p, r)))
            .map(|(y, p, r)| grid(&dstcalib::pose::turned_about_camera_centre(&at_ref_rot, y, p, r)))
            .collect();
        println!(
            "   grid score: at the reference rotation {:.3}, ±1° about it {:.3}..{:.3}, found {:.3}",
            grid(&at_ref_rot),
            near.iter().cloned().fold(f64::INFINITY, f64::min),
            near.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            grid(&found)
        );
        let in_view = |t: &Se3| -> usize {
            let mut out = Vec::new();
            frames
                .iter()
                .map(|f| {
                    dstcalib::pose::points_in_view(&f.points, t, &f.camera, f32::INFINITY, &mut out);
                    out.len()
                })
                .sum()
        };
        println!("   points in view: reference rotation {}, found {}", in_view(&at_ref_rot), in_view(&found));
        println!("   start off by yaw {:+.1}° pitch {:+.1}° roll {:+.1}°", e0.yaw_deg, e0.pitch_deg, e0.roll_deg);
        println!("   found off by yaw {:+.1}° pitch {:+.1}° roll {:+.1}°", e.yaw_deg, e.pitch_deg, e.roll_deg);
        errs.push(e.e_r_deg);
    }
    errs.sort_by(f64::total_cmp);
    println!("median {:.2}°, max {:.2}°", errs[errs.len() / 2], errs[errs.len() - 1]);
}
