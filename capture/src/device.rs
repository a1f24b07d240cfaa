//! Cameras behind one type: V4L2 (UVC) devices, video files, image folders, `OpenNI2` depth
//! cameras and a synthetic test pattern.
//!
//! Devices and files go through the same code (`OpenCV`'s `VideoCapture`), so a video file can
//! stand in for a live camera: [`crate::Recorder`] paces file and folder sources at their frame
//! rate unless told not to.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use opencv::core::{Mat, MatTraitConst, MatTraitConstManual, Vector};
use opencv::videoio::{self, VideoCaptureTrait, VideoCaptureTraitConst};
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};
use crate::image::FrameImage;

/// Image file extensions an image folder source reads.
pub const IMAGE_EXTENSIONS: [&str; 7] = ["png", "jpg", "jpeg", "bmp", "tif", "tiff", "pgm"];

/// Where a camera's frames come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// A V4L2 (UVC) device by index: `0` is `/dev/video0`.
    V4l2Index(i32),
    /// A V4L2 device by path, e.g. `/dev/video2` or `/dev/v4l/by-id/…`.
    V4l2Path(PathBuf),
    /// A video file (any container and codec `OpenCV`'s `FFmpeg` backend reads).
    VideoFile(PathBuf),
    /// A folder of image files, sorted by name; 16-bit single-channel images (PNG) are depth in
    /// millimetres.
    ImageFolder(PathBuf),
    /// An `OpenNI2` depth camera (colour and depth) by index, through `OpenCV`'s `OpenNI2` backend.
    OpenNi2(i32),
    /// A generated test pattern of this size (colour, or depth with `?depth`).
    Synthetic {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
}

/// A camera source as written on the command line, parsed:
///
/// | text | source |
/// |---|---|
/// | `0`, `v4l2:0` | V4L2 device 0 (`/dev/video0`) |
/// | `/dev/video2`, `v4l2:/dev/v4l/by-id/…` | V4L2 device by path |
/// | `file:left.mp4` | a video file |
/// | `images:DIR` | an image folder, played at `fps` (default 30) |
/// | `openni2:0` | `OpenNI2` depth camera 0 (colour + depth) |
/// | `synthetic:1280x720` | a generated test pattern (`?depth` for a depth pattern) |
///
/// Options follow a `?`, separated by `&`: `size=WxH` (or `width=`, `height=`), `fps=F`,
/// `fourcc=MJPG` (devices), `depth` (synthetic: a depth pattern), and, to rehearse failures
/// without hardware, `stall_after=N&stall_ms=M` (the source stops for M ms after N frames) and
/// `fail_after=N` (the source fails after N frames, like an unplugged camera).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceSpec {
    /// The text it was parsed from.
    pub text: String,
    /// The source.
    pub kind: SourceKind,
    /// Width to ask the device for (or the size a folder's images must have).
    pub width: Option<u32>,
    /// Height to ask the device for.
    pub height: Option<u32>,
    /// Frame rate to ask the device for; the playback rate of a folder.
    pub fps: Option<f64>,
    /// Four-character code of the pixel format to ask a device for (`MJPG`, `YUYV`).
    pub fourcc: Option<String>,
    /// Synthetic sources: a depth pattern instead of a colour one.
    pub depth: bool,
    /// Stop delivering for [`Self::stall_ms`] after this many frames (once).
    pub stall_after: Option<u64>,
    /// Length of the stall, ms.
    pub stall_ms: u64,
    /// Fail after this many frames, as an unplugged camera does.
    pub fail_after: Option<u64>,
}

const OPTIONS: &str = "size=WxH, width=W, height=H, fps=F, fourcc=XXXX, depth, stall_after=N, \
                       stall_ms=M, fail_after=N";

impl fmt::Display for SourceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

fn parse_size(text: &str) -> Option<(u32, u32)> {
    let (w, h) = text.split_once(['x', 'X'])?;
    let w = w.trim().parse().ok().filter(|w| *w > 0)?;
    let h = h.trim().parse().ok().filter(|h| *h > 0)?;
    Some((w, h))
}

impl FromStr for SourceSpec {
    type Err = CaptureError;

    fn from_str(text: &str) -> Result<Self> {
        let bad = |reason: String| CaptureError::BadSource {
            spec: text.to_owned(),
            reason,
        };
        let (base, query) = match text.split_once('?') {
            Some((b, q)) => (b, Some(q)),
            None => (text, None),
        };
        let index = |s: &str| -> Result<i32> {
            s.parse::<i32>()
                .ok()
                .filter(|i| *i >= 0)
                .ok_or_else(|| bad(format!("{s:?} is not a device index (0, 1, …)")))
        };
        let nonempty = |s: &str, what: &str| -> Result<PathBuf> {
            if s.is_empty() {
                Err(bad(format!("{what} is missing")))
            } else {
                Ok(PathBuf::from(s))
            }
        };
        let kind = if let Some(rest) = base.strip_prefix("file:") {
            SourceKind::VideoFile(nonempty(rest, "the video file")?)
        } else if let Some(rest) = base.strip_prefix("images:") {
            SourceKind::ImageFolder(nonempty(rest, "the image folder")?)
        } else if let Some(rest) = base.strip_prefix("openni2:") {
            SourceKind::OpenNi2(if rest.is_empty() { 0 } else { index(rest)? })
        } else if let Some(rest) = base.strip_prefix("synthetic:") {
            let (width, height) = parse_size(rest)
                .ok_or_else(|| bad(format!("{rest:?} is not a size WIDTHxHEIGHT")))?;
            SourceKind::Synthetic { width, height }
        } else if let Some(rest) = base.strip_prefix("v4l2:") {
            if rest.starts_with('/') {
                SourceKind::V4l2Path(PathBuf::from(rest))
            } else {
                SourceKind::V4l2Index(index(rest)?)
            }
        } else if !base.is_empty() && base.bytes().all(|b| b.is_ascii_digit()) {
            SourceKind::V4l2Index(index(base)?)
        } else if base.starts_with("/dev/") {
            SourceKind::V4l2Path(PathBuf::from(base))
        } else {
            return Err(bad(
                "not a camera source; use a device index (0), a device path (/dev/video0), \
                 file:VIDEO, images:FOLDER, openni2:INDEX or synthetic:WIDTHxHEIGHT"
                    .into(),
            ));
        };
        let mut spec = Self {
            text: text.to_owned(),
            kind,
            width: None,
            height: None,
            fps: None,
            fourcc: None,
            depth: false,
            stall_after: None,
            stall_ms: 1000,
            fail_after: None,
        };
        for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
            let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
            let number = |v: &str| -> Result<u64> {
                v.parse::<u64>()
                    .map_err(|_| bad(format!("option {key}: {v:?} is not a whole number")))
            };
            let dim = |v: &str| -> Result<u32> {
                v.parse::<u32>()
                    .ok()
                    .filter(|d| *d > 0)
                    .ok_or_else(|| bad(format!("option {key}: {v:?} is not a positive size")))
            };
            match key {
                "size" => {
                    let (w, h) = parse_size(value).ok_or_else(|| {
                        bad(format!("option size: {value:?} is not WIDTHxHEIGHT"))
                    })?;
                    spec.width = Some(w);
                    spec.height = Some(h);
                }
                "width" => spec.width = Some(dim(value)?),
                "height" => spec.height = Some(dim(value)?),
                "fps" => {
                    let fps = value
                        .parse::<f64>()
                        .ok()
                        .filter(|f| f.is_finite() && *f > 0.0 && *f <= 1000.0)
                        .ok_or_else(|| {
                            bad(format!("option fps: {value:?} is not a rate in (0, 1000]"))
                        })?;
                    spec.fps = Some(fps);
                }
                "fourcc" => {
                    if value.chars().count() != 4 || !value.is_ascii() {
                        return Err(bad(format!(
                            "option fourcc: {value:?} is not four characters (MJPG, YUYV)"
                        )));
                    }
                    spec.fourcc = Some(value.to_owned());
                }
                "depth" if value.is_empty() || value == "true" => spec.depth = true,
                "stall_after" => spec.stall_after = Some(number(value)?),
                "stall_ms" => spec.stall_ms = number(value)?,
                "fail_after" => spec.fail_after = Some(number(value)?),
                _ => {
                    return Err(bad(format!("unknown option {pair:?} (options: {OPTIONS})")));
                }
            }
        }
        if spec.width.is_some() != spec.height.is_some() {
            return Err(bad("give both width and height (or size=WxH)".into()));
        }
        if spec.depth && !matches!(spec.kind, SourceKind::Synthetic { .. }) {
            return Err(bad(
                "option depth is for synthetic sources (image folders of 16-bit images and \
                 openni2 cameras are depth by themselves)"
                    .into(),
            ));
        }
        Ok(spec)
    }
}

impl SourceSpec {
    /// Whether the source is a live device (frames arrive at the device's pace) rather than a
    /// file, a folder or a pattern (which the recorder paces itself).
    #[must_use]
    pub fn is_live(&self) -> bool {
        matches!(
            self.kind,
            SourceKind::V4l2Index(_) | SourceKind::V4l2Path(_) | SourceKind::OpenNi2(_)
        )
    }
}

/// What an opened camera delivers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// The source as given.
    pub source: String,
    /// The backend that reads it (`V4L2`, `FFMPEG`, `OPENNI2`, `images`, `synthetic`).
    pub backend: String,
    /// Whether it is a live device (see [`SourceSpec::is_live`]).
    pub live: bool,
    /// Size of its colour frames, if it has a colour stream.
    pub color_size: Option<(u32, u32)>,
    /// Size of its depth frames, if it has a depth stream.
    pub depth_size: Option<(u32, u32)>,
    /// Frame rate it reports (a device's nominal rate, a file's rate, a folder's playback rate).
    pub fps: Option<f64>,
    /// Frames in a file or folder.
    pub frame_count: Option<u64>,
    /// Pixel format of a device (its four-character code).
    pub fourcc: Option<String>,
}

/// One frame (or, for an RGB-D camera, one colour and one depth frame) from a camera.
#[derive(Debug, Clone)]
pub struct Grab {
    /// The frame's number at the source: its position in a file or folder, the count of frames
    /// a device delivered (the recorder adds frames the device evidently skipped).
    pub index: u64,
    /// The frame's time on the source's clock, ns: a file's presentation time, a folder's
    /// `index / fps`, a V4L2 buffer timestamp. `None` when the source has no clock.
    pub media_time_ns: Option<u64>,
    /// When the grab returned.
    pub host_time: Instant,
    /// The colour frame.
    pub color: Option<Arc<FrameImage>>,
    /// The depth frame (millimetres).
    pub depth: Option<Arc<FrameImage>>,
}

enum Backend {
    Capture {
        cap: videoio::VideoCapture,
        openni: bool,
    },
    Images {
        files: Vec<PathBuf>,
    },
    Synthetic {
        pool: Vec<Arc<FrameImage>>,
    },
}

/// An opened camera. Frames are read with [`Self::grab`].
pub struct Camera {
    spec: SourceSpec,
    info: CameraInfo,
    backend: Backend,
    /// Frames delivered or skipped so far (the next frame's index).
    next_index: u64,
    /// Frames delivered (for the stall and fail rehearsals).
    delivered: u64,
    stalled: bool,
    /// A frame read at open (files and folders) and not yet delivered.
    pending: Option<Grab>,
}

impl fmt::Debug for Camera {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Camera")
            .field("info", &self.info)
            .field("next_index", &self.next_index)
            .finish_non_exhaustive()
    }
}

/// The names of `OpenCV`'s video I/O backends for cameras, streams (files) and writers.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct VideoBackends {
    /// Backends that open cameras (`V4L2`, `GSTREAMER`, …).
    pub camera: Vec<String>,
    /// Backends that open files and streams (`FFMPEG`, …).
    pub stream: Vec<String>,
    /// Backends that write video files.
    pub writer: Vec<String>,
    /// Whether `OpenCV` was built with `OpenNI2` (depth cameras).
    pub openni2: bool,
}

/// Silences `OpenCV`'s own console log (with `quiet`), or sets it back to warnings: probing a
/// missing device makes `OpenCV` print several warnings that this crate's errors already say.
pub fn quiet_opencv_log(quiet: bool) {
    let level = if quiet {
        opencv::core::LogLevel::LOG_LEVEL_SILENT
    } else {
        opencv::core::LogLevel::LOG_LEVEL_WARNING
    };
    let _ = opencv::core::set_log_level(level);
}

/// `OpenCV`'s video I/O backends in this build.
pub fn video_backends() -> Result<VideoBackends> {
    let names = |v: Vector<videoio::VideoCaptureAPIs>| -> Vec<String> {
        v.iter()
            .map(|a| videoio::get_backend_name(a).unwrap_or_else(|_| format!("{a:?}")))
            .collect()
    };
    let err = CaptureError::opencv("listing the video I/O backends");
    let camera = names(videoio::get_camera_backends().map_err(err)?);
    let stream = names(
        videoio::get_stream_backends()
            .map_err(CaptureError::opencv("listing the video I/O backends"))?,
    );
    let writer = names(
        videoio::get_writer_backends()
            .map_err(CaptureError::opencv("listing the video I/O backends"))?,
    );
    let openni2 = videoio::has_backend(videoio::VideoCaptureAPIs::CAP_OPENNI2)
        .map_err(CaptureError::opencv("checking for the OpenNI2 backend"))?;
    Ok(VideoBackends {
        camera,
        stream,
        writer,
        openni2,
    })
}

fn to_u32(v: f64) -> Option<u32> {
    // Property values are small integers stored as doubles.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    (v.is_finite() && v >= 1.0 && v < f64::from(u32::MAX)).then(|| v.round() as u32)
}

fn fourcc_code(text: &str) -> Result<i32> {
    let c: Vec<char> = text.chars().collect();
    videoio::VideoWriter::fourcc(c[0], c[1], c[2], c[3])
        .map_err(CaptureError::opencv(format!("fourcc {text}")))
}

fn fourcc_text(code: f64) -> Option<String> {
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let code = code as i64 as u32;
    if code == 0 {
        return None;
    }
    let bytes = code.to_le_bytes();
    bytes
        .iter()
        .all(|b| b.is_ascii_graphic() || *b == b' ')
        .then(|| String::from_utf8_lossy(&bytes).trim().to_owned())
}

/// Converts an `OpenCV` image (BGR, BGRA, grey, or 16-bit depth) into a frame.
pub(crate) fn mat_to_frame(mat: &Mat, depth: bool, what: &str) -> Result<FrameImage> {
    let size = mat.size().map_err(CaptureError::opencv(what))?;
    let (Ok(width), Ok(height)) = (u32::try_from(size.width), u32::try_from(size.height)) else {
        return Err(CaptureError::BadImage {
            what: format!("{what}: bad image size"),
        });
    };
    let typ = mat.typ();
    if depth {
        if typ != opencv::core::CV_16UC1 {
            return Err(CaptureError::BadImage {
                what: format!("{what}: a depth frame must be 16-bit single-channel"),
            });
        }
        let mat = if mat.is_continuous() {
            mat.clone()
        } else {
            mat.try_clone().map_err(CaptureError::opencv(what))?
        };
        let data_mm = mat
            .data_typed::<u16>()
            .map_err(CaptureError::opencv(what))?
            .to_vec();
        return Ok(FrameImage::Depth16 {
            width,
            height,
            data_mm,
        });
    }
    let code = match typ {
        t if t == opencv::core::CV_8UC1 => None,
        t if t == opencv::core::CV_8UC3 => Some(opencv::imgproc::COLOR_BGR2RGB),
        t if t == opencv::core::CV_8UC4 => Some(opencv::imgproc::COLOR_BGRA2RGB),
        _ => {
            return Err(CaptureError::BadImage {
                what: format!(
                    "{what}: unsupported pixel type {} (8-bit grey, BGR or BGRA expected)",
                    opencv::core::type_to_string(typ).unwrap_or_default()
                ),
            });
        }
    };
    match code {
        None => {
            let data = if mat.is_continuous() {
                mat.data_bytes()
                    .map_err(CaptureError::opencv(what))?
                    .to_vec()
            } else {
                let m = mat.try_clone().map_err(CaptureError::opencv(what))?;
                m.data_bytes().map_err(CaptureError::opencv(what))?.to_vec()
            };
            Ok(FrameImage::Mono8 {
                width,
                height,
                data,
            })
        }
        Some(code) => {
            let mut rgb = Mat::default();
            opencv::imgproc::cvt_color(mat, &mut rgb, code, 0)
                .map_err(CaptureError::opencv(what))?;
            let data = rgb
                .data_bytes()
                .map_err(CaptureError::opencv(what))?
                .to_vec();
            Ok(FrameImage::Rgb8 {
                width,
                height,
                data,
            })
        }
    }
}

fn is_depth_mat(mat: &Mat) -> bool {
    mat.typ() == opencv::core::CV_16UC1
}

/// Lists the image files of a folder, sorted by name.
pub(crate) fn image_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(std::result::Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    Ok(files)
}

fn read_image(path: &Path, camera: &str) -> Result<Mat> {
    let mat = opencv::imgcodecs::imread(path, opencv::imgcodecs::IMREAD_UNCHANGED)
        .map_err(CaptureError::opencv(format!("reading {}", path.display())))?;
    if mat.empty() {
        return Err(CaptureError::camera(
            camera,
            format!("cannot read image {}", path.display()),
        ));
    }
    Ok(mat)
}

/// A test pattern: a gradient, a moving bar, a grid of squares and sensor noise, so frames
/// compress like camera frames rather than like flat colour. `frames` distinct frames.
fn synthetic_pool(width: u32, height: u32, depth: bool, frames: usize) -> Vec<Arc<FrameImage>> {
    let (w, h) = (width as usize, height as usize);
    let mut state: u32 = 0x9E37_79B9 ^ width ^ (height << 16) ^ u32::from(depth);
    let mut noise = move || {
        // xorshift32: cheap, deterministic.
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        state
    };
    (0..frames)
        .map(|k| {
            let bar = (k * w / frames.max(1)) % w.max(1);
            if depth {
                let mut data_mm = Vec::with_capacity(w * h);
                for y in 0..h {
                    for x in 0..w {
                        let base = 1200 + (y * 600 / h.max(1)) as u32;
                        let near = x.abs_diff(bar) < w / 10;
                        let v = if near { 800 } else { base } + (noise() % 7);
                        let hole = noise() % 97 == 0;
                        data_mm.push(if hole {
                            0
                        } else {
                            u16::try_from(v).unwrap_or(0)
                        });
                    }
                }
                Arc::new(FrameImage::Depth16 {
                    width,
                    height,
                    data_mm,
                })
            } else {
                let mut data = Vec::with_capacity(w * h * 3);
                for y in 0..h {
                    for x in 0..w {
                        let g = (x * 200 / w.max(1)) as u32;
                        let square = ((x / 40) + (y / 40)) % 2 == 0;
                        let near = x.abs_diff(bar) < w / 20;
                        let n = noise();
                        let jitter = (n % 5) as i32 - 2;
                        let v = |base: u32| {
                            u8::try_from((base as i32 + jitter).clamp(0, 255)).unwrap_or(0)
                        };
                        let (r, gg, b) = if near {
                            (240, 240, 240)
                        } else if square {
                            (g + 30, 90, 200 - g / 2)
                        } else {
                            (g / 2, 60 + g / 3, 80)
                        };
                        data.extend_from_slice(&[v(r), v(gg), v(b)]);
                    }
                }
                Arc::new(FrameImage::Rgb8 {
                    width,
                    height,
                    data,
                })
            }
        })
        .collect()
}

impl Camera {
    /// Opens a camera and reads its first frame (so a source that opens but delivers nothing
    /// fails here, with its name, rather than during a take). Devices are asked for the size,
    /// rate and pixel format of the spec; a device that does not deliver the size asked for is
    /// an error.
    pub fn open(spec: &SourceSpec) -> Result<Self> {
        let name = spec.text.as_str();
        let err = |reason: String| CaptureError::camera(name, reason);
        let (backend, mut info) = match &spec.kind {
            SourceKind::V4l2Index(_) | SourceKind::V4l2Path(_) => {
                if let SourceKind::V4l2Path(p) = &spec.kind
                    && !p.exists()
                {
                    return Err(err(format!("no such device {}", p.display())));
                }
                let mut cap = match &spec.kind {
                    SourceKind::V4l2Index(i) => videoio::VideoCapture::new(*i, videoio::CAP_V4L2),
                    SourceKind::V4l2Path(p) => {
                        videoio::VideoCapture::from_file(p, videoio::CAP_V4L2)
                    }
                    _ => unreachable!("matched above"),
                }
                .map_err(CaptureError::opencv(format!("opening camera {name}")))?;
                if !cap.is_opened().unwrap_or(false) {
                    let hint = if let SourceKind::V4l2Index(i) = spec.kind {
                        if Path::new(&format!("/dev/video{i}")).exists() {
                            format!(
                                "/dev/video{i} exists but does not open as a camera (busy, no \
                                 permission, or a metadata node: try another index; \
                                 `pokenet capture list` shows what opens)"
                            )
                        } else {
                            format!("there is no /dev/video{i} (`pokenet capture list`)")
                        }
                    } else {
                        "it does not open as a V4L2 camera".to_owned()
                    };
                    return Err(err(format!("cannot open the camera: {hint}")));
                }
                let set = |cap: &mut videoio::VideoCapture, prop: i32, v: f64| {
                    let _ = cap.set(prop, v);
                };
                if let Some(f) = &spec.fourcc {
                    set(
                        &mut cap,
                        videoio::CAP_PROP_FOURCC,
                        f64::from(fourcc_code(f)?),
                    );
                }
                if let (Some(w), Some(h)) = (spec.width, spec.height) {
                    set(&mut cap, videoio::CAP_PROP_FRAME_WIDTH, f64::from(w));
                    set(&mut cap, videoio::CAP_PROP_FRAME_HEIGHT, f64::from(h));
                }
                if let Some(fps) = spec.fps {
                    set(&mut cap, videoio::CAP_PROP_FPS, fps);
                }
                // A small driver queue keeps latency (and stale frames) low.
                set(&mut cap, videoio::CAP_PROP_BUFFERSIZE, 2.0);
                let fps = cap.get(videoio::CAP_PROP_FPS).ok().filter(|f| *f > 0.0);
                let fourcc = cap.get(videoio::CAP_PROP_FOURCC).ok().and_then(fourcc_text);
                let backend_name = cap.get_backend_name().unwrap_or_else(|_| "V4L2".into());
                (
                    Backend::Capture { cap, openni: false },
                    CameraInfo {
                        source: name.to_owned(),
                        backend: backend_name,
                        live: true,
                        color_size: None,
                        depth_size: None,
                        fps,
                        frame_count: None,
                        fourcc,
                    },
                )
            }
            SourceKind::VideoFile(path) => {
                if !path.is_file() {
                    return Err(err(format!("no such video file {}", path.display())));
                }
                let cap = videoio::VideoCapture::from_file(path, videoio::CAP_FFMPEG)
                    .map_err(CaptureError::opencv(format!("opening {}", path.display())))?;
                if !cap.is_opened().unwrap_or(false) {
                    return Err(err(format!(
                        "OpenCV's FFmpeg backend cannot read the video file {}",
                        path.display()
                    )));
                }
                let fps = cap
                    .get(videoio::CAP_PROP_FPS)
                    .ok()
                    .filter(|f| f.is_finite() && *f > 0.0)
                    .or(spec.fps);
                let frame_count = cap
                    .get(videoio::CAP_PROP_FRAME_COUNT)
                    .ok()
                    .and_then(to_u32)
                    .map(u64::from);
                let fourcc = cap.get(videoio::CAP_PROP_FOURCC).ok().and_then(fourcc_text);
                (
                    Backend::Capture { cap, openni: false },
                    CameraInfo {
                        source: name.to_owned(),
                        backend: "FFMPEG".into(),
                        live: false,
                        color_size: None,
                        depth_size: None,
                        // A file's own rate; `fps=` overrides it only when the file has none.
                        fps: fps.or(Some(30.0)),
                        frame_count,
                        fourcc,
                    },
                )
            }
            SourceKind::ImageFolder(dir) => {
                if !dir.is_dir() {
                    return Err(err(format!("no such folder {}", dir.display())));
                }
                let files = image_files(dir).map_err(|e| CaptureError::io(dir, e))?;
                if files.is_empty() {
                    return Err(err(format!(
                        "no image files ({}) in folder {}",
                        IMAGE_EXTENSIONS.join(", "),
                        dir.display()
                    )));
                }
                let count = files.len() as u64;
                (
                    Backend::Images { files },
                    CameraInfo {
                        source: name.to_owned(),
                        backend: "images".into(),
                        live: false,
                        color_size: None,
                        depth_size: None,
                        fps: Some(spec.fps.unwrap_or(30.0)),
                        frame_count: Some(count),
                        fourcc: None,
                    },
                )
            }
            SourceKind::OpenNi2(index) => {
                let available =
                    videoio::has_backend(videoio::VideoCaptureAPIs::CAP_OPENNI2).unwrap_or(false);
                if !available {
                    let backends = video_backends()
                        .map(|b| b.camera.join(", "))
                        .unwrap_or_default();
                    return Err(err(format!(
                        "this OpenCV was built without OpenNI2, so depth cameras cannot be \
                         opened (its camera backends: {backends}); use an OpenCV built with \
                         WITH_OPENNI2=ON"
                    )));
                }
                let cap = videoio::VideoCapture::new(*index, videoio::CAP_OPENNI2)
                    .map_err(CaptureError::opencv(format!("opening camera {name}")))?;
                if !cap.is_opened().unwrap_or(false) {
                    return Err(err(format!(
                        "cannot open OpenNI2 camera {index} (is it plugged in?)"
                    )));
                }
                let fps = cap
                    .get(videoio::CAP_OPENNI_DEPTH_GENERATOR + videoio::CAP_PROP_FPS)
                    .ok()
                    .filter(|f| *f > 0.0);
                (
                    Backend::Capture { cap, openni: true },
                    CameraInfo {
                        source: name.to_owned(),
                        backend: "OPENNI2".into(),
                        live: true,
                        color_size: None,
                        depth_size: None,
                        fps,
                        frame_count: None,
                        fourcc: None,
                    },
                )
            }
            SourceKind::Synthetic { width, height } => (
                Backend::Synthetic {
                    pool: synthetic_pool(*width, *height, spec.depth, 16),
                },
                CameraInfo {
                    source: name.to_owned(),
                    backend: "synthetic".into(),
                    live: false,
                    color_size: (!spec.depth).then_some((*width, *height)),
                    depth_size: spec.depth.then_some((*width, *height)),
                    fps: Some(spec.fps.unwrap_or(30.0)),
                    frame_count: None,
                    fourcc: None,
                },
            ),
        };
        let mut camera = Self {
            spec: spec.clone(),
            info: info.clone(),
            backend,
            next_index: 0,
            delivered: 0,
            stalled: false,
            pending: None,
        };
        let first = camera
            .read_frame()?
            .ok_or_else(|| err("the source delivers no frame".into()))?;
        info.color_size = first.color.as_ref().map(|f| f.size());
        info.depth_size = first.depth.as_ref().map(|f| f.size());
        if let (Some(w), Some(h)) = (spec.width, spec.height) {
            let got = info.color_size.or(info.depth_size);
            if got != Some((w, h)) {
                let (gw, gh) = got.unwrap_or((0, 0));
                return Err(err(format!(
                    "the source delivers {gw}x{gh} frames, not the {w}x{h} asked for"
                )));
            }
        }
        camera.info = info;
        if camera.info.live {
            // A device's first frame is stale by the time a take starts: drop it.
            camera.next_index = 0;
        } else {
            camera.pending = Some(first);
        }
        Ok(camera)
    }

    /// What the camera delivers.
    #[must_use]
    pub fn info(&self) -> &CameraInfo {
        &self.info
    }

    /// The source it was opened from.
    #[must_use]
    pub fn spec(&self) -> &SourceSpec {
        &self.spec
    }

    /// The index the next frame will have.
    #[must_use]
    pub fn next_index(&self) -> u64 {
        self.next_index
    }

    fn rehearsals(&mut self) -> Result<()> {
        if let Some(n) = self.spec.fail_after
            && self.delivered >= n
        {
            return Err(CaptureError::camera(
                &self.spec.text,
                format!("the camera stopped delivering frames (rehearsed with fail_after={n})"),
            ));
        }
        if let Some(n) = self.spec.stall_after
            && self.delivered >= n
            && !self.stalled
        {
            self.stalled = true;
            std::thread::sleep(Duration::from_millis(self.spec.stall_ms));
        }
        Ok(())
    }

    /// The next frame; `Ok(None)` at the end of a file or folder. A live device that stops
    /// delivering (unplugged) is an error naming it.
    pub fn grab(&mut self) -> Result<Option<Grab>> {
        self.rehearsals()?;
        let grab = match self.pending.take() {
            Some(g) => Some(g),
            None => self.read_frame()?,
        };
        if let Some(g) = &grab {
            self.delivered += 1;
            self.next_index = g.index + 1;
        }
        Ok(grab)
    }

    /// Skips the next frame without decoding it where the backend allows (a paced file that
    /// fell behind); `Ok(false)` at the end.
    pub fn skip(&mut self) -> Result<bool> {
        self.rehearsals()?;
        if self.pending.take().is_some() {
            self.next_index += 1;
            self.delivered += 1;
            return Ok(true);
        }
        let more = match &mut self.backend {
            Backend::Capture { cap, .. } => cap
                .grab()
                .map_err(CaptureError::opencv(format!("reading {}", self.spec.text)))?,
            Backend::Images { files } => usize::try_from(self.next_index)
                .ok()
                .is_some_and(|i| i < files.len()),
            Backend::Synthetic { .. } => true,
        };
        if more {
            self.next_index += 1;
            self.delivered += 1;
        }
        Ok(more)
    }

    fn read_frame(&mut self) -> Result<Option<Grab>> {
        let name = self.spec.text.clone();
        let index = self.next_index;
        let fps = self.info.fps.unwrap_or(30.0);
        #[allow(clippy::cast_precision_loss, clippy::cast_possible_truncation)]
        #[allow(clippy::cast_sign_loss)]
        let clock_ns = |i: u64| (i as f64 * 1e9 / fps).round() as u64;
        match &mut self.backend {
            Backend::Capture { cap, openni } => {
                let what = format!("reading {name}");
                if *openni {
                    let ok = cap.grab().map_err(CaptureError::opencv(&what))?;
                    if !ok {
                        return Err(CaptureError::camera(
                            &name,
                            "the camera stopped delivering frames (unplugged?)",
                        ));
                    }
                    let host_time = Instant::now();
                    let mut depth = Mat::default();
                    let mut bgr = Mat::default();
                    cap.retrieve(&mut depth, videoio::CAP_OPENNI_DEPTH_MAP)
                        .map_err(CaptureError::opencv(&what))?;
                    let have_color = cap
                        .retrieve(&mut bgr, videoio::CAP_OPENNI_BGR_IMAGE)
                        .unwrap_or(false)
                        && !bgr.empty();
                    let depth = mat_to_frame(&depth, true, &what)?;
                    let color = if have_color {
                        Some(Arc::new(mat_to_frame(&bgr, false, &what)?))
                    } else {
                        None
                    };
                    return Ok(Some(Grab {
                        index,
                        media_time_ns: None,
                        host_time,
                        color,
                        depth: Some(Arc::new(depth)),
                    }));
                }
                let mut mat = Mat::default();
                let ok = cap.read(&mut mat).map_err(CaptureError::opencv(&what))?;
                let host_time = Instant::now();
                if !ok || mat.empty() {
                    if self.info.live {
                        return Err(CaptureError::camera(
                            &name,
                            "the camera stopped delivering frames (unplugged?)",
                        ));
                    }
                    return Ok(None);
                }
                let pos_ms = cap.get(videoio::CAP_PROP_POS_MSEC).unwrap_or(0.0);
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let media_time_ns = if pos_ms.is_finite() && pos_ms > 0.0 {
                    Some((pos_ms * 1e6).round() as u64)
                } else if self.info.live {
                    None
                } else {
                    Some(clock_ns(index))
                };
                let depth = is_depth_mat(&mat);
                let frame = Arc::new(mat_to_frame(&mat, depth, &what)?);
                Ok(Some(Grab {
                    index,
                    media_time_ns,
                    host_time,
                    color: (!depth).then(|| Arc::clone(&frame)),
                    depth: depth.then_some(frame),
                }))
            }
            Backend::Images { files } => {
                let Some(path) = usize::try_from(index).ok().and_then(|i| files.get(i)) else {
                    return Ok(None);
                };
                let mat = read_image(path, &name)?;
                let depth = is_depth_mat(&mat);
                let what = format!("image {}", path.display());
                let frame = Arc::new(mat_to_frame(&mat, depth, &what)?);
                let size = frame.size();
                let expected = if depth {
                    self.info.depth_size
                } else {
                    self.info.color_size
                };
                if index > 0 && expected != Some(size) {
                    return Err(CaptureError::camera(
                        &name,
                        format!(
                            "image {} is a {}x{} {} image, unlike the folder's first",
                            path.display(),
                            size.0,
                            size.1,
                            if depth { "depth" } else { "colour" }
                        ),
                    ));
                }
                Ok(Some(Grab {
                    index,
                    media_time_ns: Some(clock_ns(index)),
                    host_time: Instant::now(),
                    color: (!depth).then(|| Arc::clone(&frame)),
                    depth: depth.then_some(frame),
                }))
            }
            Backend::Synthetic { pool } => {
                let n = pool.len() as u64;
                let frame = Arc::clone(&pool[usize::try_from(index % n).unwrap_or(0)]);
                let depth = matches!(*frame, FrameImage::Depth16 { .. });
                Ok(Some(Grab {
                    index,
                    media_time_ns: Some(clock_ns(index)),
                    host_time: Instant::now(),
                    color: (!depth).then(|| Arc::clone(&frame)),
                    depth: depth.then_some(frame),
                }))
            }
        }
    }

    /// For `pokenet capture list`: which of these sizes (at the current pixel format) a device
    /// accepts, with the frame rate it reports at each; the device is left at its first mode.
    /// Files and patterns report their one size.
    pub fn probe_modes(&mut self, sizes: &[(u32, u32)]) -> Vec<CameraMode> {
        let current = self.info.color_size.or(self.info.depth_size);
        let fps = self.info.fps;
        let Backend::Capture { cap, openni: false } = &mut self.backend else {
            return current
                .map(|(width, height)| CameraMode { width, height, fps })
                .into_iter()
                .collect();
        };
        if !self.info.live {
            return current
                .map(|(width, height)| CameraMode { width, height, fps })
                .into_iter()
                .collect();
        }
        let mut modes: Vec<CameraMode> = Vec::new();
        for &(w, h) in sizes {
            let _ = cap.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(w));
            let _ = cap.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(h));
            let gw = cap.get(videoio::CAP_PROP_FRAME_WIDTH).ok().and_then(to_u32);
            let gh = cap
                .get(videoio::CAP_PROP_FRAME_HEIGHT)
                .ok()
                .and_then(to_u32);
            if let (Some(gw), Some(gh)) = (gw, gh) {
                let fps = cap.get(videoio::CAP_PROP_FPS).ok().filter(|f| *f > 0.0);
                if !modes.iter().any(|m| (m.width, m.height) == (gw, gh)) {
                    modes.push(CameraMode {
                        width: gw,
                        height: gh,
                        fps,
                    });
                }
            }
        }
        if let Some((w, h)) = current {
            let _ = cap.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(w));
            let _ = cap.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(h));
        }
        modes.sort_by_key(|m| (m.width, m.height));
        modes
    }
}

/// A size and rate a device accepts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraMode {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The frame rate the device reports at this size.
    pub fps: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse() {
        let s: SourceSpec = "0".parse().unwrap();
        assert_eq!(s.kind, SourceKind::V4l2Index(0));
        assert!(s.is_live());
        let s: SourceSpec = "/dev/video4".parse().unwrap();
        assert_eq!(s.kind, SourceKind::V4l2Path("/dev/video4".into()));
        let s: SourceSpec = "v4l2:2?size=1280x720&fps=30&fourcc=MJPG".parse().unwrap();
        assert_eq!(s.kind, SourceKind::V4l2Index(2));
        assert_eq!(
            (s.width, s.height, s.fps),
            (Some(1280), Some(720), Some(30.0))
        );
        assert_eq!(s.fourcc.as_deref(), Some("MJPG"));
        let s: SourceSpec = "file:a b.avi?stall_after=30&stall_ms=800".parse().unwrap();
        assert_eq!(s.kind, SourceKind::VideoFile("a b.avi".into()));
        assert_eq!((s.stall_after, s.stall_ms), (Some(30), 800));
        assert!(!s.is_live());
        let s: SourceSpec = "images:dir?fps=15".parse().unwrap();
        assert_eq!(s.kind, SourceKind::ImageFolder("dir".into()));
        let s: SourceSpec = "openni2:1".parse().unwrap();
        assert_eq!(s.kind, SourceKind::OpenNi2(1));
        let s: SourceSpec = "synthetic:64x48?depth".parse().unwrap();
        assert_eq!(
            s.kind,
            SourceKind::Synthetic {
                width: 64,
                height: 48
            }
        );
        assert!(s.depth);
    }

    #[test]
    fn bad_sources_say_why() {
        for (text, needle) in [
            ("left.mp4", "file:VIDEO"),
            ("file:", "missing"),
            ("0?fps=0", "fps"),
            ("0?width=640", "both width and height"),
            ("0?bogus=1", "unknown option"),
            ("synthetic:12", "WIDTHxHEIGHT"),
            ("file:a.avi?depth", "synthetic"),
            ("-1", "file:VIDEO"),
        ] {
            let e = text.parse::<SourceSpec>().unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains(text), "{text}: {e}");
        }
    }

    #[test]
    fn synthetic_camera_delivers_at_its_clock() {
        let spec: SourceSpec = "synthetic:32x24?fps=10".parse().unwrap();
        let mut cam = Camera::open(&spec).unwrap();
        assert_eq!(cam.info().color_size, Some((32, 24)));
        let a = cam.grab().unwrap().unwrap();
        let b = cam.grab().unwrap().unwrap();
        assert_eq!((a.index, b.index), (0, 1));
        assert_eq!(b.media_time_ns, Some(100_000_000));
        assert!(cam.skip().unwrap());
        assert_eq!(cam.grab().unwrap().unwrap().index, 3);
    }

    #[test]
    fn rehearsed_failure_names_the_camera() {
        let spec: SourceSpec = "synthetic:8x8?fail_after=2".parse().unwrap();
        let mut cam = Camera::open(&spec).unwrap();
        assert!(cam.grab().unwrap().is_some());
        assert!(cam.grab().unwrap().is_some());
        let e = cam.grab().unwrap_err().to_string();
        assert!(e.contains("fail_after=2") && e.ends_with("(camera synthetic:8x8?fail_after=2)"));
    }

    #[test]
    fn missing_sources_name_themselves() {
        for text in [
            "file:/nonexistent/a.avi",
            "images:/nonexistent",
            "/dev/nonexistent9",
        ] {
            let spec: SourceSpec = text.parse().unwrap();
            let e = Camera::open(&spec).unwrap_err().to_string();
            assert!(e.contains(text), "{e}");
        }
    }
}
