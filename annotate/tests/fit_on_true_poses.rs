//! The joint fitter on the virtual lab's true link poses (no tracking): the axis, anchor and
//! type of every joint of a few takes must come back, so that tracking is the only error left in
//! the annotator.

use nalgebra::{Point3, Vector3};
use pokenet_annotate::{FitOptions, JointKind, PoseTrack, fit_joint};
use pokenet_capture::ColorEncoding;
use pokenet_sim::{Category, GroundTruth, SimConfig, simulate, truth_path};

#[test]
fn fitter_recovers_virtual_lab_joints_from_true_poses() {
    let dir = tempfile::tempdir().unwrap();
    for (category, seed) in [
        (Category::Microwave, 1),
        (Category::DrawerCabinet, 3),
        (Category::Dishwasher, 2),
    ] {
        let path = dir.path().join(format!("{category}.mcap"));
        let mut config = SimConfig::object(category, seed);
        config.capture.fps = 10.0;
        config.capture.writer.color_encoding = ColorEncoding::Mono8;
        config.rig.color_size = [320, 180];
        config.rig.depth_size = [212, 120];
        simulate(&config, &path, &|_| {}).unwrap();
        let truth = GroundTruth::load(&truth_path(&path)).unwrap();
        let object = truth.object.as_ref().unwrap();
        for joint in &object.joints {
            let poses: Vec<_> = truth
                .samples
                .iter()
                .map(|s| {
                    (s.world_from_link[joint.parent_link].inverse()
                        * s.world_from_link[joint.child_link])
                        .relabel()
                })
                .collect();
            let track = PoseTrack::from_poses(&poses).unwrap();
            let fit = fit_joint(&track, &FitOptions::default()).unwrap();
            let kind = match joint.kind {
                pokenet_sim::JointKind::Revolute => JointKind::Revolute,
                pokenet_sim::JointKind::Prismatic => JointKind::Prismatic,
            };
            assert_eq!(fit.kind, kind, "{category} {}", joint.name);
            let axis = fit.axis.unwrap();
            let true_axis = Vector3::from(joint.axis_in_parent);
            let angle = pokenet_geom::safe_acos(axis.direction.dot(&true_axis).abs()).to_degrees();
            let v = axis.anchor_m - Point3::from(joint.anchor_in_parent);
            let line = (v - true_axis * v.dot(&true_axis)).norm() * 1000.0;
            eprintln!(
                "{category} {}: {} axis error {angle:.4}°, anchor line distance {line:.3} mm",
                joint.name, fit.kind
            );
            assert!(angle < 0.05, "{category} {} axis {angle}°", joint.name);
            if kind == JointKind::Revolute {
                assert!(line < 1.0, "{category} {} anchor {line} mm", joint.name);
            }
        }
    }
}
