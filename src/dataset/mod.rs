//! Training pairs for the single-branch evaluation module (docs/method.md §4), on disk: sharded binary
//! files and a JSON manifest. `dstcalib dataset` writes them; the trainer (`models/trainer`)
//! reads them through [`Dataset`].
//!
//! A pair keeps only what the difference map reads: D is zero wherever the LiDAR side (LDP)
//! is empty, so a record stores the LDP's filled pixels with the camera side's depth (CDP) at
//! each (0 = none), plus the pair's two transforms and a few of the frame's LiDAR points (in the
//! real camera frame) for the point-cloud loss. ~15k pixels x 12 bytes per pair instead of
//! 1.5 MB of dense f32; the channel split (e_tar) and scales are applied at load, so one
//! dataset serves models with different e_tar.
//!
//! Shard layout (little-endian): magic `DSTCDS01`, u32 version, u32 width, u32 height, u32
//! record count, then records: u32 frame, u32 pair, 6 f64 T_cam (rotation vector rad,
//! translation m), 6 f64 T_lidar, u32 n, n u32 pixel indices, n f32 LDP, n f32 CDP, u32 m,
//! 3m f32 points.

use crate::diffmap::{difference_map_sparse, AugmentConfig, DiffMapConfig};
use crate::geometry::{PinholeCamera, Se3};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

mod render;
pub use render::PairRenderer;

pub const SHARD_MAGIC: &[u8; 8] = b"DSTCDS01";

/// The camera depth cloud Q the training pairs are rendered from: every `q_stride`-th pixel
/// (default 1), metric depth up to 80 m. The manifest records the stride, the exported model
/// carries it (`dstcalib.sb.camera_cloud`), and the run-time module ([`crate::sb`]) builds Q
/// the same way, so the network sees at run time the Q it was trained on. Stride 2 left ~65 %
/// of the LiDAR pixels without a camera depth in the 600 px virtual camera (KITTI's f is
/// 721 px: a stride-2 Q has ~0.36 points per virtual pixel).
pub const DEFAULT_Q_STRIDE: usize = 1;
/// What models exported before the stride was recorded were trained with.
pub const LEGACY_Q_STRIDE: usize = 2;
fn legacy_q_stride() -> usize {
    LEGACY_Q_STRIDE
}
pub fn camera_cloud_config(q_stride: usize) -> crate::geometry::CameraCloudConfig {
    crate::geometry::CameraCloudConfig { q_stride, max_depth_m: 80.0 }
}
pub const SHARD_VERSION: u32 = 1;
pub const MANIFEST_SCHEMA: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";

/// Why a dataset could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {why}", path.display())]
    Format { path: PathBuf, why: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.to_path_buf(), source }
}

/// One training pair.
#[derive(Debug, Clone, PartialEq)]
pub struct PairRecord {
    pub frame: u32,
    pub pair: u32,
    /// Virtual camera from real camera.
    pub t_cam: Se3,
    /// Virtual LiDAR view from real camera.
    pub t_lidar: Se3,
    /// Pixel indices (row-major in the virtual camera) where the LDP has a point.
    pub pixels: Vec<u32>,
    /// LDP depth at each pixel, metres.
    pub ldp_m: Vec<f32>,
    /// CDP depth at each pixel, metres; 0 = the camera side has no depth there.
    pub cdp_m: Vec<f32>,
    /// A subsample of the frame's LiDAR points in the real camera frame (for L_cloud).
    pub points: Vec<[f32; 3]>,
}

impl PairRecord {
    /// The target: the correction ΔT with ΔT * T_lidar = T_cam (virtual LiDAR view to virtual
    /// camera), as (rotation vector rad, translation m).
    pub fn target(&self) -> [f32; 6] {
        se3_to_xi(&(self.t_cam * self.t_lidar.inverse()))
    }

    /// The dense difference map (3 x H x W, channel-major) of this pair into `out`.
    pub fn difference_map(&self, width: u32, height: u32, config: &DiffMapConfig, out: &mut [f32]) {
        difference_map_sparse(width, height, &self.pixels, &self.ldp_m, &self.cdp_m, config, out);
    }

    fn write(&self, w: &mut impl Write) -> std::io::Result<()> {
        w.write_all(&self.frame.to_le_bytes())?;
        w.write_all(&self.pair.to_le_bytes())?;
        for v in se3_to_xi64(&self.t_cam).iter().chain(se3_to_xi64(&self.t_lidar).iter()) {
            w.write_all(&v.to_le_bytes())?;
        }
        w.write_all(&(self.pixels.len() as u32).to_le_bytes())?;
        for p in &self.pixels {
            w.write_all(&p.to_le_bytes())?;
        }
        for v in self.ldp_m.iter().chain(self.cdp_m.iter()) {
            w.write_all(&v.to_le_bytes())?;
        }
        w.write_all(&(self.points.len() as u32).to_le_bytes())?;
        for p in &self.points {
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        Ok(())
    }
}

/// (rotation vector, translation) of a transform, f32.
pub fn se3_to_xi(t: &Se3) -> [f32; 6] {
    se3_to_xi64(t).map(|v| v as f32)
}

fn se3_to_xi64(t: &Se3) -> [f64; 6] {
    let r = t.rotation_vector();
    let p = t.translation();
    [r.x, r.y, r.z, p.x, p.y, p.z]
}

/// The transform of (rotation vector rad, translation m).
pub fn xi_to_se3(xi: &[f64; 6]) -> Se3 {
    Se3::from_rotation_vector(Vector3::new(xi[0], xi[1], xi[2]), Vector3::new(xi[3], xi[4], xi[5]))
}

/// Where a dataset anchors the camera depth (DAR, docs/method.md §3) to the scan.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DarAnchor {
    /// Once per frame, with the scan at the reference extrinsic: the camera depth is as right
    /// as DAR can make it, whatever the pair's misalignment.
    #[default]
    Reference,
    /// Once per pair, with the scan at the pair's start in the real camera
    /// ([`crate::diffmap::AugmentDraw::start_in_real_camera`]), as the run time anchors it at its initial
    /// guess: the camera depth then absorbs what DAR's monotone map can of the misalignment
    /// (a forward offset shifts every depth alike), and the network trains on what it will see.
    Start,
}

impl DarAnchor {
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "reference" => Ok(Self::Reference),
            "start" => Ok(Self::Start),
            other => Err(format!("{other:?}: expected reference or start")),
        }
    }

    /// Where DAR is anchored, in words ("refined by DAR at ...").
    pub fn describe(self) -> &'static str {
        match self {
            Self::Reference => "the reference",
            Self::Start => "each pair's start",
        }
    }
}

/// One shard as the manifest lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    pub records: usize,
    pub bytes: u64,
    /// FNV-1a 64 of the file, hex.
    pub hash: String,
}

/// The dataset's manifest: what made it, and what it holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub schema: u32,
    pub dstcalib_version: String,
    /// The recording (`--source`) and its rig, as the reader describes them.
    pub source: String,
    /// The camera depth (simulated preset or depth model), refined by DAR where `dar_at` says.
    pub depth: String,
    /// Where DAR's anchors come from (manifests written before it was recorded: the reference).
    #[serde(default)]
    pub dar_at: DarAnchor,
    pub augment: AugmentConfig,
    pub virtual_camera: PinholeCamera,
    pub seed: u64,
    pub frames: Vec<usize>,
    pub pairs_per_frame: usize,
    pub points_per_pair: usize,
    pub records: usize,
    /// Pairs left out: the LiDAR side had too few pixels (fewer than `min_pixels`), or (DAR at
    /// each pair's start) DAR gave no camera depth there.
    pub skipped: usize,
    pub min_pixels: usize,
    /// Q's pixel stride (manifests written before it was recorded used 2).
    #[serde(default = "legacy_q_stride")]
    pub q_stride: usize,
    pub shards: Vec<ShardEntry>,
    /// FNV-1a 64 over the shards' hashes in order, hex: the dataset hash a model card names.
    pub hash: String,
}

/// FNV-1a 64.
pub fn fnv1a64(bytes: &[u8], mut h: u64) -> u64 {
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// Writes records into shards of `shard_size` records under `dir`.
pub struct DatasetWriter {
    dir: PathBuf,
    width: u32,
    height: u32,
    shard_size: usize,
    pending: Vec<u8>,
    pending_records: usize,
    shards: Vec<ShardEntry>,
}

impl DatasetWriter {
    pub fn create(dir: &Path, virtual_camera: &PinholeCamera, shard_size: usize) -> Result<Self, DatasetError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        if dir.join(MANIFEST_FILE).exists() {
            return Err(DatasetError::Format {
                path: dir.to_path_buf(),
                why: "already holds a dataset (manifest.json); choose an empty folder or remove it".into(),
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            width: virtual_camera.width,
            height: virtual_camera.height,
            shard_size: shard_size.max(1),
            pending: Vec::new(),
            pending_records: 0,
            shards: Vec::new(),
        })
    }

    pub fn push(&mut self, r: &PairRecord) -> Result<(), DatasetError> {
        r.write(&mut self.pending).expect("writing to memory");
        self.pending_records += 1;
        if self.pending_records >= self.shard_size {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), DatasetError> {
        if self.pending_records == 0 {
            return Ok(());
        }
        let name = format!("shard-{:05}.bin", self.shards.len());
        let path = self.dir.join(&name);
        let mut bytes = Vec::with_capacity(self.pending.len() + 24);
        bytes.extend_from_slice(SHARD_MAGIC);
        for v in [SHARD_VERSION, self.width, self.height, self.pending_records as u32] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&self.pending);
        crate::checkpoint::write_atomic(&path, &bytes).map_err(io_err(&path))?;
        self.shards.push(ShardEntry {
            file: name,
            records: self.pending_records,
            bytes: bytes.len() as u64,
            hash: format!("{:016x}", fnv1a64(&bytes, FNV_OFFSET)),
        });
        self.pending.clear();
        self.pending_records = 0;
        Ok(())
    }

    /// Writes the last shard and the manifest (`manifest` without its shards, counts and
    /// hash, which this fills in).
    pub fn finish(mut self, mut manifest: Manifest) -> Result<Manifest, DatasetError> {
        self.flush()?;
        manifest.records = self.shards.iter().map(|s| s.records).sum();
        let mut h = FNV_OFFSET;
        for s in &self.shards {
            h = fnv1a64(s.hash.as_bytes(), h);
        }
        manifest.hash = format!("{h:016x}");
        manifest.shards = self.shards;
        let path = self.dir.join(MANIFEST_FILE);
        let text = serde_json::to_string_pretty(&manifest).expect("manifest serialises");
        crate::checkpoint::write_atomic(&path, text.as_bytes()).map_err(io_err(&path))?;
        Ok(manifest)
    }
}

/// An empty manifest of this build: schema, version, the virtual camera and Q's stride as
/// `dstcalib dataset` writes them. [`DatasetWriter::finish`] fills `records`, `shards` and
/// `hash`; a caller sets what made the dataset and leaves the rest (`..Default::default()`), so
/// a field added to the manifest is not one more literal to mend in every test.
impl Default for Manifest {
    fn default() -> Self {
        Self {
            schema: MANIFEST_SCHEMA,
            dstcalib_version: env!("CARGO_PKG_VERSION").into(),
            source: String::new(),
            depth: String::new(),
            dar_at: DarAnchor::default(),
            augment: AugmentConfig::default(),
            virtual_camera: PinholeCamera::virtual_camera(),
            seed: 0,
            frames: vec![],
            pairs_per_frame: 0,
            points_per_pair: 0,
            records: 0,
            skipped: 0,
            min_pixels: 0,
            q_stride: DEFAULT_Q_STRIDE,
            shards: vec![],
            hash: String::new(),
        }
    }
}

/// A dataset on disk.
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl Dataset {
    /// Reads and checks the manifest (schema, shard files present with their sizes).
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| DatasetError::Format { path: path.clone(), why: format!("not JSON: {e}") })?;
        let schema = value.get("schema").and_then(|v| v.as_u64());
        if schema != Some(u64::from(MANIFEST_SCHEMA)) {
            return Err(DatasetError::Format {
                path,
                why: format!(
                    "manifest schema {schema:?}, this dstcalib reads schema {MANIFEST_SCHEMA}: write the dataset again with this version"
                ),
            });
        }
        let manifest: Manifest = serde_json::from_value(value)
            .map_err(|e| DatasetError::Format { path: path.clone(), why: format!("manifest: {e}") })?;
        for s in &manifest.shards {
            let p = dir.join(&s.file);
            let len = std::fs::metadata(&p).map_err(io_err(&p))?.len();
            if len != s.bytes {
                return Err(DatasetError::Format {
                    path: p,
                    why: format!("{len} bytes, the manifest says {} (truncated or replaced?)", s.bytes),
                });
            }
        }
        Ok(Self { dir: dir.to_path_buf(), manifest })
    }

    /// Every record of shard `k`, checking its header against the manifest.
    pub fn read_shard(&self, k: usize) -> Result<Vec<PairRecord>, DatasetError> {
        let entry = &self.manifest.shards[k];
        let path = self.dir.join(&entry.file);
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        let fmt = |why: String| DatasetError::Format { path: path.clone(), why };
        let mut r = &bytes[..];
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic).map_err(|_| fmt("shorter than its header".into()))?;
        if &magic != SHARD_MAGIC {
            return Err(fmt("not a dstcalib dataset shard (bad magic)".into()));
        }
        let version = read_u32(&mut r).map_err(|_| fmt("shorter than its header".into()))?;
        if version != SHARD_VERSION {
            return Err(fmt(format!("shard version {version}, this dstcalib reads {SHARD_VERSION}")));
        }
        let (w, h, n) = (read_u32(&mut r), read_u32(&mut r), read_u32(&mut r));
        let (w, h, n) = match (w, h, n) {
            (Ok(w), Ok(h), Ok(n)) => (w, h, n as usize),
            _ => return Err(fmt("shorter than its header".into())),
        };
        let vc = &self.manifest.virtual_camera;
        if (w, h) != (vc.width, vc.height) || n != entry.records {
            return Err(fmt(format!(
                "header says {w}x{h}, {n} records; the manifest says {}x{}, {}",
                vc.width, vc.height, entry.records
            )));
        }
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            out.push(read_record(&mut r, w * h).map_err(|why| fmt(format!("record {i}: {why}")))?);
        }
        if !r.is_empty() {
            return Err(fmt(format!("{} bytes after the last record", r.len())));
        }
        Ok(out)
    }

    /// Recomputes every shard's hash and compares it with the manifest.
    pub fn verify(&self) -> Result<(), DatasetError> {
        for s in &self.manifest.shards {
            let p = self.dir.join(&s.file);
            let bytes = std::fs::read(&p).map_err(io_err(&p))?;
            let h = format!("{:016x}", fnv1a64(&bytes, FNV_OFFSET));
            if h != s.hash {
                return Err(DatasetError::Format { path: p, why: format!("hash {h}, the manifest says {}", s.hash) });
            }
        }
        Ok(())
    }
}

fn read_u32(r: &mut &[u8]) -> std::io::Result<u32> {
    let mut b = [0u8; 4];
    r.read_exact(&mut b)?;
    Ok(u32::from_le_bytes(b))
}

fn read_f32s(r: &mut &[u8], n: usize) -> std::io::Result<Vec<f32>> {
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let mut b = [0u8; 4];
        r.read_exact(&mut b)?;
        out.push(f32::from_le_bytes(b));
    }
    Ok(out)
}

fn read_record(r: &mut &[u8], pixels: u32) -> Result<PairRecord, String> {
    let short = |_| "truncated".to_string();
    let frame = read_u32(r).map_err(short)?;
    let pair = read_u32(r).map_err(short)?;
    let mut xi = [0f64; 12];
    for v in &mut xi {
        let mut b = [0u8; 8];
        r.read_exact(&mut b).map_err(short)?;
        *v = f64::from_le_bytes(b);
    }
    if xi.iter().any(|v| !v.is_finite()) {
        return Err("a transform is not finite".into());
    }
    let t_cam = xi_to_se3(&xi[..6].try_into().expect("6"));
    let t_lidar = xi_to_se3(&xi[6..].try_into().expect("6"));
    let n = read_u32(r).map_err(short)? as usize;
    if n > pixels as usize || n * 12 > r.len() {
        return Err(format!("truncated or damaged: {n} pixels, more than the image or the file holds"));
    }
    let mut idx = Vec::with_capacity(n);
    for _ in 0..n {
        let p = read_u32(r).map_err(short)?;
        if p >= pixels {
            return Err(format!("pixel index {p} outside the {pixels}-pixel image"));
        }
        idx.push(p);
    }
    let ldp = read_f32s(r, n).map_err(short)?;
    let cdp = read_f32s(r, n).map_err(short)?;
    if ldp.iter().chain(cdp.iter()).any(|v| !v.is_finite() || *v < 0.0) {
        return Err("a depth is negative or not finite".into());
    }
    let m = read_u32(r).map_err(short)? as usize;
    if m * 12 > r.len() {
        return Err(format!("truncated or damaged: {m} points, more than the file holds"));
    }
    let flat = read_f32s(r, 3 * m).map_err(short)?;
    let points = flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    Ok(PairRecord { frame, pair, t_cam, t_lidar, pixels: idx, ldp_m: ldp, cdp_m: cdp, points })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(k: u32) -> PairRecord {
        PairRecord {
            frame: k,
            pair: 2 * k,
            t_cam: Se3::from_rotation_vector(Vector3::new(0.01, -0.02, 0.03), Vector3::new(0.1, 0.2, -0.3)),
            t_lidar: Se3::from_rotation_vector(Vector3::new(-0.04, 0.0, 0.05), Vector3::new(-0.2, 0.0, 0.4)),
            pixels: vec![0, 7, 1000 + k],
            ldp_m: vec![5.0, 10.0, 20.5],
            cdp_m: vec![0.0, 10.05, 18.0],
            points: vec![[1.0, 2.0, 3.0]; 4],
        }
    }

    fn manifest() -> Manifest {
        Manifest {
            dstcalib_version: "test".into(),
            source: "test".into(),
            depth: "test".into(),
            dar_at: DarAnchor::Start,
            frames: vec![0],
            pairs_per_frame: 5,
            points_per_pair: 4,
            q_stride: 1,
            ..Default::default()
        }
    }

    /// Records come back bit for bit across shard boundaries (catches a field written and read
    /// in different orders, or a lost last shard).
    #[test]
    fn records_round_trip_across_shards() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = DatasetWriter::create(dir.path(), &PinholeCamera::virtual_camera(), 2).unwrap();
        let recs: Vec<_> = (0..5).map(record).collect();
        for r in &recs {
            w.push(r).unwrap();
        }
        let m = w.finish(manifest()).unwrap();
        assert_eq!(m.records, 5);
        assert_eq!(m.shards.len(), 3);
        let ds = Dataset::open(dir.path()).unwrap();
        ds.verify().unwrap();
        let back: Vec<_> = (0..3).flat_map(|k| ds.read_shard(k).unwrap()).collect();
        assert_eq!(back.len(), 5);
        for (a, b) in recs.iter().zip(&back) {
            assert_eq!(
                (a.frame, a.pair, &a.pixels, &a.ldp_m, &a.cdp_m, &a.points),
                (b.frame, b.pair, &b.pixels, &b.ldp_m, &b.cdp_m, &b.points)
            );
            assert!(a.t_cam.compose(&b.t_cam.inverse()).angle_deg() < 1e-9);
            let t = a.target();
            let u = b.target();
            assert!(t.iter().zip(u.iter()).all(|(x, y)| (x - y).abs() < 1e-6));
        }
    }

    /// A truncated shard, a changed byte, an unknown schema and a folder that already holds a
    /// dataset are each refused with the file named (catches silent short reads).
    #[test]
    fn damaged_datasets_are_refused_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = DatasetWriter::create(dir.path(), &PinholeCamera::virtual_camera(), 10).unwrap();
        for k in 0..3 {
            w.push(&record(k)).unwrap();
        }
        w.finish(manifest()).unwrap();
        assert!(DatasetWriter::create(dir.path(), &PinholeCamera::virtual_camera(), 10).is_err());
        let shard = dir.path().join("shard-00000.bin");
        let bytes = std::fs::read(&shard).unwrap();
        // A flipped byte in a depth: sizes agree, the hash does not.
        let mut flipped = bytes.clone();
        let at = flipped.len() - 20;
        flipped[at] ^= 0x40;
        std::fs::write(&shard, &flipped).unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        assert!(ds.verify().unwrap_err().to_string().contains("hash"));
        // Truncated: the manifest's size check names it.
        std::fs::write(&shard, &bytes[..bytes.len() - 7]).unwrap();
        let e = Dataset::open(dir.path()).err().unwrap().to_string();
        assert!(e.contains("shard-00000.bin") && e.contains("truncated"), "{e}");
        // Truncated inside a record with a manifest that agrees: the record is named.
        std::fs::write(&shard, &bytes[..bytes.len() - 7]).unwrap();
        let mut ds = Dataset { dir: dir.path().to_path_buf(), manifest: manifest() };
        ds.manifest.shards =
            vec![ShardEntry { file: "shard-00000.bin".into(), records: 3, bytes: 0, hash: String::new() }];
        let e = ds.read_shard(0).unwrap_err().to_string();
        assert!(e.contains("record 2") && e.contains("truncated"), "{e}");
        // Unknown schema.
        let mpath = dir.path().join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&mpath).unwrap().replace("\"schema\": 1", "\"schema\": 9");
        std::fs::write(&mpath, text).unwrap();
        let e = Dataset::open(dir.path()).err().unwrap().to_string();
        assert!(e.contains("schema"), "{e}");
    }
}
