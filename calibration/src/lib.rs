//! Calibration targets, camera intrinsics and the multi-camera rig.
//!
//! Today the crate holds the calibration *targets*: ArUco dictionaries (the printed bit
//! patterns, taken from OpenCV itself) and board descriptions (`board.yaml`) for ChArUco and
//! chessboard targets, with their geometry and printed pattern. The virtual lab renders these
//! boards; the calibration commands (`pokenet calib …`) read the same files.
//!
//! # Conventions
//! - **Board frame**: origin at the outer top-left corner of the printed pattern, x to the right
//!   along a row of squares, y down a column, z into the board. Square `(0, 0)` is black.
//! - **Corner ids**: inner corner `(i, j)` has id `j·(squares_x − 1) + i`, as OpenCV's ChArUco
//!   numbers them.
//! - **Marker corner order**: top-left, top-right, bottom-right, bottom-left as the marker is
//!   read (OpenCV's order).
//! - **Units**: metres for every length in board files.

mod board;
mod detect;
mod dictionary;
mod error;
mod intrinsics;
mod source;

pub use board::{BOARD_FORMAT_VERSION, Board, BoardKind, BoardMarker, BoardPattern};
pub use detect::{BoardView, Detection, Detector, GreyImage};
pub use dictionary::{ArucoDictionary, dictionary_names};
pub use error::CalibrationError;
pub use intrinsics::{
    Coverage, IntrinsicsOptions, IntrinsicsReport, IntrinsicsStdDev, Residual, ViewReport,
    ViewStatus, calibrate_intrinsics, describe_board, rms_limit_px,
};
pub use source::{FrameSource, FrameVisitor, ImageFolder, RecordingStream};
