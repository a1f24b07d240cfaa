//! The labels of one take (`labels.json`, schema [`LABELS_SCHEMA`] v[`LABELS_VERSION`]) and
//! their exports: a URDF of the fitted object and a per-frame table (CSV).
//!
//! # Schema `pokenet.labels` v1
//! - `frame`: the stream whose camera frame every geometric value is in (the depth camera of
//!   the released clip; OpenCV axes: x right, y down, z forward; metres).
//! - `timestamps_ns[f]`: capture time of frame set `f` (the reference stream's clock).
//! - `links[]`: per link, its parent (the base has none), how often it was seen.
//! - `joints[]`: per movable link, the joint to its parent: `kind` (`revolute` | `prismatic`),
//!   unit `axis` and `anchor_m` (the axis point nearest the link's markers) in `frame` at the
//!   take's first frame, their 1σ (`axis_sigma_deg`, `anchor_sigma_mm`), `states[f]` (radians or
//!   metres, zero at frame `zero_frame`: the joint's first inlier frame, or the mean over a
//!   rest there, or where the joint is already moving in its first inlier frame and that
//!   frame's pose was measured worse than the median, the first inlier frame measured at least
//!   as well; positive in the first operation; `null` where the link or its parent was unseen),
//!   `inlier[f]`,
//!   `observed_range` (what the demonstration showed, not the mechanism's limits), fit QA
//!   figures (among them `corner_rms_px`, how well the joint's motion alone explains the
//!   markers' corners) and `operations` (onset and end times of each time it was moved).
//! - `order`: joint names by their first operation.
//! - `qa`: warnings and per-link visibility.
//! - `inputs`: every input file with its SHA-256; `software`: the program that wrote it.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::JointKind;

/// Schema name of `labels.json`.
pub const LABELS_SCHEMA: &str = "pokenet.labels";
/// Schema version this build writes and reads.
pub const LABELS_VERSION: u32 = 1;

/// An input file and its checksum.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputFile {
    /// What it is (`recording`, `rig`, `object`).
    pub role: String,
    /// Its path as given.
    pub path: String,
    /// SHA-256 of its bytes, hex.
    pub sha256: String,
}

/// The take labelled.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TakeInfo {
    /// Object id.
    pub object_id: String,
    /// Category.
    pub category: String,
    /// Instance.
    pub instance: String,
    /// Take number.
    pub take: u32,
    /// Rig id.
    pub rig_id: String,
}

/// One link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkLabel {
    /// Name (from the object description).
    pub name: String,
    /// Parent link (`None` for the base).
    pub parent: Option<String>,
    /// Frames where the link's pose is known.
    pub frames_seen: usize,
    /// Share of frames where it is known.
    pub seen_fraction: f64,
    /// Per colour camera, the share of frames it saw at least one of the link's markers.
    pub seen_by: BTreeMap<String, f64>,
    /// Median reprojection RMS of its fused pose, px.
    pub reprojection_rms_px: Option<f64>,
}

/// One time the joint was moved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperationLabel {
    /// When the motion started.
    pub onset_ns: u64,
    /// When it came to rest (`None`: still moving at the end).
    pub end_ns: Option<u64>,
    /// State before.
    pub from_state: f64,
    /// State after.
    pub to_state: f64,
}

/// One joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointLabel {
    /// Name (`PARENT_to_CHILD`).
    pub name: String,
    /// Parent link.
    pub parent: String,
    /// Child link.
    pub child: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Unit axis in `frame`.
    pub axis: [f64; 3],
    /// Axis point nearest the child's markers, in `frame`, metres.
    pub anchor_m: [f64; 3],
    /// 1σ angle of the axis, degrees.
    pub axis_sigma_deg: f64,
    /// 1σ distance of the axis line at the anchor, millimetres.
    pub anchor_sigma_mm: f64,
    /// `rad` or `m`.
    pub state_unit: String,
    /// Per frame (`null` where unseen).
    pub states: Vec<Option<f64>>,
    /// Per frame: the sample fitted the model (not an outlier).
    pub inlier: Vec<bool>,
    /// The frame the states are zero at (`null` in labels written before it: their first
    /// inlier frame).
    #[serde(default)]
    pub zero_frame: Option<usize>,
    /// 1σ of one state, in `state_unit`.
    pub state_sigma: f64,
    /// `[min, max]` of the states shown.
    pub observed_range: [f64; 2],
    /// Position residual RMS of the inliers, mm.
    pub residual_rms_mm: f64,
    /// Orientation residual RMS of the inliers, degrees.
    pub residual_rms_deg: Option<f64>,
    /// Share of samples that were outliers.
    pub outlier_fraction: f64,
    /// BIC of the runner-up model minus this one's.
    pub bic_margin: Option<f64>,
    /// RMS of the marker corners' residuals, pixels, where the joint was adjusted to them
    /// (every corner of the link's markers explained by the joint's motion alone; `null` where
    /// it was not: a joint on a moving link, or labels written before it).
    #[serde(default)]
    pub corner_rms_px: Option<f64>,
    /// Each time it was moved.
    pub operations: Vec<OperationLabel>,
}

/// Quality figures of the take.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Qa {
    /// Plain-language warnings.
    pub warnings: Vec<String>,
    /// Single-marker pose ambiguities resolved (flips corrected), all links.
    pub flips_corrected: usize,
    /// Marker observations dropped as inconsistent, all links.
    pub markers_rejected: usize,
}

/// The labels of one take.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Labels {
    /// [`LABELS_SCHEMA`].
    pub schema: String,
    /// [`LABELS_VERSION`].
    pub schema_version: u32,
    /// The program that wrote it.
    pub software: String,
    /// Inputs with checksums.
    pub inputs: Vec<InputFile>,
    /// The take.
    pub take: TakeInfo,
    /// The stream whose camera frame the geometry is in.
    pub frame: String,
    /// Per frame set, capture time.
    pub timestamps_ns: Vec<u64>,
    /// Links, base first.
    pub links: Vec<LinkLabel>,
    /// Joints.
    pub joints: Vec<JointLabel>,
    /// Joint names in the order of their first operation.
    pub order: Vec<String>,
    /// Quality figures.
    pub qa: Qa,
}

impl Labels {
    /// The per-frame table: `frame,timestamp_ns,JOINT_state,JOINT_inlier,…`; empty cells where
    /// unseen.
    #[must_use]
    pub fn to_csv(&self) -> String {
        let mut out = String::from("frame,timestamp_ns");
        for j in &self.joints {
            let _ = write!(out, ",{}_{},{}_inlier", j.name, j.state_unit, j.name);
        }
        out.push('\n');
        for (f, t) in self.timestamps_ns.iter().enumerate() {
            let _ = write!(out, "{f},{t}");
            for j in &self.joints {
                match j.states.get(f).copied().flatten() {
                    Some(q) => {
                        let _ = write!(out, ",{q:.9},{}", u8::from(j.inlier[f]));
                    }
                    None => out.push_str(",,"),
                }
            }
            out.push('\n');
        }
        out
    }

    /// A URDF of the fitted object at its first frame: the base link's frame is the camera
    /// frame `frame`; each movable link's frame sits at its joint's anchor with the camera's
    /// orientation; limits are the observed range (labelled so in a comment).
    #[must_use]
    pub fn to_urdf(&self) -> String {
        let name = urdf_name;
        let mut out = format!(
            "<?xml version=\"1.0\"?>\n<!-- {} labels of {} take {}: frame {}; limits are the observed range, not mechanical limits -->\n<robot name=\"{}\">\n",
            self.software,
            name(&self.take.object_id),
            self.take.take,
            name(&self.frame),
            name(&self.take.object_id)
        );
        for link in &self.links {
            let _ = writeln!(out, "  <link name=\"{}\"/>", name(&link.name));
        }
        let anchor_of = |link: &str| {
            self.joints
                .iter()
                .find(|j| j.child == link)
                .map_or([0.0; 3], |j| j.anchor_m)
        };
        for j in &self.joints {
            let parent_origin = anchor_of(&j.parent);
            let o = [
                j.anchor_m[0] - parent_origin[0],
                j.anchor_m[1] - parent_origin[1],
                j.anchor_m[2] - parent_origin[2],
            ];
            let kind = match j.kind {
                JointKind::Revolute => "revolute",
                JointKind::Prismatic => "prismatic",
                JointKind::Rigid => "fixed",
            };
            write_urdf_joint(
                &mut out,
                &UrdfJoint {
                    name: &j.name,
                    kind,
                    comment: None,
                    parent: &j.parent,
                    child: &j.child,
                    origin_m: o,
                    axis: j.axis,
                    limits: j.observed_range,
                },
            );
        }
        out.push_str("</robot>\n");
        out
    }
}

/// A URDF name or attribute value with the characters XML would choke on replaced by `_`.
#[must_use]
pub fn urdf_name(s: &str) -> String {
    s.replace(['&', '<', '>', '"'], "_")
}

/// One URDF `<joint>` element: origin in the parent link's frame (rotation identity), unit axis,
/// limits in radians or metres.
#[derive(Debug, Clone, Copy)]
pub struct UrdfJoint<'a> {
    /// Joint name.
    pub name: &'a str,
    /// URDF joint type (`revolute`, `prismatic`, `fixed`).
    pub kind: &'a str,
    /// A comment written inside the element, if any.
    pub comment: Option<&'a str>,
    /// Parent link name.
    pub parent: &'a str,
    /// Child link name.
    pub child: &'a str,
    /// Origin, metres.
    pub origin_m: [f64; 3],
    /// Unit axis.
    pub axis: [f64; 3],
    /// Lower and upper limit.
    pub limits: [f64; 2],
}

/// Appends `joint` to `out` as a URDF `<joint>` element (names escaped by [`urdf_name`]).
pub fn write_urdf_joint(out: &mut String, joint: &UrdfJoint<'_>) {
    let _ = writeln!(
        out,
        "  <joint name=\"{}\" type=\"{}\">",
        urdf_name(joint.name),
        joint.kind
    );
    if let Some(comment) = joint.comment {
        let _ = writeln!(out, "    <!-- {comment} -->");
    }
    let [ox, oy, oz] = joint.origin_m;
    let [ax, ay, az] = joint.axis;
    let [lower, upper] = joint.limits;
    let _ = write!(
        out,
        "    <parent link=\"{}\"/>\n    <child link=\"{}\"/>\n    <origin xyz=\"{ox:.6} {oy:.6} {oz:.6}\" rpy=\"0 0 0\"/>\n    <axis xyz=\"{ax:.9} {ay:.9} {az:.9}\"/>\n    <limit lower=\"{lower:.6}\" upper=\"{upper:.6}\" effort=\"0\" velocity=\"0\"/>\n  </joint>\n",
        urdf_name(joint.parent),
        urdf_name(joint.child),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn labels() -> Labels {
        Labels {
            schema: LABELS_SCHEMA.into(),
            schema_version: LABELS_VERSION,
            software: "pokenet test".into(),
            inputs: vec![],
            take: TakeInfo {
                object_id: "microwave-0001".into(),
                category: "microwave".into(),
                instance: "a".into(),
                take: 1,
                rig_id: "r".into(),
            },
            frame: "cam0_depth".into(),
            timestamps_ns: vec![10, 20, 30],
            links: vec![],
            joints: vec![JointLabel {
                name: "base_to_door".into(),
                parent: "base".into(),
                child: "door".into(),
                kind: JointKind::Revolute,
                axis: [0.0, -1.0, 0.0],
                anchor_m: [0.1, 0.2, 1.5],
                axis_sigma_deg: 0.1,
                anchor_sigma_mm: 0.5,
                state_unit: "rad".into(),
                states: vec![Some(0.0), None, Some(0.5)],
                inlier: vec![true, false, true],
                zero_frame: Some(0),
                state_sigma: 0.001,
                observed_range: [0.0, 0.5],
                residual_rms_mm: 0.3,
                residual_rms_deg: Some(0.1),
                outlier_fraction: 0.0,
                bic_margin: Some(100.0),
                corner_rms_px: Some(0.2),
                operations: vec![],
            }],
            order: vec!["base_to_door".into()],
            qa: Qa::default(),
        }
    }

    #[test]
    fn labels_round_trip_through_json() {
        let l = labels();
        let text = serde_json::to_string(&l).unwrap();
        let back: Labels = serde_json::from_str(&text).unwrap();
        assert_eq!(back, l);
    }

    #[test]
    fn csv_leaves_unseen_frames_empty() {
        let csv = labels().to_csv();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "frame,timestamp_ns,base_to_door_rad,base_to_door_inlier"
        );
        assert_eq!(lines[2], "1,20,,");
        assert_eq!(lines[3], "2,30,0.500000000,1");
    }

    #[test]
    fn urdf_has_the_joint_with_its_observed_limits() {
        let urdf = labels().to_urdf();
        assert!(
            urdf.contains("<joint name=\"base_to_door\" type=\"revolute\">"),
            "{urdf}"
        );
        assert!(
            urdf.contains("<origin xyz=\"0.100000 0.200000 1.500000\""),
            "{urdf}"
        );
        assert!(
            urdf.contains("lower=\"0.000000\" upper=\"0.500000\""),
            "{urdf}"
        );
        assert!(urdf.contains("observed range"), "{urdf}");
    }
}
