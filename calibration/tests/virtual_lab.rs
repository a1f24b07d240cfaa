//! Calibration against the virtual lab's true intrinsics and extrinsics.

use pokenet_calibration::{Board, IntrinsicsOptions, RecordingStream, calibrate_intrinsics};
use pokenet_capture::ColorEncoding;
use pokenet_sim::{GroundTruth, SimConfig, simulate, truth_path};

fn board_take(dir: &std::path::Path, board: &Board, seed: u64, poses: usize) -> std::path::PathBuf {
    let path = dir.join("board.mcap");
    let mut config = SimConfig::board(board.clone(), seed);
    config.capture.fps = 5.0;
    config.capture.writer.color_encoding = ColorEncoding::Mono8;
    config.board_motion.poses = poses;
    simulate(&config, &path, &|_| {}).unwrap();
    path
}

/// One board take shared by the tests: a 50 × 35 cm ChArUco board (A2; small boards leave focal
/// length and distance entangled) held at 40 poses. Seed 8 places the cameras 1.2 m apart, 42°
/// between their optical axes.
fn shared_take() -> &'static (tempfile::TempDir, std::path::PathBuf, Board) {
    static TAKE: std::sync::OnceLock<(tempfile::TempDir, std::path::PathBuf, Board)> =
        std::sync::OnceLock::new();
    TAKE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let board = Board::charuco(10, 7, 0.05, 0.0375, "DICT_4X4_50").unwrap();
        let path = board_take(dir.path(), &board, 8, 40);
        (dir, path, board)
    })
}

#[test]
fn charuco_intrinsics_match_the_truth() {
    let (_, path, board) = shared_take();
    let truth = GroundTruth::load(&truth_path(path)).unwrap();
    for cam in ["cam0", "cam1"] {
        let source = RecordingStream::open(path, cam).unwrap();
        let report =
            calibrate_intrinsics(&source, cam, board, &IntrinsicsOptions::default(), &|_| {})
                .unwrap();
        let k = report.intrinsics;
        let t = truth.rig.camera(cam).unwrap().intrinsics;
        eprintln!(
            "{cam}: fx {:.2} ({:.2}) fy {:.2} ({:.2}) cx {:.2} ({:.2}) cy {:.2} ({:.2}) rms {:.3}, {} views of {} frames; {:?}",
            k.fx,
            t.fx,
            k.fy,
            t.fy,
            k.cx,
            t.cx,
            k.cy,
            t.cy,
            report.rms_px,
            report.used,
            report.frames,
            report.warnings
        );
        assert!(
            (k.fx / t.fx - 1.0).abs() < 0.003,
            "{cam} fx {} vs {}",
            k.fx,
            t.fx
        );
        assert!(
            (k.fy / t.fy - 1.0).abs() < 0.003,
            "{cam} fy {} vs {}",
            k.fy,
            t.fy
        );
        assert!((k.cx - t.cx).abs() < 1.0, "{cam} cx {} vs {}", k.cx, t.cx);
        assert!((k.cy - t.cy).abs() < 1.0, "{cam} cy {} vs {}", k.cy, t.cy);
    }
}

#[test]
fn rig_extrinsics_match_the_truth() {
    let (_, path, board) = shared_take();
    let truth = GroundTruth::load(&truth_path(path)).unwrap();
    let source = pokenet_calibration::RecordingRig::open(path).unwrap();
    let report = pokenet_calibration::calibrate_rig(
        &source,
        board,
        &Default::default(),
        &Default::default(),
        &|_| {},
    )
    .unwrap();
    for c in &report.cameras {
        let t = truth.rig.camera(&c.camera).unwrap().intrinsics;
        eprintln!(
            "{}: fx {:.2} ({:.2}) cx {:.2} ({:.2}) cy {:.2} ({:.2}) rms {:.3}, {} views; {:?}",
            c.camera,
            c.intrinsics.fx,
            t.fx,
            c.intrinsics.cx,
            t.cx,
            c.intrinsics.cy,
            t.cy,
            c.rms_px,
            c.used,
            c.warnings
        );
    }
    let ours = report.rig.camera_from_camera("cam1", "cam0").unwrap();
    let theirs = truth.rig.camera_from_camera("cam1", "cam0").unwrap();
    let (angle, dist) = ours.distance_to(&theirs);
    eprintln!(
        "cam1_from_cam0: rotation error {:.4}°, translation error {:.2} mm; pairs {:?}; refined rms {:?}; warnings {:?}",
        angle.to_degrees(),
        dist * 1000.0,
        report.pairs,
        report.refined_rms_px,
        report.warnings
    );
    assert!(
        angle.to_degrees() < 0.1,
        "rotation error {}°",
        angle.to_degrees()
    );
    assert!(dist < 0.001, "translation error {} mm", dist * 1000.0);
    // The depth stream keeps the device's extrinsic to its colour camera.
    let ours = report.rig.camera_from_camera("cam0_depth", "cam0").unwrap();
    let theirs = truth.rig.camera_from_camera("cam0_depth", "cam0").unwrap();
    let (angle, dist) = ours.distance_to(&theirs);
    assert!(angle < 1e-9 && dist < 1e-9);
    for cam in ["cam0", "cam1"] {
        let k = report.rig.camera(cam).unwrap().intrinsics;
        let t = truth.rig.camera(cam).unwrap().intrinsics;
        assert!(
            (k.fx / t.fx - 1.0).abs() < 0.003 && (k.cx - t.cx).abs() < 1.0,
            "{cam}: {k:?} vs {t:?}"
        );
    }
}
