//! Setting up a take from cameras: the rig (a calibrated one from a file, or a nominal one from
//! the cameras' sizes), which camera feeds which rig stream, and the take's number.

use std::path::{Path, PathBuf};

use pokenet_geom::{BrownConrady, CameraIntrinsics, Rig, RigCamera, StreamKind, Transform};
use serde::{Deserialize, Serialize};

use crate::device::CameraInfo;
use crate::error::{CaptureError, Result};
use crate::reader::Take;
use crate::writer::PARTIAL_SUFFIX;

/// The id of a rig made by [`nominal_rig`].
pub const NOMINAL_RIG_ID: &str = "uncalibrated";

/// The session metadata extra key that says whether the rig was calibrated (`true`/`false`).
pub const META_CALIBRATED: &str = "calibrated";

/// The rig streams one camera feeds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraStreams {
    /// Its colour frames' stream.
    pub color: Option<String>,
    /// Its depth frames' stream.
    pub depth: Option<String>,
}

/// Reads a rig file: the serde form of [`Rig`] as JSON (`.json`) or YAML (`.yaml`, `.yml`; any
/// other name is tried as JSON, then YAML). Validated.
pub fn load_rig(path: impl AsRef<Path>) -> Result<Rig> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| CaptureError::io(path, e))?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let parse_err = |source: Box<dyn std::error::Error + Send + Sync>| CaptureError::RigFile {
        path: path.to_owned(),
        source,
    };
    let rig: Rig = match ext.as_deref() {
        Some("yaml" | "yml") => serde_yaml_ng::from_str(&text).map_err(|e| parse_err(e.into()))?,
        Some("json") => serde_json::from_str(&text).map_err(|e| parse_err(e.into()))?,
        _ => match serde_json::from_str(&text) {
            Ok(r) => r,
            Err(_) => serde_yaml_ng::from_str(&text).map_err(|e| parse_err(e.into()))?,
        },
    };
    rig.validate().map_err(|e| parse_err(e.into()))?;
    Ok(rig)
}

fn nominal_intrinsics(width: u32, height: u32) -> Result<CameraIntrinsics> {
    let f = f64::from(width);
    Ok(CameraIntrinsics::new(
        width,
        height,
        f,
        f,
        (f64::from(width) - 1.0) / 2.0,
        (f64::from(height) - 1.0) / 2.0,
        BrownConrady::none(),
    )?)
}

/// A rig for uncalibrated cameras, id [`NOMINAL_RIG_ID`]: camera `K`'s colour stream is `camK`,
/// its depth stream `camK_depth` (`device_of` `camK` when the camera has both). Each stream gets
/// a pinhole model with `fx = fy = width`, the principal point at the image centre and no
/// distortion, and every camera the reference's pose (identity): placeholders that let the take
/// be read, not a calibration; the session records `calibrated=false`.
pub fn nominal_rig(cameras: &[CameraInfo]) -> Result<(Rig, Vec<CameraStreams>)> {
    let mut rig = Rig {
        id: NOMINAL_RIG_ID.to_owned(),
        cameras: Vec::new(),
    };
    let mut streams = Vec::new();
    for (k, info) in cameras.iter().enumerate() {
        let color = info.color_size.map(|_| format!("cam{k}"));
        let depth = info.depth_size.map(|_| format!("cam{k}_depth"));
        if let (Some(name), Some((w, h))) = (&color, info.color_size) {
            rig.cameras.push(RigCamera {
                name: name.clone(),
                kind: StreamKind::Color,
                device_of: None,
                intrinsics: nominal_intrinsics(w, h)?,
                camera_from_rig: Transform::identity(),
            });
        }
        if let (Some(name), Some((w, h))) = (&depth, info.depth_size) {
            rig.cameras.push(RigCamera {
                name: name.clone(),
                kind: StreamKind::Depth,
                device_of: color.clone(),
                intrinsics: nominal_intrinsics(w, h)?,
                camera_from_rig: Transform::identity(),
            });
        }
        streams.push(CameraStreams { color, depth });
    }
    rig.validate()?;
    Ok((rig, streams))
}

/// Maps cameras onto a calibrated rig's streams, in order: each camera with colour takes the
/// rig's next colour stream; its depth takes the depth stream whose `device_of` is that colour
/// stream, or else the rig's next depth stream without one. Every stream of the rig must be fed
/// and every camera's sizes must be the calibrated ones.
pub fn map_to_rig(rig: &Rig, cameras: &[CameraInfo]) -> Result<Vec<CameraStreams>> {
    let mut used: Vec<&str> = Vec::new();
    let mut out = Vec::new();
    let names = |kind: StreamKind| {
        rig.cameras
            .iter()
            .filter(|c| c.kind == kind)
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    };
    for info in cameras {
        let mut streams = CameraStreams {
            color: None,
            depth: None,
        };
        if let Some(size) = info.color_size {
            let cam = rig
                .cameras
                .iter()
                .find(|c| c.kind == StreamKind::Color && !used.contains(&c.name.as_str()))
                .ok_or_else(|| {
                    CaptureError::camera(
                        &info.source,
                        format!(
                            "the rig {:?} has no colour stream left for this camera (its colour \
                             streams: {})",
                            rig.id,
                            names(StreamKind::Color)
                        ),
                    )
                })?;
            check_size(&info.source, &cam.name, cam.intrinsics.size(), size)?;
            used.push(&cam.name);
            streams.color = Some(cam.name.clone());
        }
        if let Some(size) = info.depth_size {
            let cam = rig
                .cameras
                .iter()
                .filter(|c| c.kind == StreamKind::Depth && !used.contains(&c.name.as_str()))
                .find(|c| streams.color.is_some() && c.device_of == streams.color)
                .or_else(|| {
                    rig.cameras.iter().find(|c| {
                        c.kind == StreamKind::Depth
                            && c.device_of.is_none()
                            && !used.contains(&c.name.as_str())
                    })
                })
                .ok_or_else(|| {
                    CaptureError::camera(
                        &info.source,
                        format!(
                            "the rig {:?} has no depth stream left for this camera (its depth \
                             streams: {})",
                            rig.id,
                            names(StreamKind::Depth)
                        ),
                    )
                })?;
            check_size(&info.source, &cam.name, cam.intrinsics.size(), size)?;
            used.push(&cam.name);
            streams.depth = Some(cam.name.clone());
        }
        out.push(streams);
    }
    if let Some(missing) = rig
        .cameras
        .iter()
        .find(|c| !used.contains(&c.name.as_str()))
    {
        return Err(CaptureError::invalid(format!(
            "the rig {:?} has stream {:?}, which none of the {} cameras feeds",
            rig.id,
            missing.name,
            cameras.len()
        )));
    }
    Ok(out)
}

fn check_size(source: &str, stream: &str, rig: (u32, u32), camera: (u32, u32)) -> Result<()> {
    if rig == camera {
        return Ok(());
    }
    Err(CaptureError::camera(
        source,
        format!(
            "the camera delivers {}x{} frames but the rig's {stream:?} is calibrated at {}x{} \
             (ask the camera for that size: ?size={}x{})",
            camera.0, camera.1, rig.0, rig.1, rig.0, rig.1
        ),
    ))
}

/// The file name of take `take` of object `object_id`: `OBJECT_takeNNN.mcap` (as `pokenet sim`
/// names its takes).
#[must_use]
pub fn take_file_name(object_id: &str, take: u32) -> String {
    format!("{object_id}_take{take:03}.mcap")
}

/// The next free take number of an object in a folder: one more than the highest take of that
/// object among the folder's recordings (finished `.mcap` files by their session metadata,
/// unfinished `.partial` ones and unreadable files by their [`take_file_name`]); 1 when there is
/// none. A missing folder has none.
pub fn next_take_number(dir: impl AsRef<Path>, object_id: &str) -> Result<u32> {
    let dir = dir.as_ref();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(1),
        Err(e) => return Err(CaptureError::io(dir, e)),
    };
    let prefix = format!("{object_id}_take");
    let mut highest = 0u32;
    for entry in entries {
        let entry = entry.map_err(|e| CaptureError::io(dir, e))?;
        let path: PathBuf = entry.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let stem = name.strip_suffix(PARTIAL_SUFFIX).unwrap_or(name);
        let Some(stem) = stem.strip_suffix(".mcap") else {
            continue;
        };
        let by_name = stem
            .strip_prefix(&prefix)
            .and_then(|n| n.parse::<u32>().ok());
        let by_metadata = if name.ends_with(".mcap") {
            Take::open(&path)
                .ok()
                .filter(|t| t.session().object_id == object_id)
                .map(|t| t.session().take)
        } else {
            None
        };
        if let Some(n) = by_metadata.into_iter().chain(by_name).max() {
            highest = highest.max(n);
        }
    }
    Ok(highest.saturating_add(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(color: Option<(u32, u32)>, depth: Option<(u32, u32)>) -> CameraInfo {
        CameraInfo {
            source: "x".into(),
            backend: "synthetic".into(),
            live: false,
            color_size: color,
            depth_size: depth,
            fps: Some(30.0),
            frame_count: None,
            fourcc: None,
        }
    }

    #[test]
    fn nominal_rig_names_streams_like_the_virtual_lab() {
        let (rig, streams) = nominal_rig(&[
            info(Some((64, 48)), Some((32, 24))),
            info(Some((64, 48)), None),
        ])
        .unwrap();
        let names: Vec<_> = rig.cameras.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["cam0", "cam0_depth", "cam1"]);
        assert_eq!(rig.cameras[1].device_of.as_deref(), Some("cam0"));
        assert!((rig.cameras[0].intrinsics.fx - 64.0).abs() < 1e-12);
        assert_eq!(streams[1].color.as_deref(), Some("cam1"));
        // Mapping onto itself gives the same streams.
        let mapped = map_to_rig(
            &rig,
            &[
                info(Some((64, 48)), Some((32, 24))),
                info(Some((64, 48)), None),
            ],
        )
        .unwrap();
        assert_eq!(mapped, streams);
    }

    #[test]
    fn mapping_checks_sizes_and_coverage() {
        let (rig, _) =
            nominal_rig(&[info(Some((64, 48)), None), info(Some((64, 48)), None)]).unwrap();
        let e = map_to_rig(
            &rig,
            &[info(Some((64, 48)), None), info(Some((32, 24)), None)],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("32x24") && e.contains("64x48"), "{e}");
        let e = map_to_rig(&rig, &[info(Some((64, 48)), None)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("cam1"), "{e}");
    }

    #[test]
    fn rig_files_round_trip() {
        let (rig, _) = nominal_rig(&[info(Some((64, 48)), None)]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let json = dir.path().join("rig.json");
        std::fs::write(&json, serde_json::to_string(&rig).unwrap()).unwrap();
        assert_eq!(load_rig(&json).unwrap(), rig);
        let yaml = dir.path().join("rig.yaml");
        std::fs::write(&yaml, serde_yaml_ng::to_string(&rig).unwrap()).unwrap();
        assert_eq!(load_rig(&yaml).unwrap(), rig);
        std::fs::write(&yaml, "cameras: 3").unwrap();
        let e = load_rig(&yaml).unwrap_err().to_string();
        assert!(e.ends_with("rig.yaml"), "{e}");
    }

    #[test]
    fn take_numbers_count_up_per_object() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(next_take_number(dir.path(), "obj").unwrap(), 1);
        assert_eq!(next_take_number(dir.path().join("none"), "obj").unwrap(), 1);
        std::fs::write(dir.path().join(take_file_name("obj", 2)), b"not a take").unwrap();
        std::fs::write(dir.path().join("obj_take007.mcap.partial"), b"").unwrap();
        std::fs::write(dir.path().join(take_file_name("other", 40)), b"").unwrap();
        assert_eq!(next_take_number(dir.path(), "obj").unwrap(), 8);
        assert_eq!(next_take_number(dir.path(), "new").unwrap(), 1);
    }
}
