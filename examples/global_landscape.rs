//! The depth-free scores along single-axis sweeps from the reference rotation (camera centre
//! fixed) on synthetic frames: how wide each basin is and where the spurious optima sit.
//!
//! `cargo run --release --example global_landscape -- [FRAMES] [SOURCE]`

use dstcalib::calibrate::SensorFrame;
use dstcalib::geometry::{Perturbation, Se3};
use dstcalib::pose::{edge_score, mutual_information, CheckFrame};
use dstcalib::sources::open_source;

fn rotated(init: &Se3, d: [f64; 3]) -> Se3 {
    let p = Perturbation { yaw_deg: d[0], pitch_deg: d[1], roll_deg: d[2], translation_m: [0.0; 3] }.to_se3();
    let centre = -(init.rotation().inverse() * init.translation());
    let r = p.rotation() * init.rotation();
    Se3::from_parts(r, -(r * centre))
}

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
            let t = rotated(&reference, d);
            println!(
                "  {:+5.1}  {:.3}  {:.3}",
                d[axis],
                edge_score(&checks, &t).unwrap_or(f64::NAN),
                mutual_information(&checks, &t).unwrap_or(f64::NAN)
            );
        }
    }
}
