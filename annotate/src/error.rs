use std::path::PathBuf;

use thiserror::Error;

/// Errors of the annotation crate.
#[derive(Debug, Error)]
pub enum AnnotateError {
    /// A pose-track file could not be read.
    #[error("cannot read pose track {}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// A field of a pose-track line is not a number.
    #[error("line {line}, field {field} ({name}): {value:?} is not a number in {}", path.display())]
    NotANumber {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based field (column) number.
        field: usize,
        /// What the field holds (`x`, `qw`, `t`, …).
        name: &'static str,
        /// The text found.
        value: String,
    },
    /// A field of a pose-track line is NaN or infinite.
    #[error("line {line}, field {field} ({name}): {value} is not finite in {}", path.display())]
    NotFinite {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based field (column) number.
        field: usize,
        /// What the field holds.
        name: &'static str,
        /// The value read.
        value: f64,
    },
    /// A line has a number of fields that is not one of the known layouts (3, 4, 7, 8).
    #[error(
        "line {line}: {found} fields, expected 3 (x y z), 4 (t x y z), 7 (x y z qx qy qz qw) \
         or 8 (t x y z qx qy qz qw) in {}", path.display()
    )]
    BadFieldCount {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Fields found.
        found: usize,
    },
    /// A line's layout differs from the first data line's.
    #[error(
        "line {line}: {found} fields, but line {first_line} has {expected}; a track uses one \
         layout throughout in {}", path.display()
    )]
    MixedFieldCount {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Fields found on this line.
        found: usize,
        /// Fields on the first data line.
        expected: usize,
        /// 1-based number of the first data line.
        first_line: usize,
    },
    /// A quaternion is far from unit length.
    #[error("line {line}: quaternion has norm {norm}, expected 1 in {}", path.display())]
    BadQuaternion {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Its norm.
        norm: f64,
    },
    /// Timestamps do not increase strictly.
    #[error(
        "line {line}: timestamp {time_s} s is not after the previous one ({previous_s} s) in {}",
        path.display()
    )]
    TimeNotIncreasing {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// This line's timestamp in seconds.
        time_s: f64,
        /// The previous line's timestamp in seconds.
        previous_s: f64,
    },
    /// The file holds no samples (only blank lines or comments, or nothing at all).
    #[error("pose track has no samples in {}", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// A track built in memory is inconsistent (lengths differ, a value is not finite, time
    /// goes backwards).
    #[error("invalid pose track: {0}")]
    InvalidTrack(String),
    /// A track has too few usable samples for the fit.
    #[error("pose track has {found} samples; the joint fitter needs at least {needed}")]
    TooFewSamples {
        /// Samples in the track.
        found: usize,
        /// The least the fitter accepts.
        needed: usize,
    },
    /// Fit options that contradict each other or the track.
    #[error("invalid fit options: {0}")]
    InvalidOptions(String),
}
