//! Writing one take.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use foxglove::Encode;
use foxglove::messages::{CompressedImage, RawImage};
use mcap::records::{MessageHeader, Metadata};
use pokenet_geom::{Rig, StreamKind};
use prost::bytes::Bytes;
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};
use crate::image::{
    ColorImageRef, FrameImage, PixelFormat, depth_to_le_bytes, encode_png, rgb_to_luma,
};
use crate::layout::{
    self, META_DEVICE_OF, META_KIND, META_STREAM, TF_TOPIC, calibration_message, transform_message,
};
use crate::reader::Frame;
use crate::session::{SESSION_METADATA_NAME, SessionMetadata};

/// The `library` string of the MCAP header.
pub const LIBRARY: &str = concat!("pokenet-capture ", env!("CARGO_PKG_VERSION"));

/// The suffix of the file a [`TakeWriter`] writes until [`TakeWriter::finish`] renames it.
pub const PARTIAL_SUFFIX: &str = ".partial";

/// Compression of the MCAP chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChunkCompression {
    /// Chunks are stored uncompressed.
    None,
    /// LZ4 frames: fastest.
    Lz4,
    /// Zstandard at this level (1–22; 0 = the library default, 3).
    Zstd {
        /// Compression level.
        level: u32,
    },
}

/// How colour frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ColorEncoding {
    /// `foxglove.RawImage` `mono8`: rgb8 frames are converted to their luma (`OpenCV`'s
    /// `COLOR_RGB2GRAY`, bit-exact), so colour is lost.
    Mono8,
    /// `foxglove.RawImage` as given, without conversion: rgb8 frames as `rgb8`, mono8 frames as
    /// `mono8` (never expanded to three channels).
    Rgb8,
    /// `foxglove.CompressedImage` format `png` on `/NAME/image/compressed`: lossless, as given
    /// (1-channel PNG for mono8, 3-channel for rgb8).
    Png,
}

/// Options of a [`TakeWriter`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WriterOptions {
    /// Chunk compression (default: zstd level 1, fast and a good ratio on images).
    pub compression: ChunkCompression,
    /// Target uncompressed chunk size in bytes (default 4 MiB). A chunk is written to the file
    /// when it is full, so a crash loses at most about one chunk.
    pub chunk_size_bytes: u64,
    /// How colour frames are stored (default rgb8, i.e. raw as given).
    pub color_encoding: ColorEncoding,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            compression: ChunkCompression::Zstd { level: 1 },
            chunk_size_bytes: 4 * 1024 * 1024,
            color_encoding: ColorEncoding::Rgb8,
        }
    }
}

/// What [`TakeWriter::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WriteSummary {
    /// The finished file.
    pub path: PathBuf,
    /// Frames written per stream (every stream of the rig is listed).
    pub frames: BTreeMap<String, u64>,
    /// Size of the file in bytes.
    pub bytes: u64,
    /// Timestamp of the earliest frame, ns (0 without frames).
    pub start_ns: u64,
    /// Timestamp of the latest frame, ns (0 without frames).
    pub end_ns: u64,
    /// `end_ns - start_ns` in seconds.
    pub duration_s: f64,
    /// Number of attachments.
    pub attachments: usize,
}

struct StreamOut {
    kind: StreamKind,
    frame_channel: u16,
    calibration_channel: u16,
    width: u32,
    height: u32,
    frames: u64,
}

/// Writes one take: an MCAP file with a channel per stream of the rig (see the crate docs'
/// layout).
///
/// The file is written as `PATH.partial` (e.g. `take.mcap.partial`) and renamed to `PATH` by
/// [`Self::finish`], so a file with the final name is always complete; an existing file at
/// `PATH` is replaced then. A writer dropped without `finish` (an error, a panic) still closes
/// its MCAP properly (best effort) but leaves it under the `.partial` name; a crashed process
/// leaves a `.partial` file that the reader reads up to the last complete chunk.
pub struct TakeWriter {
    path: PathBuf,
    partial: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    /// A second handle on the file, to sync it while the MCAP writer owns the first.
    sync_handle: File,
    options: WriterOptions,
    rig: Rig,
    streams: BTreeMap<String, StreamOut>,
    tf_channel: u16,
    statics_written: bool,
    first_ns: Option<u64>,
    last_ns: u64,
    attachments: Vec<String>,
    scratch: Vec<u8>,
}

impl std::fmt::Debug for TakeWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TakeWriter")
            .field("path", &self.path)
            .field("options", &self.options)
            .field("rig", &self.rig.id)
            .finish_non_exhaustive()
    }
}

/// Protobuf encoding into a reused buffer (prost's `encode`, named apart from
/// [`foxglove::Encode::encode`]).
trait EncodeInto {
    fn encode_raw_into(&self, buf: &mut Vec<u8>) -> Result<(), prost::EncodeError>;
}

impl<M: prost::Message> EncodeInto for M {
    fn encode_raw_into(&self, buf: &mut Vec<u8>) -> Result<(), prost::EncodeError> {
        prost::Message::encode(self, buf)
    }
}

/// The field number of `data` in `foxglove.RawImage`.
const RAW_IMAGE_DATA_FIELD: u32 = 6;

/// Appends a protobuf length-delimited field (wire type 2).
fn append_bytes_field(buf: &mut Vec<u8>, field: u32, data: &[u8]) {
    prost::encoding::encode_key(field, prost::encoding::WireType::LengthDelimited, buf);
    prost::encoding::encode_varint(data.len() as u64, buf);
    buf.extend_from_slice(data);
}

/// The path with `.partial` appended to its file name.
#[must_use]
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name: OsString = path.file_name().map(OsString::from).unwrap_or_default();
    name.push(PARTIAL_SUFFIX);
    path.with_file_name(name)
}

impl TakeWriter {
    /// Starts a take at `path` (written as `path.partial` until [`Self::finish`]).
    ///
    /// Validates the rig and the session (its `rig_id` must be the rig's id; extras must not
    /// reuse required keys), then writes the header, every channel and the `pokenet.session`
    /// metadata record.
    pub fn create(
        path: impl AsRef<Path>,
        options: &WriterOptions,
        session: &SessionMetadata,
        rig: &Rig,
    ) -> Result<Self> {
        let path = path.as_ref().to_owned();
        rig.validate()?;
        session.validate()?;
        if session.rig_id != rig.id {
            return Err(CaptureError::invalid(format!(
                "session metadata rig_id {:?} is not the rig's id {:?}",
                session.rig_id, rig.id
            )));
        }
        if options.chunk_size_bytes == 0 {
            return Err(CaptureError::invalid("chunk_size_bytes must be positive"));
        }
        for cam in &rig.cameras {
            if cam.name.is_empty() || cam.name.contains('/') {
                return Err(CaptureError::invalid(format!(
                    "stream name {:?} must be non-empty and contain no '/'",
                    cam.name
                )));
            }
        }
        let partial = partial_path(&path);
        let file = File::create(&partial).map_err(|e| CaptureError::io(&partial, e))?;
        let sync_handle = file
            .try_clone()
            .map_err(|e| CaptureError::io(&partial, e))?;
        let mcap_err = |source| CaptureError::Mcap {
            path: partial.clone(),
            source,
        };
        let (compression, level) = match options.compression {
            ChunkCompression::None => (None, 0),
            ChunkCompression::Lz4 => (Some(mcap::Compression::Lz4), 0),
            ChunkCompression::Zstd { level } => (Some(mcap::Compression::Zstd), level),
        };
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library(LIBRARY)
            .compression(compression)
            .compression_level(level)
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size_bytes))
            // Chunks are assembled in memory and written whole, so a crash leaves a clean
            // prefix of complete records (never a chunk with a placeholder header).
            .disable_seeking(true)
            .create(BufWriter::with_capacity(64 * 1024, file))
            .map_err(mcap_err)?;

        let mut add_schema = |schema: Option<foxglove::Schema>| -> Result<u16> {
            let schema = schema.ok_or_else(|| CaptureError::invalid("schema missing"))?;
            writer
                .add_schema(&schema.name, &schema.encoding, &schema.data)
                .map_err(mcap_err)
        };
        let raw_schema = add_schema(RawImage::get_schema())?;
        let png_schema = if options.color_encoding == ColorEncoding::Png {
            Some(add_schema(CompressedImage::get_schema())?)
        } else {
            None
        };
        let calib_schema = add_schema(foxglove::messages::CameraCalibration::get_schema())?;
        let tf_schema = add_schema(foxglove::messages::FrameTransform::get_schema())?;

        let mut streams = BTreeMap::new();
        for cam in &rig.cameras {
            let mut md = BTreeMap::new();
            md.insert(META_STREAM.to_owned(), cam.name.clone());
            let (topic, schema) = match cam.kind {
                StreamKind::Color => {
                    md.insert(META_KIND.to_owned(), "color".to_owned());
                    match png_schema {
                        Some(s) => (layout::compressed_image_topic(&cam.name), s),
                        None => (layout::image_topic(&cam.name), raw_schema),
                    }
                }
                StreamKind::Depth => {
                    md.insert(META_KIND.to_owned(), "depth".to_owned());
                    if let Some(dev) = &cam.device_of {
                        md.insert(META_DEVICE_OF.to_owned(), dev.clone());
                    }
                    (layout::depth_topic(&cam.name), raw_schema)
                }
            };
            let frame_channel = writer
                .add_channel(schema, &topic, "protobuf", &md)
                .map_err(mcap_err)?;
            let mut md = BTreeMap::new();
            md.insert(META_STREAM.to_owned(), cam.name.clone());
            md.insert(META_KIND.to_owned(), "calibration".to_owned());
            let calibration_channel = writer
                .add_channel(
                    calib_schema,
                    &layout::calibration_topic(&cam.name),
                    "protobuf",
                    &md,
                )
                .map_err(mcap_err)?;
            streams.insert(
                cam.name.clone(),
                StreamOut {
                    kind: cam.kind,
                    frame_channel,
                    calibration_channel,
                    width: cam.intrinsics.width_px,
                    height: cam.intrinsics.height_px,
                    frames: 0,
                },
            );
        }
        let mut md = BTreeMap::new();
        md.insert(META_KIND.to_owned(), "tf".to_owned());
        let tf_channel = writer
            .add_channel(tf_schema, TF_TOPIC, "protobuf", &md)
            .map_err(mcap_err)?;
        writer
            .write_metadata(&Metadata {
                name: SESSION_METADATA_NAME.to_owned(),
                metadata: session.to_map(),
            })
            .map_err(mcap_err)?;
        Ok(Self {
            path,
            partial,
            writer: Some(writer),
            sync_handle,
            options: options.clone(),
            rig: rig.clone(),
            streams,
            tf_channel,
            statics_written: false,
            first_ns: None,
            last_ns: 0,
            attachments: Vec::new(),
            scratch: Vec::new(),
        })
    }

    /// The final path of the take.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file being written (`path` + `.partial`).
    #[must_use]
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// The rig of this take.
    #[must_use]
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    fn mcap_err(&self, source: mcap::McapError) -> CaptureError {
        CaptureError::Mcap {
            path: self.partial.clone(),
            source,
        }
    }

    fn writer_mut(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>> {
        let partial = self.partial.clone();
        self.writer.as_mut().ok_or_else(|| CaptureError::Io {
            path: partial,
            source: std::io::Error::other("the writer is closed"),
        })
    }

    fn stream(&self, name: &str, kind: StreamKind) -> Result<&StreamOut> {
        let s = self
            .streams
            .get(name)
            .ok_or_else(|| CaptureError::UnknownStream {
                path: self.path.clone(),
                stream: name.to_owned(),
                known: self.streams.keys().cloned().collect::<Vec<_>>().join(", "),
            })?;
        if s.kind != kind {
            return Err(CaptureError::WrongKind {
                path: self.path.clone(),
                stream: name.to_owned(),
                expected: s.kind,
                given: kind,
            });
        }
        Ok(s)
    }

    fn check_size(&self, stream: &StreamOut, name: &str, width: u32, height: u32) -> Result<()> {
        if (stream.width, stream.height) != (width, height) {
            return Err(CaptureError::SizeMismatch {
                path: self.path.clone(),
                stream: name.to_owned(),
                expected: (stream.width, stream.height),
                given: (width, height),
            });
        }
        Ok(())
    }

    /// Writes the calibration and tf messages, once, stamped `time_ns`.
    fn write_statics(&mut self, time_ns: u64) -> Result<()> {
        if self.statics_written {
            return Ok(());
        }
        let mut messages = Vec::new();
        for cam in &self.rig.cameras {
            let ch = self.streams[&cam.name].calibration_channel;
            let msg = calibration_message(&cam.name, &cam.intrinsics, time_ns);
            messages.push((ch, prost::Message::encode_to_vec(&msg)));
        }
        if let Some(reference) = self.rig.reference() {
            for cam in &self.rig.cameras[1..] {
                // The child's pose in the parent: cam0_from_camN = (camN_from_rig)^-1, the rig
                // frame being camera 0's frame.
                let parent_from_child = cam.camera_from_rig.inverse();
                let msg =
                    transform_message(&reference.name, &cam.name, &parent_from_child, time_ns);
                messages.push((self.tf_channel, prost::Message::encode_to_vec(&msg)));
            }
        }
        for (channel_id, data) in messages {
            let header = MessageHeader {
                channel_id,
                sequence: 0,
                log_time: time_ns,
                publish_time: time_ns,
            };
            let res = self.writer_mut()?.write_to_known_channel(&header, &data);
            res.map_err(|e| self.mcap_err(e))?;
        }
        self.statics_written = true;
        Ok(())
    }

    fn write_message(
        &mut self,
        stream: &str,
        channel_id: u16,
        time_ns: u64,
        sequence: u32,
    ) -> Result<()> {
        self.write_statics(time_ns)?;
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        let data = std::mem::take(&mut self.scratch);
        let res = self.writer_mut()?.write_to_known_channel(&header, &data);
        self.scratch = data;
        res.map_err(|e| self.mcap_err(e))?;
        if let Some(s) = self.streams.get_mut(stream) {
            s.frames += 1;
        }
        self.first_ns = Some(self.first_ns.map_or(time_ns, |t| t.min(time_ns)));
        self.last_ns = self.last_ns.max(time_ns);
        Ok(())
    }

    /// Writes one colour frame: `timestamp_ns` is the capture time (ns since the Unix epoch),
    /// `sequence` the device's frame counter (it keeps counting over dropped frames). The image
    /// must have the stream's calibrated size; it is stored as [`WriterOptions::color_encoding`]
    /// says.
    pub fn write_color(
        &mut self,
        stream: &str,
        timestamp_ns: u64,
        sequence: u32,
        image: ColorImageRef<'_>,
    ) -> Result<()> {
        let out = self.stream(stream, StreamKind::Color)?;
        let channel = out.frame_channel;
        self.check_size(out, stream, image.width, image.height)?;
        image.check(&format!("stream {stream:?}"))?;
        let ts = Some(layout::timestamp(timestamp_ns));
        let mut buf = std::mem::take(&mut self.scratch);
        buf.clear();
        let encoded = match self.options.color_encoding {
            ColorEncoding::Png => {
                let png = encode_png(&image, &format!("stream {stream:?}"))?;
                CompressedImage {
                    timestamp: ts,
                    frame_id: stream.to_owned(),
                    data: Bytes::from(png),
                    format: "png".to_owned(),
                }
                .encode_raw_into(&mut buf)
            }
            enc => {
                let luma;
                let (format, data): (PixelFormat, &[u8]) = match (enc, image.format) {
                    (ColorEncoding::Mono8, PixelFormat::Rgb8) => {
                        luma = rgb_to_luma(image.data);
                        (PixelFormat::Mono8, &luma)
                    }
                    (_, f) => (f, image.data),
                };
                let header = RawImage {
                    timestamp: ts,
                    frame_id: stream.to_owned(),
                    width: image.width,
                    height: image.height,
                    encoding: format.encoding().to_owned(),
                    step: image
                        .width
                        .saturating_mul(u32::try_from(format.channels()).unwrap_or(3)),
                    data: Bytes::new(),
                };
                // The pixels are appended as field `data` straight from the caller's buffer
                // (one copy fewer than through `Bytes`; protobuf fields may come in any order).
                header
                    .encode_raw_into(&mut buf)
                    .map(|()| append_bytes_field(&mut buf, RAW_IMAGE_DATA_FIELD, data))
            }
        };
        self.scratch = buf;
        encoded.map_err(|e| CaptureError::invalid(format!("protobuf encoding failed: {e}")))?;
        self.write_message(stream, channel, timestamp_ns, sequence)
    }

    /// Writes one depth frame: `depth_mm` holds `width * height` millimetre values along the
    /// optical axis (0 = no reading), row-major; stored as `16UC1` little-endian.
    pub fn write_depth(
        &mut self,
        stream: &str,
        timestamp_ns: u64,
        sequence: u32,
        width: u32,
        height: u32,
        depth_mm: &[u16],
    ) -> Result<()> {
        let out = self.stream(stream, StreamKind::Depth)?;
        let channel = out.frame_channel;
        self.check_size(out, stream, width, height)?;
        let want = crate::image::pixel_count(width, height);
        if want != Some(depth_mm.len()) {
            return Err(CaptureError::BadImage {
                what: format!(
                    "stream {stream:?}: a {width}x{height} depth image needs {} values, got {}",
                    want.unwrap_or(usize::MAX),
                    depth_mm.len()
                ),
            });
        }
        let msg = RawImage {
            timestamp: Some(layout::timestamp(timestamp_ns)),
            frame_id: stream.to_owned(),
            width,
            height,
            encoding: "16UC1".to_owned(),
            step: width.saturating_mul(2),
            data: Bytes::from(depth_to_le_bytes(depth_mm)),
        };
        let mut buf = std::mem::take(&mut self.scratch);
        buf.clear();
        let encoded = msg.encode_raw_into(&mut buf);
        self.scratch = buf;
        encoded.map_err(|e| CaptureError::invalid(format!("protobuf encoding failed: {e}")))?;
        self.write_message(stream, channel, timestamp_ns, sequence)
    }

    /// Writes a frame as the reader returns it (to copy or rewrite takes).
    pub fn write_frame(&mut self, frame: &Frame) -> Result<()> {
        match &frame.image {
            FrameImage::Depth16 {
                width,
                height,
                data_mm,
            } => self.write_depth(
                &frame.stream,
                frame.timestamp_ns,
                frame.sequence,
                *width,
                *height,
                data_mm,
            ),
            img => {
                let color = img.as_color().ok_or_else(|| CaptureError::BadImage {
                    what: "not a colour image".into(),
                })?;
                self.write_color(&frame.stream, frame.timestamp_ns, frame.sequence, color)
            }
        }
    }

    /// Adds an attachment (e.g. the object description YAML), logged at the latest frame time
    /// and created at `create_time_ns` (ns since the Unix epoch: the session start for a real
    /// capture; a fixed time keeps a simulated take reproducible). Names must be unique within
    /// the take.
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        bytes: &[u8],
        create_time_ns: u64,
    ) -> Result<()> {
        if self.attachments.iter().any(|a| a == name) {
            return Err(CaptureError::invalid(format!(
                "an attachment named {name:?} was already added"
            )));
        }
        let attachment = mcap::Attachment {
            log_time: self.last_ns,
            create_time: create_time_ns,
            name: name.to_owned(),
            media_type: media_type.to_owned(),
            data: std::borrow::Cow::Borrowed(bytes),
        };
        let res = self.writer_mut()?.attach(&attachment);
        res.map_err(|e| self.mcap_err(e))?;
        self.attachments.push(name.to_owned());
        Ok(())
    }

    /// Ends the current chunk and hands everything written so far to the operating system, so
    /// that a crash of this process (`kill -9`, a panic that aborts) loses nothing written
    /// before this call: the `.partial` file then holds a clean prefix of complete chunks.
    /// Chunks end when full anyway; a recorder calls this about once a second so a slow stream
    /// loses at most that much. Smaller chunks compress a little worse.
    pub fn flush(&mut self) -> Result<()> {
        let res = self.writer_mut()?.flush();
        res.map_err(|e| self.mcap_err(e))
    }

    /// [`Self::flush`], then waits until the file's data is on the disk (`fdatasync`), so a
    /// power cut loses nothing written before this call either.
    pub fn sync(&mut self) -> Result<()> {
        self.flush()?;
        self.sync_handle
            .sync_data()
            .map_err(|e| CaptureError::io(&self.partial, e))
    }

    /// Stops writing without finishing: nothing more reaches the file (buffered bytes are
    /// discarded), so after a failed write (a full disk) the `.partial` file ends with what was
    /// written before: complete chunks, possibly followed by one cut short, which
    /// [`recover`](crate::recover) can salvage. Returns the `.partial` path.
    pub fn abandon(mut self) -> PathBuf {
        if let Some(writer) = self.writer.take() {
            let (file, _unwritten) = writer.into_inner().into_parts();
            drop(file);
        }
        self.partial.clone()
    }

    /// Frames written so far per stream.
    #[must_use]
    pub fn frame_counts(&self) -> BTreeMap<String, u64> {
        self.streams
            .iter()
            .map(|(k, s)| (k.clone(), s.frames))
            .collect()
    }

    /// Finishes the MCAP (summary section, footer), syncs it to disk and renames
    /// `path.partial` to `path`. Without any frame, the calibration and tf messages are written
    /// here, stamped 0.
    pub fn finish(mut self) -> Result<WriteSummary> {
        if !self.statics_written {
            self.write_statics(0)?;
        }
        let mut writer = self.writer.take().ok_or_else(|| CaptureError::Io {
            path: self.partial.clone(),
            source: std::io::Error::other("the writer is closed"),
        })?;
        writer.finish().map_err(|e| self.mcap_err(e))?;
        let file = writer
            .into_inner()
            .into_inner()
            .map_err(|e| CaptureError::io(&self.partial, e.into_error()))?;
        file.sync_all()
            .map_err(|e| CaptureError::io(&self.partial, e))?;
        let bytes = file
            .metadata()
            .map_err(|e| CaptureError::io(&self.partial, e))?
            .len();
        drop(file);
        std::fs::rename(&self.partial, &self.path).map_err(|e| CaptureError::io(&self.path, e))?;
        let start_ns = self.first_ns.unwrap_or(0);
        let end_ns = if self.first_ns.is_some() {
            self.last_ns
        } else {
            0
        };
        Ok(WriteSummary {
            path: self.path.clone(),
            frames: self.frame_counts(),
            bytes,
            start_ns,
            end_ns,
            #[allow(clippy::cast_precision_loss)]
            duration_s: (end_ns - start_ns) as f64 * 1e-9,
            attachments: self.attachments.len(),
        })
    }
}

impl Drop for TakeWriter {
    fn drop(&mut self) {
        if let Some(mut writer) = self.writer.take() {
            log::warn!(
                "take writer dropped without finish(): {} stays unfinished",
                self.partial.display()
            );
            // Best effort: close the MCAP so every frame written stays readable; the name keeps
            // the `.partial` suffix.
            let _ = writer.finish();
        }
    }
}
