//! Calibration targets, camera intrinsics and the multi-camera rig.
//!
//! - **Targets**: ArUco dictionaries (the printed bit patterns, taken from OpenCV itself) and
//!   board descriptions (`board.yaml`) for ChArUco and chessboard targets, with their geometry,
//!   printed pattern and a print-ready PNG ([`save_board_png`]).
//! - **Intrinsics** ([`calibrate_intrinsics`]) from a [`FrameSource`] (an [`ImageFolder`] or a
//!   [`RecordingStream`] of a take): detection, view selection (blur, duplicates, coverage of the
//!   image and of tilts), `calibrateCamera`, a per-view outlier pass, warnings, and a diagnosis
//!   when the board file does not match what is seen (dictionary, swapped or wrong size).
//! - **Rig** ([`calibrate_rig`]) from a [`RigSource`] (a [`RecordingRig`] or [`ImagePairs`]):
//!   every camera's intrinsics, `stereoCalibrate` with fixed intrinsics per camera against the
//!   reference, then a joint bundle adjustment; depth streams keep their device's extrinsic.
//! - **Files**: OpenCV `FileStorage` YAML ([`save_intrinsics`], [`load_intrinsics`], which also
//!   reads OpenCV's own calibration files), ROS `camera_info` ([`save_camera_info`]) and the rig
//!   file ([`save_rig`], [`load_rig`]); report pictures ([`coverage_png`], [`residuals_png`]).
//!
//! # Conventions
//! - **Board frame**: origin at the outer top-left corner of the printed pattern, x to the right
//!   along a row of squares, y down a column, z into the board. Square `(0, 0)` is black.
//! - **Corner ids**: inner corner `(i, j)` has id `j·(squares_x − 1) + i`, as OpenCV's ChArUco
//!   numbers them.
//! - **Marker corner order**: top-left, top-right, bottom-right, bottom-left as the marker is
//!   read (OpenCV's order).
//! - **Units**: metres for every length in board and rig files; pixels for intrinsics and
//!   reprojection errors. Pixel `(0, 0)` is the centre of the top-left pixel (OpenCV's).
//! - **Camera frames** are OpenCV's (x right, y down, z forward); the rig frame is camera 0's.
//! - **Rig transforms**: `NAME_from_REFERENCE` maps points of the reference camera into camera
//!   `NAME`: `p_in_cam1 = cam1_from_cam0 · p_in_cam0` (OpenCV's `stereoCalibrate` `R`, `T`).
//! - **Distortion**: Brown–Conrady, OpenCV's order `k1 k2 p1 p2 k3`.

mod board;
mod detect;
mod dictionary;
mod error;
mod files;
mod intrinsics;
mod pictures;
mod refine;
mod source;
mod stereo;

pub use board::{BOARD_FORMAT_VERSION, Board, BoardKind, BoardMarker, BoardPattern};
pub use detect::{BoardView, Detection, Detector, GreyImage};
pub use dictionary::{ArucoDictionary, dictionary_names};
pub use error::CalibrationError;
pub use files::{
    RIG_FORMAT_VERSION, load_camera_info, load_intrinsics, load_reprojection_error, load_rig,
    save_camera_info, save_intrinsics, save_rig,
};
pub use intrinsics::{
    Coverage, IntrinsicsOptions, IntrinsicsReport, IntrinsicsStdDev, Residual, ViewReport,
    ViewStatus, calibrate_intrinsics, describe_board, rms_limit_px,
};
pub use pictures::{
    PrintedBoard, board_png, coverage_png, residuals_png, save_board_png, save_png,
};
pub use source::{FrameSource, FrameVisitor, ImageFolder, RecordingStream};
pub use stereo::{
    ImagePairs, PairReport, RecordingRig, RigOptions, RigReport, RigSource, SetVisitor,
    calibrate_rig,
};
