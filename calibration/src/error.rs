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
    /// Input that cannot be used (wrong sizes, nothing to calibrate from, …).
    #[error("{0}")]
    InvalidInput(String),
    /// The board is not where it should be in the images.
    #[error("no {board} found in {source_name}")]
    NoBoardFound {
        /// The board, described (`7x5 ChArUco board (DICT_4X4_50)`).
        board: String,
        /// The images searched.
        source_name: String,
    },
    /// What the images show disagrees with the board description.
    #[error("the board file does not match what is seen: {reason} (in {source_name})")]
    BoardMismatch {
        /// What disagrees, and what would match.
        reason: String,
        /// The images.
        source_name: String,
    },
    /// Too few usable views to calibrate.
    #[error("{found} usable views of the board, {needed} needed: {why} (in {source_name})")]
    TooFewViews {
        /// Views left.
        found: usize,
        /// Views needed.
        needed: usize,
        /// Where the others went.
        why: String,
        /// The images.
        source_name: String,
    },
    /// Images of different sizes in one calibration.
    #[error("images differ in size: {first} is {first_size:?}, {other} is {other_size:?}")]
    MixedImageSizes {
        /// One image.
        first: String,
        /// Its size.
        first_size: (u32, u32),
        /// An image of another size.
        other: String,
        /// Its size.
        other_size: (u32, u32),
    },
    /// A calibration file that does not parse or validate.
    #[error("{reason} in calibration file {}", path.display())]
    CalibrationFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Reading a recording failed.
    #[error(transparent)]
    Capture(#[from] pokenet_capture::CaptureError),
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
