//! The depth-free scores along single-axis sweeps from the reference rotation (camera centre
//! fixed) on synthetic frames: how wide each basin is and where the spurious optima sit.
//!
//! `cargo run --release --example global_landscape -- [FRAMES] [SOURCE]`

use dstcalib::calibrate::SensorFrame;
use dstcalib::pose::{edge_score, mutual_information, turned_about_camera_centre, CheckFrame};
use dstcalib::sources::open_source;

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let n: usize = a.first().map_or(5, |s| s.parse().unwrap());
    let spec = a.get(1).cloned().unwrap_or_else(|| "synth:kitti-left,seed=1".into());
    let source = open_source(&spec, None).unwrap();
    let frames: Vec<SensorFrame> = (0..n).map(|i| SensorFrame::load(source.as_ref(), i * 3).unwrap()).collect();
    let reference = frames[0].reference.unwrap();
    let checks: Vec<CheckFrame> = frames.iter().map(|f| CheckFrame::new(&f.points, &f.image, &f.camera)).collect();
    for (axis, name) in ["yaw", "pitch", "roll"].iter().enumerate() {
        println!("{name}: offset  edge  MI");
        for k in -10..=10 {
            let mut d = [0.0; 3];
            d[axis] = f64::from(k) * 3.0;
            let t = turned_about_camera_centre(&reference, d[0], d[1], d[2]);
            println!(
                "  {:+5.1}  {:.3}  {:.3}",
                d[axis],
                edge_score(&checks, &t).unwrap_or(f64::NAN),
                mutual_information(&checks, &t).unwrap_or(f64::NAN)
            );
        }
    }
}
