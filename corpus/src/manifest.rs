//! The corpus folder: `manifest.json` ([`Manifest`], format [`CORPUS_FORMAT`]
//! v[`CORPUS_FORMAT_VERSION`]), `SHA256SUMS`, `DATASET_CARD.md` and `clips/`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::CorpusError;

/// `format` of `manifest.json`.
pub const CORPUS_FORMAT: &str = "pokenet.corpus";
/// `format_version` this build writes and reads.
pub const CORPUS_FORMAT_VERSION: u32 = 1;
/// The manifest's file name.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The checksum file's name (`sha256sum -c` reads it).
pub const SUMS_FILE: &str = "SHA256SUMS";
/// The dataset card's file name.
pub const CARD_FILE: &str = "DATASET_CARD.md";
/// The folder of the clip files.
pub const CLIPS_DIR: &str = "clips";

/// One clip of the corpus.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipEntry {
    /// Clip id (the file stem).
    pub id: String,
    /// Path relative to the corpus root (`clips/ID.safetensors`).
    pub path: String,
    /// Category.
    pub category: String,
    /// Object instance.
    pub object_id: String,
    /// The take it comes from (file name).
    pub take: String,
    /// `train`, `val`, `test` or `unseen`.
    pub split: String,
    /// Number of joints.
    pub joints: usize,
    /// Revolute joints among them.
    pub revolute: usize,
    /// Frame sets of the labelled take the clip was sampled from.
    pub source_frames: usize,
    /// SHA-256 of the clip file.
    pub sha256: String,
    /// Size of the clip file, bytes.
    pub bytes: u64,
}

/// Counts of one category.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CategoryEntry {
    /// Category name.
    pub name: String,
    /// Objects of the category.
    pub objects: usize,
    /// Clips of the category.
    pub clips: usize,
}

/// One object instance.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectEntry {
    /// Object id.
    pub id: String,
    /// Category.
    pub category: String,
    /// Its split (every clip of an object is in the same split).
    pub split: String,
    /// Its clips.
    pub clips: usize,
}

/// How clips were split, and the counts per split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitsInfo {
    /// The rule in words.
    pub rule: String,
    /// The settings.
    pub options: crate::SplitOptions,
    /// Split name → clips.
    pub clips: BTreeMap<String, usize>,
    /// Split name → objects.
    pub objects: BTreeMap<String, usize>,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`CORPUS_FORMAT`].
    pub format: String,
    /// [`CORPUS_FORMAT_VERSION`].
    pub format_version: u32,
    /// The program that wrote it (`pokenet 0.1.0`).
    pub tool_version: String,
    /// Licence of the data (free text, e.g. `CC-BY-4.0`).
    pub licence: String,
    /// T of every clip.
    pub frames_per_clip: usize,
    /// N of every clip.
    pub points_per_frame: usize,
    /// Categories, sorted by name.
    pub categories: Vec<CategoryEntry>,
    /// Objects, sorted by id.
    pub objects: Vec<ObjectEntry>,
    /// Splits.
    pub splits: SplitsInfo,
    /// How clips were made (crop and sampling settings).
    pub pack: crate::PackOptions,
    /// Measured quality against the virtual lab's truth, where takes had it.
    pub quality: crate::QualitySummary,
    /// Clips, sorted by id.
    pub clips: Vec<ClipEntry>,
}

impl Manifest {
    /// A manifest for these clips: counts, categories, objects and splits are derived from them.
    #[must_use]
    pub fn new(
        mut clips: Vec<ClipEntry>,
        pack: &crate::PackOptions,
        splits: &crate::SplitOptions,
        licence: &str,
        quality: crate::QualitySummary,
    ) -> Self {
        clips.sort_by(|a, b| a.id.cmp(&b.id));
        let mut objects: BTreeMap<String, ObjectEntry> = BTreeMap::new();
        for c in &clips {
            objects
                .entry(c.object_id.clone())
                .or_insert_with(|| ObjectEntry {
                    id: c.object_id.clone(),
                    category: c.category.clone(),
                    split: c.split.clone(),
                    clips: 0,
                })
                .clips += 1;
        }
        let mut categories: BTreeMap<String, CategoryEntry> = BTreeMap::new();
        for o in objects.values() {
            let e = categories
                .entry(o.category.clone())
                .or_insert_with(|| CategoryEntry {
                    name: o.category.clone(),
                    objects: 0,
                    clips: 0,
                });
            e.objects += 1;
            e.clips += o.clips;
        }
        let mut split_clips = BTreeMap::new();
        let mut split_objects = BTreeMap::new();
        for o in objects.values() {
            *split_objects.entry(o.split.clone()).or_insert(0) += 1;
            *split_clips.entry(o.split.clone()).or_insert(0) += o.clips;
        }
        Self {
            format: CORPUS_FORMAT.into(),
            format_version: CORPUS_FORMAT_VERSION,
            tool_version: crate::SOFTWARE.into(),
            licence: licence.into(),
            frames_per_clip: pack.frames,
            points_per_frame: pack.points,
            categories: categories.into_values().collect(),
            objects: objects.into_values().collect(),
            splits: SplitsInfo {
                rule: splits.rule(),
                options: splits.clone(),
                clips: split_clips,
                objects: split_objects,
            },
            pack: pack.clone(),
            quality,
            clips,
        }
    }

    /// Reads `manifest.json`, checking `format` and `format_version` before anything else, so a
    /// manifest of another version gives a version error rather than a parse error.
    pub fn load(path: &Path) -> Result<Self, CorpusError> {
        let bytes = std::fs::read(path).map_err(CorpusError::io("reading", path))?;
        let bad = |field: &str, reason: String| CorpusError::Manifest {
            path: path.to_owned(),
            field: field.into(),
            reason,
        };
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| bad("(file)", format!("not JSON: {e}")))?;
        match value.get("format").and_then(|v| v.as_str()) {
            Some(CORPUS_FORMAT) => {}
            other => {
                return Err(bad("format", format!("{other:?} is not {CORPUS_FORMAT:?}")));
            }
        }
        match value.get("format_version") {
            Some(v) if v.as_u64() == Some(u64::from(CORPUS_FORMAT_VERSION)) => {}
            other => {
                return Err(CorpusError::Version {
                    path: path.to_owned(),
                    field: "format_version".into(),
                    found: other.map_or_else(|| "(missing)".into(), ToString::to_string),
                    supported: CORPUS_FORMAT_VERSION.to_string(),
                });
            }
        }
        serde_json::from_value(value).map_err(|e| bad("(schema)", e.to_string()))
    }

    /// The manifest as pretty JSON.
    #[must_use]
    pub fn to_json(&self) -> Vec<u8> {
        let mut v = serde_json::to_vec_pretty(self).unwrap_or_default();
        v.push(b'\n');
        v
    }
}

/// An opened corpus.
#[derive(Debug, Clone)]
pub struct Corpus {
    /// The corpus folder.
    pub root: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
}

impl Corpus {
    /// Opens a corpus folder (reads and checks its manifest).
    pub fn open(dir: &Path) -> Result<Self, CorpusError> {
        let manifest = Manifest::load(&dir.join(MANIFEST_FILE))?;
        Ok(Self {
            root: dir.to_owned(),
            manifest,
        })
    }

    /// The clips, all or those of one split.
    pub fn clips<'a>(&'a self, split: Option<&'a str>) -> impl Iterator<Item = &'a ClipEntry> + 'a {
        self.manifest
            .clips
            .iter()
            .filter(move |c| split.is_none_or(|s| c.split == s))
    }

    /// The file of a clip.
    #[must_use]
    pub fn clip_path(&self, entry: &ClipEntry) -> PathBuf {
        self.root.join(&entry.path)
    }

    /// Reads a clip.
    pub fn read_clip(&self, entry: &ClipEntry) -> Result<crate::Clip, CorpusError> {
        crate::Clip::read(&self.clip_path(entry))
    }
}
