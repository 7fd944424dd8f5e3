//! Does a 6-DoF coordinate search on the depth-free checks recover translation on synthetic
//! frames? Starts at the reference rotation turned ~1° with translation errors drawn as in
//! 2*[±30°, ±0.5 m]; prints e_r / e_t before and after for MI, the edge score, and MI then
//! the edge score.
//!
//! `cargo run --release --example six_dof_probe -- [TRIALS] [FRAMES] [SOURCE]`

use dstcalib::calibrate::SensorFrame;
use dstcalib::geometry::{sample_perturbation, PerturbRange, Perturbation, Se3};
use dstcalib::metrics::extrinsic_error;
use dstcalib::pose::{edge_score, mutual_information, refine_pose, CheckFrame};
use dstcalib::sources::open_source;
use rand::SeedableRng;

fn search(frames: &[CheckFrame], init: &Se3, score: impl Fn(&[CheckFrame], &Se3) -> Option<f64>) -> Se3 {
    refine_pose(frames, init, score, 0.5, 0.1, 0.05)
}

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let trials: u64 = a.first().map_or(6, |s| s.parse().unwrap());
    let n: usize = a.get(1).map_or(10, |s| s.parse().unwrap());
    let spec = a.get(2).cloned().unwrap_or_else(|| "synth:kitti-left,seed=0".into());
    let source = open_source(&spec, None).unwrap();
    let frames: Vec<SensorFrame> = (0..n).map(|i| SensorFrame::load(source.as_ref(), i * 3).unwrap()).collect();
    let reference = frames[0].reference.unwrap();
    let checks: Vec<CheckFrame> = frames.iter().map(|f| CheckFrame::new(&f.points, &f.image, &f.camera)).collect();
    let range = PerturbRange::new(30.0, 0.5);
    for k in 0..trials {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10 + k);
        let d = sample_perturbation(&mut rng, range).to_se3();
        let p = sample_perturbation(&mut rng, range).to_se3() * d;
        // The translation error of the draw, a 1° rotation error.
        let small = Perturbation { yaw_deg: 0.7, pitch_deg: -0.5, roll_deg: 0.5, translation_m: [0.0; 3] }.to_se3();
        let init = Se3::from_parts(small.rotation() * reference.rotation(), reference.translation() + p.translation());
        let mi = search(&checks, &init, mutual_information);
        let ed = search(&checks, &init, edge_score);
        let both = search(&checks, &mi, edge_score);
        let show = |t: &Se3| {
            let e = extrinsic_error(t, &reference);
            format!("{:.2}°/{:.3} m (x {:+.3} y {:+.3} z {:+.3})", e.e_r_deg, e.e_t_m, e.x_m, e.y_m, e.z_m)
        };
        println!("trial {k}: init {}  MI {}  edges {}  MI+edges {}", show(&init), show(&mi), show(&ed), show(&both));
    }
}
