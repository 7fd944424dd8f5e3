//! `dstcalib launch --deploy FILE`: the supervisor. Starts the stage processes of one deploy
//! file (subscribers first), watches them — a child that exits, a heartbeat file that goes
//! stale, a node iceoryx2 reports dead — removes the shared memory a dead stage left, restarts
//! it with exponential backoff (a restarted `refine`/`average` resumes from the last converged
//! extrinsic, not from the initial guess), stops everything in order on SIGINT/SIGTERM, and
//! keeps `<run_dir>/result.json` current with atomic writes (a reader never sees a torn file).
//! `dstcalib run` is this supervisor on an embedded deploy.

mod deploy;
mod supervisor;

pub use deploy::{deploy_toml, Deploy, PipelineSection, StageSection, SupervisorSection, CHECKPOINT_FILE, STAGES};
pub use supervisor::{extrinsic_se3, Event, Supervisor};

use anyhow::Result;
use clap::Args;
use dstcalib::metrics::extrinsic_error;
use ipc_schemas::reason_text;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Debug, Args)]
pub struct LaunchArgs {
    /// The deploy file (see deploy/README.md; examples in deploy/).
    #[arg(long)]
    pub deploy: PathBuf,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Overrides `[pipeline] run_dir`.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Overrides `[pipeline] prefix` (one pipeline per prefix on a machine).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Check the deploy file and print the command line of every stage; start nothing.
    #[arg(long)]
    pub check: bool,
}

/// Prints what happened; true when something worth a line happened.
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

pub fn launch(a: &LaunchArgs) -> Result<()> {
    let mut deploy = Deploy::read(&a.deploy)?;
    if let Some(d) = &a.run_dir {
        deploy.pipeline.run_dir = d.clone();
    }
    if let Some(p) = &a.prefix {
        deploy.pipeline.prefix = Some(p.clone());
    }
    if a.check {
        let p = &deploy.pipeline;
        println!(
            "{}: valid; prefix {}, rig {}, run dir {}",
            a.deploy.display(),
            deploy.prefix(),
            p.rig,
            p.run_dir.display()
        );
        for name in STAGES.iter().rev() {
            let s = deploy.stages.get(*name);
            match deploy.enabled(name) {
                true => println!("  dstcalib {name} {}", s.map(|s| s.args.join(" ")).unwrap_or_default()),
                false => println!("  {name}: not run (another process publishes its streams)"),
            }
        }
        return Ok(());
    }
    let t0 = Instant::now();
    let mut sup = Supervisor::start(deploy)?;
    println!(
        "dstcalib launch: {} stage(s) of {} (prefix {}); result: {}",
        sup.stages.len(),
        a.deploy.display(),
        sup.prefix,
        sup.result_path.display()
    );
    let deadline = a.duration.map(|d| t0 + Duration::from_secs_f64(d));
    while deadline.is_none_or(|d| Instant::now() < d) {
        if !sup.wait(Duration::from_millis(200)) {
            println!("stopping (signal)");
            break;
        }
        for e in sup.poll()? {
            print_event(&sup, &e, t0);
        }
    }
    sup.stop();
    if let Some(e) = sup.stopped_with {
        print_event(&sup, &Event::Estimate(Box::new(e)), t0);
    }
    println!("stopped; result: {}", sup.result_path.display());
    Ok(())
}
