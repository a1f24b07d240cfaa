//! `pokenet train`: trains PokeNet on a corpus into a run folder.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use pokenet_model::backend::{Device, train_on};
use pokenet_model::model::PokeNetConfig;
use pokenet_model::training::{Checkpointing, TrainEvent, TrainOptions, TrainingConfig, run_files};

use super::{print_json, print_text, table};
use crate::progress;

/// Options of `pokenet train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The corpus folder (with `manifest.json`).
    #[arg(long)]
    pub corpus: PathBuf,
    /// The run folder: `config.json`, checkpoints, `metrics.jsonl`, `loss.png`.
    #[arg(long)]
    pub out: PathBuf,
    /// Network configuration: `small`, `official`, or a JSON file of a `PokeNetConfig`.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Points per frame (overrides the configuration's).
    #[arg(long)]
    pub points: Option<usize>,
    /// Frames per sequence (overrides the configuration's).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Passes over the training split.
    #[arg(long, default_value_t = 100)]
    pub epochs: usize,
    /// Sequences per batch.
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Initial learning rate of the cosine schedule.
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Seed of weights, shuffling, point subsets and augmentation.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Train without augmentation.
    #[arg(long)]
    pub no_augment: bool,
    /// Split to train on.
    #[arg(long, default_value = "train")]
    pub train_split: String,
    /// Split to validate on (chooses the best checkpoint).
    #[arg(long, default_value = "val")]
    pub val_split: String,
    /// Continue the run in `--out` from its last finished epoch, with the configuration it was
    /// started with (its `config.json`: the other options are ignored).
    #[arg(long)]
    pub resume: bool,
    /// Stop after this many steps (smoke tests).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// `cpu`, or `cuda[:N]` in builds with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// What the autodiff graph keeps for the backward pass: `none` (everything, fastest) or
    /// `balanced` (burn's balanced checkpointing: elementwise results are recomputed in the
    /// backward pass; less memory, more time, the same gradients). Not part of the run's
    /// configuration: a resumed run may use either.
    #[arg(long, default_value = "none")]
    pub checkpointing: String,
    /// Print the summary as JSON on standard output (no progress bar).
    #[arg(long)]
    pub json: bool,
}

/// Reads `--config`: a preset name or a JSON file.
pub fn model_config(name: &str) -> anyhow::Result<PokeNetConfig> {
    if let Some(c) = PokeNetConfig::preset(name) {
        return Ok(c);
    }
    let path = PathBuf::from(name);
    if !path.exists() {
        anyhow::bail!("--config {name:?}: not `small`, `official` or an existing JSON file");
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("parsing {} as a PokeNet configuration", path.display()))
}

/// Runs `pokenet train`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let device = Device::parse(&args.device)?;
    let checkpointing = Checkpointing::parse(&args.checkpointing)?;
    let config = if args.resume && args.out.join(run_files::CONFIG).exists() {
        // A resumed run keeps the configuration it started with.
        let path = args.out.join(run_files::CONFIG);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str::<TrainingConfig>(&text)
            .with_context(|| format!("parsing {}", path.display()))?
    } else {
        let mut model = model_config(&args.config)?;
        if let Some(p) = args.points {
            model.points = p;
        }
        if let Some(f) = args.frames {
            model.frames = f;
        }
        let mut c = TrainingConfig::new(model)
            .with_epochs(args.epochs)
            .with_batch_size(args.batch_size)
            .with_learning_rate(args.lr)
            .with_seed(args.seed)
            .with_train_split(args.train_split.clone())
            .with_val_split(args.val_split.clone());
        c.augment.enabled = !args.no_augment;
        c
    };
    let bar = progress::bar(0, "training", "steps", args.json);
    let mut on_event = |e: &TrainEvent| match e {
        TrainEvent::Start {
            train,
            val,
            steps_total,
            steps_done,
        } => {
            bar.set_length(*steps_total as u64);
            bar.set_position(*steps_done as u64);
            bar.println(format!(
                "{train} training clips, {val} validation clips, {steps_total} steps"
            ));
        }
        TrainEvent::Step { step, loss } => {
            bar.set_position(*step as u64);
            bar.set_message(format!("loss {loss:.4}"));
        }
        TrainEvent::Epoch(log) => {
            let val = log.val_metrics.as_ref().map_or_else(String::new, |m| {
                format!(
                    ", val axis {} °, disp {} cm",
                    m.axis_deg.show(),
                    m.disp_cm.show()
                )
            });
            bar.println(format!(
                "epoch {:>4}: train loss {:.4} (axis {:.4}){val}, {:.1} s",
                log.epoch, log.train.total, log.train.axis, log.seconds
            ));
        }
    };
    let options = TrainOptions {
        resume: args.resume,
        max_steps: args.max_steps,
        checkpointing,
    };
    let summary = train_on(
        device,
        &args.corpus,
        &args.out,
        &config,
        &options,
        &mut on_event,
    )
    .with_context(|| {
        format!(
            "training on {} into {}",
            args.corpus.display(),
            args.out.display()
        )
    })?;
    bar.finish_and_clear();
    if args.json {
        print_json(&summary)?;
    } else {
        let s = &summary.state;
        let last = s.train_loss.last().copied().unwrap_or_default();
        let rows = vec![
            vec![
                "epochs".into(),
                format!("{} / {}", s.epochs_done, config.epochs),
            ],
            vec!["steps".into(), s.steps_done.to_string()],
            vec!["last train loss".into(), format!("{:.4}", last.total)],
            vec![
                format!("best ({})", s.criterion),
                s.best.map_or("-".into(), |b| {
                    format!("{b:.4} at epoch {}", s.best_epoch.unwrap_or(0))
                }),
            ],
            vec!["seconds".into(), format!("{:.1}", summary.seconds)],
            vec!["run".into(), summary.run.display().to_string()],
        ];
        print_text(&table(&["", ""], rows, &[]))?;
    }
    Ok(ExitCode::SUCCESS)
}

/// What `pokenet demo`'s model step did.
#[derive(Debug, serde::Serialize)]
pub struct DemoModel {
    /// The run folder.
    pub run: PathBuf,
    /// Why nothing was trained, if so.
    pub skipped: Option<String>,
    /// Epochs trained.
    pub epochs: usize,
    /// Training loss of the first and the last epoch.
    pub loss_first_last: Option<(f32, f32)>,
    /// The official metrics on every split (a handful of clips: a smoke test, not a result).
    pub metrics: Vec<pokenet_model::metrics::Metrics>,
    /// The prediction for the first clip (JSON and URDF).
    pub prediction: Option<(PathBuf, PathBuf)>,
}

/// `pokenet demo`'s model step: trains the small configuration briefly on the demo's corpus,
/// evaluates it and predicts its first clip, to show the chain end to end.
pub fn demo_model(
    corpus: &std::path::Path,
    run: &std::path::Path,
    json: bool,
) -> anyhow::Result<DemoModel> {
    let epochs = 30;
    let mut out = DemoModel {
        run: run.to_owned(),
        skipped: None,
        epochs: 0,
        loss_first_last: None,
        metrics: Vec::new(),
        prediction: None,
    };
    if run.exists() {
        std::fs::remove_dir_all(run).with_context(|| format!("clearing {}", run.display()))?;
    }
    let config = TrainingConfig::new(PokeNetConfig::small())
        .with_epochs(epochs)
        .with_learning_rate(1e-3);
    let bar = progress::bar(0, "train PokeNet", "steps", json);
    let mut on_event = |e: &TrainEvent| match e {
        TrainEvent::Start { steps_total, .. } => bar.set_length(*steps_total as u64),
        TrainEvent::Step { step, .. } => bar.set_position(*step as u64),
        TrainEvent::Epoch(_) => {}
    };
    let summary = match train_on(
        Device::Cpu,
        corpus,
        run,
        &config,
        &TrainOptions::default(),
        &mut on_event,
    ) {
        Ok(s) => s,
        Err(pokenet_model::ModelError::Empty(why)) => {
            bar.finish_and_clear();
            out.skipped = Some(why);
            return Ok(out);
        }
        Err(e) => return Err(e).context("training on the demo corpus"),
    };
    bar.finish_and_clear();
    out.epochs = summary.state.epochs_done;
    out.loss_first_last = summary
        .state
        .train_loss
        .first()
        .zip(summary.state.train_loss.last())
        .map(|(a, b)| (a.total, b.total));
    out.metrics =
        pokenet_model::backend::evaluate_on(Device::Cpu, run, corpus, None, None)?.metrics;
    let first = pokenet_model::data::open_corpus(corpus)?;
    if let Some(entry) = first.clips(None).next() {
        let p = pokenet_model::backend::predict_clip_on(Device::Cpu, run, &first.clip_path(entry))?;
        let (json_path, urdf_path) = (run.join("prediction.json"), run.join("prediction.urdf"));
        pokenet_model::files::write_json(&json_path, &p)?;
        pokenet_model::files::write_atomic(&urdf_path, p.to_urdf().as_bytes())?;
        out.prediction = Some((json_path, urdf_path));
    }
    Ok(out)
}

/// The demo's model step as text.
pub fn demo_text(m: &DemoModel) -> String {
    if let Some(why) = &m.skipped {
        return format!("model: not trained ({why})\n");
    }
    let mut s = format!(
        "model: small PokeNet trained {} epochs on the demo corpus in {} (loss {}); a handful of clips, so the figures below test the chain, they are not a result\n",
        m.epochs,
        m.run.display(),
        m.loss_first_last
            .map_or("-".into(), |(a, b)| format!("{a:.3} → {b:.3}"))
    );
    let rows = m
        .metrics
        .iter()
        .map(|r| {
            vec![
                r.split.clone(),
                r.category.clone(),
                r.sequences.to_string(),
                r.axis_deg.show(),
                r.disp_cm.show(),
                r.state.show(),
            ]
        })
        .collect();
    s.push_str(&table(
        &[
            "split",
            "object",
            "clips",
            "axis (°)",
            "displacement (cm)",
            "state (deg/cm)",
        ],
        rows,
        &[2, 3, 4, 5],
    ));
    if let Some((j, u)) = &m.prediction {
        s.push_str(&format!(
            "prediction of the first clip: {} and {}\n",
            j.display(),
            u.display()
        ));
    }
    s
}
