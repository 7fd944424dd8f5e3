//! The Chamfer pose estimator converges with true depth (docs/method.md §7 measured 0.08° / 8 mm on
//! the real frames with true LiDAR depth in place of the network's). Here: synthetic
//! kitti-left, exact camera depth back-projected every 4th pixel, every 3rd LiDAR point, the
//! default estimator (point-to-plane residuals along Q's normals, extrapolated steps, 2048
//! correspondences per direction and frame).

use dstcalib::geometry::{backproject_depth, sample_perturbation, PerturbRange};
use dstcalib::metrics::extrinsic_error;
use dstcalib::pose::{estimate, PeConfig, PeFrame};
use dstcalib::sources::{Source, SynthSource};
use rand::SeedableRng;

fn window(src: &SynthSource, frames: &[usize]) -> Vec<PeFrame> {
    frames
        .iter()
        .map(|&i| {
            let f = src.frame(i).unwrap();
            let truth = f.synthetic.unwrap();
            let mut q = Vec::new();
            backproject_depth(&truth.depth_m, &f.camera, 4, &mut q);
            q.retain(|p| p.z < 60.0);
            PeFrame::new(&f.points, &q, f.camera, 3).unwrap()
        })
        .collect()
}

#[test]
fn pose_estimator_converges_with_true_depth() {
    let src = SynthSource::open("kitti-left,seed=6", None).unwrap();
    let frames = window(&src, &[0, 5, 10]);
    let gt = src.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    for seed in 0..3 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let init = sample_perturbation(&mut rng, PerturbRange::new(5.0, 0.3)).apply(&gt);
        // PE_BETA / PE_TRUNC let a developer measure other variants.
        let beta: f64 = std::env::var("PE_BETA").ok().and_then(|v| v.parse().ok()).unwrap_or(0.5);
        let trunc: f32 = std::env::var("PE_TRUNC").ok().and_then(|v| v.parse().ok()).unwrap_or(0.5);
        // PE_BUDGET / PE_TOL: the correspondence budget and the step tolerance.
        let budget: usize = std::env::var("PE_BUDGET")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(PeConfig::default().max_correspondences);
        let tol: f64 =
            std::env::var("PE_TOL").ok().and_then(|v| v.parse().ok()).unwrap_or(PeConfig::default().step_tolerance);
        // PE_P2P=1: the plain point-to-point estimator (stalls at ~0.15° / 5 cm here, crawling).
        let p2p = std::env::var("PE_P2P").is_ok_and(|v| v == "1");
        let cfg = PeConfig {
            truncate_m: Some(trunc),
            translation_prior: 0.0,
            beta,
            max_correspondences: budget,
            step_tolerance: tol,
            point_to_plane: !p2p,
            extrapolate: !p2p,
            ..Default::default()
        };
        eprintln!("loss at GT {:.4}", dstcalib::pose::window_loss(&frames, &gt, &gt.translation(), &cfg));
        let t0 = std::time::Instant::now();
        let r = estimate(&frames, &init, &cfg);
        eprintln!("estimate: {:.0} ms", t0.elapsed().as_secs_f64() * 1e3);
        let before = extrinsic_error(&init, &gt);
        let after = extrinsic_error(&r.camera_from_lidar, &gt);
        eprintln!(
            "seed {seed}: {:.3}° / {:.3} m -> {:.3}° / {:.3} m in {} iterations (loss {:.4} -> {:.4})",
            before.e_r_deg, before.e_t_m, after.e_r_deg, after.e_t_m, r.iterations, r.loss_initial, r.loss_final
        );
        // Measured 0.017-0.025° / 4-5 mm in 4-6 iterations. Point-to-point (PE_P2P=1) ends at
        // ~0.15° / 5 cm after 30: each step stops short at the nearest neighbours it was
        // linearised at (a sign error in the point-to-plane Jacobian or in the normals fails
        // this too).
        if !p2p {
            assert!(after.e_r_deg < 0.08 && after.e_t_m < 0.015, "seed {seed}: {after:?}");
            assert!(r.iterations <= 12, "seed {seed}: {} iterations", r.iterations);
        }
        assert!(after.e_r_deg < before.e_r_deg && after.e_t_m < before.e_t_m);
        assert!(r.loss_final < r.loss_initial);
    }
}
