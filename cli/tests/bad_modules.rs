//! A learned module the stream cannot use is refused when the pipeline starts, with the file
//! and the fix named, before any stage runs: a missing file, a file that is not ONNX, a network
//! that is not an evaluation module, another metadata schema, metadata whose input shape the
//! network does not take, and a virtual camera the source's camera cannot fill. Bug caught: a
//! bad module found only by the infer stage, in a restart loop, or a stream that quietly runs
//! without the module it was told to use.

use std::path::Path;
use std::process::Command;

const SHIPPED_MODULE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/sb_kitti_double.onnx");
const DEPTH_NETWORK: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/depth_synth.onnx");

/// The shipped module with its metadata edited by `edit` (Python: `p` is one metadata entry,
/// `json` imported), written to `dst`. The onnx package comes from tools/requirements.txt.
fn edited_module(dst: &Path, edit: &str) {
    let script = format!(
        "import json, onnx\nm = onnx.load({SHIPPED_MODULE:?})\nfor p in m.metadata_props:\n    {edit}\nonnx.save(m, {:?})\n",
        dst.display().to_string()
    );
    let o = Command::new("python3").arg("-c").arg(&script).output().expect("python3");
    assert!(
        o.status.success(),
        "editing the module failed (pip install -r tools/requirements.txt): {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `dstcalib run --sb-model module`: must fail at start, saying each of `expect`.
fn refused(module: &Path, expect: &[&str]) {
    let out = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["run", "--duration", "30", "--sb-model"])
        .arg(module)
        .arg("--out")
        .arg(out.path().join("run"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{}: {err}", module.display());
    for e in expect {
        assert!(err.contains(e), "{}: expected {e:?} in: {err}", module.display());
    }
    assert!(err.contains(&module.display().to_string()), "the file is not named: {err}");
    assert!(!out.path().join("run/status").exists(), "stages were started for a refused module");
}

#[test]
fn bad_learned_modules_are_refused_at_start_with_the_file_and_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    refused(&d.join("missing.onnx"), &["no such file", "exported by models/trainer"]);
    std::fs::write(d.join("garbage.onnx"), b"this is not an ONNX file, only text".repeat(4)).unwrap();
    refused(&d.join("garbage.onnx"), &["refused", "--pathway pe"]);
    refused(Path::new(DEPTH_NETWORK), &["not an evaluation module", "--pathway pe"]);
    edited_module(&d.join("schema2.onnx"), "if p.key == 'dstcalib.sb.schema': p.value = '2'");
    refused(&d.join("schema2.onnx"), &["metadata schema 2, this dstcalib reads 1", "export the model again"]);
    edited_module(
        &d.join("shape.onnx"),
        "if p.key == 'dstcalib.sb.virtual_camera': v = json.loads(p.value); v.update(width=300, cx=150.0); p.value = json.dumps(v)",
    );
    refused(&d.join("shape.onnx"), &["does not take the 1x3x256x300 input", "export the model again"]);
    edited_module(
        &d.join("wide.onnx"),
        "if p.key == 'dstcalib.sb.virtual_camera': v = json.loads(p.value); v.update(fx=200.0, fy=200.0); p.value = json.dumps(v)",
    );
    refused(&d.join("wide.onnx"), &["sees beyond this camera", "--pathway pe"]);
}
