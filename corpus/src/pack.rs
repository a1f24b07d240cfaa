//! One take and its labels to one clip.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Vector3;
use pokenet_annotate::{JointKind, Labels};
use pokenet_capture::{FrameImage, ObjectDescription, Take};
use pokenet_geom::StreamKind;
use serde::{Deserialize, Serialize};

use crate::cloud::DepthRays;
use crate::crop::{CropCounts, CropRegion, seeds_from_anchors};
use crate::sample::{sample_frames, sample_points};
use crate::{Clip, ClipJoint, ClipJointKind, ClipMeta, CorpusError, PackOptions, SplitOptions};

/// A take to pack: its recording and its `labels.json`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TakeSource {
    /// The recording (`*.mcap`).
    pub recording: PathBuf,
    /// Its labels (`labels.json`).
    pub labels: PathBuf,
}

impl TakeSource {
    /// The clip id of the take: its file stem.
    #[must_use]
    pub fn clip_id(&self) -> String {
        self.recording
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    }
}

/// Where the time of packing one take went, seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PackTiming {
    /// Reading the labels and opening the take.
    pub open_s: f64,
    /// Reading and decoding the recording up to the last frame needed.
    pub read_s: f64,
    /// Back-projection (rays once, then every frame).
    pub backproject_s: f64,
    /// Planning the region and cropping every frame.
    pub crop_s: f64,
    /// Point sampling, labels and the clip.
    pub assemble_s: f64,
}

impl PackTiming {
    /// The sum.
    #[must_use]
    pub fn total_s(&self) -> f64 {
        self.open_s + self.read_s + self.backproject_s + self.crop_s + self.assemble_s
    }
}

/// What packing one take did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipReport {
    /// The clip id.
    pub clip_id: String,
    /// The recording.
    pub recording: PathBuf,
    /// Indices of the sampled frames among the labels' frames.
    pub source_frames: Vec<usize>,
    /// Frames in the labels.
    pub labelled_frames: usize,
    /// Per sampled frame, the crop's counts.
    pub counts: Vec<CropCounts>,
    /// Room planes removed.
    pub planes: usize,
    /// Radius of the outer region, metres.
    pub region_radius_m: f64,
    /// Where the time went.
    pub timing: PackTiming,
    /// Things to know (no object size, few points).
    pub warnings: Vec<String>,
}

/// The pixels of one sampled frame, for checks against the renderer's labels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameDetail {
    /// The depth frame's timestamp, ns since the Unix epoch.
    pub timestamp_ns: u64,
    /// Pixel index (row-major) of every valid reading in range.
    pub pixels: Vec<u32>,
    /// Pixel index of every point the crop kept (before resampling).
    pub kept_pixels: Vec<u32>,
}

/// A packed take.
#[derive(Debug, Clone)]
pub struct PackedTake {
    /// The clip.
    pub clip: Clip,
    /// What was done.
    pub report: ClipReport,
    /// Per sampled frame, its pixels.
    pub detail: Vec<FrameDetail>,
}

fn take_err(path: &Path, reason: impl Into<String>) -> CorpusError {
    CorpusError::Take {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

/// The object description of a take: its attachment, else the file beside the recording.
fn object_of(take: &Take, recording: &Path) -> Option<ObjectDescription> {
    let name = &take.session().marker_layout;
    if name.is_empty() {
        return None;
    }
    if let Ok(bytes) = take.attachment(name)
        && let Ok(d) = ObjectDescription::from_yaml_str(&String::from_utf8_lossy(&bytes))
    {
        return Some(d);
    }
    let beside = recording
        .parent()
        .unwrap_or_else(|| Path::new("."))
        .join(name);
    ObjectDescription::load(beside).ok()
}

/// Packs one take: labels read and checked, frames sampled, depth back-projected, cropped,
/// resampled, labels moved to the clip's zero. See the crate docs.
pub fn pack_take(
    source: &TakeSource,
    splits: &SplitOptions,
    options: &PackOptions,
) -> Result<PackedTake, CorpusError> {
    options.validate()?;
    let t_open = Instant::now();
    let (labels, labels_sha256) = crate::labels::load_labels(&source.labels)?;
    pack_with_labels(source, &labels, labels_sha256, splits, options, t_open)
}

/// Packs one take with labels held in memory (as `pokenet_annotate::annotate_take` returns
/// them), exactly as [`pack_take`] packs them from a file: the same checks (errors about the
/// labels name `labels_origin`, e.g. the recording they were made from), and the clip's
/// `labels_sha256` is that of the labels' pretty JSON, the bytes `pokenet annotate take` writes.
pub fn pack_labelled_take(
    recording: &Path,
    labels: &Labels,
    labels_origin: &Path,
    splits: &SplitOptions,
    options: &PackOptions,
) -> Result<PackedTake, CorpusError> {
    options.validate()?;
    let t_open = Instant::now();
    crate::labels::check_labels(labels, labels_origin)?;
    let json = serde_json::to_vec_pretty(labels).map_err(|e| CorpusError::Labels {
        path: labels_origin.to_owned(),
        field: "file".into(),
        reason: format!("the labels do not serialise: {e}"),
    })?;
    let source = TakeSource {
        recording: recording.to_owned(),
        labels: labels_origin.to_owned(),
    };
    pack_with_labels(
        &source,
        labels,
        crate::sha256_hex(&json),
        splits,
        options,
        t_open,
    )
}

fn pack_with_labels(
    source: &TakeSource,
    labels: &Labels,
    labels_sha256: String,
    splits: &SplitOptions,
    options: &PackOptions,
    t_open: Instant,
) -> Result<PackedTake, CorpusError> {
    let recording = &source.recording;
    let take = Take::open(recording).map_err(|e| take_err(recording, e.to_string()))?;
    if labels.joints.iter().all(|j| j.kind == JointKind::Rigid) {
        return Err(CorpusError::Labels {
            path: source.labels.clone(),
            field: "joints".into(),
            reason: "no joint was labelled (nothing moved, or every fit was rigid): no clip".into(),
        });
    }
    let stream = take
        .stream(&labels.frame)
        .map_err(|_| CorpusError::Labels {
            path: source.labels.clone(),
            field: "frame".into(),
            reason: format!(
                "stream {:?} is not in the take {}",
                labels.frame,
                recording.display()
            ),
        })?;
    if stream.kind != StreamKind::Depth {
        return Err(CorpusError::Labels {
            path: source.labels.clone(),
            field: "frame".into(),
            reason: format!("stream {:?} is not a depth stream", labels.frame),
        });
    }
    let camera = take
        .rig()
        .camera(&labels.frame)
        .map_err(|e| take_err(recording, e.to_string()))?
        .clone();
    let session = take.session().clone();
    if session.object_id != labels.take.object_id {
        return Err(CorpusError::Labels {
            path: source.labels.clone(),
            field: "take.object_id".into(),
            reason: format!(
                "labels of {:?}, but the take films {:?}",
                labels.take.object_id, session.object_id
            ),
        });
    }
    let mut warnings = Vec::new();
    let size_m = match object_of(&take, recording).and_then(|d| d.size_m) {
        Some(s) => s,
        None => {
            let e = options.crop.default_extent_m;
            warnings.push(format!(
                "the object description has no size_m; the region assumes {e} m sides"
            ));
            [e; 3]
        }
    };
    let frames = sample_frames(labels, options.frames).map_err(|r| take_err(recording, r))?;
    let clip_id = source.clip_id();
    let mut timing = PackTiming {
        open_s: t_open.elapsed().as_secs_f64(),
        ..PackTiming::default()
    };

    // Depth frames at the sampled times (read up to the last one).
    let t_read = Instant::now();
    let mut wanted: HashMap<u64, usize> = frames
        .iter()
        .enumerate()
        .map(|(k, &f)| (labels.timestamps_ns[f], k))
        .collect();
    let mut depth: Vec<Option<Vec<u16>>> = vec![None; frames.len()];
    for frame in take.frames() {
        let frame = frame.map_err(|e| take_err(recording, e.to_string()))?;
        if frame.stream != labels.frame {
            continue;
        }
        if let Some(k) = wanted.remove(&frame.timestamp_ns) {
            if let FrameImage::Depth16 { data_mm, .. } = frame.image {
                depth[k] = Some(data_mm);
            }
            if wanted.is_empty() {
                break;
            }
        }
    }
    timing.read_s = t_read.elapsed().as_secs_f64();
    if let Some((ts, _)) = wanted.iter().min() {
        return Err(take_err(
            recording,
            format!(
                "no {} frame at {ts} ns, where the labels have one",
                labels.frame
            ),
        ));
    }

    let t_bp = Instant::now();
    let rays = DepthRays::new(&camera.intrinsics)?;
    let clouds: Vec<(Vec<[f32; 3]>, Vec<u32>)> = depth
        .iter()
        .map(|d| {
            rays.backproject(
                d.as_deref().unwrap_or(&[]),
                options.crop.min_depth_m,
                options.crop.max_depth_m,
            )
        })
        .collect();
    timing.backproject_s = t_bp.elapsed().as_secs_f64();

    let t_crop = Instant::now();
    let anchors: Vec<Vector3<f64>> = labels
        .joints
        .iter()
        .map(|j| Vector3::from(j.anchor_m))
        .collect();
    let seeds = seeds_from_anchors(&anchors);
    let region = CropRegion::plan(&seeds, size_m, &clouds[0].0, &options.crop);
    let mut kept_sets = Vec::with_capacity(frames.len());
    let mut counts = Vec::with_capacity(frames.len());
    for (k, (points, _)) in clouds.iter().enumerate() {
        let (kept, c) = region.crop(points, &options.crop);
        if kept.is_empty() {
            return Err(CorpusError::EmptyCrop {
                path: recording.clone(),
                frame: frames[k],
                points_in_view: c.in_view,
                points_in_region: c.in_region,
                points_kept: c.kept,
                hint: if c.in_view == 0 {
                    "the depth frame has no valid reading".into()
                } else if c.in_region == 0 {
                    "no reading near the labelled joints: do the labels belong to this take and its depth camera?".into()
                } else {
                    "everything near the object was taken for the room or for outliers".into()
                },
            });
        }
        kept_sets.push(kept);
        counts.push(c);
    }
    timing.crop_s = t_crop.elapsed().as_secs_f64();

    let t_asm = Instant::now();
    let n = options.points;
    let mut points = Vec::with_capacity(frames.len() * n);
    for (k, kept) in kept_sets.iter().enumerate() {
        if kept.len() < n {
            warnings.push(format!(
                "frame {}: {} points kept, fewer than {n}: some are repeated",
                frames[k],
                kept.len()
            ));
        }
        for i in sample_points(kept.len(), n, options.seed, &clip_id, k) {
            points.push(clouds[k].0[kept[i]]);
        }
    }
    let (joints, states, filled) = clip_labels(labels, &frames);
    let t0 = labels.timestamps_ns.first().copied().unwrap_or(0);
    let split = splits.split_of(&labels.take.category, &labels.take.object_id);
    let mut extra = BTreeMap::new();
    let i = &camera.intrinsics;
    for (k, v) in [
        ("sensor.stream", labels.frame.clone()),
        (
            "sensor.intrinsics",
            format!(
                "{{\"width_px\":{},\"height_px\":{},\"fx\":{},\"fy\":{},\"cx\":{},\"cy\":{},\"distortion\":{:?}}}",
                i.width_px,
                i.height_px,
                i.fx,
                i.fy,
                i.cx,
                i.cy,
                i.distortion.to_array()
            ),
        ),
        ("source.rig_id", session.rig_id.clone()),
        ("source.labelled_frames", labels.timestamps_ns.len().to_string()),
        (
            "source.frames",
            serde_json::to_string(&frames).unwrap_or_default(),
        ),
        ("crop.region_radius_m", format!("{:.4}", region.radius_m)),
        ("crop.planes", region.planes.len().to_string()),
        (
            "crop.kept_points",
            serde_json::to_string(&counts.iter().map(|c| c.kept).collect::<Vec<_>>()).unwrap_or_default(),
        ),
        ("sampling.seed", options.seed.to_string()),
        ("labels.software", labels.software.clone()),
        ("labels.interpolated_states", filled.to_string()),
        (crate::SETTINGS_KEY, crate::settings_sha256(options, splits)),
        (
            "sampling.method",
            "frames: operations window, evenly spaced; points: uniform without replacement (repeats when fewer)".into(),
        ),
    ] {
        extra.insert(k.to_owned(), v);
    }
    if let Some(g) = region.gravity() {
        extra.insert(
            crate::GRAVITY_KEY.into(),
            format!("[{:.6},{:.6},{:.6}]", g.x, g.y, g.z),
        );
        extra.insert("gravity_source".into(), "support plane".into());
    }
    let clip = Clip {
        meta: ClipMeta {
            clip_id: clip_id.clone(),
            category: labels.take.category.clone(),
            object_id: labels.take.object_id.clone(),
            take: recording
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            split: split.into(),
            labels_sha256,
            software: crate::SOFTWARE.into(),
            extra,
        },
        frames: frames.len(),
        points_per_frame: n,
        points,
        frame_time_ns: frames
            .iter()
            .map(|&f| (labels.timestamps_ns[f] - t0) as i64)
            .collect(),
        joints,
        states,
    };
    clip.check(recording)?;
    timing.assemble_s = t_asm.elapsed().as_secs_f64();
    let detail = frames
        .iter()
        .enumerate()
        .map(|(k, &f)| FrameDetail {
            timestamp_ns: labels.timestamps_ns[f],
            pixels: clouds[k].1.clone(),
            kept_pixels: kept_sets[k].iter().map(|&i| clouds[k].1[i]).collect(),
        })
        .collect();
    Ok(PackedTake {
        clip,
        report: ClipReport {
            clip_id,
            recording: recording.clone(),
            source_frames: frames,
            labelled_frames: labels.timestamps_ns.len(),
            counts,
            planes: region.planes.len(),
            region_radius_m: region.radius_m,
            timing,
            warnings,
        },
        detail,
    })
}

/// The clip's joints (in operation order) and states `[T, J]` for the sampled frames.
fn clip_labels(labels: &Labels, frames: &[usize]) -> (Vec<ClipJoint>, Vec<f32>, usize) {
    let (filled_states, _) = crate::sample::filled_states(labels);
    let mut filled = 0;
    let mut rows: Vec<usize> = labels
        .order
        .iter()
        .filter_map(|name| labels.joints.iter().position(|j| &j.name == name))
        .collect();
    for k in 0..labels.joints.len() {
        if !rows.contains(&k) {
            rows.push(k);
        }
    }
    // A rigid "joint" is no joint.
    rows.retain(|&k| labels.joints[k].kind != JointKind::Rigid);
    let ts = &labels.timestamps_ns;
    let (first, last) = (frames[0], frames[frames.len() - 1]);
    let mut joints = Vec::with_capacity(rows.len());
    let mut columns = Vec::with_capacity(rows.len());
    for &r in &rows {
        let j = &labels.joints[r];
        let states = &filled_states[r];
        filled += frames.iter().filter(|&&f| j.states[f].is_none()).count();
        let zero = states[first].unwrap_or(0.0);
        let col: Vec<f32> = frames
            .iter()
            .map(|&f| (states[f].unwrap_or(zero) - zero) as f32)
            .collect();
        // The observed range over every labelled frame of the clip's span.
        let (mut lo, mut hi) = (0.0f64, 0.0f64);
        for s in states[first..=last].iter().flatten() {
            lo = lo.min(s - zero);
            hi = hi.max(s - zero);
        }
        let onset_ns = j.operations.iter().map(|o| o.onset_ns).min();
        let onset_frame = match onset_ns {
            Some(o) => frames
                .iter()
                .position(|&f| ts[f] >= o)
                .unwrap_or(frames.len() - 1),
            None => col
                .iter()
                .position(|s| f64::from(s.abs()) > 3.0 * j.state_sigma)
                .unwrap_or(0),
        };
        joints.push(ClipJoint {
            name: j.name.clone(),
            parent: j.parent.clone(),
            child: j.child.clone(),
            kind: if j.kind == JointKind::Prismatic {
                ClipJointKind::Prismatic
            } else {
                ClipJointKind::Revolute
            },
            axis: j.axis.map(|v| v as f32),
            anchor_m: j.anchor_m.map(|v| v as f32),
            range: [lo as f32, hi as f32],
            onset_frame,
            axis_sigma_deg: j.axis_sigma_deg as f32,
            anchor_sigma_mm: j.anchor_sigma_mm as f32,
        });
        columns.push(col);
    }
    let mut states = Vec::with_capacity(frames.len() * rows.len());
    for k in 0..frames.len() {
        for c in &columns {
            states.push(c[k]);
        }
    }
    (joints, states, filled)
}
