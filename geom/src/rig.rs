use serde::{Deserialize, Serialize};

use crate::transform::frame::{Camera, Rig as RigFrame};
use crate::{CameraIntrinsics, GeomError, Transform};

/// What a camera stream measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StreamKind {
    /// An intensity image (mono8 or rgb8).
    Color,
    /// A depth image: 16-bit millimetres along the optical axis, 0 = no reading.
    Depth,
}

/// One calibrated stream of the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigCamera {
    /// Unique name, also the frame id in recordings (`cam0`, `cam0_depth`, `cam1`).
    pub name: String,
    /// Colour or depth.
    pub kind: StreamKind,
    /// For a depth stream: the colour camera of the same device (its extrinsic to it is fixed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device_of: Option<String>,
    /// The camera model.
    pub intrinsics: CameraIntrinsics,
    /// This camera's frame from the rig frame (camera 0): `p_in_cam = camera_from_rig * p_in_rig`.
    pub camera_from_rig: Transform<Camera, RigFrame>,
}

/// A calibrated multi-camera rig. The first camera is the reference (its `camera_from_rig` is
/// the identity).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    /// Identifier of the rig (written to session metadata).
    pub id: String,
    /// Every stream, reference first.
    pub cameras: Vec<RigCamera>,
}

impl Rig {
    /// Checks names are unique, the reference is first and every model is valid.
    pub fn validate(&self) -> Result<(), GeomError> {
        let Some(first) = self.cameras.first() else {
            return Err(GeomError::InvalidRig("the rig has no cameras".into()));
        };
        let (angle, dist) = first.camera_from_rig.distance_to(&Transform::identity());
        if angle > 1e-9 || dist > 1e-9 {
            return Err(GeomError::InvalidRig(format!(
                "the reference camera {:?} must have an identity camera_from_rig",
                first.name
            )));
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            if self.cameras[..i].iter().any(|c| c.name == cam.name) {
                return Err(GeomError::InvalidRig(format!(
                    "camera name {:?} appears twice",
                    cam.name
                )));
            }
            cam.intrinsics
                .validate()
                .map_err(|e| GeomError::InvalidRig(format!("camera {:?}: {e}", cam.name)))?;
            if !cam.camera_from_rig.is_finite() {
                return Err(GeomError::InvalidRig(format!(
                    "camera {:?}: camera_from_rig is not finite",
                    cam.name
                )));
            }
            if let Some(dev) = &cam.device_of
                && !self.cameras.iter().any(|c| &c.name == dev)
            {
                return Err(GeomError::InvalidRig(format!(
                    "camera {:?} names device {dev:?}, which the rig does not have",
                    cam.name
                )));
            }
        }
        Ok(())
    }

    /// The camera with this name.
    pub fn camera(&self, name: &str) -> Result<&RigCamera, GeomError> {
        self.cameras
            .iter()
            .find(|c| c.name == name)
            .ok_or_else(|| GeomError::UnknownCamera(name.to_owned()))
    }

    /// The reference camera (camera 0).
    #[must_use]
    pub fn reference(&self) -> Option<&RigCamera> {
        self.cameras.first()
    }

    /// The first depth stream, if any.
    #[must_use]
    pub fn depth_camera(&self) -> Option<&RigCamera> {
        self.cameras.iter().find(|c| c.kind == StreamKind::Depth)
    }

    /// `to_from_from`: maps points of camera `from` into camera `to`.
    pub fn camera_from_camera(
        &self,
        to: &str,
        from: &str,
    ) -> Result<Transform<Camera, Camera>, GeomError> {
        let to_from_rig = self.camera(to)?.camera_from_rig;
        let from_from_rig = self.camera(from)?.camera_from_rig;
        Ok(to_from_rig * from_from_rig.inverse())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::BrownConrady;
    use nalgebra::{Point3, Vector3};

    fn rig() -> Rig {
        let k = CameraIntrinsics::new(640, 480, 500.0, 500.0, 320.0, 240.0, BrownConrady::none())
            .unwrap();
        Rig {
            id: "test".into(),
            cameras: vec![
                RigCamera {
                    name: "cam0".into(),
                    kind: StreamKind::Color,
                    device_of: None,
                    intrinsics: k,
                    camera_from_rig: Transform::identity(),
                },
                RigCamera {
                    name: "cam1".into(),
                    kind: StreamKind::Color,
                    device_of: None,
                    intrinsics: k,
                    camera_from_rig: Transform::from_rvec_tvec(
                        Vector3::new(0.0, 0.3, 0.0),
                        Vector3::new(-0.5, 0.0, 0.1),
                    ),
                },
            ],
        }
    }

    #[test]
    fn camera_from_camera_composes() {
        let rig = rig();
        rig.validate().unwrap();
        let cam1_from_cam0 = rig.camera_from_camera("cam1", "cam0").unwrap();
        let cam0_from_cam1 = rig.camera_from_camera("cam0", "cam1").unwrap();
        let p = Point3::new(0.1, 0.2, 1.0);
        let back = cam0_from_cam1 * (cam1_from_cam0 * p);
        assert!((back - p).norm() < 1e-12);
        let p_in_cam1 = rig.cameras[1].camera_from_rig * p;
        assert!((cam1_from_cam0 * p - p_in_cam1).norm() < 1e-12);
    }

    #[test]
    fn duplicate_names_are_rejected() {
        let mut rig = rig();
        rig.cameras[1].name = "cam0".into();
        assert!(rig.validate().unwrap_err().to_string().contains("twice"));
    }
}
