//! The depth-free checks' landscape around a synthetic rig's ground truth: the edge score and
//! mutual information over a window of frames, with the rotation turned about one camera axis
//! (yaw about y, pitch about x, roll about z) from -1° to +1°, and each axis' argmax. A check
//! whose optimum sits off zero biases every rotation it polishes or judges.
//!
//! `cargo run --release --example check_landscape -- [SOURCE] [FRAMES]` (default
//! `synth:kitti-right`, 10 frames).

use dstcalib::geometry::Se3;
use dstcalib::pose::{edge_score, mutual_information, CheckFrame};
use dstcalib::sources::open_source;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let spec = args.get(1).cloned().unwrap_or("synth:kitti-right".into());
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(10);
    let source = open_source(&spec, None)?;
    let mut checks = Vec::new();
    let mut reference = None;
    for i in 0..n.min(source.len()) {
        let f = source.frame(i)?;
        reference = reference.or(f.reference.as_ref().map(|r| r.camera_from_lidar));
        checks.push(CheckFrame::new(&f.points, &f.image, &f.camera));
    }
    let reference = reference.ok_or_else(|| anyhow::anyhow!("{spec} has no reference"))?;
    println!("{spec}, {} frames: the checks with the reference turned about one camera axis", checks.len());
    for (axis, name) in [(1usize, "yaw"), (0, "pitch"), (2, "roll")] {
        let mut best = (f64::MIN, 0.0, f64::MIN, 0.0);
        let mut best_sum = (f64::MIN, 0.0);
        let (e0, m0) = (
            edge_score(&checks, &reference).unwrap_or(f64::NAN),
            mutual_information(&checks, &reference).unwrap_or(f64::NAN),
        );
        let mut line = String::new();
        for k in -20..=20 {
            let deg = f64::from(k) * 0.05;
            let mut v = nalgebra::Vector3::zeros();
            v[axis] = deg.to_radians();
            let t = Se3::from_rotation_vector(v, nalgebra::Vector3::zeros()) * reference;
            let e = edge_score(&checks, &t).unwrap_or(f64::NAN);
            let m = mutual_information(&checks, &t).unwrap_or(f64::NAN);
            if e > best.0 {
                best.0 = e;
                best.1 = deg;
            }
            if e / e0 + m / m0 > best_sum.0 {
                best_sum = (e / e0 + m / m0, deg);
            }
            if m > best.2 {
                best.2 = m;
                best.3 = deg;
            }
            if k % 4 == 0 {
                line.push_str(&format!(" {deg:+.1}:{e:.4}/{m:.4}"));
            }
        }
        println!(
            "{name:>5}: edge argmax {:+.2}°, MI argmax {:+.2}°, edge/edge0 + MI/MI0 argmax {:+.2}° |{line}",
            best.1, best.3, best_sum.1
        );
    }
    Ok(())
}
