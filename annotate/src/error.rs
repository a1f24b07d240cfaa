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
    /// A take that cannot be annotated (unreadable, no frames, the base never seen, …).
    #[error("{reason} (in {})", path.display())]
    Take {
        /// The recording.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Drawing or encoding a QA picture failed.
    #[error("QA picture: {0}")]
    Picture(String),
    /// `OpenCV` failed.
    #[error("OpenCV failed while {action}")]
    OpenCv {
        /// What was being done.
        action: &'static str,
        /// `OpenCV`'s error.
        #[source]
        source: opencv::Error,
    },
    /// A take could not be read (the capture error names the file).
    #[error(transparent)]
    Capture(#[from] pokenet_capture::CaptureError),
    /// An object description breaks a rule of its format.
    #[error("invalid object description {object_id:?}")]
    InvalidObject {
        /// The description's object id.
        object_id: String,
        /// The rule broken (naming the field).
        #[source]
        source: pokenet_capture::CaptureError,
    },
    /// An object description lists one marker id twice.
    #[error(
        "marker id {id} is listed twice in object {object_id:?}: on link {first_link:?} and on \
         link {second_link:?}"
    )]
    DuplicateMarkerId {
        /// The description's object id.
        object_id: String,
        /// The id.
        id: u32,
        /// The link that lists it first.
        first_link: String,
        /// The link that lists it again (may be the same link).
        second_link: String,
    },
    /// The take was recorded without a calibrated rig and no calibrated rig was given.
    #[error(
        "rig {rig_id:?} is not calibrated (the take was recorded with calibrated=false or a \
         nominal rig); pass the rig file of `pokenet calib rig` for {}", path.display()
    )]
    Uncalibrated {
        /// The rig's id.
        rig_id: String,
        /// The take.
        path: PathBuf,
    },
    /// The rig given does not fit the take (streams, image sizes, reference stream).
    #[error("rig {rig_id:?} does not fit the take: {reason} in {}", path.display())]
    RigMismatch {
        /// The rig's id.
        rig_id: String,
        /// What does not fit.
        reason: String,
        /// The take.
        path: PathBuf,
    },
    /// No marker of the base link is ever seen, so no pose can be given relative to it.
    #[error(
        "the base link {link:?} (markers {markers:?}) is never seen in {frame_sets} frame sets \
         of {}", path.display()
    )]
    BaseNeverSeen {
        /// The base link's name.
        link: String,
        /// Its marker ids.
        markers: Vec<u32>,
        /// Frame sets searched.
        frame_sets: usize,
        /// The take.
        path: PathBuf,
    },
}
