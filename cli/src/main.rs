//! The command line: argument structs and printing. `main` only sets up; each command is a
//! call into the method (`dstcalib`) or the runtime (`dstcalib_runtime`).

mod calibrate;
mod dar_eval;
mod dataset;
mod eval;
mod launch;
mod overlay;
mod synth;

use clap::{Parser, Subcommand};
use dstcalib_runtime::{bench, fuzz, run, soak, stage, status, Refused};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "dstcalib", version, about = "Online target-free LiDAR-camera extrinsic calibration (DST-Calib)")]
#[command(after_help = SOURCES_HELP)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

const SOURCES_HELP: &str = "Source specs (KIND:PATH):
  kitti-raw:DIR       a KITTI raw drive (image_02|image_03, velodyne_points, calib/ or the date folder)
  kitti-odometry:DIR  a KITTI odometry sequence (calib.txt with P0..P3 and Tr, image_2, velodyne)
  kitti-object:DIR    the KITTI object layout (calib/N.txt, image_2, velodyne)
  nuscenes:DIR        a nuScenes sample exported with calib.json (--camera CAM_FRONT, CAM_BACK_LEFT, ...)
  opencalib:DIR       OpenCalib: calib.txt + calib.pcd + calib.jpg, or *-intrinsic/extrinsic.json + N.pcd + N.png
  folder:DIR          your own recording, below
  synth:RIG[,seed=S][,frames=N]  frames generated on the fly by the synthetic world (see `dstcalib synth --help`)

A folder: recording (docs/sources.md has it in full):
  DIR/calib.toml      [camera] width, height, fx, fy, cx, cy, optional distortion = [k1, k2, p1, p2, k3];
                      optional [reference] camera-from-lidar = 4x4 rows; optional lidar-dir, image-dir
  DIR/lidar/          scans: KITTI .bin (x, y, z, intensity as float32) or .pcd (ascii, binary, binary_compressed)
  DIR/images/         images: .png or .jpg, the size calib.toml gives
  A frame is a scan and an image with the same file stem (0042.bin with 0042.png), in file-name order;
  files without a partner are named in a warning and left out.";

#[derive(Debug, Subcommand)]
enum Command {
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
    #[command(flatten)]
    Stage(stage::StageCommand),
}

/// How a window is solved (shared by calibrate and eval).
#[derive(Debug, clap::Args)]
pub struct SolveArgs {
    /// Large initial errors (tens of degrees): search rotations by mutual information
    /// (±40° yaw, ±15° pitch and roll) before the depth stages, and let a 6-DoF MI search
    /// propose a translation next to the estimator's. Measured on synthetic rigs; on the real
    /// KITTI frames MI has a spurious optimum ~18° off in pitch (BENCHMARKS.md).
    #[arg(long)]
    pub coarse: bool,
    /// Weight of the squared translation prior |t - t_init|² (the paper's L_tini); 0 lets
    /// translation move freely (the default: a prior of 1 holds a wrong initial translation
    /// and bends the rotation to fit it).
    #[arg(long, default_value_t = 0.0)]
    pub translation_prior: f64,
    /// Threads of the pose estimator (over the window's frames; the same result up to the
    /// order of its sums).
    #[arg(long, default_value_t = 1)]
    pub pe_threads: usize,
}

impl SolveArgs {
    /// The calibration options these flags set (the rest at their defaults).
    pub fn options(&self) -> dstcalib::calibrate::CalibrateOptions {
        let mut opts = dstcalib::calibrate::CalibrateOptions { coarse_search: self.coarse, ..Default::default() };
        opts.pe.translation_prior = self.translation_prior;
        opts.pe.threads = self.pe_threads.max(1);
        opts
    }
}

/// Copies the keys of the object `fields` into the object `report` (the same keys in every
/// command's report).
fn merge_fields(report: &mut serde_json::Value, fields: serde_json::Value) {
    if let (Some(r), serde_json::Value::Object(f)) = (report.as_object_mut(), fields) {
        r.extend(f);
    }
}

/// Parses the arguments, runs the command, prints an error chain once.
fn main() -> ExitCode {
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
        Command::Stage(stage) => stage.run(),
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

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;

    /// Every subcommand (and theirs), depth first, with its path.
    fn all(cmd: &clap::Command, path: String, out: &mut Vec<(String, clap::Command)>) {
        out.push((path.clone(), cmd.clone()));
        for sub in cmd.get_subcommands() {
            all(sub, format!("{path} {}", sub.get_name()), out);
        }
    }

    /// Bugs caught: a flag with no help (`--camera`, `--seed`, `--trials` had none), and help
    /// that tells development history or a build machine's path instead of what the flag does.
    #[test]
    fn every_flag_has_help_and_no_help_names_history_or_a_machine() {
        let mut cmds = Vec::new();
        all(&Cli::command(), "dstcalib".into(), &mut cmds);
        let mut bare = Vec::new();
        for (path, cmd) in &cmds {
            for arg in cmd.get_arguments() {
                let id = arg.get_id().as_str();
                if id == "help" || id == "version" || arg.is_positional() || arg.is_hide_set() {
                    continue;
                }
                // The learned module's knobs under a heading of their own, and nothing else there.
                let learned = arg.get_help_heading() == Some(dstcalib_runtime::args::LEARNED_HEADING);
                assert_eq!(learned, id.starts_with("sb_"), "{path} --{id}: heading {:?}", arg.get_help_heading());
                let help = arg.get_help().or(arg.get_long_help()).map(|h| h.to_string()).unwrap_or_default();
                if help.trim().is_empty() {
                    bare.push(format!("{path} --{id}"));
                }
                let lower = help.to_lowercase();
                for word in ["issue ", "session ", "method §", "/root/", "/work/", "/home/"] {
                    assert!(!lower.contains(word), "{path} --{id}: its help names {word:?}: {help}");
                }
            }
        }
        assert!(bare.is_empty(), "flags without help: {bare:?}");
    }
}
