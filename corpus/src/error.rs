//! The error type of the corpus crate.

use std::path::PathBuf;

/// Everything that can go wrong reading, writing, packing or checking a corpus. Every variant
/// names the file and, where one is at fault, the field.
#[derive(Debug, thiserror::Error)]
pub enum CorpusError {
    /// A file or folder could not be read or written.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done (`reading`, `writing`, `creating folder`).
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A clip file is not a valid clip: a tensor or metadata field is missing or wrong.
    #[error("clip {}: field {field}: {reason}", path.display())]
    Clip {
        /// The clip file.
        path: PathBuf,
        /// The field (`points`, `__metadata__.joints`, …).
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A file of a format version this build does not read.
    #[error(
        "{}: field {field}: format version {found} is not supported (this build reads version {supported}; a newer pokenet may read it)",
        path.display()
    )]
    Version {
        /// The file.
        path: PathBuf,
        /// The version field.
        field: String,
        /// The version found.
        found: String,
        /// The version this build reads.
        supported: String,
    },
    /// `manifest.json` is not a valid manifest.
    #[error("manifest {}: field {field}: {reason}", path.display())]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// The field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A take's labels are missing or unusable.
    #[error("labels {}: field {field}: {reason}", path.display())]
    Labels {
        /// The labels file (or where it was looked for).
        path: PathBuf,
        /// The field (`file` when there is no file).
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A take could not be read or does not fit its labels.
    #[error("take {}: {reason}", path.display())]
    Take {
        /// The recording.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Nothing of the object was left in a frame after cropping.
    #[error(
        "take {}: empty crop at frame {frame} ({points_in_view} points in view, {points_in_region} in the object's region, {points_kept} kept): {hint}",
        path.display()
    )]
    EmptyCrop {
        /// The recording.
        path: PathBuf,
        /// Frame set index in the take.
        frame: usize,
        /// Valid depth points in the frame.
        points_in_view: usize,
        /// Points inside the region.
        points_in_region: usize,
        /// Points left after plane and outlier removal.
        points_kept: usize,
        /// What to check.
        hint: String,
    },
    /// Settings that cannot work.
    #[error("invalid settings: {0}")]
    Settings(String),
}

impl CorpusError {
    /// An I/O error on `path`.
    pub(crate) fn io(
        action: &'static str,
        path: &std::path::Path,
    ) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.to_owned();
        move |source| Self::Io {
            action,
            path,
            source,
        }
    }

    /// A clip field error.
    pub(crate) fn clip(
        path: &std::path::Path,
        field: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        Self::Clip {
            path: path.to_owned(),
            field: field.into(),
            reason: reason.into(),
        }
    }
}
