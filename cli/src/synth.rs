//! `dstcalib synth`: writes a synthetic recording in the KITTI raw layout.

use anyhow::{bail, Context, Result};
use clap::Args;
use dstcalib::geometry::UndistortMap;
use dstcalib::sources::{write_synthetic_truth, Source, SynthSource};
use indicatif::{ProgressBar, ProgressStyle};
use std::fmt::Write as _;
use std::path::PathBuf;

pub const SYNTH_HELP: &str = "Rig presets (--rig NAME):
  kitti-left          HDL-64E at 1.73 m, 1242x375 f=721.5 forward camera (KITTI image_02)
  kitti-right         as kitti-left, the camera 0.54 m to the right (KITTI image_03)
  nuscenes-front      HDL-32E at 1.84 m, 1600x900 f=1266 forward camera 0.76 m ahead
  nuscenes-back-left  HDL-32E, 1600x900 f=1257 camera looking back-left (yaw 108.6°)
  argoverse-side      VLP-32C at 1.9 m, 2048x1550 f=1690 camera looking left (yaw 90°)
  argoverse-portrait  VLP-32C, 1550x2048 f=1690 forward portrait camera
  rig-1200x800        VLP-32C at 1.6 m, 1200x800 f=900 forward camera pitched 3° down
  kitti-curve         kitti-left on a 150 m radius left bend
  rig-1920x1200-distorted  VLP-32C, 1920x1200 raw camera with OpenCalib-like distortion
                      (k1 -0.119, k2 0.162); synth writes it undistorted
  nuscenes-back       HDL-32E, 1600x900 f=800 rear camera (yaw 180°), 1.0 m behind the LiDAR
  right-side          VLP-32C at 2.0 m, 1280x720 f=640 camera looking right (yaw -90°), 0.6 m lower
  livox-mid70-indoor  Livox Mid-70-like rosette (70.4° FOV, 10k points per 100 ms) at 1.0 m,
                      1200x800 f=700 camera, indoor corridor with rooms and furniture, 1 m/s

Rig file (--rig FILE.toml; unknown keys are refused):
  name = \"my-rig\"
  lidar = \"hdl-64e\"            # hdl-64e | vlp-32c | hdl-32e | livox-mid70
  lidar-height-m = 1.73
  scene = \"street\"             # street | indoor
  ego-speed-mps = 10.0
  rate-hz = 10.0
  time-offset-s = 0.0          # optional: camera exposes this long after the sweep
  road-curvature-per-m = 0.0   # optional: 1/radius, > 0 bends left
  sweep-motion = false         # optional: ego motion during a sweep (points uncompensated)
  [camera]                     # width height fx fy cx cy [distortion = [k1, k2, p1, p2, k3]]
  width = 1242
  height = 375
  fx = 721.5
  fy = 721.5
  cx = 609.6
  cy = 172.9
  [mount]                      # camera pose in the LiDAR frame (x forward, y left, z up)
  position-m = [0.27, 0.06, -0.08]
  yaw-deg = 0.0                # 0 forward, 90 left, 180 rear
  pitch-down-deg = 0.0
  roll-deg = 0.0
  [simulated-depth]            # optional: this rig's own simulated monocular depth, used
                               # by --depth simulated:FILE.toml (all log-disparity units)
  smooth-amplitude = 0.01      # smooth multiplicative distortion, 0-2
  smooth-cycles = 1.0          # its spatial frequency, cycles across the image
  object-bias = 0.01           # per-object bias (std), 0-3
  flatten-beyond-m = 0.0       # lose depth ordering beyond this range (0 = off)
  noise = 0.005                # smooth per-pixel noise (std), 0-3
  edge-blur-px = 1             # smear across occlusion edges, 0-32 px
  outlier-fraction = 0.13      # share of the image badly wrong, 0-0.5
  outlier-amplitude = 0.55     # how wrong there, 0-3
The ground truth is camera_from_lidar of the mount. By default the LiDAR sweeps from one
pose; sweep-motion = true fires each beam from the pose at its own time.

Simulated monocular depth presets (--depth simulated:PRESET in dar-eval):
  ideal  per-frame scale/shift and a 0.5 % smooth distortion only (Spearman with 1/z: 1.00;
         DAR AbsRel 0.019 on kitti-left)
  good   a 1 % smooth distortion, 1 % per-object bias, 0.5 % noise, 1 px edge smear, and 13 %
         of the image in regions that are badly wrong (discs 12-40 px, log-disparity off by
         +-0.55 on average: glass, reflections, shadows): the heavy-tailed errors of a good
         network (Spearman with 1/z: 0.94; DAR AbsRel 0.095 on kitti-left, like Depth Anything
         V2 + DAR on KITTI: 0.087)
  weak   45 % distortion, 90 % object bias, no ordering beyond 14 m (Spearman 0.53, like
         PyDNet on the shared KITTI drive; DAR loses to least squares, as there)

The output folder is a KITTI raw drive (calib/, image_02/data, velodyne_points/data) that
`kitti-raw:DIR` reads unchanged, plus depth_exact/data/*.bin (float32 metres),
object_id/data/*.png (16-bit) and ground_truth.json. The same frames are available without
writing as the source spec synth:RIG[,seed=S][,frames=N].";

#[derive(Debug, Args)]
#[command(after_help = SYNTH_HELP)]
pub struct SynthArgs {
    /// Rig preset or a TOML rig file (both below).
    #[arg(long)]
    pub rig: String,
    /// Frames to write.
    #[arg(long, default_value_t = 30)]
    pub frames: usize,
    /// Seed of the world (the same seed writes byte-identical files).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (created; must be empty or absent).
    #[arg(long)]
    pub out: PathBuf,
}

fn row(v: &[f64]) -> String {
    v.iter().map(|x| format!("{x:.12e}")).collect::<Vec<_>>().join(" ")
}

pub fn run(args: &SynthArgs) -> Result<()> {
    if args.out.exists() && std::fs::read_dir(&args.out).map(|mut d| d.next().is_some()).unwrap_or(true) {
        bail!("{} exists and is not empty: choose a new folder", args.out.display());
    }
    let src = SynthSource::open(&format!("{},seed={},frames={}", args.rig, args.seed, args.frames), None)
        .with_context(|| format!("rig {:?}", args.rig))?;
    let rig = src.world().rig.clone();
    let out = &args.out;
    for d in ["calib", "image_02/data", "velodyne_points/data"] {
        std::fs::create_dir_all(out.join(d)).with_context(|| format!("creating {}", out.join(d).display()))?;
    }
    // Calibration such that the KITTI reader's [I | K^-1 P[:,3]] * R_rect_00 * [R | T]
    // gives the ground truth exactly: R_rect_00 = I, P_rect_02 = [K | 0].
    let gt = rig.camera_from_lidar();
    let m = gt.to_matrix4();
    let r: Vec<f64> = (0..3).flat_map(|i| (0..3).map(move |j| (i, j))).map(|(i, j)| m[(i, j)]).collect();
    let t = [m[(0, 3)], m[(1, 3)], m[(2, 3)]];
    std::fs::write(
        out.join("calib/calib_velo_to_cam.txt"),
        format!("calib_time: synthetic\nR: {}\nT: {}\n", row(&r), row(&t)),
    )?;
    let c = rig.camera;
    let mut c2c = String::from("calib_time: synthetic\n");
    let k = [c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    writeln!(c2c, "R_rect_00: {}", row(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]))?;
    writeln!(c2c, "S_rect_02: {} {}", c.width, c.height)?;
    writeln!(c2c, "P_rect_02: {}", row(&k))?;
    std::fs::write(out.join("calib/calib_cam_to_cam.txt"), c2c)?;
    let gt_json = serde_json::json!({
        "rig": rig,
        "seed": args.seed,
        "frames": args.frames,
        "camera_from_lidar": {"matrix": gt.to_rows(), "quaternion_wxyz": gt.quaternion_wxyz(), "translation_m": [t[0], t[1], t[2]]},
    });
    std::fs::write(out.join("ground_truth.json"), serde_json::to_string_pretty(&gt_json)?)?;
    let bar = ProgressBar::new(args.frames as u64);
    bar.set_style(
        ProgressStyle::with_template("synth {bar:30} {pos}/{len} frames, {elapsed} ({eta} left)")
            .expect("valid template"),
    );
    let mut stamps = String::new();
    // The KITTI layout is rectified: a distorted rig's images and truth are written
    // undistorted (same K), and the calibration carries no distortion.
    let undistort = c.has_distortion().then(|| UndistortMap::new(&c));
    for i in 0..args.frames {
        let mut f = src.frame(i)?;
        if let Some(map) = &undistort {
            let mut img = image::RgbImage::new(c.width, c.height);
            map.apply(&f.image, &mut img).map_err(anyhow::Error::msg)?;
            f.image = img;
            f.synthetic = f.synthetic.as_ref().map(|t| t.undistorted(map));
        }
        let name = format!("{i:010}");
        let bin: Vec<u8> =
            f.points.iter().flat_map(|p| [p.x, p.y, p.z, p.intensity]).flat_map(f32::to_le_bytes).collect();
        std::fs::write(out.join(format!("velodyne_points/data/{name}.bin")), bin)?;
        f.image.save(out.join(format!("image_02/data/{name}.png"))).context("writing PNG")?;
        write_synthetic_truth(out, &name, f.synthetic.as_ref().expect("synthetic frames carry truth"))?;
        writeln!(stamps, "{}", f.lidar_stamp_ns.unwrap_or(0))?;
        bar.inc(1);
    }
    std::fs::write(out.join("timestamps_ns.txt"), stamps)?;
    bar.finish_and_clear();
    println!(
        "wrote {} frames of {} to {} (read it as kitti-raw:{})",
        args.frames,
        rig.name,
        out.display(),
        out.display()
    );
    Ok(())
}
