use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};

/// Name of the MCAP metadata record that holds the [`SessionMetadata`].
pub const SESSION_METADATA_NAME: &str = "pokenet.session";

/// The version of this recording format, written as `format_version`.
pub const FORMAT_VERSION: u32 = 1;

/// The default `software` value: `pokenet <version>`.
pub const SOFTWARE: &str = concat!("pokenet ", env!("CARGO_PKG_VERSION"));

/// The keys of the `pokenet.session` record that every take has, in the order they are listed.
pub const REQUIRED_SESSION_KEYS: [&str; 9] = [
    "format_version",
    "object_id",
    "category",
    "instance",
    "operator",
    "take",
    "rig_id",
    "marker_layout",
    "software",
];

/// What a take records: the `pokenet.session` MCAP metadata record.
///
/// Every field is stored as a string under its own name (`take` in decimal); [`Self::extra`]
/// holds any further key/values (e.g. `sim.seed`), which must not reuse a required key.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionMetadata {
    /// Version of the recording format; [`FORMAT_VERSION`] for takes this crate writes.
    pub format_version: u32,
    /// The object's identifier (as in its [`crate::ObjectDescription`]).
    pub object_id: String,
    /// The object's category (`cabinet`, `drawer`, …).
    pub category: String,
    /// The physical instance of the category.
    pub instance: String,
    /// Who (or what, for simulated takes) performed the take.
    pub operator: String,
    /// Number of the take of this object.
    pub take: u32,
    /// Identifier of the camera rig (the [`pokenet_geom::Rig::id`]).
    pub rig_id: String,
    /// File name of the object description (marker layout) used.
    pub marker_layout: String,
    /// The software that wrote the take, e.g. `pokenet 0.1.0`.
    pub software: String,
    /// Further key/values.
    #[serde(default)]
    pub extra: BTreeMap<String, String>,
}

impl SessionMetadata {
    /// Session metadata with the required identifiers; `format_version` is [`FORMAT_VERSION`],
    /// `software` is [`SOFTWARE`], `operator` and `marker_layout` are empty and there are no
    /// extras.
    #[must_use]
    pub fn new(
        object_id: impl Into<String>,
        category: impl Into<String>,
        instance: impl Into<String>,
        take: u32,
        rig_id: impl Into<String>,
    ) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            object_id: object_id.into(),
            category: category.into(),
            instance: instance.into(),
            operator: String::new(),
            take,
            rig_id: rig_id.into(),
            marker_layout: String::new(),
            software: SOFTWARE.to_owned(),
            extra: BTreeMap::new(),
        }
    }

    /// The key/value map of the MCAP metadata record. Required keys take precedence over an
    /// extra of the same name (the writer rejects such extras).
    #[must_use]
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut map = self.extra.clone();
        let fields = [
            ("format_version", self.format_version.to_string()),
            ("object_id", self.object_id.clone()),
            ("category", self.category.clone()),
            ("instance", self.instance.clone()),
            ("operator", self.operator.clone()),
            ("take", self.take.to_string()),
            ("rig_id", self.rig_id.clone()),
            ("marker_layout", self.marker_layout.clone()),
            ("software", self.software.clone()),
        ];
        for (k, v) in fields {
            map.insert(k.to_owned(), v);
        }
        map
    }

    /// Reads the metadata record's map; `path` names the file in errors. A missing required key
    /// is [`CaptureError::MissingMetadata`]; a `take` or `format_version` that is not a decimal
    /// number, or a format version this crate does not know, is [`CaptureError::Corrupt`].
    pub fn from_map(map: &BTreeMap<String, String>, path: &Path) -> Result<Self> {
        let get = |key: &str| -> Result<String> {
            map.get(key)
                .cloned()
                .ok_or_else(|| CaptureError::MissingMetadata {
                    path: path.to_owned(),
                    key: key.to_owned(),
                })
        };
        let number = |key: &str| -> Result<u32> {
            let v = get(key)?;
            v.trim().parse::<u32>().map_err(|_| {
                CaptureError::corrupt(
                    path,
                    format!("session metadata {key:?} = {v:?} is not a decimal number"),
                )
            })
        };
        let format_version = number("format_version")?;
        if format_version != FORMAT_VERSION {
            return Err(CaptureError::corrupt(
                path,
                format!(
                    "session metadata format_version {format_version} is not supported \
                     (this reader knows version {FORMAT_VERSION})"
                ),
            ));
        }
        let extra = map
            .iter()
            .filter(|(k, _)| !REQUIRED_SESSION_KEYS.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        Ok(Self {
            format_version,
            object_id: get("object_id")?,
            category: get("category")?,
            instance: get("instance")?,
            operator: get("operator")?,
            take: number("take")?,
            rig_id: get("rig_id")?,
            marker_layout: get("marker_layout")?,
            software: get("software")?,
            extra,
        })
    }

    /// Checks that no extra key reuses a required key.
    pub fn validate(&self) -> Result<()> {
        if let Some(k) = self
            .extra
            .keys()
            .find(|k| REQUIRED_SESSION_KEYS.contains(&k.as_str()))
        {
            return Err(CaptureError::invalid(format!(
                "session metadata extra key {k:?} is a required key; set the field instead"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session() -> SessionMetadata {
        let mut s = SessionMetadata::new("obj-1", "cabinet", "alex", 7, "rig-a");
        s.operator = "ana".into();
        s.marker_layout = "obj-1.yaml".into();
        s.extra.insert("sim.seed".into(), "42".into());
        s
    }

    #[test]
    fn map_round_trip() {
        let s = session();
        let map = s.to_map();
        assert_eq!(map["take"], "7");
        assert_eq!(map["format_version"], "1");
        assert_eq!(map["sim.seed"], "42");
        let back = SessionMetadata::from_map(&map, Path::new("t.mcap")).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn missing_key_names_key_and_file() {
        let mut map = session().to_map();
        map.remove("operator");
        let err = SessionMetadata::from_map(&map, Path::new("take.mcap")).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("\"operator\"") && msg.ends_with("in take.mcap"),
            "{msg}"
        );
    }

    #[test]
    fn reserved_extra_is_rejected() {
        let mut s = session();
        s.extra.insert("take".into(), "1".into());
        assert!(s.validate().is_err());
    }
}
