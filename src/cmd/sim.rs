//! `pokenet sim`: simulate takes in the virtual lab.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::str::FromStr;

use anyhow::{Context, bail};
use indicatif::MultiProgress;
use pokenet_calibration::Board;
use pokenet_capture::{ChunkCompression, ColorEncoding, human_bytes};
use pokenet_sim::{
    Category, ColorSensorConfig, DepthSensorConfig, Progress, SimConfig, SimError, SimReport,
    Subject, simulate,
};
use serde::Serialize;

use super::{print_json, print_text, table};
use crate::progress;

/// An image size `WIDTHxHEIGHT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Size(pub [u32; 2]);

impl FromStr for Size {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (w, h) = s
            .split_once(['x', 'X'])
            .ok_or_else(|| format!("{s:?} is not WIDTHxHEIGHT"))?;
        let parse = |v: &str| {
            v.trim()
                .parse::<u32>()
                .map_err(|_| format!("{v:?} in {s:?} is not a whole number"))
        };
        Ok(Self([parse(w)?, parse(h)?]))
    }
}

/// The kind of calibration board to film.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BoardArg {
    /// ChArUco (chessboard with ArUco markers).
    Charuco,
    /// Plain chessboard.
    Chessboard,
}

/// How colour frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EncodingArg {
    /// Raw RGB (`foxglove.RawImage` rgb8).
    Rgb8,
    /// Raw grey (`foxglove.RawImage` mono8).
    Mono8,
    /// Lossless PNG (`foxglove.CompressedImage`).
    Png,
}

/// Chunk compression of the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CompressionArg {
    /// zstd level 1.
    Zstd,
    /// lz4.
    Lz4,
    /// None.
    None,
}

/// Options of `pokenet sim`.
#[derive(Debug, clap::Args)]
#[allow(clippy::struct_excessive_bools)]
pub struct Args {
    /// Object category to film (`--list` shows them).
    #[arg(long, conflicts_with = "board")]
    pub category: Option<String>,
    /// Film a calibration board waved in front of the cameras instead of an object.
    #[arg(long, value_enum)]
    pub board: Option<BoardArg>,
    /// List the categories and exit.
    #[arg(long)]
    pub list: bool,
    /// Seed of the take (rig, room, demonstration, noise). The same settings give the same files.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seed of the object instance (default: the take seed).
    #[arg(long)]
    pub object_seed: Option<u64>,
    /// Seed of the rig placement and lenses: a shared rig, as calibrated once (default: the
    /// object seed, a rig of the object's own that all its takes share)
    #[arg(long)]
    pub rig_seed: Option<u64>,
    /// Take number written to the session metadata.
    #[arg(long, default_value_t = 1)]
    pub take: u32,
    /// Operator name written to the session metadata.
    #[arg(long)]
    pub operator: Option<String>,
    /// The recording to write (one take); its ground truth goes next to it.
    #[arg(long, short, required_unless_present_any = ["out_dir", "list"])]
    pub out: Option<PathBuf>,
    /// Batch: write `--count` takes into this folder (finished takes are kept and skipped).
    #[arg(long, conflicts_with = "out", requires = "count")]
    pub out_dir: Option<PathBuf>,
    /// Batch: number of takes.
    #[arg(long)]
    pub count: Option<u32>,
    /// Batch: categories to cycle through, comma separated (default: all).
    #[arg(long, value_delimiter = ',')]
    pub categories: Vec<String>,
    /// Batch: consecutive takes of the same object.
    #[arg(long, default_value_t = 1)]
    pub takes_per_object: u32,
    /// Batch: simulate takes again even if their files exist.
    #[arg(long)]
    pub overwrite: bool,
    /// A JSON or YAML file overriding any simulation setting (see `SimConfig`); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Frames per second.
    #[arg(long, allow_negative_numbers = true)]
    pub fps: Option<f64>,
    /// Cut the take after this many seconds.
    #[arg(long, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Colour image size, `WIDTHxHEIGHT` (default 1280x720).
    #[arg(long)]
    pub color_size: Option<Size>,
    /// Depth image size (default 848x480).
    #[arg(long)]
    pub depth_size: Option<Size>,
    /// How colour frames are stored.
    #[arg(long, value_enum)]
    pub color_encoding: Option<EncodingArg>,
    /// Chunk compression.
    #[arg(long, value_enum)]
    pub compression: Option<CompressionArg>,
    /// ArUco dictionary of object markers and ChArUco boards (OpenCV name).
    #[arg(long)]
    pub dictionary: Option<String>,
    /// Side of object markers in metres, on every object (default: 5 cm, larger on an object
    /// the cameras watch from afar: 40 px in the farther camera, up to 15 cm).
    #[arg(long, allow_negative_numbers = true)]
    pub marker_size: Option<f64>,
    /// Chance that a stream drops a frame.
    #[arg(long, allow_negative_numbers = true)]
    pub drop_probability: Option<f64>,
    /// Leave the demonstrator's hand and forearm out.
    #[arg(long)]
    pub no_hand: bool,
    /// A perfect lab: no lens distortion, sensor noise, blur, dropouts or dropped frames.
    #[arg(long)]
    pub ideal: bool,
    /// Board: squares `XxY` (default 10x7 with 5 cm squares: an A2-sized board; small boards
    /// calibrate focal length poorly).
    #[arg(long, default_value = "10x7")]
    pub squares: Size,
    /// Board: square side in metres.
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.05)]
    pub square_size: f64,
    /// Board: ChArUco marker side in metres (default 3/4 of the square).
    #[arg(long, allow_negative_numbers = true)]
    pub board_marker_size: Option<f64>,
    /// Board: number of poses the board is held at.
    #[arg(long)]
    pub poses: Option<usize>,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Recursively lays `over` onto `base` (objects merge, everything else replaces).
fn merge(base: &mut serde_json::Value, over: serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                merge(b.entry(k).or_insert(serde_json::Value::Null), v);
            }
        }
        (b, o) => *b = o,
    }
}

impl Args {
    /// The board these flags describe.
    fn board_description(&self, kind: BoardArg) -> anyhow::Result<Board> {
        let [sx, sy] = self.squares.0;
        let board = match kind {
            BoardArg::Charuco => Board::charuco(
                sx,
                sy,
                self.square_size,
                self.board_marker_size.unwrap_or(self.square_size * 0.75),
                self.dictionary.as_deref().unwrap_or("DICT_4X4_50"),
            ),
            BoardArg::Chessboard => Board::chessboard(sx, sy, self.square_size),
        };
        board.context(
            "invalid board flags (--squares, --square-size, --board-marker-size, --dictionary)",
        )
    }

    /// The settings of one take: defaults, then the settings file, then the flags.
    pub fn config(
        &self,
        category: Option<Category>,
        seed: u64,
        object_seed: Option<u64>,
        take: u32,
    ) -> anyhow::Result<SimConfig> {
        let mut config = match (category, self.board) {
            (_, Some(kind)) => SimConfig::board(self.board_description(kind)?, seed),
            (Some(category), None) => SimConfig::object(category, seed),
            (None, None) => bail!("give --category CATEGORY or --board charuco|chessboard"),
        };
        if let Subject::Object { object_seed: s, .. } = &mut config.subject {
            *s = object_seed;
        }
        config.take = take;
        if let Some(path) = &self.config {
            let mut value = serde_json::to_value(&config)?;
            merge(&mut value, super::read_settings(path, "settings file")?);
            config = serde_json::from_value(value)
                .with_context(|| format!("settings file {}", path.display()))?;
        }
        config.rig_seed = self.rig_seed.or(config.rig_seed);
        if let Some(op) = &self.operator {
            config.operator.clone_from(op);
        }
        let c = &mut config.capture;
        if let Some(v) = self.fps {
            c.fps = v;
        }
        if let Some(v) = self.duration {
            c.max_duration_s = v;
        }
        if let Some(v) = self.drop_probability {
            c.drop_probability = v;
        }
        if let Some(v) = self.color_encoding {
            c.writer.color_encoding = match v {
                EncodingArg::Rgb8 => ColorEncoding::Rgb8,
                EncodingArg::Mono8 => ColorEncoding::Mono8,
                EncodingArg::Png => ColorEncoding::Png,
            };
        }
        if let Some(v) = self.compression {
            c.writer.compression = match v {
                CompressionArg::Zstd => ChunkCompression::Zstd { level: 1 },
                CompressionArg::Lz4 => ChunkCompression::Lz4,
                CompressionArg::None => ChunkCompression::None,
            };
        }
        if let Some(Size(v)) = self.color_size {
            config.rig.color_size = v;
        }
        if let Some(Size(v)) = self.depth_size {
            config.rig.depth_size = v;
        }
        if let Some(v) = &self.dictionary {
            config.markers.dictionary.clone_from(v);
        }
        if let Some(v) = self.marker_size {
            config.markers.side_m = v;
            config.markers.min_side_m = config.markers.min_side_m.min(v);
            config.markers.max_side_m = config.markers.max_side_m.max(v);
            config.markers.target_side_px = 0.0;
        }
        if let Some(v) = self.poses {
            config.board_motion.poses = v;
        }
        if self.no_hand {
            config.hand = false;
        }
        if self.ideal {
            config.color_sensor = ColorSensorConfig::ideal();
            config.depth_sensor = DepthSensorConfig::ideal();
            config.capture.drop_probability = 0.0;
            config.capture.jitter_ms = 0.0;
            config.lighting.flicker = 0.0;
            config.rig.k1 = [0.0, 0.0];
            config.rig.k2 = [0.0, 0.0];
            config.rig.k3 = [0.0, 0.0];
            config.rig.tangential = 0.0;
        }
        config.validate().map_err(|e| match e {
            // Its message already reads "invalid simulation settings: FIELD: …".
            e @ SimError::InvalidConfig(_) => anyhow::Error::new(e),
            e => anyhow::Error::new(e).context("invalid simulation settings"),
        })?;
        Ok(config)
    }
}

/// The outcome of one take of a batch.
#[derive(Debug, Serialize)]
struct BatchEntry {
    recording: PathBuf,
    category: String,
    status: &'static str,
    error: Option<String>,
    report: Option<SimReport>,
}

/// Runs `pokenet sim`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    if args.list {
        let rows = Category::ALL
            .iter()
            .map(|c| vec![c.name().to_owned()])
            .collect();
        print_text(&table(&["CATEGORY"], rows, &[]))?;
        return Ok(ExitCode::SUCCESS);
    }
    let category = args
        .category
        .as_deref()
        .map(str::parse::<Category>)
        .transpose()
        .map_err(anyhow::Error::msg)?;
    if let Some(dir) = &args.out_dir {
        return run_batch(args, dir);
    }
    let out = args.out.as_ref().context("give --out take.mcap")?;
    let config = args.config(category, args.seed, args.object_seed, args.take)?;
    let bar = progress::bar(0, "simulating", "frame sets", args.json);
    let report = simulate(&config, out, &|p: Progress| {
        bar.set_length(p.total);
        bar.set_position(p.done);
    })
    .with_context(|| format!("simulating {}", out.display()))?;
    bar.finish_and_clear();
    if args.json {
        print_json(&report)?;
    } else {
        print_text(&describe(&report))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn describe(report: &SimReport) -> String {
    let mut s = String::new();
    let size = report.written.as_ref().map_or(0, |w| w.bytes);
    s.push_str(&format!(
        "recording    {} ({})\n",
        report.recording.display(),
        human_bytes(size)
    ));
    s.push_str(&format!("ground truth {}\n", report.truth.display()));
    s.push_str(&format!("description  {}\n", report.description.display()));
    let rows = report
        .written
        .iter()
        .flat_map(|w| w.frames.iter())
        .map(|(name, frames)| {
            let dropped = report
                .dropped
                .iter()
                .find(|(n, _)| n == name)
                .map_or(0, |(_, d)| *d);
            vec![name.clone(), frames.to_string(), dropped.to_string()]
        })
        .collect();
    s.push_str(&table(&["STREAM", "FRAMES", "DROPPED"], rows, &[1, 2]));
    let duration = report.written.as_ref().map_or(0.0, |w| w.duration_s);
    let t = &report.timing;
    s.push_str(&format!(
        "{} frame sets, {duration:.1} s of recording simulated in {:.1} s ({:.1} frame sets/s)\n",
        report.frame_sets,
        t.wall_s,
        report.frame_sets as f64 / t.wall_s.max(1e-9)
    ));
    s
}

fn run_batch(args: &Args, dir: &Path) -> anyhow::Result<ExitCode> {
    let count = args.count.unwrap_or(1);
    let categories: Vec<Category> = if args.categories.is_empty() {
        match &args.category {
            Some(c) => vec![c.parse().map_err(anyhow::Error::msg)?],
            None => Category::ALL.to_vec(),
        }
    } else {
        args.categories
            .iter()
            .map(|c| c.parse::<Category>())
            .collect::<Result<_, _>>()
            .map_err(anyhow::Error::msg)?
    };
    std::fs::create_dir_all(dir).with_context(|| format!("creating folder {}", dir.display()))?;
    let per_object = args.takes_per_object.max(1);
    let multi = MultiProgress::new();
    let overall = multi.add(progress::bar(u64::from(count), "takes", "takes", args.json));
    let frames = multi.add(progress::bar(0, "", "frame sets", args.json));
    let mut entries = Vec::new();
    for i in 0..count {
        let object_index = i / per_object;
        let category = if args.board.is_some() {
            None
        } else {
            Some(categories[(object_index as usize) % categories.len()])
        };
        let seed = args.seed + u64::from(i);
        let object_seed = args.object_seed.unwrap_or(args.seed) + u64::from(object_index);
        let take = i % per_object + 1;
        let config = args.config(category, seed, Some(object_seed), take)?;
        let stem = match category {
            Some(c) => format!("{c}-{object_seed:04}_take{take:03}"),
            None => format!("board-{seed:04}"),
        };
        let recording = dir.join(format!("{stem}.mcap"));
        let name = category.map_or_else(|| "board".to_owned(), |c| c.name().to_owned());
        let truth = pokenet_sim::truth_path(&recording);
        if !args.overwrite && recording.exists() && truth.exists() {
            entries.push(BatchEntry {
                recording,
                category: name,
                status: "skipped",
                error: None,
                report: None,
            });
            overall.inc(1);
            continue;
        }
        frames.set_message(stem.clone());
        frames.set_position(0);
        let result = simulate(&config, &recording, &|p: Progress| {
            frames.set_length(p.total);
            frames.set_position(p.done);
        });
        entries.push(match result {
            Ok(report) => BatchEntry {
                recording,
                category: name,
                status: "ok",
                error: None,
                report: Some(report),
            },
            Err(e) => BatchEntry {
                recording,
                category: name,
                status: "failed",
                error: Some(format!("{e:#}")),
                report: None,
            },
        });
        overall.inc(1);
    }
    frames.finish_and_clear();
    overall.finish_and_clear();
    let failed = entries.iter().filter(|e| e.status == "failed").count();
    if args.json {
        print_json(&entries)?;
    } else {
        let rows = entries
            .iter()
            .map(|e| {
                let (frames, size) =
                    e.report
                        .as_ref()
                        .map_or(("-".to_owned(), "-".to_owned()), |r| {
                            (
                                r.frame_sets.to_string(),
                                human_bytes(r.written.as_ref().map_or(0, |w| w.bytes)),
                            )
                        });
                let name = e
                    .recording
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let status = match &e.error {
                    Some(err) => format!("failed: {err}"),
                    None => e.status.to_owned(),
                };
                vec![name, e.category.clone(), frames, size, status]
            })
            .collect();
        print_text(&table(
            &["TAKE", "CATEGORY", "FRAME_SETS", "SIZE", "STATUS"],
            rows,
            &[2],
        ))?;
        println!(
            "{} takes: {} simulated, {} skipped, {failed} failed",
            entries.len(),
            entries.iter().filter(|e| e.status == "ok").count(),
            entries.iter().filter(|e| e.status == "skipped").count()
        );
    }
    Ok(if failed > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
