//! End to end: `run`'s embedded deploy (five processes over iceoryx2, the synthetic stream at
//! 10 Hz, simulated depth) for a fixed time. Frame latency is the age of a frame's camera
//! depth cloud when the average stage takes it (ingest stamps CLOCK_MONOTONIC, every stage
//! passes the stamp on); per hop, the age each stage sees on its input. Intake and losses say
//! whether the pipeline keeps up with the LiDAR.

use crate::run::{embedded_deploy, RunArgs};
use crate::stage_name::StageName;
use crate::supervisor::{extrinsic_se3, Event, Supervisor};
use dstcalib::metrics::extrinsic_error;
use ipc_schemas::STATE_CONVERGED;
use serde_json::{json, Map, Value};
use std::time::{Duration, Instant};

pub(super) fn run(seconds: f64) -> anyhow::Result<Map<String, Value>> {
    let dir = std::env::temp_dir().join(format!("dstcalib-bench-e2e-{}", std::process::id()));
    let mut args = RunArgs::defaults(dir.clone());
    args.prefix = Some(format!("dstcalib_bench_e2e_{}_", std::process::id()));
    let deploy = embedded_deploy(&args, dir.clone());
    let mut sup = Supervisor::start(deploy)?;
    let start = Instant::now();
    let e0 = sup.truth.map(|t| extrinsic_error(&sup.init, &t));
    let mut converged_after: Option<f64> = None;
    let mut converged_error = None;
    let mut failures = Vec::new();
    // (seconds, frames ingested) once the stages are up: the intake rate is measured from it.
    let mut after_start: Option<(f64, u64)> = None;
    let bar = indicatif::ProgressBar::new(seconds.ceil() as u64).with_message("pipeline end to end");
    while start.elapsed().as_secs_f64() < seconds {
        if !sup.wait(Duration::from_millis(200)) {
            break;
        }
        for e in sup.poll()? {
            match e {
                Event::Estimate(x) if x.state == STATE_CONVERGED && converged_after.is_none() => {
                    converged_after = Some(start.elapsed().as_secs_f64());
                    converged_error = sup.truth.map(|t| extrinsic_error(&extrinsic_se3(&x), &t));
                }
                Event::Failed { stage, why } => failures.push(format!("{stage}: {why}")),
                _ => {}
            }
        }
        bar.set_position(start.elapsed().as_secs());
        if after_start.is_none() && start.elapsed().as_secs_f64() >= (seconds / 4.0).min(10.0) {
            let n = sup.stage_stats()[StageName::Ingest.as_str()]["stage"]["sent"].as_u64().unwrap_or(0);
            after_start = Some((start.elapsed().as_secs_f64(), n));
        }
    }
    bar.finish_and_clear();
    let elapsed = start.elapsed().as_secs_f64();
    let stats = sup.stage_stats();
    sup.stop();
    drop(sup);
    let _ = std::fs::remove_dir_all(&dir);

    let age = |stage: &str, stream: &str, q: &str| stats[stage]["input_age_ms"][stream][q].as_f64();
    let mut out = Map::new();
    out.insert("end_to_end_ms".into(), json!(age(StageName::Average.as_str(), "depth/cloud", "p50")));
    out.insert("end_to_end_p99_ms".into(), json!(age(StageName::Average.as_str(), "depth/cloud", "p99")));
    out.insert(
        "e2e_hop_age_p50_ms".into(),
        json!({
            "depth: camera/image": age(StageName::Depth.as_str(), "camera/image", "p50"),
            "refine: depth/relative": age(StageName::Refine.as_str(), "depth/relative", "p50"),
            "infer: depth/metric": age(StageName::Infer.as_str(), "depth/metric", "p50"),
            "average: depth/cloud": age(StageName::Average.as_str(), "depth/cloud", "p50"),
        }),
    );
    let sent = |s: &str| stats[s]["stage"]["sent"].as_u64().unwrap_or(0);
    // Steady intake: frames from a quarter of the run (at most 10 s: the stages have started)
    // to its end.
    let hz = after_start
        .filter(|(t, _)| elapsed > *t + 1.0)
        .map(|(t, n)| sent(StageName::Ingest.as_str()).saturating_sub(n) as f64 / (elapsed - t));
    out.insert("e2e_ingest_hz".into(), json!(hz));
    let mut lost = Map::new();
    let mut busy = Map::new();
    for s in [StageName::Depth, StageName::Refine, StageName::Infer, StageName::Average].map(StageName::as_str) {
        lost.insert(s.into(), json!(stats[s]["stage"]["lost"].as_u64()));
        let b = stats[s]["stage"]["busy_s"].as_f64().unwrap_or(0.0);
        let n = sent(s).max(1);
        busy.insert(s.into(), json!(b * 1e3 / n as f64));
    }
    out.insert("e2e_lost".into(), Value::Object(lost));
    out.insert("e2e_busy_ms_per_output".into(), Value::Object(busy));
    out.insert("e2e_seconds".into(), json!(elapsed));
    out.insert("e2e_frames".into(), json!(sent(StageName::Ingest.as_str())));
    out.insert("e2e_init".into(), json!(args.init));
    out.insert("e2e_initial_e_r_deg".into(), json!(e0.map(|e| e.e_r_deg)));
    out.insert("e2e_initial_e_t_m".into(), json!(e0.map(|e| e.e_t_m)));
    out.insert("e2e_converged_after_s".into(), json!(converged_after));
    out.insert("e2e_e_r_deg".into(), json!(converged_error.map(|e| e.e_r_deg)));
    out.insert("e2e_e_t_m".into(), json!(converged_error.map(|e| e.e_t_m)));
    out.insert("e2e_failures".into(), json!(failures));
    Ok(out)
}
