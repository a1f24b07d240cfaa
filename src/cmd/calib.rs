//! `pokenet calib …`: print calibration boards, calibrate a camera's intrinsics, calibrate the
//! rig.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use pokenet_calibration::{
    Board, BoardKind, FrameSource, ImageFolder, ImagePairs, IntrinsicsOptions, IntrinsicsReport,
    PrintedBoard, RecordingRig, RecordingStream, RigOptions, RigReport, RigSource, ViewStatus,
    calibrate_intrinsics, calibrate_rig, coverage_png, describe_board, load_intrinsics,
    residuals_png, rms_limit_px, save_board_png, save_camera_info, save_intrinsics, save_png,
    save_rig,
};
use serde::Serialize;

use super::sim::Size;
use super::{print_json, print_text, table};
use crate::progress;

/// Calibration.
#[derive(Debug, clap::Subcommand)]
pub enum Calib {
    /// Write a board description file and, with `--png`, a print-ready image of the board.
    Board(BoardArgs),
    /// Calibrate one camera's intrinsics from a folder of images or a stream of a recording.
    Intrinsics(Box<IntrinsicsArgs>),
    /// Calibrate a rig: every camera's intrinsics and its pose relative to camera 0, from
    /// synchronised board views (a recording, or numbered image pairs).
    Rig(Box<RigArgs>),
}

/// The kind of board.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KindArg {
    /// ChArUco: a chessboard with ArUco markers in its white squares (works when partly seen).
    Charuco,
    /// Plain chessboard (must be seen whole).
    Chessboard,
}

/// Options of `pokenet calib board`.
#[derive(Debug, clap::Args)]
pub struct BoardArgs {
    /// The kind of board.
    #[arg(long, value_enum)]
    pub kind: KindArg,
    /// Squares across and down, `XxY` (a chessboard of X×Y squares has (X−1)×(Y−1) inner corners).
    #[arg(long, default_value = "10x7")]
    pub squares: Size,
    /// Square side in metres.
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.05)]
    pub square_size: f64,
    /// ChArUco marker side in metres (default 3/4 of the square).
    #[arg(long, allow_negative_numbers = true)]
    pub marker_size: Option<f64>,
    /// ArUco dictionary of a ChArUco board (OpenCV name).
    #[arg(long, default_value = "DICT_4X4_50")]
    pub dictionary: String,
    /// The board description file to write (YAML), read by the other `calib` commands.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Also write a print-ready PNG (8-bit grey, resolution in the file).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Printer resolution of the PNG, dots per inch.
    #[arg(long, default_value_t = 300.0, requires = "png")]
    pub dpi: f64,
    /// White margin around the pattern, millimetres.
    #[arg(long, default_value_t = 10.0, requires = "png")]
    pub margin_mm: f64,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options shared by the intrinsics and rig calibrations.
#[derive(Debug, clap::Args)]
pub struct CalibrationArgs {
    /// Fix fx = fy (square pixels), as OpenCV's sample does with `-a 1`.
    #[arg(long)]
    pub fix_aspect_ratio: bool,
    /// Most views to calibrate on (chosen for coverage of the image and of tilts).
    #[arg(long, default_value_t = IntrinsicsOptions::default().max_views)]
    pub max_views: usize,
    /// Fewest usable views needed.
    #[arg(long, default_value_t = IntrinsicsOptions::default().min_views)]
    pub min_views: usize,
    /// Also reject views where the board moved between frames (rolling shutters).
    #[arg(long)]
    pub reject_moving: bool,
    /// Write no coverage or residual pictures.
    #[arg(long)]
    pub no_pictures: bool,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

impl CalibrationArgs {
    fn options(&self) -> IntrinsicsOptions {
        IntrinsicsOptions {
            fix_aspect_ratio: self.fix_aspect_ratio,
            max_views: self.max_views,
            min_views: self.min_views,
            reject_moving: self.reject_moving,
            ..IntrinsicsOptions::default()
        }
    }
}

/// Options of `pokenet calib intrinsics`.
#[derive(Debug, clap::Args)]
pub struct IntrinsicsArgs {
    /// The board description (`pokenet calib board` writes one; `pokenet sim --board` writes
    /// `TAKE.board.yaml`).
    #[arg(long)]
    pub board: PathBuf,
    /// A folder of images, or a glob pattern such as `'calib/left*.jpg'`.
    #[arg(
        long,
        conflicts_with = "recording",
        required_unless_present = "recording"
    )]
    pub images: Option<String>,
    /// A recording (`.mcap`); give `--camera`.
    #[arg(long, requires = "camera")]
    pub recording: Option<PathBuf>,
    /// The camera: a stream of the recording, or the name written for images (default `camera`).
    #[arg(long)]
    pub camera: Option<String>,
    /// The calibration to write: OpenCV `FileStorage` YAML. Beside it go
    /// `STEM.camera_info.yaml` (ROS), `STEM.coverage.png` and `STEM.residuals.png`.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Where the ROS `camera_info` YAML goes (default beside `--out`).
    #[arg(long)]
    pub camera_info: Option<PathBuf>,
    #[command(flatten)]
    pub common: CalibrationArgs,
}

/// Options of `pokenet calib rig`.
#[derive(Debug, clap::Args)]
pub struct RigArgs {
    /// The board description.
    #[arg(long)]
    pub board: PathBuf,
    /// A recording (`.mcap`) of the board seen by every colour camera.
    #[arg(long, conflicts_with = "images", required_unless_present = "images")]
    pub recording: Option<PathBuf>,
    /// Instead of a recording: `NAME=DIR|GLOB` per camera, reference first (at least two);
    /// images of one moment share the number in their file names (`left03.jpg`, `right03.jpg`).
    #[arg(long, value_name = "NAME=DIR|GLOB")]
    pub images: Vec<String>,
    /// Keep a camera's intrinsics from its file (`NAME=cam.yaml`, OpenCV `FileStorage` or ROS
    /// `camera_info`) instead of calibrating them; repeat per camera.
    #[arg(long, value_name = "NAME=FILE")]
    pub intrinsics: Vec<String>,
    /// The rig file to write (OpenCV `FileStorage` YAML): every stream's intrinsics and its
    /// `NAME_from_REFERENCE` transform. Pictures go beside it (`STEM.NAME.coverage.png`, …).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Rig id written to the file (default: the recording's, or `rig`).
    #[arg(long)]
    pub rig_id: Option<String>,
    /// Skip the joint refinement after the pairwise `stereoCalibrate`.
    #[arg(long)]
    pub no_refine: bool,
    #[command(flatten)]
    pub common: CalibrationArgs,
}

/// Runs `pokenet calib …`.
pub fn run(calib: &Calib) -> anyhow::Result<ExitCode> {
    match calib {
        Calib::Board(args) => board(args),
        Calib::Intrinsics(args) => intrinsics(args),
        Calib::Rig(args) => rig(args),
    }
}

#[derive(Serialize)]
struct BoardOutput<'a> {
    board: &'a Board,
    size_m: (f64, f64),
    inner_corners: (u32, u32),
    markers: u32,
    file: &'a Path,
    png: Option<PngOutput<'a>>,
}

#[derive(Serialize)]
struct PngOutput<'a> {
    file: &'a Path,
    #[serde(flatten)]
    printed: PrintedBoard,
}

fn board(args: &BoardArgs) -> anyhow::Result<ExitCode> {
    let [sx, sy] = args.squares.0;
    let board = match args.kind {
        KindArg::Charuco => Board::charuco(
            sx,
            sy,
            args.square_size,
            args.marker_size.unwrap_or(args.square_size * 0.75),
            &args.dictionary,
        ),
        KindArg::Chessboard => Board::chessboard(sx, sy, args.square_size),
    }
    .context("invalid board (--squares, --square-size, --marker-size, --dictionary)")?;
    board
        .save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let printed = match &args.png {
        Some(path) => Some(
            save_board_png(path, &board, args.dpi, args.margin_mm / 1000.0)
                .with_context(|| format!("writing {}", path.display()))?,
        ),
        None => None,
    };
    let out = BoardOutput {
        board: &board,
        size_m: board.size_m(),
        inner_corners: board.inner_corners_xy(),
        markers: board.marker_count(),
        file: &args.out,
        png: args
            .png
            .as_deref()
            .zip(printed)
            .map(|(file, printed)| PngOutput { file, printed }),
    };
    if args.json {
        print_json(&out)?;
        return Ok(ExitCode::SUCCESS);
    }
    let (w, h) = board.size_m();
    let mut text = format!(
        "{}: pattern {:.0} × {:.0} mm, {}×{} inner corners",
        describe_board(&board),
        w * 1000.0,
        h * 1000.0,
        out.inner_corners.0,
        out.inner_corners.1
    );
    if board.kind == BoardKind::Charuco {
        text += &format!(
            ", {} markers of {:.1} mm",
            out.markers,
            board.marker_m.unwrap_or(0.0) * 1000.0
        );
    }
    text += &format!("\nwrote {}\n", args.out.display());
    if let Some(png) = &out.png {
        text += &format!(
            "wrote {}: {}×{} px at {} dpi = {:.0} × {:.0} mm with the margin; a square is {:.2} dots\n\
             Print at 100 % (no fit-to-page), glue it flat, measure a square and correct \
             square_m in {} if it differs.\n",
            png.file.display(),
            png.printed.width_px,
            png.printed.height_px,
            png.printed.dpi,
            png.printed.paper_mm.0,
            png.printed.paper_mm.1,
            png.printed.square_dots,
            args.out.display()
        );
    }
    print_text(&text)?;
    Ok(ExitCode::SUCCESS)
}

/// Images from a folder or a glob pattern.
fn image_source(label: &str, spec: &str) -> anyhow::Result<ImageFolder> {
    let path = Path::new(spec);
    if path.is_dir() {
        return ImageFolder::open(path).with_context(|| format!("reading images for {label}"));
    }
    let files: Vec<PathBuf> = glob::glob(spec)
        .with_context(|| format!("{spec:?} is neither a folder nor a valid glob pattern"))?
        .collect::<Result<_, _>>()
        .with_context(|| format!("listing {spec}"))?;
    if files.is_empty() {
        bail!("no files match {spec:?} (give a folder of images or a glob pattern)");
    }
    ImageFolder::from_files(&format!("{label} ({spec})"), files)
        .with_context(|| format!("reading images for {label}"))
}

/// The board file, with the file named in errors.
fn load_board(path: &Path) -> anyhow::Result<Board> {
    Board::load(path).with_context(|| format!("reading the board description {}", path.display()))
}

/// A progress bar over frames, or a spinner when their number is unknown.
fn frames_bar(total: Option<usize>, message: &str, hidden: bool) -> ProgressBar {
    match total {
        Some(n) => progress::bar(n as u64, message, "frames", hidden),
        None => {
            let bar = progress::bar(0, message, "frames", hidden);
            bar.set_style(
                ProgressStyle::with_template("{msg:24} {spinner} {pos} frames {per_sec}")
                    .unwrap_or_else(|_| ProgressStyle::default_spinner()),
            );
            bar
        }
    }
}

/// `dir/STEM.suffix` next to `out`.
fn beside(out: &Path, suffix: &str) -> PathBuf {
    let stem = out.file_stem().map_or_else(
        || "calibration".into(),
        |s| s.to_string_lossy().into_owned(),
    );
    out.with_file_name(format!("{stem}.{suffix}"))
}

/// The pictures of one camera's calibration; returns the files written.
fn write_pictures(
    report: &IntrinsicsReport,
    out: &Path,
    prefix: &str,
) -> anyhow::Result<Vec<PathBuf>> {
    let coverage = beside(out, &format!("{prefix}coverage.png"));
    save_png(&coverage, &coverage_png(report)?)
        .with_context(|| format!("writing {}", coverage.display()))?;
    let residuals = beside(out, &format!("{prefix}residuals.png"));
    save_png(&residuals, &residuals_png(report)?)
        .with_context(|| format!("writing {}", residuals.display()))?;
    Ok(vec![coverage, residuals])
}

#[derive(Serialize)]
struct IntrinsicsOutput<'a> {
    #[serde(flatten)]
    report: &'a IntrinsicsReport,
    rms_limit_px: f64,
    files: Vec<PathBuf>,
}

fn intrinsics(args: &IntrinsicsArgs) -> anyhow::Result<ExitCode> {
    let board = load_board(&args.board)?;
    let (source, camera): (Box<dyn FrameSource>, String) = match (&args.images, &args.recording) {
        (Some(spec), _) => {
            let camera = args.camera.clone().unwrap_or_else(|| "camera".into());
            (Box::new(image_source(&camera, spec)?), camera)
        }
        (None, Some(path)) => {
            let camera = args.camera.clone().context("--recording needs --camera")?;
            let source = RecordingStream::open(path, &camera)
                .with_context(|| format!("opening stream {camera} of {}", path.display()))?;
            (Box::new(source), camera)
        }
        (None, None) => bail!("give --images DIR|GLOB or --recording FILE --camera NAME"),
    };
    let bar = frames_bar(
        source.len_hint(),
        &format!("detecting ({camera})"),
        args.common.json,
    );
    let report = calibrate_intrinsics(
        source.as_ref(),
        &camera,
        &board,
        &args.common.options(),
        &|n| {
            bar.set_position(n as u64);
            if n as u64 >= bar.length().unwrap_or(u64::MAX) {
                progress::busy(&bar, "calibrating");
            }
        },
    );
    bar.finish_and_clear();
    let report =
        report.with_context(|| format!("calibrating {camera} with {}", args.board.display()))?;
    save_intrinsics(&args.out, &report)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let info = args
        .camera_info
        .clone()
        .unwrap_or_else(|| beside(&args.out, "camera_info.yaml"));
    save_camera_info(&info, &camera, &report.intrinsics)
        .with_context(|| format!("writing {}", info.display()))?;
    let mut files = vec![args.out.clone(), info];
    if !args.common.no_pictures {
        files.extend(write_pictures(&report, &args.out, "")?);
    }
    let out = IntrinsicsOutput {
        report: &report,
        rms_limit_px: rms_limit_px(report.intrinsics.size()),
        files,
    };
    if args.common.json {
        print_json(&out)?;
    } else {
        print_text(&intrinsics_text(&report, &out.files))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn intrinsics_text(report: &IntrinsicsReport, files: &[PathBuf]) -> String {
    let k = &report.intrinsics;
    let s = &report.std_dev;
    let (w, h) = k.size();
    let mut text = format!(
        "Intrinsics of {} from {}\n{}; {w}×{h} images: {} frames, board in {}, {} views used\n\n",
        report.camera,
        report.source,
        describe_board(&report.board),
        report.frames,
        report.detected,
        report.used
    );
    let d = k.distortion.to_array();
    let rows = vec![
        vec![
            "fx".into(),
            format!("{:.3}", k.fx),
            format!("{:.3}", s.fx),
            "px".into(),
        ],
        vec![
            "fy".into(),
            format!("{:.3}", k.fy),
            format!("{:.3}", s.fy),
            "px".into(),
        ],
        vec![
            "cx".into(),
            format!("{:.3}", k.cx),
            format!("{:.3}", s.cx),
            "px".into(),
        ],
        vec![
            "cy".into(),
            format!("{:.3}", k.cy),
            format!("{:.3}", s.cy),
            "px".into(),
        ],
        vec![
            "k1".into(),
            format!("{:.5}", d[0]),
            format!("{:.5}", s.distortion[0]),
            String::new(),
        ],
        vec![
            "k2".into(),
            format!("{:.5}", d[1]),
            format!("{:.5}", s.distortion[1]),
            String::new(),
        ],
        vec![
            "p1".into(),
            format!("{:.6}", d[2]),
            format!("{:.6}", s.distortion[2]),
            String::new(),
        ],
        vec![
            "p2".into(),
            format!("{:.6}", d[3]),
            format!("{:.6}", s.distortion[3]),
            String::new(),
        ],
        vec![
            "k3".into(),
            format!("{:.5}", d[4]),
            format!("{:.5}", s.distortion[4]),
            String::new(),
        ],
    ];
    text += &table(&["parameter", "value", "1σ", "unit"], rows, &[1, 2]);
    let c = &report.coverage;
    text += &format!(
        "\nRMS reprojection error {:.3} px (high above {:.2} px for {w}×{h})\n\
         coverage {:.0}% of {}×{} cells; corners by third, left/middle/right {:.0}/{:.0}/{:.0}%, \
         top/middle/bottom {:.0}/{:.0}/{:.0}%; largest tilt {:.0}°\n\n",
        report.rms_px,
        rms_limit_px((w, h)),
        c.fraction * 100.0,
        c.grid[0],
        c.grid[1],
        c.thirds_x[0] * 100.0,
        c.thirds_x[1] * 100.0,
        c.thirds_x[2] * 100.0,
        c.thirds_y[0] * 100.0,
        c.thirds_y[1] * 100.0,
        c.thirds_y[2] * 100.0,
        c.max_tilt_deg
    );
    let rows: Vec<Vec<String>> = report
        .views
        .iter()
        .filter(|v| matches!(v.status, ViewStatus::Used | ViewStatus::Outlier))
        .map(|v| {
            vec![
                v.source.clone(),
                v.corners.to_string(),
                status_name(v.status).into(),
                v.rms_px.map_or_else(String::new, |r| format!("{r:.3}")),
                v.tilt_deg.map_or_else(String::new, |t| format!("{t:.0}")),
            ]
        })
        .collect();
    text += &table(
        &["view", "corners", "status", "RMS px", "tilt °"],
        rows,
        &[1, 3, 4],
    );
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for v in &report.views {
        *counts.entry(status_name(v.status)).or_default() += 1;
    }
    let counts: Vec<String> = counts.iter().map(|(s, n)| format!("{n} {s}")).collect();
    text += &format!("views with the board: {}\n", counts.join(", "));
    text += &warnings_text(&report.warnings);
    for f in files {
        text += &format!("wrote {}\n", f.display());
    }
    text
}

fn status_name(status: ViewStatus) -> &'static str {
    match status {
        ViewStatus::Used => "used",
        ViewStatus::TooFewCorners => "too few corners",
        ViewStatus::Blurred => "blurred",
        ViewStatus::Moving => "moving",
        ViewStatus::Duplicate => "duplicate",
        ViewStatus::NotSelected => "not needed",
        ViewStatus::Outlier => "outlier",
    }
}

fn warnings_text(warnings: &[String]) -> String {
    if warnings.is_empty() {
        return "no warnings\n".into();
    }
    let mut text = String::from("warnings:\n");
    for w in warnings {
        text += &format!("  ! {w}\n");
    }
    text
}

/// `NAME=VALUE`.
fn split_named<'a>(flag: &str, spec: &'a str) -> anyhow::Result<(&'a str, &'a str)> {
    spec.split_once('=')
        .filter(|(n, v)| !n.is_empty() && !v.is_empty())
        .with_context(|| format!("{flag} {spec:?}: expected NAME=VALUE"))
}

#[derive(Serialize)]
struct RigOutput<'a> {
    #[serde(flatten)]
    report: &'a RigReport,
    files: Vec<PathBuf>,
}

fn rig(args: &RigArgs) -> anyhow::Result<ExitCode> {
    let board = load_board(&args.board)?;
    let source: Box<dyn RigSource> = match &args.recording {
        Some(path) => Box::new(
            RecordingRig::open(path).with_context(|| format!("opening {}", path.display()))?,
        ),
        None => {
            if args.images.len() < 2 {
                bail!(
                    "a rig needs images of at least two cameras: --images NAME=DIR|GLOB, once per camera"
                );
            }
            let mut cameras = Vec::new();
            for spec in &args.images {
                let (name, pattern) = split_named("--images", spec)?;
                cameras.push((
                    name.to_owned(),
                    image_source(name, pattern)?.files().to_vec(),
                ));
            }
            Box::new(
                ImagePairs::new(cameras)
                    .context("pairing the images by the numbers in their names")?,
            )
        }
    };
    let mut given = BTreeMap::new();
    for spec in &args.intrinsics {
        let (name, file) = split_named("--intrinsics", spec)?;
        let k = load_intrinsics(Path::new(file))
            .with_context(|| format!("reading the intrinsics of {name}"))?;
        given.insert(name.to_owned(), k);
    }
    let options = RigOptions {
        intrinsics: args.common.options(),
        refine: !args.no_refine,
        rig_id: args.rig_id.clone(),
        ..RigOptions::default()
    };
    let bar = frames_bar(
        source.len_hint(),
        "detecting (all cameras)",
        args.common.json,
    );
    let report = calibrate_rig(source.as_ref(), &board, &given, &options, &|n| {
        bar.set_position(n as u64);
        if n as u64 >= bar.length().unwrap_or(u64::MAX) {
            progress::busy(&bar, "calibrating");
        }
    });
    bar.finish_and_clear();
    let report = report.with_context(|| {
        format!(
            "calibrating the rig of {} with {}",
            source.describe(),
            args.board.display()
        )
    })?;
    save_rig(&args.out, &report.rig, Some(&report))
        .with_context(|| format!("writing {}", args.out.display()))?;
    let mut files = vec![args.out.clone()];
    if !args.common.no_pictures {
        for cam in &report.cameras {
            files.extend(write_pictures(cam, &args.out, &format!("{}.", cam.camera))?);
        }
    }
    if args.common.json {
        print_json(&RigOutput {
            report: &report,
            files,
        })?;
    } else {
        print_text(&rig_text(&report, &files))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn rig_text(report: &RigReport, files: &[PathBuf]) -> String {
    let mut text = format!("Rig {} from {}\n\n", report.rig.id, report.source);
    let reference = &report.rig.cameras[0].name;
    let rows: Vec<Vec<String>> = report
        .rig
        .cameras
        .iter()
        .enumerate()
        .map(|(i, cam)| {
            let k = &cam.intrinsics;
            let stage = report.cameras.iter().find(|c| c.camera == cam.name);
            let t = cam.camera_from_rig.translation_m();
            vec![
                cam.name.clone(),
                format!("{}×{}", k.width_px, k.height_px),
                format!("{:.2}", k.fx),
                format!("{:.2}", k.fy),
                format!("{:.2}", k.cx),
                format!("{:.2}", k.cy),
                stage.map_or_else(|| "device".into(), |s| s.used.to_string()),
                stage.map_or_else(String::new, |s| format!("{:.3}", s.rms_px)),
                report
                    .refined_rms_px
                    .get(i)
                    .map_or_else(String::new, |r| format!("{r:.3}")),
                format!("{:.4} {:.4} {:.4}", t.x, t.y, t.z),
                format!("{:.3}", cam.camera_from_rig.rotation().angle().to_degrees()),
            ]
        })
        .collect();
    text += &table(
        &[
            "camera",
            "size",
            "fx",
            "fy",
            "cx",
            "cy",
            "views",
            "RMS px",
            "joint RMS px",
            &format!("t_from_{reference} m"),
            "rotation °",
        ],
        rows,
        &[2, 3, 4, 5, 6, 7, 8, 10],
    );
    let rows: Vec<Vec<String>> = report
        .pairs
        .iter()
        .map(|p| {
            vec![
                format!("{}_from_{}", p.camera, p.reference),
                p.shared_views.to_string(),
                format!("{:.3}", p.stereo_rms_px),
                format!("{:.4}", p.baseline_m),
                format!("{:.3}", p.rotation_deg),
            ]
        })
        .collect();
    text += "\n";
    text += &table(
        &[
            "pair",
            "shared views",
            "stereo RMS px",
            "baseline m",
            "rotation °",
        ],
        rows,
        &[1, 2, 3, 4],
    );
    if report.refine_iterations > 0 {
        text += &format!(
            "joint refinement: {} iterations\n",
            report.refine_iterations
        );
    }
    let mut warnings = report.warnings.clone();
    for cam in &report.cameras {
        warnings.extend(cam.warnings.iter().map(|w| format!("{}: {w}", cam.camera)));
    }
    text += &warnings_text(&warnings);
    for f in files {
        text += &format!("wrote {}\n", f.display());
    }
    text
}
