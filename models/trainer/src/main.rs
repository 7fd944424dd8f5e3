//! `dstcalib-trainer`: train the single-branch evaluation module, validate it, export it.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use dstcalib::dataset::Dataset;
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
        #[arg(long, default_value_t = 5e-4)]
        lr: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 200)]
        checkpoint_every: usize,
        /// Continue from the checkpoint in --out (same flags).
        #[arg(long)]
        resume: bool,
    },
    /// Errors of a checkpoint's corrections on dataset folders (e_r, e_t, per axis).
    Validate {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, required = true)]
        data: Vec<PathBuf>,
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
    dstcalib::nn::tune_tract_for_cpu();
    match Cli::parse().command {
        Command::Train { data, val, out, steps, batch, lr, seed, checkpoint_every, resume } => {
            if batch == 0 || steps == 0 {
                bail!("--batch and --steps must be at least 1");
            }
            let config = TrainConfig {
                steps,
                batch,
                lr_max: lr,
                seed,
                checkpoint_every: checkpoint_every.max(1),
                ..Default::default()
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
            let (records, vc) = load_records(&open_all(&data)?)?;
            let v = validate(&net, &records, &vc, &state.config)?;
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        Command::Export { checkpoint, out } => {
            let (state, _vm, net) = load_checkpoint(&checkpoint)?;
            dstcalib_trainer::export::export(&net, &state, &out)?;
            println!("wrote {} (step {}, {} MACs per frame)", out.display(), state.step, net.macs());
        }
    }
    Ok(())
}
