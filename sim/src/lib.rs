//! The virtual lab: from a seed, exactly what a real two-camera capture session records, plus
//! the ground truth.
//!
//! A take is built from
//! - a procedural **articulated object** of one of eleven categories ([`Category`]), with random
//!   sizes and proportions, ArUco **markers** stuck on every link ([`MarkerConfig`]) and triangle
//!   meshes as geometry (open to meshes from other sources);
//! - a **demonstration** ([`MotionScript`]): which joints, in which order, with which speed
//!   profiles and pauses, some operated twice, and a **hand and forearm** that follow the
//!   grasped handle and occlude what they pass;
//! - a **rig** ([`RigConfig`]) of two colour cameras with Brown–Conrady lenses, one of which also
//!   records depth, placed 1–2 m from the object;
//! - a **renderer** ([`CameraRenderer`]) that draws with occlusion through the exact lens model,
//!   printed patterns anti-aliased at their true position, and **sensor models**
//!   ([`ColorSensorConfig`], [`DepthSensorConfig`]) for noise, blur, lighting and depth errors.
//!
//! [`simulate`] writes the take in the recording format of `pokenet-capture` (the same file a
//! real capture writes), the object description, and the ground truth ([`GroundTruth`]). The
//! board mode ([`Subject::Board`]) films a calibration board instead.
//!
//! # Conventions
//! - **World frame**: z up, the floor at z = 0; an object's base frame has x to its right, y
//!   from its front to its back, z up, the origin under the footprint's centre.
//! - **Camera frames** are OpenCV's (x right, y down, z forward); camera 0 is the rig frame.
//! - **Marker frame** is OpenCV's: origin at the centre, x right, y up on the printed face,
//!   z out of it; corners in the order top-left, top-right, bottom-right, bottom-left.
//! - **Joint states**: 0 = closed, positive = open; revolute in radians about the axis by the
//!   right-hand rule, prismatic in metres along it.
//! - **Units**: metres, radians, nanoseconds (`_ns`) for timestamps, millimetres for depth
//!   pixels.

mod board;
mod categories;
mod error;
mod markers;
mod mesh;
mod motion;
mod object;
mod render;
mod rig;
mod scene;
mod sensor;
mod take;
mod truth;

pub use board::{BoardMotion, BoardMotionConfig};
pub use error::SimError;
pub use markers::{
    LinkCoverage, MAX_VIEW_ANGLE_DEG, MIN_SIDE_PX, MarkerConfig, PlacementCamera, link_coverage,
    marker_corners, place_markers, placement_views, sticker_meshes,
};
pub use mesh::{INK_BLACK, Material, Mesh, PAPER_WHITE, Texture};
pub use motion::{HandSegment, MotionConfig, MotionScript, Operation, Profile};
pub use object::{
    ArticulatedObject, Category, Joint, JointKind, Link, MarkerPlacement, Requirement, StickerFace,
    Support,
};
pub use render::{
    CameraRenderer, LABEL_BOARD, LABEL_ENVIRONMENT, LABEL_HAND, LABEL_LINK0, LABEL_NONE, Lighting,
    RenderOptions, RenderedView, SceneItem,
};
pub use rig::{COLOR0, COLOR1, DEPTH0, RigConfig, SimRig, look_at};
pub use scene::{Environment, HandModel, SceneModel, SceneState};
pub use sensor::{
    ColorSensorConfig, ColorTakeSettings, DepthSensorConfig, color_image, depth_image,
};
pub use take::{
    CaptureConfig, FrameSink, LightingConfig, Progress, SimConfig, SimReport, StageTiming, Subject,
    build_object, object_description, object_scene, simulate, simulate_into, truth_path,
};
pub use truth::{
    BoardTruth, GroundTruth, JointTruth, MarkerTruth, ObjectTruth, OperationTruth, Sample,
    StreamTruth, TRUTH_SCHEMA, TRUTH_VERSION,
};

/// The sim's rig module, for generating rigs outside a take.
pub mod rigs {
    pub use crate::rig::generate;
}
