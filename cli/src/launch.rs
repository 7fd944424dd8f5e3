//! `dstcalib launch --deploy FILE`: the supervisor. Starts the stage processes of one deploy
//! file (subscribers first), watches them — a child that exits, a heartbeat file that goes
//! stale, a node iceoryx2 reports dead — removes the shared memory a dead stage left, restarts
//! it with exponential backoff (a restarted `refine`/`average` resumes from the last converged
//! extrinsic, not from the initial guess), stops everything in order on SIGINT/SIGTERM, and
//! keeps `<run_dir>/result.json` current with atomic writes (a reader never sees a torn file).
//! `dstcalib run` is this supervisor on an embedded deploy.

use anyhow::Result;
use clap::Args;
use dstcalib_runtime::supervisor::{print_event, Deploy, Event, Supervisor, STAGES};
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
        for name in STAGES.into_iter().rev() {
            let s = deploy.stages.get(name.as_str());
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
