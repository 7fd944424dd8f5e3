//! The depth stage: an undistorted camera image -> relative depth d^C (docs/method.md §2).

use super::{Reject, RgbView, Seq, Stage};
use crate::depth::{DepthSource, RelativeDepth};
use crate::synth::SyntheticTruth;
use std::borrow::BorrowMut;

/// Holds its depth source by value (a stage thread or process) or borrowed (`calibrate`).
pub struct DepthStage<D: BorrowMut<DepthSource> = DepthSource> {
    pub depth: D,
}

/// One image for the depth stage.
pub struct DepthInput<'a> {
    pub seq: Seq,
    /// The source's frame index (seeds the simulated depth, so it is reproducible per frame).
    pub index: usize,
    pub image: RgbView<'a>,
    /// Exact depth, for the simulated monocular depth of synthetic recordings.
    pub truth: Option<&'a SyntheticTruth>,
}

impl<D: BorrowMut<DepthSource>> DepthStage<D> {
    pub fn new(depth: D) -> Self {
        Self { depth }
    }
}

impl<D: BorrowMut<DepthSource>> Stage for DepthStage<D> {
    type In<'a> = DepthInput<'a>;
    type Out = RelativeDepth;

    fn name(&self) -> &'static str {
        "depth"
    }

    fn process(&mut self, input: DepthInput<'_>) -> Result<Option<RelativeDepth>, Reject> {
        let mut out = RelativeDepth::default();
        self.depth
            .borrow_mut()
            .relative_depth(input.index, &input.image, input.truth, &mut out)
            .map_err(|e| Reject::Failed(e.to_string()))?;
        Ok(Some(out))
    }
}
