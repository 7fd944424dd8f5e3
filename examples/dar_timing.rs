//! Where one frame's DAR time goes (a profiling aid; the numbers that count are the criterion
//! benches). `DSTCALIB_DATA=../shared/data cargo run --release --example dar_timing [-- --with-model]`;
//! `--with-model` runs the depth network on the same thread first (see
//! `nn::clear_upper_vector_state`).
use dstcalib::dar::{collect_anchors, fit_dar, fit_disparity_lsq, DarConfig};
use dstcalib::geometry::{project_zbuffer, ZBuffer};
use dstcalib::sources::open_source;
use std::time::Instant;

fn main() {
    // As every dstcalib process does (the allocator keeps freed memory; tract's kernels).
    dstcalib::tune_process();
    let data = std::path::PathBuf::from(std::env::var_os("DSTCALIB_DATA").expect("set DSTCALIB_DATA"));
    let src = open_source(&format!("kitti-raw:{}", data.join("kitti_raw_2011_09_26").display()), None).unwrap();
    let frame = src.frame(0).unwrap();
    let reference = frame.reference.as_ref().unwrap().camera_from_lidar;
    let mut zb = ZBuffer::for_camera(&frame.camera);
    project_zbuffer(&frame.points, &reference, &frame.camera, &mut zb);
    let rel: Vec<f32> = zb
        .depth_m
        .iter()
        .enumerate()
        .map(|(i, d)| if *d > 0.0 { (1.0 - 1.0 / d).clamp(0.0, 1.0) } else { (i % 1000) as f32 / 1000.0 })
        .collect();
    if std::env::args().any(|a| a == "--with-model") {
        let card = dstcalib::depth::ModelCard::read(std::path::Path::new("tests/fixtures/pydnet_card.toml")).unwrap();
        let mut model =
            dstcalib::depth::DepthModel::load(&data.join("../models/mobile_pydnet_kitti.onnx"), card).unwrap();
        model.relative_depth(&frame.image, &mut dstcalib::depth::RelativeDepth::default()).unwrap();
        println!("ran the depth model first");
    }
    let mut anchors = Vec::new();
    let mut metric = vec![0.0f32; rel.len()];
    let n = 50;
    let t = Instant::now();
    for _ in 0..n {
        collect_anchors(&rel, &zb, |_| true, &mut anchors);
    }
    println!("collect_anchors: {:.3} ms ({} anchors)", t.elapsed().as_secs_f64() * 1e3 / n as f64, anchors.len());
    let t = Instant::now();
    let mut m = None;
    for _ in 0..n {
        m = fit_disparity_lsq(&anchors).ok();
    }
    println!("fit lsq: {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let t = Instant::now();
    for _ in 0..n {
        m.as_ref().unwrap().apply(&rel, &mut metric);
    }
    println!("apply lsq: {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let t = Instant::now();
    let mut f = None;
    for _ in 0..n {
        f = fit_dar(&anchors, &DarConfig::default()).mapping;
    }
    println!("fit dar: {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let t = Instant::now();
    for _ in 0..n {
        f.as_ref().unwrap().apply(&rel, &mut metric);
    }
    println!("apply dar: {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
}
