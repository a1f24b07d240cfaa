use std::fmt;
use std::marker::PhantomData;
use std::ops::Mul;

use nalgebra::{Isometry3, Matrix4, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::GeomError;

/// Marker types naming coordinate frames. They carry no data; they only make the direction of a
/// [`Transform`] part of its type.
pub mod frame {
    /// The lab: z up, the floor at z = 0 (virtual lab only; real takes have no world frame).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct World;
    /// A camera's optical frame (OpenCV: x right, y down, z forward).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Camera;
    /// The rig's reference frame: camera 0's optical frame.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Rig;
    /// The frame of one rigid link of an articulated object.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Link;
    /// A square marker, as OpenCV's ArUco pose estimation defines it: origin at the centre, x to
    /// the right and y *up* on the printed face as it is read, z out of the face (towards a
    /// viewer). Corners in detection order (top-left, top-right, bottom-right, bottom-left) are
    /// `(-s/2, s/2, 0)`, `(s/2, s/2, 0)`, `(s/2, -s/2, 0)`, `(-s/2, -s/2, 0)` for side `s`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Marker;
    /// A calibration board's frame, as its board description defines it (the calibration crate
    /// documents the corner layout).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Board;
}

/// A rigid transform that maps points expressed in frame `From` to frame `To`.
///
/// Name values `to_from_from` (`world_from_camera`) and compose right to left:
/// `world_from_link = world_from_camera * camera_from_link`.
pub struct Transform<To, From> {
    iso: Isometry3<f64>,
    frames: PhantomData<FrameMarker<To, From>>,
}

/// Carries the frames without owning them (always `Send`, `Sync`, `Copy`).
type FrameMarker<To, From> = (fn() -> To, fn(From));

impl<To, From> Clone for Transform<To, From> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<To, From> Copy for Transform<To, From> {}

impl<To, From> PartialEq for Transform<To, From> {
    fn eq(&self, other: &Self) -> bool {
        self.iso == other.iso
    }
}

impl<To, From> fmt::Debug for Transform<To, From> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = self.translation_m();
        let (axis, angle) = self
            .iso
            .rotation
            .axis_angle()
            .map_or((Vector3::z(), 0.0), |(axis, angle)| {
                (axis.into_inner(), angle)
            });
        write!(
            f,
            "Transform<{}, {}>(t=[{:.4}, {:.4}, {:.4}] m, rot={:.3}° about [{:.3}, {:.3}, {:.3}])",
            short_type_name::<To>(),
            short_type_name::<From>(),
            t.x,
            t.y,
            t.z,
            angle.to_degrees(),
            axis.x,
            axis.y,
            axis.z
        )
    }
}

fn short_type_name<T>() -> &'static str {
    let name = std::any::type_name::<T>();
    name.rsplit("::").next().unwrap_or(name)
}

impl<To, From> Default for Transform<To, From> {
    fn default() -> Self {
        Self::identity()
    }
}

impl<To, From> Transform<To, From> {
    /// The identity transform.
    #[must_use]
    pub fn identity() -> Self {
        Self::from_isometry(Isometry3::identity())
    }

    /// Wraps an isometry that maps `From` coordinates to `To` coordinates.
    #[must_use]
    pub fn from_isometry(iso: Isometry3<f64>) -> Self {
        Self {
            iso,
            frames: PhantomData,
        }
    }

    /// Builds the transform from a rotation and the translation that follows it:
    /// `p_to = rotation * p_from + translation_m`.
    #[must_use]
    pub fn from_parts(translation_m: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Self {
        Self::from_isometry(Isometry3::from_parts(
            Translation3::from(translation_m),
            rotation,
        ))
    }

    /// Builds the transform from an OpenCV-style Rodrigues rotation vector and a translation.
    #[must_use]
    pub fn from_rvec_tvec(rvec: Vector3<f64>, tvec_m: Vector3<f64>) -> Self {
        Self::from_parts(tvec_m, UnitQuaternion::from_scaled_axis(rvec))
    }

    /// Builds the transform from a quaternion given as `[x, y, z, w]`; the quaternion is
    /// normalised, and one that is far from unit length is an error.
    pub fn from_translation_quat_xyzw(
        translation_m: [f64; 3],
        quat_xyzw: [f64; 4],
    ) -> Result<Self, GeomError> {
        let q = nalgebra::Quaternion::new(quat_xyzw[3], quat_xyzw[0], quat_xyzw[1], quat_xyzw[2]);
        let norm = q.norm();
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
            return Err(GeomError::InvalidRotation(format!(
                "quaternion {quat_xyzw:?} has norm {norm}, expected 1"
            )));
        }
        if !translation_m.iter().all(|v| v.is_finite()) {
            return Err(GeomError::InvalidRotation(format!(
                "translation {translation_m:?} is not finite"
            )));
        }
        Ok(Self::from_parts(
            Vector3::from(translation_m),
            UnitQuaternion::from_quaternion(q),
        ))
    }

    /// The underlying isometry (maps `From` coordinates to `To` coordinates).
    #[must_use]
    pub fn isometry(&self) -> &Isometry3<f64> {
        &self.iso
    }

    /// The translation: the origin of `From` expressed in `To`, in metres.
    #[must_use]
    pub fn translation_m(&self) -> Vector3<f64> {
        self.iso.translation.vector
    }

    /// The rotation part.
    #[must_use]
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        self.iso.rotation
    }

    /// The rotation as an OpenCV Rodrigues vector (axis × angle in radians).
    #[must_use]
    pub fn rvec(&self) -> Vector3<f64> {
        self.iso.rotation.scaled_axis()
    }

    /// The quaternion as `[x, y, z, w]` with `w ≥ 0`.
    #[must_use]
    pub fn quat_xyzw(&self) -> [f64; 4] {
        let q = self.iso.rotation.quaternion();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.i, s * q.j, s * q.k, s * q.w]
    }

    /// The homogeneous 4×4 matrix.
    #[must_use]
    pub fn to_matrix(&self) -> Matrix4<f64> {
        self.iso.to_homogeneous()
    }

    /// The inverse transform, mapping `To` coordinates back to `From`.
    #[must_use]
    pub fn inverse(&self) -> Transform<From, To> {
        Transform::from_isometry(self.iso.inverse())
    }

    /// Maps a point from `From` to `To`.
    #[must_use]
    pub fn transform_point(&self, p_in_from: &Point3<f64>) -> Point3<f64> {
        self.iso.transform_point(p_in_from)
    }

    /// Rotates a direction from `From` to `To` (no translation).
    #[must_use]
    pub fn transform_vector(&self, v_in_from: &Vector3<f64>) -> Vector3<f64> {
        self.iso.transform_vector(v_in_from)
    }

    /// Rotates a unit direction from `From` to `To`.
    #[must_use]
    pub fn transform_unit(&self, v_in_from: &Unit<Vector3<f64>>) -> Unit<Vector3<f64>> {
        Unit::new_unchecked(self.iso.transform_vector(v_in_from))
    }

    /// Re-labels the frames. Use only where a frame is defined as another (the rig frame *is*
    /// camera 0's frame); the call site documents why.
    #[must_use]
    pub fn relabel<To2, From2>(self) -> Transform<To2, From2> {
        Transform::from_isometry(self.iso)
    }

    /// Rotation angle (radians) and translation distance (metres) between two transforms of the
    /// same direction: how far apart two estimates are.
    #[must_use]
    pub fn distance_to(&self, other: &Self) -> (f64, f64) {
        let angle = self.iso.rotation.angle_to(&other.iso.rotation);
        let dist = (self.translation_m() - other.translation_m()).norm();
        (angle, dist)
    }

    /// Whether every component is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.iso.translation.vector.iter().all(|v| v.is_finite())
            && self.iso.rotation.coords.iter().all(|v| v.is_finite())
    }
}

/// `a_from_b * b_from_c = a_from_c`.
impl<A, B, C> Mul<Transform<B, C>> for Transform<A, B> {
    type Output = Transform<A, C>;
    fn mul(self, rhs: Transform<B, C>) -> Transform<A, C> {
        Transform::from_isometry(self.iso * rhs.iso)
    }
}

impl<A, B, C> Mul<&Transform<B, C>> for &Transform<A, B> {
    type Output = Transform<A, C>;
    fn mul(self, rhs: &Transform<B, C>) -> Transform<A, C> {
        Transform::from_isometry(self.iso * rhs.iso)
    }
}

/// `a_from_b * p_in_b = p_in_a`.
impl<A, B> Mul<Point3<f64>> for Transform<A, B> {
    type Output = Point3<f64>;
    fn mul(self, p: Point3<f64>) -> Point3<f64> {
        self.iso.transform_point(&p)
    }
}

impl<A, B> Mul<&Point3<f64>> for &Transform<A, B> {
    type Output = Point3<f64>;
    fn mul(self, p: &Point3<f64>) -> Point3<f64> {
        self.iso.transform_point(p)
    }
}

#[derive(Serialize, Deserialize)]
struct TransformRepr {
    translation_m: [f64; 3],
    rotation_xyzw: [f64; 4],
}

impl<To, From> Serialize for Transform<To, From> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let t = self.translation_m();
        TransformRepr {
            translation_m: [t.x, t.y, t.z],
            rotation_xyzw: self.quat_xyzw(),
        }
        .serialize(s)
    }
}

impl<'de, To, From> Deserialize<'de> for Transform<To, From> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let repr = TransformRepr::deserialize(d)?;
        Self::from_translation_quat_xyzw(repr.translation_m, repr.rotation_xyzw)
            .map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::frame::{Camera, Link, World};
    use super::*;

    #[test]
    fn composition_is_right_to_left() {
        let world_from_camera: Transform<World, Camera> = Transform::from_parts(
            Vector3::new(1.0, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        let camera_from_link: Transform<Camera, Link> =
            Transform::from_parts(Vector3::new(0.0, 0.0, 2.0), UnitQuaternion::identity());
        let world_from_link = world_from_camera * camera_from_link;
        let p_in_link = Point3::new(1.0, 0.0, 0.0);
        let direct = world_from_camera * (camera_from_link * p_in_link);
        let composed = world_from_link * p_in_link;
        assert!((direct - composed).norm() < 1e-12);
        // x of the link is 2 m ahead of the camera and rotated onto world y.
        assert!((composed - Point3::new(1.0, 1.0, 2.0)).norm() < 1e-12);
    }

    #[test]
    fn inverse_round_trips() {
        let a_from_b: Transform<World, Camera> =
            Transform::from_rvec_tvec(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.5, 0.25, -1.0));
        let id = a_from_b * a_from_b.inverse();
        let (angle, dist) = id.distance_to(&Transform::identity());
        assert!(angle < 1e-12 && dist < 1e-12);
    }

    #[test]
    fn serde_round_trip_keeps_pose() {
        let t: Transform<World, Camera> =
            Transform::from_rvec_tvec(Vector3::new(0.3, 0.1, -2.0), Vector3::new(1.0, 2.0, 3.0));
        let json = serde_json::to_string(&t).unwrap();
        let back: Transform<World, Camera> = serde_json::from_str(&json).unwrap();
        let (angle, dist) = t.distance_to(&back);
        assert!(angle < 1e-12 && dist < 1e-12, "{json}");
    }

    #[test]
    fn non_unit_quaternion_is_rejected() {
        let err =
            Transform::<World, Camera>::from_translation_quat_xyzw([0.0; 3], [0.0, 0.0, 0.0, 2.0])
                .unwrap_err();
        assert!(err.to_string().contains("norm"), "{err}");
    }
}
