//! `pokenet predict`: the ordered joints of a clip, an annotated take or a raw take, as JSON and
//! URDF.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use pokenet_annotate::annotate_take;
use pokenet_model::backend::{Device, predict_clip_on, predict_labelled_take_on, predict_take_on};
use pokenet_model::files::{write_atomic, write_json};
use pokenet_model::inference::Prediction;

use super::{print_json, print_text, table};
use crate::progress;

/// Options of `pokenet predict`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The run folder written by `pokenet train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A corpus clip (`.safetensors`).
    #[arg(
        long,
        required_unless_present = "recording",
        conflicts_with = "recording"
    )]
    pub clip: Option<PathBuf>,
    /// A take (`.mcap`), packed in memory as `pokenet corpus pack` does. With `--labels` the crop
    /// uses those labels; without, the take is first annotated in-process as `pokenet annotate
    /// take` does (its rig calibration and object description are needed, no labels).
    #[arg(long)]
    pub recording: Option<PathBuf>,
    /// The take's `labels.json` (with `--recording`: the crop uses its anchors).
    #[arg(long, requires = "recording")]
    pub labels: Option<PathBuf>,
    /// Raw take: the rig calibration (`pokenet calib rig`'s file). Default: the take's own rig,
    /// when the take says it was recorded calibrated.
    #[arg(long, requires = "recording", conflicts_with = "labels")]
    pub rig: Option<PathBuf>,
    /// Raw take: the object description. Default: `OBJECT_ID.object.yaml` beside the recording.
    #[arg(long, requires = "recording", conflicts_with = "labels")]
    pub object: Option<PathBuf>,
    /// Raw take: a JSON or YAML file of annotation settings (`AnnotateOptions`).
    #[arg(long, requires = "recording", conflicts_with = "labels")]
    pub annotate_config: Option<PathBuf>,
    /// Where to write the prediction (JSON).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the joints as URDF.
    #[arg(long)]
    pub urdf: Option<PathBuf>,
    /// `cpu`, or `cuda[:N]` in builds with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Print the prediction as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Annotates a raw take in memory (marker tracking and joint fitting, as `pokenet annotate take`
/// does, without writing labels or QA) and predicts on the clip packed with those labels.
fn predict_raw_take(args: &Args, device: Device, take: &Path) -> anyhow::Result<Prediction> {
    let options = super::annotate::read_options(args.annotate_config.as_deref())?;
    let rig = super::annotate::rig_for(take, args.rig.as_deref())?;
    let (object_path, description) =
        super::annotate::object_for(take, args.object.as_deref(), None)?;
    let bar = progress::bar(0, "tracking markers", "frame sets", args.json);
    let annotation = annotate_take(
        take,
        args.rig.as_deref(),
        &rig,
        &object_path,
        &description,
        &options,
        &|done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        },
    );
    bar.finish_and_clear();
    let labels = annotation
        .with_context(|| format!("annotating {} (for the crop)", take.display()))?
        .labels;
    let origin = PathBuf::from(format!(
        "{} (labels made in memory by annotation)",
        take.display()
    ));
    Ok(predict_labelled_take_on(
        device,
        &args.checkpoint,
        take,
        &labels,
        &origin,
    )?)
}

/// Runs `pokenet predict`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let device = Device::parse(&args.device)?;
    let p = match (&args.clip, &args.recording, &args.labels) {
        (Some(clip), _, _) => {
            predict_clip_on(device, &args.checkpoint, clip).with_context(|| {
                format!(
                    "predicting {} with {}",
                    clip.display(),
                    args.checkpoint.display()
                )
            })?
        }
        (None, Some(take), Some(labels)) => predict_take_on(device, &args.checkpoint, take, labels)
            .with_context(|| {
                format!(
                    "predicting {} with {}",
                    take.display(),
                    args.checkpoint.display()
                )
            })?,
        (None, Some(take), None) => predict_raw_take(args, device, take).with_context(|| {
            format!(
                "predicting the raw take {} with {}",
                take.display(),
                args.checkpoint.display()
            )
        })?,
        (None, None, _) => anyhow::bail!("give --clip or --recording"),
    };
    write_json(&args.out, &p)?;
    if let Some(urdf) = &args.urdf {
        write_atomic(urdf, p.to_urdf().as_bytes())?;
    }
    if args.json {
        print_json(&p)?;
    } else {
        let rows = p
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| {
                let unit = if j.kind == pokenet_model::matcher::JointType::Revolute {
                    "rad"
                } else {
                    "m"
                };
                vec![
                    i.to_string(),
                    format!("{:?}", j.kind).to_lowercase(),
                    format!("{:.2}", j.confidence),
                    format!("{:.3} {:.3} {:.3}", j.axis[0], j.axis[1], j.axis[2]),
                    format!(
                        "{:.3} {:.3} {:.3}",
                        j.anchor_m[0], j.anchor_m[1], j.anchor_m[2]
                    ),
                    format!(
                        "{:.3}..{:.3} {unit}",
                        j.observed_range[0], j.observed_range[1]
                    ),
                ]
            })
            .collect();
        print_text(&table(
            &["order", "type", "confidence", "axis", "anchor (m)", "range"],
            rows,
            &[2],
        ))?;
    }
    Ok(ExitCode::SUCCESS)
}
