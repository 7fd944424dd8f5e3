//! `dstcalib run`: the embedded default. The supervisor ([`super::launch`]) on an embedded
//! deploy: the five stage processes on a synthetic stream over iceoryx2 (a unique prefix),
//! from a perturbed initial extrinsic; prints each window's estimate and its error against the
//! synthetic ground truth, restarts a stage that dies, and exits 0 once an estimate converges
//! (or after `--duration`, exit 3 if none did).

use crate::stage_name::StageName;
use crate::supervisor::{
    extrinsic_se3, print_event, Deploy, PipelineSection, StageSection, Supervisor, SupervisorSection,
};
use crate::Refused;
use anyhow::{bail, Result};
use clap::Args;
use dstcalib::metrics::extrinsic_error;
use ipc_schemas::{reason_text, STATE_CONVERGED};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The stream: a synthetic rig (default) or any recording spec.
    #[arg(long, default_value = "synth:kitti-left,frames=60")]
    pub source: String,
    /// Relative depth: `shipped` (the depth network dstcalib ships for the synthetic world, run
    /// on tract), `simulated[:PRESET]` (the synthetic world's simulated monocular depth), or a
    /// network with --depth-model.
    #[arg(long, default_value = "shipped")]
    pub depth: String,
    /// A depth network (ONNX with its model card) instead of --depth.
    #[arg(long)]
    pub depth_model: Option<PathBuf>,
    /// The initial extrinsic (see `calibrate --init`).
    #[arg(long, default_value = "reference+perturb:3,0.05")]
    pub init: String,
    /// Seed of the initial perturbation and of the simulated depth (seed 2 draws 1.4° / 1.6 cm).
    #[arg(long, default_value_t = 2)]
    pub seed: u64,
    /// Frames per window (each window publishes an estimate).
    #[arg(long, default_value_t = 10)]
    pub window: usize,
    /// Sensor rate of the stream, Hz.
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 180.0)]
    pub duration: f64,
    /// Keep running after convergence until --duration (soak).
    #[arg(long)]
    pub no_exit_on_converge: bool,
    /// Run directory: init file, result.json, per-stage status files and logs (default: a new
    /// folder under the system temp dir).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the run's summary as JSON to this file (keys in deploy/README.md, `dstcalib run`).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// iceoryx2 prefix (default: unique per run).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Memory growth (the `memory` block of --json): the peak private resident set of each stage in
    /// the first this-many seconds after this many seconds, against the peak in the last
    /// this-many seconds (runs shorter than three times this report no growth).
    #[arg(long, default_value_t = 60.0)]
    pub warmup: f64,
    /// The average stage takes translations from the Chamfer estimator and the edge vote only
    /// (see `average --no-mi-translation`).
    #[arg(long)]
    pub no_mi_translation: bool,
    /// Print the deploy file this run is equivalent to and exit.
    #[arg(long)]
    pub print_deploy: bool,
    /// How each window is solved: `pe-sb-star` (the learned module in the infer stage, the
    /// pose estimator from its SB* estimate, the two held to each other), `sb-star` (the
    /// module's averaged estimates alone) or `pe` (the pose estimator alone).
    #[arg(long, default_value = "pe-sb-star", value_parser = parse_pathway)]
    pub pathway: dstcalib::sb::Pathway,
    /// The learned module: `shipped` (inside the binary) or an ONNX file exported by
    /// models/trainer.
    #[arg(help_heading = crate::args::LEARNED_HEADING, long, default_value = crate::args::SHIPPED_MODULE, value_name = "PATH|shipped")]
    pub sb_model: String,
}

fn parse_pathway(s: &str) -> Result<dstcalib::sb::Pathway, String> {
    dstcalib::sb::Pathway::parse(s, &crate::args::STREAM_PATHWAYS)
}

impl RunArgs {
    /// `dstcalib run`'s defaults, with the run folder `out`.
    pub fn defaults(out: PathBuf) -> Self {
        #[derive(clap::Parser)]
        struct Wrapper {
            #[command(flatten)]
            run: RunArgs,
        }
        let mut a = <Wrapper as clap::Parser>::parse_from(["run"]).run;
        a.out = Some(out);
        a
    }
}

fn stage(args: Vec<String>) -> StageSection {
    StageSection { enabled: true, args, cpus: Vec::new(), heartbeat_timeout_s: None }
}

/// The deploy `run` stands for (`--print-deploy` shows it as TOML).
pub fn embedded_deploy(a: &RunArgs, dir: PathBuf) -> Deploy {
    let mut stages = BTreeMap::new();
    let mut v = vec!["--window".into(), a.window.to_string()];
    if a.no_mi_translation {
        v.push("--no-mi-translation".into());
    }
    stages.insert(StageName::Average.to_string(), stage(v));
    stages.insert(StageName::Infer.to_string(), stage(vec![]));
    stages.insert(StageName::Refine.to_string(), stage(vec![]));
    let mut v = vec!["--seed".into(), a.seed.to_string()];
    match &a.depth_model {
        Some(m) => v.extend(["--depth-model".into(), m.display().to_string()]),
        None => v.extend(["--depth".into(), a.depth.clone()]),
    }
    stages.insert(StageName::Depth.to_string(), stage(v));
    let mut v = vec!["--rate-hz".into(), a.rate_hz.to_string(), "--loop".into()];
    if a.depth_model.is_none() && a.depth.starts_with("simulated") {
        v.push("--truth".into());
    }
    stages.insert(StageName::Ingest.to_string(), stage(v));
    Deploy {
        pipeline: PipelineSection {
            rig: "run".into(),
            prefix: Some(a.prefix.clone().unwrap_or_else(|| format!("dstcalib_run_{}_", std::process::id()))),
            run_dir: dir,
            source: Some(a.source.clone()),
            camera: None,
            init: a.init.clone(),
            seed: a.seed,
            pathway: a.pathway.as_str().into(),
            sb_model: a.sb_model.clone(),
        },
        // `run` always starts from its perturbed init (a reused --out folder is not resumed).
        supervisor: SupervisorSection { resume: false, ..Default::default() },
        stages,
    }
}

/// Resident set per stage, sampled every second. Growth compares peaks, not single samples (a
/// stage's RSS swings with the window it holds): the largest RSS in the first warm-up-long
/// stretch after warm-up against the largest in the last one. A restarted stage starts over.
/// Constant memory however long the run: the early peak, the last stretch, the maximum.
#[derive(Default)]
pub(super) struct Memory {
    stages: BTreeMap<String, StageMemory>,
    warmup: f64,
}

#[derive(Default)]
struct StageMemory {
    pid: u64,
    first_s: f64,
    early_peak: Option<u64>,
    /// (seconds, KiB) of the last `warmup` seconds.
    last: std::collections::VecDeque<(f64, u64)>,
    max: u64,
}

impl Memory {
    pub(super) fn new(warmup: f64) -> Self {
        Self { warmup, ..Default::default() }
    }

    pub(super) fn sample(&mut self, stats: &serde_json::Value, t: f64) {
        let w = self.warmup.max(1.0);
        for (name, v) in stats.as_object().into_iter().flatten() {
            // The private resident set (see `procs::rss_anon_kb`); the total where it is missing.
            let (Some(pid), Some(kb)) = (v["pid"].as_u64(), v["rss_anon_kb"].as_u64().or(v["rss_kb"].as_u64())) else {
                continue;
            };
            let e = self.stages.entry(name.clone()).or_default();
            if e.pid != pid {
                *e = StageMemory { pid, first_s: t, ..Default::default() };
            }
            let age = t - e.first_s;
            if (w..=2.0 * w).contains(&age) {
                e.early_peak = Some(e.early_peak.map_or(kb, |p| p.max(kb)));
            }
            e.last.push_back((t, kb));
            while e.last.front().is_some_and(|f| f.0 < t - w) {
                e.last.pop_front();
            }
            e.max = e.max.max(kb);
        }
    }

    /// The late peak, once the stage has run three warm-ups (so that the stretches differ).
    fn late_peak(&self, m: &StageMemory) -> Option<u64> {
        let end = m.last.back()?.0;
        (end - m.first_s >= 3.0 * self.warmup.max(1.0)).then(|| m.last.iter().map(|s| s.1).max()).flatten()
    }

    pub(super) fn growth_pct(&self) -> Option<f64> {
        self.stages
            .values()
            .filter_map(|m| match (m.early_peak, self.late_peak(m)) {
                (Some(e), Some(l)) => Some(100.0 * (l as f64 - e as f64) / e.max(1) as f64),
                _ => None,
            })
            .reduce(f64::max)
    }

    pub(super) fn json(&self) -> serde_json::Value {
        let m: serde_json::Map<String, serde_json::Value> = self
            .stages
            .iter()
            .map(|(n, m)| {
                let v = serde_json::json!({"early_peak_kb": m.early_peak, "late_peak_kb": self.late_peak(m), "max_kb": m.max});
                (n.clone(), v)
            })
            .collect();
        serde_json::Value::Object(m)
    }
}

pub fn run(a: &RunArgs) -> Result<()> {
    let start = Instant::now();
    let dir = match &a.out {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("dstcalib-run-{}", std::process::id())),
    };
    let deploy = embedded_deploy(a, dir);
    if a.print_deploy {
        print!("{}", crate::supervisor::deploy_toml(&deploy)?);
        return Ok(());
    }
    let mut sup = Supervisor::start(deploy)?;
    println!(
        "dstcalib run: {} -> depth ({}) -> refine -> infer{} -> average ({}), 5 processes over iceoryx2 (prefix {})",
        a.source,
        match &a.depth_model {
            Some(m) => m.display().to_string(),
            None if a.depth == "shipped" => dstcalib::shipped::DEPTH_NAME.to_string(),
            None => a.depth.clone(),
        },
        if a.pathway.is_learned() { format!(" (learned module {})", a.sb_model) } else { String::new() },
        a.pathway,
        sup.prefix
    );
    let e0 = sup.truth.map(|t| extrinsic_error(&sup.init, &t));
    if let Some(e) = e0 {
        println!(
            "  initial error: e_r {:.3}°  e_t {:.3} m  (window {} frames, {} Hz)",
            e.e_r_deg, e.e_t_m, a.window, a.rate_hz
        );
    }
    println!("  run dir: {} (result.json, status/<stage>.json|log)", sup.run_dir.display());
    let deadline = start + Duration::from_secs_f64(a.duration);
    let mut converged = false;
    let mut interrupted = false;
    let mut memory = Memory { warmup: a.warmup, ..Default::default() };
    let mut last_mem = Instant::now();
    while Instant::now() < deadline {
        if last_mem.elapsed() >= Duration::from_secs(1) {
            last_mem = Instant::now();
            memory.sample(&sup.stage_stats(), start.elapsed().as_secs_f64());
        }
        if !sup.wait(Duration::from_millis(200)) {
            interrupted = true;
            break;
        }
        for e in sup.poll()? {
            print_event(&sup, &e, start);
            if let crate::supervisor::Event::Estimate(x) = e {
                converged |= x.state == STATE_CONVERGED;
            }
        }
        if converged && !a.no_exit_on_converge {
            break;
        }
    }
    sup.stop();
    if let Some(e) = sup.stopped_with {
        print_event(&sup, &crate::supervisor::Event::Estimate(Box::new(e)), start);
        converged |= e.state == STATE_CONVERGED;
    }
    let stats = sup.stage_stats();
    let frames = stats[StageName::Ingest.as_str()]["stage"]["sent"].as_u64().unwrap_or(0);
    let sb_ms = stats[StageName::Infer.as_str()]["learned"]["ms_p50"].as_f64();
    // The last window's two paths (the average stage's report file).
    let last_window: Option<serde_json::Value> = std::fs::read_to_string(sup.run_dir.join("average-report.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let paths = last_window.as_ref().map(|w| w["report"]["learned"].clone()).unwrap_or_default();
    let last = sup.converged.or(sup.latest);
    let err = last.and_then(|e| sup.truth.map(|g| extrinsic_error(&extrinsic_se3(&e), &g)));
    let seconds = start.elapsed().as_secs_f64();
    if let Some(path) = &a.json {
        let v = serde_json::json!({
            "converged": converged,
            "frames": frames,
            "pathway": a.pathway.as_str(),
            "sb_model": a.pathway.is_learned().then_some(&a.sb_model),
            "sb_ms_per_frame": sb_ms,
            "paths": paths,
            "e_r_deg": err.map(|e| e.e_r_deg),
            "e_t_m": err.map(|e| e.e_t_m),
            "initial_e_r_deg": e0.map(|e| e.e_r_deg),
            "initial_e_t_m": e0.map(|e| e.e_t_m),
            "seconds": seconds,
            "windows": sup.windows,
            "restarts": sup.restarts(),
            "memory": memory.json(),
            "rss_growth_pct": memory.growth_pct(),
            "stages": stats,
        });
        crate::write_atomic(path, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    let result = sup.result_path.clone();
    drop(sup);
    if interrupted && !converged {
        bail!("interrupted after {seconds:.1} s before any window converged; see {}", result.display());
    }
    match (converged, err) {
        (true, Some(e)) => {
            println!("converged after {seconds:.1} s, {frames} frames: e_r {:.3}°  e_t {:.3} m", e.e_r_deg, e.e_t_m);
            println!("result: {}", result.display());
            Ok(())
        }
        (true, None) => {
            println!("converged after {seconds:.1} s: {}", result.display());
            Ok(())
        }
        (false, _) => Err(Refused(format!(
            "no window converged within {:.0} s ({frames} frames{}): see {}",
            a.duration,
            last.map_or(String::new(), |e| format!("; last: {}", reason_text(&e.reason))),
            result.display()
        ))
        .into()),
    }
}
