//! A small monocular depth network for the synthetic world: RGB -> relative
//! disparity, a four-level U-Net sized to train on two CPU cores, trained with the scale- and
//! shift-invariant loss on the synthetic renders' true depth, exported to ONNX with a model
//! card so dstcalib's depth stage runs it on tract like any depth network.

use crate::model::{Conv, Params};
use crate::onnx::{encode, OnnxBuilder};
use crate::train::{one_cycle, AdamW};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, D};
use candle_nn::VarMap;
use dstcalib::calibrate::SensorFrame;
use dstcalib::depth::{fill_input, ColourOrder, InputContract, Layout, ModelCard, OutputContract, OutputKind, Resize};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthNetConfig {
    /// Network input (and output) size; multiples of 16.
    pub height: usize,
    pub width: usize,
    /// Channels at strides 2, 4, 8, 16.
    pub widths: [usize; 4],
}

impl Default for DepthNetConfig {
    fn default() -> Self {
        Self { height: 96, width: 320, widths: [16, 24, 48, 64] }
    }
}

impl DepthNetConfig {
    /// The model card of an exported network: RGB scaled to [0, 1], stretched to the input
    /// size; the output is disparity (bigger = nearer), relative.
    pub fn card(&self, id: &str, onnx: &str) -> ModelCard {
        ModelCard {
            id: id.into(),
            onnx: Some(onnx.into()),
            licence: Some("MIT OR Apache-2.0 (trained by dstcalib on its synthetic world)".into()),
            input: InputContract {
                width: self.width as u32,
                height: self.height as u32,
                layout: Layout::Nchw,
                colour: ColourOrder::Rgb,
                scale: 1.0 / 255.0,
                mean: [0.0; 3],
                std: [1.0; 3],
                resize: Resize::Stretch,
            },
            output: OutputContract { kind: OutputKind::Disparity, sign: 1.0 },
        }
    }
}

pub struct DepthNet {
    pub config: DepthNetConfig,
    enc: [Conv; 4],
    bottleneck: Conv,
    dec: [Conv; 3],
    head: Conv,
}

impl DepthNet {
    pub fn new(p: &mut Params, config: DepthNetConfig) -> candle_core::Result<Self> {
        if !config.height.is_multiple_of(16) || !config.width.is_multiple_of(16) {
            candle_core::bail!("input {}x{}: height and width must be multiples of 16", config.width, config.height);
        }
        let [c1, c2, c3, c4] = config.widths;
        let down = |p: &mut Params, n: &str, a, b| Conv::new(p, n, a, b, (3, 3), (2, 2), 1, false);
        let same = |p: &mut Params, n: &str, a, b| Conv::new(p, n, a, b, (3, 3), (1, 1), 1, false);
        Ok(Self {
            enc: [
                down(p, "enc1", 3, c1)?,
                down(p, "enc2", c1, c2)?,
                down(p, "enc3", c2, c3)?,
                down(p, "enc4", c3, c4)?,
            ],
            bottleneck: same(p, "bottleneck", c4, c4)?,
            dec: [same(p, "dec3", c4 + c3, c3)?, same(p, "dec2", c3 + c2, c2)?, same(p, "dec1", c2 + c1, c1)?],
            head: same(p, "head", c1, 1)?,
            config,
        })
    }

    pub fn init(config: DepthNetConfig, seed: u64) -> candle_core::Result<(VarMap, Self)> {
        let vm = VarMap::new();
        let net = Self::new(&mut Params::new(&vm, seed), config)?;
        Ok((vm, net))
    }

    /// (B, 3, H, W) in [0, 1] -> disparity (B, 1, H, W), >= 0 (softplus).
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut skips = Vec::with_capacity(4);
        let mut h = x.clone();
        for e in &self.enc {
            h = e.forward(&h)?.relu()?;
            skips.push(h.clone());
        }
        h = self.bottleneck.forward(&h)?.relu()?;
        for (k, d) in self.dec.iter().enumerate() {
            let skip = &skips[2 - k];
            let (_, _, sh, sw) = skip.dims4()?;
            let up = h.upsample_nearest2d(sh, sw)?;
            h = d.forward(&Tensor::cat(&[&up, skip], 1)?)?.relu()?;
        }
        let up = h.upsample_nearest2d(self.config.height, self.config.width)?;
        softplus(&self.head.forward(&up)?)
    }

    /// The same network as ONNX nodes: input `input`, output `disparity` (1, 1, H, W).
    pub fn export(&self, g: &mut OnnxBuilder) -> Result<()> {
        let mut skips = Vec::with_capacity(4);
        let mut h = "input".to_string();
        for e in &self.enc {
            let c = e.export(g, &h)?;
            h = g.unary("Relu", &c)?;
            skips.push(h.clone());
        }
        let b = self.bottleneck.export(g, &h)?;
        h = g.unary("Relu", &b)?;
        for (k, d) in self.dec.iter().enumerate() {
            let up = g.upsample2x(&h)?;
            let cat = g.concat(&[&up, &skips[2 - k]], 1)?;
            let c = d.export(g, &cat)?;
            h = g.unary("Relu", &c)?;
        }
        let up = g.upsample2x(&h)?;
        let c = self.head.export(g, &up)?;
        let s = g.unary("Softplus", &c)?;
        g.output(&s, "disparity", &[1, 1, self.config.height as i64, self.config.width as i64])
    }
}

/// log(1 + e^x), stable for large x.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    // max(x, 0) + log(1 + e^-|x|)
    x.relu()?.add(&(x.abs()?.neg()?.exp()? + 1.0)?.log()?)
}

/// The scale- and shift-invariant L1 loss: per image, the prediction aligned to the target by
/// least squares (s, t in closed form, differentiable), then the mean absolute residual.
/// `pred` and `target` are (B, N).
pub fn ssi_loss(pred: &Tensor, target: &Tensor) -> candle_core::Result<Tensor> {
    let (s, t) = ssi_alignment(pred, target)?;
    let aligned = pred.broadcast_mul(&s)?.broadcast_add(&t)?;
    (aligned - target)?.abs()?.mean_all()
}

/// The least-squares scale s and shift t (each (B, 1)) with s pred + t ≈ target per image.
/// The loss does not care for the sign of s: a network may learn disparity upside down, and
/// its card must then say `sign = -1` ([`learned_sign`]).
pub fn ssi_alignment(pred: &Tensor, target: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
    let n = pred.dim(1)? as f64;
    let sp = pred.sum_keepdim(D::Minus1)?;
    let sg = target.sum_keepdim(D::Minus1)?;
    let spp = pred.sqr()?.sum_keepdim(D::Minus1)?;
    let spg = (pred * target)?.sum_keepdim(D::Minus1)?;
    let num = ((&spg * n)? - (&sp * &sg)?)?;
    let den = (((&spp * n)? - sp.sqr()?)? + 1e-6)?;
    let s = (num / den)?;
    let t = ((sg - (&s * &sp)?)? / n)?;
    Ok((s, t))
}

/// The sign of the network's output against disparity over up to 32 samples (the sign of
/// the mean least-squares scale): +1 when it rises with disparity, -1 when it learned it
/// upside down (the first trained model did: DAR's AbsRel 3.3 with the wrong sign, 0.108
/// with the right one).
pub fn learned_sign(net: &DepthNet, samples: &[DepthSample]) -> Result<f32> {
    let (w, h) = (net.config.width, net.config.height);
    let mut total = 0f32;
    for chunk in samples.chunks(8).take(4) {
        let x: Vec<f32> = chunk.iter().flat_map(|s| s.input.iter().copied()).collect();
        let y: Vec<f32> = chunk.iter().flat_map(|s| s.target.iter().copied()).collect();
        let x = Tensor::from_vec(x, (chunk.len(), 3, h, w), &Device::Cpu)?;
        let y = Tensor::from_vec(y, (chunk.len(), w * h), &Device::Cpu)?;
        let (s, _) = ssi_alignment(&net.forward(&x)?.flatten_from(1)?, &y)?;
        total += s.sum_all()?.to_scalar::<f32>()?;
    }
    Ok(if total < 0.0 { -1.0 } else { 1.0 })
}

/// One training image: the network input and the target disparity at the network's size
/// (1 / depth, scaled to mean 1 over the image; sky = 0).
pub struct DepthSample {
    pub input: Vec<f32>,
    pub target: Vec<f32>,
}

/// Samples of `frames` frames of each synthetic source (the renders' true depth is the target).
pub fn load_samples(
    sources: &[String],
    frames: usize,
    config: &DepthNetConfig,
    on_frame: impl Fn(),
) -> Result<Vec<DepthSample>> {
    let card = config.card("training", "training.onnx");
    let (w, h) = (config.width, config.height);
    let mut out = Vec::new();
    for spec in sources {
        let source = dstcalib::sources::open_source(spec, None).with_context(|| format!("opening {spec}"))?;
        for i in 0..frames.min(source.len()) {
            let f = SensorFrame::load(source.as_ref(), i)?;
            let Some(truth) = &f.truth else {
                bail!("{spec} has no synthetic truth: the depth network trains on synth: sources")
            };
            let mut input = vec![0f32; 3 * w * h];
            fill_input(&f.image, &card, &mut input);
            let (iw, ih) = (truth.width as usize, truth.height as usize);
            let mut target: Vec<f32> = (0..h * w)
                .map(|k| {
                    let (y, x) = (k / w, k % w);
                    let sx = ((x as f32 + 0.5) * iw as f32 / w as f32).floor() as usize;
                    let sy = ((y as f32 + 0.5) * ih as f32 / h as f32).floor() as usize;
                    let d = truth.depth_m[sy.min(ih - 1) * iw + sx.min(iw - 1)];
                    if d > 0.0 {
                        1.0 / d
                    } else {
                        0.0
                    }
                })
                .collect();
            let mean = target.iter().sum::<f32>() / target.len() as f32;
            if mean > 0.0 {
                target.iter_mut().for_each(|v| *v /= mean);
            }
            out.push(DepthSample { input, target });
            on_frame();
        }
    }
    if out.is_empty() {
        bail!("no training frame");
    }
    Ok(out)
}

/// A batch: inputs (B, 3, H, W) and targets (B, H*W), each sample flipped left-right with
/// probability 1/2.
fn batch(samples: &[&DepthSample], config: &DepthNetConfig, rng: &mut impl Rng) -> Result<(Tensor, Tensor)> {
    let (w, h) = (config.width, config.height);
    let mut x = Vec::with_capacity(samples.len() * 3 * w * h);
    let mut y = Vec::with_capacity(samples.len() * w * h);
    for s in samples {
        let flip = rng.gen_bool(0.5);
        let col = |c: usize| if flip { w - 1 - c } else { c };
        for ch in 0..3 {
            for r in 0..h {
                x.extend((0..w).map(|c| s.input[ch * w * h + r * w + col(c)]));
            }
        }
        for r in 0..h {
            y.extend((0..w).map(|c| s.target[r * w + col(c)]));
        }
    }
    let b = samples.len();
    Ok((Tensor::from_vec(x, (b, 3, h, w), &Device::Cpu)?, Tensor::from_vec(y, (b, w * h), &Device::Cpu)?))
}

/// What a depth training run did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DepthTrainState {
    pub config: DepthNetConfig,
    pub sources: Vec<String>,
    pub frames_per_source: usize,
    pub steps: usize,
    pub batch: usize,
    pub lr_max: f64,
    pub seed: u64,
    pub step: usize,
    pub seconds: f64,
    /// (step, mean loss over the last 20 steps).
    pub history: Vec<(usize, f32)>,
    /// The output's sign against disparity (the card's `output.sign`), from [`learned_sign`].
    #[serde(default = "plus_one")]
    pub output_sign: f32,
}

fn plus_one() -> f32 {
    1.0
}

/// Trains from scratch and writes `model.safetensors` and `state.json` into `out`.
#[allow(clippy::too_many_arguments)]
pub fn train_depth(
    samples: &[DepthSample],
    sources: &[String],
    frames_per_source: usize,
    config: DepthNetConfig,
    steps: usize,
    batch_size: usize,
    lr_max: f64,
    seed: u64,
    out: &Path,
    mut on_step: impl FnMut(usize, f32),
) -> Result<(DepthTrainState, DepthNet)> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (vm, net) = DepthNet::init(config, seed)?;
    let mut opt = AdamW::new(&vm, 1e-4)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let started = std::time::Instant::now();
    let mut state = DepthTrainState {
        config,
        sources: sources.to_vec(),
        frames_per_source,
        steps,
        batch: batch_size,
        lr_max,
        seed,
        step: 0,
        seconds: 0.0,
        history: Vec::new(),
        output_sign: 1.0,
    };
    let (mut acc, mut acc_n) = (0f32, 0usize);
    for step in 0..steps {
        let picks: Vec<&DepthSample> = (0..batch_size).map(|_| &samples[rng.gen_range(0..samples.len())]).collect();
        let (x, y) = batch(&picks, &config, &mut rng)?;
        let pred = net.forward(&x)?.flatten_from(1)?;
        let loss = ssi_loss(&pred, &y)?;
        let l: f32 = loss.to_scalar()?;
        if !l.is_finite() {
            bail!("the loss is {l} at step {step}: lower --lr");
        }
        opt.apply(&loss.backward()?, one_cycle(step, steps, lr_max, 0.3))?;
        state.step = step + 1;
        acc += l;
        acc_n += 1;
        if state.step.is_multiple_of(20) || state.step == steps {
            state.history.push((state.step, acc / acc_n as f32));
            acc = 0.0;
            acc_n = 0;
        }
        on_step(state.step, l);
    }
    state.seconds = started.elapsed().as_secs_f64();
    state.output_sign = learned_sign(&net, samples)?;
    vm.save(out.join("model.safetensors"))
        .with_context(|| format!("writing {}", out.join("model.safetensors").display()))?;
    dstcalib::checkpoint::write_atomic(&out.join("state.json"), serde_json::to_string_pretty(&state)?.as_bytes())?;
    Ok((state, net))
}

/// Loads a depth checkpoint.
pub fn load_depth(dir: &Path) -> Result<(DepthTrainState, DepthNet)> {
    let text = std::fs::read_to_string(dir.join("state.json"))
        .with_context(|| format!("reading {}", dir.join("state.json").display()))?;
    let state: DepthTrainState = serde_json::from_str(&text)?;
    let mut vm = VarMap::new();
    let net = DepthNet::new(&mut Params::new(&vm, 0), state.config)?;
    vm.load(dir.join("model.safetensors"))
        .with_context(|| format!("reading {}", dir.join("model.safetensors").display()))?;
    Ok((state, net))
}

/// Writes `onnx` and its model card (`<stem>.card.toml` beside it).
pub fn export_depth(net: &DepthNet, state: &DepthTrainState, onnx: &Path) -> Result<()> {
    let mut g = OnnxBuilder::new(1);
    net.export(&mut g)?;
    let c = &net.config;
    let meta = vec![("dstcalib.depth.training".to_string(), serde_json::to_string(state)?)];
    let model = g.finish_named(
        "dstcalib_depth",
        &[1, 3, c.height, c.width],
        &meta,
        "dstcalib synthetic-world monocular depth: RGB -> relative disparity",
    );
    dstcalib::checkpoint::write_atomic(onnx, &encode(&model)).with_context(|| format!("writing {}", onnx.display()))?;
    let stem = onnx.file_stem().and_then(|s| s.to_str()).unwrap_or("depth");
    let name = onnx.file_name().and_then(|s| s.to_str()).unwrap_or("depth.onnx");
    let mut card = c.card(stem, name);
    card.output.sign = state.output_sign;
    let card = toml::to_string(&card)?;
    let card_path = onnx.with_file_name(format!("{stem}.card.toml"));
    dstcalib::checkpoint::write_atomic(&card_path, card.as_bytes())
        .with_context(|| format!("writing {}", card_path.display()))?;
    Ok(())
}
