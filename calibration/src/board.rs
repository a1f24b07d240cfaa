use std::path::Path;

use nalgebra::Point3;
use opencv::core::{Point3f, Ptr, Vector};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::{ArucoDictionary, CalibrationError};

/// The board file format version this build writes and reads.
pub const BOARD_FORMAT_VERSION: u32 = 1;

/// The kind of calibration target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoardKind {
    /// A chessboard with ArUco markers in its white squares (OpenCV's ChArUco).
    Charuco,
    /// A plain chessboard.
    Chessboard,
}

impl std::str::FromStr for BoardKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "charuco" => Ok(Self::Charuco),
            "chessboard" => Ok(Self::Chessboard),
            other => Err(format!(
                "unknown board kind {other:?}; expected charuco or chessboard"
            )),
        }
    }
}

/// A calibration board description: what the `board.yaml` file says.
///
/// Geometry (board frame): origin at the outer top-left corner of the printed pattern, x to the
/// right along a row of squares, y down a column, z into the board (right-handed). Square
/// `(0, 0)` is black. Inner corner `i, j` (0-based, `i < squares_x − 1`) sits at
/// `((i+1)·s, (j+1)·s, 0)` and has id `j·(squares_x − 1) + i`, as OpenCV numbers ChArUco corners.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Board {
    /// File format version ([`BOARD_FORMAT_VERSION`]).
    pub format_version: u32,
    /// ChArUco or chessboard.
    pub kind: BoardKind,
    /// Squares along x (columns).
    pub squares_x: u32,
    /// Squares along y (rows).
    pub squares_y: u32,
    /// Side of one square in metres (as printed; measure it).
    pub square_m: f64,
    /// ChArUco only: marker side in metres (black border outer edge).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub marker_m: Option<f64>,
    /// ChArUco only: the ArUco dictionary's OpenCV name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dictionary: Option<String>,
}

/// One ArUco marker of a ChArUco board.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardMarker {
    /// Marker id in the board's dictionary.
    pub id: u32,
    /// Corners in the board frame in detection order: top-left, top-right, bottom-right,
    /// bottom-left as the marker is read.
    pub corners_in_board: [Point3<f64>; 4],
}

impl Board {
    /// A ChArUco board.
    pub fn charuco(
        squares_x: u32,
        squares_y: u32,
        square_m: f64,
        marker_m: f64,
        dictionary: &str,
    ) -> Result<Self, CalibrationError> {
        let board = Self {
            format_version: BOARD_FORMAT_VERSION,
            kind: BoardKind::Charuco,
            squares_x,
            squares_y,
            square_m,
            marker_m: Some(marker_m),
            dictionary: Some(dictionary.to_owned()),
        };
        board.validate()?;
        Ok(board)
    }

    /// A plain chessboard.
    pub fn chessboard(
        squares_x: u32,
        squares_y: u32,
        square_m: f64,
    ) -> Result<Self, CalibrationError> {
        let board = Self {
            format_version: BOARD_FORMAT_VERSION,
            kind: BoardKind::Chessboard,
            squares_x,
            squares_y,
            square_m,
            marker_m: None,
            dictionary: None,
        };
        board.validate()?;
        Ok(board)
    }

    /// Checks every field; the error names the field.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let bad = |field: &str, reason: String| {
            Err(CalibrationError::InvalidBoard {
                field: field.to_owned(),
                reason,
            })
        };
        if self.format_version != BOARD_FORMAT_VERSION {
            return bad(
                "format_version",
                format!(
                    "version {} is not supported (this build reads {BOARD_FORMAT_VERSION})",
                    self.format_version
                ),
            );
        }
        for (field, v) in [("squares_x", self.squares_x), ("squares_y", self.squares_y)] {
            if !(3..=64).contains(&v) {
                return bad(field, format!("{v} squares; expected 3 to 64"));
            }
        }
        if !(self.square_m.is_finite() && self.square_m > 0.001 && self.square_m < 1.0) {
            return bad(
                "square_m",
                format!("{} m; expected between 0.001 and 1 m", self.square_m),
            );
        }
        match self.kind {
            BoardKind::Charuco => {
                let Some(marker_m) = self.marker_m else {
                    return bad("marker_m", "a ChArUco board needs its marker side".into());
                };
                if !(marker_m.is_finite() && marker_m > 0.0 && marker_m < self.square_m) {
                    return bad(
                        "marker_m",
                        format!(
                            "{marker_m} m; must be positive and smaller than square_m ({} m)",
                            self.square_m
                        ),
                    );
                }
                let Some(name) = &self.dictionary else {
                    return bad("dictionary", "a ChArUco board needs its dictionary".into());
                };
                let dict = ArucoDictionary::from_name(name).map_err(|e| {
                    CalibrationError::InvalidBoard {
                        field: "dictionary".into(),
                        reason: e.to_string(),
                    }
                })?;
                let needed = self.marker_count();
                if needed > dict.len() {
                    return bad(
                        "dictionary",
                        format!(
                            "{name} has {} markers but the board needs {needed}",
                            dict.len()
                        ),
                    );
                }
            }
            BoardKind::Chessboard => {
                if self.marker_m.is_some() || self.dictionary.is_some() {
                    return bad(
                        "kind",
                        "a chessboard has no markers; remove marker_m and dictionary or use kind: charuco"
                            .into(),
                    );
                }
            }
        }
        Ok(())
    }

    /// Reads and validates a board file (YAML).
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Io {
            action: "reading",
            path: path.to_owned(),
            source,
        })?;
        let board: Self =
            serde_yaml_ng::from_str(&text).map_err(|e| CalibrationError::BoardFile {
                path: path.to_owned(),
                reason: e.to_string(),
            })?;
        board.validate().map_err(|e| CalibrationError::BoardFile {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        Ok(board)
    }

    /// Writes the board file atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), CalibrationError> {
        self.validate()?;
        let text = serde_yaml_ng::to_string(self).map_err(|e| CalibrationError::BoardFile {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        write_atomic(path, text.as_bytes())
    }

    /// Width and height of the pattern in metres.
    #[must_use]
    pub fn size_m(&self) -> (f64, f64) {
        (
            f64::from(self.squares_x) * self.square_m,
            f64::from(self.squares_y) * self.square_m,
        )
    }

    /// Number of inner corners along x and y (OpenCV's chessboard `patternSize`).
    #[must_use]
    pub fn inner_corners_xy(&self) -> (u32, u32) {
        (self.squares_x - 1, self.squares_y - 1)
    }

    /// Every inner corner in the board frame, by id.
    #[must_use]
    pub fn inner_corners(&self) -> Vec<Point3<f64>> {
        let (nx, ny) = self.inner_corners_xy();
        let s = self.square_m;
        (0..ny)
            .flat_map(|j| {
                (0..nx).map(move |i| Point3::new(f64::from(i + 1) * s, f64::from(j + 1) * s, 0.0))
            })
            .collect()
    }

    /// Whether square `(column, row)` is black.
    #[must_use]
    pub fn is_black_square(&self, column: u32, row: u32) -> bool {
        (column + row).is_multiple_of(2)
    }

    /// Number of ArUco markers (ChArUco: one per white square; chessboard: none).
    #[must_use]
    pub fn marker_count(&self) -> u32 {
        match self.kind {
            BoardKind::Charuco => (self.squares_x * self.squares_y) / 2,
            BoardKind::Chessboard => 0,
        }
    }

    /// The board's dictionary (ChArUco only).
    pub fn aruco_dictionary(&self) -> Result<Option<ArucoDictionary>, CalibrationError> {
        self.dictionary
            .as_deref()
            .map(ArucoDictionary::from_name)
            .transpose()
    }

    /// The OpenCV ChArUco board object (ChArUco only).
    pub fn to_opencv_charuco(&self) -> Result<Ptr<opencv::aruco::CharucoBoard>, CalibrationError> {
        let (Some(marker_m), Some(dict)) = (self.marker_m, self.aruco_dictionary()?) else {
            return Err(CalibrationError::InvalidBoard {
                field: "kind".into(),
                reason: "not a ChArUco board".into(),
            });
        };
        opencv::aruco::CharucoBoard::create(
            self.squares_x as i32,
            self.squares_y as i32,
            self.square_m as f32,
            marker_m as f32,
            &dict.to_opencv()?,
        )
        .map_err(CalibrationError::cv("CharucoBoard::create"))
    }

    /// The markers of a ChArUco board with their corners, as OpenCV lays them out.
    pub fn markers(&self) -> Result<Vec<BoardMarker>, CalibrationError> {
        if self.kind != BoardKind::Charuco {
            return Ok(Vec::new());
        }
        let cv = self.to_opencv_charuco()?;
        let ids: Vector<i32> = cv.ids();
        let obj: Vector<Vector<Point3f>> = cv.obj_points();
        // OpenCV stores marker corners in single precision; snap them back onto the exact
        // grid the board description defines (offsets are multiples of the square and
        // (square − marker) / 2).
        let marker_m = self.marker_m.unwrap_or(0.0);
        let inset = (self.square_m - marker_m) / 2.0;
        let mut out = Vec::with_capacity(ids.len());
        for (id, corners) in ids.iter().zip(obj.iter()) {
            let tl = corners
                .get(0)
                .map_err(CalibrationError::cv("Vector::get"))?;
            let column = ((f64::from(tl.x) - inset) / self.square_m).round();
            let row = ((f64::from(tl.y) - inset) / self.square_m).round();
            let x0 = column * self.square_m + inset;
            let y0 = row * self.square_m + inset;
            // Check the layout is the one we documented (corner order tl, tr, br, bl with y down).
            let br = corners
                .get(2)
                .map_err(CalibrationError::cv("Vector::get"))?;
            debug_assert!(f64::from(br.x) > f64::from(tl.x) && f64::from(br.y) > f64::from(tl.y));
            out.push(BoardMarker {
                id: id as u32,
                corners_in_board: [
                    Point3::new(x0, y0, 0.0),
                    Point3::new(x0 + marker_m, y0, 0.0),
                    Point3::new(x0 + marker_m, y0 + marker_m, 0.0),
                    Point3::new(x0, y0 + marker_m, 0.0),
                ],
            });
        }
        Ok(out)
    }

    /// A lookup of the printed pattern, for rendering and printing.
    pub fn pattern(&self) -> Result<BoardPattern, CalibrationError> {
        let mut cells = vec![None; (self.squares_x * self.squares_y) as usize];
        let mut marker_patterns = Vec::new();
        let mut bits = 0;
        if let Some(dict) = self.aruco_dictionary()? {
            bits = dict.cells();
            for m in self.markers()? {
                let column = (m.corners_in_board[0].x / self.square_m).floor() as u32;
                let row = (m.corners_in_board[0].y / self.square_m).floor() as u32;
                if self.is_black_square(column, row) {
                    return Err(CalibrationError::InvalidBoard {
                        field: "kind".into(),
                        reason: format!(
                            "OpenCV places marker {} on black square ({column}, {row}); this \
                             OpenCV's ChArUco layout is not supported",
                            m.id
                        ),
                    });
                }
                cells[(row * self.squares_x + column) as usize] = Some(marker_patterns.len());
                marker_patterns.push(dict.pattern(m.id)?.to_vec());
            }
        }
        Ok(BoardPattern {
            squares_x: self.squares_x,
            squares_y: self.squares_y,
            square_m: self.square_m,
            marker_inset_m: self.marker_m.map_or(0.0, |m| (self.square_m - m) / 2.0),
            marker_m: self.marker_m.unwrap_or(0.0),
            marker_cells: bits,
            square_marker: cells,
            marker_patterns,
        })
    }
}

/// The printed pattern of a board as a function of position: what a printer puts on paper.
#[derive(Debug, Clone)]
pub struct BoardPattern {
    squares_x: u32,
    squares_y: u32,
    square_m: f64,
    marker_inset_m: f64,
    marker_m: f64,
    marker_cells: u32,
    /// Per square (row-major), the index into `marker_patterns` of its marker.
    square_marker: Vec<Option<usize>>,
    marker_patterns: Vec<Vec<bool>>,
}

impl BoardPattern {
    /// Whether the point `(x, y)` of the board frame (metres) is printed black. Outside the
    /// pattern the board is white.
    #[must_use]
    pub fn is_black(&self, x_m: f64, y_m: f64) -> bool {
        if x_m < 0.0 || y_m < 0.0 {
            return false;
        }
        let column = (x_m / self.square_m) as u32;
        let row = (y_m / self.square_m) as u32;
        if column >= self.squares_x || row >= self.squares_y {
            return false;
        }
        if (column + row).is_multiple_of(2) {
            return true;
        }
        let Some(marker) = self.square_marker[(row * self.squares_x + column) as usize] else {
            return false;
        };
        let u = x_m - f64::from(column) * self.square_m - self.marker_inset_m;
        let v = y_m - f64::from(row) * self.square_m - self.marker_inset_m;
        if u < 0.0 || v < 0.0 || u >= self.marker_m || v >= self.marker_m {
            return false;
        }
        let cells = self.marker_cells;
        let cu = ((u / self.marker_m) * f64::from(cells)) as u32;
        let cv = ((v / self.marker_m) * f64::from(cells)) as u32;
        self.marker_patterns[marker][(cv.min(cells - 1) * cells + cu.min(cells - 1)) as usize]
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so a
/// crash never leaves a half-written file under the final name.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CalibrationError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or_else(|| Path::new("."));
    let io = |source| CalibrationError::Io {
        action: "writing",
        path: path.to_owned(),
        source,
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(io)?;
    std::io::Write::write_all(&mut tmp, bytes).map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Mat, Size};

    /// Our pattern function must print exactly what OpenCV's own board drawing prints, so that
    /// rendered boards decode with OpenCV's detector.
    #[test]
    fn pattern_matches_opencv_drawing() {
        for (sx, sy) in [(5, 7), (6, 4)] {
            let board = Board::charuco(sx, sy, 0.04, 0.03, "DICT_4X4_50").unwrap();
            let pattern = board.pattern().unwrap();
            // 96 px per square puts every square, inset and marker cell on whole pixels.
            let px_per_square = 96;
            let mut cv_board = board.to_opencv_charuco().unwrap();
            let mut img = Mat::default();
            cv_board
                .draw(
                    Size::new(sx as i32 * px_per_square, sy as i32 * px_per_square),
                    &mut img,
                    0,
                    1,
                )
                .unwrap();
            let mut mismatches = 0;
            let scale = board.square_m / f64::from(px_per_square);
            for y in 0..img.rows() {
                for x in 0..img.cols() {
                    let theirs = *img.at_2d::<u8>(y, x).unwrap() < 128;
                    let ours = pattern
                        .is_black((f64::from(x) + 0.5) * scale, (f64::from(y) + 0.5) * scale);
                    mismatches += usize::from(theirs != ours);
                }
            }
            // Cells lie on whole pixels: only rounding at a few edge pixels may differ.
            let total = (img.rows() * img.cols()) as usize;
            assert!(
                mismatches * 1000 < total,
                "{sx}x{sy}: {mismatches} of {total} differ"
            );
        }
    }

    #[test]
    fn corners_are_numbered_as_opencv_does() {
        let board = Board::charuco(5, 7, 0.04, 0.03, "DICT_4X4_50").unwrap();
        let cv = board.to_opencv_charuco().unwrap();
        let theirs: Vector<Point3f> = cv.chessboard_corners();
        let ours = board.inner_corners();
        assert_eq!(theirs.len(), ours.len());
        for (t, o) in theirs.iter().zip(&ours) {
            assert!((f64::from(t.x) - o.x).abs() < 1e-6 && (f64::from(t.y) - o.y).abs() < 1e-6);
        }
    }

    #[test]
    fn board_file_round_trips_and_rejects_bad_fields() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("board.yaml");
        let board = Board::charuco(7, 5, 0.035, 0.026, "DICT_5X5_100").unwrap();
        board.save(&path).unwrap();
        assert_eq!(Board::load(&path).unwrap(), board);

        let text = std::fs::read_to_string(&path)
            .unwrap()
            .replace("0.026", "0.05");
        std::fs::write(&path, text).unwrap();
        let err = Board::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("marker_m") && err.contains("board.yaml"),
            "{err}"
        );

        let err = Board::charuco(11, 10, 0.03, 0.02, "DICT_4X4_50")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("dictionary") && err.contains("needs 55"),
            "{err}"
        );
        let err = Board::chessboard(2, 6, 0.025).unwrap_err().to_string();
        assert!(err.contains("squares_x"), "{err}");
    }
}
