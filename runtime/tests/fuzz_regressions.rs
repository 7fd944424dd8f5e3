//! Every input a fuzzer ever crashed on (`fuzz/regressions/<target>/*`, one file each, named
//! after what it broke) and every built-in seed, replayed through the fuzz targets' entry
//! points on stable: a fixed crash that comes back fails here, without nightly.

use dstcalib_runtime::fuzz::{run, seeds, TARGETS};
use std::path::Path;

#[test]
fn every_regression_input_runs_through_its_target_without_panicking() {
    let root = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).join("fuzz/regressions");
    let mut replayed = 0;
    for dir in std::fs::read_dir(&root).expect("fuzz/regressions exists") {
        let dir = dir.unwrap().path();
        if !dir.is_dir() {
            continue;
        }
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        assert!(TARGETS.iter().any(|(n, _)| *n == name), "fuzz/regressions/{name}: no such target");
        for f in std::fs::read_dir(&dir).unwrap() {
            let path = f.unwrap().path();
            let data = std::fs::read(&path).unwrap();
            eprintln!("{name}: {}", path.display());
            assert!(run(&name, &data));
            replayed += 1;
        }
    }
    eprintln!("{replayed} regression inputs replayed");
}

#[test]
fn every_target_has_seeds_and_survives_them_and_their_truncations() {
    for (name, f) in TARGETS {
        let s = seeds(name);
        assert!(!s.is_empty(), "{name}: no built-in seeds");
        for seed in &s {
            // Every prefix of a seed: truncated files and short samples are the common bad input.
            for end in 0..=seed.len() {
                f(&seed[..end]);
            }
        }
    }
}

#[test]
fn ipc_seeds_are_valid_headers_so_mutation_starts_deep() {
    use ipc_schemas::{CloudHeader, DepthHeader, Extrinsic, ImageHeader, ScanHeader, DEPTH_RELATIVE};
    fn read<T: Copy>(b: &[u8]) -> T {
        assert_eq!(b.len(), std::mem::size_of::<T>());
        // SAFETY: exactly size_of::<T>() bytes of a plain-number repr(C) header.
        unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) }
    }
    let s = seeds("ipc_headers");
    let len = |v: &[u8]| u32::from_le_bytes([v[1], v[2], v[3], v[4]]) as usize;
    assert_eq!(read::<ScanHeader>(&s[0][5..]).validate(len(&s[0])), Ok(()));
    assert_eq!(read::<ImageHeader>(&s[1][5..]).validate(len(&s[1])), Ok(()));
    assert_eq!(read::<DepthHeader>(&s[2][5..]).validate(len(&s[2]), DEPTH_RELATIVE), Ok(()));
    assert_eq!(read::<CloudHeader>(&s[3][5..]).validate(len(&s[3])), Ok(()));
    assert_eq!(read::<Extrinsic>(&s[4][5..]).validate(), Ok(()));
}

#[test]
fn the_other_seeds_parse() {
    use std::path::Path;
    let one = |n: &str| seeds(n).remove(0);
    let calib = dstcalib::sources::CalibFile::parse(Path::new("c"), std::str::from_utf8(&one("kitti_calib")).unwrap());
    dstcalib::sources::object_calib(&calib, "image_2", 1242, 375).expect("kitti_calib seed");
    for pcd in seeds("pcd") {
        let (pts, dropped) = dstcalib::sources::pcd::parse_pcd(Path::new("p"), &pcd).expect("pcd seed");
        assert!(!pts.is_empty(), "{dropped}");
    }
    let lzf = one("lzf");
    assert_eq!(dstcalib::sources::lzf::decompress(&lzf[4..], 6).unwrap(), b"abcabc");
    let dims = |_: &Path| Ok((1600, 900));
    let text = String::from_utf8(one("nuscenes_json")).unwrap();
    dstcalib::sources::NuScenesSample::parse(Path::new("."), Path::new("calib.json"), &text, None, dims)
        .expect("nuscenes seed");
    for rig in seeds("rig_toml") {
        dstcalib::synth::Rig::parse("rig.toml", std::str::from_utf8(&rig).unwrap()).expect("rig seed");
    }
    for init in seeds("init_file") {
        dstcalib::extrinsic_file::parse_extrinsic("init.txt", std::str::from_utf8(&init).unwrap()).expect("init seed");
    }
    let card = String::from_utf8(one("model_card")).unwrap();
    dstcalib::depth::ModelCard::parse(Path::new("m"), &card).expect("card seed");
}
