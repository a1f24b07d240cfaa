//! The composite loss on Hungarian-matched slots (official definitions):
//! confidence BCE (unmatched slots weighted 0.5), type cross-entropy, axis 1 − |cos|, squared
//! point-to-line distance of the anchor, order L1 to r / max(1, M − 1) plus the ranking hinge
//! `relu(m − (o_j − o_i))`, and the masked state MSE (revolute channels normalised to unit length).

use burn::config::Config;
use burn::tensor::activation::{log_softmax, relu};
use burn::tensor::backend::Backend;
use burn::tensor::{ElementConversion, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::data::JointTarget;
use crate::matcher::{JointType, MatchWeights, SlotGuess, match_slots};
use crate::model::PokeNetOutput;

/// Weights of the loss terms and the matcher.
#[derive(Config, Debug, PartialEq)]
pub struct LossConfig {
    /// λ of the confidence BCE.
    #[config(default = 1.0)]
    pub confidence: f32,
    /// Weight of an unmatched slot in the confidence BCE (matched slots weigh 1).
    #[config(default = 0.5)]
    pub unmatched_weight: f32,
    /// λ of the type cross-entropy.
    #[config(default = 1.0)]
    pub kind: f32,
    /// λ of the axis loss 1 − |cos|.
    #[config(default = 1.0)]
    pub axis: f32,
    /// λ of the squared point-to-line anchor distance.
    #[config(default = 1.0)]
    pub point: f32,
    /// λ of the order L1.
    #[config(default = 1.0)]
    pub order: f32,
    /// λ of the order ranking hinge.
    #[config(default = 0.5)]
    pub rank: f32,
    /// Margin m of the ranking hinge.
    #[config(default = 0.1)]
    pub rank_margin: f32,
    /// λ of the state MSE.
    #[config(default = 1.0)]
    pub state: f32,
    /// Matching cost weight of type NLL.
    #[config(default = 1.0)]
    pub match_kind: f32,
    /// Matching cost weight of 1 − |cos|.
    #[config(default = 1.0)]
    pub match_axis: f32,
    /// Matching cost weight of the point-to-line distance.
    #[config(default = 1.0)]
    pub match_point: f32,
    /// Matching cost weight w of −w·σ(confidence).
    #[config(default = 1.0)]
    pub match_confidence: f32,
}

impl LossConfig {
    /// The matcher's weights.
    pub fn match_weights(&self) -> MatchWeights {
        MatchWeights {
            kind: self.match_kind,
            axis: self.match_axis,
            point: self.match_point,
            confidence: self.match_confidence,
        }
    }
}

/// Each term of the loss as a scalar tensor `[1]`.
#[derive(Clone, Debug)]
pub struct LossTerms<B: Backend> {
    /// Confidence BCE.
    pub confidence: Tensor<B, 1>,
    /// Type cross-entropy.
    pub kind: Tensor<B, 1>,
    /// Axis 1 − |cos|.
    pub axis: Tensor<B, 1>,
    /// Squared point-to-line distance.
    pub point: Tensor<B, 1>,
    /// Order L1.
    pub order: Tensor<B, 1>,
    /// Ranking hinge.
    pub rank: Tensor<B, 1>,
    /// State MSE.
    pub state: Tensor<B, 1>,
}

/// The terms' values, for the metrics log.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossValues {
    /// Weighted total.
    pub total: f32,
    /// Confidence BCE.
    pub confidence: f32,
    /// Type cross-entropy.
    pub kind: f32,
    /// Axis 1 − |cos|.
    pub axis: f32,
    /// Squared point-to-line distance.
    pub point: f32,
    /// Order L1.
    pub order: f32,
    /// Ranking hinge.
    pub rank: f32,
    /// State MSE.
    pub state: f32,
}

impl LossValues {
    /// The mean of each term over some values (zeros for none).
    pub fn mean(values: &[LossValues]) -> Self {
        let n = values.len().max(1) as f32;
        let sum = |f: fn(&LossValues) -> f32| values.iter().map(f).sum::<f32>() / n;
        Self {
            total: sum(|v| v.total),
            confidence: sum(|v| v.confidence),
            kind: sum(|v| v.kind),
            axis: sum(|v| v.axis),
            point: sum(|v| v.point),
            order: sum(|v| v.order),
            rank: sum(|v| v.rank),
            state: sum(|v| v.state),
        }
    }
}

impl<B: Backend> LossTerms<B> {
    /// Weighted sum `[1]`.
    pub fn total(&self, c: &LossConfig) -> Tensor<B, 1> {
        self.confidence.clone().mul_scalar(c.confidence)
            + self.kind.clone().mul_scalar(c.kind)
            + self.axis.clone().mul_scalar(c.axis)
            + self.point.clone().mul_scalar(c.point)
            + self.order.clone().mul_scalar(c.order)
            + self.rank.clone().mul_scalar(c.rank)
            + self.state.clone().mul_scalar(c.state)
    }

    /// The values (reads the tensors back).
    pub fn values(&self, c: &LossConfig) -> LossValues {
        let v = |t: &Tensor<B, 1>| t.clone().into_scalar().to_f32();
        LossValues {
            total: v(&self.total(c)),
            confidence: v(&self.confidence),
            kind: v(&self.kind),
            axis: v(&self.axis),
            point: v(&self.point),
            order: v(&self.order),
            rank: v(&self.rank),
            state: v(&self.state),
        }
    }
}

/// Reads a scalar element as `f32`.
trait ToF32 {
    fn to_f32(self) -> f32;
}

impl<E: burn::tensor::Element> ToF32 for E {
    fn to_f32(self) -> f32 {
        ElementConversion::elem::<f32>(self)
    }
}

/// The slots of sequence `b` of an output, read back for the matcher.
pub fn slot_guesses<B: Backend>(out: &PokeNetOutput<B>) -> Vec<Vec<SlotGuess>> {
    let [b, k] = out.confidence_logit.dims();
    let read = |t: TensorData| t.convert::<f32>().to_vec::<f32>().unwrap_or_default();
    let conf = read(out.confidence_logit.clone().into_data());
    let kind = read(out.type_logits.clone().into_data());
    let axis = read(out.axis.clone().into_data());
    let anchor = read(out.anchor.clone().into_data());
    (0..b)
        .map(|i| {
            (0..k)
                .map(|s| {
                    let r = i * k + s;
                    SlotGuess {
                        confidence_logit: conf[r],
                        type_logits: [kind[2 * r], kind[2 * r + 1]],
                        axis: [axis[3 * r], axis[3 * r + 1], axis[3 * r + 2]],
                        anchor: [anchor[3 * r], anchor[3 * r + 1], anchor[3 * r + 2]],
                    }
                })
                .collect()
        })
        .collect()
}

/// Matches every sequence's joints to slots: `matches[b][j]` is joint `j`'s slot.
pub fn match_batch<B: Backend>(
    out: &PokeNetOutput<B>,
    targets: &[Vec<JointTarget>],
    config: &LossConfig,
) -> Vec<Vec<usize>> {
    let w = config.match_weights();
    slot_guesses(out)
        .iter()
        .zip(targets)
        .map(|(slots, joints)| {
            let axes: Vec<_> = joints.iter().map(|j| j.axis).collect();
            match_slots(slots, &axes, &w)
        })
        .collect()
}

/// The loss terms of `out` against `targets` under `matches` (from [`match_batch`]).
pub fn loss_terms<B: Backend>(
    out: &PokeNetOutput<B>,
    targets: &[Vec<JointTarget>],
    matches: &[Vec<usize>],
    config: &LossConfig,
) -> LossTerms<B> {
    let device = out.confidence_logit.device();
    let [b, k] = out.confidence_logit.dims();
    let t = out.state.dims()[2];
    let floats = |v: Vec<f32>, shape: Vec<usize>| {
        Tensor::<B, 1>::from_data(
            TensorData::new(v, [shape.iter().product::<usize>()]),
            &device,
        )
    };

    // Confidence: every slot, matched → 1 (weight 1), unmatched → 0 (weight 0.5).
    let mut conf_target = vec![0.0f32; b * k];
    let mut conf_weight = vec![config.unmatched_weight; b * k];
    // Matched pairs, flattened over the batch.
    let mut rows = Vec::new();
    let mut kinds = Vec::new();
    let mut axes = Vec::new();
    let mut anchors = Vec::new();
    let mut order_target = Vec::new();
    let mut rev_mask = Vec::new();
    let mut states = Vec::new(); // [P, T, 3]: sin, cos, ρ
    let mut pairs_a = Vec::new();
    let mut pairs_b = Vec::new();
    for (i, (joints, slot_of)) in targets.iter().zip(matches).enumerate() {
        let m = slot_of.len();
        let first = rows.len() as i64;
        for (j, &s) in slot_of.iter().enumerate() {
            let row = i * k + s;
            conf_target[row] = 1.0;
            conf_weight[row] = 1.0;
            rows.push(row as i64);
            let target = &joints[j];
            kinds.push(target.axis.kind.class() as i64);
            axes.extend(target.axis.axis);
            anchors.extend(target.axis.anchor);
            order_target.push(j as f32 / (m.saturating_sub(1)).max(1) as f32);
            let revolute = target.axis.kind == JointType::Revolute;
            rev_mask.push(if revolute { 1.0f32 } else { 0.0 });
            for f in 0..t {
                let s = target.states.get(f).copied().unwrap_or(0.0);
                states.extend([s.sin(), s.cos(), s]);
            }
        }
        // Ordered pairs (j1 operated before j2).
        for j1 in 0..m {
            for j2 in j1 + 1..m {
                pairs_a.push(first + j1 as i64);
                pairs_b.push(first + j2 as i64);
            }
        }
    }

    let logits = out.confidence_logit.clone().reshape([b * k]);
    let y = floats(conf_target, vec![b * k]);
    let w = floats(conf_weight, vec![b * k]);
    // BCE with logits, stable: max(x, 0) − x·y + ln(1 + e^−|x|).
    let bce = logits.clone().clamp_min(0.0) - logits.clone() * y
        + logits.abs().neg().exp().add_scalar(1.0).log();
    let confidence = (bce * w).mean();

    let p = rows.len();
    let zero = || Tensor::<B, 1>::zeros([1], &device);
    if p == 0 {
        return LossTerms {
            confidence,
            kind: zero(),
            axis: zero(),
            point: zero(),
            order: zero(),
            rank: zero(),
            state: zero(),
        };
    }
    let rows = Tensor::<B, 1, Int>::from_data(TensorData::new(rows, [p]), &device);

    let type_logits = out
        .type_logits
        .clone()
        .reshape([b * k, 2])
        .select(0, rows.clone()); // [P, 2]
    let kinds = Tensor::<B, 2, Int>::from_data(TensorData::new(kinds, [p, 1]), &device);
    let kind = log_softmax(type_logits, 1).gather(1, kinds).neg().mean(); // CE

    let axis_pred = out.axis.clone().reshape([b * k, 3]).select(0, rows.clone()); // [P, 3]
    let axis_true = Tensor::<B, 2>::from_data(TensorData::new(axes, [p, 3]), &device);
    let cos = (axis_pred * axis_true.clone()).sum_dim(1); // [P, 1]
    let axis = cos.abs().neg().add_scalar(1.0).mean();

    let anchor_pred = out
        .anchor
        .clone()
        .reshape([b * k, 3])
        .select(0, rows.clone()); // [P, 3]
    let anchor_true = Tensor::<B, 2>::from_data(TensorData::new(anchors, [p, 3]), &device);
    let v = anchor_pred - anchor_true; // [P, 3]
    let along = (v.clone() * axis_true).sum_dim(1); // [P, 1]
    let point = (v.powi_scalar(2).sum_dim(1) - along.powi_scalar(2)).mean();

    let order_pred = out.order.clone().reshape([b * k]).select(0, rows.clone()); // [P]
    let order = (order_pred.clone() - floats(order_target, vec![p]))
        .abs()
        .mean();
    let rank = if pairs_a.is_empty() {
        zero()
    } else {
        let q = pairs_a.len();
        let ia = Tensor::<B, 1, Int>::from_data(TensorData::new(pairs_a, [q]), &device);
        let ib = Tensor::<B, 1, Int>::from_data(TensorData::new(pairs_b, [q]), &device);
        let diff = order_pred.clone().select(0, ib) - order_pred.select(0, ia); // o_j − o_i
        relu(diff.neg().add_scalar(config.rank_margin)).mean()
    };

    let state_pred = out.state.clone().reshape([b * k, t, 3]).select(0, rows); // [P, T, 3]
    let state_true = Tensor::<B, 3>::from_data(TensorData::new(states, [p, t, 3]), &device);
    let n_rev: f32 = rev_mask.iter().sum();
    let n_pri = p as f32 - n_rev;
    let rev = Tensor::<B, 3>::from_data(TensorData::new(rev_mask, [p, 1, 1]), &device); // [P, 1, 1]
    let pri = rev.clone().neg().add_scalar(1.0);
    let uv = state_pred.clone().slice([0..p, 0..t, 0..2]); // [P, T, 2]
    let uv_norm = uv.clone().powi_scalar(2).sum_dim(2).sqrt().clamp_min(1e-6); // [P, T, 1]
    let uv = uv / uv_norm;
    let sin_cos = state_true.clone().slice([0..p, 0..t, 0..2]);
    let rho_pred = state_pred.slice([0..p, 0..t, 2..3]); // [P, T, 1]
    let rho = state_true.slice([0..p, 0..t, 2..3]);
    let rev_sq = ((uv - sin_cos).powi_scalar(2) * rev).sum();
    let pri_sq = ((rho_pred - rho).powi_scalar(2) * pri).sum();
    let count = (2.0 * n_rev + n_pri) * t as f32;
    let state = (rev_sq + pri_sq).div_scalar(count.max(1.0));

    LossTerms {
        confidence,
        kind,
        axis,
        point,
        order,
        rank,
        state,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matcher::JointAxis;
    use burn::backend::Flex;

    type B = Flex;

    fn t1(v: Vec<f32>, shape: [usize; 2]) -> Tensor<B, 2> {
        Tensor::from_data(TensorData::new(v, shape), &Default::default())
    }

    fn t3(v: Vec<f32>, shape: [usize; 3]) -> Tensor<B, 3> {
        Tensor::from_data(TensorData::new(v, shape), &Default::default())
    }

    /// One sequence, K = 2 slots, T = 2 frames, hand-chosen outputs.
    fn output() -> PokeNetOutput<B> {
        PokeNetOutput {
            confidence_logit: t1(vec![2.0, -1.0], [1, 2]),
            type_logits: t3(vec![1.0, 0.0, 0.0, 0.0], [1, 2, 2]),
            axis: t3(vec![0.6, 0.0, 0.8, 1.0, 0.0, 0.0], [1, 2, 3]),
            anchor: t3(vec![1.0, 2.0, 5.0, 0.0, 0.0, 0.0], [1, 2, 3]),
            order: t1(vec![0.3, 0.9], [1, 2]),
            state: Tensor::from_data(
                TensorData::new(
                    // slot 0: frames (u, v, z) = (0, 2, 7), (3, 4, 7); slot 1: (0, 0, 0.5), (0, 0, 1)
                    vec![0.0, 2.0, 7.0, 3.0, 4.0, 7.0, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0],
                    [1, 2, 2, 3],
                ),
                &Default::default(),
            ),
        }
    }

    fn targets() -> Vec<Vec<JointTarget>> {
        vec![vec![
            // Revolute about z through the origin; states 0 and π/2.
            JointTarget {
                axis: JointAxis {
                    kind: JointType::Revolute,
                    axis: [0.0, 0.0, 1.0],
                    anchor: [0.0; 3],
                },
                states: vec![0.0, std::f32::consts::FRAC_PI_2],
            },
            // Prismatic along x through (0, 1, 0); states 0 and 0.8.
            JointTarget {
                axis: JointAxis {
                    kind: JointType::Prismatic,
                    axis: [1.0, 0.0, 0.0],
                    anchor: [0.0, 1.0, 0.0],
                },
                states: vec![0.0, 0.8],
            },
        ]]
    }

    fn close(t: &Tensor<B, 1>, expected: f32) {
        let v = t.clone().into_scalar();
        assert!((v - expected).abs() < 1e-5, "{v} vs {expected}");
    }

    fn terms() -> LossTerms<B> {
        // Joint 0 → slot 0, joint 1 → slot 1 (fixed, so each term is checked alone).
        loss_terms(&output(), &targets(), &[vec![0, 1]], &LossConfig::new())
    }

    #[test]
    fn confidence_bce_hand_computed() {
        // Both slots matched: weight 1, targets 1: mean(ln(1 + e^−2), ln(1 + e^1)).
        let expected = ((1.0 + (-2f32).exp()).ln() + (1.0 + 1f32.exp()).ln()) / 2.0;
        close(&terms().confidence, expected);
        // Only joint 0 matched: slot 1 is a negative weighted 0.5: ln(1 + e^−1) · 0.5.
        let one = vec![vec![targets()[0][0].clone()]];
        let t = loss_terms(&output(), &one, &[vec![0]], &LossConfig::new());
        let expected = ((1.0 + (-2f32).exp()).ln() + 0.5 * (1.0 + (-1f32).exp()).ln()) / 2.0;
        close(&t.confidence, expected);
    }

    #[test]
    fn type_cross_entropy_hand_computed() {
        // Slot 0 logits (1, 0), class 0: ln(1 + e^−1). Slot 1 (0, 0), class 1: ln 2.
        close(
            &terms().kind,
            ((1.0 + (-1f32).exp()).ln() + 2f32.ln()) / 2.0,
        );
    }

    #[test]
    fn axis_loss_hand_computed() {
        // cos 0.8 for slot 0, 1 for slot 1: mean(0.2, 0).
        close(&terms().axis, 0.1);
    }

    #[test]
    fn point_loss_hand_computed() {
        // Slot 0 anchor (1, 2, 5) to the z axis: 1 + 4 = 5. Slot 1 (0, 0, 0) to the line along x
        // through (0, 1, 0): 1. Mean 3.
        close(&terms().point, 3.0);
    }

    #[test]
    fn order_losses_hand_computed() {
        // Targets 0 and 1: L1 mean(0.3, 0.1) = 0.2. Pair (0 ≺ 1): relu(0.1 − 0.6) = 0.
        let t = terms();
        close(&t.order, 0.2);
        close(&t.rank, 0.0);
        // Swapped slots: orders (0.9, 0.3): L1 mean(0.9, 0.7) = 0.8; hinge relu(0.1 + 0.6) = 0.7.
        let swapped = loss_terms(&output(), &targets(), &[vec![1, 0]], &LossConfig::new());
        close(&swapped.order, 0.8);
        close(&swapped.rank, 0.7);
    }

    #[test]
    fn state_loss_hand_computed() {
        // Revolute, slot 0: (0, 2) → (0, 1) vs (sin 0, cos 0) = (0, 1): 0; (3, 4) → (0.6, 0.8)
        // vs (1, 0): 0.16 + 0.64 = 0.8. Prismatic, slot 1: (0.5 − 0)² + (1 − 0.8)² = 0.29.
        // Channels used: 2·2 revolute + 2 prismatic = 6. (0.8 + 0.29) / 6.
        close(&terms().state, (0.8 + 0.29) / 6.0);
    }

    #[test]
    fn total_is_the_weighted_sum() {
        let t = terms();
        let c = LossConfig::new();
        let v = t.values(&c);
        let expected = v.confidence + v.kind + v.axis + v.point + v.order + 0.5 * v.rank + v.state;
        assert!((v.total - expected).abs() < 1e-5);
    }

    #[test]
    fn match_batch_uses_the_official_cost() {
        // Slot 0 looks like joint 0 (axis z-ish, revolute-leaning), slot 1 like joint 1.
        let m = match_batch(&output(), &targets(), &LossConfig::new());
        assert_eq!(m, vec![vec![0, 1]]);
    }
}
