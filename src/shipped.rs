//! The models dstcalib ships (`models/`, trained by `models/trainer` on the synthetic world),
//! inside the binary so a fresh machine runs the default pipeline with no file to find. Their
//! model cards and the commands that reproduce them are in `models/README.md`.

/// The single-branch evaluation module: the default of the learned pathways (`--sb-model`
/// overrides it). Trained double-sided on synthetic kitti-left worlds.
pub const SB_ONNX: &[u8] = include_bytes!("../models/sb_kitti_double.onnx");
/// How messages name it.
pub const SB_NAME: &str = "shipped:sb_kitti_double.onnx";

/// The synthetic world's monocular depth network (RGB -> relative disparity, 320x96): the
/// default depth on `synth:` sources (`--depth-model` or `--depth simulated[:PRESET]`
/// override it). Trained on renders of every synthetic rig preset, never on real images.
pub const DEPTH_ONNX: &[u8] = include_bytes!("../models/depth_synth.onnx");
/// Its model card (the input and output contract the depth stage reads).
pub const DEPTH_CARD: &str = include_str!("../models/depth_synth.card.toml");
pub const DEPTH_NAME: &str = "shipped:depth_synth.onnx";
