//! Writing a corpus folder's index files: `manifest.json`, `SHA256SUMS`, `DATASET_CARD.md`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{
    CARD_FILE, CLIPS_DIR, Clip, ClipEntry, ClipJointKind, CorpusError, MANIFEST_FILE, Manifest,
    SUMS_FILE, sha256_file, write_atomic,
};

/// Metadata key of a clip holding the SHA-256 of the settings it was packed with.
pub const SETTINGS_KEY: &str = "pack.settings_sha256";

/// The settings' checksum written into every clip, so a resumed pack redoes clips made with
/// other settings.
#[must_use]
pub fn settings_sha256(pack: &crate::PackOptions, splits: &crate::SplitOptions) -> String {
    crate::sha256_hex(&serde_json::to_vec(&(pack, splits)).unwrap_or_default())
}

/// The path of a clip inside a corpus, relative to its root.
#[must_use]
pub fn clip_rel_path(clip_id: &str) -> String {
    format!("{CLIPS_DIR}/{clip_id}.safetensors")
}

/// The manifest entry of a clip file.
pub fn entry_of(clip: &Clip, file: &Path) -> Result<ClipEntry, CorpusError> {
    let bytes = std::fs::metadata(file)
        .map_err(CorpusError::io("reading", file))?
        .len();
    Ok(ClipEntry {
        id: clip.meta.clip_id.clone(),
        path: clip_rel_path(&clip.meta.clip_id),
        category: clip.meta.category.clone(),
        object_id: clip.meta.object_id.clone(),
        take: clip.meta.take.clone(),
        split: clip.meta.split.clone(),
        joints: clip.joints.len(),
        revolute: clip
            .joints
            .iter()
            .filter(|j| j.kind == ClipJointKind::Revolute)
            .count(),
        source_frames: clip
            .meta
            .extra
            .get("source.labelled_frames")
            .and_then(|s| s.parse().ok())
            .unwrap_or(0),
        sha256: sha256_file(file)?,
        bytes,
    })
}

/// Measured quality of the corpus's labels and crops, where the takes have the virtual lab's
/// truth beside them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QualitySummary {
    /// Clips checked against the truth.
    pub clips_checked: usize,
    /// Kept points on the object or the hand, all checked clips.
    pub crop_precision: Option<f64>,
    /// The object's visible points kept, all checked clips.
    pub crop_recall: Option<f64>,
    /// Lowest per-clip precision.
    pub crop_precision_min: Option<f64>,
    /// Lowest per-clip recall.
    pub crop_recall_min: Option<f64>,
    /// Median axis error of the labels, degrees.
    pub label_axis_deg_median: Option<f64>,
    /// Median anchor error of the labels (revolute joints), millimetres.
    pub label_anchor_mm_median: Option<f64>,
    /// Joint types right, share of joints.
    pub label_type_accuracy: Option<f64>,
}

fn get_f64(clip: &Clip, key: &str) -> Option<f64> {
    clip.meta.extra.get(key).and_then(|s| s.parse().ok())
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// Aggregates the `check.*` metadata of clips.
#[must_use]
pub fn quality_summary(clips: &[Clip]) -> QualitySummary {
    let mut q = QualitySummary::default();
    let (mut on, mut kept, mut vis_kept, mut vis) = (0.0, 0.0, 0.0, 0.0);
    let (mut pmin, mut rmin) = (f64::INFINITY, f64::INFINITY);
    let mut axis = Vec::new();
    let mut anchor = Vec::new();
    let (mut types_ok, mut types) = (0usize, 0usize);
    for c in clips {
        if let (Some(k), Some(o), Some(v)) = (
            get_f64(c, "check.kept_points"),
            get_f64(c, "check.kept_on_object_or_hand"),
            get_f64(c, "check.visible_object_points"),
        ) {
            q.clips_checked += 1;
            let vk = get_f64(c, "check.visible_object_kept").unwrap_or(0.0);
            kept += k;
            on += o;
            vis += v;
            vis_kept += vk;
            pmin = pmin.min(o / k.max(1.0));
            rmin = rmin.min(vk / v.max(1.0));
        }
        if let Some(errors) = c.meta.extra.get("check.label_errors")
            && let Ok(rows) = serde_json::from_str::<Vec<LabelError>>(errors)
        {
            for r in rows {
                types += 1;
                types_ok += usize::from(r.type_ok);
                axis.extend(r.axis_deg);
                anchor.extend(r.anchor_mm);
            }
        }
    }
    if q.clips_checked > 0 {
        q.crop_precision = Some(on / kept.max(1.0));
        q.crop_recall = Some(vis_kept / vis.max(1.0));
        q.crop_precision_min = Some(pmin);
        q.crop_recall_min = Some(rmin);
    }
    q.label_axis_deg_median = median(axis);
    q.label_anchor_mm_median = median(anchor);
    if types > 0 {
        q.label_type_accuracy = Some(types_ok as f64 / types as f64);
    }
    q
}

/// One joint's label error against the truth (stored in a clip's `check.label_errors`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelError {
    /// True joint name.
    pub joint: String,
    /// Labelled with the right type.
    pub type_ok: bool,
    /// Axis error, degrees.
    pub axis_deg: Option<f64>,
    /// Anchor error (revolute), millimetres.
    pub anchor_mm: Option<f64>,
}

/// Writes `manifest.json`, `DATASET_CARD.md` and `SHA256SUMS` (last, covering the other two
/// and every clip) for `entries`, atomically each.
pub fn write_index(root: &Path, manifest: &Manifest, clips: &[Clip]) -> Result<(), CorpusError> {
    write_atomic(&root.join(MANIFEST_FILE), &manifest.to_json())?;
    let card = dataset_card(manifest, clips);
    write_atomic(&root.join(CARD_FILE), card.as_bytes())?;
    let mut lines: BTreeMap<String, String> = BTreeMap::new();
    for e in &manifest.clips {
        lines.insert(e.path.clone(), e.sha256.clone());
    }
    for f in [MANIFEST_FILE, CARD_FILE] {
        lines.insert(f.into(), sha256_file(&root.join(f))?);
    }
    let sums: String = lines
        .iter()
        .map(|(path, sha)| format!("{sha}  {path}\n"))
        .collect();
    write_atomic(&root.join(SUMS_FILE), sums.as_bytes())
}

/// The generated dataset card.
#[must_use]
pub fn dataset_card(m: &Manifest, clips: &[Clip]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Dataset card: pokenet corpus\n");
    let _ = writeln!(
        s,
        "Written by {} (corpus format `{}` v{}). Licence: **{}**.\n",
        m.tool_version, m.format, m.format_version, m.licence
    );
    let _ = writeln!(s, "## Contents\n");
    let frames = m.frames_per_clip * m.clips.len();
    let _ = writeln!(
        s,
        "{} clips of {} objects in {} categories; every clip has T = {} frames of N = {} points ({} frames, {} points in all).\n",
        m.clips.len(),
        m.objects.len(),
        m.categories.len(),
        m.frames_per_clip,
        m.points_per_frame,
        frames,
        frames * m.points_per_frame
    );
    let splits: Vec<&String> = m.splits.clips.keys().collect();
    let _ = write!(s, "| category | objects | clips |");
    for sp in &splits {
        let _ = write!(s, " {sp} |");
    }
    let _ = writeln!(s, " revolute joints | prismatic joints |");
    let _ = write!(s, "|---|---:|---:|");
    for _ in &splits {
        let _ = write!(s, "---:|");
    }
    let _ = writeln!(s, "---:|---:|");
    for c in &m.categories {
        let of: Vec<&ClipEntry> = m.clips.iter().filter(|e| e.category == c.name).collect();
        let _ = write!(s, "| {} | {} | {} |", c.name, c.objects, c.clips);
        for sp in &splits {
            let _ = write!(s, " {} |", of.iter().filter(|e| &&e.split == sp).count());
        }
        let rev: usize = of.iter().map(|e| e.revolute).sum();
        let all: usize = of.iter().map(|e| e.joints).sum();
        let _ = writeln!(s, " {rev} | {} |", all - rev);
    }
    let _ = writeln!(s, "\n## Splits\n\n{}.\n", m.splits.rule);
    for (sp, n) in &m.splits.clips {
        let _ = writeln!(
            s,
            "- `{sp}`: {n} clips, {} objects",
            m.splits.objects.get(sp).copied().unwrap_or(0)
        );
    }
    let _ = writeln!(s, "\n## Sensor and rig\n");
    let mut sensors: BTreeMap<String, usize> = BTreeMap::new();
    for c in clips {
        let key = format!(
            "stream `{}`, rig `{}`, intrinsics {}",
            c.meta
                .extra
                .get("sensor.stream")
                .map_or("?", String::as_str),
            c.meta
                .extra
                .get("source.rig_id")
                .map_or("?", String::as_str),
            c.meta
                .extra
                .get("sensor.intrinsics")
                .map_or("?", String::as_str)
        );
        *sensors.entry(key).or_insert(0) += 1;
    }
    for (k, n) in &sensors {
        let _ = writeln!(s, "- {k}: {n} clips");
    }
    let p = &m.pack;
    let _ = writeln!(
        s,
        "\nPoints are the depth camera's readings back-projected through its calibration (Brown–Conrady distortion inverted per pixel), in metres in the depth camera's optical frame (x right, y down, z forward), readings at {} m or more dropped.\n",
        p.crop.max_depth_m
    );
    let _ = writeln!(s, "## How clips were made\n");
    let _ = writeln!(
        s,
        "- **Crop**: a ball around the labelled joint anchors with the object's diagonal plus {} m as radius; the room's planes (RANSAC planes of the first frame: the support facing up with the object on it, walls with the object in front; wider than the object could be or with nothing seen behind them) removed with everything behind them, in a band that follows the depth noise measured on each plane and shrinks, in a frame's 3 cm cells of the plane whose points stand clearly above it, to half the noise (a thin object lying on its support stays); a wall the object is set into keeps the rectangle of its opening, found from the first frame's cells that stand off the wall and partly behind it; isolated points (fewer than {} in their {} m voxel and its neighbours) removed; connected clusters at the object kept, and clusters of at least {} points near it (the demonstrator's hand and arm) kept too.",
        p.crop.margin_m, p.crop.min_neighbours, p.crop.voxel_m, p.crop.min_cluster_points
    );
    let _ = writeln!(
        s,
        "- **Frames**: from {:.1} s before the first operation to {:.1} s after the last one, T evenly spaced frames (every operation inside the clip).",
        crate::LEAD_NS as f64 * 1e-9,
        crate::LEAD_NS as f64 * 1e-9
    );
    let _ = writeln!(
        s,
        "- **Points**: N drawn uniformly without replacement per frame (seed {}, with the clip id and frame); frames with fewer points repeat some.",
        p.seed
    );
    let _ = writeln!(s, "\n## Labels\n");
    let software: BTreeMap<&str, usize> = clips.iter().fold(BTreeMap::new(), |mut acc, c| {
        *acc.entry(
            c.meta
                .extra
                .get("labels.software")
                .map_or("?", String::as_str),
        )
        .or_insert(0) += 1;
        acc
    });
    let _ = writeln!(
        s,
        "Labels come from `pokenet annotate` (ArUco markers on every link tracked by two calibrated cameras, screw-axis fit per joint): type, axis, anchor, per-frame state, observed range (what the demonstration showed, not the mechanism's limits) and the order of first operation. Labelled by:"
    );
    for (k, n) in &software {
        let _ = writeln!(s, "- {k}: {n} clips");
    }
    let sig = |f: &dyn Fn(&crate::ClipJoint) -> f32| {
        median(
            clips
                .iter()
                .flat_map(|c| c.joints.iter().map(|j| f64::from(f(j))))
                .collect(),
        )
    };
    if let (Some(a), Some(b)) = (sig(&|j| j.axis_sigma_deg), sig(&|j| j.anchor_sigma_mm)) {
        let _ = writeln!(
            s,
            "\nThe annotation's own 1σ (median over joints): axis {a:.2}°, anchor {b:.1} mm."
        );
    }
    let q = quality_summary(clips);
    let _ = writeln!(s, "\n## Measured accuracy\n");
    if q.clips_checked == 0 && q.label_type_accuracy.is_none() {
        let _ = writeln!(
            s,
            "No take of this corpus has ground truth beside it (real recordings): no measured figure."
        );
    } else {
        let f = |v: Option<f64>, scale: f64, d: usize| {
            v.map_or_else(|| "-".into(), |v| format!("{:.d$}", v * scale))
        };
        let _ = writeln!(
            s,
            "Against the virtual lab's truth ({} clips checked):\n\n| figure | value |\n|---|---:|\n| crop: kept points on the object or the hand | {} % (lowest clip {} %) |\n| crop: object's visible points kept | {} % (lowest clip {} %) |\n| labels: joint types right | {} % |\n| labels: axis error, median | {} ° |\n| labels: anchor error (revolute), median | {} mm |",
            q.clips_checked,
            f(q.crop_precision, 100.0, 1),
            f(q.crop_precision_min, 100.0, 1),
            f(q.crop_recall, 100.0, 1),
            f(q.crop_recall_min, 100.0, 1),
            f(q.label_type_accuracy, 100.0, 1),
            f(q.label_axis_deg_median, 1.0, 2),
            f(q.label_anchor_mm_median, 1.0, 1)
        );
    }
    let _ = writeln!(s, "\n## Known limitations\n");
    let _ = writeln!(
        s,
        "- One depth camera per clip; points carry no colour.\n- Observed ranges are what the demonstration showed, not mechanical limits.\n- The crop keeps the demonstrator's hand and arm where they are inside the object's region, on purpose (the model learns from the interaction); it may keep small bits of the support next to the object and lose a centimetre of the object where it touches the support.\n- The crop relies on the labelled anchors lying on the object: a badly labelled take is badly cropped. Measured weak cases on virtual-lab takes (66 takes, `sim --seed` 1000, 2000, 3000): a thin object (a laptop) on a support seen at a grazing angle loses much of itself with the support's band (69-73 % recall on three of six laptops), a window seen obliquely keeps strips of the wall at the frame's edges (88 % precision on one take), and one fridge keeps some of the room (92 % precision).\n- Marker tracking accuracy limits the labels; the annotation's 1σ is in each clip (`__metadata__.joints`).\n- Virtual-lab takes are synthetic: the room is a floor, walls and a table."
    );
    let _ = writeln!(s, "\n## Files\n");
    let _ = writeln!(
        s,
        "`manifest.json` (counts, splits, settings, every clip with its SHA-256), `SHA256SUMS` (`sha256sum -c SHA256SUMS`), `clips/<clip_id>.safetensors` (format `pokenet.clip` v1: `points` [T, N, 3], `frame_time_ns` [T], `joint_params` [J, 7], `joint_states` [T, J], `joint_range` [J, 2], `joint_onset_frame` [J]; loadable with numpy alone, see the format's documentation). `pokenet corpus verify` checks everything."
    );
    s
}
