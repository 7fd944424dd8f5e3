//! The trained network as an ONNX file with the metadata dstcalib's runtime reads.

use crate::model::SbNet;
use crate::onnx::{encode, OnnxBuilder};
use crate::train::CheckpointState;
use anyhow::{Context, Result};
use std::path::Path;

/// Metadata keys (`dstcalib.sb.*`) of an exported evaluation module: the runtime's, so that the
/// two cannot drift.
pub use dstcalib::sb::meta::{
    META_CAMERA_CLOUD, META_DATASETS, META_DIFFMAP, META_OUTPUT, META_SCHEMA, META_TRAINING, META_VIRTUAL_CAMERA,
};

/// The ONNX bytes of `net` for a batch of one, with `state`'s metadata.
pub fn onnx_bytes(net: &SbNet, state: &CheckpointState) -> Result<Vec<u8>> {
    let mut g = OnnxBuilder::new(1);
    net.export(&mut g)?;
    let c = &net.config;
    let meta = vec![
        (META_SCHEMA.to_string(), dstcalib::sb::SB_SCHEMA.to_string()),
        (META_VIRTUAL_CAMERA.to_string(), serde_json::to_string(&state.virtual_camera)?),
        (META_DIFFMAP.to_string(), serde_json::to_string(&state.config.diffmap)?),
        (
            META_OUTPUT.to_string(),
            "rotation [1,3] axis-angle rad, translation [1,3] m: the correction dT with dT * T_lidar = T_cam \
             (LDP rendered at T_init * P, CDP from Q at identity; T* = dT * T_init)"
                .to_string(),
        ),
        (
            META_TRAINING.to_string(),
            serde_json::to_string(&serde_json::json!({
                "config": state.config,
                "steps_done": state.step,
                "seconds": state.seconds,
                "macs": net.macs(),
                "validation": state.validation,
            }))?,
        ),
        (META_DATASETS.to_string(), serde_json::to_string(&state.datasets)?),
        (
            META_CAMERA_CLOUD.to_string(),
            serde_json::to_string(&dstcalib::dataset::camera_cloud_config(
                state.datasets.first().map_or(dstcalib::dataset::LEGACY_Q_STRIDE, |d| d.q_stride),
            ))?,
        ),
    ];
    let doc = "dstcalib single-branch evaluation module (DST-Calib, METHOD section 6): difference map \
               (L, [d]+, [d]-) in the virtual camera -> extrinsic correction";
    Ok(encode(&g.finish(&[1, 3, c.height, c.width], &meta, doc)))
}

pub fn export(net: &SbNet, state: &CheckpointState, path: &Path) -> Result<()> {
    let bytes = onnx_bytes(net, state)?;
    dstcalib::checkpoint::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}
