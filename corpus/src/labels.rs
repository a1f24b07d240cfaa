//! Reading a take's `labels.json` for packing, with the schema checked first.

use std::path::Path;

use pokenet_annotate::{LABELS_SCHEMA, LABELS_VERSION, Labels};

use crate::CorpusError;

/// Reads `labels.json` and its SHA-256. A missing file, another schema, a newer
/// `schema_version` or a malformed field give [`CorpusError::Labels`] /
/// [`CorpusError::Version`] naming the file and the field.
pub fn load_labels(path: &Path) -> Result<(Labels, String), CorpusError> {
    let bad = |field: &str, reason: String| CorpusError::Labels {
        path: path.to_owned(),
        field: field.into(),
        reason,
    };
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(bad(
                "file",
                "the take has no labels (run `pokenet annotate take` or `pokenet annotate batch` first)".into(),
            ));
        }
        Err(e) => return Err(CorpusError::io("reading", path)(e)),
    };
    let value: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| bad("file", format!("not JSON: {e}")))?;
    match value.get("schema").and_then(|v| v.as_str()) {
        Some(LABELS_SCHEMA) => {}
        other => return Err(bad("schema", format!("{other:?} is not {LABELS_SCHEMA:?}"))),
    }
    match value
        .get("schema_version")
        .and_then(serde_json::Value::as_u64)
    {
        Some(v) if v == u64::from(LABELS_VERSION) => {}
        other => {
            return Err(CorpusError::Version {
                path: path.to_owned(),
                field: "schema_version".into(),
                found: other.map_or_else(|| "(missing)".into(), |v| v.to_string()),
                supported: LABELS_VERSION.to_string(),
            });
        }
    }
    let labels: Labels =
        serde_json::from_value(value).map_err(|e| bad("(schema)", e.to_string()))?;
    check_labels(&labels, path)?;
    Ok((labels, crate::sha256_hex(&bytes)))
}

/// Checks what the packer relies on: one state per labelled frame for every joint, unit axes,
/// finite anchors. Errors name `path` (the labels file, or where in-memory labels came from).
pub fn check_labels(labels: &Labels, path: &Path) -> Result<(), CorpusError> {
    let bad = |field: &str, reason: String| CorpusError::Labels {
        path: path.to_owned(),
        field: field.into(),
        reason,
    };
    let n = labels.timestamps_ns.len();
    for (k, j) in labels.joints.iter().enumerate() {
        if j.states.len() != n {
            return Err(bad(
                &format!("joints[{k}].states"),
                format!("{} states for {n} frames", j.states.len()),
            ));
        }
        let norm = j.axis.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm - 1.0).abs().lt(&1e-3) || j.anchor_m.iter().any(|v| !v.is_finite()) {
            return Err(bad(
                &format!("joints[{k}].axis"),
                format!(
                    "axis {:?} is not a unit vector or the anchor is not finite",
                    j.axis
                ),
            ));
        }
    }
    Ok(())
}
