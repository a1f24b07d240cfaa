//! Inference: loading a run's checkpoint, evaluating samples, predicting the ordered joints of
//! a clip in metres and radians (JSON and URDF).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use burn::tensor::backend::Backend;
use serde::{Deserialize, Serialize};

use pokenet_annotate::{UrdfJoint, urdf_name, write_urdf_joint};

use crate::ModelError;
use crate::data::{Normalisation, Sample, Sequence, batch};
use crate::files::read_json;
use crate::loss::{LossConfig, LossValues, loss_terms, match_batch};
use crate::matcher::JointType;
use crate::metrics::{SequenceErrors, SlotOutput, evaluate_sequence};
use crate::model::{PokeNet, PokeNetConfig, PokeNetOutput};
use crate::training::{TrainingConfig, load_model, run_files};

/// Reads every slot of every sequence of an output back to the CPU.
pub fn slot_outputs<B: Backend>(out: &PokeNetOutput<B>) -> Vec<Vec<SlotOutput>> {
    let [_, k, t, _] = out.state.dims();
    let read = |d: burn::tensor::TensorData| d.convert::<f32>().to_vec::<f32>().unwrap_or_default();
    let order = read(out.order.clone().into_data());
    let state = read(out.state.clone().into_data());
    crate::loss::slot_guesses(out)
        .into_iter()
        .enumerate()
        .map(|(i, guesses)| {
            guesses
                .into_iter()
                .enumerate()
                .map(|(s, g)| {
                    let r = i * k + s;
                    SlotOutput {
                        confidence_logit: g.confidence_logit,
                        type_logits: g.type_logits,
                        axis: g.axis,
                        anchor: g.anchor,
                        order: order[r],
                        state: (0..t)
                            .map(|f| {
                                let o = 3 * (r * t + f);
                                [state[o], state[o + 1], state[o + 2]]
                            })
                            .collect(),
                    }
                })
                .collect()
        })
        .collect()
}

/// Runs the model over samples in batches: per-sequence errors (official metrics) and the mean
/// loss.
pub fn evaluate_samples<B: Backend>(
    model: &PokeNet<B>,
    samples: &[Sample],
    config: &PokeNetConfig,
    loss: &LossConfig,
    batch_size: usize,
) -> (Vec<SequenceErrors>, LossValues) {
    let device = model.devices().into_iter().next().unwrap_or_default();
    let mut errors = Vec::with_capacity(samples.len());
    let mut losses = Vec::new();
    for chunk in samples.chunks(batch_size.max(1)) {
        let b = batch::<B>(chunk, config, &device);
        let out = model.forward(b.input);
        let matches = match_batch(&out, &b.targets, loss);
        let v = loss_terms(&out, &b.targets, &matches, loss).values(loss);
        for (slots, sample) in slot_outputs(&out).iter().zip(chunk) {
            errors.push(evaluate_sequence(slots, sample, &loss.match_weights()));
        }
        losses.push(v);
    }
    (errors, LossValues::mean(&losses))
}

use burn::module::Module as _;

/// A trained network with its configuration, loaded from a run folder.
#[derive(Debug)]
pub struct Predictor<B: Backend> {
    /// The run's configuration.
    pub config: TrainingConfig,
    /// The network.
    pub model: PokeNet<B>,
    /// The weights file loaded.
    pub weights: PathBuf,
}

impl<B: Backend> Predictor<B> {
    /// Loads `run/config.json` and the best checkpoint (the last one if there is no best).
    /// With `expected`, the run's network configuration must equal it.
    pub fn load(
        run: &Path,
        expected: Option<&PokeNetConfig>,
        device: &B::Device,
    ) -> Result<Self, ModelError> {
        let config_path = run.join(run_files::CONFIG);
        let config: TrainingConfig = read_json(&config_path)?;
        if let Some(e) = expected
            && e != &config.model
        {
            return Err(ModelError::CheckpointMismatch {
                path: config_path,
                message: config_difference(e, &config.model),
            });
        }
        let best = run.join(run_files::MODEL_BEST);
        let weights = if best.exists() {
            best
        } else {
            run.join(run_files::MODEL_LAST)
        };
        let model = load_model::<B>(&config.model, &weights, device)?;
        Ok(Self {
            config,
            model,
            weights,
        })
    }

    /// Predicts the joints of one sequence.
    pub fn predict(&self, sequence: &Sequence) -> Result<Prediction, ModelError> {
        let sample = sequence.to_sample(&self.config.model, None)?;
        let device = self.model.devices().into_iter().next().unwrap_or_default();
        let b = batch::<B>(std::slice::from_ref(&sample), &self.config.model, &device);
        let out = self.model.forward(b.input);
        let slots = slot_outputs(&out).remove(0);
        Ok(Prediction::from_slots(
            &sequence.id,
            &slots,
            &sample.normalisation,
        ))
    }
}

/// How two network configurations differ, for error messages.
pub fn config_difference(a: &PokeNetConfig, b: &PokeNetConfig) -> String {
    let (ja, jb) = (
        serde_json::to_value(a).unwrap_or_default(),
        serde_json::to_value(b).unwrap_or_default(),
    );
    let mut fields = Vec::new();
    if let (Some(ma), Some(mb)) = (ja.as_object(), jb.as_object()) {
        for (k, va) in ma {
            if mb.get(k) != Some(va) {
                fields.push(format!(
                    "{k}: asked {va}, checkpoint {}",
                    mb.get(k).cloned().unwrap_or_default()
                ));
            }
        }
    }
    format!(
        "the checkpoint was trained with another configuration ({})",
        fields.join("; ")
    )
}

/// `format` of a prediction file.
pub const PREDICTION_FORMAT: &str = "pokenet.prediction";
/// `format_version` of a prediction file.
pub const PREDICTION_VERSION: u32 = 1;

/// One predicted joint, in the clip frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PredictedJoint {
    /// The slot it came from.
    pub slot: usize,
    /// Revolute or prismatic.
    #[serde(rename = "type")]
    pub kind: JointType,
    /// Probability of that type.
    pub type_probability: f32,
    /// σ(confidence).
    pub confidence: f32,
    /// Order score (lower was operated first).
    pub order_score: f32,
    /// Unit axis direction.
    pub axis: [f32; 3],
    /// A point on the axis, metres.
    pub anchor_m: [f32; 3],
    /// `[T]` state per frame: radians (revolute) or metres (prismatic).
    pub states: Vec<f32>,
    /// Smallest and largest predicted state (an observed range, not a mechanical limit).
    pub observed_range: [f32; 2],
}

/// The prediction for one clip.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// [`PREDICTION_FORMAT`].
    pub format: String,
    /// [`PREDICTION_VERSION`].
    pub format_version: u32,
    /// Clip id.
    pub clip_id: String,
    /// The frame of axes and anchors.
    pub frame: String,
    /// Confidence threshold μ used to keep joints.
    pub threshold: f32,
    /// Joints with confidence above the threshold, sorted by order score.
    pub joints: Vec<PredictedJoint>,
    /// Every slot, kept or not, in slot order.
    pub slots: Vec<PredictedJoint>,
}

fn softmax2(l: [f32; 2]) -> [f32; 2] {
    let m = l[0].max(l[1]);
    let (a, b) = ((l[0] - m).exp(), (l[1] - m).exp());
    [a / (a + b), b / (a + b)]
}

impl Prediction {
    /// Decodes slots (normalised units) into metres and radians, keeps those above 0.5 and sorts
    /// them by order score.
    pub fn from_slots(clip_id: &str, slots: &[SlotOutput], n: &Normalisation) -> Self {
        let threshold = 0.5;
        let decoded: Vec<PredictedJoint> = slots
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let kind = s.kind();
                let states: Vec<f32> = s.states_as(kind, n).into_iter().map(|v| v as f32).collect();
                let lo = states.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = states.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                PredictedJoint {
                    slot: i,
                    kind,
                    type_probability: softmax2(s.type_logits)[kind.class()],
                    confidence: s.confidence(),
                    order_score: s.order,
                    axis: s.axis,
                    anchor_m: n.point_m(s.anchor),
                    states,
                    observed_range: if lo.is_finite() { [lo, hi] } else { [0.0, 0.0] },
                }
            })
            .collect();
        let mut joints: Vec<PredictedJoint> = decoded
            .iter()
            .filter(|j| j.confidence > threshold)
            .cloned()
            .collect();
        joints.sort_by(|a, b| a.order_score.total_cmp(&b.order_score));
        Self {
            format: PREDICTION_FORMAT.into(),
            format_version: PREDICTION_VERSION,
            clip_id: clip_id.into(),
            frame: "clip frame: the depth camera's optical frame (OpenCV: x right, y down, z forward), metres".into(),
            threshold,
            joints,
            slots: decoded,
        }
    }

    /// The kept joints as URDF: a `base` link and one child link per joint, in predicted order,
    /// each joint's origin at its anchor (in the clip frame, rotation identity) with its axis;
    /// limits are the predicted observed range.
    pub fn to_urdf(&self) -> String {
        let name = urdf_name;
        let mut out = format!(
            "<?xml version=\"1.0\"?>\n<!-- PokeNet prediction for clip {}: frame = the depth camera's optical frame (OpenCV), metres; limits are the predicted observed range, not mechanical limits -->\n<robot name=\"{}\">\n  <link name=\"base\"/>\n",
            name(&self.clip_id),
            name(&self.clip_id)
        );
        for (i, _) in self.joints.iter().enumerate() {
            let _ = writeln!(out, "  <link name=\"part_{i}\"/>");
        }
        for (i, j) in self.joints.iter().enumerate() {
            let kind = match j.kind {
                JointType::Revolute => "revolute",
                JointType::Prismatic => "prismatic",
            };
            let joint_name = format!("joint_{i}");
            let child = format!("part_{i}");
            let comment = format!(
                "confidence {:.3}, order score {:.3}",
                j.confidence, j.order_score
            );
            write_urdf_joint(
                &mut out,
                &UrdfJoint {
                    name: &joint_name,
                    kind,
                    comment: Some(&comment),
                    parent: "base",
                    child: &child,
                    origin_m: j.anchor_m.map(f64::from),
                    axis: j.axis.map(f64::from),
                    limits: j.observed_range.map(f64::from),
                },
            );
        }
        out.push_str("</robot>\n");
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prediction_keeps_confident_slots_in_order_and_maps_back_to_metres() {
        let n = Normalisation {
            centre_m: [0.0, 0.0, 1.0],
            scale_m: 0.5,
        };
        let slot = |conf: f32, order: f32, kind: [f32; 2]| SlotOutput {
            confidence_logit: conf,
            type_logits: kind,
            axis: [0.0, 1.0, 0.0],
            anchor: [0.2, 0.0, 0.0],
            order,
            state: vec![[0.0, 1.0, 0.0], [0.5f32.sin(), 0.5f32.cos(), 0.4]],
        };
        let p = Prediction::from_slots(
            "c",
            &[
                slot(2.0, 0.9, [1.0, 0.0]),
                slot(-2.0, 0.1, [0.0, 0.0]),
                slot(1.0, 0.2, [0.0, 1.0]),
            ],
            &n,
        );
        assert_eq!(
            p.joints.iter().map(|j| j.slot).collect::<Vec<_>>(),
            vec![2, 0]
        );
        assert_eq!(p.joints[1].kind, JointType::Revolute);
        assert!((p.joints[1].states[1] - 0.5).abs() < 1e-6);
        assert!(
            (p.joints[0].states[1] - 0.2).abs() < 1e-6,
            "0.4 normalised = 0.2 m"
        );
        assert!(
            (p.joints[0].anchor_m[0] - 0.1).abs() < 1e-6
                && (p.joints[0].anchor_m[2] - 1.0).abs() < 1e-6
        );
        let urdf = p.to_urdf();
        assert!(urdf.contains("type=\"prismatic\"") && urdf.contains("type=\"revolute\""));
        assert_eq!(urdf.matches("<joint ").count(), 2);
        let json = serde_json::to_string(&p).unwrap();
        assert_eq!(serde_json::from_str::<Prediction>(&json).unwrap(), p);
    }
}
