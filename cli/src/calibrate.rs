//! `dstcalib calibrate`: one calibration over a window, written as JSON and YAML with
//! before/after overlays.

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::calibrate::calibrate;
use dstcalib::geometry::{undistort_image, Se3};
use dstcalib::overlay::{colour_bar, default_point_size, draw_points, panel_title, stack_vertically, titled};
use dstcalib::sb::Pathway;
use dstcalib::sources::open_source;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// The recording, KIND:PATH (see `dstcalib --help`).
    #[arg(long)]
    pub source: String,
    /// The camera, where the recording has several (KITTI raw: image_02 or image_03; nuScenes: CAM_FRONT, CAM_BACK_LEFT, ...).
    #[arg(long)]
    pub camera: Option<String>,
    /// Initial extrinsic: `file:PATH` (JSON result or 12/16 numbers), `reference`,
    /// `reference+perturb:DEG,M` (a seeded draw in that range, see --seed),
    /// `reference+perturb2:DEG,M` (two draws composed, the paper's 2*[±DEG, ±M]), or
    /// `identity-axes` (a forward camera at the LiDAR's origin).
    #[arg(long)]
    pub init: String,
    /// Output folder: result.json, result.yaml, overlay.png. Exit code 0 when converged, 3
    /// when the result is refused (written all the same, with the reason), 1 on errors.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames in the window.
    #[arg(long, default_value_t = 30)]
    pub frames: usize,
    /// First frame of the window.
    #[arg(long, default_value_t = 0)]
    pub start: usize,
    #[command(flatten)]
    pub depth: dstcalib_runtime::args::DepthArgs,
    #[command(flatten)]
    pub solve: crate::SolveArgs,
    /// Seed of the `reference+perturb` draws in --init.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// pe (the self-supervised pose estimator with its checks), sb-star (the learned
    /// evaluation module on every frame, the top --sb-keep by self-consistency averaged;
    /// published when the kept estimates agree within 0.5° / 5 cm) or pe-sb-star (SB* first,
    /// then the pose estimator from SB*'s result with L_eva' pulling towards it, and its checks).
    #[arg(long, default_value = "pe")]
    pub pathway: String,
    #[command(flatten)]
    pub sb: dstcalib_runtime::args::SbArgs,
}

/// SB*'s block of result.json: the average, its spread, and each frame's estimate and score.
fn sb_star_json(sb: &dstcalib::learned::SbReport, reference: Option<&Se3>) -> serde_json::Value {
    let err = |t: &Se3| reference.map(|r| dstcalib::metrics::extrinsic_error(t, r));
    serde_json::json!({
        "camera_from_lidar": dstcalib::calibrate::TransformOut::from(&sb.estimate),
        "error_vs_reference": err(&sb.estimate),
        "spread": sb.averaged.as_ref().map(|a| a.spread),
        "kept": sb.averaged.as_ref().map(|a| a.kept.clone()),
        "skipped": sb.skipped,
        "seconds": sb.seconds,
        "per_frame": sb.per_frame.iter().map(|f| serde_json::json!({
            "score": f.score,
            "error_vs_reference": err(&f.camera_from_lidar),
        })).collect::<Vec<_>>(),
    })
}

/// A small YAML writer for the report (maps, lists, numbers, strings, null).
fn to_yaml(v: &serde_json::Value, indent: usize, out: &mut String) {
    let pad = "  ".repeat(indent);
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                match x {
                    serde_json::Value::Object(_) => {
                        out.push_str(&format!("{pad}{k}:\n"));
                        to_yaml(x, indent + 1, out);
                    }
                    _ => {
                        out.push_str(&format!("{pad}{k}: "));
                        to_yaml(x, indent + 1, out);
                    }
                }
            }
        }
        serde_json::Value::Array(a) => out.push_str(&format!("{}\n", serde_json::Value::Array(a.clone()))),
        serde_json::Value::String(s) => out.push_str(&format!("{}\n", serde_json::Value::String(s.clone()))),
        other => out.push_str(&format!("{other}\n")),
    }
}

pub fn run(args: &CalibrateArgs) -> Result<()> {
    let source =
        open_source(&args.source, args.camera.as_deref()).with_context(|| format!("opening {}", args.source))?;
    if args.start >= source.len() {
        bail!("--start {} is beyond the recording's {} frames", args.start, source.len());
    }
    let first = source.frame(args.start)?;
    let init = dstcalib::extrinsic_file::parse_init(
        &args.init,
        first.reference.as_ref().map(|r| r.camera_from_lidar),
        args.seed,
    )?;
    let pathway = Pathway::parse(&args.pathway, &[Pathway::Pe, Pathway::SbStar, Pathway::PeSbStar])
        .map_err(anyhow::Error::msg)?;
    let mut module = args.sb.module_for(pathway)?;
    let sb_opts = args.sb.options(pathway);
    let mut depth = args.depth.open(args.seed, &args.source)?;
    let frames: Vec<usize> = (args.start..source.len().min(args.start + args.frames)).collect();
    let bar = ProgressBar::new(frames.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("calibrate {bar:30} {pos}/{len} frames prepared, {elapsed} {msg}")
            .expect("valid template"),
    );
    let opts = args.solve.options();
    let (report, sb_star) = match (module.as_mut(), pathway) {
        (None, _) => {
            bar.set_message("(then the pose estimator runs)");
            (calibrate(source.as_ref(), &frames, &init, &mut depth, &opts, |_| bar.inc(1))?, None)
        }
        (Some(m), Pathway::PeSbStar) => {
            bar.set_message("(SB* first, then the pose estimator)");
            let r = dstcalib::learned::calibrate_pe_sb_star(
                source.as_ref(),
                &frames,
                &init,
                &mut depth,
                m,
                &sb_opts,
                &opts,
                |_| bar.inc(1),
            )?;
            (r.calibration, Some(r.sb_star))
        }
        (Some(m), _) => {
            bar.set_message("(SB on each frame)");
            let sb = dstcalib::learned::calibrate_sb(source.as_ref(), &frames, &init, &mut depth, m, &sb_opts)?;
            let edges = dstcalib::calibrate::edge_check(&sb.checks, &init, &sb.estimate);
            (dstcalib::learned::sb_star_report(&args.source, &depth, &first, &init, &sb, edges), Some(sb))
        }
    };
    bar.finish_and_clear();
    let mut json = serde_json::to_value(&report)?;
    json["pathway"] = serde_json::json!(pathway);
    crate::merge_fields(&mut json, dstcalib_runtime::args::SbArgs::report_fields(module.as_ref(), &sb_opts));
    if let Some(sb) = &sb_star {
        json["sb_star"] = sb_star_json(sb, first.reference.as_ref().map(|r| &r.camera_from_lidar));
    }
    dstcalib_runtime::write_atomic(&args.out.join("result.json"), serde_json::to_string_pretty(&json)?.as_bytes())?;
    let mut yaml = String::from(
        "# dstcalib calibration result; camera_from_lidar maps LiDAR points into the camera (p_c = R p_l + t)\n",
    );
    to_yaml(&json, 0, &mut yaml);
    dstcalib_runtime::write_atomic(&args.out.join("result.yaml"), yaml.as_bytes())?;
    // Before (top) and after (bottom) on the first frame.
    let camera = first.camera.undistorted();
    let base = undistort_image(&first.camera, &first.image).map_err(anyhow::Error::msg)?;
    let reference = first.reference.as_ref().map(|r| r.camera_from_lidar);
    let size = default_point_size(camera.width);
    let mut before = base.clone();
    draw_points(&mut before, &first.points, &init, &camera, 60.0, size);
    let mut after = base;
    draw_points(&mut after, &first.points, &report.final_se3, &camera, 60.0, size);
    let panels = [
        titled(&before, &panel_title(&format!("initial guess, frame {}", first.name), &init, reference.as_ref())),
        titled(&after, &panel_title(&format!("result ({:?})", report.verdict), &report.final_se3, reference.as_ref())),
        colour_bar(camera.width, 60.0),
    ];
    let mut png = Vec::new();
    stack_vertically(&panels).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    dstcalib_runtime::write_atomic(&args.out.join("overlay.png"), &png)?;
    println!("verdict: {:?} — {}", report.verdict, report.reason);
    println!(
        "frames used {} (skipped {}), spread {:.3}° / {:.3} m, depth quality AbsRel {:.3}",
        report.frames_used,
        report.frames_skipped,
        report.spread.max_rotation_deg(),
        report.spread.max_translation_m(),
        report.depth_quality_abs_rel
    );
    println!(
        "edge score {:.4} -> {:.4}, MI {:.4} -> {:.4}",
        report.edge_score_initial, report.edge_score_final, report.mi_initial, report.mi_final
    );
    if let (Some(a), Some(b)) = (&report.initial_error_vs_reference, &report.error_vs_reference) {
        println!("against the reference: {:.3}° / {:.3} m -> {:.3}° / {:.3} m", a.e_r_deg, a.e_t_m, b.e_r_deg, b.e_t_m);
    }
    println!(
        "wrote {} (result.json, result.yaml, overlay.png: before above, after below) in {:.1} s",
        args.out.display(),
        report.seconds
    );
    if report.verdict != dstcalib::pose::Verdict::Converged {
        return Err(dstcalib_runtime::Refused(format!("{:?}: {}", report.verdict, report.reason)).into());
    }
    Ok(())
}
