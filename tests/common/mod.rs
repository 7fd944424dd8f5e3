//! Shared helpers for integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The shared real-data folder from `DSTCALIB_DATA`. Unset: the test fails with a message
/// saying how to run it, unless `DSTCALIB_SKIP_REAL_DATA=1` says to skip (then it prints
/// that it did not run). Never a silent pass.
pub fn data_dir(test: &str) -> Option<PathBuf> {
    match std::env::var_os("DSTCALIB_DATA") {
        Some(d) => {
            let p = PathBuf::from(d);
            assert!(p.join("kitti_raw_2011_09_26").is_dir(), "DSTCALIB_DATA={} has no kitti_raw_2011_09_26/", p.display());
            Some(p)
        }
        None if std::env::var_os("DSTCALIB_SKIP_REAL_DATA").is_some() => {
            eprintln!("NOT RUN: {test} needs real data (DSTCALIB_DATA unset, DSTCALIB_SKIP_REAL_DATA set)");
            None
        }
        None => panic!("{test} needs the shared real data: set DSTCALIB_DATA=../shared/data (or DSTCALIB_SKIP_REAL_DATA=1 to skip it knowingly)"),
    }
}

/// The shared PyDNet model next to the data folder (`../shared/models`).
pub fn pydnet(data: &std::path::Path) -> PathBuf {
    data.join("../models/mobile_pydnet_kitti.onnx")
}

pub fn pydnet_card() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pydnet_card.toml")
}

/// Symlinks `src` at `dst`, creating parents.
pub fn link(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
    std::os::unix::fs::symlink(std::fs::canonicalize(src).unwrap(), dst).unwrap();
}
