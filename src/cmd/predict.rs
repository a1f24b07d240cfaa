//! `pokenet predict`: the ordered joints of a clip or an annotated take, as JSON and URDF.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use pokenet_model::backend::{Device, predict_clip_on, predict_take_on};
use pokenet_model::files::{write_atomic, write_json};

use super::{print_json, print_text, table};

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
    /// An annotated take (`.mcap`), packed in memory as `pokenet corpus pack` does.
    #[arg(long, requires = "labels")]
    pub recording: Option<PathBuf>,
    /// The take's `labels.json` (with `--recording`: the crop uses its anchors).
    #[arg(long)]
    pub labels: Option<PathBuf>,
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
        _ => anyhow::bail!("give --clip, or --recording with --labels"),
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
