//! PointNet++ set abstraction: group each centroid's neighbours (indices from
//! [`crate::sampling`]), run a shared MLP on their relative coordinates and features, max-pool.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor};

use crate::sampling::SamplingSpec;

/// One set-abstraction layer: sampling and the shared MLP's widths.
#[derive(Config, Debug, PartialEq)]
pub struct SetAbstractionConfig {
    /// Centroids chosen by farthest-point sampling.
    pub centroids: usize,
    /// Neighbourhood radius, in normalised units (the first frame fits in the unit sphere).
    pub radius: f32,
    /// Neighbours per centroid (k nearest; those outside the radius become the nearest).
    pub neighbours: usize,
    /// Widths of the shared MLP (1×1 convolutions in the official code), each followed by batch
    /// normalisation and `ReLU`.
    pub mlp: Vec<usize>,
}

impl SetAbstractionConfig {
    /// The sampling part.
    pub fn sampling(&self) -> SamplingSpec {
        SamplingSpec {
            centroids: self.centroids,
            radius: self.radius,
            neighbours: self.neighbours,
        }
    }

    /// Width of the layer's output features.
    pub fn out_channels(&self) -> usize {
        self.mlp.last().copied().unwrap_or(0)
    }

    /// Builds the layer for inputs with `in_channels` features per point (0 for raw points).
    pub fn init<B: Backend>(&self, in_channels: usize, device: &B::Device) -> SetAbstraction<B> {
        let mut layers = Vec::with_capacity(self.mlp.len());
        let mut norms = Vec::with_capacity(self.mlp.len());
        let mut width = in_channels + 3;
        for &out in &self.mlp {
            layers.push(LinearConfig::new(width, out).init(device));
            norms.push(BatchNormConfig::new(out).init(device));
            width = out;
        }
        SetAbstraction {
            layers,
            norms,
            neighbours: self.neighbours,
        }
    }
}

/// A set-abstraction layer.
#[derive(Module, Debug)]
pub struct SetAbstraction<B: Backend> {
    layers: Vec<Linear<B>>,
    norms: Vec<BatchNorm<B>>,
    neighbours: usize,
}

impl<B: Backend> SetAbstraction<B> {
    /// `xyz`: `[rows, 3]` points of the previous level (all frames stacked), `features`:
    /// `[rows, C]` or `None` for raw points, `centroids`: `[R]` row indices of the centroids,
    /// `neighbours`: `[R × k]` row indices of their neighbours. Returns the centroids' `[R, 3]`
    /// coordinates and `[R, C_out]` features.
    pub fn forward(
        &self,
        xyz: Tensor<B, 2>,
        features: Option<Tensor<B, 2>>,
        centroids: Tensor<B, 1, Int>,
        neighbours: Tensor<B, 1, Int>,
    ) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let k = self.neighbours;
        let r = centroids.dims()[0];
        let new_xyz = xyz.clone().select(0, centroids); // [R, 3]
        let grouped = xyz.select(0, neighbours.clone()).reshape([r, k, 3])
            - new_xyz.clone().unsqueeze_dim::<3>(1); // [R, k, 3], relative to the centroid
        let mut x = match features {
            Some(f) => {
                let c = f.dims()[1];
                let grouped_f = f.select(0, neighbours).reshape([r, k, c]); // [R, k, C]
                Tensor::cat(vec![grouped, grouped_f], 2) // [R, k, 3 + C]
            }
            None => grouped,
        };
        let width = x.dims()[2];
        let mut rows = x.reshape([r * k, width]); // [R·k, 3 + C]
        for (linear, norm) in self.layers.iter().zip(&self.norms) {
            rows = relu(norm.forward(linear.forward(rows))); // [R·k, C_i]
        }
        let out = rows.dims()[1];
        x = rows.reshape([r, k, out]);
        let pooled = x.max_dim(1).reshape([r, out]); // [R, C_out]
        (new_xyz, pooled)
    }
}

#[cfg(test)]
impl<B: Backend> SetAbstraction<B> {
    pub(crate) fn norms_for_tests(&self) -> &[BatchNorm<B>] {
        &self.norms
    }
}
