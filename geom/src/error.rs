use thiserror::Error;

/// Errors of the geometry crate.
#[derive(Debug, Error)]
pub enum GeomError {
    /// A camera model parameter is outside what the model can represent.
    #[error("invalid camera intrinsics: {0}")]
    InvalidIntrinsics(String),
    /// A quaternion or rotation matrix is not a rotation.
    #[error("invalid rotation: {0}")]
    InvalidRotation(String),
    /// A camera name that the rig does not have.
    #[error("rig has no camera named {0:?}")]
    UnknownCamera(String),
    /// A rig description that contradicts itself.
    #[error("invalid rig: {0}")]
    InvalidRig(String),
}
