//! Where a command's relative depth comes from: a network (tract) or the synthetic world's
//! simulated monocular depth (`--depth simulated[:PRESET]`).

use super::runner::{normalise_relative, DepthModel, DepthModelError, RelativeDepth};
use super::OutputKind;
use crate::synth::{mono_preset, simulate_disparity, MonoSimParams, Rig, RigError, SyntheticTruth, MONO_PRESETS};

pub enum DepthSource {
    Model(Box<DepthModel>),
    Simulated { preset: String, params: MonoSimParams, seed: u64 },
}

#[derive(Debug, thiserror::Error)]
pub enum DepthSourceError {
    #[error(transparent)]
    Model(#[from] DepthModelError),
    #[error("--depth simulated needs a synthetic recording (synth:RIG or a folder written by `dstcalib synth`): this frame has no exact depth")]
    NoTruth,
    #[error("unknown --depth {0:?}: expected simulated, simulated:FILE.toml (a rig file) or simulated:PRESET with PRESET one of {1}")]
    BadSpec(String, String),
    #[error(transparent)]
    Rig(#[from] RigError),
    #[error("--depth simulated:{0}: the rig file has no [simulated-depth] table (keys: smooth-amplitude, smooth-cycles, object-bias, flatten-beyond-m, noise, edge-blur-px, outlier-fraction, outlier-amplitude; see `dstcalib synth --help`)")]
    NoTable(String),
}

impl DepthSource {
    /// Parses `simulated`, `simulated:PRESET` (default preset `good`) or `simulated:FILE.toml`
    /// (a rig file's `[simulated-depth]` table).
    pub fn simulated(spec: &str, seed: u64) -> Result<Self, DepthSourceError> {
        let names = || MONO_PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ");
        let preset = match spec.split_once(':') {
            None if spec == "simulated" => "good",
            Some(("simulated", p)) => p,
            _ => return Err(DepthSourceError::BadSpec(spec.to_string(), names())),
        };
        if preset.ends_with(".toml") {
            let rig = Rig::read(std::path::Path::new(preset))?;
            let params = rig.simulated_depth.ok_or_else(|| DepthSourceError::NoTable(preset.to_string()))?;
            return Ok(Self::Simulated { preset: preset.to_string(), params, seed });
        }
        let params = mono_preset(preset).ok_or_else(|| DepthSourceError::BadSpec(spec.to_string(), names()))?;
        Ok(Self::Simulated { preset: preset.to_string(), params, seed })
    }

    pub fn id(&self) -> String {
        match self {
            DepthSource::Model(m) => m.card.id.clone(),
            DepthSource::Simulated { preset, .. } => format!("simulated:{preset}"),
        }
    }

    /// The relative depth d^C of frame `index`.
    pub fn relative_depth<C: std::ops::Deref<Target = [u8]>>(
        &mut self,
        index: usize,
        image: &image::ImageBuffer<image::Rgb<u8>, C>,
        truth: Option<&SyntheticTruth>,
        out: &mut RelativeDepth,
    ) -> Result<(), DepthSourceError> {
        match self {
            DepthSource::Model(m) => Ok(m.relative_depth(image, out)?),
            DepthSource::Simulated { params, seed, .. } => {
                let truth = truth.ok_or(DepthSourceError::NoTruth)?;
                let frame_seed = seed.wrapping_mul(0x2545_F491_4F6C_DD1D).wrapping_add(index as u64);
                simulate_disparity(truth, params, frame_seed, &mut out.values);
                normalise_relative(&mut out.values, &mut Vec::new(), OutputKind::Disparity);
                out.width = truth.width;
                out.height = truth.height;
                Ok(())
            }
        }
    }
}
