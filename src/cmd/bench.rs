//! `pokenet bench …`: benchmarks that print a table of what they measured.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use pokenet_capture::{ChunkCompression, ColorEncoding};
use pokenet_sim::{Category, FrameSink, SimConfig, StageTiming, simulate, simulate_into};
use serde::Serialize;

use super::{print_json, print_text, table};
use crate::progress;

/// Benchmarks.
#[derive(Debug, clap::Subcommand)]
pub enum Bench {
    /// Virtual-lab throughput at the default rig resolution (2 colour images + depth).
    Sim(SimArgs),
    /// Recording throughput: 2 colour 1280x720 + 1 depth 640x480 synthetic cameras into a take,
    /// per compression and colour encoding, and the writer thread's CPU time.
    Capture(CaptureArgs),
    /// Annotation throughput (tracking and joint fitting) on a virtual-lab take at 30 fps, next to
    /// raw marker detection on the same frames.
    Annotate(AnnotateArgs),
    /// Corpus packing throughput: clips per second (T = 12, N = 4096) from a virtual-lab take at
    /// 30 fps, on one thread and on all, and where the time goes.
    Corpus(super::corpus::BenchArgs),
    /// PokeNet training step time, peak memory and inference latency per clip, for the small
    /// and the official configuration (T = 12, N = 4096, batch 8).
    Model(super::bench_model::ModelArgs),
}

/// Options of `pokenet bench annotate`.
#[derive(Debug, clap::Args)]
pub struct AnnotateArgs {
    /// Category of the object filmed.
    #[arg(long, default_value = "microwave")]
    pub category: String,
    /// Seconds of demonstration.
    #[arg(long, default_value_t = 4.0)]
    pub seconds: f64,
    /// Seed (rig seed 2, as the demo's).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Runs of each, taken in turn (detection, annotation, detection, ...); the table gives
    /// the medians, so a moment of load on a shared machine does not decide it.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    pub repeat: u32,
    /// Print the figures as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet bench capture`.
#[derive(Debug, clap::Args)]
pub struct CaptureArgs {
    /// Seconds per run.
    #[arg(long, default_value_t = 4.0)]
    pub seconds: f64,
    /// Where the takes are written (the disk recordings will go to; default: a temporary
    /// folder). Each take is deleted after its run.
    #[arg(long)]
    pub dir: Option<std::path::PathBuf>,
    /// Colour size.
    #[arg(long, default_value = "1280x720")]
    pub color_size: String,
    /// Depth size.
    #[arg(long, default_value = "640x480")]
    pub depth_size: String,
    /// Do not wait for the disk at each flush (as `capture record --no-sync`).
    #[arg(long)]
    pub no_sync: bool,
    /// Print the figures as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet bench sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Category of the object filmed.
    #[arg(long, default_value = "dishwasher")]
    pub category: String,
    /// Seconds of demonstration per run.
    #[arg(long, default_value_t = 4.0)]
    pub seconds: f64,
    /// Seed.
    #[arg(long, default_value_t = 3)]
    pub seed: u64,
    /// Skip the runs that write recordings.
    #[arg(long)]
    pub no_write: bool,
    /// Print the figures as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// The goal the issue sets: faster than real time, at least this many frame sets per second.
const GOAL_SETS_PER_S: f64 = 30.0;

#[derive(Debug, Serialize)]
struct Run {
    name: String,
    frame_sets: u64,
    wall_s: f64,
    frame_sets_per_s: f64,
    real_time_factor: f64,
    bytes_per_frame_set: Option<f64>,
    write_mb_per_s: Option<f64>,
    timing: StageTiming,
}

#[derive(Debug, Serialize)]
struct Report {
    cpus: usize,
    color_size: [u32; 2],
    depth_size: [u32; 2],
    fps: f64,
    goal_frame_sets_per_s: f64,
    runs: Vec<Run>,
}

/// Runs a benchmark.
pub fn run(bench: &Bench) -> anyhow::Result<ExitCode> {
    match bench {
        Bench::Sim(args) => sim(args),
        Bench::Capture(args) => capture(args),
        Bench::Annotate(args) => annotate(args),
        Bench::Corpus(args) => super::corpus::bench(args),
        Bench::Model(args) => super::bench_model::run(args),
    }
}

/// The median of some figures (the upper one of an even count's middle two).
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

#[derive(Debug, Serialize)]
struct AnnotateBench {
    frame_sets: usize,
    cameras: usize,
    /// Runs of each; the rates are their medians, the ratio the median of the run pairs'.
    runs: u32,
    detect_sets_per_s: f64,
    annotate_sets_per_s: f64,
    ratio_to_detection: f64,
    real_time_factor_at_30fps: f64,
}

fn annotate(args: &AnnotateArgs) -> anyhow::Result<ExitCode> {
    let category: Category = args.category.parse().map_err(anyhow::Error::msg)?;
    let dir = tempfile::tempdir().context("creating a temporary folder")?;
    let mut config = SimConfig::object(category, args.seed);
    config.rig_seed = Some(2);
    config.capture.max_duration_s = args.seconds;
    config.capture.writer.color_encoding = ColorEncoding::Mono8;
    let recording = dir.path().join("bench.mcap");
    let bar = progress::bar(0, "bench annotate: simulate", "frame sets", args.json);
    let report = simulate(&config, &recording, &|p| {
        bar.set_length(p.total);
        bar.set_position(p.done);
    })?;
    bar.finish_and_clear();
    let take = pokenet_capture::Take::open(&report.recording)?;
    let rig = take.rig().clone();
    let object_file = std::fs::read_dir(dir.path())?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.to_string_lossy().ends_with(".object.yaml"))
        .context("the take's object description")?;
    let object = pokenet_capture::ObjectDescription::load(&object_file)?;
    let mut detect_s = Vec::new();
    let mut annotate_s = Vec::new();
    let mut sets = 0;
    let bar = progress::bar(
        u64::from(args.repeat),
        "bench annotate: detect, annotate",
        "runs",
        args.json,
    );
    for _ in 0..args.repeat {
        // Opened afresh for each run, as `annotate_take` opens it: a take plans its frame sets
        // from a scan of the whole file once, and both runs pay for that scan.
        let start = Instant::now();
        let take = pokenet_capture::Take::open(&report.recording)?;
        sets = pokenet_annotate::detect_only(&take, &rig, &object)?;
        detect_s.push(start.elapsed().as_secs_f64());
        let start = Instant::now();
        let labelled = pokenet_annotate::annotate_take(
            &report.recording,
            None,
            &rig,
            &object_file,
            &object,
            &pokenet_annotate::AnnotateOptions::default(),
            &|_, _| {},
        );
        annotate_s.push(start.elapsed().as_secs_f64());
        labelled.context("annotating the benchmark take")?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    // The ratio of each run pair taken back to back, then their median: the load on a shared
    // machine drifts less within a pair than across the runs.
    let mut ratios: Vec<f64> = detect_s
        .iter()
        .zip(&annotate_s)
        .map(|(d, a)| d / a)
        .collect();
    let ratio_to_detection = median(&mut ratios);
    let (detect_s, annotate_s) = (median(&mut detect_s), median(&mut annotate_s));
    let cameras = rig
        .cameras
        .iter()
        .filter(|c| c.kind == pokenet_geom::StreamKind::Color)
        .count();
    let b = AnnotateBench {
        frame_sets: sets,
        cameras,
        runs: args.repeat,
        detect_sets_per_s: sets as f64 / detect_s,
        annotate_sets_per_s: sets as f64 / annotate_s,
        ratio_to_detection,
        real_time_factor_at_30fps: sets as f64 / annotate_s / 30.0,
    };
    if args.json {
        print_json(&b)?;
        return Ok(ExitCode::SUCCESS);
    }
    let mut text = format!(
        "annotation, {} CPUs, {} frame sets of {cameras} × {}×{} mono8 at 30 fps ({category}), \
         median of {} runs each\n",
        std::thread::available_parallelism().map_or(1, usize::from),
        b.frame_sets,
        config.rig.color_size[0],
        config.rig.color_size[1],
        b.runs
    );
    text += &table(
        &["RUN", "SETS/S", "VS_DETECTION", "REAL_TIME_X", "GOAL"],
        vec![
            vec![
                "detectMarkers only (decode + detect)".into(),
                format!("{:.1}", b.detect_sets_per_s),
                "1.00".into(),
                format!("{:.2}", b.detect_sets_per_s / 30.0),
                String::new(),
            ],
            vec![
                "annotate take (tracking + fit + labels)".into(),
                format!("{:.1}", b.annotate_sets_per_s),
                format!("{:.2}", b.ratio_to_detection),
                format!("{:.2}", b.real_time_factor_at_30fps),
                if b.ratio_to_detection >= 0.9 && b.real_time_factor_at_30fps >= 2.0 {
                    "yes".into()
                } else {
                    "no".into()
                },
            ],
        ],
        &[1, 2, 3],
    );
    text += "GOAL: at least 0.9x raw detection and 2x real time for 2 cameras at 30 fps.\n";
    print_text(&text)?;
    Ok(ExitCode::SUCCESS)
}

fn sim(args: &SimArgs) -> anyhow::Result<ExitCode> {
    let category: Category = args.category.parse().map_err(anyhow::Error::msg)?;
    let dir = tempfile::tempdir().context("creating a temporary folder")?;
    let mut base = SimConfig::object(category, args.seed);
    base.capture.max_duration_s = args.seconds;
    let mut variants: Vec<(String, FrameSink, ColorEncoding, ChunkCompression)> = vec![(
        "simulate only (no file)".into(),
        FrameSink::Discard,
        ColorEncoding::Rgb8,
        ChunkCompression::None,
    )];
    if !args.no_write {
        for (name, enc, comp) in [
            (
                "rgb8 + zstd-1 (default)",
                ColorEncoding::Rgb8,
                ChunkCompression::Zstd { level: 1 },
            ),
            ("rgb8 + lz4", ColorEncoding::Rgb8, ChunkCompression::Lz4),
            (
                "mono8 + zstd-1",
                ColorEncoding::Mono8,
                ChunkCompression::Zstd { level: 1 },
            ),
            ("png + none", ColorEncoding::Png, ChunkCompression::None),
        ] {
            variants.push((name.into(), FrameSink::Recording, enc, comp));
        }
    }
    let bar = progress::bar(variants.len() as u64, "bench sim", "runs", args.json);
    let mut runs = Vec::new();
    for (i, (name, sink, encoding, compression)) in variants.into_iter().enumerate() {
        let mut config = base.clone();
        config.capture.writer.color_encoding = encoding;
        config.capture.writer.compression = compression;
        let path = dir.path().join(format!("run{i}.mcap"));
        let report = simulate_into(&config, &path, sink, &|_| {})
            .with_context(|| format!("benchmark run {name:?}"))?;
        let t = report.timing;
        let sets = report.frame_sets as f64;
        let bytes = report.written.as_ref().map(|w| w.bytes as f64);
        runs.push(Run {
            name,
            frame_sets: report.frame_sets,
            wall_s: t.wall_s,
            frame_sets_per_s: sets / t.wall_s,
            real_time_factor: sets / config.capture.fps / t.wall_s,
            bytes_per_frame_set: bytes.map(|b| b / sets),
            write_mb_per_s: bytes.map(|b| b / 1e6 / t.wall_s),
            timing: t,
        });
        // Keep the disk free for the next run.
        let _ = std::fs::remove_file(&path);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = Report {
        cpus: std::thread::available_parallelism().map_or(1, usize::from),
        color_size: base.rig.color_size,
        depth_size: base.rig.depth_size,
        fps: base.capture.fps,
        goal_frame_sets_per_s: GOAL_SETS_PER_S,
        runs,
    };
    if args.json {
        print_json(&report)?;
        return Ok(ExitCode::SUCCESS);
    }
    let mut s = format!(
        "virtual lab, {} CPUs, 2 colour {}x{} + depth {}x{} at {} fps, {category}, {} s per run\n",
        report.cpus,
        report.color_size[0],
        report.color_size[1],
        report.depth_size[0],
        report.depth_size[1],
        report.fps,
        args.seconds
    );
    let rows = report
        .runs
        .iter()
        .map(|r| {
            let per = |v: f64| format!("{:.1}", v * 1000.0 / r.frame_sets as f64);
            vec![
                r.name.clone(),
                r.frame_sets.to_string(),
                format!("{:.2}", r.wall_s),
                format!("{:.1}", r.frame_sets_per_s),
                format!("{:.2}x", r.real_time_factor),
                r.bytes_per_frame_set
                    .map_or("-".into(), |b| format!("{:.2}", b / 1e6)),
                r.write_mb_per_s.map_or("-".into(), |m| format!("{m:.0}")),
                per(r.timing.render_s),
                per(r.timing.sensor_s),
                per(r.timing.write_s),
                if r.frame_sets_per_s >= GOAL_SETS_PER_S {
                    "yes"
                } else {
                    "no"
                }
                .into(),
            ]
        })
        .collect();
    s.push_str(&table(
        &[
            "RUN",
            "SETS",
            "WALL_S",
            "SETS/S",
            "REAL_TIME",
            "MB/SET",
            "MB/S",
            "RENDER_MS",
            "SENSOR_MS",
            "WRITE_MS",
            "GOAL_30",
        ],
        rows,
        &[1, 2, 3, 4, 5, 6, 7, 8, 9],
    ));
    s.push_str(
        "RENDER_MS, SENSOR_MS: thread time per frame set summed over the 3 streams (they run in \
         parallel);\nWRITE_MS: the writer thread's time per frame set (encoding, compression, \
         file writes);\nWALL_S includes set-up (lens ray maps, object, rig).\n",
    );
    print_text(&s)?;
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, Serialize)]
struct CaptureRun {
    name: String,
    paced: bool,
    color_encoding: ColorEncoding,
    compression: ChunkCompression,
    wall_s: f64,
    /// Frame sets (one frame of every stream) written per second.
    frame_sets_per_s: f64,
    /// Frames written per second, per stream.
    fps: Vec<(String, f64)>,
    dropped: u64,
    bytes: u64,
    mb_per_s: f64,
    mb_per_frame_set: f64,
    writer_cpu_s: Option<f64>,
    /// The writer's CPU time per frame set times 30: the cores writing takes at 30 fps.
    writer_cores_at_30_fps: Option<f64>,
    goal_met: bool,
}

#[derive(Debug, Serialize)]
struct CaptureBench {
    cpus: usize,
    streams: Vec<String>,
    sync: bool,
    dir: String,
    goal: String,
    runs: Vec<CaptureRun>,
}

fn capture(args: &CaptureArgs) -> anyhow::Result<ExitCode> {
    use pokenet_capture::{
        Camera, NOMINAL_RIG_ID, Overflow, RecordCamera, RecordOptions, Recorder, SessionMetadata,
        SourceSpec, TakeWriter, WriterOptions, nominal_rig,
    };
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        anyhow::bail!("--seconds must be positive");
    }
    let temp;
    let dir = match &args.dir {
        Some(d) => {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            d.clone()
        }
        None => {
            temp = tempfile::tempdir().context("creating a temporary folder")?;
            temp.path().to_owned()
        }
    };
    let sources = [
        format!("synthetic:{}", args.color_size),
        format!("synthetic:{}", args.color_size),
        format!("synthetic:{}?depth", args.depth_size),
    ];
    let zstd = ChunkCompression::Zstd { level: 1 };
    let variants = [
        ("rgb8 + zstd-1 (default)", ColorEncoding::Rgb8, zstd, false),
        (
            "rgb8 + lz4",
            ColorEncoding::Rgb8,
            ChunkCompression::Lz4,
            false,
        ),
        (
            "rgb8 + none",
            ColorEncoding::Rgb8,
            ChunkCompression::None,
            false,
        ),
        ("mono8 + zstd-1", ColorEncoding::Mono8, zstd, false),
        (
            "png + none",
            ColorEncoding::Png,
            ChunkCompression::None,
            false,
        ),
        (
            "rgb8 + zstd-1, live 30 fps",
            ColorEncoding::Rgb8,
            zstd,
            true,
        ),
    ];
    let bar = progress::bar(variants.len() as u64, "bench capture", "runs", args.json);
    let mut runs = Vec::new();
    for (i, (name, color_encoding, compression, paced)) in variants.into_iter().enumerate() {
        let cameras = sources
            .iter()
            .map(|s| Camera::open(&s.parse::<SourceSpec>()?))
            .collect::<Result<Vec<_>, _>>()?;
        let infos: Vec<_> = cameras.iter().map(|c| c.info().clone()).collect();
        let (rig, streams) = nominal_rig(&infos)?;
        let session = SessionMetadata::new("bench", "bench", "bench", 1, NOMINAL_RIG_ID);
        let path = dir.join(format!("bench-capture-{i}.mcap"));
        let writer_options = WriterOptions {
            compression,
            color_encoding,
            ..WriterOptions::default()
        };
        let writer = TakeWriter::create(&path, &writer_options, &session, &rig)?;
        let options = RecordOptions {
            pace: paced,
            overflow: if paced {
                Overflow::DropNewest
            } else {
                Overflow::Block
            },
            sync: !args.no_sync,
            max_duration: Some(std::time::Duration::from_secs_f64(args.seconds)),
            ..RecordOptions::default()
        };
        let cams = cameras
            .into_iter()
            .zip(streams)
            .map(|(camera, s)| RecordCamera {
                camera,
                color_stream: s.color,
                depth_stream: s.depth,
            })
            .collect();
        let recorder = Recorder::start(writer, cams, &options, None, None)?;
        while !recorder.is_done() {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let report = recorder
            .finish()
            .with_context(|| format!("benchmark run {name:?}"))?;
        let _ = std::fs::remove_file(&report.written.path);
        // Live runs: the frames of the recording window; fed runs: the writer's pace, queue
        // drain and finish included.
        let wall = if paced {
            args.seconds
        } else {
            report.wall_s.max(1e-9)
        };
        // SETS/S: the rate every stream sustained (the slowest one's); per-set figures: per
        // mean frames written per stream.
        let sets = report.streams.iter().map(|s| s.frames).min().unwrap_or(0);
        let total: u64 = report.streams.iter().map(|s| s.frames).sum();
        #[allow(clippy::cast_precision_loss)]
        let (sets_f, bytes_f, mean_sets) = (
            sets as f64,
            report.written.bytes as f64,
            total as f64 / report.streams.len().max(1) as f64,
        );
        let per_set_cpu = report.writer_cpu_s.map(|c| c / mean_sets.max(1.0));
        let cores = per_set_cpu.map(|c| c * 30.0);
        let dropped = report
            .streams
            .iter()
            .map(|s| s.dropped_queue + s.dropped_source)
            .sum();
        let sets_per_s = sets_f / wall;
        runs.push(CaptureRun {
            name: name.to_owned(),
            paced,
            color_encoding,
            compression,
            wall_s: wall,
            frame_sets_per_s: sets_per_s,
            #[allow(clippy::cast_precision_loss)]
            fps: report
                .streams
                .iter()
                .map(|s| (s.name.clone(), s.frames as f64 / wall))
                .collect(),
            dropped,
            bytes: report.written.bytes,
            mb_per_s: bytes_f / 1e6 / wall,
            mb_per_frame_set: bytes_f / 1e6 / mean_sets.max(1.0),
            writer_cpu_s: report.writer_cpu_s,
            writer_cores_at_30_fps: cores,
            goal_met: if paced {
                dropped == 0 && sets_per_s >= 29.0
            } else {
                sets_per_s >= 30.0
            } && cores.is_some_and(|c| c < 1.0),
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = CaptureBench {
        cpus: std::thread::available_parallelism().map_or(1, usize::from),
        streams: sources.to_vec(),
        sync: !args.no_sync,
        dir: dir.display().to_string(),
        goal: "30 frame sets per second with under one core for writing".into(),
        runs,
    };
    if args.json {
        print_json(&report)?;
        return Ok(ExitCode::SUCCESS);
    }
    let mut s = format!(
        "recording, {} CPUs, streams {} (synthetic, in memory), {} s per run, into {}{}\n",
        report.cpus,
        report.streams.join(" + "),
        args.seconds,
        report.dir,
        if report.sync {
            ", fdatasync every second"
        } else {
            ""
        }
    );
    let rows = report
        .runs
        .iter()
        .map(|r| {
            vec![
                r.name.clone(),
                format!("{:.1}", r.frame_sets_per_s),
                r.fps
                    .iter()
                    .map(|(_, f)| format!("{f:.1}"))
                    .collect::<Vec<_>>()
                    .join("/"),
                r.dropped.to_string(),
                format!("{:.2}", r.mb_per_frame_set),
                format!("{:.0}", r.mb_per_s),
                r.writer_cpu_s.map_or("-".into(), |c| format!("{c:.2}")),
                r.writer_cores_at_30_fps
                    .map_or("-".into(), |c| format!("{c:.2}")),
                if r.goal_met { "yes" } else { "no" }.into(),
            ]
        })
        .collect();
    s.push_str(&table(
        &[
            "RUN",
            "SETS/S",
            "FPS_PER_STREAM",
            "DROPPED",
            "MB/SET",
            "MB/S",
            "WRITER_CPU_S",
            "CORES_AT_30FPS",
            "GOAL",
        ],
        rows,
        &[1, 2, 3, 4, 5, 6, 7],
    ));
    s.push_str(
        "Runs but the last feed frames as fast as the writer takes them (the writer is the limit);\n\
         the last paces the cameras at 30 fps as live ones and drops what the writer cannot take.\n\
         CORES_AT_30FPS: the writer thread's CPU time per frame set x 30; GOAL: 30 sets/s (no drops\n\
         when live) with CORES_AT_30FPS under 1.\n",
    );
    print_text(&s)?;
    Ok(ExitCode::SUCCESS)
}
