//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong in the model crate.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A clip has fewer points per frame than the network takes.
    #[error("clip {clip}: {have} points per frame, but the model takes {need} (config `points`)")]
    TooFewPoints {
        /// Clip id.
        clip: String,
        /// Points per frame in the clip.
        have: usize,
        /// Points per frame the configuration needs.
        need: usize,
    },
    /// A clip has fewer frames than the network takes.
    #[error("clip {clip}: {have} frames, but the model takes {need} (config `frames`)")]
    TooFewFrames {
        /// Clip id.
        clip: String,
        /// Frames in the clip.
        have: usize,
        /// Frames the configuration needs.
        need: usize,
    },
    /// A configuration that does not fit together.
    #[error("bad model configuration: {0}")]
    Config(String),
    /// A checkpoint written with another configuration than the one given.
    #[error("checkpoint {path}: {message}")]
    CheckpointMismatch {
        /// The checkpoint file.
        path: PathBuf,
        /// What differs.
        message: String,
    },
    /// The corpus could not be read.
    #[error("corpus: {0}")]
    Corpus(String),
    /// Nothing to train or evaluate on.
    #[error("{0}")]
    Empty(String),
    /// A file could not be read or written.
    #[error("{action} {path}")]
    Io {
        /// What was being done (`reading`, `writing`).
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A JSON file could not be parsed or written.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// burn could not save or load a record.
    #[error("{path}: {message}")]
    Record {
        /// The file.
        path: PathBuf,
        /// burn's message.
        message: String,
    },
    /// A PNG could not be drawn or encoded (`OpenCV`'s message).
    #[error("drawing PNG {path}: {message}")]
    Png {
        /// The file.
        path: PathBuf,
        /// `OpenCV`'s message.
        message: String,
    },
}
