//! The averaging stage's checkpoint: what it must not forget across a restart (the current
//! estimate, the last converged one, the translation awaiting confirmation, the window
//! count). Written atomically (temporary file, fsync, rename, fsync of the folder) after
//! every window; read at start. A checkpoint that does not parse, fails its checksum, comes
//! from another rig or another format version, or holds a non-finite pose is reported and
//! set aside (renamed `*.corrupt-<unix seconds>`), never trusted and never fatal.

use crate::geometry::Se3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const CHECKPOINT_FORMAT: &str = "dstcalib-average-checkpoint";
pub const CHECKPOINT_VERSION: u32 = 1;

/// A pose as stored: rotation quaternion (w, x, y, z) and translation in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StoredPose {
    pub quaternion_wxyz: [f64; 4],
    pub translation_m: [f64; 3],
}

impl StoredPose {
    pub fn of(t: &Se3) -> Self {
        let v = t.translation();
        Self { quaternion_wxyz: t.quaternion_wxyz(), translation_m: [v.x, v.y, v.z] }
    }

    pub fn se3(&self) -> Se3 {
        Se3::from_quaternion_wxyz(self.quaternion_wxyz, nalgebra::Vector3::from(self.translation_m))
    }

    fn check(&self, what: &str) -> Result<(), String> {
        let q = self.quaternion_wxyz;
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(n.is_finite() && (n - 1.0).abs() <= 1e-6) {
            return Err(format!("{what}: quaternion {q:?} is not a finite unit quaternion"));
        }
        let max = ipc_schemas::MAX_EXTRINSIC_TRANSLATION_M;
        if self.translation_m.iter().any(|v| !v.is_finite() || v.abs() > max) {
            return Err(format!("{what}: translation {:?} m is not finite or beyond {max} m", self.translation_m));
        }
        Ok(())
    }
}

/// The state of the averaging stage after a window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AverageCheckpoint {
    pub format: String,
    pub version: u32,
    /// The rig (pipeline) it belongs to: another rig's checkpoint is set aside.
    pub rig: String,
    /// Windows published so far (the next one is `windows + 1`).
    pub windows: u64,
    /// The estimate the next window starts from.
    pub current: StoredPose,
    pub last_converged: Option<StoredPose>,
    /// The converged windows the published estimate is the mean of (newest last).
    #[serde(default)]
    pub recent_converged: Vec<StoredPose>,
    /// The last published estimate's stamp (monotonic ns), so a republished one is known.
    pub published_stamp_ns: i64,
    pub translation_candidate: Option<[f64; 3]>,
    /// The last windows' MI translations (oldest first), the stream's translation consensus.
    /// Left out when empty, so a checkpoint without it reads (and checksums) as before.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mi_translations: Vec<[f64; 3]>,
    /// FNV-1a 64 of this record serialised with `checksum` empty, as 16 hex digits.
    pub checksum: String,
}

/// Why a checkpoint was not used.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("the checkpoint {path} is unreadable ({detail}); it was set aside as {aside}, starting from --init")]
    Corrupt { path: PathBuf, detail: String, aside: String },
    #[error("cannot write the checkpoint {path}: {detail}")]
    Write { path: PathBuf, detail: String },
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

impl AverageCheckpoint {
    pub fn new(rig: &str, windows: u64, current: &Se3, last_converged: Option<&Se3>, stamp_ns: i64) -> Self {
        Self {
            format: CHECKPOINT_FORMAT.into(),
            version: CHECKPOINT_VERSION,
            rig: rig.into(),
            windows,
            current: StoredPose::of(current),
            last_converged: last_converged.map(StoredPose::of),
            recent_converged: Vec::new(),
            published_stamp_ns: stamp_ns,
            translation_candidate: None,
            mi_translations: Vec::new(),
            checksum: String::new(),
        }
    }

    fn digest(&self) -> String {
        let body = Self { checksum: String::new(), ..self.clone() };
        format!("{:016x}", fnv1a64(serde_json::to_string(&body).unwrap_or_default().as_bytes()))
    }

    /// The checkpoint as its file's text (checksummed).
    pub fn to_text(&self) -> String {
        let c = Self { checksum: self.digest(), ..self.clone() };
        serde_json::to_string_pretty(&c).unwrap_or_default() + "\n"
    }

    /// Parses and checks a checkpoint file's text for `rig`.
    pub fn parse(text: &str, rig: &str) -> Result<Self, String> {
        let c: Self = serde_json::from_str(text).map_err(|e| format!("not a checkpoint: {e}"))?;
        if c.format != CHECKPOINT_FORMAT {
            return Err(format!("format {:?}, expected {CHECKPOINT_FORMAT:?}", c.format));
        }
        if c.version != CHECKPOINT_VERSION {
            return Err(format!(
                "format version {}, this build reads {CHECKPOINT_VERSION} (written by another dstcalib release)",
                c.version
            ));
        }
        if c.checksum != c.digest() {
            return Err(format!(
                "checksum {} does not match its contents ({}): the file was altered",
                c.checksum,
                c.digest()
            ));
        }
        if c.rig != rig {
            return Err(format!("it belongs to the rig {:?}, this pipeline is {rig:?}", c.rig));
        }
        c.current.check("current")?;
        if let Some(p) = &c.last_converged {
            p.check("last_converged")?;
        }
        for p in &c.recent_converged {
            p.check("recent_converged")?;
        }
        if c.translation_candidate.is_some_and(|t| t.iter().any(|v| !v.is_finite())) {
            return Err("translation_candidate is not finite".into());
        }
        if c.mi_translations.iter().flatten().any(|v| !v.is_finite()) {
            return Err("mi_translations holds a value that is not finite".into());
        }
        Ok(c)
    }

    /// Writes the checkpoint atomically: a reader (or a crash at any moment) sees the old
    /// file or the new one, never a part.
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let err = |e: std::io::Error| CheckpointError::Write { path: path.to_path_buf(), detail: e.to_string() };
        write_atomic(path, self.to_text().as_bytes()).map_err(err)
    }

    /// Reads the checkpoint at `path` for `rig`: Ok(None) when there is none; a bad one is
    /// renamed aside and reported.
    pub fn load(path: &Path, rig: &str) -> Result<Option<Self>, CheckpointError> {
        let text = match std::fs::read(path) {
            Ok(b) => String::from_utf8(b).map_err(|_| "not UTF-8 text".to_string()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => Err(e.to_string()),
        };
        match text.and_then(|t| Self::parse(&t, rig)) {
            Ok(c) => Ok(Some(c)),
            Err(detail) => {
                let aside = set_aside(path);
                Err(CheckpointError::Corrupt { path: path.to_path_buf(), detail, aside })
            }
        }
    }
}

/// Renames a bad checkpoint out of the way (kept for a post-mortem); says where it went.
fn set_aside(path: &Path) -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let mut name = path.as_os_str().to_owned();
    name.push(format!(".corrupt-{secs}"));
    let aside = PathBuf::from(name);
    match std::fs::rename(path, &aside) {
        Ok(()) => aside.display().to_string(),
        Err(e) => format!("(not renamed: {e})"),
    }
}

/// Temporary file beside `path`, fsync, rename over `path`, fsync of the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp)?;
    let r = f.write_all(bytes).and_then(|()| f.sync_all());
    drop(f);
    if let Err(e) = r.and_then(|()| std::fs::rename(&tmp, path)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    // The rename itself survives a power cut only once the folder is synced.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> AverageCheckpoint {
        let t =
            Se3::from_rotation_vector(nalgebra::Vector3::new(0.01, -0.02, 0.03), nalgebra::Vector3::new(0.1, 0.2, 0.3));
        let mut c = AverageCheckpoint::new("truck-front", 7, &t, Some(&t), 123);
        c.translation_candidate = Some([0.1, 0.2, 0.31]);
        c.mi_translations = vec![[0.05, -0.08, -0.27], [0.06, -0.07, -0.28]];
        c
    }

    #[test]
    fn a_checkpoint_round_trips_exactly() {
        let c = sample();
        let back = AverageCheckpoint::parse(&c.to_text(), "truck-front").unwrap();
        assert_eq!(AverageCheckpoint { checksum: String::new(), ..back }, c);
    }

    /// Bug caught: a field added in a later release that changes the text (and so the
    /// checksum) of a checkpoint without it, so a running rig's checkpoint is set aside as
    /// "altered" after an upgrade.
    #[test]
    fn a_checkpoint_without_mi_translations_reads_as_before() {
        let mut c = sample();
        c.mi_translations.clear();
        let text = c.to_text();
        assert!(!text.contains("mi_translations"), "{text}");
        assert!(AverageCheckpoint::parse(&text, "truck-front").unwrap().mi_translations.is_empty());
        let mut nan = sample();
        nan.mi_translations[1][2] = f64::INFINITY;
        assert!(AverageCheckpoint::parse(&nan.to_text(), "truck-front").is_err());
    }

    #[test]
    fn an_altered_truncated_foreign_or_future_checkpoint_is_refused_with_its_reason() {
        let text = sample().to_text();
        let flipped = text.replacen("\"windows\": 7", "\"windows\": 8", 1);
        assert!(AverageCheckpoint::parse(&flipped, "truck-front").unwrap_err().contains("checksum"));
        assert!(AverageCheckpoint::parse(&text[..text.len() / 2], "truck-front")
            .unwrap_err()
            .contains("not a checkpoint"));
        assert!(AverageCheckpoint::parse(&text, "truck-rear").unwrap_err().contains("truck-front"));
        let future = AverageCheckpoint { version: 2, ..sample() }.to_text();
        assert!(AverageCheckpoint::parse(&future, "truck-front").unwrap_err().contains("version 2"));
        let mut nan = sample();
        nan.current.translation_m[0] = f64::NAN;
        // serde_json writes NaN as null: the file no longer parses as a pose.
        assert!(AverageCheckpoint::parse(&nan.to_text(), "truck-front").is_err());
        let mut q = sample();
        q.current.quaternion_wxyz = [2.0, 0.0, 0.0, 0.0];
        assert!(AverageCheckpoint::parse(&q.to_text(), "truck-front").unwrap_err().contains("unit quaternion"));
    }

    #[test]
    fn a_corrupt_checkpoint_is_set_aside_and_a_missing_one_is_none() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("average.checkpoint.json");
        assert!(AverageCheckpoint::load(&path, "r").unwrap().is_none());
        std::fs::write(&path, b"{\"format\": \"dstcalib-average-checkpoint\", \"vers").unwrap();
        let e = AverageCheckpoint::load(&path, "r").unwrap_err().to_string();
        assert!(e.contains("set aside") && e.contains("starting from --init"), "{e}");
        assert!(!path.exists(), "the corrupt file must not stay where it would be read again");
        let aside: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(aside.len(), 1);
        assert!(aside[0].to_string_lossy().starts_with("average.checkpoint.json.corrupt-"));
        // A good one saved over the gap loads.
        sample().save(&path).unwrap();
        assert_eq!(AverageCheckpoint::load(&path, "truck-front").unwrap().unwrap().windows, 7);
    }
}
