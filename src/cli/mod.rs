//! The command line. `main` only sets up; each command is a function over parsed args.

mod bench;
mod calibrate;
mod dar_eval;
mod dataset;
mod eval;
pub mod fuzz;
mod launch;
mod overlay;
mod procs;
mod run;
mod soak;
mod status;
mod synth;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "dstcalib", version, about = "Online target-free LiDAR-camera extrinsic calibration (DST-Calib)")]
#[command(after_help = SOURCES_HELP)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

pub const SOURCES_HELP: &str = "Source specs (KIND:PATH):
  kitti-raw:DIR       a KITTI raw drive (image_02|image_03, velodyne_points, calib/ or the date folder)
  kitti-odometry:DIR  a KITTI odometry sequence (calib.txt with P0..P3 and Tr, image_2, velodyne)
  kitti-object:DIR    the KITTI object layout (calib/N.txt, image_2, velodyne)
  nuscenes:DIR        a nuScenes sample exported with calib.json (--camera CAM_FRONT, CAM_BACK_LEFT, ...)
  opencalib:DIR       OpenCalib: calib.txt + calib.pcd + calib.jpg, or *-intrinsic/extrinsic.json + N.pcd + N.png
  folder:DIR          calib.toml + lidar/*.bin|*.pcd + images/*.png|*.jpg (format in the README)
  synth:RIG[,seed=S][,frames=N]  frames generated on the fly by the synthetic world (see `dstcalib synth --help`)";

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Draw the LiDAR points on a camera image with an extrinsic: how a calibration is checked.
    Overlay(overlay::OverlayArgs),
    /// Depth metrics of DAR against least-squares and median scaling over a recording.
    DarEval(dar_eval::DarEvalArgs),
    /// Calibrate the extrinsic over a window of frames from an initial guess.
    Calibrate(calibrate::CalibrateArgs),
    /// The paper's evaluation protocol: seeded (or CSV) initial errors, one calibration each.
    Eval(eval::EvalArgs),
    /// Training pairs for the single-branch evaluation module: double-sided (or single-sided,
    /// LDP-LDP) augmentation of a recording's frames, sharded, with a manifest.
    Dataset(dataset::DatasetArgs),
    /// Write a synthetic recording (KITTI raw layout) from a rig preset.
    Synth(synth::SynthArgs),
    /// Benchmarks: the per-frame budget (networks on tract against onnxruntime, every stage,
    /// the pipeline end to end, the iceoryx2 hop); `bench ipc` runs only the hop.
    Bench(bench::BenchArgs),
    /// The pipeline on a synthetic stream under injected faults (kill -9, SIGSTOP, dead
    /// publishers and subscribers, a read-only run folder, a clock step, malformed samples),
    /// with its invariants checked throughout; a table and --json at the end.
    Soak(soak::SoakArgs),
    /// Soak helper: holds a pipeline's shared memory until killed.
    #[command(hide = true)]
    SoakInject(soak::InjectArgs),
    /// Write the fuzz targets' built-in seeds into DIR/<target>/ (used by fuzz/run.sh).
    #[command(hide = true)]
    FuzzSeeds(fuzz::SeedsArgs),
    /// The supervisor: starts, watches and restarts the stage processes of a deploy file.
    Launch(launch::LaunchArgs),
    /// The embedded default: the five stage processes over iceoryx2 on a synthetic stream,
    /// from a perturbed extrinsic, until an estimate converges.
    Run(run::RunArgs),
    /// What a pipeline is doing: stages, rates, skips, rejects, input ages, nodes, services,
    /// the current estimate.
    Status(status::StatusArgs),
    /// Stage process: play a recording or synthetic stream into shared memory.
    Ingest(procs::IngestArgs),
    /// Stage process: camera image -> relative depth.
    Depth(procs::DepthStageArgs),
    /// Stage process: relative -> metric depth (robust DAR) at the current extrinsic.
    Refine(procs::RefineArgs),
    /// Stage process: metric depth -> camera depth cloud (and the learned module, later).
    Infer(procs::InferArgs),
    /// Stage process: window pose estimator, averaging, checks, verdict -> calib/extrinsic.
    Average(procs::AverageArgs),
}

/// Parses the arguments, runs the command, prints an error chain once.
pub fn main() -> ExitCode {
    dstcalib::tune_process();
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into());
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let result = match cli.command {
        Command::Overlay(args) => overlay::run(&args),
        Command::DarEval(args) => dar_eval::run(&args),
        Command::Synth(args) => synth::run(&args),
        Command::Dataset(args) => dataset::run(&args),
        Command::Calibrate(args) => calibrate::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Soak(args) => soak::soak(&args),
        Command::SoakInject(args) => soak::inject_process(&args),
        Command::FuzzSeeds(args) => fuzz::write_seeds(&args),
        Command::Run(args) => run::run(&args),
        Command::Launch(args) => launch::launch(&args),
        Command::Status(args) => status::status(&args),
        Command::Ingest(args) => procs::ingest(&args),
        Command::Depth(args) => procs::depth(&args),
        Command::Refine(args) => procs::refine(&args),
        Command::Infer(args) => procs::infer(&args),
        Command::Average(args) => procs::average(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<Refused>().is_some() => {
            eprintln!("refused: {e}");
            ExitCode::from(3)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Where a command's relative depth comes from (shared by dar-eval, calibrate, eval).
#[derive(Debug, clap::Args)]
pub struct DepthArgs {
    /// The depth network (ONNX). Its model card is X.toml or X.card.toml beside it, or --model-card.
    #[arg(long, conflicts_with = "depth")]
    pub depth_model: Option<std::path::PathBuf>,
    #[arg(long)]
    pub model_card: Option<std::path::PathBuf>,
    /// `shipped` (the depth network dstcalib ships, trained on its synthetic world: the default
    /// on synth: sources) or `simulated[:PRESET]` (ideal, good, weak; default good: the
    /// synthetic world's simulated monocular depth instead of a network, synthetic recordings
    /// only).
    #[arg(long)]
    pub depth: Option<String>,
}

/// The learned pathways' module and how it runs (shared by calibrate and eval).
#[derive(Debug, clap::Args)]
pub struct SbArgs {
    /// The evaluation module (ONNX exported by models/trainer, with its metadata); default: the
    /// one dstcalib ships (models/sb_kitti_double.onnx, inside the binary).
    #[arg(long)]
    pub sb_model: Option<std::path::PathBuf>,
    /// A second module (same kind of file) for SB's rounds after the first and for SB*'s
    /// self-consistency score: a cascade, the refiner trained at a smaller rotation range.
    /// Needs more than one round in all (--sb-iterations or --sb-passes 2 or more).
    #[arg(long)]
    pub sb_refiner: Option<std::path::PathBuf>,
    /// Rounds of SB per frame and pass (render again at the corrected extrinsic, correct
    /// again). Default 1, and 3 for PE+SB* (see --sb-passes).
    #[arg(long)]
    pub sb_iterations: Option<usize>,
    /// Which of those rounds move the translation (the others correct the rotation only):
    /// every, first or last.
    #[arg(long, value_enum, default_value_t = dstcalib::sb::SbOptions::default().translation)]
    pub sb_translation: dstcalib::sb::SbTranslation,
    /// SB*: the fraction of per-frame estimates kept for the average (METHOD §8's x).
    #[arg(long, default_value_t = 0.3)]
    pub sb_keep: f64,
    /// PE+SB*: weight of the L_eva' prior (squared; 1° counts as 0.1 m).
    #[arg(long, default_value_t = 1.0)]
    pub sb_prior: f64,
    /// PE+SB*: the share of that weight on SB*'s translation (1: METHOD §7's L_eva'; 0: the
    /// prior pulls on the rotation only and the estimator's translation is its own)
    #[arg(long, default_value_t = dstcalib::sb::SbOptions::default().prior_translation)]
    pub sb_prior_translation: f64,
    /// PE+SB*: polish the estimator's rotation by MI then the edge score (off by default: the
    /// polish sees neither L_CD nor L_eva'; models/EXPERIMENTS.md, session 22)
    #[arg(long, default_value_t = dstcalib::sb::SbOptions::default().polish, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub sb_polish: bool,
    /// Passes of SB over the window: each after the first refines the camera depth (DAR) at the
    /// previous pass's result and runs SB from there (SB*: from the previous average). Default
    /// 6 passes of one round for SB* (models/EXPERIMENTS.md, session 19: SB* on kitti-right 0.730° ->
    /// 0.471° against 1 pass of 3 rounds); 1 pass for `eval --pathway sb` (one frame gains
    /// nothing from passes: 0.840° with 1, 0.895° with 4) and for PE+SB*, with 3 rounds (on
    /// the real KITTI frames 6 x 1 pulled the estimator to 1.650° against 0.890°).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub sb_passes: Option<u64>,
    /// PE+SB*: start SB* at the pose estimator's result (run first from the initial guess, with
    /// `--coarse` when given) instead of at the coarse search's rotation.
    #[arg(long, default_value_t = dstcalib::sb::SbOptions::default().pe_first, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub sb_pe_first: bool,
}

impl SbArgs {
    /// The module, loaded when `pathway` is a learned one; `accepted` lists the command's
    /// pathways for the refusal of an unknown one.
    pub fn module_for(&self, pathway: &str, accepted: &[&str]) -> anyhow::Result<Option<dstcalib::sb::EvalModule>> {
        if !accepted.contains(&pathway) {
            let (last, rest) = accepted.split_last().expect("pathways");
            anyhow::bail!("--pathway {pathway:?}: expected {} or {last}", rest.join(", "));
        }
        if !(self.sb_keep > 0.0 && self.sb_keep <= 1.0) {
            anyhow::bail!("--sb-keep {}: expected a fraction in (0, 1]", self.sb_keep);
        }
        if pathway == "pe" {
            return Ok(None);
        }
        let name = self.sb_model.as_deref().map_or(dstcalib::shipped::SB_NAME.into(), |p| p.display().to_string());
        let o = self.options(pathway);
        if self.sb_refiner.is_some() && o.iterations < 2 && o.passes < 2 {
            anyhow::bail!(
                "--sb-refiner runs SB's rounds after the first, and --sb-iterations {} with --sb-passes {} has none: give --sb-iterations or --sb-passes 2 or more",
                o.iterations, o.passes
            );
        }
        eprintln!("loading and optimising {name} ...");
        let module = dstcalib::sb::EvalModule::load_or_shipped(self.sb_model.as_deref())?;
        Ok(Some(match &self.sb_refiner {
            None => module,
            Some(p) => {
                eprintln!("loading and optimising the refiner {} ...", p.display());
                module.with_refiner(dstcalib::sb::EvalModule::load(p)?)?
            }
        }))
    }

    /// What ran the learned pathway, for a report: the module's and the refiner's files, the
    /// rounds, which rounds moved the translation, SB*'s kept fraction, PE+SB*'s prior weight.
    /// All null for the pose estimator alone (`module` None).
    pub fn report_fields(module: Option<&dstcalib::sb::EvalModule>, o: &dstcalib::sb::SbOptions) -> serde_json::Value {
        serde_json::json!({
            "sb_model": module.map(|m| m.path.display().to_string()),
            "sb_refiner": module.and_then(|m| m.refiner_path()).map(|p| p.display().to_string()),
            "sb_iterations": module.map(|_| o.iterations),
            "sb_translation": module.map(|_| o.translation),
            "sb_keep": module.map(|_| o.keep_fraction),
            "sb_prior": module.map(|_| o.prior_weight),
            "sb_prior_translation": module.map(|_| o.prior_translation),
            "sb_polish": module.map(|_| o.polish),
            "sb_passes": module.map(|_| o.passes),
            "sb_pe_first": module.map(|_| o.pe_first),
        })
    }

    /// How `pathway` runs the module: `--sb-passes` x `--sb-iterations` default to 6 x 1 for
    /// SB* ([`dstcalib::sb::SbOptions::default`]), 1 x 1 for SB on one frame, 1 x 3 for PE+SB*.
    pub fn options(&self, pathway: &str) -> dstcalib::sb::SbOptions {
        let d = dstcalib::sb::SbOptions::default();
        let (passes, iterations) = match pathway {
            "sb" => (1, 1),
            "pe-sb-star" => (1, 3),
            _ => (d.passes, d.iterations),
        };
        let passes = self.sb_passes.map_or(passes, |p| p as usize);
        dstcalib::sb::SbOptions {
            iterations: self.sb_iterations.unwrap_or(iterations).max(1),
            translation: self.sb_translation,
            keep_fraction: self.sb_keep,
            prior_weight: self.sb_prior,
            prior_translation: self.sb_prior_translation,
            polish: self.sb_polish,
            passes,
            pe_first: self.sb_pe_first,
        }
    }
}

/// Whether a source spec names the synthetic world (where the shipped depth network is the
/// default depth).
pub fn is_synthetic(source: &str) -> bool {
    source.starts_with("synth:") || source == "synth"
}

impl DepthArgs {
    /// The depth of a command over `source` (its spec): the flags', else the shipped network
    /// on synthetic sources.
    pub fn open(&self, seed: u64, source: &str) -> anyhow::Result<dstcalib::depth::DepthSource> {
        use dstcalib::depth::{DepthModel, DepthSource, ModelCard};
        match (&self.depth_model, &self.depth) {
            (Some(onnx), _) => {
                let card = match &self.model_card {
                    Some(p) => ModelCard::read(p)?,
                    None => ModelCard::find_beside(onnx)?.0,
                };
                eprintln!("loading and optimising {} ...", onnx.display());
                Ok(DepthSource::Model(Box::new(DepthModel::load(onnx, card)?)))
            }
            (None, Some(spec)) if spec == "shipped" => shipped_depth(),
            (None, Some(spec)) => Ok(DepthSource::simulated(spec, seed)?),
            (None, None) if is_synthetic(source) => shipped_depth(),
            (None, None) => anyhow::bail!(
                "no depth given for {source}: give its depth network with --depth-model ONNX (the shipped network, the default on synth: sources, is trained on the synthetic world only; --depth shipped forces it)"
            ),
        }
    }
}

fn shipped_depth() -> anyhow::Result<dstcalib::depth::DepthSource> {
    eprintln!("loading and optimising {} ...", dstcalib::shipped::DEPTH_NAME);
    Ok(dstcalib::depth::DepthSource::Model(Box::new(dstcalib::depth::DepthModel::shipped()?)))
}

/// A result was written but not published as converged (exit code 3).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub String);

/// Copies the keys of the object `fields` into the object `report` (the same keys in every
/// command's report).
pub fn merge_fields(report: &mut serde_json::Value, fields: serde_json::Value) {
    if let (Some(r), serde_json::Value::Object(f)) = (report.as_object_mut(), fields) {
        r.extend(f);
    }
}

/// Writes bytes atomically ([`dstcalib::checkpoint::write_atomic`]: temp file beside it, fsync,
/// rename, fsync of the folder), creating the folder first.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> anyhow::Result<()> {
    use anyhow::Context;
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    dstcalib::checkpoint::write_atomic(path, bytes).with_context(|| format!("writing {} atomically", path.display()))
}
