//! Pictures: the print-ready board and the report's coverage and residual plots (PNG).

use std::path::Path;

use opencv::core::{Mat, Point, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::board::write_atomic;
use crate::{Board, CalibrationError, IntrinsicsReport};

/// What a printed board PNG measures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrintedBoard {
    /// Image width, pixels.
    pub width_px: u32,
    /// Image height, pixels.
    pub height_px: u32,
    /// Printer resolution, dots per inch (written to the PNG's `pHYs` chunk).
    pub dpi: f64,
    /// Paper size with the margin, millimetres.
    pub paper_mm: (f64, f64),
    /// Square side in printer dots (not always whole: edges are rounded to the nearest dot, so a
    /// printed square is within half a dot, `25.4 / dpi / 2` mm, of its nominal side).
    pub square_dots: f64,
}

/// Renders the board for printing: black on white, one sample per printer dot, `margin_m` of
/// white around the pattern. Returns the PNG bytes (8-bit grey, DPI in `pHYs`) and its figures.
pub fn board_png(
    board: &Board,
    dpi: f64,
    margin_m: f64,
) -> Result<(Vec<u8>, PrintedBoard), CalibrationError> {
    board.validate()?;
    if !(72.0..=2400.0).contains(&dpi) {
        return Err(CalibrationError::InvalidInput(format!(
            "--dpi {dpi}: expected 72 to 2400"
        )));
    }
    if !(0.0..=0.5).contains(&margin_m) {
        return Err(CalibrationError::InvalidInput(format!(
            "margin {margin_m} m: expected 0 to 0.5 m"
        )));
    }
    let pitch_m = 0.0254 / dpi;
    let (w_m, h_m) = board.size_m();
    let width = ((w_m + 2.0 * margin_m) / pitch_m).round() as u32;
    let height = ((h_m + 2.0 * margin_m) / pitch_m).round() as u32;
    if u64::from(width) * u64::from(height) > 400_000_000 {
        return Err(CalibrationError::InvalidInput(format!(
            "a {width}×{height} image is too large to write; lower --dpi"
        )));
    }
    let pattern = board.pattern()?;
    let mut pixels = vec![255u8; width as usize * height as usize];
    for (j, row) in pixels.chunks_exact_mut(width as usize).enumerate() {
        let y_m = (j as f64 + 0.5) * pitch_m - margin_m;
        for (i, p) in row.iter_mut().enumerate() {
            if pattern.is_black((i as f64 + 0.5) * pitch_m - margin_m, y_m) {
                *p = 0;
            }
        }
    }
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::Eight);
        let ppm = (dpi / 0.0254).round() as u32;
        encoder.set_pixel_dims(Some(png::PixelDimensions {
            xppu: ppm,
            yppu: ppm,
            unit: png::Unit::Meter,
        }));
        let png_error = |e: png::EncodingError| {
            CalibrationError::InvalidInput(format!("encoding the board PNG: {e}"))
        };
        let mut writer = encoder.write_header().map_err(png_error)?;
        // 1 MiB IDAT chunks: some readers (libpng) warn about one huge chunk.
        let mut stream = writer.stream_writer_with_size(1 << 20).map_err(png_error)?;
        std::io::Write::write_all(&mut stream, &pixels)
            .map_err(|e| CalibrationError::InvalidInput(format!("encoding the board PNG: {e}")))?;
        stream.finish().map_err(png_error)?;
        writer.finish().map_err(png_error)?;
    }
    let printed = PrintedBoard {
        width_px: width,
        height_px: height,
        dpi,
        paper_mm: (
            f64::from(width) * pitch_m * 1000.0,
            f64::from(height) * pitch_m * 1000.0,
        ),
        square_dots: board.square_m / pitch_m,
    };
    Ok((bytes, printed))
}

/// Writes [`board_png`] to a file atomically.
pub fn save_board_png(
    path: &Path,
    board: &Board,
    dpi: f64,
    margin_m: f64,
) -> Result<PrintedBoard, CalibrationError> {
    let (bytes, printed) = board_png(board, dpi, margin_m)?;
    write_atomic(path, &bytes)?;
    Ok(printed)
}

fn cv(call: &'static str) -> impl FnOnce(opencv::Error) -> CalibrationError {
    CalibrationError::cv(call)
}

/// A canvas with the camera image's aspect, at most 1280 pixels wide.
struct Canvas {
    mat: Mat,
    scale: f64,
}

impl Canvas {
    fn new(size: (u32, u32), max_width: f64) -> Result<Self, CalibrationError> {
        let scale = (max_width / f64::from(size.0)).min(1.0);
        let w = (f64::from(size.0) * scale).round() as i32;
        let h = (f64::from(size.1) * scale).round() as i32;
        let mat = Mat::new_rows_cols_with_default(h, w, opencv::core::CV_8UC3, Scalar::all(255.0))
            .map_err(cv("Mat::new"))?;
        Ok(Self { mat, scale })
    }

    fn at(&self, x: f64, y: f64) -> Point {
        Point::new(
            (x * self.scale).round() as i32,
            (y * self.scale).round() as i32,
        )
    }

    fn text(&mut self, text: &str, at: Point, colour: Scalar) -> Result<(), CalibrationError> {
        imgproc::put_text(
            &mut self.mat,
            text,
            at,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.55,
            colour,
            1,
            imgproc::LINE_AA,
            false,
        )
        .map_err(cv("putText"))
    }

    fn png(&self) -> Result<Vec<u8>, CalibrationError> {
        let mut buf = Vector::<u8>::new();
        opencv::imgcodecs::imencode(".png", &self.mat, &mut buf, &Vector::new())
            .map_err(cv("imencode"))?;
        Ok(buf.to_vec())
    }
}

/// A colour per view, spread around the hue circle (BGR).
fn view_colour(i: usize) -> Scalar {
    let h = (i as f64 * 0.618_033_988_75).fract() * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    Scalar::new(b * 200.0, g * 200.0, r * 200.0, 0.0)
}

/// The coverage picture: the image frame with the coverage grid (covered cells shaded), every
/// used corner coloured by its view, and the figures.
pub fn coverage_png(report: &IntrinsicsReport) -> Result<Vec<u8>, CalibrationError> {
    let size = report.intrinsics.size();
    let mut c = Canvas::new(size, 1280.0)?;
    let [gx, gy] = report.coverage.grid;
    let (gx, gy) = (gx.max(1), gy.max(1));
    let mut covered = vec![false; (gx * gy) as usize];
    for view in &report.used_views {
        for (_, p) in &view.corners {
            let i =
                ((p.x / f64::from(size.0)) * f64::from(gx)).clamp(0.0, f64::from(gx - 1)) as u32;
            let j =
                ((p.y / f64::from(size.1)) * f64::from(gy)).clamp(0.0, f64::from(gy - 1)) as u32;
            covered[(j * gx + i) as usize] = true;
        }
    }
    for j in 0..gy {
        for i in 0..gx {
            let a = c.at(
                f64::from(i) * f64::from(size.0) / f64::from(gx),
                f64::from(j) * f64::from(size.1) / f64::from(gy),
            );
            let b = c.at(
                f64::from(i + 1) * f64::from(size.0) / f64::from(gx),
                f64::from(j + 1) * f64::from(size.1) / f64::from(gy),
            );
            let fill = if covered[(j * gx + i) as usize] {
                Scalar::new(225.0, 245.0, 225.0, 0.0)
            } else {
                Scalar::new(215.0, 215.0, 250.0, 0.0)
            };
            imgproc::rectangle_points(&mut c.mat, a, b, fill, -1, imgproc::LINE_8, 0)
                .map_err(cv("rectangle"))?;
            imgproc::rectangle_points(&mut c.mat, a, b, Scalar::all(190.0), 1, imgproc::LINE_8, 0)
                .map_err(cv("rectangle"))?;
        }
    }
    for (v, view) in report.used_views.iter().enumerate() {
        for (_, p) in &view.corners {
            let at = c.at(p.x, p.y);
            imgproc::circle(&mut c.mat, at, 2, view_colour(v), -1, imgproc::LINE_AA, 0)
                .map_err(cv("circle"))?;
        }
    }
    let cov = &report.coverage;
    let lines = [
        format!(
            "{} {}x{}: {} views, RMS {:.3} px",
            report.camera, size.0, size.1, report.used, report.rms_px
        ),
        format!(
            "coverage {:.0}% of {}x{} cells (red: no corners), largest tilt {:.0} deg",
            cov.fraction * 100.0,
            gx,
            gy,
            cov.max_tilt_deg
        ),
    ];
    for (i, line) in lines.iter().enumerate() {
        c.text(line, Point::new(8, 22 + 22 * i as i32), Scalar::all(0.0))?;
    }
    c.png()
}

/// The residual picture: left, the mean residual (seen − projected) of the corners in each cell
/// of a 20-column grid over the image, as arrows (systematic patterns show a poor lens model or a
/// bent board; cells whose RMS is over twice the overall RMS are outlined red); right, every
/// residual's scatter with circles at 0.5 and 1 px.
pub fn residuals_png(report: &IntrinsicsReport) -> Result<Vec<u8>, CalibrationError> {
    let size = report.intrinsics.size();
    let mut left = Canvas::new(size, 960.0)?;
    let h = left.mat.rows();
    let mut norms: Vec<f64> = report.residuals.iter().map(|(_, r)| r.norm()).collect();
    norms.sort_by(f64::total_cmp);
    let cols = 20u32;
    let cell_px = f64::from(size.0) / f64::from(cols);
    let rows = (f64::from(size.1) / cell_px).ceil().max(1.0) as u32;
    let mut sums = vec![(0.0f64, 0.0f64, 0usize, 0.0f64); (cols * rows) as usize];
    for (p, r) in &report.residuals {
        let i = (p.x / cell_px).clamp(0.0, f64::from(cols - 1)) as u32;
        let j = (p.y / cell_px).clamp(0.0, f64::from(rows - 1)) as u32;
        let cell = &mut sums[(j * cols + i) as usize];
        cell.0 += r.x;
        cell.1 += r.y;
        cell.2 += 1;
        cell.3 += r.norm_squared();
    }
    let largest = sums
        .iter()
        .filter(|c| c.2 > 0)
        .map(|c| (c.0 / c.2 as f64).hypot(c.1 / c.2 as f64))
        .fold(1e-3, f64::max);
    // An arrow of one cell's width means `per_cell` px of mean residual.
    let per_cell = largest / 0.9;
    for j in 0..rows {
        for i in 0..cols {
            let (sx, sy, n, sq) = sums[(j * cols + i) as usize];
            if n == 0 {
                continue;
            }
            let (cx, cy) = (
                (f64::from(i) + 0.5) * cell_px,
                (f64::from(j) + 0.5) * cell_px,
            );
            if n >= 3 && (sq / n as f64).sqrt() > 2.0 * report.rms_px {
                let a = left.at(f64::from(i) * cell_px, f64::from(j) * cell_px);
                let b = left.at(f64::from(i + 1) * cell_px, f64::from(j + 1) * cell_px);
                imgproc::rectangle_points(
                    &mut left.mat,
                    a,
                    b,
                    Scalar::new(120.0, 120.0, 235.0, 0.0),
                    1,
                    imgproc::LINE_8,
                    0,
                )
                .map_err(cv("rectangle"))?;
            }
            let (mx, my) = (sx / n as f64, sy / n as f64);
            let a = left.at(cx, cy);
            let b = left.at(cx + mx / per_cell * cell_px, cy + my / per_cell * cell_px);
            imgproc::circle(
                &mut left.mat,
                a,
                1,
                Scalar::all(120.0),
                -1,
                imgproc::LINE_8,
                0,
            )
            .map_err(cv("circle"))?;
            imgproc::arrowed_line(
                &mut left.mat,
                a,
                b,
                Scalar::new(160.0, 80.0, 0.0, 0.0),
                1,
                imgproc::LINE_AA,
                0,
                0.3,
            )
            .map_err(cv("arrowedLine"))?;
        }
    }
    left.text(
        &format!("mean residual per cell; a cell-wide arrow = {per_cell:.3} px"),
        Point::new(8, 22),
        Scalar::all(0.0),
    )?;
    // The scatter panel: square, ±max(1.5 px, 99th percentile) across.
    let extent = norms
        .get((norms.len() * 99) / 100)
        .copied()
        .unwrap_or(1.0)
        .max(1.5);
    let mut right =
        Mat::new_rows_cols_with_default(h, h, opencv::core::CV_8UC3, Scalar::all(255.0))
            .map_err(cv("Mat::new"))?;
    let centre = f64::from(h) / 2.0;
    let px = (f64::from(h) / 2.0 - 10.0) / extent;
    let point = |x: f64, y: f64| {
        Point::new(
            (centre + x * px).round() as i32,
            (centre + y * px).round() as i32,
        )
    };
    for radius in [0.5, 1.0] {
        imgproc::circle(
            &mut right,
            point(0.0, 0.0),
            (radius * px).round() as i32,
            Scalar::all(150.0),
            1,
            imgproc::LINE_AA,
            0,
        )
        .map_err(cv("circle"))?;
    }
    imgproc::line(
        &mut right,
        point(-extent, 0.0),
        point(extent, 0.0),
        Scalar::all(200.0),
        1,
        imgproc::LINE_8,
        0,
    )
    .map_err(cv("line"))?;
    imgproc::line(
        &mut right,
        point(0.0, -extent),
        point(0.0, extent),
        Scalar::all(200.0),
        1,
        imgproc::LINE_8,
        0,
    )
    .map_err(cv("line"))?;
    for (_, r) in &report.residuals {
        imgproc::circle(
            &mut right,
            point(r.x, r.y),
            1,
            Scalar::new(160.0, 80.0, 0.0, 0.0),
            -1,
            imgproc::LINE_8,
            0,
        )
        .map_err(cv("circle"))?;
    }
    imgproc::put_text(
        &mut right,
        &format!(
            "dx, dy (px); circles 0.5 and 1 px; RMS {:.3}",
            report.rms_px
        ),
        Point::new(8, 22),
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.5,
        Scalar::all(0.0),
        1,
        imgproc::LINE_AA,
        false,
    )
    .map_err(cv("putText"))?;
    let mut both = Mat::default();
    let panels: Vector<Mat> = Vector::from_iter([left.mat, right]);
    opencv::core::hconcat(&panels, &mut both).map_err(cv("hconcat"))?;
    let mut buf = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &both, &mut buf, &Vector::new()).map_err(cv("imencode"))?;
    Ok(buf.to_vec())
}

/// Writes PNG bytes atomically.
pub fn save_png(path: &Path, bytes: &[u8]) -> Result<(), CalibrationError> {
    write_atomic(path, bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The printed board decodes with OpenCV's own detector and its DPI is in the file.
    #[test]
    fn printed_board_has_its_dpi_and_true_square_size() {
        let board = Board::charuco(5, 4, 0.02, 0.015, "DICT_4X4_50").unwrap();
        let (bytes, printed) = board_png(&board, 300.0, 0.01).unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(&bytes));
        let reader = decoder.read_info().unwrap();
        let dims = reader.info().pixel_dims.unwrap();
        assert_eq!(dims.unit, png::Unit::Meter);
        assert_eq!(dims.xppu, 11_811, "300 dpi = 11811 dots per metre");
        // 10 cm + 2 cm margin at 300 dpi.
        assert_eq!((printed.width_px, printed.height_px), (1417, 1181));
        assert!((printed.square_dots - 236.22).abs() < 0.01);
        let decode = |bytes: &[u8]| {
            opencv::imgcodecs::imdecode(
                &Vector::<u8>::from_slice(bytes),
                opencv::imgcodecs::IMREAD_GRAYSCALE,
            )
            .unwrap()
        };
        let img = decode(&bytes);
        // A chessboard print is found whole by OpenCV's chessboard detector.
        let (chess, _) = board_png(&Board::chessboard(5, 4, 0.02).unwrap(), 150.0, 0.01).unwrap();
        let mut corners = Mat::default();
        let found = opencv::calib3d::find_chessboard_corners(
            &decode(&chess),
            opencv::core::Size::new(4, 3),
            &mut corners,
            opencv::calib3d::CALIB_CB_ADAPTIVE_THRESH,
        )
        .unwrap();
        assert!(found, "OpenCV finds the 4×3 inner corners");
        let dict = opencv::aruco::get_predefined_dictionary(
            opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_4X4_50,
        )
        .unwrap();
        let mut ids = Mat::default();
        let mut marker_corners = Vector::<Mat>::new();
        let mut rejected = Vector::<Mat>::new();
        let params = opencv::aruco::DetectorParameters::create().unwrap();
        opencv::aruco::detect_markers(
            &img,
            &dict,
            &mut marker_corners,
            &mut ids,
            &params,
            &mut rejected,
        )
        .unwrap();
        assert_eq!(ids.total(), 10, "every marker decodes");
    }

    #[test]
    fn absurd_print_settings_are_refused() {
        let board = Board::chessboard(10, 7, 0.025).unwrap();
        assert!(
            board_png(&board, 10.0, 0.01)
                .unwrap_err()
                .to_string()
                .contains("--dpi")
        );
        assert!(board_png(&board, 300.0, -1.0).is_err());
    }
}
