//! The network: PointNet++ per frame, a [CLS] transformer per frame, a temporal transformer over
//! frames, a DETR-style decoder with K learnable queries, per-slot heads and the auxiliary
//! per-frame state decoder.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::transformer::{
    TransformerDecoder, TransformerDecoderConfig, TransformerDecoderInput, TransformerEncoder,
    TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor, TensorData};

use crate::pointnet::{SetAbstraction, SetAbstractionConfig};
use crate::sampling::{BatchSampling, SamplingSpec};

/// Every size of the network. The defaults are the official implementation's.
#[derive(Config, Debug, PartialEq)]
pub struct PokeNetConfig {
    /// Frames per sequence, T.
    #[config(default = 12)]
    pub frames: usize,
    /// Points per frame, N (the official code's default; its README trains with 4096).
    #[config(default = 8192)]
    pub points: usize,
    /// Joint slots (learnable queries), K: the most joints an object may have.
    #[config(default = 6)]
    pub slots: usize,
    /// Width of every token, `d_model`.
    #[config(default = 512)]
    pub d_model: usize,
    /// The set-abstraction layers of the PointNet++ encoder.
    #[config(
        default = "vec![SetAbstractionConfig::new(1024, 0.05, 32, vec![64, 64, 128]), SetAbstractionConfig::new(256, 0.10, 32, vec![128, 128, 256]), SetAbstractionConfig::new(64, 0.20, 32, vec![256, 256, 512])]"
    )]
    pub set_abstraction: Vec<SetAbstractionConfig>,
    /// Attention heads of every transformer.
    #[config(default = 8)]
    pub heads: usize,
    /// Width of the transformers' feed-forward layers (`PyTorch`'s default).
    #[config(default = 2048)]
    pub d_ff: usize,
    /// Layers of the per-frame [CLS] transformer.
    #[config(default = 2)]
    pub frame_layers: usize,
    /// Layers of the temporal transformer (pre-norm).
    #[config(default = 4)]
    pub temporal_layers: usize,
    /// Layers of the DETR-style joint decoder.
    #[config(default = 3)]
    pub decoder_layers: usize,
    /// Dropout in the transformers (active in training only).
    #[config(default = 0.1)]
    pub dropout: f64,
}

impl PokeNetConfig {
    /// The official configuration (the defaults).
    pub fn official() -> Self {
        Self::new()
    }

    /// A small configuration that trains in tests on two CPU cores: 256 points, `d_model` 64,
    /// the same structure with fewer and narrower layers (set abstraction 32/16/8 centroids of
    /// 8 neighbours: the grouped points of the first layer dominate the step time on a CPU).
    pub fn small() -> Self {
        Self::new()
            .with_points(256)
            .with_d_model(64)
            .with_set_abstraction(vec![
                SetAbstractionConfig::new(32, 0.25, 8, vec![32, 64]),
                SetAbstractionConfig::new(16, 0.5, 8, vec![64, 64]),
                SetAbstractionConfig::new(8, 1.0, 8, vec![64, 64]),
            ])
            .with_heads(4)
            .with_d_ff(128)
            .with_frame_layers(1)
            .with_temporal_layers(2)
            .with_decoder_layers(2)
            .with_dropout(0.0)
    }

    /// A configuration by name: `small` or `official`.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "small" => Some(Self::small()),
            "official" => Some(Self::official()),
            _ => None,
        }
    }

    /// The sampling of every set-abstraction layer.
    pub fn sampling(&self) -> Vec<SamplingSpec> {
        self.set_abstraction
            .iter()
            .map(SetAbstractionConfig::sampling)
            .collect()
    }

    /// Tokens per frame after the encoder, Q (the last layer's centroids).
    pub fn tokens(&self) -> usize {
        self.set_abstraction.last().map_or(0, |l| l.centroids)
    }

    /// Checks that the sizes fit together.
    pub fn validate(&self) -> Result<(), String> {
        if self.set_abstraction.is_empty() {
            return Err("set_abstraction: at least one layer is needed".into());
        }
        if self
            .set_abstraction
            .iter()
            .any(|l| l.mlp.is_empty() || l.neighbours == 0)
        {
            return Err("set_abstraction: every layer needs an MLP and neighbours".into());
        }
        let mut prev = self.points;
        for (i, l) in self.set_abstraction.iter().enumerate() {
            if l.centroids == 0 || l.centroids > prev {
                return Err(format!(
                    "set_abstraction[{i}].centroids = {} must be in 1..={prev}",
                    l.centroids
                ));
            }
            prev = l.centroids;
        }
        if self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(format!(
                "d_model {} is not a multiple of heads {}",
                self.d_model, self.heads
            ));
        }
        if self.frames == 0 || self.slots == 0 {
            return Err("frames and slots must be positive".into());
        }
        Ok(())
    }

    /// Builds the network with freshly initialised weights.
    pub fn init<B: Backend>(&self, device: &B::Device) -> PokeNet<B> {
        let d = self.d_model;
        let mut set_abstraction = Vec::with_capacity(self.set_abstraction.len());
        let mut channels = 0;
        for l in &self.set_abstraction {
            set_abstraction.push(l.init(channels, device));
            channels = l.out_channels();
        }
        let project = (channels != d).then(|| LinearConfig::new(channels, d).init(device));
        let encoder = |layers: usize, norm_first: bool| {
            TransformerEncoderConfig::new(d, self.d_ff, self.heads, layers)
                .with_dropout(self.dropout)
                .with_norm_first(norm_first)
                .init(device)
        };
        let embedding = |shape: Vec<usize>| {
            Initializer::Normal {
                mean: 0.0,
                std: 0.02,
            }
            .init::<B, 2, _>(shape, device)
        };
        PokeNet {
            set_abstraction,
            project,
            token_position: LinearConfig::new(3, d).init(device),
            cls: embedding(vec![1, d]),
            frame_encoder: encoder(self.frame_layers, false),
            frame_position: embedding(vec![self.frames, d]),
            temporal_encoder: encoder(self.temporal_layers, true),
            temporal_norm: LayerNormConfig::new(d).init(device),
            queries: embedding(vec![self.slots, d]),
            decoder: TransformerDecoderConfig::new(d, self.d_ff, self.heads, self.decoder_layers)
                .with_dropout(self.dropout)
                .init(device),
            confidence_head: Mlp2::new(d, 1, device),
            type_head: Mlp2::new(d, 2, device),
            axis_head: Mlp2::new(d, 3, device),
            anchor_head: Mlp2::new(d, 3, device),
            order_head: Mlp2::new(d, 1, device),
            state_head: Mlp2::new(d, 3, device),
        }
    }
}

/// A two-layer head: `Linear → ReLU → Linear`.
#[derive(Module, Debug)]
pub struct Mlp2<B: Backend> {
    hidden: Linear<B>,
    out: Linear<B>,
}

impl<B: Backend> Mlp2<B> {
    fn new(d: usize, out: usize, device: &B::Device) -> Self {
        Self {
            hidden: LinearConfig::new(d, d).init(device),
            out: LinearConfig::new(d, out).init(device),
        }
    }

    /// `[..., d]` → `[..., out]`.
    pub fn forward<const D: usize>(&self, x: Tensor<B, D>) -> Tensor<B, D> {
        self.out.forward(relu(self.hidden.forward(x)))
    }
}

/// The network.
#[derive(Module, Debug)]
pub struct PokeNet<B: Backend> {
    set_abstraction: Vec<SetAbstraction<B>>,
    /// Only where the last set-abstraction width differs from `d_model`.
    project: Option<Linear<B>>,
    token_position: Linear<B>,
    cls: Param<Tensor<B, 2>>,
    frame_encoder: TransformerEncoder<B>,
    frame_position: Param<Tensor<B, 2>>,
    temporal_encoder: TransformerEncoder<B>,
    temporal_norm: LayerNorm<B>,
    queries: Param<Tensor<B, 2>>,
    decoder: TransformerDecoder<B>,
    confidence_head: Mlp2<B>,
    type_head: Mlp2<B>,
    axis_head: Mlp2<B>,
    anchor_head: Mlp2<B>,
    order_head: Mlp2<B>,
    state_head: Mlp2<B>,
}

/// A batch of normalised point-cloud sequences ready for the network.
#[derive(Clone, Debug)]
pub struct PointInput<B: Backend> {
    /// `[B·T·N, 3]` points, sequence-major, then frame, then point.
    pub xyz: Tensor<B, 2>,
    /// Per set-abstraction layer: `[B·T·S_l]` centroid rows and `[B·T·S_l·k_l]` neighbour rows.
    pub indices: Vec<(Tensor<B, 1, Int>, Tensor<B, 1, Int>)>,
    /// B.
    pub batch: usize,
    /// T.
    pub frames: usize,
}

impl<B: Backend> PointInput<B> {
    /// Builds the input from `batch × frames` frames of points (each `frames[i]` one frame,
    /// sequence-major), sampling every frame with `config`'s layers in parallel.
    pub fn new(
        frames: &[Vec<[f32; 3]>],
        batch: usize,
        config: &PokeNetConfig,
        device: &B::Device,
    ) -> Self {
        let sampling = crate::sampling::batch_sampling(frames, &config.sampling());
        Self::from_sampling(frames, batch, &sampling, device)
    }

    /// Builds the input from frames and their precomputed sampling.
    pub fn from_sampling(
        frames: &[Vec<[f32; 3]>],
        batch: usize,
        sampling: &BatchSampling,
        device: &B::Device,
    ) -> Self {
        let flat: Vec<f32> = frames.iter().flatten().flatten().copied().collect();
        let rows = flat.len() / 3;
        let xyz = Tensor::from_data(TensorData::new(flat, [rows, 3]), device);
        let int = |v: &Vec<i64>| Tensor::from_data(TensorData::new(v.clone(), [v.len()]), device);
        let indices = sampling
            .centroids
            .iter()
            .zip(&sampling.neighbours)
            .map(|(c, n)| (int(c), int(n)))
            .collect();
        Self {
            xyz,
            indices,
            batch,
            frames: frames.len() / batch.max(1),
        }
    }
}

/// The network's raw outputs for a batch, in normalised units.
#[derive(Clone, Debug)]
pub struct PokeNetOutput<B: Backend> {
    /// `[B, K]` confidence logits (σ gives `c_k`).
    pub confidence_logit: Tensor<B, 2>,
    /// `[B, K, 2]` type logits (revolute, prismatic).
    pub type_logits: Tensor<B, 3>,
    /// `[B, K, 3]` unit axis directions.
    pub axis: Tensor<B, 3>,
    /// `[B, K, 3]` anchor points (normalised units).
    pub anchor: Tensor<B, 3>,
    /// `[B, K]` order scores in [0, 1].
    pub order: Tensor<B, 2>,
    /// `[B, K, T, 3]` per-frame states: (sin θ, cos θ, ·) for revolute, (·, ·, ρ) for prismatic.
    pub state: Tensor<B, 4>,
}

impl<B: Backend> PokeNet<B> {
    /// The forward pass.
    pub fn forward(&self, input: PointInput<B>) -> PokeNetOutput<B> {
        let (b, t) = (input.batch, input.frames);
        let mut xyz = input.xyz; // [B·T·N, 3]
        let mut features = None;
        for (layer, (centroids, neighbours)) in self.set_abstraction.iter().zip(input.indices) {
            let (new_xyz, f) = layer.forward(xyz, features, centroids, neighbours);
            xyz = new_xyz; // [B·T·S_l, 3]
            features = Some(f); // [B·T·S_l, C_l]
        }
        let mut tokens = features.expect("at least one set-abstraction layer"); // [B·T·Q, C]
        if let Some(p) = &self.project {
            tokens = p.forward(tokens); // [B·T·Q, d]
        }
        let tokens = tokens + self.token_position.forward(xyz); // [B·T·Q, d]
        let d = tokens.dims()[1];
        let q = tokens.dims()[0] / (b * t);
        let tokens = tokens.reshape([b * t, q, d]); // [B·T, Q, d]
        let cls = self.cls.val().reshape([1, 1, d]).repeat_dim(0, b * t); // [B·T, 1, d]
        let seq = Tensor::cat(vec![cls, tokens], 1); // [B·T, Q + 1, d]
        let encoded = self
            .frame_encoder
            .forward(TransformerEncoderInput::new(seq));
        let frame = encoded.slice([0..b * t, 0..1, 0..d]).reshape([b, t, d]); // [B, T, d]
        let frame = frame
            + self
                .frame_position
                .val()
                .slice([0..t, 0..d])
                .unsqueeze_dim::<3>(0);
        let memory = self.temporal_norm.forward(
            self.temporal_encoder
                .forward(TransformerEncoderInput::new(frame)),
        ); // [B, T, d]
        let k = self.queries.dims()[0];
        let queries = self.queries.val().unsqueeze_dim::<3>(0).repeat_dim(0, b); // [B, K, d]
        let slots = self
            .decoder
            .forward(TransformerDecoderInput::new(queries, memory.clone())); // [B, K, d]

        let confidence_logit = self.confidence_head.forward(slots.clone()).reshape([b, k]);
        let type_logits = self.type_head.forward(slots.clone()); // [B, K, 2]
        let raw_axis = self.axis_head.forward(slots.clone()); // [B, K, 3]
        let norm = raw_axis
            .clone()
            .powi_scalar(2)
            .sum_dim(2)
            .sqrt()
            .clamp_min(1e-6); // [B, K, 1]
        let axis = raw_axis / norm; // [B, K, 3]
        let anchor = self.anchor_head.forward(slots.clone()); // [B, K, 3]
        let order = sigmoid(self.order_head.forward(slots.clone())).reshape([b, k]); // [B, K]
        let per_frame = slots.unsqueeze_dim::<4>(2) + memory.unsqueeze_dim::<4>(1); // [B, K, T, d]
        let state = self.state_head.forward(per_frame); // [B, K, T, 3]
        PokeNetOutput {
            confidence_logit,
            type_logits,
            axis,
            anchor,
            order,
            state,
        }
    }
}

#[cfg(test)]
impl<B: Backend> PokeNet<B> {
    /// Ids of the batch-norm running statistics: state, not parameters, so they get no gradient.
    fn running_state_ids(&self) -> Vec<burn::module::ParamId> {
        use burn::module::{ModuleVisitor, Param};
        struct Ids(Vec<burn::module::ParamId>);
        impl<B: Backend> ModuleVisitor<B> for Ids {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
                self.0.push(param.id);
            }
        }
        let mut out = Vec::new();
        for layer in &self.set_abstraction {
            for norm in layer.norms_for_tests() {
                let mut ids = Ids(Vec::new());
                norm.visit(&mut ids);
                out.extend(
                    ids.0
                        .into_iter()
                        .filter(|id| *id != norm.gamma.id && *id != norm.beta.id),
                );
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::tests::sequence;
    use crate::loss::{LossConfig, loss_terms, match_batch};
    use burn::backend::{Autodiff, Flex};
    use burn::module::{ModuleVisitor, ParamId};
    use burn::tensor::backend::AutodiffBackend;

    fn tiny() -> PokeNetConfig {
        PokeNetConfig::small()
            .with_frames(3)
            .with_points(96)
            .with_set_abstraction(vec![
                SetAbstractionConfig::new(32, 0.2, 8, vec![16, 32]),
                SetAbstractionConfig::new(8, 0.4, 4, vec![32, 48]),
            ])
    }

    fn samples(config: &PokeNetConfig) -> Vec<crate::data::Sample> {
        (0..2)
            .map(|i| {
                sequence(&format!("s{i}"), 5, 120, i)
                    .to_sample(config, None)
                    .unwrap()
            })
            .collect()
    }

    #[test]
    fn official_config_has_the_official_sizes() {
        let c = PokeNetConfig::official();
        assert_eq!((c.frames, c.points, c.slots, c.d_model), (12, 8192, 6, 512));
        let sa: Vec<_> = c
            .set_abstraction
            .iter()
            .map(|l| (l.centroids, l.neighbours, l.mlp.clone()))
            .collect();
        assert_eq!(sa[0], (1024, 32, vec![64, 64, 128]));
        assert_eq!(sa[1], (256, 32, vec![128, 128, 256]));
        assert_eq!(sa[2], (64, 32, vec![256, 256, 512]));
        assert_eq!(
            (c.frame_layers, c.heads, c.temporal_layers, c.decoder_layers),
            (2, 8, 4, 3)
        );
        assert!(c.validate().is_ok());
        assert!(PokeNetConfig::small().validate().is_ok());
    }

    #[test]
    fn config_round_trips_through_json() {
        let c = PokeNetConfig::small();
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<PokeNetConfig>(&json).unwrap(), c);
    }

    #[test]
    fn forward_gives_the_documented_shapes() {
        let config = tiny();
        let device = Default::default();
        let model = config.init::<Flex>(&device);
        let batch = crate::data::batch::<Flex>(&samples(&config), &config, &device);
        let out = model.forward(batch.input);
        assert_eq!(out.confidence_logit.dims(), [2, 6]);
        assert_eq!(out.type_logits.dims(), [2, 6, 2]);
        assert_eq!(out.axis.dims(), [2, 6, 3]);
        assert_eq!(out.anchor.dims(), [2, 6, 3]);
        assert_eq!(out.order.dims(), [2, 6]);
        assert_eq!(out.state.dims(), [2, 6, 3, 3]);
        let n: Vec<f32> = out
            .axis
            .powi_scalar(2)
            .sum_dim(2)
            .into_data()
            .to_vec()
            .unwrap();
        assert!(
            n.iter().all(|v| (v - 1.0).abs() < 1e-4),
            "axes are unit vectors: {n:?}"
        );
    }

    struct GradCheck<'a, B: AutodiffBackend> {
        grads: &'a B::Gradients,
        skip: Vec<ParamId>,
        zero: Vec<String>,
        checked: usize,
    }

    impl<B: AutodiffBackend> ModuleVisitor<B> for GradCheck<'_, B> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
            if self.skip.contains(&param.id) {
                return;
            }
            self.checked += 1;
            let nonzero = param
                .val()
                .grad(self.grads)
                .is_some_and(|g| g.abs().sum().into_scalar().elem::<f32>() > 0.0);
            if !nonzero {
                self.zero.push(format!("{} {:?}", param.id, param.shape()));
            }
        }
    }

    use burn::tensor::ElementConversion;

    #[test]
    fn every_parameter_gets_a_gradient_after_one_step() {
        type B = Autodiff<Flex>;
        let config = tiny();
        let device = Default::default();
        B::seed(&device, 3);
        let model = config.init::<B>(&device);
        let batch = crate::data::batch::<B>(&samples(&config), &config, &device);
        let out = model.forward(batch.input);
        let loss_config = LossConfig::new();
        let matches = match_batch(&out, &batch.targets, &loss_config);
        let loss = loss_terms(&out, &batch.targets, &matches, &loss_config).total(&loss_config);
        let grads = loss.backward();
        let mut check = GradCheck::<B> {
            grads: &grads,
            skip: model.running_state_ids(),
            zero: Vec::new(),
            checked: 0,
        };
        model.visit(&mut check);
        assert!(check.checked > 50, "{} parameter tensors", check.checked);
        assert!(check.zero.is_empty(), "no gradient: {:?}", check.zero);
    }
}
