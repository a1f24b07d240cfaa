use std::path::PathBuf;

use thiserror::Error;

/// Errors of the virtual lab. Variants about a file put its path last.
#[derive(Debug, Error)]
pub enum SimError {
    /// A configuration value that cannot be simulated; the message names the field.
    #[error("invalid simulation settings: {0}")]
    InvalidConfig(String),
    /// An OpenCV call failed.
    #[error("OpenCV: {0}")]
    OpenCv(String),
    /// Writing the recording failed.
    #[error(transparent)]
    Capture(#[from] pokenet_capture::CaptureError),
    /// A calibration-target error (dictionary, board).
    #[error(transparent)]
    Calibration(#[from] pokenet_calibration::CalibrationError),
    /// Reading or writing a file failed.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A ground-truth file that does not parse.
    #[error("{reason} in ground-truth file {}", path.display())]
    Truth {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}
