//! Regression tests on whole takes of the annotation benchmark (`pokenet sim --count 55 --fps 15
//! --color-encoding mono8`, `scripts/bench-annotate-accuracy.sh`): each take simulated again
//! here from its seeds, labelled as `pokenet annotate take` labels it and compared with the
//! virtual lab's truth.

use std::path::{Path, PathBuf};

use pokenet_annotate::{AnnotateOptions, JointEval, JointKind, annotate_take, evaluate};
use pokenet_capture::{ColorEncoding, ObjectDescription, Take};
use pokenet_sim::{Category, GroundTruth, SimConfig, Subject, simulate, truth_path};

/// The benchmark's take of object `seed` of `category` (its take 1), in `dir`.
fn benchmark_take(dir: &Path, category: Category, seed: u64) -> PathBuf {
    let mut config = SimConfig::object(category, seed);
    if let Subject::Object { object_seed, .. } = &mut config.subject {
        *object_seed = Some(seed);
    }
    config.capture.fps = 15.0;
    config.capture.writer.color_encoding = ColorEncoding::Mono8;
    let path = dir.join(format!("{category}-{seed:04}_take001.mcap"));
    simulate(&config, &path, &|_| {}).unwrap();
    path
}

/// The take labelled with the default settings and its own rig, and the labels' errors per
/// joint; with the labels' warnings.
fn label(recording: &Path) -> (Vec<JointEval>, Vec<String>) {
    label_with(recording, &AnnotateOptions::default())
}

/// [`label`] with `options`.
fn label_with(recording: &Path, options: &AnnotateOptions) -> (Vec<JointEval>, Vec<String>) {
    let truth = GroundTruth::load(&truth_path(recording)).unwrap();
    let id = &truth.object.as_ref().unwrap().object_id;
    let object_path = recording.with_file_name(format!("{id}.object.yaml"));
    let object = ObjectDescription::load(&object_path).unwrap();
    let rig = Take::open(recording).unwrap().rig().clone();
    let annotation = annotate_take(
        recording,
        None,
        &rig,
        &object_path,
        &object,
        options,
        &|_, _| {},
    )
    .unwrap();
    let eval = evaluate(&annotation.labels, &truth).unwrap();
    (eval.joints, annotation.labels.qa.warnings)
}

#[test]
fn a_lid_whose_front_marker_only_seems_to_slide_is_stitched_by_its_turning_markers() {
    // box-0008: the lid's one front marker (5 cm, 16–19 px, seen at 60–68°) is seen while the
    // lid is shut or barely open, and its depth noise along the camera's ray fits a 27 mm
    // slide; the inner markers, seen while it is up, turn by 20°. The slide placed the inner
    // markers, the track stitched through it fitted a hinge, and the link fell back to its
    // front marker alone: its axis 7.7° off (1σ 62°). The turning markers' model comes next.
    let dir = tempfile::tempdir().unwrap();
    let recording = benchmark_take(dir.path(), Category::Box, 8);
    let (joints, warnings) = label(&recording);
    let lid = joints.iter().find(|j| j.child == "lid").unwrap();
    assert_eq!(lid.kind, Some(JointKind::Revolute), "{warnings:#?}");
    let axis_deg = lid.axis_deg.unwrap();
    let sigma_deg = lid.axis_sigma_deg.unwrap();
    assert!(axis_deg < 3.0, "axis {axis_deg:.2}° (1σ {sigma_deg:.2}°)");
    assert!(sigma_deg < 5.0, "1σ {sigma_deg:.2}°");
    assert!(
        axis_deg <= 2.0 * sigma_deg,
        "axis {axis_deg:.2}° 1σ {sigma_deg:.2}°"
    );
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("is tracked by the latter")),
        "{warnings:#?}"
    );
}

#[test]
fn a_door_whose_small_markers_one_camera_sees_is_fitted_to_their_corners() {
    // washing_machine-0017: while the door stands open its markers 21 and 32 are seen by cam1
    // alone, at 55° and 24 px, on a line parallel to the hinge, and marker 35 (cam0 alone) was
    // placed 6.4 mm off by them. The poses fitted per frame set carried a steady 10 mm error
    // and the joint fitted to them was 1.89° off (1σ 3.2°); fitted to the corners themselves,
    // with every marker's place free, it is 0.84° off.
    let dir = tempfile::tempdir().unwrap();
    let recording = benchmark_take(dir.path(), Category::WashingMachine, 17);
    let door_axis_deg = |options: &AnnotateOptions| {
        let (joints, warnings) = label_with(&recording, options);
        let door = joints.iter().find(|j| j.child == "door").unwrap();
        assert_eq!(door.kind, Some(JointKind::Revolute), "{warnings:#?}");
        door.axis_deg.unwrap()
    };
    let adjusted = door_axis_deg(&AnnotateOptions::default());
    let poses_only = door_axis_deg(&AnnotateOptions {
        corner_adjustment: false,
        ..AnnotateOptions::default()
    });
    assert!(adjusted < 1.0, "{adjusted:.2}°");
    assert!(poses_only > 1.5, "{poses_only:.2}° without the adjustment");
}
