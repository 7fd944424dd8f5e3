//! Where a synthetic frame's time goes (a profiling aid; criterion's `benches/synth.rs` gives
//! the numbers that count). `cargo run --release --example synth_timing`
use dstcalib::synth::{rig_preset, SynthFrame, World};
use std::time::Instant;

fn main() {
    // As every dstcalib process does (the allocator keeps freed memory; tract's kernels).
    dstcalib::tune_process();
    let world = World::new(rig_preset("kitti-left").expect("preset"), 0);
    let mut f = SynthFrame::default();
    world.frame(0, &mut f);
    let n = 10;
    let t = Instant::now();
    for i in 0..n {
        world.sweep_only(i, &mut f);
    }
    println!("sweep: {:.1} ms ({} points)", t.elapsed().as_secs_f64() * 1e3 / n as f64, f.points.len());
    let t = Instant::now();
    for i in 0..n {
        world.render_only(i, &mut f);
    }
    println!("render 1242x375: {:.1} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
}
