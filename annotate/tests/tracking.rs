//! Marker tracking on virtual-lab takes, checked against the lab's ground truth: link poses in
//! the reference (depth) camera's frame, the estimated marker constellations, unseen links,
//! the recording check and the refusals.

use std::path::{Path, PathBuf};
use std::time::Instant;

use pokenet_annotate::{AnnotateError, TrackOptions, Tracking, check_recording, track_take};
use pokenet_capture::{ColorEncoding, MarkerSpec, NOMINAL_RIG_ID, ObjectDescription, Take};
use pokenet_geom::Transform;
use pokenet_geom::frame::{Camera, Link, Marker};
use pokenet_sim::{Category, GroundTruth, SimConfig, simulate, truth_path};

/// A small mono8 take; returns the recording and its object description.
fn virtual_take(dir: &Path, category: Category, seed: u64, fps: f64, seconds: f64) -> PathBuf {
    let path = dir.join(format!("{category}-{seed}.mcap"));
    let mut config = SimConfig::object(category, seed);
    config.capture.fps = fps;
    config.capture.max_duration_s = seconds;
    config.capture.writer.color_encoding = ColorEncoding::Mono8;
    simulate(&config, &path, &|_| {}).unwrap();
    path
}

fn description_of(recording: &Path) -> ObjectDescription {
    let truth = GroundTruth::load(&truth_path(recording)).unwrap();
    let id = truth.object.unwrap().object_id;
    ObjectDescription::load(recording.with_file_name(format!("{id}.object.yaml"))).unwrap()
}

/// `track_take` with the default options and the take's own rig.
fn track(take: &Take, object: &ObjectDescription) -> Tracking {
    track_take(
        take,
        take.rig(),
        object,
        &TrackOptions::default(),
        &|_, _| {},
    )
    .unwrap()
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    if values.is_empty() {
        f64::NAN
    } else {
        values[values.len() / 2]
    }
}

fn percentile(values: &mut [f64], p: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    if values.is_empty() {
        return f64::NAN;
    }
    let i = ((values.len() - 1) as f64 * p).round() as usize;
    values[i]
}

/// Errors of one link against the truth.
struct LinkErrors {
    name: String,
    moving: bool,
    rotation_deg: Vec<f64>,
    translation_mm: Vec<f64>,
    constellation: Vec<(u32, f64, f64)>,
}

/// Every tracked pose against the truth, per link.
fn compare(tracking: &Tracking, truth: &GroundTruth) -> Vec<LinkErrors> {
    let object = truth.object.as_ref().unwrap();
    let reference_from_rig = truth
        .rig
        .camera(&tracking.reference)
        .unwrap()
        .camera_from_rig;
    let reference_from_world = reference_from_rig * truth.world_from_rig.inverse();
    let mut out = Vec::new();
    for link in &tracking.links {
        let l = object.links.iter().position(|n| *n == link.name).unwrap();
        let truth_link_from = |id: u32| -> Transform<Link, Marker> {
            object
                .markers
                .iter()
                .find(|m| m.id == id)
                .unwrap()
                .link_from_marker
        };
        let Some((&anchor, _)) = link.link_from_marker.iter().find(|(_, x)| {
            let (a, d) = x.distance_to(&Transform::identity());
            a < 1e-12 && d < 1e-12
        }) else {
            continue;
        };
        let truth_link_from_anchor = truth_link_from(anchor);
        // The tracked link frame is the *estimated* anchor frame, which differs from the printed
        // anchor marker by the constellation's error (a constant offset the joint fitter does
        // not care about). Align it with the truth on every placed marker's corners (Kabsch).
        let truth_anchor_from_link = align(&link.link_from_marker, |id| {
            truth_link_from_anchor.inverse() * truth_link_from(id)
        });
        let constellation = link
            .link_from_marker
            .iter()
            .map(|(&id, x)| {
                let truth_anchor_from_m = truth_link_from_anchor.inverse() * truth_link_from(id);
                let (a, d) = x
                    .relabel::<Marker, Marker>()
                    .distance_to(&truth_anchor_from_m);
                (id, a.to_degrees(), d * 1e3)
            })
            .collect();
        let mut rotation_deg = Vec::new();
        let mut translation_mm = Vec::new();
        let mut states = Vec::new();
        for (frame, pose) in tracking.frames.iter().zip(&link.poses) {
            let sample = truth.sample_at(frame.timestamp_ns).unwrap();
            assert_eq!(
                sample.time_ns, frame.timestamp_ns,
                "a sample per reference frame"
            );
            states.extend(sample.joint_states.iter().copied());
            let Some(pose) = pose else { continue };
            let truth_reference_from_anchor: Transform<Camera, Marker> =
                reference_from_world * sample.world_from_link[l] * truth_link_from_anchor;
            let truth_reference_from_link: Transform<Camera, Link> =
                truth_reference_from_anchor * truth_anchor_from_link;
            let (a, d) = pose.distance_to(&truth_reference_from_link);
            rotation_deg.push(a.to_degrees());
            translation_mm.push(d * 1e3);
        }
        // A link moves when a joint whose child it is changes state in this take.
        let moving = object.joints.iter().enumerate().any(|(j, joint)| {
            joint.child_link == l && {
                let values: Vec<f64> = truth.samples.iter().map(|s| s.joint_states[j]).collect();
                let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                hi - lo > 1e-3
            }
        });
        out.push(LinkErrors {
            name: link.name.clone(),
            moving,
            rotation_deg,
            translation_mm,
            constellation,
        });
    }
    out
}

/// `truth_anchor_from_link`: the rigid transform that best maps every placed marker's corners
/// from the estimated link frame onto the truth anchor frame (least squares, Kabsch).
fn align(
    link_from_marker: &std::collections::BTreeMap<u32, Transform<Link, Marker>>,
    truth_anchor_from: impl Fn(u32) -> Transform<Marker, Marker>,
) -> Transform<Marker, Link> {
    use nalgebra::{Matrix3, Point3, Vector3};
    let h = 0.025;
    let corners = [
        Point3::new(-h, h, 0.0),
        Point3::new(h, h, 0.0),
        Point3::new(h, -h, 0.0),
        Point3::new(-h, -h, 0.0),
    ];
    let mut est = Vec::new();
    let mut tru = Vec::new();
    for (&id, x) in link_from_marker {
        let t = truth_anchor_from(id);
        for c in &corners {
            est.push((*x * *c).coords);
            tru.push((t * *c).coords);
        }
    }
    let n = est.len() as f64;
    let ce: Vector3<f64> = est.iter().sum::<Vector3<f64>>() / n;
    let ct: Vector3<f64> = tru.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    for (e, t) in est.iter().zip(&tru) {
        cov += (t - ct) * (e - ce).transpose();
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    let rotation = nalgebra::UnitQuaternion::from_matrix(&r);
    let translation = ct - r * ce;
    Transform::from_parts(translation, rotation)
}

#[test]
fn tracked_links_match_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let mut all_rotation = Vec::new();
    let mut all_translation = Vec::new();
    let mut moving_seen = 0;
    for (category, seed) in [
        (Category::Microwave, 11),
        (Category::DrawerCabinet, 4),
        (Category::Dishwasher, 5),
    ] {
        let recording = virtual_take(dir.path(), category, seed, 10.0, 3.0);
        let truth = GroundTruth::load(&truth_path(&recording)).unwrap();
        let object = description_of(&recording);
        let take = Take::open(&recording).unwrap();
        let start = Instant::now();
        let tracking = track(&take, &object);
        let wall_s = start.elapsed().as_secs_f64();
        eprintln!(
            "{category} seed {seed}: {} frame sets in {wall_s:.2} s ({:.1} sets/s), \
             reference {}, corner inset {:?} px, warnings {:?}",
            tracking.frames.len(),
            tracking.frames.len() as f64 / wall_s,
            tracking.reference,
            tracking.corner_inset_px,
            tracking.warnings
        );
        assert_eq!(tracking.links.len(), object.links.len());
        for link in &tracking.links {
            assert_eq!(link.poses.len(), tracking.frames.len());
            assert_eq!(link.rms_px.len(), tracking.frames.len());
            assert_eq!(
                link.frames_seen,
                link.poses.iter().filter(|p| p.is_some()).count()
            );
            // A pose only where a camera saw one of the link's markers.
            assert!(link.frames_seen <= link.seen_by.values().sum::<usize>());
            for (pose, rms) in link.poses.iter().zip(&link.rms_px) {
                assert_eq!(pose.is_some(), rms.is_some());
                if let Some(rms) = rms {
                    assert!(*rms <= 2.0, "{}: rms {rms}", link.name);
                }
            }
        }
        for e in compare(&tracking, &truth) {
            let link = tracking.links.iter().find(|l| l.name == e.name).unwrap();
            let mut r = e.rotation_deg.clone();
            let mut t = e.translation_mm.clone();
            eprintln!(
                "  {} ({}): seen {}/{} by {:?}, flips corrected {}, rejected {}; rotation median \
                 {:.3}° p95 {:.3}° max {:.3}°, translation median {:.2} mm p95 {:.2} mm max {:.2} mm; \
                 constellation (id, °, mm) {:?}",
                e.name,
                if e.moving { "moving" } else { "still" },
                link.frames_seen,
                tracking.frames.len(),
                link.seen_by,
                link.flips_corrected,
                link.markers_rejected,
                median(&mut r),
                percentile(&mut r, 0.95),
                r.last().copied().unwrap_or(f64::NAN),
                median(&mut t),
                percentile(&mut t, 0.95),
                t.last().copied().unwrap_or(f64::NAN),
                e.constellation
                    .iter()
                    .map(|(id, a, d)| format!("({id}, {a:.3}, {d:.2})"))
                    .collect::<Vec<_>>()
            );
            if e.rotation_deg.is_empty() {
                continue;
            }
            // A link whose marker pair fits two relative poses (small markers whose planar
            // flips nothing in the take settles: seen still, or sliding without turning) is
            // flagged in the warnings, and only then exempt.
            let flagged = tracking.warnings.iter().any(|w| {
                w.starts_with(&format!("link {:?}: the views of markers", e.name))
                    && w.contains("fit two relative poses")
            });
            if flagged {
                continue;
            }
            if e.moving {
                moving_seen += 1;
            }
            // Measured bounds, not the release goal (0.2°, 2 mm): a link seen through one 5 cm
            // marker in one camera (~27 px) has ~1–3° and up to ~5 cm of depth error per frame.
            assert!(median(&mut r) < 3.5, "{category} {}: rotation", e.name);
            assert!(median(&mut t) < 60.0, "{category} {}: translation", e.name);
            all_rotation.extend(e.rotation_deg);
            all_translation.extend(e.translation_mm);
        }
        let base = &tracking.links[0];
        assert!(base.frames_seen * 2 >= tracking.frames.len(), "base seen");
    }
    eprintln!(
        "all links: rotation median {:.3}° p95 {:.3}°, translation median {:.2} mm p95 {:.2} mm \
         over {} poses",
        median(&mut all_rotation),
        percentile(&mut all_rotation, 0.95),
        median(&mut all_translation),
        percentile(&mut all_translation, 0.95),
        all_rotation.len()
    );
    // With three markers per link (placed for the take's cameras) more marker pairs are flagged
    // as fitting two relative poses, which exempts their links: of these takes' moving links only
    // the microwave door is unflagged in three seconds (the drawer and the dishwasher door are
    // flagged). Other takes are no refuge: washing machine seed 6's detergent drawer is off by
    // ~12° unflagged, a known fault of the constellation (issue 4).
    assert!(moving_seen >= 1, "moving links tracked: {moving_seen}");
    assert!(median(&mut all_rotation) < 1.5);
    assert!(median(&mut all_translation) < 3.0);
}

/// An unused id of the description's dictionary.
/// 4 rounds of corner-inset estimation (stop 20) left up to 0.1 px of the inset on some
/// benchmark takes, and 0.035 px on this one.
#[test]
fn corner_insets_settle_before_their_rounds_run_out() {
    // A microwave filmed by both cameras: its door's views fused across them show the inset.
    let dir = tempfile::tempdir().unwrap();
    let recording = virtual_take(dir.path(), Category::Microwave, 23, 15.0, 3.0);
    let object = description_of(&recording);
    let take = Take::open(&recording).unwrap();
    let tracking = track(&take, &object);
    assert_eq!(tracking.corner_inset_px.len(), 2);
    for (camera, inset) in &tracking.corner_inset_px {
        let left = tracking.corner_inset_left_px[camera];
        eprintln!("{camera}: inset {inset:.3} px, {left:.4} px left");
        assert!(*inset > 0.1 && *inset < 1.5, "{camera}: {inset}");
        assert!(left.abs() <= 0.01, "{camera}: {left} px of the inset left");
    }
}

fn unused_id(object: &ObjectDescription) -> u32 {
    (0..50)
        .find(|id| {
            !object
                .links
                .iter()
                .any(|l| l.markers.iter().any(|m| m.id == *id))
        })
        .unwrap()
}

#[test]
fn unseen_links_stay_unseen_and_the_recording_check_finds_id_mistakes() {
    let dir = tempfile::tempdir().unwrap();
    let recording = virtual_take(dir.path(), Category::Microwave, 11, 10.0, 1.0);
    let object = description_of(&recording);
    let take = Take::open(&recording).unwrap();

    // The description as written: every id known, every id seen.
    let check = check_recording(&take, &object).unwrap();
    assert!(check.unknown_ids.is_empty(), "{check:?}");
    assert_eq!(check.per_link_frames.len(), object.links.len());

    // A link whose marker is not on the object: never seen, never a pose.
    let ghost = unused_id(&object);
    let mut with_ghost = object.clone();
    with_ghost.links.push(pokenet_capture::LinkMarkers {
        name: "ghost".into(),
        markers: vec![MarkerSpec {
            id: ghost,
            side_m: 0.05,
        }],
    });
    let check = check_recording(&take, &with_ghost).unwrap();
    assert!(check.never_seen.contains(&ghost), "{check:?}");
    assert_eq!(check.per_link_frames["ghost"], 0);
    let tracking = track(&take, &with_ghost);
    let g = tracking.links.last().unwrap();
    assert!(g.poses.iter().all(Option::is_none));
    assert_eq!(g.frames_seen, 0);
    assert!(g.link_from_marker.is_empty());
    assert!(
        tracking.warnings.iter().any(|w| w.contains("ghost")),
        "{:?}",
        tracking.warnings
    );

    // Markers left out of the description (the door's) are reported as unknown.
    let mut missing = object.clone();
    let door = missing.links.pop().unwrap();
    let check = check_recording(&take, &missing).unwrap();
    assert!(
        door.markers
            .iter()
            .any(|m| check.unknown_ids.get(&m.id).is_some_and(|n| *n > 0)),
        "{check:?}"
    );
}

#[test]
fn bad_inputs_are_refused_with_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let recording = virtual_take(dir.path(), Category::Microwave, 11, 10.0, 0.5);
    let object = description_of(&recording);
    let take = Take::open(&recording).unwrap();
    let options = TrackOptions::default();

    // Duplicate ids.
    let mut dup = object.clone();
    let id = dup.links[0].markers[0].id;
    dup.links[1].markers[0].id = id;
    let err = track_take(&take, take.rig(), &dup, &options, &|_, _| {}).unwrap_err();
    assert!(
        matches!(err, AnnotateError::DuplicateMarkerId { id: i, .. } if i == id),
        "{err}"
    );
    assert!(check_recording(&take, &dup).is_err());

    // The base never seen: a description whose base markers are none that the take shows.
    let blind_recording = virtual_take(dir.path(), Category::Microwave, 3, 10.0, 0.5);
    let blind_take = Take::open(&blind_recording).unwrap();
    let mut blind = description_of(&blind_recording);
    let missing = unused_id(&blind);
    blind.links[0].markers = vec![MarkerSpec {
        id: missing,
        side_m: blind.links[0].markers[0].side_m,
    }];
    let err = track_take(&blind_take, blind_take.rig(), &blind, &options, &|_, _| {}).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, AnnotateError::BaseNeverSeen { .. }), "{msg}");
    assert!(
        msg.ends_with(&blind_recording.display().to_string()),
        "{msg}"
    );

    // A nominal (uncalibrated) rig.
    let mut nominal = take.rig().clone();
    nominal.id = NOMINAL_RIG_ID.into();
    let err = track_take(&take, &nominal, &object, &options, &|_, _| {}).unwrap_err();
    assert!(matches!(err, AnnotateError::Uncalibrated { .. }), "{err}");

    // A rig calibrated at another image size.
    let mut resized = take.rig().clone();
    let cam = resized
        .cameras
        .iter_mut()
        .find(|c| c.kind == pokenet_geom::StreamKind::Color)
        .unwrap();
    cam.intrinsics = cam.intrinsics.resized(640, 360).unwrap();
    let err = track_take(&take, &resized, &object, &options, &|_, _| {}).unwrap_err();
    assert!(matches!(err, AnnotateError::RigMismatch { .. }), "{err}");
    assert!(err.to_string().contains("640x360"), "{err}");
}

/// Throughput at 30 fps (2 × 1280×720 colour + depth): `cargo test --release -p
/// pokenet-annotate --test tracking -- --ignored --nocapture`.
#[test]
#[ignore = "benchmark"]
fn tracking_throughput_at_30_fps() {
    let dir = tempfile::tempdir().unwrap();
    let recording = virtual_take(dir.path(), Category::DrawerCabinet, 4, 30.0, 4.0);
    let object = description_of(&recording);
    let take = Take::open(&recording).unwrap();
    let start = Instant::now();
    let tracking = track(&take, &object);
    let wall_s = start.elapsed().as_secs_f64();
    eprintln!(
        "{} frame sets in {wall_s:.2} s: {:.1} frame sets/s on {} cores",
        tracking.frames.len(),
        tracking.frames.len() as f64 / wall_s,
        std::thread::available_parallelism().map_or(1, usize::from)
    );
}
