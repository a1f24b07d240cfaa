//! A PNG of loss curves: log-scaled y, one coloured line per series, grid lines at powers of
//! ten labelled with a 3×5 pixel font, epochs along x.

use std::path::Path;

use crate::ModelError;

/// One curve: its colour and `(x, y)` points (y > 0 is plotted on a log scale).
#[derive(Clone, Debug)]
pub struct Series {
    /// RGB colour.
    pub colour: [u8; 3],
    /// Points.
    pub points: Vec<(f64, f64)>,
}

/// 3×5 glyphs of the characters the labels use, rows top to bottom, bit 2 = left.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => [0; 5],
    }
}

struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = 3 * (y as usize * self.w + x as usize);
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
        let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
                self.set(x.round() as i64 + dx, y.round() as i64 + dy, c);
            }
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for (sx, sy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            self.set(x + 8 * k as i64 + 2 * col + sx, y + 2 * row as i64 + sy, c);
                        }
                    }
                }
            }
        }
    }
}

/// Draws the series into a PNG file (written to a temporary file, then renamed).
pub fn write_loss_png(path: &Path, series: &[Series]) -> Result<(), ModelError> {
    let (w, h) = (800usize, 450usize);
    let (left, right, top, bottom) = (70.0, 20.0, 20.0, 40.0);
    let mut canvas = Canvas {
        w,
        h,
        rgb: vec![255; 3 * w * h],
    };
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|p| p.1 > 0.0 && p.1.is_finite())
        .collect();
    let x_max = pts.iter().map(|p| p.0).fold(1.0f64, f64::max);
    let lo = pts
        .iter()
        .map(|p| p.1.log10())
        .fold(f64::INFINITY, f64::min);
    let hi = pts
        .iter()
        .map(|p| p.1.log10())
        .fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    } else {
        (-1.0, 1.0)
    };
    let px = |x: f64| left + x / x_max * (w as f64 - left - right);
    let py = |y: f64| top + (hi - y.log10()) / (hi - lo) * (h as f64 - top - bottom);
    let grey = [200, 200, 200];
    let black = [0, 0, 0];
    let mut e = lo;
    while e <= hi {
        let y = top + (hi - e) / (hi - lo) * (h as f64 - top - bottom);
        canvas.line((left, y), (w as f64 - right, y), grey);
        canvas.text(4, y as i64 - 5, &format!("1e{e:.0}"), black);
        e += 1.0;
    }
    canvas.line((left, top), (left, h as f64 - bottom), black);
    canvas.line(
        (left, h as f64 - bottom),
        (w as f64 - right, h as f64 - bottom),
        black,
    );
    canvas.text(left as i64 - 4, h as i64 - bottom as i64 + 8, "0", black);
    let label = format!("{x_max:.0}");
    canvas.text(
        w as i64 - right as i64 - 8 * label.len() as i64,
        h as i64 - bottom as i64 + 8,
        &label,
        black,
    );
    for s in series {
        let valid: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|p| p.1 > 0.0 && p.1.is_finite())
            .collect();
        for pair in valid.windows(2) {
            canvas.line(
                (px(pair[0].0), py(pair[0].1)),
                (px(pair[1].0), py(pair[1].1)),
                s.colour,
            );
        }
        if let [only] = valid.as_slice() {
            canvas.line(
                (px(only.0) - 2.0, py(only.1)),
                (px(only.0) + 2.0, py(only.1)),
                s.colour,
            );
        }
    }
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w as u32, h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let err = |e: png::EncodingError| ModelError::Png {
            path: path.to_owned(),
            message: e.to_string(),
        };
        let mut writer = enc.write_header().map_err(err)?;
        writer.write_image_data(&canvas.rgb).map_err(err)?;
    }
    crate::files::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_png_is_a_readable_picture() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("loss.png");
        let series = [
            Series {
                colour: [31, 119, 180],
                points: (1..20)
                    .map(|e| (f64::from(e), 10.0 / f64::from(e)))
                    .collect(),
            },
            Series {
                colour: [255, 127, 14],
                points: vec![(1.0, 3.0)],
            },
        ];
        write_loss_png(&path, &series).unwrap();
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let reader = decoder.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), (800, 450));
    }
}
