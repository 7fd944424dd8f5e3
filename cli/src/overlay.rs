//! `dstcalib overlay`.

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::geometry::{perturbation_of_size, undistort_image, PerturbRange};
use dstcalib::metrics::extrinsic_error;
use dstcalib::overlay::{colour_bar, default_point_size, draw_points, panel_title, stack_vertically, titled};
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
    /// Output image, .png or .jpg.
    #[arg(long)]
    pub out: PathBuf,
    /// camera_from_lidar to draw with, in `--init`'s forms: `file:PATH` (a result JSON or
    /// 12/16 numbers; a bare PATH works too), `reference`, `reference+perturb:DEG,M`, ...;
    /// default: the recording's reference.
    #[arg(long)]
    pub extrinsic: Option<String>,
    /// Apply an error of exactly DEG degrees (about a seeded axis) and M metres to the
    /// extrinsic, to see what such an error looks like.
    #[arg(long, value_name = "DEG,M")]
    pub perturb: Option<String>,
    /// Seed of the --perturb direction.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A second extrinsic, drawn in a panel below the first, in the forms of --extrinsic
    /// (`reference`: the recording's reference).
    #[arg(long)]
    pub compare: Option<String>,
    /// Depth at which the colour map ends, metres; farther points are not drawn.
    #[arg(long, default_value_t = 60.0)]
    pub max_depth: f32,
    /// Dot size in pixels (default: 2, or 3 on images wider than 1500 px).
    #[arg(long)]
    pub point_size: Option<u32>,
}

pub fn run(args: &OverlayArgs) -> Result<()> {
    let source =
        open_source(&args.source, args.camera.as_deref()).with_context(|| format!("opening {}", args.source))?;
    let frame =
        source.frame(args.frame).with_context(|| format!("loading frame {} of {}", args.frame, source.describe()))?;
    println!("frame {} of {}: {} ({} LiDAR points)", args.frame, source.describe(), frame.name, frame.points.len());
    if frame.points.is_empty() {
        bail!(
            "frame {} ({}) of {} has an empty scan: nothing to draw (pick another --frame)",
            args.frame,
            frame.name,
            source.describe()
        );
    }
    // The format follows the file name; a name that names none is refused before any work.
    let format = match args.out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("png") => image::ImageFormat::Png,
        Some("jpg" | "jpeg") => image::ImageFormat::Jpeg,
        _ => bail!("--out {}: name a .png or .jpg file", args.out.display()),
    };
    let reference = frame.reference.as_ref().map(|r| r.camera_from_lidar);
    let read = |spec: &str, flag: &str| -> Result<dstcalib::geometry::Se3> {
        dstcalib::extrinsic_file::parse_init(spec, reference, args.seed).with_context(|| format!("{flag} {spec}"))
    };
    let mut extrinsic = match (&args.extrinsic, reference) {
        (Some(p), _) => read(p, "--extrinsic")?,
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
    let size = args.point_size.unwrap_or_else(|| default_point_size(camera.width));
    let describe = |label: &str, title: &str, t: &dstcalib::geometry::Se3| {
        let mut img = base.clone();
        let stats = draw_points(&mut img, &frame.points, t, &camera, args.max_depth, size);
        let err = reference.map(|r| extrinsic_error(t, &r));
        match err {
            Some(e) => println!(
                "{label}: {} points in view; against the reference e_r = {:.3}°, e_t = {:.3} m (geodesic {:.3}°)",
                stats.points_in_view, e.e_r_deg, e.e_t_m, e.geodesic_deg
            ),
            None => println!("{label}: {} points in view", stats.points_in_view),
        }
        if stats.points_in_view == 0 {
            eprintln!(
                "warning: {label}: no LiDAR point lands in the image: is the extrinsic camera_from_lidar (not its inverse), in metres?"
            );
        }
        titled(&img, &panel_title(title, t, reference.as_ref()))
    };
    let mut top = args.extrinsic.clone().unwrap_or_else(|| "reference".into());
    if let Some(p) = &args.perturb {
        top = format!("{top} perturbed by {p} (deg,m)");
    }
    panels.push(describe("top panel", &top, &extrinsic));
    if let Some(p) = &args.compare {
        let other = read(p, "--compare")?;
        panels.push(describe("bottom panel (--compare)", p, &other));
    }
    panels.push(colour_bar(base.width(), args.max_depth));
    if frame.dropped_nonfinite > 0 {
        println!("dropped {} non-finite points", frame.dropped_nonfinite);
    }
    let out = stack_vertically(&panels);
    let mut bytes = Vec::new();
    out.write_to(&mut std::io::Cursor::new(&mut bytes), format).with_context(|| format!("encoding {format:?}"))?;
    dstcalib_runtime::write_atomic(&args.out, &bytes)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
