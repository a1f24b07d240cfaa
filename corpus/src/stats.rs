//! `stats`: the corpus counted.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{ClipJointKind, Corpus, CorpusError};

/// Counts of one category.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CategoryStats {
    /// Category.
    pub name: String,
    /// Objects.
    pub objects: usize,
    /// Clips.
    pub clips: usize,
    /// Clips per split.
    pub by_split: BTreeMap<String, usize>,
    /// Revolute joints.
    pub revolute: usize,
    /// Prismatic joints.
    pub prismatic: usize,
}

/// The corpus counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Clips.
    pub clips: usize,
    /// Objects.
    pub objects: usize,
    /// T.
    pub frames_per_clip: usize,
    /// N.
    pub points_per_frame: usize,
    /// Frames in all.
    pub frames: usize,
    /// Bytes of the clip files.
    pub bytes: u64,
    /// Per category.
    pub categories: Vec<CategoryStats>,
    /// Clips per split.
    pub splits: BTreeMap<String, usize>,
    /// Clips by number of joints.
    pub joints_per_clip: BTreeMap<usize, usize>,
    /// Mean observed range of revolute joints, degrees.
    pub revolute_range_deg_mean: Option<f64>,
    /// Mean observed range of prismatic joints, centimetres.
    pub prismatic_range_cm_mean: Option<f64>,
    /// Mean clip duration, seconds.
    pub clip_duration_s_mean: Option<f64>,
    /// The manifest's measured quality.
    pub quality: crate::QualitySummary,
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Counts a corpus (reads every clip for the ranges and durations).
pub fn stats(root: &Path) -> Result<Stats, CorpusError> {
    let corpus = Corpus::open(root)?;
    let m = &corpus.manifest;
    let mut s = Stats {
        clips: m.clips.len(),
        objects: m.objects.len(),
        frames_per_clip: m.frames_per_clip,
        points_per_frame: m.points_per_frame,
        frames: m.clips.len() * m.frames_per_clip,
        bytes: m.clips.iter().map(|c| c.bytes).sum(),
        splits: m.splits.clips.clone(),
        quality: m.quality.clone(),
        ..Stats::default()
    };
    let mut cats: BTreeMap<String, CategoryStats> = BTreeMap::new();
    for c in &m.categories {
        cats.insert(
            c.name.clone(),
            CategoryStats {
                name: c.name.clone(),
                objects: c.objects,
                clips: c.clips,
                ..CategoryStats::default()
            },
        );
    }
    let (mut rev, mut pri, mut dur) = (Vec::new(), Vec::new(), Vec::new());
    for e in &m.clips {
        *s.joints_per_clip.entry(e.joints).or_insert(0) += 1;
        let cat = cats.entry(e.category.clone()).or_default();
        *cat.by_split.entry(e.split.clone()).or_insert(0) += 1;
        cat.revolute += e.revolute;
        cat.prismatic += e.joints - e.revolute;
        let clip = corpus.read_clip(e)?;
        for j in &clip.joints {
            let span = f64::from(j.range[1] - j.range[0]);
            match j.kind {
                ClipJointKind::Revolute => rev.push(span.to_degrees()),
                ClipJointKind::Prismatic => pri.push(span * 100.0),
            }
        }
        if let (Some(a), Some(b)) = (clip.frame_time_ns.first(), clip.frame_time_ns.last()) {
            dur.push((b - a) as f64 * 1e-9);
        }
    }
    s.categories = cats.into_values().collect();
    s.revolute_range_deg_mean = mean(&rev);
    s.prismatic_range_cm_mean = mean(&pri);
    s.clip_duration_s_mean = mean(&dur);
    Ok(s)
}
