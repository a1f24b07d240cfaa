//! Intrinsics from real images no one here made: OpenCV's stereo chessboard sample
//! (`samples/opencv-stereo/`, 9×6 inner corners, 25 mm squares) against OpenCV's own result for
//! the left camera (fx = fy = 535.9, cx 342.3, cy 235.6, 0.39 px).

use std::path::{Path, PathBuf};

use pokenet_calibration::{Board, ImageFolder, IntrinsicsOptions, calibrate_intrinsics};

fn images(prefix: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples/opencv-stereo");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name().unwrap().to_string_lossy().starts_with(prefix)
                && p.extension().is_some_and(|e| e == "jpg")
        })
        .collect();
    files.sort();
    files
}

#[test]
fn left_camera_matches_opencvs_own_calibration() {
    let board = Board::chessboard(10, 7, 0.025).unwrap();
    let source = ImageFolder::from_files("left images", images("left")).unwrap();
    let options = IntrinsicsOptions {
        fix_aspect_ratio: true,
        ..IntrinsicsOptions::default()
    };
    let report = calibrate_intrinsics(&source, "left", &board, &options, &|_| {}).unwrap();
    let k = report.intrinsics;
    eprintln!(
        "fx {:.2} fy {:.2} cx {:.2} cy {:.2} rms {:.3} px, {} of {} views used, warnings {:?}",
        k.fx, k.fy, k.cx, k.cy, report.rms_px, report.used, report.frames, report.warnings
    );
    for f in [k.fx, k.fy] {
        assert!(
            (f / 535.916 - 1.0).abs() < 0.01,
            "focal {f} vs OpenCV's 535.916"
        );
    }
    assert!(report.rms_px < 0.5, "RMS {}", report.rms_px);
    assert!(
        (k.cx - 342.283).abs() < 5.0 && (k.cy - 235.571).abs() < 5.0,
        "{k:?}"
    );
}
