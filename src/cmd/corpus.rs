//! `pokenet corpus …`: pack annotated takes into the labelled corpus, merge shards, verify,
//! count, export to the official PokeNet layout, check crops against the virtual lab's truth.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use pokenet_corpus::{
    CLIPS_DIR, Clip, ClipEntry, CropOptions, Manifest, PackOptions, PackTiming, SETTINGS_KEY,
    SplitOptions, TakeSource, clip_rel_path, entry_of, quality_summary, settings_sha256,
    write_index,
};
use rayon::prelude::*;
use serde::Serialize;

use super::{print_json, print_text, table};
use crate::progress;

/// `pokenet corpus` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum CorpusCmd {
    /// Pack annotated takes into a corpus: one clip per take (parallel, resumable, atomic per
    /// clip; a failed take is reported and skipped).
    Pack(PackArgs),
    /// Build one corpus from the shards of `pack --shard I/N` (folders, or one shared folder).
    Merge(MergeArgs),
    /// Check a corpus: checksums, schema, finite values, counts, splits.
    Verify(VerifyArgs),
    /// Count a corpus: clips, frames, joints per category and split.
    Stats(StatsArgs),
    /// Export a corpus to another layout.
    Export(ExportArgs),
    /// Write labels made from the virtual lab's truth (for fixtures and tests of the corpus;
    /// the real labels come from `pokenet annotate`).
    TruthLabels(TruthLabelsArgs),
}

/// Options of `pokenet corpus pack`.
#[derive(Debug, clap::Args)]
pub struct PackArgs {
    /// Folder of takes (`*.mcap`).
    #[arg(long)]
    pub takes: PathBuf,
    /// Folder of labels: `LABELS/<take stem>/labels.json` (as `pokenet annotate batch` writes).
    #[arg(long)]
    pub labels: PathBuf,
    /// The corpus folder to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Points per frame (N).
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Frames per clip (T).
    #[arg(long, default_value_t = 12)]
    pub frames: usize,
    /// Seed of the point sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Margin around the object's region, metres.
    #[arg(long, default_value_t = CropOptions::default().margin_m)]
    pub margin: f64,
    /// Share of objects in `val`, percent.
    #[arg(long, default_value_t = 10.0)]
    pub val_percent: f64,
    /// Share of objects in `test`, percent.
    #[arg(long, default_value_t = 20.0)]
    pub test_percent: f64,
    /// A category held out (all its objects in `unseen`); repeatable.
    #[arg(long = "hold-out-category")]
    pub hold_out_categories: Vec<String>,
    /// An object held out (in `unseen`); repeatable.
    #[arg(long = "hold-out-object")]
    pub hold_out_objects: Vec<String>,
    /// Licence of the data, written to the manifest and the card.
    #[arg(long, default_value = "unspecified")]
    pub licence: String,
    /// Only takes `k` with `k mod N = I` (sorted by name); writes `manifest.shard-I-of-N.json`
    /// instead of the index files (`pokenet corpus merge` builds them).
    #[arg(long)]
    pub shard: Option<String>,
    /// Takes packed at once (default: the cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Pack clips again even where they exist with the same settings.
    #[arg(long)]
    pub overwrite: bool,
    /// Print the summary as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet corpus merge`.
#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// Shard folders (each with `manifest.shard-*.json` and `clips/`).
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
    /// The corpus folder to write (may be one of the shards).
    #[arg(long)]
    pub out: PathBuf,
    /// Print the summary as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet corpus verify`.
#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    /// The corpus folder.
    pub corpus: PathBuf,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet corpus stats`.
#[derive(Debug, clap::Args)]
pub struct StatsArgs {
    /// The corpus folder.
    pub corpus: PathBuf,
    /// Print the figures as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Export layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// The official PokeNet implementation's: `<category>_<index>/point_cloud_000000.pcd …`
    /// and `meta.json`.
    Official,
}

/// Options of `pokenet corpus export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The corpus folder.
    pub corpus: PathBuf,
    /// Layout.
    #[arg(long, value_enum)]
    pub format: ExportFormat,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Only clips of this split.
    #[arg(long)]
    pub split: Option<String>,
    /// Rows of `joint_params` (padded with -1) and columns of `joint_deltas` (padded with 0).
    #[arg(long, default_value_t = 6)]
    pub pad_joints: usize,
    /// Print the summary as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Options of `pokenet corpus truth-labels`.
#[derive(Debug, clap::Args)]
pub struct TruthLabelsArgs {
    /// Folder of virtual-lab takes (each with its `.truth.json`).
    #[arg(long)]
    pub takes: PathBuf,
    /// Output folder: `OUT/<take stem>/labels.json`.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs a `pokenet corpus` subcommand.
pub fn run(cmd: &CorpusCmd) -> anyhow::Result<ExitCode> {
    match cmd {
        CorpusCmd::Pack(a) => pack(a),
        CorpusCmd::Merge(a) => merge(a),
        CorpusCmd::Verify(a) => verify(a),
        CorpusCmd::Stats(a) => stats(a),
        CorpusCmd::Export(a) => export(a),
        CorpusCmd::TruthLabels(a) => truth_labels(a),
    }
}

fn list_takes(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut takes: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading folder {}", dir.display()))?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    takes.sort();
    Ok(takes)
}

/// One take's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct PackRow {
    /// The recording.
    pub recording: PathBuf,
    /// The clip id.
    pub clip_id: String,
    /// `packed`, `kept` (already there with the same settings) or `failed`.
    pub status: &'static str,
    /// Why it failed.
    pub reason: Option<String>,
    /// Where the time went (packed takes).
    pub timing: Option<PackTiming>,
    /// Kept points per frame, smallest (packed takes).
    pub kept_min: Option<usize>,
    /// Crop precision against the truth (virtual-lab takes).
    pub crop_precision: Option<f64>,
    /// Crop recall against the truth (virtual-lab takes).
    pub crop_recall: Option<f64>,
}

/// Packs (or keeps) one take's clip in `out`.
pub fn pack_one(
    source: &TakeSource,
    out: &Path,
    options: &PackOptions,
    splits: &SplitOptions,
    overwrite: bool,
) -> PackRow {
    let clip_id = source.clip_id();
    let file = out.join(clip_rel_path(&clip_id));
    let mut row = PackRow {
        recording: source.recording.clone(),
        clip_id: clip_id.clone(),
        status: "failed",
        reason: None,
        timing: None,
        kept_min: None,
        crop_precision: None,
        crop_recall: None,
    };
    let settings = settings_sha256(options, splits);
    if !overwrite
        && file.exists()
        && let Ok(clip) = Clip::read(&file)
        && clip.meta.extra.get(SETTINGS_KEY) == Some(&settings)
    {
        row.status = "kept";
        return row;
    }
    let result = pokenet_corpus::pack_take(source, splits, options).and_then(|mut packed| {
        let q = pokenet_corpus::check_against_truth(&mut packed, &source.labels)?;
        packed.clip.write(&file)?;
        Ok((packed.report, q))
    });
    match result {
        Ok((report, q)) => {
            row.status = "packed";
            row.timing = Some(report.timing);
            row.kept_min = report.counts.iter().map(|c| c.kept).min();
            row.crop_precision = q.map(|q| q.precision());
            row.crop_recall = q.map(|q| q.recall());
        }
        Err(e) => row.reason = Some(e.to_string()),
    }
    row
}

/// Reads the clips of `entries`' files (without their points) and makes the manifest.
fn index_of(
    root: &Path,
    ids: &[String],
    options: &PackOptions,
    splits: &SplitOptions,
    licence: &str,
) -> anyhow::Result<(Manifest, Vec<Clip>)> {
    let read: Vec<anyhow::Result<(ClipEntry, Clip)>> = ids
        .par_iter()
        .map(|id| {
            let file = root.join(clip_rel_path(id));
            let mut clip = Clip::read(&file)?;
            let entry = entry_of(&clip, &file)?;
            clip.points = Vec::new();
            clip.states = Vec::new();
            Ok((entry, clip))
        })
        .collect();
    let mut entries = Vec::new();
    let mut clips = Vec::new();
    for r in read {
        let (e, c) = r?;
        entries.push(e);
        clips.push(c);
    }
    clips.sort_by(|a, b| a.meta.clip_id.cmp(&b.meta.clip_id));
    let quality = quality_summary(&clips);
    Ok((
        Manifest::new(entries, options, splits, licence, quality),
        clips,
    ))
}

#[derive(Debug, Serialize)]
struct PackSummary {
    corpus: PathBuf,
    shard: Option<String>,
    takes: usize,
    packed: usize,
    kept: usize,
    failed: usize,
    rows: Vec<PackRow>,
    manifest: Option<PathBuf>,
}

fn shard_manifest_name(i: usize, n: usize) -> String {
    format!("manifest.shard-{i}-of-{n}.json")
}

fn pack(args: &PackArgs) -> anyhow::Result<ExitCode> {
    let options = PackOptions {
        frames: args.frames,
        points: args.points,
        seed: args.seed,
        crop: CropOptions {
            margin_m: args.margin,
            ..CropOptions::default()
        },
    };
    options.validate()?;
    let splits = SplitOptions {
        val_percent: args.val_percent,
        test_percent: args.test_percent,
        held_out_categories: args.hold_out_categories.clone(),
        held_out_objects: args.hold_out_objects.clone(),
        ..SplitOptions::default()
    };
    splits.validate()?;
    let mut takes = list_takes(&args.takes)?;
    let shard = args
        .shard
        .as_deref()
        .map(super::annotate::parse_shard)
        .transpose()?;
    if let Some((i, n)) = shard {
        takes = takes
            .into_iter()
            .enumerate()
            .filter(|(k, _)| k % n == i)
            .map(|(_, p)| p)
            .collect();
    }
    let clips_dir = args.out.join(CLIPS_DIR);
    std::fs::create_dir_all(&clips_dir)
        .with_context(|| format!("creating folder {}", clips_dir.display()))?;
    remove_temporaries(&clips_dir);
    let sources: Vec<TakeSource> = takes
        .iter()
        .map(|t| TakeSource {
            recording: t.clone(),
            labels: args
                .labels
                .join(t.file_stem().unwrap_or_default())
                .join("labels.json"),
        })
        .collect();
    let mut seen = BTreeMap::new();
    for s in &sources {
        if let Some(other) = seen.insert(s.clip_id(), s.recording.clone()) {
            bail!(
                "two takes give the clip id {:?}: {} and {}",
                s.clip_id(),
                other.display(),
                s.recording.display()
            );
        }
    }
    let bar = progress::bar(sources.len() as u64, "packing clips", "takes", args.json);
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from))
        .max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs)
        .build()
        .context("starting the worker threads")?;
    // Stop starting takes on Ctrl-C; clips already written stay (each is atomic).
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let _ = signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone());
    let mut rows: Vec<PackRow> = pool.install(|| {
        sources
            .par_iter()
            .map(|s| {
                if stop.load(Ordering::Relaxed) {
                    return PackRow {
                        recording: s.recording.clone(),
                        clip_id: s.clip_id(),
                        status: "failed",
                        reason: Some("interrupted".into()),
                        timing: None,
                        kept_min: None,
                        crop_precision: None,
                        crop_recall: None,
                    };
                }
                let row = pack_one(s, &args.out, &options, &splits, args.overwrite);
                if row.status == "failed" {
                    bar.suspend(|| {
                        if !args.json {
                            eprintln!(
                                "  ! {}: {}",
                                s.recording.display(),
                                row.reason.as_deref().unwrap_or("")
                            );
                        }
                    });
                }
                bar.inc(1);
                row
            })
            .collect()
    });
    bar.finish_and_clear();
    rows.sort_by(|a, b| a.recording.cmp(&b.recording));
    let ok: Vec<String> = rows
        .iter()
        .filter(|r| r.status != "failed")
        .map(|r| r.clip_id.clone())
        .collect();
    let (manifest, clips) = index_of(&args.out, &ok, &options, &splits, &args.licence)?;
    let manifest_file = match shard {
        Some((i, n)) => {
            let f = args.out.join(shard_manifest_name(i, n));
            pokenet_corpus::write_atomic(&f, &manifest.to_json())?;
            f
        }
        None => {
            write_index(&args.out, &manifest, &clips)?;
            args.out.join(pokenet_corpus::MANIFEST_FILE)
        }
    };
    let count = |s: &str| rows.iter().filter(|r| r.status == s).count();
    let summary = PackSummary {
        corpus: args.out.clone(),
        shard: args.shard.clone(),
        takes: rows.len(),
        packed: count("packed"),
        kept: count("kept"),
        failed: count("failed"),
        manifest: Some(manifest_file),
        rows,
    };
    let code = if summary.failed > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    };
    if args.json {
        print_json(&summary)?;
    } else {
        print_text(&pack_text(&summary, &manifest))?;
    }
    Ok(code)
}

/// Removes the temporary files a killed run left (clips are written as `.tmp-*`, then renamed).
fn remove_temporaries(dir: &Path) {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.filter_map(Result::ok) {
            if e.file_name().to_string_lossy().starts_with(".tmp-") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{:.1}", v * 100.0))
}

fn pack_text(s: &PackSummary, m: &Manifest) -> String {
    let rows = s
        .rows
        .iter()
        .map(|r| {
            vec![
                r.clip_id.clone(),
                r.status.to_owned(),
                r.kept_min.map_or_else(|| "-".into(), |k| k.to_string()),
                pct(r.crop_precision),
                pct(r.crop_recall),
                r.timing
                    .map_or_else(|| "-".into(), |t| format!("{:.2}", t.total_s())),
            ]
        })
        .collect();
    let mut text = table(
        &[
            "CLIP",
            "STATUS",
            "KEPT_MIN",
            "ON_OBJECT_OR_HAND_%",
            "OBJECT_KEPT_%",
            "SECONDS",
        ],
        rows,
        &[2, 3, 4, 5],
    );
    for r in &s.rows {
        if let Some(reason) = &r.reason {
            text += &format!("  ! {}: {reason}\n", r.recording.display());
        }
    }
    text += &format!(
        "{} takes: {} packed, {} already there, {} failed; corpus {} ({} clips{}; crop against the virtual lab's truth: {} % on object or hand, {} % of the object kept)\n",
        s.takes,
        s.packed,
        s.kept,
        s.failed,
        s.corpus.display(),
        m.clips.len(),
        s.shard
            .as_ref()
            .map(|sh| format!(", shard {sh}: run `pokenet corpus merge` next"))
            .unwrap_or_default(),
        pct(m.quality.crop_precision),
        pct(m.quality.crop_recall),
    );
    text
}

fn merge(args: &MergeArgs) -> anyhow::Result<ExitCode> {
    let mut ids: BTreeMap<String, PathBuf> = BTreeMap::new();
    let mut settings: Option<(Manifest, PathBuf)> = None;
    let mut found = 0;
    for dir in &args.shards {
        let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading folder {}", dir.display()))?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("manifest.shard-") && n.ends_with(".json"))
            })
            .collect();
        names.sort();
        for file in names {
            found += 1;
            let m = Manifest::load(&file)?;
            if let Some((first, first_file)) = &settings
                && (first.pack != m.pack
                    || first.splits.options != m.splits.options
                    || first.licence != m.licence)
            {
                bail!(
                    "{} was packed with other settings than {} (pack, splits or licence differ)",
                    file.display(),
                    first_file.display()
                );
            }
            for e in &m.clips {
                let src = dir.join(&e.path);
                if let Some(other) = ids.insert(e.id.clone(), src.clone())
                    && other != src
                {
                    bail!(
                        "clip {:?} is in two shards: {} and {}",
                        e.id,
                        other.display(),
                        src.display()
                    );
                }
            }
            if settings.is_none() {
                settings = Some((m, file));
            }
        }
    }
    let Some((first, _)) = settings else {
        bail!("no manifest.shard-*.json in {:?}", args.shards);
    };
    let clips_dir = args.out.join(CLIPS_DIR);
    std::fs::create_dir_all(&clips_dir)
        .with_context(|| format!("creating folder {}", clips_dir.display()))?;
    for (id, src) in &ids {
        let dst = args.out.join(clip_rel_path(id));
        if dst != *src && !same_file(src, &dst) {
            let bytes = std::fs::read(src).with_context(|| format!("reading {}", src.display()))?;
            pokenet_corpus::write_atomic(&dst, &bytes)?;
        }
    }
    let ids: Vec<String> = ids.into_keys().collect();
    let (manifest, clips) = index_of(
        &args.out,
        &ids,
        &first.pack,
        &first.splits.options,
        &first.licence,
    )?;
    write_index(&args.out, &manifest, &clips)?;
    if args.json {
        print_json(&manifest)?;
    } else {
        println!(
            "merged {found} shard manifests: {} clips into {}",
            manifest.clips.len(),
            args.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

fn truth_labels(args: &TruthLabelsArgs) -> anyhow::Result<ExitCode> {
    let takes = list_takes(&args.takes)?;
    for t in &takes {
        let truth = pokenet_sim::GroundTruth::load(&pokenet_sim::truth_path(t))?;
        let stream = truth
            .rig
            .depth_camera()
            .map(|c| c.name.clone())
            .context("the rig has no depth camera")?;
        let labels = pokenet_corpus::labels_from_truth(&truth, &stream)?;
        let dir = args.out.join(t.file_stem().unwrap_or_default());
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("creating folder {}", dir.display()))?;
        let json = serde_json::to_vec_pretty(&labels).context("serialising the labels")?;
        pokenet_corpus::write_atomic(&dir.join("labels.json"), &json)?;
    }
    println!(
        "labels from the truth of {} takes in {} (fixtures: not the annotation chain)",
        takes.len(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn verify(args: &VerifyArgs) -> anyhow::Result<ExitCode> {
    let report = pokenet_corpus::verify(&args.corpus)?;
    if args.json {
        print_json(&report)?;
    } else {
        let rows = report
            .problems
            .iter()
            .map(|p| vec![p.file.clone(), p.field.clone(), p.reason.clone()])
            .collect::<Vec<_>>();
        if !rows.is_empty() {
            print_text(&table(&["FILE", "FIELD", "PROBLEM"], rows, &[]))?;
        }
        println!(
            "{}: {} files checksummed, {} clips checked, {} problems{}",
            args.corpus.display(),
            report.files_checked,
            report.clips_checked,
            report.problems.len(),
            if report.ok() {
                ": the corpus is sound"
            } else {
                ""
            }
        );
    }
    Ok(if report.ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn stats(args: &StatsArgs) -> anyhow::Result<ExitCode> {
    let s = pokenet_corpus::stats(&args.corpus)?;
    if args.json {
        print_json(&s)?;
        return Ok(ExitCode::SUCCESS);
    }
    let splits: Vec<String> = s.splits.keys().cloned().collect();
    let mut header = vec!["CATEGORY", "OBJECTS", "CLIPS"];
    header.extend(splits.iter().map(String::as_str));
    header.extend(["REVOLUTE", "PRISMATIC"]);
    let rows = s
        .categories
        .iter()
        .map(|c| {
            let mut row = vec![c.name.clone(), c.objects.to_string(), c.clips.to_string()];
            row.extend(
                splits
                    .iter()
                    .map(|sp| c.by_split.get(sp).copied().unwrap_or(0).to_string()),
            );
            row.extend([c.revolute.to_string(), c.prismatic.to_string()]);
            row
        })
        .collect();
    let right: Vec<usize> = (1..header.len()).collect();
    print_text(&table(&header, rows, &right))?;
    let f = |v: Option<f64>, d: usize| v.map_or_else(|| "-".into(), |v| format!("{v:.d$}"));
    println!(
        "{} clips of {} objects, T = {} frames × N = {} points ({} frames, {}); joints per clip {:?}; mean range {} ° revolute, {} cm prismatic; mean clip {} s",
        s.clips,
        s.objects,
        s.frames_per_clip,
        s.points_per_frame,
        s.frames,
        pokenet_capture::human_bytes(s.bytes),
        s.joints_per_clip,
        f(s.revolute_range_deg_mean, 1),
        f(s.prismatic_range_cm_mean, 1),
        f(s.clip_duration_s_mean, 1)
    );
    if s.quality.clips_checked > 0 {
        println!(
            "against the virtual lab's truth ({} clips): {} % of kept points on the object or the hand, {} % of the object's visible points kept",
            s.quality.clips_checked,
            pct(s.quality.crop_precision),
            pct(s.quality.crop_recall)
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn export(args: &ExportArgs) -> anyhow::Result<ExitCode> {
    match args.format {
        ExportFormat::Official => {
            let report = pokenet_corpus::export_official(
                &args.corpus,
                &args.out,
                args.split.as_deref(),
                args.pad_joints,
            )?;
            if args.json {
                print_json(&report)?;
            } else {
                println!(
                    "{} clips in the official layout in {} ({} files: <category>_<index>/point_cloud_*.pcd, meta.json; splits.json, clips.json)",
                    report.folders.len(),
                    args.out.display(),
                    report.files
                );
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Options of `pokenet bench corpus`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Category of the object filmed.
    #[arg(long, default_value = "microwave")]
    pub category: String,
    /// Seconds of demonstration (at 30 fps, the default rig: 848×480 depth).
    #[arg(long, default_value_t = 6.0)]
    pub seconds: f64,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Clips packed per measurement.
    #[arg(long, default_value_t = 6)]
    pub clips: usize,
    /// Points per frame (N).
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Frames per clip (T).
    #[arg(long, default_value_t = 12)]
    pub frames: usize,
    /// Print the figures as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct BenchReport {
    take: String,
    take_bytes: u64,
    frame_sets: u64,
    frames_per_clip: usize,
    points_per_frame: usize,
    clips: usize,
    threads: usize,
    one_thread_clips_per_s: f64,
    all_threads_clips_per_s: f64,
    /// Mean seconds per clip on one thread, by stage.
    stages_s: Vec<(String, f64)>,
    clip_bytes: u64,
}

/// `pokenet bench corpus`: clips per second of `pack_take` (and the clip's write with its
/// checksum) on a virtual-lab take with truth labels, on one thread and on all, and where the
/// time goes.
pub fn bench(args: &BenchArgs) -> anyhow::Result<ExitCode> {
    let category: pokenet_sim::Category = args
        .category
        .parse()
        .map_err(|e| anyhow::anyhow!("--category {}: {e}", args.category))?;
    let dir = tempfile::tempdir().context("creating a temporary folder")?;
    let mut config = pokenet_sim::SimConfig::object(category, args.seed);
    config.capture.fps = 30.0;
    config.capture.max_duration_s = args.seconds;
    config.capture.writer.color_encoding = pokenet_capture::ColorEncoding::Mono8;
    let recording = dir.path().join(format!("{category}-bench.mcap"));
    let bar = progress::bar(0, "simulating the take", "frame sets", args.json);
    let report = pokenet_sim::simulate(&config, &recording, &|p: pokenet_sim::Progress| {
        bar.set_length(p.total);
        bar.set_position(p.done);
    })?;
    bar.finish_and_clear();
    let truth = pokenet_sim::GroundTruth::load(&report.truth)?;
    let stream = truth
        .rig
        .depth_camera()
        .map(|c| c.name.clone())
        .context("the rig has no depth camera")?;
    let labels = pokenet_corpus::labels_from_truth(&truth, &stream)?;
    let labels_file = dir.path().join("labels.json");
    pokenet_corpus::write_atomic(&labels_file, &serde_json::to_vec(&labels)?)?;
    let source = TakeSource {
        recording: report.recording.clone(),
        labels: labels_file,
    };
    let options = PackOptions {
        frames: args.frames,
        points: args.points,
        ..PackOptions::default()
    };
    let splits = SplitOptions::default();
    let out = dir.path().join("clips");
    std::fs::create_dir_all(&out).context("creating the clips folder")?;
    // One clip: pack, write with its checksum.
    let one = |k: usize| -> anyhow::Result<(PackTiming, f64, u64)> {
        let packed = pokenet_corpus::pack_take(&source, &splits, &options)?;
        let t = std::time::Instant::now();
        let file = out.join(format!("clip-{k}.safetensors"));
        packed.clip.write(&file)?;
        pokenet_corpus::sha256_file(&file)?;
        let bytes = std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0);
        Ok((packed.report.timing, t.elapsed().as_secs_f64(), bytes))
    };
    one(usize::MAX)?; // warm the page cache
    let bar = progress::bar(2 * args.clips as u64, "packing clips", "clips", args.json);
    let t = std::time::Instant::now();
    let mut timings = Vec::new();
    for k in 0..args.clips {
        timings.push(one(k)?);
        bar.inc(1);
    }
    let one_s = t.elapsed().as_secs_f64();
    let threads = rayon::current_num_threads();
    let t = std::time::Instant::now();
    (0..args.clips)
        .into_par_iter()
        .map(|k| {
            let r = one(args.clips + k);
            bar.inc(1);
            r.map(|_| ())
        })
        .collect::<anyhow::Result<Vec<()>>>()?;
    let all_s = t.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let n = timings.len() as f64;
    let mean = |f: &dyn Fn(&(PackTiming, f64, u64)) -> f64| timings.iter().map(f).sum::<f64>() / n;
    let r = BenchReport {
        take: format!("{category}, {:.1} s at 30 fps", args.seconds),
        take_bytes: std::fs::metadata(&report.recording)
            .map(|m| m.len())
            .unwrap_or(0),
        frame_sets: report.frame_sets,
        frames_per_clip: args.frames,
        points_per_frame: args.points,
        clips: args.clips,
        threads,
        one_thread_clips_per_s: args.clips as f64 / one_s,
        all_threads_clips_per_s: args.clips as f64 / all_s,
        stages_s: vec![
            ("labels + open take".into(), mean(&|x| x.0.open_s)),
            ("read + decode MCAP".into(), mean(&|x| x.0.read_s)),
            ("back-project".into(), mean(&|x| x.0.backproject_s)),
            ("plan region + crop".into(), mean(&|x| x.0.crop_s)),
            ("sample + labels".into(), mean(&|x| x.0.assemble_s)),
            ("write + sha256".into(), mean(&|x| x.1)),
        ],
        clip_bytes: timings.first().map_or(0, |x| x.2),
    };
    if args.json {
        print_json(&r)?;
        return Ok(ExitCode::SUCCESS);
    }
    let total: f64 = r.stages_s.iter().map(|(_, s)| s).sum();
    let rows = r
        .stages_s
        .iter()
        .map(|(name, s)| {
            vec![
                name.clone(),
                format!("{:.1}", s * 1000.0),
                format!("{:.0}", s / total.max(1e-12) * 100.0),
            ]
        })
        .collect();
    println!(
        "pack one clip (T = {}, N = {}) from a {} take ({} frame sets, {}), clip file {}",
        r.frames_per_clip,
        r.points_per_frame,
        r.take,
        r.frame_sets,
        pokenet_capture::human_bytes(r.take_bytes),
        pokenet_capture::human_bytes(r.clip_bytes)
    );
    print_text(&table(&["STAGE", "MS_PER_CLIP", "SHARE_%"], rows, &[1, 2]))?;
    println!(
        "{:.2} clips/s on one thread, {:.2} clips/s on {} threads ({} clips each)",
        r.one_thread_clips_per_s, r.all_threads_clips_per_s, r.threads, r.clips
    );
    Ok(ExitCode::SUCCESS)
}

/// What `pokenet demo` reports of its corpus.
#[derive(Debug, Serialize)]
pub struct DemoCorpus {
    /// The corpus folder.
    pub corpus: PathBuf,
    /// Per take.
    pub rows: Vec<PackRow>,
    /// Problems `verify` found (none: sound).
    pub problems: usize,
    /// Crop precision against the truth, all clips.
    pub crop_precision: Option<f64>,
    /// Crop recall against the truth, all clips.
    pub crop_recall: Option<f64>,
}

/// `pokenet demo`'s corpus step: packs the labelled takes (the labels of the annotation
/// chain) into `out`, writes the index files and verifies the corpus.
pub fn demo_corpus(
    takes: &Path,
    labels: &Path,
    out: &Path,
    json: bool,
) -> anyhow::Result<DemoCorpus> {
    let options = PackOptions::default();
    let splits = SplitOptions::default();
    std::fs::create_dir_all(out.join(CLIPS_DIR))
        .with_context(|| format!("creating folder {}", out.display()))?;
    let recordings = list_takes(takes)?;
    let bar = progress::bar(recordings.len() as u64, "pack the corpus", "takes", json);
    let rows: Vec<PackRow> = recordings
        .par_iter()
        .map(|t| {
            let source = TakeSource {
                recording: t.clone(),
                labels: labels
                    .join(t.file_stem().unwrap_or_default())
                    .join("labels.json"),
            };
            let row = pack_one(&source, out, &options, &splits, false);
            bar.inc(1);
            row
        })
        .collect();
    bar.finish_and_clear();
    let ids: Vec<String> = rows
        .iter()
        .filter(|r| r.status != "failed")
        .map(|r| r.clip_id.clone())
        .collect();
    let (manifest, clips) = index_of(out, &ids, &options, &splits, "unspecified (virtual lab)")?;
    write_index(out, &manifest, &clips)?;
    let report = pokenet_corpus::verify(out)?;
    Ok(DemoCorpus {
        corpus: out.to_owned(),
        rows,
        problems: report.problems.len(),
        crop_precision: manifest.quality.crop_precision,
        crop_recall: manifest.quality.crop_recall,
    })
}

/// The demo's corpus table.
#[must_use]
pub fn demo_text(c: &DemoCorpus) -> String {
    let rows = c
        .rows
        .iter()
        .map(|r| {
            vec![
                r.clip_id.clone(),
                r.status.to_owned(),
                pct(r.crop_precision),
                pct(r.crop_recall),
            ]
        })
        .collect();
    let mut text = format!("corpus of the labelled takes in {}\n", c.corpus.display());
    text += &table(
        &["CLIP", "STATUS", "ON_OBJECT_OR_HAND_%", "OBJECT_KEPT_%"],
        rows,
        &[2, 3],
    );
    for r in &c.rows {
        if let Some(reason) = &r.reason {
            text += &format!("  ! {reason}\n");
        }
    }
    text += &format!(
        "verify: {} problems; crop against the virtual lab's truth: {} % of kept points on the object or the hand, {} % of the object's visible points kept\n",
        c.problems,
        pct(c.crop_precision),
        pct(c.crop_recall)
    );
    text
}
