//! `pokenet bench …`: benchmarks that print a table of what they measured.

use std::process::ExitCode;

use anyhow::Context;
use pokenet_capture::{ChunkCompression, ColorEncoding};
use pokenet_sim::{Category, FrameSink, SimConfig, StageTiming, simulate_into};
use serde::Serialize;

use super::{print_json, print_text, table};
use crate::progress;

/// Benchmarks.
#[derive(Debug, clap::Subcommand)]
pub enum Bench {
    /// Virtual-lab throughput at the default rig resolution (2 colour images + depth).
    Sim(SimArgs),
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
    }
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
