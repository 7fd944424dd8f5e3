//! dstcalib's runtime: the five stage processes over iceoryx2, the supervisor and its deploy
//! files, the status files, `run` (the embedded default), the soak harness and the benchmarks.
//! The method itself (`dstcalib`) does no I/O and starts no process; the command line
//! (`dstcalib-cli`) parses arguments and prints. Every libc call of the runtime is in [`sys`].

pub mod args;
pub mod bench;
pub mod fuzz;
pub mod run;
pub mod soak;
pub mod stage;
pub mod stage_name;
pub mod status;
pub mod status_file;
pub mod supervisor;
pub mod sys;

pub use sys::monotonic_ns;

/// A result was written but not published as converged (exit code 3).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub String);

/// Writes bytes atomically ([`dstcalib::checkpoint::write_atomic`]: temp file beside it, fsync,
/// rename, fsync of the folder), creating the folder first.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> anyhow::Result<()> {
    use anyhow::Context;
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    dstcalib::checkpoint::write_atomic(path, bytes).with_context(|| format!("writing {} atomically", path.display()))
}
