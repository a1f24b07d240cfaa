//! Export to the official PokeNet implementation's layout: one folder per clip,
//! `<category>_<index>/point_cloud_000000.pcd …` (binary PCD v0.7, x y z float32, camera frame,
//! metres) and `meta.json` = `{"joint_count", "joint_params", "joint_deltas"}`.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use crate::{Clip, Corpus, CorpusError, write_atomic};

/// A PCD v0.7 file of points (`FIELDS x y z`, `SIZE 4`, `TYPE F`, `DATA binary`,
/// little-endian), as PCL and `Open3D` read it.
#[must_use]
pub fn pcd_bytes(points: &[[f32; 3]]) -> Vec<u8> {
    let n = points.len();
    let mut out = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    .into_bytes();
    out.reserve(n * 12);
    for p in points {
        for v in p {
            out.extend(v.to_le_bytes());
        }
    }
    out
}

/// `meta.json` of one clip.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OfficialMeta {
    /// J.
    pub joint_count: usize,
    /// `pad` rows of `(dx, dy, dz, px, py, pz, type)`, rows past J all −1.
    pub joint_params: Vec<[f32; 7]>,
    /// T rows of `pad` states (radians or metres, zero at frame 0; 0 past J).
    pub joint_deltas: Vec<Vec<f32>>,
}

/// The `meta.json` of a clip with `pad` joint rows (at least J).
#[must_use]
pub fn official_meta(clip: &Clip, pad: usize) -> OfficialMeta {
    let j = clip.joints.len();
    let pad = pad.max(j);
    let mut params: Vec<[f32; 7]> = clip
        .joints
        .iter()
        .map(|c| {
            [
                c.axis[0],
                c.axis[1],
                c.axis[2],
                c.anchor_m[0],
                c.anchor_m[1],
                c.anchor_m[2],
                c.kind.code(),
            ]
        })
        .collect();
    params.resize(pad, [-1.0; 7]);
    let deltas = (0..clip.frames)
        .map(|t| {
            let mut row: Vec<f32> = (0..j).map(|k| clip.state(t, k)).collect();
            row.resize(pad, 0.0);
            row
        })
        .collect();
    OfficialMeta {
        joint_count: j,
        joint_params: params,
        joint_deltas: deltas,
    }
}

/// What an export wrote.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ExportReport {
    /// Folders written, by clip id.
    pub folders: BTreeMap<String, String>,
    /// Files written.
    pub files: usize,
}

/// Writes the official layout of a corpus (or one split of it) into `out`: per clip a folder
/// `<category>_<index>` (index counting the category's clips in clip-id order from 0), and
/// beside them `splits.json` (split → folders) and `clips.json` (folder → clip id).
pub fn export_official(
    root: &Path,
    out: &Path,
    split: Option<&str>,
    pad: usize,
) -> Result<ExportReport, CorpusError> {
    let corpus = Corpus::open(root)?;
    let mut report = ExportReport::default();
    let mut counters: BTreeMap<String, usize> = BTreeMap::new();
    let mut splits: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut clips_json: BTreeMap<String, String> = BTreeMap::new();
    for e in corpus.clips(split) {
        let clip = corpus.read_clip(e)?;
        let index = counters.entry(e.category.clone()).or_insert(0);
        let folder = format!("{}_{index}", e.category);
        *index += 1;
        let dir = out.join(&folder);
        std::fs::create_dir_all(&dir).map_err(CorpusError::io("creating folder", &dir))?;
        for t in 0..clip.frames {
            write_atomic(
                &dir.join(format!("point_cloud_{t:06}.pcd")),
                &pcd_bytes(clip.frame_points(t)),
            )?;
            report.files += 1;
        }
        let meta = serde_json::to_vec_pretty(&official_meta(&clip, pad)).unwrap_or_default();
        write_atomic(&dir.join("meta.json"), &meta)?;
        report.files += 1;
        splits
            .entry(e.split.clone())
            .or_default()
            .push(folder.clone());
        clips_json.insert(folder.clone(), e.id.clone());
        report.folders.insert(e.id.clone(), folder);
    }
    for (name, value) in [
        ("splits.json", serde_json::to_vec_pretty(&splits)),
        ("clips.json", serde_json::to_vec_pretty(&clips_json)),
    ] {
        write_atomic(&out.join(name), &value.unwrap_or_default())?;
        report.files += 1;
    }
    Ok(report)
}
