//! `dstcalib calibrate` end to end: it improves a perturbed synthetic window, writes the
//! documented files, and refuses scenes it cannot calibrate (exit code 3, with a reason).

#[path = "../../tests/common/mod.rs"]
mod common;

use std::process::Command;

fn calibrate(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dstcalib")).arg("calibrate").args(args).output().unwrap()
}

fn report(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("result.json")).unwrap()).unwrap()
}

#[test]
fn calibrate_improves_a_perturbed_synthetic_window() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cal");
    let o = calibrate(&[
        "--source",
        "synth:kitti-left,seed=1",
        "--init",
        "reference+perturb:5,0.5",
        "--depth",
        "simulated:ideal",
        "--frames",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.code() == Some(0) || o.status.code() == Some(3), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    let before = r["initial_error_vs_reference"]["e_r_deg"].as_f64().unwrap();
    let after = r["error_vs_reference"]["e_r_deg"].as_f64().unwrap();
    assert!(after < before, "{before} -> {after}\n{stdout}");
    for k in ["matrix", "quaternion_wxyz", "translation_m", "euler_zyx_deg"] {
        assert!(!r["camera_from_lidar"][k].is_null() && !r["lidar_from_camera"][k].is_null(), "{k}");
    }
    for k in ["verdict", "reason", "spread", "frames_used", "depth", "edge_score_final", "mi_final"] {
        assert!(!r[k].is_null(), "{k} missing");
    }
    let yaml = std::fs::read_to_string(out.join("result.yaml")).unwrap();
    assert!(yaml.contains("camera_from_lidar:\n  euler_zyx_deg:"));
    // Two titled panels (24-px title bars), the colour bar (66 px), 6-px gaps.
    assert!(image::image_dimensions(out.join("overlay.png")).unwrap() == (1242, 2 * (375 + 24) + 66 + 2 * 6));
}

/// The learned pathways in `calibrate`: sb-star writes SB*'s block (each frame's estimate and
/// score, the kept ones) and a verdict from their agreement and the edge check; pe-sb-star
/// reports the user's start as its start, not SB*'s (bug caught: the initial error silently
/// becoming SB*'s); an unknown pathway is refused with the accepted ones.
#[test]
fn calibrate_runs_the_learned_pathways() {
    let tmp = tempfile::tempdir().unwrap();
    let base = [
        "--source",
        "synth:kitti-left,seed=1",
        "--init",
        "reference+perturb2:5,0.5",
        "--depth",
        "simulated:good",
        "--frames",
        "4",
    ];
    let mut initial = None;
    for pathway in ["sb-star", "pe-sb-star"] {
        let out = tmp.path().join(pathway);
        let mut args = base.to_vec();
        args.extend(["--pathway", pathway, "--out", out.to_str().unwrap()]);
        let o = calibrate(&args);
        assert!(o.status.code() == Some(0) || o.status.code() == Some(3), "{}", String::from_utf8_lossy(&o.stderr));
        let r = report(&out);
        assert_eq!(r["pathway"], pathway);
        // The result names what produced it (bug caught: a result.json that did not say which
        // evaluation module or how many rounds, so two results could not be told apart).
        assert_eq!(r["sb_model"], "shipped:sb_kitti_double.onnx", "{pathway}");
        // Defaults by pathway: SB* 6 passes of 1 round, PE+SB* 1 pass of 3 (bug caught: PE+SB*
        // pulled to a 6-pass SB* on real KITTI, 0.890° -> 1.650°).
        let passes_rounds = if pathway == "sb-star" { (Some(6), Some(1)) } else { (Some(1), Some(3)) };
        assert_eq!((r["sb_passes"].as_u64(), r["sb_iterations"].as_u64()), passes_rounds, "{pathway}");
        assert!(r["sb_refiner"].is_null(), "{pathway}");
        assert_eq!(r["sb_prior"].as_f64(), Some(1.0), "{pathway}");
        // PE+SB* publishes the estimator's balance of L_CD and L_eva' unpolished, L_eva' on
        // rotation and translation (bug caught: the polish after it, which pulled PE+SB* on
        // synthetic kitti-right from 0.527° to 0.922°, back on by default).
        assert_eq!(
            (r["sb_polish"].as_bool(), r["sb_prior_translation"].as_f64()),
            (Some(false), Some(1.0)),
            "{pathway}"
        );
        // PE+SB* starts SB* at the pose estimator's result (bug caught: SB* started at the
        // coarse search's rotation with the user's translation, which it does not learn to
        // correct: kitti-right 0.527° / 0.227 m against 0.281° / 0.178 m).
        assert_eq!(r["sb_pe_first"].as_bool(), Some(true), "{pathway}");
        assert_eq!(r["sb_star"]["per_frame"].as_array().unwrap().len(), 4, "{pathway}");
        assert!(r["sb_star"]["error_vs_reference"]["e_r_deg"].as_f64().unwrap().is_finite());
        assert!(!r["verdict"].is_null() && r["reason"].as_str().is_some_and(|s| !s.is_empty()));
        let init = r["initial_error_vs_reference"]["e_r_deg"].as_f64().unwrap();
        assert_eq!(*initial.get_or_insert(init), init, "{pathway}: the start is the user's");
        assert!(out.join("overlay.png").is_file());
    }
    let mut args = base.to_vec();
    let out = tmp.path().join("x");
    args.extend(["--pathway", "db", "--out", out.to_str().unwrap()]);
    let o = calibrate(&args);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected pe, sb-star or pe-sb-star"));
}

/// Calibrates a kitti-left rig whose camera looks at the sky (3 frames, `--init reference`).
fn calibrate_sky(extra: &[&str]) -> (std::process::Output, serde_json::Value) {
    let tmp = tempfile::tempdir().unwrap();
    let mut rig = dstcalib::synth::rig_preset("kitti-left").unwrap();
    rig.mount.pitch_down_deg = -80.0;
    let rig_file = tmp.path().join("sky.toml");
    std::fs::write(&rig_file, toml::to_string(&rig).unwrap()).unwrap();
    let out = tmp.path().join("cal");
    let source = format!("synth:{},frames=3", rig_file.display());
    let mut args =
        vec!["--source", &source, "--init", "reference", "--depth", "simulated:ideal", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = calibrate(&args);
    assert_eq!(o.status.code(), Some(3), "{}", String::from_utf8_lossy(&o.stdout));
    let r = report(&out);
    (o, r)
}

/// A camera that looks at the sky sees almost no LiDAR point: refused, not a confident answer.
#[test]
fn a_camera_seeing_only_sky_is_refused() {
    let (o, r) = calibrate_sky(&[]);
    assert_eq!(r["verdict"], "degenerate-scene", "{r}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("LiDAR points land in the camera's view"));
}

/// The coarse rotation search turns the camera up to 15° in pitch: it must not find "a view"
/// of the few points there and publish it.
#[test]
fn a_camera_seeing_only_sky_is_refused_with_the_coarse_search() {
    let (_, r) = calibrate_sky(&["--coarse"]);
    assert_ne!(r["verdict"], "converged", "{r}");
}

/// Empty scans: refused with a reason.
#[test]
fn empty_scans_are_refused() {
    let Some(d) = common::data_dir("empty_scans_are_refused") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("rec");
    std::fs::create_dir_all(dir.join("lidar")).unwrap();
    for i in 0..3 {
        std::fs::write(dir.join(format!("lidar/{i:04}.bin")), b"").unwrap();
        common::link(
            &d.join(format!("kitti_raw_2011_09_26/image_02/data/{:010}.png", i)),
            &dir.join(format!("images/{i:04}.png")),
        );
    }
    std::fs::write(
        dir.join("calib.toml"),
        "[camera]\nwidth = 1242\nheight = 375\nfx = 721.5377\nfy = 721.5377\ncx = 609.5593\ncy = 172.854\n[reference]\ncamera-from-lidar = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]]\n",
    )
    .unwrap();
    let out = tmp.path().join("cal");
    let o = calibrate(&[
        "--source",
        &format!("folder:{}", dir.display()),
        "--init",
        "reference",
        "--depth-model",
        common::pydnet(&d).to_str().unwrap(),
        "--model-card",
        common::pydnet_card().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(report(&out)["verdict"], "degenerate-scene");
}

/// `eval` writes the documented JSON keys, reads an LCCNet CSV, and refuses pathways that
/// need the learned model with a reason.
#[test]
fn eval_writes_the_documented_json() {
    let tmp = tempfile::tempdir().unwrap();
    let csv = tmp.path().join("p.csv");
    std::fs::write(&csv, "id,tx,ty,tz,rx,ry,rz\n0,0.05,0.02,0.0,0.005,0.02,-0.01\n1,-0.1,0.0,0.03,-0.01,0.0,0.01\n")
        .unwrap();
    let json = tmp.path().join("e.json");
    let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args([
            "eval",
            "--source",
            "synth:kitti-left,seed=2",
            "--depth",
            "simulated:ideal",
            "--trials",
            "2",
            "--window",
            "3",
            "--perturbations",
        ])
        .arg(&csv)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["trials"], 2);
    for k in ["e_r_deg", "e_t_m", "geodesic_deg", "init_e_r_deg", "init_e_t_m"] {
        assert!(v[k]["mean"].is_number() && v[k]["median"].is_number(), "{k}");
    }
    for k in ["yaw_deg", "pitch_deg", "roll_deg", "x_m", "y_m", "z_m"] {
        assert!(v["per_axis"][k]["mean"].is_number(), "{k}");
        // The bias is the mean of the trials' signed residuals (bug caught: a bias taken over
        // the absolute errors, which reads as a bias when there is only noise).
        let signed: Vec<f64> =
            v["per_trial"].as_array().unwrap().iter().map(|t| t["residual"][k].as_f64().unwrap()).collect();
        let bias = v["bias"][k].as_f64().unwrap();
        assert!((bias - signed.iter().sum::<f64>() / signed.len() as f64).abs() < 1e-12, "{k}");
        let abs_mean = signed.iter().map(|x| x.abs()).sum::<f64>() / signed.len() as f64;
        assert!((abs_mean - v["per_axis"][k]["mean"].as_f64().unwrap()).abs() < 1e-12, "{k}");
        // `kept` regresses the final error on the initial one, not the other way round.
        let init: Vec<f64> =
            v["per_trial"].as_array().unwrap().iter().map(|t| t["init_residual"][k].as_f64().unwrap()).collect();
        let slope = signed.iter().zip(&init).map(|(f, i)| f * i).sum::<f64>() / init.iter().map(|i| i * i).sum::<f64>();
        assert!((slope - v["kept"][k].as_f64().unwrap()).abs() < 1e-9, "{k}");
    }
    for k in ["improved_fraction", "refused_fraction", "worse_but_converged", "seconds_per_frame"] {
        assert!(v[k].is_number(), "{k}");
    }
    // Row 0: 0.02 rad yaw etc. -> the initial error is that of the CSV row.
    assert!(v["init_e_r_deg"]["mean"].as_f64().unwrap() > 0.5);
    // Without --sb-model the learned pathways run the shipped module (bug caught: a default
    // that names a file a fresh machine does not have).
    let sb_json = tmp.path().join("sb.json");
    let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["eval", "--source", "synth:kitti-left", "--depth", "simulated", "--pathway", "sb"])
        .args(["--trials", "2", "--window", "2", "--frame-stride", "4", "--json"])
        .arg(&sb_json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("shipped:sb_kitti_double.onnx"));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&sb_json).unwrap()).unwrap();
    assert!(v["e_r_deg"]["mean"].as_f64().unwrap().is_finite());
    assert!(v["sb_refiner"].is_null());
    // --frame-stride spreads the window over the recording (bug caught: a stride parsed and
    // ignored, so every window was the first frames): SB's trial k runs frame k of the window.
    assert_eq!((v["window"].as_u64(), v["frame_stride"].as_u64()), (Some(2), Some(4)));
    // One frame gains nothing from passes: SB's default is one (SB*'s six).
    assert_eq!((v["sb_passes"].as_u64(), v["sb_iterations"].as_u64()), (Some(1), Some(1)));
    let trial_frames: Vec<_> = v["per_trial"].as_array().unwrap().iter().map(|t| t["frames"].clone()).collect();
    assert_eq!(trial_frames, [serde_json::json!([0]), serde_json::json!([4])]);
    // --sb-refiner adds a second module for the later rounds, named in the report; with one
    // round it has nothing to run, and one that reads another camera depth cloud than the
    // first module (the shipped one's is stride 2, the multi-rig one's stride 1): refused,
    // saying what to do.
    let multi = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/sb_multi_double.onnx");
    let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["eval", "--source", "synth:kitti-left", "--depth", "simulated", "--pathway", "sb"])
        .args([
            "--trials",
            "2",
            "--window",
            "2",
            "--sb-passes",
            "2",
            "--sb-model",
            multi,
            "--sb-refiner",
            multi,
            "--json",
        ])
        .arg(&sb_json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&sb_json).unwrap()).unwrap();
    assert_eq!(v["sb_refiner"], multi);
    for (extra, why) in [
        (
            &["--sb-iterations", "1", "--sb-passes", "1", "--sb-model", multi][..],
            "give --sb-iterations or --sb-passes 2 or more",
        ),
        (&["--sb-passes", "2"][..], "export both from datasets built the same way"),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
            .args(["eval", "--source", "synth:kitti-left", "--depth", "simulated", "--pathway", "sb"])
            .args(["--trials", "1", "--sb-refiner", multi])
            .args(extra)
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert!(String::from_utf8_lossy(&o.stderr).contains(why), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args([
            "eval",
            "--source",
            "synth:kitti-left",
            "--depth",
            "simulated",
            "--pathway",
            "sb",
            "--sb-model",
            "/nonexistent/sb.onnx",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("/nonexistent/sb.onnx"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["eval", "--source", "synth:kitti-left", "--depth", "simulated", "--pathway", "db"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected pe, sb, sb-star or pe-sb-star"));
}

/// `eval --double --second-draw virtual-camera` (docs/method.md §0's test-time double-sided protocol):
/// the initial error is the first draw alone (the same trials as without --double), the second
/// moves the module's virtual camera, and the shipped module still corrects the misalignment.
/// Bugs caught: the second draw composed into the initial extrinsic anyway; the camera side
/// rendered at the real camera while the LiDAR side is rendered from the moved virtual camera
/// (measured with that bug on these 12 trials: 1.648° -> 1.675°, against 0.996° when right);
/// the pose estimator accepting a virtual camera it never renders.
#[test]
fn eval_moves_the_virtual_camera_by_the_second_draw() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |extra: &[&str], name: &str| -> serde_json::Value {
        let json = tmp.path().join(name);
        let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
            .args(["eval", "--source", "synth:kitti-left", "--depth", "simulated", "--pathway", "sb"])
            .args(["--sb-iterations", "1", "--sb-passes", "1", "--trials", "12", "--window", "12", "--json"])
            .arg(&json)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
    };
    let moved = run(&["--double", "--second-draw", "virtual-camera"], "moved.json");
    let single = run(&[], "single.json");
    let composed = run(&["--double"], "composed.json");
    let init = |v: &serde_json::Value| v["init_e_r_deg"]["mean"].as_f64().unwrap();
    let fin = |v: &serde_json::Value| v["e_r_deg"]["mean"].as_f64().unwrap();
    assert_eq!(moved["second_draw"], "virtual-camera");
    assert_eq!(composed["second_draw"], "init");
    assert!((init(&moved) - init(&single)).abs() < 1e-9, "{} vs {}", init(&moved), init(&single));
    assert!(init(&composed) > init(&single) + 0.3, "{} vs {}", init(&composed), init(&single));
    assert!(fin(&moved) < 0.8 * init(&moved), "{} -> {}", init(&moved), fin(&moved));
    // A CSV gives each trial its whole initial error: --double without the virtual camera was
    // silently ignored (bug caught), now it is refused.
    let csv = tmp.path().join("p.csv");
    std::fs::write(&csv, "id,tx,ty,tz,rx,ry,rz\n0,0.05,0.02,0.0,0.005,0.02,-0.01\n").unwrap();
    let csv = csv.display().to_string();
    for (extra, why) in [
        (&["--second-draw", "virtual-camera"][..], "add --double"),
        (&["--double", "--second-draw", "virtual-camera", "--pathway", "pe"][..], "renders no virtual camera"),
        (&["--double", "--perturbations", csv.as_str()][..], "nothing to compose"),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
            .args(["eval", "--source", "synth:kitti-left", "--depth", "simulated", "--trials", "1"])
            .args(extra)
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert!(String::from_utf8_lossy(&o.stderr).contains(why), "{}", String::from_utf8_lossy(&o.stderr));
    }
}

/// Real KITTI, real PyDNet (depth too poor for the Chamfer estimator), the paper's
/// perturbation file: no trial may be published as converged with a larger rotation or
/// translation error than it started with, and the depth-free rotation should improve most
/// (measured over the first 10 rows with 30-frame windows: 10/10 improved, BENCHMARKS.md).
/// Bug caught: the confident wrong answer docs/method.md §7 warns about.
#[test]
fn real_kitti_trials_improve_or_are_refused() {
    let Some(data) = common::data_dir("real_kitti_trials_improve_or_are_refused") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("eval.json");
    let o = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .arg("eval")
        .arg("--source")
        .arg(format!("kitti-raw:{}", data.join("kitti_raw_2011_09_26").display()))
        .args(["--pathway", "pe", "--init-range", "5,0.5", "--trials", "3", "--window", "10"])
        .arg("--perturbations")
        .arg(data.join("perturbations/range_5deg_0.5m.csv"))
        .arg("--depth-model")
        .arg(common::pydnet(&data))
        .arg("--model-card")
        .arg(common::pydnet_card())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["worse_but_converged"].as_u64(), Some(0), "{v}");
    assert!(v["improved_fraction"].as_f64().unwrap() >= 0.66, "{v}");
}
