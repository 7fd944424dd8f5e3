//! Every reader on a real file, and on a broken one (the message must name the file and
//! say what was expected).

mod common;

use common::{data_dir, link};
use dstcalib::sources::{open_source, SourceError};
use std::fs;

#[test]
fn kitti_raw_reads_thirty_frames_with_documented_reference() {
    let Some(d) = data_dir("kitti_raw_reads_thirty_frames_with_documented_reference") else { return };
    let src = open_source(&format!("kitti-raw:{}", d.join("kitti_raw_2011_09_26").display()), None).unwrap();
    assert_eq!(src.len(), 30);
    let f = src.frame(0).unwrap();
    assert!((100_000..130_000).contains(&f.points.len()), "{}", f.points.len());
    assert_eq!(f.image.dimensions(), (1242, 375));
    assert_eq!((f.camera.width, f.camera.height), (1242, 375));
    let r = f.reference.unwrap();
    assert!(r.convention.contains("full-offset"));
    // The two cam-2 offset conventions differ by 3-4 mm (data README).
    let (_, alt) = &r.alternatives[0];
    let gap = (alt.translation() - r.camera_from_lidar.translation()).norm();
    assert!((0.002..0.005).contains(&gap), "{gap}");
    // image_03 is the right camera, 0.54 m to the right of image_02.
    let right = open_source(&format!("kitti-raw:{}", d.join("kitti_raw_2011_09_26").display()), Some("image_03"));
    assert!(
        matches!(right, Err(SourceError::Io { .. }) | Err(SourceError::NoFrames { .. })),
        "no image_03 in the shared drive"
    );
    let e = open_source(&format!("kitti-raw:{}", d.join("kitti_raw_2011_09_26").display()), Some("cam9"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("image_02") && e.contains("image_03"), "{e}");
}

fn copy_dir(src: &std::path::Path, dst: &std::path::Path) {
    fs::create_dir_all(dst).unwrap();
    for e in fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            fs::copy(e.path(), &to).unwrap();
        }
    }
}

/// A small writable copy of the raw drive: calib + the first frame.
fn raw_copy(d: &std::path::Path, tmp: &std::path::Path) -> std::path::PathBuf {
    let raw = d.join("kitti_raw_2011_09_26");
    let dst = tmp.join("drive");
    copy_dir(&raw.join("calib"), &dst.join("calib"));
    fs::create_dir_all(dst.join("image_02/data")).unwrap();
    fs::create_dir_all(dst.join("velodyne_points/data")).unwrap();
    fs::copy(raw.join("image_02/data/0000000000.png"), dst.join("image_02/data/0000000000.png")).unwrap();
    fs::copy(raw.join("velodyne_points/data/0000000000.bin"), dst.join("velodyne_points/data/0000000000.bin")).unwrap();
    dst
}

#[test]
fn kitti_raw_broken_files_are_named() {
    let Some(d) = data_dir("kitti_raw_broken_files_are_named") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let drive = raw_copy(&d, tmp.path());
    let spec = format!("kitti-raw:{}", drive.display());
    // Truncated scan.
    let bin = drive.join("velodyne_points/data/0000000000.bin");
    let bytes = fs::read(&bin).unwrap();
    fs::write(&bin, &bytes[..bytes.len() - 7]).unwrap();
    let e = open_source(&spec, None).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains("0000000000.bin") && e.contains("not a whole number of 16-byte points"), "{e}");
    // NaN points are dropped and counted.
    let mut nan = bytes.clone();
    nan[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    nan[16 + 12..16 + 16].copy_from_slice(&f32::INFINITY.to_le_bytes());
    fs::write(&bin, &nan).unwrap();
    let f = open_source(&spec, None).unwrap().frame(0).unwrap();
    assert_eq!(f.dropped_nonfinite, 2);
    assert_eq!(f.points.len(), bytes.len() / 16 - 2);
    // An image that does not decode.
    let png = drive.join("image_02/data/0000000000.png");
    fs::write(&png, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let e = open_source(&spec, None).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains("0000000000.png") && e.contains("does not decode"), "{e}");
    // A calib line with 11 numbers.
    let c2c = drive.join("calib/calib_cam_to_cam.txt");
    let text = fs::read_to_string(&c2c).unwrap();
    let broken: String = text
        .lines()
        .map(|l| if l.starts_with("P_rect_02:") { l.rsplit_once(' ').unwrap().0.to_string() } else { l.to_string() })
        .collect::<Vec<_>>()
        .join("\n");
    fs::write(&c2c, broken).unwrap();
    let e = open_source(&spec, None).err().unwrap().to_string();
    assert!(
        e.contains("calib_cam_to_cam.txt") && e.contains("P_rect_02") && e.contains("11 numbers, expected 12"),
        "{e}"
    );
}

#[test]
fn kitti_object_frames_have_their_own_calibration() {
    let Some(d) = data_dir("kitti_object_frames_have_their_own_calibration") else { return };
    let src = open_source(&format!("kitti-object:{}", d.join("kitti_object").display()), None).unwrap();
    assert_eq!(src.len(), 2);
    let f0 = src.frame(0).unwrap();
    let f1 = src.frame(1).unwrap();
    assert_eq!(f0.image.dimensions(), (1224, 370));
    assert_eq!(f1.image.dimensions(), (1242, 375));
    assert!((f0.camera.fx - 707.0493).abs() < 1e-3);
    assert!(f0.reference.is_some());
    // Broken: a calibration with an 11-number P2.
    let tmp = tempfile::tempdir().unwrap();
    let obj = tmp.path().join("obj");
    for sub in ["image_2", "velodyne"] {
        link(&d.join("kitti_object").join(sub), &obj.join(sub));
    }
    fs::create_dir_all(obj.join("calib")).unwrap();
    let text = fs::read_to_string(d.join("kitti_object/calib/000000.txt")).unwrap();
    let broken = text.replace("P2: 7.070493000000e+02 ", "P2: ");
    fs::write(obj.join("calib/000000.txt"), broken).unwrap();
    let e = open_source(&format!("kitti-object:{}", obj.display()), None).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains("000000.txt") && e.contains("(P2)") && e.contains("11 numbers"), "{e}");
}

/// The odometry layout, assembled from the object frames (calib.txt with P0..P3 and
/// Tr = R0_rect * Tr_velo_to_cam): the same reference must come out.
#[test]
fn kitti_odometry_layout_matches_object_reference() {
    let Some(d) = data_dir("kitti_odometry_layout_matches_object_reference") else { return };
    let obj = d.join("kitti_object");
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("00");
    link(&obj.join("image_2/000001.png"), &seq.join("image_2/000001.png"));
    link(&obj.join("velodyne/000001.bin"), &seq.join("velodyne/000001.bin"));
    let calib = dstcalib::sources::CalibFile::read(&obj.join("calib/000001.txt")).unwrap();
    let r0 = calib.rotation("R0_rect").unwrap();
    let tr = calib.se3_3x4("Tr_velo_to_cam").unwrap();
    let m = (r0 * tr).to_matrix4();
    let tr_line: Vec<String> =
        (0..3).flat_map(|r| (0..4).map(move |c| (r, c))).map(|(r, c)| format!("{:e}", m[(r, c)])).collect();
    let mut text = String::new();
    for p in ["P0", "P1", "P2", "P3"] {
        text += &format!(
            "{p}: {}\n",
            calib.numbers(p, 12).unwrap().iter().map(|v| format!("{v:e}")).collect::<Vec<_>>().join(" ")
        );
    }
    text += &format!("Tr: {}\n", tr_line.join(" "));
    fs::write(seq.join("calib.txt"), &text).unwrap();
    let odo = open_source(&format!("kitti-odometry:{}", seq.display()), None).unwrap().frame(0).unwrap();
    let objf = open_source(&format!("kitti-object:{}", obj.display()), None).unwrap().frame(1).unwrap();
    let a = odo.reference.unwrap().camera_from_lidar.to_matrix4();
    let b = objf.reference.unwrap().camera_from_lidar.to_matrix4();
    assert!((a - b).abs().max() < 1e-9);
    assert_eq!(odo.points.len(), objf.points.len());
    // Broken: Tr with 11 numbers.
    let broken = text.replace(&format!("Tr: {} ", tr_line[0]), "Tr: ");
    fs::write(seq.join("calib.txt"), broken).unwrap();
    let e = open_source(&format!("kitti-odometry:{}", seq.display()), None).err().unwrap().to_string();
    assert!(e.contains("calib.txt") && e.contains("(Tr)") && e.contains("11 numbers, expected 12"), "{e}");
}

#[test]
fn nuscenes_sample_static_and_motion_compensated() {
    let Some(d) = data_dir("nuscenes_sample_static_and_motion_compensated") else { return };
    let dir = d.join("nuscenes_sample");
    let src = open_source(&format!("nuscenes:{}", dir.display()), Some("CAM_BACK_LEFT")).unwrap();
    let f = src.frame(0).unwrap();
    assert_eq!(f.points.len(), 34_688);
    assert_eq!(f.image.dimensions(), (1600, 900));
    let r = f.reference.unwrap();
    // CAM_BACK_LEFT is 0.5 ms from the LiDAR: the two extrinsics agree to a few mm.
    let (_, motion) = &r.alternatives[0];
    assert!((motion.translation() - r.camera_from_lidar.translation()).norm() < 0.01);
    let stamp_gap_ms = (f.camera_stamp_ns.unwrap() - f.lidar_stamp_ns.unwrap()).abs() as f64 / 1e6;
    assert!(stamp_gap_ms < 1.0, "{stamp_gap_ms}");
    let e = open_source(&format!("nuscenes:{}", dir.display()), Some("CAM_TOP")).err().unwrap().to_string();
    assert!(e.contains("CAM_BACK_LEFT") && e.contains("CAM_FRONT"), "{e}");
    // Broken: a truncated .pcd.bin and a JSON without lidar2ego.
    let tmp = tempfile::tempdir().unwrap();
    let nd = tmp.path().join("nus");
    fs::create_dir_all(&nd).unwrap();
    for e in fs::read_dir(&dir).unwrap() {
        let e = e.unwrap();
        link(&e.path(), &nd.join(e.file_name()));
    }
    let lidar = fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .find(|n| n.ends_with(".pcd.bin"))
        .unwrap();
    fs::remove_file(nd.join(&lidar)).unwrap();
    let bytes = fs::read(dir.join(&lidar)).unwrap();
    fs::write(nd.join(&lidar), &bytes[..bytes.len() - 4]).unwrap();
    let e = open_source(&format!("nuscenes:{}", nd.display()), None).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains(".pcd.bin") && e.contains("20-byte points"), "{e}");
    fs::remove_file(nd.join("calib.json")).unwrap();
    fs::write(nd.join("calib.json"), r#"{"lidar_path": "x", "lidar_timestamp": 0, "cameras": {}}"#).unwrap();
    let e = open_source(&format!("nuscenes:{}", nd.display()), None).err().unwrap().to_string();
    assert!(e.contains("calib.json") && e.contains("lidar2ego"), "{e}");
}

#[test]
fn opencalib_both_layouts_with_distortion() {
    let Some(d) = data_dir("opencalib_both_layouts_with_distortion") else { return };
    // calib.txt + binary_compressed (LZF) PCD.
    let f =
        open_source(&format!("opencalib:{}", d.join("opencalib/ours_1").display()), None).unwrap().frame(0).unwrap();
    assert_eq!(f.points.len() + f.dropped_nonfinite, 101_340);
    assert_eq!(f.image.dimensions(), (1920, 1200));
    assert!(f.camera.has_distortion());
    assert!((f.camera.distortion[0] + 0.1192).abs() < 1e-9);
    // JSON + ascii PCD; the JSON's 1080 rows are overridden by the real image.
    let f =
        open_source(&format!("opencalib:{}", d.join("opencalib/manual_0").display()), None).unwrap().frame(0).unwrap();
    assert_eq!(f.points.len() + f.dropped_nonfinite, 78_238);
    assert_eq!(f.camera.height, 1200);
    assert!((f.camera.fx - 2109.75).abs() < 1e-9);
    // Broken: an unknown PCD field type.
    let tmp = tempfile::tempdir().unwrap();
    let oc = tmp.path().join("oc");
    fs::create_dir_all(&oc).unwrap();
    for n in ["center_camera-intrinsic.json", "top_center_lidar-to-center_camera-extrinsic.json", "0.png"] {
        link(&d.join("opencalib/manual_0").join(n), &oc.join(n));
    }
    let pcd = fs::read_to_string(d.join("opencalib/manual_0/0.pcd")).unwrap();
    fs::write(oc.join("0.pcd"), pcd.replacen("TYPE F F F F", "TYPE F F F X", 1)).unwrap();
    let e = open_source(&format!("opencalib:{}", oc.display()), None).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains("0.pcd") && e.contains("\"intensity\"") && e.contains("unknown TYPE \"X\""), "{e}");
    // Broken: truncated binary_compressed.
    let oc2 = tmp.path().join("oc2");
    fs::create_dir_all(&oc2).unwrap();
    for n in ["calib.txt", "calib.jpg"] {
        link(&d.join("opencalib/ours_1").join(n), &oc2.join(n));
    }
    let bytes = fs::read(d.join("opencalib/ours_1/calib.pcd")).unwrap();
    fs::write(oc2.join("calib.pcd"), &bytes[..bytes.len() / 2]).unwrap();
    let e = open_source(&format!("opencalib:{}", oc2.display()), None).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains("calib.pcd") && e.contains("truncated"), "{e}");
}

const FOLDER_TOML: &str = r#"
[camera]
width = 1242
height = 375
fx = 721.5377
fy = 721.5377
cx = 609.5593
cy = 172.854

[reference]
camera-from-lidar = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]]
convention = "test"
"#;

#[test]
fn folder_layout_reads_bin_and_refuses_unknown_keys() {
    let Some(d) = data_dir("folder_layout_reads_bin_and_refuses_unknown_keys") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("rec");
    let raw = d.join("kitti_raw_2011_09_26");
    link(&raw.join("velodyne_points/data/0000000003.bin"), &dir.join("lidar/0003.bin"));
    link(&raw.join("image_02/data/0000000003.png"), &dir.join("images/0003.png"));
    link(&d.join("opencalib/manual_0/0.pcd"), &dir.join("lidar/0004.pcd"));
    link(&raw.join("image_02/data/0000000004.png"), &dir.join("images/0004.png"));
    fs::write(dir.join("calib.toml"), FOLDER_TOML).unwrap();
    let src = open_source(&format!("folder:{}", dir.display()), None).unwrap();
    assert_eq!(src.len(), 2);
    let f = src.frame(0).unwrap();
    assert_eq!(f.name, "0003");
    assert!(f.points.len() > 100_000);
    assert_eq!(f.reference.unwrap().convention, "test");
    assert_eq!(src.frame(1).unwrap().points.len(), 78_238);
    fs::write(dir.join("calib.toml"), FOLDER_TOML.replace("cy = 172.854", "cy = 172.854\nskew = 0.0")).unwrap();
    let e = open_source(&format!("folder:{}", dir.display()), None).err().unwrap().to_string();
    assert!(e.contains("calib.toml") && e.contains("skew"), "{e}");
    fs::write(dir.join("calib.toml"), FOLDER_TOML.replace("fx = 721.5377", "fx = 4.0")).unwrap();
    let e = open_source(&format!("folder:{}", dir.display()), None).err().unwrap().to_string();
    assert!(e.contains("calib.toml") && e.contains("field of view"), "{e}");
    // Wrong image size for the intrinsics.
    fs::write(dir.join("calib.toml"), FOLDER_TOML.replace("width = 1242", "width = 1280")).unwrap();
    let e = open_source(&format!("folder:{}", dir.display()), None).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains("0003.png") && e.contains("1242x375") && e.contains("1280x375"), "{e}");
}
