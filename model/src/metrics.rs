//! The official metrics on Hungarian-matched pairs, in the clip (camera) frame: axis error in
//! degrees, line distance in centimetres (revolute joints), state error in degrees or
//! centimetres, type, count and order accuracy; grouped by split and category with the mean and
//! its 95 % confidence interval.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::data::{Normalisation, Sample};
use crate::matcher::{JointType, MatchWeights, SlotGuess, match_slots};

/// One slot's raw output for one sequence, normalised units.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SlotOutput {
    /// Confidence logit.
    pub confidence_logit: f32,
    /// Type logits (revolute, prismatic).
    pub type_logits: [f32; 2],
    /// Unit axis.
    pub axis: [f32; 3],
    /// Anchor, normalised units.
    pub anchor: [f32; 3],
    /// Order score in [0, 1].
    pub order: f32,
    /// `[T]` per-frame state channels (sin θ, cos θ, ρ normalised).
    pub state: Vec<[f32; 3]>,
}

impl SlotOutput {
    /// What the matcher needs.
    pub fn guess(&self) -> SlotGuess {
        SlotGuess {
            confidence_logit: self.confidence_logit,
            type_logits: self.type_logits,
            axis: self.axis,
            anchor: self.anchor,
        }
    }

    /// σ(confidence logit).
    pub fn confidence(&self) -> f32 {
        1.0 / (1.0 + (-self.confidence_logit).exp())
    }

    /// The more likely type.
    pub fn kind(&self) -> JointType {
        JointType::from_class(usize::from(self.type_logits[1] > self.type_logits[0]))
    }

    /// Per-frame state as `kind` reads it: radians (atan2 of the sin/cos channels) or metres.
    pub fn states_as(&self, kind: JointType, n: &Normalisation) -> Vec<f64> {
        self.state
            .iter()
            .map(|s| match kind {
                JointType::Revolute => f64::from(s[0]).atan2(f64::from(s[1])),
                JointType::Prismatic => f64::from(n.state_m(kind, s[2])),
            })
            .collect()
    }
}

/// Errors of one matched (joint, slot) pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairErrors {
    /// The true joint's type.
    pub kind: JointType,
    /// Angle between the axes, ignoring sign, degrees.
    pub axis_deg: f64,
    /// Distance between the axis lines, centimetres (revolute joints only).
    pub disp_cm: Option<f64>,
    /// Mean per-frame state error: degrees (revolute, wrapped) or centimetres (prismatic).
    pub state_err: f64,
    /// Whether the predicted type is right.
    pub type_correct: bool,
}

/// Errors of one sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceErrors {
    /// Clip id.
    pub id: String,
    /// Category.
    pub category: String,
    /// Split.
    pub split: String,
    /// One per true joint.
    pub pairs: Vec<PairErrors>,
    /// Slots with confidence > 0.5 equal the true joint count.
    pub count_correct: bool,
    /// The matched slots' order scores sort the joints in their true order (sequences with at
    /// least two joints).
    pub order_correct: Option<bool>,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn f64s(v: [f32; 3]) -> [f64; 3] {
    v.map(f64::from)
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = dot(v, v).sqrt().max(1e-300);
    v.map(|x| x / n)
}

/// Angle between two axes regardless of sign, degrees.
pub fn axis_error_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    pokenet_geom::safe_acos(dot(unit(a), unit(b)).abs()).to_degrees()
}

/// Minimum distance between two lines (point, direction); point-to-line when nearly parallel
/// (|d₁ × d₂| < 10⁻³), as the official metric does.
pub fn line_distance(p1: [f64; 3], d1: [f64; 3], p2: [f64; 3], d2: [f64; 3]) -> f64 {
    let (d1, d2) = (unit(d1), unit(d2));
    let w = [p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]];
    let c = cross(d1, d2);
    let cn = dot(c, c).sqrt();
    if cn < 1e-3 {
        let along = dot(w, d2);
        (dot(w, w) - along * along).max(0.0).sqrt()
    } else {
        dot(w, c).abs() / cn
    }
}

/// |a − b| wrapped into [0, π].
pub fn wrapped_angle(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

/// Evaluates one sequence's slots against its sample (targets in normalised units; metrics in
/// metres through the sample's normalisation).
pub fn evaluate_sequence(slots: &[SlotOutput], truth: &Sample, w: &MatchWeights) -> SequenceErrors {
    let guesses: Vec<SlotGuess> = slots.iter().map(SlotOutput::guess).collect();
    let axes: Vec<_> = truth.joints.iter().map(|j| j.axis).collect();
    let slot_of = match_slots(&guesses, &axes, w);
    let n = &truth.normalisation;
    let pairs: Vec<PairErrors> = slot_of
        .iter()
        .enumerate()
        .map(|(j, &s)| {
            let joint = &truth.joints[j];
            let slot = &slots[s];
            let kind = joint.axis.kind;
            let axis_deg = axis_error_deg(f64s(slot.axis), f64s(joint.axis.axis));
            let disp_cm = (kind == JointType::Revolute).then(|| {
                100.0
                    * line_distance(
                        f64s(n.point_m(slot.anchor)),
                        f64s(slot.axis),
                        f64s(n.point_m(joint.axis.anchor)),
                        f64s(joint.axis.axis),
                    )
            });
            let predicted = slot.states_as(kind, n);
            let frames = joint.states.len().min(predicted.len()).max(1);
            let state_err = joint
                .states
                .iter()
                .zip(&predicted)
                .map(|(t, p)| match kind {
                    JointType::Revolute => wrapped_angle(*p, f64::from(*t)).to_degrees(),
                    JointType::Prismatic => 100.0 * (p - f64::from(n.state_m(kind, *t))).abs(),
                })
                .sum::<f64>()
                / frames as f64;
            PairErrors {
                kind,
                axis_deg,
                disp_cm,
                state_err,
                type_correct: slot.kind() == kind,
            }
        })
        .collect();
    let confident = slots.iter().filter(|s| s.confidence() > 0.5).count();
    let order_correct = (slot_of.len() >= 2).then(|| {
        slot_of
            .windows(2)
            .all(|w| slots[w[0]].order < slots[w[1]].order)
    });
    SequenceErrors {
        id: truth.id.clone(),
        category: truth.category.clone(),
        split: truth.split.clone(),
        pairs,
        count_correct: confident == truth.joints.len(),
        order_correct,
    }
}

/// A mean with its 95 % confidence interval (1.96 standard errors).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Half-width of the 95 % interval (0 with fewer than two values).
    pub ci95: f64,
    /// Number of values.
    pub n: usize,
}

impl Stat {
    /// Of some values.
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self {
                mean: f64::NAN,
                ci95: f64::NAN,
                n,
            };
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let ci95 = if n < 2 {
            0.0
        } else {
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            1.96 * (var / n as f64).sqrt()
        };
        Self { mean, ci95, n }
    }

    /// Of 0/1 outcomes, as a percentage.
    pub fn percent(flags: &[bool]) -> Self {
        let v: Vec<f64> = flags.iter().map(|&b| if b { 100.0 } else { 0.0 }).collect();
        Self::of(&v)
    }

    /// `mean ± ci95`, or `-` without values.
    pub fn show(&self) -> String {
        if self.n == 0 {
            "-".into()
        } else {
            format!("{:.2} ± {:.2}", self.mean, self.ci95)
        }
    }
}

/// The metrics of one group of sequences.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Split.
    pub split: String,
    /// Category, or `all`.
    pub category: String,
    /// Sequences.
    pub sequences: usize,
    /// Axis orientation error, degrees (all joints).
    pub axis_deg: Stat,
    /// Axis displacement error, centimetres (revolute joints).
    pub disp_cm: Stat,
    /// State error of revolute joints, degrees.
    pub state_deg: Stat,
    /// State error of prismatic joints, centimetres.
    pub state_cm: Stat,
    /// State error of all joints in their own unit (the paper's "deg/cm" column).
    pub state: Stat,
    /// Type accuracy, percent of joints.
    pub type_acc: Stat,
    /// Count accuracy, percent of sequences.
    pub count_acc: Stat,
    /// Order accuracy, percent of sequences with two or more joints.
    pub order_acc: Stat,
}

impl Metrics {
    /// Of a group of sequences.
    pub fn of(split: &str, category: &str, seqs: &[&SequenceErrors]) -> Self {
        let pairs: Vec<&PairErrors> = seqs.iter().flat_map(|s| &s.pairs).collect();
        let of_kind = |k: JointType| -> Vec<f64> {
            pairs
                .iter()
                .filter(|p| p.kind == k)
                .map(|p| p.state_err)
                .collect()
        };
        Self {
            split: split.into(),
            category: category.into(),
            sequences: seqs.len(),
            axis_deg: Stat::of(&pairs.iter().map(|p| p.axis_deg).collect::<Vec<_>>()),
            disp_cm: Stat::of(&pairs.iter().filter_map(|p| p.disp_cm).collect::<Vec<_>>()),
            state_deg: Stat::of(&of_kind(JointType::Revolute)),
            state_cm: Stat::of(&of_kind(JointType::Prismatic)),
            state: Stat::of(&pairs.iter().map(|p| p.state_err).collect::<Vec<_>>()),
            type_acc: Stat::percent(&pairs.iter().map(|p| p.type_correct).collect::<Vec<_>>()),
            count_acc: Stat::percent(&seqs.iter().map(|s| s.count_correct).collect::<Vec<_>>()),
            order_acc: Stat::percent(
                &seqs
                    .iter()
                    .filter_map(|s| s.order_correct)
                    .collect::<Vec<_>>(),
            ),
        }
    }
}

/// Groups by split and category, with an `all` row per split.
pub fn summarise(seqs: &[SequenceErrors]) -> Vec<Metrics> {
    let mut groups: BTreeMap<(&str, &str), Vec<&SequenceErrors>> = BTreeMap::new();
    let mut splits: BTreeMap<&str, Vec<&SequenceErrors>> = BTreeMap::new();
    for s in seqs {
        groups.entry((&s.split, &s.category)).or_default().push(s);
        splits.entry(&s.split).or_default().push(s);
    }
    let mut out = Vec::new();
    for (split, all) in &splits {
        for ((sp, cat), members) in &groups {
            if sp == split {
                out.push(Metrics::of(split, cat, members));
            }
        }
        out.push(Metrics::of(split, "all", all));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::JointTarget;
    use crate::matcher::JointAxis;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }

    #[test]
    fn line_distance_hand_computed() {
        // x axis through the origin and a line along y through (0, 0, 2): 2 apart.
        close(
            line_distance([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 1.0, 0.0]),
            2.0,
        );
        // Parallel lines 3 apart: point-to-line.
        close(
            line_distance([0.0, 3.0, 7.0], [0.0, 0.0, 1.0], [0.0; 3], [0.0, 0.0, -1.0]),
            3.0,
        );
        close(axis_error_deg([1.0, 0.0, 0.0], [-1.0, 1.0, 0.0]), 45.0);
        close(wrapped_angle(3.0, -3.0), std::f64::consts::TAU - 6.0);
    }

    fn slot(
        conf: f32,
        kind: [f32; 2],
        axis: [f32; 3],
        anchor: [f32; 3],
        order: f32,
        state: Vec<[f32; 3]>,
    ) -> SlotOutput {
        SlotOutput {
            confidence_logit: conf,
            type_logits: kind,
            axis,
            anchor,
            order,
            state,
        }
    }

    /// A sequence normalised with centre (0, 0, 1) m and scale 0.5 m: a revolute joint about y
    /// through (0.2, 0, 0) normalised, and a prismatic one along z.
    fn truth() -> Sample {
        Sample {
            id: "c".into(),
            category: "fridge".into(),
            split: "test".into(),
            frames: vec![],
            joints: vec![
                JointTarget {
                    axis: JointAxis {
                        kind: JointType::Revolute,
                        axis: [0.0, 1.0, 0.0],
                        anchor: [0.2, 0.0, 0.0],
                    },
                    states: vec![0.0, 0.5],
                },
                JointTarget {
                    axis: JointAxis {
                        kind: JointType::Prismatic,
                        axis: [0.0, 0.0, 1.0],
                        anchor: [0.0; 3],
                    },
                    states: vec![0.0, 0.2],
                },
            ],
            normalisation: Normalisation {
                centre_m: [0.0, 0.0, 1.0],
                scale_m: 0.5,
            },
            gravity: None,
        }
    }

    #[test]
    fn metrics_of_hand_made_predictions() {
        let s = 10f32.to_radians();
        let slots = vec![
            // Revolute, axis 10° off about z, anchor 0.1 normalised (5 cm) off along z;
            // states 0 and 0.5 + 0.1 rad.
            slot(
                3.0,
                [2.0, -2.0],
                [-s.sin(), s.cos(), 0.0],
                [0.2, 0.0, 0.1],
                0.2,
                vec![[0.0, 1.0, 0.0], [0.6f32.sin(), 0.6f32.cos(), 0.0]],
            ),
            // A spare slot, not confident.
            slot(
                -3.0,
                [0.0, 0.0],
                [1.0, 0.0, 0.0],
                [5.0, 5.0, 5.0],
                0.5,
                vec![[0.0; 3]; 2],
            ),
            // Prismatic, exact axis, predicted as revolute (wrong type); states 0.02 and 0.2
            // normalised → 1 cm and 10 cm against 0 and 10 cm.
            slot(
                2.0,
                [1.0, 0.0],
                [0.0, 0.0, -1.0],
                [0.0; 3],
                0.1,
                vec![[0.0, 0.0, 0.02], [0.0, 0.0, 0.2]],
            ),
        ];
        let e = evaluate_sequence(&slots, &truth(), &MatchWeights::default());
        close(e.pairs[0].axis_deg, 10.0);
        close(e.pairs[1].axis_deg, 0.0);
        // Revolute anchor off by 0.1 × 0.5 m along z, the common normal of the two axes (both
        // lie in planes z = const): 5 cm.
        close(e.pairs[0].disp_cm.unwrap(), 5.0);
        assert!(e.pairs[1].disp_cm.is_none());
        close(e.pairs[0].state_err, 0.1f64.to_degrees() / 2.0);
        close(e.pairs[1].state_err, 0.5);
        assert!(e.pairs[0].type_correct && !e.pairs[1].type_correct);
        assert!(e.count_correct, "two slots above 0.5, two joints");
        assert_eq!(
            e.order_correct,
            Some(false),
            "joint 0 scored 0.2, joint 1 scored 0.1"
        );

        let m = summarise(&[e.clone(), e]);
        assert_eq!(m.len(), 2);
        let all = &m[1];
        assert_eq!(
            (all.category.as_str(), all.split.as_str(), all.sequences),
            ("all", "test", 2)
        );
        close(all.axis_deg.mean, 5.0);
        close(all.type_acc.mean, 50.0);
        close(all.count_acc.mean, 100.0);
        close(all.order_acc.mean, 0.0);
        // Values 10, 0, 10, 0: sd = √(100/3), CI = 1.96 · sd / 2.
        close(all.axis_deg.ci95, 1.96 * (100.0f64 / 3.0).sqrt() / 2.0);
    }

    #[test]
    fn count_is_wrong_when_an_extra_slot_is_confident() {
        let slots: Vec<SlotOutput> = (0..3)
            .map(|i| {
                slot(
                    1.0,
                    [0.0, 0.0],
                    [0.0, 1.0, 0.0],
                    [0.2, 0.0, 0.0],
                    i as f32 / 3.0,
                    vec![[0.0, 1.0, 0.0]; 2],
                )
            })
            .collect();
        let e = evaluate_sequence(&slots, &truth(), &MatchWeights::default());
        assert!(!e.count_correct);
    }
}
