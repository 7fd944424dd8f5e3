//! The model card: a small TOML file beside each ONNX that states its contract.
//!
//! ```toml
//! id = "mobile_pydnet_kitti"
//! onnx = "mobile_pydnet_kitti.onnx"  # optional, relative to the card; default: the card's stem
//! licence = "MIT"                    # optional
//!
//! [input]
//! width = 640
//! height = 192
//! layout = "nchw"          # nchw | nhwc
//! colour = "rgb"           # rgb | bgr
//! scale = 0.00392156862745098   # 8-bit value * scale, then (v - mean) / std
//! mean = [0.0, 0.0, 0.0]
//! std = [1.0, 1.0, 1.0]
//! resize = "stretch"       # stretch: the image is resampled to width x height; none: it must match
//!
//! [output]
//! kind = "disparity"       # disparity (bigger = nearer) | depth (bigger = farther)
//! sign = -1.0              # network value * sign = disparity (or depth)
//! ```

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct ModelCard {
    pub id: String,
    pub onnx: Option<String>,
    pub licence: Option<String>,
    pub input: InputContract,
    pub output: OutputContract,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    Nchw,
    Nhwc,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ColourOrder {
    Rgb,
    Bgr,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Resize {
    Stretch,
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutputKind {
    Disparity,
    Depth,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct InputContract {
    pub width: u32,
    pub height: u32,
    pub layout: Layout,
    pub colour: ColourOrder,
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub resize: Resize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct OutputContract {
    pub kind: OutputKind,
    pub sign: f32,
}

/// Why a model card is refused.
#[derive(Debug, thiserror::Error)]
pub enum ModelCardError {
    #[error("{}: {detail}", path.display())]
    Read { path: PathBuf, detail: String },
    #[error("{}: {detail}", path.display())]
    Parse { path: PathBuf, detail: String },
    #[error("{}: {key} = {value}: {expected}", path.display())]
    Invalid { path: PathBuf, key: &'static str, value: String, expected: &'static str },
    #[error("no model card for {}: looked for {}; write one (the format is in docs/sources.md, \"Depth models and their cards\") or pass --model-card", onnx.display(), looked.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" and "))]
    NotFound { onnx: PathBuf, looked: Vec<PathBuf> },
}

impl ModelCard {
    pub fn read(path: &Path) -> Result<Self, ModelCardError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ModelCardError::Read { path: path.to_path_buf(), detail: e.to_string() })?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Self, ModelCardError> {
        let card: ModelCard = toml::from_str(text)
            .map_err(|e| ModelCardError::Parse { path: path.to_path_buf(), detail: e.to_string() })?;
        card.validate(path)?;
        Ok(card)
    }

    fn validate(&self, path: &Path) -> Result<(), ModelCardError> {
        let bad = |key, value: String, expected| {
            Err(ModelCardError::Invalid { path: path.to_path_buf(), key, value, expected })
        };
        let i = &self.input;
        if !(8..=4096).contains(&i.width) {
            return bad("input.width", i.width.to_string(), "expected 8-4096 pixels");
        }
        if !(8..=4096).contains(&i.height) {
            return bad("input.height", i.height.to_string(), "expected 8-4096 pixels");
        }
        if !(i.scale.is_finite() && i.scale > 0.0) {
            return bad("input.scale", i.scale.to_string(), "expected a positive number (1/255 for inputs in [0, 1])");
        }
        if i.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return bad("input.std", format!("{:?}", i.std), "expected three positive numbers");
        }
        if i.mean.iter().any(|m| !m.is_finite()) {
            return bad("input.mean", format!("{:?}", i.mean), "expected three finite numbers");
        }
        if self.output.sign != 1.0 && self.output.sign != -1.0 {
            return bad("output.sign", self.output.sign.to_string(), "expected 1.0 or -1.0");
        }
        Ok(())
    }

    /// The card for `onnx`: `X.toml` or `X.card.toml` beside `X.onnx`.
    pub fn find_beside(onnx: &Path) -> Result<(Self, PathBuf), ModelCardError> {
        let looked = vec![onnx.with_extension("toml"), onnx.with_extension("card.toml")];
        for p in &looked {
            if p.is_file() {
                return Ok((Self::read(p)?, p.clone()));
            }
        }
        Err(ModelCardError::NotFound { onnx: onnx.to_path_buf(), looked })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CARD: &str = r#"
id = "m"
[input]
width = 640
height = 192
layout = "nchw"
colour = "rgb"
scale = 0.00392156862745098
mean = [0.0, 0.0, 0.0]
std = [1.0, 1.0, 1.0]
resize = "stretch"
[output]
kind = "disparity"
sign = -1.0
"#;

    #[test]
    fn card_parses_and_bad_values_name_the_key() {
        let c = ModelCard::parse(Path::new("m.toml"), CARD).unwrap();
        assert_eq!(c.input.layout, Layout::Nchw);
        let e =
            ModelCard::parse(Path::new("m.toml"), &CARD.replace("sign = -1.0", "sign = 2.0")).unwrap_err().to_string();
        assert!(e.contains("output.sign") && e.contains("m.toml"), "{e}");
        let e = ModelCard::parse(Path::new("m.toml"), &CARD.replace("\"nchw\"", "\"chw\"")).unwrap_err().to_string();
        assert!(e.contains("m.toml") && e.contains("chw"), "{e}");
        let e = ModelCard::parse(Path::new("m.toml"), &CARD.replace("id = \"m\"", "id = \"m\"\ncolor = 1"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field"), "{e}");
    }
}
