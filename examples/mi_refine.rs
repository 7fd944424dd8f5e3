//! Measures the MI rotation refinement on the real KITTI frames from seeded 5° draws
//! (does MI help as a final refinement?).
//! `DSTCALIB_DATA=../shared/data cargo run --release --example mi_refine`
use dstcalib::geometry::{sample_perturbation, PerturbRange};
use dstcalib::metrics::extrinsic_error;
use dstcalib::pose::{edge_score, refine_rotation_mi, CheckFrame};
use dstcalib::sources::open_source;
use rand::SeedableRng;

fn main() {
    let data = std::path::PathBuf::from(std::env::var_os("DSTCALIB_DATA").expect("set DSTCALIB_DATA"));
    let src = open_source(&format!("kitti-raw:{}", data.join("kitti_raw_2011_09_26").display()), None).unwrap();
    let frames: Vec<CheckFrame> = (0..src.len())
        .map(|i| {
            let f = src.frame(i).unwrap();
            CheckFrame::new(&f.points, &f.image, &f.camera)
        })
        .collect();
    let gt = src.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let (mut sum_before, mut sum_after, mut improved) = (0.0, 0.0, 0);
    let n = 10;
    for seed in 0..n {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let init = sample_perturbation(&mut rng, PerturbRange::new(5.0, 0.5)).apply(&gt);
        let t = std::time::Instant::now();
        let refined = refine_rotation_mi(&frames, &init, 1.0, 0.05);
        let (b, a) = (extrinsic_error(&init, &gt), extrinsic_error(&refined, &gt));
        println!(
            "seed {seed}: e_r {:.3}° -> {:.3}°, e_t {:.3} -> {:.3} m, edge {:.4} -> {:.4} ({:.1} s)",
            b.e_r_deg,
            a.e_r_deg,
            b.e_t_m,
            a.e_t_m,
            edge_score(&frames, &init).unwrap(),
            edge_score(&frames, &refined).unwrap(),
            t.elapsed().as_secs_f64()
        );
        sum_before += b.e_r_deg;
        sum_after += a.e_r_deg;
        improved += usize::from(a.e_r_deg < b.e_r_deg);
    }
    println!("mean e_r {:.3}° -> {:.3}°, improved {improved}/{n}", sum_before / n as f64, sum_after / n as f64);
}
