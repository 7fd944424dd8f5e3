//! The supervisor of one deploy: starts the stages, watches them, restarts what dies, keeps
//! `result.json` current, stops everything in order.

mod deploy;

pub use deploy::{deploy_toml, Deploy, PipelineSection, StageSection, SupervisorSection, CHECKPOINT_FILE, STAGES};

pub use crate::stage::extrinsic_se3;
use crate::stage_name::StageName;
use anyhow::{bail, Context, Result};
use dstcalib::extrinsic_file::parse_init;
use dstcalib::geometry::Se3;
use dstcalib::metrics::extrinsic_error;
use dstcalib_ipc::{cleanup_prefix, remove_dead_nodes, IpcNode, ValueSubscriber};
use ipc_schemas::{reason_text, Extrinsic, Stream, STATE_CONVERGED};
use std::collections::BTreeMap;
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// How long a starting stage may take before its first heartbeat.
const STARTUP_GRACE: Duration = Duration::from_secs(120);

/// One supervised stage process.
pub struct Supervised {
    name: StageName,
    cpus: Vec<usize>,
    heartbeat_timeout: Duration,
    child: Option<Child>,
    started: Instant,
    /// When the next start is due (after a failure).
    due: Option<Instant>,
    backoff: Duration,
    /// Failures since the last stable run.
    failures: u32,
    restarts: u32,
    last_failure: Option<String>,
}

/// What happened in one [`Supervisor::poll`].
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A stage died or hung and was (or will be) restarted.
    Failed {
        stage: StageName,
        why: String,
    },
    Restarted {
        stage: StageName,
        restarts: u32,
    },
    /// The source reached the end of its recording (exit 0; not restarted).
    Finished {
        stage: StageName,
    },
    /// Shared memory of dead nodes removed.
    CleanedUp {
        nodes: Vec<String>,
    },
    /// A new estimate arrived on `calib/extrinsic`.
    Estimate(Box<Extrinsic>),
}

/// The running pipeline of one deploy.
pub struct Supervisor {
    pub deploy: Deploy,
    pub prefix: String,
    pub run_dir: PathBuf,
    pub status_dir: PathBuf,
    pub result_path: PathBuf,
    init_path: PathBuf,
    /// The last converged extrinsic (restarted stages resume from it).
    resume_path: PathBuf,
    pub init: Se3,
    /// The source's reference, when it has one (errors are reported against it).
    pub truth: Option<Se3>,
    pub stages: Vec<Supervised>,
    /// The supervisor's node and its `calib/extrinsic` subscriber (None once dropped).
    ipc: Option<(ValueSubscriber<Extrinsic>, IpcNode)>,
    pub latest: Option<Extrinsic>,
    pub converged: Option<Extrinsic>,
    /// `calib/paths` (with a learned pathway) and its latest window.
    paths: Option<ValueSubscriber<ipc_schemas::PathEstimates>>,
    pub latest_paths: Option<ipc_schemas::PathEstimates>,
    pub windows: u64,
    /// An estimate that arrived while stopping (printed by the caller).
    pub stopped_with: Option<Extrinsic>,
    last_sweep: Instant,
    started: Instant,
    /// The `dstcalib` binary the stages are started from.
    exe: PathBuf,
}

impl Supervisor {
    /// Writes the init file and starts every enabled stage, subscribers first.
    pub fn start(deploy: Deploy) -> Result<Self> {
        let exe = std::env::current_exe().context("finding the dstcalib binary to start the stages from")?;
        Self::start_with(deploy, exe)
    }

    /// [`Supervisor::start`] with the stages started from the `dstcalib` binary `exe` (a
    /// caller that is not that binary: a test, another program).
    pub fn start_with(deploy: Deploy, exe: PathBuf) -> Result<Self> {
        deploy.check()?;
        let p = &deploy.pipeline;
        let learned = deploy.pathway()?.is_learned();
        // The learned module is refused here, not in a restart loop: a file that is not a
        // module, another schema, a virtual camera this camera cannot fill.
        let module = if learned {
            eprintln!("loading the learned module {} to check it ...", p.sb_model);
            Some(crate::stage::load_module(&p.sb_model).context("[pipeline] sb_model")?)
        } else {
            None
        };
        let truth = match &p.source {
            Some(src) => {
                let source = dstcalib::sources::open_source(src, p.camera.as_deref())?;
                let first = source.frame(0)?;
                if let Some(m) = &module {
                    let (camera, _, _) = first.undistorted().map_err(anyhow::Error::msg)?;
                    m.fits_camera(&camera).map_err(|e| anyhow::anyhow!("[pipeline] pathway {}: {e}", p.pathway))?;
                }
                first.reference.map(|r| r.camera_from_lidar)
            }
            None => None,
        };
        let init = parse_init(&p.init, truth, p.seed).context("[pipeline] init")?;
        let run_dir = p.run_dir.clone();
        let status_dir = run_dir.join("status");
        std::fs::create_dir_all(&status_dir).with_context(|| format!("creating {}", status_dir.display()))?;
        let init_path = run_dir.join("init.txt");
        crate::write_atomic(&init_path, init_text(&init).as_bytes())?;
        let resume_path = run_dir.join("resume.txt");
        let _ = std::fs::remove_file(&resume_path);
        if !deploy.supervisor.resume {
            let _ = std::fs::remove_file(run_dir.join(CHECKPOINT_FILE));
        }
        let prefix = deploy.prefix();
        let alive: Vec<String> = dstcalib_ipc::nodes(&prefix)?
            .into_iter()
            .filter(|n| n.alive)
            .map(|n| format!("{} (pid {})", n.name, n.pid.unwrap_or(0)))
            .collect();
        if !alive.is_empty() {
            bail!(
                "the iceoryx2 prefix {prefix} is in use by {} live node(s): {}. Another pipeline runs with it: stop it, or give this one its own prefix",
                alive.len(),
                alive.join(", ")
            );
        }
        // What a previous run of this prefix left behind (a crashed supervisor).
        let _ = cleanup_prefix(&prefix);
        let node = IpcNode::for_process(&prefix, "supervisor", &p.rig)?;
        let estimates = node.value_subscriber::<Extrinsic>(Stream::Extrinsic)?;
        let sup = &deploy.supervisor;
        let mut stages = Vec::new();
        for name in STAGES {
            if !deploy.enabled(name) {
                continue;
            }
            let section = deploy.stages.get(name.as_str());
            stages.push(Supervised {
                name,
                cpus: section.map(|s| s.cpus.clone()).unwrap_or_default(),
                heartbeat_timeout: Duration::from_secs_f64(
                    section.and_then(|s| s.heartbeat_timeout_s).unwrap_or(sup.heartbeat_timeout_s),
                ),
                child: None,
                started: Instant::now(),
                due: Some(Instant::now()),
                backoff: Duration::from_secs_f64(sup.backoff_initial_s),
                failures: 0,
                restarts: 0,
                last_failure: None,
            });
        }
        let now = Instant::now();
        let mut s = Self {
            prefix,
            result_path: run_dir.join("result.json"),
            run_dir,
            status_dir,
            init_path,
            resume_path,
            init,
            truth,
            stages,
            paths: if learned { Some(node.value_subscriber(ipc_schemas::Stream::Paths)?) } else { None },
            ipc: Some((estimates, node)),
            latest: None,
            converged: None,
            latest_paths: None,
            windows: 0,
            stopped_with: None,
            last_sweep: now,
            exe,
            started: now,
            deploy,
        };
        for i in 0..s.stages.len() {
            s.spawn(i)?;
            if s.stages[i].name != StageName::Ingest {
                // Subscribers first, so the first frames are not lost.
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        s.write_result()?;
        Ok(s)
    }

    fn spawn(&mut self, i: usize) -> Result<()> {
        // A restarted refine or average resumes from the last converged extrinsic.
        let init = if self.resume_path.exists() { &self.resume_path } else { &self.init_path };
        let args = self.deploy.stage_args(self.stages[i].name, &self.run_dir, init);
        let st = &mut self.stages[i];
        let log_path = self.status_dir.join(format!("{}.log", st.name));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let mut cmd = Command::new(&self.exe);
        cmd.arg(st.name.as_str()).args(&args).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
        // The stage stops (SIGTERM) when the supervisor dies, even by SIGKILL.
        crate::sys::bind_child_to_parent(&mut cmd, std::process::id(), st.cpus.clone());
        // Its own process group: a Ctrl-C in the terminal reaches the supervisor only, which
        // then stops the stages in order instead of racing them.
        cmd.process_group(0);
        let child = cmd.spawn().with_context(|| format!("starting the {} stage", st.name))?;
        tracing::info!(stage = %st.name, pid = child.id(), "started");
        st.child = Some(child);
        st.started = Instant::now();
        st.due = None;
        Ok(())
    }

    /// Restarts per stage.
    pub fn restarts(&self) -> BTreeMap<String, u32> {
        self.stages.iter().map(|s| (s.name.to_string(), s.restarts)).collect()
    }

    /// Sleeps up to `dt` (false on SIGINT/SIGTERM), then checks every stage and the estimate
    /// stream once.
    pub fn wait(&self, dt: Duration) -> bool {
        self.ipc.as_ref().is_some_and(|(_, n)| n.node.wait(dt).is_ok())
    }

    pub fn poll(&mut self) -> Result<Vec<Event>> {
        let mut events = Vec::new();
        let sup = self.deploy.supervisor.clone();
        let mut failed_any = false;
        for st in &mut self.stages {
            let Some(child) = st.child.as_mut() else { continue };
            let why = match child.try_wait() {
                // A replay without --loop that reached its end: done, not failed.
                Ok(Some(status)) if status.success() && st.name == StageName::Ingest => {
                    st.child = None;
                    events.push(Event::Finished { stage: st.name });
                    continue;
                }
                Ok(Some(status)) => Some(format!("exited ({status})")),
                Ok(None) => {
                    let age = heartbeat_age(&self.status_dir, st.name, child.id());
                    let up = st.started.elapsed();
                    match age {
                        Some(a) if a > st.heartbeat_timeout => Some(format!(
                            "hung: no heartbeat for {:.0} s (limit {:.0} s); killed",
                            a.as_secs_f64(),
                            st.heartbeat_timeout.as_secs_f64()
                        )),
                        // Loading and optimising a depth network takes a while before the first beat.
                        None if up > st.heartbeat_timeout.max(STARTUP_GRACE) => Some(format!(
                            "wrote no heartbeat within {:.0} s of starting; killed",
                            st.heartbeat_timeout.max(STARTUP_GRACE).as_secs_f64()
                        )),
                        _ => None,
                    }
                }
                Err(e) => Some(format!("cannot be waited for: {e}")),
            };
            let Some(why) = why else {
                if st.started.elapsed().as_secs_f64() > sup.stable_after_s {
                    st.failures = 0;
                    st.backoff = Duration::from_secs_f64(sup.backoff_initial_s);
                }
                continue;
            };
            let _ = child.kill();
            let _ = child.wait();
            st.child = None;
            st.failures += 1;
            let log = self.status_dir.join(format!("{}.log", st.name));
            tracing::info!(
                stage = %st.name,
                "{why}; restarting in {:.1} s (log: {})",
                st.backoff.as_secs_f64(),
                log.display()
            );
            st.last_failure = Some(why.clone());
            if st.failures > sup.max_restarts {
                bail!(
                    "the {} stage failed {} times in a row (last: {why}); giving up. Its log: {}",
                    st.name,
                    st.failures,
                    log.display()
                );
            }
            st.due = Some(Instant::now() + st.backoff);
            st.backoff = (st.backoff * 2).min(Duration::from_secs_f64(sup.backoff_max_s));
            events.push(Event::Failed { stage: st.name, why });
            failed_any = true;
        }
        if failed_any || self.last_sweep.elapsed() > Duration::from_secs(5) {
            // iceoryx2's view: the dead stage's ports, segments and node files.
            self.last_sweep = Instant::now();
            match remove_dead_nodes(&self.prefix) {
                Ok(dead) if !dead.is_empty() => {
                    events.push(Event::CleanedUp { nodes: dead.into_iter().map(|n| n.name).collect() })
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("{}; trying again in 5 s", e.chain()),
            }
        }
        for i in 0..self.stages.len() {
            if self.stages[i].due.is_some_and(|d| Instant::now() >= d) {
                let was_started = self.stages[i].failures > 0;
                if let Err(e) = self.spawn(i) {
                    // Counted like a crash: backoff, and the give-up limit.
                    let st = &mut self.stages[i];
                    st.failures += 1;
                    let why = format!("could not be started: {e:#}");
                    if st.failures > sup.max_restarts {
                        bail!("the {} stage {why} ({} times in a row); giving up", st.name, st.failures);
                    }
                    st.due = Some(Instant::now() + st.backoff);
                    st.backoff = (st.backoff * 2).min(Duration::from_secs_f64(sup.backoff_max_s));
                    events.push(Event::Failed { stage: st.name, why });
                    continue;
                }
                if was_started {
                    self.stages[i].restarts += 1;
                    events.push(Event::Restarted { stage: self.stages[i].name, restarts: self.stages[i].restarts });
                }
            }
        }
        if let Some(e) = self.take_estimate() {
            events.push(Event::Estimate(Box::new(e)));
        }
        let paths = self.paths.as_ref().and_then(|s| s.latest().ok().flatten());
        if let Some(p) = paths.filter(|p| match p.validate() {
            Ok(()) => true,
            Err(err) => {
                tracing::warn!("calib/paths sample ignored: {err}");
                false
            }
        }) {
            // After its window's estimate: result.json again, with both paths.
            self.latest_paths = Some(p);
            if let Err(err) = self.write_result() {
                tracing::warn!("result.json not updated: {err:#}");
            }
        }
        Ok(events)
    }

    /// A new estimate from `calib/extrinsic`, if one arrived: remembered, `resume.txt` and
    /// `result.json` rewritten. Write failures (a full disk) are logged, not fatal: the stages
    /// go on and the next window tries again.
    fn take_estimate(&mut self) -> Option<Extrinsic> {
        let latest = match &self.ipc {
            Some((estimates, _)) => match estimates.latest() {
                Ok(l) => l,
                Err(e) => {
                    tracing::warn!("{}", e.chain());
                    None
                }
            },
            None => None,
        };
        let e = latest?;
        if let Err(err) = e.validate() {
            tracing::warn!("calib/extrinsic sample ignored: {err}");
            return None;
        }
        // A restarted average stage publishes its checkpointed estimate again: not a new window.
        if self.latest.is_some_and(|l| l.seq == e.seq && l.stamp_ns == e.stamp_ns) {
            return None;
        }
        self.windows += 1;
        self.latest = Some(e);
        if e.state == STATE_CONVERGED {
            self.converged = Some(e);
            if let Err(err) = crate::write_atomic(&self.resume_path, init_text(&extrinsic_se3(&e)).as_bytes()) {
                tracing::warn!("{err:#}");
            }
        }
        if let Err(err) = self.write_result() {
            tracing::warn!("result.json not updated: {err:#}");
        }
        Some(e)
    }

    /// `result.json`: the extrinsic to use (the last converged one, else the initial guess,
    /// marked as such), the latest window's verdict, restarts; replaced atomically.
    fn write_result(&self) -> Result<()> {
        let published = self.converged.map(|e| extrinsic_se3(&e)).unwrap_or(self.init);
        let state = match (self.converged, self.latest) {
            (Some(_), Some(l)) if l.state == STATE_CONVERGED => "converged",
            (Some(_), _) => "degraded",
            (None, _) => "not converged",
        };
        let err = |t: &Se3| {
            self.truth.map(|g| {
                let e = extrinsic_error(t, &g);
                serde_json::json!({"e_r_deg": e.e_r_deg, "e_t_m": e.e_t_m,
                    "roll_deg": e.roll_deg, "pitch_deg": e.pitch_deg, "yaw_deg": e.yaw_deg,
                    "x_m": e.x_m, "y_m": e.y_m, "z_m": e.z_m})
            })
        };
        let v = serde_json::json!({
            "state": state,
            "camera_from_lidar": published.to_rows(),
            "source": if self.converged.is_some() { "converged window" } else { "initial guess (nothing converged yet)" },
            "converged_window": self.converged.map(|e| window_json(&e)),
            "latest_window": self.latest.map(|e| window_json(&e)),
            "windows": self.windows,
            "error_vs_reference": err(&published),
            "initial_error_vs_reference": err(&self.init),
            "restarts": self.restarts(),
            "uptime_s": self.started.elapsed().as_secs_f64(),
            "prefix": self.prefix,
            "rig": self.deploy.pipeline.rig,
            "pathway": self.deploy.pipeline.pathway,
            "paths": self.latest_paths.map(|p| paths_json(&p, |t| err(t))),
        });
        crate::write_atomic(&self.result_path, serde_json::to_string_pretty(&v)?.as_bytes())
    }

    /// Stops every stage: SIGTERM in reverse start order (the source first), SIGKILL after
    /// the grace period; then removes the prefix's shared memory.
    pub fn stop(&mut self) {
        let grace = Duration::from_secs_f64(self.deploy.supervisor.stop_grace_s);
        for st in self.stages.iter().rev() {
            if let Some(c) = &st.child {
                // Our own child: the worst case is ESRCH (it has just exited).
                let _ = crate::sys::send_signal(c.id() as i32, crate::sys::Signal::Term);
            }
        }
        let deadline = Instant::now() + grace;
        for st in &mut self.stages {
            let Some(mut c) = st.child.take() else { continue };
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
                    _ => {
                        tracing::warn!("{} did not stop on SIGTERM within {grace:?}; killing it", st.name);
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
        // A window the average stage finished while stopping.
        if let Some(e) = self.take_estimate() {
            self.stopped_with = Some(e);
        }
        let _ = self.write_result();
    }

    /// The stages' status files, by stage.
    pub fn stage_stats(&self) -> serde_json::Value {
        stage_stats(&self.status_dir)
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        self.stop();
        // The supervisor's own node (its ports first) must be gone before the prefix can be
        // removed.
        drop(self.paths.take());
        drop(self.ipc.take());
        let _ = cleanup_prefix(&self.prefix);
    }
}

fn window_json(e: &Extrinsic) -> serde_json::Value {
    serde_json::json!({
        "seq": e.seq,
        "state": ipc_schemas::state_text(e.state),
        "quaternion_wxyz": e.quaternion_wxyz,
        "translation_m": e.translation_m,
        "spread_rotation_deg": e.spread_rotation_deg,
        "spread_translation_m": e.spread_translation_m,
        "frames_used": e.frames_used,
        "frames_skipped": e.frames_skipped,
        "reason": reason_text(&e.reason),
    })
}

/// Prints one line for what happened (`launch`, `run`).
pub fn print_event(sup: &Supervisor, e: &Event, t0: Instant) {
    let t = t0.elapsed().as_secs_f64();
    match e {
        Event::Failed { stage, why } => println!("  [{t:>6.1} s] {stage} {why}; restarting it"),
        Event::Restarted { stage, restarts } => println!("  [{t:>6.1} s] {stage} restarted (restart {restarts})"),
        Event::Finished { stage } => println!("  [{t:>6.1} s] {stage} reached the end of its recording"),
        Event::CleanedUp { nodes } => {
            println!("  [{t:>6.1} s] removed the shared memory of dead node(s): {}", nodes.join(", "))
        }
        Event::Estimate(e) => {
            let state = ipc_schemas::state_text(e.state);
            let err = sup.truth.map(|g| extrinsic_error(&extrinsic_se3(e), &g));
            println!(
                "  window {:>3} [{t:>6.1} s] {state:<9} frames {:>3}  {}  {}",
                e.seq,
                e.frames_used,
                err.map_or(String::new(), |x| format!("e_r {:.3}°  e_t {:.3} m", x.e_r_deg, x.e_t_m)),
                reason_text(&e.reason)
            );
        }
    }
}

pub fn init_text(t: &Se3) -> String {
    let rows: Vec<String> =
        t.to_rows().iter().map(|r| r.iter().map(|v| format!("{v:.12}")).collect::<Vec<_>>().join(" ")).collect();
    rows.join("\n") + "\n"
}

/// Age of a stage's heartbeat, if its status file is from this process (`pid`).
fn heartbeat_age(dir: &Path, stage: StageName, pid: u32) -> Option<Duration> {
    let file = crate::status_file::StatusFile::read(dir, stage)?;
    (file.pid == pid).then(|| file.heartbeat_age())
}

/// Every stage's status file (null where there is none).
pub fn stage_stats(dir: &Path) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for s in STAGES.iter().rev() {
        let v = std::fs::read_to_string(crate::status_file::StatusFile::path(dir, *s))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .unwrap_or(serde_json::Value::Null);
        m.insert(s.to_string(), v);
    }
    serde_json::Value::Object(m)
}

/// A `calib/paths` window as result.json gives it: each path's estimate (camera_from_lidar
/// rows) with its error against the reference (`err`), their disagreement, which one was
/// published and why.
fn paths_json(p: &ipc_schemas::PathEstimates, err: impl Fn(&Se3) -> Option<serde_json::Value>) -> serde_json::Value {
    let pose = |q: [f64; 4], t: [f64; 3]| Se3::from_quaternion_wxyz(q, nalgebra::Vector3::from(t));
    let path = |valid: u32, q, t, sr: [f64; 3], st: [f64; 3]| {
        (valid == 1).then(|| {
            let x = pose(q, t);
            serde_json::json!({"camera_from_lidar": x.to_rows(), "error_vs_reference": err(&x),
                "spread_rotation_deg": sr, "spread_translation_m": st})
        })
    };
    serde_json::json!({
        "window": p.seq,
        "published": ipc_schemas::path_text(p.published),
        "agreement": match p.agreement {
            ipc_schemas::PATHS_AGREE => "agree",
            ipc_schemas::PATHS_DISAGREE => "disagree",
            _ => "not compared",
        },
        "sb_star": path(p.sb_star_valid, p.sb_star_quaternion_wxyz, p.sb_star_translation_m,
            p.sb_star_spread_rotation_deg, p.sb_star_spread_translation_m),
        "geometric": path(p.geometric_valid, p.geometric_quaternion_wxyz, p.geometric_translation_m,
            p.geometric_spread_rotation_deg, p.geometric_spread_translation_m),
        "disagreement_rotation_deg": p.disagreement_rotation_deg,
        "disagreement_translation_m": p.disagreement_translation_m,
        "frames_estimated": p.frames_estimated,
        "frames_refused": p.frames_refused,
        "sb_ms_per_frame": p.sb_ms_per_frame,
        "why": reason_text(&p.reason),
    })
}
