//! The depth-free checks prefer the reference extrinsic to a 2° error, on the real KITTI
//! frames and on a synthetic drive (docs/method.md §7 measured both on the real frames).

mod common;

use common::data_dir;
use dstcalib::geometry::{perturbation_of_size, Se3};
use dstcalib::pose::{checks_combined, edge_score, mutual_information, CheckFrame};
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

/// Where `score` is highest with `reference` turned about each camera axis (yaw about y, pitch
/// about x, roll about z) over ±1° in steps of 0.05°, degrees.
fn argmax_per_axis(reference: &Se3, score: &dyn Fn(&Se3) -> f64) -> [f64; 3] {
    [1usize, 0, 2].map(|axis| {
        let mut best = (f64::MIN, 0.0);
        for k in -20..=20 {
            let deg = f64::from(k) * 0.05;
            let mut v = nalgebra::Vector3::zeros();
            v[axis] = deg.to_radians();
            let s = score(&(Se3::from_rotation_vector(v, nalgebra::Vector3::zeros()) * *reference));
            if s > best.0 {
                best = (s, deg);
            }
        }
        best.1
    })
}

/// The polish's last step maximises both checks together (`pose::checks_combined`) because
/// each alone peaks off the truth on some recordings: MI in pitch on the real drive, the edge
/// score in yaw on the synthetic right camera (0.54 m from the LiDAR). Bugs caught: a combined
/// score that follows one check's bias, and a change that removes the reason for it (then the
/// polish could go back to one check).
#[test]
fn both_checks_together_peak_at_the_reference_where_each_alone_does_not() {
    let Some(d) = data_dir("both_checks_together_peak_at_the_reference_where_each_alone_does_not") else { return };
    let real = open_source(&format!("kitti-raw:{}", d.join("kitti_raw_2011_09_26").display()), None).unwrap();
    let synth = SynthSource::open("kitti-right,frames=20", None).unwrap();
    let cases: [(&dyn Source, usize, usize, &str); 2] = [
        (real.as_ref(), 30, 1, "real KITTI, MI off in pitch"),
        (&synth, 20, 0, "synthetic kitti-right, edge off in yaw"),
    ];
    for (src, n, biased_axis, label) in cases {
        let window: Vec<CheckFrame> = (0..n)
            .map(|i| {
                let f = src.frame(i).unwrap();
                CheckFrame::new(&f.points, &f.image, &f.camera)
            })
            .collect();
        let reference = src.frame(0).unwrap().reference.unwrap().camera_from_lidar;
        let (e0, m0) = (edge_score(&window, &reference).unwrap(), mutual_information(&window, &reference).unwrap());
        let both = argmax_per_axis(&reference, &|t| checks_combined(&window, t, e0, m0).unwrap());
        let edge = argmax_per_axis(&reference, &|t| edge_score(&window, t).unwrap());
        let mi = argmax_per_axis(&reference, &|t| mutual_information(&window, t).unwrap());
        eprintln!("{label}: argmax yaw/pitch/roll: both {both:?}, edge {edge:?}, MI {mi:?}");
        assert!(both.iter().all(|d| d.abs() <= 0.15 + 1e-9), "{label}: both checks peak at {both:?}");
        let alone = if biased_axis == 1 { mi[1] } else { edge[0] };
        assert!(alone.abs() >= 0.3 - 1e-9, "{label}: the check alone is no longer off ({edge:?}, {mi:?})");
    }
}
