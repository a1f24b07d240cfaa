//! The MCAP layout: topic names, channel metadata keys, and the conversions between the rig and
//! Foxglove's calibration and transform messages.

use std::collections::BTreeMap;
use std::path::Path;

use foxglove::messages::{CameraCalibration, FrameTransform, Quaternion, Timestamp, Vector3};
use pokenet_geom::frame::{Camera, Rig as RigFrame};
use pokenet_geom::nalgebra::{Quaternion as NaQuaternion, UnitQuaternion, Vector3 as NaVector3};
use pokenet_geom::{BrownConrady, CameraIntrinsics, StreamKind, Transform};

use crate::error::{CaptureError, Result};

/// Channel metadata key: the stream a channel belongs to.
pub const META_STREAM: &str = "pokenet.stream";
/// Channel metadata key: what the channel carries (`color`, `depth`, `calibration`, `tf`).
pub const META_KIND: &str = "pokenet.kind";
/// Channel metadata key of depth channels: the colour stream of the same device.
pub const META_DEVICE_OF: &str = "pokenet.device_of";

/// The topic of the transforms between the cameras.
pub const TF_TOPIC: &str = "/tf";

/// Schema names, as Foxglove names them.
pub(crate) const SCHEMA_RAW_IMAGE: &str = "foxglove.RawImage";
pub(crate) const SCHEMA_COMPRESSED_IMAGE: &str = "foxglove.CompressedImage";
pub(crate) const SCHEMA_CALIBRATION: &str = "foxglove.CameraCalibration";
pub(crate) const SCHEMA_FRAME_TRANSFORM: &str = "foxglove.FrameTransform";

/// The raw colour topic of a stream: `/NAME/image`.
#[must_use]
pub fn image_topic(stream: &str) -> String {
    format!("/{stream}/image")
}

/// The PNG colour topic of a stream: `/NAME/image/compressed`.
#[must_use]
pub fn compressed_image_topic(stream: &str) -> String {
    format!("/{stream}/image/compressed")
}

/// The depth topic of a stream: `/NAME/depth`.
#[must_use]
pub fn depth_topic(stream: &str) -> String {
    format!("/{stream}/depth")
}

/// The calibration topic of a stream: `/NAME/calibration`.
#[must_use]
pub fn calibration_topic(stream: &str) -> String {
    format!("/{stream}/calibration")
}

/// What a channel of a take carries.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum ChannelRole {
    /// Colour frames of a stream; `compressed` for `foxglove.CompressedImage`.
    Color { stream: String, compressed: bool },
    /// Depth frames of a stream.
    Depth {
        stream: String,
        device_of: Option<String>,
    },
    /// The calibration of a stream.
    Calibration { stream: String },
    /// The rig transforms.
    Tf,
    /// Something this crate does not read.
    Other,
}

impl ChannelRole {
    /// The role of a channel from its metadata, falling back to the topic name for files from
    /// other tools.
    pub(crate) fn classify(
        topic: &str,
        schema_name: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Self {
        let compressed = schema_name == SCHEMA_COMPRESSED_IMAGE;
        if let (Some(stream), Some(kind)) = (metadata.get(META_STREAM), metadata.get(META_KIND)) {
            let stream = stream.clone();
            return match kind.as_str() {
                "color" => Self::Color { stream, compressed },
                "depth" => Self::Depth {
                    stream,
                    device_of: metadata.get(META_DEVICE_OF).cloned(),
                },
                "calibration" => Self::Calibration { stream },
                "tf" => Self::Tf,
                _ => Self::Other,
            };
        }
        if metadata.get(META_KIND).is_some_and(|k| k == "tf") {
            return Self::Tf;
        }
        // Fallback for files from other tools: topic names, with a schema this crate decodes.
        let name_of = |suffix: &str| -> Option<String> {
            let rest = topic.strip_prefix('/')?.strip_suffix(suffix)?;
            (!rest.is_empty()).then(|| rest.to_owned())
        };
        let raw = schema_name == SCHEMA_RAW_IMAGE;
        if compressed
            && let Some(stream) = name_of("/image/compressed").or_else(|| name_of("/image"))
        {
            return Self::Color {
                stream,
                compressed: true,
            };
        }
        if raw {
            if let Some(stream) = name_of("/image") {
                return Self::Color {
                    stream,
                    compressed: false,
                };
            }
            if let Some(stream) = name_of("/depth") {
                return Self::Depth {
                    stream,
                    device_of: None,
                };
            }
        }
        if schema_name == SCHEMA_CALIBRATION
            && let Some(stream) = name_of("/calibration")
        {
            return Self::Calibration { stream };
        }
        if topic == TF_TOPIC && schema_name == SCHEMA_FRAME_TRANSFORM {
            return Self::Tf;
        }
        Self::Other
    }

    /// The stream and kind of a frame channel.
    pub(crate) fn frame_stream(&self) -> Option<(&str, StreamKind)> {
        match self {
            Self::Color { stream, .. } => Some((stream, StreamKind::Color)),
            Self::Depth { stream, .. } => Some((stream, StreamKind::Depth)),
            _ => None,
        }
    }
}

/// A Foxglove timestamp from nanoseconds since the Unix epoch (saturating past 2106).
pub(crate) fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    // The remainder is below 1e9, so it fits and needs no normalisation.
    let nsec = u32::try_from(ns % 1_000_000_000).unwrap_or(0);
    Timestamp::new_checked(sec, nsec).unwrap_or(Timestamp::MAX)
}

/// The calibration message of a stream.
pub(crate) fn calibration_message(
    stream: &str,
    k: &CameraIntrinsics,
    time_ns: u64,
) -> CameraCalibration {
    let kk = [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0];
    let p = [
        k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    CameraCalibration {
        timestamp: Some(timestamp(time_ns)),
        frame_id: stream.to_owned(),
        width: k.width_px,
        height: k.height_px,
        distortion_model: "plumb_bob".to_owned(),
        d: k.distortion.to_array().to_vec(),
        k: kk.to_vec(),
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: p.to_vec(),
    }
}

/// The intrinsics a calibration message describes.
pub(crate) fn intrinsics_from_calibration(
    msg: &CameraCalibration,
    path: &Path,
) -> Result<CameraIntrinsics> {
    let bad = |what: String| {
        CaptureError::corrupt(
            path,
            format!("calibration of stream {:?}: {what}", msg.frame_id),
        )
    };
    if msg.k.len() != 9 {
        return Err(bad(format!("K has {} entries, expected 9", msg.k.len())));
    }
    match msg.distortion_model.as_str() {
        "plumb_bob" | "" => {}
        "rational_polynomial" if msg.d.iter().skip(5).all(|v| *v == 0.0) => {}
        other => {
            return Err(bad(format!(
                "distortion model {other:?} is not supported (only plumb_bob)"
            )));
        }
    }
    let k = &msg.k;
    let off = |v: f64, want: f64| (v - want).abs() > 1e-12 || v.is_nan();
    if off(k[1], 0.0) || off(k[3], 0.0) || off(k[6], 0.0) || off(k[7], 0.0) || off(k[8], 1.0) {
        return Err(bad(format!("K {k:?} is not a pinhole matrix without skew")));
    }
    let distortion = BrownConrady::from_slice(&msg.d).map_err(|e| bad(e.to_string()))?;
    CameraIntrinsics::new(msg.width, msg.height, k[0], k[4], k[2], k[5], distortion)
        .map_err(|e| bad(e.to_string()))
}

/// The transform message `parent_from_child`: the child camera's pose in the parent's frame.
pub(crate) fn transform_message(
    parent: &str,
    child: &str,
    parent_from_child: &Transform<RigFrame, Camera>,
    time_ns: u64,
) -> FrameTransform {
    let t = parent_from_child.translation_m();
    let q = parent_from_child.rotation();
    let q = q.quaternion();
    FrameTransform {
        timestamp: Some(timestamp(time_ns)),
        parent_frame_id: parent.to_owned(),
        child_frame_id: child.to_owned(),
        translation: Some(Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        rotation: Some(Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

/// `parent_from_child` from a transform message.
pub(crate) fn transform_from_message(
    msg: &FrameTransform,
    path: &Path,
) -> Result<Transform<RigFrame, Camera>> {
    let t = msg.translation.unwrap_or_default();
    let q = msg.rotation.unwrap_or(Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    });
    let bad = |what: String| {
        CaptureError::corrupt(
            path,
            format!(
                "transform {} -> {}: {what}",
                msg.parent_frame_id, msg.child_frame_id
            ),
        )
    };
    if ![t.x, t.y, t.z, q.x, q.y, q.z, q.w]
        .iter()
        .all(|v| v.is_finite())
    {
        return Err(bad("not finite".into()));
    }
    let quat = NaQuaternion::new(q.w, q.x, q.y, q.z);
    let norm = quat.norm();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(bad(format!("quaternion has norm {norm}, expected 1")));
    }
    Ok(Transform::from_parts(
        NaVector3::new(t.x, t.y, t.z),
        UnitQuaternion::from_quaternion(quat),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classify_uses_metadata_then_topics() {
        let mut md = BTreeMap::new();
        md.insert(META_STREAM.to_owned(), "left".to_owned());
        md.insert(META_KIND.to_owned(), "depth".to_owned());
        md.insert(META_DEVICE_OF.to_owned(), "cam0".to_owned());
        assert_eq!(
            ChannelRole::classify("/whatever", SCHEMA_RAW_IMAGE, &md),
            ChannelRole::Depth {
                stream: "left".into(),
                device_of: Some("cam0".into())
            }
        );
        let none = BTreeMap::new();
        assert_eq!(
            ChannelRole::classify("/cam1/image/compressed", SCHEMA_COMPRESSED_IMAGE, &none),
            ChannelRole::Color {
                stream: "cam1".into(),
                compressed: true
            }
        );
        assert_eq!(
            ChannelRole::classify("/cam1/image", SCHEMA_RAW_IMAGE, &none),
            ChannelRole::Color {
                stream: "cam1".into(),
                compressed: false
            }
        );
        assert_eq!(
            ChannelRole::classify("/a/b/depth", SCHEMA_RAW_IMAGE, &none),
            ChannelRole::Depth {
                stream: "a/b".into(),
                device_of: None
            }
        );
        assert_eq!(
            ChannelRole::classify("/tf", SCHEMA_FRAME_TRANSFORM, &none),
            ChannelRole::Tf
        );
        assert_eq!(
            ChannelRole::classify("/image", SCHEMA_RAW_IMAGE, &none),
            ChannelRole::Other
        );
        // A topic that looks right with a schema this crate cannot decode is not a stream.
        assert_eq!(
            ChannelRole::classify("/cam1/image", "sensor_msgs/msg/Image", &none),
            ChannelRole::Other
        );
    }

    #[test]
    fn timestamp_splits_nanoseconds() {
        let t = timestamp(1_700_000_000_123_456_789);
        assert_eq!(t.sec(), 1_700_000_000);
        assert_eq!(t.nsec(), 123_456_789);
        assert_eq!(t.total_nanos(), 1_700_000_000_123_456_789);
    }
}
