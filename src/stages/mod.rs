//! The pipeline's stages as plain code (ARCHITECTURE.md): inputs -> outputs, no transport
//! inside. `depth` (image -> relative depth), `refine` (robust DAR: relative -> metric depth at
//! the current extrinsic), `infer` (the frame's camera depth cloud and the depth-free check
//! data; the learned evaluation module plugs in here), `average` (the window pose estimator,
//! per-frame refinements, top-x averaging, the checks and the verdict).
//!
//! Every stage takes borrowed inputs (`Stage::In<'a>`), so a transport that holds its data in
//! shared memory hands out views and nothing is copied on the way in. [`crate::calibrate`]
//! runs the stages one after another on one thread; [`crate::pipeline`] runs each on its own
//! thread over a [`crate::transport`]; the iceoryx2 processes reuse the same structs.

mod average;
mod depth;
mod infer;
mod refine;

pub use crate::geometry::CameraCloudConfig as InferConfig;
pub use average::{
    learned_evaluation_point, paths_agreement, state_name, translation_consensus, window_state, AverageInput,
    AverageStage, Consensus, ConvergedWindows, MiHistory, Published, TranslationCandidates, Window, WindowConfig,
    WindowPublisher, WindowState, CHECK_NOISE, LEARNED_CHAIN_MAX, MI_AGREE_M, MI_HISTORY, MI_MIN_AGREEING, MI_MOVE_M,
    MI_SEARCH_POINTS, PATHS_AGREE_FLOOR_DEG, PATHS_AGREE_SIGMAS, PATHS_COMPARE_WITHIN_M,
};
pub use depth::{DepthInput, DepthStage};
pub use infer::{FrameCloud, InferInput, InferStage, LearnedEstimate};
pub use refine::{MetricDepth, RefineInput, RefineStage};

/// Why a stage produced nothing for an input: counted and reported, never a crash.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Reject {
    /// The input is malformed (wrong size, NaN, ...): a user or an upstream stage is at fault.
    #[error("rejected: {0}")]
    BadInput(String),
    /// The input is valid but this frame cannot be used (for example DAR found too few anchors).
    #[error("skipped: {0}")]
    Unusable(String),
    /// The stage itself failed (a model error): the stage goes on with the next input.
    #[error("stage error: {0}")]
    Failed(String),
}

/// One stage: a plain struct that turns one (borrowed) input into at most one output.
pub trait Stage {
    type In<'a>;
    type Out;
    fn name(&self) -> &'static str;
    /// `Ok(None)`: the input was taken but there is nothing to send yet (a window filling up).
    fn process(&mut self, input: Self::In<'_>) -> Result<Option<Self::Out>, Reject>;
}

/// An RGB8 image borrowed from wherever it lies (a `Vec` or a shared-memory sample).
pub type RgbView<'a> = image::ImageBuffer<image::Rgb<u8>, &'a [u8]>;

/// A view of an owned image.
pub fn rgb_view(image: &image::RgbImage) -> RgbView<'_> {
    RgbView::from_raw(image.width(), image.height(), image.as_raw().as_slice()).expect("an RgbImage holds w*h*3 bytes")
}

/// A frame's sequence number through the pipeline (the LiDAR scan's, which the image was
/// paired with).
pub type Seq = u64;
