//! The binary end to end: `overlay` and `dar-eval` on real data, and clear errors.

#[path = "../../tests/common/mod.rs"]
mod common;

use common::{data_dir, pydnet, pydnet_card};
use std::process::Command;

fn dstcalib() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dstcalib"))
}

#[test]
fn dar_eval_writes_the_documented_json() {
    let Some(d) = data_dir("dar_eval_writes_the_documented_json") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("r.json");
    let out = dstcalib()
        .args(["dar-eval", "--source"])
        .arg(format!("kitti-object:{}", d.join("kitti_object").display()))
        .arg("--depth-model")
        .arg(pydnet(&d))
        .arg("--model-card")
        .arg(pydnet_card())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("dar_robust") && stdout.contains("AbsRel"), "{stdout}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["frames"], 2);
    for cond in ["at_reference", "perturbed"] {
        for m in ["affine", "median", "dar", "dar_robust"] {
            for k in ["abs_rel", "sq_rel", "rmse", "rmse_log", "mae", "delta1", "delta2", "delta3", "ms_per_frame"] {
                assert!(v[cond][m][k].is_number(), "{cond}.{m}.{k} missing");
            }
        }
    }
    // On the object frames the model ranks depth well: robust DAR is at least as good as
    // the best baseline at the reference.
    let r = &v["at_reference"];
    let best = r["affine"]["abs_rel"].as_f64().unwrap().min(r["median"]["abs_rel"].as_f64().unwrap());
    assert!(r["dar_robust"]["abs_rel"].as_f64().unwrap() <= best + 1e-9, "{r}");
}

#[test]
fn overlay_writes_a_png_of_the_image_size() {
    let Some(d) = data_dir("overlay_writes_a_png_of_the_image_size") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("o.png");
    let out = dstcalib()
        .args(["overlay", "--perturb", "2,0", "--compare", "reference", "--source"])
        .arg(format!("nuscenes:{}", d.join("nuscenes_sample").display()))
        .args(["--camera", "CAM_BACK_LEFT", "--out"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("e_r = 1.99") || stdout.contains("e_r = 2.00"), "{stdout}");
    // Two titled panels (24-px title bars), the colour bar (66 px), 6-px gaps.
    assert_eq!(image::image_dimensions(&png).unwrap(), (1600, 2 * (900 + 24) + 66 + 2 * 6));
}

#[test]
fn bad_arguments_give_one_clear_error() {
    let out = dstcalib().args(["overlay", "--source", "kitti:/nowhere", "--out", "/tmp/x.png"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown kind \"kitti\"") && err.contains("kitti-raw"), "{err}");
    let out = dstcalib().args(["overlay", "--source", "kitti-raw:/nowhere", "--out", "/tmp/x.png"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nowhere: no such directory"));
}

/// `dataset` writes the manifest it documents, the same pairs for the same seed (catches a
/// frame's draws depending on global state), and refuses a folder that holds a dataset and an
/// unknown mode.
#[test]
fn dataset_writes_a_reproducible_manifest_and_refuses_bad_requests() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |out: &std::path::Path, extra: &[&str]| {
        dstcalib()
            .args(["dataset", "--source", "synth:kitti-left,seed=4,frames=2", "--depth", "simulated:good"])
            .args(["--pairs-per-frame", "3", "--shard-size", "4", "--seed", "5", "--out"])
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    let a = tmp.path().join("a");
    let out = run(&a, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["records"], 6);
    assert_eq!(m["shards"].as_array().unwrap().len(), 2);
    assert_eq!(m["augment"]["mode"], "double-sided");
    assert_eq!(m["depth"], "simulated:good");
    let b = tmp.path().join("b");
    assert!(run(&b, &[]).status.success());
    let mb: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["hash"], mb["hash"], "same seed, other pairs");
    let single = tmp.path().join("single");
    assert!(run(&single, &["--mode", "single-sided"]).status.success());
    let ms: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(single.join("manifest.json")).unwrap()).unwrap();
    assert_ne!(m["hash"], ms["hash"]);
    let again = run(&a, &[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a dataset"));
    let bad = run(&tmp.path().join("c"), &["--mode", "triple"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("double-sided, single-sided or ldp-ldp"));
    assert_eq!(m["dar_at"], "reference");

    // DAR anchored at each pair's start: the same pairs (transforms, LiDAR side), another
    // camera side, and the manifest says so (catches the flag ignored, or the pairs' draws
    // depending on where DAR is anchored, which would make the two datasets incomparable).
    let start = tmp.path().join("start");
    let out = run(&start, &["--dar-at", "start"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mst: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(start.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(mst["dar_at"], "start");
    assert_eq!(mst["records"], 6);
    let records = |dir: &std::path::Path| {
        let d = dstcalib::dataset::Dataset::open(dir).unwrap();
        (0..d.manifest.shards.len()).flat_map(|k| d.read_shard(k).unwrap()).collect::<Vec<_>>()
    };
    let (at_reference, at_start) = (records(&a), records(&start));
    let mut camera_sides_differ = 0;
    for (r, s) in at_reference.iter().zip(&at_start) {
        assert_eq!((r.t_cam, r.t_lidar, &r.pixels, &r.ldp_m), (s.t_cam, s.t_lidar, &s.pixels, &s.ldp_m));
        camera_sides_differ += usize::from(r.cdp_m != s.cdp_m);
    }
    assert_eq!(camera_sides_differ, 6, "DAR at the start left a camera side as at the reference");
    let bad = run(&tmp.path().join("d"), &["--dar-at", "truth"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected reference or start"));
}

/// A small `folder:` recording: `scans` KITTI .bin scans (a wall of points 10 m ahead, or
/// none where `empty` names the stem) and `images` 64x48 PNGs, named by stem.
fn folder_recording(dir: &std::path::Path, scans: &[&str], images: &[&str], empty: &[&str]) {
    std::fs::create_dir_all(dir.join("lidar")).unwrap();
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::write(
        dir.join("calib.toml"),
        "[camera]\nwidth = 64\nheight = 48\nfx = 50.0\nfy = 50.0\ncx = 32.0\ncy = 24.0\n[reference]\ncamera-from-lidar = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]\n",
    )
    .unwrap();
    for s in scans {
        let mut bytes = Vec::new();
        if !empty.contains(s) {
            for k in 0..200 {
                let (y, z) = (f32::from(k as u8 % 20) * 0.2 - 2.0, f32::from(k as u8 / 20) * 0.2 - 1.0);
                for v in [10.0f32, y, z, 0.5] {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
        std::fs::write(dir.join(format!("lidar/{s}.bin")), bytes).unwrap();
    }
    for i in images {
        image::RgbImage::from_pixel(64, 48, image::Rgb([90, 120, 150]))
            .save(dir.join(format!("images/{i}.png")))
            .unwrap();
    }
}

/// Bugs caught (each a silent drop a user met): 3 scans and 2 images opened as "2 frames"
/// without a word; `--frame N` not saying which files it drew; an empty scan drawn as "0 points
/// in view" with exit 0; `--out x.jpg` writing a PNG, and an unknown extension accepted.
#[test]
fn what_a_recording_leaves_out_is_said_and_named() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    folder_recording(&rec, &["0001", "0002", "0003"], &["0001", "0002"], &["0002"]);
    let source = format!("folder:{}", rec.display());
    let overlay = |frame: &str, out: &std::path::Path| {
        dstcalib().args(["overlay", "--source", &source, "--frame", frame, "--out"]).arg(out).output().unwrap()
    };
    let jpg = tmp.path().join("o.jpg");
    let o = overlay("0", &jpg);
    let (stdout, stderr) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("0003.bin") && stderr.contains("without an image"), "the unpaired scan is named: {stderr}");
    assert!(stdout.contains("frame 0 of folder:") && stdout.contains(": 0001 (200 LiDAR points)"), "{stdout}");
    assert_eq!(&std::fs::read(&jpg).unwrap()[..2], &[0xFF, 0xD8], "--out x.jpg writes a JPEG");
    let o = overlay("1", &tmp.path().join("e.png"));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("empty scan") && stderr.contains("0002"), "{stderr}");
    let o = overlay("0", &tmp.path().join("o.bmp"));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains(".png or .jpg"), "{stderr}");
}

/// The exit codes the README documents: 2 for a usage error (an unknown flag, a missing
/// argument, a value that does not parse), 1 for an error in running (a missing file), 3 for a
/// refused result (`calibrate.rs` tests that one). Bug caught: a README that says 1 where the
/// binary exits 2.
#[test]
fn usage_errors_exit_2_and_run_errors_exit_1() {
    for args in [
        &["calibrate", "--no-such-flag"][..],
        &["calibrate", "--source", "synth:kitti-left"],
        &["overlay", "--frame", "x"],
    ] {
        let o = dstcalib().args(args).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    }
    let tmp = tempfile::tempdir().unwrap();
    let o = dstcalib()
        .args(["calibrate", "--source", "synth:kitti-left", "--init", "file:/nowhere/guess.txt", "--out"])
        .arg(tmp.path().join("c"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("/nowhere/guess.txt"), "{err}");
}
