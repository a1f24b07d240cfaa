//! `pokenet demo`: the whole pipeline on the virtual lab, as far as it exists today: film a
//! calibration board and calibrate the rig from it (checked against the lab's truth), then record
//! a few takes of different objects with the same rig, inspect them, label them (marker
//! tracking and joint fitting), compare the labels with the truth, pack the labelled takes
//! into a corpus (checked against the renderer's truth and verified), and train, evaluate and
//! run a small PokeNet on it.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use pokenet_calibration::{Board, RecordingRig, RigOptions, calibrate_rig, save_rig};
use pokenet_capture::{ColorEncoding, human_bytes};
use pokenet_sim::{Category, GroundTruth, Progress, SimConfig, simulate, truth_path};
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
    /// Seed of the rig (camera placement and lenses) shared by the board take and every object
    /// take, as in a real session.
    #[arg(long, default_value_t = 2)]
    pub rig_seed: u64,
    /// Poses the calibration board is held at.
    #[arg(long, default_value_t = 40)]
    pub board_poses: usize,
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

#[derive(Debug, Serialize)]
struct CalibrationSummary {
    board_take: PathBuf,
    rig_file: PathBuf,
    cameras: Vec<CameraCheck>,
    extrinsics: Vec<ExtrinsicCheck>,
    warnings: Vec<String>,
}

#[derive(Debug, Serialize)]
struct CameraCheck {
    camera: String,
    views: usize,
    rms_px: f64,
    fx_error_percent: f64,
    fy_error_percent: f64,
    cx_error_px: f64,
    cy_error_px: f64,
}

#[derive(Debug, Serialize)]
struct ExtrinsicCheck {
    transform: String,
    rotation_error_deg: f64,
    translation_error_mm: f64,
}

#[derive(Debug, Serialize)]
struct Summary {
    calibration: CalibrationSummary,
    takes: Vec<TakeSummary>,
    annotation: Vec<AnnotationSummary>,
    corpus: super::corpus::DemoCorpus,
    model: super::train::DemoModel,
}

/// One take's labels against the lab's truth (or why it has none).
#[derive(Debug, Serialize)]
struct AnnotationSummary {
    recording: PathBuf,
    labels: Option<PathBuf>,
    evaluation: Option<pokenet_annotate::TakeEval>,
    error: Option<String>,
}

/// Labels every take with the calibrated rig and compares the labels with the truth.
fn annotate_takes(
    args: &Args,
    takes: &[TakeSummary],
    rig_file: &std::path::Path,
) -> Vec<AnnotationSummary> {
    let bar = progress::bar(takes.len() as u64, "4/4 annotate takes", "takes", args.json);
    let out = takes
        .iter()
        .map(|t| {
            let stem = t
                .recording
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let dir = args.out.join("labels").join(stem);
            let result = super::annotate::label_one(
                &t.recording,
                Some(rig_file),
                None,
                None,
                &dir,
                &pokenet_annotate::AnnotateOptions::default(),
                &|_, _| {},
            )
            .and_then(|labels| {
                let truth = GroundTruth::load(&truth_path(&t.recording))?;
                Ok(pokenet_annotate::evaluate(&labels, &truth))
            });
            bar.inc(1);
            match result {
                Ok(evaluation) => AnnotationSummary {
                    recording: t.recording.clone(),
                    labels: Some(dir.join("labels.json")),
                    evaluation,
                    error: None,
                },
                Err(e) => AnnotationSummary {
                    recording: t.recording.clone(),
                    labels: None,
                    evaluation: None,
                    error: Some(format!("{e:#}")),
                },
            }
        })
        .collect();
    bar.finish_and_clear();
    out
}

fn annotation_text(rows: &[AnnotationSummary], labels_dir: &std::path::Path) -> String {
    let f = |v: Option<f64>, d: usize| v.map_or_else(|| "-".into(), |v| format!("{v:.d$}"));
    let mut table_rows = Vec::new();
    for r in rows {
        let name = r
            .recording
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if let Some(e) = &r.evaluation {
            for j in &e.joints {
                table_rows.push(vec![
                    name.clone(),
                    j.joint.clone(),
                    j.true_kind.to_string(),
                    j.kind.map_or_else(|| "missing".into(), |k| k.to_string()),
                    f(j.axis_deg, 2),
                    f(j.anchor_mm, 1),
                    f(j.state_error, 2),
                ]);
            }
        }
    }
    let mut text = format!(
        "labels against the virtual lab's truth (labels in {})\n",
        labels_dir.display()
    );
    text += &table(
        &[
            "TAKE",
            "JOINT",
            "TRUE",
            "LABELLED",
            "AXIS_ERR_DEG",
            "ANCHOR_ERR_MM",
            "STATE_ERR_DEG_MM",
        ],
        table_rows,
        &[4, 5, 6],
    );
    for r in rows {
        if let Some(err) = &r.error {
            text += &format!("  ! {err}\n");
        }
    }
    text
}

/// Films a board with the demo's rig, calibrates the rig from it and compares with the truth.
fn calibrate(args: &Args, dir: &std::path::Path) -> anyhow::Result<CalibrationSummary> {
    let board = Board::charuco(10, 7, 0.05, 0.0375, "DICT_4X4_50")?;
    let mut config = SimConfig::board(board.clone(), args.seed);
    config.rig_seed = Some(args.rig_seed);
    config.capture.fps = 5.0;
    config.capture.writer.color_encoding = ColorEncoding::Mono8;
    config.board_motion.poses = args.board_poses;
    let recording = dir.join("board.mcap");
    let bar = progress::bar(0, "1/4 simulate board", "frame sets", args.json);
    let report = simulate(&config, &recording, &|p: Progress| {
        bar.set_length(p.total);
        bar.set_position(p.done);
    })
    .with_context(|| format!("simulating {}", recording.display()))?;
    bar.finish_and_clear();
    let source = RecordingRig::open(&report.recording)?;
    let bar = progress::bar(
        report.frame_sets,
        "2/4 calibrate rig",
        "frame sets",
        args.json,
    );
    let rig = calibrate_rig(
        &source,
        &board,
        &Default::default(),
        &RigOptions::default(),
        &|n| {
            bar.set_position(n as u64);
            if n as u64 >= report.frame_sets {
                progress::busy(&bar, "2/4 calibrate rig");
            }
        },
    )
    .with_context(|| format!("calibrating the rig from {}", recording.display()))?;
    bar.finish_and_clear();
    let rig_file = dir.join("rig.yaml");
    save_rig(&rig_file, &rig.rig, Some(&rig))?;
    let truth = GroundTruth::load(&truth_path(&report.recording))?;
    let mut cameras = Vec::new();
    for stage in &rig.cameras {
        let ours = rig.rig.camera(&stage.camera)?.intrinsics;
        let theirs = truth.rig.camera(&stage.camera)?.intrinsics;
        cameras.push(CameraCheck {
            camera: stage.camera.clone(),
            views: stage.used,
            rms_px: stage.rms_px,
            fx_error_percent: (ours.fx / theirs.fx - 1.0) * 100.0,
            fy_error_percent: (ours.fy / theirs.fy - 1.0) * 100.0,
            cx_error_px: ours.cx - theirs.cx,
            cy_error_px: ours.cy - theirs.cy,
        });
    }
    let reference = &rig.rig.cameras[0].name;
    let mut extrinsics = Vec::new();
    for cam in &rig.rig.cameras[1..] {
        let ours = rig.rig.camera_from_camera(&cam.name, reference)?;
        let theirs = truth.rig.camera_from_camera(&cam.name, reference)?;
        let (angle, dist) = ours.distance_to(&theirs);
        extrinsics.push(ExtrinsicCheck {
            transform: format!("{}_from_{reference}", cam.name),
            rotation_error_deg: angle.to_degrees(),
            translation_error_mm: dist * 1000.0,
        });
    }
    Ok(CalibrationSummary {
        board_take: report.recording,
        rig_file,
        cameras,
        extrinsics,
        warnings: rig.warnings,
    })
}

fn calibration_text(c: &CalibrationSummary) -> String {
    let rows = c
        .cameras
        .iter()
        .map(|k| {
            vec![
                k.camera.clone(),
                k.views.to_string(),
                format!("{:.3}", k.rms_px),
                format!("{:+.3}", k.fx_error_percent),
                format!("{:+.3}", k.fy_error_percent),
                format!("{:+.2}", k.cx_error_px),
                format!("{:+.2}", k.cy_error_px),
            ]
        })
        .collect();
    let mut text = format!(
        "rig calibrated from {} into {} (errors against the virtual lab's truth)\n",
        c.board_take.display(),
        c.rig_file.display()
    );
    text += &table(
        &[
            "CAMERA",
            "VIEWS",
            "RMS_PX",
            "FX_ERR_%",
            "FY_ERR_%",
            "CX_ERR_PX",
            "CY_ERR_PX",
        ],
        rows,
        &[1, 2, 3, 4, 5, 6],
    );
    let rows = c
        .extrinsics
        .iter()
        .map(|e| {
            vec![
                e.transform.clone(),
                format!("{:.4}", e.rotation_error_deg),
                format!("{:.2}", e.translation_error_mm),
            ]
        })
        .collect();
    text += &table(&["TRANSFORM", "ROT_ERR_DEG", "TRANS_ERR_MM"], rows, &[1, 2]);
    for w in &c.warnings {
        text += &format!("  ! {w}\n");
    }
    text
}

/// Runs `pokenet demo`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let takes_dir = args.out.join("takes");
    let calibration_dir = args.out.join("calibration");
    for dir in [&takes_dir, &calibration_dir] {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating folder {}", dir.display()))?;
    }
    if !args.json {
        println!(
            "pokenet demo: a board take and the rig calibration into {}, then {} virtual-lab takes at {} fps into {}",
            calibration_dir.display(),
            args.takes,
            args.fps,
            takes_dir.display()
        );
    }
    let calibration = calibrate(args, &calibration_dir)?;
    if !args.json {
        print_text(&calibration_text(&calibration))?;
        println!();
    }
    let mut summaries = Vec::new();
    for i in 0..args.takes {
        let category = DEMO_CATEGORIES[i as usize % DEMO_CATEGORIES.len()];
        let seed = args.seed + u64::from(i);
        let mut config = SimConfig::object(category, seed);
        config.rig_seed = Some(args.rig_seed);
        config.capture.fps = args.fps;
        if !args.rgb {
            config.capture.writer.color_encoding = ColorEncoding::Mono8;
        }
        let recording = takes_dir.join(format!("{category}-{seed:04}_take001.mcap"));
        let bar = progress::bar(
            0,
            &format!("3/4 simulate {category}"),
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
        let truth = GroundTruth::load(&report.truth)?;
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
    let annotation = annotate_takes(args, &summaries, &calibration.rig_file);
    let corpus = super::corpus::demo_corpus(
        &takes_dir,
        &args.out.join("labels"),
        &args.out.join("corpus"),
        args.json,
    )?;
    let model =
        super::train::demo_model(&args.out.join("corpus"), &args.out.join("model"), args.json)?;
    if args.json {
        print_json(&Summary {
            calibration,
            takes: summaries,
            annotation,
            corpus,
            model,
        })?;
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
    println!();
    print_text(&annotation_text(&annotation, &args.out.join("labels")))?;
    println!();
    print_text(&super::corpus::demo_text(&corpus))?;
    println!();
    print_text(&super::train::demo_text(&model))?;
    println!(
        "next: `pokenet inspect {}` for the full report",
        summaries
            .first()
            .map(|s| s.recording.display().to_string())
            .unwrap_or_default()
    );
    Ok(ExitCode::SUCCESS)
}
