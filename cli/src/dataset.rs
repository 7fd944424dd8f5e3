//! `dstcalib dataset`: training pairs for the single-branch evaluation module (docs/method.md §4).

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::calibrate::{refine_and_infer, SensorFrame};
use dstcalib::dar::DarConfig;
use dstcalib::dataset::{DarAnchor, DatasetWriter, Manifest, PairRenderer};
use dstcalib::diffmap::{AugmentConfig, AugmentDraw, AugmentMode};
use dstcalib::geometry::{PerturbRange, PinholeCamera};
use dstcalib::sources::open_source;
use dstcalib::stages::{DepthStage, InferStage, RefineStage, Stage};
use dstcalib::PointXYZI;
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct DatasetArgs {
    /// The recording, KIND:PATH (see `dstcalib --help`); it must carry a reference extrinsic.
    #[arg(long)]
    pub source: String,
    /// The camera, where the recording has several (as `calibrate --camera`).
    #[arg(long)]
    pub camera: Option<String>,
    #[command(flatten)]
    pub depth: dstcalib_runtime::args::DepthArgs,
    /// Output folder (new or empty): manifest.json and shard-NNNNN.bin.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames to use (default: all), from the first.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Pairs drawn per frame.
    #[arg(long, default_value_t = 16)]
    pub pairs_per_frame: usize,
    /// double-sided (DST-Calib), single-sided (the camera side unperturbed, the prior art) or
    /// ldp-ldp (the camera side rendered from the LiDAR too: an upper bound).
    #[arg(long, default_value = "double-sided")]
    pub mode: String,
    /// Range of the virtual camera's perturbation, DEG,M (ignored when single-sided).
    #[arg(long, default_value = "5,0.5", value_name = "DEG,M")]
    pub c_cam: String,
    /// Range of the LiDAR side's perturbation (centred on the camera's), DEG,M.
    #[arg(long, default_value = "5,0.5", value_name = "DEG,M")]
    pub c_lidar: String,
    /// Seed of the perturbation draws: the same seed gives the same pairs.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Records per shard file.
    #[arg(long, default_value_t = 256)]
    pub shard_size: usize,
    /// LiDAR points kept per pair for the point-cloud loss.
    #[arg(long, default_value_t = 256)]
    pub points_per_pair: usize,
    /// A pair whose LiDAR side fills fewer virtual-camera pixels is left out (counted).
    #[arg(long, default_value_t = 500)]
    pub min_pixels: usize,
    /// Camera depth cloud stride (every N-th pixel both ways; the run-time module uses the
    /// default).
    #[arg(long, default_value_t = dstcalib::dataset::DEFAULT_Q_STRIDE)]
    pub q_stride: usize,
    /// Where DAR anchors the camera depth to the scan: `reference` (once per frame, at the
    /// reference extrinsic) or `start` (once per pair, at the pair's start, as the run time
    /// anchors it at its initial guess; ~2x the time).
    #[arg(long, default_value = "reference", value_name = "reference|start")]
    pub dar_at: String,
}

pub fn parse_mode(s: &str) -> Result<AugmentMode> {
    Ok(match s {
        "double-sided" => AugmentMode::DoubleSided,
        "single-sided" => AugmentMode::SingleSided,
        "ldp-ldp" => AugmentMode::LdpLdp,
        other => bail!("--mode {other:?}: expected double-sided, single-sided or ldp-ldp"),
    })
}

pub fn run(args: &DatasetArgs) -> Result<()> {
    let mode = parse_mode(&args.mode)?;
    let range = |s: &str, what: &str| PerturbRange::parse(s).map_err(anyhow::Error::msg).context(what.to_string());
    let augment =
        AugmentConfig { mode, c_cam: range(&args.c_cam, "--c-cam")?, c_lidar: range(&args.c_lidar, "--c-lidar")? };
    if args.pairs_per_frame == 0 {
        bail!("--pairs-per-frame must be at least 1");
    }
    let dar_at = DarAnchor::parse(&args.dar_at).map_err(|e| anyhow::anyhow!("--dar-at {e}"))?;
    if args.q_stride == 0 {
        bail!("--q-stride must be at least 1 (1 = every camera pixel)");
    }
    let source =
        open_source(&args.source, args.camera.as_deref()).with_context(|| format!("opening {}", args.source))?;
    let n = args.frames.unwrap_or(source.len()).min(source.len());
    if n == 0 {
        bail!("{} has no frames", source.describe());
    }
    let mut depth = args.depth.open(args.seed, &args.source)?;
    let depth_id = depth.id();
    let vc = PinholeCamera::virtual_camera();
    let mut writer = DatasetWriter::create(&args.out, &vc, args.shard_size)?;
    let mut renderer = PairRenderer::new(vc, augment, args.points_per_pair);
    let mut depth_stage = DepthStage::new(&mut depth);
    let mut refine = RefineStage::new(DarConfig::default());
    let mut infer = InferStage::new(dstcalib::dataset::camera_cloud_config(args.q_stride));
    eprintln!(
        "dataset: {} frames x {} pairs of {}, {:?}, c_cam {}, c_lidar {}, camera depth {} refined by DAR at {}",
        n,
        args.pairs_per_frame,
        source.describe(),
        mode,
        args.c_cam,
        args.c_lidar,
        depth_id,
        dar_at.describe()
    );
    let bar = ProgressBar::new((n * args.pairs_per_frame) as u64);
    bar.set_style(
        ProgressStyle::with_template("dataset {bar:30} {pos}/{len} pairs, {elapsed} ({eta} left) {msg}")
            .expect("valid template"),
    );
    let (mut frames, mut skipped, mut written) = (Vec::new(), 0usize, 0usize);
    // Pairs left out because DAR at their start gave no camera depth (`--dar-at start` only).
    let mut no_camera_depth = 0usize;
    for i in 0..n {
        let f = SensorFrame::load(source.as_ref(), i).with_context(|| format!("frame {i} of {}", source.describe()))?;
        let Some(reference) = f.reference else {
            bail!("{} frame {i} has no reference extrinsic: training pairs need one", source.describe());
        };
        let relative = match depth_stage.process(f.depth_input()) {
            Ok(Some(r)) => r,
            Ok(None) => {
                bar.println(format!("frame {i} left out: the depth stage produced no output"));
                bar.inc(args.pairs_per_frame as u64);
                continue;
            }
            Err(e) => {
                bar.println(format!("frame {i} left out: {e}"));
                bar.inc(args.pairs_per_frame as u64);
                continue;
            }
        };
        // The camera depth cloud Q for DAR anchored at `at`, or why there is none.
        let mut camera_cloud = |at: &dstcalib::geometry::Se3| -> Result<Vec<PointXYZI>, String> {
            match refine_and_infer(&f, &relative.values, at, &mut refine, &mut infer, &mut Default::default()) {
                Ok(c) => match c.cloud {
                    Ok(q) if !q.is_empty() => Ok(q),
                    Ok(_) => Err("the camera depth cloud is empty".into()),
                    Err(why) => Err(why),
                },
                Err(e) => Err(e.to_string()),
            }
        };
        let frame_q = match dar_at {
            DarAnchor::Reference => match camera_cloud(&reference) {
                Ok(q) => Some(q),
                Err(why) => {
                    bar.println(format!("frame {i} left out: {why}"));
                    bar.inc(args.pairs_per_frame as u64);
                    continue;
                }
            },
            DarAnchor::Start => None,
        };
        let p_c: Vec<PointXYZI> = f
            .points
            .iter()
            .filter(|p| p.x.is_finite() && p.y.is_finite() && p.z.is_finite())
            .map(|p| {
                let v =
                    reference.transform_point(&nalgebra::Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z)));
                PointXYZI::new(v.x as f32, v.y as f32, v.z as f32, p.intensity)
            })
            .collect();
        // One stream per frame: a frame's pairs do not depend on which frames came before.
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(args.seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        for k in 0..args.pairs_per_frame {
            let draw = AugmentDraw::sample(&mut rng, &augment);
            let pair_q;
            let q = match &frame_q {
                Some(q) => q,
                None => match camera_cloud(&draw.start_in_real_camera(&reference)) {
                    Ok(q) => {
                        pair_q = q;
                        &pair_q
                    }
                    Err(why) => {
                        bar.println(format!("frame {i} pair {k} left out: {why}"));
                        no_camera_depth += 1;
                        bar.inc(1);
                        continue;
                    }
                },
            };
            let r = renderer.render_drawn(&mut rng, &draw, &p_c, q, i as u32, k as u32);
            if r.pixels.len() < args.min_pixels {
                skipped += 1;
            } else {
                writer.push(&r)?;
                written += 1;
            }
            bar.inc(1);
        }
        frames.push(i);
        bar.set_message(format!("{written} written, {} skipped", skipped + no_camera_depth));
    }
    bar.finish_and_clear();
    let manifest = writer.finish(Manifest {
        source: source.describe(),
        depth: depth_id,
        dar_at,
        augment,
        virtual_camera: vc,
        seed: args.seed,
        frames,
        pairs_per_frame: args.pairs_per_frame,
        points_per_pair: args.points_per_pair,
        skipped: skipped + no_camera_depth,
        min_pixels: args.min_pixels,
        q_stride: args.q_stride,
        ..Default::default()
    })?;
    let bytes: u64 = manifest.shards.iter().map(|s| s.bytes).sum();
    println!(
        "dataset: {} pairs from {} frames in {} shards ({:.1} MB), {} skipped (fewer than {} LiDAR pixels), {} without a camera depth at their start, hash {} -> {}",
        manifest.records,
        manifest.frames.len(),
        manifest.shards.len(),
        bytes as f64 / 1e6,
        skipped,
        args.min_pixels,
        no_camera_depth,
        manifest.hash,
        args.out.display()
    );
    if manifest.records == 0 {
        bail!("no pair was written: every frame was left out or every pair had too few LiDAR pixels");
    }
    Ok(())
}
