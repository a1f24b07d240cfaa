//! Training: `AdamW` with a cosine schedule and gradient clipping on the composite loss, seeded
//! shuffling and augmentation, a JSON-lines metrics log, a PNG of the loss curves,
//! `config.json` beside the best and last checkpoints, and exact resume.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::config::Config;
use burn::grad_clipping::GradientClippingConfig;
use burn::module::{AutodiffModule, Module};
use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder};
use burn::tensor::backend::{AutodiffBackend, Backend};
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::data::{AugmentConfig, Sample, Sequence, batch, load_sequences, open_corpus, rng_for};
use crate::files::{read_json, write_json};
use crate::inference::evaluate_samples;
use crate::loss::{LossConfig, LossValues, loss_terms, match_batch};
use crate::metrics::{Metrics, summarise};
use crate::model::{PokeNet, PokeNetConfig};
use crate::plot::{Series, write_loss_png};

/// Everything that decides a training run. Saved as `config.json` in the run folder.
#[derive(Config, Debug, PartialEq)]
pub struct TrainingConfig {
    /// The network.
    pub model: PokeNetConfig,
    /// Loss and matching weights.
    #[config(default = "LossConfig::new()")]
    pub loss: LossConfig,
    /// Augmentation of training samples.
    #[config(default = "AugmentConfig::default()")]
    pub augment: AugmentConfig,
    /// `AdamW` learning rate at the start of the cosine schedule (official 1e-4; README 2e-4).
    #[config(default = 1e-4)]
    pub learning_rate: f64,
    /// Learning rate at the end of the cosine schedule.
    #[config(default = 0.0)]
    pub min_learning_rate: f64,
    /// `AdamW` weight decay.
    #[config(default = 1e-4)]
    pub weight_decay: f32,
    /// Gradient clipping: largest global L2 norm.
    #[config(default = 1.0)]
    pub grad_clip_norm: f32,
    /// Sequences per batch.
    #[config(default = 8)]
    pub batch_size: usize,
    /// Passes over the training split.
    #[config(default = 100)]
    pub epochs: usize,
    /// Seed of weights, shuffling, point subsets and augmentation.
    #[config(default = 42)]
    pub seed: u64,
    /// Validate every this many epochs (and after the last).
    #[config(default = 1)]
    pub eval_every: usize,
    /// The split trained on.
    #[config(default = "String::from(\"train\")")]
    pub train_split: String,
    /// The split validated on (the best checkpoint is chosen by its axis error); when it is
    /// empty, by the training loss.
    #[config(default = "String::from(\"val\")")]
    pub val_split: String,
}

/// Files of a run folder.
pub mod run_files {
    /// The training configuration.
    pub const CONFIG: &str = "config.json";
    /// Progress for resuming.
    pub const STATE: &str = "state.json";
    /// One JSON object per epoch.
    pub const METRICS: &str = "metrics.jsonl";
    /// The loss curves.
    pub const LOSS_PNG: &str = "loss.png";
    /// Model weights after the last finished epoch (burn's named `MessagePack`).
    pub const MODEL_LAST: &str = "model-last.mpk";
    /// Model weights of the best epoch.
    pub const MODEL_BEST: &str = "model-best.mpk";
    /// Optimiser state after the last finished epoch.
    pub const OPTIMIZER_LAST: &str = "optimizer-last.mpk";
}

/// Where a run stands, saved after every epoch.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs finished.
    pub epochs_done: usize,
    /// Optimiser steps taken.
    pub steps_done: usize,
    /// Best criterion so far (validation axis error in degrees, or training loss).
    pub best: Option<f64>,
    /// The epoch of the best checkpoint.
    pub best_epoch: Option<usize>,
    /// Which criterion `best` is.
    pub criterion: String,
    /// Per finished epoch: mean training loss terms.
    pub train_loss: Vec<LossValues>,
    /// Per validation: (epoch, mean validation loss).
    pub val_loss: Vec<(usize, f32)>,
}

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpochLog {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Optimiser steps so far.
    pub step: usize,
    /// Learning rate at the epoch's last step.
    pub learning_rate: f64,
    /// Mean training loss terms.
    pub train: LossValues,
    /// Mean validation loss terms, when validated.
    pub val: Option<LossValues>,
    /// Validation metrics (`all` row), when validated.
    pub val_metrics: Option<Metrics>,
    /// Seconds the epoch took.
    pub seconds: f64,
}

/// What the caller hears while training runs.
#[derive(Clone, Debug)]
pub enum TrainEvent {
    /// Training starts (or resumes).
    Start {
        /// Training sequences.
        train: usize,
        /// Validation sequences.
        val: usize,
        /// Steps in the whole run.
        steps_total: usize,
        /// Steps already done (resume).
        steps_done: usize,
    },
    /// One optimiser step finished.
    Step {
        /// Steps done.
        step: usize,
        /// Its loss.
        loss: f32,
    },
    /// One epoch finished.
    Epoch(Box<EpochLog>),
}

/// What the autodiff graph keeps for the backward pass (burn's checkpointing strategy). It
/// changes memory and time, not the maths: the same loss and gradients up to float rounding
/// (`model/tests/checkpointing.rs`), so it is a run option, not part of [`TrainingConfig`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Checkpointing {
    /// Every operation keeps its inputs or output until the backward pass (burn's
    /// `NoCheckpointing`): the fastest, and the default.
    #[default]
    None,
    /// burn's `BalancedCheckpointing`: operations burn marks memory-bound (elementwise
    /// arithmetic, `ReLU`, reshapes, selects) keep nothing and are recomputed in the backward
    /// pass from the nearest kept compute-bound output (linear layers, means, max). In the
    /// set abstraction only each linear layer's output stays, not batch norm's and `ReLU`'s
    /// intermediates.
    Balanced,
}

impl Checkpointing {
    /// `none` or `balanced`.
    pub fn parse(s: &str) -> Result<Self, ModelError> {
        match s {
            "none" => Ok(Self::None),
            "balanced" => Ok(Self::Balanced),
            _ => Err(ModelError::Config(format!(
                "checkpointing {s:?}: expected none or balanced"
            ))),
        }
    }

    /// The name [`Checkpointing::parse`] reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Balanced => "balanced",
        }
    }
}

/// How to start.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Continue the run in the folder rather than refuse a folder that holds one.
    pub resume: bool,
    /// Stop after this many optimiser steps in this call (benchmarks, smoke tests). Steps of an
    /// unfinished epoch are not saved: a resumed run starts that epoch again.
    pub max_steps: Option<usize>,
    /// What the autodiff graph keeps for the backward pass.
    pub checkpointing: Checkpointing,
}

/// What a finished call reports.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    /// The run folder.
    pub run: PathBuf,
    /// Where the run stands.
    pub state: RunState,
    /// Seconds this call trained.
    pub seconds: f64,
}

type Rec = NamedMpkFileRecorder<FullPrecisionSettings>;

fn record_err(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::Record {
        path: path.to_owned(),
        message: e.to_string(),
    }
}

/// `dir/name.mpk` → `dir/name-partial` (the recorder adds `.mpk`).
fn partial(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("record");
    path.with_file_name(format!("{stem}-partial"))
}

/// Saves a module atomically at `path` (`….mpk`).
pub fn save_model<B: Backend, M: Module<B>>(model: M, path: &Path) -> Result<(), ModelError> {
    let tmp = partial(path);
    // The recorder sets the `.mpk` extension itself.
    model
        .save_file(tmp.clone(), &Rec::new())
        .map_err(|e| record_err(path, e))?;
    std::fs::rename(tmp.with_extension("mpk"), path).map_err(|source| ModelError::Io {
        action: "writing",
        path: path.to_owned(),
        source,
    })
}

/// Loads model weights saved by [`save_model`] into a network of `config`'s sizes, checking
/// that the weights fit (a checkpoint of another configuration is an error, not a panic).
pub fn load_model<B: Backend>(
    config: &PokeNetConfig,
    path: &Path,
    device: &B::Device,
) -> Result<PokeNet<B>, ModelError> {
    let fresh = config.init::<B>(device);
    let record = Rec::new()
        .load::<<PokeNet<B> as Module<B>>::Record>(path.to_owned(), device)
        .map_err(|e| ModelError::CheckpointMismatch {
            path: path.to_owned(),
            message: format!("cannot read it as this network's weights: {e}"),
        })?;
    let expected = shapes(&fresh);
    let loaded = fresh.load_record(record);
    let got = shapes(&loaded);
    if got != expected {
        let first = expected
            .iter()
            .zip(&got)
            .position(|(a, b)| a != b)
            .unwrap_or(expected.len().min(got.len()));
        return Err(ModelError::CheckpointMismatch {
            path: path.to_owned(),
            message: format!(
                "parameter {first} has shape {:?} in the checkpoint but {:?} in the configuration \
                 ({} vs {} tensors)",
                got.get(first),
                expected.get(first),
                got.len(),
                expected.len()
            ),
        });
    }
    Ok(loaded)
}

/// The shapes of every parameter tensor, in visiting order.
fn shapes<B: Backend, M: Module<B>>(m: &M) -> Vec<Vec<usize>> {
    struct Shapes(Vec<Vec<usize>>);
    impl<B: Backend> burn::module::ModuleVisitor<B> for Shapes {
        fn visit_float<const D: usize>(
            &mut self,
            param: &burn::module::Param<burn::tensor::Tensor<B, D>>,
        ) {
            self.0.push(param.shape().to_vec());
        }
    }
    let mut s = Shapes(Vec::new());
    m.visit(&mut s);
    s.0
}

/// Learning rate of the cosine schedule at `step` of `total`.
pub fn cosine_lr(config: &TrainingConfig, step: usize, total: usize) -> f64 {
    let t = step as f64 / total.max(1) as f64;
    config.min_learning_rate
        + 0.5
            * (config.learning_rate - config.min_learning_rate)
            * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
}

/// Samples of `sequences` for one epoch's batch, with point subsets and augmentation drawn
/// from `(seed, epoch, position)`.
fn training_samples(
    sequences: &[Sequence],
    order: &[usize],
    config: &TrainingConfig,
    epoch: usize,
) -> Result<Vec<Sample>, ModelError> {
    order
        .iter()
        .map(|&i| {
            let mut rng = rng_for(config.seed, 2 + epoch as u64, i as u64);
            let mut s = sequences[i].to_sample(&config.model, Some(&mut rng))?;
            s.augment(&config.augment, &mut rng);
            Ok(s)
        })
        .collect()
}

/// Evaluation samples: every point subset evenly strided, no augmentation.
pub fn evaluation_samples(
    sequences: &[Sequence],
    config: &PokeNetConfig,
) -> Result<Vec<Sample>, ModelError> {
    sequences
        .iter()
        .map(|s| s.to_sample(config, None))
        .collect()
}

/// Trains on `corpus_dir` into `run_dir`.
pub fn train<B: AutodiffBackend>(
    corpus_dir: &Path,
    run_dir: &Path,
    config: &TrainingConfig,
    options: &TrainOptions,
    device: &B::Device,
    on_event: &mut dyn FnMut(&TrainEvent),
) -> Result<TrainSummary, ModelError> {
    use run_files::*;
    config.model.validate().map_err(ModelError::Config)?;
    if config.batch_size == 0 || config.epochs == 0 {
        return Err(ModelError::Config(
            "batch_size and epochs must be positive".into(),
        ));
    }
    let io = |action, path: &Path| {
        let path = path.to_owned();
        move |source| ModelError::Io {
            action,
            path,
            source,
        }
    };
    std::fs::create_dir_all(run_dir).map_err(io("creating", run_dir))?;
    let config_path = run_dir.join(CONFIG);
    let state_path = run_dir.join(STATE);
    let mut state = if state_path.exists() {
        if !options.resume {
            return Err(ModelError::Config(format!(
                "{} already holds a training run (state.json); resume it or choose another folder",
                run_dir.display()
            )));
        }
        let saved: TrainingConfig = read_json(&config_path)?;
        if &saved != config {
            return Err(ModelError::CheckpointMismatch {
                path: config_path,
                message: "the run was started with another configuration; resume it with the \
                          saved config.json"
                    .into(),
            });
        }
        read_json::<RunState>(&state_path)?
    } else {
        // The configuration goes beside the checkpoints first, as burn's guide does.
        write_json(&config_path, config)?;
        RunState::default()
    };

    let corpus = open_corpus(corpus_dir)?;
    let train_seqs = load_sequences(&corpus, Some(&config.train_split), &config.model)?;
    if train_seqs.is_empty() {
        return Err(ModelError::Empty(format!(
            "{}: no clips in split {:?}",
            corpus_dir.display(),
            config.train_split
        )));
    }
    let val_seqs = load_sequences(&corpus, Some(&config.val_split), &config.model)?;
    let val_samples = evaluation_samples(&val_seqs, &config.model)?;
    state.criterion = if val_samples.is_empty() {
        "train_loss".into()
    } else {
        format!("{}_axis_deg", config.val_split)
    };

    B::seed(device, config.seed);
    let mut model = if state.epochs_done > 0 {
        load_model::<B>(&config.model, &run_dir.join(MODEL_LAST), device)?
    } else {
        config.model.init::<B>(device)
    };
    let mut optim = AdamWConfig::new()
        .with_weight_decay(config.weight_decay)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(config.grad_clip_norm)))
        .init::<B, PokeNet<B>>();
    if state.epochs_done > 0 {
        let path = run_dir.join(OPTIMIZER_LAST);
        let record = Rec::new()
            .load(path.clone(), device)
            .map_err(|e| record_err(&path, e))?;
        optim = optim.load_record(record);
    }

    let steps_per_epoch = train_seqs.len().div_ceil(config.batch_size);
    let steps_total = steps_per_epoch * config.epochs;
    on_event(&TrainEvent::Start {
        train: train_seqs.len(),
        val: val_samples.len(),
        steps_total,
        steps_done: state.steps_done,
    });
    let started = Instant::now();
    let mut steps_this_call = 0usize;
    let mut metrics_log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(run_dir.join(METRICS))
        .map_err(io("opening", &run_dir.join(METRICS)))?;

    'epochs: for epoch in state.epochs_done..config.epochs {
        let epoch_start = Instant::now();
        let mut order: Vec<usize> = (0..train_seqs.len()).collect();
        order.shuffle(&mut rng_for(config.seed, 1, epoch as u64));
        let mut losses = Vec::with_capacity(steps_per_epoch);
        let mut lr = config.learning_rate;
        for chunk in order.chunks(config.batch_size) {
            if options.max_steps.is_some_and(|m| steps_this_call >= m) {
                break 'epochs;
            }
            let samples = training_samples(&train_seqs, chunk, config, epoch)?;
            let b = batch::<B>(&samples, &config.model, device);
            let out = model.forward(b.input);
            let matches = match_batch(&out, &b.targets, &config.loss);
            let terms = loss_terms(&out, &b.targets, &matches, &config.loss);
            let loss = terms.total(&config.loss);
            let values = terms.values(&config.loss);
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            lr = cosine_lr(config, state.steps_done, steps_total);
            model = optim.step(lr, model, grads);
            state.steps_done += 1;
            steps_this_call += 1;
            losses.push(values);
            on_event(&TrainEvent::Step {
                step: state.steps_done,
                loss: values.total,
            });
        }
        let train_mean = LossValues::mean(&losses);
        let epoch_no = epoch + 1;
        let validate = !val_samples.is_empty()
            && (epoch_no % config.eval_every.max(1) == 0 || epoch_no == config.epochs);
        let (val_loss, val_metrics) = if validate {
            let (errors, loss) = evaluate_samples(
                &model.valid(),
                &val_samples,
                &config.model,
                &config.loss,
                config.batch_size,
            );
            let all = summarise(&errors).into_iter().find(|m| m.category == "all");
            (Some(loss), all)
        } else {
            (None, None)
        };
        let criterion = match &val_metrics {
            Some(m) => Some(m.axis_deg.mean),
            None if val_samples.is_empty() => Some(f64::from(train_mean.total)),
            None => None,
        };
        state.epochs_done = epoch_no;
        state.train_loss.push(train_mean);
        if let Some(v) = val_loss {
            state.val_loss.push((epoch_no, v.total));
        }
        save_model(model.clone(), &run_dir.join(MODEL_LAST))?;
        let opt_path = run_dir.join(OPTIMIZER_LAST);
        let tmp = partial(&opt_path);
        Rec::new()
            .record(optim.to_record(), tmp.clone())
            .map_err(|e| record_err(&opt_path, e))?;
        std::fs::rename(tmp.with_extension("mpk"), &opt_path).map_err(io("writing", &opt_path))?;
        if let Some(c) = criterion
            && c.is_finite()
            && state.best.is_none_or(|b| c < b)
        {
            state.best = Some(c);
            state.best_epoch = Some(epoch_no);
            save_model(model.clone(), &run_dir.join(MODEL_BEST))?;
        }
        write_json(&state_path, &state)?;
        let log = EpochLog {
            epoch: epoch_no,
            step: state.steps_done,
            learning_rate: lr,
            train: train_mean,
            val: val_loss,
            val_metrics,
            seconds: epoch_start.elapsed().as_secs_f64(),
        };
        let line = serde_json::to_string(&log).map_err(|e| ModelError::Json {
            path: run_dir.join(METRICS),
            message: e.to_string(),
        })?;
        writeln!(metrics_log, "{line}").map_err(io("writing", &run_dir.join(METRICS)))?;
        write_loss_png(&run_dir.join(LOSS_PNG), &loss_series(&state))?;
        on_event(&TrainEvent::Epoch(Box::new(log)));
    }
    Ok(TrainSummary {
        run: run_dir.to_owned(),
        state,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The curves of `loss.png`: training loss (blue), validation loss (orange), training axis term
/// (green).
pub fn loss_series(state: &RunState) -> Vec<Series> {
    let epochs = |f: &dyn Fn(&LossValues) -> f32| {
        state
            .train_loss
            .iter()
            .enumerate()
            .map(|(i, v)| ((i + 1) as f64, f64::from(f(v))))
            .collect()
    };
    vec![
        Series {
            label: "training loss".into(),
            colour: [31, 119, 180],
            points: epochs(&|v| v.total),
        },
        Series {
            label: "validation loss".into(),
            colour: [255, 127, 14],
            points: state
                .val_loss
                .iter()
                .map(|(e, v)| (*e as f64, f64::from(*v)))
                .collect(),
        },
        Series {
            label: "training axis term".into(),
            colour: [44, 160, 44],
            points: epochs(&|v| v.axis),
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_runs_from_the_rate_to_the_floor() {
        let c = TrainingConfig::new(PokeNetConfig::small()).with_min_learning_rate(1e-6);
        assert!((cosine_lr(&c, 0, 100) - 1e-4).abs() < 1e-12);
        assert!((cosine_lr(&c, 50, 100) - (1e-6 + 0.5 * (1e-4 - 1e-6))).abs() < 1e-12);
        assert!((cosine_lr(&c, 100, 100) - 1e-6).abs() < 1e-12);
    }

    #[test]
    fn training_config_round_trips_through_json() {
        let c = TrainingConfig::new(PokeNetConfig::small()).with_epochs(3);
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<TrainingConfig>(&json).unwrap(), c);
    }

    #[test]
    fn checkpointing_names_round_trip_and_a_bad_one_is_refused() {
        for c in [Checkpointing::None, Checkpointing::Balanced] {
            assert_eq!(Checkpointing::parse(c.name()).unwrap(), c);
            assert_eq!(
                serde_json::to_string(&c).unwrap(),
                format!("\"{}\"", c.name())
            );
        }
        assert_eq!(TrainOptions::default().checkpointing, Checkpointing::None);
        let e = Checkpointing::parse("full").unwrap_err().to_string();
        assert!(e.contains("full") && e.contains("balanced"), "{e}");
    }
}
