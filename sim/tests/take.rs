//! Whole virtual takes: determinism, the ground truth's consistency with the recording, every
//! category, board takes, and bad settings.

use pokenet_capture::{ObjectDescription, Take};
use pokenet_sim::{Category, GroundTruth, SimConfig, Subject, simulate, truth_path};

/// A small, quick take.
fn small(mut config: SimConfig, seconds: f64) -> SimConfig {
    config.capture.max_duration_s = seconds;
    config.rig.color_size = [320, 180];
    config.rig.depth_size = [212, 120];
    config
}

fn frames_of(path: &std::path::Path) -> Vec<(String, u64, u32, pokenet_capture::FrameImage)> {
    Take::open(path)
        .unwrap()
        .frames()
        .map(|f| {
            let f = f.unwrap();
            (f.stream, f.timestamp_ns, f.sequence, f.image)
        })
        .collect()
}

#[test]
fn same_seed_gives_the_same_frames_and_truth() {
    let dir = tempfile::tempdir().unwrap();
    let config = small(SimConfig::object(Category::Fridge, 42), 1.0);
    let a = dir.path().join("a/take.mcap");
    let b = dir.path().join("b/take.mcap");
    simulate(&config, &a, &|_| {}).unwrap();
    simulate(&config, &b, &|_| {}).unwrap();
    let fa = frames_of(&a);
    assert!(fa.len() > 20);
    assert!(
        fa == frames_of(&b),
        "frames differ between two runs of one seed"
    );
    let ta = std::fs::read(truth_path(&a)).unwrap();
    let tb = std::fs::read(truth_path(&b)).unwrap();
    assert!(
        ta == tb,
        "ground truth differs between two runs of one seed"
    );

    let other = small(SimConfig::object(Category::Fridge, 43), 1.0);
    let c = dir.path().join("c/take.mcap");
    simulate(&other, &c, &|_| {}).unwrap();
    assert!(fa != frames_of(&c), "another seed gave the same frames");
}

#[test]
fn truth_matches_the_recording_and_itself() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let mut config = small(SimConfig::object(Category::Dishwasher, 5), 0.0);
    // The whole demonstration, at a low frame rate, with many dropped frames.
    config.capture.fps = 8.0;
    config.capture.drop_probability = 0.1;
    let report = simulate(&config, &path, &|_| {}).unwrap();
    let truth = GroundTruth::load(&report.truth).unwrap();
    let take = Take::open(&path).unwrap();
    // The recording's calibration is the true one (the tf stores the inverse transform, so
    // poses agree to rounding).
    assert_eq!(take.rig().cameras.len(), truth.rig.cameras.len());
    for (a, b) in take.rig().cameras.iter().zip(&truth.rig.cameras) {
        assert_eq!(
            (&a.name, a.kind, &a.device_of, a.intrinsics),
            (&b.name, b.kind, &b.device_of, b.intrinsics)
        );
        let (angle, dist) = a.camera_from_rig.distance_to(&b.camera_from_rig);
        assert!(angle < 1e-12 && dist < 1e-12, "{}", a.name);
    }
    let object = truth.object.as_ref().unwrap();
    assert_eq!(take.session().object_id, object.object_id);

    // Every stream: written + dropped = frame sets, and the timestamps are the recording's.
    for stream in &truth.streams {
        let recorded: Vec<u64> = frames_of(&path)
            .into_iter()
            .filter(|f| f.0 == stream.name)
            .map(|f| f.1)
            .collect();
        assert_eq!(recorded, stream.timestamps_ns, "{}", stream.name);
        assert_eq!(
            stream.timestamps_ns.len() + stream.dropped_sequences.len(),
            report.frame_sets as usize
        );
        assert!(stream.timestamps_ns.windows(2).all(|w| w[0] < w[1]));
    }
    let dropped: usize = truth
        .streams
        .iter()
        .map(|s| s.dropped_sequences.len())
        .sum();
    assert!(dropped > 0, "10% drop probability dropped nothing");

    // The dishwasher: the door opens before the rack, the rack only moves with the door open.
    assert_eq!(
        object.first_operation_order[0], 0,
        "{:?}",
        object.first_operation_order
    );
    for s in &truth.samples {
        for (j, joint) in object.joints.iter().enumerate() {
            let q = s.joint_states[j];
            assert!(
                q >= joint.lower - 1e-9 && q <= joint.upper + 1e-9,
                "{} at {q}",
                joint.name
            );
        }
        if s.joint_states[1] > 1e-6 {
            assert!(s.joint_states[0] >= 0.9 * object.joints[0].upper - 1e-9);
        }
        // Marker poses are their link's pose times the placement.
        for (m, world_from_marker) in object.markers.iter().zip(&s.world_from_marker) {
            let expected = s.world_from_link[m.link] * m.link_from_marker;
            let (angle, dist) = expected.distance_to(world_from_marker);
            assert!(angle < 1e-9 && dist < 1e-9);
        }
    }
    // Observed ranges cover the samples' states and stay inside the limits.
    for (j, joint) in object.joints.iter().enumerate() {
        let [lo, hi] = joint.observed_range;
        assert!(
            lo >= joint.lower - 1e-9 && hi <= joint.upper + 1e-9 && hi > lo + 0.05,
            "{}",
            joint.name
        );
        assert!(
            truth
                .samples
                .iter()
                .all(|s| s.joint_states[j] >= lo - 1e-12 && s.joint_states[j] <= hi + 1e-12)
        );
    }

    // The object description staff would write: every marker on its link, loadable.
    let description = ObjectDescription::load(&report.description).unwrap();
    assert_eq!(description.links.len(), object.links.len());
    for m in &object.markers {
        let (link, spec) = description.marker(m.id).unwrap();
        assert_eq!(link, m.link);
        assert!((spec.side_m - m.side_m).abs() < 1e-12);
    }
    // It is also attached to the recording.
    let attached = take
        .attachment(&report.description.file_name().unwrap().to_string_lossy())
        .unwrap();
    assert_eq!(attached, std::fs::read(&report.description).unwrap());
}

#[test]
fn every_category_simulates_with_markers_on_every_link() {
    let dir = tempfile::tempdir().unwrap();
    for (i, category) in Category::ALL.into_iter().enumerate() {
        let path = dir.path().join(format!("{category}.mcap"));
        let config = small(SimConfig::object(category, 100 + i as u64), 0.2);
        let report =
            simulate(&config, &path, &|_| {}).unwrap_or_else(|e| panic!("{category}: {e}"));
        let truth = GroundTruth::load(&report.truth).unwrap();
        let object = truth.object.unwrap();
        assert!(!object.joints.is_empty(), "{category}");
        for link in 0..object.links.len() {
            let count = object.markers.iter().filter(|m| m.link == link).count();
            assert!(
                count >= 1,
                "{category}: link {} has no marker",
                object.links[link]
            );
        }
        // Ids are distinct and within the dictionary.
        let mut ids: Vec<u32> = object.markers.iter().map(|m| m.id).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), object.markers.len(), "{category}");
        assert!(ids.iter().all(|&id| id < 50), "{category}");
    }
}

#[test]
fn drawer_cabinets_have_one_to_three_drawers_and_fridges_a_door_and_a_drawer() {
    let mut drawer_counts = std::collections::BTreeSet::new();
    for seed in 0..30 {
        let object =
            pokenet_sim::build_object(Category::DrawerCabinet, seed, &Default::default()).unwrap();
        assert!(
            object
                .joints
                .iter()
                .all(|j| j.kind == pokenet_sim::JointKind::Prismatic)
        );
        drawer_counts.insert(object.joints.len());
        let fridge =
            pokenet_sim::build_object(Category::Fridge, seed, &Default::default()).unwrap();
        let kinds: Vec<_> = fridge.joints.iter().map(|j| j.kind).collect();
        assert!(
            kinds.contains(&pokenet_sim::JointKind::Revolute)
                && kinds.contains(&pokenet_sim::JointKind::Prismatic)
        );
    }
    assert_eq!(drawer_counts.into_iter().collect::<Vec<_>>(), vec![1, 2, 3]);
}

#[test]
fn board_takes_record_the_board_pose() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("board.mcap");
    let board = pokenet_calibration::Board::charuco(7, 5, 0.04, 0.03, "DICT_4X4_50").unwrap();
    let mut config = small(SimConfig::board(board.clone(), 3), 0.0);
    config.board_motion.poses = 3;
    config.capture.fps = 10.0;
    let report = simulate(&config, &path, &|_| {}).unwrap();
    let truth = GroundTruth::load(&report.truth).unwrap();
    assert!(truth.object.is_none());
    assert_eq!(truth.board.unwrap().board, board);
    assert!(truth.samples.iter().all(|s| s.world_from_board.is_some()));
    assert_eq!(
        pokenet_calibration::Board::load(&report.description).unwrap(),
        board
    );
    assert!(matches!(config.subject, Subject::Board { .. }));
}

#[test]
fn impossible_settings_are_refused_with_the_field_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let cases: Vec<(SimConfig, &str)> = vec![
        (
            {
                let mut c = SimConfig::object(Category::Box, 1);
                c.capture.fps = 0.0;
                c
            },
            "capture.fps",
        ),
        (
            {
                let mut c = SimConfig::object(Category::Box, 1);
                c.rig.color_size = [0, 10];
                c
            },
            "rig.color_size",
        ),
        (
            {
                let mut c = SimConfig::object(Category::Box, 1);
                c.markers.side_m = -0.01;
                c
            },
            "markers.side_m",
        ),
        (
            {
                let mut c = SimConfig::object(Category::Box, 1);
                c.markers.dictionary = "DICT_9X9".into();
                c
            },
            "markers.dictionary",
        ),
        (
            {
                let mut c = SimConfig::object(Category::Box, 1);
                c.depth_sensor.max_range_m = 100.0;
                c
            },
            "depth_sensor.max_range_m",
        ),
        (
            {
                let mut c = SimConfig::object(Category::Box, 1);
                c.rig.distance_m = [3.0, 1.0];
                c
            },
            "rig.distance_m",
        ),
    ];
    for (config, field) in cases {
        let err = simulate(&config, &path, &|_| {}).unwrap_err().to_string();
        assert!(err.contains(field), "expected {field} in {err:?}");
        assert!(!path.exists() && !dir.path().join("x.mcap.partial").exists());
    }
}
