//! dstcalib's run-time evaluation module (`dstcalib::sb`) on files the trainer exports.

mod common;

use candle_core::{Device, Tensor};
use dstcalib::calibrate::SensorFrame;
use dstcalib::diffmap::difference_map;
use dstcalib::geometry::{project_zbuffer, PinholeCamera, Se3, ZBuffer};
use dstcalib::sb::{EvalModule, SbError, SbTranslation};
use dstcalib::sources::open_source;
use dstcalib_trainer::model::SbNet;
use dstcalib_trainer::onnx::{encode, OnnxBuilder};
use dstcalib_trainer::train::TrainConfig;

fn net() -> SbNet {
    common::random_net(7, 5.0, 0.05)
}

/// A checkpoint state whose one training dataset was rendered with camera depth cloud stride
/// `q_stride` (what the export writes into `dstcalib.sb.camera_cloud`).
fn state_with_q_stride(q_stride: usize) -> dstcalib_trainer::train::CheckpointState {
    let mut state = common::state();
    state.datasets.push(dstcalib_trainer::train::DatasetRef {
        dir: "kd0".into(),
        source: "synth:kitti-left".into(),
        mode: "DoubleSided".into(),
        records: 1,
        hash: "0".into(),
        q_stride,
    });
    state
}

/// A synthetic frame, a camera depth cloud Q (the scan itself in the camera frame at the
/// reference, every other point) and a start off the reference by (1.7°, 0.23 m).
fn frame_and_camera_cloud() -> (SensorFrame, Vec<dstcalib::PointXYZI>, Se3) {
    let source = open_source("synth:kitti-left,seed=3,frames=1", None).unwrap();
    let f = SensorFrame::load(source.as_ref(), 0).unwrap();
    let reference = f.reference.unwrap();
    let q: Vec<_> = f
        .points
        .iter()
        .step_by(2)
        .map(|p| {
            let v = reference.transform_point(&nalgebra::Vector3::new(p.x as f64, p.y as f64, p.z as f64));
            dstcalib::PointXYZI::new(v.x as f32, v.y as f32, v.z as f32, 0.0)
        })
        .collect();
    let at =
        Se3::from_rotation_vector(nalgebra::Vector3::new(0.02, -0.03, 0.01), nalgebra::Vector3::new(0.1, -0.2, 0.05))
            * reference;
    (f, q, at)
}

/// The module renders LDP at T and CDP at identity in the metadata's virtual camera with the
/// metadata's scales, and returns the network's correction as a transform: compared with
/// candle on a difference map built here from the same frame (catches LDP and CDP swapped,
/// the trainer's scales ignored in favour of the defaults, rotation and translation outputs
/// swapped).
#[test]
fn the_runtime_correction_is_the_trainers_output_on_the_rendered_frame() {
    let dir = tempfile::tempdir().unwrap();
    let net = net();
    let path = dir.path().join("sb.onnx");
    dstcalib_trainer::export::export(&net, &common::state(), &path).unwrap();
    let (f, q, at) = frame_and_camera_cloud();
    let mut module = EvalModule::load(&path).unwrap();
    let got = module.correction(&f.points, &q, &at).unwrap();
    let vc = PinholeCamera::virtual_camera();
    let (mut ldp, mut cdp) = (ZBuffer::for_camera(&vc), ZBuffer::for_camera(&vc));
    project_zbuffer(&f.points, &at, &vc, &mut ldp);
    project_zbuffer(&q, &Se3::identity(), &vc, &mut cdp);
    let mut d = vec![0f32; 3 * 256 * 512];
    difference_map(&ldp.depth_m, &cdp.depth_m, &TrainConfig::default().diffmap, &mut d);
    let (r, t) = net.forward(&Tensor::from_slice(&d, (1, 3, 256, 512), &Device::Cpu).unwrap()).unwrap();
    let r: Vec<f32> = r.flatten_all().unwrap().to_vec1().unwrap();
    let t: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    let want = Se3::from_rotation_vector(
        nalgebra::Vector3::new(r[0] as f64, r[1] as f64, r[2] as f64),
        nalgebra::Vector3::new(t[0] as f64, t[1] as f64, t[2] as f64),
    );
    assert!(want.angle_deg() > 0.5 || want.translation().norm() > 0.05, "outputs too small to compare");
    assert!((got.rotation_vector() - want.rotation_vector()).norm() < 1e-4, "{got:?} vs {want:?}");
    assert!((got.translation() - want.translation()).norm() < 1e-4, "{got:?} vs {want:?}");
    // Two iterations compose two corrections: T2 = ΔT(T1) ΔT(T0) T0.
    let t1 = got * at;
    let d1 = module.correction(&f.points, &q, &t1).unwrap();
    let t2 = module.estimate(&f.points, &q, &at, 2, SbTranslation::Every, 0).unwrap();
    assert!((d1 * t1).compose(&t2.inverse()).angle_deg() < 1e-6);
    // Translation in the first round only: the second round's rotation at T1's translation.
    let first = module.estimate(&f.points, &q, &at, 2, SbTranslation::First, 0).unwrap();
    assert!((first.translation() - t1.translation()).norm() < 1e-9, "{first:?} vs {t1:?}");
    assert!(first.rotation().angle_to(&t2.rotation()) < 1e-9, "{first:?} vs {t2:?}");
    // In the last round only: the first round's rotation at the initial translation, then all.
    let r1 = Se3::from_parts(t1.rotation(), at.translation());
    let last = module.estimate(&f.points, &q, &at, 2, SbTranslation::Last, 0).unwrap();
    let want_last = module.correction(&f.points, &q, &r1).unwrap() * r1;
    assert!(want_last.compose(&last.inverse()).angle_deg() < 1e-6);
    assert!((want_last.translation() - last.translation()).norm() < 1e-9);
}

/// A file without the module's metadata (the shared PyDNet depth network) and one with an
/// unknown schema are refused with what to do.
#[test]
fn files_that_are_not_evaluation_modules_are_refused() {
    // The shared models folder beside the data (CI sets DSTCALIB_DATA); skipped without it.
    let data = std::env::var_os("DSTCALIB_DATA").map(std::path::PathBuf::from);
    if let Some(pydnet) = data.map(|d| d.join("../models/mobile_pydnet_kitti.onnx")).filter(|p| p.exists()) {
        let e = EvalModule::load(&pydnet).err().unwrap().to_string();
        assert!(e.contains("dstcalib.sb.schema") && e.contains("not an evaluation module"), "{e}");
    }
    let dir = tempfile::tempdir().unwrap();
    let mut g = OnnxBuilder::new(1);
    net().export(&mut g).unwrap();
    let meta = vec![("dstcalib.sb.schema".to_string(), "2".to_string())];
    let path = dir.path().join("future.onnx");
    std::fs::write(&path, encode(&g.finish(&[1, 3, 256, 512], &meta, ""))).unwrap();
    match EvalModule::load(&path) {
        Err(SbError::Metadata { why, .. }) => {
            assert!(why.contains("schema 2") && why.contains("export the model again"), "{why}")
        }
        other => panic!("expected a metadata refusal, got {:?}", other.err()),
    }
}

/// The exported module names the stride of the camera depth cloud its training pairs were
/// rendered from, and the runtime builds Q that way (bug caught: a model trained on a dense Q
/// fed a stride-2 one, with two thirds of its CDP pixels empty); a stride out of range is
/// refused with the key named.
#[test]
fn the_camera_cloud_stride_travels_with_the_model() {
    let dir = tempfile::tempdir().unwrap();
    let net = net();
    for stride in [1, 3] {
        let path = dir.path().join(format!("sb{stride}.onnx"));
        dstcalib_trainer::export::export(&net, &state_with_q_stride(stride), &path).unwrap();
        assert_eq!(EvalModule::load(&path).unwrap().camera_cloud.q_stride, stride);
    }
    let mut g = OnnxBuilder::new(1);
    net.export(&mut g).unwrap();
    let meta = vec![
        ("dstcalib.sb.schema".to_string(), "1".to_string()),
        ("dstcalib.sb.virtual_camera".to_string(), serde_json::to_string(&PinholeCamera::virtual_camera()).unwrap()),
        ("dstcalib.sb.diffmap".to_string(), serde_json::to_string(&TrainConfig::default().diffmap).unwrap()),
        ("dstcalib.sb.camera_cloud".to_string(), r#"{"q_stride":0,"max_depth_m":80.0}"#.to_string()),
    ];
    let path = dir.path().join("bad.onnx");
    std::fs::write(&path, encode(&g.finish(&[1, 3, 256, 512], &meta, ""))).unwrap();
    match EvalModule::load(&path) {
        Err(SbError::Metadata { why, .. }) => assert!(why.contains("dstcalib.sb.camera_cloud"), "{why}"),
        other => panic!("expected a metadata refusal, got {:?}", other.err()),
    }
}

/// The module dstcalib ships loads from inside the binary and reads its own metadata
/// (bug caught: a shipped file the runtime cannot take, found only on a user's machine).
#[test]
fn the_shipped_module_loads() {
    let m = EvalModule::shipped().unwrap();
    assert_eq!((m.virtual_camera.width, m.virtual_camera.height), (512, 256));
    assert!(m.camera_cloud.q_stride >= 1);
    assert!(m.path.display().to_string().starts_with("shipped:"));
}

/// The multi-rig modules beside the shipped one (`models/sb_multi_double.onnx`,
/// `models/sb_multi_start.onnx` and `models/sb_scenes_start.onnx`, `--sb-model`) load, take
/// the shipped module's input, and correct a rotation error on the run-time path (bugs caught:
/// a committed model file the runtime cannot read, or one that does not help, found only by the
/// user who needs it).
#[test]
fn the_multi_rig_modules_load_and_answer() {
    for file in ["sb_multi_double.onnx", "sb_multi_start.onnx", "sb_scenes_start.onnx"] {
        a_committed_module_corrects_an_unseen_window(file);
    }
}

fn a_committed_module_corrects_an_unseen_window(file: &str) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(file);
    let mut m = EvalModule::load(&path).unwrap();
    let shipped = EvalModule::shipped().unwrap();
    assert_eq!(
        (m.virtual_camera.width, m.virtual_camera.height),
        (shipped.virtual_camera.width, shipped.virtual_camera.height)
    );
    assert_eq!(m.camera_cloud.q_stride, dstcalib::dataset::DEFAULT_Q_STRIDE);
    // The run-time path (camera depth simulated, refined by DAR at the start, Q as trained), a
    // window of a world never in training, ~2° off in rotation: SB* must bring it closer.
    let source = open_source("synth:kitti-left,seed=7,frames=6", None).unwrap();
    let reference = SensorFrame::load(source.as_ref(), 0).unwrap().reference.unwrap();
    let at =
        Se3::from_rotation_vector(nalgebra::Vector3::new(0.02, -0.03, 0.01), nalgebra::Vector3::zeros()) * reference;
    let mut depth = dstcalib::depth::DepthSource::simulated("simulated:good", 0).unwrap();
    let sb = dstcalib::sb::SbOptions::default();
    let r =
        dstcalib::learned::calibrate_sb(source.as_ref(), &[0, 1, 2, 3, 4, 5], &at, &mut depth, &mut m, &sb).unwrap();
    let before = at.compose(&reference.inverse()).angle_deg();
    let after = r.estimate.compose(&reference.inverse()).angle_deg();
    assert!(after < 0.7 * before, "{file}: {before:.3}° -> {after:.3}°");
}

/// With a refiner (`--sb-refiner`, a cascade) SB's first round is the first module's and every
/// later round, and SB*'s self-consistency score, the refiner's; moving the virtual camera moves
/// both (bugs caught: the refiner never called, called for the first round too, or left at the
/// identity virtual camera while the first module moves). A refiner that reads another camera
/// depth cloud is refused.
#[test]
fn a_refiner_runs_the_rounds_after_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let (coarse_path, fine_path) = (dir.path().join("coarse.onnx"), dir.path().join("fine.onnx"));
    dstcalib_trainer::export::export(&net(), &common::state(), &coarse_path).unwrap();
    dstcalib_trainer::export::export(&common::random_net(8, 5.0, 0.05), &common::state(), &fine_path).unwrap();
    let (f, q, at) = frame_and_camera_cloud();
    let (mut coarse, mut fine) = (EvalModule::load(&coarse_path).unwrap(), EvalModule::load(&fine_path).unwrap());
    let mut cascade =
        EvalModule::load(&coarse_path).unwrap().with_refiner(EvalModule::load(&fine_path).unwrap()).unwrap();
    assert_eq!(cascade.refiner_path(), Some(fine_path.as_path()));
    let near = |a: &Se3, b: &Se3| {
        a.compose(&b.inverse()).angle_deg() < 1e-6 && (a.translation() - b.translation()).norm() < 1e-6
    };
    let t1 = coarse.correction(&f.points, &q, &at).unwrap() * at;
    assert!(!near(&(fine.correction(&f.points, &q, &at).unwrap() * at), &t1), "the two nets answer alike");
    assert!(near(&cascade.estimate(&f.points, &q, &at, 1, SbTranslation::Every, 0).unwrap(), &t1));
    let t2 = fine.correction(&f.points, &q, &t1).unwrap() * t1;
    let t3 = fine.correction(&f.points, &q, &t2).unwrap() * t2;
    assert!(near(&cascade.estimate(&f.points, &q, &at, 3, SbTranslation::Every, 0).unwrap(), &t3));
    // A later pass of one round is the refiner's too (bug caught: `--sb-passes 3
    // --sb-iterations 1` never running the refiner).
    let pass1 = cascade.estimate(&f.points, &q, &t1, 1, SbTranslation::Every, 1).unwrap();
    assert!(near(&pass1, &t2));
    let score = cascade.self_consistency(&f.points, &q, &t2).unwrap();
    assert!((score - fine.self_consistency(&f.points, &q, &t2).unwrap()).abs() < 1e-9);
    // The virtual camera moved: both modules render from it.
    let v = Se3::from_rotation_vector(nalgebra::Vector3::new(0.0, 0.03, 0.0), nalgebra::Vector3::new(0.2, 0.0, 0.0));
    cascade.set_virtual_from_camera(v);
    coarse.set_virtual_from_camera(v);
    fine.set_virtual_from_camera(v);
    let t1 = coarse.correction(&f.points, &q, &at).unwrap() * at;
    let t2 = fine.correction(&f.points, &q, &t1).unwrap() * t1;
    assert!(near(&cascade.estimate(&f.points, &q, &at, 2, SbTranslation::Every, 0).unwrap(), &t2));
    // Another camera depth cloud: refused, naming the file.
    let odd = dir.path().join("stride3.onnx");
    dstcalib_trainer::export::export(&common::random_net(8, 5.0, 0.05), &state_with_q_stride(3), &odd).unwrap();
    let stride1 = EvalModule::load(&coarse_path).unwrap();
    assert_ne!(stride1.camera_cloud.q_stride, 3, "the default state's stride must differ from the odd one");
    match stride1.with_refiner(EvalModule::load(&odd).unwrap()) {
        Err(SbError::Metadata { path, why }) => {
            assert_eq!(path, odd);
            assert!(why.contains("camera depth cloud"), "{why}");
        }
        Ok(_) => panic!("a refiner with another camera depth cloud was accepted"),
        Err(e) => panic!("expected a metadata refusal, got {e}"),
    }
}

/// The committed refiner (`models/sb_fine_double.onnx`, `--sb-refiner`) pairs with the
/// multi-rig module (same camera depth cloud) and, as SB's later rounds, brings a translation
/// error down that the multi-rig module alone leaves (bugs caught: a committed refiner the
/// runtime refuses beside the module it was fine-tuned from, or one that does not help).
#[test]
fn the_committed_cascade_loads_and_corrects_translation() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let load = |name: &str| EvalModule::load(&dir.join(name)).unwrap();
    let mut cascade = load("sb_multi_double.onnx").with_refiner(load("sb_fine_double.onnx")).unwrap();
    let mut alone = load("sb_multi_double.onnx");
    let source = open_source("synth:kitti-left,seed=7,frames=6", None).unwrap();
    let reference = SensorFrame::load(source.as_ref(), 0).unwrap().reference.unwrap();
    let at =
        Se3::from_rotation_vector(nalgebra::Vector3::new(0.01, -0.015, 0.005), nalgebra::Vector3::new(0.3, -0.1, 0.1))
            * reference;
    let sb = dstcalib::sb::SbOptions::default();
    let run = |m: &mut EvalModule| {
        let mut depth = dstcalib::depth::DepthSource::simulated("simulated:good", 0).unwrap();
        let r = dstcalib::learned::calibrate_sb(source.as_ref(), &[0, 1, 2, 3, 4, 5], &at, &mut depth, m, &sb).unwrap();
        dstcalib::metrics::extrinsic_error(&r.estimate, &reference)
    };
    let (c, a) = (run(&mut cascade), run(&mut alone));
    let start = dstcalib::metrics::extrinsic_error(&at, &reference);
    assert!(c.e_t_m < 0.8 * start.e_t_m, "cascade {:.3} m from {:.3} m", c.e_t_m, start.e_t_m);
    assert!(c.e_r_deg < start.e_r_deg, "cascade {:.3}° from {:.3}°", c.e_r_deg, start.e_r_deg);
    assert!(c.e_t_m < a.e_t_m, "cascade {:.3} m, the multi-rig module alone {:.3} m", c.e_t_m, a.e_t_m);
    eprintln!(
        "start {:.3}° / {:.3} m; multi-rig alone {:.3}° / {:.3} m; cascade {:.3}° / {:.3} m",
        start.e_r_deg, start.e_t_m, a.e_r_deg, a.e_t_m, c.e_r_deg, c.e_t_m
    );
}

/// `passes: 2` is SB* run again from the first pass's result, the camera depth refined there
/// anew: the same as two calls chained by hand (bugs caught: a second pass that restarts from
/// the user's start, or that keeps the first pass's camera depth clouds).
#[test]
fn a_second_pass_starts_from_the_first_passs_result() {
    let mut m = EvalModule::shipped().unwrap();
    let source = open_source("synth:kitti-left,seed=7,frames=3", None).unwrap();
    let reference = SensorFrame::load(source.as_ref(), 0).unwrap().reference.unwrap();
    let at =
        Se3::from_rotation_vector(nalgebra::Vector3::new(0.02, -0.01, 0.01), nalgebra::Vector3::new(0.1, -0.05, 0.1))
            * reference;
    let frames = [0, 1, 2];
    let depth = || dstcalib::depth::DepthSource::simulated("simulated:good", 0).unwrap();
    let one = dstcalib::sb::SbOptions { passes: 1, ..Default::default() };
    let mut d = depth();
    let first = dstcalib::learned::calibrate_sb(source.as_ref(), &frames, &at, &mut d, &mut m, &one).unwrap();
    let chained =
        dstcalib::learned::calibrate_sb(source.as_ref(), &frames, &first.estimate, &mut d, &mut m, &one).unwrap();
    let two = dstcalib::sb::SbOptions { passes: 2, ..one };
    let r = dstcalib::learned::calibrate_sb(source.as_ref(), &frames, &at, &mut depth(), &mut m, &two).unwrap();
    let gap = (r.estimate.to_matrix4() - chained.estimate.to_matrix4()).abs().max();
    assert!(gap < 1e-9, "two passes differ from two chained calls by {gap}");
    assert!(
        (r.estimate.to_matrix4() - first.estimate.to_matrix4()).abs().max() > 1e-6,
        "the second pass moved nothing"
    );
    assert_eq!(r.per_frame.len(), frames.len());
}
