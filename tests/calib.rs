//! End-to-end tests of `pokenet calib …`: each test runs the real binary on real files.
//!
//! - `calib board`: the board file, a print-ready PNG whose pixel count matches the DPI;
//! - `calib intrinsics` on real images no one here made (OpenCV's stereo sample, left camera):
//!   within 1% of OpenCV's own focal length, RMS under 0.5 px, and every file it writes (OpenCV
//!   `FileStorage`, ROS `camera_info`, coverage and residual PNGs) reads back, with OpenCV's own
//!   `FileStorage` reader where it is OpenCV's format;
//! - `calib rig` on the stereo pairs of the same sample: the stereo RMS and baseline reported,
//!   the rig file loads with OpenCV and with our loader;
//! - bad input: no board in the images, too few views, mixed image sizes, a board file with the
//!   wrong dictionary or swapped dimensions, a missing board file → a non-zero exit and a message
//!   naming what is wrong and where, never a panic, and no calibration file written.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use opencv::core::{FileNodeTraitConst, FileStorage, FileStorageTraitConst, MatTraitConst, Vector};
use serde_json::Value;

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/opencv-stereo")
}

fn pokenet(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_pokenet"))
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("panicked"),
        "the binary panicked: {stderr}"
    );
    out
}

fn ok(args: &[&str]) -> String {
    let out = pokenet(args);
    assert!(
        out.status.success(),
        "pokenet {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn fails(args: &[&str]) -> String {
    let out = pokenet(args);
    assert!(!out.status.success(), "pokenet {args:?} should fail");
    String::from_utf8(out.stderr).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The chessboard of OpenCV's stereo sample: 10×7 squares (9×6 inner corners), 25 mm.
fn chessboard(dir: &Path) -> PathBuf {
    let path = dir.join("chess.yaml");
    ok(&[
        "calib",
        "board",
        "--kind",
        "chessboard",
        "--squares",
        "10x7",
        "--square-size",
        "0.025",
        "--out",
        s(&path),
    ]);
    path
}

#[test]
fn board_command_writes_the_description_and_a_print_ready_png() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = dir.path().join("board.yaml");
    let png = dir.path().join("board.png");
    let out = ok(&[
        "calib",
        "board",
        "--kind",
        "charuco",
        "--squares",
        "5x4",
        "--square-size",
        "0.04",
        "--out",
        s(&yaml),
        "--png",
        s(&png),
        "--dpi",
        "150",
        "--margin-mm",
        "0",
        "--json",
    ]);
    let v: Value = serde_json::from_str(&out).unwrap();
    // 200 × 160 mm at 150 dpi.
    assert_eq!(v["png"]["width_px"], 1181);
    assert_eq!(v["png"]["height_px"], 945);
    assert_eq!(v["markers"], 10);
    let board = pokenet_calibration::Board::load(&yaml).unwrap();
    assert_eq!(
        (board.squares_x, board.squares_y, board.square_m),
        (5, 4, 0.04)
    );
    let img = opencv::imgcodecs::imread(s(&png), opencv::imgcodecs::IMREAD_GRAYSCALE).unwrap();
    assert_eq!((img.cols(), img.rows()), (1181, 945));
    let text = ok(&[
        "calib",
        "board",
        "--kind",
        "chessboard",
        "--out",
        s(&yaml),
        "--png",
        s(&png),
    ]);
    assert!(
        text.contains("300 dpi") && text.contains("Print at 100 %"),
        "{text}"
    );
}

#[test]
fn intrinsics_of_opencvs_left_camera_match_opencvs_own_result() {
    let dir = tempfile::tempdir().unwrap();
    let board = chessboard(dir.path());
    let out = dir.path().join("left.yaml");
    let pattern = samples().join("left*.jpg");
    let json = ok(&[
        "calib",
        "intrinsics",
        "--board",
        s(&board),
        "--images",
        s(&pattern),
        "--camera",
        "left",
        "--fix-aspect-ratio",
        "--out",
        s(&out),
        "--json",
    ]);
    let v: Value = serde_json::from_str(&json).unwrap();
    let fx = v["intrinsics"]["fx"].as_f64().unwrap();
    let rms = v["rms_px"].as_f64().unwrap();
    eprintln!(
        "left: fx {fx:.2} (OpenCV 535.92), rms {rms:.3} px, {} views",
        v["used"]
    );
    assert!((fx / 535.916 - 1.0).abs() < 0.01, "fx {fx}");
    assert!(rms < 0.5, "rms {rms}");
    assert_eq!(v["used"], 13);
    // OpenCV's own reader, on OpenCV's own layout.
    let fs = FileStorage::new(s(&out), opencv::core::FileStorage_Mode::READ as i32, "").unwrap();
    let k = fs.get("camera_matrix").unwrap().mat().unwrap();
    assert!((*k.at_2d::<f64>(0, 0).unwrap() - fx).abs() < 1e-9);
    assert_eq!(
        fs.get("distortion_coefficients")
            .unwrap()
            .mat()
            .unwrap()
            .total(),
        5
    );
    assert_eq!(fs.get("image_width").unwrap().to_i32().unwrap(), 640);
    assert!((fs.get("avg_reprojection_error").unwrap().to_f64().unwrap() - rms).abs() < 1e-12);
    assert_eq!(
        fs.get("per_view_reprojection_errors")
            .unwrap()
            .mat()
            .unwrap()
            .rows(),
        13
    );
    // ROS camera_info, and the pictures.
    let (name, info) =
        pokenet_calibration::load_camera_info(&dir.path().join("left.camera_info.yaml")).unwrap();
    assert_eq!(name, "left");
    assert!((info.fx - fx).abs() < 1e-9);
    for picture in ["left.coverage.png", "left.residuals.png"] {
        let img = opencv::imgcodecs::imread(
            s(&dir.path().join(picture)),
            opencv::imgcodecs::IMREAD_COLOR,
        )
        .unwrap();
        assert!(img.cols() >= 640 && img.rows() >= 480, "{picture}");
    }
    // The readable report says the same.
    let text = ok(&[
        "calib",
        "intrinsics",
        "--board",
        s(&board),
        "--images",
        s(&samples()),
        "--camera",
        "left",
        "--out",
        s(&dir.path().join("all.yaml")),
    ]);
    assert!(
        text.contains("RMS reprojection error") && text.contains("coverage"),
        "{text}"
    );
}

#[test]
fn stereo_rig_from_opencvs_image_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let board = chessboard(dir.path());
    let out = dir.path().join("rig.yaml");
    let left = format!("left={}", s(&samples().join("left*.jpg")));
    let right = format!("right={}", s(&samples().join("right*.jpg")));
    let json = ok(&[
        "calib",
        "rig",
        "--board",
        s(&board),
        "--images",
        &left,
        "--images",
        &right,
        "--fix-aspect-ratio",
        "--out",
        s(&out),
        "--json",
    ]);
    let v: Value = serde_json::from_str(&json).unwrap();
    let pair = &v["pairs"][0];
    let stereo_rms = pair["stereo_rms_px"].as_f64().unwrap();
    let baseline = pair["baseline_m"].as_f64().unwrap();
    eprintln!(
        "right_from_left: stereo RMS {stereo_rms:.3} px over {} pairs, baseline {:.1} mm, joint RMS {}",
        pair["shared_views"],
        baseline * 1000.0,
        v["refined_rms_px"]
    );
    assert!(stereo_rms < 0.5, "stereo RMS {stereo_rms}");
    // OpenCV's stereo_calib sample finds T ≈ (−3.33, 0.04, −0.01) squares: 83 mm.
    assert!((baseline - 0.0833).abs() < 0.003, "baseline {baseline}");
    for rms in v["refined_rms_px"].as_array().unwrap() {
        assert!(rms.as_f64().unwrap() < 0.5, "joint RMS {rms}");
    }
    let rig = pokenet_calibration::load_rig(&out).unwrap();
    assert_eq!(
        rig.cameras
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>(),
        ["left", "right"]
    );
    let fs = FileStorage::new(s(&out), opencv::core::FileStorage_Mode::READ as i32, "").unwrap();
    let right = fs.get("cameras").unwrap().at(1).unwrap();
    let m = right.get("right_from_left").unwrap().mat().unwrap();
    assert!(
        (*m.at_2d::<f64>(0, 3).unwrap() - rig.cameras[1].camera_from_rig.translation_m().x).abs()
            < 1e-12
    );
    assert!(dir.path().join("rig.right.coverage.png").exists());
}

/// Copies some sample images into `dir`, optionally resizing one.
fn some_images(dir: &Path, count: usize, resize_first: bool) -> PathBuf {
    let folder = dir.join("images");
    std::fs::create_dir_all(&folder).unwrap();
    for i in 0..count {
        let name = format!("left{:02}.jpg", i + 1);
        let img =
            opencv::imgcodecs::imread(s(&samples().join(&name)), opencv::imgcodecs::IMREAD_COLOR)
                .unwrap();
        let mut out = img.clone();
        if resize_first && i == 0 {
            opencv::imgproc::resize(
                &img,
                &mut out,
                opencv::core::Size::new(320, 240),
                0.0,
                0.0,
                opencv::imgproc::INTER_AREA,
            )
            .unwrap();
        }
        opencv::imgcodecs::imwrite(
            s(&folder.join(name.replace(".jpg", ".png"))),
            &out,
            &Vector::new(),
        )
        .unwrap();
    }
    folder
}

#[test]
fn bad_input_gets_a_clear_error_and_no_calibration_file() {
    let dir = tempfile::tempdir().unwrap();
    let chess = chessboard(dir.path());
    let out = dir.path().join("cam.yaml");
    let calib = |board: &Path, images: &Path| {
        fails(&[
            "calib",
            "intrinsics",
            "--board",
            s(board),
            "--images",
            s(images),
            "--out",
            s(&out),
        ])
    };

    // Too few views.
    let two = some_images(&dir.path().join("two"), 2, false);
    let e = calib(&chess, &two);
    assert!(
        e.contains("usable views of the board") && e.contains("images"),
        "{e}"
    );

    // Mixed image sizes: both files named.
    let mixed = some_images(&dir.path().join("mixed"), 3, true);
    let e = calib(&chess, &mixed);
    assert!(
        e.contains("differ in size") && e.contains("left01.png") && e.contains("left02.png"),
        "{e}"
    );

    // No board at all: a ChArUco board file on chessboard images.
    let charuco = dir.path().join("charuco.yaml");
    ok(&[
        "calib",
        "board",
        "--kind",
        "charuco",
        "--squares",
        "5x4",
        "--out",
        s(&charuco),
    ]);
    let e = calib(&charuco, &samples());
    assert!(
        e.contains("no 5x4 ChArUco board") && e.contains("opencv-stereo"),
        "{e}"
    );

    // A chessboard file with the wrong size: the size that is seen is named.
    let wrong = dir.path().join("wrong.yaml");
    ok(&[
        "calib",
        "board",
        "--kind",
        "chessboard",
        "--squares",
        "11x7",
        "--square-size",
        "0.025",
        "--out",
        s(&wrong),
    ]);
    let e = calib(&wrong, &samples());
    assert!(
        e.contains("10x7-square one") && e.contains("9x6 inner corners"),
        "{e}"
    );

    // ChArUco: printed with one dictionary, described with another; printed 5x4, described 4x5.
    let printed = dir.path().join("printed");
    std::fs::create_dir_all(&printed).unwrap();
    let board5 = dir.path().join("board5.yaml");
    for (i, dict) in ["DICT_5X5_100", "DICT_5X5_100"].iter().enumerate() {
        let png = printed.join(format!("view{i}.png"));
        ok(&[
            "calib",
            "board",
            "--kind",
            "charuco",
            "--squares",
            "5x4",
            "--square-size",
            "0.02",
            "--dictionary",
            dict,
            "--out",
            s(&board5),
            "--png",
            s(&png),
            "--dpi",
            "100",
        ]);
    }
    let other_dict = dir.path().join("dict4.yaml");
    ok(&[
        "calib",
        "board",
        "--kind",
        "charuco",
        "--squares",
        "5x4",
        "--square-size",
        "0.02",
        "--dictionary",
        "DICT_4X4_50",
        "--out",
        s(&other_dict),
    ]);
    let e = calib(&other_dict, &printed);
    assert!(e.contains("set `dictionary: DICT_5X5_"), "{e}");
    let swapped = dir.path().join("swapped.yaml");
    ok(&[
        "calib",
        "board",
        "--kind",
        "charuco",
        "--squares",
        "4x5",
        "--square-size",
        "0.02",
        "--dictionary",
        "DICT_5X5_100",
        "--out",
        s(&swapped),
    ]);
    let e = calib(&swapped, &printed);
    assert!(e.contains("does not match") && e.contains("swapped"), "{e}");

    // A board file that is not there, or not a board file.
    let e = calib(&dir.path().join("nope.yaml"), &samples());
    assert!(e.contains("nope.yaml"), "{e}");
    std::fs::write(dir.path().join("junk.yaml"), "squares_x: [1, 2]\n").unwrap();
    let e = calib(&dir.path().join("junk.yaml"), &samples());
    assert!(e.contains("junk.yaml"), "{e}");
    assert!(!out.exists(), "no calibration file after a failure");
}

/// A calibration that is poor but usable (few views) is written, with its warnings in the report.
#[test]
fn poor_but_usable_calibration_is_written_with_warnings() {
    let dir = tempfile::tempdir().unwrap();
    let board = chessboard(dir.path());
    let images = some_images(&dir.path().join("few"), 8, false);
    let out = dir.path().join("few.yaml");
    let json = ok(&[
        "calib",
        "intrinsics",
        "--board",
        s(&board),
        "--images",
        s(&images),
        "--out",
        s(&out),
        "--json",
    ]);
    let v: Value = serde_json::from_str(&json).unwrap();
    let warnings: Vec<&str> = v["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap())
        .collect();
    assert!(
        warnings.iter().any(|w| w.contains("only 8 views")),
        "{warnings:?}"
    );
    assert!(pokenet_calibration::load_intrinsics(&out).is_ok());
    let text = ok(&[
        "calib",
        "intrinsics",
        "--board",
        s(&board),
        "--images",
        s(&images),
        "--out",
        s(&out),
    ]);
    assert!(
        text.contains("warnings:") && text.contains("only 8 views"),
        "{text}"
    );
}
