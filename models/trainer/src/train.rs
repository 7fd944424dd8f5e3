//! The training loop: batches of difference maps from `dstcalib dataset` folders, AdamW with a
//! OneCycle schedule, checkpoints (weights, optimiser moments, step) and resume, validation in
//! the paper's units.

use crate::loss::{loss, Targets};
use crate::model::{SbConfig, SbNet};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use dstcalib::dataset::{Dataset, PairRecord};
use dstcalib::diffmap::DiffMapConfig;
use dstcalib::geometry::PinholeCamera;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Everything that decides a training run; kept in the checkpoint and the model's metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub net: SbConfig,
    pub diffmap: DiffMapConfig,
    pub steps: usize,
    pub batch: usize,
    /// OneCycle's peak learning rate (starts at peak/25, ends at peak/25e4).
    pub lr_max: f64,
    /// Fraction of the steps spent warming up.
    pub warmup: f64,
    pub weight_decay: f64,
    /// L_cloud points per pair.
    pub cloud_points: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// A checkpoint whose weights start the run (fine-tuning; a fresh optimiser and schedule).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
    /// The weight of L_t in the loss (docs/method.md §6: 1; checkpoints written before the field: 1).
    #[serde(default = "unit_weight")]
    pub translation_weight: f64,
}

fn unit_weight() -> f64 {
    1.0
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            net: SbConfig::default(),
            // L in tens of metres, [Δ]+ in metres (clamped to ±2 m), [Δ]- within ±e_tar: each
            // O(1) for the network.
            diffmap: DiffMapConfig { e_tar_m: 0.1, channel_scale: [1.0 / 80.0, 0.5, 10.0], delta_clip_m: Some(2.0) },
            steps: 2000,
            batch: 8,
            lr_max: 1e-3,
            warmup: 0.3,
            weight_decay: 1e-4,
            cloud_points: 64,
            seed: 0,
            checkpoint_every: 200,
            init_from: None,
            translation_weight: 1.0,
        }
    }
}

/// OneCycle (cosine): peak/25 -> peak over the warm-up, then -> peak/25e4.
pub fn one_cycle(step: usize, steps: usize, peak: f64, warmup: f64) -> f64 {
    let start = peak / 25.0;
    let end = start / 1e4;
    let p = step as f64 / steps.max(1) as f64;
    let cos = |from: f64, to: f64, f: f64| to + (from - to) * (1.0 + (std::f64::consts::PI * f).cos()) / 2.0;
    if p < warmup {
        cos(start, peak, p / warmup)
    } else {
        cos(peak, end, ((p - warmup) / (1.0 - warmup)).min(1.0))
    }
}

/// AdamW (decoupled weight decay) whose moments can be saved and restored.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: usize,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamW {
    pub fn new(varmap: &VarMap, weight_decay: f64) -> Result<Self> {
        let mut vars: Vec<(String, Var)> =
            varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, v)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { vars, m, v, step: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay })
    }

    pub fn apply(&mut self, grads: &candle_core::backprop::GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.step as i32);
        let c2 = 1.0 - b2.powi(self.step as i32);
        for (k, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            // Detached: the moments must not carry the step's graph into the next (they did,
            // and the process grew by ~100 MB per second).
            let g = g.detach();
            let m = ((&self.m[k] * b1)? + (&g * (1.0 - b1))?)?.detach();
            let v = ((&self.v[k] * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.eps)?)?;
            let decayed = (var.as_tensor().detach() * (1.0 - lr * self.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
            self.m[k] = m;
            self.v[k] = v;
        }
        Ok(())
    }

    fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for (k, (name, _)) in self.vars.iter().enumerate() {
            map.insert(format!("m.{name}"), self.m[k].clone());
            map.insert(format!("v.{name}"), self.v[k].clone());
        }
        candle_core::safetensors::save(&map, path).with_context(|| format!("writing {}", path.display()))
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("reading {}", path.display()))?;
        for (k, (name, _)) in self.vars.iter().enumerate() {
            let get = |p: &str| {
                map.get(&format!("{p}.{name}"))
                    .cloned()
                    .with_context(|| format!("{} has no {p}.{name}", path.display()))
            };
            self.m[k] = get("m")?;
            self.v[k] = get("v")?;
        }
        Ok(())
    }
}

/// The checkpoint's state file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    pub config: TrainConfig,
    pub step: usize,
    pub datasets: Vec<DatasetRef>,
    pub virtual_camera: PinholeCamera,
    /// Training loss per logged step: (step, total, L_r, L_t, L_cloud).
    pub history: Vec<(usize, f32, f32, f32, f32)>,
    pub seconds: f64,
    pub validation: Option<Validation>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetRef {
    pub dir: PathBuf,
    pub source: String,
    pub mode: String,
    pub records: usize,
    pub hash: String,
    /// The stride of the camera depth cloud the pairs were rendered from.
    #[serde(default = "legacy_q_stride")]
    pub q_stride: usize,
}

fn legacy_q_stride() -> usize {
    dstcalib::dataset::LEGACY_Q_STRIDE
}

impl DatasetRef {
    pub fn of(d: &Dataset) -> Self {
        Self {
            dir: d.dir.clone(),
            source: d.manifest.source.clone(),
            mode: format!("{:?}", d.manifest.augment.mode),
            records: d.manifest.records,
            hash: d.manifest.hash.clone(),
            q_stride: d.manifest.q_stride,
        }
    }
}

/// Errors of the network's corrections on a set of pairs, the paper's units.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    pub pairs: usize,
    pub loss: f32,
    pub e_r_deg: f64,
    pub e_t_m: f64,
    /// Mean absolute per-axis errors: roll, pitch, yaw (degrees), x, y, z (metres).
    pub per_axis: [f64; 6],
    /// What the errors were before the correction (the identity).
    pub initial_e_r_deg: f64,
    pub initial_e_t_m: f64,
}

pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIM_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "state.json";

/// Loads every record of `datasets`; all must share one virtual camera.
pub fn load_records(datasets: &[Dataset]) -> Result<(Vec<PairRecord>, PinholeCamera)> {
    let Some(first) = datasets.first() else { bail!("no dataset given") };
    let vc = first.manifest.virtual_camera;
    let mut out = Vec::new();
    for d in datasets {
        if d.manifest.virtual_camera != vc {
            bail!("{}: another virtual camera than {}", d.dir.display(), first.dir.display());
        }
        if d.manifest.q_stride != first.manifest.q_stride {
            bail!(
                "{}: camera depth cloud stride {}, {} has {}: one model is trained on one kind of Q",
                d.dir.display(),
                d.manifest.q_stride,
                first.dir.display(),
                first.manifest.q_stride
            );
        }
        for k in 0..d.manifest.shards.len() {
            out.extend(d.read_shard(k)?);
        }
    }
    if out.is_empty() {
        bail!("the datasets hold no pairs");
    }
    Ok((out, vc))
}

/// The difference maps of `records` as one (B, 3, H, W) tensor.
pub fn batch_input(
    records: &[&PairRecord],
    vc: &PinholeCamera,
    config: &DiffMapConfig,
    buf: &mut Vec<f32>,
) -> Result<Tensor> {
    let n = 3 * vc.width as usize * vc.height as usize;
    buf.resize(n * records.len(), 0.0);
    for (k, r) in records.iter().enumerate() {
        r.difference_map(vc.width, vc.height, config, &mut buf[k * n..(k + 1) * n]);
    }
    Ok(Tensor::from_slice(buf, (records.len(), 3, vc.height as usize, vc.width as usize), &Device::Cpu)?)
}

/// Loads a checkpoint's network.
pub fn load_checkpoint(dir: &Path) -> Result<(CheckpointState, VarMap, SbNet)> {
    let state_path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&state_path).with_context(|| format!("reading {}", state_path.display()))?;
    let state: CheckpointState =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", state_path.display()))?;
    let mut vm = VarMap::new();
    let net = SbNet::new(&mut crate::model::Params::new(&vm, 0), state.config.net)?;
    vm.load(dir.join(MODEL_FILE)).with_context(|| format!("reading {}", dir.join(MODEL_FILE).display()))?;
    Ok((state, vm, net))
}

/// The network's errors on `records` (no gradient), in batches of `batch`.
pub fn validate(net: &SbNet, records: &[PairRecord], vc: &PinholeCamera, config: &TrainConfig) -> Result<Validation> {
    use dstcalib::metrics::extrinsic_error;
    let mut v = Validation { pairs: records.len(), ..Default::default() };
    let mut buf = Vec::new();
    for chunk in records.chunks(config.batch.max(1)) {
        let refs: Vec<&PairRecord> = chunk.iter().collect();
        let x = batch_input(&refs, vc, &config.diffmap, &mut buf)?;
        let (r, t) = net.forward(&x)?;
        let y = Targets::of(&refs, config.cloud_points, &Device::Cpu)?;
        v.loss += loss(&r, &t, &y, config.translation_weight)?.total.to_scalar::<f32>()? * chunk.len() as f32;
        let r: Vec<Vec<f32>> = r.to_vec2()?;
        let t: Vec<Vec<f32>> = t.to_vec2()?;
        for (k, rec) in chunk.iter().enumerate() {
            let xi = [r[k][0], r[k][1], r[k][2], t[k][0], t[k][1], t[k][2]].map(f64::from);
            let pred = dstcalib::dataset::xi_to_se3(&xi);
            let truth = rec.t_cam * rec.t_lidar.inverse();
            let e = extrinsic_error(&pred, &truth);
            let e0 = extrinsic_error(&dstcalib::geometry::Se3::identity(), &truth);
            v.e_r_deg += e.e_r_deg;
            v.e_t_m += e.e_t_m;
            v.initial_e_r_deg += e0.e_r_deg;
            v.initial_e_t_m += e0.e_t_m;
            let dt = pred.translation() - truth.translation();
            let axes = [e.roll_deg.abs(), e.pitch_deg.abs(), e.yaw_deg.abs(), dt.x.abs(), dt.y.abs(), dt.z.abs()];
            for (a, b) in v.per_axis.iter_mut().zip(axes) {
                *a += b;
            }
        }
    }
    let n = records.len().max(1) as f64;
    v.loss /= n as f32;
    v.e_r_deg /= n;
    v.e_t_m /= n;
    v.initial_e_r_deg /= n;
    v.initial_e_t_m /= n;
    for a in &mut v.per_axis {
        *a /= n;
    }
    Ok(v)
}

/// Trains (or resumes, when `out` holds a checkpoint and `resume`) and writes checkpoints into
/// `out`. `on_step(step, steps, loss)` reports progress.
pub fn train(
    datasets: &[Dataset],
    validation: Option<&[PairRecord]>,
    out: &Path,
    config: &TrainConfig,
    resume: bool,
    mut on_step: impl FnMut(usize, usize, f32),
) -> Result<CheckpointState> {
    let (records, vc) = load_records(datasets)?;
    if (vc.height as usize, vc.width as usize) != (config.net.height, config.net.width) {
        bail!(
            "the datasets' virtual camera is {}x{}, the network takes {}x{}",
            vc.width,
            vc.height,
            config.net.width,
            config.net.height
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (mut state, varmap, net) = if resume && out.join(STATE_FILE).exists() {
        let (state, vm, net) = load_checkpoint(out)?;
        if state.config != *config {
            bail!(
                "{} was trained with another configuration; resume with the same flags or choose a new folder",
                out.display()
            );
        }
        (state, vm, net)
    } else {
        let (mut vm, net) = SbNet::init(config.net, config.seed)?;
        if let Some(from) = &config.init_from {
            let (init, _, _) = load_checkpoint(from).with_context(|| format!("--init {}", from.display()))?;
            if init.config.net != config.net {
                bail!(
                    "--init {}: another network ({:?}) than this run's ({:?})",
                    from.display(),
                    init.config.net,
                    config.net
                );
            }
            vm.load(from.join(MODEL_FILE)).with_context(|| format!("reading {}", from.join(MODEL_FILE).display()))?;
        }
        let state = CheckpointState {
            config: config.clone(),
            step: 0,
            datasets: datasets.iter().map(DatasetRef::of).collect(),
            virtual_camera: vc,
            history: Vec::new(),
            seconds: 0.0,
            validation: None,
        };
        (state, vm, net)
    };
    let mut opt = AdamW::new(&varmap, config.weight_decay)?;
    if state.step > 0 {
        opt.load(&out.join(OPTIM_FILE))?;
        opt.step = state.step;
    }
    let started = std::time::Instant::now();
    let seconds_before = state.seconds;
    let mut order: Vec<usize> = Vec::new();
    let mut buf = Vec::new();
    let per_epoch = records.len().div_ceil(config.batch).max(1);
    let (mut acc, mut acc_n) = ([0f32; 4], 0usize);
    while state.step < config.steps {
        let step = state.step;
        // The order of each epoch is a function of the seed and the epoch: a resumed run sees
        // the same batches as an uninterrupted one.
        let epoch = step / per_epoch;
        if order.is_empty() || step % per_epoch == 0 {
            order = (0..records.len()).collect();
            order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(
                config.seed ^ (epoch as u64 + 1).wrapping_mul(0x9e37_79b9),
            ));
        }
        let at = (step % per_epoch) * config.batch;
        let batch: Vec<&PairRecord> =
            order[at..(at + config.batch).min(order.len())].iter().map(|&i| &records[i]).collect();
        let x = batch_input(&batch, &vc, &config.diffmap, &mut buf)?;
        let y = Targets::of(&batch, config.cloud_points, &Device::Cpu)?;
        let (r, t) = net.forward_train(&x)?;
        let l = loss(&r, &t, &y, config.translation_weight)?;
        let total: f32 = l.total.to_scalar()?;
        if !total.is_finite() {
            bail!("the loss is {total} at step {step}: lower --lr (the checkpoint before it is in {})", out.display());
        }
        let grads = l.total.backward()?;
        opt.apply(&grads, one_cycle(step, config.steps, config.lr_max, config.warmup))?;
        state.step += 1;
        for (a, v) in acc.iter_mut().zip([total, l.rotation, l.translation, l.cloud]) {
            *a += v;
        }
        acc_n += 1;
        on_step(state.step, config.steps, total);
        if state.step % 20 == 0 || state.step == config.steps {
            let n = acc_n as f32;
            state.history.push((state.step, acc[0] / n, acc[1] / n, acc[2] / n, acc[3] / n));
            acc = [0.0; 4];
            acc_n = 0;
        }
        if state.step % config.checkpoint_every == 0 || state.step == config.steps {
            state.seconds = seconds_before + started.elapsed().as_secs_f64();
            if state.step == config.steps {
                if let Some(v) = validation {
                    state.validation = Some(validate(&net, v, &vc, config)?);
                }
            }
            save_checkpoint(out, &varmap, &opt, &state)?;
        }
    }
    Ok(state)
}

fn save_checkpoint(out: &Path, varmap: &VarMap, opt: &AdamW, state: &CheckpointState) -> Result<()> {
    // Weights and moments first, the state last: a state file always names a complete step.
    let tmp = out.join(format!("{MODEL_FILE}.tmp"));
    varmap.save(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, out.join(MODEL_FILE))?;
    let tmp = out.join(format!("{OPTIM_FILE}.tmp"));
    opt.save(&tmp)?;
    std::fs::rename(&tmp, out.join(OPTIM_FILE))?;
    let text = serde_json::to_string_pretty(state)?;
    dstcalib::checkpoint::write_atomic(&out.join(STATE_FILE), text.as_bytes())
        .with_context(|| format!("writing {}", out.join(STATE_FILE).display()))?;
    Ok(())
}
