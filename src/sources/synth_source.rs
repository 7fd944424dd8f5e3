//! `synth:RIG[,seed=S][,frames=N]`: frames generated on the fly by the synthetic world,
//! deterministic by seed; and the exact-depth files a written synthetic folder carries.

use super::{Frame, Reference, Source, SourceError};
use crate::synth::{simulate_disparity, MonoSimParams, Rig, SynthFrame, SyntheticTruth, World};
use image::{ImageBuffer, Luma};
use std::path::Path;
use std::sync::Mutex;

pub const SYNTH_CONVENTION: &str = "synthetic ground truth (exact)";

pub struct SynthSource {
    world: World,
    frames: usize,
    scratch: Mutex<SynthFrame>,
}

impl SynthSource {
    /// `text` is what follows `synth:`: a rig preset name or a TOML rig file, then optional `,seed=S` and
    /// `,frames=N` (default seed 0, 100 frames).
    pub fn open(text: &str, camera: Option<&str>) -> Result<Self, SourceError> {
        let bad = |detail: String| SourceError::BadSpec { spec: format!("synth:{text}"), detail };
        if let Some(c) = camera {
            return Err(SourceError::UnknownCamera {
                name: c.to_string(),
                available: vec!["(one camera per rig; pick the rig instead)".into()],
            });
        }
        let mut parts = text.split(',');
        let name = parts.next().unwrap_or_default();
        let rig = Rig::from_name_or_file(name).map_err(|e| bad(e.to_string()))?;
        let (mut seed, mut frames) = (0u64, 100usize);
        for p in parts {
            match p.split_once('=') {
                Some(("seed", v)) => seed = v.parse().map_err(|_| bad(format!("seed {v:?} is not a whole number")))?,
                Some(("frames", v)) => {
                    frames = v
                        .parse()
                        .ok()
                        .filter(|n| *n > 0)
                        .ok_or_else(|| bad(format!("frames {v:?} is not a positive number")))?
                }
                _ => return Err(bad(format!("unknown option {p:?}; expected seed=S or frames=N"))),
            }
        }
        Ok(Self { world: World::new(rig, seed), frames, scratch: Mutex::new(SynthFrame::default()) })
    }

    pub fn world(&self) -> &World {
        &self.world
    }
}

impl Source for SynthSource {
    fn describe(&self) -> String {
        format!("synth:{},seed={}", self.world.rig.name, self.world.seed)
    }
    fn len(&self) -> usize {
        self.frames
    }
    fn frame(&self, index: usize) -> Result<Frame, SourceError> {
        if index >= self.frames {
            return Err(SourceError::FrameOutOfRange { index, len: self.frames });
        }
        let mut f = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        self.world.frame(index, &mut f);
        Ok(Frame {
            index,
            name: format!("{index:010}"),
            points: f.points.clone(),
            dropped_nonfinite: 0,
            image: f.image.clone(),
            camera: self.world.rig.camera,
            reference: Some(Reference {
                camera_from_lidar: self.world.rig.camera_from_lidar(),
                convention: SYNTH_CONVENTION.into(),
                alternatives: vec![],
            }),
            lidar_stamp_ns: Some(f.stamp_ns),
            camera_stamp_ns: Some(f.stamp_ns),
            synthetic: Some(f.truth.clone()),
        })
    }
}

/// Writes `depth_exact/data/NAME.bin` (float32 LE, row-major, metres, 0 = sky) and
/// `object_id/data/NAME.png` (16-bit) under `dir`.
pub fn write_synthetic_truth(dir: &Path, name: &str, truth: &SyntheticTruth) -> std::io::Result<()> {
    let d = dir.join("depth_exact/data");
    let o = dir.join("object_id/data");
    std::fs::create_dir_all(&d)?;
    std::fs::create_dir_all(&o)?;
    let bytes: Vec<u8> = truth.depth_m.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(d.join(format!("{name}.bin")), bytes)?;
    let img: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(truth.width, truth.height, truth.object_id.clone()).expect("size matches");
    img.save(o.join(format!("{name}.png"))).map_err(std::io::Error::other)
}

/// Reads what [`write_synthetic_truth`] wrote, if present (None when the folder has no
/// `depth_exact/`).
pub fn read_synthetic_truth(
    dir: &Path,
    name: &str,
    width: u32,
    height: u32,
) -> Result<Option<SyntheticTruth>, SourceError> {
    let d = dir.join("depth_exact/data").join(format!("{name}.bin"));
    if !d.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(&d).map_err(|e| SourceError::io(&d, &e))?;
    let n = (width * height) as usize;
    if bytes.len() != 4 * n {
        return Err(SourceError::Truncated {
            path: d,
            len: bytes.len(),
            record: 4 * n,
            layout: "float32 depth per pixel of the image",
        });
    }
    let depth_m = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let o = dir.join("object_id/data").join(format!("{name}.png"));
    let object_id = match image::open(&o) {
        Ok(img) => img.to_luma16().into_raw(),
        Err(_) => vec![1; n],
    };
    if object_id.len() != n {
        return Err(SourceError::ImageSize { path: o, found: (0, 0), expected: (width, height) });
    }
    Ok(Some(SyntheticTruth { width, height, depth_m, object_id }))
}

/// The honesty measure of a simulated-depth preset: Spearman rank correlation of the simulated
/// disparity with the true inverse depth at the pixels the LiDAR hits at the reference, on one
/// synthetic frame. True inverse depth is the exact camera depth there (the LiDAR's own range
/// differs at occlusion edges: it sees from 0.27 m behind the camera). None without the
/// synthetic truth or the reference.
pub fn spearman_at_lidar_pixels(frame: &super::Frame, params: &MonoSimParams) -> Option<f64> {
    let truth = frame.synthetic.as_ref()?;
    let reference = frame.reference.as_ref()?;
    let mut disp = Vec::new();
    simulate_disparity(truth, params, frame.index as u64, &mut disp);
    let mut zb = crate::geometry::ZBuffer::new(1, 1);
    crate::geometry::project_zbuffer(&frame.points, &reference.camera_from_lidar, &frame.camera, &mut zb);
    let (mut sim, mut inv) = (Vec::new(), Vec::new());
    for (pix, _, _) in zb.iter_filled() {
        let z = truth.depth_m[pix];
        if z > 0.0 {
            sim.push(f64::from(disp[pix]));
            inv.push(1.0 / f64::from(z));
        }
    }
    Some(crate::metrics::spearman(&sim, &inv))
}
