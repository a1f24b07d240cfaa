//! OpenCV's own ArUco detector must find the rendered markers with the right ids, and on a
//! noise-free render their corners must lie within 0.5 px of the truth projected through the
//! true camera model (lens distortion included), for markers of 20 px or more seen within 50° of
//! face-on. (Markers are placed for the take's cameras up to 65° from face-on; OpenCV's
//! corners of such oblique ones are off by up to ~0.8 px, which the tally prints.)
//!
//! "Noise-free" is [`ColorSensorConfig::ideal`]: no noise or blur and a *linear* response, so a
//! pixel is its mean radiance. (sRGB encoding brightens anti-aliased edge pixels and makes every
//! black square look ~0.2 px smaller to any detector; real cameras do that too.) The bound holds
//! where OpenCV's corner refinement is unbiased: with a refinement window of half-size 3, markers
//! whose projected sides are at least 20 px long (cells ≥ 3.3 px). On smaller or more oblique
//! markers the window reaches the inner bit edges and pulls corners inwards, which is the
//! detector's limitation and is reported, not asserted.

use nalgebra::Point3;
use opencv::core::{Mat, Point2f, Vector};
use opencv::prelude::*;
use pokenet_capture::{FrameImage, Take};
use pokenet_geom::frame::{Camera, World};
use pokenet_geom::{StreamKind, Transform};
use pokenet_sim::{Category, ColorSensorConfig, GroundTruth, SimConfig, marker_corners, simulate};

struct Detection {
    id: u32,
    corners: [[f64; 2]; 4],
}

fn detect(image: &FrameImage, dictionary: &str) -> Vec<Detection> {
    let (w, h) = image.size();
    let grey = image.to_mono8().expect("colour frame");
    let mat = Mat::new_rows_cols_with_data(h as i32, w as i32, &grey).unwrap();
    let dict = pokenet_calibration::ArucoDictionary::from_name(dictionary)
        .unwrap()
        .to_opencv()
        .unwrap();
    let mut params = opencv::aruco::DetectorParameters::create().unwrap();
    params.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_SUBPIX);
    // A 7×7 window (half-size 3): OpenCV's default of 5 reaches past the black border of markers
    // smaller than ~36 px and biases their corners inwards.
    params.set_corner_refinement_win_size(3);
    let mut corners: Vector<Vector<Point2f>> = Vector::new();
    let mut ids: Vector<i32> = Vector::new();
    let mut rejected: Vector<Vector<Point2f>> = Vector::new();
    opencv::aruco::detect_markers(&mat, &dict, &mut corners, &mut ids, &params, &mut rejected)
        .unwrap();
    ids.iter()
        .zip(corners.iter())
        .map(|(id, c)| Detection {
            id: id as u32,
            corners: [0, 1, 2, 3].map(|k| {
                let p = c.get(k).unwrap();
                [f64::from(p.x), f64::from(p.y)]
            }),
        })
        .collect()
}

#[derive(Default)]
struct Tally {
    detections: usize,
    checked: usize,
    worst_checked_px: f64,
    sum_checked_px: f64,
    worst_all_px: f64,
}

/// Runs one noise-free take and checks every detection against the truth.
fn check_take(category: Category, seed: u64, tally: &mut Tally) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let mut config = SimConfig::object(category, seed);
    config.capture.max_duration_s = 0.3;
    config.capture.drop_probability = 0.0;
    config.color_sensor = ColorSensorConfig::ideal();
    config.lighting.flicker = 0.0;
    config.hand = false;
    simulate(&config, &path, &|_| {}).unwrap();
    let truth = GroundTruth::load(&pokenet_sim::truth_path(&path)).unwrap();
    let object = truth.object.as_ref().unwrap();
    let take = Take::open(&path).unwrap();
    for frame in take.frames() {
        let frame = frame.unwrap();
        if frame.kind != StreamKind::Color {
            continue;
        }
        let cam = truth.rig.camera(&frame.stream).unwrap();
        let camera_from_world: Transform<Camera, World> =
            (truth.world_from_rig * cam.camera_from_rig.inverse()).inverse();
        let sample = truth.sample_at(frame.timestamp_ns).unwrap();
        assert_eq!(
            sample.time_ns, frame.timestamp_ns,
            "a sample for every frame"
        );
        for d in detect(&frame.image, &object.dictionary) {
            let index = object
                .markers
                .iter()
                .position(|m| m.id == d.id)
                .unwrap_or_else(|| panic!("{category}: detected id {} is not on the object", d.id));
            let world_from_marker = sample.world_from_marker[index];
            let truth_px: Vec<_> = marker_corners(object.markers[index].side_m)
                .iter()
                .map(|c| {
                    let p_in_camera = camera_from_world * (world_from_marker * Point3::from(*c));
                    cam.intrinsics.project(&p_in_camera).unwrap()
                })
                .collect();
            let shortest_side = (0..4)
                .map(|k| (truth_px[k] - truth_px[(k + 1) % 4]).norm())
                .fold(f64::INFINITY, f64::min);
            let worst = (0..4)
                .map(|k| {
                    let dx = d.corners[k][0] - truth_px[k].x;
                    let dy = d.corners[k][1] - truth_px[k].y;
                    dx.hypot(dy)
                })
                .fold(0.0, f64::max);
            tally.detections += 1;
            tally.worst_all_px = tally.worst_all_px.max(worst);
            let camera_from_marker = camera_from_world * world_from_marker;
            let to_marker = camera_from_marker.translation_m();
            let normal = camera_from_marker.rotation() * nalgebra::Vector3::z();
            let face_on = -normal.dot(&to_marker) / to_marker.norm() >= 50f64.to_radians().cos();
            if shortest_side >= 20.0 && face_on {
                tally.checked += 1;
                tally.sum_checked_px += worst;
                tally.worst_checked_px = tally.worst_checked_px.max(worst);
                assert!(
                    worst < 0.5,
                    "{category} seed {seed} {} marker {}: corners {:?}, true {:?}, worst error {worst:.3} px",
                    frame.stream,
                    d.id,
                    d.corners,
                    truth_px
                );
            }
        }
    }
}

#[test]
fn opencv_finds_rendered_markers_within_half_a_pixel() {
    let mut tally = Tally::default();
    for (category, seed) in [
        (Category::Microwave, 11),
        (Category::DrawerCabinet, 12),
        (Category::StorageFurniture, 13),
        (Category::WashingMachine, 14),
    ] {
        check_take(category, seed, &mut tally);
    }
    eprintln!(
        "{} detections; {} with sides ≥ 20 px: worst corner error {:.3} px, mean of worst {:.3} px; \
         worst over all detections {:.3} px",
        tally.detections,
        tally.checked,
        tally.worst_checked_px,
        tally.sum_checked_px / tally.checked.max(1) as f64,
        tally.worst_all_px
    );
    assert!(
        tally.detections >= 40,
        "only {} detections",
        tally.detections
    );
    assert!(
        tally.checked * 5 >= tally.detections,
        "too few well-resolved markers: {}",
        tally.checked
    );
}

/// With the default (noisy, blurred, sRGB) sensors the detector still finds markers, and never
/// one that is not on the object.
#[test]
fn noisy_renders_decode_to_the_right_ids() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("take.mcap");
    let mut config = SimConfig::object(Category::Dishwasher, 21);
    config.capture.max_duration_s = 0.2;
    simulate(&config, &path, &|_| {}).unwrap();
    let truth = GroundTruth::load(&pokenet_sim::truth_path(&path)).unwrap();
    let object = truth.object.unwrap();
    let take = Take::open(&path).unwrap();
    let mut detected = 0;
    for frame in take.frames() {
        let frame = frame.unwrap();
        if frame.kind == StreamKind::Color {
            for d in detect(&frame.image, &object.dictionary) {
                assert!(
                    object.markers.iter().any(|m| m.id == d.id),
                    "false id {}",
                    d.id
                );
                detected += 1;
            }
        }
    }
    assert!(detected >= 4, "only {detected} detections");
}
