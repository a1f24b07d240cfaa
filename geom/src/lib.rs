//! Geometry shared by every crate of the workspace: typed rigid transforms, the camera model and
//! the camera rig.
//!
//! # Conventions
//! - **Transforms** are named `target_from_source` and compose right to left:
//!   `p_in_world = world_from_camera * p_in_camera`. The type [`Transform<To, From>`] carries the
//!   direction, so `camera_from_world * p_in_link` does not compile unless the point is in
//!   [`frame::World`].
//! - **Units**: metres, radians, seconds; names carry the unit where it is not obvious (`_m`,
//!   `_rad`, `_ns`, `_px`). Geometry is `f64`.
//! - **Camera frame** is OpenCV's: x right, y down, z forward (out of the lens). Pixel `(0, 0)` is
//!   the *centre* of the top-left pixel, as in OpenCV's `projectPoints`.
//! - **Distortion** is OpenCV's five-parameter Brown–Conrady model `(k1, k2, p1, p2, k3)`, called
//!   `plumb_bob` by ROS and Foxglove.
//! - **Rig**: camera 0 is the reference; every camera stores `camera_from_rig` where the rig frame
//!   is camera 0's optical frame.
//! - **Quaternions** serialise as `[x, y, z, w]`.

mod camera;
mod error;
mod rig;
mod transform;

pub use camera::{BrownConrady, CameraIntrinsics};
pub use error::GeomError;
pub use rig::{Rig, RigCamera, StreamKind};
pub use transform::{Transform, frame};

pub use nalgebra;

/// `acos` with its argument clamped to `[-1, 1]`, so rounding never produces NaN.
#[must_use]
pub fn safe_acos(x: f64) -> f64 {
    #[allow(clippy::disallowed_methods)]
    x.clamp(-1.0, 1.0).acos()
}

/// Angle between two directions in radians, in `[0, π]`.
#[must_use]
pub fn angle_between(a: &nalgebra::Vector3<f64>, b: &nalgebra::Vector3<f64>) -> f64 {
    // atan2 of |a×b| and a·b is accurate for small and near-π angles alike.
    a.cross(b).norm().atan2(a.dot(b))
}
