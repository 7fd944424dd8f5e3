//! The coarse rotation search for large initial errors (`--coarse`) and its score.

use dstcalib::geometry::{Perturbation, PinholeCamera, Se3};
use dstcalib::pose::{
    global_rotation_search, mutual_information, mutual_information_corrected, mutual_information_sampled, refine_pose,
    CheckFrame, SearchBox,
};
use dstcalib::sources::{Source, SynthSource};
use image::RgbImage;
use ipc_schemas::PointXYZI;
use rand::{Rng, SeedableRng};

fn window(src: &dyn Source, frames: &[usize]) -> Vec<CheckFrame> {
    frames
        .iter()
        .map(|&i| {
            let f = src.frame(i).unwrap();
            CheckFrame::new(&f.points, &f.image, &f.camera)
        })
        .collect()
}

/// Catches a search that lands on a spurious optimum (the edge score's, 10-14° off on
/// these frames) or that moves the translation it was told to keep.
#[test]
fn the_search_finds_a_twenty_degree_error_on_a_synthetic_drive() {
    let src = SynthSource::open("kitti-left,seed=1", None).unwrap();
    let checks = window(&src, &[0, 6, 12]);
    let reference = src.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let off = Perturbation { yaw_deg: 16.0, pitch_deg: -7.0, roll_deg: 5.0, translation_m: [0.3, -0.1, 0.1] }.to_se3();
    let init = off * reference;
    let start_deg = init.rotation().angle_to(&reference.rotation()).to_degrees();
    let g = global_rotation_search(&checks, &init, SearchBox::default()).expect("the frames have structure");
    let found_deg = g.camera_from_lidar.rotation().angle_to(&reference.rotation()).to_degrees();
    eprintln!(
        "{start_deg:.1}° -> {found_deg:.2}° (MI {:.3} -> {:.3}, runner-up {:.3} at {:.1}°, {} rotations)",
        g.initial_score, g.score, g.runner_up_score, g.runner_up_deg, g.hypotheses
    );
    assert!(start_deg > 15.0);
    assert!(found_deg < 3.0, "the search ended {found_deg:.2}° from the reference");
    assert!(g.score > g.initial_score);
    assert_eq!(g.camera_from_lidar.translation(), init.translation(), "the translation is not searched");
}

/// Catches a search that answers with a rotation when nothing can be scored.
#[test]
fn empty_scans_give_no_search_result() {
    let camera = PinholeCamera::new(320, 96, 300.0, 300.0, 160.0, 48.0);
    let image = RgbImage::from_pixel(320, 96, image::Rgb([90, 90, 90]));
    let checks: Vec<CheckFrame> = (0..3).map(|_| CheckFrame::new(&[], &image, &camera)).collect();
    let bx = SearchBox { yaw_deg: 6.0, pitch_deg: 4.0, roll_deg: 4.0, step_deg: 2.0 };
    assert!(global_rotation_search(&checks, &Se3::identity(), bx).is_none());
}

/// The search's score has its small-sample bias removed: independent reflectance and grey
/// levels read MI from a 32x32 histogram of few points (so rotations that put fewer points
/// into the image scored higher). Miller-Madow removes the first-order term: most of it
/// with a sparse histogram, nearly all of it with a dense one.
#[test]
fn corrected_mi_of_independent_signals_is_near_zero() {
    let mi = |n: usize| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let camera = PinholeCamera::new(100, 100, 100.0, 100.0, 50.0, 50.0);
        let image = RgbImage::from_fn(100, 100, |_, _| {
            let g = rng.gen_range(0..=255u8);
            image::Rgb([g, g, g])
        });
        let points: Vec<PointXYZI> = (0..n)
            .map(|_| PointXYZI::new(rng.gen_range(-4.0..4.0), rng.gen_range(-4.0..4.0), 10.0, rng.gen_range(0.0..1.0)))
            .collect();
        let checks = vec![CheckFrame::new(&points, &image, &camera)];
        let plain = mutual_information(&checks, &Se3::identity()).unwrap();
        let corrected = mutual_information_corrected(&checks, &Se3::identity(), usize::MAX).unwrap();
        eprintln!("MI of {n} independent samples: plug-in {plain:.4}, corrected {corrected:.4}");
        (plain, corrected)
    };
    let (plain, corrected) = mi(1500);
    assert!(plain > 0.2, "the plug-in estimate should show its bias here ({plain:.3})");
    assert!(corrected < 0.5 * plain, "corrected MI {corrected:.3} against plug-in {plain:.3}");
    let (plain, corrected) = mi(50_000);
    assert!(plain > 0.008, "plug-in {plain:.4}");
    assert!(corrected.abs() < 0.2 * plain, "corrected MI {corrected:.4} against plug-in {plain:.4}");
}

/// The stream's 6-DoF MI searches score every third point (`MI_SEARCH_POINTS`). Bugs caught:
/// a sample that is not spread over the sweep (the first N points in scan order cover one
/// azimuth sector, often behind the camera), one that changes the score without a cap, or a
/// sampled search that ends worse than the full one. (Not "where the full one ends": MI is
/// flat in translation, one window's searches end 1-8 cm from the reference, and two searches
/// on slightly different scores stop at different points of that plateau.)
#[test]
fn the_sampled_mi_search_does_as_well_as_the_full_one() {
    let src = SynthSource::open("kitti-left,seed=1", None).unwrap();
    let frames: Vec<usize> = (0..10).map(|k| 3 * k).collect();
    let checks = window(&src, &frames);
    let reference = src.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let off =
        Perturbation { yaw_deg: 0.8, pitch_deg: -0.5, roll_deg: 0.4, translation_m: [0.06, -0.04, 0.05] }.to_se3();
    let init = off * reference;
    assert_eq!(mutual_information_sampled(&checks, &init, usize::MAX), mutual_information(&checks, &init));
    let cap = dstcalib::stages::MI_SEARCH_POINTS;
    let (full, sampled) =
        (mutual_information(&checks, &init).unwrap(), mutual_information_sampled(&checks, &init, cap).unwrap());
    // (Every third point: +0.004, the smaller sample's bias; the first 40k points in scan order: +0.024.)
    assert!((full - sampled).abs() < 0.01, "MI {full:.4} over all points, {sampled:.4} over the sample");
    let a = refine_pose(&checks, &init, mutual_information, 0.8, 0.2, 0.05);
    let b =
        refine_pose(&checks, &init, |f: &[CheckFrame], t: &Se3| mutual_information_sampled(f, t, cap), 0.8, 0.2, 0.05);
    let e0 = dstcalib::metrics::extrinsic_error(&init, &reference);
    let (ea, eb) =
        (dstcalib::metrics::extrinsic_error(&a, &reference), dstcalib::metrics::extrinsic_error(&b, &reference));
    eprintln!(
        "MI {full:.4} / sampled {sampled:.4}; from {:.3}° / {:.3} m: full search {:.3}° / {:.3} m, sampled {:.3}° / {:.3} m",
        e0.e_r_deg, e0.e_t_m, ea.e_r_deg, ea.e_t_m, eb.e_r_deg, eb.e_t_m
    );
    assert!(eb.e_r_deg < ea.e_r_deg + 0.15 && eb.e_t_m < ea.e_t_m + 0.03, "sampled {eb:?}, full {ea:?}");
    assert!(eb.e_r_deg < 0.5 && eb.e_t_m < 0.06, "{eb:?}");
}
