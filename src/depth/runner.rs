//! The tract runner for monocular depth networks, and the pre/post-processing to the
//! relative depth d^C in [0, 1] that grows with distance (docs/method.md §2).

use super::card::{ColourOrder, Layout, ModelCard, OutputKind, Resize};
use crate::nn::{Network, NetworkError};
use std::path::{Path, PathBuf};

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum DepthModelError {
    #[error("loading {}: {detail}", path.display())]
    Load { path: PathBuf, detail: String },
    #[error("input tensor has shape {found:?}, the model card says {expected:?}")]
    InputShape { found: Vec<usize>, expected: Vec<usize> },
    #[error(
        "image is {found_w}x{found_h}, the model takes {expected_w}x{expected_h} and its card says resize = \"none\""
    )]
    ImageSize { found_w: u32, found_h: u32, expected_w: u32, expected_h: u32 },
    #[error("running the model: {0}")]
    Run(String),
    #[error("the model's output has shape {0:?}; expected [1, 1, H, W], [1, H, W] or [H, W]")]
    OutputShape(Vec<usize>),
    #[error("the model's output has {0} non-finite values")]
    NonFinite(usize),
}

impl From<NetworkError> for DepthModelError {
    fn from(e: NetworkError) -> Self {
        match e {
            NetworkError::Load { path, detail } => Self::Load { path, detail },
            NetworkError::InputShape { found, expected, .. } => Self::InputShape { found, expected },
            NetworkError::Run(detail) => Self::Run(detail),
        }
    }
}

/// A dense relative depth map d^C in [0, 1] (0 near, 1 far) at image resolution, and the
/// network's raw disparity at its own resolution.
#[derive(Debug, Clone, Default)]
pub struct RelativeDepth {
    pub width: u32,
    pub height: u32,
    pub values: Vec<f32>,
}

/// A loaded depth network with its contract.
pub struct DepthModel {
    pub card: ModelCard,
    pub onnx_path: PathBuf,
    net: Network,
    input: Vec<f32>,
    lowres: Vec<f32>,
    scratch: Vec<f32>,
}

impl DepthModel {
    /// Loads `onnx` with `card`, fixes the input fact and optimises the plan once.
    pub fn load(onnx: &Path, card: ModelCard) -> Result<Self, DepthModelError> {
        Self::with_network(onnx, card, |shape| Network::load(onnx, shape))
    }

    /// [`DepthModel::load`] of ONNX bytes (a model shipped inside the binary); `label` names it.
    pub fn load_bytes(label: &Path, bytes: &[u8], card: ModelCard) -> Result<Self, DepthModelError> {
        Self::with_network(label, card, |shape| Network::load_bytes(label, bytes, shape))
    }

    /// The depth network dstcalib ships for synthetic streams (`models/depth_synth.onnx`,
    /// inside the binary, with its card).
    pub fn shipped() -> Result<Self, DepthModelError> {
        let label = Path::new(crate::shipped::DEPTH_NAME);
        let card = ModelCard::parse(label, crate::shipped::DEPTH_CARD)
            .map_err(|e| DepthModelError::Load { path: label.to_path_buf(), detail: format!("its model card: {e}") })?;
        Self::load_bytes(label, crate::shipped::DEPTH_ONNX, card)
    }

    fn with_network(
        onnx: &Path,
        card: ModelCard,
        load: impl FnOnce(&[usize]) -> Result<Network, NetworkError>,
    ) -> Result<Self, DepthModelError> {
        let (w, h) = (card.input.width as usize, card.input.height as usize);
        let input_shape = match card.input.layout {
            Layout::Nchw => vec![1, 3, h, w],
            Layout::Nhwc => vec![1, h, w, 3],
        };
        let net = load(&input_shape).map_err(DepthModelError::from)?;
        let n = input_shape.iter().product();
        Ok(Self {
            card,
            onnx_path: onnx.to_path_buf(),
            net,
            input: vec![0.0; n],
            lowres: Vec::new(),
            scratch: Vec::new(),
        })
    }

    pub fn input_shape(&self) -> &[usize] {
        self.net.input_shape()
    }

    /// Runs the network on a prepared input tensor. A tensor of another shape is refused,
    /// never resized.
    pub fn run_tensor(&self, shape: &[usize], data: &[f32]) -> Result<(Vec<usize>, Vec<f32>), DepthModelError> {
        let first = self.net.run(shape, data)?.into_iter().next();
        let first = first.ok_or_else(|| DepthModelError::Run("the model returned no output".into()))?;
        Ok((first.shape, first.values))
    }

    /// Image -> relative depth d^C at the image's resolution.
    pub fn relative_depth<C: std::ops::Deref<Target = [u8]>>(
        &mut self,
        image: &image::ImageBuffer<image::Rgb<u8>, C>,
        out: &mut RelativeDepth,
    ) -> Result<(), DepthModelError> {
        let c = &self.card.input;
        if c.resize == Resize::None && image.dimensions() != (c.width, c.height) {
            return Err(DepthModelError::ImageSize {
                found_w: image.width(),
                found_h: image.height(),
                expected_w: c.width,
                expected_h: c.height,
            });
        }
        let mut input = std::mem::take(&mut self.input);
        fill_input(image, &self.card, &mut input);
        let result = self.run_tensor(self.net.input_shape(), &input);
        self.input = input;
        let (oshape, raw) = result?;
        let (oh, ow) = match oshape.as_slice() {
            [1, 1, h, w] | [1, h, w] | [h, w] => (*h, *w),
            _ => return Err(DepthModelError::OutputShape(oshape)),
        };
        let bad = raw.iter().filter(|v| !v.is_finite()).count();
        if bad > 0 {
            return Err(DepthModelError::NonFinite(bad));
        }
        self.lowres.clear();
        self.lowres.extend(raw.iter().map(|v| v * self.card.output.sign));
        normalise_relative(&mut self.lowres, &mut self.scratch, self.card.output.kind);
        out.width = image.width();
        out.height = image.height();
        out.values.resize((image.width() * image.height()) as usize, 0.0);
        upsample_bilinear(&self.lowres, ow, oh, &mut out.values, image.width() as usize, image.height() as usize);
        Ok(())
    }
}

/// Bilinear resampling of an 8-bit RGB image straight into the network's input layout,
/// normalised as the card says (half-pixel centres, as in OpenCV/PIL resizing). The trainer of
/// the depth network prepares its inputs with it, so training and run time see the same input.
pub fn fill_input<C: std::ops::Deref<Target = [u8]>>(
    image: &image::ImageBuffer<image::Rgb<u8>, C>,
    card: &ModelCard,
    out: &mut [f32],
) {
    let c = &card.input;
    let (w, h) = (c.width as usize, c.height as usize);
    let (iw, ih) = (image.width() as usize, image.height() as usize);
    let raw: &[u8] = image.as_raw();
    let sx = iw as f32 / w as f32;
    let sy = ih as f32 / h as f32;
    let order: [usize; 3] = match c.colour {
        ColourOrder::Rgb => [0, 1, 2],
        ColourOrder::Bgr => [2, 1, 0],
    };
    for y in 0..h {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (ih - 1) as f32);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(ih - 1);
        let wy = fy - y0 as f32;
        for x in 0..w {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (iw - 1) as f32);
            let x0 = fx.floor() as usize;
            let x1 = (x0 + 1).min(iw - 1);
            let wx = fx - x0 as f32;
            for (ch, &src) in order.iter().enumerate() {
                let p = |xx: usize, yy: usize| f32::from(raw[(yy * iw + xx) * 3 + src]);
                let top = p(x0, y0) * (1.0 - wx) + p(x1, y0) * wx;
                let bottom = p(x0, y1) * (1.0 - wx) + p(x1, y1) * wx;
                let v = ((top * (1.0 - wy) + bottom * wy) * c.scale - c.mean[ch]) / c.std[ch];
                let idx = match c.layout {
                    Layout::Nchw => ch * h * w + y * w + x,
                    Layout::Nhwc => (y * w + x) * 3 + ch,
                };
                out[idx] = v;
            }
        }
    }
}

/// In place: disparity (or depth) -> d^C in [0, 1] growing with distance, using the 1 %
/// and 99 % percentiles (docs/method.md §2).
pub fn normalise_relative(values: &mut [f32], scratch: &mut Vec<f32>, kind: OutputKind) {
    if values.is_empty() {
        return;
    }
    scratch.clear();
    scratch.extend_from_slice(values);
    let n = scratch.len();
    let lo_i = ((n - 1) as f32 * 0.01).round() as usize;
    let hi_i = ((n - 1) as f32 * 0.99).round() as usize;
    let lo = *scratch.select_nth_unstable_by(lo_i, f32::total_cmp).1;
    let hi = *scratch.select_nth_unstable_by(hi_i, f32::total_cmp).1;
    let span = (hi - lo).max(f32::EPSILON);
    for v in values.iter_mut() {
        let t = ((*v - lo) / span).clamp(0.0, 1.0);
        *v = match kind {
            OutputKind::Disparity => 1.0 - t,
            OutputKind::Depth => t,
        };
    }
}

/// Bilinear upsampling with half-pixel centres.
pub fn upsample_bilinear(src: &[f32], sw: usize, sh: usize, dst: &mut [f32], dw: usize, dh: usize) {
    let sx = sw as f32 / dw as f32;
    let sy = sh as f32 / dh as f32;
    for y in 0..dh {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (sh - 1) as f32);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(sh - 1);
        let wy = fy - y0 as f32;
        for x in 0..dw {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (sw - 1) as f32);
            let x0 = fx.floor() as usize;
            let x1 = (x0 + 1).min(sw - 1);
            let wx = fx - x0 as f32;
            let top = src[y0 * sw + x0] * (1.0 - wx) + src[y0 * sw + x1] * wx;
            let bottom = src[y1 * sw + x0] * (1.0 - wx) + src[y1 * sw + x1] * wx;
            dst[y * dw + x] = top * (1.0 - wy) + bottom * wy;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Disparity grows when near; d^C must grow with distance.
    #[test]
    fn normalisation_flips_disparity_and_clamps() {
        let mut v: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        normalise_relative(&mut v, &mut Vec::new(), OutputKind::Disparity);
        assert_eq!(v[0], 1.0);
        assert_eq!(v[999], 0.0);
        assert!(v[100] > v[900]);
        let mut d: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        normalise_relative(&mut d, &mut Vec::new(), OutputKind::Depth);
        assert!(d[100] < d[900]);
    }

    #[test]
    fn upsampling_keeps_constant_and_ramp() {
        let src = [0.0, 1.0, 2.0, 3.0];
        let mut dst = vec![0.0; 8];
        upsample_bilinear(&src, 4, 1, &mut dst, 8, 1);
        assert_eq!(dst[0], 0.0);
        assert_eq!(dst[7], 3.0);
        assert!(dst.windows(2).all(|w| w[0] <= w[1]));
    }
}
