//! Argument groups that the stage processes share with the offline commands: where the
//! relative depth comes from, and how the learned module runs. They are clap structs because a
//! deploy file's `args` are checked by the stage's own parser before anything starts.

use dstcalib::sb::Pathway;

/// The deploy's and the stages' name for the learned module inside the binary (`--sb-model
/// shipped`).
pub const SHIPPED_MODULE: &str = "shipped";

/// The pathways a stream runs (`run --pathway`, a deploy's `pathway`, `average --pathway`).
pub const STREAM_PATHWAYS: [Pathway; 3] = [Pathway::Pe, Pathway::SbStar, Pathway::PeSbStar];

/// Where a command's relative depth comes from (shared by dar-eval, calibrate, eval).
#[derive(Debug, clap::Args)]
pub struct DepthArgs {
    /// The depth network (ONNX). Its model card is X.toml or X.card.toml beside it, or --model-card.
    #[arg(long, conflicts_with = "depth")]
    pub depth_model: Option<std::path::PathBuf>,
    /// The depth network's model card (default: X.toml or X.card.toml beside X.onnx).
    #[arg(long)]
    pub model_card: Option<std::path::PathBuf>,
    /// `shipped` (the depth network dstcalib ships, trained on its synthetic world: the default
    /// on synth: sources) or `simulated[:PRESET]` (ideal, good, weak; default good: the
    /// synthetic world's simulated monocular depth instead of a network, synthetic recordings
    /// only).
    #[arg(long)]
    pub depth: Option<String>,
}

/// The `--help` heading of the learned module's flags (`--sb-*`): the experimental knobs, apart
/// from the flags every calibration needs.
pub const LEARNED_HEADING: &str = "The learned module (--pathway sb, sb-star, pe-sb-star; experimental knobs)";

/// The learned pathways' module and how it runs (shared by calibrate and eval).
#[derive(Debug, clap::Args)]
pub struct SbArgs {
    /// The evaluation module (ONNX exported by models/trainer, with its metadata); default: the
    /// one dstcalib ships (models/sb_kitti_double.onnx, inside the binary).
    #[arg(help_heading = LEARNED_HEADING, long)]
    pub sb_model: Option<std::path::PathBuf>,
    /// A second module (same kind of file) for SB's rounds after the first and for SB*'s
    /// self-consistency score: a cascade, the refiner trained at a smaller rotation range.
    /// Needs more than one round in all (--sb-iterations or --sb-passes 2 or more).
    #[arg(help_heading = LEARNED_HEADING, long)]
    pub sb_refiner: Option<std::path::PathBuf>,
    /// Rounds of SB per frame and pass (render again at the corrected extrinsic, correct
    /// again). Default 1, and 3 for PE+SB* (see --sb-passes).
    #[arg(help_heading = LEARNED_HEADING, long)]
    pub sb_iterations: Option<usize>,
    /// Which of those rounds move the translation (the others correct the rotation only):
    /// every, first or last.
    #[arg(help_heading = LEARNED_HEADING, long, value_enum, default_value_t = dstcalib::sb::SbOptions::default().translation)]
    pub sb_translation: dstcalib::sb::SbTranslation,
    /// SB*: the fraction of per-frame estimates kept for the average (docs/method.md §8's x).
    #[arg(help_heading = LEARNED_HEADING, long, default_value_t = 0.3)]
    pub sb_keep: f64,
    /// PE+SB*: weight of the L_eva' prior (squared; 1° counts as 0.1 m).
    #[arg(help_heading = LEARNED_HEADING, long, default_value_t = 1.0)]
    pub sb_prior: f64,
    /// PE+SB*: the share of that weight on SB*'s translation (1: docs/method.md §7's L_eva'; 0: the
    /// prior pulls on the rotation only and the estimator's translation is its own)
    #[arg(help_heading = LEARNED_HEADING, long, default_value_t = dstcalib::sb::SbOptions::default().prior_translation)]
    pub sb_prior_translation: f64,
    /// PE+SB*: polish the estimator's rotation by MI then the edge score (off by default: the
    /// polish sees neither L_CD nor L_eva'; models/EXPERIMENTS.md has the measurements)
    #[arg(help_heading = LEARNED_HEADING, long, default_value_t = dstcalib::sb::SbOptions::default().polish, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub sb_polish: bool,
    /// Passes of SB over the window: each after the first refines the camera depth (DAR) at the
    /// previous pass's result and runs SB from there (SB*: from the previous average). Default
    /// 6 passes of one round for SB*; 1 pass for `eval --pathway sb` (one frame gains nothing
    /// from passes) and for PE+SB*, with 3 rounds (models/EXPERIMENTS.md has the measurements).
    #[arg(help_heading = LEARNED_HEADING, long, value_parser = clap::value_parser!(u64).range(1..))]
    pub sb_passes: Option<u64>,
    /// PE+SB*: start SB* at the pose estimator's result (run first from the initial guess, with
    /// `--coarse` when given) instead of at the coarse search's rotation.
    #[arg(help_heading = LEARNED_HEADING, long, default_value_t = dstcalib::sb::SbOptions::default().pe_first, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub sb_pe_first: bool,
}

impl SbArgs {
    /// The module, loaded when `pathway` is a learned one.
    pub fn module_for(&self, pathway: Pathway) -> anyhow::Result<Option<dstcalib::sb::EvalModule>> {
        if !(self.sb_keep > 0.0 && self.sb_keep <= 1.0) {
            anyhow::bail!("--sb-keep {}: expected a fraction in (0, 1]", self.sb_keep);
        }
        if !pathway.is_learned() {
            return Ok(None);
        }
        let name = self.sb_model.as_deref().map_or(dstcalib::shipped::SB_NAME.into(), |p| p.display().to_string());
        let o = self.options(pathway);
        if self.sb_refiner.is_some() && o.iterations < 2 && o.passes < 2 {
            anyhow::bail!(
                "--sb-refiner runs SB's rounds after the first, and --sb-iterations {} with --sb-passes {} has none: give --sb-iterations or --sb-passes 2 or more",
                o.iterations, o.passes
            );
        }
        eprintln!("loading and optimising {name} ...");
        let module = dstcalib::sb::EvalModule::load_or_shipped(self.sb_model.as_deref())?;
        Ok(Some(match &self.sb_refiner {
            None => module,
            Some(p) => {
                eprintln!("loading and optimising the refiner {} ...", p.display());
                module.with_refiner(dstcalib::sb::EvalModule::load(p)?)?
            }
        }))
    }

    /// What ran the learned pathway, for a report: the module's and the refiner's files, the
    /// rounds, which rounds moved the translation, SB*'s kept fraction, PE+SB*'s prior weight.
    /// All null for the pose estimator alone (`module` None).
    pub fn report_fields(module: Option<&dstcalib::sb::EvalModule>, o: &dstcalib::sb::SbOptions) -> serde_json::Value {
        serde_json::json!({
            "sb_model": module.map(|m| m.path.display().to_string()),
            "sb_refiner": module.and_then(|m| m.refiner_path()).map(|p| p.display().to_string()),
            "sb_iterations": module.map(|_| o.iterations),
            "sb_translation": module.map(|_| o.translation),
            "sb_keep": module.map(|_| o.keep_fraction),
            "sb_prior": module.map(|_| o.prior_weight),
            "sb_prior_translation": module.map(|_| o.prior_translation),
            "sb_polish": module.map(|_| o.polish),
            "sb_passes": module.map(|_| o.passes),
            "sb_pe_first": module.map(|_| o.pe_first),
        })
    }

    /// How `pathway` runs the module: `--sb-passes` x `--sb-iterations` default to 6 x 1 for
    /// SB* ([`dstcalib::sb::SbOptions::default`]), 1 x 1 for SB on one frame, 1 x 3 for PE+SB*.
    pub fn options(&self, pathway: Pathway) -> dstcalib::sb::SbOptions {
        let d = dstcalib::sb::SbOptions::default();
        let (passes, iterations) = match pathway {
            Pathway::Sb => (1, 1),
            Pathway::PeSbStar => (1, 3),
            Pathway::Pe | Pathway::SbStar => (d.passes, d.iterations),
        };
        let passes = self.sb_passes.map_or(passes, |p| p as usize);
        dstcalib::sb::SbOptions {
            iterations: self.sb_iterations.unwrap_or(iterations).max(1),
            translation: self.sb_translation,
            keep_fraction: self.sb_keep,
            prior_weight: self.sb_prior,
            prior_translation: self.sb_prior_translation,
            polish: self.sb_polish,
            passes,
            pe_first: self.sb_pe_first,
        }
    }
}

/// Whether a source spec names the synthetic world (where the shipped depth network is the
/// default depth).
pub fn is_synthetic(source: &str) -> bool {
    source.starts_with("synth:") || source == "synth"
}

impl DepthArgs {
    /// The depth of a command over `source` (its spec): the flags', else the shipped network
    /// on synthetic sources.
    pub fn open(&self, seed: u64, source: &str) -> anyhow::Result<dstcalib::depth::DepthSource> {
        use dstcalib::depth::{DepthModel, DepthSource, ModelCard};
        match (&self.depth_model, &self.depth) {
            (Some(onnx), _) => {
                let card = match &self.model_card {
                    Some(p) => ModelCard::read(p)?,
                    None => ModelCard::find_beside(onnx)?.0,
                };
                eprintln!("loading and optimising {} ...", onnx.display());
                Ok(DepthSource::Model(Box::new(DepthModel::load(onnx, card)?)))
            }
            (None, Some(spec)) if spec == "shipped" => shipped_depth(),
            (None, Some(spec)) => Ok(DepthSource::simulated(spec, seed)?),
            (None, None) if is_synthetic(source) => shipped_depth(),
            (None, None) => anyhow::bail!(
                "no depth given for {source}: give its depth network with --depth-model ONNX (the shipped network, the default on synth: sources, is trained on the synthetic world only; --depth shipped forces it)"
            ),
        }
    }
}

pub fn shipped_depth() -> anyhow::Result<dstcalib::depth::DepthSource> {
    eprintln!("loading and optimising {} ...", dstcalib::shipped::DEPTH_NAME);
    Ok(dstcalib::depth::DepthSource::Model(Box::new(dstcalib::depth::DepthModel::shipped()?)))
}
