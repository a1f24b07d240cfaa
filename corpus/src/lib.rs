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
//! # Pipeline ([`pack_take`])
//! 1. **Labels** ([`load_labels`]): `labels.json` of `pokenet annotate`, schema and version
//!    checked first; states missing where a link was unseen are filled by linear interpolation
//!    between known states ([`filled_states`], counted in `labels.interpolated_states`).
//! 2. **Frames** ([`sample_frames`]): from [`LEAD_NS`] before the first operation to
//!    [`LEAD_NS`] after the last, the first clip frame at or before the window, the last at or
//!    after it (every operation inside the clip), `T − 2` evenly spaced between. No randomness.
//! 3. **Back-projection** ([`DepthRays`]): the depth stream's recorded calibration; every
//!    pixel's undistorted ray from `pokenet_geom`'s Brown–Conrady inverse, once per take;
//!    readings outside `[min_depth_m, max_depth_m)` (5 m, as the official loader) dropped.
//! 4. **Crop** ([`CropRegion`]): a ball around the labelled joint anchors with the object's
//!    diagonal (`size_m` of the object description) plus the margin as radius; RANSAC planes of
//!    the first frame classified as the room's (the support facing up with the object on it, or
//!    a wall with the object at least the margin in front; wider than the object could be or
//!    with nothing seen behind them, and a wall never with 15 % of the region behind it: that
//!    is something standing beside the object, which reaches behind its plane) and removed with everything behind them, with a band that
//!    grows with the depth noise (σ ∝ z², measured on the plane) and shrinks to σ/2 in a frame's
//!    cells of the plane (`surface_cell_m`) whose points' mean stands clearly above it (a thin
//!    object lying on its support); an upward plane just above a support is the top of an
//!    object lying on it, a plane inside an opening the object's; a wall the object is set into
//!    (the first frame's cells off the wall form a group partly behind it: an opening) keeps
//!    the opening's rectangle, upright in the room (up from the support where one is found,
//!    else the camera's −y), its sides refined to a third of a cell; where no upward room
//!    plane lies within the object's largest side below it (none, or only the floor under its
//!    table), one more search among upward planes for the support seen at a grazing angle;
//!    isolated points removed (voxel neighbourhood count);
//!    connected clusters at a seed or on the first frame's kept voxels (its object clusters and
//!    those near them: an arm in front may split it) kept, and clusters of
//!    some size whose centre is inside the object's box plus the margin (the hand and arm),
//!    except one reaching past the object on both sides across the image with its centre
//!    below the object's lowest point (the support's edge seen edge-on, its top hidden).
//! 5. **Points** ([`sample_points`]): N per frame, uniform without replacement (every point
//!    once and repeats when fewer), `ChaCha8` seeded by SHA-256 of the seed, clip id and frame.
//! 6. **Labels in the clip frame**: axes and anchors as labelled (the labels are in the depth
//!    camera's frame), states minus the first clip frame's, range over the clip's span, onset =
//!    the first clip frame at or after the joint's first operation, rows in operation order.
//!
//! Virtual-lab takes (a `TAKE.truth.json` beside them) are checked against the renderer's
//! per-pixel labels ([`check_against_truth`], [`crop_quality`]): the clip's metadata gets the
//! crop's precision and recall and the labels' errors, the manifest and card their summary.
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
mod cloud;
mod crop;
mod error;
mod export;
mod files;
mod labels;
mod manifest;
mod options;
mod pack;
mod release;
mod sample;
mod split;
mod stats;
mod truth;
mod verify;

pub use clip::{
    CLIP_FORMAT, CLIP_FORMAT_VERSION, CLIP_TENSORS, Clip, ClipJoint, ClipJointKind, ClipMeta,
};
pub use cloud::{DepthRays, Plane, Voxel};
pub use crop::{CropCounts, CropRegion};
pub use error::CorpusError;
pub use export::{ExportReport, OfficialMeta, export_official, official_meta, pcd_bytes};
pub use files::{sha256_file, sha256_hex, write_atomic};
pub use labels::{check_labels, load_labels};
pub use manifest::{
    CARD_FILE, CLIPS_DIR, CORPUS_FORMAT, CORPUS_FORMAT_VERSION, CategoryEntry, ClipEntry, Corpus,
    MANIFEST_FILE, Manifest, ObjectEntry, SUMS_FILE, SplitsInfo,
};
pub use options::{CropOptions, PackOptions};
pub use pack::{
    ClipReport, FrameDetail, PackTiming, PackedTake, TakeSource, pack_labelled_take, pack_take,
};
pub use release::{
    LabelError, QualitySummary, SETTINGS_KEY, clip_rel_path, dataset_card, entry_of,
    quality_summary, settings_sha256, write_index,
};
pub use sample::{LEAD_NS, filled_states, sample_frames, sample_points};
pub use split::{SPLIT_UNSEEN, SplitOptions};
pub use stats::{CategoryStats, Stats, stats};
pub use truth::{CropQuality, check_against_truth, crop_quality, labels_from_truth};
pub use verify::{Problem, VerifyReport, verify};

/// The clip metadata key of gravity's direction in the clip frame (a JSON array of three
/// numbers, a unit vector; optional: see `FORMAT.md`).
pub const GRAVITY_KEY: &str = "gravity_in_clip";

/// The program name and version written into clips and manifests.
pub const SOFTWARE: &str = concat!("pokenet ", env!("CARGO_PKG_VERSION"));
