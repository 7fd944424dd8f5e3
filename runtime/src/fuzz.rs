//! One entry point per fuzz target (`fuzz/fuzz_targets/*.rs` call these, and
//! `tests/fuzz_regressions.rs` replays `fuzz/regressions/<target>/*` and the seed corpora
//! through them): each feeds arbitrary bytes to a parser or validator exactly as the product
//! reads its files and samples. Any input may be rejected with an error; none may panic,
//! hang or allocate without bound.

use crate::stage::{camera_of_depth, camera_of_image, image_view};
use crate::supervisor::Deploy;
use dstcalib::depth::ModelCard;
use dstcalib::sources::{lzf, object_calib, parse_float_points, pcd, CalibFile, NuScenesSample, SourceError};
use dstcalib::synth::Rig;
use ipc_schemas::{CloudHeader, DepthHeader, Extrinsic, ImageHeader, ScanHeader, DEPTH_METRIC, DEPTH_RELATIVE};
use std::path::Path;

/// A fuzz target's body.
pub type Target = fn(&[u8]);

/// The targets, by name (the fuzz binaries' names and the regression folders').
pub const TARGETS: &[(&str, Target)] = &[
    ("kitti_calib", kitti_calib),
    ("kitti_bin", kitti_bin),
    ("pcd", pcd_file),
    ("lzf", lzf_block),
    ("nuscenes_json", nuscenes_json),
    ("rig_toml", rig_toml),
    ("deploy_toml", deploy_toml),
    ("model_card", model_card),
    ("ipc_headers", ipc_headers),
    ("init_file", init_file),
];

/// Runs the target called `name` on `data`; false if there is no such target.
pub fn run(name: &str, data: &[u8]) -> bool {
    match TARGETS.iter().find(|(n, _)| *n == name) {
        Some((_, f)) => {
            f(data);
            true
        }
        None => false,
    }
}

fn text(data: &[u8]) -> std::borrow::Cow<'_, str> {
    String::from_utf8_lossy(data)
}

/// A KITTI calib file (object layout, every accessor the readers use).
pub fn kitti_calib(data: &[u8]) {
    let calib = CalibFile::parse(Path::new("calib.txt"), &text(data));
    for camera in ["image_2", "image_3"] {
        let _ = object_calib(&calib, camera, 1242, 375);
    }
    let _ = calib.se3_3x4("Tr");
    let _ = calib.se3_r_t("R", "T");
    let _ = calib.rotation("R_rect_00");
    let _ = calib.mat3x4("P_rect_02");
}

/// A KITTI velodyne `.bin` and a nuScenes `.pcd.bin` (float32 records).
pub fn kitti_bin(data: &[u8]) {
    let _ = parse_float_points(Path::new("scan.bin"), data, 4, "float32 x, y, z, reflectance");
    let _ = parse_float_points(Path::new("scan.pcd.bin"), data, 5, "float32 x, y, z, intensity, ring");
}

/// A PCD file: ASCII, binary and binary_compressed (LZF).
pub fn pcd_file(data: &[u8]) {
    let _ = pcd::parse_pcd(Path::new("cloud.pcd"), data);
}

/// One LZF block: the first 4 bytes (little endian, capped at 1 MiB) are the expected size.
pub fn lzf_block(data: &[u8]) {
    if data.len() < 4 {
        return;
    }
    let expected = u32::from_le_bytes([data[0], data[1], data[2], data[3]]) as usize % (1 << 20);
    if let Ok(out) = lzf::decompress(&data[4..], expected) {
        assert_eq!(out.len(), expected, "lzf returned a block of the wrong size");
    }
}

/// nuScenes `calib.json` (the images are taken to be 1600x900).
pub fn nuscenes_json(data: &[u8]) {
    let dims = |_: &Path| Ok::<_, SourceError>((1600, 900));
    for camera in [None, Some("CAM_BACK_LEFT")] {
        let _ = NuScenesSample::parse(Path::new("."), Path::new("calib.json"), &text(data), camera, dims);
    }
}

/// A rig file for the synthetic world.
pub fn rig_toml(data: &[u8]) {
    if let Ok(rig) = Rig::parse("rig.toml", &text(data)) {
        let _ = rig.camera_from_lidar();
    }
}

/// A deploy file (parse, check, every stage's command line).
pub fn deploy_toml(data: &[u8]) {
    if let Ok(d) = Deploy::parse(Path::new("deploy.toml"), &text(data)) {
        for stage in crate::supervisor::STAGES {
            let _ = d.stage_args(stage, Path::new("run"), Path::new("init.txt"));
        }
        let _ = crate::supervisor::deploy_toml(&d);
    }
}

/// An extrinsic file (`--init`, a deploy's `init`): 4x4 or 3x4 rows; a valid one must give a
/// finite transform.
pub fn init_file(data: &[u8]) {
    if let Ok(t) = dstcalib::extrinsic_file::parse_extrinsic("init.txt", &text(data)) {
        assert!(t.to_rows().iter().flatten().all(|v| v.is_finite()), "an accepted extrinsic file is not finite");
    }
}

/// A depth model card.
pub fn model_card(data: &[u8]) {
    let _ = ModelCard::parse(Path::new("model.toml"), &text(data));
}

/// Reads a `T` from the front of `data` (zero-filled when short): every wire header is plain
/// numbers, so any bytes are a value of it.
fn header<T: Copy + Default>(data: &[u8]) -> T {
    let mut h = T::default();
    let n = std::mem::size_of::<T>().min(data.len());
    // SAFETY: T is one of the repr(C) wire headers, whose fields are integers, floats and
    // byte arrays (every bit pattern valid); at most size_of::<T>() bytes are written into it.
    unsafe { std::ptr::copy_nonoverlapping(data.as_ptr(), (&mut h as *mut T).cast::<u8>(), n) };
    h
}

/// A wire header as an external publisher could send it: byte 0 picks the stream, bytes
/// 1..5 the payload length (elements), the rest is the header. Validated as the stages do,
/// and when valid, turned into what the stage would use (camera, image view, extrinsic).
pub fn ipc_headers(data: &[u8]) {
    if data.len() < 5 {
        return;
    }
    let len = u32::from_le_bytes([data[1], data[2], data[3], data[4]]) as usize;
    let rest = &data[5..];
    match data[0] % 5 {
        0 => {
            let _ = header::<ScanHeader>(rest).validate(len);
        }
        1 => {
            let h = header::<ImageHeader>(rest);
            if h.validate(len).is_ok() {
                if let Ok(cam) = camera_of_image(&h) {
                    assert_eq!((cam.width, cam.height), (h.width, h.height));
                    // The view over a payload of the validated length (kept small here).
                    if len <= 1 << 16 {
                        let payload = vec![0u8; len];
                        let v = image_view(&h, &payload);
                        assert_eq!((v.width(), v.height()), (h.width, h.height));
                    }
                }
            }
        }
        2 => {
            let h = header::<DepthHeader>(rest);
            for kind in [DEPTH_RELATIVE, DEPTH_METRIC] {
                if h.validate(len, kind).is_ok() {
                    let _ = camera_of_depth(&h);
                }
            }
        }
        3 => {
            let _ = header::<CloudHeader>(rest).validate(len);
        }
        _ => {
            let e = header::<Extrinsic>(rest);
            if e.validate().is_ok() {
                let t = crate::stage::extrinsic_se3(&e);
                let m = t.to_rows();
                assert!(m.iter().flatten().all(|v| v.is_finite()), "a valid extrinsic gave a non-finite transform");
            }
        }
    }
}

/// The bytes of a wire value (for seeds: a valid header to mutate from).
fn bytes_of<T: Copy>(v: &T) -> Vec<u8> {
    // SAFETY: reads size_of::<T>() bytes of a live, initialised value; the wire headers have
    // no padding (their layouts are asserted in ipc_schemas).
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), std::mem::size_of::<T>()) }.to_vec()
}

fn ipc_seed(kind: u8, len: u32, header: Vec<u8>) -> Vec<u8> {
    let mut v = vec![kind];
    v.extend(len.to_le_bytes());
    v.extend(header);
    v
}

/// Built-in seeds per target, each a valid input (`fuzz/run.sh` adds real files from
/// `../shared/data` to the corpora): mutation starts from inputs that reach deep.
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    use ipc_schemas::{SCHEMA_VERSION, STATE_CONVERGED};
    let s = |t: &str| t.as_bytes().to_vec();
    match name {
        "kitti_calib" => vec![s(concat!(
            "P0: 700 0 600 0 0 700 180 0 0 0 1 0\n",
            "P2: 700 0 600 45 0 700 180 -0.3 0 0 1 0.003\n",
            "P3: 700 0 600 -340 0 700 180 2.2 0 0 1 0.003\n",
            "R0_rect: 1 0 0 0 1 0 0 0 1\n",
            "Tr_velo_to_cam: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n",
            "Tr: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n",
            "R: 1 0 0 0 1 0 0 0 1\nT: 0.1 0.2 0.3\ncalib_time: 09-Jan-2012 13:57:47\n",
        ))],
        "kitti_bin" => {
            let floats = [5.0f32, 1.0, -1.5, 0.3, 12.0, -2.0, 0.5, 0.9, f32::NAN, 0.0, 0.0, 0.1, 7.0, 0.0, 0.0, 0.0];
            vec![floats.iter().flat_map(|f| f.to_le_bytes()).collect()]
        }
        "pcd" => {
            let head = |data: &str, n: usize| {
                format!(
                    "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
                )
            };
            let ascii = head("ascii", 2) + "1 2 3 0.5\nnan 0 0 1\n";
            let mut binary = head("binary", 1).into_bytes();
            binary.extend([1.0f32, 2.0, 3.0, 0.5].iter().flat_map(|f| f.to_le_bytes()));
            // One point, column-major, as one LZF literal run of 16 bytes.
            let raw: Vec<u8> = [1.0f32, 2.0, 3.0, 0.5].iter().flat_map(|f| f.to_le_bytes()).collect();
            let mut compressed = head("binary_compressed", 1).into_bytes();
            compressed.extend(17u32.to_le_bytes());
            compressed.extend(16u32.to_le_bytes());
            compressed.push(15);
            compressed.extend(&raw);
            vec![ascii.into_bytes(), binary, compressed]
        }
        // "abc" as a literal run, then a back reference of 3 bytes at offset 3: "abcabc".
        "lzf" => vec![vec![6, 0, 0, 0, 0x02, b'a', b'b', b'c', 0x20, 0x02]],
        "nuscenes_json" => {
            let id = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
            let cam = format!(
                r#"{{"img_path":"a.jpg","timestamp":1.5,"cam2img":[[1266,0,816],[0,1266,491],[0,0,1]],"cam2ego":{id},"lidar2cam_mmdet3d_motion_compensated":{id}}}"#
            );
            vec![s(&format!(
                r#"{{"lidar_path":"l.pcd.bin","lidar_timestamp":1.5,"lidar2ego":{id},"cameras":{{"CAM_FRONT":{cam},"CAM_BACK_LEFT":{cam}}}}}"#
            ))]
        }
        "rig_toml" => dstcalib::synth::RIG_PRESETS
            .iter()
            .filter_map(|(n, _)| dstcalib::synth::rig_preset(n))
            .filter_map(|r| toml::to_string(&r).ok())
            .map(|t| s(&t))
            .collect(),
        "deploy_toml" => vec![
            s(include_str!("../../deploy/synthetic-soak.toml")),
            s(include_str!("../../deploy/kitti-replay.toml")),
            s(include_str!("../../deploy/external-stack.toml")),
        ],
        "model_card" => vec![s(include_str!("../../tests/fixtures/pydnet_card.toml"))],
        "init_file" => vec![
            s("0 -1 0 0.06\n0 0 -1 -0.08\n1 0 0 -0.27\n0 0 0 1\n"),
            s("0, -1, 0, 0.06, 0, 0, -1, -0.08, 1, 0, 0, -0.27\n"),
            s(r#"{"camera_from_lidar": {"matrix": [[0,-1,0,0.06],[0,0,-1,-0.08],[1,0,0,-0.27],[0,0,0,1]]}}"#),
        ],
        "ipc_headers" => {
            let scan = ScanHeader { schema_version: SCHEMA_VERSION, point_count: 100, ..Default::default() };
            let image = ImageHeader::rgb8(64, 32, 60.0, 60.0, 32.0, 16.0);
            let depth = DepthHeader {
                schema_version: SCHEMA_VERSION,
                width: 64,
                height: 32,
                kind: DEPTH_RELATIVE,
                fx: 60.0,
                fy: 60.0,
                cx: 32.0,
                cy: 16.0,
                ..Default::default()
            };
            let cloud = CloudHeader { schema_version: SCHEMA_VERSION, point_count: 10, ..Default::default() };
            let extrinsic = Extrinsic { state: STATE_CONVERGED, translation_m: [0.1, -0.2, 0.3], ..Default::default() };
            vec![
                ipc_seed(0, 100, bytes_of(&scan)),
                ipc_seed(1, 64 * 32 * 3, bytes_of(&image)),
                ipc_seed(2, 64 * 32, bytes_of(&depth)),
                ipc_seed(3, 10, bytes_of(&cloud)),
                ipc_seed(4, 0, bytes_of(&extrinsic)),
            ]
        }
        _ => Vec::new(),
    }
}

#[derive(Debug, clap::Args)]
pub struct SeedsArgs {
    /// The folder to write every fuzz target's seeds into (DIR/<target>/seed-N).
    #[arg(long)]
    pub out: std::path::PathBuf,
}

/// `dstcalib fuzz-seeds --out DIR`: every target's seeds as DIR/<target>/seed-N.
pub fn write_seeds(a: &SeedsArgs) -> anyhow::Result<()> {
    for (name, _) in TARGETS {
        let dir = a.out.join(name);
        std::fs::create_dir_all(&dir)?;
        for (k, s) in seeds(name).iter().enumerate() {
            std::fs::write(dir.join(format!("seed-{k}")), s)?;
        }
    }
    Ok(())
}
