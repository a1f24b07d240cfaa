//! Recording a take from cameras: one thread per camera, one writer thread, one feedback thread.
//!
//! - **Camera threads** grab frames with their own timestamps and hand them to the writer
//!   through a queue with a per-camera budget: a camera whose budget is full loses its newest
//!   frame (counted), so a slow disk or a stalled camera never holds up another camera.
//! - **The writer thread** writes frames in arrival order and flushes the file about once a
//!   second ([`RecordOptions::flush_interval`]), so a crash loses at most that much.
//! - **The feedback thread** makes downscaled previews of a few frames a second, finds the
//!   object's markers in them and feeds the live view; it only ever looks at the latest frame of
//!   each camera, so it cannot slow recording down.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use pokenet_geom::StreamKind;
use serde::{Deserialize, Serialize};

use crate::device::{Camera, Grab};
use crate::error::{CaptureError, Result};
use crate::image::FrameImage;
use crate::live::LiveView;
use crate::markers::{MarkerDetector, Sighting, depth_preview, encode_jpeg, preview};
use crate::object::ObjectDescription;
use crate::writer::{TakeWriter, WriteSummary};

/// How many frame periods late a paced source's frame may be before it is lost.
const PACE_SLACK_FRAMES: u32 = 4;

/// What a camera thread does when its share of the writer's queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Overflow {
    /// Drop the frame just grabbed and count it (live recording: never wait).
    DropNewest,
    /// Wait for room (converting files, benchmarks: lose nothing).
    Block,
}

/// Settings of a [`Recorder`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordOptions {
    /// How often the writer ends its chunk and hands it to the operating system (default 1 s):
    /// the most a crash can lose.
    pub flush_interval: Duration,
    /// Whether each flush also waits for the disk (`fdatasync`; default on), so a power cut loses
    /// no more than a crash.
    pub sync: bool,
    /// Frames each camera may have waiting for the writer (0, the default: one second of its
    /// frames, at least 4).
    pub queue_frames: usize,
    /// What a camera does when its queue share is full.
    pub overflow: Overflow,
    /// Play file, folder and pattern sources at their frame rate, as a live camera would deliver
    /// them (default on): a frame more than 4 periods late (after a stall) is lost, as with a
    /// V4L2 driver's queue of 4 buffers. Off, they are read as fast as the writer takes them.
    pub pace: bool,
    /// Stop after this long (default: until stopped or every source has ended).
    pub max_duration: Option<Duration>,
    /// How often each colour stream is checked for markers (default 200 ms).
    pub detect_interval: Duration,
    /// Width of the previews markers are detected in and the live view shows (default 640).
    pub preview_width_px: u32,
    /// A link none of whose markers any camera saw for this long is warned about (default 1 s).
    pub unseen_warning: Duration,
    /// How long stopping waits for a camera that does not return from a grab (default 3 s);
    /// after it, the take is finished without that camera's last frames.
    pub stop_grace: Duration,
    /// Rehearsal of a slow disk: the writer waits this long before each frame (default 0).
    pub writer_delay: Duration,
}

impl Default for RecordOptions {
    fn default() -> Self {
        Self {
            flush_interval: Duration::from_secs(1),
            sync: true,
            queue_frames: 0,
            overflow: Overflow::DropNewest,
            pace: true,
            max_duration: None,
            detect_interval: Duration::from_millis(200),
            preview_width_px: 640,
            unseen_warning: Duration::from_secs(1),
            stop_grace: Duration::from_secs(3),
            writer_delay: Duration::ZERO,
        }
    }
}

/// A camera of a recording and the rig streams its frames go to.
#[derive(Debug)]
pub struct RecordCamera {
    /// The opened camera.
    pub camera: Camera,
    /// The rig stream of its colour frames (`None`: not recorded).
    pub color_stream: Option<String>,
    /// The rig stream of its depth frames.
    pub depth_stream: Option<String>,
}

/// How a camera's part of a take ended.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "state", content = "reason")]
pub enum CameraState {
    /// Still delivering.
    Running,
    /// The recording was stopped.
    Stopped,
    /// A file or folder reached its end.
    Ended,
    /// The camera failed (unplugged, unreadable file); the take went on without it.
    Failed(String),
    /// The camera did not return from a grab when the take was stopped.
    Abandoned,
}

/// One stream while recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamStatus {
    /// The rig stream.
    pub name: String,
    /// Colour or depth.
    pub kind: StreamKind,
    /// The camera's source.
    pub source: String,
    /// Frames grabbed.
    pub captured: u64,
    /// Frames written.
    pub written: u64,
    /// Frames lost because the writer's queue was full.
    pub dropped_queue: u64,
    /// Frames the source skipped (a paced file that fell behind, gaps in a device's clock).
    pub dropped_source: u64,
    /// Frames per second over the last two seconds.
    pub fps: f64,
    /// Seconds since the last frame (`None` before the first).
    pub since_last_frame_s: Option<f64>,
    /// Frames waiting for the writer.
    pub queued: usize,
    /// Colour streams: markers of each link in the latest detection (`None` before one).
    pub markers: Option<Vec<(String, usize)>>,
    /// The camera's state.
    pub state: CameraState,
}

/// One link of the object while recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkStatus {
    /// The link.
    pub name: String,
    /// Seconds since any camera last saw one of its markers (`None`: not yet).
    pub unseen_for_s: Option<f64>,
}

/// A snapshot of a running recording, for a status display.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordStatus {
    /// Seconds since the start.
    pub elapsed_s: f64,
    /// The file being written.
    pub partial: PathBuf,
    /// Frames written, all streams.
    pub frames_written: u64,
    /// Size of the file so far.
    pub bytes_written: u64,
    /// Every stream.
    pub streams: Vec<StreamStatus>,
    /// The object's links (empty without an object description).
    pub links: Vec<LinkStatus>,
    /// What needs the operator's attention now: links unseen, cameras without frames.
    pub warnings: Vec<String>,
    /// Whether the recording has ended (every camera ended, stopped, or the writer failed).
    pub done: bool,
}

/// One stream of a finished recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedStream {
    /// The rig stream.
    pub name: String,
    /// Colour or depth.
    pub kind: StreamKind,
    /// The camera's source.
    pub source: String,
    /// The backend that read it.
    pub backend: String,
    /// Frames written.
    pub frames: u64,
    /// Frames lost because the writer's queue was full.
    pub dropped_queue: u64,
    /// Frames the source skipped.
    pub dropped_source: u64,
    /// Mean frame rate written: `(frames - 1) / (last - first)`.
    pub fps: f64,
    /// Timestamp of the first frame written, ns.
    pub first_ns: Option<u64>,
    /// Timestamp of the last frame written, ns.
    pub last_ns: Option<u64>,
    /// How the camera's part ended.
    pub state: CameraState,
    /// Colour streams: in how many of the detections each link was seen, out of how many
    /// detections were run (empty without an object description).
    pub link_sightings: Vec<(String, u64)>,
    /// Detections run on this stream.
    pub detections: u64,
}

/// What [`Recorder::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordReport {
    /// The finished file and its figures.
    pub written: WriteSummary,
    /// Every stream.
    pub streams: Vec<RecordedStream>,
    /// Seconds from start to finish.
    pub wall_s: f64,
    /// CPU seconds the writer thread used (encoding, compression, writing).
    pub writer_cpu_s: Option<f64>,
    /// Flushes (chunk ends handed to the operating system).
    pub flushes: u64,
    /// Cameras that failed during the take.
    pub camera_failures: usize,
}

struct StreamShared {
    name: String,
    kind: StreamKind,
    camera: usize,
    captured: u64,
    written: u64,
    dropped_queue: u64,
    dropped_source: u64,
    recent: VecDeque<Instant>,
    last_frame: Option<Instant>,
    first_ns: Option<u64>,
    last_ns: Option<u64>,
    latest: Option<(u64, Arc<FrameImage>)>,
    latest_serial: u64,
    sighting: Option<Sighting>,
    link_sightings: Vec<u64>,
    detections: u64,
}

struct CameraShared {
    source: String,
    backend: String,
    state: CameraState,
}

struct State {
    streams: Vec<StreamShared>,
    cameras: Vec<CameraShared>,
    link_names: Vec<String>,
    link_last_seen: Vec<Option<Instant>>,
    frames_written: u64,
    writer_error: Option<String>,
}

struct Shared {
    stop: Arc<AtomicBool>,
    state: Mutex<State>,
    /// Frames each camera has waiting for the writer.
    in_flight: Vec<AtomicUsize>,
    /// Whether each camera's thread has left its loop (its last message is on its way).
    exited: Vec<AtomicBool>,
    room: Condvar,
    room_lock: Mutex<()>,
    start: Instant,
    start_epoch_ns: u64,
}

impl Shared {
    fn state(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    fn host_ns(&self, t: Instant) -> u64 {
        let since = t.saturating_duration_since(self.start);
        self.start_epoch_ns
            .saturating_add(u64::try_from(since.as_nanos()).unwrap_or(u64::MAX))
    }
}

enum Msg {
    Frame {
        camera: usize,
        stream: usize,
        timestamp_ns: u64,
        sequence: u32,
        image: Arc<FrameImage>,
    },
    CameraDone {
        camera: usize,
        state: CameraState,
    },
}

struct WriterOutcome {
    result: Result<WriteSummary>,
    cpu: Option<Duration>,
    flushes: u64,
}

/// A recording in progress. Start it with [`Self::start`], watch it with [`Self::status`], stop
/// it with [`Self::stop`] (or the flag of [`Self::stop_flag`], e.g. from a signal handler) and
/// end it with [`Self::finish`].
pub struct Recorder {
    shared: Arc<Shared>,
    partial: PathBuf,
    writer: Option<JoinHandle<WriterOutcome>>,
    cameras: Vec<JoinHandle<()>>,
    feedback: Option<JoinHandle<()>>,
    feedback_stop: Arc<AtomicBool>,
    sources: Vec<(String, String)>,
    unseen_warning: Duration,
    _live: Option<Arc<LiveView>>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("partial", &self.partial)
            .field("sources", &self.sources)
            .finish_non_exhaustive()
    }
}

/// CPU time this thread has used (Linux: `/proc/thread-self/schedstat`, else its `stat`).
#[must_use]
pub fn thread_cpu_time() -> Option<Duration> {
    if let Ok(s) = std::fs::read_to_string("/proc/thread-self/schedstat")
        && let Some(ns) = s
            .split_whitespace()
            .next()
            .and_then(|v| v.parse::<u64>().ok())
    {
        return Some(Duration::from_nanos(ns));
    }
    let s = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised name; utime and stime are the 14th and 15th, in clock
    // ticks (100 per second on Linux).
    let rest = s.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: u64 = fields.get(11)?.parse().ok()?;
    let stime: u64 = fields.get(12)?.parse().ok()?;
    Some(Duration::from_millis((utime + stime) * 10))
}

fn epoch_ns_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

#[allow(clippy::cast_precision_loss)]
fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

impl Recorder {
    /// Starts recording `cameras` into `writer` (whose rig must have every stream the cameras
    /// are mapped to, at the cameras' sizes). With an object description, markers are
    /// detected for feedback; with a live view, previews are published to it.
    pub fn start(
        mut writer: TakeWriter,
        cameras: Vec<RecordCamera>,
        options: &RecordOptions,
        object: Option<&ObjectDescription>,
        live: Option<Arc<LiveView>>,
    ) -> Result<Self> {
        if cameras.is_empty() {
            return Err(CaptureError::invalid(
                "a recording needs at least one camera",
            ));
        }
        // Every stream must be in the rig, with the camera's size and kind.
        let mut streams = Vec::new();
        for (c, rc) in cameras.iter().enumerate() {
            let info = rc.camera.info();
            for (name, kind, size) in [
                (&rc.color_stream, StreamKind::Color, info.color_size),
                (&rc.depth_stream, StreamKind::Depth, info.depth_size),
            ] {
                let Some(name) = name else { continue };
                let cam = writer
                    .rig()
                    .camera(name)
                    .map_err(|_| CaptureError::UnknownStream {
                        path: writer.path().to_owned(),
                        stream: name.clone(),
                        known: writer
                            .rig()
                            .cameras
                            .iter()
                            .map(|c| c.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", "),
                    })?;
                let size = size.ok_or_else(|| {
                    CaptureError::camera(
                        &info.source,
                        format!("the camera has no {kind:?} stream for {name:?}"),
                    )
                })?;
                if cam.kind != kind {
                    return Err(CaptureError::WrongKind {
                        path: writer.path().to_owned(),
                        stream: name.clone(),
                        expected: cam.kind,
                        given: kind,
                    });
                }
                if cam.intrinsics.size() != size {
                    return Err(CaptureError::SizeMismatch {
                        path: writer.path().to_owned(),
                        stream: name.clone(),
                        expected: cam.intrinsics.size(),
                        given: size,
                    });
                }
                if streams.iter().any(|(n, _, _): &(String, _, _)| n == name) {
                    return Err(CaptureError::invalid(format!(
                        "two cameras record to stream {name:?}"
                    )));
                }
                streams.push((name.clone(), kind, c));
            }
        }
        let detector = object.map(MarkerDetector::new).transpose()?;
        let link_names: Vec<String> = object
            .map(|o| o.links.iter().map(|l| l.name.clone()).collect())
            .unwrap_or_default();
        let n_links = link_names.len();
        let state = State {
            streams: streams
                .iter()
                .map(|(name, kind, camera)| StreamShared {
                    name: name.clone(),
                    kind: *kind,
                    camera: *camera,
                    captured: 0,
                    written: 0,
                    dropped_queue: 0,
                    dropped_source: 0,
                    recent: VecDeque::new(),
                    last_frame: None,
                    first_ns: None,
                    last_ns: None,
                    latest: None,
                    latest_serial: 0,
                    sighting: None,
                    link_sightings: vec![0; n_links],
                    detections: 0,
                })
                .collect(),
            cameras: cameras
                .iter()
                .map(|rc| CameraShared {
                    source: rc.camera.info().source.clone(),
                    backend: rc.camera.info().backend.clone(),
                    state: CameraState::Running,
                })
                .collect(),
            link_names,
            link_last_seen: vec![None; n_links],
            frames_written: 0,
            writer_error: None,
        };
        let sources = cameras
            .iter()
            .map(|rc| {
                (
                    rc.camera.info().source.clone(),
                    rc.camera.info().backend.clone(),
                )
            })
            .collect();
        // Make sure the header, channels and metadata are on disk before the first frame.
        writer.flush()?;
        let partial = writer.partial_path().to_owned();
        let shared = Arc::new(Shared {
            stop: Arc::new(AtomicBool::new(false)),
            state: Mutex::new(state),
            in_flight: cameras.iter().map(|_| AtomicUsize::new(0)).collect(),
            exited: cameras.iter().map(|_| AtomicBool::new(false)).collect(),
            room: Condvar::new(),
            room_lock: Mutex::new(()),
            start: Instant::now(),
            start_epoch_ns: epoch_ns_now(),
        });
        if let Some(live) = &live {
            for (name, kind, _) in &streams {
                live.add_stream(name, *kind == StreamKind::Depth);
            }
        }
        let (tx, rx) = mpsc::channel::<Msg>();
        let n_cameras = cameras.len();
        let writer_handle = {
            let shared = Arc::clone(&shared);
            let options = options.clone();
            std::thread::Builder::new()
                .name("capture-writer".into())
                .spawn(move || writer_loop(writer, &rx, &shared, &options, n_cameras))
                .map_err(|e| CaptureError::io(&partial, e))?
        };
        let mut camera_handles = Vec::new();
        for (c, rc) in cameras.into_iter().enumerate() {
            let slots = |name: &Option<String>| {
                name.as_ref()
                    .and_then(|n| streams.iter().position(|(s, _, _)| s == n))
            };
            let ctx = CameraCtx {
                index: c,
                color_slot: slots(&rc.color_stream),
                depth_slot: slots(&rc.depth_stream),
                camera: rc.camera,
                shared: Arc::clone(&shared),
                tx: tx.clone(),
                options: options.clone(),
            };
            let handle = std::thread::Builder::new()
                .name(format!("capture-cam{c}"))
                .spawn(move || camera_loop(ctx))
                .map_err(|e| {
                    // Stop what was started; the writer finishes the file.
                    shared.stop.store(true, Ordering::SeqCst);
                    CaptureError::io(&partial, e)
                })?;
            camera_handles.push(handle);
        }
        drop(tx);
        let feedback_stop = Arc::new(AtomicBool::new(false));
        let feedback = if detector.is_some() || live.is_some() {
            let shared = Arc::clone(&shared);
            let options = options.clone();
            let live = live.clone();
            let stop = Arc::clone(&feedback_stop);
            Some(
                std::thread::Builder::new()
                    .name("capture-feedback".into())
                    .spawn(move || {
                        feedback_loop(&shared, detector.as_ref(), live.as_deref(), &options, &stop);
                    })
                    .map_err(|e| CaptureError::io(&partial, e))?,
            )
        } else {
            None
        };
        Ok(Self {
            shared,
            partial,
            writer: Some(writer_handle),
            cameras: camera_handles,
            feedback,
            feedback_stop,
            sources,
            unseen_warning: options.unseen_warning,
            _live: live,
        })
    }

    /// The flag that stops the recording when set (hand it to a signal handler).
    #[must_use]
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.shared.stop)
    }

    /// Asks every camera to stop; the writer then writes what is queued.
    pub fn stop(&self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.room.notify_all();
    }

    /// Whether the recording has ended by itself (every source ended or failed, the duration
    /// was reached, or writing failed). [`Self::finish`] then returns at once.
    #[must_use]
    pub fn is_done(&self) -> bool {
        self.writer.as_ref().is_none_or(JoinHandle::is_finished)
    }

    /// A snapshot for a status display.
    #[must_use]
    pub fn status(&self) -> RecordStatus {
        let now = Instant::now();
        let bytes_written = std::fs::metadata(&self.partial).map_or(0, |m| m.len());
        let done = self.is_done();
        let options_unseen = self.unseen_warning;
        let state = self.shared.state();
        let elapsed = now.saturating_duration_since(self.shared.start);
        let mut warnings = Vec::new();
        let streams: Vec<StreamStatus> = state
            .streams
            .iter()
            .map(|s| {
                let window_start = now.checked_sub(Duration::from_secs(2)).unwrap_or(now);
                let n = s.recent.iter().filter(|t| **t >= window_start).count();
                let span = secs(elapsed.min(Duration::from_secs(2)));
                #[allow(clippy::cast_precision_loss)]
                let fps = if span > 0.2 { n as f64 / span } else { 0.0 };
                let cam = &state.cameras[s.camera];
                let since = s.last_frame.map(|t| secs(now.saturating_duration_since(t)));
                if cam.state == CameraState::Running && !done {
                    let silent = since.unwrap_or_else(|| secs(elapsed));
                    if silent >= 1.0 {
                        warnings.push(format!(
                            "{}: no frame for {silent:.1} s ({})",
                            s.name, cam.source
                        ));
                    }
                }
                if let CameraState::Failed(reason) = &cam.state
                    && !warnings.iter().any(|w| w.contains(reason.as_str()))
                {
                    warnings.push(format!("{}: camera failed: {reason}", s.name));
                }
                StreamStatus {
                    name: s.name.clone(),
                    kind: s.kind,
                    source: cam.source.clone(),
                    captured: s.captured,
                    written: s.written,
                    dropped_queue: s.dropped_queue,
                    dropped_source: s.dropped_source,
                    fps,
                    since_last_frame_s: since,
                    queued: self.shared.in_flight[s.camera].load(Ordering::Relaxed),
                    markers: s.sighting.as_ref().map(|sg| {
                        state
                            .link_names
                            .iter()
                            .enumerate()
                            .map(|(l, name)| {
                                (name.clone(), sg.per_link.get(&l).copied().unwrap_or(0))
                            })
                            .collect()
                    }),
                    state: cam.state.clone(),
                }
            })
            .collect();
        let links: Vec<LinkStatus> = state
            .link_names
            .iter()
            .zip(&state.link_last_seen)
            .map(|(name, seen)| LinkStatus {
                name: name.clone(),
                unseen_for_s: seen.map(|t| secs(now.saturating_duration_since(t))),
            })
            .collect();
        if !done && elapsed >= options_unseen {
            for l in &links {
                match l.unseen_for_s {
                    Some(s) if s >= secs(options_unseen) => warnings.push(format!(
                        "link {}: no marker seen by any camera for {s:.1} s",
                        l.name
                    )),
                    None => {
                        warnings.push(format!("link {}: no marker seen by any camera yet", l.name));
                    }
                    _ => {}
                }
            }
        }
        if let Some(e) = &state.writer_error {
            warnings.push(format!("writing failed: {e}"));
        }
        RecordStatus {
            elapsed_s: secs(elapsed),
            partial: self.partial.clone(),
            frames_written: state.frames_written,
            bytes_written,
            streams,
            links,
            warnings,
            done,
        }
    }

    /// Stops (if not stopped yet), waits for the writer to write what is queued, finishes the
    /// file (summary, index, rename from `.partial`) and reports. A write failure is
    /// [`CaptureError::Recording`]: the `.partial` file keeps every frame flushed before it.
    pub fn finish(mut self) -> Result<RecordReport> {
        self.stop();
        let outcome = self
            .writer
            .take()
            .map(|h| h.join())
            .transpose()
            .map_err(|_| CaptureError::invalid("the writer thread panicked"))?;
        self.feedback_stop.store(true, Ordering::SeqCst);
        if let Some(f) = self.feedback.take() {
            let _ = f.join();
        }
        // Camera threads have ended, except one stuck in a grab: leave it.
        for h in self.cameras.drain(..) {
            if h.is_finished() {
                let _ = h.join();
            }
        }
        let Some(outcome) = outcome else {
            return Err(CaptureError::invalid("the recording was already finished"));
        };
        let wall_s = secs(self.shared.start.elapsed());
        let state = self.shared.state();
        let written = match outcome.result {
            Ok(w) => w,
            Err(e) => {
                return Err(CaptureError::Recording {
                    frames_written: state.frames_written,
                    partial: self.partial.clone(),
                    source: Box::new(e),
                });
            }
        };
        let streams = state
            .streams
            .iter()
            .map(|s| {
                let cam = &state.cameras[s.camera];
                #[allow(clippy::cast_precision_loss)]
                let fps = match (s.first_ns, s.last_ns) {
                    (Some(a), Some(b)) if b > a && s.written > 1 => {
                        (s.written - 1) as f64 / ((b - a) as f64 * 1e-9)
                    }
                    _ => 0.0,
                };
                RecordedStream {
                    name: s.name.clone(),
                    kind: s.kind,
                    source: cam.source.clone(),
                    backend: cam.backend.clone(),
                    frames: s.written,
                    dropped_queue: s.dropped_queue,
                    dropped_source: s.dropped_source,
                    fps,
                    first_ns: s.first_ns,
                    last_ns: s.last_ns,
                    state: cam.state.clone(),
                    link_sightings: state
                        .link_names
                        .iter()
                        .cloned()
                        .zip(s.link_sightings.iter().copied())
                        .filter(|_| s.kind == StreamKind::Color)
                        .collect(),
                    detections: s.detections,
                }
            })
            .collect();
        let camera_failures = state
            .cameras
            .iter()
            .filter(|c| matches!(c.state, CameraState::Failed(_)))
            .count();
        Ok(RecordReport {
            written,
            streams,
            wall_s,
            writer_cpu_s: outcome.cpu.map(secs),
            flushes: outcome.flushes,
            camera_failures,
        })
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // Dropped without finish (an error elsewhere): stop the threads; the writer finishes the
        // file on its own.
        self.shared.stop.store(true, Ordering::SeqCst);
        self.feedback_stop.store(true, Ordering::SeqCst);
        self.shared.room.notify_all();
    }
}

struct CameraCtx {
    index: usize,
    color_slot: Option<usize>,
    depth_slot: Option<usize>,
    camera: Camera,
    shared: Arc<Shared>,
    tx: Sender<Msg>,
    options: RecordOptions,
}

/// Sleeps until `t` in small steps, returning early (false) when the recording stops.
fn sleep_until(t: Instant, shared: &Shared) -> bool {
    loop {
        if shared.stopping() {
            return false;
        }
        let now = Instant::now();
        if now >= t {
            return true;
        }
        std::thread::sleep((t - now).min(Duration::from_millis(50)));
    }
}

/// Maps a live device's clock onto the recording's epoch clock: the first frame's device time
/// is anchored to its host time; later frames keep the device's spacing while it agrees with the
/// host clock to within half a second (else the anchor is reset).
struct DeviceClock {
    anchor: Option<(u64, u64)>,
    last_media_ns: Option<u64>,
    period_ns: Option<u64>,
    warned: bool,
}

impl DeviceClock {
    /// The timestamp of a frame and how many frames the device skipped before it.
    fn map(&mut self, media_ns: Option<u64>, host_ns: u64, source: &str) -> (u64, u64) {
        let Some(media) = media_ns else {
            return (host_ns, 0);
        };
        let (m0, h0) = *self.anchor.get_or_insert((media, host_ns));
        let mapped = h0.saturating_add(media.saturating_sub(m0));
        let ts = if media < m0 || mapped.abs_diff(host_ns) > 500_000_000 {
            if !self.warned {
                log::warn!(
                    "{source}: the device clock disagrees with the host clock by more than 0.5 s; \
                     re-anchored"
                );
                self.warned = true;
            }
            self.anchor = Some((media, host_ns));
            host_ns
        } else {
            mapped
        };
        let skipped = match (self.last_media_ns, self.period_ns) {
            (Some(last), Some(p)) if media > last && p > 0 => {
                let gap = media - last;
                if gap * 2 > p * 3 {
                    ((gap + p / 2) / p).saturating_sub(1)
                } else {
                    0
                }
            }
            _ => 0,
        };
        self.last_media_ns = Some(media);
        (ts, skipped)
    }
}

fn camera_loop(ctx: CameraCtx) {
    let CameraCtx {
        index,
        color_slot,
        depth_slot,
        mut camera,
        shared,
        tx,
        options,
    } = ctx;
    let info = camera.info().clone();
    let fps = info.fps.filter(|f| *f > 0.0).unwrap_or(30.0);
    let period = Duration::from_secs_f64(1.0 / fps);
    // A paced source keeps a frame that is up to this late, as a V4L2 driver's queue of
    // buffers does for a reader that falls behind (and so a busy machine's scheduling jitter
    // loses nothing); later frames are lost.
    let slack = period * PACE_SLACK_FRAMES;
    let paced = !info.live && options.pace;
    let per_grab = usize::from(color_slot.is_some()) + usize::from(depth_slot.is_some());
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let queue_limit = if options.queue_frames > 0 {
        options.queue_frames
    } else {
        (fps.ceil() as usize).max(4) * per_grab.max(1)
    };
    let mut clock = DeviceClock {
        anchor: None,
        last_media_ns: None,
        period_ns: u64::try_from(period.as_nanos()).ok(),
        warned: false,
    };
    let mut skipped_total: u64 = 0;
    let mut media0: Option<u64> = None;
    let slots: Vec<usize> = color_slot.into_iter().chain(depth_slot).collect();
    let source_dropped = |n: u64| {
        let mut st = shared.state();
        for &s in &slots {
            st.streams[s].dropped_source += n;
        }
    };
    let due = |i: u64| {
        #[allow(clippy::cast_precision_loss)]
        let offset = Duration::from_secs_f64(i as f64 / fps);
        shared.start + offset
    };
    let state = loop {
        if shared.stopping() {
            break CameraState::Stopped;
        }
        // The duration ends each camera on its own schedule (a global stop would cut the
        // others' last frame short).
        if let Some(max) = options.max_duration
            && shared.start.elapsed() >= max
        {
            break CameraState::Stopped;
        }
        if paced {
            let t = due(camera.next_index());
            if let Some(max) = options.max_duration
                && t >= shared.start + max
            {
                // The next frame is due after the end.
                break CameraState::Stopped;
            }
            let now = Instant::now();
            if now < t {
                if !sleep_until(t, &shared) {
                    break CameraState::Stopped;
                }
            } else if now > t + slack {
                // Behind by more than the slack (after a stall): the frame is lost, as a live
                // camera's would be.
                match camera.skip() {
                    Ok(true) => {
                        source_dropped(1);
                        continue;
                    }
                    Ok(false) => break CameraState::Ended,
                    Err(e) => break CameraState::Failed(e.to_string()),
                }
            }
        }
        let grab: Grab = match camera.grab() {
            Ok(Some(g)) => g,
            Ok(None) => break CameraState::Ended,
            Err(e) => break CameraState::Failed(e.to_string()),
        };
        if paced && grab.host_time > due(grab.index) + slack {
            // The source stalled while delivering this frame: it is stale.
            source_dropped(1);
            continue;
        }
        let host_ns = shared.host_ns(grab.host_time);
        let (timestamp_ns, skipped) = if info.live {
            clock.map(grab.media_time_ns, host_ns, &info.source)
        } else {
            let media = grab.media_time_ns.unwrap_or_else(|| {
                u64::try_from(due(grab.index).duration_since(shared.start).as_nanos())
                    .unwrap_or(u64::MAX)
            });
            // A file's clock may not start at 0 (an edit list, a cut): its first frame is the
            // recording's start.
            let first = *media0.get_or_insert(media);
            (
                shared
                    .start_epoch_ns
                    .saturating_add(media.saturating_sub(first)),
                0,
            )
        };
        if skipped > 0 {
            skipped_total += skipped;
            source_dropped(skipped);
        }
        let sequence = u32::try_from(grab.index + skipped_total).unwrap_or(u32::MAX);
        for (slot, image) in [(color_slot, grab.color), (depth_slot, grab.depth)] {
            let (Some(slot), Some(image)) = (slot, image) else {
                continue;
            };
            let mut admitted = shared.in_flight[index].load(Ordering::SeqCst) < queue_limit;
            if !admitted && options.overflow == Overflow::Block {
                let mut guard = shared
                    .room_lock
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner);
                while shared.in_flight[index].load(Ordering::SeqCst) >= queue_limit
                    && !shared.stopping()
                {
                    guard = shared
                        .room
                        .wait_timeout(guard, Duration::from_millis(50))
                        .unwrap_or_else(PoisonError::into_inner)
                        .0;
                }
                if shared.stopping() {
                    // Stopped while waiting: the take ends here, nothing was lost.
                    break;
                }
                admitted = true;
            }
            let mut st = shared.state();
            let s = &mut st.streams[slot];
            s.captured += 1;
            s.last_frame = Some(grab.host_time);
            s.recent.push_back(grab.host_time);
            while s.recent.len() > 1
                && s.recent.front().is_some_and(|t| {
                    grab.host_time.saturating_duration_since(*t) > Duration::from_secs(2)
                })
            {
                s.recent.pop_front();
            }
            s.latest = Some((timestamp_ns, Arc::clone(&image)));
            s.latest_serial += 1;
            if !admitted {
                s.dropped_queue += 1;
                continue;
            }
            drop(st);
            shared.in_flight[index].fetch_add(1, Ordering::SeqCst);
            let sent = tx.send(Msg::Frame {
                camera: index,
                stream: slot,
                timestamp_ns,
                sequence,
                image,
            });
            if sent.is_err() {
                // The writer has gone (it failed): nothing more to do.
                shared.stop.store(true, Ordering::SeqCst);
            }
        }
    };
    shared.exited[index].store(true, Ordering::SeqCst);
    let _ = tx.send(Msg::CameraDone {
        camera: index,
        state,
    });
}

fn writer_loop(
    mut writer: TakeWriter,
    rx: &Receiver<Msg>,
    shared: &Shared,
    options: &RecordOptions,
    n_cameras: usize,
) -> WriterOutcome {
    let cpu0 = thread_cpu_time();
    let mut done = vec![false; n_cameras];
    let mut last_flush = Instant::now();
    let mut stop_seen: Option<Instant> = None;
    let mut error: Option<CaptureError> = None;
    let mut flushes = 0u64;
    let fail = |e: CaptureError, error: &mut Option<CaptureError>| {
        let chain = error_chain(&e);
        let mut st = shared.state();
        st.writer_error = Some(chain.clone());
        drop(st);
        log::debug!("writing the take failed: {chain}");
        shared.stop.store(true, Ordering::SeqCst);
        shared.room.notify_all();
        *error = Some(e);
    };
    while done.iter().any(|d| !d) {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Msg::Frame {
                camera,
                stream,
                timestamp_ns,
                sequence,
                image,
            }) => {
                shared.in_flight[camera].fetch_sub(1, Ordering::SeqCst);
                shared.room.notify_all();
                if error.is_some() {
                    continue;
                }
                if !options.writer_delay.is_zero() {
                    std::thread::sleep(options.writer_delay);
                }
                let name = shared.state().streams[stream].name.clone();
                let res = match &*image {
                    FrameImage::Depth16 {
                        width,
                        height,
                        data_mm,
                    } => {
                        writer.write_depth(&name, timestamp_ns, sequence, *width, *height, data_mm)
                    }
                    img => match img.as_color() {
                        Some(c) => writer.write_color(&name, timestamp_ns, sequence, c),
                        None => Ok(()),
                    },
                };
                match res {
                    Ok(()) => {
                        let mut st = shared.state();
                        st.frames_written += 1;
                        if st.frames_written == 1 {
                            // The calibration went out with the first frame: put it on disk
                            // now, so the take opens even if the first second is lost.
                            last_flush = Instant::now()
                                .checked_sub(options.flush_interval)
                                .unwrap_or(last_flush);
                        }
                        let s = &mut st.streams[stream];
                        s.written += 1;
                        s.first_ns = Some(s.first_ns.map_or(timestamp_ns, |f| f.min(timestamp_ns)));
                        s.last_ns = Some(s.last_ns.map_or(timestamp_ns, |l| l.max(timestamp_ns)));
                    }
                    Err(e) => fail(e, &mut error),
                }
            }
            Ok(Msg::CameraDone { camera, state }) => {
                done[camera] = true;
                if let CameraState::Failed(reason) = &state {
                    log::warn!("{reason}; the take goes on without it");
                }
                shared.state().cameras[camera].state = state;
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        let over = options
            .max_duration
            .is_some_and(|m| shared.start.elapsed() >= m);
        if (shared.stopping() || over) && stop_seen.is_none() {
            stop_seen = Some(Instant::now());
        }
        // A camera stuck in a grab is given up after the grace period; the frames of the
        // others are all written.
        if let Some(t) = stop_seen
            && t.elapsed() > options.stop_grace
        {
            let mut st = shared.state();
            for (c, d) in done.iter_mut().enumerate() {
                if !*d && !shared.exited[c].load(Ordering::SeqCst) {
                    log::warn!(
                        "{}: did not return from a grab within {:.1} s of stopping; finishing \
                         without it",
                        st.cameras[c].source,
                        options.stop_grace.as_secs_f64()
                    );
                    st.cameras[c].state = CameraState::Abandoned;
                    *d = true;
                }
            }
        }
        if error.is_none() && last_flush.elapsed() >= options.flush_interval {
            let res = if options.sync {
                writer.sync()
            } else {
                writer.flush()
            };
            match res {
                Ok(()) => flushes += 1,
                Err(e) => fail(e, &mut error),
            }
            last_flush = Instant::now();
        }
    }
    let result = match error {
        Some(e) => {
            writer.abandon();
            Err(e)
        }
        None => {
            flushes += 1;
            writer.finish()
        }
    };
    let cpu = match (cpu0, thread_cpu_time()) {
        (Some(a), Some(b)) => Some(b.saturating_sub(a)),
        _ => None,
    };
    WriterOutcome {
        result,
        cpu,
        flushes,
    }
}

/// An error and its sources, `: `-separated (as the command line prints errors).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        out.push_str(": ");
        out.push_str(&s.to_string());
        source = s.source();
    }
    out
}

fn feedback_loop(
    shared: &Shared,
    detector: Option<&MarkerDetector>,
    live: Option<&LiveView>,
    options: &RecordOptions,
    stop: &AtomicBool,
) {
    let n = shared.state().streams.len();
    let mut processed = vec![0u64; n];
    let mut last_run: Vec<Option<Instant>> = vec![None; n];
    let mut last_warnings: Vec<String> = Vec::new();
    let mut last_status = Instant::now();
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
        for s in 0..n {
            if last_run[s].is_some_and(|t| t.elapsed() < options.detect_interval) {
                continue;
            }
            let (name, kind, latest, serial) = {
                let st = shared.state();
                let ss = &st.streams[s];
                (
                    ss.name.clone(),
                    ss.kind,
                    ss.latest.clone(),
                    ss.latest_serial,
                )
            };
            let Some((ts, image)) = latest else { continue };
            if serial == processed[s] {
                continue;
            }
            processed[s] = serial;
            last_run[s] = Some(Instant::now());
            let wants_live = live.is_some_and(|l| l.wants(&name));
            if kind == StreamKind::Depth {
                if wants_live
                    && let (Some(l), Some((w, h, d))) =
                        (live, depth_preview(&image, options.preview_width_px / 2))
                {
                    l.publish_depth(&name, ts, w, h, &d);
                }
                continue;
            }
            if detector.is_none() && !wants_live {
                continue;
            }
            let Ok(Some(mut p)) = preview(&image, options.preview_width_px) else {
                continue;
            };
            if let Some(det) = detector {
                let draw = wants_live.then_some(&mut p.bgr);
                match det.detect(&p.grey, draw) {
                    Ok(sighting) => {
                        let now = Instant::now();
                        let mut st = shared.state();
                        for l in sighting.per_link.keys() {
                            if let Some(seen) = st.link_last_seen.get_mut(*l) {
                                *seen = Some(now);
                            }
                            if let Some(c) = st.streams[s].link_sightings.get_mut(*l) {
                                *c += 1;
                            }
                        }
                        st.streams[s].detections += 1;
                        st.streams[s].sighting = Some(sighting);
                    }
                    Err(e) => log::debug!("marker detection on {name} failed: {e}"),
                }
            }
            if wants_live
                && let Some(l) = live
                && let Ok(jpeg) = encode_jpeg(&p.bgr, 75)
            {
                l.publish_jpeg(&name, ts, jpeg);
            }
        }
        if let Some(l) = live
            && last_status.elapsed() >= Duration::from_millis(500)
        {
            last_status = Instant::now();
            let warnings = unseen_links(shared, options.unseen_warning);
            let now_ns = shared.host_ns(Instant::now());
            for w in &warnings {
                if !last_warnings.contains(w) {
                    l.publish_status(now_ns, w, true);
                }
            }
            for w in &last_warnings {
                if !warnings.contains(w) {
                    l.publish_status(now_ns, &format!("resolved: {w}"), false);
                }
            }
            last_warnings = warnings;
        }
    }
}

fn unseen_links(shared: &Shared, after: Duration) -> Vec<String> {
    let st = shared.state();
    if shared.start.elapsed() < after {
        return Vec::new();
    }
    st.link_names
        .iter()
        .zip(&st.link_last_seen)
        .filter(|(_, seen)| seen.is_none_or(|t| t.elapsed() >= after))
        .map(|(name, _)| format!("link {name}: markers not seen"))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_clock_keeps_spacing_and_counts_gaps() {
        let mut c = DeviceClock {
            anchor: None,
            last_media_ns: None,
            period_ns: Some(33_333_333),
            warned: false,
        };
        let (t0, s0) = c.map(Some(1_000_000_000), 5_000_000_000, "x");
        assert_eq!((t0, s0), (5_000_000_000, 0));
        // Host time jittery, device time exact.
        let (t1, s1) = c.map(Some(1_033_333_333), 5_040_000_000, "x");
        assert_eq!((t1, s1), (5_033_333_333, 0));
        // Three periods later: two frames skipped.
        let (t2, s2) = c.map(Some(1_133_333_333), 5_140_000_000, "x");
        assert_eq!((t2, s2), (5_133_333_333, 2));
        // A device clock that jumps is re-anchored on the host clock.
        let (t3, _) = c.map(Some(9_000_000_000), 5_180_000_000, "x");
        assert_eq!(t3, 5_180_000_000);
        // Without device times: host time.
        assert_eq!(c.map(None, 7, "x"), (7, 0));
    }

    #[test]
    fn thread_cpu_time_is_read() {
        let a = thread_cpu_time().expect("Linux exposes thread CPU time");
        let t = Instant::now();
        let mut x = 0u64;
        while t.elapsed() < Duration::from_millis(50) {
            x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(1));
        }
        assert!(thread_cpu_time().unwrap() > a);
    }
}
