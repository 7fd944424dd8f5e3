//! Criterion benchmarks of the synthetic world: one 64-beam sweep plus one
//! 1242x375 RGB + exact-depth frame, on one core.
//!
//! `cargo bench --bench synth`

use criterion::{criterion_group, criterion_main, Criterion};
use dstcalib::synth::{rig_preset, SynthFrame, World};

fn bench_synth(c: &mut Criterion) {
    let world = World::new(rig_preset("kitti-left").expect("preset"), 0);
    let mut frame = SynthFrame::default();
    let mut i = 0;
    c.bench_function("synth_kitti_left_frame_hdl64e_sweep_and_1242x375_rgb_depth", |b| {
        b.iter(|| {
            world.frame(i % 30, &mut frame);
            i += 1;
        })
    });
    let mut split = c.benchmark_group("synth_parts");
    split.bench_function("hdl64e_sweep", |b| b.iter(|| world.sweep_only(3, &mut frame)));
    split.bench_function("render_1242x375", |b| b.iter(|| world.render_only(3, &mut frame)));
    split.finish();
}

criterion_group!(benches, bench_synth);
criterion_main!(benches);
