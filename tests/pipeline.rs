//! The stage structs driven three ways must agree: sequentially (`calibrate`) and on threads
//! over crossbeam channels (`pipeline::run_threads`). And the transport's queue policies do
//! what they say.

use dstcalib::calibrate::{calibrate, CalibrateOptions};
use dstcalib::depth::DepthSource;
use dstcalib::geometry::Se3;
use dstcalib::pipeline::{run_threads, PipelineConfig};
use dstcalib::sources::open_source;
use dstcalib::stages::{Reject, Stage};
use dstcalib::transport::{channel, drive, Inbox, Outbox, Policy};

fn perturbed_reference(source: &dyn dstcalib::sources::Source) -> (Se3, Se3) {
    let reference = source.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let delta = Se3::from_euler_zyx_deg([2.0, -1.0, 1.5], nalgebra::Vector3::new(0.05, -0.03, 0.04));
    (reference, delta * reference)
}

/// Bug caught: a stage that behaves differently when driven by the transport (feedback read
/// too early, frames reordered or dropped in a lossless run, a config not passed through).
#[test]
fn threaded_pipeline_matches_sequential_calibrate_exactly() {
    let source = open_source("synth:kitti-left,seed=3", None).unwrap();
    let (_, init) = perturbed_reference(source.as_ref());
    let frames: Vec<usize> = (0..6).collect();
    let opts = CalibrateOptions::default();
    let mut depth = DepthSource::simulated("simulated:good", 7).unwrap();
    let seq = calibrate(source.as_ref(), &frames, &init, &mut depth, &opts, |_| {}).unwrap();
    let cfg = PipelineConfig {
        window_frames: frames.len(),
        policy: Policy::Lossless,
        capacity: 2,
        streaming: false,
        lockstep: false,
    };
    let depth = DepthSource::simulated("simulated:good", 7).unwrap();
    let run = run_threads(source.as_ref(), &frames, &init, depth, &opts, &cfg, None, |_| {}).unwrap();
    assert_eq!(run.reports.len(), 1);
    let thr = &run.reports[0];
    assert_eq!(
        thr.final_se3, seq.final_se3,
        "threaded {:?} vs sequential {:?}",
        thr.camera_from_lidar, seq.camera_from_lidar
    );
    assert_eq!(thr.verdict, seq.verdict);
    assert_eq!(thr.frames_used, seq.frames_used);
    assert_eq!(thr.error_vs_reference.unwrap().e_r_deg, seq.error_vs_reference.unwrap().e_r_deg);
    let names: Vec<&str> = run.stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["ingest", "depth", "refine", "infer", "average"]);
    for s in &run.stages {
        assert_eq!(s.received, frames.len() as u64, "{}: {s:?}", s.name);
        assert_eq!((s.skipped, s.dropped, s.rejected), (0, 0, 0), "{}: lossless run lost data: {s:?}", s.name);
    }
}

/// Bug caught: a window that does not start from the previous window's converged result.
#[test]
fn each_window_starts_from_the_fed_back_estimate() {
    let source = open_source("synth:kitti-left,seed=4", None).unwrap();
    let (_, init) = perturbed_reference(source.as_ref());
    let frames: Vec<usize> = (0..8).collect();
    let opts = CalibrateOptions {
        limits: dstcalib::pose::VerdictLimits { min_frames: 2, ..Default::default() },
        ..Default::default()
    };
    let cfg =
        PipelineConfig { window_frames: 4, policy: Policy::Lossless, capacity: 2, streaming: false, lockstep: false };
    let depth = DepthSource::simulated("simulated:ideal", 1).unwrap();
    let mut seen = 0;
    let run = run_threads(source.as_ref(), &frames, &init, depth, &opts, &cfg, None, |_| seen += 1).unwrap();
    assert_eq!((run.reports.len(), seen), (2, 2));
    let (a, b) = (&run.reports[0], &run.reports[1]);
    let a_init = a.initial_camera_from_lidar.matrix;
    assert_eq!(a_init, init.to_rows());
    let expected_b_init = if a.verdict == dstcalib::pose::Verdict::Converged { a.final_se3 } else { init };
    assert_eq!(b.initial_camera_from_lidar.matrix, expected_b_init.to_rows(), "window 1: {:?} {}", a.verdict, a.reason);
}

/// Bug caught: a stream that never moves a translation 20 cm off (as when the per-frame
/// edge vote refused every MI translation and passed only biased Chamfer ones, which the next
/// window never confirmed), or one that moves it the wrong way.
#[test]
fn the_stream_calibrates_a_translation_20_cm_off() {
    let source = open_source("synth:kitti-left", None).unwrap();
    let reference = source.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let init = Se3::from_euler_zyx_deg([1.0, -0.5, 0.5], nalgebra::Vector3::new(0.14, -0.10, 0.10)) * reference;
    let frames: Vec<usize> = (0..80).collect();
    let opts = CalibrateOptions::default();
    let cfg =
        PipelineConfig { window_frames: 10, policy: Policy::Lossless, capacity: 2, streaming: true, lockstep: false };
    let depth = DepthSource::simulated("simulated:good", 1).unwrap();
    let run = run_threads(source.as_ref(), &frames, &init, depth, &opts, &cfg, None, |_| {}).unwrap();
    let before = dstcalib::metrics::extrinsic_error(&init, &reference);
    let lines: Vec<String> = run
        .reports
        .iter()
        .map(|r| {
            let e = r.error_vs_reference.unwrap();
            format!("{:?} {:.3}° {:.3} m: {}", r.verdict, e.e_r_deg, e.e_t_m, r.reason)
        })
        .collect();
    eprintln!("{}", lines.join("\n"));
    assert_eq!(run.reports.len(), 8);
    assert!(run.reports.iter().any(|r| r.translation_updated), "no translation published:\n{}", lines.join("\n"));
    let last = run.reports.iter().rev().find(|r| r.verdict == dstcalib::pose::Verdict::Converged).unwrap();
    let after = last.error_vs_reference.unwrap();
    assert!(
        after.e_t_m < 0.05 && after.e_r_deg < before.e_r_deg,
        "{:.3}° / {:.3} m ->\n{}",
        before.e_r_deg,
        before.e_t_m,
        lines.join("\n")
    );
}

struct Halver;
impl Stage for Halver {
    type In<'a> = &'a i32;
    type Out = i32;
    fn name(&self) -> &'static str {
        "halver"
    }
    fn process(&mut self, x: &i32) -> Result<Option<i32>, Reject> {
        match x {
            x if x % 2 != 0 => Err(Reject::BadInput(format!("{x} is odd"))),
            0 => Ok(None),
            x => Ok(Some(x / 2)),
        }
    }
}

/// Bug caught: rejected or silent inputs not counted, outputs lost, or the driver stopping
/// at the first bad input.
#[test]
fn drive_counts_rejects_and_goes_on() {
    let (mut tx, mut rx) = channel::<i32>(16, Policy::Lossless);
    let (mut out_tx, mut out_rx) = channel::<(i32, i32)>(16, Policy::Lossless);
    for x in [4, 3, 0, 8, 5, 2] {
        assert!(tx.send(x));
    }
    drop(tx);
    let stats = drive(&mut Halver, &mut rx, &mut out_tx, |x| &*x, |x, y| (x, y));
    drop(out_tx);
    let mut got = Vec::new();
    while let Some(v) = out_rx.recv() {
        got.push(v);
    }
    assert_eq!(got, [(4, 2), (8, 4), (2, 1)]);
    assert_eq!((stats.received, stats.sent, stats.rejected), (6, 3, 2));
    assert_eq!(stats.last_rejects, ["rejected: 3 is odd", "rejected: 5 is odd"]);
}

/// Bug caught: a latest-wins queue that blocks the sender, delivers stale data, or loses
/// count of what it dropped.
#[test]
fn latest_wins_never_blocks_and_counts_every_drop() {
    let (mut tx, mut rx) = channel::<u32>(2, Policy::LatestWins);
    for i in 0..10 {
        assert!(tx.send(i));
    }
    // The queue holds the two newest; the sender dropped 8; the receiver takes the newest.
    assert_eq!(tx.dropped(), 8);
    assert_eq!(rx.recv(), Some(9));
    assert_eq!(rx.skipped(), 1);
    drop(tx);
    assert_eq!(rx.recv(), None);
}

/// Bug caught: a lossless queue that reorders or drops.
#[test]
fn lossless_keeps_order_and_closes() {
    let (mut tx, mut rx) = channel::<u32>(1, Policy::Lossless);
    let h = std::thread::spawn(move || (0..100).all(|i| tx.send(i)));
    let got: Vec<u32> = std::iter::from_fn(|| rx.recv()).collect();
    assert!(h.join().unwrap());
    assert_eq!(got, (0..100).collect::<Vec<_>>());
    assert_eq!(rx.skipped(), 0);
}

/// Bug caught: with depth too poor for the pose estimator (the `weak` preset, like PyDNet on
/// KITTI), a result that is published without improving the rotation, or a checks-only path
/// that never runs (the reason must say where the rotation came from).
#[test]
fn poor_depth_falls_back_to_the_depth_free_checks_and_improves_rotation() {
    let source = open_source("synth:kitti-left,seed=5", None).unwrap();
    let (reference, init) = perturbed_reference(source.as_ref());
    let frames: Vec<usize> = (0..8).collect();
    let mut depth = DepthSource::simulated("simulated:weak", 3).unwrap();
    let r = calibrate(source.as_ref(), &frames, &init, &mut depth, &CalibrateOptions::default(), |_| {}).unwrap();
    let before = dstcalib::metrics::extrinsic_error(&init, &reference);
    let after = r.error_vs_reference.unwrap();
    assert!(r.depth_quality_abs_rel > 0.25, "the weak preset must count as poor depth: {}", r.depth_quality_abs_rel);
    assert!(
        after.e_r_deg < before.e_r_deg,
        "{:.3}° -> {:.3}° ({:?}: {})",
        before.e_r_deg,
        after.e_r_deg,
        r.verdict,
        r.reason
    );
    if r.verdict == dstcalib::pose::Verdict::Converged {
        assert!(r.reason.contains("depth-free checks"), "{}", r.reason);
        assert_eq!(
            r.camera_from_lidar.translation_m,
            init.to_rows().map(|row| row[3])[..3],
            "translation returned as given"
        );
    }
}

/// Bug caught: a window told which translation to publish when it does not move it (PE+SB*'s
/// second window, which starts at SB*'s unchecked translation) publishing its start's instead,
/// or letting the given translation change the rotation it found.
#[test]
fn a_rotation_only_result_publishes_the_given_translation() {
    let source = open_source("synth:kitti-left,seed=5", None).unwrap();
    let (_, init) = perturbed_reference(source.as_ref());
    let frames: Vec<usize> = (0..8).collect();
    let run = |given: Option<nalgebra::Vector3<f64>>| {
        let mut depth = DepthSource::simulated("simulated:weak", 3).unwrap();
        let opts = CalibrateOptions { given_translation: given, ..CalibrateOptions::default() };
        calibrate(source.as_ref(), &frames, &init, &mut depth, &opts, |_| {}).unwrap()
    };
    let plain = run(None);
    assert!(!plain.translation_updated, "the weak preset takes the rotation-only checks: {}", plain.reason);
    let given = init.translation() + nalgebra::Vector3::new(0.03, -0.02, 0.05);
    let r = run(Some(given));
    assert!(!r.translation_updated);
    let t = r.final_se3.translation();
    assert!((t - given).norm() < 1e-12, "published {t:?}, given {given:?}");
    assert_eq!(r.camera_from_lidar.translation_m, [given.x, given.y, given.z]);
    let turned = r.final_se3.rotation().angle_to(&plain.final_se3.rotation()).to_degrees();
    assert!(turned < 1e-9, "the given translation turned the rotation by {turned}°");
}

/// Bug caught: a window given a translation (PE+SB*'s second window: the first window's) that
/// publishes its start's, 0.3 m off (SB*'s, which no check has seen). The edge vote is a weak
/// judge of translation (here an MI candidate 6.6 cm off beat the exact one at the
/// estimator's rotation, and the spread refused it), so the bound is loose.
#[test]
fn the_vote_holds_translations_to_the_given_one() {
    let source = open_source("synth:kitti-left,seed=5", None).unwrap();
    let reference = source.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let turned = Se3::from_euler_zyx_deg([0.5, -0.3, 0.2], nalgebra::Vector3::new(0.2, -0.1, 0.2));
    let init = turned * reference;
    let frames: Vec<usize> = (0..8).collect();
    let mut depth = DepthSource::simulated("simulated:good", 3).unwrap();
    let opts = CalibrateOptions {
        mi_translation: true,
        given_translation: Some(reference.translation()),
        candidates: dstcalib::stages::TranslationCandidates::held_to_given(),
        ..CalibrateOptions::default()
    };
    let r = calibrate(source.as_ref(), &frames, &init, &mut depth, &opts, |_| {}).unwrap();
    let e = r.error_vs_reference.unwrap();
    assert!(e.e_t_m < 0.1, "published a translation {:.3} m off ({:?}: {})", e.e_t_m, r.verdict, r.reason);
    let from_start = (r.final_se3.translation() - init.translation()).norm();
    assert!(from_start > 0.2, "the start's translation went out ({from_start:.3} m from it)");
}

/// Bug caught: a window whose given translation is 0.35 m off along the optical axis, where the
/// edge score hardly sees a shift, publishing it although its two MI searches agree on a
/// translation near the truth (kitti-right PE+SB*: 0.356 m out where MI had 2.6 cm; here the
/// edge vote refuses candidates 3-4 cm off, 1/20 frames, and the searches land 3.3 cm apart). Without
/// `mi_pair` the same window must publish the given translation: the rule, not the vote, moves it.
/// `mi_rank` (PE+SB*'s first window) must move it too.
#[test]
fn agreeing_mi_searches_move_a_translation_the_edge_vote_cannot_judge() {
    // RUST_LOG=dstcalib=debug shows the candidates, their votes and MI.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_test_writer()
        .try_init();
    let source = open_source("synth:kitti-right,seed=9", None).unwrap();
    let reference = source.frame(0).unwrap().reference.unwrap().camera_from_lidar;
    let turned = Se3::from_euler_zyx_deg([0.3, -0.2, 0.1], nalgebra::Vector3::new(0.02, -0.02, 0.35));
    let init = turned * reference;
    let frames: Vec<usize> = (0..20).collect();
    let run = |candidates: dstcalib::stages::TranslationCandidates| {
        let mut depth = DepthSource::simulated("simulated:good", 3).unwrap();
        let opts = CalibrateOptions {
            mi_translation: true,
            given_translation: Some(init.translation()),
            candidates,
            ..CalibrateOptions::default()
        };
        calibrate(source.as_ref(), &frames, &init, &mut depth, &opts, |_| {}).unwrap()
    };
    let pair = dstcalib::stages::TranslationCandidates::held_to_given();
    let without = run(dstcalib::stages::TranslationCandidates { mi_pair: false, ..pair });
    let e = without.error_vs_reference.unwrap().e_t_m;
    assert!(e > 0.3, "the edge vote alone moved the translation ({e:.3} m off: {})", without.reason);
    let with = run(pair);
    let e = with.error_vs_reference.unwrap().e_t_m;
    assert!(e < 0.08, "published a translation {e:.3} m off ({:?}: {})", with.verdict, with.reason);
    assert!(with.reason.contains("MI searches agree"), "{}", with.reason);
    // PE+SB*'s first window: MI ranks every candidate, the edge vote is not consulted.
    let ranked = run(dstcalib::stages::TranslationCandidates { mi_rank: true, ..Default::default() });
    let e = ranked.error_vs_reference.unwrap().e_t_m;
    assert!(e < 0.08, "MI's ranking published a translation {e:.3} m off ({:?}: {})", ranked.verdict, ranked.reason);
    assert!(ranked.reason.contains("highest window MI"), "{}", ranked.reason);
}

/// A camera facing a blank wall: LiDAR points on one plane, a textureless image, exact depth
/// (so the simulated depth is perfect). Nothing constrains rotation about the wall's normal or
/// translation along it, and the image has no edges. Bug caught: a confident answer where the
/// scene cannot be calibrated.
struct Wall;

impl dstcalib::sources::Source for Wall {
    fn describe(&self) -> String {
        "test:wall".into()
    }
    fn len(&self) -> usize {
        6
    }
    fn frame(&self, index: usize) -> Result<dstcalib::sources::Frame, dstcalib::sources::SourceError> {
        use dstcalib::geometry::PinholeCamera;
        let camera = PinholeCamera::new(320, 160, 200.0, 200.0, 160.0, 80.0);
        // LiDAR frame: x forward, the wall 6 m ahead, points on a grid over it.
        let mut points = Vec::new();
        for i in -60..=60 {
            for j in -15..=15 {
                points.push(dstcalib::PointXYZI::new(6.0, i as f32 * 0.1, j as f32 * 0.1, 0.5));
            }
        }
        let reference = wall_reference();
        let truth = dstcalib::synth::SyntheticTruth {
            width: 320,
            height: 160,
            depth_m: vec![6.0; 320 * 160],
            object_id: vec![1; 320 * 160],
        };
        Ok(dstcalib::sources::Frame {
            index,
            name: format!("wall{index}"),
            points,
            dropped_nonfinite: 0,
            image: image::RgbImage::from_pixel(320, 160, image::Rgb([128, 128, 128])),
            camera,
            reference: Some(dstcalib::sources::Reference {
                camera_from_lidar: reference,
                convention: "test".into(),
                alternatives: vec![],
            }),
            lidar_stamp_ns: None,
            camera_stamp_ns: None,
            synthetic: Some(truth),
        })
    }
}

fn wall_reference() -> Se3 {
    let r = nalgebra::Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
    Se3::from_rt(&r, &nalgebra::Vector3::zeros()).unwrap()
}

#[test]
fn a_blank_wall_is_refused() {
    let init = Se3::from_euler_zyx_deg([1.0, 0.5, -0.5], nalgebra::Vector3::new(0.05, 0.0, 0.0)) * wall_reference();
    let frames: Vec<usize> = (0..6).collect();
    let mut depth = DepthSource::simulated("simulated:ideal", 1).unwrap();
    let r = calibrate(&Wall, &frames, &init, &mut depth, &CalibrateOptions::default(), |_| {}).unwrap();
    eprintln!("wall: {:?}: {}", r.verdict, r.reason);
    assert_ne!(r.verdict, dstcalib::pose::Verdict::Converged, "a blank wall gave a 'converged' result: {}", r.reason);
    assert_eq!(r.verdict, dstcalib::pose::Verdict::DegenerateScene, "{}", r.reason);
    assert!(r.reason.contains("nothing to verify"), "{}", r.reason);
}

/// The learned path on threads (`pe-sb-star`): the module's estimate reaches every frame's
/// window, each window reports both paths and publishes PE+SB*'s, and no window is published
/// as converged while worse than the start. Bugs caught: a learned estimate lost between infer
/// and average (frames_estimated short of the window), a window solved by the estimator alone
/// while saying pe-sb-star, a converged window worse than where the stream began.
#[test]
fn the_learned_stream_holds_both_paths_and_never_publishes_worse() {
    let source = open_source("synth:kitti-left,seed=2", None).unwrap();
    let (reference, init) = perturbed_reference(source.as_ref());
    let frames: Vec<usize> = (0..60).collect();
    let opts = CalibrateOptions::default();
    let cfg =
        PipelineConfig { window_frames: 10, policy: Policy::Lossless, capacity: 2, streaming: true, lockstep: false };
    let depth = DepthSource::simulated("simulated:good", 1).unwrap();
    let sb = dstcalib::sb::SbOptions { iterations: 1, ..Default::default() };
    let learned = dstcalib::pipeline::LearnedPath {
        module: dstcalib::sb::EvalModule::shipped().unwrap(),
        pathway: dstcalib::sb::Pathway::PeSbStar,
        sb,
    };
    let run = run_threads(source.as_ref(), &frames, &init, depth, &opts, &cfg, Some(learned), |_| {}).unwrap();
    let before = dstcalib::metrics::extrinsic_error(&init, &reference);
    assert_eq!(run.reports.len(), 6);
    for (k, r) in run.reports.iter().enumerate() {
        let l = r.learned.as_ref().unwrap_or_else(|| panic!("window {k} has no learned report"));
        assert_eq!((l.frames_estimated, l.frames_refused), (10, 0), "window {k}: {l:?}");
        assert!(["pe", "pe-sb-star"].contains(&l.published.as_str()), "window {k}: {}", l.why);
        assert!(l.sb_star.is_some() && l.disagreement.is_some(), "window {k}: {l:?}");
        assert!(l.sb_ms_per_frame > 0.0, "window {k}: {l:?}");
        let e = r.error_vs_reference.unwrap();
        let sbe = l.sb_star_error_vs_reference.unwrap();
        eprintln!(
            "window {k}: {:?} {:.3}° {:.3} m (SB* {:.3}° {:.3} m) {}; {}",
            r.verdict, e.e_r_deg, e.e_t_m, sbe.e_r_deg, sbe.e_t_m, l.published, l.why
        );
        if r.verdict == dstcalib::pose::Verdict::Converged {
            assert!(
                e.e_r_deg <= before.e_r_deg && e.e_t_m <= before.e_t_m,
                "window {k} converged but worse than the start ({:.3}° / {:.3} m): {:.3}° / {:.3} m",
                before.e_r_deg,
                before.e_t_m,
                e.e_r_deg,
                e.e_t_m
            );
        }
    }
    let last = run.published.last().unwrap();
    let e = dstcalib::metrics::extrinsic_error(&last.estimate, &reference);
    assert!(e.e_r_deg < 0.5, "published {:.3}° from {:.3}°", e.e_r_deg, before.e_r_deg);
    let infer = &run.stages[3];
    assert_eq!((infer.received, infer.failed), (60, 0), "{infer:?}");
}
