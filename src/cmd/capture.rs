//! `pokenet capture …`: record takes from cameras, list the cameras there are, recover a take
//! that was not finished.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use pokenet_capture::{
    Camera, CameraState, ChunkCompression, ColorEncoding, LiveView, META_CALIBRATED,
    ObjectDescription, Overflow, RecordCamera, RecordOptions, RecordReport, RecordStatus, Recorder,
    RecoverOptions, RecoverReport, SessionMetadata, SourceSpec, TakeWriter, VideoBackends,
    WriterOptions, human_bytes, load_rig, map_to_rig, next_take_number, nominal_rig, partial_path,
    take_file_name, video_backends,
};
use serde::{Deserialize, Serialize};

use super::sim::{CompressionArg, EncodingArg};
use super::{print_json, print_text, table};

/// Recording from cameras.
#[derive(Debug, clap::Subcommand)]
pub enum Capture {
    /// List the cameras that open (V4L2 devices, depth cameras), their sizes and rates, and OpenCV's
    /// video backends.
    List(ListArgs),
    /// Record a take from one or more cameras until Ctrl-C (or `--duration`, or the end of file
    /// sources).
    Record(Box<RecordArgs>),
    /// Turn an unfinished or damaged take (a `.partial` file, a truncated copy) into a finished
    /// one with every intact frame.
    Recover(RecoverArgs),
}

/// Reads a rig file: `pokenet calib rig`'s `FileStorage` YAML (it starts with `%YAML:1.0`), else
/// the serde form of the rig.
pub(crate) fn read_rig(path: &Path) -> anyhow::Result<pokenet_geom::Rig> {
    let head =
        std::fs::read(path).with_context(|| format!("reading the rig file {}", path.display()))?;
    if head.starts_with(b"%YAML") {
        Ok(pokenet_calibration::load_rig(path)?)
    } else {
        Ok(load_rig(path)?)
    }
}

/// `NAME=SOURCE` → `(Some(NAME), SOURCE)`; a plain source has no name. A name is letters,
/// digits and `_`, before any `:`, `?` or `/` of the source (so `file:a=b.mp4` is a plain source).
fn split_camera_name(text: &str) -> (Option<&str>, &str) {
    match text.split_once('=') {
        Some((name, source))
            if !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') =>
        {
            (Some(name), source)
        }
        _ => (None, text),
    }
}

/// Maps named cameras onto a calibrated rig: camera `NAME` feeds the rig's colour stream `NAME`
/// (and its depth the depth stream of that device), whatever the order of the flags.
fn map_named_to_rig(
    rig: &pokenet_geom::Rig,
    infos: &[pokenet_capture::CameraInfo],
    names: &[Option<String>],
) -> anyhow::Result<Vec<pokenet_capture::CameraStreams>> {
    let colour: Vec<&str> = rig
        .cameras
        .iter()
        .filter(|c| c.kind == pokenet_geom::StreamKind::Color)
        .map(|c| c.name.as_str())
        .collect();
    // The order of the rig's colour streams, then the order-based mapping, then back.
    let mut order = Vec::new();
    for name in names.iter().flatten() {
        let Some(k) = colour.iter().position(|c| c == name) else {
            bail!(
                "camera {name:?} is not a colour stream of the rig {:?} (its colour streams: {})",
                rig.id,
                colour.join(", ")
            );
        };
        order.push(k);
    }
    let mut by_rig: Vec<usize> = (0..infos.len()).collect();
    by_rig.sort_by_key(|&i| order[i]);
    let sorted: Vec<_> = by_rig.iter().map(|&i| infos[i].clone()).collect();
    let mapped = map_to_rig(rig, &sorted)?;
    let mut out = vec![None; infos.len()];
    for (slot, streams) in by_rig.into_iter().zip(mapped) {
        out[slot] = Some(streams);
    }
    Ok(out.into_iter().flatten().collect())
}

/// Gives an uncalibrated rig's streams the cameras' names (`NAME`, `NAME_depth`).
fn rename_nominal(
    rig: &mut pokenet_geom::Rig,
    streams: &mut [pokenet_capture::CameraStreams],
    names: &[Option<String>],
) -> anyhow::Result<()> {
    let mut renames = BTreeMap::new();
    for (s, name) in streams.iter_mut().zip(names) {
        let Some(name) = name else { continue };
        if let Some(c) = &mut s.color {
            renames.insert(c.clone(), name.clone());
            *c = name.clone();
        }
        if let Some(d) = &mut s.depth {
            let new = if s.color.is_some() {
                format!("{name}_depth")
            } else {
                name.clone()
            };
            renames.insert(d.clone(), new.clone());
            *d = new;
        }
    }
    for cam in &mut rig.cameras {
        if let Some(new) = renames.get(&cam.name) {
            cam.name = new.clone();
        }
        if let Some(dev) = &mut cam.device_of
            && let Some(new) = renames.get(dev)
        {
            *dev = new.clone();
        }
    }
    rig.validate().context("naming the cameras")?;
    Ok(())
}

/// Options of `pokenet capture list`.
#[derive(Debug, clap::Args)]
pub struct ListArgs {
    /// Also try V4L2 indices up to this one that have no `/dev/videoN` node.
    #[arg(long, default_value_t = 9)]
    pub max_index: u32,
    /// Print the list as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet capture record`.
#[derive(Debug, clap::Args)]
#[allow(clippy::struct_excessive_bools)]
pub struct RecordArgs {
    /// A camera, repeated for each (camera 0 first, the rig's reference), optionally named
    /// `NAME=SOURCE` (`cam0=/dev/video0`: the stream name in the take, and with `--rig` the rig
    /// stream it feeds; name all or none). The source: a V4L2 index `0` or
    /// path `/dev/video2`, `file:VIDEO`, `images:FOLDER` (16-bit PNGs are depth), `openni2:0`
    /// (colour + depth), `synthetic:WxH[?depth]`. Options after `?`, `&`-separated:
    /// `size=WxH`, `fps=F`, `fourcc=MJPG` (devices); `stall_after=N&stall_ms=M` and
    /// `fail_after=N` rehearse a stalling or unplugged camera. E.g.
    /// `0?size=1280x720&fps=30&fourcc=MJPG`.
    #[arg(long = "camera", short = 'c', required = true, value_name = "SOURCE")]
    pub cameras: Vec<String>,
    /// The take to write. Default: `OBJECT_takeNNN.mcap` in `--out-dir`.
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// The folder takes are written to (and numbered in).
    #[arg(long, default_value = ".", conflicts_with = "out")]
    pub out_dir: PathBuf,
    /// Replace an existing take of the same name.
    #[arg(long)]
    pub overwrite: bool,
    /// The object's description (`OBJECT.object.yaml`): fills object id, category and instance,
    /// is attached to the take, and its markers are looked for while recording.
    #[arg(long)]
    pub object: Option<PathBuf>,
    /// A YAML file with session fields (`object_id`, `category`, `instance`, `operator`, `take`,
    /// `extra`); flags override it.
    #[arg(long)]
    pub session: Option<PathBuf>,
    /// The object's identifier.
    #[arg(long)]
    pub object_id: Option<String>,
    /// The object's category.
    #[arg(long)]
    pub category: Option<String>,
    /// The object's instance.
    #[arg(long)]
    pub instance: Option<String>,
    /// Who performs the take (default: the session file's, else `$USER`).
    #[arg(long)]
    pub operator: Option<String>,
    /// The take number (default: the next free number of the object in the output folder).
    #[arg(long)]
    pub take: Option<u32>,
    /// A calibrated rig: the file `pokenet calib rig` writes (OpenCV `FileStorage` YAML), or the
    /// serde form of `pokenet_geom::Rig` (JSON or YAML). Without one the take gets a nominal rig
    /// and `calibrated=false`.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Read file, folder and pattern sources as fast as the writer takes them, losing nothing
    /// (default: at their frame rate, like live cameras).
    #[arg(long)]
    pub fast: bool,
    /// How colour frames are stored.
    #[arg(long, value_enum, default_value = "rgb8")]
    pub color_encoding: EncodingArg,
    /// Chunk compression.
    #[arg(long, value_enum, default_value = "zstd")]
    pub compression: CompressionArg,
    /// Frames each camera may have waiting for the writer (default: one second's worth).
    #[arg(long, default_value_t = 0)]
    pub queue_frames: usize,
    /// Seconds between flushes to disk: the most a crash can lose.
    #[arg(long, default_value_t = 1.0)]
    pub flush_interval: f64,
    /// Do not wait for the disk at each flush (a crash still loses at most a flush interval; a
    /// power cut may lose more).
    #[arg(long)]
    pub no_sync: bool,
    /// Serve a live view for Foxglove on this port (0: any free port).
    #[arg(long, value_name = "PORT")]
    pub live: Option<u16>,
    /// The address the live view listens on.
    #[arg(long, default_value = "127.0.0.1", requires = "live")]
    pub live_host: String,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
    /// Rehearse a slow disk: the writer waits this long before each frame.
    #[arg(long, hide = true, default_value_t = 0)]
    pub rehearse_slow_disk_ms: u64,
}

/// Options of `pokenet capture recover`.
#[derive(Debug, clap::Args)]
pub struct RecoverArgs {
    /// The damaged or unfinished take.
    pub input: PathBuf,
    /// The finished take to write (default: the input without `.partial`).
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Replace the output if it exists.
    #[arg(long)]
    pub overwrite: bool,
    /// Chunk compression of the output.
    #[arg(long, value_enum, default_value = "zstd")]
    pub compression: CompressionArg,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Runs `pokenet capture …`.
pub fn run(capture: &Capture) -> anyhow::Result<ExitCode> {
    match capture {
        Capture::List(args) => list(args),
        Capture::Record(args) => record(args),
        Capture::Recover(args) => recover(args),
    }
}

fn compression(arg: CompressionArg) -> ChunkCompression {
    match arg {
        CompressionArg::Zstd => ChunkCompression::Zstd { level: 1 },
        CompressionArg::Lz4 => ChunkCompression::Lz4,
        CompressionArg::None => ChunkCompression::None,
    }
}

fn encoding(arg: EncodingArg) -> ColorEncoding {
    match arg {
        EncodingArg::Rgb8 => ColorEncoding::Rgb8,
        EncodingArg::Mono8 => ColorEncoding::Mono8,
        EncodingArg::Png => ColorEncoding::Png,
    }
}

/// Quiets OpenCV's own console warnings (a probe of a missing device prints several) unless
/// `-v` was given; errors reach the user through this program's messages.
fn quiet_opencv() {
    pokenet_capture::quiet_opencv_log(!log::log_enabled!(log::Level::Info));
}

// ---------------------------------------------------------------------------------------------
// list

#[derive(Debug, Serialize)]
struct ListedCamera {
    source: String,
    opened: bool,
    backend: Option<String>,
    fourcc: Option<String>,
    size: Option<(u32, u32)>,
    fps: Option<f64>,
    modes: Vec<String>,
    error: Option<String>,
}

#[derive(Debug, Serialize)]
struct ListReport {
    backends: VideoBackends,
    cameras: Vec<ListedCamera>,
}

fn video_nodes() -> Vec<PathBuf> {
    let mut nodes: Vec<(u32, PathBuf)> = std::fs::read_dir("/dev")
        .map(|d| {
            d.filter_map(Result::ok)
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    let n = name.strip_prefix("video")?.parse::<u32>().ok()?;
                    Some((n, e.path()))
                })
                .collect()
        })
        .unwrap_or_default();
    nodes.sort();
    nodes.into_iter().map(|(_, p)| p).collect()
}

const PROBE_SIZES: [(u32, u32); 8] = [
    (320, 240),
    (640, 480),
    (848, 480),
    (960, 540),
    (1280, 720),
    (1920, 1080),
    (2560, 1440),
    (3840, 2160),
];

fn probe(source: &str) -> ListedCamera {
    let spec: SourceSpec = match source.parse() {
        Ok(s) => s,
        Err(e) => {
            return ListedCamera {
                source: source.to_owned(),
                opened: false,
                backend: None,
                fourcc: None,
                size: None,
                fps: None,
                modes: Vec::new(),
                error: Some(e.to_string()),
            };
        }
    };
    match Camera::open(&spec) {
        Ok(mut cam) => {
            let info = cam.info().clone();
            let modes = cam
                .probe_modes(&PROBE_SIZES)
                .iter()
                .map(|m| match m.fps {
                    Some(f) => format!("{}x{}@{f:.0}", m.width, m.height),
                    None => format!("{}x{}", m.width, m.height),
                })
                .collect();
            ListedCamera {
                source: source.to_owned(),
                opened: true,
                backend: Some(info.backend),
                fourcc: info.fourcc,
                size: info.color_size.or(info.depth_size),
                fps: info.fps,
                modes,
                error: None,
            }
        }
        Err(e) => ListedCamera {
            source: source.to_owned(),
            opened: false,
            backend: None,
            fourcc: None,
            size: None,
            fps: None,
            modes: Vec::new(),
            error: Some(e.to_string()),
        },
    }
}

fn list(args: &ListArgs) -> anyhow::Result<ExitCode> {
    quiet_opencv();
    let backends = video_backends()?;
    let nodes = video_nodes();
    let mut cameras: Vec<ListedCamera> = nodes
        .iter()
        .map(|p| probe(&p.display().to_string()))
        .collect();
    for i in 0..=args.max_index {
        if !nodes
            .iter()
            .any(|p| *p == Path::new(&format!("/dev/video{i}")))
        {
            let c = probe(&i.to_string());
            if c.opened {
                cameras.push(c);
            }
        }
    }
    if backends.openni2 {
        cameras.push(probe("openni2:0"));
    }
    let report = ListReport { backends, cameras };
    if args.json {
        print_json(&report)?;
        return Ok(ExitCode::SUCCESS);
    }
    let b = &report.backends;
    let mut s = format!(
        "OpenCV video backends: cameras {}; files {}; writers {}\n",
        b.camera.join(", "),
        b.stream.join(", "),
        b.writer.join(", ")
    );
    s.push_str(if b.openni2 {
        "OpenNI2: built in (depth cameras as openni2:INDEX)\n"
    } else {
        "OpenNI2: not built into this OpenCV, so depth cameras (openni2:INDEX) cannot be opened\n"
    });
    let opened: Vec<&ListedCamera> = report.cameras.iter().filter(|c| c.opened).collect();
    if opened.is_empty() {
        if nodes.is_empty() {
            s.push_str(&format!(
                "No cameras: there is no /dev/video* device, and V4L2 indices 0-{} do not open.\n",
                args.max_index
            ));
        } else {
            s.push_str("No camera opens:\n");
        }
    }
    let rows: Vec<Vec<String>> = report
        .cameras
        .iter()
        .map(|c| {
            vec![
                c.source.clone(),
                if c.opened { "yes" } else { "no" }.into(),
                c.backend.clone().unwrap_or_else(|| "-".into()),
                c.fourcc.clone().unwrap_or_else(|| "-".into()),
                c.size.map_or("-".into(), |(w, h)| format!("{w}x{h}")),
                c.fps.map_or("-".into(), |f| format!("{f:.1}")),
                if c.opened {
                    c.modes.join(" ")
                } else {
                    c.error.clone().unwrap_or_default()
                },
            ]
        })
        .collect();
    if !rows.is_empty() {
        s.push_str(&table(
            &[
                "SOURCE",
                "OPENS",
                "BACKEND",
                "FORMAT",
                "SIZE",
                "FPS",
                "MODES / ERROR",
            ],
            rows,
            &[5],
        ));
    }
    print_text(&s)?;
    Ok(ExitCode::SUCCESS)
}

// ---------------------------------------------------------------------------------------------
// record

/// The session file (`--session`): every field optional; flags override it.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionFile {
    object_id: Option<String>,
    category: Option<String>,
    instance: Option<String>,
    operator: Option<String>,
    take: Option<u32>,
    #[serde(default)]
    extra: BTreeMap<String, String>,
}

#[derive(Debug, Serialize)]
struct RecordJson<'a> {
    take: &'a Path,
    session: &'a SessionMetadata,
    calibrated: bool,
    live_url: Option<String>,
    report: &'a RecordReport,
}

fn epoch_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// Builds the session metadata from the flags, the session file and the object description.
fn session_fields(
    args: &RecordArgs,
    object: Option<&ObjectDescription>,
) -> anyhow::Result<(SessionFile, String, String, String)> {
    let file = match &args.session {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading session file {}", p.display()))?;
            serde_yaml_ng::from_str::<SessionFile>(&text)
                .with_context(|| format!("parsing session file {}", p.display()))?
        }
        None => SessionFile::default(),
    };
    let pick = |flag: &Option<String>,
                from_file: &Option<String>,
                from_object: Option<&String>,
                what: &str|
     -> anyhow::Result<String> {
        let value = flag
            .clone()
            .or_else(|| from_file.clone())
            .or_else(|| from_object.cloned());
        if let (Some(v), Some(o)) = (&value, from_object)
            && v != o
        {
            bail!(
                "the {what} {v:?} is not the object description's {o:?} (in {})",
                args.object.as_deref().unwrap_or(Path::new("")).display()
            );
        }
        value.with_context(|| {
            format!(
                "the take needs its {what}: give --object OBJECT.object.yaml, a --session file \
                 or --{}",
                what.replace(' ', "-")
            )
        })
    };
    let object_id = pick(
        &args.object_id,
        &file.object_id,
        object.map(|o| &o.object_id),
        "object id",
    )?;
    let category = pick(
        &args.category,
        &file.category,
        object.map(|o| &o.category),
        "category",
    )?;
    let instance = pick(
        &args.instance,
        &file.instance,
        object.map(|o| &o.instance),
        "instance",
    )?;
    Ok((file, object_id, category, instance))
}

fn check_output(path: &Path, overwrite: bool) -> anyhow::Result<()> {
    let partial = partial_path(path);
    if partial.exists() {
        bail!(
            "an earlier recording was not finished: {} exists; recover it with `pokenet capture \
             recover {}` or delete it",
            partial.display(),
            partial.display()
        );
    }
    if path.exists() && !overwrite {
        bail!(
            "{} exists; choose another take number or give --overwrite",
            path.display()
        );
    }
    Ok(())
}

#[allow(clippy::too_many_lines)]
fn record(args: &RecordArgs) -> anyhow::Result<ExitCode> {
    quiet_opencv();
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be a positive number of seconds, not {d}");
    }
    if !(args.flush_interval.is_finite() && args.flush_interval > 0.0) {
        bail!("--flush-interval must be a positive number of seconds");
    }
    let object = args
        .object
        .as_ref()
        .map(|p| ObjectDescription::load(p).with_context(|| format!("loading {}", p.display())))
        .transpose()?;
    let (file, object_id, category, instance) = session_fields(args, object.as_ref())?;

    // Cameras first: a camera that does not open must fail before any file is made.
    let mut cameras = Vec::new();
    let mut names: Vec<Option<String>> = Vec::new();
    for text in &args.cameras {
        let (name, source) = split_camera_name(text);
        let spec: SourceSpec = source.parse()?;
        let camera = Camera::open(&spec)?;
        cameras.push(camera);
        names.push(name.map(str::to_owned));
    }
    let named = names.iter().filter(|n| n.is_some()).count();
    if named != 0 && named != names.len() {
        bail!("name every camera (--camera cam0=SOURCE --camera cam1=SOURCE) or none");
    }
    for (i, name) in names.iter().enumerate() {
        if let Some(name) = name
            && names[..i].iter().flatten().any(|n| n == name)
        {
            bail!("camera name {name:?} is given twice");
        }
    }
    let infos: Vec<_> = cameras.iter().map(|c| c.info().clone()).collect();
    let (rig, streams, calibrated) = match &args.rig {
        Some(p) => {
            let rig = read_rig(p)?;
            let streams = if named == 0 {
                map_to_rig(&rig, &infos).map_err(anyhow::Error::from)
            } else {
                map_named_to_rig(&rig, &infos, &names)
            }
            .with_context(|| format!("matching the cameras to the rig {}", p.display()))?;
            (rig, streams, true)
        }
        None => {
            let (mut rig, mut streams) = nominal_rig(&infos)?;
            if named != 0 {
                rename_nominal(&mut rig, &mut streams, &names)?;
            }
            (rig, streams, false)
        }
    };

    // Where the take goes, and its number.
    let dir = match &args.out {
        Some(p) => p
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_owned(),
        None => args.out_dir.clone(),
    };
    let take = match args.take.or(file.take) {
        Some(t) => t,
        None => next_take_number(&dir, &object_id)?,
    };
    let out = args.out.clone().unwrap_or_else(|| {
        let name = take_file_name(&object_id, take);
        if dir == Path::new(".") {
            PathBuf::from(name)
        } else {
            dir.join(name)
        }
    });
    std::fs::create_dir_all(&dir).with_context(|| format!("creating folder {}", dir.display()))?;
    check_output(&out, args.overwrite)?;

    let mut session = SessionMetadata::new(object_id, category, instance, take, rig.id.clone());
    session.operator = args
        .operator
        .clone()
        .or(file.operator.clone())
        .or_else(|| std::env::var("USER").ok())
        .unwrap_or_else(|| "unknown".into());
    session.extra = file.extra.clone();
    session
        .extra
        .insert(META_CALIBRATED.to_owned(), calibrated.to_string());
    for (info, s) in infos.iter().zip(&streams) {
        for name in s.color.iter().chain(&s.depth) {
            session
                .extra
                .insert(format!("capture.{name}.source"), info.source.clone());
            session
                .extra
                .insert(format!("capture.{name}.backend"), info.backend.clone());
        }
    }
    let attach_name = args
        .object
        .as_ref()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned());
    if let Some(name) = &attach_name {
        session.marker_layout.clone_from(name);
    }
    let writer_options = WriterOptions {
        compression: compression(args.compression),
        color_encoding: encoding(args.color_encoding),
        ..WriterOptions::default()
    };
    let start_ns = epoch_ns();
    let mut writer = TakeWriter::create(&out, &writer_options, &session, &rig)
        .with_context(|| format!("starting the take {}", out.display()))?;
    if let (Some(path), Some(name)) = (&args.object, &attach_name) {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        writer.attach(name, "application/yaml", &bytes, start_ns)?;
    }
    let live = args
        .live
        .map(|port| LiveView::start(&args.live_host, port).map(Arc::new))
        .transpose()?;
    let options = RecordOptions {
        flush_interval: Duration::from_secs_f64(args.flush_interval),
        sync: !args.no_sync,
        queue_frames: args.queue_frames,
        overflow: if args.fast {
            Overflow::Block
        } else {
            Overflow::DropNewest
        },
        pace: !args.fast,
        max_duration: args.duration.map(Duration::from_secs_f64),
        writer_delay: Duration::from_millis(args.rehearse_slow_disk_ms),
        ..RecordOptions::default()
    };
    let record_cameras = cameras
        .into_iter()
        .zip(&streams)
        .map(|(camera, s)| RecordCamera {
            camera,
            color_stream: s.color.clone(),
            depth_stream: s.depth.clone(),
        })
        .collect();

    // Ctrl-C, `kill` and a closed terminal stop the take cleanly; a second Ctrl-C exits at once
    // (the `.partial` file stays readable). A file size limit (`ulimit -f`) makes writes fail
    // instead of killing the process.
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [
        signal_hook::consts::SIGINT,
        signal_hook::consts::SIGTERM,
        signal_hook::consts::SIGHUP,
    ] {
        signal_hook::flag::register_conditional_shutdown(sig, 130, Arc::clone(&stop))
            .context("installing the signal handlers")?;
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .context("installing the signal handlers")?;
    }
    signal_hook::flag::register(
        signal_hook::consts::SIGXFSZ,
        Arc::new(AtomicBool::new(false)),
    )
    .context("installing the signal handlers")?;

    let recorder = Recorder::start(
        writer,
        record_cameras,
        &options,
        object.as_ref(),
        live.clone(),
    )?;
    let partial = partial_path(&out);
    eprintln!(
        "recording {} ({} stream{}{}); Ctrl-C stops",
        partial.display(),
        rig.cameras.len(),
        if rig.cameras.len() == 1 { "" } else { "s" },
        if calibrated { "" } else { ", uncalibrated rig" }
    );
    if let Some(l) = &live {
        eprintln!("live view: {} (open it in Foxglove)", l.url());
    }
    let view = StatusView::new(rig.cameras.len(), args.json);
    let mut stopping_since: Option<Instant> = None;
    loop {
        if stop.load(Ordering::SeqCst) && stopping_since.is_none() {
            stopping_since = Some(Instant::now());
            recorder.stop();
            view.println("stopping: writing what is queued (Ctrl-C again to abort)");
        }
        let status = recorder.status();
        view.update(&status);
        if status.done {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    view.finish();
    let result = recorder.finish();
    let live_url = live.as_ref().map(|l| l.url());
    drop(live);
    let report = match result {
        Ok(r) => r,
        Err(e) => {
            if matches!(e, pokenet_capture::CaptureError::Recording { .. }) {
                eprintln!(
                    "to finish the take with what was written: pokenet capture recover {} --out {}",
                    partial.display(),
                    out.display()
                );
            }
            return Err(e.into());
        }
    };
    if args.json {
        print_json(&RecordJson {
            take: &out,
            session: &session,
            calibrated,
            live_url,
            report: &report,
        })?;
    } else {
        print_text(&summary_text(&report, object.is_some()))?;
    }
    if report.camera_failures > 0 {
        eprintln!(
            "warning: {} camera{} failed during the take; it was finished without {}",
            report.camera_failures,
            if report.camera_failures == 1 { "" } else { "s" },
            if report.camera_failures == 1 {
                "it"
            } else {
                "them"
            }
        );
        return Ok(ExitCode::from(2));
    }
    Ok(ExitCode::SUCCESS)
}

fn state_text(state: &CameraState) -> String {
    match state {
        CameraState::Running => "running".into(),
        CameraState::Stopped => "stopped".into(),
        CameraState::Ended => "end of source".into(),
        CameraState::Failed(reason) => format!("FAILED: {reason}"),
        CameraState::Abandoned => "did not stop (abandoned)".into(),
    }
}

fn summary_text(report: &RecordReport, markers: bool) -> String {
    let w = &report.written;
    let mut s = format!(
        "take {} ({}, {:.1} s)\n",
        w.path.display(),
        human_bytes(w.bytes),
        w.duration_s
    );
    let rows = report
        .streams
        .iter()
        .map(|r| {
            vec![
                r.name.clone(),
                r.source.clone(),
                r.backend.clone(),
                r.frames.to_string(),
                format!("{:.1}", r.fps),
                r.dropped_queue.to_string(),
                r.dropped_source.to_string(),
                state_text(&r.state),
            ]
        })
        .collect();
    s.push_str(&table(
        &[
            "STREAM",
            "SOURCE",
            "BACKEND",
            "FRAMES",
            "FPS",
            "DROPPED_QUEUE",
            "DROPPED_SOURCE",
            "END",
        ],
        rows,
        &[3, 4, 5, 6],
    ));
    if markers {
        for r in report.streams.iter().filter(|r| r.detections > 0) {
            let seen: Vec<String> = r
                .link_sightings
                .iter()
                .map(|(link, n)| {
                    #[allow(clippy::cast_precision_loss)]
                    let pct = *n as f64 * 100.0 / r.detections as f64;
                    format!("{link} {pct:.0}%")
                })
                .collect();
            s.push_str(&format!(
                "markers seen by {} ({} checks): {}\n",
                r.name,
                r.detections,
                seen.join(", ")
            ));
        }
    }
    if let Some(cpu) = report.writer_cpu_s {
        s.push_str(&format!(
            "writer: {cpu:.3} CPU s ({:.1}% of a core), {} flushes\n",
            cpu * 100.0 / report.wall_s.max(1e-9),
            report.flushes
        ));
    }
    s
}

/// The live status lines on standard error: one per stream, one for warnings. On a terminal
/// they are redrawn in place; otherwise only changes of warnings are printed, one per line.
struct StatusView {
    multi: MultiProgress,
    header: ProgressBar,
    lines: Vec<ProgressBar>,
    warning: ProgressBar,
    interactive: bool,
    last_warnings: std::cell::RefCell<Vec<String>>,
}

impl StatusView {
    fn new(streams: usize, json: bool) -> Self {
        let interactive = !json && std::io::stderr().is_terminal();
        let multi = MultiProgress::with_draw_target(if interactive {
            ProgressDrawTarget::stderr_with_hz(2)
        } else {
            ProgressDrawTarget::hidden()
        });
        let style = ProgressStyle::with_template("{msg}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner());
        let line = || {
            let b = multi.add(ProgressBar::new_spinner());
            b.set_style(style.clone());
            b
        };
        let header = line();
        let lines = (0..streams).map(|_| line()).collect();
        let warning = line();
        Self {
            multi,
            header,
            lines,
            warning,
            interactive,
            last_warnings: std::cell::RefCell::new(Vec::new()),
        }
    }

    fn println(&self, text: &str) {
        if self.interactive {
            let _ = self.multi.println(text);
        } else {
            eprintln!("{text}");
        }
    }

    fn update(&self, status: &RecordStatus) {
        // Warnings that change are always printed as lines (logs keep them).
        let mut last = self.last_warnings.borrow_mut();
        let keys: Vec<String> = status.warnings.iter().map(|w| warning_key(w)).collect();
        for (w, k) in status.warnings.iter().zip(&keys) {
            if !last.contains(k) && !self.interactive {
                eprintln!("warning: {w}");
            }
        }
        if !self.interactive {
            for k in last.iter() {
                if !keys.contains(k) && !status.done {
                    eprintln!("resolved: {k}");
                }
            }
        }
        *last = keys;
        if !self.interactive {
            return;
        }
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (m, sec) = ((status.elapsed_s / 60.0) as u64, status.elapsed_s % 60.0);
        self.header.set_message(format!(
            "● REC {m:02}:{sec:04.1}  {}  {}  {} frames",
            status.partial.display(),
            human_bytes(status.bytes_written),
            status.frames_written
        ));
        for (bar, s) in self.lines.iter().zip(&status.streams) {
            let markers = s.markers.as_ref().map_or(String::new(), |m| {
                let parts: Vec<String> = m.iter().map(|(l, n)| format!("{l} {n}")).collect();
                format!("  markers {}", parts.join(" "))
            });
            let state = match &s.state {
                CameraState::Running => String::new(),
                other => format!("  [{}]", state_text(other)),
            };
            bar.set_message(format!(
                "  {:<12} {:>5.1} fps  {:>6} frames  dropped {} queue / {} source  queued {}{markers}{state}",
                s.name, s.fps, s.written, s.dropped_queue, s.dropped_source, s.queued
            ));
        }
        self.warning.set_message(if status.warnings.is_empty() {
            String::new()
        } else {
            format!("  ⚠ {}", status.warnings.join("; "))
        });
    }

    fn finish(&self) {
        for b in std::iter::once(&self.header)
            .chain(&self.lines)
            .chain(std::iter::once(&self.warning))
        {
            b.finish_and_clear();
        }
    }
}

/// A warning without its changing figures (`for 1.4 s`), to tell a new warning from an old one.
fn warning_key(w: &str) -> String {
    match w.find(" for ") {
        Some(i) => w[..i].to_owned(),
        None => w.to_owned(),
    }
}

// ---------------------------------------------------------------------------------------------
// recover

fn recover(args: &RecoverArgs) -> anyhow::Result<ExitCode> {
    let out = match &args.out {
        Some(o) => o.clone(),
        None => {
            let name = args
                .input
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            match name.strip_suffix(pokenet_capture::PARTIAL_SUFFIX) {
                Some(stem) if !stem.is_empty() => args.input.with_file_name(stem),
                _ => bail!(
                    "give --out: the output cannot be named after {} (it has no .partial suffix)",
                    args.input.display()
                ),
            }
        }
    };
    if out.exists() && !args.overwrite {
        bail!("{} exists; give --overwrite to replace it", out.display());
    }
    let options = RecoverOptions {
        compression: compression(args.compression),
        ..RecoverOptions::default()
    };
    let report = pokenet_capture::recover(&args.input, &out, &options)
        .with_context(|| format!("recovering {}", args.input.display()))?;
    if args.json {
        print_json(&report)?;
    } else {
        print_text(&recover_text(&report))?;
    }
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    Ok(ExitCode::SUCCESS)
}

fn recover_text(r: &RecoverReport) -> String {
    let mut s = format!(
        "recovered {} ({}) from {} ({}): {}\n",
        r.output.display(),
        human_bytes(r.output_bytes),
        r.input.display(),
        human_bytes(r.input_bytes),
        r.end
    );
    let rows = r
        .streams
        .iter()
        .map(|st| {
            #[allow(clippy::cast_precision_loss)]
            let dur = match (st.first_ns, st.last_ns) {
                (Some(a), Some(b)) => format!("{:.2}", (b - a) as f64 * 1e-9),
                _ => "-".into(),
            };
            vec![
                st.name.clone(),
                st.kind.clone(),
                st.frames.to_string(),
                st.salvaged.to_string(),
                dur,
            ]
        })
        .collect();
    s.push_str(&table(
        &["STREAM", "KIND", "FRAMES", "SALVAGED", "SECONDS"],
        rows,
        &[2, 3, 4],
    ));
    s.push_str(&format!(
        "{} messages copied; {} chunks intact, {} skipped (bad CRC); {} unusable\n",
        r.messages,
        r.chunks_read,
        r.chunks_skipped,
        human_bytes(r.unusable_bytes)
    ));
    if r.cut_chunk_bytes > 0 {
        s.push_str(&format!(
            "last chunk cut short ({} present): {} messages salvaged, {} rejected\n",
            human_bytes(r.cut_chunk_bytes),
            r.salvaged_messages,
            r.rejected_messages
        ));
    }
    s
}
