//! Speed and memory of the network on synthetic sequences: training step, inference per clip,
//! and the CPU sampling (farthest points, neighbours) inside both.

use std::time::Instant;

use burn::module::AutodiffModule;
use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
use burn::tensor::backend::AutodiffBackend;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::data::{Sample, Sequence, SequenceJoint, batch};
use crate::loss::{LossConfig, loss_terms, match_batch};
use crate::matcher::JointType;
use crate::model::PokeNetConfig;
use crate::training::Checkpointing;

/// What one configuration measured.
#[derive(Clone, Debug, Serialize)]
pub struct BenchFigures {
    /// Configuration name.
    pub config: String,
    /// Frames T.
    pub frames: usize,
    /// Points N.
    pub points: usize,
    /// Batch size.
    pub batch: usize,
    /// What the autodiff graph kept for the backward pass (`none`, `balanced`).
    pub checkpointing: Checkpointing,
    /// Parameters.
    pub parameters: usize,
    /// Training steps timed (after one warm-up step).
    pub steps: usize,
    /// Median seconds per training step (sampling, forward, matching, loss, backward, `AdamW`).
    pub step_s: f64,
    /// Median seconds of the CPU sampling of one training batch.
    pub sampling_s: f64,
    /// Median seconds to predict one clip (sampling and forward, batch 1).
    pub infer_s: f64,
    /// Peak resident memory of the process during this configuration's runs, bytes (Linux
    /// `VmHWM`, reset before the configuration where the kernel allows it).
    pub peak_rss_bytes: Option<u64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// A synthetic sequence: points on the faces of a box-like object 1.5 m away, with a revolute
/// and a prismatic joint.
pub fn synthetic_sequence(id: &str, frames: usize, points: usize, seed: u64) -> Sequence {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pts = Vec::with_capacity(frames * points);
    for _ in 0..frames {
        for _ in 0..points {
            let face = rng.random_range(0..3);
            let mut p: [f32; 3] = [0, 1, 2].map(|_| rng.random_range(-0.3f32..0.3));
            p[face] = if rng.random_bool(0.5) { 0.3 } else { -0.3 };
            pts.push([p[0], p[1], p[2] + 1.5]);
        }
    }
    let joint = |kind, axis, anchor_m, rate: f32| SequenceJoint {
        kind,
        axis,
        anchor_m,
        states: (0..frames).map(|t| rate * t as f32).collect(),
    };
    Sequence {
        id: id.into(),
        category: "synthetic".into(),
        split: "train".into(),
        frames,
        points_per_frame: points,
        points: pts,
        joints: vec![
            joint(JointType::Revolute, [0.0, 1.0, 0.0], [0.3, 0.0, 1.2], 0.1),
            joint(
                JointType::Prismatic,
                [0.0, 0.0, -1.0],
                [0.0, 0.2, 1.2],
                0.02,
            ),
        ],
        gravity: None,
    }
}

fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn reset_peak_rss() {
    // Writing 5 to clear_refs resets VmHWM (Linux ≥ 4.0); harmless where it is refused.
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Measures one configuration: `steps` training steps of `batch` sequences and `steps`
/// single-clip predictions. `checkpointing` names the strategy `B` was built with (it is only
/// recorded).
pub fn bench_config<B: AutodiffBackend>(
    name: &str,
    config: &PokeNetConfig,
    batch_size: usize,
    steps: usize,
    checkpointing: Checkpointing,
    device: &B::Device,
) -> BenchFigures {
    reset_peak_rss();
    B::seed(device, 1);
    let mut model = config.init::<B>(device);
    let parameters = burn::module::Module::num_params(&model);
    let mut optim = AdamWConfig::new().init::<B, crate::model::PokeNet<B>>();
    let loss = LossConfig::new();
    let samples: Vec<Sample> = (0..batch_size)
        .map(|i| {
            synthetic_sequence(&format!("b{i}"), config.frames, config.points, i as u64)
                .to_sample(config, None)
                .expect("synthetic sequences fit their configuration")
        })
        .collect();
    let mut step_times = Vec::new();
    let mut sampling_times = Vec::new();
    for step in 0..=steps {
        let t0 = Instant::now();
        let b = batch::<B>(&samples, config, device);
        let t_sampled = t0.elapsed().as_secs_f64();
        let out = model.forward(b.input);
        let matches = match_batch(&out, &b.targets, &loss);
        let l = loss_terms(&out, &b.targets, &matches, &loss).total(&loss);
        let grads = GradientsParams::from_grads(l.backward(), &model);
        model = optim.step(1e-4, model, grads);
        // Reading a value waits for the backend to finish.
        let _ = burn::module::Module::num_params(&model);
        if step > 0 {
            step_times.push(t0.elapsed().as_secs_f64());
            sampling_times.push(t_sampled);
        }
    }
    let inner = model.valid();
    let mut infer_times = Vec::new();
    for _ in 0..=steps {
        let t0 = Instant::now();
        let b = batch::<B::InnerBackend>(&samples[..1], config, device);
        let out = inner.forward(b.input);
        let _ = crate::inference::slot_outputs(&out);
        infer_times.push(t0.elapsed().as_secs_f64());
    }
    infer_times.remove(0);
    BenchFigures {
        config: name.into(),
        frames: config.frames,
        points: config.points,
        batch: batch_size,
        checkpointing,
        parameters,
        steps,
        step_s: median(step_times),
        sampling_s: median(sampling_times),
        infer_s: median(infer_times),
        peak_rss_bytes: peak_rss(),
    }
}
