//! A report on one take file, for people and scripts.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::layout::ChannelRole;
use crate::scan::{self, AttachmentInfo, Damage, ScanOptions, StopAt};
use crate::sync::count_dropped;
use crate::text::{human_bytes, write_table as table};

/// One channel of the file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChannelReport {
    /// MCAP channel id.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Schema name, e.g. `foxglove.RawImage`.
    pub schema_name: String,
    /// Message encoding, e.g. `protobuf`.
    pub message_encoding: String,
    /// Messages (the readable ones, for a damaged file).
    pub message_count: u64,
    /// Log time of the first message, ns.
    pub first_log_time_ns: Option<u64>,
    /// Log time of the last message, ns.
    pub last_log_time_ns: Option<u64>,
}

/// One frame stream of the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamReport {
    /// Stream name.
    pub name: String,
    /// `color` or `depth`.
    pub kind: String,
    /// Topic of its frames.
    pub topic: String,
    /// Encoding of its first frame (`mono8`, `rgb8`, `png`, `16UC1`), if any.
    pub encoding: Option<String>,
    /// Size of its first frame.
    pub width: Option<u32>,
    /// Size of its first frame.
    pub height: Option<u32>,
    /// Frames.
    pub frames: u64,
    /// Timestamp of the first frame, ns.
    pub first_ns: Option<u64>,
    /// Timestamp of the last frame, ns.
    pub last_ns: Option<u64>,
    /// `last - first` in seconds.
    pub duration_s: f64,
    /// Mean frame rate: `(frames - 1) / duration_s` (0 with fewer than 2 frames).
    pub fps: f64,
    /// Frames the device dropped (sequence gaps; timestamp gaps if there is no sequence).
    pub dropped: u64,
}

/// What ended the reading of a damaged file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TruncationReport {
    /// Complete frames before the damage.
    pub readable_frames: u64,
    /// What the reader found.
    pub reason: String,
    /// `true` when the content is inconsistent (bad CRC, …), `false` when the file just ends.
    pub corrupt: bool,
}

/// The report of [`inspect`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InspectReport {
    /// The file, as given.
    pub path: String,
    /// Its size in bytes.
    pub file_size_bytes: u64,
    /// The MCAP header's profile.
    pub profile: String,
    /// The MCAP header's library.
    pub library: String,
    /// Whether the file has a summary section (finished takes do).
    pub summary_present: bool,
    /// Chunks (from the summary; `None` without one).
    pub chunk_count: Option<u64>,
    /// Chunk compressions used (from the summary).
    pub compression: Vec<String>,
    /// Every channel, by id.
    pub channels: Vec<ChannelReport>,
    /// Every colour and depth stream, in channel order.
    pub streams: Vec<StreamReport>,
    /// Earliest frame timestamp, ns.
    pub start_ns: Option<u64>,
    /// Latest frame timestamp, ns.
    pub end_ns: Option<u64>,
    /// `end - start` in seconds.
    pub duration_s: f64,
    /// Every metadata record: name → key/values.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Every attachment.
    pub attachments: Vec<AttachmentInfo>,
    /// For a truncated or corrupt file: what stopped the reading.
    pub truncated: Option<TruncationReport>,
}

#[allow(clippy::cast_precision_loss)]
fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Inspects a take file: reads it once from start to end (message headers only, plus the first
/// frame of each stream) and, when present, its summary section.
///
/// A truncated or corrupt file whose header is readable is reported, not an error: see
/// [`InspectReport::truncated`]. A file that is empty or not an MCAP is an error naming it.
pub fn inspect(path: impl AsRef<Path>) -> Result<InspectReport> {
    let path = path.as_ref();
    let (_, file_size) = scan::open_checked(path)?;
    let summary = scan::read_summary(path, file_size)?.map(|s| s.summary);
    let scanned = scan::scan(
        path,
        ScanOptions {
            frame_headers: true,
            first_frames: true,
            statics: false,
            stop: StopAt::End,
        },
    )?;
    if scanned.profile.is_none()
        && let Some(d) = scanned.damage
    {
        // Not even the header record is readable.
        return Err(d.into_error(path, 0));
    }
    let mut channels = Vec::new();
    let mut streams = Vec::new();
    for (id, decl) in &scanned.channels {
        let stats = scanned.stats.get(id).copied().unwrap_or_default();
        channels.push(ChannelReport {
            id: *id,
            topic: decl.topic.clone(),
            schema_name: decl.schema_name.clone(),
            message_encoding: decl.message_encoding.clone(),
            message_count: stats.count,
            first_log_time_ns: stats.first_ns,
            last_log_time_ns: stats.last_ns,
        });
        let (name, kind) = match &decl.role {
            ChannelRole::Color { stream, .. } => (stream, "color"),
            ChannelRole::Depth { stream, .. } => (stream, "depth"),
            _ => continue,
        };
        let headers = scanned
            .frame_headers
            .get(name)
            .map_or(&[][..], Vec::as_slice);
        let first = scanned.first_frames.get(name);
        let duration_ns = match (stats.first_ns, stats.last_ns) {
            (Some(f), Some(l)) => l - f,
            _ => 0,
        };
        let duration_s = seconds(duration_ns);
        #[allow(clippy::cast_precision_loss)]
        let fps = if stats.count >= 2 && duration_ns > 0 {
            (stats.count - 1) as f64 / duration_s
        } else {
            0.0
        };
        streams.push(StreamReport {
            name: name.clone(),
            kind: kind.to_owned(),
            topic: decl.topic.clone(),
            encoding: first.map(|f| f.encoding.clone()),
            width: first.map(|f| f.width),
            height: first.map(|f| f.height),
            frames: stats.count,
            first_ns: stats.first_ns,
            last_ns: stats.last_ns,
            duration_s,
            fps,
            dropped: count_dropped(headers),
        });
    }
    let start_ns = streams.iter().filter_map(|s| s.first_ns).min();
    let end_ns = streams.iter().filter_map(|s| s.last_ns).max();
    let duration_s = match (start_ns, end_ns) {
        (Some(s), Some(e)) => seconds(e - s),
        _ => 0.0,
    };
    let mut metadata = BTreeMap::new();
    for (name, map) in scanned.metadata {
        metadata.insert(name, map);
    }
    let (chunk_count, compression) = match &summary {
        Some(s) => {
            let mut comp: Vec<String> = s
                .chunk_indexes
                .iter()
                .map(|c| {
                    if c.compression.is_empty() {
                        "none".to_owned()
                    } else {
                        c.compression.clone()
                    }
                })
                .collect();
            comp.sort();
            comp.dedup();
            (Some(s.chunk_indexes.len() as u64), comp)
        }
        None => (None, Vec::new()),
    };
    let truncated = scanned.damage.map(|d| TruncationReport {
        readable_frames: scanned.frames,
        reason: d.reason().to_owned(),
        corrupt: matches!(d, Damage::Corrupt(_)),
    });
    Ok(InspectReport {
        path: path.display().to_string(),
        file_size_bytes: file_size,
        profile: scanned.profile.unwrap_or_default(),
        library: scanned.library.unwrap_or_default(),
        summary_present: summary.is_some(),
        chunk_count,
        compression,
        channels,
        streams,
        start_ns,
        end_ns,
        duration_s,
        metadata,
        attachments: scanned.attachments,
        truncated,
    })
}

fn opt<T: fmt::Display>(v: Option<T>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| v.to_string())
}

impl fmt::Display for InspectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "file:      {}", self.path)?;
        writeln!(
            f,
            "size:      {} ({} bytes)",
            human_bytes(self.file_size_bytes),
            self.file_size_bytes
        )?;
        writeln!(f, "library:   {}", self.library)?;
        writeln!(f, "profile:   {:?}", self.profile)?;
        writeln!(
            f,
            "summary:   {}",
            match (self.summary_present, self.chunk_count) {
                (true, Some(n)) => format!(
                    "yes ({n} chunks, compression {})",
                    if self.compression.is_empty() {
                        "-".to_owned()
                    } else {
                        self.compression.join(", ")
                    }
                ),
                (true, None) => "yes".to_owned(),
                (false, _) => "no".to_owned(),
            }
        )?;
        writeln!(f, "duration:  {:.3} s", self.duration_s)?;
        if let Some(t) = &self.truncated {
            writeln!(
                f,
                "{}: {} readable frames, then: {}",
                if t.corrupt { "CORRUPT" } else { "TRUNCATED" },
                t.readable_frames,
                t.reason
            )?;
        }
        writeln!(f)?;
        writeln!(f, "streams:")?;
        let start = self.start_ns.unwrap_or(0);
        let mut rows = vec![
            [
                "STREAM",
                "KIND",
                "ENCODING",
                "SIZE",
                "FRAMES",
                "START_S",
                "DURATION_S",
                "FPS",
                "DROPPED",
            ]
            .map(str::to_owned)
            .to_vec(),
        ];
        for s in &self.streams {
            rows.push(vec![
                s.name.clone(),
                s.kind.clone(),
                opt(s.encoding.as_deref()),
                match (s.width, s.height) {
                    (Some(w), Some(h)) => format!("{w}x{h}"),
                    _ => "-".to_owned(),
                },
                s.frames.to_string(),
                s.first_ns
                    .map_or_else(|| "-".to_owned(), |t| format!("{:.3}", seconds(t - start))),
                format!("{:.3}", s.duration_s),
                format!("{:.2}", s.fps),
                s.dropped.to_string(),
            ]);
        }
        table(f, &rows, &[4, 5, 6, 7, 8])?;
        writeln!(f)?;
        writeln!(f, "channels:")?;
        let mut rows = vec![
            [
                "ID", "TOPIC", "SCHEMA", "ENCODING", "MESSAGES", "FIRST_NS", "LAST_NS",
            ]
            .map(str::to_owned)
            .to_vec(),
        ];
        for c in &self.channels {
            rows.push(vec![
                c.id.to_string(),
                c.topic.clone(),
                c.schema_name.clone(),
                c.message_encoding.clone(),
                c.message_count.to_string(),
                opt(c.first_log_time_ns),
                opt(c.last_log_time_ns),
            ]);
        }
        table(f, &rows, &[0, 4, 5, 6])?;
        if !self.metadata.is_empty() {
            writeln!(f)?;
            writeln!(f, "metadata:")?;
            for (name, map) in &self.metadata {
                writeln!(f, "  {name}:")?;
                let rows: Vec<Vec<String>> = map
                    .iter()
                    .map(|(k, v)| vec![format!("  {k}"), v.clone()])
                    .collect();
                table(f, &rows, &[])?;
            }
        }
        if !self.attachments.is_empty() {
            writeln!(f)?;
            writeln!(f, "attachments:")?;
            let mut rows = vec![["NAME", "MEDIA_TYPE", "BYTES"].map(str::to_owned).to_vec()];
            for a in &self.attachments {
                rows.push(vec![
                    a.name.clone(),
                    a.media_type.clone(),
                    a.size_bytes.to_string(),
                ]);
            }
            table(f, &rows, &[2])?;
        }
        Ok(())
    }
}
