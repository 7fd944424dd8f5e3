//! The depth-free checks prefer the reference extrinsic to a 2° error, on the real KITTI
//! frames and on a synthetic drive (METHOD §7 measured both on the real frames).

mod common;

use common::data_dir;
use dstcalib::geometry::perturbation_of_size;
use dstcalib::pose::{edge_score, mutual_information, CheckFrame};
use dstcalib::sources::{open_source, Source, SynthSource};
use rand::SeedableRng;

fn check_source(src: &dyn Source, frames: &[usize], label: &str) {
    let window: Vec<CheckFrame> = frames
        .iter()
        .map(|&i| {
            let f = src.frame(i).unwrap();
            CheckFrame::new(&f.points, &f.image, &f.camera)
        })
        .collect();
    assert!(window.iter().all(|f| f.edge_point_count() > 500));
    let reference = src.frame(frames[0]).unwrap().reference.unwrap().camera_from_lidar;
    let e_ref = edge_score(&window, &reference).unwrap();
    let mi_ref = mutual_information(&window, &reference).unwrap();
    let (mut edge_wins, mut mi_wins) = (0, 0);
    for seed in 0..8 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let off = perturbation_of_size(&mut rng, 2.0, 0.0) * reference;
        edge_wins += usize::from(e_ref > edge_score(&window, &off).unwrap());
        mi_wins += usize::from(mi_ref > mutual_information(&window, &off).unwrap());
    }
    eprintln!("{label}: edge score at reference {e_ref:.4} wins {edge_wins}/8; MI {mi_ref:.4} wins {mi_wins}/8");
    assert_eq!(edge_wins, 8, "{label}: edge score preferred a 2° error");
    assert!(mi_wins >= 7, "{label}: MI preferred a 2° error in {} of 8", 8 - mi_wins);
}

#[test]
fn checks_prefer_the_reference_on_real_kitti() {
    let Some(d) = data_dir("checks_prefer_the_reference_on_real_kitti") else { return };
    let src = open_source(&format!("kitti-raw:{}", d.join("kitti_raw_2011_09_26").display()), None).unwrap();
    check_source(src.as_ref(), &[0, 3, 6, 9, 12, 15, 18, 21, 24, 27], "KITTI raw");
}

#[test]
fn checks_prefer_the_ground_truth_on_a_synthetic_drive() {
    let src = SynthSource::open("kitti-left,seed=4", None).unwrap();
    check_source(&src, &[0, 4, 8, 12, 16], "synthetic kitti-left");
}
