//! `dstcalib run`: the embedded default. Starts the five stage processes on a synthetic
//! stream over iceoryx2 (a unique prefix), from a perturbed initial extrinsic, prints each
//! window's estimate and its error against the synthetic ground truth, and exits 0 once an
//! estimate converges (or after `--duration`, exit 3 if none did).

use super::calibrate::parse_init;
use super::procs::read_init;
use super::Refused;
use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::geometry::Se3;
use dstcalib::metrics::extrinsic_error;
use dstcalib::transport::ipc::{cleanup_prefix, IpcNode};
use ipc_schemas::{reason_text, Extrinsic, Stream, STATE_CONVERGED, STATE_DEGRADED};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The stream: a synthetic rig (default) or any recording spec.
    #[arg(long, default_value = "synth:kitti-left,frames=60")]
    pub source: String,
    /// Relative depth: `simulated[:PRESET]` on synthetic streams (no depth network ships yet,
    /// issue 5), or a network with --depth-model.
    #[arg(long, default_value = "simulated:good")]
    pub depth: String,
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
    /// Run directory: init file, result.json, per-stage status files (default: a new folder
    /// under the system temp dir).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// iceoryx2 prefix (default: unique per run).
    #[arg(long)]
    pub prefix: Option<String>,
}

struct Stages {
    children: Vec<(String, Child)>,
}

impl Stages {
    fn stop(&mut self) {
        for (_, c) in &self.children {
            // SAFETY: kill(2) on our own child's pid; the worst case is ESRCH.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
        // The average stage finishes a window solve before it sees the signal.
        let deadline = Instant::now() + Duration::from_secs(30);
        for (name, c) in &mut self.children {
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
                    _ => {
                        tracing::warn!("{name} did not stop on SIGTERM; killing it");
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
    }

    /// The first stage that exited, with its status.
    fn dead(&mut self) -> Option<String> {
        self.children.iter_mut().find_map(|(n, c)| match c.try_wait() {
            Ok(Some(st)) => Some(format!("{n} exited ({st})")),
            _ => None,
        })
    }
}

impl Drop for Stages {
    fn drop(&mut self) {
        self.stop();
    }
}

fn spawn(name: &str, args: &[String], log: &Path) -> Result<Child> {
    let err = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    Command::new(std::env::current_exe()?)
        .arg(name)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting the {name} stage"))
}

fn stage_stats(dir: &Path) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for s in ["ingest", "depth", "refine", "infer", "average"] {
        let v = std::fs::read_to_string(dir.join(format!("{s}.json")))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .unwrap_or(serde_json::Value::Null);
        m.insert(s.into(), v);
    }
    serde_json::Value::Object(m)
}

pub fn run(a: &RunArgs) -> Result<()> {
    let start = Instant::now();
    let source = dstcalib::sources::open_source(&a.source, None)?;
    let first = source.frame(0)?;
    let truth = first.reference.as_ref().map(|r| r.camera_from_lidar);
    let init = parse_init(&a.init, truth, a.seed)?;
    let dir = match &a.out {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("dstcalib-run-{}", std::process::id())),
    };
    let status_dir = dir.join("status");
    std::fs::create_dir_all(&status_dir).with_context(|| format!("creating {}", status_dir.display()))?;
    let init_path = dir.join("init.txt");
    let rows = init.to_rows();
    let text: Vec<String> =
        rows.iter().map(|r| r.iter().map(|v| format!("{v:.12}")).collect::<Vec<_>>().join(" ")).collect();
    std::fs::write(&init_path, text.join("\n") + "\n")?;
    debug_assert!(read_init(&init_path).is_ok());
    let prefix = a.prefix.clone().unwrap_or_else(|| format!("dstcalib_run_{}_", std::process::id()));
    let rig = "run";
    let common = |v: &mut Vec<String>| {
        v.extend(["--prefix".into(), prefix.clone(), "--rig".into(), rig.into()]);
        v.extend(["--status-dir".into(), status_dir.display().to_string()]);
    };
    let simulated = a.depth_model.is_none();
    let mut stages = Stages { children: Vec::new() };
    let result_path = dir.join("result.json");
    let mut plan: Vec<(&str, Vec<String>)> = Vec::new();
    let mut v = vec!["--init".into(), init_path.display().to_string(), "--window".into(), a.window.to_string()];
    v.extend(["--out".into(), result_path.display().to_string()]);
    plan.push(("average", v));
    plan.push(("infer", vec![]));
    plan.push(("refine", vec!["--init".into(), init_path.display().to_string()]));
    let mut v = vec!["--seed".into(), a.seed.to_string()];
    match &a.depth_model {
        Some(m) => v.extend(["--depth-model".into(), m.display().to_string()]),
        None => v.extend(["--depth".into(), a.depth.clone()]),
    }
    plan.push(("depth", v));
    let mut v = vec!["--source".into(), a.source.clone(), "--rate-hz".into(), a.rate_hz.to_string(), "--loop".into()];
    if simulated {
        v.push("--truth".into());
    }
    plan.push(("ingest", v));
    for (name, mut args) in plan {
        common(&mut args);
        let child = spawn(name, &args, &status_dir.join(format!("{name}.log")))?;
        stages.children.push((name.to_string(), child));
        if name != "ingest" {
            // Subscribers first, so the first frames are not lost.
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let e0 = truth.map(|t| extrinsic_error(&init, &t));
    println!(
        "dstcalib run: {} -> depth ({}) -> refine -> infer -> average, 5 processes over iceoryx2 (prefix {prefix})",
        source.describe(),
        if simulated { a.depth.as_str() } else { "model" }
    );
    if simulated {
        println!("  depth: the simulated monocular depth (no depth network ships yet: issue 5)");
    }
    if let Some(e) = e0 {
        println!(
            "  initial error: e_r {:.3}°  e_t {:.3} m  (window {} frames, {} Hz)",
            e.e_r_deg, e.e_t_m, a.window, a.rate_hz
        );
    }
    println!("  run dir: {}", dir.display());
    let node = IpcNode::new(&prefix, "run", rig)?;
    let estimates = node.value_subscriber::<Extrinsic>(Stream::Extrinsic)?;
    let mut last: Option<(Extrinsic, Se3)> = None;
    let mut converged = false;
    let deadline = start + Duration::from_secs_f64(a.duration);
    let mut failure = None;
    while Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
        if let Some(why) = stages.dead() {
            failure = Some(why);
            break;
        }
        if let Some(e) = estimates.latest()? {
            let t = Se3::from_quaternion_wxyz(e.quaternion_wxyz, nalgebra::Vector3::from(e.translation_m));
            let state = match e.state {
                STATE_CONVERGED => "converged",
                STATE_DEGRADED => "degraded",
                _ => "refused",
            };
            let err = truth.map(|g| extrinsic_error(&t, &g));
            println!(
                "  window {:>3} [{:>6.1} s] {state:<9} frames {:>3}  {}  {}",
                e.seq,
                start.elapsed().as_secs_f64(),
                e.frames_used,
                err.map_or(String::new(), |x| format!("e_r {:.3}°  e_t {:.3} m", x.e_r_deg, x.e_t_m)),
                reason_text(&e.reason)
            );
            converged |= e.state == STATE_CONVERGED;
            last = Some((e, t));
            if converged && !a.no_exit_on_converge {
                break;
            }
        }
    }
    let stats = stage_stats(&status_dir);
    drop(estimates);
    drop(node);
    stages.stop();
    drop(stages);
    let _ = cleanup_prefix(&prefix);
    if let Some(why) = &failure {
        bail!("{why}; its log: {}", status_dir.display());
    }
    let frames = stats["ingest"]["stage"]["sent"].as_u64().unwrap_or(0);
    let err = last.as_ref().and_then(|(_, t)| truth.map(|g| extrinsic_error(t, &g)));
    let seconds = start.elapsed().as_secs_f64();
    if let Some(path) = &a.json {
        let v = serde_json::json!({
            "converged": converged,
            "frames": frames,
            "e_r_deg": err.map(|e| e.e_r_deg),
            "e_t_m": err.map(|e| e.e_t_m),
            "initial_e_r_deg": e0.map(|e| e.e_r_deg),
            "initial_e_t_m": e0.map(|e| e.e_t_m),
            "seconds": seconds,
            "windows": last.as_ref().map_or(0, |(e, _)| e.seq),
            "stages": stats,
        });
        super::write_atomic(path, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    match (converged, err) {
        (true, Some(e)) => {
            println!("converged after {seconds:.1} s, {frames} frames: e_r {:.3}°  e_t {:.3} m", e.e_r_deg, e.e_t_m);
            println!("result: {}", result_path.display());
            Ok(())
        }
        (true, None) => {
            println!("converged after {seconds:.1} s: {}", result_path.display());
            Ok(())
        }
        (false, _) => Err(Refused(format!(
            "no window converged within {:.0} s ({frames} frames{}): see {}",
            a.duration,
            last.map_or(String::new(), |(e, _)| format!("; last: {}", reason_text(&e.reason))),
            result_path.display()
        ))
        .into()),
    }
}
