//! Where tract spends an ONNX network's time, node by node (to compare tract with
//! onnxruntime): `cargo run --release --example net_profile -- FILE.onnx 1,3,256,512 [RUNS]`.
//! Prints the optimised plan's nodes by total time over RUNS runs (after one warm-up), each
//! with its op, and the sum per op kind.

use std::collections::BTreeMap;
use std::time::Instant;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::{eval, SimpleState};

fn main() -> anyhow::Result<()> {
    dstcalib::tune_process();
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 3, "usage: net_profile FILE.onnx 1,3,H,W [RUNS]");
    let shape: Vec<usize> = args[2].split(',').map(str::parse).collect::<Result<_, _>>()?;
    let runs: usize = args.get(3).map_or(Ok(20), |s| s.parse())?;
    let plan = tract_onnx::onnx()
        .model_for_path(&args[1])?
        .with_input_fact(0, f32::fact(&shape).into())?
        .into_optimized()?
        .into_runnable()?;
    let x = Tensor::from_shape(&shape, &dstcalib::nn::deterministic_input(shape.iter().product()))?;
    let mut state = SimpleState::new(&plan)?;
    let mut per_node: BTreeMap<usize, (String, String, f64)> = BTreeMap::new();
    let mut total = 0.0;
    let mut fastest = f64::INFINITY;
    for run in 0..=runs {
        let t0 = Instant::now();
        state.run_plan_with_eval(tvec!(x.clone().into()), |ctx, st, node, input| {
            let t = Instant::now();
            let out = eval(ctx, st, node, input);
            if run > 0 {
                let e =
                    per_node.entry(node.id).or_insert_with(|| (node.name.clone(), node.op().name().to_string(), 0.0));
                e.2 += t.elapsed().as_secs_f64() * 1e3;
            }
            out
        })?;
        dstcalib::nn::clear_upper_vector_state();
        if run > 0 {
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            total += ms;
            fastest = fastest.min(ms);
        }
    }
    let mut nodes: Vec<_> = per_node.into_values().collect();
    nodes.sort_by(|a, b| b.2.total_cmp(&a.2));
    // The fastest run is the figure to compare on a shared machine: interference only adds.
    println!(
        "{}: {:.2} ms per run (mean of {runs}; fastest {fastest:.2}), {} nodes",
        args[1],
        total / runs as f64,
        nodes.len()
    );
    let mut by_op: BTreeMap<String, f64> = BTreeMap::new();
    for (_, op, ms) in &nodes {
        *by_op.entry(op.clone()).or_default() += ms / runs as f64;
    }
    let mut ops: Vec<_> = by_op.into_iter().collect();
    ops.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("\nper op kind (ms per run):");
    for (op, ms) in ops {
        println!("  {op:<28} {ms:8.3}");
    }
    println!("\nslowest nodes (ms per run):");
    for (name, op, ms) in nodes.iter().take(25) {
        println!("  {:8.3}  {op:<22} {name}", ms / runs as f64);
    }
    Ok(())
}
