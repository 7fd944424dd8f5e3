//! dstcalib's trainer: the single-branch evaluation module on candle (CPU), trained on
//! `dstcalib dataset` folders and exported to ONNX for the runtime (tract). Its own crate, so
//! the runtime binary never links candle.

pub mod depthnet;
pub mod export;
pub mod loss;
pub mod model;
pub mod onnx;
pub mod train;
