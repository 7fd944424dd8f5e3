//! Geometry: rigid transforms, cameras, projection and perturbations. No I/O.

mod camera;
mod perturb;
mod project;
mod se3;

pub use camera::{
    undistort_image, IntrinsicsError, PinholeCamera, UndistortMap, VIRTUAL_FOCAL_PX, VIRTUAL_HEIGHT, VIRTUAL_WIDTH,
};
pub use perturb::{perturbation_of_size, sample_perturbation, PerturbRange, Perturbation, AXIS_WEIGHTS};
pub use project::{
    backproject_depth, camera_cloud, project_zbuffer, project_zbuffer_reference, CameraCloudConfig, PixelRounding,
    ZBuffer, MIN_DEPTH_M,
};
pub use se3::{wrap_deg, Se3, Se3Error};
