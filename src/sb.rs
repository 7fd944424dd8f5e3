//! The learned evaluation module at run time (docs/method.md §6): the single-branch network exported by
//! `models/trainer`, on tract. Per frame: LDP from T_init * P and CDP from Q (the camera depth
//! cloud) in the model's virtual camera, the difference map, the network's correction ΔT,
//! T* = ΔT * T_init; optionally iterated (render again at T*). SB* averages the per-frame
//! estimates of a window with the self-consistency score of docs/method.md §8.

use crate::diffmap::{difference_map, DiffMapConfig};
use crate::geometry::{project_zbuffer, PinholeCamera, Se3, ZBuffer};
use crate::nn::{onnx_metadata, onnx_metadata_bytes, Network, NetworkError};
use crate::pose::supervised_score;
use ipc_schemas::PointXYZI;
use nalgebra::Vector3;
use std::path::{Path, PathBuf};

/// The metadata schema this runtime reads (`dstcalib.sb.schema`).
pub const SB_SCHEMA: &str = "1";

/// The ONNX metadata keys of an exported evaluation module: what `models/trainer` writes and
/// [`EvalModule`] reads, from this one place.
pub mod meta {
    pub const META_SCHEMA: &str = "dstcalib.sb.schema";
    pub const META_VIRTUAL_CAMERA: &str = "dstcalib.sb.virtual_camera";
    pub const META_DIFFMAP: &str = "dstcalib.sb.diffmap";
    pub const META_OUTPUT: &str = "dstcalib.sb.output";
    pub const META_TRAINING: &str = "dstcalib.sb.training";
    pub const META_DATASETS: &str = "dstcalib.sb.datasets";
    pub const META_CAMERA_CLOUD: &str = "dstcalib.sb.camera_cloud";
}

#[derive(Debug, thiserror::Error)]
pub enum SbError {
    #[error(transparent)]
    Network(#[from] NetworkError),
    #[error("{}: {why}", path.display())]
    Metadata { path: PathBuf, why: String },
    #[error("the network's output is not a finite correction: {0:?}")]
    NotFinite([f32; 6]),
}

/// A loaded evaluation module and its rendering buffers.
pub struct EvalModule {
    pub path: PathBuf,
    pub virtual_camera: PinholeCamera,
    pub diffmap: DiffMapConfig,
    /// How Q is built for this module (`dstcalib.sb.camera_cloud`; models exported before the
    /// key existed were trained on a stride-2 Q).
    pub camera_cloud: crate::geometry::CameraCloudConfig,
    /// Where the virtual camera sits relative to the real one (docs/method.md §4's T_cam; identity in
    /// deployment). Evaluations move it to test the paper's double-sided protocol, where the
    /// initial extrinsic and the virtual camera are both perturbed (`eval --second-draw`); set
    /// with [`Self::set_virtual_from_camera`], which moves the refiner's too.
    virtual_from_camera: Se3,
    /// A second module for the rounds after the first (a cascade: trained at a smaller rotation
    /// range, where the translation is what remains); None: this module runs every round.
    refiner: Option<Box<EvalModule>>,
    net: Network,
    ldp: ZBuffer,
    cdp: ZBuffer,
    input: Vec<f32>,
}

impl EvalModule {
    /// Loads an exported module; its metadata (schema, virtual camera, difference-map scales)
    /// decides the input, never an assumption.
    pub fn load(path: &Path) -> Result<Self, SbError> {
        let meta = onnx_metadata(path)?;
        Self::with_metadata(path, &meta, |shape| Network::load(path, shape))
    }

    /// The module dstcalib ships (`models/`, inside the binary): the default of the learned
    /// pathways.
    pub fn shipped() -> Result<Self, SbError> {
        let label = Path::new(crate::shipped::SB_NAME);
        let meta = onnx_metadata_bytes(label, crate::shipped::SB_ONNX)?;
        Self::with_metadata(label, &meta, |shape| Network::load_bytes(label, crate::shipped::SB_ONNX, shape))
    }

    /// The module at `path`, or the shipped one when None.
    pub fn load_or_shipped(path: Option<&Path>) -> Result<Self, SbError> {
        match path {
            Some(p) => Self::load(p),
            None => Self::shipped(),
        }
    }

    fn with_metadata(
        path: &Path,
        meta: &[(String, String)],
        load: impl FnOnce(&[usize]) -> Result<Network, NetworkError>,
    ) -> Result<Self, SbError> {
        let get = |k: &str| -> Result<&str, SbError> {
            meta.iter().find(|(key, _)| key == k).map(|(_, v)| v.as_str()).ok_or_else(|| SbError::Metadata {
                path: path.to_path_buf(),
                why: format!("no {k} metadata: not an evaluation module exported by dstcalib_trainer"),
            })
        };
        let schema = get(meta::META_SCHEMA)?;
        if schema != SB_SCHEMA {
            return Err(SbError::Metadata {
                path: path.to_path_buf(),
                why: format!("metadata schema {schema}, this dstcalib reads {SB_SCHEMA}: export the model again with this version"),
            });
        }
        let parse = |k: &str| -> Result<serde_json::Value, SbError> {
            serde_json::from_str(get(k)?)
                .map_err(|e| SbError::Metadata { path: path.to_path_buf(), why: format!("{k}: {e}") })
        };
        let virtual_camera: PinholeCamera = serde_json::from_value(parse(meta::META_VIRTUAL_CAMERA)?)
            .map_err(|e| SbError::Metadata { path: path.to_path_buf(), why: format!("virtual camera: {e}") })?;
        virtual_camera
            .validate()
            .map_err(|e| SbError::Metadata { path: path.to_path_buf(), why: format!("virtual camera: {e}") })?;
        let diffmap: DiffMapConfig = serde_json::from_value(parse(meta::META_DIFFMAP)?)
            .map_err(|e| SbError::Metadata { path: path.to_path_buf(), why: format!("difference map: {e}") })?;
        let camera_cloud = match meta.iter().find(|(k, _)| k == meta::META_CAMERA_CLOUD) {
            None => crate::dataset::camera_cloud_config(crate::dataset::LEGACY_Q_STRIDE),
            Some((_, v)) => {
                let c: crate::geometry::CameraCloudConfig = serde_json::from_str(v).map_err(|e| SbError::Metadata {
                    path: path.to_path_buf(),
                    why: format!("{}: {e}", meta::META_CAMERA_CLOUD),
                })?;
                if c.q_stride == 0 || c.q_stride > 64 || c.max_depth_m.is_nan() || c.max_depth_m <= 0.0 {
                    return Err(SbError::Metadata {
                        path: path.to_path_buf(),
                        why: format!(
                            "{}: stride {} / depth {} m out of range",
                            meta::META_CAMERA_CLOUD,
                            c.q_stride,
                            c.max_depth_m
                        ),
                    });
                }
                c
            }
        };
        let (w, h) = (virtual_camera.width as usize, virtual_camera.height as usize);
        let net = load(&[1, 3, h, w]).map_err(|e| match e {
            NetworkError::Load { detail, .. } => SbError::Metadata {
                path: path.to_path_buf(),
                why: format!(
                    "its network does not take the 1x3x{h}x{w} input its virtual camera names ({detail}): export the model again with models/trainer"
                ),
            },
            other => SbError::Network(other),
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            ldp: ZBuffer::for_camera(&virtual_camera),
            cdp: ZBuffer::for_camera(&virtual_camera),
            input: vec![0.0; 3 * w * h],
            virtual_camera,
            diffmap,
            camera_cloud,
            virtual_from_camera: Se3::identity(),
            refiner: None,
            net,
        })
    }

    /// Whether this module can evaluate frames of the real camera `cam`: its virtual camera
    /// (at the real one's pose) must see nothing the real camera does not, or part of its
    /// camera depth projection is empty where training always had depth. Err says what to do.
    pub fn fits_camera(&self, cam: &PinholeCamera) -> Result<(), String> {
        // The normalised image-plane extent [x0, x1] x [y0, y1] of a camera.
        let extent = |c: &PinholeCamera| {
            let (w, h) = (f64::from(c.width), f64::from(c.height));
            [-c.cx / c.fx, (w - c.cx) / c.fx, -c.cy / c.fy, (h - c.cy) / c.fy]
        };
        let (v, r) = (extent(&self.virtual_camera), extent(cam));
        // 2 % of the virtual camera's extent: a rounding of the principal point is no reason.
        let slack = 0.02 * (v[1] - v[0]).max(v[3] - v[2]);
        let inside = v[0] >= r[0] - slack && v[1] <= r[1] + slack && v[2] >= r[2] - slack && v[3] <= r[3] + slack;
        if inside {
            return Ok(());
        }
        let deg = |a: f64, b: f64| (b.atan() - a.atan()).to_degrees();
        Err(format!(
            "the learned module {} renders a virtual camera of {:.1}° x {:.1}°, which sees beyond this camera's {:.1}° x {:.1}° ({}x{}, fx {:.1}): train or export a module for this camera (models/README.md), or run the pose estimator alone (--pathway pe)",
            self.path.display(),
            deg(v[0], v[1]),
            deg(v[2], v[3]),
            deg(r[0], r[1]),
            deg(r[2], r[3]),
            cam.width,
            cam.height,
            cam.fx
        ))
    }

    /// This module for SB's first round and `fine` for the rounds after it (and for SB*'s
    /// self-consistency score, which asks the last round's module). Both must read the same
    /// camera depth cloud, which the front stages build once per frame.
    pub fn with_refiner(mut self, mut fine: EvalModule) -> Result<Self, SbError> {
        if fine.camera_cloud != self.camera_cloud {
            return Err(SbError::Metadata {
                path: fine.path.clone(),
                why: format!(
                    "its camera depth cloud ({:?}) is not the first module's ({:?}, {}): export both from datasets built the same way",
                    fine.camera_cloud,
                    self.camera_cloud,
                    self.path.display()
                ),
            });
        }
        fine.virtual_from_camera = self.virtual_from_camera;
        self.refiner = Some(Box::new(fine));
        Ok(self)
    }

    /// The refiner's file, when there is one.
    pub fn refiner_path(&self) -> Option<&Path> {
        self.refiner.as_deref().map(|r| r.path.as_path())
    }

    /// Moves the virtual camera (this module's and the refiner's) to V = `v` relative to the
    /// real camera.
    pub fn set_virtual_from_camera(&mut self, v: Se3) {
        self.virtual_from_camera = v;
        if let Some(r) = self.refiner.as_deref_mut() {
            r.virtual_from_camera = v;
        }
    }

    /// The module that runs round `round` (0-based) of SB.
    fn for_round(&mut self, round: usize) -> &mut EvalModule {
        if round > 0 && self.refiner.is_some() {
            self.refiner.as_deref_mut().expect("checked above")
        } else {
            self
        }
    }

    /// The network's correction ΔT for a scan `points` (LiDAR frame) at `camera_from_lidar`
    /// against the camera depth cloud `q` (camera frame), in the camera frame.
    ///
    /// Both clouds are rendered from the virtual camera at V = `virtual_from_camera`: the LDP
    /// at V * T, the CDP at V. The network answers in the virtual camera's frame (ΔT_v with
    /// ΔT_v * V * T = V * T_gt, docs/method.md §4's T_gt), so the camera-frame correction is
    /// V^-1 * ΔT_v * V.
    pub fn correction(
        &mut self,
        points: &[PointXYZI],
        q: &[PointXYZI],
        camera_from_lidar: &Se3,
    ) -> Result<Se3, SbError> {
        let virt = self.virtual_from_camera;
        self.ldp.clear();
        self.cdp.clear();
        project_zbuffer(points, &(virt * *camera_from_lidar), &self.virtual_camera, &mut self.ldp);
        project_zbuffer(q, &virt, &self.virtual_camera, &mut self.cdp);
        difference_map(&self.ldp.depth_m, &self.cdp.depth_m, &self.diffmap, &mut self.input);
        let (w, h) = (self.virtual_camera.width as usize, self.virtual_camera.height as usize);
        let out = self.net.run(&[1, 3, h, w], &self.input)?;
        let v = |k: usize, i: usize| out.get(k).and_then(|o| o.values.get(i)).copied().unwrap_or(f32::NAN);
        let xi = [v(0, 0), v(0, 1), v(0, 2), v(1, 0), v(1, 1), v(1, 2)];
        if xi.iter().any(|x| !x.is_finite()) {
            return Err(SbError::NotFinite(xi));
        }
        let f = |x: f32| f64::from(x);
        let in_virtual = Se3::from_rotation_vector(
            Vector3::new(f(xi[0]), f(xi[1]), f(xi[2])),
            Vector3::new(f(xi[3]), f(xi[4]), f(xi[5])),
        );
        Ok(virt.inverse() * in_virtual * virt)
    }

    /// SB on one frame: `iterations` >= 1 rounds of T <- ΔT * T from `init`, as pass `pass`
    /// (0-based) of [`calibrate_sb`]. Rounds count across passes for the choice of module: a
    /// refiner, when there is one, runs every round but the very first. The rounds that
    /// `translation` leaves out correct the rotation only (T's translation is kept).
    pub fn estimate(
        &mut self,
        points: &[PointXYZI],
        q: &[PointXYZI],
        init: &Se3,
        iterations: usize,
        translation: SbTranslation,
        pass: usize,
    ) -> Result<Se3, SbError> {
        let mut t = *init;
        let n = iterations.max(1);
        for round in 0..n {
            let full = self.for_round(pass * n + round).correction(points, q, &t)? * t;
            t = if translation.moves_in(round, n) { full } else { Se3::from_parts(full.rotation(), t.translation()) };
        }
        Ok(t)
    }

    /// The supervised self-consistency score of an estimate (docs/method.md §8, [`supervised_score`]):
    /// rendered at T_i, a consistent module asks for no further correction.
    pub fn self_consistency(&mut self, points: &[PointXYZI], q: &[PointXYZI], estimate: &Se3) -> Result<f64, SbError> {
        let again = self.for_round(1).correction(points, q, estimate)? * *estimate;
        Ok(supervised_score(estimate, &again))
    }
}

/// How a window is calibrated: the pose estimator alone (`pe`), the learned module on one
/// frame (`sb`), on every frame with the top by self-consistency averaged (`sb-star`), or SB*
/// and the estimator together (`pe-sb-star`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pathway {
    Pe,
    Sb,
    SbStar,
    PeSbStar,
}

impl Pathway {
    pub const ALL: [Pathway; 4] = [Pathway::Pe, Pathway::Sb, Pathway::SbStar, Pathway::PeSbStar];

    /// The name on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Pathway::Pe => "pe",
            Pathway::Sb => "sb",
            Pathway::SbStar => "sb-star",
            Pathway::PeSbStar => "pe-sb-star",
        }
    }

    /// The pathway called `name` among those a command `accepts`; the error lists them.
    pub fn parse(name: &str, accepts: &[Pathway]) -> Result<Pathway, String> {
        match accepts.iter().copied().find(|p| p.as_str() == name) {
            Some(p) => Ok(p),
            None => {
                let names: Vec<&str> = accepts.iter().map(|p| p.as_str()).collect();
                let (last, rest) = names.split_last().expect("a command accepts a pathway");
                Err(format!("--pathway {name:?}: expected {} or {last}", rest.join(", ")))
            }
        }
    }

    /// Whether the pathway runs the learned module.
    pub fn is_learned(self) -> bool {
        self != Pathway::Pe
    }
}

impl std::fmt::Display for Pathway {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

/// Which of SB's rounds per frame may move the translation; the others correct the rotation
/// only. Each round adds the translation head's bias once (models/EXPERIMENTS.md: ~0.02 m
/// of y per round on kitti-right), so fewer translating rounds can be more accurate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum SbTranslation {
    /// Every round (the network's full correction each time).
    #[default]
    Every,
    /// The first round only; later rounds refine the rotation at that translation.
    First,
    /// The last round only: the rotation first, then translation from the aligned rendering.
    Last,
}

impl SbTranslation {
    /// Whether round `round` (0-based) of `rounds` may move the translation.
    pub fn moves_in(self, round: usize, rounds: usize) -> bool {
        match self {
            Self::Every => true,
            Self::First => round == 0,
            Self::Last => round + 1 == rounds,
        }
    }
}

/// How the learned pathways run the module.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SbOptions {
    /// Rounds of SB per frame (render again at the corrected extrinsic, correct again).
    pub iterations: usize,
    /// Which rounds move the translation.
    pub translation: SbTranslation,
    /// SB*: the fraction of per-frame estimates kept for the average (docs/method.md §8's x).
    pub keep_fraction: f64,
    /// PE+SB*: the weight of L_eva' (squared; 1° counts as 0.1 m).
    pub prior_weight: f64,
    /// PE+SB*: the share of that weight on SB*'s translation (1: docs/method.md §7's L_eva'; 0: a pull
    /// on the rotation only).
    pub prior_translation: f64,
    /// PE+SB*: polish the estimator's rotation by MI and the edge score after it (off: the
    /// polish sees neither L_CD nor L_eva' and, on synthetic kitti-right, pulled PE+SB* from
    /// 0.571° to 0.922°; models/EXPERIMENTS.md "Session 22").
    pub polish: bool,
    /// Passes over the window: each after the first runs the front stages again (DAR anchors
    /// the camera depth at the previous pass's result) and SB from that result. The default,
    /// 6 passes of 1 round, was measured against 1 pass of 3 rounds (models/EXPERIMENTS.md).
    pub passes: usize,
    /// PE+SB*: SB* starts at the pose estimator's result from the user's guess (with the coarse
    /// search when asked) instead of at the coarse search's rotation or the guess itself: the
    /// estimator corrects the translation SB* does not learn to. The default
    /// (models/EXPERIMENTS.md: from 2*[±30°, ±0.5 m], kitti-right 0.527° / 0.227 m -> 0.281° /
    /// 0.178 m).
    pub pe_first: bool,
}

impl Default for SbOptions {
    fn default() -> Self {
        Self {
            iterations: 1,
            translation: SbTranslation::Every,
            keep_fraction: 0.3,
            prior_weight: 1.0,
            prior_translation: 1.0,
            polish: false,
            passes: 6,
            pe_first: true,
        }
    }
}

/// SB*'s spread below which its result is published (`calibrate --pathway sb-star`, the
/// stream's `sb-star`).
pub const SB_STAR_MAX_SPREAD: (f64, f64) = (0.5, 0.05);

/// SB*'s verdict over a window of `estimates` per-frame SB estimates, `kept` of them averaged
/// with `spread`: published when they agree and SB*'s result raises the depth-free
/// edge-alignment score over the window's start (`edges`: the score there and at SB*'s result).
pub fn sb_star_verdict(
    estimates: usize,
    kept: usize,
    spread: &crate::pose::Spread,
    edges: (f64, f64),
) -> (crate::pose::Verdict, String) {
    use crate::pose::Verdict;
    let (max_r, max_t) = SB_STAR_MAX_SPREAD;
    if estimates < 2 {
        (Verdict::NotEnoughFrames, "one frame: SB* needs several to average and to measure their agreement".to_string())
    } else if spread.max_rotation_deg() > max_r || spread.max_translation_m() > max_t {
        (
            Verdict::SpreadTooLarge,
            format!(
                "the kept SB estimates disagree: spread {:.2}° / {:.3} m, above {max_r}° / {max_t} m",
                spread.max_rotation_deg(),
                spread.max_translation_m()
            ),
        )
    } else if edges.1.partial_cmp(&edges.0) != Some(std::cmp::Ordering::Greater) {
        (
            Verdict::FailedIndependentCheck,
            format!(
                "SB*'s result does not raise the edge-alignment score over the initial guess ({:.4} -> {:.4})",
                edges.0, edges.1
            ),
        )
    } else {
        (
            Verdict::Converged,
            format!(
                "{kept} of {estimates} SB estimates kept, spread {:.2}° / {:.3} m; edge score {:.4} -> {:.4}",
                spread.max_rotation_deg(),
                spread.max_translation_m(),
                edges.0,
                edges.1
            ),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Catches a module run on a camera that cannot fill its virtual camera (its difference map
    /// would be empty at the edges where training always had depth), and a check so strict that
    /// the cameras it was trained for are refused.
    #[test]
    fn a_module_fits_only_cameras_that_see_all_of_its_virtual_camera() {
        let m = EvalModule::shipped().unwrap();
        // KITTI's rectified camera (81° x 29°) holds the 46° x 24° virtual camera.
        assert_eq!(m.fits_camera(&PinholeCamera::new(1242, 375, 721.5, 721.5, 609.6, 172.9)), Ok(()));
        // The virtual camera itself fits.
        assert_eq!(m.fits_camera(&m.virtual_camera.clone()), Ok(()));
        // A telephoto camera (30° across) does not, and the message says what to do.
        let e = m.fits_camera(&PinholeCamera::new(1242, 375, 2300.0, 2300.0, 621.0, 187.5)).unwrap_err();
        assert!(e.contains("sees beyond") && e.contains("--pathway pe") && e.contains("shipped:"), "{e}");
        // So does one whose principal point puts the view off to one side.
        assert!(m.fits_camera(&PinholeCamera::new(1242, 375, 721.5, 721.5, 100.0, 172.9)).is_err());
    }
}
