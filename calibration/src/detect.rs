//! Finding a calibration board in an image: ChArUco (markers, then corners interpolated and
//! refined to sub-pixel) or chessboard (OpenCV's detector, then sub-pixel corners).

use nalgebra::Point2;
use opencv::core::{Mat, Point2f, Ptr, Size, TermCriteria, Vector};
use opencv::prelude::*;
use pokenet_geom::CameraIntrinsics;

use crate::{Board, BoardKind, CalibrationError};

/// A grey image borrowed from a frame.
#[derive(Debug, Clone, Copy)]
pub struct GreyImage<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height` bytes, row-major.
    pub data: &'a [u8],
}

impl GreyImage<'_> {
    fn to_mat(self) -> Result<Mat, CalibrationError> {
        if self.data.len() != self.width as usize * self.height as usize {
            return Err(CalibrationError::InvalidInput(format!(
                "grey image of {}x{} has {} bytes",
                self.width,
                self.height,
                self.data.len()
            )));
        }
        let m = Mat::new_rows_cols_with_data(self.height as i32, self.width as i32, self.data)
            .map_err(CalibrationError::cv("Mat::new_rows_cols_with_data"))?;
        m.try_clone().map_err(CalibrationError::cv("Mat::clone"))
    }
}

/// The board as one image shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardView {
    /// Where the image came from (file name, or recording, stream and frame).
    pub source: String,
    /// Position of the frame in its source (frame index, or file index).
    pub index: usize,
    /// Capture time for frames of a recording.
    pub timestamp_ns: Option<u64>,
    /// Image size `(width, height)`.
    pub image_size: (u32, u32),
    /// Inner corners seen: `(corner id, pixel)`, ids as [`Board::inner_corners`] numbers them.
    pub corners: Vec<(u32, Point2<f64>)>,
    /// ArUco markers seen (ChArUco only).
    pub markers: usize,
    /// Relative sharpness of the board region (variance of the Laplacian); comparable between
    /// frames of one camera only.
    pub sharpness: f64,
}

/// What a detector saw in one image, whether or not it makes a usable view.
#[derive(Debug, Clone, Default)]
pub struct Detection {
    /// The view, when enough corners were found.
    pub view: Option<BoardView>,
    /// Marker ids seen (ChArUco), including ones the board does not have.
    pub marker_ids: Vec<u32>,
    /// Marker corners seen, in the order of `marker_ids`.
    pub marker_corners: Vec<[Point2<f64>; 4]>,
}

/// Detects one board in images.
pub struct Detector {
    board: Board,
    charuco: Option<Ptr<opencv::aruco::CharucoBoard>>,
    dictionary: Option<Ptr<opencv::aruco::Dictionary>>,
    params: Ptr<opencv::aruco::DetectorParameters>,
    /// Fewest inner corners a view needs.
    pub min_corners: usize,
}

impl std::fmt::Debug for Detector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Detector")
            .field("board", &self.board)
            .field("min_corners", &self.min_corners)
            .finish_non_exhaustive()
    }
}

fn cv_intrinsics(k: &CameraIntrinsics) -> Result<(Mat, Mat), CalibrationError> {
    let km = Mat::from_slice_2d(&[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        .map_err(CalibrationError::cv("Mat::from_slice_2d"))?;
    let d = Mat::from_slice(&k.distortion.to_array())
        .map_err(CalibrationError::cv("Mat::from_slice"))?
        .try_clone()
        .map_err(CalibrationError::cv("Mat::clone"))?;
    Ok((km, d))
}

impl Detector {
    /// A detector for `board`.
    pub fn new(board: &Board) -> Result<Self, CalibrationError> {
        board.validate()?;
        let (charuco, dictionary) = match board.kind {
            BoardKind::Charuco => {
                let dict =
                    board
                        .aruco_dictionary()?
                        .ok_or_else(|| CalibrationError::InvalidBoard {
                            field: "dictionary".into(),
                            reason: "missing".into(),
                        })?;
                (Some(board.to_opencv_charuco()?), Some(dict.to_opencv()?))
            }
            BoardKind::Chessboard => (None, None),
        };
        let mut params = opencv::aruco::DetectorParameters::create()
            .map_err(CalibrationError::cv("DetectorParameters::create"))?;
        params.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_SUBPIX);
        params.set_corner_refinement_win_size(3);
        let (nx, ny) = board.inner_corners_xy();
        Ok(Self {
            board: board.clone(),
            charuco,
            dictionary,
            params,
            min_corners: match board.kind {
                BoardKind::Charuco => 6,
                BoardKind::Chessboard => (nx * ny) as usize,
            },
        })
    }

    /// The board.
    #[must_use]
    pub fn board(&self) -> &Board {
        &self.board
    }

    /// Looks for the board in `image`. With `camera` (a first calibration), ChArUco corners are
    /// interpolated through the lens model (without it OpenCV ignores distortion when it
    /// predicts where corners lie).
    pub fn detect(
        &self,
        image: &GreyImage<'_>,
        source: &str,
        index: usize,
        timestamp_ns: Option<u64>,
        camera: Option<&CameraIntrinsics>,
    ) -> Result<Detection, CalibrationError> {
        let mat = image.to_mat()?;
        let mut detection = match self.board.kind {
            BoardKind::Charuco => self.detect_charuco(&mat, camera)?,
            BoardKind::Chessboard => self.detect_chessboard(&mat)?,
        };
        if let Some(view) = &mut detection.view {
            // A chessboard is found whole and ordered, or not at all; only ChArUco's interpolated
            // corners can stray. (A homography does not model lens distortion, so on a chessboard
            // it would throw away good edge corners of a wide lens.)
            if self.board.kind == BoardKind::Charuco {
                remove_stray_corners(&self.board, view)?;
            }
            if view.corners.len() < self.min_corners {
                detection.view = None;
                return Ok(detection);
            }
            view.source = source.to_owned();
            view.index = index;
            view.timestamp_ns = timestamp_ns;
            view.image_size = (image.width, image.height);
            view.sharpness = sharpness(&mat, &view.corners)?;
        }
        Ok(detection)
    }

    fn detect_charuco(
        &self,
        mat: &Mat,
        camera: Option<&CameraIntrinsics>,
    ) -> Result<Detection, CalibrationError> {
        let (Some(board), Some(dict)) = (&self.charuco, &self.dictionary) else {
            return Ok(Detection::default());
        };
        let mut corners: Vector<Vector<Point2f>> = Vector::new();
        let mut ids: Vector<i32> = Vector::new();
        let mut rejected: Vector<Vector<Point2f>> = Vector::new();
        opencv::aruco::detect_markers(
            mat,
            dict,
            &mut corners,
            &mut ids,
            &self.params,
            &mut rejected,
        )
        .map_err(CalibrationError::cv("detectMarkers"))?;
        let mut detection = Detection {
            view: None,
            marker_ids: ids.iter().map(|i| i as u32).collect(),
            marker_corners: corners
                .iter()
                .map(|c| {
                    let p = |k: usize| {
                        let q = c.get(k).unwrap_or_default();
                        Point2::new(f64::from(q.x), f64::from(q.y))
                    };
                    [p(0), p(1), p(2), p(3)]
                })
                .collect(),
        };
        // Ids outside the board would make OpenCV index out of its tables.
        let count = self.board.marker_count();
        if ids.is_empty() || detection.marker_ids.iter().any(|&id| id >= count) {
            return Ok(detection);
        }
        let (k, d) = match camera {
            Some(c) => {
                let (k, d) = cv_intrinsics(c)?;
                (k, d)
            }
            None => (Mat::default(), Mat::default()),
        };
        let mut charuco_corners: Vector<Point2f> = Vector::new();
        let mut charuco_ids: Vector<i32> = Vector::new();
        let found = opencv::aruco::interpolate_corners_charuco(
            &corners,
            &ids,
            mat,
            board,
            &mut charuco_corners,
            &mut charuco_ids,
            &k,
            &d,
            2,
        )
        .map_err(CalibrationError::cv("interpolateCornersCharuco"))?;
        if (found as usize) < self.min_corners {
            return Ok(detection);
        }
        // Refine once more with a window that stays inside a square.
        let mut refined = charuco_corners.clone();
        let half = self.refine_window(&charuco_corners);
        opencv::imgproc::corner_sub_pix(
            mat,
            &mut refined,
            Size::new(half, half),
            Size::new(-1, -1),
            TermCriteria::new(3, 50, 0.001).map_err(CalibrationError::cv("TermCriteria"))?,
        )
        .map_err(CalibrationError::cv("cornerSubPix"))?;
        let view_corners: Vec<(u32, Point2<f64>)> = charuco_ids
            .iter()
            .zip(refined.iter())
            .map(|(id, p)| (id as u32, Point2::new(f64::from(p.x), f64::from(p.y))))
            .collect();
        // Corners on one line constrain nothing.
        let ids_cv: Vector<i32> = charuco_ids.clone();
        if opencv::aruco::test_charuco_corners_collinear(board, &ids_cv)
            .map_err(CalibrationError::cv("testCharucoCornersCollinear"))?
        {
            return Ok(detection);
        }
        detection.view = Some(BoardView {
            source: String::new(),
            index: 0,
            timestamp_ns: None,
            image_size: (0, 0),
            corners: view_corners,
            markers: ids.len(),
            sharpness: 0.0,
        });
        Ok(detection)
    }

    /// Half-size of the corner refinement window: a third of the smallest square seen, 2 to 6 px.
    fn refine_window(&self, corners: &Vector<Point2f>) -> i32 {
        let pts: Vec<Point2f> = corners.iter().collect();
        let mut nearest = f32::INFINITY;
        for (i, a) in pts.iter().enumerate() {
            for b in &pts[i + 1..] {
                let d = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt();
                if d > 0.5 {
                    nearest = nearest.min(d);
                }
            }
        }
        if nearest.is_finite() {
            ((nearest / 3.0) as i32).clamp(2, 6)
        } else {
            3
        }
    }

    fn detect_chessboard(&self, mat: &Mat) -> Result<Detection, CalibrationError> {
        let (nx, ny) = self.board.inner_corners_xy();
        let mut corners: Vector<Point2f> = Vector::new();
        let flags =
            opencv::calib3d::CALIB_CB_ADAPTIVE_THRESH | opencv::calib3d::CALIB_CB_NORMALIZE_IMAGE;
        let found = opencv::calib3d::find_chessboard_corners(
            mat,
            Size::new(nx as i32, ny as i32),
            &mut corners,
            flags,
        )
        .map_err(CalibrationError::cv("findChessboardCorners"))?;
        if !found || corners.len() != (nx * ny) as usize {
            return Ok(Detection::default());
        }
        let half = self.refine_window(&corners).max(3);
        opencv::imgproc::corner_sub_pix(
            mat,
            &mut corners,
            Size::new(half, half),
            Size::new(-1, -1),
            TermCriteria::new(3, 50, 0.001).map_err(CalibrationError::cv("TermCriteria"))?,
        )
        .map_err(CalibrationError::cv("cornerSubPix"))?;
        let mut pts: Vec<Point2<f64>> = corners
            .iter()
            .map(|p| Point2::new(f64::from(p.x), f64::from(p.y)))
            .collect();
        // OpenCV may start from either end of the pattern; make the first row run left to right
        // in the image so that two cameras number the corners alike.
        if pts[0].x > pts[nx as usize - 1].x {
            pts.reverse();
        }
        Ok(Detection {
            view: Some(BoardView {
                source: String::new(),
                index: 0,
                timestamp_ns: None,
                image_size: (0, 0),
                corners: pts
                    .into_iter()
                    .enumerate()
                    .map(|(i, p)| (i as u32, p))
                    .collect(),
                markers: 0,
                sharpness: 0.0,
            }),
            ..Detection::default()
        })
    }
}

/// Variance of the Laplacian over the corners' bounding box: large for a sharp board, small for
/// one blurred by motion or focus.
fn sharpness(mat: &Mat, corners: &[(u32, Point2<f64>)]) -> Result<f64, CalibrationError> {
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for (_, p) in corners {
        x0 = x0.min(p.x);
        y0 = y0.min(p.y);
        x1 = x1.max(p.x);
        y1 = y1.max(p.y);
    }
    let w = mat.cols();
    let h = mat.rows();
    let rx0 = (x0.floor() as i32).clamp(0, w - 1);
    let ry0 = (y0.floor() as i32).clamp(0, h - 1);
    let rx1 = (x1.ceil() as i32).clamp(rx0 + 1, w);
    let ry1 = (y1.ceil() as i32).clamp(ry0 + 1, h);
    let roi = Mat::roi(mat, opencv::core::Rect::new(rx0, ry0, rx1 - rx0, ry1 - ry0))
        .map_err(CalibrationError::cv("Mat::roi"))?;
    let mut lap = Mat::default();
    opencv::imgproc::laplacian(
        &roi,
        &mut lap,
        opencv::core::CV_32F,
        3,
        1.0,
        0.0,
        opencv::core::BORDER_DEFAULT,
    )
    .map_err(CalibrationError::cv("Laplacian"))?;
    let mut mean = Mat::default();
    let mut std = Mat::default();
    opencv::core::mean_std_dev(&lap, &mut mean, &mut std, &opencv::core::no_array())
        .map_err(CalibrationError::cv("meanStdDev"))?;
    let s = *std.at::<f64>(0).map_err(CalibrationError::cv("Mat::at"))?;
    Ok(s * s)
}

/// Drops corners that do not fit the board's plane: a homography from board to image, fitted
/// with RANSAC, must reach every corner within a quarter of a square (lens distortion bends the
/// rows by far less over a board; a corner given the wrong id by a misread marker is a square or
/// more away).
fn remove_stray_corners(board: &Board, view: &mut BoardView) -> Result<(), CalibrationError> {
    if view.corners.len() < 8 {
        return Ok(());
    }
    let grid = board.inner_corners();
    let src: Vector<Point2f> = view
        .corners
        .iter()
        .map(|(id, _)| {
            let p = grid[*id as usize];
            Point2f::new(p.x as f32, p.y as f32)
        })
        .collect();
    let dst: Vector<Point2f> = view
        .corners
        .iter()
        .map(|(_, p)| Point2f::new(p.x as f32, p.y as f32))
        .collect();
    // The image size of a square, from neighbouring corners.
    let by_id: std::collections::BTreeMap<u32, Point2<f64>> =
        view.corners.iter().copied().collect();
    let (nx, _) = board.inner_corners_xy();
    let mut sides: Vec<f64> = view
        .corners
        .iter()
        .filter_map(|(id, p)| {
            by_id
                .get(&(id + 1))
                .filter(|_| (id + 1) % nx != 0)
                .map(|q| (p - q).norm())
        })
        .collect();
    sides.sort_by(f64::total_cmp);
    let Some(&square_px) = sides.get(sides.len() / 2) else {
        return Ok(());
    };
    let mut mask = Mat::default();
    let h = opencv::calib3d::find_homography(
        &src,
        &dst,
        &mut mask,
        opencv::calib3d::RANSAC,
        (0.25 * square_px).max(2.0),
    )
    .map_err(CalibrationError::cv("findHomography"))?;
    if h.empty() || mask.total() != view.corners.len() {
        return Ok(());
    }
    let keep: Vec<bool> = (0..view.corners.len() as i32)
        .map(|i| mask.at::<u8>(i).copied().unwrap_or(1) != 0)
        .collect();
    let mut i = 0;
    view.corners.retain(|_| {
        i += 1;
        keep[i - 1]
    });
    Ok(())
}
