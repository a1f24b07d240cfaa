//! Reading one take.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use foxglove::messages::{CompressedImage, RawImage};
use mcap::records::{Record, op};
use pokenet_geom::frame::{Camera, Rig as RigFrame};
use pokenet_geom::{Rig, RigCamera, StreamKind, Transform};
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};
use crate::image::{FrameImage, decode_image, raw_to_frame};
use crate::layout::{
    ChannelRole, SCHEMA_CALIBRATION, intrinsics_from_calibration, transform_from_message,
};
use crate::scan::{
    self, AttachmentInfo, ChannelDecl, ChannelStats, Damage, RecordStream, ScanOptions, StopAt,
    StreamError,
};
use crate::session::{SESSION_METADATA_NAME, SessionMetadata};

/// One decoded frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// The stream (the rig camera's name).
    pub stream: String,
    /// Colour or depth.
    pub kind: StreamKind,
    /// Capture time, ns since the Unix epoch (the message's log time).
    pub timestamp_ns: u64,
    /// The device's frame counter; it keeps counting over dropped frames.
    pub sequence: u32,
    /// The pixels.
    pub image: FrameImage,
}

/// How a stream's frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameStorage {
    /// `foxglove.RawImage` (mono8, rgb8 or 16UC1).
    Raw,
    /// `foxglove.CompressedImage` (png).
    Compressed,
}

/// One stream of a take.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamInfo {
    /// The stream's name (its rig camera's name and frame id).
    pub name: String,
    /// Colour or depth.
    pub kind: StreamKind,
    /// The topic of its frames.
    pub topic: String,
    /// The MCAP channel id of its frames.
    pub channel_id: u16,
    /// Raw or compressed frames.
    pub storage: FrameStorage,
    /// For depth: the colour stream of the same device.
    pub device_of: Option<String>,
    /// Calibrated width in pixels.
    pub width: u32,
    /// Calibrated height in pixels.
    pub height: u32,
    /// Frames in the file (the readable ones when the file is damaged).
    pub frame_count: u64,
    /// Timestamp of the first frame, ns.
    pub first_ns: Option<u64>,
    /// Timestamp of the last frame, ns.
    pub last_ns: Option<u64>,
}

/// What a damaged file's linear scan found.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Damaged {
    /// Complete frames before the damage.
    pub readable_frames: u64,
    /// What the reader found.
    pub reason: String,
    /// `true` when the content is inconsistent (bad CRC, …), `false` when the file just ends.
    pub corrupt: bool,
}

#[derive(Debug, Clone)]
struct AttachmentLocation {
    offset: u64,
    length: u64,
}

/// An opened take: its session metadata, rig, streams and attachments. Frames are read by
/// [`Self::frames`] and [`Self::frame_sets`](crate::Take::frame_sets), streaming.
#[derive(Debug, Clone)]
pub struct Take {
    path: PathBuf,
    file_size: u64,
    profile: String,
    library: String,
    session: SessionMetadata,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    rig: Rig,
    streams: Vec<StreamInfo>,
    attachments: Vec<AttachmentInfo>,
    attachment_locations: BTreeMap<String, AttachmentLocation>,
    summary_present: bool,
    damage: Option<Damaged>,
    /// The frame headers, once [`Self::frame_headers`](crate::Take::frame_headers) has read
    /// them: each later [`Self::frame_sets`](crate::Take::frame_sets) plans from them instead of
    /// decompressing the whole file again.
    pub(crate) frame_headers: std::sync::OnceLock<Vec<crate::sync::StreamFrameHeaders>>,
}

impl Take {
    /// Opens a take: reads the session metadata, the channels, the calibration and tf messages
    /// (reconstructing the [`Rig`]) and the attachment list. Uses the summary section when the
    /// file has one (only the first records are read then) and a linear scan of the whole file
    /// otherwise; a damaged (e.g. truncated `.partial`) file opens as long as these parts are
    /// readable, see [`Self::damage`].
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_owned();
        let (_, file_size) = scan::open_checked(&path)?;
        match scan::read_summary(&path, file_size)? {
            // Without statistics the summary cannot say how many frames there are.
            Some(info) if info.summary.stats.is_some() => {
                Self::open_with_summary(path, file_size, &info.summary)
            }
            _ => Self::open_linear(&path, file_size),
        }
    }

    fn open_with_summary(path: PathBuf, file_size: u64, summary: &mcap::Summary) -> Result<Self> {
        let mut channels = BTreeMap::new();
        for (id, ch) in &summary.channels {
            let schema_name = ch
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            let role = ChannelRole::classify(&ch.topic, &schema_name, &ch.metadata);
            channels.insert(
                *id,
                ChannelDecl {
                    topic: ch.topic.clone(),
                    schema_name,
                    message_encoding: ch.message_encoding.clone(),
                    role,
                },
            );
        }
        let counts = summary
            .stats
            .as_ref()
            .map(|s| s.channel_message_counts.clone())
            .unwrap_or_default();
        let tf_wanted: u64 = channels
            .iter()
            .filter(|(_, c)| c.role == ChannelRole::Tf)
            .map(|(id, _)| counts.get(id).copied().unwrap_or(0))
            .sum();
        let stream_count = channels
            .values()
            .filter(|c| matches!(c.role, ChannelRole::Calibration { .. }))
            .count();
        let tf_wanted = usize::try_from(tf_wanted)
            .unwrap_or(usize::MAX)
            .min(stream_count.saturating_sub(1));
        let scanned = scan::scan(
            &path,
            ScanOptions {
                frame_headers: false,
                first_frames: false,
                statics: true,
                stop: StopAt::Statics { tf_wanted },
            },
        )?;
        if let Some(d) = scanned.damage {
            // The summary says the file is complete, but its start is not readable.
            return Err(d.into_error(&path, 0));
        }
        // Metadata through the index.
        let mut metadata = BTreeMap::new();
        for index in &summary.metadata_indexes {
            let body = scan::read_record_at(&path, index.offset, index.length, op::METADATA)?;
            match scan::parse(op::METADATA, &body) {
                Ok(Record::Metadata(m)) => {
                    metadata.insert(m.name, m.metadata);
                }
                _ => {
                    return Err(CaptureError::corrupt(
                        &path,
                        format!("metadata record {:?} does not parse", index.name),
                    ));
                }
            }
        }
        let mut attachments = Vec::new();
        let mut attachment_locations = BTreeMap::new();
        for a in &summary.attachment_indexes {
            attachments.push(AttachmentInfo {
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                size_bytes: a.data_size,
                log_time_ns: a.log_time,
            });
            attachment_locations.insert(
                a.name.clone(),
                AttachmentLocation {
                    offset: a.offset,
                    length: a.length,
                },
            );
        }
        // Per-channel statistics: counts from the summary, first and last times from the
        // message indexes that follow each chunk (small reads).
        let mut stats = scan::message_index_times(&path, summary)?;
        for (id, n) in &counts {
            stats.entry(*id).or_default().count = *n;
        }
        Self::assemble(Assembly {
            path,
            file_size,
            profile: scanned.profile.unwrap_or_default(),
            library: scanned.library.unwrap_or_default(),
            channels,
            stats,
            metadata,
            attachments,
            attachment_locations,
            calibrations: scanned.calibrations,
            transforms: scanned.transforms,
            summary_present: true,
            damage: None,
        })
    }

    fn open_linear(path: &Path, file_size: u64) -> Result<Self> {
        let scanned = scan::scan(
            path,
            ScanOptions {
                frame_headers: false,
                first_frames: false,
                statics: true,
                stop: StopAt::End,
            },
        )?;
        let damage = scanned.damage.clone().map(|d| Damaged {
            readable_frames: scanned.frames,
            reason: d.reason().to_owned(),
            corrupt: matches!(d, Damage::Corrupt(_)),
        });
        let metadata: BTreeMap<_, _> = scanned.metadata.into_iter().collect();
        let frames = scanned.frames;
        let scan_damage = scanned.damage;
        let assembled = Self::assemble(Assembly {
            path: path.to_owned(),
            file_size,
            profile: scanned.profile.unwrap_or_default(),
            library: scanned.library.unwrap_or_default(),
            channels: scanned.channels,
            stats: scanned.stats,
            metadata,
            attachments: scanned.attachments,
            attachment_locations: BTreeMap::new(),
            calibrations: scanned.calibrations,
            transforms: scanned.transforms,
            summary_present: false,
            damage,
        });
        match (assembled, scan_damage) {
            // The damage came before what the take needs (metadata, calibration, tf): report
            // the damage, not its consequence.
            (Err(_), Some(d)) => Err(d.into_error(path, frames)),
            (result, _) => result,
        }
    }

    fn assemble(a: Assembly) -> Result<Self> {
        let path = a.path;
        let session_map =
            a.metadata
                .get(SESSION_METADATA_NAME)
                .ok_or_else(|| CaptureError::MissingMetadata {
                    path: path.clone(),
                    key: SESSION_METADATA_NAME.to_owned(),
                })?;
        let session = SessionMetadata::from_map(session_map, &path)?;

        // Frame channels by stream, in channel id order.
        let mut frame_channels: Vec<(u16, &ChannelDecl)> = Vec::new();
        let mut calibration_order: Vec<String> = Vec::new();
        for (id, ch) in &a.channels {
            match &ch.role {
                ChannelRole::Color { .. } | ChannelRole::Depth { .. } => {
                    frame_channels.push((*id, ch));
                }
                ChannelRole::Calibration { stream } => {
                    if ch.schema_name == SCHEMA_CALIBRATION || ch.schema_name.is_empty() {
                        calibration_order.push(stream.clone());
                    }
                }
                ChannelRole::Tf | ChannelRole::Other => {}
            }
        }
        // Stream order: calibration channel order (the writer creates them in rig order), then
        // any stream with frames but listed later.
        let mut order: Vec<String> = Vec::new();
        for s in calibration_order.iter().cloned().chain(
            frame_channels
                .iter()
                .filter_map(|(_, c)| c.role.frame_stream().map(|(s, _)| s.to_owned())),
        ) {
            if !order.contains(&s) {
                order.push(s);
            }
        }

        // Reference: the parent of the transforms, else the first stream.
        let tf_parent = a.transforms.first().map(|t| t.parent_frame_id.clone());
        if let Some(parent) = &tf_parent {
            if let Some(t) = a.transforms.iter().find(|t| &t.parent_frame_id != parent) {
                return Err(CaptureError::corrupt(
                    &path,
                    format!(
                        "transforms have two parents ({parent:?} and {:?}); the rig needs one \
                         reference camera",
                        t.parent_frame_id
                    ),
                ));
            }
            if let Some(pos) = order.iter().position(|s| s == parent) {
                let r = order.remove(pos);
                order.insert(0, r);
            }
        }
        let mut cameras = Vec::new();
        let mut streams = Vec::new();
        for name in &order {
            let Some((channel_id, ch)) = frame_channels
                .iter()
                .find(|(_, c)| c.role.frame_stream().is_some_and(|(s, _)| s == name))
            else {
                // A calibration without frames channel: not a stream of this take.
                continue;
            };
            let (kind, storage, device_of) = match &ch.role {
                ChannelRole::Color { compressed, .. } => (
                    StreamKind::Color,
                    if *compressed {
                        FrameStorage::Compressed
                    } else {
                        FrameStorage::Raw
                    },
                    None,
                ),
                ChannelRole::Depth { device_of, .. } => {
                    (StreamKind::Depth, FrameStorage::Raw, device_of.clone())
                }
                _ => continue,
            };
            let calib =
                a.calibrations
                    .get(name)
                    .ok_or_else(|| CaptureError::MissingCalibration {
                        path: path.clone(),
                        stream: name.clone(),
                    })?;
            let intrinsics = intrinsics_from_calibration(calib, &path)?;
            let camera_from_rig: Transform<Camera, RigFrame> = if Some(name) == tf_parent.as_ref()
                || (tf_parent.is_none() && cameras.is_empty())
            {
                Transform::identity()
            } else {
                let t = a
                    .transforms
                    .iter()
                    .find(|t| &t.child_frame_id == name)
                    .ok_or_else(|| {
                        CaptureError::corrupt(
                            &path,
                            format!("stream {name:?} has no transform on /tf"),
                        )
                    })?;
                transform_from_message(t, &path)?.inverse()
            };
            let stats = a.stats.get(channel_id).copied().unwrap_or_default();
            streams.push(StreamInfo {
                name: name.clone(),
                kind,
                topic: ch.topic.clone(),
                channel_id: *channel_id,
                storage,
                device_of: device_of.clone(),
                width: intrinsics.width_px,
                height: intrinsics.height_px,
                frame_count: stats.count,
                first_ns: stats.first_ns,
                last_ns: stats.last_ns,
            });
            cameras.push(RigCamera {
                name: name.clone(),
                kind,
                device_of,
                intrinsics,
                camera_from_rig,
            });
        }
        if cameras.is_empty() {
            return Err(CaptureError::corrupt(
                &path,
                "the take has no image streams",
            ));
        }
        let rig = Rig {
            id: session.rig_id.clone(),
            cameras,
        };
        rig.validate()
            .map_err(|e| CaptureError::corrupt(&path, e.to_string()))?;
        Ok(Self {
            path,
            file_size: a.file_size,
            profile: a.profile,
            library: a.library,
            session,
            metadata: a.metadata,
            rig,
            streams,
            attachments: a.attachments,
            attachment_locations: a.attachment_locations,
            summary_present: a.summary_present,
            damage: a.damage,
            frame_headers: std::sync::OnceLock::new(),
        })
    }

    /// The file.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file in bytes.
    #[must_use]
    pub fn file_size(&self) -> u64 {
        self.file_size
    }

    /// The MCAP header's profile.
    #[must_use]
    pub fn profile(&self) -> &str {
        &self.profile
    }

    /// The MCAP header's library (`pokenet-capture 0.1.0` for takes this crate wrote).
    #[must_use]
    pub fn library(&self) -> &str {
        &self.library
    }

    /// The session metadata.
    #[must_use]
    pub fn session(&self) -> &SessionMetadata {
        &self.session
    }

    /// Every MCAP metadata record, by name (`pokenet.session` among them).
    #[must_use]
    pub fn metadata(&self) -> &BTreeMap<String, BTreeMap<String, String>> {
        &self.metadata
    }

    /// The rig, reconstructed from the calibration and tf messages; its id is the session's
    /// `rig_id`.
    #[must_use]
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// The streams, in rig order.
    #[must_use]
    pub fn streams(&self) -> &[StreamInfo] {
        &self.streams
    }

    /// The stream with this name.
    pub fn stream(&self, name: &str) -> Result<&StreamInfo> {
        self.streams
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| self.unknown_stream(name))
    }

    pub(crate) fn unknown_stream(&self, name: &str) -> CaptureError {
        CaptureError::UnknownStream {
            path: self.path.clone(),
            stream: name.to_owned(),
            known: self
                .streams
                .iter()
                .map(|s| s.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        }
    }

    /// The attachments, in file order.
    #[must_use]
    pub fn attachments(&self) -> &[AttachmentInfo] {
        &self.attachments
    }

    /// The data of the attachment with this name (through the summary index when there is one,
    /// else by scanning the file).
    pub fn attachment(&self, name: &str) -> Result<Vec<u8>> {
        let not_found = || CaptureError::AttachmentNotFound {
            path: self.path.clone(),
            name: name.to_owned(),
        };
        if !self.attachments.iter().any(|a| a.name == name) {
            return Err(not_found());
        }
        if let Some(loc) = self.attachment_locations.get(name) {
            let body = scan::read_record_at(&self.path, loc.offset, loc.length, op::ATTACHMENT)?;
            return match scan::parse(op::ATTACHMENT, &body) {
                Ok(Record::Attachment { data, .. }) => Ok(data.into_owned()),
                Ok(_) => Err(not_found()),
                Err(d) => Err(d.into_error(&self.path, 0)),
            };
        }
        let mut stream = RecordStream::open(&self.path)?;
        let found = stream.next_with(|opcode, data| {
            if opcode != op::ATTACHMENT {
                return Ok(None);
            }
            match scan::parse(opcode, data) {
                Ok(Record::Attachment { header, data, .. }) if header.name == name => {
                    Ok(Some(data.into_owned()))
                }
                Ok(_) => Ok(None),
                Err(d) => Err(StreamError::Damage(d)),
            }
        });
        match found {
            Ok(Some(data)) => Ok(data),
            Ok(None) => Err(not_found()),
            Err(StreamError::Damage(d)) => Err(d.into_error(&self.path, 0)),
            Err(StreamError::Other(e)) => Err(e),
        }
    }

    /// Whether the file has a summary section (a finished take has one).
    #[must_use]
    pub fn has_summary(&self) -> bool {
        self.summary_present
    }

    /// For a file opened by a linear scan that stopped early: what it found. `None` for a
    /// complete file.
    #[must_use]
    pub fn damage(&self) -> Option<&Damaged> {
        self.damage.as_ref()
    }

    /// Every frame, in file order, decoded, streaming: the file is read in pieces, so memory
    /// stays bounded by a chunk. A truncated file yields every complete frame and then one
    /// [`CaptureError::Truncated`] with their count; any other damage yields one error. The
    /// iterator ends after an error.
    ///
    /// Frames of a chunk are yielded as they are decompressed; the chunk's CRC is checked at its
    /// end, and a mismatch is reported as [`CaptureError::Corrupt`] after them.
    #[must_use]
    pub fn frames(&self) -> Frames {
        let streams = self.stream_sizes();
        match RecordStream::open(&self.path) {
            Ok(stream) => Frames {
                path: self.path.clone(),
                stream: Some(stream),
                pending_error: None,
                channels: BTreeMap::new(),
                schemas: BTreeMap::new(),
                streams,
                count: 0,
                finished: false,
            },
            Err(e) => Frames {
                path: self.path.clone(),
                stream: None,
                pending_error: Some(e),
                channels: BTreeMap::new(),
                schemas: BTreeMap::new(),
                streams,
                count: 0,
                finished: false,
            },
        }
    }

    /// Stream name → kind and calibrated size, what a frame of each stream must match.
    fn stream_sizes(&self) -> BTreeMap<String, (StreamKind, u32, u32)> {
        self.streams
            .iter()
            .map(|s| (s.name.clone(), (s.kind, s.width, s.height)))
            .collect()
    }

    /// Reads the frames `wanted` (`(stream, log time ns, sequence)` each) through the summary's
    /// chunk index: only the chunks whose time span holds one of them are read and
    /// decompressed, each checked against its CRC before a frame of it is decoded. `Ok(None)`
    /// where the take has no summary, or its index does not lead to every frame; the caller
    /// then streams the file instead.
    pub(crate) fn frames_by_index(
        &self,
        wanted: &[(String, u64, u32)],
    ) -> Result<Option<Vec<Frame>>> {
        if !self.summary_present {
            return Ok(None);
        }
        let Some(info) = scan::read_summary(&self.path, self.file_size)? else {
            return Ok(None);
        };
        let summary = &info.summary;
        let streams = self.stream_sizes();
        // Frame channels: id → role.
        let roles: BTreeMap<u16, ChannelRole> = summary
            .channels
            .iter()
            .map(|(id, ch)| {
                let schema = ch
                    .schema
                    .as_ref()
                    .map(|s| s.name.as_str())
                    .unwrap_or_default();
                (*id, ChannelRole::classify(&ch.topic, schema, &ch.metadata))
            })
            .filter(|(_, role)| role.frame_stream().is_some())
            .collect();
        let on_stream = |id: u16, name: &str| {
            roles
                .get(&id)
                .and_then(ChannelRole::frame_stream)
                .is_some_and(|(n, _)| n == name)
        };
        let mut found: Vec<Option<Frame>> = vec![None; wanted.len()];
        for chunk in &summary.chunk_indexes {
            let needed: Vec<usize> = (0..wanted.len())
                .filter(|&k| {
                    let (name, t, _) = &wanted[k];
                    found[k].is_none()
                        && (chunk.message_start_time..=chunk.message_end_time).contains(t)
                        && chunk
                            .message_index_offsets
                            .keys()
                            .any(|&id| on_stream(id, name))
                })
                .collect();
            if needed.is_empty() {
                continue;
            }
            let at = chunk.chunk_start_offset;
            let damaged = |e: mcap::McapError| {
                CaptureError::corrupt(&self.path, format!("chunk at byte {at}: {e}"))
            };
            let body = scan::read_record_at(&self.path, at, chunk.chunk_length, op::CHUNK)?;
            let Record::Chunk { header, data } =
                mcap::parse_record(op::CHUNK, &body).map_err(damaged)?
            else {
                return Err(CaptureError::corrupt(
                    &self.path,
                    format!("the chunk index points at byte {at}, which holds no chunk"),
                ));
            };
            // Gathered over the whole chunk first: its CRC is checked as its end is read.
            let mut hits = Vec::new();
            for record in mcap::read::ChunkReader::new(header, &data).map_err(damaged)? {
                if let Record::Message { header, data } = record.map_err(damaged)?
                    && let Some(&k) = needed.iter().find(|&&k| {
                        let (name, t, sequence) = &wanted[k];
                        header.log_time == *t
                            && header.sequence == *sequence
                            && on_stream(header.channel_id, name)
                    })
                {
                    hits.push((k, header.channel_id, data.into_owned()));
                }
            }
            for (k, id, data) in hits {
                let (_, t, sequence) = &wanted[k];
                found[k] = frame_of_message(&roles[&id], &streams, *t, *sequence, &data)
                    .map_err(|d| d.into_error(&self.path, 0))?;
            }
        }
        Ok(found.into_iter().collect())
    }
}

struct Assembly {
    path: PathBuf,
    file_size: u64,
    profile: String,
    library: String,
    channels: BTreeMap<u16, ChannelDecl>,
    stats: BTreeMap<u16, ChannelStats>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    attachments: Vec<AttachmentInfo>,
    attachment_locations: BTreeMap<String, AttachmentLocation>,
    calibrations: BTreeMap<String, foxglove::messages::CameraCalibration>,
    transforms: Vec<foxglove::messages::FrameTransform>,
    summary_present: bool,
    damage: Option<Damaged>,
}

/// The iterator of [`Take::frames`].
pub struct Frames {
    path: PathBuf,
    stream: Option<RecordStream>,
    pending_error: Option<CaptureError>,
    channels: BTreeMap<u16, ChannelRole>,
    schemas: BTreeMap<u16, String>,
    /// Stream name → kind and calibrated size.
    streams: BTreeMap<String, (StreamKind, u32, u32)>,
    count: u64,
    finished: bool,
}

impl std::fmt::Debug for Frames {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frames")
            .field("path", &self.path)
            .field("frames_read", &self.count)
            .finish_non_exhaustive()
    }
}

impl Frames {
    /// Frames yielded so far.
    #[must_use]
    pub fn frames_read(&self) -> u64 {
        self.count
    }
}

impl Iterator for Frames {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.finished {
            return None;
        }
        if let Some(e) = self.pending_error.take() {
            self.finished = true;
            return Some(Err(e));
        }
        let Some(stream) = self.stream.as_mut() else {
            self.finished = true;
            return None;
        };
        let path = &self.path;
        let channels = &mut self.channels;
        let schemas = &mut self.schemas;
        let streams = &self.streams;
        let result = stream.next_with(|opcode, data| {
            if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
                return Ok(None);
            }
            match scan::parse(opcode, data).map_err(StreamError::Damage)? {
                Record::Schema { header, .. } => {
                    schemas.insert(header.id, header.name);
                    Ok(None)
                }
                Record::Channel(ch) => {
                    let schema = schemas.get(&ch.schema_id).cloned().unwrap_or_default();
                    channels.insert(
                        ch.id,
                        ChannelRole::classify(&ch.topic, &schema, &ch.metadata),
                    );
                    Ok(None)
                }
                Record::Message { header, data } => {
                    let Some(role) = channels.get(&header.channel_id) else {
                        return Err(StreamError::Damage(Damage::Corrupt(format!(
                            "message on channel {} before its channel record",
                            header.channel_id
                        ))));
                    };
                    frame_of_message(role, streams, header.log_time, header.sequence, &data)
                        .map_err(StreamError::Damage)
                }
                _ => Ok(None),
            }
        });
        match result {
            Ok(Some(frame)) => {
                self.count += 1;
                Some(Ok(frame))
            }
            Ok(None) => {
                self.finished = true;
                None
            }
            Err(StreamError::Damage(d)) => {
                self.finished = true;
                Some(Err(d.into_error(path, self.count)))
            }
            Err(StreamError::Other(e)) => {
                self.finished = true;
                Some(Err(e))
            }
        }
    }
}

impl std::iter::FusedIterator for Frames {}

/// The frame a message carries: `Ok(None)` for a message that is not a frame of a stream in
/// `streams` (stream name → kind and calibrated size), damage where the frame does not decode
/// or does not match its stream.
fn frame_of_message(
    role: &ChannelRole,
    streams: &BTreeMap<String, (StreamKind, u32, u32)>,
    log_time_ns: u64,
    sequence: u32,
    data: &[u8],
) -> std::result::Result<Option<Frame>, Damage> {
    let Some((name, _)) = role.frame_stream() else {
        return Ok(None);
    };
    let Some(&(kind, width, height)) = streams.get(name) else {
        return Ok(None);
    };
    let image = decode_frame(role, data, name, (width, height))
        .map_err(|e| Damage::Corrupt(e.to_string()))?;
    let size = image.size();
    let image_kind = match image {
        FrameImage::Depth16 { .. } => StreamKind::Depth,
        _ => StreamKind::Color,
    };
    if image_kind != kind || size != (width, height) {
        return Err(Damage::Corrupt(format!(
            "stream {name:?}: a {}x{} {image_kind:?} frame on a {width}x{height} {kind:?} \
             stream",
            size.0, size.1
        )));
    }
    Ok(Some(Frame {
        stream: name.to_owned(),
        kind,
        timestamp_ns: log_time_ns,
        sequence,
        image,
    }))
}

/// The size a PNG's header announces.
fn png_size(bytes: &[u8]) -> Option<(u32, u32)> {
    if bytes.get(..8)? != b"\x89PNG\r\n\x1a\n" || bytes.get(12..16)? != b"IHDR" {
        return None;
    }
    let w = u32::from_be_bytes(bytes.get(16..20)?.try_into().ok()?);
    let h = u32::from_be_bytes(bytes.get(20..24)?.try_into().ok()?);
    Some((w, h))
}

fn decode_frame(
    role: &ChannelRole,
    data: &[u8],
    stream: &str,
    expected: (u32, u32),
) -> Result<FrameImage> {
    let what = format!("stream {stream:?}");
    let undecodable = |e: prost::DecodeError| CaptureError::BadImage {
        what: format!("{what}: message does not decode: {e}"),
    };
    match role {
        ChannelRole::Color {
            compressed: true, ..
        } => {
            let msg: CompressedImage = prost::Message::decode(data).map_err(undecodable)?;
            // Check the announced size before decoding, so a corrupt header cannot make the
            // decoder allocate a huge image.
            if let Some(size) = png_size(&msg.data)
                && size != expected
            {
                return Err(CaptureError::BadImage {
                    what: format!(
                        "{what}: a {}x{} PNG on a {}x{} stream",
                        size.0, size.1, expected.0, expected.1
                    ),
                });
            }
            decode_image(&msg.data, &what)
        }
        ChannelRole::Color { .. } => {
            let msg: RawImage = prost::Message::decode(data).map_err(undecodable)?;
            if msg.encoding == "16UC1" || msg.encoding == "mono16" {
                return Err(CaptureError::BadImage {
                    what: format!("{what}: a colour stream has a {} frame", msg.encoding),
                });
            }
            raw_to_frame(
                &msg.encoding,
                msg.width,
                msg.height,
                msg.step,
                &msg.data,
                &what,
            )
        }
        ChannelRole::Depth { .. } => {
            let msg: RawImage = prost::Message::decode(data).map_err(undecodable)?;
            if msg.encoding != "16UC1" && msg.encoding != "mono16" {
                return Err(CaptureError::BadImage {
                    what: format!(
                        "{what}: depth frames must be 16UC1, this one is {:?}",
                        msg.encoding
                    ),
                });
            }
            raw_to_frame(
                &msg.encoding,
                msg.width,
                msg.height,
                msg.step,
                &msg.data,
                &what,
            )
        }
        _ => Err(CaptureError::BadImage {
            what: format!("{what}: not a frame channel"),
        }),
    }
}
