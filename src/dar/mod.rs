//! DAR: depth anchor refinement (docs/method.md §3), plus the baselines and the robust mode.
//!
//! Everything here is pure: anchors in, a monotone map from relative depth d^C to metres
//! out, with diagnostics. Degenerate inputs give a result with a reason, never a panic.

mod chain;
mod fit;
mod robust;

pub use chain::{is_convex_chain, longest_convex_chain, longest_convex_chain_brute, paper_convex_chain, ChainScratch};
pub use fit::{
    collect_anchors, fit_dar, fit_disparity_lsq, fit_median_scale, thin_stage1, DarConfig, DarDiagnostics, DarFit,
    DarScratch, DegenerateReason, DepthMapping,
};
pub use robust::{fit_robust, fit_robust_with, RobustChoice, RobustFit, ROBUST_CHAIN_WEIGHTS};

/// A raw anchor: camera relative depth `x` = d^C in [0, 1], LiDAR depth `y` in metres, and
/// the pixel (row-major index) it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    pub x: f32,
    pub y: f32,
    pub pixel: u32,
}
