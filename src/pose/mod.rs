//! Scoring, multi-frame averaging, the Chamfer loss and the depth-free independent checks
//! (docs/method.md §7-§8). Pure functions over buffers.

mod average;
mod chamfer;
mod check;
mod estimator;
mod global;
mod normals;

pub use average::{
    average, decide, quaternion_average, self_supervised_score, supervised_score, Averaged, FrameEstimate, Spread,
    Verdict, VerdictInputs, VerdictLimits, Weighting,
};
pub use chamfer::{chamfer, chamfer_brute, points_in_view, CameraCloud, PointTree};
pub use check::{
    checks_combined, edge_score, mutual_information, mutual_information_corrected, mutual_information_sampled,
    refine_pose, refine_rotation, refine_rotation_bounded, refine_rotation_edges, refine_rotation_mi,
    turned_about_camera_centre, CheckFrame, EDGE_JUMP_M,
};
pub use estimator::{
    coarse_rotation_search, estimate, estimate_window, per_frame_estimates, window_loss, EvaPrior, PeConfig, PeFrame,
    PeResult,
};
pub use global::{global_rotation_search, GlobalSearch, SearchBox};
pub use normals::grid_normals;
