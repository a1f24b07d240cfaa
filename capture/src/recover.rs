//! Recovering an unfinished or damaged take: every intact record is copied into a new, finished
//! MCAP file (summary and indexes included).
//!
//! The input is walked record by record without trusting its summary:
//!
//! - a chunk whose CRC checks is copied whole;
//! - a chunk whose CRC fails (or that does not decompress) is skipped with all its records, and
//!   counted;
//! - a final chunk cut short (a recorder killed while writing it) is decompressed as far as it
//!   goes and its complete records are kept when they parse and their frames decode: they were
//!   written as they are, only the chunk's CRC at the end is missing;
//! - bytes that are not a record (a torn write in the middle) are skipped up to the next chunk
//!   that checks.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use foxglove::messages::{CameraCalibration, CompressedImage, FrameTransform, RawImage};
use mcap::records::{MessageHeader, Metadata, Record, op};
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};
use crate::layout::ChannelRole;
use crate::reader::Take;
use crate::scan::{self, RECORD_LENGTH_LIMIT};
use crate::session::SOFTWARE;
use crate::writer::{ChunkCompression, LIBRARY};

/// The name of the metadata record [`recover`] adds to the file it writes.
pub const RECOVERY_METADATA_NAME: &str = "pokenet.recovery";

/// Options of [`recover`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecoverOptions {
    /// Chunk compression of the recovered file (default zstd level 1).
    pub compression: ChunkCompression,
    /// Target uncompressed chunk size (default 4 MiB).
    pub chunk_size_bytes: u64,
}

impl Default for RecoverOptions {
    fn default() -> Self {
        Self {
            compression: ChunkCompression::Zstd { level: 1 },
            chunk_size_bytes: 4 * 1024 * 1024,
        }
    }
}

/// Frames recovered of one stream.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecoveredStream {
    /// The stream.
    pub name: String,
    /// `color` or `depth`.
    pub kind: String,
    /// Frames recovered.
    pub frames: u64,
    /// Of them, frames salvaged from a chunk cut short.
    pub salvaged: u64,
    /// Timestamp of the first frame, ns.
    pub first_ns: Option<u64>,
    /// Timestamp of the last frame, ns.
    pub last_ns: Option<u64>,
}

/// What [`recover`] did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecoverReport {
    /// The damaged file.
    pub input: PathBuf,
    /// The recovered file.
    pub output: PathBuf,
    /// Size of the input.
    pub input_bytes: u64,
    /// Size of the output.
    pub output_bytes: u64,
    /// Whether the input was already a finished MCAP (it had its footer).
    pub input_complete: bool,
    /// Every frame stream.
    pub streams: Vec<RecoveredStream>,
    /// Messages copied (frames, calibration, tf, anything else).
    pub messages: u64,
    /// Intact chunks read.
    pub chunks_read: u64,
    /// Chunks skipped because their CRC failed or they did not decompress.
    pub chunks_skipped: u64,
    /// Messages salvaged from a final chunk cut short.
    pub salvaged_messages: u64,
    /// Messages dropped because their channel's record was lost with a skipped chunk.
    pub orphaned_messages: u64,
    /// Messages of a cut chunk that did not parse or decode (the cut itself).
    pub rejected_messages: u64,
    /// Bytes of the input that held nothing usable (damaged records, a torn record header),
    /// not counting a last chunk cut short.
    pub unusable_bytes: u64,
    /// Bytes present of a last chunk cut short (its salvaged records are counted in
    /// [`Self::salvaged_messages`]; 0 when the input does not end in one).
    pub cut_chunk_bytes: u64,
    /// Metadata records copied.
    pub metadata_records: usize,
    /// Attachments copied.
    pub attachments: usize,
    /// How the input ended.
    pub end: String,
    /// Problems with the result (e.g. it lacks a stream's calibration, so it is a valid MCAP
    /// but not a complete take).
    pub warnings: Vec<String>,
}

/// A record read from the input: opcode, body.
enum Next {
    Record(u8, Vec<u8>),
    /// A record whose length runs past the end of the file: what is there.
    Cut(u8, Vec<u8>),
    /// Fewer than 9 bytes remain.
    End(u64),
}

struct Input {
    path: PathBuf,
    file: File,
    size: u64,
    pos: u64,
}

impl Input {
    fn read_exact_at(&mut self, pos: u64, buf: &mut [u8]) -> Result<()> {
        self.file
            .seek(SeekFrom::Start(pos))
            .and_then(|_| self.file.read_exact(buf))
            .map_err(|e| CaptureError::io(&self.path, e))
    }

    fn next(&mut self) -> Result<Next> {
        let remaining = self.size - self.pos;
        if remaining < 9 {
            return Ok(Next::End(remaining));
        }
        let mut head = [0u8; 9];
        self.read_exact_at(self.pos, &mut head)?;
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or([0; 8]));
        let available = remaining - 9;
        let take = len.min(available);
        let Ok(take_usize) = usize::try_from(take) else {
            return Ok(Next::End(remaining));
        };
        if take_usize > RECORD_LENGTH_LIMIT {
            // An impossible length: not a record. The caller resynchronises.
            return Ok(Next::Cut(opcode, Vec::new()));
        }
        let mut body = vec![0u8; take_usize];
        self.read_exact_at(self.pos + 9, &mut body)?;
        if len > available {
            self.pos = self.size;
            Ok(Next::Cut(opcode, body))
        } else {
            self.pos += 9 + len;
            Ok(Next::Record(opcode, body))
        }
    }

    /// Finds the next chunk after `from` whose CRC checks; leaves `pos` at it.
    fn resync(&mut self, from: u64) -> Result<bool> {
        const BLOCK: usize = 1 << 20;
        let mut start = from;
        let mut buf = vec![0u8; BLOCK + 9];
        while start + 9 <= self.size {
            let n = usize::try_from((self.size - start).min((BLOCK + 9) as u64)).unwrap_or(0);
            self.read_exact_at(start, &mut buf[..n])?;
            for i in 0..n.saturating_sub(9) {
                if buf[i] != op::CHUNK {
                    continue;
                }
                let len = u64::from_le_bytes(buf[i + 1..i + 9].try_into().unwrap_or([0; 8]));
                let at = start + i as u64;
                if len < 40 || at + 9 + len > self.size || len > RECORD_LENGTH_LIMIT as u64 {
                    continue;
                }
                let mut body = vec![0u8; usize::try_from(len).unwrap_or(0)];
                self.read_exact_at(at + 9, &mut body)?;
                if matches!(decode_chunk(&body, false), Ok((_, true))) {
                    self.pos = at;
                    return Ok(true);
                }
            }
            start += BLOCK as u64;
        }
        self.pos = self.size;
        Ok(false)
    }
}

/// Decompresses a chunk's records. With `cut`, the chunk is incomplete: as much as decompresses
/// is returned (no CRC check). Returns the records' bytes and whether the CRC checked.
fn decode_chunk(body: &[u8], cut: bool) -> std::result::Result<(Vec<u8>, bool), String> {
    // Header: start, end, uncompressed size, uncompressed CRC, compression, compressed size.
    let u64_at = |p: usize| -> Option<u64> {
        Some(u64::from_le_bytes(body.get(p..p + 8)?.try_into().ok()?))
    };
    let u32_at = |p: usize| -> Option<u32> {
        Some(u32::from_le_bytes(body.get(p..p + 4)?.try_into().ok()?))
    };
    let short = || "the chunk header is incomplete".to_owned();
    let uncompressed_size = u64_at(16).ok_or_else(short)?;
    let crc = u32_at(24).ok_or_else(short)?;
    let name_len = u32_at(28).ok_or_else(short)? as usize;
    let name = body
        .get(32..32 + name_len)
        .and_then(|b| std::str::from_utf8(b).ok())
        .ok_or_else(short)?
        .to_owned();
    let data_start = 32 + name_len + 8;
    let compressed_size = u64_at(32 + name_len).ok_or_else(short)?;
    let data = body.get(data_start..).ok_or_else(short)?;
    let data = if cut {
        data
    } else {
        let n = usize::try_from(compressed_size).map_err(|_| "bad compressed size".to_owned())?;
        data.get(..n)
            .ok_or_else(|| "the compressed size exceeds the chunk".to_owned())?
    };
    let limit = uncompressed_size.min(RECORD_LENGTH_LIMIT as u64);
    let mut out = Vec::new();
    let res = match name.as_str() {
        "" => {
            out.extend_from_slice(&data[..data.len().min(usize::try_from(limit).unwrap_or(0))]);
            Ok(())
        }
        "zstd" => zstd::stream::read::Decoder::new(data)
            .and_then(|d| d.take(limit).read_to_end(&mut out).map(|_| ())),
        "lz4" => {
            lz4::Decoder::new(data).and_then(|d| d.take(limit).read_to_end(&mut out).map(|_| ()))
        }
        other => return Err(format!("unknown chunk compression {other:?}")),
    };
    if cut {
        // Keep what decompressed before the cut.
        return Ok((out, false));
    }
    res.map_err(|e| format!("the chunk does not decompress: {e}"))?;
    if out.len() as u64 != uncompressed_size {
        return Err(format!(
            "the chunk decompresses to {} bytes, not {uncompressed_size}",
            out.len()
        ));
    }
    let ok = crc == 0 || crc32fast::hash(&out) == crc;
    Ok((out, ok))
}

/// Splits a chunk's records: `(opcode, body)` of each complete one.
fn chunk_records(data: &[u8]) -> Vec<(u8, &[u8])> {
    let mut out = Vec::new();
    let mut pos = 0usize;
    while pos + 9 <= data.len() {
        let opcode = data[pos];
        let len = u64::from_le_bytes(data[pos + 1..pos + 9].try_into().unwrap_or([0; 8]));
        let Some(end) = usize::try_from(len)
            .ok()
            .and_then(|l| (pos + 9).checked_add(l))
            .filter(|e| *e <= data.len())
        else {
            break;
        };
        out.push((opcode, &data[pos + 9..end]));
        pos = end;
    }
    out
}

/// Whether a message of a cut chunk is sound: its protobuf decodes and, for a raw image, its
/// pixels are all there.
fn message_is_sound(role: &ChannelRole, data: &[u8]) -> bool {
    match role {
        ChannelRole::Color {
            compressed: true, ..
        } => prost::Message::decode(data).is_ok_and(|m: CompressedImage| !m.data.is_empty()),
        ChannelRole::Color { .. } | ChannelRole::Depth { .. } => prost::Message::decode(data)
            .is_ok_and(|m: RawImage| {
                u64::from(m.step) * u64::from(m.height) == m.data.len() as u64 && m.height > 0
            }),
        ChannelRole::Calibration { .. } => {
            <CameraCalibration as prost::Message>::decode(data).is_ok()
        }
        ChannelRole::Tf => <FrameTransform as prost::Message>::decode(data).is_ok(),
        ChannelRole::Other => true,
    }
}

struct OutChannel {
    id: u16,
    role: ChannelRole,
}

struct Copier {
    writer: mcap::Writer<BufWriter<File>>,
    partial: PathBuf,
    /// Input schema id → (name, output id).
    schemas: BTreeMap<u16, (String, u16)>,
    channels: BTreeMap<u16, OutChannel>,
    streams: BTreeMap<String, RecoveredStream>,
    messages: u64,
    orphaned: u64,
    rejected: u64,
    salvaged: u64,
}

impl Copier {
    fn err(&self) -> impl Fn(mcap::McapError) -> CaptureError + '_ {
        |source| CaptureError::Mcap {
            path: self.partial.clone(),
            source,
        }
    }

    fn record(&mut self, opcode: u8, body: &[u8], salvage: bool) -> Result<()> {
        let Ok(record) = scan::parse(opcode, body) else {
            if salvage {
                self.rejected += 1;
            }
            return Ok(());
        };
        match record {
            Record::Schema { header, data } if !self.schemas.contains_key(&header.id) => {
                let id = self
                    .writer
                    .add_schema(&header.name, &header.encoding, &data)
                    .map_err(|e| CaptureError::Mcap {
                        path: self.partial.clone(),
                        source: e,
                    })?;
                self.schemas.insert(header.id, (header.name, id));
            }
            Record::Channel(ch) => {
                if self.channels.contains_key(&ch.id) {
                    return Ok(());
                }
                let (schema_name, schema_id) = match self.schemas.get(&ch.schema_id) {
                    Some((name, id)) => (name.clone(), *id),
                    None if ch.schema_id == 0 => (String::new(), 0),
                    // Its schema was lost: the channel cannot be declared.
                    None => return Ok(()),
                };
                let id = self
                    .writer
                    .add_channel(schema_id, &ch.topic, &ch.message_encoding, &ch.metadata)
                    .map_err(|e| CaptureError::Mcap {
                        path: self.partial.clone(),
                        source: e,
                    })?;
                let role = ChannelRole::classify(&ch.topic, &schema_name, &ch.metadata);
                if let Some((stream, kind)) = role.frame_stream() {
                    self.streams
                        .entry(stream.to_owned())
                        .or_insert_with(|| RecoveredStream {
                            name: stream.to_owned(),
                            kind: match kind {
                                pokenet_geom::StreamKind::Color => "color",
                                pokenet_geom::StreamKind::Depth => "depth",
                            }
                            .to_owned(),
                            frames: 0,
                            salvaged: 0,
                            first_ns: None,
                            last_ns: None,
                        });
                }
                self.channels.insert(ch.id, OutChannel { id, role });
            }
            Record::Message { header, data } => {
                let Some(out) = self.channels.get(&header.channel_id) else {
                    self.orphaned += 1;
                    return Ok(());
                };
                if salvage && !message_is_sound(&out.role, &data) {
                    self.rejected += 1;
                    return Ok(());
                }
                let h = MessageHeader {
                    channel_id: out.id,
                    ..header
                };
                let stream = out.role.frame_stream().map(|(s, _)| s.to_owned());
                self.writer
                    .write_to_known_channel(&h, &data)
                    .map_err(|e| CaptureError::Mcap {
                        path: self.partial.clone(),
                        source: e,
                    })?;
                self.messages += 1;
                if salvage {
                    self.salvaged += 1;
                }
                if let Some(s) = stream.and_then(|s| self.streams.get_mut(&s)) {
                    s.frames += 1;
                    if salvage {
                        s.salvaged += 1;
                    }
                    let t = header.log_time;
                    s.first_ns = Some(s.first_ns.map_or(t, |f| f.min(t)));
                    s.last_ns = Some(s.last_ns.map_or(t, |l| l.max(t)));
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// Reads every intact record of `input` (a `.partial` file, a truncated copy, a file with a
/// damaged chunk) and writes them as a finished take to `output` (through a temporary file next
/// to it, so `output` appears only complete; the input is never written). The output gets a [`RECOVERY_METADATA_NAME`] metadata record
/// saying what was recovered; it is then opened as a take to check it, and what fails is
/// reported in [`RecoverReport::warnings`].
pub fn recover(
    input: impl AsRef<Path>,
    output: impl AsRef<Path>,
    options: &RecoverOptions,
) -> Result<RecoverReport> {
    let input = input.as_ref();
    let output = output.as_ref();
    let (file, size) = scan::open_checked(input)?;
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize())
        && a == b
    {
        return Err(CaptureError::invalid(format!(
            "the recovered file must not replace its input {}",
            input.display()
        )));
    }
    let mut inp = Input {
        path: input.to_owned(),
        file,
        size,
        pos: 8,
    };
    // The header comes first; without it the file is not a take.
    let (profile, library) = match inp.next()? {
        Next::Record(op::HEADER, body) => match scan::parse(op::HEADER, &body) {
            Ok(Record::Header(h)) => (h.profile, h.library),
            _ => {
                return Err(CaptureError::corrupt(
                    input,
                    "the MCAP header does not parse",
                ));
            }
        },
        _ => {
            return Err(CaptureError::corrupt(
                input,
                "the file has no MCAP header record: nothing to recover",
            ));
        }
    };
    // Written under a temporary name next to the output (never `OUTPUT.partial`, which may be
    // the input itself), renamed when complete.
    let out_dir = match output.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut builder = tempfile::Builder::new();
    builder.prefix(".recovering-").suffix(".mcap");
    // A take is a normal file (0666 less the umask), not a private temporary one.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let temp = builder
        .tempfile_in(out_dir)
        .map_err(|e| CaptureError::io(output, e))?;
    let (out_file, temp_path) = temp.into_parts();
    let partial = temp_path.to_path_buf();
    let (compression, level) = match options.compression {
        ChunkCompression::None => (None, 0),
        ChunkCompression::Lz4 => (Some(mcap::Compression::Lz4), 0),
        ChunkCompression::Zstd { level } => (Some(mcap::Compression::Zstd), level),
    };
    let writer = mcap::WriteOptions::new()
        .profile(&profile)
        .library(if library.is_empty() {
            LIBRARY
        } else {
            &library
        })
        .compression(compression)
        .compression_level(level)
        .compression_threads(0)
        .chunk_size(Some(options.chunk_size_bytes.max(1)))
        .disable_seeking(true)
        .create(BufWriter::with_capacity(64 * 1024, out_file))
        .map_err(|source| CaptureError::Mcap {
            path: partial.clone(),
            source,
        })?;
    let mut copier = Copier {
        writer,
        partial: partial.clone(),
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        streams: BTreeMap::new(),
        messages: 0,
        orphaned: 0,
        rejected: 0,
        salvaged: 0,
    };
    let mut metadata: Vec<Metadata> = Vec::new();
    let mut attachments = 0usize;
    let mut chunks_read = 0u64;
    let mut chunks_skipped = 0u64;
    let mut unusable = 0u64;
    let mut cut_chunk_bytes = 0u64;
    let mut complete = false;
    let end = loop {
        let at = inp.pos;
        let next = inp.next()?;
        match next {
            Next::End(rest) => {
                unusable += rest;
                break if rest == 0 {
                    "the file ends after a complete record (unfinished: no summary)".to_owned()
                } else {
                    format!("the file ends {rest} bytes into a record header")
                };
            }
            Next::Cut(opcode, body) => {
                if opcode == op::CHUNK && !body.is_empty() {
                    cut_chunk_bytes = 9 + body.len() as u64;
                    if let Ok((data, _)) = decode_chunk(&body, true) {
                        for (o, b) in chunk_records(&data) {
                            copier.record(o, b, true)?;
                        }
                    }
                    break format!("the last chunk was cut short {} bytes into it", body.len());
                }
                if body.is_empty() && inp.pos < inp.size {
                    // An impossible length mid-file: damage. Look for the next good chunk.
                    let from = at + 1;
                    if inp.resync(from)? {
                        unusable += inp.pos - at;
                        continue;
                    }
                    unusable += inp.size - at;
                    break "damaged bytes to the end of the file".to_owned();
                }
                unusable += 9 + body.len() as u64;
                break format!("the file ends inside a record (opcode 0x{opcode:02x})");
            }
            Next::Record(opcode, body) => match opcode {
                op::CHUNK => match decode_chunk(&body, false) {
                    Ok((data, true)) => {
                        chunks_read += 1;
                        for (o, b) in chunk_records(&data) {
                            copier.record(o, b, false)?;
                        }
                    }
                    Ok((_, false)) | Err(_) => {
                        chunks_skipped += 1;
                        unusable += 9 + body.len() as u64;
                    }
                },
                op::SCHEMA | op::CHANNEL | op::MESSAGE => copier.record(opcode, &body, false)?,
                op::METADATA => {
                    if let Ok(Record::Metadata(m)) = scan::parse(opcode, &body) {
                        metadata.push(m.clone());
                        copier.writer.write_metadata(&m).map_err(copier.err())?;
                    } else {
                        unusable += 9 + body.len() as u64;
                    }
                }
                op::ATTACHMENT => match scan::parse(opcode, &body) {
                    Ok(Record::Attachment { header, data, .. }) => {
                        copier
                            .writer
                            .attach(&mcap::Attachment {
                                log_time: header.log_time,
                                create_time: header.create_time,
                                name: header.name,
                                media_type: header.media_type,
                                data,
                            })
                            .map_err(copier.err())?;
                        attachments += 1;
                    }
                    _ => unusable += 9 + body.len() as u64,
                },
                op::DATA_END | op::FOOTER => {
                    // The data section is complete; the summary that follows is rebuilt.
                    complete = true;
                    break "the file is complete (its data section ends properly)".to_owned();
                }
                op::HEADER => {
                    unusable += 9 + body.len() as u64;
                    break "a second header record: the rest is ignored".to_owned();
                }
                op::MESSAGE_INDEX
                | op::CHUNK_INDEX
                | op::ATTACHMENT_INDEX
                | op::STATISTICS
                | op::METADATA_INDEX
                | op::SUMMARY_OFFSET => {}
                o if o >= 0x80 => {}
                _ => {
                    // Not an MCAP record: damage.
                    if inp.resync(at + 1)? {
                        unusable += inp.pos - at;
                        continue;
                    }
                    unusable += inp.size - at;
                    break "damaged bytes to the end of the file".to_owned();
                }
            },
        }
    };
    let streams: Vec<RecoveredStream> = copier.streams.values().cloned().collect();
    let mut recovery = BTreeMap::new();
    recovery.insert("source".to_owned(), input.display().to_string());
    recovery.insert("software".to_owned(), SOFTWARE.to_owned());
    recovery.insert("messages".to_owned(), copier.messages.to_string());
    recovery.insert("chunks_skipped".to_owned(), chunks_skipped.to_string());
    recovery.insert("salvaged_messages".to_owned(), copier.salvaged.to_string());
    recovery.insert("end".to_owned(), end.clone());
    if !metadata.iter().any(|m| m.name == RECOVERY_METADATA_NAME) {
        copier
            .writer
            .write_metadata(&Metadata {
                name: RECOVERY_METADATA_NAME.to_owned(),
                metadata: recovery,
            })
            .map_err(copier.err())?;
    }
    let Copier {
        mut writer,
        messages,
        orphaned,
        rejected,
        salvaged,
        ..
    } = copier;
    writer.finish().map_err(|source| CaptureError::Mcap {
        path: partial.clone(),
        source,
    })?;
    let file = writer
        .into_inner()
        .into_inner()
        .map_err(|e| CaptureError::io(&partial, e.into_error()))?;
    file.sync_all().map_err(|e| CaptureError::io(&partial, e))?;
    let output_bytes = file
        .metadata()
        .map_err(|e| CaptureError::io(&partial, e))?
        .len();
    drop(file);
    temp_path
        .persist(output)
        .map_err(|e| CaptureError::io(output, e.error))?;
    let mut warnings = Vec::new();
    if chunks_skipped > 0 {
        warnings.push(format!(
            "{chunks_skipped} damaged chunks (bad CRC) were skipped with their frames"
        ));
    }
    if orphaned > 0 {
        warnings.push(format!(
            "{orphaned} messages were dropped: their channel was declared in a damaged chunk"
        ));
    }
    if let Err(e) = Take::open(output) {
        warnings.push(format!(
            "the recovered file is a valid MCAP but not a complete take: {e}"
        ));
    }
    Ok(RecoverReport {
        input: input.to_owned(),
        output: output.to_owned(),
        input_bytes: size,
        output_bytes,
        input_complete: complete,
        streams,
        messages,
        chunks_read,
        chunks_skipped,
        salvaged_messages: salvaged,
        orphaned_messages: orphaned,
        rejected_messages: rejected,
        unusable_bytes: unusable,
        cut_chunk_bytes,
        metadata_records: metadata.len(),
        attachments,
        end,
        warnings,
    })
}
