//! `dstcalib overlay`.

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::extrinsic_file::read_extrinsic;
use dstcalib::geometry::{perturbation_of_size, undistort_image, PerturbRange};
use dstcalib::metrics::extrinsic_error;
use dstcalib::overlay::{draw_points, stack_vertically};
use dstcalib::sources::open_source;
use rand::SeedableRng;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct OverlayArgs {
    /// The recording, KIND:PATH (see `dstcalib --help`).
    #[arg(long)]
    pub source: String,
    /// Camera name where the recording has several (image_02/image_03, CAM_FRONT, ...).
    #[arg(long)]
    pub camera: Option<String>,
    /// Frame index (0-based).
    #[arg(long, default_value_t = 0)]
    pub frame: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// camera_from_lidar to draw with (JSON result file or 12/16 numbers); default: the
    /// recording's reference.
    #[arg(long)]
    pub extrinsic: Option<PathBuf>,
    /// Apply an error of exactly DEG degrees (about a seeded axis) and M metres to the
    /// extrinsic, to see what such an error looks like.
    #[arg(long, value_name = "DEG,M")]
    pub perturb: Option<String>,
    /// Seed of the --perturb direction.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A second extrinsic, drawn in a panel below the first (a file, or `reference` for the
    /// recording's reference).
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// Depth at which the colour map ends, metres.
    #[arg(long, default_value_t = 60.0)]
    pub max_depth: f32,
}

pub fn run(args: &OverlayArgs) -> Result<()> {
    let source =
        open_source(&args.source, args.camera.as_deref()).with_context(|| format!("opening {}", args.source))?;
    let frame =
        source.frame(args.frame).with_context(|| format!("loading frame {} of {}", args.frame, source.describe()))?;
    let reference = frame.reference.as_ref().map(|r| r.camera_from_lidar);
    let mut extrinsic = match (&args.extrinsic, reference) {
        (Some(p), _) => read_extrinsic(p)?,
        (None, Some(r)) => r,
        (None, None) => bail!("{} has no reference extrinsic: pass --extrinsic FILE", source.describe()),
    };
    if let Some(p) = &args.perturb {
        let range = PerturbRange::parse(p).map_err(anyhow::Error::msg).context("--perturb")?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
        extrinsic = perturbation_of_size(&mut rng, range.rotation_deg, range.translation_m) * extrinsic;
    }
    let camera = frame.camera.undistorted();
    let base = undistort_image(&frame.camera, &frame.image).map_err(anyhow::Error::msg)?;
    let mut panels = Vec::new();
    let describe = |label: &str, t: &dstcalib::geometry::Se3| {
        let mut img = base.clone();
        let stats = draw_points(&mut img, &frame.points, t, &camera, args.max_depth);
        let err = reference.map(|r| extrinsic_error(t, &r));
        match err {
            Some(e) => println!(
                "{label}: {} points in view; against the reference e_r = {:.3}°, e_t = {:.3} m (geodesic {:.3}°)",
                stats.points_in_view, e.e_r_deg, e.e_t_m, e.geodesic_deg
            ),
            None => println!("{label}: {} points in view", stats.points_in_view),
        }
        img
    };
    panels.push(describe("top panel", &extrinsic));
    if let Some(p) = &args.compare {
        let other = if p.as_os_str() == "reference" {
            reference.context("--compare reference: this recording has no reference extrinsic")?
        } else {
            read_extrinsic(p)?
        };
        panels.push(describe("bottom panel (--compare)", &other));
    }
    if frame.dropped_nonfinite > 0 {
        println!("dropped {} non-finite points", frame.dropped_nonfinite);
    }
    let out = stack_vertically(&panels);
    let mut png = Vec::new();
    out.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).context("encoding PNG")?;
    dstcalib_runtime::write_atomic(&args.out, &png)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
