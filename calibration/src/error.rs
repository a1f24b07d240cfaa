use std::path::PathBuf;

use thiserror::Error;

/// Errors of the calibration crate. Variants about a file put its path last in the message.
#[derive(Debug, Error)]
pub enum CalibrationError {
    /// An ArUco dictionary name OpenCV does not define.
    #[error("unknown ArUco dictionary {name:?}; expected one of {known}")]
    UnknownDictionary {
        /// The name given.
        name: String,
        /// The accepted names, comma separated.
        known: String,
    },
    /// A marker id outside the dictionary.
    #[error("marker id {id} is outside dictionary {dictionary} ({size} markers)")]
    MarkerIdOutOfRange {
        /// The id asked for.
        id: u32,
        /// Dictionary name.
        dictionary: String,
        /// Number of markers in it.
        size: u32,
    },
    /// A board description field with an impossible value.
    #[error("invalid board: {field}: {reason}")]
    InvalidBoard {
        /// The field, as named in the board file.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A board file that does not parse or validate.
    #[error("{reason} in board file {}", path.display())]
    BoardFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Reading or writing a file failed.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done ("reading", "writing").
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// An OpenCV call failed.
    #[error("OpenCV {call}")]
    OpenCv {
        /// The OpenCV function.
        call: &'static str,
        /// OpenCV's error.
        source: opencv::Error,
    },
}

impl CalibrationError {
    pub(crate) fn cv(call: &'static str) -> impl FnOnce(opencv::Error) -> Self {
        move |source| Self::OpenCv { call, source }
    }
}
