//! Tunes the simulated monocular depth: the Spearman band test's measure (kitti-left seed 2,
//! every third of frames 0-27, exact inverse depth at LiDAR pixels) and the DAR target test's
//! AbsRel (seed 1, the same frames, at the reference) for a preset with overrides.
//!
//! `cargo run --release --example mono_tune -- good noise=0.05 outlier_fraction=0.06`
//! (`SPEARMAN_SOURCE=nuscenes-front,seed=0 SPEARMAN_FRAMES=30` for the Spearman over other frames,
//! `DAR_FRAMES=30` for DAR over frames 0..30 of seed 1, `FRAME_STEP=3` for every third of them)

use dstcalib::dar::DarConfig;
use dstcalib::dar_eval::DarEvaluator;
use dstcalib::depth::{DepthSource, RelativeDepth};
use dstcalib::sources::spearman_at_lidar_pixels;
use dstcalib::sources::{Source, SynthSource};
use dstcalib::synth::mono_preset;

fn main() {
    let mut args = std::env::args().skip(1);
    let preset = args.next().unwrap_or_else(|| "good".into());
    let mut p = mono_preset(&preset).expect("preset");
    for kv in args {
        let (k, v) = kv.split_once('=').expect("key=value");
        let x: f32 = v.parse().expect("number");
        match k {
            "smooth_amplitude" => p.smooth_amplitude = x,
            "smooth_cycles" => p.smooth_cycles = x,
            "object_bias" => p.object_bias = x,
            "flatten_beyond_m" => p.flatten_beyond_m = x,
            "noise" => p.noise = x,
            "edge_blur_px" => p.edge_blur_px = x as u32,
            "outlier_fraction" => p.outlier_fraction = x,
            "outlier_amplitude" => p.outlier_amplitude = x,
            _ => panic!("unknown key {k}"),
        }
    }
    // SPEARMAN_SOURCE=synth-spec and SPEARMAN_FRAMES=N widen the Spearman measure.
    let step: usize = std::env::var("FRAME_STEP").map_or(1, |s| s.parse().expect("frame step"));
    let spec = std::env::var("SPEARMAN_SOURCE").unwrap_or_else(|_| "kitti-left,seed=2".into());
    let frames: Vec<usize> = match std::env::var("SPEARMAN_FRAMES") {
        Ok(n) => (0..n.parse().expect("frame count")).map(|i: usize| i * step).collect(),
        Err(_) => (0..10).map(|i| i * 3).collect(),
    };
    let src = SynthSource::open(&spec, None).unwrap();
    let mut rhos = Vec::new();
    for i in frames {
        rhos.push(spearman_at_lidar_pixels(&src.frame(i).unwrap(), &p).expect("synthetic frame"));
    }
    let rho = rhos.iter().sum::<f64>() / rhos.len() as f64;
    let src = SynthSource::open("kitti-left,seed=1", None).unwrap();
    let mut depth = DepthSource::Simulated { preset: preset.clone(), params: p, seed: 3 };
    let mut eval = DarEvaluator::new(DarConfig::default());
    let mut rel = RelativeDepth::default();
    let dar_frames: Vec<usize> = match std::env::var("DAR_FRAMES") {
        Ok(n) => (0..n.parse().expect("frame count")).map(|i: usize| i * step).collect(),
        Err(_) => (0..10).map(|i| i * 3).collect(),
    };
    for i in dar_frames {
        let f = src.frame(i).unwrap();
        depth.relative_depth(i, &f.image, f.synthetic.as_ref(), &mut rel).unwrap();
        let gt = f.reference.as_ref().unwrap().camera_from_lidar;
        eval.add_frame(&f.name, &f.points, &rel, &f.camera, &gt, &gt);
    }
    let (at_ref, _, _) = eval.finish();
    println!(
        "{p:?}\nSpearman {rho:.4} {rhos:.3?}  DAR {:.4} robust {:.4} lsq {:.4}",
        at_ref.dar.abs_rel, at_ref.dar_robust.abs_rel, at_ref.affine.abs_rel
    );
}
