//! The stage status file, `<status-dir>/<stage>.json`: what every stage process writes each
//! second and what the supervisor, `status`, `run` and the soak read. A leaf of the runtime:
//! it knows no stage and no supervisor.

use crate::stage_name::StageName;
use std::path::{Path, PathBuf};

/// A stage's status file, `<status-dir>/<stage>.json`: its counters and its heartbeat, written
/// atomically every second by the stage and read by the supervisor, `status`, `run` and the
/// soak. One type writes and reads it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StatusFile {
    pub stage: dstcalib::transport::StageStats,
    pub pid: u32,
    pub uptime_s: f64,
    /// CLOCK_MONOTONIC ns of the beat ([`crate::sys::monotonic_ns`]).
    pub heartbeat_ns: i64,
    /// Age of the inputs at arrival per stream, ms since ingest stamped them.
    #[serde(default)]
    pub input_age_ms: std::collections::BTreeMap<String, AgePercentiles>,
    /// Samples whose header failed validation, per input stream.
    #[serde(default)]
    pub header_rejects: std::collections::BTreeMap<String, u64>,
    pub rss_kb: Option<u64>,
    /// The private part of the resident set (what a leak grows).
    pub rss_anon_kb: Option<u64>,
    /// The learned module of the infer stage, when one is loaded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learned: Option<LearnedStatus>,
}

/// What the infer stage's learned module did: frames corrected (an estimate published) and
/// refused (with the last reason), and its time per frame.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LearnedStatus {
    pub module: String,
    pub frames_corrected: u64,
    pub frames_refused: u64,
    pub last_refusal: Option<String>,
    /// The module's time per frame over the last 256 frames (rendering, network, score), ms.
    pub ms_p50: f32,
    pub ms_p99: f32,
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgePercentiles {
    pub p50: f32,
    pub p99: f32,
    pub n: usize,
}

impl StatusFile {
    pub fn path(dir: &Path, stage: StageName) -> PathBuf {
        dir.join(format!("{stage}.json"))
    }

    /// The status file of `stage` in `dir`; None when there is none or it does not parse (a
    /// stage that has not beaten yet, another release's file).
    pub fn read(dir: &Path, stage: StageName) -> Option<Self> {
        serde_json::from_str(&std::fs::read_to_string(Self::path(dir, stage)).ok()?).ok()
    }

    /// Age of the heartbeat now.
    pub fn heartbeat_age(&self) -> std::time::Duration {
        std::time::Duration::from_nanos(crate::sys::monotonic_ns().saturating_sub(self.heartbeat_ns).max(0) as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The status file's keys are what `status`, the soak and users' scripts read (`pid`,
    /// `heartbeat_ns`, `stage.received`, ...): a renamed field breaks them. A file written by
    /// the type reads back equal, and an older file without the optional blocks still reads.
    #[test]
    fn a_status_file_round_trips_with_its_documented_keys() {
        let dir = tempfile::tempdir().unwrap();
        let mut f = StatusFile {
            stage: dstcalib::transport::StageStats { name: "refine".into(), received: 7, ..Default::default() },
            pid: 42,
            uptime_s: 1.5,
            heartbeat_ns: crate::sys::monotonic_ns(),
            input_age_ms: Default::default(),
            header_rejects: [("lidar/scan".to_string(), 3)].into(),
            rss_kb: Some(1000),
            rss_anon_kb: None,
            learned: Some(LearnedStatus { module: "shipped".into(), frames_corrected: 5, ..Default::default() }),
        };
        f.input_age_ms.insert("camera/image".into(), AgePercentiles { p50: 20.0, p99: 40.0, n: 9 });
        let text = serde_json::to_string(&f).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["pid"], 42);
        assert_eq!(v["stage"]["received"], 7);
        assert_eq!(v["header_rejects"]["lidar/scan"], 3);
        assert_eq!(v["input_age_ms"]["camera/image"]["p99"], 40.0);
        assert_eq!(v["learned"]["frames_corrected"], 5);
        assert!(v["heartbeat_ns"].is_i64() && v["rss_anon_kb"].is_null());
        std::fs::write(StatusFile::path(dir.path(), StageName::Refine), &text).unwrap();
        assert_eq!(StatusFile::read(dir.path(), StageName::Refine), Some(f));
        let old = r#"{"stage": {"name": "depth"}, "pid": 1, "uptime_s": 0, "heartbeat_ns": 5, "rss_kb": null, "rss_anon_kb": null}"#;
        std::fs::write(StatusFile::path(dir.path(), StageName::Depth), old).unwrap();
        assert_eq!(StatusFile::read(dir.path(), StageName::Depth).unwrap().stage.name, "depth");
        assert!(StatusFile::read(dir.path(), StageName::Infer).is_none());
    }
}
