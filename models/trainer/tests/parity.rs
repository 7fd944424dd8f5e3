//! The exported ONNX file against the trainer's own forward pass, on tract; a few training
//! steps on a tiny synthetic set.

mod common;

use candle_core::{Device, Tensor};
use dstcalib::calibrate::SensorFrame;
use dstcalib::dataset::{DarAnchor, Dataset, DatasetWriter, Manifest, PairRenderer};
use dstcalib::diffmap::{AugmentConfig, AugmentMode};
use dstcalib::geometry::PinholeCamera;
use dstcalib::nn::{Network, NetworkError};
use dstcalib::sources::open_source;
use dstcalib::PointXYZI;
use dstcalib_trainer::model::{SbConfig, SbNet};
use dstcalib_trainer::train::{load_checkpoint, train, TrainConfig};
use rand::SeedableRng;

fn random_net() -> SbNet {
    common::random_net(3, 20.0, 0.1)
}

/// A difference-map-like input: sparse depths with signed differences.
fn input() -> Vec<f32> {
    let n = 256 * 512;
    let mut x = vec![0f32; 3 * n];
    for i in (0..n).step_by(7) {
        let v = dstcalib::nn::deterministic_input(i + 1)[i];
        x[i] = 0.5 + v;
        if i % 3 == 0 {
            x[n + i] = 2.0 * v;
        } else {
            x[2 * n + i] = v;
        }
    }
    x
}

fn export_to(net: &SbNet, dir: &std::path::Path) -> std::path::PathBuf {
    let path = dir.join("sb.onnx");
    dstcalib_trainer::export::export(net, &common::state(), &path).unwrap();
    path
}

/// tract on the exported file equals candle's forward pass within 1e-4 (catches any layer the
/// export writes differently: strides, padding, the block window, CBAM's reductions, Gemm's
/// transpose, the output scales), and the file carries the runtime's metadata.
#[test]
fn tract_on_the_export_equals_the_trainer_within_1e_4() {
    let dir = tempfile::tempdir().unwrap();
    let net = random_net();
    let path = export_to(&net, dir.path());
    let x = input();
    let (r, t) = net.forward(&Tensor::from_slice(&x, (1, 3, 256, 512), &Device::Cpu).unwrap()).unwrap();
    let want: Vec<f32> =
        [r.flatten_all().unwrap().to_vec1::<f32>().unwrap(), t.flatten_all().unwrap().to_vec1().unwrap()].concat();
    assert!(want.iter().map(|v| v.abs()).fold(0.0, f32::max) > 0.05, "outputs too small to compare: {want:?}");
    let tract = Network::load(&path, &[1, 3, 256, 512]).unwrap();
    let out = tract.run(&[1, 3, 256, 512], &x).unwrap();
    assert_eq!(out.len(), 2);
    assert_eq!(out[0].shape, vec![1, 3]);
    let got: Vec<f32> = [out[0].values.clone(), out[1].values.clone()].concat();
    let diff = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(diff <= 1e-4, "max |candle - tract| = {diff}: {want:?} vs {got:?}");
    let proto =
        <tract_onnx::Onnx as tract_onnx::prelude::Framework<_, _>>::proto_model_for_path(&tract_onnx::onnx(), &path)
            .unwrap();
    let names: Vec<&str> = proto.graph.as_ref().unwrap().initializer.iter().map(|t| t.name.as_str()).collect();
    let unique: std::collections::HashSet<&str> = names.iter().copied().collect();
    assert_eq!(unique.len(), names.len(), "initialisers named twice");
    let meta = dstcalib::nn::onnx_metadata(&path).unwrap();
    for key in ["dstcalib.sb.schema", "dstcalib.sb.virtual_camera", "dstcalib.sb.diffmap", "dstcalib.sb.training"] {
        assert!(meta.iter().any(|(k, _)| k == key), "{key} missing from {meta:?}");
    }
}

/// An input of another size is refused, never reshaped, and a load for a size the network was
/// not built for fails with a message.
#[test]
fn a_wrong_input_shape_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = export_to(&random_net(), dir.path());
    let net = Network::load(&path, &[1, 3, 256, 512]).unwrap();
    let small = vec![0f32; 3 * 128 * 256];
    match net.run(&[1, 3, 128, 256], &small) {
        Err(NetworkError::InputShape { expected, .. }) => assert_eq!(expected, vec![1, 3, 256, 512]),
        other => panic!("expected a shape refusal, got {other:?}"),
    }
    assert!(net.run(&[1, 3, 256, 512], &small).is_err(), "a short buffer with the right shape was run");
    assert!(Network::load(&path, &[1, 3, 128, 256]).is_err());
}

/// 40 steps on 12 pairs of one synthetic frame: the loss falls (catches a sign error in the
/// update, a learning-rate schedule stuck at zero or gradients not reaching the weights), and the
/// checkpoint exports to a file tract runs to the trainer's outputs.
#[test]
fn a_few_steps_lower_the_loss_and_the_checkpoint_exports() {
    let dir = tempfile::tempdir().unwrap();
    let source = open_source("synth:kitti-left,seed=0,frames=1", None).unwrap();
    let f = SensorFrame::load(source.as_ref(), 0).unwrap();
    let reference = f.reference.unwrap();
    let p_c: Vec<PointXYZI> = f
        .points
        .iter()
        .map(|p| {
            let v = reference.transform_point(&nalgebra::Vector3::new(p.x as f64, p.y as f64, p.z as f64));
            PointXYZI::new(v.x as f32, v.y as f32, v.z as f32, p.intensity)
        })
        .collect();
    let vc = PinholeCamera::virtual_camera();
    let augment = AugmentConfig { mode: AugmentMode::LdpLdp, ..Default::default() };
    let data = dir.path().join("data");
    let mut w = DatasetWriter::create(&data, &vc, 8).unwrap();
    let mut renderer = PairRenderer::new(vc, augment, 32);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for k in 0..12 {
        w.push(&renderer.render(&mut rng, &p_c, &p_c, 0, k)).unwrap();
    }
    w.finish(Manifest {
        dstcalib_version: "test".into(),
        source: source.describe(),
        depth: "lidar".into(),
        dar_at: DarAnchor::Reference,
        augment,
        virtual_camera: vc,
        seed: 1,
        frames: vec![0],
        pairs_per_frame: 12,
        points_per_pair: 32,
        q_stride: 1,
        ..Default::default()
    })
    .unwrap();
    let ds = Dataset::open(&data).unwrap();
    let out = dir.path().join("ckpt");
    // With batch normalisation: the checkpoint must carry its running statistics to the export.
    let config = TrainConfig {
        steps: 40,
        batch: 4,
        lr_max: 2e-3,
        checkpoint_every: 20,
        cloud_points: 32,
        net: SbConfig { batch_norm: true, ..Default::default() },
        ..Default::default()
    };
    let state = train(std::slice::from_ref(&ds), None, &out, &config, false, |_, _, _| {}).unwrap();
    let first = state.history.first().unwrap().1;
    let last = state.history.last().unwrap().1;
    assert!(last < 0.8 * first, "loss {first} -> {last}: {:?}", state.history);
    let (state, _vm, net) = load_checkpoint(&out).unwrap();
    assert_eq!(state.step, 40);
    let path = out.join("sb.onnx");
    dstcalib_trainer::export::export(&net, &state, &path).unwrap();
    let x = input();
    let (r, _) = net.forward(&Tensor::from_slice(&x, (1, 3, 256, 512), &Device::Cpu).unwrap()).unwrap();
    let want = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let got = Network::load(&path, &[1, 3, 256, 512]).unwrap().run(&[1, 3, 256, 512], &x).unwrap();
    let diff = want.iter().zip(&got[0].values).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(diff <= 1e-4, "{want:?} vs {:?}", got[0].values);
    // --init: a run started from this checkpoint starts from its weights (catches the
    // initialisation ignored, a fresh seeded network trained instead).
    let tuned = dir.path().join("tuned");
    let config = TrainConfig { steps: 1, lr_max: 1e-12, init_from: Some(out.clone()), ..config };
    train(std::slice::from_ref(&ds), None, &tuned, &config, false, |_, _, _| {}).unwrap();
    let a = candle_core::safetensors::load(out.join("model.safetensors"), &Device::Cpu).unwrap();
    let b = candle_core::safetensors::load(tuned.join("model.safetensors"), &Device::Cpu).unwrap();
    for name in ["stem.weight", "fc.weight", "trans_out.weight"] {
        let d = (&a[name] - &b[name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-6, "{name} differs by {d} after --init");
    }
    let other = TrainConfig { net: SbConfig { hidden: 128, ..config.net }, ..config };
    let err =
        train(std::slice::from_ref(&ds), None, &dir.path().join("other"), &other, false, |_, _, _| {}).unwrap_err();
    assert!(format!("{err:#}").contains("another network"), "{err:#}");
}

/// The exported file also loads and runs in onnxruntime (tools/ort_bench.py, the peer of
/// `dstcalib bench`), to tract's rotation within 1e-4: the export is valid ONNX, not only what
/// tract accepts.
#[test]
fn onnxruntime_runs_the_export_to_the_same_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let path = export_to(&random_net(), dir.path());
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/ort_bench.py");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .args(["--threads", "1", "--runs", "1", "--warmup", "0"])
        .arg(&path)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "onnxruntime refused the export (pip install -r tools/requirements.txt?): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ort: Vec<f32> = report[path.to_str().unwrap()]["output"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let x = dstcalib::nn::deterministic_input(3 * 256 * 512);
    let tract = Network::load(&path, &[1, 3, 256, 512]).unwrap().run(&[1, 3, 256, 512], &x).unwrap();
    assert_eq!(ort.len(), 3);
    let diff = ort.iter().zip(&tract[0].values).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(diff <= 1e-4, "onnxruntime {ort:?} vs tract {:?}", tract[0].values);
}
