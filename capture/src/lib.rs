//! The recording format of one *take*: two (or more) cameras, colour and depth, filming an
//! articulated object with `ArUco` markers on its links. One take is one [MCAP] file that uses
//! Foxglove's message schemas, so it opens as is in Foxglove.
//!
//! - [`TakeWriter`] writes a take from a [`Rig`](pokenet_geom::Rig) and [`SessionMetadata`];
//! - [`Take`] opens one, reconstructs the rig and streams its [`Frame`]s with bounded memory,
//!   grouped into synchronised [`FrameSet`]s by [`Take::frame_sets`] if wanted, or reads one
//!   set by its index through the chunk index ([`Take::frame_set`]);
//! - [`inspect`] reports on a file (also a truncated or corrupt one) as an [`InspectReport`];
//! - [`ObjectDescription`] is the marker layout of an object (a YAML file);
//! - [`Recorder`] records a take from [`Camera`]s (see *Recording from devices*), and
//!   [`recover`] turns an unfinished or damaged take into a finished one.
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
//!   with zstd, lz4 or not at all ([`WriterOptions`]), 4 MiB by default. Chunks are assembled
//!   in memory and written whole, when full or at [`TakeWriter::flush`] (the [`Recorder`]
//!   flushes about once a second), so a crash loses at most the last chunk or second.
//! - **Unfinished files**: a take is written as `PATH.partial` and renamed to `PATH` only when
//!   [`TakeWriter::finish`] has written the summary and synced the file, so a file under its
//!   final name is always complete. A `.partial` file can still be opened and read up to its
//!   last complete chunk; [`recover`] rewrites it as a finished take (and also salvages the
//!   complete records of a last chunk cut short, but never those of a chunk whose CRC fails).
//! - **Recorded takes** (by the [`Recorder`]) add to the session metadata `calibrated`
//!   (`true` with a calibrated rig, `false` with a [`nominal_rig`]) and, per stream,
//!   `capture.NAME.source` (the camera as given) and `capture.NAME.backend`; the object
//!   description is attached under its file name. A take [`recover`]ed gets a metadata record
//!   `pokenet.recovery` (source file, messages, chunks skipped, how the input ended).
//!
//! # Recording from devices
//!
//! A [`Camera`] is opened from a [`SourceSpec`] (`0`, `/dev/video2`, `file:left.mp4`,
//! `images:FOLDER`, `openni2:0`, `synthetic:1280x720`; options such as `?size=1280x720&fps=30`).
//! V4L2 devices and video files both go through `OpenCV`'s `VideoCapture`, so a file stands in
//! for a live camera; depth comes from `OpenNI2` cameras where `OpenCV` was built with `OpenNI2`
//! ([`video_backends`] says), or from folders of 16-bit PNGs.
//!
//! [`Recorder::start`] takes a [`TakeWriter`] and the cameras, each mapped to rig streams
//! ([`map_to_rig`] for a calibrated rig, [`nominal_rig`] otherwise), and runs:
//!
//! - **one thread per camera**, grabbing with its own clock. Timestamps are ns since the Unix
//!   epoch: a file's or folder's media time after the recording's start (so they do not depend
//!   on scheduling); a live device's own timestamps (V4L2 buffer times) anchored to the host
//!   clock at its first frame, or the host time when the grab returned where the device gives
//!   none. File, folder and pattern sources are **paced** at their frame rate like live cameras
//!   ([`RecordOptions::pace`]): a source that falls behind by more than 4 frames (a stall)
//!   loses the frames beyond, as a live camera with a driver queue of 4 buffers would;
//! - **a bounded queue to one writer thread**: each camera may have
//!   [`RecordOptions::queue_frames`] frames waiting (default: one second's worth); when its
//!   share is full its newest frame is dropped and counted ([`Overflow::DropNewest`]), so a slow
//!   disk or one stalled camera never blocks another (files can be converted with
//!   [`Overflow::Block`] instead, losing nothing);
//! - **sequence numbers that count over drops**: a frame's MCAP `sequence` is its number at the
//!   source (its position in a file; for a device, frames delivered plus frames its clock shows
//!   were skipped), so every dropped frame is a gap in the take's sequence and [`count_dropped`]
//!   finds it (frames dropped after a stream's last written frame show in the
//!   [`RecordReport`] only);
//! - **a flush about once a second** ([`RecordOptions::flush_interval`], with `fdatasync` unless
//!   [`RecordOptions::sync`] is off): a crash (`kill -9`, power) loses at most that much, and
//!   [`recover`] finishes the `.partial` file;
//! - **a feedback thread** that only looks at each camera's latest frame a few times a second:
//!   downscaled previews, the [`ObjectDescription`]'s markers found per link
//!   ([`RecordStatus::links`], [`RecordStatus::warnings`] when a link has not been seen for a
//!   second) and, with a [`LiveView`], previews with the markers outlined for Foxglove over a
//!   WebSocket (`/NAME/preview`, warnings on [`STATUS_TOPIC`]).
//!
//! [`Recorder::stop`] (or its [`Recorder::stop_flag`], for signal handlers) stops the cameras;
//! [`Recorder::finish`] writes what is queued, finishes the file and returns a [`RecordReport`]
//! (frames, drops, rates per stream, the writer's CPU time). A camera that fails mid-take (an
//! unplugged device) ends its streams ([`CameraState::Failed`]) while the others go on; a write
//! that fails (a full disk) stops the take with [`CaptureError::Recording`], the `.partial` file
//! keeping every frame flushed before.
//!
//! # Conventions
//!
//! - **Frames**: each camera's optical frame is `OpenCV`'s (x right, y down, z forward); the rig
//!   frame is camera 0's optical frame.
//! - **Transforms** are `target_from_source`; `/tf` carries `parent_from_child`.
//! - **Units**: timestamps in nanoseconds (`_ns`), depth in millimetres (`_mm`), lengths in
//!   metres (`_m`).
//! - **Threads**: the [`Recorder`] runs its own threads; everything else runs on the caller's.

mod device;
mod error;
mod image;
mod inspect;
mod layout;
mod live;
mod markers;
mod object;
mod reader;
mod record;
mod recover;
mod scan;
mod session;
mod setup;
mod sync;
mod text;
mod writer;

#[cfg(test)]
mod tests;

pub use device::{
    Camera, CameraInfo, CameraMode, Grab, IMAGE_EXTENSIONS, SourceKind, SourceSpec, VideoBackends,
    quiet_opencv_log, video_backends,
};
pub use error::{CaptureError, Result};
pub use image::{ColorImageRef, FrameImage, PixelFormat, rgb_to_luma};
pub use inspect::{ChannelReport, InspectReport, StreamReport, TruncationReport, inspect};
pub use layout::{
    META_DEVICE_OF, META_KIND, META_STREAM, TF_TOPIC, calibration_topic, compressed_image_topic,
    depth_topic, image_topic,
};
pub use live::{LiveView, STATUS_TOPIC, preview_topic};
pub use object::{
    ARUCO_DICTIONARIES, ArucoDictionary, LinkMarkers, MarkerSpec, OBJECT_FORMAT_VERSION,
    ObjectDescription,
};
pub use reader::{Damaged, Frame, FrameStorage, Frames, StreamInfo, Take};
pub use record::{
    CameraState, LinkStatus, Overflow, RecordCamera, RecordOptions, RecordReport, RecordStatus,
    RecordedStream, Recorder, StreamStatus, thread_cpu_time,
};
pub use recover::{
    RECOVERY_METADATA_NAME, RecoverOptions, RecoverReport, RecoveredStream, recover,
};
pub use scan::AttachmentInfo;
pub use session::{
    FORMAT_VERSION, REQUIRED_SESSION_KEYS, SESSION_METADATA_NAME, SOFTWARE, SessionMetadata,
};
pub use setup::{
    CameraStreams, META_CALIBRATED, NOMINAL_RIG_ID, load_rig, map_to_rig, next_take_number,
    nominal_rig, take_file_name,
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
