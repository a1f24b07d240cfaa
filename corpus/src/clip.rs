//! One clip file (`clips/<clip_id>.safetensors`, format [`CLIP_FORMAT`] v[`CLIP_FORMAT_VERSION`]):
//! the cropped, resampled point clouds of one demonstration and its joint labels.
//!
//! The file is a plain [safetensors] file: an 8-byte little-endian header length, a JSON header
//! (tensor names, dtypes, shapes, byte offsets and a `__metadata__` string map), then the raw
//! little-endian tensor buffers. See `FORMAT.md` for the tensors and a numpy-only reader.
//!
//! [safetensors]: https://github.com/huggingface/safetensors

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::CorpusError;

/// `__metadata__.format` of a clip.
pub const CLIP_FORMAT: &str = "pokenet.clip";
/// `__metadata__.format_version` this build writes and reads.
pub const CLIP_FORMAT_VERSION: u32 = 1;

/// Type of a joint in a clip (`joint_params[:, 6]`: 0 revolute, 1 prismatic).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClipJointKind {
    /// Turns about the axis; states in radians.
    Revolute,
    /// Slides along the axis; states in metres.
    Prismatic,
}

impl ClipJointKind {
    /// The code in `joint_params[:, 6]`.
    #[must_use]
    pub fn code(self) -> f32 {
        match self {
            Self::Revolute => 0.0,
            Self::Prismatic => 1.0,
        }
    }

    /// `rad` or `m`.
    #[must_use]
    pub fn unit(self) -> &'static str {
        match self {
            Self::Revolute => "rad",
            Self::Prismatic => "m",
        }
    }

    fn from_code(code: f32) -> Option<Self> {
        if code.to_bits() == 0.0f32.to_bits() {
            Some(Self::Revolute)
        } else if code.to_bits() == 1.0f32.to_bits() {
            Some(Self::Prismatic)
        } else {
            None
        }
    }
}

impl std::fmt::Display for ClipJointKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Revolute => "revolute",
            Self::Prismatic => "prismatic",
        })
    }
}

/// One joint of a clip, in the clip frame (the depth camera's optical frame).
#[derive(Debug, Clone, PartialEq)]
pub struct ClipJoint {
    /// Name (`PARENT_to_CHILD`).
    pub name: String,
    /// Parent link.
    pub parent: String,
    /// Child link.
    pub child: String,
    /// Revolute or prismatic.
    pub kind: ClipJointKind,
    /// Unit axis.
    pub axis: [f32; 3],
    /// A point of the axis, metres.
    pub anchor_m: [f32; 3],
    /// Observed `[min, max]` state over the clip, zero at the clip's first frame.
    pub range: [f32; 2],
    /// Index of the first clip frame where the joint has moved.
    pub onset_frame: usize,
    /// 1σ of the axis direction from the annotation, degrees.
    pub axis_sigma_deg: f32,
    /// 1σ of the axis line at the anchor from the annotation, millimetres.
    pub anchor_sigma_mm: f32,
}

/// The per-joint entry of `__metadata__.joints` (a JSON list, in row order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointMeta {
    name: String,
    parent: String,
    child: String,
    axis_sigma_deg: f32,
    anchor_sigma_mm: f32,
}

/// The string metadata of a clip.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ClipMeta {
    /// Unique id of the clip in its corpus (also its file stem).
    pub clip_id: String,
    /// Object category (`microwave`).
    pub category: String,
    /// Object instance id (`microwave-0001`): splits go by it.
    pub object_id: String,
    /// The take the clip comes from (its file name).
    pub take: String,
    /// `train`, `val` or `test`.
    pub split: String,
    /// SHA-256 of the `labels.json` the clip's labels come from.
    pub labels_sha256: String,
    /// The program that wrote the clip (`pokenet 0.1.0`).
    pub software: String,
    /// Any further keys of `__metadata__` (how the clip was cropped and sampled, the sensor).
    pub extra: BTreeMap<String, String>,
}

/// One clip: `frames` point clouds of `points_per_frame` points each, with the labels of its
/// joints. Tensors in the file are written in brackets.
#[derive(Debug, Clone, PartialEq)]
pub struct Clip {
    /// The string metadata.
    pub meta: ClipMeta,
    /// T, the number of frames.
    pub frames: usize,
    /// N, the points per frame.
    pub points_per_frame: usize,
    /// `points` \[T, N, 3\], frame-major: point `i` of frame `t` is `points[t * N + i]`. Metres in
    /// the clip frame.
    pub points: Vec<[f32; 3]>,
    /// `frame_time_ns` \[T\]: each frame's time since the take's first frame.
    pub frame_time_ns: Vec<i64>,
    /// The joints in operation order (row 0 was operated first); `joint_params` \[J, 7\],
    /// `joint_range` \[J, 2\], `joint_onset_frame` \[J\].
    pub joints: Vec<ClipJoint>,
    /// `joint_states` \[T, J\], frame-major: state of joint `j` at frame `t` is
    /// `states[t * J + j]`. Radians or metres, zero at the clip's first frame.
    pub states: Vec<f32>,
}

/// The tensors of a clip, in the order safetensors writes them (by dtype, then name).
pub const CLIP_TENSORS: [&str; 6] = [
    "frame_time_ns",
    "joint_onset_frame",
    "joint_params",
    "joint_range",
    "joint_states",
    "points",
];

struct RawTensor {
    name: &'static str,
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

fn f32_bytes(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

fn i64_bytes(values: impl IntoIterator<Item = i64>) -> Vec<u8> {
    values.into_iter().flat_map(i64::to_le_bytes).collect()
}

impl Clip {
    /// Checks that the sizes agree (`points` is T·N, `states` T·J, `frame_time_ns` T) and the
    /// joints are well formed.
    pub fn check(&self, path: &Path) -> Result<(), CorpusError> {
        let (t, n, j) = (self.frames, self.points_per_frame, self.joints.len());
        let bad = |field: &str, reason: String| Err(CorpusError::clip(path, field, reason));
        if self.points.len() != t * n {
            return bad(
                "points",
                format!("{} points for {t} frames × {n} points", self.points.len()),
            );
        }
        if self.frame_time_ns.len() != t {
            return bad(
                "frame_time_ns",
                format!("{} times for {t} frames", self.frame_time_ns.len()),
            );
        }
        if self.states.len() != t * j {
            return bad(
                "joint_states",
                format!("{} states for {t} frames × {j} joints", self.states.len()),
            );
        }
        for (k, joint) in self.joints.iter().enumerate() {
            if joint.onset_frame >= t.max(1) {
                return bad(
                    "joint_onset_frame",
                    format!(
                        "joint {k} onset frame {} is not in 0..{t}",
                        joint.onset_frame
                    ),
                );
            }
        }
        Ok(())
    }

    fn tensors(&self) -> Vec<RawTensor> {
        let (t, n, j) = (self.frames, self.points_per_frame, self.joints.len());
        vec![
            RawTensor {
                name: "frame_time_ns",
                dtype: Dtype::I64,
                shape: vec![t],
                data: i64_bytes(self.frame_time_ns.iter().copied()),
            },
            RawTensor {
                name: "joint_onset_frame",
                dtype: Dtype::I64,
                shape: vec![j],
                data: i64_bytes(self.joints.iter().map(|j| j.onset_frame as i64)),
            },
            RawTensor {
                name: "joint_params",
                dtype: Dtype::F32,
                shape: vec![j, 7],
                data: f32_bytes(self.joints.iter().flat_map(|j| {
                    [
                        j.axis[0],
                        j.axis[1],
                        j.axis[2],
                        j.anchor_m[0],
                        j.anchor_m[1],
                        j.anchor_m[2],
                        j.kind.code(),
                    ]
                })),
            },
            RawTensor {
                name: "joint_range",
                dtype: Dtype::F32,
                shape: vec![j, 2],
                data: f32_bytes(self.joints.iter().flat_map(|j| j.range)),
            },
            RawTensor {
                name: "joint_states",
                dtype: Dtype::F32,
                shape: vec![t, j],
                data: f32_bytes(self.states.iter().copied()),
            },
            RawTensor {
                name: "points",
                dtype: Dtype::F32,
                shape: vec![t, n, 3],
                data: f32_bytes(self.points.iter().flatten().copied()),
            },
        ]
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = self.meta.extra.clone();
        let joints: Vec<JointMeta> = self
            .joints
            .iter()
            .map(|j| JointMeta {
                name: j.name.clone(),
                parent: j.parent.clone(),
                child: j.child.clone(),
                axis_sigma_deg: j.axis_sigma_deg,
                anchor_sigma_mm: j.anchor_sigma_mm,
            })
            .collect();
        let meta = &self.meta;
        for (k, v) in [
            ("format", CLIP_FORMAT.to_owned()),
            ("format_version", CLIP_FORMAT_VERSION.to_string()),
            ("clip_id", meta.clip_id.clone()),
            ("category", meta.category.clone()),
            ("object_id", meta.object_id.clone()),
            ("take", meta.take.clone()),
            ("split", meta.split.clone()),
            ("labels_sha256", meta.labels_sha256.clone()),
            ("software", meta.software.clone()),
            (
                "joints",
                serde_json::to_string(&joints).unwrap_or_else(|_| "[]".into()),
            ),
        ] {
            m.insert(k.to_owned(), v);
        }
        m
    }

    /// The clip as the bytes of a safetensors file. Deterministic: the same clip gives the same
    /// bytes (header keys sorted), so checksums of a re-packed corpus agree. (The `safetensors`
    /// crate's own writer keeps `__metadata__` in a `HashMap`, whose order changes from run to
    /// run; the layout written here is the one it writes, with sorted keys, and it reads it.)
    pub fn to_bytes(&self) -> Vec<u8> {
        let tensors = self.tensors();
        let mut header = serde_json::Map::new();
        header.insert(
            "__metadata__".into(),
            serde_json::to_value(self.metadata()).unwrap_or_default(),
        );
        let mut offset = 0usize;
        for t in &tensors {
            header.insert(
                t.name.into(),
                serde_json::json!({
                    "dtype": t.dtype.to_string(),
                    "shape": t.shape,
                    "data_offsets": [offset, offset + t.data.len()],
                }),
            );
            offset += t.data.len();
        }
        let mut header = serde_json::to_vec(&header).unwrap_or_default();
        header.resize(header.len().next_multiple_of(8), b' ');
        let mut out = Vec::with_capacity(8 + header.len() + offset);
        out.extend((header.len() as u64).to_le_bytes());
        out.extend(&header);
        for t in &tensors {
            out.extend(&t.data);
        }
        out
    }

    /// Writes the clip atomically (a temporary file in the same folder, synced, then renamed).
    pub fn write(&self, path: &Path) -> Result<(), CorpusError> {
        self.check(path)?;
        crate::files::write_atomic(path, &self.to_bytes())
    }

    /// Reads a clip file, checking its format, version, every tensor's dtype and shape and the
    /// metadata. Errors name the file and the field.
    pub fn read(path: &Path) -> Result<Self, CorpusError> {
        let bytes = std::fs::read(path).map_err(CorpusError::io("reading", path))?;
        Self::from_bytes(&bytes, path)
    }

    /// [`Self::read`] from bytes; `path` is only used in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, CorpusError> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            CorpusError::clip(path, "header", format!("not a safetensors file: {e}"))
        })?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| {
            CorpusError::clip(path, "header", format!("not a safetensors file: {e}"))
        })?;
        let empty = std::collections::HashMap::new();
        let meta_map = header.metadata().as_ref().unwrap_or(&empty);
        let get = |key: &str| -> Result<String, CorpusError> {
            meta_map
                .get(key)
                .cloned()
                .ok_or_else(|| CorpusError::clip(path, format!("__metadata__.{key}"), "missing"))
        };
        let format = get("format")?;
        if format != CLIP_FORMAT {
            return Err(CorpusError::clip(
                path,
                "__metadata__.format",
                format!("{format:?} is not {CLIP_FORMAT:?}"),
            ));
        }
        let version = get("format_version")?;
        if version != CLIP_FORMAT_VERSION.to_string() {
            return Err(CorpusError::Version {
                path: path.to_owned(),
                field: "__metadata__.format_version".into(),
                found: version,
                supported: CLIP_FORMAT_VERSION.to_string(),
            });
        }
        let joints_meta: Vec<JointMeta> = serde_json::from_str(&get("joints")?)
            .map_err(|e| CorpusError::clip(path, "__metadata__.joints", e.to_string()))?;
        let mut extra = BTreeMap::new();
        for (k, v) in meta_map {
            if ![
                "format",
                "format_version",
                "clip_id",
                "category",
                "object_id",
                "take",
                "split",
                "labels_sha256",
                "software",
                "joints",
            ]
            .contains(&k.as_str())
            {
                extra.insert(k.clone(), v.clone());
            }
        }
        let meta = ClipMeta {
            clip_id: get("clip_id")?,
            category: get("category")?,
            object_id: get("object_id")?,
            take: get("take")?,
            split: get("split")?,
            labels_sha256: get("labels_sha256")?,
            software: get("software")?,
            extra,
        };
        for name in st.names() {
            if !CLIP_TENSORS.contains(&name) {
                return Err(CorpusError::clip(path, name, "unknown tensor"));
            }
        }
        let tensor = |name: &str, dtype: Dtype, rank: usize| {
            let view = st
                .tensor(name)
                .map_err(|_| CorpusError::clip(path, name, "missing tensor"))?;
            if view.dtype() != dtype {
                return Err(CorpusError::clip(
                    path,
                    name,
                    format!("dtype {} is not {dtype}", view.dtype()),
                ));
            }
            if view.shape().len() != rank {
                return Err(CorpusError::clip(
                    path,
                    name,
                    format!("shape {:?} is not of rank {rank}", view.shape()),
                ));
            }
            Ok(view)
        };
        let points = tensor("points", Dtype::F32, 3)?;
        let (t, n) = (points.shape()[0], points.shape()[1]);
        if points.shape()[2] != 3 {
            return Err(CorpusError::clip(
                path,
                "points",
                format!("shape {:?} is not [T, N, 3]", points.shape()),
            ));
        }
        let j = joints_meta.len();
        let expect = |view: &safetensors::tensor::TensorView<'_>, name: &str, shape: &[usize]| {
            if view.shape() == shape {
                Ok(())
            } else {
                Err(CorpusError::clip(
                    path,
                    name,
                    format!(
                        "shape {:?} is not {shape:?} (T = {t} frames, J = {j} joints in __metadata__.joints)",
                        view.shape()
                    ),
                ))
            }
        };
        let times = tensor("frame_time_ns", Dtype::I64, 1)?;
        expect(&times, "frame_time_ns", &[t])?;
        let params = tensor("joint_params", Dtype::F32, 2)?;
        expect(&params, "joint_params", &[j, 7])?;
        let states = tensor("joint_states", Dtype::F32, 2)?;
        expect(&states, "joint_states", &[t, j])?;
        let range = tensor("joint_range", Dtype::F32, 2)?;
        expect(&range, "joint_range", &[j, 2])?;
        let onset = tensor("joint_onset_frame", Dtype::I64, 1)?;
        expect(&onset, "joint_onset_frame", &[j])?;

        let f32s = |data: &[u8]| -> Vec<f32> {
            data.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        let i64s = |data: &[u8]| -> Vec<i64> {
            data.chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect()
        };
        let p = f32s(points.data());
        let params = f32s(params.data());
        let range = f32s(range.data());
        let onset = i64s(onset.data());
        let mut joints = Vec::with_capacity(j);
        for (k, m) in joints_meta.into_iter().enumerate() {
            let row = &params[k * 7..k * 7 + 7];
            let kind = ClipJointKind::from_code(row[6]).ok_or_else(|| {
                CorpusError::clip(
                    path,
                    format!("joint_params[{k}, 6]"),
                    format!(
                        "joint type {} is neither 0 (revolute) nor 1 (prismatic)",
                        row[6]
                    ),
                )
            })?;
            let onset_frame = usize::try_from(onset[k])
                .ok()
                .filter(|&o| o < t.max(1))
                .ok_or_else(|| {
                    CorpusError::clip(
                        path,
                        format!("joint_onset_frame[{k}]"),
                        format!("{} is not a frame index in 0..{t}", onset[k]),
                    )
                })?;
            joints.push(ClipJoint {
                name: m.name,
                parent: m.parent,
                child: m.child,
                kind,
                axis: [row[0], row[1], row[2]],
                anchor_m: [row[3], row[4], row[5]],
                range: [range[2 * k], range[2 * k + 1]],
                onset_frame,
                axis_sigma_deg: m.axis_sigma_deg,
                anchor_sigma_mm: m.anchor_sigma_mm,
            });
        }
        Ok(Self {
            meta,
            frames: t,
            points_per_frame: n,
            points: p.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            frame_time_ns: i64s(times.data()),
            joints,
            states: f32s(states.data()),
        })
    }

    /// The points of frame `t` (`N` of them).
    #[must_use]
    pub fn frame_points(&self, t: usize) -> &[[f32; 3]] {
        &self.points[t * self.points_per_frame..(t + 1) * self.points_per_frame]
    }

    /// The state of joint `j` at frame `t`.
    #[must_use]
    pub fn state(&self, t: usize, j: usize) -> f32 {
        self.states[t * self.joints.len() + j]
    }

    /// The first value that is not finite, as `(field, index)`.
    #[must_use]
    pub fn first_non_finite(&self) -> Option<(&'static str, usize)> {
        if let Some(i) = self
            .points
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            return Some(("points", i));
        }
        if let Some(i) = self.states.iter().position(|v| !v.is_finite()) {
            return Some(("joint_states", i));
        }
        for (k, j) in self.joints.iter().enumerate() {
            if j.axis
                .iter()
                .chain(&j.anchor_m)
                .chain(&j.range)
                .any(|v| !v.is_finite())
            {
                return Some(("joint_params", k));
            }
        }
        None
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small clip with two joints.
    pub(crate) fn sample_clip() -> Clip {
        let (t, n) = (4, 5);
        let points = (0..t * n)
            .map(|i| [i as f32 * 0.01, -(i as f32) * 0.002, 1.0 + i as f32 * 0.001])
            .collect();
        let joints = vec![
            ClipJoint {
                name: "base_to_door".into(),
                parent: "base".into(),
                child: "door".into(),
                kind: ClipJointKind::Revolute,
                axis: [0.0, -1.0, 0.0],
                anchor_m: [0.2, 0.1, 1.4],
                range: [0.0, 1.2],
                onset_frame: 1,
                axis_sigma_deg: 0.3,
                anchor_sigma_mm: 1.5,
            },
            ClipJoint {
                name: "base_to_drawer".into(),
                parent: "base".into(),
                child: "drawer".into(),
                kind: ClipJointKind::Prismatic,
                axis: [0.0, 0.0, -1.0],
                anchor_m: [-0.1, 0.3, 1.3],
                range: [-0.01, 0.25],
                onset_frame: 2,
                axis_sigma_deg: 0.2,
                anchor_sigma_mm: 0.0,
            },
        ];
        let states = vec![0.0, 0.0, 0.5, 0.0, 1.2, 0.1, 0.9, 0.25];
        Clip {
            meta: ClipMeta {
                clip_id: "microwave-0001_take001".into(),
                category: "microwave".into(),
                object_id: "microwave-0001".into(),
                take: "microwave-0001_take001.mcap".into(),
                split: "train".into(),
                labels_sha256: "ab".repeat(32),
                software: "pokenet test".into(),
                extra: BTreeMap::from([("sampling.seed".into(), "7".into())]),
            },
            frames: t,
            points_per_frame: n,
            points,
            frame_time_ns: vec![0, 100_000_000, 200_000_000, 300_000_000],
            joints,
            states,
        }
    }

    #[test]
    fn clip_round_trips_through_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        let clip = sample_clip();
        clip.write(&path).unwrap();
        let back = Clip::read(&path).unwrap();
        assert_eq!(back, clip);
        // Deterministic bytes.
        assert_eq!(std::fs::read(&path).unwrap(), clip.to_bytes());
    }

    #[test]
    fn clip_file_is_what_the_safetensors_writer_writes_up_to_key_order() {
        let clip = sample_clip();
        let ours = clip.to_bytes();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = Vec::new();
        let tensors = clip.tensors();
        let mut views = views;
        for t in &tensors {
            views.push((
                t.name.to_owned(),
                safetensors::tensor::TensorView::new(t.dtype, t.shape.clone(), &t.data).unwrap(),
            ));
        }
        let theirs =
            safetensors::serialize(views, Some(clip.metadata().into_iter().collect())).unwrap();
        let header = |b: &[u8]| {
            let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
            let v: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
            (v, b[8 + n..].to_vec())
        };
        assert_eq!(header(&ours), header(&theirs));
    }

    #[test]
    fn a_clip_of_another_version_is_refused_naming_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v2.safetensors");
        let mut clip = sample_clip();
        clip.meta.extra.clear();
        let mut bytes = clip.to_bytes();
        let key = b"\"format_version\":\"1\"";
        let at = bytes.windows(key.len()).position(|w| w == key).unwrap();
        bytes[at + key.len() - 2] = b'2';
        std::fs::write(&path, &bytes).unwrap();
        let e = Clip::read(&path).unwrap_err().to_string();
        assert!(e.contains("__metadata__.format_version"), "{e}");
        assert!(e.contains("v2.safetensors"), "{e}");
        assert!(e.contains("version 2"), "{e}");
    }

    #[test]
    fn a_truncated_clip_or_inconsistent_sizes_are_refused_naming_the_field() {
        let clip = sample_clip();
        let bytes = clip.to_bytes();
        let e = Clip::from_bytes(&bytes[..bytes.len() - 4], Path::new("x.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.safetensors") && e.contains("header"), "{e}");
        let mut c = clip;
        c.states.pop();
        let e = c
            .write(Path::new("/nonexistent/y.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("joint_states"), "{e}");
    }
}
