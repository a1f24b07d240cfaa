//! A PNG of loss curves, drawn with `OpenCV` (`imgproc` lines and Hershey text, `imgcodecs`
//! PNG encoding): log-scaled y with grid lines at powers of ten, epochs along x with round
//! ticks, one coloured line per series and a legend.

use std::path::Path;

use opencv::core::{Mat, Point, Scalar, Vector};
use opencv::imgproc;

use crate::ModelError;

/// One curve: its legend label, colour and `(x, y)` points (only y > 0 is plotted: log scale).
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// RGB colour.
    pub colour: [u8; 3],
    /// Points.
    pub points: Vec<(f64, f64)>,
}

/// Width and height of the picture, pixels.
pub const LOSS_PNG_SIZE: (i32, i32) = (800, 450);

/// Plot-area margins: left, right, top, bottom, pixels.
const MARGINS: (f64, f64, f64, f64) = (70.0, 20.0, 20.0, 45.0);

fn bgr([r, g, b]: [u8; 3]) -> Scalar {
    Scalar::new(f64::from(b), f64::from(g), f64::from(r), 0.0)
}

/// Draws on a picture; every `OpenCV` error becomes [`ModelError::Png`] naming the file.
struct Painter<'a> {
    mat: Mat,
    path: &'a Path,
}

impl Painter<'_> {
    fn err(&self, e: &opencv::Error) -> ModelError {
        ModelError::Png {
            path: self.path.to_owned(),
            message: e.to_string(),
        }
    }

    fn line(
        &mut self,
        a: (f64, f64),
        b: (f64, f64),
        colour: Scalar,
        thickness: i32,
    ) -> Result<(), ModelError> {
        let p = |(x, y): (f64, f64)| Point::new(x.round() as i32, y.round() as i32);
        imgproc::line(
            &mut self.mat,
            p(a),
            p(b),
            colour,
            thickness,
            imgproc::LINE_AA,
            0,
        )
        .map_err(|e| self.err(&e))
    }

    fn dot(&mut self, at: (f64, f64), colour: Scalar) -> Result<(), ModelError> {
        let c = Point::new(at.0.round() as i32, at.1.round() as i32);
        imgproc::circle(&mut self.mat, c, 3, colour, -1, imgproc::LINE_AA, 0)
            .map_err(|e| self.err(&e))
    }

    /// Text with its baseline-left corner at `at` (`anchor_right`: its right end there).
    fn text(&mut self, s: &str, at: (f64, f64), anchor_right: bool) -> Result<(), ModelError> {
        let (font, scale, thickness) = (imgproc::FONT_HERSHEY_SIMPLEX, 0.45, 1);
        let mut x = at.0.round() as i32;
        if anchor_right {
            let mut baseline = 0;
            let size = imgproc::get_text_size(s, font, scale, thickness, &mut baseline)
                .map_err(|e| self.err(&e))?;
            x -= size.width;
        }
        imgproc::put_text(
            &mut self.mat,
            s,
            Point::new(x, at.1.round() as i32),
            font,
            scale,
            Scalar::all(0.0),
            thickness,
            imgproc::LINE_AA,
            false,
        )
        .map_err(|e| self.err(&e))
    }
}

/// A round tick spacing (1, 2 or 5 × 10^k) giving at most about `ticks` intervals up to `max`.
fn tick_step(max: f64, ticks: f64) -> f64 {
    let raw = (max / ticks).max(1.0);
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * p)
}

/// Draws the series into a PNG file ([`LOSS_PNG_SIZE`]; written to a temporary file, then
/// renamed).
pub fn write_loss_png(path: &Path, series: &[Series]) -> Result<(), ModelError> {
    let (w, h) = LOSS_PNG_SIZE;
    let (wf, hf) = (f64::from(w), f64::from(h));
    let (left, right, top, bottom) = MARGINS;
    let mut p = Painter {
        mat: Mat::default(),
        path,
    };
    p.mat = Mat::new_rows_cols_with_default(h, w, opencv::core::CV_8UC3, Scalar::all(255.0))
        .map_err(|e| p.err(&e))?;
    let valid = |s: &Series| -> Vec<(f64, f64)> {
        s.points
            .iter()
            .copied()
            .filter(|q| q.1 > 0.0 && q.1.is_finite() && q.0.is_finite())
            .collect()
    };
    let pts: Vec<(f64, f64)> = series.iter().flat_map(valid).collect();
    let x_max = pts.iter().map(|q| q.0).fold(1.0f64, f64::max);
    let lo = pts
        .iter()
        .map(|q| q.1.log10())
        .fold(f64::INFINITY, f64::min);
    let hi = pts
        .iter()
        .map(|q| q.1.log10())
        .fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    } else {
        (-1.0, 1.0)
    };
    let px = |x: f64| left + x / x_max * (wf - left - right);
    let py_log = |e: f64| top + (hi - e) / (hi - lo) * (hf - top - bottom);
    let (grey, black) = (Scalar::all(210.0), Scalar::all(0.0));

    // Grid and labels: powers of ten up the side, round epochs along the bottom.
    let mut e = lo;
    while e <= hi {
        let y = py_log(e);
        p.line((left, y), (wf - right, y), grey, 1)?;
        p.text(&format!("1e{e:.0}"), (left - 6.0, y + 5.0), true)?;
        e += 1.0;
    }
    let step = tick_step(x_max, 8.0);
    let mut x = 0.0;
    while x <= x_max + 1e-9 {
        p.line((px(x), top), (px(x), hf - bottom), grey, 1)?;
        let label = format!("{x:.0}");
        p.text(
            &label,
            (px(x) - 4.0 * label.len() as f64, hf - bottom + 16.0),
            false,
        )?;
        x += step;
    }
    p.text("epoch", (wf - right, hf - 6.0), true)?;
    p.line((left, top), (left, hf - bottom), black, 1)?;
    p.line((left, hf - bottom), (wf - right, hf - bottom), black, 1)?;

    for s in series {
        let colour = bgr(s.colour);
        let v = valid(s);
        for pair in v.windows(2) {
            p.line(
                (px(pair[0].0), py_log(pair[0].1.log10())),
                (px(pair[1].0), py_log(pair[1].1.log10())),
                colour,
                2,
            )?;
        }
        if let [only] = v.as_slice() {
            p.dot((px(only.0), py_log(only.1.log10())), colour)?;
        }
    }

    // Legend, top right: the series that have something to plot.
    for (k, s) in series.iter().filter(|s| !valid(s).is_empty()).enumerate() {
        let y = top + 18.0 + 18.0 * k as f64;
        let x1 = wf - right - 10.0;
        p.line(
            (x1 - 150.0, y - 4.0),
            (x1 - 125.0, y - 4.0),
            bgr(s.colour),
            2,
        )?;
        p.text(&s.label, (x1 - 118.0, y), false)?;
    }

    let mut bytes = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &p.mat, &mut bytes, &Vector::new())
        .map_err(|e| p.err(&e))?;
    crate::files::write_atomic(path, bytes.as_slice())
}

#[cfg(test)]
mod tests {
    use opencv::prelude::*;

    use super::*;

    #[test]
    fn tick_steps_are_round() {
        assert!((tick_step(100.0, 8.0) - 20.0).abs() < 1e-9);
        assert!((tick_step(30.0, 8.0) - 5.0).abs() < 1e-9);
        assert!((tick_step(3.0, 8.0) - 1.0).abs() < 1e-9);
        assert!((tick_step(1000.0, 8.0) - 200.0).abs() < 1e-9);
    }

    #[test]
    fn loss_png_is_written_and_decodes_at_its_size_with_the_curves_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("loss.png");
        let series = [
            Series {
                label: "training loss".into(),
                colour: [31, 119, 180],
                points: (1..20)
                    .map(|e| (f64::from(e), 10.0 / f64::from(e)))
                    .collect(),
            },
            Series {
                label: "validation loss".into(),
                colour: [255, 127, 14],
                points: vec![(1.0, 3.0)],
            },
        ];
        write_loss_png(&path, &series).unwrap();
        let png = std::fs::read(&path).unwrap();
        assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
        let img = opencv::imgcodecs::imdecode(
            &Vector::<u8>::from_slice(&png),
            opencv::imgcodecs::IMREAD_COLOR,
        )
        .unwrap();
        assert_eq!((img.cols(), img.rows()), LOSS_PNG_SIZE);
        // The blue curve is there: some pixel close to its colour (BGR 180, 119, 31).
        let mut blue = 0;
        for r in 0..img.rows() {
            for c in 0..img.cols() {
                let v = img.at_2d::<opencv::core::Vec3b>(r, c).unwrap();
                if (i32::from(v[0]) - 180).abs() < 20
                    && (i32::from(v[1]) - 119).abs() < 20
                    && (i32::from(v[2]) - 31).abs() < 20
                {
                    blue += 1;
                }
            }
        }
        assert!(blue > 100, "{blue} pixels of the training curve");
        // No temporary file is left beside it.
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
    }
}
