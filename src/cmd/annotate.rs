//! `pokenet annotate …`: label takes (marker tracking, joint fitting, labels and QA), in batches,
//! fit plain pose tracks, and compare labels with the virtual lab's truth.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, bail};
use pokenet_annotate::{
    AnnotateOptions, FitOptions, JointFit, JointKind, Labels, PoseTrack, TakeEval, annotate_take,
    evaluate, fit_joint,
};
use pokenet_capture::{META_CALIBRATED, ObjectDescription, Take};
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::{print_json, print_text, table};
use crate::progress;

/// Annotation.
#[derive(Debug, clap::Subcommand)]
pub enum Annotate {
    /// Label one take: track the markers, fit a joint per movable link, write `labels.json`,
    /// `states.csv`, `object.urdf` and QA pictures into `--out`.
    Take(TakeArgs),
    /// Label every take of a folder: parallel, resumable (labelled takes are skipped), one
    /// failing take never stops the others; `--shard I/N` splits the work across a job array.
    Batch(BatchArgs),
    /// Compare labels with the virtual lab's ground truth (`TAKE.truth.json`).
    Eval(EvalArgs),
    /// Fit a joint to each plain pose track (`x y z` or `x y z qx qy qz qw` per line, an optional
    /// leading time column in seconds): type, axis, anchor, states, range, uncertainties.
    Track(TrackArgs),
}

/// Options of `pokenet annotate track`.
#[derive(Debug, clap::Args)]
pub struct TrackArgs {
    /// Track files (`.log`, `.txt`, …); each is one link relative to its parent.
    #[arg(required = true)]
    pub tracks: Vec<PathBuf>,
    /// Folder for `STEM.fit.json` and `STEM.states.csv` per track.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Position noise assumed by the sample consensus, metres (the reference fitter's default
    /// is 5 mm).
    #[arg(long, default_value_t = FitOptions::default().consensus_sigma_position_m)]
    pub sigma_m: f64,
    /// Print the results as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet annotate take`.
#[derive(Debug, clap::Args)]
pub struct TakeArgs {
    /// The take (`.mcap`).
    #[arg(long)]
    pub recording: PathBuf,
    /// The rig calibration (`pokenet calib rig`'s file). Default: the take's own rig, when the
    /// take says it was recorded calibrated.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// The object description. Default: `OBJECT_ID.object.yaml` beside the recording.
    #[arg(long)]
    pub object: Option<PathBuf>,
    /// Folder for the labels and QA.
    #[arg(long, short)]
    pub out: PathBuf,
    /// A JSON or YAML file of annotation settings (`AnnotateOptions`: tracking, fitter, QA
    /// thresholds); the fields it leaves out keep their defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the labels' summary as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet annotate batch`.
#[derive(Debug, clap::Args)]
pub struct BatchArgs {
    /// Folder of takes (`*.mcap`).
    #[arg(long)]
    pub recordings: PathBuf,
    /// The rig calibration, for every take (default: each take's own calibrated rig).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Folder of object descriptions (`OBJECT_ID.object.yaml`; default: the recordings' folder).
    #[arg(long)]
    pub objects: Option<PathBuf>,
    /// Folder for the labels: one sub-folder per take.
    #[arg(long, short)]
    pub out: PathBuf,
    /// A JSON or YAML file of annotation settings (`AnnotateOptions`: tracking, fitter, QA
    /// thresholds); the fields it leaves out keep their defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Only every N-th take starting at I (`I/N`, 0 ≤ I < N), in name order: a job array's task
    /// I of N takes its share with no coordination.
    #[arg(long)]
    pub shard: Option<String>,
    /// Label takes again even if their labels exist.
    #[arg(long)]
    pub overwrite: bool,
    /// Takes labelled at once (default: one per CPU).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Print the summary as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet annotate eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Folder searched (recursively) for `labels.json`.
    #[arg(long)]
    pub labels: PathBuf,
    /// Folder with the takes' `TAKE.truth.json`.
    #[arg(long)]
    pub truth: PathBuf,
    /// Print the figures as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Runs `pokenet annotate …`.
pub fn run(annotate: &Annotate) -> anyhow::Result<ExitCode> {
    match annotate {
        Annotate::Take(args) => take(args),
        Annotate::Batch(args) => batch(args),
        Annotate::Eval(args) => eval(args),
        Annotate::Track(args) => track(args),
    }
}

/// The rig: the file given, else the take's own when it was recorded calibrated.
pub(crate) fn rig_for(recording: &Path, rig: Option<&Path>) -> anyhow::Result<pokenet_geom::Rig> {
    if let Some(path) = rig {
        return super::capture::read_rig(path);
    }
    let take = Take::open(recording).with_context(|| format!("opening {}", recording.display()))?;
    if take
        .session()
        .extra
        .get(META_CALIBRATED)
        .is_some_and(|v| v == "false")
    {
        bail!(
            "{} was recorded without a calibration (session {META_CALIBRATED}=false): give --rig rig.yaml from `pokenet calib rig`",
            recording.display()
        );
    }
    Ok(take.rig().clone())
}

/// The object description: the file given, else `OBJECT_ID.object.yaml` in `dir` (default the
/// recording's folder).
pub(crate) fn object_for(
    recording: &Path,
    object: Option<&Path>,
    dir: Option<&Path>,
) -> anyhow::Result<(PathBuf, ObjectDescription)> {
    let path = match object {
        Some(p) => p.to_owned(),
        None => {
            let take = Take::open(recording)
                .with_context(|| format!("opening {}", recording.display()))?;
            let id = take.session().object_id.clone();
            let dir = dir
                .map(Path::to_owned)
                .unwrap_or_else(|| recording.parent().unwrap_or(Path::new(".")).to_owned());
            let p = dir.join(format!("{id}.object.yaml"));
            if !p.exists() {
                bail!(
                    "no object description for {id:?}: {} does not exist (give --object)",
                    p.display()
                );
            }
            p
        }
    };
    let description =
        ObjectDescription::load(&path).with_context(|| format!("loading {}", path.display()))?;
    Ok((path, description))
}

/// Summary of one labelled take.
#[derive(Debug, Serialize)]
struct TakeSummary {
    recording: PathBuf,
    out: PathBuf,
    joints: Vec<JointSummary>,
    order: Vec<String>,
    warnings: Vec<String>,
}

#[derive(Debug, Serialize)]
struct JointSummary {
    name: String,
    kind: JointKind,
    axis: [f64; 3],
    anchor_m: [f64; 3],
    axis_sigma_deg: f64,
    anchor_sigma_mm: f64,
    observed_range: [f64; 2],
    residual_rms_mm: f64,
    outlier_fraction: f64,
    bic_margin: Option<f64>,
    corner_rms_px: Option<f64>,
    first_onset_ns: Option<u64>,
}

fn summary_of(recording: &Path, out: &Path, labels: &Labels) -> TakeSummary {
    TakeSummary {
        recording: recording.to_owned(),
        out: out.to_owned(),
        joints: labels
            .joints
            .iter()
            .map(|j| JointSummary {
                name: j.name.clone(),
                kind: j.kind,
                axis: j.axis,
                anchor_m: j.anchor_m,
                axis_sigma_deg: j.axis_sigma_deg,
                anchor_sigma_mm: j.anchor_sigma_mm,
                observed_range: j.observed_range,
                residual_rms_mm: j.residual_rms_mm,
                outlier_fraction: j.outlier_fraction,
                bic_margin: j.bic_margin,
                corner_rms_px: j.corner_rms_px,
                first_onset_ns: j.operations.first().map(|o| o.onset_ns),
            })
            .collect(),
        order: labels.order.clone(),
        warnings: labels.qa.warnings.clone(),
    }
}

/// Labels one take into `out` (files written atomically; `labels.json` last, so its presence
/// means the take is done).
pub(crate) fn label_one(
    recording: &Path,
    rig: Option<&Path>,
    object: Option<&Path>,
    objects_dir: Option<&Path>,
    out: &Path,
    options: &AnnotateOptions,
    progress: &dyn Fn(usize, usize),
) -> anyhow::Result<Labels> {
    let rig_model = rig_for(recording, rig)?;
    let (object_path, description) = object_for(recording, object, objects_dir)?;
    let result = annotate_take(
        recording,
        rig,
        &rig_model,
        &object_path,
        &description,
        options,
        progress,
    )
    .with_context(|| format!("annotating {}", recording.display()))?;
    std::fs::create_dir_all(out).with_context(|| format!("creating folder {}", out.display()))?;
    let labels = result.labels;
    write_atomic(&out.join("states.csv"), labels.to_csv().as_bytes())?;
    write_atomic(&out.join("object.urdf"), labels.to_urdf().as_bytes())?;
    let qa = out.join("qa");
    std::fs::create_dir_all(&qa).with_context(|| format!("creating folder {}", qa.display()))?;
    for (name, png) in
        pokenet_annotate::qa_pictures(&result.take, &rig_model, &labels, &result.tracking)?
    {
        write_atomic(&qa.join(name), &png)?;
    }
    let json = serde_json::to_vec_pretty(&labels).context("serialising the labels")?;
    write_atomic(&out.join("labels.json"), &json)?;
    Ok(labels)
}

fn labels_text(s: &TakeSummary) -> String {
    let rows = s
        .joints
        .iter()
        .map(|j| {
            let range = match j.kind {
                JointKind::Revolute => format!(
                    "{:.1}..{:.1}°",
                    j.observed_range[0].to_degrees(),
                    j.observed_range[1].to_degrees()
                ),
                _ => format!(
                    "{:.1}..{:.1} mm",
                    j.observed_range[0] * 1000.0,
                    j.observed_range[1] * 1000.0
                ),
            };
            vec![
                j.name.clone(),
                j.kind.to_string(),
                format!("{:+.3} {:+.3} {:+.3}", j.axis[0], j.axis[1], j.axis[2]),
                format!(
                    "{:.3} {:.3} {:.3}",
                    j.anchor_m[0], j.anchor_m[1], j.anchor_m[2]
                ),
                format!("{:.2}", j.axis_sigma_deg),
                format!("{:.1}", j.anchor_sigma_mm),
                range,
                format!("{:.2}", j.residual_rms_mm),
                format!("{:.1}", j.outlier_fraction * 100.0),
                j.bic_margin.map_or_else(String::new, |m| format!("{m:.0}")),
                j.corner_rms_px
                    .map_or_else(String::new, |r| format!("{r:.2}")),
            ]
        })
        .collect();
    let mut text = format!("{} → {}\n", s.recording.display(), s.out.display());
    text += &table(
        &[
            "joint",
            "type",
            "axis",
            "anchor m",
            "axis 1σ °",
            "anchor 1σ mm",
            "range",
            "RMS mm",
            "outliers %",
            "BIC margin",
            "corner RMS px",
        ],
        rows,
        &[4, 5, 7, 8, 9, 10],
    );
    text += &format!(
        "order of first operation: {}\n",
        if s.order.is_empty() {
            "none".into()
        } else {
            s.order.join(" → ")
        }
    );
    for w in &s.warnings {
        text += &format!("  ! {w}\n");
    }
    text
}

/// The annotation settings of `--config`, or the defaults.
pub(crate) fn read_options(path: Option<&Path>) -> anyhow::Result<AnnotateOptions> {
    path.map_or_else(
        || Ok(AnnotateOptions::default()),
        |path| super::read_settings(path, "annotation settings"),
    )
}

fn take(args: &TakeArgs) -> anyhow::Result<ExitCode> {
    let options = read_options(args.config.as_deref())?;
    let bar = progress::bar(0, "tracking markers", "frame sets", args.json);
    let labels = label_one(
        &args.recording,
        args.rig.as_deref(),
        args.object.as_deref(),
        None,
        &args.out,
        &options,
        &|done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        },
    );
    bar.finish_and_clear();
    let labels = labels?;
    let summary = summary_of(&args.recording, &args.out, &labels);
    if args.json {
        print_json(&summary)?;
    } else {
        print_text(&labels_text(&summary))?;
    }
    Ok(ExitCode::SUCCESS)
}

/// `I/N`.
pub(crate) fn parse_shard(text: &str) -> anyhow::Result<(usize, usize)> {
    let (i, n) = text
        .split_once('/')
        .with_context(|| format!("--shard {text:?}: expected I/N"))?;
    let i: usize = i
        .trim()
        .parse()
        .with_context(|| format!("--shard {text:?}: I is not a number"))?;
    let n: usize = n
        .trim()
        .parse()
        .with_context(|| format!("--shard {text:?}: N is not a number"))?;
    if n == 0 || i >= n {
        bail!("--shard {text:?}: expected 0 ≤ I < N");
    }
    Ok((i, n))
}

#[derive(Debug, Serialize)]
struct BatchRow {
    recording: PathBuf,
    status: &'static str,
    joints: usize,
    warnings: usize,
    reason: Option<String>,
}

/// One take of a batch: skipped when labelled, else labelled; an error becomes its row.
fn label_in_batch(recording: &Path, args: &BatchArgs, options: &AnnotateOptions) -> BatchRow {
    let stem = recording
        .file_stem()
        .map_or_else(|| "take".into(), |s| s.to_string_lossy().into_owned());
    let out = args.out.join(&stem);
    if !args.overwrite && out.join("labels.json").exists() {
        return BatchRow {
            recording: recording.to_owned(),
            status: "skipped",
            joints: 0,
            warnings: 0,
            reason: Some("labels exist".into()),
        };
    }
    match label_one(
        recording,
        args.rig.as_deref(),
        None,
        args.objects.as_deref(),
        &out,
        options,
        &|_, _| {},
    ) {
        Ok(l) => BatchRow {
            recording: recording.to_owned(),
            status: "labelled",
            joints: l.joints.len(),
            warnings: l.qa.warnings.len(),
            reason: None,
        },
        Err(e) => BatchRow {
            recording: recording.to_owned(),
            status: "failed",
            joints: 0,
            warnings: 0,
            reason: Some(format!("{e:#}")),
        },
    }
}

fn batch(args: &BatchArgs) -> anyhow::Result<ExitCode> {
    let options = read_options(args.config.as_deref())?;
    let mut takes: Vec<PathBuf> = std::fs::read_dir(&args.recordings)
        .with_context(|| format!("reading folder {}", args.recordings.display()))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    takes.sort();
    if let Some(shard) = &args.shard {
        let (i, n) = parse_shard(shard)?;
        takes = takes
            .into_iter()
            .enumerate()
            .filter(|(k, _)| k % n == i)
            .map(|(_, p)| p)
            .collect();
    }
    let bar = progress::bar(takes.len() as u64, "annotating takes", "takes", args.json);
    let rows = Mutex::new(Vec::new());
    // Takes in parallel on plain threads (tracking parallelises inside each take on rayon's
    // pool; rayon workers must not block waiting for it).
    let next = AtomicUsize::new(0);
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from))
        .clamp(1, takes.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    let Some(recording) = takes.get(k) else { break };
                    let row = label_in_batch(recording, args, &options);
                    bar.inc(1);
                    if let Ok(mut rows) = rows.lock() {
                        rows.push(row);
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut rows = rows.into_inner().unwrap_or_default();
    rows.sort_by(|a, b| a.recording.cmp(&b.recording));
    let failed = rows.iter().filter(|r| r.status == "failed").count();
    if args.json {
        print_json(&rows)?;
    } else {
        let table_rows = rows
            .iter()
            .map(|r| {
                vec![
                    r.recording.display().to_string(),
                    r.status.into(),
                    r.joints.to_string(),
                    r.warnings.to_string(),
                    r.reason.clone().unwrap_or_default(),
                ]
            })
            .collect();
        let mut text = table(
            &["take", "status", "joints", "warnings", "reason"],
            table_rows,
            &[2, 3],
        );
        text += &format!(
            "{} takes: {} labelled, {} skipped, {failed} failed; labels in {}\n",
            rows.len(),
            rows.iter().filter(|r| r.status == "labelled").count(),
            rows.iter().filter(|r| r.status == "skipped").count(),
            args.out.display()
        );
        print_text(&text)?;
    }
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// Aggregate figures of an evaluation.
#[derive(Debug, Serialize)]
struct EvalSummary {
    takes: usize,
    joints: usize,
    axis_deg_median: Option<f64>,
    axis_deg_p95: Option<f64>,
    anchor_mm_median: Option<f64>,
    state_deg_median: Option<f64>,
    state_mm_median: Option<f64>,
    /// The 95th percentiles of the joints' mean state errors: a joint whose states are off
    /// over a stretch of its take (a stitched link's hand-over) is one of a few.
    state_deg_p95: Option<f64>,
    state_mm_p95: Option<f64>,
    type_accuracy: f64,
    count_accuracy: f64,
    order_accuracy: Option<f64>,
    axis_within_2sigma: Option<f64>,
    anchor_within_2sigma: Option<f64>,
    /// Which of issue 4's accuracy goals these figures meet.
    goals: Goals,
    per_take: Vec<TakeEval>,
}

/// Issue 4's accuracy goals, each met or not.
#[derive(Debug, Serialize)]
struct Goals {
    /// At least 50 takes.
    takes: bool,
    /// Axis error median ≤ 0.3°, 95th percentile ≤ 1°.
    axis: bool,
    /// Anchor line distance median ≤ 2 mm.
    anchor: bool,
    /// State error median ≤ 0.3° (revolute) and ≤ 1 mm (prismatic).
    state: bool,
    /// Joint type, count and order all correct.
    structure: bool,
    /// The true error within 2σ for at least 90% of joints (axis and anchor).
    coverage: bool,
    /// All of them.
    all: bool,
}

impl Goals {
    fn of(s: &EvalSummary) -> Self {
        let le = |v: Option<f64>, max: f64| v.is_some_and(|v| v <= max);
        let full = |v: f64| (v - 1.0).abs() < 1e-12;
        let takes = s.takes >= 50;
        let axis = le(s.axis_deg_median, 0.3) && le(s.axis_deg_p95, 1.0);
        let anchor = le(s.anchor_mm_median, 2.0);
        let state = s.state_deg_median.is_none_or(|v| v <= 0.3)
            && s.state_mm_median.is_none_or(|v| v <= 1.0);
        let structure =
            full(s.type_accuracy) && full(s.count_accuracy) && s.order_accuracy.is_none_or(full);
        let coverage = s.axis_within_2sigma.is_some_and(|v| v >= 0.9)
            && s.anchor_within_2sigma.is_none_or(|v| v >= 0.9);
        Self {
            takes,
            axis,
            anchor,
            state,
            structure,
            coverage,
            all: takes && axis && anchor && state && structure && coverage,
        }
    }
}

fn percentile(values: &[f64], p: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.to_vec();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let k = ((v.len() - 1) as f64 * p).round() as usize;
    Some(v[k])
}

fn find_labels(dir: &Path, out: &mut Vec<PathBuf>) -> anyhow::Result<()> {
    for entry in
        std::fs::read_dir(dir).with_context(|| format!("reading folder {}", dir.display()))?
    {
        let path = entry?.path();
        if path.is_dir() {
            find_labels(&path, out)?;
        } else if path.file_name().is_some_and(|n| n == "labels.json") {
            out.push(path);
        }
    }
    Ok(())
}

/// Compares every labelled take under `labels_dir` with its truth in `truth_dir`.
fn evaluate_folder(labels_dir: &Path, truth_dir: &Path) -> anyhow::Result<EvalSummary> {
    let mut files = Vec::new();
    find_labels(labels_dir, &mut files)?;
    files.sort();
    if files.is_empty() {
        bail!("no labels.json under {}", labels_dir.display());
    }
    let mut evals = Vec::new();
    for file in &files {
        let labels: Labels = serde_json::from_slice(
            &std::fs::read(file).with_context(|| format!("reading {}", file.display()))?,
        )
        .with_context(|| format!("parsing {}", file.display()))?;
        let recording = labels
            .inputs
            .iter()
            .find(|i| i.role == "recording")
            .with_context(|| format!("{}: no recording among the inputs", file.display()))?;
        let stem = Path::new(&recording.path)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let truth_file = truth_dir.join(format!("{stem}.truth.json"));
        let truth = pokenet_sim::GroundTruth::load(&truth_file)
            .with_context(|| format!("reading the truth of {}", file.display()))?;
        let e = evaluate(&labels, &truth)
            .with_context(|| format!("{} is not an object take", truth_file.display()))?;
        evals.push(e);
    }
    Ok(summarise(&evals))
}

fn summarise(evals: &[TakeEval]) -> EvalSummary {
    let joints: Vec<_> = evals.iter().flat_map(|e| &e.joints).collect();
    let axis: Vec<f64> = joints.iter().filter_map(|j| j.axis_deg).collect();
    let anchor: Vec<f64> = joints.iter().filter_map(|j| j.anchor_mm).collect();
    let state_deg: Vec<f64> = joints
        .iter()
        .filter(|j| j.true_kind == JointKind::Revolute)
        .filter_map(|j| j.state_error)
        .collect();
    let state_mm: Vec<f64> = joints
        .iter()
        .filter(|j| j.true_kind == JointKind::Prismatic)
        .filter_map(|j| j.state_error)
        .collect();
    let within = |pairs: Vec<(f64, f64)>| {
        (!pairs.is_empty()).then(|| {
            pairs.iter().filter(|(e, s)| e <= &(2.0 * s)).count() as f64 / pairs.len() as f64
        })
    };
    let orders: Vec<bool> = evals.iter().filter_map(|e| e.order_ok).collect();
    let mut summary = EvalSummary {
        takes: evals.len(),
        joints: joints.len(),
        axis_deg_median: percentile(&axis, 0.5),
        axis_deg_p95: percentile(&axis, 0.95),
        anchor_mm_median: percentile(&anchor, 0.5),
        state_deg_median: percentile(&state_deg, 0.5),
        state_mm_median: percentile(&state_mm, 0.5),
        state_deg_p95: percentile(&state_deg, 0.95),
        state_mm_p95: percentile(&state_mm, 0.95),
        type_accuracy: joints
            .iter()
            .filter(|j| j.kind == Some(j.true_kind))
            .count() as f64
            / joints.len().max(1) as f64,
        count_accuracy: evals.iter().filter(|e| e.count_ok).count() as f64
            / evals.len().max(1) as f64,
        order_accuracy: (!orders.is_empty())
            .then(|| orders.iter().filter(|o| **o).count() as f64 / orders.len() as f64),
        axis_within_2sigma: within(
            joints
                .iter()
                .filter_map(|j| Some((j.axis_deg?, j.axis_sigma_deg?)))
                .collect(),
        ),
        anchor_within_2sigma: within(
            joints
                .iter()
                .filter_map(|j| Some((j.anchor_mm?, j.anchor_sigma_mm?)))
                .collect(),
        ),
        goals: Goals {
            takes: false,
            axis: false,
            anchor: false,
            state: false,
            structure: false,
            coverage: false,
            all: false,
        },
        per_take: evals.to_vec(),
    };
    summary.goals = Goals::of(&summary);
    summary
}

fn eval(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let summary = evaluate_folder(&args.labels, &args.truth)?;
    if args.json {
        print_json(&summary)?;
    } else {
        print_text(&eval_text(&summary))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn eval_text(s: &EvalSummary) -> String {
    let f = |v: Option<f64>, d: usize| v.map_or_else(|| "-".into(), |v| format!("{v:.d$}"));
    let rows = s
        .per_take
        .iter()
        .flat_map(|t| {
            t.joints.iter().map(move |j| {
                vec![
                    t.object_id.clone(),
                    j.joint.clone(),
                    j.true_kind.to_string(),
                    j.kind.map_or_else(|| "missing".into(), |k| k.to_string()),
                    f(j.axis_deg, 3),
                    f(j.axis_sigma_deg, 3),
                    f(j.anchor_mm, 2),
                    f(j.anchor_sigma_mm, 2),
                    f(j.state_error, 3),
                ]
            })
        })
        .collect();
    let mut text = table(
        &[
            "take",
            "joint",
            "true",
            "labelled",
            "axis err °",
            "axis 1σ °",
            "anchor err mm",
            "anchor 1σ mm",
            "state err °/mm",
        ],
        rows,
        &[4, 5, 6, 7, 8],
    );
    let pct = |v: Option<f64>| v.map_or_else(|| "-".into(), |v| format!("{:.1}%", v * 100.0));
    let met = |ok: bool| if ok { "yes" } else { "no" }.to_owned();
    let g = &s.goals;
    text += &table(
        &["figure", "value", "goal (issue 4)", "met"],
        vec![
            vec![
                "takes / joints".into(),
                format!("{} / {}", s.takes, s.joints),
                "≥ 50 takes".into(),
                met(g.takes),
            ],
            vec![
                "axis error median / p95".into(),
                format!("{} / {} °", f(s.axis_deg_median, 3), f(s.axis_deg_p95, 3)),
                "≤ 0.3 / ≤ 1 °".into(),
                met(g.axis),
            ],
            vec![
                "anchor line distance median".into(),
                format!("{} mm", f(s.anchor_mm_median, 2)),
                "≤ 2 mm".into(),
                met(g.anchor),
            ],
            vec![
                "state error median (revolute / prismatic)".into(),
                format!(
                    "{} ° / {} mm",
                    f(s.state_deg_median, 3),
                    f(s.state_mm_median, 2)
                ),
                "≤ 0.3 ° / ≤ 1 mm".into(),
                met(g.state),
            ],
            vec![
                "state error p95 (revolute / prismatic)".into(),
                format!("{} ° / {} mm", f(s.state_deg_p95, 3), f(s.state_mm_p95, 2)),
                "-".into(),
                "-".into(),
            ],
            vec![
                "type / count / order correct".into(),
                format!(
                    "{} / {} / {}",
                    pct(Some(s.type_accuracy)),
                    pct(Some(s.count_accuracy)),
                    pct(s.order_accuracy)
                ),
                "100% each".into(),
                met(g.structure),
            ],
            vec![
                "true error within 2σ (axis / anchor)".into(),
                format!(
                    "{} / {}",
                    pct(s.axis_within_2sigma),
                    pct(s.anchor_within_2sigma)
                ),
                "≥ 90% each".into(),
                met(g.coverage),
            ],
        ],
        &[],
    );
    text
}

/// What `annotate track` writes per track (schema `pokenet.track-fit` v1).
#[derive(Debug, Serialize)]
struct TrackFitFile<'a> {
    schema: &'static str,
    schema_version: u32,
    software: String,
    input: &'a Path,
    input_sha256: String,
    samples: usize,
    has_orientation: bool,
    fit: &'a JointFit,
}

/// One row of the summary; a failed track has `error`.
#[derive(Debug, Serialize)]
struct TrackResult {
    input: PathBuf,
    fit_file: Option<PathBuf>,
    kind: Option<JointKind>,
    axis: Option<[f64; 3]>,
    anchor_m: Option<[f64; 3]>,
    axis_sigma_deg: Option<f64>,
    anchor_sigma_mm: Option<f64>,
    range: Option<[f64; 2]>,
    residual_rms_mm: Option<f64>,
    outlier_fraction: Option<f64>,
    bic_margin: Option<f64>,
    operations: usize,
    error: Option<String>,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("writing {}", path.display()))?;
    std::io::Write::write_all(&mut tmp, bytes)
        .with_context(|| format!("writing {}", path.display()))?;
    tmp.persist(path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn fit_one(path: &Path, args: &TrackArgs) -> anyhow::Result<(PathBuf, JointFit)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let track = PoseTrack::load(path)?;
    let options = FitOptions {
        consensus_sigma_position_m: args.sigma_m,
        ..FitOptions::default()
    };
    let fit = fit_joint(&track, &options).with_context(|| format!("fitting {}", path.display()))?;
    let stem = path
        .file_stem()
        .map_or_else(|| "track".into(), |s| s.to_string_lossy().into_owned());
    // Tracks of one folder often share names (`001.log`): prefix the parent folder's name.
    let prefix = path
        .parent()
        .and_then(Path::file_name)
        .map(|p| format!("{}-", p.to_string_lossy()))
        .unwrap_or_default();
    let fit_file = args.out.join(format!("{prefix}{stem}.fit.json"));
    let file = TrackFitFile {
        schema: "pokenet.track-fit",
        schema_version: 1,
        software: format!("pokenet {}", env!("CARGO_PKG_VERSION")),
        input: path,
        input_sha256: format!("{:x}", Sha256::digest(&bytes)),
        samples: track.len(),
        has_orientation: track.has_orientation(),
        fit: &fit,
    };
    let json = serde_json::to_vec_pretty(&file).context("serialising the fit")?;
    write_atomic(&fit_file, &json)?;
    let unit = match fit.kind {
        JointKind::Revolute => "rad",
        JointKind::Prismatic => "m",
        JointKind::Rigid => "",
    };
    let mut csv = format!("sample,time_s,state_{unit},inlier\n");
    let times = track.timestamps_ns();
    for (i, (q, inlier)) in fit.states.iter().zip(&fit.inliers).enumerate() {
        let t = times.map_or_else(String::new, |t| format!("{:.9}", t[i] as f64 * 1e-9));
        csv += &format!("{i},{t},{q:.9},{}\n", u8::from(*inlier));
    }
    write_atomic(
        &args.out.join(format!("{prefix}{stem}.states.csv")),
        csv.as_bytes(),
    )?;
    Ok((fit_file, fit))
}

fn track(args: &TrackArgs) -> anyhow::Result<ExitCode> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating folder {}", args.out.display()))?;
    let mut results = Vec::new();
    for path in &args.tracks {
        let r = match fit_one(path, args) {
            Ok((fit_file, fit)) => TrackResult {
                input: path.clone(),
                fit_file: Some(fit_file),
                kind: Some(fit.kind),
                axis: fit
                    .axis
                    .map(|a| [a.direction.x, a.direction.y, a.direction.z]),
                anchor_m: fit.axis.map(|a| [a.anchor_m.x, a.anchor_m.y, a.anchor_m.z]),
                axis_sigma_deg: fit.axis.map(|a| a.axis_sigma_deg),
                anchor_sigma_mm: fit.axis.map(|a| a.anchor_sigma_mm),
                range: Some(fit.observed_range),
                residual_rms_mm: Some(fit.residual_rms_mm),
                outlier_fraction: Some(fit.outlier_fraction),
                bic_margin: fit.bic_margin,
                operations: fit.operations.len(),
                error: None,
            },
            // One bad file never stops the others; it is listed with its reason.
            Err(e) => TrackResult {
                input: path.clone(),
                fit_file: None,
                kind: None,
                axis: None,
                anchor_m: None,
                axis_sigma_deg: None,
                anchor_sigma_mm: None,
                range: None,
                residual_rms_mm: None,
                outlier_fraction: None,
                bic_margin: None,
                operations: 0,
                error: Some(format!("{e:#}")),
            },
        };
        results.push(r);
    }
    let failed = results.iter().filter(|r| r.error.is_some()).count();
    if args.json {
        print_json(&results)?;
    } else {
        let f =
            |v: Option<f64>, digits: usize| v.map_or_else(String::new, |v| format!("{v:.digits$}"));
        let rows = results
            .iter()
            .map(|r| {
                let range = r
                    .range
                    .zip(r.kind)
                    .map_or_else(String::new, |([a, b], k)| match k {
                        JointKind::Revolute => {
                            format!("{:.1}..{:.1}°", a.to_degrees(), b.to_degrees())
                        }
                        JointKind::Prismatic => format!("{:.1}..{:.1} mm", a * 1000.0, b * 1000.0),
                        JointKind::Rigid => String::new(),
                    });
                vec![
                    r.input.display().to_string(),
                    r.kind.map_or_else(|| "FAILED".into(), |k| k.to_string()),
                    r.axis.map_or_else(String::new, |a| {
                        format!("{:+.3} {:+.3} {:+.3}", a[0], a[1], a[2])
                    }),
                    f(r.axis_sigma_deg, 2),
                    f(r.anchor_sigma_mm, 1),
                    range,
                    f(r.residual_rms_mm, 2),
                    f(r.outlier_fraction.map(|o| o * 100.0), 1),
                    f(r.bic_margin, 0),
                    r.operations.to_string(),
                ]
            })
            .collect();
        let mut text = table(
            &[
                "track",
                "joint",
                "axis",
                "axis 1σ °",
                "anchor 1σ mm",
                "range",
                "RMS mm",
                "outliers %",
                "BIC margin",
                "ops",
            ],
            rows,
            &[3, 4, 6, 7, 8, 9],
        );
        for r in results.iter().filter(|r| r.error.is_some()) {
            text += &format!(
                "  ! {}: {}\n",
                r.input.display(),
                r.error.as_deref().unwrap_or_default()
            );
        }
        text += &format!(
            "{} tracks, {failed} failed; fits in {}\n",
            results.len(),
            args.out.display()
        );
        print_text(&text)?;
    }
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
