//! The synthetic world: procedural scenes, LiDAR and camera simulation, simulated monocular
//! depth and rigs. Our dataset, since nothing can be downloaded.

mod indoor;
mod lidar;
mod live;
mod mono;
mod raycast;
mod render;
mod rig;
mod scene;
mod world;

pub use indoor::{generate_indoor, CEILING_M};
pub use lidar::{simulate_sweep, LidarModel, SensorPose, SweepMotion, LIVOX_POINTS_PER_FRAME};
pub use live::{LiveStream, Pacing, SensorEvent};
pub use mono::{mono_preset, simulate_disparity, MonoSimParams, MONO_PRESETS};
pub use raycast::{intersect, Hit, Tracer};
pub use render::{render, SyntheticTruth, SKY_ID};
pub use rig::{rig_preset, CameraMount, Rig, RigError, RIG_PRESETS};
pub use scene::Ground;
pub use scene::{
    generate_street, Material, Primitive, RoadGeometry, Scene, SceneKind, Shape, StreetParams, EGO_LANE_Y,
};
pub use world::{SynthFrame, World};
