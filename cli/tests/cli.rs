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
    assert_eq!(image::image_dimensions(&png).unwrap(), (1600, 900 * 2 + 6));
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
