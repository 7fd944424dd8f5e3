//! `dstcalib calibrate`: one calibration over a window, written as JSON and YAML with
//! before/after overlays.

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::calibrate::{calibrate, CalibrateOptions};
use dstcalib::extrinsic_file::read_extrinsic;
use dstcalib::geometry::{sample_perturbation, undistort_image, PerturbRange, Se3};
use dstcalib::overlay::{draw_points, stack_vertically};
use dstcalib::sources::open_source;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// The recording, KIND:PATH (see `dstcalib --help`).
    #[arg(long)]
    pub source: String,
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
    pub depth: super::DepthArgs,
    /// Large initial errors (tens of degrees): search rotations by mutual information
    /// (±40° yaw, ±15° pitch and roll) before the depth stages, and let a 6-DoF MI search
    /// propose a translation next to the estimator's. Measured on synthetic rigs; on the real
    /// KITTI frames MI has a spurious optimum ~18° off in pitch (BENCHMARKS.md).
    #[arg(long)]
    pub coarse: bool,
    /// Weight of the squared translation prior |t - t_init|² (the paper's L_tini); 0 lets
    /// translation move freely (default: measured in the issue-4 note, a prior of 1 holds a
    /// wrong initial translation and bends the rotation to fit it).
    #[arg(long, default_value_t = 0.0)]
    pub translation_prior: f64,
    /// Threads of the pose estimator (over the window's frames; the same result up to the
    /// order of its sums).
    #[arg(long, default_value_t = 1)]
    pub pe_threads: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// pe (the self-supervised pose estimator with its checks), sb-star (the learned
    /// evaluation module on every frame, the top --sb-keep by self-consistency averaged;
    /// published when the kept estimates agree within 0.5° / 5 cm) or pe-sb-star (SB* first,
    /// then the pose estimator from SB*'s result with L_eva' pulling towards it, and its checks).
    #[arg(long, default_value = "pe")]
    pub pathway: String,
    #[command(flatten)]
    pub sb: super::SbArgs,
}

/// SB*'s spread below which `calibrate --pathway sb-star` publishes its result.
const SB_STAR_MAX_SPREAD: (f64, f64) = (0.5, 0.05);

/// Parses an init spec against the recording's reference.
pub fn parse_init(spec: &str, reference: Option<Se3>, seed: u64) -> Result<Se3> {
    let need_ref =
        || reference.context("this recording has no reference extrinsic: give --init file:PATH or identity-axes");
    if let Some(path) = spec.strip_prefix("file:") {
        return Ok(read_extrinsic(std::path::Path::new(path))?);
    }
    if spec == "reference" {
        return need_ref();
    }
    if let Some(range) = spec.strip_prefix("reference+perturb:") {
        let range = PerturbRange::parse(range).map_err(anyhow::Error::msg).context("--init reference+perturb:DEG,M")?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        return Ok(sample_perturbation(&mut rng, range).apply(&need_ref()?));
    }
    // Two draws composed: the paper's 2*[±DEG, ±M] (what `eval --double` draws).
    if let Some(range) = spec.strip_prefix("reference+perturb2:") {
        let range =
            PerturbRange::parse(range).map_err(anyhow::Error::msg).context("--init reference+perturb2:DEG,M")?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let a = sample_perturbation(&mut rng, range).to_se3();
        return Ok(sample_perturbation(&mut rng, range).to_se3() * a * need_ref()?);
    }
    if spec == "identity-axes" {
        let r = Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
        return Ok(Se3::from_rt(&r, &Vector3::zeros())?);
    }
    bail!("unknown --init {spec:?}: expected file:PATH, reference, reference+perturb:DEG,M, reference+perturb2:DEG,M or identity-axes")
}

/// The report of `--pathway sb-star`: SB*'s average, published when its kept estimates agree
/// and it raises the depth-free edge-alignment score over the initial guess (`edges`: the
/// score at the initial guess and at SB*'s result).
fn sb_star_report(
    source: &str,
    depth: &dstcalib::depth::DepthSource,
    first: &dstcalib::sources::Frame,
    init: &Se3,
    sb: &dstcalib::sb::SbReport,
    edges: (f64, f64),
) -> dstcalib::calibrate::CalibrationReport {
    use dstcalib::pose::Verdict;
    let spread = sb.averaged.as_ref().map(|a| a.spread).unwrap_or_default();
    let (max_r, max_t) = SB_STAR_MAX_SPREAD;
    let (verdict, reason) = if sb.per_frame.len() < 2 {
        (Verdict::NotEnoughFrames, "one frame: SB* needs several to average and to measure their agreement".to_string())
    } else if spread.max_rotation_deg() > max_r || spread.max_translation_m() > max_t {
        (
            Verdict::SpreadTooLarge,
            format!(
                "the kept SB estimates disagree: spread {:.2}° / {:.3} m, above {max_r}° / {max_t} m",
                spread.max_rotation_deg(),
                spread.max_translation_m()
            ),
        )
    } else if edges.1.partial_cmp(&edges.0) != Some(std::cmp::Ordering::Greater) {
        (
            Verdict::FailedIndependentCheck,
            format!(
                "SB*'s result does not raise the edge-alignment score over the initial guess ({:.4} -> {:.4})",
                edges.0, edges.1
            ),
        )
    } else {
        (
            Verdict::Converged,
            format!(
                "{} of {} SB estimates kept, spread {:.2}° / {:.3} m; edge score {:.4} -> {:.4}",
                sb.averaged.as_ref().map_or(0, |a| a.kept.len()),
                sb.per_frame.len(),
                spread.max_rotation_deg(),
                spread.max_translation_m(),
                edges.0,
                edges.1
            ),
        )
    };
    let reference = first.reference.as_ref().map(|r| r.camera_from_lidar);
    dstcalib::calibrate::CalibrationReport {
        source: source.to_string(),
        depth: depth.id(),
        camera_from_lidar: (&sb.estimate).into(),
        lidar_from_camera: (&sb.estimate.inverse()).into(),
        initial_camera_from_lidar: init.into(),
        verdict,
        reason,
        spread,
        frames_used: sb.per_frame.len(),
        frames_skipped: sb.skipped,
        depth_quality_abs_rel: f64::NAN,
        edge_score_initial: edges.0,
        edge_score_final: edges.1,
        check_gain: edges.1 - edges.0,
        mi_initial: f64::NAN,
        mi_final: f64::NAN,
        pe_loss_initial: f64::NAN,
        pe_loss_final: f64::NAN,
        error_vs_reference: reference.map(|r| dstcalib::metrics::extrinsic_error(&sb.estimate, &r)),
        initial_error_vs_reference: reference.map(|r| dstcalib::metrics::extrinsic_error(init, &r)),
        seconds: sb.seconds,
        translation_updated: true,
        coarse_search: None,
        final_se3: sb.estimate,
    }
}

/// SB*'s block of result.json: the average, its spread, and each frame's estimate and score.
fn sb_star_json(sb: &dstcalib::sb::SbReport, reference: Option<&Se3>) -> serde_json::Value {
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
    let init = parse_init(&args.init, first.reference.as_ref().map(|r| r.camera_from_lidar), args.seed)?;
    let mut module = args.sb.module_for(&args.pathway, &["pe", "sb-star", "pe-sb-star"])?;
    let sb_opts = args.sb.options(&args.pathway);
    let mut depth = args.depth.open(args.seed, &args.source)?;
    let frames: Vec<usize> = (args.start..source.len().min(args.start + args.frames)).collect();
    let bar = ProgressBar::new(frames.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("calibrate {bar:30} {pos}/{len} frames prepared, {elapsed} {msg}")
            .expect("valid template"),
    );
    let mut opts = CalibrateOptions { coarse_search: args.coarse, ..Default::default() };
    opts.pe.translation_prior = args.translation_prior;
    opts.pe.threads = args.pe_threads.max(1);
    let (report, sb_star) = match (module.as_mut(), args.pathway.as_str()) {
        (None, _) => {
            bar.set_message("(then the pose estimator runs)");
            (calibrate(source.as_ref(), &frames, &init, &mut depth, &opts, |_| bar.inc(1))?, None)
        }
        (Some(m), "pe-sb-star") => {
            bar.set_message("(SB* first, then the pose estimator)");
            let r = dstcalib::sb::calibrate_pe_sb_star(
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
            let sb = dstcalib::sb::calibrate_sb(source.as_ref(), &frames, &init, &mut depth, m, &sb_opts)?;
            let edges = dstcalib::calibrate::edge_check(&sb.checks, &init, &sb.estimate);
            (sb_star_report(&args.source, &depth, &first, &init, &sb, edges), Some(sb))
        }
    };
    bar.finish_and_clear();
    let mut json = serde_json::to_value(&report)?;
    json["pathway"] = serde_json::json!(args.pathway);
    super::merge_fields(&mut json, super::SbArgs::report_fields(module.as_ref(), &sb_opts));
    if let Some(sb) = &sb_star {
        json["sb_star"] = sb_star_json(sb, first.reference.as_ref().map(|r| &r.camera_from_lidar));
    }
    super::write_atomic(&args.out.join("result.json"), serde_json::to_string_pretty(&json)?.as_bytes())?;
    let mut yaml = String::from(
        "# dstcalib calibration result; camera_from_lidar maps LiDAR points into the camera (p_c = R p_l + t)\n",
    );
    to_yaml(&json, 0, &mut yaml);
    super::write_atomic(&args.out.join("result.yaml"), yaml.as_bytes())?;
    // Before (top) and after (bottom) on the first frame.
    let camera = first.camera.undistorted();
    let base = undistort_image(&first.camera, &first.image).map_err(anyhow::Error::msg)?;
    let mut before = base.clone();
    draw_points(&mut before, &first.points, &init, &camera, 60.0);
    let mut after = base;
    draw_points(&mut after, &first.points, &report.final_se3, &camera, 60.0);
    let mut png = Vec::new();
    stack_vertically(&[before, after]).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    super::write_atomic(&args.out.join("overlay.png"), &png)?;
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
        return Err(super::Refused(format!("{:?}: {}", report.verdict, report.reason)).into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `reference+perturb2` is the composition `eval --double` draws (same seed, same two
    /// draws, second applied after the first): catches a swapped order or a reseeded draw.
    #[test]
    fn perturb2_composes_two_draws_like_eval_double() {
        let reference = Se3::from_euler_zyx_deg([-90.0, 0.0, -90.0], Vector3::new(0.1, -0.2, 0.3));
        let got = parse_init("reference+perturb2:5,0.5", Some(reference), 7).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let range = PerturbRange::new(5.0, 0.5);
        let a = sample_perturbation(&mut rng, range).to_se3();
        let want = sample_perturbation(&mut rng, range).to_se3() * a * reference;
        let d = got.inverse() * want;
        assert!(d.translation().norm() < 1e-12 && d.rotation().angle() < 1e-12);
        let single = parse_init("reference+perturb:5,0.5", Some(reference), 7).unwrap();
        assert!((single.inverse() * got).rotation().angle() > 1e-6);
        assert!(parse_init("reference+perturb2:5", Some(reference), 7).is_err());
    }
}
