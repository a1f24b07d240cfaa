//! Intrinsic calibration of one camera: detection in every frame, view selection (sharp,
//! distinct, covering the image and the tilts), `calibrateCamera`, a per-view outlier pass and,
//! for ChArUco, a second detection through the first lens model.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Point2, Vector2, Vector3};
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use pokenet_geom::{BrownConrady, CameraIntrinsics};
use serde::{Deserialize, Serialize};

use crate::detect::{BoardView, Detection, Detector, GreyImage};
use crate::source::FrameSource;
use crate::{Board, BoardKind, CalibrationError, dictionary_names};

/// How views are chosen and the lens is modelled.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IntrinsicsOptions {
    /// Largest number of views calibrated on.
    pub max_views: usize,
    /// Fewest views a calibration needs.
    pub min_views: usize,
    /// Keep fx / fy fixed at 1.
    pub fix_aspect_ratio: bool,
    /// Assume no tangential distortion.
    pub zero_tangent: bool,
    /// Do not estimate k3.
    pub fix_k3: bool,
    /// A view whose RMS exceeds this many times the median is an outlier.
    pub outlier_factor: f64,
    /// A view less sharp than this fraction of the median sharpness is blurred.
    pub blur_fraction: f64,
    /// Views whose corners moved less than this fraction of the image diagonal from an
    /// already chosen view are near-duplicates.
    pub duplicate_fraction: f64,
    /// Grid `[columns, rows]` used to measure image coverage.
    pub grid: [u32; 2],
    /// A view whose corners moved more than this (px) since the neighbouring frame is
    /// moving; rig calibration uses still views only (the cameras' clocks differ).
    pub still_px: f64,
    /// Also leave moving views out of the intrinsics (for rolling-shutter cameras; blurred
    /// views are left out anyway).
    pub reject_moving: bool,
}

impl Default for IntrinsicsOptions {
    fn default() -> Self {
        Self {
            max_views: 80,
            min_views: 6,
            fix_aspect_ratio: false,
            zero_tangent: false,
            fix_k3: false,
            outlier_factor: 3.0,
            blur_fraction: 0.35,
            duplicate_fraction: 0.01,
            grid: [8, 6],
            still_px: 1.0,
            reject_moving: false,
        }
    }
}

/// What became of a view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViewStatus {
    /// Calibrated on.
    Used,
    /// Too few corners.
    TooFewCorners,
    /// Motion or focus blur.
    Blurred,
    /// The board was moving: its corners moved more than `still_px` from the neighbouring
    /// frame (unsafe with rolling shutters and between unsynchronised cameras).
    Moving,
    /// Nearly the same as a view already chosen.
    Duplicate,
    /// Adds little coverage; left out to keep the calibration to `max_views`.
    NotSelected,
    /// Its reprojection error was far above the others'.
    Outlier,
}

/// One view of the board.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ViewReport {
    /// Where it came from.
    pub source: String,
    /// Frame or file index.
    pub index: usize,
    /// Capture time, for recordings.
    pub timestamp_ns: Option<u64>,
    /// Corners found.
    pub corners: usize,
    /// What became of it.
    pub status: ViewStatus,
    /// Its RMS reprojection error with the final model (used views and outliers).
    pub rms_px: Option<f64>,
    /// Angle between the board normal and the optical axis.
    pub tilt_deg: Option<f64>,
}

/// 1σ uncertainties of the intrinsics, as `calibrateCamera` estimates them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsStdDev {
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// Distortion `[k1, k2, p1, p2, k3]`.
    pub distortion: [f64; 5],
}

/// How well the used corners cover the image.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Coverage {
    /// The grid `[columns, rows]`.
    pub grid: [u32; 2],
    /// Cells with at least one corner.
    pub cells_covered: usize,
    /// `cells_covered` / cells.
    pub fraction: f64,
    /// Share of corners in the left, middle and right thirds.
    pub thirds_x: [f64; 3],
    /// Share of corners in the top, middle and bottom thirds.
    pub thirds_y: [f64; 3],
    /// Largest board tilt among the used views, degrees.
    pub max_tilt_deg: f64,
}

/// The result of an intrinsic calibration, with everything a report needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IntrinsicsReport {
    /// Camera name.
    pub camera: String,
    /// Where the images came from.
    pub source: String,
    /// The board.
    pub board: Board,
    /// The calibrated model.
    pub intrinsics: CameraIntrinsics,
    /// Its 1σ uncertainties.
    pub std_dev: IntrinsicsStdDev,
    /// RMS reprojection error over the used views, px.
    pub rms_px: f64,
    /// Frames searched.
    pub frames: usize,
    /// Frames where the board was found.
    pub detected: usize,
    /// Views calibrated on.
    pub used: usize,
    /// Every detected view.
    pub views: Vec<ViewReport>,
    /// Image coverage of the used views.
    pub coverage: Coverage,
    /// Plain-language warnings.
    pub warnings: Vec<String>,
    /// The used views' corners (for pictures and the rig calibration).
    #[serde(skip)]
    pub used_views: Vec<BoardView>,
    /// Per used corner: where it was seen and the residual (seen − projected), px.
    #[serde(skip)]
    pub residuals: Vec<Residual>,
}

/// Where a corner was seen and its residual (seen − projected), px.
pub type Residual = (Point2<f64>, Vector2<f64>);

/// A `calibrateCamera` result.
pub(crate) struct Fit {
    pub(crate) intrinsics: CameraIntrinsics,
    pub(crate) rms: f64,
    pub(crate) per_view: Vec<f64>,
    pub(crate) rvecs: Vec<Vector3<f64>>,
    pub(crate) tvecs: Vec<Vector3<f64>>,
    pub(crate) std_dev: IntrinsicsStdDev,
}

pub(crate) fn object_points(board: &Board, view: &BoardView) -> Vector<Point3f> {
    let corners = board.inner_corners();
    view.corners
        .iter()
        .map(|(id, _)| {
            let p = corners[*id as usize];
            Point3f::new(p.x as f32, p.y as f32, 0.0)
        })
        .collect()
}

pub(crate) fn image_points(view: &BoardView) -> Vector<Point2f> {
    view.corners
        .iter()
        .map(|(_, p)| Point2f::new(p.x as f32, p.y as f32))
        .collect()
}

pub(crate) fn mat_to_intrinsics(
    k: &Mat,
    d: &Mat,
    size: (u32, u32),
) -> Result<CameraIntrinsics, CalibrationError> {
    let at = |m: &Mat, r: i32, c: i32| -> Result<f64, CalibrationError> {
        m.at_2d::<f64>(r, c)
            .copied()
            .map_err(CalibrationError::cv("Mat::at_2d"))
    };
    let dist: Vec<f64> = (0..d.total() as i32)
        .map(|i| {
            d.at::<f64>(i)
                .copied()
                .map_err(CalibrationError::cv("Mat::at"))
        })
        .collect::<Result<_, _>>()?;
    let distortion = BrownConrady::from_slice(&dist).map_err(|e| {
        CalibrationError::InvalidInput(format!("calibration gave an unusable lens: {e}"))
    })?;
    CameraIntrinsics::new(
        size.0,
        size.1,
        at(k, 0, 0)?,
        at(k, 1, 1)?,
        at(k, 0, 2)?,
        at(k, 1, 2)?,
        distortion,
    )
    .map_err(|e| {
        CalibrationError::InvalidInput(format!("calibration gave an unusable camera: {e}"))
    })
}

pub(crate) fn intrinsics_to_mats(k: &CameraIntrinsics) -> Result<(Mat, Mat), CalibrationError> {
    let km = Mat::from_slice_2d(&[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        .map_err(CalibrationError::cv("Mat::from_slice_2d"))?;
    let d = Mat::from_slice_2d(&[k.distortion.to_array()])
        .map_err(CalibrationError::cv("Mat::from_slice_2d"))?;
    Ok((km, d))
}

fn vec3(m: &Mat) -> Result<Vector3<f64>, CalibrationError> {
    let g = |i| {
        m.at::<f64>(i)
            .copied()
            .map_err(CalibrationError::cv("Mat::at"))
    };
    Ok(Vector3::new(g(0)?, g(1)?, g(2)?))
}

/// Runs OpenCV's `calibrateCamera` on `views`.
pub(crate) fn fit(
    board: &Board,
    views: &[&BoardView],
    size: (u32, u32),
    options: &IntrinsicsOptions,
    guess: Option<&CameraIntrinsics>,
) -> Result<Fit, CalibrationError> {
    let obj: Vector<Vector<Point3f>> = views.iter().map(|v| object_points(board, v)).collect();
    let img: Vector<Vector<Point2f>> = views.iter().map(|v| image_points(v)).collect();
    let (mut k, mut d) = match guess {
        Some(g) => intrinsics_to_mats(g)?,
        None => (Mat::default(), Mat::default()),
    };
    let mut flags = 0;
    if guess.is_some() {
        flags |= opencv::calib3d::CALIB_USE_INTRINSIC_GUESS;
    }
    if options.fix_aspect_ratio {
        flags |= opencv::calib3d::CALIB_FIX_ASPECT_RATIO;
        if guess.is_none() {
            k = Mat::eye(3, 3, opencv::core::CV_64F)
                .map_err(CalibrationError::cv("Mat::eye"))?
                .to_mat()
                .map_err(CalibrationError::cv("Mat::eye"))?;
        }
    }
    if options.zero_tangent {
        flags |= opencv::calib3d::CALIB_ZERO_TANGENT_DIST;
    }
    if options.fix_k3 {
        flags |= opencv::calib3d::CALIB_FIX_K3;
    }
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let mut std_in = Mat::default();
    let mut std_ex = Mat::default();
    let mut per_view = Mat::default();
    let criteria =
        TermCriteria::new(3, 100, 1e-12).map_err(CalibrationError::cv("TermCriteria"))?;
    let rms = opencv::calib3d::calibrate_camera_extended(
        &obj,
        &img,
        Size::new(size.0 as i32, size.1 as i32),
        &mut k,
        &mut d,
        &mut rvecs,
        &mut tvecs,
        &mut std_in,
        &mut std_ex,
        &mut per_view,
        flags,
        criteria,
    )
    .map_err(CalibrationError::cv("calibrateCamera"))?;
    let intrinsics = mat_to_intrinsics(&k, &d, size)?;
    if let Some(why) = implausible(&intrinsics, rms) {
        return Err(CalibrationError::InvalidInput(format!(
            "the calibration did not converge ({why}); the views may lack perspective: tilt the board more"
        )));
    }
    let sd = |i: i32| std_in.at::<f64>(i).copied().unwrap_or(f64::NAN);
    Ok(Fit {
        intrinsics,
        rms,
        per_view: (0..views.len() as i32)
            .map(|i| per_view.at::<f64>(i).copied().unwrap_or(f64::NAN))
            .collect(),
        rvecs: rvecs.iter().map(|m| vec3(&m)).collect::<Result<_, _>>()?,
        tvecs: tvecs.iter().map(|m| vec3(&m)).collect::<Result<_, _>>()?,
        std_dev: IntrinsicsStdDev {
            fx: sd(0),
            fy: sd(1),
            cx: sd(2),
            cy: sd(3),
            distortion: [sd(4), sd(5), sd(6), sd(7), sd(8)],
        },
    })
}

/// Why a fitted camera cannot be right, if it cannot.
fn implausible(k: &CameraIntrinsics, rms: f64) -> Option<String> {
    let (w, h) = (f64::from(k.width_px), f64::from(k.height_px));
    if !rms.is_finite() || rms > 5.0 {
        return Some(format!("RMS {rms:.1} px"));
    }
    if !(k.fx > 0.1 * w && k.fx < 20.0 * w && k.fy > 0.1 * w && k.fy < 20.0 * w)
        || (k.fx / k.fy - 1.0).abs() > 0.2
    {
        return Some(format!(
            "focal lengths {:.1}, {:.1} px for a {w}-pixel-wide image",
            k.fx, k.fy
        ));
    }
    if !(k.cx > 0.1 * w && k.cx < 0.9 * w && k.cy > 0.1 * h && k.cy < 0.9 * h) {
        return Some(format!(
            "principal point ({:.1}, {:.1}) far from the centre",
            k.cx, k.cy
        ));
    }
    None
}

/// The best plausible fit from several starting models.
fn first_fit(
    board: &Board,
    views: &[&BoardView],
    size: (u32, u32),
    options: &IntrinsicsOptions,
) -> Result<Fit, CalibrationError> {
    let (w, h) = (f64::from(size.0), f64::from(size.1));
    let mut starts: Vec<Option<CameraIntrinsics>> = vec![None];
    if let Ok(k) = initial_guess(board, views, size, options) {
        starts.push(Some(k));
    }
    for f in [0.5, 0.8, 1.2, 2.0] {
        if let Ok(k) = CameraIntrinsics::new(
            size.0,
            size.1,
            f * w,
            f * w,
            (w - 1.0) / 2.0,
            (h - 1.0) / 2.0,
            BrownConrady::none(),
        ) {
            starts.push(Some(k));
        }
    }
    let mut best: Option<Fit> = None;
    let mut last_error = None;
    for start in starts {
        match fit(board, views, size, options, start.as_ref()) {
            Ok(f) if best.as_ref().is_none_or(|b| f.rms < b.rms) => best = Some(f),
            Ok(_) => {}
            Err(e) => last_error = Some(e),
        }
    }
    best.ok_or_else(|| {
        last_error
            .unwrap_or_else(|| CalibrationError::InvalidInput("no calibration converged".into()))
    })
}

/// A camera matrix from the views' homographies (OpenCV's `initCameraMatrix2D`), no
/// distortion.
fn initial_guess(
    board: &Board,
    views: &[&BoardView],
    size: (u32, u32),
    options: &IntrinsicsOptions,
) -> Result<CameraIntrinsics, CalibrationError> {
    let obj: Vector<Vector<Point3f>> = views.iter().map(|v| object_points(board, v)).collect();
    let img: Vector<Vector<Point2f>> = views.iter().map(|v| image_points(v)).collect();
    let aspect = if options.fix_aspect_ratio { 1.0 } else { 0.0 };
    let k = opencv::calib3d::init_camera_matrix_2d(
        &obj,
        &img,
        Size::new(size.0 as i32, size.1 as i32),
        aspect,
    )
    .map_err(CalibrationError::cv("initCameraMatrix2D"))?;
    let d = Mat::zeros(1, 5, opencv::core::CV_64F)
        .map_err(CalibrationError::cv("Mat::zeros"))?
        .to_mat()
        .map_err(CalibrationError::cv("Mat::zeros"))?;
    mat_to_intrinsics(&k, &d, size)
}

/// Tilt of a view: the angle between the board normal and the optical axis, and the direction
/// it leans (sector 0..8) in the image.
fn tilt_of(rvec: &Vector3<f64>) -> (f64, usize) {
    let r = nalgebra::Rotation3::from_scaled_axis(*rvec);
    let n = r * Vector3::z();
    let tilt = pokenet_geom::safe_acos(n.z.abs()).to_degrees();
    let sector =
        ((n.y.atan2(n.x) + std::f64::consts::PI) / (std::f64::consts::TAU / 8.0)) as usize % 8;
    (tilt, sector)
}

fn tilt_bin(tilt_deg: f64, sector: usize) -> usize {
    let ring = match tilt_deg {
        t if t < 10.0 => return 0,
        t if t < 25.0 => 1,
        t if t < 40.0 => 2,
        _ => 3,
    };
    1 + (ring - 1) * 8 + sector
}

fn cells_of(view: &BoardView, size: (u32, u32), grid: [u32; 2]) -> BTreeSet<(u32, u32)> {
    view.corners
        .iter()
        .map(|(_, p)| {
            let cx = ((p.x.max(0.0) / f64::from(size.0)) * f64::from(grid[0])) as u32;
            let cy = ((p.y.max(0.0) / f64::from(size.1)) * f64::from(grid[1])) as u32;
            (cx.min(grid[0] - 1), cy.min(grid[1] - 1))
        })
        .collect()
}

/// Mean displacement between two views' common corners, or `None` when they share too few.
fn displacement(a: &BoardView, b: &BoardView) -> Option<f64> {
    let bm: BTreeMap<u32, Point2<f64>> = b.corners.iter().copied().collect();
    let d: Vec<f64> = a
        .corners
        .iter()
        .filter_map(|(id, p)| bm.get(id).map(|q| (p - q).norm()))
        .collect();
    (d.len() * 2 >= a.corners.len().max(b.corners.len()))
        .then(|| d.iter().sum::<f64>() / d.len() as f64)
}

/// Every board view found in a source, with what is needed to diagnose a failure.
#[derive(Debug, Clone, Default)]
pub struct Scan {
    /// Frames searched.
    pub frames: usize,
    /// Image size.
    pub size: (u32, u32),
    /// Views with enough corners.
    pub views: Vec<BoardView>,
    /// Up to 50 detections with at least 4 markers (ChArUco), kept for the layout check.
    pub evidence: Vec<Detection>,
}

impl Scan {
    /// Adds one frame's detection.
    pub fn add(&mut self, size: (u32, u32), detection: Detection) {
        self.frames += 1;
        if self.size == (0, 0) {
            self.size = size;
        }
        if detection.marker_ids.len() >= 4 && self.evidence.len() < 50 {
            self.evidence.push(detection.clone());
        }
        if let Some(view) = detection.view {
            self.views.push(view);
        }
    }
}

/// Detects the board in every frame of `source`.
pub fn scan_source(
    source: &dyn FrameSource,
    detector: &Detector,
    progress: &dyn Fn(usize),
) -> Result<Scan, CalibrationError> {
    let mut scan = Scan::default();
    source.visit(None, &mut |index, name, ts, image| {
        let d = detector.detect(&image, name, index, ts, None)?;
        scan.add((image.width, image.height), d);
        progress(scan.frames);
        Ok(())
    })?;
    if scan.frames == 0 {
        return Err(CalibrationError::InvalidInput(format!(
            "no frames in {}",
            source.describe()
        )));
    }
    Ok(scan)
}

/// Detects the board again in the frames `wanted` (by index), through a lens model.
pub fn redetect(
    source: &dyn FrameSource,
    detector: &Detector,
    wanted: &BTreeSet<usize>,
    camera: &CameraIntrinsics,
) -> Result<BTreeMap<usize, BoardView>, CalibrationError> {
    let mut out = BTreeMap::new();
    source.visit(
        Some(wanted),
        &mut |index, name, ts, image: GreyImage<'_>| {
            if let Some(v) = detector.detect(&image, name, index, ts, Some(camera))?.view {
                out.insert(index, v);
            }
            Ok(())
        },
    )?;
    Ok(out)
}

/// Re-detects views through a first lens model: `(frame indices, model) → views by index`.
pub type Redetect<'a> = dyn FnMut(
        &BTreeSet<usize>,
        &CameraIntrinsics,
    ) -> Result<BTreeMap<usize, BoardView>, CalibrationError>
    + 'a;

/// Calibrates the intrinsics of `camera` from the board views in `source`.
pub fn calibrate_intrinsics(
    source: &dyn FrameSource,
    camera: &str,
    board: &Board,
    options: &IntrinsicsOptions,
    progress: &dyn Fn(usize),
) -> Result<IntrinsicsReport, CalibrationError> {
    let detector = Detector::new(board)?;
    let source_name = source.describe();
    let scan = scan_source(source, &detector, progress)?;
    check_layout(board, &scan.evidence, &source_name)?;
    if scan.views.is_empty() {
        return Err(diagnose_no_board(
            source,
            board,
            &scan.evidence,
            &source_name,
            &BTreeSet::new(),
        ));
    }
    // A chessboard found in few frames may be the wrong size: OpenCV now and then finds a
    // pattern of the wrong size in a larger board.
    if board.kind == BoardKind::Chessboard && scan.views.len() * 4 < scan.frames {
        let found: BTreeSet<usize> = scan.views.iter().map(|v| v.index).collect();
        let e = diagnose_no_board(source, board, &scan.evidence, &source_name, &found);
        if matches!(e, CalibrationError::BoardMismatch { .. }) {
            return Err(e);
        }
    }
    let mut again =
        |wanted: &BTreeSet<usize>, k: &CameraIntrinsics| redetect(source, &detector, wanted, k);
    calibrate_views(
        camera,
        board,
        &detector,
        scan,
        options,
        &source_name,
        &mut again,
    )
}

/// Calibrates from views already detected: selection, `calibrateCamera`, outliers and (for
/// ChArUco) a second detection through `again`.
pub fn calibrate_views(
    camera: &str,
    board: &Board,
    detector: &Detector,
    scan: Scan,
    options: &IntrinsicsOptions,
    source_name: &str,
    again: &mut Redetect<'_>,
) -> Result<IntrinsicsReport, CalibrationError> {
    let source_name = source_name.to_owned();
    let Scan {
        frames,
        size,
        views: all_views,
        ..
    } = scan;
    if all_views.is_empty() {
        return Err(CalibrationError::NoBoardFound {
            board: describe_board(board),
            source_name,
        });
    }
    let mut status: Vec<ViewStatus> = vec![ViewStatus::Used; all_views.len()];
    for (s, v) in status.iter_mut().zip(&all_views) {
        if v.corners.len() < detector.min_corners {
            *s = ViewStatus::TooFewCorners;
        }
    }
    // Blur: far less sharp than the typical view of this camera.
    let mut sharp: Vec<f64> = all_views.iter().map(|v| v.sharpness).collect();
    sharp.sort_by(f64::total_cmp);
    let median_sharpness = sharp[sharp.len() / 2];
    for (s, v) in status.iter_mut().zip(&all_views) {
        if *s == ViewStatus::Used && v.sharpness < options.blur_fraction * median_sharpness {
            *s = ViewStatus::Blurred;
        }
    }
    // Motion: compared with the neighbouring frames' views.
    for (s, m) in status.iter_mut().zip(motion_px(&all_views)) {
        if options.reject_moving
            && *s == ViewStatus::Used
            && m.is_some_and(|m| m > options.still_px)
        {
            *s = ViewStatus::Moving;
        }
    }
    // Near-duplicates, in order: the board held still gives many copies of one view.
    let diagonal = f64::from(size.0).hypot(f64::from(size.1));
    let mut kept: Vec<usize> = Vec::new();
    for i in 0..all_views.len() {
        if status[i] != ViewStatus::Used {
            continue;
        }
        let duplicate = kept.iter().any(|&j| {
            displacement(&all_views[i], &all_views[j])
                .is_some_and(|d| d < options.duplicate_fraction * diagonal)
        });
        if duplicate {
            // Keep the sharper of the two.
            status[i] = ViewStatus::Duplicate;
        } else {
            kept.push(i);
        }
    }
    let needed = options.min_views.max(3);
    if kept.len() < needed {
        return Err(CalibrationError::TooFewViews {
            found: kept.len(),
            needed,
            why: why_not(&status),
            source_name,
        });
    }
    // Selection: a first calibration on a coverage-greedy subset gives every view's tilt; then
    // views are chosen for new image cells and new tilts.
    // A first model, started from several focal lengths (OpenCV's closed-form start from
    // homographies fails on unlucky view sets): the lowest RMS that is plausible wins, and every
    // later fit starts from it.
    let first = greedy(&kept, &all_views, size, options, &BTreeMap::new());
    let first_refs: Vec<&BoardView> = first.iter().map(|&i| &all_views[i]).collect();
    let prelim = first_fit(board, &first_refs, size, options)?;
    let start = prelim.intrinsics;
    let selected = if kept.len() > options.max_views {
        let tilts = tilts_of(board, &kept, &all_views, &prelim.intrinsics)?;
        greedy(&kept, &all_views, size, options, &tilts)
    } else {
        kept.clone()
    };
    for &i in &kept {
        if !selected.contains(&i) {
            status[i] = ViewStatus::NotSelected;
        }
    }
    let mut views: Vec<BoardView> = all_views.clone();
    let (mut fitted, mut used) = fit_with_outliers(
        board,
        &views,
        &selected,
        &mut status,
        size,
        options,
        Some(&start),
        &source_name,
    )?;
    // ChArUco: detect the chosen views again, interpolating corners through the lens model.
    if board.kind == BoardKind::Charuco {
        let wanted: BTreeSet<usize> = used.iter().map(|&i| views[i].index).collect();
        let mut redetected = again(&wanted, &fitted.intrinsics)?;
        for &i in &used {
            if let Some(v) = redetected.remove(&views[i].index) {
                views[i] = v;
            }
        }
        let (f2, u2) = fit_with_outliers(
            board,
            &views,
            &used,
            &mut status,
            size,
            options,
            Some(&fitted.intrinsics),
            &source_name,
        )?;
        fitted = f2;
        used = u2;
    }
    let used_views: Vec<BoardView> = used.iter().map(|&i| views[i].clone()).collect();
    let residuals = residuals_of(board, &used_views, &fitted)?;
    let mut per_view: BTreeMap<usize, (f64, f64)> = BTreeMap::new();
    for (k, &i) in used.iter().enumerate() {
        per_view.insert(i, (fitted.per_view[k], tilt_of(&fitted.rvecs[k]).0));
    }
    let view_reports: Vec<ViewReport> = views
        .iter()
        .zip(&status)
        .enumerate()
        .map(|(i, (v, s))| ViewReport {
            source: v.source.clone(),
            index: v.index,
            timestamp_ns: v.timestamp_ns,
            corners: v.corners.len(),
            status: *s,
            rms_px: per_view.get(&i).map(|p| p.0),
            tilt_deg: per_view.get(&i).map(|p| p.1),
        })
        .collect();
    let coverage = coverage_of(
        &used_views,
        size,
        options.grid,
        per_view.values().map(|p| p.1).fold(0.0, f64::max),
    );
    let mut report = IntrinsicsReport {
        camera: camera.to_owned(),
        source: source_name,
        board: board.clone(),
        intrinsics: fitted.intrinsics,
        std_dev: fitted.std_dev,
        rms_px: fitted.rms,
        frames,
        detected: all_views.len(),
        used: used.len(),
        views: view_reports,
        coverage,
        warnings: Vec::new(),
        used_views,
        residuals,
    };
    report.warnings = warnings_of(&report);
    Ok(report)
}

fn why_not(status: &[ViewStatus]) -> String {
    let count = |s| status.iter().filter(|x| **x == s).count();
    format!(
        "{} with too few corners, {} blurred, {} moving, {} near-duplicates; hold the board still at new places and angles",
        count(ViewStatus::TooFewCorners),
        count(ViewStatus::Blurred),
        count(ViewStatus::Moving),
        count(ViewStatus::Duplicate)
    )
}

/// Per view, how far its corners moved (mean, px) from the view of the previous or next frame,
/// whichever is smaller; `None` without a neighbouring view.
#[must_use]
pub fn motion_px(views: &[BoardView]) -> Vec<Option<f64>> {
    let by_index: BTreeMap<usize, &BoardView> = views.iter().map(|v| (v.index, v)).collect();
    views
        .iter()
        .map(|v| {
            [v.index.checked_sub(1), v.index.checked_add(1)]
                .into_iter()
                .flatten()
                .filter_map(|i| by_index.get(&i))
                .filter_map(|n| displacement(v, n))
                .reduce(f64::min)
        })
        .collect()
}

/// The tilt bin of every view in `kept` under a preliminary model.
fn tilts_of(
    board: &Board,
    kept: &[usize],
    views: &[BoardView],
    k: &CameraIntrinsics,
) -> Result<BTreeMap<usize, usize>, CalibrationError> {
    let (km, d) = intrinsics_to_mats(k)?;
    let mut out = BTreeMap::new();
    for &i in kept {
        let mut rvec = Mat::default();
        let mut tvec = Mat::default();
        let ok = opencv::calib3d::solve_pnp(
            &object_points(board, &views[i]),
            &image_points(&views[i]),
            &km,
            &d,
            &mut rvec,
            &mut tvec,
            false,
            opencv::calib3d::SOLVEPNP_ITERATIVE,
        )
        .map_err(CalibrationError::cv("solvePnP"))?;
        if ok {
            let (t, s) = tilt_of(&vec3(&rvec)?);
            out.insert(i, tilt_bin(t, s));
        }
    }
    Ok(out)
}

/// Greedy choice of up to `max_views` views: each step adds the view that covers the most new
/// grid cells, with a bonus for a new tilt bin.
fn greedy(
    kept: &[usize],
    views: &[BoardView],
    size: (u32, u32),
    options: &IntrinsicsOptions,
    tilts: &BTreeMap<usize, usize>,
) -> Vec<usize> {
    let cells: BTreeMap<usize, BTreeSet<(u32, u32)>> = kept
        .iter()
        .map(|&i| (i, cells_of(&views[i], size, options.grid)))
        .collect();
    let mut covered: BTreeSet<(u32, u32)> = BTreeSet::new();
    let mut bins: BTreeSet<usize> = BTreeSet::new();
    let mut chosen: Vec<usize> = Vec::new();
    let mut left: Vec<usize> = kept.to_vec();
    while chosen.len() < options.max_views && !left.is_empty() {
        let score = |i: usize| {
            let new_cells = cells[&i].difference(&covered).count() as f64;
            let new_bin = tilts.get(&i).is_some_and(|b| !bins.contains(b));
            new_cells + if new_bin { 4.0 } else { 0.0 } + views[i].corners.len() as f64 * 1e-3
        };
        let (pos, _) = left
            .iter()
            .enumerate()
            .map(|(p, &i)| (p, score(i)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, 0.0));
        let i = left.swap_remove(pos);
        covered.extend(cells[&i].iter().copied());
        if let Some(b) = tilts.get(&i) {
            bins.insert(*b);
        }
        chosen.push(i);
    }
    chosen.sort_unstable();
    chosen
}

/// Calibrates on `selected`, drops views whose error is far above the rest and calibrates
/// again, until none is. Returns the fit and the views it used.
#[allow(clippy::too_many_arguments)]
fn fit_with_outliers(
    board: &Board,
    views: &[BoardView],
    selected: &[usize],
    status: &mut [ViewStatus],
    size: (u32, u32),
    options: &IntrinsicsOptions,
    guess: Option<&CameraIntrinsics>,
    source_name: &str,
) -> Result<(Fit, Vec<usize>), CalibrationError> {
    let mut used: Vec<usize> = selected.to_vec();
    let mut guess = guess.copied();
    for _ in 0..4 {
        let refs: Vec<&BoardView> = used.iter().map(|&i| &views[i]).collect();
        let f = fit(board, &refs, size, options, guess.as_ref())?;
        let mut sorted = f.per_view.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let limit = (options.outlier_factor * median).max(median + 0.2);
        let outliers: Vec<usize> = used
            .iter()
            .zip(&f.per_view)
            .filter(|(_, e)| **e > limit || !e.is_finite())
            .map(|(&i, _)| i)
            .collect();
        if outliers.is_empty() || used.len() - outliers.len() < options.min_views.max(3) {
            for &i in &used {
                status[i] = ViewStatus::Used;
            }
            return Ok((f, used));
        }
        for &i in &outliers {
            status[i] = ViewStatus::Outlier;
        }
        used.retain(|i| !outliers.contains(i));
        guess = Some(f.intrinsics);
    }
    let refs: Vec<&BoardView> = used.iter().map(|&i| &views[i]).collect();
    let f = fit(board, &refs, size, options, guess.as_ref())?;
    if used.len() < options.min_views.max(3) {
        return Err(CalibrationError::TooFewViews {
            found: used.len(),
            needed: options.min_views,
            why: "the others are outliers".into(),
            source_name: source_name.to_owned(),
        });
    }
    Ok((f, used))
}

pub(crate) fn project_board(
    board: &Board,
    view: &BoardView,
    k: &CameraIntrinsics,
    rvec: &Vector3<f64>,
    tvec: &Vector3<f64>,
) -> Vec<Point2<f64>> {
    let corners = board.inner_corners();
    let pose = pokenet_geom::Transform::<pokenet_geom::frame::Camera, pokenet_geom::frame::Board>::from_rvec_tvec(*rvec, *tvec);
    view.corners
        .iter()
        .map(|(id, _)| {
            k.project(&(pose * corners[*id as usize]))
                .unwrap_or(Point2::new(f64::NAN, f64::NAN))
        })
        .collect()
}

fn residuals_of(
    board: &Board,
    views: &[BoardView],
    f: &Fit,
) -> Result<Vec<Residual>, CalibrationError> {
    let mut out = Vec::new();
    for (k, v) in views.iter().enumerate() {
        let projected = project_board(board, v, &f.intrinsics, &f.rvecs[k], &f.tvecs[k]);
        for ((_, seen), p) in v.corners.iter().zip(projected) {
            out.push((*seen, seen - p));
        }
    }
    Ok(out)
}

fn coverage_of(
    views: &[BoardView],
    size: (u32, u32),
    grid: [u32; 2],
    max_tilt_deg: f64,
) -> Coverage {
    let mut cells = BTreeSet::new();
    let mut tx = [0usize; 3];
    let mut ty = [0usize; 3];
    let mut n = 0usize;
    for v in views {
        cells.extend(cells_of(v, size, grid));
        for (_, p) in &v.corners {
            tx[((p.x / f64::from(size.0) * 3.0).max(0.0) as usize).min(2)] += 1;
            ty[((p.y / f64::from(size.1) * 3.0).max(0.0) as usize).min(2)] += 1;
            n += 1;
        }
    }
    let share = |c: [usize; 3]| c.map(|v| v as f64 / n.max(1) as f64);
    Coverage {
        grid,
        cells_covered: cells.len(),
        fraction: cells.len() as f64 / f64::from(grid[0] * grid[1]),
        thirds_x: share(tx),
        thirds_y: share(ty),
        max_tilt_deg,
    }
}

/// The RMS above which a calibration of an image this size is poor: 0.5 px at 640×480, growing
/// with the diagonal.
#[must_use]
pub fn rms_limit_px(size: (u32, u32)) -> f64 {
    0.5 * f64::from(size.0).hypot(f64::from(size.1)) / 800.0
}

fn warnings_of(r: &IntrinsicsReport) -> Vec<String> {
    let mut w = Vec::new();
    let (width, height) = (r.intrinsics.width_px, r.intrinsics.height_px);
    let limit = rms_limit_px((width, height));
    if r.rms_px > limit {
        w.push(format!(
            "RMS {:.2} px is high for {width}×{height} (expect below {limit:.2} px): check focus, motion blur and that the board is flat",
            r.rms_px
        ));
    }
    for (i, name) in ["left", "middle", "right"].iter().enumerate() {
        if r.coverage.thirds_x[i] < 0.05 {
            w.push(format!(
                "the {name} third of the image has {} corners: show the board there",
                if r.coverage.thirds_x[i] == 0.0 {
                    "no"
                } else {
                    "few"
                }
            ));
        }
    }
    for (i, name) in ["top", "middle", "bottom"].iter().enumerate() {
        if r.coverage.thirds_y[i] < 0.05 {
            w.push(format!(
                "the {name} third of the image has {} corners: show the board there",
                if r.coverage.thirds_y[i] == 0.0 {
                    "no"
                } else {
                    "few"
                }
            ));
        }
    }
    if r.coverage.fraction < 0.5 {
        w.push(format!(
            "the corners cover {:.0}% of the image: distortion at the edges is extrapolated",
            r.coverage.fraction * 100.0
        ));
    }
    if r.coverage.max_tilt_deg < 20.0 {
        w.push(format!(
            "the board was never tilted more than {:.0}°: tilt it (30–45°) so focal length and distance separate",
            r.coverage.max_tilt_deg
        ));
    }
    if r.used < 10 {
        w.push(format!(
            "only {} views were usable; 15 or more give a stabler lens model",
            r.used
        ));
    }
    let rel = r.std_dev.fx / r.intrinsics.fx;
    if rel > 0.005 {
        w.push(format!(
            "the focal length is uncertain (±{:.2}%)",
            rel * 100.0
        ));
    }
    w
}

/// The four corners of a marker on a board (board frame).
type MarkerCorners = [nalgebra::Point3<f64>; 4];

/// Checks the markers seen against the board's layout (ChArUco): ids the board does not have,
/// or a layout that only fits with the board's width and height swapped.
fn check_layout(
    board: &Board,
    evidence: &[Detection],
    source_name: &str,
) -> Result<(), CalibrationError> {
    if board.kind != BoardKind::Charuco || evidence.is_empty() {
        return Ok(());
    }
    let count = board.marker_count();
    let mut foreign: BTreeSet<u32> = BTreeSet::new();
    for d in evidence {
        foreign.extend(d.marker_ids.iter().copied().filter(|&id| id >= count));
    }
    let mismatch = |reason: String| CalibrationError::BoardMismatch {
        reason,
        source_name: source_name.to_owned(),
    };
    let in_range: Vec<&Detection> = evidence
        .iter()
        .filter(|d| d.marker_ids.iter().all(|&id| id < count))
        .collect();
    if !foreign.is_empty() && in_range.len() * 2 < evidence.len() {
        return Err(mismatch(format!(
            "marker ids {:?} are not on a {}x{} board ({count} markers): the board is bigger, or another board is in view",
            foreign.iter().take(8).collect::<Vec<_>>(),
            board.squares_x,
            board.squares_y
        )));
    }
    let fit_error = |b: &Board| -> Result<Option<f64>, CalibrationError> {
        let layout: BTreeMap<u32, MarkerCorners> = b
            .markers()?
            .into_iter()
            .map(|m| (m.id, m.corners_in_board))
            .collect();
        let mut errs = Vec::new();
        for d in &in_range {
            let mut src: Vector<Point2f> = Vector::new();
            let mut dst: Vector<Point2f> = Vector::new();
            for (id, c) in d.marker_ids.iter().zip(&d.marker_corners) {
                let Some(board_c) = layout.get(id) else {
                    continue;
                };
                for k in 0..4 {
                    src.push(Point2f::new(board_c[k].x as f32, board_c[k].y as f32));
                    dst.push(Point2f::new(c[k].x as f32, c[k].y as f32));
                }
            }
            if src.len() < 16 {
                continue;
            }
            let mut mask = Mat::default();
            let h = opencv::calib3d::find_homography(&src, &dst, &mut mask, 0, 3.0)
                .map_err(CalibrationError::cv("findHomography"))?;
            if h.empty() {
                continue;
            }
            let mut projected: Vector<Point2f> = Vector::new();
            opencv::core::perspective_transform(&src, &mut projected, &h)
                .map_err(CalibrationError::cv("perspectiveTransform"))?;
            let e: f64 = projected
                .iter()
                .zip(dst.iter())
                .map(|(p, q)| f64::from((p.x - q.x).hypot(p.y - q.y)))
                .sum::<f64>()
                / projected.len() as f64;
            // Relative to the marker's size in the image.
            let marker_px = d
                .marker_corners
                .iter()
                .map(|c| (c[0] - c[1]).norm())
                .sum::<f64>()
                / d.marker_corners.len() as f64;
            errs.push(e / marker_px.max(1.0));
        }
        errs.sort_by(f64::total_cmp);
        Ok(errs.get(errs.len() / 2).copied())
    };
    let Some(ours) = fit_error(board)? else {
        return Ok(());
    };
    // A right layout fits to a few per cent of a marker (lens distortion bends the rows); a
    // wrong one puts markers squares away.
    if ours > 0.2 {
        let swapped = Board {
            squares_x: board.squares_y,
            squares_y: board.squares_x,
            ..board.clone()
        };
        if swapped.validate().is_ok()
            && fit_error(&swapped)?.is_some_and(|e| e < 0.2 && e < 0.5 * ours)
        {
            return Err(mismatch(format!(
                "squares_x and squares_y look swapped: the markers fit a {}x{} board, not {}x{}",
                board.squares_y, board.squares_x, board.squares_x, board.squares_y
            )));
        }
        return Err(mismatch(format!(
            "the markers seen are not where a {}x{} board puts them (median misfit {:.0}% of a marker): check squares_x, squares_y and the dictionary",
            board.squares_x,
            board.squares_y,
            ours * 100.0
        )));
    }
    Ok(())
}

/// Explains why no view was found: another dictionary or board size fits a few frames.
fn diagnose_no_board(
    source: &dyn FrameSource,
    board: &Board,
    evidence: &[Detection],
    source_name: &str,
    found_ours: &BTreeSet<usize>,
) -> CalibrationError {
    let describe = describe_board(board);
    let mismatch = |reason: String| CalibrationError::BoardMismatch {
        reason,
        source_name: source_name.to_owned(),
    };
    // Up to 20 frames spread over the source.
    let probe: BTreeSet<usize> = match source.len_hint() {
        Some(n) if n <= 20 => (0..n).collect(),
        Some(n) => (0..20).map(|i| i * n / 20).collect(),
        None => (0..200).step_by(10).collect(),
    };
    // Another layout counts when it is seen in more probed frames than ours.
    let ours = probe.intersection(found_ours).count();
    match board.kind {
        BoardKind::Charuco if evidence.is_empty() => {
            for name in dictionary_names() {
                if Some(name) == board.dictionary.as_deref() {
                    continue;
                }
                let Ok(other) = Board::charuco(
                    board.squares_x.max(3),
                    board.squares_y.max(3),
                    board.square_m,
                    board.marker_m.unwrap_or(board.square_m * 0.75),
                    name,
                ) else {
                    continue;
                };
                let Ok(det) = Detector::new(&other) else {
                    continue;
                };
                let mut found = 0;
                let _ = source.visit(Some(&probe), &mut |i, n, t, image| {
                    if let Ok(d) = det.detect(&image, n, i, t, None) {
                        found += d.marker_ids.len();
                    }
                    Ok(())
                });
                if found >= 4 && ours == 0 {
                    return mismatch(format!(
                        "no {} markers are seen but {found} {name} markers are: set `dictionary: {name}`",
                        board.dictionary.as_deref().unwrap_or("?")
                    ));
                }
            }
        }
        BoardKind::Chessboard => {
            let (sx, sy) = (board.squares_x, board.squares_y);
            for (x, y) in [
                (sy, sx),
                (sx + 1, sy),
                (sx - 1, sy),
                (sx, sy + 1),
                (sx, sy - 1),
                (sx + 1, sy + 1),
                (sx - 1, sy - 1),
            ] {
                let Ok(other) = Board::chessboard(x, y, board.square_m) else {
                    continue;
                };
                let Ok(det) = Detector::new(&other) else {
                    continue;
                };
                let mut found = 0;
                let _ = source.visit(Some(&probe), &mut |i, n, t, image| {
                    if det
                        .detect(&image, n, i, t, None)
                        .is_ok_and(|d| d.view.is_some())
                    {
                        found += 1;
                    }
                    Ok(())
                });
                if found > 2 * ours {
                    let seen = if ours == 0 {
                        format!("no {sx}x{sy}-square chessboard is seen")
                    } else {
                        format!(
                            "a {sx}x{sy}-square chessboard is seen in only {ours} of {} frames checked",
                            probe.len()
                        )
                    };
                    return mismatch(format!(
                        "{seen}, but a {x}x{y}-square one ({}x{} inner corners) is seen in {found}: fix squares_x and squares_y",
                        x - 1,
                        y - 1
                    ));
                }
            }
        }
        BoardKind::Charuco => {}
    }
    CalibrationError::NoBoardFound {
        board: describe,
        source_name: source_name.to_owned(),
    }
}

/// `7x5 ChArUco board (DICT_4X4_50, 40 mm squares)`.
#[must_use]
pub fn describe_board(board: &Board) -> String {
    match board.kind {
        BoardKind::Charuco => format!(
            "{}x{} ChArUco board ({}, {:.0} mm squares)",
            board.squares_x,
            board.squares_y,
            board.dictionary.as_deref().unwrap_or("?"),
            board.square_m * 1000.0
        ),
        BoardKind::Chessboard => format!(
            "{}x{}-square chessboard ({}x{} inner corners, {:.0} mm squares)",
            board.squares_x,
            board.squares_y,
            board.squares_x - 1,
            board.squares_y - 1,
            board.square_m * 1000.0
        ),
    }
}
