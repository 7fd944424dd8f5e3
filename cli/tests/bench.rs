//! Issue 8: the generated Depth Anything V2 Small architecture runs in the depth stage with its
//! model card, the SB architecture loads and refuses a wrong shape, and `dstcalib bench`
//! writes every figure the issue names with tract and onnxruntime agreeing on the outputs.
//! Needs Python 3 with onnx, onnxruntime and numpy (`.ci/run` installs them).

#[path = "../../tests/common/mod.rs"]
mod common;

use common::{data_dir, pydnet};
use dstcalib::depth::{DepthModel, DepthSource, ModelCard};
use dstcalib::nn::{deterministic_input, Network, NetworkError};
use dstcalib::stages::{rgb_view, DepthInput, DepthStage, Stage};
use std::path::{Path, PathBuf};
use std::process::Command;

fn generate(what: &str, dir: &Path) -> PathBuf {
    let script = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).join("tools/onnx_models.py");
    let out = Command::new("python3").arg(&script).arg(what).arg("--out").arg(dir).output().expect("python3");
    assert!(
        out.status.success(),
        "{} {what} failed (pip install onnx numpy): {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    PathBuf::from(String::from_utf8(out.stdout).unwrap().trim())
}

/// Catches: a generated file tract cannot load, a card that does not match the file, the
/// depth stage assuming PyDNet's size or output layout.
#[test]
fn generated_depth_anything_small_runs_in_the_depth_stage() {
    let dir = tempfile::tempdir().unwrap();
    let onnx = generate("dav2s", dir.path());
    let (card, card_path) = ModelCard::find_beside(&onnx).unwrap();
    assert_eq!(card_path, dir.path().join("dav2s_random_266x882.card.toml"));
    assert_eq!((card.input.width, card.input.height), (882, 266));
    assert_eq!(card.input.mean, [0.485, 0.456, 0.406]);
    let model = DepthModel::load(&onnx, card).unwrap();
    assert_eq!(model.input_shape(), &[1, 3, 266, 882]);
    let src = dstcalib::sources::open_source("synth:kitti-left,frames=1", None).unwrap();
    let f = dstcalib::calibrate::SensorFrame::load(src.as_ref(), 0).unwrap();
    let mut stage = DepthStage::new(DepthSource::Model(Box::new(model)));
    let rel = stage.process(DepthInput { seq: 0, index: 0, image: rgb_view(&f.image), truth: None }).unwrap().unwrap();
    assert_eq!((rel.width, rel.height), (f.camera.width, f.camera.height));
    assert_eq!(rel.values.len(), (f.camera.width * f.camera.height) as usize);
    assert!(rel.values.iter().all(|v| (0.0..=1.0).contains(v)));
}

/// Catches: SB's two heads lost in export, a wrong shape silently resized.
#[test]
fn generated_sb_network_has_two_heads_and_refuses_other_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let onnx = generate("sb", dir.path());
    let net = Network::load(&onnx, &[1, 3, 256, 512]).unwrap();
    let x = deterministic_input(3 * 256 * 512);
    let out = net.run(&[1, 3, 256, 512], &x).unwrap();
    assert_eq!(out.len(), 2);
    assert_eq!(out[0].shape, [1, 3]);
    assert_eq!(out[1].shape, [1, 3]);
    assert!(out.iter().all(|o| o.values.iter().all(|v| v.is_finite())));
    match net.run(&[1, 3, 128, 512], &x[..3 * 128 * 512]) {
        Err(NetworkError::InputShape { expected, .. }) => assert_eq!(expected, [1, 3, 256, 512]),
        other => panic!("expected a shape refusal, got {other:?}"),
    }
}

/// Catches: a figure the issue names missing from the JSON, tract and onnxruntime disagreeing
/// on a network's output (a wrong input convention on either side), a ratio computed upside down.
#[test]
fn bench_writes_every_figure_and_the_peers_agree() {
    let Some(d) = data_dir("bench_writes_every_figure_and_the_peers_agree") else { return };
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let out = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["bench", "--runs", "2", "--frames", "3", "--e2e-seconds", "20", "--ipc-samples", "30"])
        .arg("--pydnet")
        .arg(pydnet(&d))
        .arg("--models-dir")
        .arg(dir.path().join("models"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for k in [
        "depth_pydnet_ms",
        "depth_pydnet_ort_ms",
        "depth_default_ms",
        "depth_default_ort_ms",
        "depth_dav2s_ms",
        "depth_dav2s_ort_ms",
        "matmul_512_ms",
        "matmul_512_ort_ms",
        "sb_ms",
        "sb_ort_ms",
        "dar_ms",
        "diffmap_ms",
        "pe_update_ms",
        "averaging_ms",
        "non_depth_total_ms",
        "end_to_end_ms",
        "e2e_ingest_hz",
        "ipc",
        "socket",
    ] {
        assert!(v.get(k).is_some(), "no {k} in {v:#}");
    }
    for net in ["matmul_512", "depth_pydnet", "depth_dav2s", "depth_default", "sb"] {
        let t = v[format!("{net}_ms")].as_f64().unwrap();
        let o = v[format!("{net}_ort_ms")].as_f64().unwrap();
        let r = v[format!("{net}_tract_over_ort")].as_f64().unwrap();
        assert!(t > 0.0 && o > 0.0 && (r - t / o).abs() < 1e-9 * r, "{net}: {t} {o} {r}");
        let (tf, of) = (v[format!("{net}_min_ms")].as_f64().unwrap(), v[format!("{net}_ort_min_ms")].as_f64().unwrap());
        let rf = v[format!("{net}_tract_over_ort_fastest")].as_f64().unwrap();
        assert!(tf > 0.0 && tf <= t && of > 0.0 && (rf - tf / of).abs() < 1e-9 * rf, "{net} fastest: {tf} {of} {rf}");
        let diff = v[format!("{net}_output_rel_diff")].as_f64().unwrap();
        assert!(diff < 1e-3, "{net}: tract and onnxruntime outputs differ by {diff} (relative)");
    }
    assert!(v["end_to_end_ms"].as_f64().unwrap() > 0.0);
    assert!(v["ipc"]["8MB"]["p50_us"].as_f64().unwrap() > 0.0);
}
