//! `dstcalib dar-eval`.

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::dar::DarConfig;
use dstcalib::dar_eval::{format_table, perturbed_extrinsic, DarEvalReport, DarEvaluator};
use dstcalib::depth::RelativeDepth;
use dstcalib::geometry::PerturbRange;
use dstcalib::sources::open_source;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct DarEvalArgs {
    /// The recording, KIND:PATH (see `dstcalib --help`).
    #[arg(long)]
    pub source: String,
    /// The camera, where the recording has several (as `calibrate --camera`).
    #[arg(long)]
    pub camera: Option<String>,
    #[command(flatten)]
    pub depth: dstcalib_runtime::args::DepthArgs,
    /// Frames to evaluate (default: all).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Seed of the perturbed condition.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Range of each of the two composed perturbation draws, DEG,M.
    #[arg(long, default_value = "5,0.5", value_name = "DEG,M")]
    pub perturb_range: String,
    /// DAR target anchor count T.
    #[arg(long, default_value_t = 32)]
    pub anchors: usize,
    /// Write the report as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(args: &DarEvalArgs) -> Result<()> {
    let range = PerturbRange::parse(&args.perturb_range).map_err(anyhow::Error::msg).context("--perturb-range")?;
    let source =
        open_source(&args.source, args.camera.as_deref()).with_context(|| format!("opening {}", args.source))?;
    let mut depth = args.depth.open(args.seed, &args.source)?;
    let n = args.frames.unwrap_or(source.len()).min(source.len());
    if n == 0 {
        bail!("{} has no frames", source.describe());
    }
    let mut eval = DarEvaluator::new(DarConfig { target_anchors: args.anchors, ..Default::default() });
    let bar = ProgressBar::new(n as u64);
    bar.set_style(
        ProgressStyle::with_template("dar-eval {bar:30} {pos}/{len} frames, {elapsed} ({eta} left) {msg}")
            .expect("valid template"),
    );
    let mut relative = RelativeDepth::default();
    let mut depth_ms = 0.0;
    for i in 0..n {
        let frame = source.frame(i).with_context(|| format!("frame {i} of {}", source.describe()))?;
        let Some(reference) = frame.reference.as_ref().map(|r| r.camera_from_lidar) else {
            bail!("{} frame {i} has no reference extrinsic: dar-eval needs one", source.describe());
        };
        let (camera, image, truth) = frame.undistorted().map_err(anyhow::Error::msg)?;
        let start = Instant::now();
        depth
            .relative_depth(i, &image, truth.as_ref(), &mut relative)
            .with_context(|| format!("depth on frame {}", frame.name))?;
        depth_ms += start.elapsed().as_secs_f64() * 1e3;
        let perturbed = perturbed_extrinsic(&reference, range, args.seed, i);
        eval.add_frame(&frame.name, &frame.points, &relative, &camera, &reference, &perturbed);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let (at_reference, perturbed, per_frame) = eval.finish();
    let report = DarEvalReport {
        frames: n,
        source: source.describe(),
        depth: depth.id(),
        seed: args.seed,
        perturbation: format!("2*[±{}°, ±{} m]", range.rotation_deg, range.translation_m),
        at_reference,
        perturbed,
        depth_ms_per_frame: depth_ms / n as f64,
        per_frame,
    };
    print!("{}", format_table(&report));
    if let Some(p) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        dstcalib_runtime::write_atomic(p, text.as_bytes())?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
