//! `dstcalib-trainer`: train the single-branch evaluation module, validate it, export it.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use dstcalib::dataset::Dataset;
use dstcalib::diffmap::DiffMapConfig;
use dstcalib_trainer::model::SbConfig;
use dstcalib_trainer::train::{load_checkpoint, load_records, train, validate, TrainConfig};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "dstcalib_trainer",
    about = "Train, validate and export dstcalib's single-branch evaluation module (CPU)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train on `dstcalib dataset` folders; checkpoints go into --out (resumable).
    Train {
        /// Dataset folders (repeat the flag for several).
        #[arg(long, required = true)]
        data: Vec<PathBuf>,
        /// Held-out dataset folders: validated at the end, the result kept in the checkpoint.
        #[arg(long)]
        val: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        #[arg(long, default_value_t = 8)]
        batch: usize,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 200)]
        checkpoint_every: usize,
        /// Continue from the checkpoint in --out (same flags).
        #[arg(long)]
        resume: bool,
        /// Start from this checkpoint's weights (fine-tuning: a fresh optimiser and schedule).
        #[arg(long)]
        init: Option<PathBuf>,
        /// Batch normalisation after the backbone's convolutions (folded at export; it did not
        /// help in the probes of models/EXPERIMENTS.md).
        #[arg(long)]
        batch_norm: bool,
        /// Clamp [Δ]+ to ±M metres; 0: unclamped (unclamped models did not learn translation at
        /// all: models/EXPERIMENTS.md).
        #[arg(long, default_value_t = 2.0, allow_negative_numbers = true)]
        delta_clip: f32,
        /// The weight of L_t in the loss (docs/method.md §6: 1). Higher asks the translation head for
        /// more where L_cloud's gradient is mostly the rotation's.
        #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
        translation_weight: f64,
    },
    /// Errors of a checkpoint's corrections on dataset folders (e_r, e_t, per axis).
    Validate {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, required = true)]
        data: Vec<PathBuf>,
    },
    /// Train the synthetic-world monocular depth network (RGB -> relative disparity) on the
    /// renders' true depth; writes model.safetensors and state.json into --out.
    DepthTrain {
        /// Synthetic sources (repeat the flag), e.g. synth:kitti-left,seed=0.
        #[arg(long, required = true)]
        source: Vec<String>,
        /// Frames taken from each source.
        #[arg(long, default_value_t = 150)]
        frames: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 3000)]
        steps: usize,
        #[arg(long, default_value_t = 8)]
        batch: usize,
        #[arg(long, default_value_t = 2e-3)]
        lr: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write a depth checkpoint as ONNX and its model card (<stem>.card.toml beside it).
    DepthExport {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a checkpoint as ONNX with its metadata.
    Export {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

fn open_all(dirs: &[PathBuf]) -> Result<Vec<Dataset>> {
    dirs.iter().map(|d| Dataset::open(d).with_context(|| format!("dataset {}", d.display()))).collect()
}

fn main() -> Result<()> {
    dstcalib::tune_process();
    match Cli::parse().command {
        Command::Train {
            data,
            val,
            out,
            steps,
            batch,
            lr,
            seed,
            checkpoint_every,
            resume,
            init,
            batch_norm,
            delta_clip,
            translation_weight,
        } => {
            if !(translation_weight >= 0.0 && translation_weight.is_finite()) {
                bail!(
                    "--translation-weight {translation_weight}: give a weight of 0 or more (1 is docs/method.md §6's)"
                );
            }
            if !(delta_clip >= 0.0 && delta_clip.is_finite()) {
                bail!("--delta-clip {delta_clip}: give a clamp in metres (0 for none)");
            }
            let defaults = TrainConfig::default();
            if batch == 0 || steps == 0 {
                bail!("--batch and --steps must be at least 1");
            }
            let config = TrainConfig {
                steps,
                batch,
                lr_max: lr,
                seed,
                checkpoint_every: checkpoint_every.max(1),
                init_from: init,
                translation_weight,
                net: SbConfig { batch_norm, ..defaults.net },
                diffmap: DiffMapConfig { delta_clip_m: (delta_clip > 0.0).then_some(delta_clip), ..defaults.diffmap },
                ..defaults
            };
            let datasets = open_all(&data)?;
            let val_records = if val.is_empty() { None } else { Some(load_records(&open_all(&val)?)?.0) };
            let pairs: usize = datasets.iter().map(|d| d.manifest.records).sum();
            eprintln!(
                "train: {pairs} pairs in {} dataset(s), {steps} steps of {batch}, OneCycle peak lr {lr}, checkpoints in {}",
                datasets.len(),
                out.display()
            );
            let bar = ProgressBar::new(steps as u64);
            bar.set_style(
                ProgressStyle::with_template("train {bar:30} {pos}/{len} steps, {elapsed} ({eta} left) loss {msg}")
                    .expect("valid template"),
            );
            let mut smooth = None::<f32>;
            let state = train(&datasets, val_records.as_deref(), &out, &config, resume, |step, _, l| {
                let s = smooth.map_or(l, |s| 0.95 * s + 0.05 * l);
                smooth = Some(s);
                bar.set_position(step as u64);
                bar.set_message(format!("{s:.4}"));
                // Without a terminal (a log file) the bar is hidden: a line every 100 steps.
                if bar.is_hidden() && step % 100 == 0 {
                    eprintln!("train: step {step}/{steps}, loss {s:.4}, {:.0} s", bar.elapsed().as_secs_f64());
                }
            })?;
            bar.finish_and_clear();
            let first = state.history.first().map_or(f32::NAN, |h| h.1);
            let last = state.history.last().map_or(f32::NAN, |h| h.1);
            println!("trained {} steps in {:.0} s: loss {first:.4} -> {last:.4}", state.step, state.seconds);
            if let Some(v) = &state.validation {
                println!("{}", serde_json::to_string_pretty(v)?);
            }
        }
        Command::Validate { checkpoint, data } => {
            let (state, _vm, net) = load_checkpoint(&checkpoint)?;
            let sets = open_all(&data)?;
            let trained = state.datasets.first().map(|d| d.q_stride);
            for d in &sets {
                if trained.is_some_and(|s| s != d.manifest.q_stride) {
                    bail!(
                        "{}: pairs rendered from a stride-{} camera depth cloud, the model was trained on stride {}: write the set again with --q-stride {}",
                        d.dir.display(),
                        d.manifest.q_stride,
                        trained.unwrap_or_default(),
                        trained.unwrap_or_default()
                    );
                }
            }
            let (records, vc) = load_records(&sets)?;
            let v = validate(&net, &records, &vc, &state.config)?;
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        Command::DepthTrain { source, frames, out, steps, batch, lr, seed } => {
            use dstcalib_trainer::depthnet::{load_samples, train_depth, DepthNetConfig};
            if batch == 0 || steps == 0 {
                bail!("--batch and --steps must be at least 1");
            }
            let config = DepthNetConfig::default();
            let bar = ProgressBar::new((frames * source.len()) as u64);
            bar.set_style(
                ProgressStyle::with_template("depth-train: rendering {bar:30} {pos}/{len} frames, {elapsed}")
                    .expect("valid template"),
            );
            let samples = load_samples(&source, frames, &config, || bar.inc(1))?;
            bar.finish_and_clear();
            eprintln!(
                "depth-train: {} frames, {steps} steps of {batch}, peak lr {lr} -> {}",
                samples.len(),
                out.display()
            );
            let bar = ProgressBar::new(steps as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "depth-train {bar:30} {pos}/{len} steps, {elapsed} ({eta} left) loss {msg}",
                )
                .expect("valid template"),
            );
            let mut smooth = None::<f32>;
            let (state, _) =
                train_depth(&samples, &source, frames, config, steps, batch, lr, seed, &out, |step, l| {
                    let s = smooth.map_or(l, |s| 0.95 * s + 0.05 * l);
                    smooth = Some(s);
                    bar.set_position(step as u64);
                    bar.set_message(format!("{s:.4}"));
                    if bar.is_hidden() && step % 100 == 0 {
                        eprintln!(
                            "depth-train: step {step}/{steps}, loss {s:.4}, {:.0} s",
                            bar.elapsed().as_secs_f64()
                        );
                    }
                })?;
            bar.finish_and_clear();
            let first = state.history.first().map_or(f32::NAN, |h| h.1);
            let last = state.history.last().map_or(f32::NAN, |h| h.1);
            println!("trained {} steps in {:.0} s: loss {first:.4} -> {last:.4}", state.step, state.seconds);
        }
        Command::DepthExport { checkpoint, out } => {
            use dstcalib_trainer::depthnet::{learned_sign, load_samples};
            let (mut state, net) = dstcalib_trainer::depthnet::load_depth(&checkpoint)?;
            // The output's sign against disparity, measured again on a few training frames
            // (checkpoints written before the state recorded it say +1 whatever was learned).
            let samples = load_samples(&state.sources[..state.sources.len().min(2)], 4, &state.config, || {})?;
            let sign = learned_sign(&net, &samples)?;
            if sign != state.output_sign {
                eprintln!("depth-export: the output falls with disparity: the card says sign = {sign}");
            }
            state.output_sign = sign;
            dstcalib_trainer::depthnet::export_depth(&net, &state, &out)?;
            println!("wrote {} and its card (output sign {sign})", out.display());
        }
        Command::Export { checkpoint, out } => {
            let (state, _vm, net) = load_checkpoint(&checkpoint)?;
            dstcalib_trainer::export::export(&net, &state, &out)?;
            println!("wrote {} (step {}, {} MACs per frame)", out.display(), state.step, net.macs());
        }
    }
    Ok(())
}
