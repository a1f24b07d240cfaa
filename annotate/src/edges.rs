//! Sub-pixel marker corners from the square's edges.
//!
//! `OpenCV`'s `ArUco` corners (4.6: `CORNER_REFINE_SUBPIX`, i.e. `cornerSubPix` on an L-shaped
//! corner) are pulled towards the inside of a blurred dark square by 0.2–0.8 px, by an amount
//! that depends on the blur, the exposure and the marker's size. On a 30 px marker that is a
//! 1–3 % depth error and, since it differs from corner to corner, degrees of tilt. `OpenCV` 4.6
//! offers no unbiased alternative (`CORNER_REFINE_CONTOUR` fits lines to thresholded contour
//! pixels), so the corners are re-measured here from the four edges, which carry far more
//! pixels than the corners:
//!
//! 1. the image is taken back to linear light through the camera's response (sRGB by default),
//!    where a blurred step edge crosses the middle of its two levels exactly at the edge for
//!    any symmetric blur;
//! 2. along every edge (its middle 70 %), intensity profiles across the edge are sampled
//!    (bilinear, 0.25 px steps, reaching at most 0.8 of a marker module inwards — measured
//!    across the edge, so foreshortened markers are handled — so the black border alone is
//!    seen); each profile's edge position is its first moment
//!    `t₀ = e − ∫ (v − D)/(B − D) dt` with `D`, `B` the dark and bright ends — unbiased for any
//!    symmetric blur and far less noisy than a threshold crossing;
//! 3. the edge points are undistorted through the lens model and a line is fitted to each edge
//!    (total least squares, one outlier pass); corners are the lines' intersections, distorted
//!    back into the image;
//! 4. the window is re-centred on the refined edges and the measurement repeated once.
//!
//! A marker whose edges cannot all be measured (too little contrast, too few profiles, edge
//! points scattered by more than 0.25 px RMS about their line, a corner that would move by
//! more than 1.5 px or a tenth of the side) keeps `OpenCV`'s corners.

use nalgebra::{Matrix2, Point2, Vector2};
use pokenet_geom::CameraIntrinsics;
use serde::{Deserialize, Serialize};

/// The camera's transfer function from linear light to the 8-bit values it delivers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraResponse {
    /// The sRGB curve, as consumer colour cameras deliver their images.
    #[default]
    Srgb,
    /// Values proportional to light (raw or linear machine-vision output).
    Linear,
}

/// Largest RMS scatter of an edge's points about its fitted line, pixels.
const MAX_EDGE_RMS_PX: f64 = 0.25;

/// Re-measures marker corners from their edges (see the module documentation).
#[derive(Debug, Clone)]
pub(crate) struct EdgeRefiner {
    /// 8-bit value → linear light in 0..1.
    linear: [f32; 256],
    /// Modules across a marker: its bits plus the black border on both sides.
    modules: f64,
}

/// A grey image borrowed for sampling.
#[derive(Clone, Copy)]
pub(crate) struct Grey<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
}

impl Grey<'_> {
    /// Bilinear sample at `(x, y)` (pixel centres at integers), through `linear`; `None` outside.
    fn sample(&self, linear: &[f32; 256], x: f64, y: f64) -> Option<f32> {
        if !(x >= 0.0 && y >= 0.0) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return None;
        }
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let at = |xx: usize, yy: usize| linear[usize::from(self.data[yy * self.width + xx])];
        let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
        let bottom = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }
}

/// A fitted edge line: a point on it and its unit direction, in the fitting coordinates.
#[derive(Debug, Clone, Copy)]
struct Line {
    point: Vector2<f64>,
    direction: Vector2<f64>,
}

impl Line {
    fn intersect(&self, other: &Self) -> Option<Vector2<f64>> {
        // point + s·direction = other.point + t·other.direction
        let m = Matrix2::from_columns(&[self.direction, -other.direction]);
        let st = m.try_inverse()? * (other.point - self.point);
        Some(self.point + self.direction * st.x)
    }
}

/// A quad's width across its edge `k` (from corner `k` to `k + 1`, `normal` its unit normal
/// either way): the distance from the edge to the opposite edge's midpoint, which
/// foreshortening makes shorter than the edge's length.
pub(crate) fn width_across_edge(
    corners_px: &[Point2<f64>; 4],
    k: usize,
    normal: &Vector2<f64>,
) -> f64 {
    let opposite = (corners_px[(k + 2) % 4].coords + corners_px[(k + 3) % 4].coords) / 2.0;
    (opposite - corners_px[k].coords).dot(normal).abs()
}

/// Total-least-squares line through `points`, with one pass that drops points over 3 robust
/// standard deviations away; with the RMS distance of the points it kept.
fn fit_line(points: &[Vector2<f64>]) -> Option<(Line, f64)> {
    let fit = |pts: &[Vector2<f64>]| -> Option<Line> {
        if pts.len() < 4 {
            return None;
        }
        let mean = pts.iter().sum::<Vector2<f64>>() / pts.len() as f64;
        let mut scatter = Matrix2::zeros();
        for p in pts {
            let d = p - mean;
            scatter += d * d.transpose();
        }
        let eigen = scatter.symmetric_eigen();
        let k = if eigen.eigenvalues[0] > eigen.eigenvalues[1] {
            0
        } else {
            1
        };
        let direction = eigen.eigenvectors.column(k).into_owned();
        Some(Line {
            point: mean,
            direction,
        })
    };
    let line = fit(points)?;
    let normal = Vector2::new(-line.direction.y, line.direction.x);
    let mut distances: Vec<f64> = points
        .iter()
        .map(|p| (p - line.point).dot(&normal).abs())
        .collect();
    let mut sorted = distances.clone();
    sorted.sort_by(f64::total_cmp);
    let mad = sorted[sorted.len() / 2];
    let limit = (3.0 * 1.4826 * mad).max(1e-12);
    let kept: Vec<Vector2<f64>> = points
        .iter()
        .zip(distances.iter_mut())
        .filter(|(_, d)| **d <= limit)
        .map(|(p, _)| *p)
        .collect();
    let line = if kept.len() == points.len() {
        line
    } else {
        fit(&kept)?
    };
    let normal = Vector2::new(-line.direction.y, line.direction.x);
    let rms = (kept
        .iter()
        .map(|p| (p - line.point).dot(&normal).powi(2))
        .sum::<f64>()
        / kept.len() as f64)
        .sqrt();
    Some((line, rms))
}

impl EdgeRefiner {
    /// A refiner for markers of `marker_bits` bits a side, seen through `response`.
    pub(crate) fn new(response: CameraResponse, marker_bits: u32) -> Self {
        let mut linear = [0f32; 256];
        for (v, out) in linear.iter_mut().enumerate() {
            let s = v as f64 / 255.0;
            *out = match response {
                CameraResponse::Linear => s,
                CameraResponse::Srgb if s <= 0.040_45 => s / 12.92,
                CameraResponse::Srgb => ((s + 0.055) / 1.055).powf(2.4),
            } as f32;
        }
        Self {
            linear,
            modules: f64::from(marker_bits + 2),
        }
    }

    /// The refined corners of a marker detected at `corners_px` (`OpenCV`'s order), or `None`
    /// where its edges cannot all be measured. `intrinsics` (when given) undistorts the edge
    /// points before the lines are fitted.
    pub(crate) fn refine(
        &self,
        image: Grey<'_>,
        corners_px: &[Point2<f64>; 4],
        intrinsics: Option<&CameraIntrinsics>,
    ) -> Option<[Point2<f64>; 4]> {
        let mut current = *corners_px;
        for _ in 0..2 {
            current = self.refine_once(image, &current, intrinsics)?;
        }
        let side = (0..4)
            .map(|k| (corners_px[k] - corners_px[(k + 1) % 4]).norm())
            .fold(f64::INFINITY, f64::min);
        let limit = (0.1 * side).max(1.5);
        current
            .iter()
            .zip(corners_px)
            .all(|(a, b)| (a - b).norm() <= limit)
            .then_some(current)
    }

    fn refine_once(
        &self,
        image: Grey<'_>,
        corners_px: &[Point2<f64>; 4],
        intrinsics: Option<&CameraIntrinsics>,
    ) -> Option<[Point2<f64>; 4]> {
        const STEP_PX: f64 = 0.25;
        let to_fit = |p: Point2<f64>| -> Option<Vector2<f64>> {
            match intrinsics {
                Some(k) => k.pixel_to_normalized(&p),
                None => Some(p.coords),
            }
        };
        let px_per_unit = intrinsics.map_or(1.0, |k| k.fx);
        let centre = corners_px.iter().map(|p| p.coords).sum::<Vector2<f64>>() / 4.0;
        let mut lines = [None; 4];
        for (k, line) in lines.iter_mut().enumerate() {
            let a = corners_px[k];
            let b = corners_px[(k + 1) % 4];
            let length = (b - a).norm();
            if length < 4.0 {
                return None;
            }
            let along = (b - a) / length;
            let mut normal = Vector2::new(-along.y, along.x);
            if normal.dot(&(a.coords - centre)) < 0.0 {
                normal = -normal;
            }
            // Reach: most of one module inwards (the black border), as far outwards. A module's
            // depth across this edge is the quad's width across it (the distance to the
            // opposite edge's midpoint), which foreshortening makes shorter than its length.
            let width = width_across_edge(corners_px, k, &normal);
            let reach = (0.8 * width / self.modules).clamp(1.0, 4.0);
            let steps = (reach / STEP_PX).floor() as i32;
            let reach = f64::from(steps) * STEP_PX;
            let ends = ((1.0 / STEP_PX) as i32).min(steps);
            let count = ((0.7 * length).floor() as usize).clamp(4, 48);
            let mut points = Vec::with_capacity(count);
            let mut profile = Vec::with_capacity(2 * steps as usize + 1);
            for i in 0..count {
                let s = length * (0.15 + 0.7 * (i as f64 + 0.5) / count as f64);
                let base = a + along * s;
                profile.clear();
                for j in -steps..=steps {
                    let p = base + normal * (f64::from(j) * STEP_PX);
                    match image.sample(&self.linear, p.x, p.y) {
                        Some(v) => profile.push(f64::from(v)),
                        None => break,
                    }
                }
                if profile.len() != 2 * steps as usize + 1 {
                    continue;
                }
                let ends = ends as usize;
                let dark = profile[..ends].iter().sum::<f64>() / ends as f64;
                let bright = profile[profile.len() - ends..].iter().sum::<f64>() / ends as f64;
                // Too little contrast (shadow, glare, an occluding hand): no measurement.
                if bright - dark < 0.05 || bright - dark < 0.25 * bright {
                    continue;
                }
                // First moment: ∫ (v − D)/(B − D) dt over [−reach, reach] = reach − t₀.
                let mut integral = 0.0;
                for w in profile.windows(2) {
                    integral += 0.5 * (w[0] + w[1] - 2.0 * dark) / (bright - dark) * STEP_PX;
                }
                let t0 = reach - integral;
                if t0.abs() > reach {
                    continue;
                }
                if let Some(q) = to_fit(base + normal * t0) {
                    points.push(q);
                }
            }
            if points.len() * 2 < count {
                return None;
            }
            let (fitted, rms) = fit_line(&points)?;
            // Edge points scattered about their line (a dim, noisy or partly hidden edge):
            // the measurement is no better than the detector's.
            if rms * px_per_unit > MAX_EDGE_RMS_PX {
                return None;
            }
            *line = Some(fitted);
        }
        let mut out = [Point2::origin(); 4];
        for (k, corner) in out.iter_mut().enumerate() {
            let previous = lines[(k + 3) % 4]?;
            let next = lines[k]?;
            let q = previous.intersect(&next)?;
            *corner = match intrinsics {
                Some(intrinsics) => intrinsics.normalized_to_pixel(q),
                None => Point2::from(q),
            };
            if !(corner.x.is_finite() && corner.y.is_finite()) {
                return None;
            }
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A dark square of `side_px` centred at `centre`, rendered in linear light with box
    /// supersampling and a Gaussian blur, then sRGB-encoded.
    fn square_image(
        width: usize,
        height: usize,
        corners: &[Point2<f64>; 4],
        blur_px: f64,
    ) -> Vec<u8> {
        // Point-in-convex-quad test, supersampled 8×8.
        let inside = |x: f64, y: f64| -> bool {
            (0..4).all(|k| {
                let a = corners[k];
                let b = corners[(k + 1) % 4];
                let cross = (b.x - a.x) * (y - a.y) - (b.y - a.y) * (x - a.x);
                cross >= 0.0
            })
        };
        let mut linear = vec![0f64; width * height];
        for y in 0..height {
            for x in 0..width {
                let mut dark = 0;
                for sy in 0..8 {
                    for sx in 0..8 {
                        let px = x as f64 - 0.5 + (f64::from(sx) + 0.5) / 8.0;
                        let py = y as f64 - 0.5 + (f64::from(sy) + 0.5) / 8.0;
                        dark += usize::from(inside(px, py));
                    }
                }
                let f = dark as f64 / 64.0;
                linear[y * width + x] = 0.8 * (1.0 - f) + 0.04 * f;
            }
        }
        // Separable Gaussian blur.
        let radius = (3.0 * blur_px).ceil() as i64;
        let kernel: Vec<f64> = (-radius..=radius)
            .map(|i| (-(i as f64).powi(2) / (2.0 * blur_px * blur_px)).exp())
            .collect();
        let norm: f64 = kernel.iter().sum();
        let blur = |src: &[f64], horizontal: bool| -> Vec<f64> {
            let mut out = vec![0.0; src.len()];
            for y in 0..height as i64 {
                for x in 0..width as i64 {
                    let mut acc = 0.0;
                    for (i, w) in kernel.iter().enumerate() {
                        let d = i as i64 - radius;
                        let (xx, yy) = if horizontal { (x + d, y) } else { (x, y + d) };
                        let xx = xx.clamp(0, width as i64 - 1) as usize;
                        let yy = yy.clamp(0, height as i64 - 1) as usize;
                        acc += w * src[yy * width + xx];
                    }
                    out[y as usize * width + x as usize] = acc / norm;
                }
            }
            out
        };
        let blurred = blur(&blur(&linear, true), false);
        blurred
            .iter()
            .map(|v| {
                let s = if *v <= 0.003_130_8 {
                    12.92 * v
                } else {
                    1.055 * v.powf(1.0 / 2.4) - 0.055
                };
                (s * 255.0).round().clamp(0.0, 255.0) as u8
            })
            .collect()
    }

    #[test]
    fn edge_corners_of_a_blurred_srgb_square_are_unbiased() {
        // A tilted quad (a marker seen obliquely), clockwise in image coordinates as OpenCV
        // orders them: top-left, top-right, bottom-right, bottom-left.
        let truth = [
            Point2::new(20.3, 18.7),
            Point2::new(52.6, 21.2),
            Point2::new(50.1, 50.9),
            Point2::new(18.4, 47.3),
        ];
        for blur in [0.5, 1.0] {
            let data = square_image(72, 72, &truth, blur);
            let image = Grey {
                data: &data,
                width: 72,
                height: 72,
            };
            // Start from corners pulled 0.6 px inwards, as OpenCV's are.
            let centre = truth.iter().map(|p| p.coords).sum::<Vector2<f64>>() / 4.0;
            let start = truth.map(|p| p + (centre - p.coords).normalize() * 0.6);
            let refiner = EdgeRefiner::new(CameraResponse::Srgb, 4);
            let refined = refiner.refine(image, &start, None).expect("refined");
            for (r, t) in refined.iter().zip(&truth) {
                assert!((r - t).norm() < 0.05, "blur {blur}: {r} vs {t}");
            }
            // Treating the sRGB image as linear moves the edges outwards (the bright side).
            let naive = EdgeRefiner::new(CameraResponse::Linear, 4)
                .refine(image, &start, None)
                .expect("refined");
            let error: f64 = naive.iter().zip(&truth).map(|(r, t)| (r - t).norm()).sum();
            assert!(error / 4.0 > 0.1, "blur {blur}: {error}");
        }
    }

    #[test]
    fn a_marker_without_contrast_keeps_its_corners() {
        let data = vec![128u8; 64 * 64];
        let image = Grey {
            data: &data,
            width: 64,
            height: 64,
        };
        let corners = [
            Point2::new(20.0, 20.0),
            Point2::new(40.0, 20.0),
            Point2::new(40.0, 40.0),
            Point2::new(20.0, 40.0),
        ];
        let refiner = EdgeRefiner::new(CameraResponse::Srgb, 4);
        assert!(refiner.refine(image, &corners, None).is_none());
    }

    #[test]
    fn lines_through_exact_points_intersect_at_the_corner() {
        let (a, rms) =
            fit_line(&[0.0, 1.0, 2.0, 3.0, 4.0].map(|x| Vector2::new(x, 0.5 * x + 1.0))).unwrap();
        assert!(rms < 1e-12);
        let (b, _) = fit_line(&[0.0, 1.0, 2.0, 3.0, 4.0].map(|y| Vector2::new(2.0, y))).unwrap();
        let q = a.intersect(&b).unwrap();
        assert!((q - Vector2::new(2.0, 2.0)).norm() < 1e-12, "{q}");
    }
}
