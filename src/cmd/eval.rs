//! `pokenet eval`: the official metrics of a trained run on a corpus split.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use pokenet_model::backend::{Device, EvalReport, evaluate_on};
use pokenet_model::files::write_json;

use super::{print_json, print_text, table};

/// Options of `pokenet eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The run folder written by `pokenet train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The corpus folder.
    #[arg(long)]
    pub corpus: PathBuf,
    /// Split to evaluate (`all` for every split).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// The configuration the checkpoint must have (`small`, `official` or a JSON file).
    #[arg(long)]
    pub config: Option<String>,
    /// Also write the report (metrics and per-sequence errors) to this JSON file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// `cpu`, or `cuda[:N]` in builds with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Print the report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// The paper's table layout: one row per category, axis error (°), axis displacement (cm),
/// joint state error (deg/cm), then our extra accuracies.
pub fn paper_table(report: &EvalReport) -> String {
    let rows = report
        .metrics
        .iter()
        .map(|m| {
            vec![
                m.split.clone(),
                m.category.clone(),
                m.sequences.to_string(),
                m.axis_deg.show(),
                m.disp_cm.show(),
                m.state.show(),
                m.state_deg.show(),
                m.state_cm.show(),
                m.type_acc.show(),
                m.count_acc.show(),
                m.order_acc.show(),
            ]
        })
        .collect();
    table(
        &[
            "split",
            "object",
            "clips",
            "axis orientation (°)",
            "axis displacement (cm)",
            "joint state (deg/cm)",
            "state (deg)",
            "state (cm)",
            "type acc (%)",
            "count acc (%)",
            "order acc (%)",
        ],
        rows,
        &[2, 3, 4, 5, 6, 7, 8, 9, 10],
    )
}

/// Runs `pokenet eval`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let device = Device::parse(&args.device)?;
    let expected = args
        .config
        .as_deref()
        .map(super::train::model_config)
        .transpose()?;
    let split = (args.split != "all").then_some(args.split.as_str());
    let report = evaluate_on(
        device,
        &args.checkpoint,
        &args.corpus,
        split,
        expected.as_ref(),
    )
    .with_context(|| {
        format!(
            "evaluating {} on {}",
            args.checkpoint.display(),
            args.corpus.display()
        )
    })?;
    if let Some(out) = &args.out {
        write_json(out, &report)?;
    }
    if args.json {
        print_json(&report)?;
    } else {
        print_text(&format!(
            "{}\nmean ± 95% confidence interval; axis displacement over revolute joints; state in degrees (revolute) or cm (prismatic)\n",
            paper_table(&report)
        ))?;
    }
    Ok(ExitCode::SUCCESS)
}
