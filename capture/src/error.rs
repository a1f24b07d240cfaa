use std::path::{Path, PathBuf};

use pokenet_geom::{GeomError, StreamKind};
use thiserror::Error;

/// Everything that can go wrong writing, reading, inspecting, recording or recovering a take, or
/// loading an object description or a rig.
///
/// Every variant that concerns a file carries its path and names it last in the message
/// (`… in take.mcap`), so a message stays readable when a caller prefixes context.
#[derive(Debug, Error)]
pub enum CaptureError {
    /// Reading, writing, creating or renaming the file failed.
    #[error("I/O error in {}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library rejected a record or an operation.
    #[error("MCAP error in {}", path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The MCAP library's error.
        #[source]
        source: mcap::McapError,
    },
    /// The file is empty.
    #[error("the file is empty: {}", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// The file does not start with the MCAP magic bytes.
    #[error("not an MCAP file (bad magic bytes) in {}", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
    },
    /// The file ends before its end (an interrupted recording, a partial copy). Every complete
    /// frame before the cut was readable.
    #[error("truncated after {readable_frames} complete frames ({reason}) in {}", path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// How many frames were read before the cut.
        readable_frames: u64,
        /// What the reader found at the cut.
        reason: String,
    },
    /// The file's content contradicts itself (bad CRC, undecodable message, impossible sizes).
    #[error("corrupt take: {reason} in {}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The `pokenet.session` metadata record, or a required key of it, is missing.
    #[error("missing session metadata key {key:?} in {}", path.display())]
    MissingMetadata {
        /// The file.
        path: PathBuf,
        /// The missing key (`pokenet.session` itself when the whole record is missing).
        key: String,
    },
    /// A stream has images but no calibration message.
    #[error("stream {stream:?} has no calibration message in {}", path.display())]
    MissingCalibration {
        /// The file.
        path: PathBuf,
        /// The stream.
        stream: String,
    },
    /// A stream name that the rig or the take does not have.
    #[error("unknown stream {stream:?} (known: {known}) in {}", path.display())]
    UnknownStream {
        /// The take file.
        path: PathBuf,
        /// The name asked for.
        stream: String,
        /// The streams there are, comma separated.
        known: String,
    },
    /// A frame was written to a stream of the other kind (a depth image to a colour stream).
    #[error("stream {stream:?} is a {expected:?} stream, not {given:?} in {}", path.display())]
    WrongKind {
        /// The take file.
        path: PathBuf,
        /// The stream.
        stream: String,
        /// The stream's kind in the rig.
        expected: StreamKind,
        /// The kind of the frame given.
        given: StreamKind,
    },
    /// An image's size differs from its stream's calibrated size.
    #[error(
        "stream {stream:?}: image is {}x{} but the rig's intrinsics are {}x{} in {}",
        given.0, given.1, expected.0, expected.1, path.display()
    )]
    SizeMismatch {
        /// The take file.
        path: PathBuf,
        /// The stream.
        stream: String,
        /// Width and height of the calibration.
        expected: (u32, u32),
        /// Width and height of the image given.
        given: (u32, u32),
    },
    /// Pixel data that does not describe an image (wrong length, undecodable PNG, unsupported
    /// encoding).
    #[error("bad image: {what}")]
    BadImage {
        /// What is wrong, naming the stream where known.
        what: String,
    },
    /// The rig given to the writer is not valid.
    #[error("invalid rig: {0}")]
    InvalidRig(#[from] GeomError),
    /// An argument that contradicts the format (a reserved metadata key, a duplicate
    /// attachment, a session whose rig id is not the rig's).
    #[error("invalid input: {what}")]
    InvalidInput {
        /// What is wrong.
        what: String,
    },
    /// No attachment has this name.
    #[error("no attachment named {name:?} in {}", path.display())]
    AttachmentNotFound {
        /// The take file.
        path: PathBuf,
        /// The name asked for.
        name: String,
    },
    /// An object description does not parse.
    #[error("cannot parse object description {}", path.display())]
    Yaml {
        /// The file.
        path: PathBuf,
        /// The parser's error (it names the field and line).
        #[source]
        source: serde_yaml_ng::Error,
    },
    /// An object description parses but breaks a rule; `field` is the path of the offending
    /// field, e.g. `links[2].markers[0].side_m`.
    #[error("invalid object description: {field}: {reason}{}", in_path(path.as_deref()))]
    InvalidObject {
        /// The file, when the description came from one.
        path: Option<PathBuf>,
        /// The offending field.
        field: String,
        /// The rule it breaks.
        reason: String,
    },
    /// A camera source that does not parse (`pokenet capture record --camera …`).
    #[error("invalid camera source {spec:?}: {reason}")]
    BadSource {
        /// The source as given.
        spec: String,
        /// What is wrong, and what would be right.
        reason: String,
    },
    /// A camera that cannot be opened, does not deliver what was asked for, or fails while
    /// recording; `camera` is its source as given (`0`, `/dev/video2`, `file:left.mp4`).
    #[error("{reason} (camera {camera})")]
    Camera {
        /// The camera's source.
        camera: String,
        /// What went wrong.
        reason: String,
    },
    /// An `OpenCV` call failed.
    #[error("OpenCV failed: {what}")]
    OpenCv {
        /// What was being done.
        what: String,
        /// `OpenCV`'s error.
        #[source]
        source: opencv::Error,
    },
    /// The live view (a Foxglove WebSocket server) could not start.
    #[error("cannot start the live view on port {port}")]
    LiveView {
        /// The port asked for.
        port: u16,
        /// The server's error.
        #[source]
        source: foxglove::FoxgloveError,
    },
    /// A recording stopped because writing failed (a full disk, a removed drive). Everything
    /// flushed before the failure stays readable in the `.partial` file, which
    /// [`recover`](crate::recover) turns into a finished take.
    #[error(
        "recording stopped after {frames_written} frames: writing failed; the frames flushed \
         before the failure stay readable in {}",
        partial.display()
    )]
    Recording {
        /// Frames written before the failure.
        frames_written: u64,
        /// The unfinished file.
        partial: PathBuf,
        /// The write error.
        #[source]
        source: Box<CaptureError>,
    },
    /// A rig file does not parse.
    #[error("cannot parse rig file {}", path.display())]
    RigFile {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

fn in_path(path: Option<&Path>) -> String {
    path.map(|p| format!(" in {}", p.display()))
        .unwrap_or_default()
}

/// Result of this crate.
pub type Result<T, E = CaptureError> = std::result::Result<T, E>;

impl CaptureError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_owned(),
            source,
        }
    }

    pub(crate) fn corrupt(path: &Path, reason: impl Into<String>) -> Self {
        Self::Corrupt {
            path: path.to_owned(),
            reason: reason.into(),
        }
    }

    pub(crate) fn invalid(what: impl Into<String>) -> Self {
        Self::InvalidInput { what: what.into() }
    }

    pub(crate) fn camera(camera: &str, reason: impl Into<String>) -> Self {
        Self::Camera {
            camera: camera.to_owned(),
            reason: reason.into(),
        }
    }

    pub(crate) fn opencv(what: impl Into<String>) -> impl FnOnce(opencv::Error) -> Self {
        let what = what.into();
        move |source| Self::OpenCv { what, source }
    }

    /// Whether this error reports a truncated file (the frames before it were complete).
    #[must_use]
    pub fn is_truncated(&self) -> bool {
        matches!(self, Self::Truncated { .. })
    }
}
