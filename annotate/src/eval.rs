//! Labels against the virtual lab's ground truth: the figures issue 4 measures the annotator by
//! (axis error, anchor line distance, state error, joint type, count and order), and how honest
//! the reported 1σ are.

use nalgebra::{Point3, Vector3};
use pokenet_sim::GroundTruth;
use serde::{Deserialize, Serialize};

use crate::fit::point_line_distance;
use crate::{JointKind, Labels};

/// One labelled joint against its true joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointEval {
    /// The true joint's name.
    pub joint: String,
    /// The child link.
    pub child: String,
    /// True type.
    pub true_kind: JointKind,
    /// Labelled type (`None`: the link got no joint).
    pub kind: Option<JointKind>,
    /// Angle between the axes (sign ignored), degrees.
    pub axis_deg: Option<f64>,
    /// Revolute: distance of the true axis line from the labelled anchor, millimetres.
    pub anchor_mm: Option<f64>,
    /// Mean |state error| over the labelled frames: degrees (revolute) or millimetres.
    pub state_error: Option<f64>,
    /// The label's 1σ of the axis, degrees.
    pub axis_sigma_deg: Option<f64>,
    /// The label's 1σ of the anchor, millimetres.
    pub anchor_sigma_mm: Option<f64>,
}

/// One take's labels against its truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TakeEval {
    /// The object.
    pub object_id: String,
    /// True joints.
    pub true_joints: usize,
    /// Labelled joints.
    pub joints_found: usize,
    /// Joint count right.
    pub count_ok: bool,
    /// Every joint's type right.
    pub types_ok: bool,
    /// The order of first operation right (takes with at least 2 joints; `None` otherwise).
    pub order_ok: Option<bool>,
    /// Per true joint.
    pub joints: Vec<JointEval>,
}

/// Mean |state error| over a label's inlier frames (radians or metres). The truth is taken
/// relative to the frame the label is zero at (`zero_frame`, or for labels without one their
/// first inlier), and signed by the axes (`sign`). `None` where nothing can be compared.
fn mean_state_error(
    states: &[Option<f64>],
    inlier: &[bool],
    zero_frame: Option<usize>,
    sign: f64,
    truth_at: impl Fn(usize) -> Option<f64>,
) -> Option<f64> {
    let first = zero_frame.or_else(|| {
        states
            .iter()
            .zip(inlier)
            .position(|(q, &inlier)| q.is_some() && inlier)
    })?;
    let t0 = truth_at(first)?;
    let errs: Vec<f64> = states
        .iter()
        .enumerate()
        .filter(|(f, _)| inlier.get(*f).copied().unwrap_or(false))
        .filter_map(|(f, q)| Some((q.as_ref()? - sign * (truth_at(f)? - t0)).abs()))
        .collect();
    #[allow(clippy::cast_precision_loss)]
    (!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64)
}

/// Compares one take's labels with its ground truth.
#[must_use]
pub fn evaluate(labels: &Labels, truth: &GroundTruth) -> Option<TakeEval> {
    let object = truth.object.as_ref()?;
    let reference = truth.rig.camera(&labels.frame).ok()?;
    // reference_from_world = reference_from_rig · rig_from_world.
    let reference_from_world = reference.camera_from_rig * truth.world_from_rig.inverse();
    // Truth state per labelled frame: the sample nearest in time.
    let truth_states = |frame: usize, joint: usize| -> Option<f64> {
        let t = *labels.timestamps_ns.get(frame)?;
        let i = truth.samples.partition_point(|s| s.time_ns < t);
        let best = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter(|&k| k < truth.samples.len())
            .min_by_key(|&k| truth.samples[k].time_ns.abs_diff(t))?;
        truth.samples[best].joint_states.get(joint).copied()
    };
    let mut joints = Vec::new();
    for (ji, tj) in object.joints.iter().enumerate() {
        let child = object.links[tj.child_link].clone();
        let label = labels.joints.iter().find(|j| j.child == child);
        let true_axis = reference_from_world
            .transform_vector(&Vector3::from(tj.axis_in_world))
            .normalize();
        let true_anchor = reference_from_world.transform_point(&Point3::from(tj.anchor_in_world));
        let mut e = JointEval {
            joint: tj.name.clone(),
            child,
            true_kind: match tj.kind {
                pokenet_sim::JointKind::Revolute => JointKind::Revolute,
                pokenet_sim::JointKind::Prismatic => JointKind::Prismatic,
            },
            kind: label.map(|l| l.kind),
            axis_deg: None,
            anchor_mm: None,
            state_error: None,
            axis_sigma_deg: label.map(|l| l.axis_sigma_deg),
            anchor_sigma_mm: label.map(|l| l.anchor_sigma_mm),
        };
        if let Some(l) = label {
            let axis = Vector3::from(l.axis).normalize();
            let dot = axis.dot(&true_axis);
            e.axis_deg = Some(pokenet_geom::safe_acos(dot.abs()).to_degrees());
            if e.true_kind == JointKind::Revolute {
                e.anchor_mm = Some(
                    point_line_distance(&Point3::from(l.anchor_m), &true_anchor, &true_axis)
                        * 1000.0,
                );
            }
            let sign = dot.signum();
            e.state_error = mean_state_error(&l.states, &l.inlier, l.zero_frame, sign, |f| {
                truth_states(f, ji)
            })
            .map(|mean| {
                if e.true_kind == JointKind::Revolute {
                    mean.to_degrees()
                } else {
                    mean * 1000.0
                }
            });
        }
        joints.push(e);
    }
    let true_order: Vec<&str> = object
        .first_operation_order
        .iter()
        .map(|&j| object.links[object.joints[j].child_link].as_str())
        .collect();
    let our_order: Vec<&str> = labels
        .order
        .iter()
        .filter_map(|name| labels.joints.iter().find(|j| &j.name == name))
        .map(|j| j.child.as_str())
        .collect();
    Some(TakeEval {
        object_id: object.object_id.clone(),
        true_joints: object.joints.len(),
        joints_found: labels.joints.len(),
        count_ok: object.joints.len() == labels.joints.len(),
        types_ok: joints.iter().all(|j| j.kind == Some(j.true_kind)),
        order_ok: (object.joints.len() >= 2).then(|| true_order == our_order),
        joints,
    })
}

#[cfg(test)]
mod tests {
    use super::mean_state_error;

    #[test]
    fn state_error_is_measured_from_the_labels_zero_frame_not_an_earlier_outlier() {
        // The link is unseen at first, then seen as an outlier (frame 1), then its inliers
        // start at frame 2, where the label is zero. The truth opens 0.1 rad per frame; the
        // labels are right relative to frame 2 and off by 0.01 rad in frame 3.
        let truth = |f: usize| Some(0.1 * f as f64);
        let states = [None, Some(-0.5), Some(0.0), Some(0.11), Some(0.2)];
        let inlier = [false, false, true, true, true];
        let e = mean_state_error(&states, &inlier, None, 1.0, truth).unwrap();
        assert!((e - 0.01 / 3.0).abs() < 1e-12, "{e}");
        // An axis flipped against the truth flips the truth's states.
        let flipped: Vec<Option<f64>> = states.iter().map(|q| q.map(|q| -q)).collect();
        let e = mean_state_error(&flipped, &inlier, None, -1.0, truth).unwrap();
        assert!((e - 0.01 / 3.0).abs() < 1e-12, "{e}");
        // No inlier: nothing to compare.
        assert!(mean_state_error(&states, &[false; 5], None, 1.0, truth).is_none());
    }

    #[test]
    fn state_error_is_measured_from_the_zero_frame_the_label_names() {
        // Zero at frame 3 (its first inlier, frame 2, measured poorly): right relative to
        // frame 3 everywhere but frame 2, off by 0.02 rad.
        let truth = |f: usize| Some(0.1 * f as f64);
        let states = [None, None, Some(-0.12), Some(0.0), Some(0.1)];
        let inlier = [false, false, true, true, true];
        let e = mean_state_error(&states, &inlier, Some(3), 1.0, truth).unwrap();
        assert!((e - 0.02 / 3.0).abs() < 1e-12, "{e}");
        // Read as zero at the first inlier, they are off by 0.12, 0.1 and 0.1 rad.
        let e = mean_state_error(&states, &inlier, None, 1.0, truth).unwrap();
        assert!((e - 0.32 / 3.0).abs() < 1e-12, "{e}");
    }
}
