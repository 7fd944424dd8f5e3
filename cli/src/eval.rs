//! `dstcalib eval`: the paper's protocol — trials from seeded perturbations (or an
//! LCCNet-style CSV), each a calibration over a window, summarised in the paper's table.

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::calibrate::calibrate;
use dstcalib::geometry::{sample_perturbation, PerturbRange, Perturbation, Se3};
use dstcalib::metrics::ExtrinsicError;
use dstcalib::pose::Verdict;
use dstcalib::sb::Pathway;
use dstcalib::sources::{open_source, Frame, Source, SourceError};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The recording, KIND:PATH (see `dstcalib --help`).
    #[arg(long)]
    pub source: String,
    /// The camera, where the recording has several (as `calibrate --camera`).
    #[arg(long)]
    pub camera: Option<String>,
    /// pe (self-supervised pose estimator), sb (the learned evaluation module on one frame per
    /// trial: frame k of the window for trial k) or sb-star (SB on every frame of the window,
    /// the top --sb-keep by self-consistency averaged) or pe-sb-star (SB* first, then the pose
    /// estimator from SB*'s result with L_eva' pulling towards it, --sb-prior). The learned
    /// pathways run the shipped module unless --sb-model names another.
    #[arg(long, default_value = "pe")]
    pub pathway: String,
    #[command(flatten)]
    pub sb: dstcalib_runtime::args::SbArgs,
    /// Initial error range DEG,M (per axis, docs/method.md §0 weights).
    #[arg(long, default_value = "5,0.5", value_name = "DEG,M")]
    pub init_range: String,
    /// Two draws (the paper's 2*[...] setting); --second-draw says where the second goes.
    #[arg(long)]
    pub double: bool,
    /// With --double: `init` composes both draws into the initial extrinsic (the harder test); `virtual-camera` perturbs the initial extrinsic by the
    /// first and the learned module's virtual camera by the second, docs/method.md §0's test-time
    /// reading of the double-sided protocol (the misalignment then has the training pairs'
    /// range). The pose estimator renders no virtual camera, so `pe` takes only `init`.
    #[arg(long, default_value = "init", value_parser = ["init", "virtual-camera"])]
    pub second_draw: String,
    /// Trials: one seeded initial error and one calibration each.
    #[arg(long, default_value_t = 10)]
    pub trials: usize,
    /// Frames per calibration window.
    #[arg(long, default_value_t = 30)]
    pub window: usize,
    /// Every K-th frame of the recording goes into the window (frames 0, K, 2K, ...): one
    /// window then spans K times the drive, more scenes for SB*'s average and the estimator.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub frame_stride: u64,
    /// Seed of the trials' draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub depth: dstcalib_runtime::args::DepthArgs,
    /// LCCNet-style CSV (id,tx,ty,tz,rx,ry,rz in metres/radians): trial k uses row k.
    #[arg(long)]
    pub perturbations: Option<PathBuf>,
    #[command(flatten)]
    pub solve: crate::SolveArgs,
    /// The pose estimator's correspondences per direction and frame (0: all).
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().max_correspondences)]
    pub pe_correspondences: usize,
    /// The pose estimator stops once a step is below this (radians and metres).
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().step_tolerance)]
    pub pe_tolerance: f64,
    /// The pose estimator's Chamfer residuals along Q's normals (point-to-plane) instead of
    /// full distances.
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().point_to_plane, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub pe_point_to_plane: bool,
    /// The pose estimator tries agreeing steps extrapolated x2..x16 first.
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().extrapolate, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub pe_extrapolate: bool,
    /// The pose estimator stops once a step lowers its loss by less than this fraction.
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().loss_tolerance)]
    pub pe_loss_tolerance: f64,
    /// Iterations of each frame's own refinement before the top-x averaging.
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().frame_iterations)]
    pub pe_frame_iterations: usize,
    /// Damped retries of a rejected step in each frame's own refinement.
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().frame_attempts)]
    pub pe_frame_attempts: usize,
    /// Weight of the pose estimator's forward Chamfer term (LiDAR points to their nearest
    /// camera-cloud point; docs/method.md §7's α)
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().alpha)]
    pub pe_alpha: f64,
    /// Weight of its backward term (camera-cloud points to their nearest LiDAR point; β). The
    /// camera sees surfaces the LiDAR does not (its shadows behind objects, above its top beam).
    #[arg(long, default_value_t = dstcalib::pose::PeConfig::default().beta)]
    pub pe_beta: f64,
    /// `--pathway pe`: the rotation polish after the estimator (MI, then the edge score, within
    /// trust regions), with usable depth (with depth too poor for the estimator the polish is
    /// the rotation and always runs). PE+SB* has its own, --sb-polish
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub polish: bool,
    /// Diagnostic, synthetic recordings only: drop the LiDAR points the camera cannot see (behind
    /// the surface its exact depth shows at the reference; the LiDAR sits elsewhere and sees
    /// past occlusion edges). Measures the see-through points' share of an error; no real
    /// recording can do this.
    #[arg(long)]
    pub oracle_visible: bool,
    /// Write the summary and every trial as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn read_csv(path: &std::path::Path) -> Result<Vec<Perturbation>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let v: Vec<f64> = line
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("{} line {}: expected numbers id,tx,ty,tz,rx,ry,rz", path.display(), n + 1))?;
        if v.len() != 7 {
            bail!("{} line {}: {} columns, expected 7 (id,tx,ty,tz,rx,ry,rz)", path.display(), n + 1, v.len());
        }
        out.push(Perturbation::from_lccnet([v[1], v[2], v[3]], [v[4], v[5], v[6]]));
    }
    Ok(out)
}

/// One signed axis of an [`ExtrinsicError`].
type Axis = fn(&ExtrinsicError) -> f64;

/// The six axes of an [`ExtrinsicError`], signed (estimate - reference), by their JSON names.
const AXES: [(&str, Axis); 6] = [
    ("yaw_deg", |e| e.yaw_deg),
    ("pitch_deg", |e| e.pitch_deg),
    ("roll_deg", |e| e.roll_deg),
    ("x_m", |e| e.x_m),
    ("y_m", |e| e.y_m),
    ("z_m", |e| e.z_m),
];

/// The signed per-axis error of one trial.
fn signed_axes(e: &ExtrinsicError) -> serde_json::Value {
    AXES.iter().map(|(k, f)| (k.to_string(), json!(f(e)))).collect::<serde_json::Map<_, _>>().into()
}

/// Per axis, over the trials: the mean signed final error (`bias`: far from zero beside a small
/// spread, a bias of the method or the model that more frames cannot average away) and the
/// least-squares slope of the final error on the initial one (`kept`: 0 when the start's error
/// is corrected whatever it was, 1 when it passes through untouched).
fn bias_and_kept(finals: &[ExtrinsicError], inits: &[ExtrinsicError]) -> serde_json::Value {
    let n = finals.len().max(1) as f64;
    let mut bias = serde_json::Map::new();
    let mut kept = serde_json::Map::new();
    for (k, f) in AXES {
        bias.insert(k.into(), json!(finals.iter().map(f).sum::<f64>() / n));
        let (fi, ii) =
            finals.iter().zip(inits).fold((0.0, 0.0), |(fi, ii), (e, s)| (fi + f(e) * f(s), ii + f(s) * f(s)));
        kept.insert(k.into(), json!(if ii > 0.0 { fi / ii } else { f64::NAN }));
    }
    json!({"bias": bias, "kept": kept})
}

fn stats(v: &[f64]) -> serde_json::Value {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let mean = if s.is_empty() { f64::NAN } else { s.iter().sum::<f64>() / s.len() as f64 };
    let median = if s.is_empty() { f64::NAN } else { s[s.len() / 2] };
    json!({"mean": mean, "median": median})
}

/// A synthetic recording whose LiDAR points hidden from the camera are dropped (`--oracle-visible`).
struct VisibleOnly(Box<dyn Source>);

impl Source for VisibleOnly {
    fn describe(&self) -> String {
        format!("{} (LiDAR points hidden from the camera dropped)", self.0.describe())
    }
    fn len(&self) -> usize {
        self.0.len()
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        let mut f = self.0.frame(index)?;
        if let (Some(truth), Some(r)) = (&f.synthetic, &f.reference) {
            truth.drop_hidden_from_camera(&mut f.points, &f.camera, &r.camera_from_lidar);
        }
        Ok(f)
    }
}

pub fn run(args: &EvalArgs) -> Result<()> {
    let pathway = Pathway::parse(&args.pathway, &Pathway::ALL).map_err(anyhow::Error::msg)?;
    let mut module = args.sb.module_for(pathway)?;
    let sb_opts = args.sb.options(pathway);
    let virtual_draw = args.second_draw == "virtual-camera";
    if virtual_draw && !args.double {
        bail!("--second-draw virtual-camera places the second of two draws: add --double");
    }
    if virtual_draw && module.is_none() {
        bail!("--second-draw virtual-camera: the pose estimator (--pathway pe) renders no virtual camera; use init");
    }
    if args.perturbations.is_some() && args.double && !virtual_draw {
        bail!(
            "--perturbations gives each trial its whole initial error, so --double has nothing to \
             compose: drop --double, or add --second-draw virtual-camera to perturb the virtual camera too"
        );
    }
    let range = PerturbRange::parse(&args.init_range).map_err(anyhow::Error::msg).context("--init-range")?;
    let source =
        open_source(&args.source, args.camera.as_deref()).with_context(|| format!("opening {}", args.source))?;
    // Frame 0 once (a synthetic one is rendered on load): its reference, and its truth for
    // --oracle-visible (dropping points leaves the reference as it is).
    let first = source.frame(0)?;
    if args.oracle_visible && first.synthetic.is_none() {
        bail!("--oracle-visible needs the synthetic truth (a synth: source or a folder written by `dstcalib synth`)");
    }
    let source: Box<dyn Source> = if args.oracle_visible { Box::new(VisibleOnly(source)) } else { source };
    let reference =
        first.reference.map(|r| r.camera_from_lidar).context("eval needs a recording with a reference extrinsic")?;
    let csv = args.perturbations.as_deref().map(read_csv).transpose()?;
    if let Some(rows) = &csv {
        if rows.len() < args.trials {
            bail!(
                "{} has {} rows, --trials asks for {}",
                args.perturbations.as_ref().unwrap().display(),
                rows.len(),
                args.trials
            );
        }
    }
    let mut depth = args.depth.open(args.seed, &args.source)?;
    let frames: Vec<usize> = (0..source.len()).step_by(args.frame_stride as usize).take(args.window).collect();
    if frames.len() < args.window {
        tracing::warn!(
            "{} has {} frames: the window holds {} of the {} asked (--window {}, --frame-stride {})",
            args.source,
            source.len(),
            frames.len(),
            args.window,
            args.window,
            args.frame_stride
        );
    }
    let mut opts = args.solve.options();
    opts.pe.max_correspondences = args.pe_correspondences;
    opts.pe.point_to_plane = args.pe_point_to_plane;
    opts.pe.extrapolate = args.pe_extrapolate;
    opts.pe.loss_tolerance = args.pe_loss_tolerance;
    opts.pe.frame_iterations = args.pe_frame_iterations;
    opts.pe.frame_attempts = args.pe_frame_attempts;
    opts.pe.alpha = args.pe_alpha;
    opts.pe.beta = args.pe_beta;
    opts.polish = args.polish;
    opts.pe.step_tolerance = args.pe_tolerance;
    let bar = ProgressBar::new(args.trials as u64);
    bar.set_style(
        ProgressStyle::with_template("eval {bar:30} {pos}/{len} trials, {elapsed} ({eta} left) {msg}")
            .expect("valid template"),
    );
    let mut finals: Vec<ExtrinsicError> = Vec::new();
    let mut inits: Vec<ExtrinsicError> = Vec::new();
    let mut verdicts = Vec::new();
    let mut per_trial = Vec::new();
    let mut seconds = 0.0;
    for k in 0..args.trials {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed.wrapping_add(k as u64));
        let first = match &csv {
            Some(rows) => rows[k].to_se3(),
            None => sample_perturbation(&mut rng, range).to_se3(),
        };
        // The second draw follows the first in the same stream (with a CSV, the trial's own
        // stream), so `init` trials are those of every earlier report.
        let second = args.double.then(|| sample_perturbation(&mut rng, range).to_se3());
        let (delta, virtual_from_camera) = match (second, virtual_draw) {
            (Some(b), true) => (first, b),
            (Some(b), false) => (b * first, Se3::identity()),
            (None, _) => (first, Se3::identity()),
        };
        if let Some(m) = module.as_mut() {
            m.set_virtual_from_camera(virtual_from_camera);
        }
        let init = delta * reference;
        if let (Some(m), Pathway::PeSbStar) = (module.as_mut(), pathway) {
            let both = dstcalib::learned::calibrate_pe_sb_star(
                source.as_ref(),
                &frames,
                &init,
                &mut depth,
                m,
                &sb_opts,
                &opts,
                |_| {},
            )?;
            let (sb, r) = (both.sb_star, both.calibration);
            seconds += r.seconds + sb.seconds;
            inits.push(dstcalib::metrics::extrinsic_error(&init, &reference));
            let sb_error = dstcalib::metrics::extrinsic_error(&sb.estimate, &reference);
            finals.push(r.error_vs_reference.expect("reference known"));
            verdicts.push(r.verdict);
            per_trial.push(serde_json::json!({
                "init_e_r_deg": inits[k].e_r_deg, "init_e_t_m": inits[k].e_t_m,
                "sb_star_e_r_deg": sb_error.e_r_deg, "sb_star_e_t_m": sb_error.e_t_m,
                "sb_star_residual": signed_axes(&sb_error),
                "e_r_deg": finals[k].e_r_deg, "e_t_m": finals[k].e_t_m,
                "verdict": r.verdict, "reason": r.reason, "translation_updated": r.translation_updated,
            }));
            bar.set_message(format!(
                "last: {:.2}° -> SB* {:.2}° -> {:.2}° ({:?})",
                inits[k].e_r_deg, sb_error.e_r_deg, finals[k].e_r_deg, r.verdict
            ));
            bar.inc(1);
            continue;
        }
        if let Some(m) = module.as_mut() {
            // The learned pathways have no independent check of their own: every result counts
            // as converged here, and the table shows what they would publish.
            let window: Vec<usize> =
                if pathway == Pathway::Sb { vec![frames[k % frames.len()]] } else { frames.clone() };
            let r = dstcalib::learned::calibrate_sb(source.as_ref(), &window, &init, &mut depth, m, &sb_opts)?;
            seconds += r.seconds * frames.len() as f64 / window.len() as f64;
            inits.push(dstcalib::metrics::extrinsic_error(&init, &reference));
            finals.push(dstcalib::metrics::extrinsic_error(&r.estimate, &reference));
            verdicts.push(Verdict::Converged);
            per_trial.push(serde_json::json!({
                "init_e_r_deg": inits[k].e_r_deg, "init_e_t_m": inits[k].e_t_m,
                "e_r_deg": finals[k].e_r_deg, "e_t_m": finals[k].e_t_m,
                "frames": window, "frames_used": r.per_frame.len(), "skipped": r.skipped,
                "spread": r.averaged.as_ref().map(|a| a.spread),
            }));
            bar.set_message(format!("last: {:.2}° -> {:.2}°", inits[k].e_r_deg, finals[k].e_r_deg));
            bar.inc(1);
            continue;
        }
        let r = calibrate(source.as_ref(), &frames, &init, &mut depth, &opts, |_| {})?;
        seconds += r.seconds;
        inits.push(r.initial_error_vs_reference.expect("reference known"));
        finals.push(r.error_vs_reference.expect("reference known"));
        verdicts.push(r.verdict);
        per_trial.push(serde_json::json!({
            "init_e_r_deg": inits[k].e_r_deg, "init_e_t_m": inits[k].e_t_m,
            "e_r_deg": finals[k].e_r_deg, "e_t_m": finals[k].e_t_m,
            "verdict": r.verdict, "reason": r.reason, "translation_updated": r.translation_updated,
        }));
        bar.set_message(format!("last: {:.2}° -> {:.2}° ({:?})", inits[k].e_r_deg, finals[k].e_r_deg, r.verdict));
        bar.inc(1);
    }
    bar.finish_and_clear();
    // Signed residuals (estimate - reference, per axis): a mean far from zero beside a small
    // spread is a bias of the method or the model, which more frames cannot average away.
    for ((t, e), s) in per_trial.iter_mut().zip(&finals).zip(&inits) {
        t["residual"] = signed_axes(e);
        t["init_residual"] = signed_axes(s);
    }
    let n = args.trials.max(1) as f64;
    let col = |f: fn(&ExtrinsicError) -> f64| finals.iter().map(f).collect::<Vec<f64>>();
    let improved = finals.iter().zip(&inits).filter(|(f, i)| f.e_r_deg < i.e_r_deg).count();
    let refused = verdicts.iter().filter(|v| **v != Verdict::Converged).count();
    let worse_but_converged = finals
        .iter()
        .zip(&inits)
        .zip(&verdicts)
        .filter(|((f, i), v)| **v == Verdict::Converged && (f.e_r_deg > i.e_r_deg || f.e_t_m > i.e_t_m))
        .count();
    let mut report = json!({
        "trials": args.trials,
        "pathway": pathway,
        "source": source.describe(),
        "init_range": format!(
            "{}[±{}°, ±{} m]{}",
            if args.double { "2*" } else { "" },
            range.rotation_deg,
            range.translation_m,
            if virtual_draw { " (second draw on the virtual camera)" } else { "" }
        ),
        "second_draw": args.double.then_some(args.second_draw.as_str()),
        "window": frames.len(),
        "frame_stride": args.frame_stride,
        "polish": args.polish,
        "pe_alpha": args.pe_alpha,
        "pe_beta": args.pe_beta,
        "oracle_visible": args.oracle_visible,
        "e_r_deg": stats(&col(|e| e.e_r_deg)),
        "e_t_m": stats(&col(|e| e.e_t_m)),
        "per_axis": AXES
            .iter()
            .map(|(k, f)| (k.to_string(), stats(&finals.iter().map(|e| f(e).abs()).collect::<Vec<_>>())))
            .collect::<serde_json::Map<_, _>>(),
        "geodesic_deg": stats(&col(|e| e.geodesic_deg)),
        "init_e_r_deg": stats(&inits.iter().map(|e| e.e_r_deg).collect::<Vec<_>>()),
        "init_e_t_m": stats(&inits.iter().map(|e| e.e_t_m).collect::<Vec<_>>()),
        "improved_fraction": improved as f64 / n,
        "refused_fraction": refused as f64 / n,
        "worse_but_converged": worse_but_converged,
        "per_trial": per_trial,
        "seconds_per_frame": seconds / (n * frames.len().max(1) as f64),
        "verdicts": verdicts,
    });
    crate::merge_fields(&mut report, bias_and_kept(&finals, &inits));
    crate::merge_fields(&mut report, dstcalib_runtime::args::SbArgs::report_fields(module.as_ref(), &sb_opts));
    let g = |k: &str, s: &str| report[k][s].as_f64().unwrap_or(f64::NAN);
    let a = |k: &str, s: &str| report["per_axis"][k][s].as_f64().unwrap_or(f64::NAN);
    println!(
        "eval: {} trials, pathway {}, {}, init {}",
        args.trials,
        args.pathway,
        source.describe(),
        report["init_range"]
    );
    println!(
        "{:<7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "", "e_r(°)", "e_t(m)", "yaw", "pitch", "roll", "x", "y", "z"
    );
    for s in ["mean", "median"] {
        let v: Vec<String> = AXES.iter().map(|(k, _)| format!("{:>7.3}", a(k, s))).collect();
        println!("{s:<7} {:>7.3} {:>7.3} {}", g("e_r_deg", s), g("e_t_m", s), v.join(" "));
    }
    for row in ["bias", "kept"] {
        let v: Vec<String> =
            AXES.iter().map(|(k, _)| format!("{:>+7.3}", report[row][k].as_f64().unwrap_or(f64::NAN))).collect();
        println!("{row:<7} {:>7} {:>7} {}", "", "", v.join(" "));
    }
    println!(
        "initial e_r {:.3}° / e_t {:.3} m (mean); improved {}/{}, refused {}/{}, worse but converged {}; {:.2} s per frame",
        g("init_e_r_deg", "mean"), g("init_e_t_m", "mean"), improved, args.trials, refused, args.trials, worse_but_converged, report["seconds_per_frame"].as_f64().unwrap_or(0.0)
    );
    if let Some(p) = &args.json {
        dstcalib_runtime::write_atomic(p, serde_json::to_string_pretty(&report)?.as_bytes())?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
