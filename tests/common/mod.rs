//! Shared helpers for integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The shared real-data folder from `DSTCALIB_DATA`. Unset: the test fails with a message
/// saying how to run it, unless `DSTCALIB_SKIP_REAL_DATA=1` says to skip (then it prints
/// that it did not run). Never a silent pass.
pub fn data_dir(test: &str) -> Option<PathBuf> {
    match std::env::var_os("DSTCALIB_DATA") {
        Some(d) => {
            // A relative path is meant from the repository root (the README's test command),
            // whichever package's folder the test runs in.
            let p = repo_root().join(d);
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
    repo_root().join("tests/fixtures/pydnet_card.toml")
}

/// The repository root: the first folder above this package's that holds `ipc_schemas/` (the
/// tests of the root package and of `cli/` share this file).
pub fn repo_root() -> PathBuf {
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    here.ancestors().find(|p| p.join("ipc_schemas/Cargo.toml").is_file()).unwrap_or(&here).to_path_buf()
}

/// Symlinks `src` at `dst`, creating parents.
pub fn link(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
    std::os::unix::fs::symlink(std::fs::canonicalize(src).unwrap(), dst).unwrap();
}
