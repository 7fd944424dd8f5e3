//! Errors of the readers. Every message names the file and, where it applies, the line or
//! field and what was expected.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("bad source spec {spec:?}: {detail}")]
    BadSpec { spec: String, detail: String },
    #[error("{}: {detail}", path.display())]
    Io { path: PathBuf, detail: String },
    #[error("{}: {len} bytes is not a whole number of {record}-byte points ({layout}); the file is truncated or not this format", path.display())]
    Truncated { path: PathBuf, len: usize, record: usize, layout: &'static str },
    #[error("{}: line {line} ({key}): {detail}", path.display())]
    CalibLine { path: PathBuf, line: usize, key: String, detail: String },
    #[error("{}: no {key:?} entry; expected a line starting with '{key}:'", path.display())]
    MissingKey { path: PathBuf, key: String },
    #[error("{}: {detail}", path.display())]
    Pcd { path: PathBuf, detail: String },
    #[error("{}: does not decode as an image: {detail}", path.display())]
    Image { path: PathBuf, detail: String },
    #[error("{}: image is {}x{}, but its intrinsics are for {}x{}", path.display(), found.0, found.1, expected.0, expected.1)]
    ImageSize { path: PathBuf, found: (u32, u32), expected: (u32, u32) },
    #[error("{}: {detail}", path.display())]
    Json { path: PathBuf, detail: String },
    #[error("{}: {detail}", path.display())]
    Toml { path: PathBuf, detail: String },
    #[error("{}: intrinsics refused: {source}", path.display())]
    Intrinsics { path: PathBuf, source: crate::geometry::IntrinsicsError },
    #[error("{}: the extrinsic {what} is not a rigid transform: {source}", path.display())]
    Extrinsic { path: PathBuf, what: String, source: crate::geometry::Se3Error },
    #[error("{}: no frames found ({detail})", dir.display())]
    NoFrames { dir: PathBuf, detail: String },
    #[error("frame {index} is out of range: the recording has {len} frames")]
    FrameOutOfRange { index: usize, len: usize },
    #[error("unknown camera {name:?}; this recording has: {}", available.join(", "))]
    UnknownCamera { name: String, available: Vec<String> },
}

impl SourceError {
    pub(crate) fn io(path: &Path, e: &std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), detail: e.to_string() }
    }
}
