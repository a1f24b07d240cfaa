//! The recording format of one *take*: two (or more) cameras, colour and depth, filming an
//! articulated object with `ArUco` markers on its links. One take is one [MCAP] file that uses
//! Foxglove's message schemas, so it opens as is in Foxglove.
//!
//! - [`TakeWriter`] writes a take from a [`Rig`](pokenet_geom::Rig) and [`SessionMetadata`];
//! - [`Take`] opens one, reconstructs the rig and streams its [`Frame`]s with bounded memory,
//!   grouped into synchronised [`FrameSet`]s by [`Take::frame_sets`] if wanted;
//! - [`inspect`] reports on a file (also a truncated or corrupt one) as an [`InspectReport`];
//! - [`ObjectDescription`] is the marker layout of an object (a YAML file).
//!
//! [MCAP]: https://mcap.dev
//!
//! # Layout
//!
//! Every message is protobuf-encoded with a Foxglove schema (schema encoding `protobuf`,
//! message encoding `protobuf`). For each stream `NAME` of the rig (its camera name, e.g.
//! `cam0`, `cam0_depth`, `cam1`):
//!
//! | topic | schema | content |
//! |---|---|---|
//! | `/NAME/image` | `foxglove.RawImage` | colour frames, encoding `mono8` or `rgb8` (rows packed, `step` = width × channels) |
//! | `/NAME/image/compressed` | `foxglove.CompressedImage` | colour frames instead, format `png` (lossless), when the writer is set to [`ColorEncoding::Png`] |
//! | `/NAME/depth` | `foxglove.RawImage` | depth frames, encoding `16UC1`: little-endian `u16` millimetres along the optical axis, 0 = no reading, `step` = 2 × width |
//! | `/NAME/calibration` | `foxglove.CameraCalibration` | the intrinsics: `distortion_model` `plumb_bob`, `D` = `[k1, k2, p1, p2, k3]`, `K` row-major 3×3, `R` identity, `P` = `K \| 0` row-major 3×4 |
//!
//! and one `/tf` channel of `foxglove.FrameTransform`: for every camera but the reference
//! (camera 0), `parent_frame_id` = the reference camera's name, `child_frame_id` = `NAME`, and
//! `translation`/`rotation` = **the child's pose in the parent**, i.e. `cam0_from_camN`, the
//! inverse of the [`RigCamera::camera_from_rig`](pokenet_geom::RigCamera::camera_from_rig)
//! (which is `camN_from_cam0`).
//!
//! - **Times.** Every message has `log_time` = `publish_time` = the capture timestamp in
//!   nanoseconds since the Unix epoch, and the message's own `timestamp` field says the same.
//! - **Sequence.** The MCAP message `sequence` is the device's frame counter, which keeps
//!   counting over dropped frames: a gap in a stream's sequence is that many dropped frames
//!   (takes without counters write 0; dropped frames are then estimated from timestamp gaps).
//! - **Frame ids** in messages are the stream names.
//! - **Calibration and tf** are written once, stamped with the first frame's time (just before
//!   that frame); a take without frames has them at time 0.
//! - **Channel metadata**: `pokenet.stream` = `NAME`, `pokenet.kind` = `color` | `depth` |
//!   `calibration` | `tf`, and on depth channels `pokenet.device_of` = the colour stream of the
//!   same device when the rig says so. The reader classifies channels by this metadata, and
//!   only for files without it by topic name (`/X/image`, `/X/image/compressed`, `/X/depth`,
//!   `/X/calibration`, `/tf`).
//! - **Session metadata**: an MCAP metadata record named `pokenet.session` with string values
//!   `format_version` (`1`), `object_id`, `category`, `instance`, `operator`, `take` (decimal),
//!   `rig_id`, `marker_layout` (file name of the object description), `software` (e.g.
//!   `pokenet 0.1.0`) and any extra keys (e.g. `sim.seed`); see [`SessionMetadata`].
//! - **Attachments**: optional, e.g. the object description YAML
//!   ([`TakeWriter::attach`]).
//! - **Header**: profile `""`, library `pokenet-capture <version>`. Chunks are compressed
//!   with zstd, lz4 or not at all ([`WriterOptions`]), 4 MiB by default: a chunk reaches the
//!   file when full, so a crash loses at most about one chunk.
//! - **Unfinished files**: a take is written as `PATH.partial` and renamed to `PATH` only when
//!   [`TakeWriter::finish`] has written the summary and synced the file, so a file under its
//!   final name is always complete. A `.partial` file can still be opened and read up to its
//!   last complete chunk.
//!
//! # Conventions
//!
//! - **Frames**: each camera's optical frame is `OpenCV`'s (x right, y down, z forward); the rig
//!   frame is camera 0's optical frame.
//! - **Transforms** are `target_from_source`; `/tf` carries `parent_from_child`.
//! - **Units**: timestamps in nanoseconds (`_ns`), depth in millimetres (`_mm`), lengths in
//!   metres (`_m`).

mod error;
mod image;
mod inspect;
mod layout;
mod object;
mod reader;
mod scan;
mod session;
mod sync;
mod text;
mod writer;

#[cfg(test)]
mod tests;

pub use error::{CaptureError, Result};
pub use image::{ColorImageRef, FrameImage, PixelFormat, rgb_to_luma};
pub use inspect::{ChannelReport, InspectReport, StreamReport, TruncationReport, inspect};
pub use layout::{
    META_DEVICE_OF, META_KIND, META_STREAM, TF_TOPIC, calibration_topic, compressed_image_topic,
    depth_topic, image_topic,
};
pub use object::{
    ARUCO_DICTIONARIES, ArucoDictionary, LinkMarkers, MarkerSpec, OBJECT_FORMAT_VERSION,
    ObjectDescription,
};
pub use reader::{Damaged, Frame, FrameStorage, Frames, StreamInfo, Take};
pub use scan::AttachmentInfo;
pub use session::{
    FORMAT_VERSION, REQUIRED_SESSION_KEYS, SESSION_METADATA_NAME, SOFTWARE, SessionMetadata,
};
pub use sync::{
    FrameSet, FrameSets, PlannedSet, StreamFrameHeaders, StreamSyncStats, SyncOptions, SyncPlan,
    SyncReport, count_dropped, default_tolerance_ns, median_period_ns, plan_sync,
};
pub use text::{human_bytes, write_table};
pub use writer::{
    ChunkCompression, ColorEncoding, LIBRARY, PARTIAL_SUFFIX, TakeWriter, WriteSummary,
    WriterOptions, partial_path,
};
