//! The object description: which `ArUco` markers are glued to which link of an articulated
//! object.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};

/// The version of the object description format this crate reads and writes.
pub const OBJECT_FORMAT_VERSION: u32 = 1;

/// One of `OpenCV`'s predefined `ArUco`/`AprilTag` dictionaries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArucoDictionary {
    /// `OpenCV`'s name, e.g. `DICT_4X4_50`.
    pub name: &'static str,
    /// The value of `OpenCV`'s `cv::aruco::PREDEFINED_DICTIONARY_NAME` (`DICT_4X4_50` = 0).
    pub opencv_id: i32,
    /// Number of markers in the dictionary: valid ids are `0..size`.
    pub size: u32,
    /// Marker side in bits (4 for `DICT_4X4_*`).
    pub marker_bits: u32,
}

/// The 21 dictionaries `OpenCV` 4.6 predefines, in `OpenCV`'s order.
pub const ARUCO_DICTIONARIES: [ArucoDictionary; 21] = {
    const fn d(name: &'static str, opencv_id: i32, size: u32, marker_bits: u32) -> ArucoDictionary {
        ArucoDictionary {
            name,
            opencv_id,
            size,
            marker_bits,
        }
    }
    [
        d("DICT_4X4_50", 0, 50, 4),
        d("DICT_4X4_100", 1, 100, 4),
        d("DICT_4X4_250", 2, 250, 4),
        d("DICT_4X4_1000", 3, 1000, 4),
        d("DICT_5X5_50", 4, 50, 5),
        d("DICT_5X5_100", 5, 100, 5),
        d("DICT_5X5_250", 6, 250, 5),
        d("DICT_5X5_1000", 7, 1000, 5),
        d("DICT_6X6_50", 8, 50, 6),
        d("DICT_6X6_100", 9, 100, 6),
        d("DICT_6X6_250", 10, 250, 6),
        d("DICT_6X6_1000", 11, 1000, 6),
        d("DICT_7X7_50", 12, 50, 7),
        d("DICT_7X7_100", 13, 100, 7),
        d("DICT_7X7_250", 14, 250, 7),
        d("DICT_7X7_1000", 15, 1000, 7),
        d("DICT_ARUCO_ORIGINAL", 16, 1024, 5),
        d("DICT_APRILTAG_16h5", 17, 30, 4),
        d("DICT_APRILTAG_25h9", 18, 35, 5),
        d("DICT_APRILTAG_36h10", 19, 2320, 6),
        d("DICT_APRILTAG_36h11", 20, 587, 6),
    ]
};

impl ArucoDictionary {
    /// The predefined dictionary with this `OpenCV` name (exact spelling, e.g.
    /// `DICT_APRILTAG_36h11`).
    #[must_use]
    pub fn by_name(name: &str) -> Option<Self> {
        ARUCO_DICTIONARIES.iter().copied().find(|d| d.name == name)
    }
}

/// One square marker.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarkerSpec {
    /// Marker id in the dictionary.
    pub id: u32,
    /// Side of the black square (the outer border of the code), in metres.
    pub side_m: f64,
}

/// The markers of one rigid link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkMarkers {
    /// The link's name, unique in the object.
    pub name: String,
    /// The markers on this link (at least one).
    pub markers: Vec<MarkerSpec>,
}

/// The description of one articulated object: its identity, the marker dictionary and which
/// markers are on which link. Stored as YAML (see [`Self::load`]).
///
/// The **first link is the base** (the part that does not move relative to the world, e.g. a
/// cabinet's body); it may have any name (`base` is conventional, not required).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectDescription {
    /// [`OBJECT_FORMAT_VERSION`].
    pub format_version: u32,
    /// Identifier of the object (the physical instance), e.g. `cabinet-017`.
    pub object_id: String,
    /// Category, e.g. `cabinet`.
    pub category: String,
    /// Instance name within the category, e.g. `ikea-alex`.
    pub instance: String,
    /// `OpenCV` name of the marker dictionary, e.g. `DICT_4X4_50` (see [`ARUCO_DICTIONARIES`]).
    pub dictionary: String,
    /// The links, base first.
    pub links: Vec<LinkMarkers>,
    /// Bounding box of the object (x, y, z extents) in metres, if known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size_m: Option<[f64; 3]>,
}

impl ObjectDescription {
    /// Reads and validates a description. Errors name the file and, for a rule broken, the
    /// field (`links[2].markers[0].side_m`).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| CaptureError::io(path, e))?;
        Self::from_yaml_str(&text).map_err(|e| match e {
            CaptureError::InvalidObject { field, reason, .. } => CaptureError::InvalidObject {
                path: Some(path.to_owned()),
                field,
                reason,
            },
            CaptureError::Yaml { source, .. } => CaptureError::Yaml {
                path: path.to_owned(),
                source,
            },
            other => other,
        })
    }

    /// Parses and validates a description from YAML text (errors carry no path).
    pub fn from_yaml_str(text: &str) -> Result<Self> {
        let desc: Self = serde_yaml_ng::from_str(text).map_err(|source| CaptureError::Yaml {
            path: "<text>".into(),
            source,
        })?;
        desc.validate()?;
        Ok(desc)
    }

    /// The YAML text of this description.
    pub fn to_yaml_string(&self) -> Result<String> {
        serde_yaml_ng::to_string(self).map_err(|source| CaptureError::Yaml {
            path: "<text>".into(),
            source,
        })
    }

    /// Validates, then writes the description atomically: to a temporary file in the same
    /// directory, which is synced and renamed over `path`, so readers never see a partial file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.validate().map_err(|e| match e {
            CaptureError::InvalidObject { field, reason, .. } => CaptureError::InvalidObject {
                path: Some(path.to_owned()),
                field,
                reason,
            },
            other => other,
        })?;
        let text = self.to_yaml_string()?;
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let mut tmp = tempfile::Builder::new()
            .prefix(".object-")
            .suffix(".yaml.tmp")
            .tempfile_in(dir)
            .map_err(|e| CaptureError::io(path, e))?;
        tmp.write_all(text.as_bytes())
            .and_then(|()| tmp.as_file().sync_all())
            .map_err(|e| CaptureError::io(path, e))?;
        tmp.persist(path)
            .map_err(|e| CaptureError::io(path, e.error))?;
        Ok(())
    }

    /// Checks every rule of the format; the error names the offending field:
    /// - `format_version` is [`OBJECT_FORMAT_VERSION`];
    /// - `object_id`, `category`, `instance` are not empty;
    /// - `dictionary` is one of the 21 `OpenCV` predefined names ([`ARUCO_DICTIONARIES`]);
    /// - there is at least one link (the first is the base), link names are non-empty and
    ///   unique, and every link has at least one marker;
    /// - marker ids are unique across all links and smaller than the dictionary's size;
    /// - every `side_m` is in (0, 1) metres;
    /// - `size_m`, when given, has three positive finite extents.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: String, reason: String| {
            Err(CaptureError::InvalidObject {
                path: None,
                field,
                reason,
            })
        };
        if self.format_version != OBJECT_FORMAT_VERSION {
            return bad(
                "format_version".into(),
                format!(
                    "version {} is not supported (expected {OBJECT_FORMAT_VERSION})",
                    self.format_version
                ),
            );
        }
        for (field, value) in [
            ("object_id", &self.object_id),
            ("category", &self.category),
            ("instance", &self.instance),
        ] {
            if value.trim().is_empty() {
                return bad(field.into(), "must not be empty".into());
            }
        }
        let Some(dict) = ArucoDictionary::by_name(&self.dictionary) else {
            return bad(
                "dictionary".into(),
                format!(
                    "{:?} is not an OpenCV predefined dictionary (DICT_4X4_50 … DICT_7X7_1000, \
                     DICT_ARUCO_ORIGINAL, DICT_APRILTAG_16h5/25h9/36h10/36h11)",
                    self.dictionary
                ),
            );
        };
        if self.links.is_empty() {
            return bad(
                "links".into(),
                "at least one link (the base) is required".into(),
            );
        }
        let mut names = BTreeSet::new();
        let mut ids = std::collections::BTreeMap::new();
        for (li, link) in self.links.iter().enumerate() {
            if link.name.trim().is_empty() {
                return bad(format!("links[{li}].name"), "must not be empty".into());
            }
            if !names.insert(link.name.as_str()) {
                return bad(
                    format!("links[{li}].name"),
                    format!("link name {:?} appears twice", link.name),
                );
            }
            if link.markers.is_empty() {
                return bad(
                    format!("links[{li}].markers"),
                    format!("link {:?} has no markers", link.name),
                );
            }
            for (mi, m) in link.markers.iter().enumerate() {
                if m.id >= dict.size {
                    return bad(
                        format!("links[{li}].markers[{mi}].id"),
                        format!("id {} is not in {} (ids 0..{})", m.id, dict.name, dict.size),
                    );
                }
                if let Some((other_li, other_mi)) = ids.insert(m.id, (li, mi)) {
                    return bad(
                        format!("links[{li}].markers[{mi}].id"),
                        format!(
                            "marker id {} is already used by links[{other_li}].markers[{other_mi}]",
                            m.id
                        ),
                    );
                }
                if !(m.side_m.is_finite() && m.side_m > 0.0 && m.side_m < 1.0) {
                    return bad(
                        format!("links[{li}].markers[{mi}].side_m"),
                        format!("{} m must be in (0, 1) m", m.side_m),
                    );
                }
            }
        }
        if let Some(size) = self.size_m {
            for (i, v) in size.iter().enumerate() {
                if !(v.is_finite() && *v > 0.0) {
                    return bad(
                        format!("size_m[{i}]"),
                        format!("{v} m must be a positive length"),
                    );
                }
            }
        }
        Ok(())
    }

    /// The dictionary (valid after [`Self::validate`]).
    pub fn aruco_dictionary(&self) -> Result<ArucoDictionary> {
        ArucoDictionary::by_name(&self.dictionary).ok_or_else(|| CaptureError::InvalidObject {
            path: None,
            field: "dictionary".into(),
            reason: format!(
                "{:?} is not an OpenCV predefined dictionary",
                self.dictionary
            ),
        })
    }

    /// The base link (the first).
    #[must_use]
    pub fn base_link(&self) -> Option<&LinkMarkers> {
        self.links.first()
    }

    /// The index of the link that carries marker `id`, and the marker.
    #[must_use]
    pub fn marker(&self, id: u32) -> Option<(usize, &MarkerSpec)> {
        self.links
            .iter()
            .enumerate()
            .find_map(|(li, link)| link.markers.iter().find(|m| m.id == id).map(|m| (li, m)))
    }

    /// The index of the link with this name.
    #[must_use]
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn desc() -> ObjectDescription {
        ObjectDescription {
            format_version: 1,
            object_id: "cabinet-017".into(),
            category: "cabinet".into(),
            instance: "alex".into(),
            dictionary: "DICT_4X4_50".into(),
            links: vec![
                LinkMarkers {
                    name: "body".into(),
                    markers: vec![
                        MarkerSpec {
                            id: 0,
                            side_m: 0.04,
                        },
                        MarkerSpec {
                            id: 1,
                            side_m: 0.04,
                        },
                    ],
                },
                LinkMarkers {
                    name: "door".into(),
                    markers: vec![MarkerSpec {
                        id: 7,
                        side_m: 0.03,
                    }],
                },
                LinkMarkers {
                    name: "drawer".into(),
                    markers: vec![MarkerSpec {
                        id: 9,
                        side_m: 0.025,
                    }],
                },
            ],
            size_m: Some([0.5, 0.4, 0.8]),
        }
    }

    #[test]
    fn round_trip_through_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cabinet.yaml");
        let d = desc();
        d.save(&path).unwrap();
        let back = ObjectDescription::load(&path).unwrap();
        assert_eq!(back, d);
        assert_eq!(back.base_link().unwrap().name, "body");
        assert_eq!(back.marker(7).unwrap().0, 1);
        assert_eq!(back.link_index("drawer"), Some(2));
        assert_eq!(back.aruco_dictionary().unwrap().opencv_id, 0);
        // No temporary file is left behind.
        let entries: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(entries.len(), 1);
    }

    #[test]
    fn hand_written_yaml_parses() {
        let text = "format_version: 1\nobject_id: d1\ncategory: drawer\ninstance: x\n\
                    dictionary: DICT_APRILTAG_36h11\nlinks:\n  - name: base\n    markers:\n\
                    \x20     - {id: 586, side_m: 0.05}\n";
        let d = ObjectDescription::from_yaml_str(text).unwrap();
        assert_eq!(d.links[0].markers[0].id, 586);
        assert_eq!(d.size_m, None);
    }

    fn field_of(d: &ObjectDescription) -> String {
        match d.validate().unwrap_err() {
            CaptureError::InvalidObject { field, .. } => field,
            other => panic!("unexpected error {other}"),
        }
    }

    #[test]
    fn every_rule_names_its_field() {
        let mut d = desc();
        d.format_version = 2;
        assert_eq!(field_of(&d), "format_version");

        let mut d = desc();
        d.object_id = " ".into();
        assert_eq!(field_of(&d), "object_id");

        let mut d = desc();
        d.dictionary = "DICT_4X4_51".into();
        assert_eq!(field_of(&d), "dictionary");

        let mut d = desc();
        d.links.clear();
        assert_eq!(field_of(&d), "links");

        let mut d = desc();
        d.links[2].name = "door".into();
        assert_eq!(field_of(&d), "links[2].name");

        let mut d = desc();
        d.links[1].markers.clear();
        assert_eq!(field_of(&d), "links[1].markers");

        let mut d = desc();
        d.links[2].markers[0].id = 1;
        assert_eq!(field_of(&d), "links[2].markers[0].id");

        let mut d = desc();
        d.links[1].markers[0].id = 50;
        assert_eq!(field_of(&d), "links[1].markers[0].id");

        for side in [0.0, -0.1, 1.0, f64::NAN] {
            let mut d = desc();
            d.links[2].markers[0].side_m = side;
            assert_eq!(field_of(&d), "links[2].markers[0].side_m");
        }

        let mut d = desc();
        d.size_m = Some([0.5, 0.0, 0.1]);
        assert_eq!(field_of(&d), "size_m[1]");
    }

    #[test]
    fn load_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.yaml");
        let mut d = desc();
        d.links[0].markers[1].side_m = 2.0;
        std::fs::write(&path, serde_yaml_ng::to_string(&d).unwrap()).unwrap();
        let msg = ObjectDescription::load(&path).unwrap_err().to_string();
        assert!(msg.contains("links[0].markers[1].side_m"), "{msg}");
        assert!(msg.ends_with(&format!("in {}", path.display())), "{msg}");

        std::fs::write(&path, "format_version: 1\nobject_id: [").unwrap();
        let msg = ObjectDescription::load(&path).unwrap_err().to_string();
        assert!(msg.ends_with(&path.display().to_string()), "{msg}");

        std::fs::write(&path, "format_version: 1\nobject_idd: x\n").unwrap();
        let err = ObjectDescription::load(&path).unwrap_err();
        // The parser's message (with the field) is the error's source, as `{:#}` prints it.
        let source = std::error::Error::source(&err)
            .map(ToString::to_string)
            .unwrap_or_default();
        assert!(source.contains("object_idd"), "{err}: {source}");
    }

    #[test]
    fn all_21_dictionaries_are_known() {
        assert_eq!(ARUCO_DICTIONARIES.len(), 21);
        for (i, d) in ARUCO_DICTIONARIES.iter().enumerate() {
            assert_eq!(usize::try_from(d.opencv_id).unwrap(), i);
            assert_eq!(ArucoDictionary::by_name(d.name), Some(*d));
        }
    }

    #[test]
    fn dictionary_table_matches_opencv() {
        use opencv::core::MatTraitConst;
        use opencv::prelude::DictionaryTraitConst;
        for d in ARUCO_DICTIONARIES {
            let dict = opencv::aruco::get_predefined_dictionary_i32(d.opencv_id).unwrap();
            assert_eq!(
                u32::try_from(dict.bytes_list().rows()).unwrap(),
                d.size,
                "{}",
                d.name
            );
            assert_eq!(
                u32::try_from(dict.marker_size()).unwrap(),
                d.marker_bits,
                "{}",
                d.name
            );
        }
    }
}
