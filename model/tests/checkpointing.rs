//! Balanced checkpointing changes what the autodiff graph keeps, not the maths.
//!
//! Its own test binary with a single test: the dropout masks come from burn's process-wide
//! random generator, which tests running beside it in the same process would draw from.

use burn::module::{AutodiffModule, Module, ModuleVisitor, Param, ParamId};
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{ElementConversion, Tensor};
use pokenet_model::backend::{CpuTraining, CpuTrainingBalanced};
use pokenet_model::bench::synthetic_sequence;
use pokenet_model::data::{Sample, batch};
use pokenet_model::loss::{LossConfig, loss_terms, match_batch};
use pokenet_model::{PokeNet, PokeNetConfig};

/// Every parameter's gradient by id, in visiting order.
struct CollectGrads<'a, B: AutodiffBackend> {
    grads: &'a B::Gradients,
    out: Vec<(ParamId, Vec<f32>)>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for CollectGrads<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(g) = param.val().grad(self.grads) {
            let values = g.into_data().convert::<f32>().to_vec().unwrap();
            self.out.push((param.id, values));
        }
    }
}

/// One training step's loss and gradients of `model` (on backend `B`), with the dropout masks
/// drawn from seed 11.
fn loss_and_grads<B: AutodiffBackend>(
    model: &PokeNet<B>,
    config: &PokeNetConfig,
    samples: &[Sample],
) -> (f32, Vec<(ParamId, Vec<f32>)>) {
    let device = Default::default();
    let batch = batch::<B>(samples, config, &device);
    B::seed(&device, 11);
    let out = model.forward(batch.input);
    let loss_config = LossConfig::new();
    let matches = match_batch(&out, &batch.targets, &loss_config);
    let loss = loss_terms(&out, &batch.targets, &matches, &loss_config).total(&loss_config);
    let value = loss.clone().into_scalar().elem::<f32>();
    let grads = loss.backward();
    let mut collect = CollectGrads::<B> {
        grads: &grads,
        out: Vec::new(),
    };
    model.visit(&mut collect);
    (value, collect.out)
}

#[test]
fn balanced_checkpointing_gives_the_same_loss_and_gradients() {
    // The same weights on burn's default autodiff (everything kept) and with balanced
    // checkpointing (batch norm's and ReLU's intermediates recomputed in the backward pass),
    // on the small configuration: the loss and every parameter's gradient must agree. Dropout
    // is on, so its masks must be kept, not drawn again.
    let config = PokeNetConfig::small().with_dropout(0.1);
    let device = Default::default();
    CpuTraining::seed(&device, 5);
    // The first `valid` initialises every (lazy) parameter; both copies get these values.
    // (Not a clone of an inner module: that would drop the parameters' `require_grad`.)
    let weights = config.init::<CpuTraining>(&device);
    let samples: Vec<Sample> = (0..2)
        .map(|i| {
            synthetic_sequence(&format!("s{i}"), config.frames, config.points, i)
                .to_sample(&config, None)
                .unwrap()
        })
        .collect();
    let (loss_kept, grads_kept) = loss_and_grads(
        &PokeNet::<CpuTraining>::from_inner(weights.valid()),
        &config,
        &samples,
    );
    let (loss_balanced, grads_balanced) = loss_and_grads(
        &PokeNet::<CpuTrainingBalanced>::from_inner(weights.valid()),
        &config,
        &samples,
    );
    assert!(loss_kept.is_finite() && loss_kept > 0.0, "loss {loss_kept}");
    assert!(
        (loss_kept - loss_balanced).abs() <= 1e-5 * loss_kept.abs(),
        "loss {loss_kept} kept, {loss_balanced} balanced"
    );
    assert!(grads_kept.len() > 50, "{} gradients", grads_kept.len());
    assert_eq!(grads_kept.len(), grads_balanced.len());
    let mut worst = 0.0f32;
    for ((id_a, a), (id_b, b)) in grads_kept.iter().zip(&grads_balanced) {
        assert_eq!(id_a, id_b);
        assert_eq!(a.len(), b.len());
        let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "parameter {id_a} has a zero gradient");
        let diff = a
            .iter()
            .zip(b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        worst = worst.max(diff / scale);
    }
    eprintln!(
        "loss {loss_kept} / {loss_balanced}; {} gradients, largest difference {worst:e} of the tensor's largest value",
        grads_kept.len()
    );
    assert!(
        worst <= 1e-5,
        "largest gradient difference {worst:e} of the tensor's largest value"
    );
}
