//! `dstcalib status --run-dir DIR`: what a running (or finished) pipeline is doing — its
//! stages (alive, heartbeat age, rates, skips, rejects, losses, busy time per frame, the age
//! of their inputs since ingest), iceoryx2's view of its nodes and services, and the current
//! estimate from `result.json`. Reads files and shared-memory metadata only: safe to run
//! beside a live pipeline, as often as wanted.

pub use crate::status_file::{AgePercentiles, StatusFile};
use crate::supervisor::STAGES;
use crate::sys::pid_alive;
use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The pipeline's run directory (`[pipeline] run_dir`, `run --out`).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// The iceoryx2 prefix (default: the one in result.json).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

fn read_json(p: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok()
}

pub fn status(a: &StatusArgs) -> Result<()> {
    let result = read_json(&a.run_dir.join("result.json"));
    let status_dir = a.run_dir.join("status");
    if result.is_none() && !status_dir.exists() {
        anyhow::bail!(
            "{} holds no result.json and no status/: not a run directory (give `[pipeline] run_dir` of the deploy, or `run --out`)",
            a.run_dir.display()
        );
    }
    let prefix = a.prefix.clone().or_else(|| result.as_ref().and_then(|r| r["prefix"].as_str().map(String::from)));
    let now_ns = crate::sys::monotonic_ns();
    let mut stages = serde_json::Map::new();
    for name in STAGES.iter().rev() {
        let Some(v) = read_json(&StatusFile::path(&status_dir, *name)) else { continue };
        let st = &v["stage"];
        let up = v["uptime_s"].as_f64().unwrap_or(0.0).max(1e-9);
        let sent = st["sent"].as_u64().unwrap_or(0);
        let pid = v["pid"].as_u64().unwrap_or(0);
        let age_s = v["heartbeat_ns"].as_i64().map(|b| (now_ns - b) as f64 * 1e-9);
        stages.insert(
            name.to_string(),
            serde_json::json!({
                "pid": pid,
                "alive": pid_alive(pid),
                "heartbeat_age_s": age_s,
                "uptime_s": up,
                "received": st["received"], "sent": sent,
                "rate_hz": sent as f64 / up,
                "skipped": st["skipped"], "lost": st["lost"],
                "rejected": st["rejected"], "failed": st["failed"],
                "busy_ms_per_output": if sent > 0 { st["busy_s"].as_f64().unwrap_or(0.0) * 1e3 / sent as f64 } else { 0.0 },
                "input_age_ms": v["input_age_ms"],
                "last_rejects": st["last_rejects"],
                "learned": v["learned"],
            }),
        );
    }
    let (nodes, services) = match &prefix {
        Some(p) => (
            dstcalib_ipc::nodes(p).context("listing the iceoryx2 nodes")?,
            dstcalib_ipc::services(p).context("listing the iceoryx2 services")?,
        ),
        None => (Vec::new(), Vec::new()),
    };
    // The last window's two paths, when a learned module runs (the average stage's report).
    let paths = read_json(&a.run_dir.join("average-report.json"))
        .map(|w| serde_json::json!({"window": w["window"], "learned": w["report"]["learned"]}))
        .filter(|p| !p["learned"].is_null());
    let out = serde_json::json!({
        "run_dir": a.run_dir,
        "prefix": prefix,
        "result": result,
        "paths": paths,
        "stages": stages,
        "nodes": nodes,
        "services": services,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!("run dir {}  prefix {}", a.run_dir.display(), prefix.as_deref().unwrap_or("?"));
    if let Some(r) = &result {
        let err = &r["error_vs_reference"];
        let latest = &r["latest_window"];
        println!(
            "estimate: {} ({}), {} window(s){}",
            r["state"].as_str().unwrap_or("?"),
            r["source"].as_str().unwrap_or("?"),
            r["windows"],
            vs_reference("vs reference", err)
        );
        if !latest.is_null() {
            println!(
                "  latest window {}: {} — {}",
                latest["seq"],
                latest["state"].as_str().unwrap_or("?"),
                latest["reason"].as_str().unwrap_or("")
            );
        }
        println!("  restarts: {}", r["restarts"]);
    }
    if let Some(p) = &paths {
        let l = &p["learned"];
        let sb = &l["sb_star_error_vs_reference"];
        println!(
            "  paths, window {}: pathway {}, published {}{} — {}",
            p["window"],
            l["pathway"].as_str().unwrap_or("?"),
            l["published"].as_str().unwrap_or("?"),
            vs_reference("SB* vs reference", sb),
            l["why"].as_str().unwrap_or("")
        );
    }
    println!(
        "{:<8} {:>7} {:>5} {:>6} {:>8} {:>7} {:>6} {:>5} {:>5} {:>5} {:>9}  input age at arrival p50/p99 ms",
        "stage", "pid", "alive", "beat_s", "received", "sent", "Hz", "skip", "lost", "rej", "busy_ms"
    );
    for (name, s) in &stages {
        let n = |k: &str| s[k].as_u64().unwrap_or(0);
        let ages: Vec<String> = s["input_age_ms"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(stream, a)| {
                format!(
                    "{stream} {:.1}/{:.1}",
                    a["p50"].as_f64().unwrap_or(f64::NAN),
                    a["p99"].as_f64().unwrap_or(f64::NAN)
                )
            })
            .collect();
        println!(
            "{:<8} {:>7} {:>5} {:>6.1} {:>8} {:>7} {:>6.2} {:>5} {:>5} {:>5} {:>9.1}  {}",
            name,
            n("pid"),
            if s["alive"].as_bool().unwrap_or(false) { "yes" } else { "NO" },
            s["heartbeat_age_s"].as_f64().unwrap_or(f64::NAN),
            n("received"),
            n("sent"),
            s["rate_hz"].as_f64().unwrap_or(0.0),
            n("skipped"),
            n("lost"),
            n("rejected") + n("failed"),
            s["busy_ms_per_output"].as_f64().unwrap_or(0.0),
            ages.join(", ")
        );
        if let Some(r) = s["last_rejects"].as_array().and_then(|v| v.last()) {
            println!("         last reject: {}", r.as_str().unwrap_or(""));
        }
        let l = &s["learned"];
        if !l.is_null() {
            println!(
                "         learned module {}: {} frames corrected, {} refused, {:.1}/{:.1} ms p50/p99{}",
                l["module"].as_str().unwrap_or("?"),
                l["frames_corrected"],
                l["frames_refused"],
                l["ms_p50"].as_f64().unwrap_or(f64::NAN),
                l["ms_p99"].as_f64().unwrap_or(f64::NAN),
                l["last_refusal"].as_str().map_or(String::new(), |r| format!("; last refused: {r}"))
            );
        }
    }
    if prefix.is_some() {
        let alive = nodes.iter().filter(|n| n.alive).count();
        println!("iceoryx2: {alive} node(s) alive, {} dead; {} service(s)", nodes.len() - alive, services.len());
        for s in &services {
            println!("  {s}");
        }
    }
    Ok(())
}

/// `; LABEL e_r X°  e_t Y m` of a JSON `error_vs_reference` block, or nothing when it is null.
fn vs_reference(label: &str, err: &serde_json::Value) -> String {
    if err.is_null() {
        return String::new();
    }
    format!(
        "; {label} e_r {:.3}°  e_t {:.3} m",
        err["e_r_deg"].as_f64().unwrap_or(f64::NAN),
        err["e_t_m"].as_f64().unwrap_or(f64::NAN)
    )
}
