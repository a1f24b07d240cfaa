//! `verify`: every check a downloader of the corpus would want.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{
    CARD_FILE, CLIPS_DIR, Clip, Corpus, CorpusError, MANIFEST_FILE, Manifest, SUMS_FILE,
    sha256_file,
};

/// One problem found.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Problem {
    /// The file (relative to the corpus root).
    pub file: String,
    /// The field or check (`sha256`, `points`, `split`, …).
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

/// What `verify` found.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VerifyReport {
    /// Files whose checksum was checked.
    pub files_checked: usize,
    /// Clips read and checked.
    pub clips_checked: usize,
    /// Everything wrong (empty: the corpus is sound).
    pub problems: Vec<Problem>,
}

impl VerifyReport {
    fn add(&mut self, file: &str, field: &str, reason: impl Into<String>) {
        self.problems.push(Problem {
            file: file.into(),
            field: field.into(),
            reason: reason.into(),
        });
    }

    /// No problem.
    #[must_use]
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Checks a corpus folder: the manifest (format, version, schema), `SHA256SUMS` against every
/// file and the manifest's own checksums, no file missing or unlisted, every clip's schema,
/// finite values, unit axes, states zero at frame 0 and inside their range, sizes and
/// metadata agreeing with the manifest, the counts and splits recomputed from the clips.
/// A manifest that cannot be read is an error; everything else is a listed problem.
pub fn verify(root: &Path) -> Result<VerifyReport, CorpusError> {
    let corpus = Corpus::open(root)?;
    let m = &corpus.manifest;
    let mut r = VerifyReport::default();
    // Checksums.
    let sums_path = root.join(SUMS_FILE);
    let mut listed: BTreeMap<String, String> = BTreeMap::new();
    match std::fs::read_to_string(&sums_path) {
        Ok(text) => {
            for (n, line) in text.lines().enumerate() {
                match line.split_once("  ") {
                    Some((sha, file)) if sha.len() == 64 => {
                        listed.insert(file.to_owned(), sha.to_owned());
                    }
                    _ => r.add(
                        SUMS_FILE,
                        &format!("line {}", n + 1),
                        format!("not `<sha256>  <path>`: {line:?}"),
                    ),
                }
            }
        }
        Err(e) => r.add(SUMS_FILE, "file", format!("cannot be read: {e}")),
    }
    for f in [MANIFEST_FILE, CARD_FILE] {
        if !listed.contains_key(f) {
            r.add(SUMS_FILE, f, "not listed");
        }
    }
    for e in &m.clips {
        match listed.get(&e.path) {
            None => r.add(SUMS_FILE, &e.path, "clip of the manifest not listed"),
            Some(sha) if *sha != e.sha256 => r.add(
                MANIFEST_FILE,
                &format!("clips[{}].sha256", e.id),
                format!("{} but SHA256SUMS says {sha}", e.sha256),
            ),
            Some(_) => {}
        }
    }
    for (file, sha) in &listed {
        let path = root.join(file);
        if !path.exists() {
            r.add(file, "file", "missing");
            continue;
        }
        r.files_checked += 1;
        match sha256_file(&path) {
            Ok(found) if found == *sha => {}
            Ok(found) => r.add(file, "sha256", format!("expected {sha}, found {found}")),
            Err(e) => r.add(file, "file", e.to_string()),
        }
    }
    if let Ok(dir) = std::fs::read_dir(root.join(CLIPS_DIR)) {
        let known: BTreeSet<&str> = m.clips.iter().map(|e| e.path.as_str()).collect();
        for f in dir.filter_map(Result::ok) {
            let rel = format!("{CLIPS_DIR}/{}", f.file_name().to_string_lossy());
            if !known.contains(rel.as_str()) {
                r.add(&rel, "file", "in clips/ but not in the manifest");
            }
        }
    }
    // Clips.
    let mut clips = Vec::new();
    for e in &m.clips {
        let path = corpus.clip_path(e);
        if !path.exists() {
            if !listed.contains_key(&e.path) {
                r.add(&e.path, "file", "missing");
            }
            continue;
        }
        let clip = match Clip::read(&path) {
            Ok(c) => c,
            Err(err) => {
                r.add(&e.path, "schema", err.to_string());
                continue;
            }
        };
        r.clips_checked += 1;
        check_clip(&clip, e, m, &mut r);
        clips.push((e.clone(), clip));
    }
    // Counts and splits, recomputed.
    let entries: Vec<_> = clips.iter().map(|(e, _)| e.clone()).collect();
    if entries.len() == m.clips.len() {
        let again = Manifest::new(
            entries,
            &m.pack,
            &m.splits.options,
            &m.licence,
            m.quality.clone(),
        );
        for (field, same) in [
            ("categories", again.categories == m.categories),
            ("objects", again.objects == m.objects),
            ("splits.clips", again.splits.clips == m.splits.clips),
            ("splits.objects", again.splits.objects == m.splits.objects),
        ] {
            if !same {
                r.add(MANIFEST_FILE, field, "does not match the clips");
            }
        }
    }
    let mut split_of_object: BTreeMap<&str, &str> = BTreeMap::new();
    for (e, _) in &clips {
        let want = m.splits.options.split_of(&e.category, &e.object_id);
        if e.split != want {
            r.add(
                &e.path,
                "split",
                format!("{} but the split rule gives {want}", e.split),
            );
        }
        if let Some(other) = split_of_object.insert(&e.object_id, &e.split)
            && other != e.split
        {
            r.add(
                &e.path,
                "split",
                format!("object {} is in {other} and {}", e.object_id, e.split),
            );
        }
    }
    Ok(r)
}

fn check_clip(c: &Clip, e: &crate::ClipEntry, m: &Manifest, r: &mut VerifyReport) {
    let f = e.path.as_str();
    for (field, ours, theirs) in [
        ("clip_id", &c.meta.clip_id, &e.id),
        ("category", &c.meta.category, &e.category),
        ("object_id", &c.meta.object_id, &e.object_id),
        ("split", &c.meta.split, &e.split),
        ("take", &c.meta.take, &e.take),
    ] {
        if ours != theirs {
            r.add(
                f,
                &format!("__metadata__.{field}"),
                format!("{ours:?} but the manifest says {theirs:?}"),
            );
        }
    }
    if c.frames != m.frames_per_clip || c.points_per_frame != m.points_per_frame {
        r.add(
            f,
            "points",
            format!(
                "[{}, {}, 3] but the corpus has T = {}, N = {}",
                c.frames, c.points_per_frame, m.frames_per_clip, m.points_per_frame
            ),
        );
    }
    if c.joints.len() != e.joints {
        r.add(
            f,
            "joint_params",
            format!("{} joints, the manifest says {}", c.joints.len(), e.joints),
        );
    }
    if let Some((field, i)) = c.first_non_finite() {
        r.add(f, field, format!("value {i} is not finite"));
    }
    if c.frame_time_ns.windows(2).any(|w| w[1] <= w[0])
        || c.frame_time_ns.first().is_some_and(|&t| t < 0)
    {
        r.add(f, "frame_time_ns", "not increasing from 0 or later");
    }
    for (k, j) in c.joints.iter().enumerate() {
        let norm = j.axis.iter().map(|v| v * v).sum::<f32>().sqrt();
        if (norm - 1.0).abs() > 1e-4 {
            r.add(
                f,
                &format!("joint_params[{k}]"),
                format!("axis norm {norm}"),
            );
        }
        if c.frames > 0 && c.state(0, k).abs() > 1e-6 {
            r.add(
                f,
                &format!("joint_states[0, {k}]"),
                "not zero at the first frame",
            );
        }
        for t in 0..c.frames {
            let s = c.state(t, k);
            if s < j.range[0] - 1e-5 || s > j.range[1] + 1e-5 {
                r.add(
                    f,
                    &format!("joint_states[{t}, {k}]"),
                    format!("{s} outside joint_range {:?}", j.range),
                );
                break;
            }
        }
    }
}
