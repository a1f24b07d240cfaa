//! The virtual lab's truth for corpus checks: labels made from the truth (for fixtures and tests
//! where the point is the corpus mechanics, not the annotation), and the crop's precision and
//! recall against the renderer's per-pixel labels.

use nalgebra::{Point3, Vector3};
use pokenet_annotate::{
    JointKind, JointLabel, LABELS_SCHEMA, LABELS_VERSION, Labels, LinkLabel, OperationLabel, Qa,
    TakeInfo,
};
use pokenet_sim::{
    CameraRenderer, GroundTruth, LABEL_HAND, LABEL_LINK0, Lighting, RenderOptions, RenderedView,
    SimConfig,
};
use serde::{Deserialize, Serialize};

use crate::{CorpusError, FrameDetail};

fn truth_err(what: &str, reason: impl Into<String>) -> CorpusError {
    CorpusError::Settings(format!("virtual-lab truth: {what}: {}", reason.into()))
}

/// Labels of a virtual take made from its truth, in the frame of `depth_stream`, as the
/// annotation would write them (states zero at the first frame, one frame per depth frame).
/// Not the real chain: for fixtures and tests of the corpus itself.
pub fn labels_from_truth(truth: &GroundTruth, depth_stream: &str) -> Result<Labels, CorpusError> {
    let object = truth
        .object
        .as_ref()
        .ok_or_else(|| truth_err("object", "a board take"))?;
    let camera = truth
        .rig
        .camera(depth_stream)
        .map_err(|e| truth_err("rig", e.to_string()))?;
    let depth_from_world = (truth.world_from_rig * camera.camera_from_rig.inverse()).inverse();
    let stream = truth
        .streams
        .iter()
        .find(|s| s.name == depth_stream)
        .ok_or_else(|| truth_err("streams", format!("no stream {depth_stream:?}")))?;
    let ts = stream.timestamps_ns.clone();
    let first = ts
        .first()
        .and_then(|&t| truth.sample_at(t))
        .ok_or_else(|| truth_err("samples", "none"))?;
    let iso = depth_from_world.isometry();
    let joints = object
        .joints
        .iter()
        .enumerate()
        .map(|(j, jt)| {
            let world_from_parent = first.world_from_link[jt.parent_link];
            let axis_w = world_from_parent.isometry() * Vector3::from(jt.axis_in_parent);
            let anchor_w = world_from_parent.isometry() * Point3::from(jt.anchor_in_parent);
            let axis = iso * axis_w;
            let anchor = iso * anchor_w;
            let zero = first.joint_states[j];
            let states: Vec<Option<f64>> = ts
                .iter()
                .map(|&t| truth.sample_at(t).map(|s| s.joint_states[j] - zero))
                .collect();
            let (lo, hi) = states
                .iter()
                .flatten()
                .fold((0.0f64, 0.0f64), |(a, b), &s| (a.min(s), b.max(s)));
            let kind = match jt.kind {
                pokenet_sim::JointKind::Revolute => JointKind::Revolute,
                pokenet_sim::JointKind::Prismatic => JointKind::Prismatic,
            };
            JointLabel {
                name: jt.name.clone(),
                parent: object.links[jt.parent_link].clone(),
                child: object.links[jt.child_link].clone(),
                kind,
                axis: [axis.x, axis.y, axis.z],
                anchor_m: [anchor.x, anchor.y, anchor.z],
                axis_sigma_deg: 0.0,
                anchor_sigma_mm: 0.0,
                state_unit: if kind == JointKind::Revolute {
                    "rad"
                } else {
                    "m"
                }
                .into(),
                inlier: vec![true; ts.len()],
                zero_frame: Some(0),
                states,
                state_sigma: 0.0,
                observed_range: [lo, hi],
                residual_rms_mm: 0.0,
                residual_rms_deg: None,
                outlier_fraction: 0.0,
                bic_margin: None,
                corner_rms_px: None,
                operations: object
                    .operations
                    .iter()
                    .filter(|o| o.joint == j)
                    .map(|o| OperationLabel {
                        onset_ns: o.start_ns,
                        end_ns: Some(o.end_ns),
                        from_state: o.from - zero,
                        to_state: o.to - zero,
                    })
                    .collect(),
            }
        })
        .collect::<Vec<_>>();
    let order = object
        .first_operation_order
        .iter()
        .map(|&j| object.joints[j].name.clone())
        .collect();
    Ok(Labels {
        schema: LABELS_SCHEMA.into(),
        schema_version: LABELS_VERSION,
        software: format!("{} (from the virtual lab's truth)", crate::SOFTWARE),
        inputs: Vec::new(),
        take: TakeInfo {
            object_id: object.object_id.clone(),
            category: object.category.name().into(),
            instance: object.instance.clone(),
            take: 1,
            rig_id: truth.rig.id.clone(),
        },
        frame: depth_stream.into(),
        timestamps_ns: ts.clone(),
        links: object
            .links
            .iter()
            .enumerate()
            .map(|(i, name)| LinkLabel {
                name: name.clone(),
                parent: object
                    .joints
                    .iter()
                    .find(|j| j.child_link == i)
                    .map(|j| object.links[j.parent_link].clone()),
                frames_seen: ts.len(),
                seen_fraction: 1.0,
                seen_by: Default::default(),
                reprojection_rms_px: None,
            })
            .collect(),
        joints,
        order,
        qa: Qa::default(),
    })
}

/// The crop of one clip against the renderer's per-pixel labels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CropQuality {
    /// Frames checked.
    pub frames: usize,
    /// Points kept by the crop (before resampling).
    pub kept: usize,
    /// Of them, on the object.
    pub kept_on_object: usize,
    /// Of them, on the hand or forearm.
    pub kept_on_hand: usize,
    /// Valid readings on the object (the object's visible points).
    pub visible_object: usize,
    /// Of them, kept.
    pub visible_object_kept: usize,
}

impl CropQuality {
    /// Share of kept points on the object or the hand.
    #[must_use]
    pub fn precision(&self) -> f64 {
        (self.kept_on_object + self.kept_on_hand) as f64 / self.kept.max(1) as f64
    }

    /// Share of the object's visible points kept.
    #[must_use]
    pub fn recall(&self) -> f64 {
        self.visible_object_kept as f64 / self.visible_object.max(1) as f64
    }

    /// Adds another's counts.
    pub fn add(&mut self, o: &Self) {
        self.frames += o.frames;
        self.kept += o.kept;
        self.kept_on_object += o.kept_on_object;
        self.kept_on_hand += o.kept_on_hand;
        self.visible_object += o.visible_object;
        self.visible_object_kept += o.visible_object_kept;
    }
}

/// Re-renders the depth camera's sampled frames of a virtual take from its truth (the scene
/// rebuilt by [`pokenet_sim::object_scene`]) and counts the crop's kept points by what each
/// pixel sees.
pub fn crop_quality(
    truth: &GroundTruth,
    depth_stream: &str,
    detail: &[FrameDetail],
) -> Result<CropQuality, CorpusError> {
    let config: SimConfig = serde_json::from_value(truth.config.clone())
        .map_err(|e| truth_err("config", e.to_string()))?;
    let (model, script) =
        pokenet_sim::object_scene(&config).map_err(|e| truth_err("scene", e.to_string()))?;
    let camera = truth
        .rig
        .camera(depth_stream)
        .map_err(|e| truth_err("rig", e.to_string()))?;
    let world_from_camera = *(truth.world_from_rig * camera.camera_from_rig.inverse()).isometry();
    let mut renderer =
        CameraRenderer::new(&camera.intrinsics).map_err(|e| truth_err("renderer", e))?;
    let mut view = RenderedView::default();
    let mut items = Vec::new();
    let mut q = CropQuality::default();
    let options = RenderOptions {
        radiance: false,
        depth: true,
        supersample: 1,
    };
    for d in detail {
        let t_s = d.timestamp_ns.saturating_sub(config.capture.start_time_ns) as f64 * 1e-9;
        let state = model.state_at(&script, t_s);
        model.items(&state, &mut items);
        renderer.render(
            &items,
            &world_from_camera,
            &Lighting::default(),
            &options,
            &mut view,
        );
        let on_object = |p: u32| view.labels[p as usize] >= LABEL_LINK0;
        q.frames += 1;
        q.kept += d.kept_pixels.len();
        for &p in &d.kept_pixels {
            if on_object(p) {
                q.kept_on_object += 1;
            } else if view.labels[p as usize] == LABEL_HAND {
                q.kept_on_hand += 1;
            }
        }
        q.visible_object += d.pixels.iter().filter(|&&p| on_object(p)).count();
    }
    // Kept points are valid readings, so those on the object are the visible ones kept.
    q.visible_object_kept = q.kept_on_object;
    Ok(q)
}

/// Checks a packed take against the virtual lab's truth beside its recording
/// (`TAKE.truth.json`), when there is one: the crop's precision and recall and the labels'
/// errors, written into the clip's metadata (`check.*`) so the manifest and the card can report
/// them. Returns `None` for takes without truth (real recordings).
pub fn check_against_truth(
    packed: &mut crate::PackedTake,
    labels_path: &std::path::Path,
) -> Result<Option<CropQuality>, CorpusError> {
    let truth_file = pokenet_sim::truth_path(&packed.report.recording);
    if !truth_file.exists() {
        return Ok(None);
    }
    let truth = GroundTruth::load(&truth_file).map_err(|e| truth_err("file", e.to_string()))?;
    let (labels, _) = crate::load_labels(labels_path)?;
    let q = crop_quality(&truth, &labels.frame, &packed.detail)?;
    let extra = &mut packed.clip.meta.extra;
    for (k, v) in [
        ("check.kept_points", q.kept),
        (
            "check.kept_on_object_or_hand",
            q.kept_on_object + q.kept_on_hand,
        ),
        ("check.kept_on_hand", q.kept_on_hand),
        ("check.visible_object_points", q.visible_object),
        ("check.visible_object_kept", q.visible_object_kept),
    ] {
        extra.insert(k.into(), v.to_string());
    }
    if let Some(eval) = pokenet_annotate::evaluate(&labels, &truth) {
        let rows: Vec<crate::LabelError> = eval
            .joints
            .iter()
            .map(|j| crate::LabelError {
                joint: j.joint.clone(),
                type_ok: j.kind == Some(j.true_kind),
                axis_deg: j.axis_deg,
                anchor_mm: j.anchor_mm,
            })
            .collect();
        extra.insert(
            "check.label_errors".into(),
            serde_json::to_string(&rows).unwrap_or_default(),
        );
    }
    Ok(Some(q))
}
