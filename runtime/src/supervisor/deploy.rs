//! Deploy files (`deploy/*.toml`, format in deploy/README.md): parsing, checking, and the
//! command line of each stage.

use crate::stage_name::StageName;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The stages in start order: every subscriber exists before the stage that feeds it.
pub const STAGES: [StageName; 5] = StageName::START_ORDER;

/// Flags the supervisor sets itself; a deploy file that sets them in `args` is refused.
const SUPERVISOR_FLAGS: [&str; 9] =
    ["--prefix", "--rig", "--status-dir", "--init", "--out", "--source", "--checkpoint", "--pathway", "--sb-model"];

/// The average stage's checkpoint, in the run folder.
pub const CHECKPOINT_FILE: &str = "average.checkpoint.json";

/// A deploy file (`deploy/*.toml`, format in deploy/README.md).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Deploy {
    pub pipeline: PipelineSection,
    #[serde(default)]
    pub supervisor: SupervisorSection,
    #[serde(default)]
    pub stages: BTreeMap<String, StageSection>,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineSection {
    /// `dstcalib/<rig>/<stream>` service names.
    #[serde(default = "default_rig")]
    pub rig: String,
    /// iceoryx2 prefix (default `dstcalib_<rig>_`).
    pub prefix: Option<String>,
    /// result.json, average-report.json, init.txt, status/ (relative to the deploy file).
    pub run_dir: PathBuf,
    /// What `ingest` plays (any source spec); leave out when another stack publishes
    /// `lidar/scan` and `camera/image` (then `ingest` does not run).
    pub source: Option<String>,
    pub camera: Option<String>,
    /// The initial extrinsic: a file (4x4 or 3x4 rows, relative to the deploy file), or
    /// `reference[+perturb:DEG,M]` against `source`'s reference.
    pub init: String,
    #[serde(default)]
    pub seed: u64,
    /// How the average stage solves a window: `pe` (the pose estimator alone), `sb-star` or
    /// `pe-sb-star` (the learned module in the infer stage; the default).
    #[serde(default = "default_pathway")]
    pub pathway: String,
    /// The learned module of `sb-star` and `pe-sb-star`: an ONNX file exported by
    /// models/trainer, or `shipped` (the default: the module inside the binary).
    #[serde(default = "default_sb_model")]
    pub sb_model: String,
}

fn default_pathway() -> String {
    dstcalib::sb::Pathway::PeSbStar.as_str().into()
}

fn default_sb_model() -> String {
    SHIPPED_MODULE.into()
}

pub use crate::args::SHIPPED_MODULE;

pub use crate::args::STREAM_PATHWAYS;

fn default_rig() -> String {
    "default".into()
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorSection {
    /// A stage whose heartbeat file is older than this is killed and restarted.
    pub heartbeat_timeout_s: f64,
    /// First restart delay; doubled after each failure up to `backoff_max_s`.
    pub backoff_initial_s: f64,
    pub backoff_max_s: f64,
    /// A stage that ran this long without failing starts over at `backoff_initial_s`.
    pub stable_after_s: f64,
    /// The supervisor gives up (stops everything, exit 1) when one stage failed more than this
    /// many times in a row without a stable run in between.
    pub max_restarts: u32,
    /// How long a stage gets to stop on SIGTERM before SIGKILL.
    pub stop_grace_s: f64,
    /// On start, the average stage goes on from the checkpoint in `run_dir` if there is one
    /// (a restarted pipeline resumes); false: the checkpoint is removed and the run starts from
    /// `init`. A stage restarted mid-run always resumes.
    pub resume: bool,
}

impl Default for SupervisorSection {
    fn default() -> Self {
        Self {
            heartbeat_timeout_s: 15.0,
            backoff_initial_s: 0.5,
            backoff_max_s: 30.0,
            stable_after_s: 60.0,
            max_restarts: 10,
            stop_grace_s: 30.0,
            resume: true,
        }
    }
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StageSection {
    #[serde(default = "yes")]
    pub enabled: bool,
    /// The stage's own flags (`dstcalib <stage> --help`).
    #[serde(default)]
    pub args: Vec<String>,
    /// CPUs the stage may run on (sched_setaffinity); empty = any.
    #[serde(default)]
    pub cpus: Vec<usize>,
    /// Overrides `supervisor.heartbeat_timeout_s` for this stage.
    pub heartbeat_timeout_s: Option<f64>,
}

fn yes() -> bool {
    true
}

impl Deploy {
    /// Reads and checks a deploy file. Relative paths in it (run_dir, init, source, args) are
    /// taken from the working directory, as on a command line.
    pub fn read(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading the deploy file {}", path.display()))?;
        Self::parse(path, &text)
    }

    /// A deploy file's `text` (`path` names it in errors), checked.
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let d: Deploy = toml::from_str(text).with_context(|| format!("parsing the deploy file {}", path.display()))?;
        d.check().with_context(|| format!("in the deploy file {}", path.display()))?;
        Ok(d)
    }

    /// The deploy's pathway.
    pub fn pathway(&self) -> Result<dstcalib::sb::Pathway> {
        dstcalib::sb::Pathway::parse(&self.pipeline.pathway, &STREAM_PATHWAYS)
            .map_err(|e| anyhow::anyhow!("[pipeline] pathway: {}", e.trim_start_matches("--pathway ")))
    }

    pub fn check(&self) -> Result<()> {
        self.pathway()?;
        for (name, s) in &self.stages {
            if StageName::parse(name).is_none() {
                bail!("[stages.{name}]: no such stage (stages: {})", StageName::list());
            }
            if let Some(f) = s.args.iter().find(|a| SUPERVISOR_FLAGS.contains(&a.split('=').next().unwrap_or(""))) {
                bail!("[stages.{name}] args: {f} is set by the supervisor (from [pipeline]); remove it");
            }
            if let Some(c) = s.cpus.iter().find(|&&c| c >= crate::sys::CPU_SETSIZE) {
                bail!("[stages.{name}] cpus: {c} is not a CPU number");
            }
            if let Some(v) = s.heartbeat_timeout_s.filter(|v| !(v.is_finite() && *v > 0.0)) {
                bail!("[stages.{name}] heartbeat_timeout_s = {v}: must be a positive number of seconds");
            }
        }
        let sup = &self.supervisor;
        for (what, v) in [
            ("heartbeat_timeout_s", sup.heartbeat_timeout_s),
            ("backoff_initial_s", sup.backoff_initial_s),
            ("backoff_max_s", sup.backoff_max_s),
            ("stop_grace_s", sup.stop_grace_s),
            ("stable_after_s", sup.stable_after_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("[supervisor] {what} = {v}: must be a positive number of seconds");
            }
        }
        if self.enabled(StageName::Ingest) && self.pipeline.source.is_none() {
            bail!("[stages.ingest] is enabled but [pipeline] has no source: give a source or set enabled = false");
        }
        if self.pipeline.init.starts_with("reference") && self.pipeline.source.is_none() {
            bail!("[pipeline] init = {:?} needs a source with a reference extrinsic", self.pipeline.init);
        }
        // Each stage's flags as the stage will parse them: a typo fails here, not in a
        // restart loop.
        for name in STAGES.into_iter().filter(|n| self.enabled(*n)) {
            let mut argv = vec!["dstcalib".to_string(), name.to_string()];
            argv.extend(self.stage_args(name, Path::new("run"), Path::new("init.txt")));
            if let Err(e) = <crate::stage::StageLine as clap::Parser>::try_parse_from(&argv) {
                let msg = e.to_string();
                let what: Vec<&str> = msg
                    .lines()
                    .take_while(|l| !l.starts_with("Usage:"))
                    .map(str::trim)
                    .filter(|l| !l.is_empty())
                    .collect();
                bail!("[stages.{name}] args: {}", what.join(" ").trim_start_matches("error: "));
            }
        }
        Ok(())
    }

    /// The command line of `stage` (after `dstcalib <stage>`): the flags the supervisor sets
    /// (prefix, rig, status dir under `run_dir`; source for ingest; `init` for refine and
    /// average; the report file for average), then the deploy's own `args`.
    pub fn stage_args(&self, stage: StageName, run_dir: &Path, init: &Path) -> Vec<String> {
        let p = &self.pipeline;
        let mut args = vec!["--prefix".into(), self.prefix(), "--rig".into(), p.rig.clone()];
        args.extend(["--status-dir".into(), run_dir.join("status").display().to_string()]);
        match stage {
            StageName::Ingest => {
                args.extend(["--source".into(), p.source.clone().unwrap_or_default()]);
                if let Some(c) = &p.camera {
                    args.extend(["--camera".into(), c.clone()]);
                }
            }
            StageName::Refine => args.extend(["--init".into(), init.display().to_string()]),
            StageName::Infer => {
                if self.pathway().is_ok_and(|p| p.is_learned()) {
                    args.extend(["--init".into(), init.display().to_string()]);
                    args.extend(["--sb-model".into(), p.sb_model.clone()]);
                }
            }
            StageName::Average => {
                args.extend(["--init".into(), init.display().to_string()]);
                args.extend(["--out".into(), run_dir.join("average-report.json").display().to_string()]);
                args.extend(["--checkpoint".into(), run_dir.join(CHECKPOINT_FILE).display().to_string()]);
                args.extend(["--pathway".into(), p.pathway.clone()]);
                if self.pathway().is_ok_and(|p| p.is_learned()) {
                    args.extend(["--sb-model".into(), p.sb_model.clone()]);
                }
            }
            StageName::Depth => {}
        }
        args.extend(self.stages.get(stage.as_str()).map(|s| s.args.clone()).unwrap_or_default());
        args
    }

    pub fn enabled(&self, stage: StageName) -> bool {
        self.stages.get(stage.as_str()).is_none_or(|s| s.enabled)
    }

    pub fn prefix(&self) -> String {
        self.pipeline.prefix.clone().unwrap_or_else(|| format!("dstcalib_{}_", self.pipeline.rig))
    }
}

/// A deploy as TOML (what `run --print-deploy` shows: a starting point for a deploy file).
pub fn deploy_toml(d: &Deploy) -> Result<String> {
    Ok(toml::to_string_pretty(d)?)
}
