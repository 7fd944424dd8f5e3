//! The single-branch evaluation module (docs/method.md §6), sized to train on two CPU cores:
//! a strided ResNet-style backbone (no normalisation layers: residual branches start at zero),
//! CBAM, 5 x 5 block processing, fully connected layers and separate rotation and translation
//! heads. One description serves both directions: [`SbNet::forward`] on candle and
//! [`SbNet::export`] into ONNX nodes walk the same layers, and the parity test holds them equal.

use crate::onnx::OnnxBuilder;
use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Creates the network's variables with seeded normal values (candle's CPU generator cannot
/// be seeded): the same seed gives the same initial network.
pub struct Params<'a> {
    vb: VarBuilder<'a>,
    vm: &'a VarMap,
    rng: rand_chacha::ChaCha8Rng,
}

impl<'a> Params<'a> {
    pub fn new(vm: &'a VarMap, seed: u64) -> Self {
        Self {
            vb: VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu),
            vm,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// A variable of `shape` set to `value` everywhere, with its Var (to set it outside the
    /// optimiser: batch normalisation's running statistics).
    fn constant(&mut self, shape: &[usize], name: &str, value: f64) -> Result<candle_core::Var> {
        self.vb.get_with_hints(shape, name, Init::Const(value))?;
        Ok(self.vm.data().lock().expect("varmap lock")[name].clone())
    }

    /// A variable of `shape` drawn from N(0, std²) (zeros when std is 0).
    fn get(&mut self, shape: &[usize], name: &str, std: f64) -> Result<Tensor> {
        let t = self.vb.get_with_hints(shape, name, Init::Const(0.0))?;
        if std > 0.0 {
            let n: usize = shape.iter().product();
            let values: Vec<f32> = (0..n)
                .map(|_| {
                    // Box-Muller.
                    let (u, v): (f64, f64) = (self.rng.gen_range(f64::EPSILON..1.0), self.rng.gen());
                    (std * (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()) as f32
                })
                .collect();
            let data = self.vm.data().lock().expect("varmap lock");
            // The Var shares its storage with `t`: setting it sets what the network holds.
            data[name].set(&Tensor::from_vec(values, shape, &Device::Cpu)?)?;
        }
        Ok(t)
    }
}

/// The network's size. Written into the checkpoint and the model's metadata.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SbConfig {
    /// Input height and width (the virtual camera's).
    pub height: usize,
    pub width: usize,
    /// Channels after the stride-4 stem and at strides 8, 16, 32.
    pub widths: [usize; 4],
    /// Channels of each block's vector (5 x 5 blocks).
    pub block_channels: usize,
    /// Hidden width of the fully connected layers.
    pub hidden: usize,
    /// The heads' outputs are multiplied by these (radians, metres): the network's raw
    /// outputs stay O(1) for perturbations of a few degrees and tenths of a metre.
    pub rotation_scale: f32,
    pub translation_scale: f32,
    /// Batch normalisation after the backbone's convolutions (folded into them at export).
    /// Off by default: in the probes of models/EXPERIMENTS.md it did not help.
    #[serde(default)]
    pub batch_norm: bool,
}

impl Default for SbConfig {
    fn default() -> Self {
        Self {
            height: 256,
            width: 512,
            widths: [24, 48, 64, 128],
            block_channels: 32,
            hidden: 256,
            rotation_scale: 0.1,
            translation_scale: 0.5,
            batch_norm: false,
        }
    }
}

/// A convolution: weight (out, in, kh, kw), bias (out), stride (rows, columns), padding.
pub struct Conv {
    pub name: String,
    pub w: Tensor,
    pub b: Tensor,
    pub stride: (usize, usize),
    pub pad: usize,
}

impl Conv {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        vb: &mut Params,
        name: &str,
        cin: usize,
        cout: usize,
        k: (usize, usize),
        stride: (usize, usize),
        pad: usize,
        zero: bool,
    ) -> Result<Self> {
        let fan_in = (cin * k.0 * k.1) as f64;
        let std = if zero { 0.0 } else { (2.0 / fan_in).sqrt() };
        let w = vb.get(&[cout, cin, k.0, k.1], &format!("{name}.weight"), std)?;
        let b = vb.get(&[cout], &format!("{name}.bias"), 0.0)?;
        Ok(Self { name: name.into(), w, b, stride, pad })
    }

    /// This convolution, followed by batch normalisation over its outputs when `bn`.
    fn with_bn(self, vb: &mut Params, bn: bool) -> Result<ConvBn> {
        let bn = if bn { Some(BatchNorm::new(vb, &format!("{}.bn", self.name), self.w.dim(0)?)?) } else { None };
        Ok(ConvBn { conv: self, bn })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (sy, sx) = self.stride;
        let y = if sy == sx {
            x.conv2d(&self.w, self.pad, sy, 1, 1)?
        } else {
            // candle strides both axes alike: convolve at the row stride, keep every
            // (sx/sy)-th column. The export writes the one Conv with both strides.
            let y = x.conv2d(&self.w, self.pad, sy, 1, 1)?;
            let cols = y.dim(3)?;
            let step = sx / sy;
            let keep: Vec<u32> = (0..cols).step_by(step).map(|c| c as u32).collect();
            y.index_select(&Tensor::new(keep.as_slice(), x.device())?, 3)?
        };
        y.broadcast_add(&self.b.reshape((1, (), 1, 1))?)
    }

    pub(crate) fn export(&self, g: &mut OnnxBuilder, x: &str) -> anyhow::Result<String> {
        g.conv(x, &self.name, &self.w, &self.b, self.stride, self.pad)
    }
}

/// Batch normalisation over (B, H, W) per channel. Training normalises by the batch's
/// statistics and moves the running ones (momentum 0.1); evaluation and export use the
/// running ones, and export folds them into the convolution before (no node of its own).
pub struct BatchNorm {
    gamma: Tensor,
    beta: Tensor,
    mean: candle_core::Var,
    var: candle_core::Var,
}

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl BatchNorm {
    fn new(vb: &mut Params, name: &str, c: usize) -> Result<Self> {
        Ok(Self {
            gamma: vb.constant(&[c], &format!("{name}.gamma"), 1.0)?.as_tensor().clone(),
            beta: vb.constant(&[c], &format!("{name}.beta"), 0.0)?.as_tensor().clone(),
            mean: vb.constant(&[c], &format!("{name}.running_mean"), 0.0)?,
            var: vb.constant(&[c], &format!("{name}.running_var"), 1.0)?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let c = x.dim(1)?;
        let (mean, var) = if train {
            let mean = x.mean_keepdim(3)?.mean_keepdim(2)?.mean_keepdim(0)?; // (1, C, 1, 1)
            let var = x.broadcast_sub(&mean)?.sqr()?.mean_keepdim(3)?.mean_keepdim(2)?.mean_keepdim(0)?;
            let (m, v) = (mean.flatten_all()?.detach(), var.flatten_all()?.detach());
            let n = (x.elem_count() / c) as f64;
            let unbiased = (&v * (n / (n - 1.0).max(1.0)))?;
            self.mean.set(&((self.mean.detach() * (1.0 - BN_MOMENTUM))? + (m * BN_MOMENTUM)?)?)?;
            self.var.set(&((self.var.detach() * (1.0 - BN_MOMENTUM))? + (unbiased * BN_MOMENTUM)?)?)?;
            (mean, var)
        } else {
            (self.mean.reshape((1, c, 1, 1))?, self.var.reshape((1, c, 1, 1))?)
        };
        let y = x.broadcast_sub(&mean)?.broadcast_div(&(var + BN_EPS)?.sqrt()?)?;
        y.broadcast_mul(&self.gamma.reshape((1, c, 1, 1))?)?.broadcast_add(&self.beta.reshape((1, c, 1, 1))?)
    }

    /// The convolution with this normalisation folded in: w' = w s, b' = (b - mean) s + beta,
    /// s = gamma / sqrt(var + eps), per output channel.
    fn fold(&self, conv: &Conv) -> Result<Conv> {
        let s = self.gamma.div(&(self.var.detach() + BN_EPS)?.sqrt()?)?;
        let w = conv.w.broadcast_mul(&s.reshape(((), 1, 1, 1))?)?;
        let b = conv.b.sub(self.mean.as_tensor())?.mul(&s)?.add(&self.beta)?;
        Ok(Conv { name: conv.name.clone(), w, b, stride: conv.stride, pad: conv.pad })
    }
}

/// A convolution, optionally batch-normalised.
pub struct ConvBn {
    conv: Conv,
    bn: Option<BatchNorm>,
}

impl ConvBn {
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.conv.forward(x)?;
        match &self.bn {
            Some(bn) => bn.forward(&y, train),
            None => Ok(y),
        }
    }

    fn export(&self, g: &mut OnnxBuilder, x: &str) -> anyhow::Result<String> {
        match &self.bn {
            Some(bn) => bn.fold(&self.conv)?.export(g, x),
            None => self.conv.export(g, x),
        }
    }
}

/// A fully connected layer: weight (out, in), bias (out).
pub struct Dense {
    pub name: String,
    pub w: Tensor,
    pub b: Tensor,
}

impl Dense {
    fn new(vb: &mut Params, name: &str, cin: usize, cout: usize, gain: f64) -> Result<Self> {
        let w = vb.get(&[cout, cin], &format!("{name}.weight"), gain * (1.0 / cin as f64).sqrt())?;
        let b = vb.get(&[cout], &format!("{name}.bias"), 0.0)?;
        Ok(Self { name: name.into(), w, b })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.matmul(&self.w.t()?)?.broadcast_add(&self.b)
    }

    fn export(&self, g: &mut OnnxBuilder, x: &str) -> anyhow::Result<String> {
        g.gemm(x, &self.name, &self.w, &self.b)
    }
}

/// x + conv(relu(conv(x))), then ReLU; the second conv starts at zero (the block starts as
/// the identity, which lets an unnormalised stack train).
pub struct Residual {
    a: ConvBn,
    b: Conv,
}

impl Residual {
    fn new(vb: &mut Params, name: &str, c: usize, bn: bool) -> Result<Self> {
        Ok(Self {
            a: Conv::new(vb, &format!("{name}.a"), c, c, (3, 3), (1, 1), 1, false)?.with_bn(vb, bn)?,
            b: Conv::new(vb, &format!("{name}.b"), c, c, (3, 3), (1, 1), 1, true)?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        (x + self.b.forward(&self.a.forward(x, train)?.relu()?)?)?.relu()
    }

    fn export(&self, g: &mut OnnxBuilder, x: &str) -> anyhow::Result<String> {
        let h = self.a.export(g, x)?;
        let h = g.unary("Relu", &h)?;
        let h = self.b.export(g, &h)?;
        let s = g.binary("Add", x, &h)?;
        g.unary("Relu", &s)
    }
}

/// CBAM: channel attention (shared MLP over average- and max-pooled features, as 1x1 convs)
/// then spatial attention (7x7 conv over the channel mean and max).
pub struct Cbam {
    fc1: Conv,
    fc2: Conv,
    spatial: Conv,
}

impl Cbam {
    fn new(vb: &mut Params, name: &str, c: usize) -> Result<Self> {
        let r = (c / 8).max(4);
        Ok(Self {
            fc1: Conv::new(vb, &format!("{name}.fc1"), c, r, (1, 1), (1, 1), 0, false)?,
            fc2: Conv::new(vb, &format!("{name}.fc2"), r, c, (1, 1), (1, 1), 0, false)?,
            spatial: Conv::new(vb, &format!("{name}.spatial"), 2, 1, (7, 7), (1, 1), 3, false)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mlp = |v: &Tensor| -> Result<Tensor> { self.fc2.forward(&self.fc1.forward(v)?.relu()?) };
        let avg = x.mean_keepdim(3)?.mean_keepdim(2)?;
        let max = x.max_keepdim(3)?.max_keepdim(2)?;
        let ca = candle_nn::ops::sigmoid(&(mlp(&avg)? + mlp(&max)?)?)?;
        let x = x.broadcast_mul(&ca)?;
        let s = Tensor::cat(&[x.mean_keepdim(1)?, x.max_keepdim(1)?], 1)?;
        let sa = candle_nn::ops::sigmoid(&self.spatial.forward(&s)?)?;
        x.broadcast_mul(&sa)
    }

    fn export(&self, g: &mut OnnxBuilder, x: &str) -> anyhow::Result<String> {
        let avg = g.unary("GlobalAveragePool", x)?;
        let max = g.unary("GlobalMaxPool", x)?;
        let mlp = |g: &mut OnnxBuilder, v: &str| -> anyhow::Result<String> {
            let h = self.fc1.export(g, v)?;
            let h = g.unary("Relu", &h)?;
            self.fc2.export(g, &h)
        };
        let a = mlp(g, &avg)?;
        let m = mlp(g, &max)?;
        let s = g.binary("Add", &a, &m)?;
        let ca = g.unary("Sigmoid", &s)?;
        let x = g.binary("Mul", x, &ca)?;
        let mean = g.reduce("ReduceMean", &x, 1)?;
        let maxc = g.reduce("ReduceMax", &x, 1)?;
        let cat = g.concat(&[&mean, &maxc], 1)?;
        let sa = self.spatial.export(g, &cat)?;
        let sa = g.unary("Sigmoid", &sa)?;
        g.binary("Mul", &x, &sa)
    }
}

pub struct SbNet {
    pub config: SbConfig,
    stem: ConvBn,
    down8: ConvBn,
    down16: ConvBn,
    res16: Residual,
    down32: ConvBn,
    res32: Residual,
    cbam: Cbam,
    /// 5 x 5 block processing: one conv whose windows are the blocks of the stride-32 map.
    blocks: Conv,
    fc: Dense,
    rot_hidden: Dense,
    rot_out: Dense,
    trans_hidden: Dense,
    trans_out: Dense,
}

/// The 5 x 5 blocks' window over an `h` x `w` map: kernel and stride per axis such that
/// 5 windows tile each axis exactly (neighbouring windows may overlap).
pub fn block_window(h: usize, w: usize) -> ((usize, usize), (usize, usize)) {
    let axis = |n: usize| -> (usize, usize) {
        // Largest stride s and kernel k = n - 4s with k >= s (no gaps between windows).
        let s = n / 5;
        let k = n - 4 * s;
        (k, s.max(1))
    };
    let (kh, sh) = axis(h);
    let (kw, sw) = axis(w);
    ((kh, kw), (sh, sw))
}

impl SbNet {
    pub fn new(vb: &mut Params, config: SbConfig) -> Result<Self> {
        let [c1, c2, c3, c4] = config.widths;
        if !config.height.is_multiple_of(32)
            || !config.width.is_multiple_of(32)
            || config.height < 160
            || config.width < 160
        {
            candle_core::bail!(
                "input {}x{}: height and width must be multiples of 32, at least 160",
                config.height,
                config.width
            );
        }
        let (h32, w32) = (config.height / 32, config.width / 32);
        let (k, s) = block_window(h32, w32);
        if s.1 % s.0 != 0 {
            candle_core::bail!("block strides {s:?}: the column stride must be a multiple of the row stride");
        }
        let flat = config.block_channels * 25;
        let bn = config.batch_norm;
        Ok(Self {
            stem: Conv::new(vb, "stem", 3, c1, (4, 4), (4, 4), 0, false)?.with_bn(vb, bn)?,
            down8: Conv::new(vb, "down8", c1, c2, (3, 3), (2, 2), 1, false)?.with_bn(vb, bn)?,
            down16: Conv::new(vb, "down16", c2, c3, (3, 3), (2, 2), 1, false)?.with_bn(vb, bn)?,
            res16: Residual::new(vb, "res16", c3, bn)?,
            down32: Conv::new(vb, "down32", c3, c4, (3, 3), (2, 2), 1, false)?.with_bn(vb, bn)?,
            res32: Residual::new(vb, "res32", c4, bn)?,
            cbam: Cbam::new(vb, "cbam", c4)?,
            blocks: Conv::new(vb, "blocks", c4, config.block_channels, k, s, 0, false)?,
            fc: Dense::new(vb, "fc", flat, config.hidden, 2f64.sqrt())?,
            rot_hidden: Dense::new(vb, "rot_hidden", config.hidden, config.hidden / 2, 2f64.sqrt())?,
            rot_out: Dense::new(vb, "rot_out", config.hidden / 2, 3, 0.1)?,
            trans_hidden: Dense::new(vb, "trans_hidden", config.hidden, config.hidden / 2, 2f64.sqrt())?,
            trans_out: Dense::new(vb, "trans_out", config.hidden / 2, 3, 0.1)?,
            config,
        })
    }

    /// A fresh network (seeded) with its variables.
    pub fn init(config: SbConfig, seed: u64) -> Result<(VarMap, Self)> {
        let vm = VarMap::new();
        let net = Self::new(&mut Params::new(&vm, seed), config)?;
        Ok((vm, net))
    }

    /// (B, 3, H, W) -> rotation (B, 3) radians, translation (B, 3) metres; evaluation mode
    /// (batch normalisation by its running statistics, as the export computes).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.forward_mode(x, false)
    }

    /// [`SbNet::forward`] in training mode: batch normalisation by the batch's statistics,
    /// whose running averages it moves.
    pub fn forward_train(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.forward_mode(x, true)
    }

    fn forward_mode(&self, x: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let x = self.stem.forward(x, train)?.relu()?;
        let x = self.down8.forward(&x, train)?.relu()?;
        let x = self.down16.forward(&x, train)?.relu()?;
        let x = self.res16.forward(&x, train)?;
        let x = self.down32.forward(&x, train)?.relu()?;
        let x = self.res32.forward(&x, train)?;
        let x = self.cbam.forward(&x)?;
        let x = self.blocks.forward(&x)?.relu()?;
        let h = x.flatten_from(1)?;
        let h = self.fc.forward(&h)?.relu()?;
        let r = self.rot_out.forward(&self.rot_hidden.forward(&h)?.relu()?)?;
        let t = self.trans_out.forward(&self.trans_hidden.forward(&h)?.relu()?)?;
        Ok(((r * f64::from(self.config.rotation_scale))?, (t * f64::from(self.config.translation_scale))?))
    }

    /// The same network as ONNX nodes: input `input`, outputs `rotation` and `translation`.
    pub fn export(&self, g: &mut OnnxBuilder) -> anyhow::Result<()> {
        let x = self.stem.export(g, "input")?;
        let x = g.unary("Relu", &x)?;
        let x = self.down8.export(g, &x)?;
        let x = g.unary("Relu", &x)?;
        let x = self.down16.export(g, &x)?;
        let x = g.unary("Relu", &x)?;
        let x = self.res16.export(g, &x)?;
        let x = self.down32.export(g, &x)?;
        let x = g.unary("Relu", &x)?;
        let x = self.res32.export(g, &x)?;
        let x = self.cbam.export(g, &x)?;
        let x = self.blocks.export(g, &x)?;
        let x = g.unary("Relu", &x)?;
        let h = g.flatten(&x)?;
        let h = self.fc.export(g, &h)?;
        let h = g.unary("Relu", &h)?;
        let r = self.rot_hidden.export(g, &h)?;
        let r = g.unary("Relu", &r)?;
        let r = self.rot_out.export(g, &r)?;
        g.scale_to_output(&r, self.config.rotation_scale, "rotation")?;
        let t = self.trans_hidden.export(g, &h)?;
        let t = g.unary("Relu", &t)?;
        let t = self.trans_out.export(g, &t)?;
        g.scale_to_output(&t, self.config.translation_scale, "translation")?;
        Ok(())
    }

    /// Multiply-accumulates of one forward pass (for the model card).
    pub fn macs(&self) -> u64 {
        let c = &self.config;
        let [c1, c2, c3, c4] = c.widths.map(|v| v as u64);
        let (h, w) = (c.height as u64, c.width as u64);
        let px = |s: u64| (h / s) * (w / s);
        px(4) * c1 * 3 * 16
            + px(8) * c2 * c1 * 9
            + px(16) * c3 * c2 * 9
            + 2 * px(16) * c3 * c3 * 9
            + px(32) * c4 * c3 * 9
            + 2 * px(32) * c4 * c4 * 9
            + 25 * c.block_channels as u64 * c4 * (self.blocks.w.dims()[2] * self.blocks.w.dims()[3]) as u64
            + (c.block_channels as u64 * 25) * c.hidden as u64
    }
}

/// The network as a candle Module over its first output pair, for convenience in tests.
impl Module for SbNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (r, t) = SbNet::forward(self, x)?;
        Tensor::cat(&[r, t], D::Minus1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rand_input(b: usize) -> Tensor {
        Tensor::randn(0.5f32, 1.0, (b, 3, 256, 512), &Device::Cpu).unwrap()
    }

    /// Training mode moves the running statistics, evaluation mode does not and reads them
    /// (catches statistics that never update, so an exported model normalises by (0, 1), or an
    /// evaluation pass that updates them).
    #[test]
    fn training_moves_the_running_statistics_and_evaluation_reads_them() {
        let (vm, net) = SbNet::init(SbConfig { batch_norm: true, ..Default::default() }, 1).unwrap();
        let stat = |name: &str| vm.data().lock().unwrap()[name].as_tensor().to_vec1::<f32>().unwrap();
        let before = stat("stem.bn.running_mean");
        let x = rand_input(2);
        let eval0 = net.forward(&x).unwrap().0.to_vec2::<f32>().unwrap();
        assert_eq!(stat("stem.bn.running_mean"), before, "an evaluation pass moved the statistics");
        net.forward_train(&x).unwrap();
        let after = stat("stem.bn.running_mean");
        assert!(after.iter().zip(&before).any(|(a, b)| (a - b).abs() > 1e-4), "running mean did not move");
        let eval1 = net.forward(&x).unwrap().0.to_vec2::<f32>().unwrap();
        assert_ne!(eval0, eval1, "evaluation ignores the running statistics");
    }

    /// A checkpoint written before batch normalisation existed reads as a network without it.
    #[test]
    fn configs_without_the_key_have_no_batch_norm() {
        let legacy = r#"{"height":256,"width":512,"widths":[24,48,64,128],"block_channels":32,"hidden":256,
            "rotation_scale":0.1,"translation_scale":0.5}"#;
        let c: SbConfig = serde_json::from_str(legacy).unwrap();
        assert!(!c.batch_norm);
    }
}
