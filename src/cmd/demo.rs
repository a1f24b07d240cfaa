//! `pokenet demo`: the whole pipeline on the virtual lab, as far as it exists today: record a
//! few takes of different objects and inspect them.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use pokenet_capture::{ColorEncoding, human_bytes};
use pokenet_sim::{Category, Progress, SimConfig, simulate};
use serde::Serialize;

use super::{print_json, print_text, table};
use crate::progress;

/// Options of `pokenet demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder for everything the demo writes.
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Number of takes (cycling through microwave, dishwasher, drawer cabinet, fridge, …).
    #[arg(long, default_value_t = 3)]
    pub takes: u32,
    /// Frames per second of the takes (real rigs record 30; the demo keeps files small).
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// Seed of the first take.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Store colour as rgb8 instead of mono8 (three times the disk).
    #[arg(long)]
    pub rgb: bool,
    /// Print the summary as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

const DEMO_CATEGORIES: [Category; 6] = [
    Category::Microwave,
    Category::Dishwasher,
    Category::DrawerCabinet,
    Category::Fridge,
    Category::Laptop,
    Category::Toilet,
];

#[derive(Debug, Serialize)]
struct TakeSummary {
    recording: PathBuf,
    category: String,
    joints: usize,
    markers: usize,
    frames: Vec<(String, u64)>,
    dropped: Vec<(String, u64)>,
    duration_s: f64,
    bytes: u64,
    simulated_in_s: f64,
}

/// Runs `pokenet demo`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let takes_dir = args.out.join("takes");
    std::fs::create_dir_all(&takes_dir)
        .with_context(|| format!("creating folder {}", takes_dir.display()))?;
    if !args.json {
        println!(
            "pokenet demo: {} virtual-lab takes at {} fps into {}",
            args.takes,
            args.fps,
            takes_dir.display()
        );
    }
    let mut summaries = Vec::new();
    for i in 0..args.takes {
        let category = DEMO_CATEGORIES[i as usize % DEMO_CATEGORIES.len()];
        let seed = args.seed + u64::from(i);
        let mut config = SimConfig::object(category, seed);
        config.capture.fps = args.fps;
        if !args.rgb {
            config.capture.writer.color_encoding = ColorEncoding::Mono8;
        }
        let recording = takes_dir.join(format!("{category}-{seed:04}_take001.mcap"));
        let bar = progress::bar(
            0,
            &format!("1/2 simulate {category}"),
            "frame sets",
            args.json,
        );
        let report = simulate(&config, &recording, &|p: Progress| {
            bar.set_length(p.total);
            bar.set_position(p.done);
        })
        .with_context(|| format!("simulating {}", recording.display()))?;
        bar.finish_and_clear();
        // Read the take back the way every later stage does.
        let inspected = pokenet_capture::inspect(&report.recording)
            .with_context(|| format!("inspecting {}", report.recording.display()))?;
        let truth = pokenet_sim::GroundTruth::load(&report.truth)?;
        let object = truth.object.as_ref();
        summaries.push(TakeSummary {
            recording: report.recording.clone(),
            category: category.name().to_owned(),
            joints: object.map_or(0, |o| o.joints.len()),
            markers: object.map_or(0, |o| o.markers.len()),
            frames: inspected
                .streams
                .iter()
                .map(|s| (s.name.clone(), s.frames))
                .collect(),
            dropped: inspected
                .streams
                .iter()
                .map(|s| (s.name.clone(), s.dropped))
                .collect(),
            duration_s: inspected.duration_s,
            bytes: inspected.file_size_bytes,
            simulated_in_s: report.timing.wall_s,
        });
    }
    if args.json {
        print_json(&summaries)?;
        return Ok(ExitCode::SUCCESS);
    }
    let rows = summaries
        .iter()
        .map(|s| {
            let list = |v: &[(String, u64)]| {
                v.iter()
                    .map(|(_, n)| n.to_string())
                    .collect::<Vec<_>>()
                    .join("/")
            };
            vec![
                s.recording
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                s.joints.to_string(),
                s.markers.to_string(),
                format!("{:.1}", s.duration_s),
                list(&s.frames),
                list(&s.dropped),
                human_bytes(s.bytes),
                format!("{:.1}", s.simulated_in_s),
            ]
        })
        .collect();
    let streams = summaries
        .first()
        .map(|s| {
            s.frames
                .iter()
                .map(|(n, _)| n.as_str())
                .collect::<Vec<_>>()
                .join("/")
        })
        .unwrap_or_default();
    print_text(&table(
        &[
            "TAKE",
            "JOINTS",
            "MARKERS",
            "DURATION_S",
            "FRAMES",
            "DROPPED",
            "SIZE",
            "SIM_S",
        ],
        rows,
        &[1, 2, 3, 6, 7],
    ))?;
    println!(
        "frames and dropped frames per stream ({streams}); each take has a .truth.json beside it"
    );
    println!(
        "next: `pokenet inspect {}` for the full report",
        summaries
            .first()
            .map(|s| s.recording.display().to_string())
            .unwrap_or_default()
    );
    Ok(ExitCode::SUCCESS)
}
