//! One ONNX network on tract in a loop, for profiling (`perf record`) and quick timing:
//! `cargo run --release --example net_timing -- FILE.onnx 1,3,256,512 [RUNS] [THREADS]`.

use dstcalib::nn::{deterministic_input, set_threads, Network};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    dstcalib::tune_process();
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 3, "usage: net_timing FILE.onnx 1,3,H,W [RUNS] [THREADS]");
    let shape: Vec<usize> = args[2].split(',').map(str::parse).collect::<Result<_, _>>()?;
    let runs: usize = args.get(3).map_or(Ok(20), |s| s.parse())?;
    set_threads(args.get(4).map_or(Ok(1), |s| s.parse())?);
    let net = Network::load(std::path::Path::new(&args[1]), &shape)?;
    let x = deterministic_input(shape.iter().product());
    net.run(&shape, &x)?;
    let mut ms = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        std::hint::black_box(net.run(&shape, &x)?);
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    println!("{}: median {:.2} ms over {runs} runs (fastest {:.2})", args[1], ms[ms.len() / 2], ms[0]);
    Ok(())
}
