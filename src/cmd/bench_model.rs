//! `pokenet bench model`: PokeNet's training step, peak memory and inference latency.

use std::process::ExitCode;

use pokenet_model::backend::{Device, bench_on};
use pokenet_model::model::PokeNetConfig;
use pokenet_model::training::Checkpointing;

use super::{print_json, print_text, table};

/// Options of `pokenet bench model`.
#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// Configurations to measure, in order (`small`, `official`).
    #[arg(long, value_delimiter = ',', default_value = "small,official")]
    pub configs: Vec<String>,
    /// Frames per sequence.
    #[arg(long, default_value_t = 12)]
    pub frames: usize,
    /// Points per frame of the official configuration (the small one keeps its own).
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Sequences per training batch.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Timed training steps and predictions per configuration (after one warm-up each).
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// `cpu`, or `cuda[:N]` in builds with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// What the autodiff graph keeps for the backward pass: `none` (everything, fastest) or
    /// `balanced` (burn's balanced checkpointing: elementwise results are recomputed in the
    /// backward pass; less memory, more time, the same gradients).
    #[arg(long, default_value = "none")]
    pub checkpointing: String,
    /// Print the figures as JSON on standard output.
    #[arg(long)]
    pub json: bool,
}

/// Runs `pokenet bench model`.
pub fn run(args: &ModelArgs) -> anyhow::Result<ExitCode> {
    let device = Device::parse(&args.device)?;
    let checkpointing = Checkpointing::parse(&args.checkpointing)?;
    let mut figures = Vec::new();
    for name in &args.configs {
        let Some(mut config) = PokeNetConfig::preset(name) else {
            anyhow::bail!("--configs: unknown configuration {name:?} (small, official)");
        };
        config.frames = args.frames;
        if name == "official" {
            config.points = args.points;
        }
        eprintln!(
            "measuring {name}: T {} × N {} × batch {}, checkpointing {} …",
            config.frames,
            config.points,
            args.batch,
            checkpointing.name()
        );
        figures.push(bench_on(
            device,
            name,
            &config,
            args.batch,
            args.steps,
            checkpointing,
        )?);
    }
    if args.json {
        print_json(&figures)?;
        return Ok(ExitCode::SUCCESS);
    }
    let rows = figures
        .iter()
        .map(|f| {
            vec![
                f.config.clone(),
                format!("{}×{}×{}", f.batch, f.frames, f.points),
                format!("{:.2}M", f.parameters as f64 / 1e6),
                f.checkpointing.name().into(),
                format!("{:.3}", f.step_s),
                format!("{:.3}", f.sampling_s),
                format!("{:.3}", f.infer_s),
                f.peak_rss_bytes
                    .map_or("-".into(), |b| format!("{:.2}", b as f64 / 1e9)),
            ]
        })
        .collect();
    let cpus = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    print_text(&format!(
        "{}\ndevice {}, {cpus} CPUs; medians of {} steps after a warm-up; a step = sampling + forward + matching + loss + backward + AdamW; inference = one clip, batch 1\n",
        table(
            &[
                "config",
                "B×T×N",
                "params",
                "checkpointing",
                "train step (s)",
                "of it sampling (s)",
                "infer/clip (s)",
                "peak RSS (GB)"
            ],
            rows,
            &[2, 4, 5, 6, 7],
        ),
        args.device,
        args.steps
    ))?;
    Ok(ExitCode::SUCCESS)
}
