//! Criterion benchmarks of the per-frame core on a real KITTI frame:
//! projecting a full HDL-64E scan into 1242x375, DAR (paper-exact and robust) with the real
//! PyDNet relative depth, and the difference map in the virtual camera.
//!
//! `DSTCALIB_DATA=../shared/data cargo bench --bench core`

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use dstcalib::dar::{collect_anchors, fit_dar, fit_disparity_lsq, fit_robust, Anchor, DarConfig};
use dstcalib::depth::{DepthModel, ModelCard, RelativeDepth};
use dstcalib::diffmap::{difference_map, DiffMapConfig};
use dstcalib::geometry::{project_zbuffer, PinholeCamera, ZBuffer};
use dstcalib::sources::{open_source, Frame};
use std::path::PathBuf;

fn data() -> PathBuf {
    PathBuf::from(std::env::var_os("DSTCALIB_DATA").expect("set DSTCALIB_DATA=../shared/data to run the benchmarks"))
}

fn kitti_frame() -> Frame {
    let src = open_source(&format!("kitti-raw:{}", data().join("kitti_raw_2011_09_26").display()), None).unwrap();
    src.frame(0).unwrap()
}

fn bench_projection(c: &mut Criterion) {
    let frame = kitti_frame();
    let reference = frame.reference.as_ref().unwrap().camera_from_lidar;
    let mut zb = ZBuffer::for_camera(&frame.camera);
    let n = frame.points.len();
    c.bench_function(&format!("project_{}k_points_1242x375", n / 1000), |b| {
        b.iter(|| black_box(project_zbuffer(black_box(&frame.points), &reference, &frame.camera, &mut zb)))
    });
}

fn bench_dar(c: &mut Criterion) {
    let frame = kitti_frame();
    let reference = frame.reference.as_ref().unwrap().camera_from_lidar;
    let card =
        ModelCard::read(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pydnet_card.toml")).unwrap();
    let mut model = DepthModel::load(&data().join("../models/mobile_pydnet_kitti.onnx"), card).unwrap();
    let mut rel = RelativeDepth::default();
    model.relative_depth(&frame.image, &mut rel).unwrap();
    let mut zb = ZBuffer::for_camera(&frame.camera);
    project_zbuffer(&frame.points, &reference, &frame.camera, &mut zb);
    let cfg = DarConfig::default();
    let mut anchors: Vec<Anchor> = Vec::new();
    let mut metric = vec![0.0f32; rel.values.len()];
    // One frame's DAR: anchors from the projection, the fit, the map applied to every pixel.
    c.bench_function("dar_paper_kitti_frame", |b| {
        b.iter(|| {
            collect_anchors(&rel.values, &zb, |_| true, &mut anchors);
            let fit = fit_dar(&anchors, &cfg);
            fit.mapping.unwrap().apply(&rel.values, &mut metric);
            black_box(&metric);
        })
    });
    c.bench_function("dar_robust_kitti_frame", |b| {
        b.iter(|| {
            collect_anchors(&rel.values, &zb, |_| true, &mut anchors);
            let fit = fit_robust(&anchors, &cfg);
            fit.mapping.unwrap().apply(&rel.values, &mut metric);
            black_box(&metric);
        })
    });
    c.bench_function("lsq_disparity_kitti_frame", |b| {
        b.iter(|| {
            collect_anchors(&rel.values, &zb, |_| true, &mut anchors);
            fit_disparity_lsq(&anchors).unwrap().apply(&rel.values, &mut metric);
            black_box(&metric);
        })
    });
    let mut group = c.benchmark_group("depth");
    group.sample_size(10);
    group.bench_function("pydnet_tract_1242x375", |b| b.iter(|| model.relative_depth(&frame.image, &mut rel).unwrap()));
    group.finish();
}

fn bench_diffmap(c: &mut Criterion) {
    let frame = kitti_frame();
    let reference = frame.reference.as_ref().unwrap().camera_from_lidar;
    let vc = PinholeCamera::virtual_camera();
    let mut ldp = ZBuffer::for_camera(&vc);
    project_zbuffer(&frame.points, &reference, &vc, &mut ldp);
    // A camera side that differs from the LiDAR side everywhere the LiDAR has data.
    let cdp: Vec<f32> = ldp
        .depth_m
        .iter()
        .enumerate()
        .map(|(i, d)| if *d > 0.0 { d * (1.0 + 0.01 * (i % 13) as f32) } else { 0.0 })
        .collect();
    let mut out = vec![0.0f32; 3 * cdp.len()];
    let cfg = DiffMapConfig::default();
    c.bench_function("diffmap_256x512", |b| {
        b.iter(|| difference_map(black_box(&ldp.depth_m), black_box(&cdp), &cfg, &mut out))
    });
}

criterion_group!(benches, bench_projection, bench_dar, bench_diffmap);
criterion_main!(benches);
