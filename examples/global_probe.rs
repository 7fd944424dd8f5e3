//! The global rotation search on synthetic frames from 2*[±30°, ±0.5 m] starts: where it
//! lands against the reference, and how long it takes.
//!
//! `cargo run --release --example global_probe -- [TRIALS] [FRAMES] [SOURCE]`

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
    let n: usize = a.get(1).map_or(5, |s| s.parse().unwrap());
    let spec = a.get(2).cloned().unwrap_or_else(|| "synth:kitti-left,seed=1".into());
    let source = open_source(&spec, None).unwrap();
    let frames: Vec<SensorFrame> = (0..n).map(|i| SensorFrame::load(source.as_ref(), i * 3).unwrap()).collect();
    let reference = frames[0].reference.unwrap();
    let checks: Vec<CheckFrame> = frames.iter().map(|f| CheckFrame::new(&f.points, &f.image, &f.camera)).collect();
    let range = PerturbRange::new(30.0, 0.5);
    let mut errs = Vec::new();
    for k in 0..trials {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10 + k);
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
            "   edge score: reference {:.3}, reference rotation + initial translation {:.3}, found {:.3}; MI {:.3} / {:.3} / {:.3}",
            edge_score(&checks, &reference).unwrap_or(f64::NAN),
            edge_score(&checks, &at_ref_rot).unwrap_or(f64::NAN),
            edge_score(&checks, &found).unwrap_or(f64::NAN),
            mutual_information(&checks, &reference).unwrap_or(f64::NAN),
            mutual_information(&checks, &at_ref_rot).unwrap_or(f64::NAN),
            mutual_information(&checks, &found).unwrap_or(f64::NAN),
        );
        println!("   found off by yaw {:+.1}° pitch {:+.1}° roll {:+.1}°", e.yaw_deg, e.pitch_deg, e.roll_deg);
        errs.push(e.e_r_deg);
    }
    errs.sort_by(f64::total_cmp);
    println!("median {:.2}°, max {:.2}°", errs[errs.len() / 2], errs[errs.len() - 1]);
}
