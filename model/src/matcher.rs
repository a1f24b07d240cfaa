//! Hungarian matching of predicted slots to ground-truth joints with the official cost:
//! type NLL + (1 − |cos(d̂, d)|) + point-to-line distance of the anchor − w·σ(confidence).

use serde::{Deserialize, Serialize};

/// Joint type as the network and the corpus encode it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointType {
    /// Turns about the axis (class 0).
    Revolute,
    /// Slides along the axis (class 1).
    Prismatic,
}

impl JointType {
    /// Class index: 0 revolute, 1 prismatic.
    pub fn class(self) -> usize {
        match self {
            Self::Revolute => 0,
            Self::Prismatic => 1,
        }
    }

    /// The type of a class index (anything but 0 is prismatic).
    pub fn from_class(class: usize) -> Self {
        if class == 0 {
            Self::Revolute
        } else {
            Self::Prismatic
        }
    }
}

/// One predicted slot, as the matcher sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlotGuess {
    /// Confidence logit (σ gives the confidence).
    pub confidence_logit: f32,
    /// Type logits (revolute, prismatic).
    pub type_logits: [f32; 2],
    /// Unit axis direction.
    pub axis: [f32; 3],
    /// Anchor point.
    pub anchor: [f32; 3],
}

/// One ground-truth joint, as the matcher sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointAxis {
    /// Revolute or prismatic.
    pub kind: JointType,
    /// Unit axis direction.
    pub axis: [f32; 3],
    /// A point on the axis.
    pub anchor: [f32; 3],
}

/// Weights of the matching cost's terms (all 1 officially).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MatchWeights {
    /// Type negative log-likelihood.
    pub kind: f32,
    /// 1 − |cos| between the axes.
    pub axis: f32,
    /// Distance of the predicted anchor to the true axis line.
    pub point: f32,
    /// Reward for confident slots (subtracted: w·σ(confidence)).
    pub confidence: f32,
}

impl Default for MatchWeights {
    fn default() -> Self {
        Self {
            kind: 1.0,
            axis: 1.0,
            point: 1.0,
            confidence: 1.0,
        }
    }
}

pub(crate) fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn norm(a: [f32; 3]) -> f32 {
    dot(a, a).sqrt()
}

/// Distance of `p` to the line through `anchor` along the unit vector `axis`.
pub fn point_to_line(p: [f32; 3], anchor: [f32; 3], axis: [f32; 3]) -> f32 {
    let v = sub(p, anchor);
    let along = dot(v, axis);
    (dot(v, v) - along * along).max(0.0).sqrt()
}

fn log_softmax2(logits: [f32; 2]) -> [f32; 2] {
    let m = logits[0].max(logits[1]);
    let lse = m + ((logits[0] - m).exp() + (logits[1] - m).exp()).ln();
    [logits[0] - lse, logits[1] - lse]
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The cost of assigning `slot` to `joint`.
pub fn match_cost(slot: &SlotGuess, joint: &JointAxis, w: &MatchWeights) -> f32 {
    let nll = -log_softmax2(slot.type_logits)[joint.kind.class()];
    let n = norm(slot.axis).max(1e-12);
    let cos = dot(slot.axis, joint.axis) / n;
    w.kind * nll
        + w.axis * (1.0 - cos.abs())
        + w.point * point_to_line(slot.anchor, joint.anchor, joint.axis)
        - w.confidence * sigmoid(slot.confidence_logit)
}

/// Minimum-cost assignment of every row to a distinct column (`rows ≤ columns`) of a row-major
/// `rows × columns` cost matrix: the Hungarian algorithm with potentials, O(rows² · columns).
/// Returns each row's column.
///
/// # Panics
/// If `rows > columns` or the matrix has the wrong size.
pub fn hungarian(cost: &[f64], rows: usize, columns: usize) -> Vec<usize> {
    assert!(
        rows <= columns,
        "hungarian: {rows} rows > {columns} columns"
    );
    assert_eq!(cost.len(), rows * columns, "hungarian: cost matrix size");
    if rows == 0 {
        return Vec::new();
    }
    let at = |i: usize, j: usize| cost[(i - 1) * columns + (j - 1)];
    // 1-based arrays; column 0 is the virtual start.
    let mut u = vec![0.0f64; rows + 1];
    let mut v = vec![0.0f64; columns + 1];
    let mut row_of = vec![0usize; columns + 1];
    let mut way = vec![0usize; columns + 1];
    for i in 1..=rows {
        row_of[0] = i;
        let mut j0 = 0usize;
        let mut min_to = vec![f64::INFINITY; columns + 1];
        let mut used = vec![false; columns + 1];
        loop {
            used[j0] = true;
            let i0 = row_of[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=columns {
                if !used[j] {
                    let cur = at(i0, j) - u[i0] - v[j];
                    if cur < min_to[j] {
                        min_to[j] = cur;
                        way[j] = j0;
                    }
                    if min_to[j] < delta {
                        delta = min_to[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=columns {
                if used[j] {
                    u[row_of[j]] += delta;
                    v[j] -= delta;
                } else {
                    min_to[j] -= delta;
                }
            }
            j0 = j1;
            if row_of[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            row_of[j0] = row_of[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut column_of = vec![0usize; rows];
    for j in 1..=columns {
        if row_of[j] != 0 {
            column_of[row_of[j] - 1] = j - 1;
        }
    }
    column_of
}

/// Matches every joint to a distinct slot; returns `slot_of_joint[j]`. With more joints than
/// slots only the first `slots.len()` joints (in operation order) are matched.
pub fn match_slots(slots: &[SlotGuess], joints: &[JointAxis], w: &MatchWeights) -> Vec<usize> {
    let m = joints.len().min(slots.len());
    let mut cost = Vec::with_capacity(m * slots.len());
    for j in &joints[..m] {
        for s in slots {
            cost.push(f64::from(match_cost(s, j, w)));
        }
    }
    hungarian(&cost, m, slots.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(cost: &[f64], rows: usize, columns: usize) -> f64 {
        fn go(cost: &[f64], rows: usize, columns: usize, i: usize, used: &mut Vec<bool>) -> f64 {
            if i == rows {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..columns {
                if !used[j] {
                    used[j] = true;
                    best = best.min(cost[i * columns + j] + go(cost, rows, columns, i + 1, used));
                    used[j] = false;
                }
            }
            best
        }
        go(cost, rows, columns, 0, &mut vec![false; columns])
    }

    #[test]
    fn hungarian_hand_computed_3x3() {
        // Rows 0,1,2. Greedy would give row 0 column 0 (cost 1) and then pay 9 + 9;
        // the optimum is 0→1, 1→0, 2→2: 2 + 2 + 1 = 5.
        let cost = [1.0, 2.0, 9.0, 2.0, 9.0, 9.0, 9.0, 9.0, 1.0];
        assert_eq!(hungarian(&cost, 3, 3), vec![1, 0, 2]);
    }

    #[test]
    fn hungarian_rectangular_hand_computed() {
        // Two joints, four slots: joint 0 is cheapest at slot 3, joint 1 at slot 3 too, but
        // joint 1's second best (slot 1, 0.5) costs less extra than joint 0's (slot 0, 2.0).
        let cost = [2.0, 5.0, 5.0, 0.1, 5.0, 0.5, 5.0, 0.2];
        assert_eq!(hungarian(&cost, 2, 4), vec![3, 1]);
    }

    #[test]
    fn hungarian_agrees_with_brute_force() {
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as f64) / f64::from(1u32 << 31)
        };
        for rows in 0..=6 {
            for columns in rows.max(1)..=6 {
                let cost: Vec<f64> = (0..rows * columns).map(|_| next() * 10.0 - 3.0).collect();
                let a = hungarian(&cost, rows, columns);
                let total: f64 = a
                    .iter()
                    .enumerate()
                    .map(|(i, &j)| cost[i * columns + j])
                    .sum();
                assert!(
                    (total - brute(&cost, rows, columns)).abs() < 1e-9,
                    "{rows}×{columns}"
                );
                let mut seen = a.clone();
                seen.sort_unstable();
                seen.dedup();
                assert_eq!(seen.len(), rows);
            }
        }
    }

    #[test]
    fn match_cost_hand_computed() {
        // Equal type logits: NLL = ln 2. Axis at 60° to the joint: 1 − 0.5. Anchor 2 off the
        // line along x, 5 along it (doesn't count): 2. Confidence logit 0: σ = 0.5.
        let slot = SlotGuess {
            confidence_logit: 0.0,
            type_logits: [0.0, 0.0],
            axis: [3f32.sqrt() / 2.0, 0.0, 0.5],
            anchor: [2.0, 0.0, 5.0],
        };
        let joint = JointAxis {
            kind: JointType::Prismatic,
            axis: [0.0, 0.0, 1.0],
            anchor: [0.0; 3],
        };
        let c = match_cost(&slot, &joint, &MatchWeights::default());
        let expected = 2f32.ln() + 0.5 + 2.0 - 0.5;
        assert!((c - expected).abs() < 1e-5, "{c} vs {expected}");
        // The axis sign does not matter.
        let flipped = SlotGuess {
            axis: [-(3f32.sqrt()) / 2.0, 0.0, -0.5],
            ..slot
        };
        assert!((match_cost(&flipped, &joint, &MatchWeights::default()) - expected).abs() < 1e-5);
    }

    #[test]
    fn match_slots_pairs_each_joint_with_its_look_alike() {
        let z = JointAxis {
            kind: JointType::Revolute,
            axis: [0.0, 0.0, 1.0],
            anchor: [0.0; 3],
        };
        let x = JointAxis {
            kind: JointType::Prismatic,
            axis: [1.0, 0.0, 0.0],
            anchor: [0.0, 1.0, 0.0],
        };
        let guess = |axis, anchor, t: [f32; 2]| SlotGuess {
            confidence_logit: 0.0,
            type_logits: t,
            axis,
            anchor,
        };
        let slots = [
            guess([0.0, 1.0, 0.0], [3.0, 3.0, 3.0], [0.0, 0.0]),
            guess([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-3.0, 3.0]),
            guess([0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [3.0, -3.0]),
        ];
        assert_eq!(
            match_slots(&slots, &[z, x], &MatchWeights::default()),
            vec![2, 1]
        );
    }
}
