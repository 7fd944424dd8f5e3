//! DAR on the real KITTI frames with oracle relative depths: it must reach AbsRel < 0.01.

mod common;

use common::data_dir;
use dstcalib::dar::DarConfig;
use dstcalib::dar_eval::DarEvaluator;
use dstcalib::depth::RelativeDepth;
use dstcalib::geometry::{project_zbuffer, ZBuffer};
use dstcalib::sources::open_source;

/// d^C from the true LiDAR depth through a monotone map whose inverse is convex.
fn oracle(zb: &ZBuffer, f: impl Fn(f32) -> f32) -> RelativeDepth {
    let vals: Vec<f32> = zb.depth_m.iter().map(|&z| if z > 0.0 { f(z) } else { f32::NAN }).collect();
    let (lo, hi) = vals
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    RelativeDepth {
        width: zb.width,
        height: zb.height,
        values: vals.iter().map(|v| if v.is_finite() { (v - lo) / (hi - lo) } else { f32::NAN }).collect(),
    }
}

#[test]
fn dar_with_oracle_depth_reaches_abs_rel_below_one_percent() {
    let Some(d) = data_dir("dar_with_oracle_depth_reaches_abs_rel_below_one_percent") else { return };
    let src = open_source(&format!("kitti-raw:{}", d.join("kitti_raw_2011_09_26").display()), None).unwrap();
    // Inverse depth (disparity, the convex case of docs/method.md §2) and log depth.
    for (name, f) in [("inverse", (|z: f32| -1.0 / z) as fn(f32) -> f32), ("log", |z: f32| z.ln())] {
        let mut eval = DarEvaluator::new(DarConfig::default());
        let mut zb = ZBuffer::new(1, 1);
        for i in (0..src.len()).step_by(3) {
            let frame = src.frame(i).unwrap();
            let reference = frame.reference.as_ref().unwrap().camera_from_lidar;
            project_zbuffer(&frame.points, &reference, &frame.camera, &mut zb);
            let rel = oracle(&zb, f);
            eval.add_frame(&frame.name, &frame.points, &rel, &frame.camera, &reference, &reference);
        }
        let (at_ref, _, rows) = eval.finish();
        eprintln!(
            "oracle {name}: paper DAR AbsRel {:.4}, robust {:.4}, least squares {:.4}",
            at_ref.dar.abs_rel, at_ref.dar_robust.abs_rel, at_ref.affine.abs_rel
        );
        assert!(at_ref.dar.abs_rel < 0.01, "{name}: paper DAR AbsRel {} ({rows:?})", at_ref.dar.abs_rel);
        assert!(at_ref.dar_robust.abs_rel < 0.01, "{name}: robust DAR AbsRel {}", at_ref.dar_robust.abs_rel);
        assert_eq!(at_ref.dar.failed_frames, 0);
    }
}
