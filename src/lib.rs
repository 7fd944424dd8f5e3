//! dstcalib: online, target-free LiDAR-camera extrinsic calibration (DST-Calib).
//!
//! The core (geometry, DAR, difference map, metrics) is pure and does no I/O; readers,
//! models and the command line live at the edges. See ARCHITECTURE.md and METHOD.md in
//! the shared docs for the design and the conventions (`camera_from_lidar`, OpenCV axes).

// The command line lives in the library (the binary is `main` only) so that the fuzz
// targets (`fuzz/`) reach the deploy-file and wire-header entry points it owns.
extern crate self as dstcalib;

pub mod allocator;
pub mod calibrate;
pub mod checkpoint;
#[doc(hidden)]
pub mod cli;
pub mod dar;
pub mod dar_eval;
pub mod dataset;
pub mod depth;
pub mod diffmap;
pub mod extrinsic_file;
pub mod geometry;
pub mod metrics;
pub mod nn;
pub mod overlay;
pub mod pipeline;
pub mod pose;
pub mod sb;
pub mod shipped;
pub mod sources;
pub mod stages;
pub mod synth;
pub mod transport;

pub use ipc_schemas::PointXYZI;

/// Process-wide tuning every dstcalib binary does first: tract's kernel choice for this CPU
/// ([`nn::tune_tract_for_cpu`]) and the allocator's policy ([`allocator::keep_freed_memory`]).
/// Call at the start of `main`, before any thread exists.
pub fn tune_process() {
    nn::tune_tract_for_cpu();
    allocator::keep_freed_memory();
}
