//! The labelled corpus: each annotated take becomes one *clip* (the depth camera's frames
//! back-projected, cropped to the object, resampled to `N` points × `T` frames, with the joint
//! labels in the same frame), stored as a safetensors file; a corpus folder holds the clips, a
//! [`Manifest`], `SHA256SUMS` and a generated `DATASET_CARD.md`.
//!
//! - [`Clip`] reads and writes one clip file (format `pokenet.clip` v1, see `FORMAT.md`);
//! - [`Corpus`] opens a corpus folder and lists its clips by split;
//! - [`SplitOptions`] assigns an object to `train`, `val`, `test` or `unseen`.
//!
//! ```no_run
//! use pokenet_corpus::{Clip, Corpus};
//! let corpus = Corpus::open("corpus".as_ref())?;
//! for entry in corpus.clips(Some("train")) {
//!     let clip: Clip = corpus.read_clip(entry)?;
//!     println!("{}: {} frames × {} points, {} joints", entry.id, clip.frames,
//!              clip.points_per_frame, clip.joints.len());
//! }
//! # Ok::<(), pokenet_corpus::CorpusError>(())
//! ```
//!
//! # Conventions
//! - **Clip frame** = the depth camera's optical frame at the take's calibration (`OpenCV`: x
//!   right, y down, z forward), metres, not normalised. Points, axes and anchors are all in it.
//! - **Joints** are rows in the order of their first operation (row 0 was operated first);
//!   states are radians (revolute) or metres (prismatic), zero at the clip's first frame, with
//!   the annotation's sign (the first operation moves the state positive).
//! - **Times** are nanoseconds since the take's first labelled frame (`_ns`).
//! - **Tensors** are frame-major (`[T, N, 3]`, `[T, J]`), little-endian `f32`/`i64`.

mod clip;
mod error;
mod files;
mod manifest;
mod options;
mod split;

pub use clip::{
    CLIP_FORMAT, CLIP_FORMAT_VERSION, CLIP_TENSORS, Clip, ClipJoint, ClipJointKind, ClipMeta,
};
pub use error::CorpusError;
pub use files::{sha256_file, sha256_hex, write_atomic};
pub use manifest::{
    CARD_FILE, CLIPS_DIR, CORPUS_FORMAT, CORPUS_FORMAT_VERSION, CategoryEntry, ClipEntry, Corpus,
    MANIFEST_FILE, Manifest, ObjectEntry, SUMS_FILE, SplitsInfo,
};
pub use options::{CropOptions, PackOptions};
pub use split::{SPLIT_UNSEEN, SplitOptions};

/// The program name and version written into clips and manifests.
pub const SOFTWARE: &str = concat!("pokenet ", env!("CARGO_PKG_VERSION"));
