//! `dstcalib bench`: the per-frame budget in one invocation. Networks on tract
//! against onnxruntime on the same files, inputs and thread counts; every stage's per-frame
//! work on the synthetic stream; the five-process pipeline end to end; the iceoryx2 hop
//! against a copying socket (`bench ipc` alone runs only that).

mod e2e;
mod ipc;
mod nets;
mod stages;

use anyhow::Context;
use clap::{Args, Subcommand};
use serde_json::{json, Map, Value};
use std::path::PathBuf;

pub use ipc::{IpcArgs, PeerArgs};

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: Option<BenchWhat>,
    #[command(flatten)]
    pub all: AllArgs,
}

#[derive(Debug, Subcommand)]
pub enum BenchWhat {
    /// iceoryx2 hop against a copying Unix socket, 8 KB / 1 MB / 8 MB payloads.
    Ipc(IpcArgs),
    /// (internal) the subscribing process of `bench ipc`.
    #[command(hide = true)]
    IpcPeer(PeerArgs),
}

/// The whole budget (`dstcalib bench` without a subcommand).
#[derive(Debug, Args)]
pub struct AllArgs {
    /// Write every figure into this JSON file (one key per figure).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Threads for the networks' matrix products (tract and onnxruntime alike) and for the pose
    /// estimator's frames.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Timed runs per network (after 3 warm-up runs); medians are reported.
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Synthetic frames for the per-stage timings (also the pose estimator's window).
    #[arg(long, default_value_t = 30)]
    pub frames: usize,
    /// The PyDNet ONNX file (KITTI-trained, 192x640). Missing: its figures are left out.
    #[arg(long, default_value = "../shared/models/mobile_pydnet_kitti.onnx")]
    pub pydnet: PathBuf,
    /// Where the generated architecture models go (tools/onnx_models.py writes them once).
    #[arg(long)]
    pub models_dir: Option<PathBuf>,
    /// A trained evaluation module (models/trainer export) to time as `sb` instead of the
    /// random-weight ResNet-18-style architecture tools/onnx_models.py generates.
    #[arg(help_heading = crate::args::LEARNED_HEADING, long)]
    pub sb_model: Option<PathBuf>,
    /// The folder holding onnx_models.py and ort_bench.py (default: `tools/` of the working
    /// directory, else of the repository the binary was built in, `target/<profile>/..`).
    #[arg(long)]
    pub tools: Option<PathBuf>,
    /// The Python with onnx and onnxruntime (pip install onnx onnxruntime numpy).
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Leave out the onnxruntime peer.
    #[arg(long)]
    pub no_ort: bool,
    /// Leave out the networks (tract and onnxruntime); their keys are null.
    #[arg(long)]
    pub no_nets: bool,
    /// Seconds of the end-to-end pipeline run (0: leave it out).
    #[arg(long, default_value_t = 60.0)]
    pub e2e_seconds: f64,
    /// Samples per size of the iceoryx2 / socket comparison (0: leave it out).
    #[arg(long, default_value_t = 300)]
    pub ipc_samples: usize,
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    match &args.what {
        Some(BenchWhat::Ipc(a)) => ipc::run_ipc(a).map(drop),
        Some(BenchWhat::IpcPeer(a)) => ipc::run_peer(a),
        None => run_all(&args.all),
    }
}

/// Median and 90th percentile of `v` (milliseconds), sorted in place.
pub(super) fn median_p90(v: &mut [f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9))
}

fn run_all(a: &AllArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.threads >= 1, "--threads must be at least 1");
    anyhow::ensure!(a.runs >= 1, "--runs must be at least 1");
    anyhow::ensure!(a.frames >= 2, "--frames must be at least 2");
    dstcalib::nn::set_threads(a.threads);
    let started = std::time::Instant::now();
    let mut out = Map::new();
    let mut notes: Vec<String> = Vec::new();
    out.insert("threads".into(), json!(a.threads));
    out.insert("machine".into(), json!(machine()));
    out.insert("tract_cpu_isa".into(), json!(dstcalib::nn::tract_cpu_isa()));

    if a.no_nets {
        notes.push("--no-nets: the networks were left out".into());
    } else {
        eprintln!("bench: networks (tract{}) ...", if a.no_ort { "" } else { " and onnxruntime" });
        out.extend(nets::run(a, &mut notes)?);
    }

    eprintln!("bench: per-stage work on {} synthetic frames ...", a.frames);
    let st = stages::run(a.frames, a.threads)?;
    out.extend(st);

    // Everything but depth estimation, per frame: what the front stages do to every frame
    // (DAR, Q, the difference map and SB), plus the window's pose estimator and averaging
    // shared out over its frames.
    let get = |k: &str| out.get(k).and_then(Value::as_f64);
    let per_window = |k: &str| get(k).map(|v| v / a.frames as f64);
    let parts = [
        get("dar_ms"),
        get("cloud_ms"),
        get("diffmap_ms"),
        get("window_push_ms"),
        get("sb_ms"),
        per_window("pe_update_ms"),
        per_window("averaging_ms"),
    ];
    let total = parts.iter().try_fold(0.0, |s, p| p.map(|v| s + v));
    out.insert("non_depth_total_ms".into(), json!(total));
    out.insert(
        "non_depth_total_formula".into(),
        json!("dar_ms + cloud_ms + diffmap_ms + window_push_ms + sb_ms + (pe_update_ms + averaging_ms) / frames"),
    );
    if total.is_none() {
        notes.push("non_depth_total_ms: a part is missing (see the null keys)".into());
    }

    if a.e2e_seconds > 0.0 {
        eprintln!("bench: the five-process pipeline for {:.0} s ...", a.e2e_seconds);
        out.extend(e2e::run(a.e2e_seconds)?);
    }
    if a.ipc_samples > 0 {
        eprintln!("bench: iceoryx2 against a Unix socket ...");
        let v = ipc::run_ipc(&IpcArgs { samples: a.ipc_samples, interval_us: 1000, json: None })?;
        if let Value::Object(m) = v {
            out.extend(m);
        }
    }
    out.insert("notes".into(), json!(notes));
    out.insert("seconds".into(), json!(started.elapsed().as_secs_f64()));
    print_table(&out);
    if let Some(p) = &a.json {
        crate::write_atomic(p, serde_json::to_string_pretty(&Value::Object(out))?.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        println!("json: {}", p.display());
    }
    Ok(())
}

fn machine() -> Value {
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| {
        s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
    });
    json!({
        "cpu": cpu,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "profile": if cfg!(debug_assertions) { "debug" } else { "release" },
    })
}

/// The figures side by side, ratios against the peer and the budget.
fn print_table(m: &Map<String, Value>) {
    let f = |k: &str| m.get(k).and_then(Value::as_f64);
    let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    println!(
        "\n{:<34} {:>10} {:>12} {:>8} {:>9}  budget",
        "per frame (median)", "tract ms", "onnxrt ms", "ratio", "fastest"
    );
    for (label, k, budget) in [
        ("one 512^3 MatMul (kernels' floor)", "matmul_512", ""),
        ("depth: PyDNet 192x640 (network)", "depth_pydnet", "tract <= 1.2x onnxruntime"),
        ("depth: Depth Anything V2-S arch", "depth_dav2s", ""),
        ("depth: shipped synthetic 96x320", "depth_default", ""),
        ("SB network (shipped / --sb-model)", "sb", "< 20 ms, <= 1.2x"),
        ("SB architecture sketch (random)", "sb_arch", ""),
    ] {
        let (t, o) = (f(&format!("{k}_ms")), f(&format!("{k}_ort_ms")));
        let r = t.zip(o).map(|(t, o)| format!("{:.2}x", t / o)).unwrap_or("-".into());
        let rf = f(&format!("{k}_tract_over_ort_fastest")).map_or("-".into(), |r| format!("{r:.2}x"));
        println!("{label:<34} {:>10} {:>12} {r:>8} {rf:>9}  {budget}", show(t), show(o));
    }
    println!();
    for (label, k, budget) in [
        ("depth stage: PyDNet, 1242x375 in/out", "depth_pydnet_stage_ms", ""),
        ("depth stage: DAv2-S arch, 1242x375", "depth_dav2s_stage_ms", ""),
        ("depth stage: embedded default", "depth_default_stage_ms", ""),
        ("DAR (robust, refine stage)", "dar_ms", "< 5 ms"),
        ("camera depth cloud Q (infer)", "cloud_ms", ""),
        ("infer stage with the learned module", "infer_learned_ms", ""),
        ("learned module per frame (SB + score)", "sb_frame_ms", "<= 10 ms"),
        ("difference map (LDP + CDP + D)", "diffmap_ms", "< 3 ms"),
        ("window push (k-d tree, checks)", "window_push_ms", ""),
        ("pose estimator, window of frames", "pe_update_ms", "< 500 ms / 30 frames"),
        ("averaging (per-frame + top-x)", "averaging_ms", ""),
        ("window solve (everything)", "window_solve_ms", ""),
        ("everything but depth, per frame", "non_depth_total_ms", "< 40 ms"),
        ("end to end, ingest -> average", "end_to_end_ms", ""),
    ] {
        println!("{label:<40} {:>10} ms  {budget}", show(f(k)));
    }
    if let Some(hz) = f("e2e_ingest_hz") {
        println!("{:<40} {:>10.2} Hz  sustains the LiDAR's 10 Hz", "pipeline intake", hz);
    }
    if let Some(Value::Array(n)) = m.get("notes") {
        for note in n {
            println!("note: {}", note.as_str().unwrap_or_default());
        }
    }
}

impl AllArgs {
    /// The tools folder: `--tools`, else `./tools`, else the repository beside the binary
    /// (`<repo>/target/<profile>/dstcalib`); an error names the flag when none holds the scripts.
    pub fn tools_dir(&self) -> anyhow::Result<PathBuf> {
        if let Some(t) = &self.tools {
            return Ok(t.clone());
        }
        let exe_repo = std::env::current_exe().ok().and_then(|e| Some(e.parent()?.parent()?.parent()?.join("tools")));
        [Some(PathBuf::from("tools")), exe_repo]
            .into_iter()
            .flatten()
            .find(|d| d.join("onnx_models.py").is_file())
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "no tools/onnx_models.py in the working directory or beside the binary: give --tools DIR (the repository's tools/ folder), or --no-nets"
                )
            })
    }
}
