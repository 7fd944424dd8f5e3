//! Rotation refinement by the depth-free checks (edge score, MI) from seeded draws, on the
//! synthetic kitti-left rig and (with DSTCALIB_DATA) the real KITTI frames (does either
//! help as a final refinement?).
//! `DSTCALIB_DATA=../shared/data cargo run --release --example check_refine -- [DEG] [M] [N]`
use dstcalib::geometry::{sample_perturbation, PerturbRange};
use dstcalib::metrics::extrinsic_error;
use dstcalib::pose::{edge_score, mutual_information, refine_rotation_bounded, CheckFrame};
use dstcalib::sources::open_source;
use rand::SeedableRng;

fn measure(name: &str, spec: &str, frames: usize, deg: f64, m: f64, n: u64, bound: f64) {
    let src = open_source(spec, None).unwrap();
    let checks: Vec<CheckFrame> = (0..frames.min(src.len()))
        .map(|i| {
            let f = src.frame(i).unwrap();
            let (cam, img, _) = f.undistorted().unwrap();
            CheckFrame::new(&f.points, &img, &cam)
        })
        .collect();
    let gt = src.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let mut sums = [0.0f64; 4];
    let mut improved = [0usize; 3];
    for seed in 0..n {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let init = sample_perturbation(&mut rng, PerturbRange::new(deg, m)).apply(&gt);
        let t = std::time::Instant::now();
        let e = refine_rotation_bounded(&checks, &init, edge_score, 0.5, 0.05, bound);
        let te = t.elapsed().as_secs_f64();
        let mi = refine_rotation_bounded(&checks, &init, mutual_information, 0.5, 0.05, bound);
        let chain = refine_rotation_bounded(&checks, &mi, edge_score, 0.25, 0.05, 1.0);
        let ac = extrinsic_error(&chain, &gt);
        sums[3] += ac.e_r_deg;
        improved[2] += usize::from(ac.e_r_deg < extrinsic_error(&init, &gt).e_r_deg);
        let (b, ae, am) = (extrinsic_error(&init, &gt), extrinsic_error(&e, &gt), extrinsic_error(&mi, &gt));
        println!(
            "{name} seed {seed}: e_r {:.3}° -> edges {:.3}° / MI {:.3}° / MI+edges {:.3}°  (e_t {:.3} m kept; edges {te:.1} s)",
            b.e_r_deg, ae.e_r_deg, am.e_r_deg, ac.e_r_deg, b.e_t_m
        );
        sums[0] += b.e_r_deg;
        sums[1] += ae.e_r_deg;
        sums[2] += am.e_r_deg;
        improved[0] += usize::from(ae.e_r_deg < b.e_r_deg);
        improved[1] += usize::from(am.e_r_deg < b.e_r_deg);
    }
    let k = n as f64;
    println!(
        "{name} (bound {bound}°): mean e_r {:.3}° -> edges {:.3}° ({}/{n} improved), MI {:.3}° ({}/{n} improved), MI then edges {:.3}° ({}/{n} improved)",
        sums[0] / k,
        sums[1] / k,
        improved[0],
        sums[2] / k,
        improved[1],
        sums[3] / k,
        improved[2]
    );
}

fn main() {
    let args: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().unwrap()).collect();
    let (deg, m, n) =
        (*args.first().unwrap_or(&5.0), *args.get(1).unwrap_or(&0.0), *args.get(2).unwrap_or(&8.0) as u64);
    let bound = *args.get(3).unwrap_or(&1.0);
    measure("synthetic kitti-left", "synth:kitti-left,seed=3", 10, deg, m, n, bound);
    if let Some(d) = std::env::var_os("DSTCALIB_DATA") {
        let spec = format!("kitti-raw:{}", std::path::Path::new(&d).join("kitti_raw_2011_09_26").display());
        measure("KITTI raw", &spec, 10, deg, m, n, bound);
    }
}
