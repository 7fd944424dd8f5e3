//! `dstcalib soak`: the pipeline on a synthetic stream under injected faults, on a seeded
//! schedule, with the invariants checked all the time: surviving stages keep running (no
//! failure the soak did not cause), the result file always parses, memory stays flat, every
//! injected bad sample is counted by every stage that receives it, and after each recovery
//! the published estimate is back within tolerance of the ground truth.
//!
//! Faults (`--faults`, comma list or `all`):
//! - `kill`: SIGKILL of one stage (each in turn); recovered when it is restarted, beats and
//!   takes input again.
//! - `stop`: SIGSTOP of one stage for 3 s (shorter than the heartbeat limit), then SIGCONT;
//!   recovered when the same process takes input again, without a restart.
//! - `loan`: a publisher process on `lidar/scan` killed while it holds a loaned sample.
//! - `stale`: a subscriber process on `lidar/scan` killed while it holds received samples.
//!   Both recovered when the supervisor has removed the dead node and the stream flows.
//! - `readonly`: the run folder made read-only (immutable as root) for 20 s; recovered when
//!   result.json and the checkpoint are written again.
//! - `clock`: the stream's clock steps back 5 s and its seq restarts at 0.
//! - `malformed`: 10 bad scans and 10 bad images (wrong schema version, lengths that disagree
//!   with the payload, absurd image sizes and intrinsics) from an external publisher;
//!   recovered when every subscribing stage counted each of them as rejected.
//!
//! After every fault the soak waits for a converged window that started after it, and
//! measures the published extrinsic against the ground truth.

mod fault;
mod inject;

use crate::run::Memory;
use crate::stage_name::StageName;
use crate::supervisor::{extrinsic_se3, Deploy, Event, Supervisor};
use crate::sys::Signal;
use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::metrics::extrinsic_error;
use fault::FaultKind;
use inject::{header_rejects, send_malformed, set_read_only, spawn_injector, subscribers, Writable};
pub use inject::{inject_process, InjectArgs};
use ipc_schemas::{reason_text, Extrinsic, Stream, STATE_CONVERGED};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Debug, Args)]
pub struct SoakArgs {
    /// A deploy file on a stream with a reference extrinsic (default: the embedded synthetic
    /// deploy of `run`).
    #[arg(long)]
    pub deploy: Option<PathBuf>,
    /// Seconds to run: no new fault in the last 30 s; one in progress at the end runs until it
    /// recovers or its --recovery-timeout passes.
    #[arg(long, default_value_t = 300.0)]
    pub duration: f64,
    /// `all` or a comma list of: kill, stop, loan, stale, readonly, clock, malformed.
    #[arg(long, default_value = "all")]
    pub faults: String,
    /// Seed of the fault order (and of which stage `stop` pauses).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Inject in the order --faults lists them (`kill` = each stage in turn) instead of a
    /// seeded shuffle of each round.
    #[arg(long)]
    pub in_order: bool,
    /// Write the soak's summary and every fault as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Run folder (default: a new one under the temp dir; ignored with --deploy).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Tolerance of the published estimate after each recovery.
    #[arg(long, default_value_t = 0.3)]
    pub max_e_r_deg: f64,
    /// A fault counts as recovered once a converged window is within this translation error, metres (and --max-e-r-deg).
    #[arg(long, default_value_t = 0.03)]
    pub max_e_t_m: f64,
    /// How long one fault may take to recover (including the converged window after it).
    #[arg(long, default_value_t = 150.0)]
    pub recovery_timeout: f64,
    /// Seconds of calm between a recovery and the next fault.
    #[arg(long, default_value_t = 3.0)]
    pub gap: f64,
    /// Memory growth: peak RSS of each stage early against late (see `run --warmup`).
    #[arg(long, default_value_t = 60.0)]
    pub warmup: f64,
}

/// One injected fault and what became of it.
#[derive(Debug, Clone, serde::Serialize)]
struct FaultRecord {
    kind: FaultKind,
    target: String,
    at_s: f64,
    recovered: bool,
    recovery_s: Option<f64>,
    e_r_deg: Option<f64>,
    e_t_m: Option<f64>,
    note: String,
}

/// The soak's view of the running pipeline, advanced by [`Soak::tick`].
struct Soak {
    sup: Supervisor,
    start: Instant,
    deadline: Instant,
    truth: dstcalib::geometry::Se3,
    /// Failures of each stage the soak caused and has not yet seen reported.
    planned: BTreeMap<StageName, u32>,
    unplanned: Vec<String>,
    reads: u64,
    torn: u64,
    memory: Memory,
    last_mem: Instant,
    /// Converged estimates: (seconds since start, estimate).
    converged: Vec<(f64, Extrinsic)>,
    interrupted: bool,
}

impl Soak {
    fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// One supervisor poll (~100 ms): events, invariants, memory.
    fn tick(&mut self) -> Result<()> {
        if !self.sup.wait(Duration::from_millis(100)) {
            self.interrupted = true;
            bail!("interrupted");
        }
        for e in self.sup.poll()? {
            match e {
                Event::Failed { stage, why } => match self.planned.get_mut(&stage) {
                    Some(n) if *n > 0 => *n -= 1,
                    _ => {
                        println!("  [{:6.1} s] UNPLANNED: {stage} {why}", self.now_s());
                        self.unplanned.push(format!("{stage}: {why}"));
                    }
                },
                Event::Estimate(x) => {
                    if x.state == STATE_CONVERGED {
                        let t = self.now_s();
                        let err = self.error(&x);
                        println!(
                            "  [{t:6.1} s] window {:3} converged  e_r {:.3}°  e_t {:.3} m  {}",
                            x.seq,
                            err.0,
                            err.1,
                            reason_text(&x.reason)
                        );
                        self.converged.push((t, *x));
                    }
                }
                Event::Restarted { .. } | Event::Finished { .. } | Event::CleanedUp { .. } => {}
            }
        }
        // The result file, read as any consumer would: it must always parse.
        if let Ok(text) = std::fs::read_to_string(&self.sup.result_path) {
            self.reads += 1;
            if serde_json::from_str::<serde_json::Value>(&text).is_err() {
                self.torn += 1;
            }
        }
        if self.last_mem.elapsed() >= Duration::from_secs(1) {
            self.last_mem = Instant::now();
            let t = self.now_s();
            self.memory.sample(&self.sup.stage_stats(), t);
        }
        Ok(())
    }

    fn error(&self, e: &Extrinsic) -> (f64, f64) {
        let err = extrinsic_error(&extrinsic_se3(e), &self.truth);
        (err.e_r_deg, err.e_t_m)
    }

    /// Ticks for `secs`.
    fn idle(&mut self, secs: f64) -> Result<()> {
        let until = Instant::now() + Duration::from_secs_f64(secs);
        while Instant::now() < until {
            self.tick()?;
        }
        Ok(())
    }

    /// Ticks until `done` holds (true) or `timeout` passes (false).
    fn until(&mut self, timeout: f64, mut done: impl FnMut(&mut Self) -> bool) -> Result<bool> {
        let until = Instant::now() + Duration::from_secs_f64(timeout);
        while Instant::now() < until {
            if done(self) {
                return Ok(true);
            }
            self.tick()?;
        }
        Ok(done(self))
    }

    fn status(&self, stage: StageName) -> serde_json::Value {
        self.sup.stage_stats()[stage.as_str()].clone()
    }

    fn status_file(&self, stage: StageName) -> Option<crate::status_file::StatusFile> {
        crate::status_file::StatusFile::read(&self.sup.status_dir, stage)
    }

    fn pid(&self, stage: StageName) -> Option<i32> {
        self.status_file(stage).map(|f| f.pid as i32)
    }

    /// The counter that shows a stage takes input (the source: what it sends).
    fn progress(&self, stage: StageName) -> u64 {
        self.status_file(stage).map_or(0, |f| if stage == StageName::Ingest { f.stage.sent } else { f.stage.received })
    }

    fn stages(&self) -> Vec<StageName> {
        crate::supervisor::STAGES.into_iter().filter(|s| self.sup.deploy.enabled(*s)).collect()
    }
}

pub fn soak(a: &SoakArgs) -> Result<()> {
    let kinds = FaultKind::parse_list(&a.faults)?;
    let mut deploy = match &a.deploy {
        Some(p) => Deploy::read(p)?,
        None => {
            let dir = a
                .out
                .clone()
                .unwrap_or_else(|| std::env::temp_dir().join(format!("dstcalib-soak-{}", std::process::id())));
            let run = super::run::RunArgs::defaults(dir.clone());
            super::run::embedded_deploy(&run, dir)
        }
    };
    let clock_file = deploy.pipeline.run_dir.join("clock-step");
    if let Some(ingest) = deploy.stages.get_mut(StageName::Ingest.as_str()) {
        if !ingest.args.iter().any(|x| x == "--clock-step-file") {
            ingest.args.extend(["--clock-step-file".into(), clock_file.display().to_string()]);
        }
    }
    let _ = std::fs::remove_file(&clock_file);
    let start = Instant::now();
    let sup = Supervisor::start(deploy)?;
    let Some(truth) = sup.truth else {
        bail!("the soak measures the estimate against a reference: the deploy's source has none");
    };
    println!(
        "dstcalib soak: {} s, faults {} (seed {}), prefix {}, run dir {}",
        a.duration,
        kinds.iter().map(|k| k.as_str()).collect::<Vec<_>>().join(","),
        a.seed,
        sup.prefix,
        sup.run_dir.display()
    );
    let init_err = extrinsic_error(&sup.init, &truth);
    println!(
        "  initial error e_r {:.3}° e_t {:.3} m; tolerance after recovery {}° / {} m",
        init_err.e_r_deg, init_err.e_t_m, a.max_e_r_deg, a.max_e_t_m
    );
    let mut s = Soak {
        truth,
        sup,
        start,
        deadline: start + Duration::from_secs_f64(a.duration),
        planned: BTreeMap::new(),
        unplanned: Vec::new(),
        reads: 0,
        torn: 0,
        memory: Memory::new(a.warmup),
        last_mem: Instant::now(),
        converged: Vec::new(),
        interrupted: false,
    };
    let mut records: Vec<FaultRecord> = Vec::new();
    let mut skipped: Vec<String> = Vec::new();
    let (mut bad_sent, mut bad_counted) = (0u64, 0u64);
    let mut writable = Writable(None);
    let result = run_faults(
        a,
        &kinds,
        &mut s,
        &mut records,
        &mut skipped,
        &mut bad_sent,
        &mut bad_counted,
        &mut writable,
        &clock_file,
    );
    drop(writable);
    if let Err(e) = &result {
        if !s.interrupted {
            println!("  the soak stopped early: {e:#}");
        }
    }
    s.sup.stop();
    let seconds = s.now_s();
    let recovered: Vec<&FaultRecord> = records.iter().filter(|r| r.recovered).collect();
    let max = |f: fn(&FaultRecord) -> Option<f64>| recovered.iter().filter_map(|r| f(r)).reduce(f64::max);
    let growth = s.memory.growth_pct();
    println!(
        "\n{:<10} {:<9} {:>8} {:>10} {:>8} {:>8}  note",
        "fault", "target", "at (s)", "recovery", "e_r (°)", "e_t (m)"
    );
    for r in &records {
        println!(
            "{:<10} {:<9} {:>8.1} {:>10} {:>8} {:>8}  {}",
            r.kind,
            r.target,
            r.at_s,
            r.recovery_s.map_or("FAILED".into(), |v| format!("{v:.1} s")),
            r.e_r_deg.map_or("-".into(), |v| format!("{v:.3}")),
            r.e_t_m.map_or("-".into(), |v| format!("{v:.3}")),
            r.note
        );
    }
    for k in &skipped {
        println!("skipped: {k}");
    }
    // Per fault kind: [injected, recovered] (every kind that ran, by its name).
    let mut by_kind: std::collections::BTreeMap<String, [usize; 2]> = std::collections::BTreeMap::new();
    for r in &records {
        let e = by_kind.entry(r.kind.to_string()).or_default();
        e[0] += 1;
        e[1] += usize::from(r.recovered);
    }
    let v = serde_json::json!({
        "seconds": seconds,
        "faults_injected": records.len(),
        "faults_recovered": recovered.len(),
        "faults_by_kind": by_kind,
        "max_recovery_s": max(|r| r.recovery_s),
        "bad_samples_sent": bad_sent,
        "bad_samples_counted": bad_counted,
        "torn_result_files": s.torn,
        "result_reads": s.reads,
        "rss_growth_pct": growth,
        "max_e_r_deg_after_recovery": max(|r| r.e_r_deg),
        "max_e_t_m_after_recovery": max(|r| r.e_t_m),
        "stage_crashes_unplanned": s.unplanned.len(),
        "unplanned": s.unplanned,
        "windows_converged": s.converged.len(),
        "restarts": s.sup.restarts(),
        "memory": s.memory.json(),
        "faults": records,
        "skipped": skipped,
        "seed": a.seed,
        "prefix": s.sup.prefix,
        "run_dir": s.sup.run_dir,
    });
    println!(
        "\nsoak: {:.0} s, {} faults, {} recovered, bad samples {}/{} counted, {} torn of {} reads, {} unplanned crashes, RSS growth {}",
        seconds,
        records.len(),
        recovered.len(),
        bad_counted,
        bad_sent,
        s.torn,
        s.reads,
        s.unplanned.len(),
        growth.map_or("n/a (run shorter than 3 warm-ups)".into(), |g| format!("{g:.2} %"))
    );
    if let Some(path) = &a.json {
        crate::write_atomic(path, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    if s.interrupted {
        bail!("interrupted");
    }
    let ok = records.iter().all(|r| r.recovered)
        && s.torn == 0
        && s.unplanned.is_empty()
        && bad_sent == bad_counted
        && growth.is_none_or(|g| g < 5.0);
    if !ok {
        return Err(crate::Refused("the soak found a broken invariant (see the table above)".into()).into());
    }
    result
}

#[allow(clippy::too_many_arguments)]
fn run_faults(
    a: &SoakArgs,
    kinds: &[FaultKind],
    s: &mut Soak,
    records: &mut Vec<FaultRecord>,
    skipped: &mut Vec<String>,
    bad_sent: &mut u64,
    bad_counted: &mut u64,
    writable: &mut Writable,
    clock_file: &Path,
) -> Result<()> {
    // A baseline first: the pipeline converges before anything is broken.
    println!("  warming up: waiting for a first converged window");
    if !s.until(a.recovery_timeout, |s| !s.converged.is_empty())? {
        bail!("no converged window within {} s before any fault", a.recovery_timeout);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let stages = s.stages();
    let mut round: Vec<(FaultKind, String)> = Vec::new();
    loop {
        if round.is_empty() {
            for &k in kinds {
                match k {
                    FaultKind::Kill => round.extend(stages.iter().map(|st| (k, st.to_string()))),
                    FaultKind::Stop => {
                        round.push((k, stages.choose(&mut rng).unwrap_or(&StageName::Average).to_string()))
                    }
                    FaultKind::Loan | FaultKind::Stale | FaultKind::Malformed => round.push((k, "lidar/scan".into())),
                    FaultKind::ReadOnly => round.push((k, "run dir".into())),
                    FaultKind::Clock => round.push((k, StageName::Ingest.to_string())),
                }
            }
            if a.in_order {
                round.reverse();
            } else {
                round.shuffle(&mut rng);
            }
        }
        // No new fault in the last 30 s; one in progress runs to its recovery (or timeout).
        if s.deadline.saturating_duration_since(Instant::now()) < Duration::from_secs(30) {
            break;
        }
        let (kind, target) = round.pop().expect("refilled above");
        let at = s.now_s();
        println!("  [{at:6.1} s] fault: {kind} {target}");
        let mut note = String::new();
        let condition = inject(a, s, kind, &target, &mut note, bad_sent, bad_counted, writable, clock_file);
        let condition = match condition {
            Ok(c) => c,
            Err(e) if note == "skipped" => {
                println!("  [{:6.1} s] skipped: {e:#}", s.now_s());
                skipped.push(format!("{kind}: {e:#}"));
                continue;
            }
            Err(e) => return Err(e),
        };
        // Back within tolerance: a converged window published after the fault's own
        // recovery condition held.
        let since = s.now_s();
        let mut rec = FaultRecord {
            kind,
            target,
            at_s: at,
            recovered: false,
            recovery_s: None,
            e_r_deg: None,
            e_t_m: None,
            note,
        };
        if condition {
            let timeout = (a.recovery_timeout - (since - at)).max(1.0);
            if s.until(timeout, |s| s.converged.last().is_some_and(|(t, _)| *t > since))? {
                let (t, e) = *s.converged.last().expect("checked");
                let published = s.sup.converged.unwrap_or(e);
                let (er, et) = s.error(&published);
                rec.recovery_s = Some(t - at);
                rec.e_r_deg = Some(er);
                rec.e_t_m = Some(et);
                rec.recovered = er <= a.max_e_r_deg && et <= a.max_e_t_m;
                if !rec.recovered {
                    rec.note = format!("{} estimate out of tolerance", rec.note);
                }
            } else {
                rec.note = format!("{} no converged window within {:.0} s", rec.note, a.recovery_timeout);
            }
        }
        println!(
            "  [{:6.1} s] {} {}: {}",
            s.now_s(),
            rec.kind,
            rec.target,
            if rec.recovered {
                format!("recovered in {:.1} s", rec.recovery_s.unwrap_or(0.0))
            } else {
                format!("NOT recovered ({})", rec.note)
            }
        );
        records.push(rec);
        s.idle(a.gap)?;
    }
    Ok(())
}

/// Injects one fault and waits for its own recovery condition (false: it did not hold).
/// Err with `note == "skipped"`: the fault cannot be made on this machine.
#[allow(clippy::too_many_arguments)]
fn inject(
    a: &SoakArgs,
    s: &mut Soak,
    kind: FaultKind,
    target: &str,
    note: &mut String,
    bad_sent: &mut u64,
    bad_counted: &mut u64,
    writable: &mut Writable,
    clock_file: &Path,
) -> Result<bool> {
    let timeout = a.recovery_timeout;
    match kind {
        FaultKind::Kill | FaultKind::Stop => {
            let stage = s.stages().into_iter().find(|x| x.as_str() == target).context("no such stage")?;
            let pid = s.pid(stage).with_context(|| format!("{stage} has no status file"))?;
            let before = s.progress(stage);
            if kind == FaultKind::Kill {
                *s.planned.entry(stage).or_default() += 1;
                // The pid the stage wrote itself (a child of ours).
                crate::sys::send_signal(pid, Signal::Kill).with_context(|| format!("killing {stage}"))?;
                let restarts = s.sup.restarts()[stage.as_str()];
                let ok = s.until(timeout, |s| {
                    s.sup.restarts()[stage.as_str()] > restarts
                        && s.pid(stage).is_some_and(|p| p != pid)
                        && s.progress(stage) > 0
                })?;
                *note = format!("pid {pid} killed");
                Ok(ok)
            } else {
                crate::sys::send_signal(pid, Signal::Stop).with_context(|| format!("stopping {stage}"))?;
                let r = s.idle(3.0);
                crate::sys::send_signal(pid, Signal::Cont).with_context(|| format!("continuing {stage}"))?;
                r?;
                let ok = s.until(timeout, |s| s.pid(stage) == Some(pid) && s.progress(stage) > before)?;
                *note = format!("pid {pid} stopped 3 s");
                Ok(ok && s.pid(stage) == Some(pid))
            }
        }
        FaultKind::Loan | FaultKind::Stale => {
            let mut child = spawn_injector(&s.sup, if kind == FaultKind::Loan { "loan" } else { "hold" })?;
            s.idle(0.5)?;
            let _ = child.kill();
            let _ = child.wait();
            *note = format!(
                "pid {} killed holding {}",
                child.id(),
                if kind == FaultKind::Loan { "a loan" } else { "samples" }
            );
            let (ingest, average) = (s.progress(StageName::Ingest), s.progress(StageName::Average));
            let prefix = s.sup.prefix.clone();
            Ok(s.until(timeout, |s| {
                let clean = dstcalib_ipc::nodes(&prefix).is_ok_and(|n| n.iter().all(|n| n.alive));
                clean && s.progress(StageName::Ingest) > ingest + 5 && s.progress(StageName::Average) > average + 5
            })?)
        }
        FaultKind::ReadOnly => {
            let dir = s.sup.run_dir.clone();
            if let Err(e) = set_read_only(&dir, true) {
                *note = "skipped".into();
                return Err(e);
            }
            writable.0 = Some(dir.clone());
            // Did it take? (A filesystem without the immutable flag.)
            if std::fs::write(dir.join(".soak-probe"), b"x").is_ok() {
                let _ = std::fs::remove_file(dir.join(".soak-probe"));
                set_read_only(&dir, false)?;
                writable.0 = None;
                *note = "skipped".into();
                bail!("{} stays writable for this user: a read-only folder cannot be simulated here", dir.display());
            }
            let result_mtime = |s: &Soak| std::fs::metadata(&s.sup.result_path).and_then(|m| m.modified()).ok();
            s.idle(20.0)?;
            set_read_only(&dir, false)?;
            writable.0 = None;
            let restored = std::time::SystemTime::now();
            let checkpoint = dir.join(crate::supervisor::CHECKPOINT_FILE);
            *note = "20 s read-only".into();
            Ok(s.until(timeout, |s| {
                let after = |m: Option<std::time::SystemTime>| m.is_some_and(|m| m >= restored);
                after(result_mtime(s)) && after(std::fs::metadata(&checkpoint).and_then(|m| m.modified()).ok())
            })?)
        }
        FaultKind::Clock => {
            std::fs::write(clock_file, b"step back")?;
            let before = s.progress(StageName::Average);
            *note = "stamps -5 s, seq from 0".into();
            Ok(s.until(timeout, |s| !clock_file.exists() && s.progress(StageName::Average) > before + 5)?)
        }
        FaultKind::Malformed => {
            let before: BTreeMap<StageName, serde_json::Value> =
                [StageName::Refine, StageName::Average, StageName::Depth]
                    .into_iter()
                    .map(|st| (st, s.status(st)))
                    .collect();
            let (n_scan, n_image) = send_malformed(&s.sup)?;
            *bad_sent += n_scan + n_image;
            let delta = |s: &Soak, st: StageName, stream| {
                header_rejects(&s.status(st), stream) - header_rejects(&before[&st], stream)
            };
            let counted = |s: &Soak| -> u64 {
                let by = |stream, n: u64| {
                    subscribers(stream).iter().map(|st| delta(s, *st, stream)).min().unwrap_or(0).min(n)
                };
                by(Stream::Scan, n_scan) + by(Stream::Image, n_image)
            };
            let ok = s.until(30.0, |s| counted(s) == n_scan + n_image)?;
            let c = counted(s);
            *bad_counted += c;
            let per: Vec<String> = [(Stream::Scan, n_scan), (Stream::Image, n_image)]
                .iter()
                .flat_map(|(stream, _)| subscribers(*stream).iter().map(move |st| (*st, *stream)))
                .map(|(st, stream)| format!("{st} {}", delta(s, st, stream)))
                .collect();
            *note = format!("{n_scan} scans + {n_image} images; counted {}", per.join(", "));
            Ok(ok)
        }
    }
}
