//! Streaming MCAP records out of a file with bounded memory, and the one linear scan that the
//! reader, the synchroniser and the inspector share.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use foxglove::messages::{CameraCalibration, FrameTransform};
use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::{McapError, sans_io::SummaryReadEvent};

use crate::error::{CaptureError, Result};
use crate::layout::ChannelRole;

/// No single record (a message; a chunk's records are read one at a time) may be larger: a
/// corrupt length must not make the reader allocate without bound.
pub(crate) const RECORD_LENGTH_LIMIT: usize = 512 * 1024 * 1024;

/// The record length limit for a file: its size, but at least 64 MiB (a compressed chunk may
/// hold a record larger than the file) and at most [`RECORD_LENGTH_LIMIT`].
pub(crate) fn record_length_limit(file_size: u64) -> usize {
    usize::try_from(file_size)
        .unwrap_or(usize::MAX)
        .clamp(64 * 1024 * 1024, RECORD_LENGTH_LIMIT)
}

/// Smallest read from the file.
const READ_SIZE: usize = 256 * 1024;

/// Why a scan stopped early.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Damage {
    /// The file ends inside the data (or summary) section.
    Truncated(String),
    /// A record is inconsistent (bad CRC, impossible length, …).
    Corrupt(String),
}

impl Damage {
    pub(crate) fn from_mcap(e: &McapError) -> Self {
        match e {
            McapError::UnexpectedEof => {
                Self::Truncated("the file ends in the middle of a record".into())
            }
            other => Self::Corrupt(other.to_string()),
        }
    }

    pub(crate) fn reason(&self) -> &str {
        match self {
            Self::Truncated(r) | Self::Corrupt(r) => r,
        }
    }

    pub(crate) fn into_error(self, path: &Path, readable_frames: u64) -> CaptureError {
        match self {
            Self::Truncated(reason) => CaptureError::Truncated {
                path: path.to_owned(),
                readable_frames,
                reason,
            },
            Self::Corrupt(reason) => CaptureError::Corrupt {
                path: path.to_owned(),
                reason,
            },
        }
    }
}

/// An error while streaming records: damage to the file, or a failure of the file itself.
#[derive(Debug)]
pub(crate) enum StreamError {
    Damage(Damage),
    Other(CaptureError),
}

impl From<CaptureError> for StreamError {
    fn from(e: CaptureError) -> Self {
        Self::Other(e)
    }
}

/// Opens a take file and checks it starts like an MCAP.
pub(crate) fn open_checked(path: &Path) -> Result<(File, u64)> {
    let mut file = File::open(path).map_err(|e| CaptureError::io(path, e))?;
    let size = file
        .metadata()
        .map_err(|e| CaptureError::io(path, e))?
        .len();
    if size == 0 {
        return Err(CaptureError::Empty {
            path: path.to_owned(),
        });
    }
    let mut magic = [0u8; 8];
    let mut got = 0;
    while got < magic.len() {
        match file.read(&mut magic[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(CaptureError::io(path, e)),
        }
    }
    if magic[..got] != mcap::MAGIC[..got] {
        return Err(CaptureError::NotMcap {
            path: path.to_owned(),
        });
    }
    if got < magic.len() {
        return Err(CaptureError::Truncated {
            path: path.to_owned(),
            readable_frames: 0,
            reason: "the file ends inside the MCAP magic".into(),
        });
    }
    file.seek(SeekFrom::Start(0))
        .map_err(|e| CaptureError::io(path, e))?;
    Ok((file, size))
}

/// Pulls raw records out of a file through [`LinearReader`], reading it in pieces.
pub(crate) struct RecordStream {
    path: PathBuf,
    file: File,
    reader: LinearReader,
    done: bool,
}

impl RecordStream {
    pub(crate) fn open(path: &Path) -> Result<Self> {
        let (file, size) = open_checked(path)?;
        // Chunks are checked before any of their records is yielded, so a frame is only ever
        // read from a chunk that is intact: "readable frames" of a damaged file are sound.
        let options = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(record_length_limit(size));
        Ok(Self {
            path: path.to_owned(),
            file,
            reader: LinearReader::new_with_options(options),
            done: false,
        })
    }

    /// Feeds records to `f` until it returns `Some`, the file ends (`Ok(None)`) or an error.
    /// After an error or the end every further call returns `Ok(None)`.
    pub(crate) fn next_with<T>(
        &mut self,
        mut f: impl FnMut(u8, &[u8]) -> std::result::Result<Option<T>, StreamError>,
    ) -> std::result::Result<Option<T>, StreamError> {
        if self.done {
            return Ok(None);
        }
        let result = self.pump(&mut f);
        if !matches!(result, Ok(Some(_))) {
            self.done = true;
        }
        result
    }

    fn pump<T>(
        &mut self,
        f: &mut impl FnMut(u8, &[u8]) -> std::result::Result<Option<T>, StreamError>,
    ) -> std::result::Result<Option<T>, StreamError> {
        loop {
            let event = match self.reader.next_event() {
                None => return Ok(None),
                Some(Err(e)) => return Err(StreamError::Damage(Damage::from_mcap(&e))),
                Some(Ok(event)) => event,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need.max(READ_SIZE));
                    let n = loop {
                        match self.file.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            Err(e) => {
                                return Err(StreamError::Other(CaptureError::io(&self.path, e)));
                            }
                        }
                    };
                    self.reader.notify_read(n);
                }
                LinearReadEvent::Record { opcode, data } => {
                    if let Some(t) = f(opcode, data)? {
                        return Ok(Some(t));
                    }
                }
            }
        }
    }
}

/// Parses a record, refusing attachment records whose lengths would make the MCAP parser slice
/// out of bounds.
pub(crate) fn parse(opcode: u8, data: &[u8]) -> std::result::Result<Record<'_>, Damage> {
    if opcode == op::ATTACHMENT {
        check_attachment_bounds(data)?;
    }
    mcap::parse_record(opcode, data).map_err(|e| Damage::from_mcap(&e))
}

fn check_attachment_bounds(data: &[u8]) -> std::result::Result<(), Damage> {
    let bad = || Damage::Corrupt("attachment record lengths exceed the record".into());
    let mut pos: usize = 16; // log_time, create_time
    for _ in 0..2 {
        let len_bytes = data.get(pos..pos.saturating_add(4)).ok_or_else(bad)?;
        let len = u32::from_le_bytes(len_bytes.try_into().map_err(|_| bad())?);
        pos = pos
            .checked_add(4)
            .and_then(|p| p.checked_add(usize::try_from(len).ok()?))
            .ok_or_else(bad)?;
    }
    let len_bytes = data.get(pos..pos.saturating_add(8)).ok_or_else(bad)?;
    let data_len = u64::from_le_bytes(len_bytes.try_into().map_err(|_| bad())?);
    let end = pos
        .checked_add(8)
        .and_then(|p| p.checked_add(usize::try_from(data_len).ok()?))
        .and_then(|p| p.checked_add(4))
        .ok_or_else(bad)?;
    if end > data.len() {
        return Err(bad());
    }
    Ok(())
}

/// The parts of the summary section this crate uses.
pub(crate) struct SummaryInfo {
    pub(crate) summary: mcap::Summary,
}

/// Reads the summary section through its footer, seeking; `None` when the file has no summary
/// or its end is damaged (the caller then scans linearly).
pub(crate) fn read_summary(path: &Path, file_size: u64) -> Result<Option<SummaryInfo>> {
    let mut file = File::open(path).map_err(|e| CaptureError::io(path, e))?;
    let options = mcap::sans_io::SummaryReaderOptions::default()
        .with_file_size(file_size)
        .with_record_length_limit(record_length_limit(file_size));
    let mut reader = mcap::sans_io::SummaryReader::new_with_options(options);
    while let Some(event) = reader.next_event() {
        let Ok(event) = event else {
            return Ok(None);
        };
        match event {
            SummaryReadEvent::ReadRequest(n) => {
                let buf = reader.insert(n);
                let read = loop {
                    match file.read(buf) {
                        Ok(r) => break r,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(CaptureError::io(path, e)),
                    }
                };
                reader.notify_read(read);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to).map_err(|e| CaptureError::io(path, e))?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish().map(|summary| SummaryInfo { summary }))
}

/// Reads one top-level record at `offset`, `length` bytes long (opcode and length included).
pub(crate) fn read_record_at(
    path: &Path,
    offset: u64,
    length: u64,
    expected_opcode: u8,
) -> Result<Vec<u8>> {
    let mut file = File::open(path).map_err(|e| CaptureError::io(path, e))?;
    let file_size = file
        .metadata()
        .map_err(|e| CaptureError::io(path, e))?
        .len();
    if length < 9
        || offset.checked_add(length).is_none_or(|end| end > file_size)
        || usize::try_from(length).is_err()
    {
        return Err(CaptureError::corrupt(
            path,
            format!("summary index points outside the file (offset {offset}, length {length})"),
        ));
    }
    file.seek(SeekFrom::Start(offset))
        .map_err(|e| CaptureError::io(path, e))?;
    let mut buf = vec![0u8; usize::try_from(length).unwrap_or(0)];
    file.read_exact(&mut buf)
        .map_err(|e| CaptureError::io(path, e))?;
    if buf[0] != expected_opcode {
        return Err(CaptureError::corrupt(
            path,
            "summary index does not point at the expected record",
        ));
    }
    let body_len = u64::from_le_bytes(buf[1..9].try_into().unwrap_or([0; 8]));
    if body_len != length - 9 {
        return Err(CaptureError::corrupt(
            path,
            "summary index length does not match the record",
        ));
    }
    buf.drain(..9);
    Ok(buf)
}

/// First and last log time per channel from the message index records after each chunk (the
/// counts are left 0). Damaged or missing indexes leave channels out: the times are optional.
pub(crate) fn message_index_times(
    path: &Path,
    summary: &mcap::Summary,
) -> Result<BTreeMap<u16, ChannelStats>> {
    let mut out: BTreeMap<u16, ChannelStats> = BTreeMap::new();
    let mut file = File::open(path).map_err(|e| CaptureError::io(path, e))?;
    let file_size = file
        .metadata()
        .map_err(|e| CaptureError::io(path, e))?
        .len();
    let mut buf = Vec::new();
    for chunk in &summary.chunk_indexes {
        let Some(&start) = chunk.message_index_offsets.values().min() else {
            continue;
        };
        let len = chunk.message_index_length;
        let Ok(len_usize) = usize::try_from(len) else {
            continue;
        };
        if len_usize > RECORD_LENGTH_LIMIT || start.checked_add(len).is_none_or(|e| e > file_size) {
            continue;
        }
        buf.resize(len_usize, 0);
        if file.seek(SeekFrom::Start(start)).is_err() || file.read_exact(&mut buf).is_err() {
            continue;
        }
        let mut pos = 0usize;
        while pos + 9 <= buf.len() {
            let opcode = buf[pos];
            let body_len = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().unwrap_or([0; 8]));
            let Some(end) = usize::try_from(body_len)
                .ok()
                .and_then(|l| (pos + 9).checked_add(l))
                .filter(|e| *e <= buf.len())
            else {
                break;
            };
            if opcode == op::MESSAGE_INDEX
                && let Ok(Record::MessageIndex(index)) =
                    mcap::parse_record(opcode, &buf[pos + 9..end])
            {
                let s = out.entry(index.channel_id).or_default();
                for e in &index.records {
                    s.first_ns = Some(s.first_ns.map_or(e.log_time, |f| f.min(e.log_time)));
                    s.last_ns = Some(s.last_ns.map_or(e.log_time, |l| l.max(e.log_time)));
                }
            }
            pos = end;
        }
    }
    Ok(out)
}

/// A channel as the file declares it.
#[derive(Debug, Clone)]
pub(crate) struct ChannelDecl {
    pub(crate) topic: String,
    pub(crate) schema_name: String,
    pub(crate) message_encoding: String,
    pub(crate) role: ChannelRole,
}

/// Per-channel message statistics.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct ChannelStats {
    pub(crate) count: u64,
    pub(crate) first_ns: Option<u64>,
    pub(crate) last_ns: Option<u64>,
}

impl ChannelStats {
    pub(crate) fn add(&mut self, t: u64) {
        self.count += 1;
        self.first_ns = Some(self.first_ns.map_or(t, |f| f.min(t)));
        self.last_ns = Some(self.last_ns.map_or(t, |l| l.max(t)));
    }
}

/// An attachment as listed by the file.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct AttachmentInfo {
    /// Its name.
    pub name: String,
    /// Its media type, e.g. `application/yaml`.
    pub media_type: String,
    /// Size of its data in bytes.
    pub size_bytes: u64,
    /// Its log time, ns.
    pub log_time_ns: u64,
}

/// When a linear scan may stop before the end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum StopAt {
    /// Read to the end.
    End,
    /// Stop once every calibration channel has a message and `tf_wanted` transforms were read.
    Statics { tf_wanted: usize },
}

/// What to collect beyond the declarations.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ScanOptions {
    /// Keep `(log_time, sequence)` of every frame, per stream.
    pub(crate) frame_headers: bool,
    /// Decode the first frame of each stream (its encoding and size).
    pub(crate) first_frames: bool,
    /// Decode calibration and tf messages.
    pub(crate) statics: bool,
    pub(crate) stop: StopAt,
}

/// The encoding and size of a stream's first frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct FirstFrame {
    pub(crate) encoding: String,
    pub(crate) width: u32,
    pub(crate) height: u32,
}

/// Everything one linear scan found.
#[derive(Debug, Default)]
pub(crate) struct ScanResult {
    pub(crate) profile: Option<String>,
    pub(crate) library: Option<String>,
    pub(crate) schemas: BTreeMap<u16, String>,
    pub(crate) channels: BTreeMap<u16, ChannelDecl>,
    pub(crate) stats: BTreeMap<u16, ChannelStats>,
    pub(crate) frame_headers: BTreeMap<String, Vec<(u64, u32)>>,
    pub(crate) first_frames: BTreeMap<String, FirstFrame>,
    pub(crate) metadata: Vec<(String, BTreeMap<String, String>)>,
    pub(crate) attachments: Vec<AttachmentInfo>,
    pub(crate) calibrations: BTreeMap<String, CameraCalibration>,
    pub(crate) transforms: Vec<FrameTransform>,
    /// Frame messages (colour or depth) read.
    pub(crate) frames: u64,
    /// Whether the reader reached the end magic.
    pub(crate) complete: bool,
    pub(crate) damage: Option<Damage>,
}

/// Scans the file from the start. Damage ends the scan and is recorded in the result; only a
/// failure to open or read the file is an error.
pub(crate) fn scan(path: &Path, options: ScanOptions) -> Result<ScanResult> {
    let mut stream = RecordStream::open(path)?;
    let mut out = ScanResult::default();
    let mut seen_calibration: BTreeMap<u16, bool> = BTreeMap::new();
    let result = stream.next_with(
        |opcode, data| -> std::result::Result<Option<bool>, StreamError> {
            let record = parse(opcode, data).map_err(StreamError::Damage)?;
            match record {
                Record::Header(h) => {
                    out.profile = Some(h.profile);
                    out.library = Some(h.library);
                }
                Record::Schema { header, .. } => {
                    out.schemas.insert(header.id, header.name);
                }
                Record::Channel(ch) => {
                    let schema_name = out.schemas.get(&ch.schema_id).cloned().unwrap_or_default();
                    let role = ChannelRole::classify(&ch.topic, &schema_name, &ch.metadata);
                    if matches!(role, ChannelRole::Calibration { .. }) {
                        seen_calibration.entry(ch.id).or_insert(false);
                    }
                    out.channels.insert(
                        ch.id,
                        ChannelDecl {
                            topic: ch.topic,
                            schema_name,
                            message_encoding: ch.message_encoding,
                            role,
                        },
                    );
                }
                Record::Message { header, data } => {
                    let Some(decl) = out.channels.get(&header.channel_id) else {
                        return Err(StreamError::Damage(Damage::Corrupt(format!(
                            "message on channel {} before its channel record",
                            header.channel_id
                        ))));
                    };
                    out.stats
                        .entry(header.channel_id)
                        .or_default()
                        .add(header.log_time);
                    match &decl.role {
                        ChannelRole::Color { stream, compressed } => {
                            out.frames += 1;
                            if options.frame_headers {
                                out.frame_headers
                                    .entry(stream.clone())
                                    .or_default()
                                    .push((header.log_time, header.sequence));
                            }
                            if options.first_frames
                                && !out.first_frames.contains_key(stream)
                                && let Some(ff) = first_frame(&data, *compressed)
                            {
                                out.first_frames.insert(stream.clone(), ff);
                            }
                        }
                        ChannelRole::Depth { stream, .. } => {
                            out.frames += 1;
                            if options.frame_headers {
                                out.frame_headers
                                    .entry(stream.clone())
                                    .or_default()
                                    .push((header.log_time, header.sequence));
                            }
                            if options.first_frames
                                && !out.first_frames.contains_key(stream)
                                && let Some(ff) = first_frame(&data, false)
                            {
                                out.first_frames.insert(stream.clone(), ff);
                            }
                        }
                        ChannelRole::Calibration { stream } => {
                            if options.statics && !out.calibrations.contains_key(stream) {
                                let msg: CameraCalibration = prost::Message::decode(&*data)
                                    .map_err(|e| {
                                        StreamError::Damage(Damage::Corrupt(format!(
                                            "calibration message of {stream:?} does not decode: {e}"
                                        )))
                                    })?;
                                out.calibrations.insert(stream.clone(), msg);
                            }
                            seen_calibration.insert(header.channel_id, true);
                        }
                        ChannelRole::Tf => {
                            if options.statics {
                                let msg: FrameTransform =
                                    prost::Message::decode(&*data).map_err(|e| {
                                        StreamError::Damage(Damage::Corrupt(format!(
                                            "tf message does not decode: {e}"
                                        )))
                                    })?;
                                out.transforms.push(msg);
                            }
                        }
                        ChannelRole::Other => {}
                    }
                    if let StopAt::Statics { tf_wanted } = options.stop
                        && !seen_calibration.is_empty()
                        && seen_calibration.values().all(|s| *s)
                        && out.transforms.len() >= tf_wanted
                    {
                        return Ok(Some(false));
                    }
                }
                Record::Metadata(m) => out.metadata.push((m.name, m.metadata)),
                Record::Attachment { header, data, .. } => out.attachments.push(AttachmentInfo {
                    name: header.name,
                    media_type: header.media_type,
                    size_bytes: data.len() as u64,
                    log_time_ns: header.log_time,
                }),
                _ => {}
            }
            Ok(None)
        },
    );
    match result {
        Ok(Some(_)) => {}
        Ok(None) => out.complete = true,
        Err(StreamError::Damage(d)) => out.damage = Some(d),
        Err(StreamError::Other(e)) => return Err(e),
    }
    Ok(out)
}

fn first_frame(data: &[u8], compressed: bool) -> Option<FirstFrame> {
    if compressed {
        let msg: foxglove::messages::CompressedImage = prost::Message::decode(data).ok()?;
        let img = crate::image::decode_image(&msg.data, "first frame").ok()?;
        let (width, height) = img.size();
        Some(FirstFrame {
            encoding: msg.format,
            width,
            height,
        })
    } else {
        let msg: foxglove::messages::RawImage = prost::Message::decode(data).ok()?;
        Some(FirstFrame {
            encoding: msg.encoding,
            width: msg.width,
            height: msg.height,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attachment_bounds_are_checked() {
        assert!(check_attachment_bounds(&[]).is_err());
        let mut rec = vec![0u8; 16];
        rec.extend_from_slice(&1u32.to_le_bytes());
        rec.push(b'a');
        rec.extend_from_slice(&0u32.to_le_bytes());
        rec.extend_from_slice(&3u64.to_le_bytes());
        rec.extend_from_slice(&[1, 2, 3]);
        rec.extend_from_slice(&0u32.to_le_bytes());
        assert!(check_attachment_bounds(&rec).is_ok());
        assert!(parse(op::ATTACHMENT, &rec).is_ok());
        rec.truncate(rec.len() - 1);
        assert!(check_attachment_bounds(&rec).is_err());
        assert!(parse(op::ATTACHMENT, &rec).is_err());
        let mut huge = vec![0u8; 16];
        huge.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(parse(op::ATTACHMENT, &huge).is_err());
    }
}
