//! The backends and entry points that need no generic parameters: the CPU backend (burn's
//! `flex`) always, the GPU backend (burn's CUDA through cubecl) with the `cuda` feature.

use std::path::Path;

use serde::Serialize;

use crate::ModelError;
use crate::data::{Sequence, load_sequences, open_corpus};
use crate::inference::{Predictor, evaluate_samples};
use crate::metrics::{Metrics, SequenceErrors, summarise};
use crate::model::PokeNetConfig;
use crate::training::{
    Checkpointing, TrainEvent, TrainOptions, TrainSummary, TrainingConfig, evaluation_samples,
    train,
};

/// burn's checkpointing strategy behind [`Checkpointing::Balanced`].
type Balanced = burn::backend::autodiff::checkpoint::strategy::BalancedCheckpointing;

/// The CPU backend.
pub type Cpu = burn::backend::Flex;
/// The CPU backend with automatic differentiation, for training.
pub type CpuTraining = burn::backend::Autodiff<Cpu>;
/// The same with [`Checkpointing::Balanced`]: less memory, more time, the same gradients.
pub type CpuTrainingBalanced = burn::backend::Autodiff<Cpu, Balanced>;
/// The GPU backend.
#[cfg(feature = "cuda")]
pub type Gpu = burn::backend::Cuda;
/// The GPU backend with automatic differentiation, for training.
#[cfg(feature = "cuda")]
pub type GpuTraining = burn::backend::Autodiff<Gpu>;
/// The same with [`Checkpointing::Balanced`].
#[cfg(feature = "cuda")]
pub type GpuTrainingBalanced = burn::backend::Autodiff<Gpu, Balanced>;

/// Where to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Device {
    /// The CPU (all cores).
    Cpu,
    /// An NVIDIA GPU by index (needs the `cuda` feature).
    Cuda(usize),
}

impl Device {
    /// `cpu`, `cuda` or `cuda:N`.
    pub fn parse(s: &str) -> Result<Self, ModelError> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| {
                    ModelError::Config(format!("device {s:?}: expected cpu, cuda or cuda:N"))
                }),
        }
    }

    #[cfg(not(feature = "cuda"))]
    fn no_cuda() -> ModelError {
        ModelError::Config("this build has no GPU backend: build with `--features cuda`".into())
    }
}

/// Trains on `device` (see [`train`]) with `options.checkpointing`.
pub fn train_on(
    device: Device,
    corpus: &Path,
    run: &Path,
    config: &TrainingConfig,
    options: &TrainOptions,
    on_event: &mut dyn FnMut(&TrainEvent),
) -> Result<TrainSummary, ModelError> {
    match (device, options.checkpointing) {
        (Device::Cpu, Checkpointing::None) => {
            train::<CpuTraining>(corpus, run, config, options, &Default::default(), on_event)
        }
        (Device::Cpu, Checkpointing::Balanced) => train::<CpuTrainingBalanced>(
            corpus,
            run,
            config,
            options,
            &Default::default(),
            on_event,
        ),
        #[cfg(feature = "cuda")]
        (Device::Cuda(i), checkpointing) => {
            let device = burn::backend::cuda::CudaDevice::new(i);
            match checkpointing {
                Checkpointing::None => {
                    train::<GpuTraining>(corpus, run, config, options, &device, on_event)
                }
                Checkpointing::Balanced => {
                    train::<GpuTrainingBalanced>(corpus, run, config, options, &device, on_event)
                }
            }
        }
        #[cfg(not(feature = "cuda"))]
        (Device::Cuda(_), _) => Err(Device::no_cuda()),
    }
}

/// What `pokenet eval` reports.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// The weights evaluated.
    pub checkpoint: String,
    /// The corpus.
    pub corpus: String,
    /// Per split and category, with an `all` row per split.
    pub metrics: Vec<Metrics>,
    /// Per sequence.
    pub sequences: Vec<SequenceErrors>,
}

fn evaluate_with<B: burn::tensor::backend::Backend>(
    run: &Path,
    corpus_dir: &Path,
    split: Option<&str>,
    expected: Option<&PokeNetConfig>,
    device: &B::Device,
) -> Result<EvalReport, ModelError> {
    let predictor = Predictor::<B>::load(run, expected, device)?;
    let corpus = open_corpus(corpus_dir)?;
    let sequences = load_sequences(&corpus, split, &predictor.config.model)?;
    if sequences.is_empty() {
        return Err(ModelError::Empty(format!(
            "{}: no clips in split {}",
            corpus_dir.display(),
            split.unwrap_or("(any)")
        )));
    }
    let samples = evaluation_samples(&sequences, &predictor.config.model)?;
    let (errors, _) = evaluate_samples(
        &predictor.model,
        &samples,
        &predictor.config.model,
        &predictor.config.loss,
        predictor.config.batch_size,
    );
    Ok(EvalReport {
        checkpoint: predictor.weights.display().to_string(),
        corpus: corpus_dir.display().to_string(),
        metrics: summarise(&errors),
        sequences: errors,
    })
}

/// Evaluates a run's best checkpoint on a corpus split (all splits with `None`).
pub fn evaluate_on(
    device: Device,
    run: &Path,
    corpus: &Path,
    split: Option<&str>,
    expected: Option<&PokeNetConfig>,
) -> Result<EvalReport, ModelError> {
    match device {
        Device::Cpu => evaluate_with::<Cpu>(run, corpus, split, expected, &Default::default()),
        #[cfg(feature = "cuda")]
        Device::Cuda(i) => evaluate_with::<Gpu>(
            run,
            corpus,
            split,
            expected,
            &burn::backend::cuda::CudaDevice::new(i),
        ),
        #[cfg(not(feature = "cuda"))]
        Device::Cuda(_) => Err(Device::no_cuda()),
    }
}

/// Predicts the joints of one clip file with a run's best checkpoint.
pub fn predict_clip_on(
    device: Device,
    run: &Path,
    clip: &Path,
) -> Result<crate::inference::Prediction, ModelError> {
    let clip = pokenet_corpus::Clip::read(clip).map_err(|e| ModelError::Corpus(e.to_string()))?;
    predict_sequence_on(device, run, &Sequence::from_clip(&clip))
}

/// `pokenet corpus pack`'s default options with the run's T and N.
fn pack_options_of(run: &Path) -> Result<pokenet_corpus::PackOptions, ModelError> {
    let config: TrainingConfig =
        crate::files::read_json(&run.join(crate::training::run_files::CONFIG))?;
    Ok(pokenet_corpus::PackOptions {
        frames: config.model.frames,
        points: config.model.points,
        ..pokenet_corpus::PackOptions::default()
    })
}

/// Predicts the joints of an annotated take: the take is packed into a clip in memory the way
/// `pokenet corpus pack` does (the crop around the object uses the labels' anchors and object
/// size; the frames are sampled around the labelled operations), with the run's T and N.
pub fn predict_take_on(
    device: Device,
    run: &Path,
    recording: &Path,
    labels: &Path,
) -> Result<crate::inference::Prediction, ModelError> {
    let options = pack_options_of(run)?;
    let source = pokenet_corpus::TakeSource {
        recording: recording.to_owned(),
        labels: labels.to_owned(),
    };
    let packed =
        pokenet_corpus::pack_take(&source, &pokenet_corpus::SplitOptions::default(), &options)
            .map_err(|e| ModelError::Corpus(e.to_string()))?;
    predict_sequence_on(device, run, &Sequence::from_clip(&packed.clip))
}

/// Predicts the joints of a take with labels held in memory (a raw take annotated in-process,
/// see `pokenet predict --recording` without `--labels`): packed into a clip in memory exactly
/// as [`predict_take_on`] packs it. Errors about the labels name `labels_origin`.
pub fn predict_labelled_take_on(
    device: Device,
    run: &Path,
    recording: &Path,
    labels: &pokenet_annotate::Labels,
    labels_origin: &Path,
) -> Result<crate::inference::Prediction, ModelError> {
    let options = pack_options_of(run)?;
    let packed = pokenet_corpus::pack_labelled_take(
        recording,
        labels,
        labels_origin,
        &pokenet_corpus::SplitOptions::default(),
        &options,
    )
    .map_err(|e| ModelError::Corpus(e.to_string()))?;
    predict_sequence_on(device, run, &Sequence::from_clip(&packed.clip))
}

fn predict_sequence_on(
    device: Device,
    run: &Path,
    sequence: &Sequence,
) -> Result<crate::inference::Prediction, ModelError> {
    match device {
        Device::Cpu => Predictor::<Cpu>::load(run, None, &Default::default())?.predict(sequence),
        #[cfg(feature = "cuda")]
        Device::Cuda(i) => {
            Predictor::<Gpu>::load(run, None, &burn::backend::cuda::CudaDevice::new(i))?
                .predict(&sequence)
        }
        #[cfg(not(feature = "cuda"))]
        Device::Cuda(_) => Err(Device::no_cuda()),
    }
}

/// Benchmarks one configuration on `device` with `checkpointing` (see
/// [`crate::bench::bench_config`]).
pub fn bench_on(
    device: Device,
    name: &str,
    config: &PokeNetConfig,
    batch: usize,
    steps: usize,
    checkpointing: Checkpointing,
) -> Result<crate::bench::BenchFigures, ModelError> {
    use crate::bench::bench_config;
    config.validate().map_err(ModelError::Config)?;
    match (device, checkpointing) {
        (Device::Cpu, Checkpointing::None) => Ok(bench_config::<CpuTraining>(
            name,
            config,
            batch,
            steps,
            checkpointing,
            &Default::default(),
        )),
        (Device::Cpu, Checkpointing::Balanced) => Ok(bench_config::<CpuTrainingBalanced>(
            name,
            config,
            batch,
            steps,
            checkpointing,
            &Default::default(),
        )),
        #[cfg(feature = "cuda")]
        (Device::Cuda(i), _) => {
            let device = burn::backend::cuda::CudaDevice::new(i);
            Ok(match checkpointing {
                Checkpointing::None => {
                    bench_config::<GpuTraining>(name, config, batch, steps, checkpointing, &device)
                }
                Checkpointing::Balanced => bench_config::<GpuTrainingBalanced>(
                    name,
                    config,
                    batch,
                    steps,
                    checkpointing,
                    &device,
                ),
            })
        }
        #[cfg(not(feature = "cuda"))]
        (Device::Cuda(_), _) => Err(Device::no_cuda()),
    }
}
