//! The virtual rig: two consumer RGB-D cameras, one of which also records depth, placed around
//! the object like a lab would place them.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use pokenet_geom::frame::{Camera, Rig as RigFrame, World};
use pokenet_geom::{BrownConrady, CameraIntrinsics, Rig, RigCamera, StreamKind, Transform};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::render::CameraRenderer;

/// Names of the rig's streams.
pub const COLOR0: &str = "cam0";
/// The depth stream of camera 0's device.
pub const DEPTH0: &str = "cam0_depth";
/// The second colour camera.
pub const COLOR1: &str = "cam1";

/// Ranges the rig is drawn from. Every figure is configurable.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigConfig {
    /// Rig id written to the session metadata.
    pub rig_id: String,
    /// Colour image size `[width, height]`.
    pub color_size: [u32; 2],
    /// Depth image size.
    pub depth_size: [u32; 2],
    /// Nominal horizontal field of view of the colour cameras, degrees.
    pub color_hfov_deg: f64,
    /// Nominal horizontal field of view of the depth camera, degrees.
    pub depth_hfov_deg: f64,
    /// Relative spread of focal lengths around nominal.
    pub focal_spread: f64,
    /// Spread of the principal point around the image centre, pixels.
    pub principal_spread_px: f64,
    /// Range of k1.
    pub k1: [f64; 2],
    /// Range of k2.
    pub k2: [f64; 2],
    /// Largest |p1|, |p2|.
    pub tangential: f64,
    /// Range of k3.
    pub k3: [f64; 2],
    /// Whether the depth camera has lens distortion too (consumer depth is usually rectified).
    pub depth_distortion: bool,
    /// Horizontal distance of each camera from the object centre, metres.
    pub distance_m: [f64; 2],
    /// Camera height above the floor, metres.
    pub height_m: [f64; 2],
    /// Azimuth of camera 0 from the object's front normal, degrees.
    pub azimuth_deg: [f64; 2],
    /// Azimuth between the two cameras, degrees.
    pub separation_deg: [f64; 2],
    /// Offset of the depth camera from its colour camera along x, metres.
    pub depth_offset_m: f64,
    /// Whether `color_size` etc. are used exactly (no random spread): for tests.
    pub exact: bool,
}

impl Default for RigConfig {
    fn default() -> Self {
        Self {
            rig_id: "virtual-lab-rig".into(),
            color_size: [1280, 720],
            depth_size: [848, 480],
            color_hfov_deg: 69.4,
            depth_hfov_deg: 87.0,
            focal_spread: 0.03,
            principal_spread_px: 8.0,
            k1: [-0.06, 0.12],
            k2: [-0.2, 0.1],
            tangential: 0.0015,
            k3: [-0.03, 0.03],
            depth_distortion: false,
            distance_m: [1.0, 2.0],
            height_m: [0.9, 1.6],
            azimuth_deg: [-35.0, 35.0],
            separation_deg: [30.0, 70.0],
            depth_offset_m: 0.015,
            exact: false,
        }
    }
}

impl RigConfig {
    /// Checks the ranges make sense; errors name the field.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad =
            |field: &str, why: String| Err(SimError::InvalidConfig(format!("rig.{field}: {why}")));
        for (field, [w, h]) in [
            ("color_size", self.color_size),
            ("depth_size", self.depth_size),
        ] {
            if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
                return bad(
                    field,
                    format!("{w}x{h} is not a usable image size (16 to 8192 pixels)"),
                );
            }
        }
        for (field, v) in [
            ("color_hfov_deg", self.color_hfov_deg),
            ("depth_hfov_deg", self.depth_hfov_deg),
        ] {
            if !(10.0..=150.0).contains(&v) {
                return bad(field, format!("{v}° is outside 10° to 150°"));
            }
        }
        for (field, r) in [
            ("distance_m", self.distance_m),
            ("height_m", self.height_m),
            ("azimuth_deg", self.azimuth_deg),
            ("separation_deg", self.separation_deg),
            ("k1", self.k1),
            ("k2", self.k2),
            ("k3", self.k3),
        ] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] <= r[1]) {
                return bad(field, format!("[{}, {}] is not a range", r[0], r[1]));
            }
        }
        if self.distance_m[0] < 0.3 || self.distance_m[1] > 10.0 {
            return bad(
                "distance_m",
                "cameras must stand 0.3 to 10 m from the object".into(),
            );
        }
        if self.height_m[0] < 0.1 || self.height_m[1] > 4.0 {
            return bad(
                "height_m",
                "cameras must be 0.1 to 4 m above the floor".into(),
            );
        }
        Ok(())
    }
}

/// The rig of a virtual take, with its place in the world.
#[derive(Debug, Clone)]
pub struct SimRig {
    /// The true calibration (what a perfect calibration would find).
    pub rig: Rig,
    /// Camera 0 (the rig frame) in the world.
    pub world_from_rig: Transform<World, RigFrame>,
}

impl SimRig {
    /// `world_from_camera` of a stream.
    pub fn world_from_camera(&self, name: &str) -> Result<Transform<World, Camera>, SimError> {
        let cam = self
            .rig
            .camera(name)
            .map_err(|e| SimError::InvalidConfig(e.to_string()))?;
        Ok(self.world_from_rig * cam.camera_from_rig.inverse())
    }
}

fn range(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

fn intrinsics(
    config: &RigConfig,
    size: [u32; 2],
    hfov_deg: f64,
    distorted: bool,
    rng: &mut ChaCha8Rng,
) -> Result<CameraIntrinsics, SimError> {
    let nominal = CameraIntrinsics::from_hfov(size[0], size[1], hfov_deg.to_radians())
        .map_err(|e| SimError::InvalidConfig(format!("rig: {e}")))?;
    if config.exact {
        return Ok(nominal);
    }
    for _ in 0..50 {
        let fx = nominal.fx * (1.0 + rng.random_range(-config.focal_spread..=config.focal_spread));
        let fy = fx * (1.0 + rng.random_range(-0.002..=0.002));
        let spread = config.principal_spread_px;
        let cx = nominal.cx + rng.random_range(-spread..=spread);
        let cy = nominal.cy + rng.random_range(-spread..=spread) * 0.75;
        let distortion = if distorted {
            BrownConrady {
                k1: range(rng, config.k1),
                k2: range(rng, config.k2),
                p1: rng.random_range(-config.tangential..=config.tangential),
                p2: rng.random_range(-config.tangential..=config.tangential),
                k3: range(rng, config.k3),
            }
        } else {
            BrownConrady::none()
        };
        let k = CameraIntrinsics::new(size[0], size[1], fx, fy, cx, cy, distortion)
            .map_err(|e| SimError::InvalidConfig(format!("rig: {e}")))?;
        // A lens model that folds over inside the image is not a lens; draw again.
        if CameraRenderer::new(&k).is_ok() {
            return Ok(k);
        }
    }
    Err(SimError::InvalidConfig(
        "rig: no invertible lens distortion found in the configured k1/k2/k3 ranges".into(),
    ))
}

/// `world_from_camera` of a camera at `eye` looking at `target` (OpenCV axes), rolled by
/// `roll_rad` about its optical axis.
#[must_use]
pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, roll_rad: f64) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let mut x = z.cross(&Vector3::z());
    if x.norm() < 1e-6 {
        x = Vector3::x();
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let (s, c) = roll_rad.sin_cos();
    let xr = x * c + y * s;
    let yr = -x * s + y * c;
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[xr, yr, z]));
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Draws a rig around an object centred at `center` with bounding radius `radius_m`, whose front
/// faces `front` (world, horizontal unit vector).
pub fn generate(
    config: &RigConfig,
    center: &Point3<f64>,
    radius_m: f64,
    front: &Vector3<f64>,
    rng: &mut ChaCha8Rng,
) -> Result<SimRig, SimError> {
    config.validate()?;
    let color0 = intrinsics(config, config.color_size, config.color_hfov_deg, true, rng)?;
    let color1 = intrinsics(config, config.color_size, config.color_hfov_deg, true, rng)?;
    let depth = intrinsics(
        config,
        config.depth_size,
        config.depth_hfov_deg,
        config.depth_distortion,
        rng,
    )?;
    // Far enough that the object fits the colour cameras' vertical field of view.
    let vfov = 2.0 * (f64::from(config.color_size[1]) / 2.0 / color0.fy).atan();
    let fit = radius_m / (vfov / 2.0).tan() * 1.05;
    let az0 = range(rng, config.azimuth_deg).to_radians();
    let sep = range(rng, config.separation_deg).to_radians();
    // The second camera goes to the side with more room within ±75°.
    let az1 = if az0 > 0.0 { az0 - sep } else { az0 + sep }
        .clamp(-75f64.to_radians(), 75f64.to_radians());
    let place = |az: f64, rng: &mut ChaCha8Rng| {
        let dist = range(rng, config.distance_m)
            .max(fit)
            .min(config.distance_m[1].max(fit).min(4.0));
        let height = range(rng, config.height_m);
        // Rotate the front normal about world z by the azimuth.
        let dir = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), az) * front;
        let eye = Point3::new(center.x + dir.x * dist, center.y + dir.y * dist, height);
        let target = center
            + Vector3::new(
                rng.random_range(-0.05..0.05),
                rng.random_range(-0.05..0.05),
                rng.random_range(-0.05..0.05),
            );
        look_at(&eye, &target, rng.random_range(-3f64..3.0).to_radians())
    };
    let world_from_cam0 = place(az0, rng);
    let world_from_cam1 = place(az1, rng);
    let offset = if config.exact {
        Vector3::new(config.depth_offset_m, 0.0, 0.0)
    } else {
        Vector3::new(
            config.depth_offset_m + rng.random_range(-0.001..0.001),
            rng.random_range(-0.0005..0.0005),
            rng.random_range(-0.0005..0.0005),
        )
    };
    let tilt = if config.exact {
        Vector3::zeros()
    } else {
        Vector3::new(
            rng.random_range(-0.3f64..0.3).to_radians(),
            rng.random_range(-0.3f64..0.3).to_radians(),
            rng.random_range(-0.3f64..0.3).to_radians(),
        )
    };
    let depth_from_color: Transform<Camera, RigFrame> = Transform::from_rvec_tvec(tilt, offset);
    let cam1_from_rig: Transform<Camera, RigFrame> =
        Transform::from_isometry(world_from_cam1.inverse() * world_from_cam0);
    let rig = Rig {
        id: config.rig_id.clone(),
        cameras: vec![
            RigCamera {
                name: COLOR0.into(),
                kind: StreamKind::Color,
                device_of: None,
                intrinsics: color0,
                camera_from_rig: Transform::identity(),
            },
            RigCamera {
                name: DEPTH0.into(),
                kind: StreamKind::Depth,
                device_of: Some(COLOR0.into()),
                intrinsics: depth,
                camera_from_rig: depth_from_color,
            },
            RigCamera {
                name: COLOR1.into(),
                kind: StreamKind::Color,
                device_of: None,
                intrinsics: color1,
                camera_from_rig: cam1_from_rig,
            },
        ],
    };
    rig.validate()
        .map_err(|e| SimError::InvalidConfig(format!("rig: {e}")))?;
    Ok(SimRig {
        rig,
        world_from_rig: Transform::from_isometry(world_from_cam0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn cameras_look_at_the_object() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let center = Point3::new(0.0, 0.0, 0.5);
        let rig = generate(
            &RigConfig::default(),
            &center,
            0.5,
            &-Vector3::y(),
            &mut rng,
        )
        .unwrap();
        for name in [COLOR0, DEPTH0, COLOR1] {
            let world_from_camera = rig.world_from_camera(name).unwrap();
            let p = world_from_camera.inverse() * center;
            let k = rig.rig.camera(name).unwrap().intrinsics;
            let px = k.project(&p).unwrap();
            assert!(k.contains(&px), "{name}: object centre projects to {px:?}");
            let dist = p.coords.norm();
            assert!((0.9..2.5).contains(&dist), "{name} at {dist} m");
        }
    }

    #[test]
    fn look_at_uses_opencv_axes() {
        let pose = look_at(
            &Point3::new(0.0, -2.0, 1.0),
            &Point3::new(0.0, 0.0, 1.0),
            0.0,
        );
        let r = pose.rotation;
        assert!(
            (r * Vector3::z() - Vector3::y()).norm() < 1e-12,
            "z forward"
        );
        assert!((r * Vector3::x() - Vector3::x()).norm() < 1e-12, "x right");
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-12, "y down");
    }

    #[test]
    fn bad_ranges_name_the_field() {
        let config = RigConfig {
            distance_m: [2.0, 1.0],
            ..RigConfig::default()
        };
        let err = config.validate().unwrap_err().to_string();
        assert!(err.contains("rig.distance_m"), "{err}");
    }
}
