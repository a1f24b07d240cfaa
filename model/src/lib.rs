//! PokeNet in burn: a sequence of point clouds of an articulated object being operated goes in;
//! an ordered set of joints (type, axis, anchor, order, per-frame state) comes out.
//!
//! Laid out like burn's guide:
//! - [`data`]: sequences read from a corpus, the official per-sequence normalisation and its
//!   inverse, seeded augmentation, batches;
//! - [`model`]: [`PokeNetConfig`] (official defaults, [`PokeNetConfig::small`]) and the network
//!   ([`pointnet`] set abstraction over [`sampling`]'s index tensors, a [CLS] transformer per
//!   frame, a temporal transformer, a DETR-style decoder, per-slot heads, the state decoder);
//! - [`matcher`] (Hungarian matching, official cost), [`loss`] (the composite loss),
//!   [`metrics`] (official metrics with 95 % intervals);
//! - [`training`] (`AdamW`, cosine schedule, clipping, checkpoints, resume, logs) and
//!   [`inference`] (evaluation, prediction, JSON and URDF);
//! - [`backend`]: the CPU backend (burn `flex`) and, with the `cuda` feature, the GPU one, with
//!   non-generic entry points for the command line; [`bench`] measures speed and memory.
//!
//! # Conventions
//! - **Clip frame**: the depth camera's optical frame (`OpenCV`: x right, y down, z forward),
//!   metres. Inputs, labels and predictions are all in it; nothing is moved into a world frame.
//! - **Normalised units**: every sequence is shifted by its first frame's mean point and divided
//!   by that frame's largest distance from it ([`data::Normalisation`]); the network, the losses
//!   and the matcher work in these units, predictions and metrics are mapped back to metres.
//! - **Joints** are in operation order (row 0 operated first); type 0 revolute, 1 prismatic;
//!   states are radians or metres, zero at the first frame; the network's state channels are
//!   (sin θ, cos θ, ρ).
//! - **Gravity** for augmentation is the clip's `gravity_in_clip` metadata where present, else
//!   the camera's +y (down in the image).
//! - **Tensor shapes** are written in comments as `[B, T, N, 3]` (batch, frames, points, xyz);
//!   `K` is the number of slots, `Q` tokens per frame, `d` the model width.
//! - Every random draw is seeded ([`data::rng_for`]); the same configuration and seed train the
//!   same network on the CPU backend.

mod error;

pub mod backend;
pub mod bench;
pub mod data;
pub mod files;
pub mod inference;
pub mod loss;
pub mod matcher;
pub mod metrics;
pub mod model;
pub mod plot;
pub mod pointnet;
pub mod sampling;
pub mod training;

pub use error::ModelError;
pub use model::{PokeNet, PokeNetConfig};
