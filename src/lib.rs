//! dstcalib: online, target-free LiDAR-camera extrinsic calibration (DST-Calib).
//!
//! The method: geometry, DAR, the difference map, the pose estimator, the learned module,
//! the checks and the verdict, the stages as plain structs, the readers of recordings and the
//! synthetic world. The core (geometry, DAR, difference map, metrics) is pure and does no I/O;
//! readers and models are its edges. No process, signal or shared memory lives here: that is
//! the runtime (`runtime/`). ARCHITECTURE.md at the repository root has the code map.

// No unsafe code in the method, but for two named functions that tune the process for it:
// `allocator::keep_freed_memory` (mallopt) and `nn::clear_upper_vector_state` (vzeroupper).
#![deny(unsafe_code)]

pub mod allocator;
pub mod calibrate;
pub mod checkpoint;
pub mod dar;
pub mod dar_eval;
pub mod dataset;
pub mod depth;
pub mod diffmap;
pub mod extrinsic_file;
pub mod geometry;
pub mod learned;
pub mod metrics;
pub mod nn;
pub mod overlay;
pub mod pipeline;
pub mod pose;
pub mod report;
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
