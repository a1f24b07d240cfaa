use nalgebra::{Matrix2, Matrix3, Point2, Point3, Unit, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::GeomError;

/// OpenCV's five-parameter Brown–Conrady lens distortion (`plumb_bob`).
///
/// For a normalised, undistorted point `(x, y)` (that is `X/Z, Y/Z`) with `r² = x² + y²`:
/// `x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²)` and
/// `y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BrownConrady {
    /// Radial coefficient of r².
    pub k1: f64,
    /// Radial coefficient of r⁴.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
    /// Radial coefficient of r⁶.
    pub k3: f64,
}

impl BrownConrady {
    /// No distortion.
    #[must_use]
    pub fn none() -> Self {
        Self::default()
    }

    /// The coefficients in OpenCV's order `[k1, k2, p1, p2, k3]`.
    #[must_use]
    pub fn to_array(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// From OpenCV's order `[k1, k2, p1, p2, k3]`; shorter slices leave the rest zero (OpenCV
    /// accepts 4 coefficients), longer ones must have zeros beyond the fifth.
    pub fn from_slice(d: &[f64]) -> Result<Self, GeomError> {
        if d.len() > 5 && d[5..].iter().any(|v| *v != 0.0) {
            return Err(GeomError::InvalidIntrinsics(format!(
                "{} distortion coefficients given; only the 5-parameter plumb_bob model is supported",
                d.len()
            )));
        }
        let get = |i: usize| d.get(i).copied().unwrap_or(0.0);
        let out = Self {
            k1: get(0),
            k2: get(1),
            p1: get(2),
            p2: get(3),
            k3: get(4),
        };
        if !out.to_array().iter().all(|v| v.is_finite()) {
            return Err(GeomError::InvalidIntrinsics(format!(
                "distortion coefficients {d:?} are not finite"
            )));
        }
        Ok(out)
    }

    /// Whether every coefficient is zero.
    #[must_use]
    pub fn is_zero(&self) -> bool {
        self.to_array().iter().all(|v| *v == 0.0)
    }

    /// Applies the distortion to a normalised undistorted point.
    #[must_use]
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`Self::distort`] with respect to the undistorted point.
    #[must_use]
    pub fn jacobian(&self, p: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d(radial)/d(r²)
        let dradial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        let dxd_dx = radial + x * dradial * 2.0 * x + 2.0 * self.p1 * y + self.p2 * 6.0 * x;
        let dxd_dy = x * dradial * 2.0 * y + 2.0 * self.p1 * x + self.p2 * 2.0 * y;
        let dyd_dx = y * dradial * 2.0 * x + self.p1 * 2.0 * x + 2.0 * self.p2 * y;
        let dyd_dy = radial + y * dradial * 2.0 * y + self.p1 * 6.0 * y + 2.0 * self.p2 * x;
        Matrix2::new(dxd_dx, dxd_dy, dyd_dx, dyd_dy)
    }

    /// Inverts [`Self::distort`]: the undistorted normalised point whose distortion is `pd`.
    ///
    /// Fixed-point iteration as OpenCV's `undistortPoints` does, then Newton steps so the result
    /// is exact to ~1e-12 wherever the model is invertible. Returns `None` where it does not
    /// converge (far outside the calibrated field of view).
    #[must_use]
    pub fn undistort(&self, pd: Vector2<f64>) -> Option<Vector2<f64>> {
        if self.is_zero() {
            return Some(pd);
        }
        let mut p = pd;
        for _ in 0..8 {
            let residual = self.distort(p) - p;
            p = pd - residual;
        }
        for _ in 0..20 {
            let err = self.distort(p) - pd;
            if err.norm() < 1e-14 {
                return Some(p);
            }
            let step = self.jacobian(p).try_inverse()? * err;
            p -= step;
        }
        ((self.distort(p) - pd).norm() < 1e-9).then_some(p)
    }
}

/// A pinhole camera with Brown–Conrady distortion, as OpenCV calibrates it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraIntrinsics {
    /// Image width in pixels.
    pub width_px: u32,
    /// Image height in pixels.
    pub height_px: u32,
    /// Focal length along x, in pixels.
    pub fx: f64,
    /// Focal length along y, in pixels.
    pub fy: f64,
    /// Principal point x, in pixels (pixel centres at integers).
    pub cx: f64,
    /// Principal point y, in pixels.
    pub cy: f64,
    /// Lens distortion.
    pub distortion: BrownConrady,
}

impl CameraIntrinsics {
    /// Builds and validates a camera model.
    pub fn new(
        width_px: u32,
        height_px: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        distortion: BrownConrady,
    ) -> Result<Self, GeomError> {
        let out = Self {
            width_px,
            height_px,
            fx,
            fy,
            cx,
            cy,
            distortion,
        };
        out.validate()?;
        Ok(out)
    }

    /// A pinhole camera with the given horizontal field of view and the principal point in the
    /// image centre, no distortion.
    pub fn from_hfov(width_px: u32, height_px: u32, hfov_rad: f64) -> Result<Self, GeomError> {
        let f = f64::from(width_px) / 2.0 / (hfov_rad / 2.0).tan();
        Self::new(
            width_px,
            height_px,
            f,
            f,
            (f64::from(width_px) - 1.0) / 2.0,
            (f64::from(height_px) - 1.0) / 2.0,
            BrownConrady::none(),
        )
    }

    /// Checks that the parameters describe a usable camera.
    pub fn validate(&self) -> Result<(), GeomError> {
        let bad = |what: String| Err(GeomError::InvalidIntrinsics(what));
        if self.width_px == 0 || self.height_px == 0 {
            return bad(format!(
                "image size {}x{} is empty",
                self.width_px, self.height_px
            ));
        }
        if self.width_px > 16384 || self.height_px > 16384 {
            return bad(format!(
                "image size {}x{} is larger than 16384 pixels",
                self.width_px, self.height_px
            ));
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} = {v} must be a positive number of pixels"));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return bad(format!("{name} = {v} is not finite"));
            }
        }
        if !self.distortion.to_array().iter().all(|v| v.is_finite()) {
            return bad(format!("distortion {:?} is not finite", self.distortion));
        }
        Ok(())
    }

    /// The 3×3 camera matrix `K`.
    #[must_use]
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx, 0.0, self.cx, //
            0.0, self.fy, self.cy, //
            0.0, 0.0, 1.0,
        )
    }

    /// Image size as `(width, height)`.
    #[must_use]
    pub fn size(&self) -> (u32, u32) {
        (self.width_px, self.height_px)
    }

    /// Projects a point in the camera frame to a pixel, through the distortion. `None` for
    /// points at or behind the camera plane.
    #[must_use]
    pub fn project(&self, p_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if p_in_camera.z <= 1e-9 {
            return None;
        }
        let n = Vector2::new(p_in_camera.x / p_in_camera.z, p_in_camera.y / p_in_camera.z);
        Some(self.normalized_to_pixel(n))
    }

    /// Distorts a normalised undistorted point and maps it to pixels.
    #[must_use]
    pub fn normalized_to_pixel(&self, n: Vector2<f64>) -> Point2<f64> {
        let d = self.distortion.distort(n);
        Point2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy)
    }

    /// The normalised undistorted coordinates `(X/Z, Y/Z)` of the ray through a pixel.
    #[must_use]
    pub fn pixel_to_normalized(&self, pixel: &Point2<f64>) -> Option<Vector2<f64>> {
        let d = Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy);
        self.distortion.undistort(d)
    }

    /// The unit ray (camera frame) through a pixel.
    #[must_use]
    pub fn ray(&self, pixel: &Point2<f64>) -> Option<Unit<Vector3<f64>>> {
        self.pixel_to_normalized(pixel)
            .map(|n| Unit::new_normalize(Vector3::new(n.x, n.y, 1.0)))
    }

    /// Back-projects a pixel with a known depth `z_m` (distance along the optical axis) to a point
    /// in the camera frame.
    #[must_use]
    pub fn backproject(&self, pixel: &Point2<f64>, z_m: f64) -> Option<Point3<f64>> {
        self.pixel_to_normalized(pixel)
            .map(|n| Point3::new(n.x * z_m, n.y * z_m, z_m))
    }

    /// Whether a pixel position lies inside the image (pixel centres from 0 to size − 1, with
    /// half a pixel of border).
    #[must_use]
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= -0.5
            && pixel.y >= -0.5
            && pixel.x < f64::from(self.width_px) - 0.5
            && pixel.y < f64::from(self.height_px) - 0.5
    }

    /// The same camera at another resolution (focal lengths and principal point scaled; the
    /// distortion, which acts on normalised coordinates, unchanged).
    pub fn resized(&self, width_px: u32, height_px: u32) -> Result<Self, GeomError> {
        let sx = f64::from(width_px) / f64::from(self.width_px);
        let sy = f64::from(height_px) / f64::from(self.height_px);
        Self::new(
            width_px,
            height_px,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.distortion,
        )
    }

    /// Horizontal field of view of the undistorted pinhole, in radians.
    #[must_use]
    pub fn hfov_rad(&self) -> f64 {
        2.0 * (f64::from(self.width_px) / 2.0 / self.fx).atan()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn lab_camera() -> CameraIntrinsics {
        CameraIntrinsics::new(
            1280,
            720,
            910.0,
            908.5,
            641.2,
            362.7,
            BrownConrady {
                k1: 0.11,
                k2: -0.23,
                p1: 0.0007,
                p2: -0.0004,
                k3: 0.09,
            },
        )
        .unwrap()
    }

    #[test]
    fn undistort_inverts_distort_over_the_image() {
        let cam = lab_camera();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..2000 {
            let px = Point2::new(rng.random_range(0.0..1280.0), rng.random_range(0.0..720.0));
            let n = cam.pixel_to_normalized(&px).unwrap();
            let back = cam.normalized_to_pixel(n);
            assert!((back - px).norm() < 1e-8, "{px:?} -> {back:?}");
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = lab_camera().distortion;
        let p = Vector2::new(0.31, -0.22);
        let j = d.jacobian(p);
        let h = 1e-7;
        for c in 0..2 {
            let mut dp = Vector2::zeros();
            dp[c] = h;
            let num = (d.distort(p + dp) - d.distort(p - dp)) / (2.0 * h);
            assert!(
                (num - j.column(c)).norm() < 1e-6,
                "column {c}: {num} vs {}",
                j.column(c)
            );
        }
    }

    /// Our projection must agree with OpenCV's `projectPoints`: the annotator and calibration use
    /// OpenCV, the renderer uses this model.
    #[test]
    fn projection_matches_opencv_project_points() {
        use opencv::core::{Mat, Point3d, Vector};
        let cam = lab_camera();
        let pts = [
            Point3::new(0.1, -0.2, 1.3),
            Point3::new(-0.5, 0.3, 1.1),
            Point3::new(0.6, 0.35, 1.0),
            Point3::new(0.0, 0.0, 2.0),
        ];
        let object: Vector<Point3d> = pts.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
        let k = Mat::from_slice_2d(&[
            [cam.fx, 0.0, cam.cx],
            [0.0, cam.fy, cam.cy],
            [0.0, 0.0, 1.0],
        ])
        .unwrap();
        let coefficients = cam.distortion.to_array();
        let dist = Mat::from_slice(&coefficients).unwrap();
        let zero = Mat::from_slice(&[0.0f64, 0.0, 0.0]).unwrap();
        let mut image: Vector<opencv::core::Point2d> = Vector::new();
        opencv::calib3d::project_points_def(&object, &zero, &zero, &k, &dist, &mut image).unwrap();
        for (p, cv) in pts.iter().zip(image.iter()) {
            let ours = cam.project(p).unwrap();
            assert!(
                (ours.x - cv.x).abs() < 1e-9 && (ours.y - cv.y).abs() < 1e-9,
                "{ours:?} vs {cv:?}"
            );
        }
    }

    #[test]
    fn invalid_intrinsics_are_rejected_with_the_field_name() {
        let err = CameraIntrinsics::new(640, 480, -1.0, 500.0, 320.0, 240.0, BrownConrady::none())
            .unwrap_err();
        assert!(err.to_string().contains("fx"), "{err}");
        let err = CameraIntrinsics::new(0, 480, 500.0, 500.0, 320.0, 240.0, BrownConrady::none())
            .unwrap_err();
        assert!(err.to_string().contains("empty"), "{err}");
    }

    #[test]
    fn resize_keeps_rays() {
        let cam = lab_camera();
        let half = cam.resized(640, 360).unwrap();
        let p = Point3::new(0.2, 0.1, 1.5);
        let a = cam.project(&p).unwrap();
        let b = half.project(&p).unwrap();
        assert!(((a.x + 0.5) / 2.0 - 0.5 - b.x).abs() < 1e-9);
        assert!(((a.y + 0.5) / 2.0 - 0.5 - b.y).abs() < 1e-9);
    }
}
