//! Sticking ArUco markers on an object the way lab staff do: a few per link, on faces the
//! cameras see, roughly upright, never overlapping, each with a white quiet zone.

use std::collections::HashMap;
use std::sync::Arc;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use pokenet_calibration::ArucoDictionary;
use pokenet_geom::CameraIntrinsics;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::SimError;
use crate::mesh::{Material, Mesh, Texture};
use crate::object::{ArticulatedObject, MarkerPlacement, StickerFace};
use crate::scene::HandModel;

/// How markers are stuck on objects.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MarkerConfig {
    /// OpenCV dictionary name.
    pub dictionary: String,
    /// Preferred marker side (black border) in metres; smaller faces get smaller markers.
    pub side_m: f64,
    /// Smallest side staff would print, metres.
    pub min_side_m: f64,
    /// Staff print larger markers for an object the cameras watch from afar: the side that
    /// spans this many pixels in the farther camera at the object's centre, where that is
    /// more than `side_m` (up to `max_side_m`). 0: always `side_m`.
    pub target_side_px: f64,
    /// Largest side staff would print, metres.
    pub max_side_m: f64,
    /// Markers on the base link.
    pub per_base: usize,
    /// Markers on every movable link.
    pub per_link: usize,
    /// Largest in-plane tilt of a sticker from upright, degrees.
    pub max_tilt_deg: f64,
}

impl Default for MarkerConfig {
    fn default() -> Self {
        Self {
            dictionary: "DICT_4X4_50".into(),
            side_m: 0.05,
            min_side_m: 0.025,
            target_side_px: 40.0,
            max_side_m: 0.15,
            per_base: 4,
            per_link: 3,
            max_tilt_deg: 8.0,
        }
    }
}

/// Offset of a sticker from its surface (paper thickness), so it wins the depth test.
const STICKER_LIFT_M: f64 = 0.0006;

/// A camera staff check the markers with: where it is and its lens.
#[derive(Debug, Clone)]
pub struct PlacementCamera {
    /// The camera in the world (`OpenCV` camera frame).
    pub world_from_camera: Isometry3<f64>,
    /// Its lens and image size.
    pub intrinsics: CameraIntrinsics,
}

/// Where a marker is checked from: a camera with its image, or a bare eye point of the fan.
enum View<'a> {
    Camera(&'a PlacementCamera),
    Eye(nalgebra::Point3<f64>),
}

impl View<'_> {
    fn eye(&self) -> nalgebra::Point3<f64> {
        match self {
            View::Camera(c) => c.world_from_camera.translation.vector.into(),
            View::Eye(p) => *p,
        }
    }

    /// Whether a marker of `side_m` at `world_from_marker` lands whole in the image, at least
    /// [`MIN_SIDE_PX`] across (always, for a bare eye point).
    fn frames(&self, world_from_marker: &Isometry3<f64>, side_m: f64) -> bool {
        let View::Camera(c) = self else { return true };
        let camera_from_marker = c.world_from_camera.inverse() * world_from_marker;
        let (w, h) = c.intrinsics.size();
        let corners: Vec<_> = marker_corners(side_m)
            .iter()
            .map(|p| {
                c.intrinsics
                    .project(&(camera_from_marker * nalgebra::Point3::from(*p)))
            })
            .collect();
        let inside = corners.iter().all(|p| {
            p.is_some_and(|p| {
                p.x > 4.0 && p.y > 4.0 && p.x < f64::from(w) - 4.0 && p.y < f64::from(h) - 4.0
            })
        });
        if !inside {
            return false;
        }
        let px: Vec<_> = corners.into_iter().flatten().collect();
        let across = (px[0] - px[2]).norm().min((px[1] - px[3]).norm()) / std::f64::consts::SQRT_2;
        across >= MIN_SIDE_PX
    }
}

/// Smallest side, pixels, at which staff count a marker as well seen in a camera's image.
pub const MIN_SIDE_PX: f64 = 18.0;

/// Places markers on every link of `object` and assigns distinct ids.
///
/// Staff stick markers while they watch the cameras and move the parts: a link's markers go
/// where the cameras see them over the link's whole motion, at least two of them in every state
/// where the faces allow it, so that neighbouring markers are seen together and can be chained
/// into one constellation. Here that is a greedy choice among random candidate spots on the
/// link's sticker faces, each scored by the states of the object it is seen in by `cameras`
/// (facing the camera within [`MAX_VIEW_ANGLE_DEG`], nothing of the object or of `hand` in
/// between, whole in the image and at least [`MIN_SIDE_PX`] across); with no cameras, by a fan
/// of [`placement_views`]. Staff move the parts themselves while they check: with a `hand`, it
/// holds the handle of the joint being swept, so a marker under the grasp or behind the
/// forearm does not count as seen, and smaller markers beside the hand may win over one large
/// marker it covers.
pub fn place_markers(
    object: &mut ArticulatedObject,
    config: &MarkerConfig,
    dictionary: &ArucoDictionary,
    cameras: &[PlacementCamera],
    hand: Option<&HandModel>,
    rng: &mut ChaCha8Rng,
) -> Result<(), SimError> {
    let sticker_scale = sticker_scale(dictionary);
    let views: Vec<View<'_>> = if cameras.is_empty() {
        placement_views(object).into_iter().map(View::Eye).collect()
    } else {
        cameras.iter().map(View::Camera).collect()
    };
    // With real cameras one seeing a spot is all it takes; a fan view stands for a share.
    let full_cover = if cameras.is_empty() {
        VIEWS_FOR_FULL_COVER
    } else {
        1.0
    };
    let side_m = preferred_side(object, config, cameras);
    let mut placements: Vec<MarkerPlacement> = Vec::new();
    for link_index in 0..object.links.len() {
        let wanted = if link_index == 0 {
            config.per_base
        } else {
            config.per_link
        };
        if object.links[link_index].sticker_faces.is_empty() || wanted == 0 {
            continue;
        }
        let candidates = candidate_spots(
            &object.links[link_index].sticker_faces,
            config,
            side_m,
            sticker_scale,
            rng,
        );
        if candidates.is_empty() {
            continue;
        }
        let posed: Vec<PosedObject> = placement_states(object, link_index)
            .iter()
            .map(|(q, held)| PosedObject::new(object, q, hand.zip(*held)))
            .collect();
        // seen[c][k]: how many views see candidate c in state k.
        let seen: Vec<Vec<usize>> = candidates
            .iter()
            .map(|c| {
                posed
                    .iter()
                    .map(|p| {
                        let world_from_marker = p.world_from_link[link_index] * c.link_from_marker;
                        views
                            .iter()
                            .filter(|v| {
                                p.sees(
                                    &world_from_marker,
                                    c.side_m,
                                    c.side_m * sticker_scale,
                                    &v.eye(),
                                ) && v.frames(&world_from_marker, c.side_m)
                            })
                            .count()
                    })
                    .collect()
            })
            .collect();
        for c in choose_spots(&candidates, &seen, wanted, full_cover) {
            let spot = &candidates[c];
            placements.push(MarkerPlacement {
                id: 0,
                link: link_index,
                side_m: spot.side_m,
                link_from_marker: spot.link_from_marker,
            });
        }
    }
    let needed = placements.len() as u32;
    if needed > dictionary.len() {
        return Err(SimError::InvalidConfig(format!(
            "markers.dictionary: {} has {} markers but the object needs {needed}",
            dictionary.name(),
            dictionary.len()
        )));
    }
    let mut ids: Vec<u32> = (0..dictionary.len()).collect();
    ids.shuffle(rng);
    let mut chosen: Vec<u32> = ids[..needed as usize].to_vec();
    chosen.sort_unstable();
    for (p, id) in placements.iter_mut().zip(chosen) {
        p.id = id;
    }
    object.markers = placements;
    Ok(())
}

/// A sticker's side over its marker's: the marker plus one cell of white on every side.
fn sticker_scale(dictionary: &ArucoDictionary) -> f64 {
    let cells = f64::from(dictionary.cells());
    (cells + 2.0) / cells
}

/// The marker side staff print for `object`: [`MarkerConfig::side_m`], or larger where the
/// farther of `cameras` would see it under [`MarkerConfig::target_side_px`] at the object's
/// centre (the middle of its size box, which stands on the base frame's origin), up to
/// [`MarkerConfig::max_side_m`]. Without cameras (the fan of [`placement_views`], 1.5 m
/// away): `side_m`.
fn preferred_side(
    object: &ArticulatedObject,
    config: &MarkerConfig,
    cameras: &[PlacementCamera],
) -> f64 {
    let centre = object.world_from_base * nalgebra::Point3::new(0.0, 0.0, object.size_m[2] / 2.0);
    let needed = cameras
        .iter()
        .map(|c| {
            let distance_m = (c.world_from_camera.inverse() * centre).z.max(0.0);
            config.target_side_px * distance_m / c.intrinsics.fx.min(c.intrinsics.fy)
        })
        .fold(0.0, f64::max);
    config.side_m.max(needed.min(config.max_side_m))
}

/// Largest angle between a marker's normal and the line to a camera at which staff count the
/// marker as seen, degrees (`ArUco` detection degrades fast beyond it).
pub const MAX_VIEW_ANGLE_DEG: f64 = 65.0;

/// Candidate spots drawn per link.
const CANDIDATES_PER_LINK: usize = 72;

/// The smaller print staff keep beside the preferred one, as a share of its side.
const SMALL_PRINT: f64 = 0.6;

/// Joint states sampled over a movable link's range when scoring spots.
const STATES_PER_JOINT: usize = 13;

/// Fan views that must see a spot in a state for it to count as fully covered there.
const VIEWS_FOR_FULL_COVER: f64 = 4.0;

/// Markers per state the choice aims for (a pair seen together chains the constellation).
const COVER_TARGET: f64 = 2.0;

/// One place a marker could go on a link.
#[derive(Debug, Clone)]
struct Spot {
    link_from_marker: Isometry3<f64>,
    side_m: f64,
    /// Centre of the sticker, link frame.
    center: nalgebra::Point3<f64>,
    /// Radius of the sticker's circumcircle, metres.
    radius_m: f64,
}

/// Eye points of the cameras staff check the markers with: a fan in front of the object
/// (azimuth −70° … 70° from the object's front, −y), 1.5 m away, at eye heights 0.9 m and
/// 1.6 m, the span [`crate::RigConfig`]'s defaults place the two cameras in.
#[must_use]
pub fn placement_views(object: &ArticulatedObject) -> Vec<nalgebra::Point3<f64>> {
    let center = object.world_from_base * nalgebra::Point3::new(0.0, 0.0, object.size_m[2] / 2.0);
    let mut views = Vec::new();
    for az_deg in [-70.0f64, -50.0, -30.0, -10.0, 10.0, 30.0, 50.0, 70.0] {
        let dir = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), az_deg.to_radians())
            * -Vector3::y();
        for height_m in [0.9, 1.6] {
            views.push(nalgebra::Point3::new(
                center.x + 1.5 * dir.x,
                center.y + 1.5 * dir.y,
                height_m,
            ));
        }
    }
    views
}

/// The object states a link's spots are scored in, each with the joint whose handle the
/// demonstrator holds: for a movable link, its joint swept over its range with the joints it
/// requires open (a seat lifts with the lid up) and the others closed, the hand on its handle,
/// and where it rides on another movable link, the same sweep again with the joints above it
/// open too (a fridge's door-in-door is operated with the door shut or open); for the base,
/// all closed with the hand away and each joint open alone with the hand on it (an open door
/// hides what is behind it).
fn placement_states(object: &ArticulatedObject, link: usize) -> Vec<(Vec<f64>, Option<usize>)> {
    let closed = vec![0.0; object.joints.len()];
    if link == 0 {
        let mut states = vec![(closed.clone(), None)];
        for (j, joint) in object.joints.iter().enumerate() {
            let mut q = closed.clone();
            q[j] = joint.upper;
            states.push((q, Some(j)));
        }
        return states;
    }
    let Some(own) = object.joints.iter().position(|j| j.child == link) else {
        return vec![(closed, None)];
    };
    let open = |q: &mut [f64], joint: usize| q[joint] = object.joints[joint].upper;
    // Requirements chain (at most once round every joint, should a description loop).
    let mut required_open = closed;
    let mut required = object.joints[own].requires;
    for _ in 0..object.joints.len() {
        let Some(r) = required else { break };
        open(&mut required_open, r.joint);
        required = object.joints[r.joint].requires;
    }
    let mut starts = vec![required_open.clone()];
    let mut above_open = required_open;
    let mut parent = object.joints[own].parent;
    while parent != 0 {
        let Some(j) = object.joints.iter().position(|j| j.child == parent) else {
            break;
        };
        open(&mut above_open, j);
        parent = object.joints[j].parent;
    }
    if above_open != starts[0] {
        starts.push(above_open);
    }
    let joint = &object.joints[own];
    starts
        .iter()
        .flat_map(|start| {
            (0..STATES_PER_JOINT).map(move |k| {
                let mut q = start.clone();
                q[own] = joint.lower
                    + (joint.upper - joint.lower) * k as f64 / (STATES_PER_JOINT - 1) as f64;
                (q, Some(own))
            })
        })
        .collect()
}

/// Random spots on a link's sticker faces, spread over the faces by their weights.
fn candidate_spots(
    faces: &[StickerFace],
    config: &MarkerConfig,
    side_m: f64,
    sticker_scale: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<Spot> {
    let mut spots = Vec::new();
    let mut per_face = vec![0usize; faces.len()];
    let mut attempts = 0;
    while spots.len() < CANDIDATES_PER_LINK && attempts < 8 * CANDIDATES_PER_LINK {
        attempts += 1;
        // Every third spot takes a smaller print, for a face a hand or a handle partly covers.
        let print_m = if spots.len() % 3 == 2 {
            side_m * SMALL_PRINT
        } else {
            side_m
        };
        let weights: Vec<f64> = faces
            .iter()
            .zip(&per_face)
            .map(|(f, n)| f.weight / (1.0 + *n as f64))
            .collect();
        let mut pick = rng.random_range(0.0..weights.iter().sum::<f64>());
        let face_index = weights
            .iter()
            .position(|w| {
                pick -= w;
                pick <= 0.0
            })
            .unwrap_or(faces.len() - 1);
        let face = &faces[face_index];
        let tilt = rng
            .random_range(-config.max_tilt_deg..=config.max_tilt_deg)
            .to_radians();
        // A square rotated by `tilt` needs this much more room.
        let grow = tilt.cos().abs() + tilt.sin().abs();
        let fit = 2.0 * face.half_right.min(face.half_up) / (sticker_scale * grow);
        let side = print_m.min(fit * 0.98);
        if side < config.min_side_m {
            continue;
        }
        let half = side * sticker_scale * grow / 2.0;
        let slack_r = face.half_right - half;
        let slack_u = face.half_up - half;
        let du = if slack_r > 0.0 {
            rng.random_range(-slack_r..=slack_r)
        } else {
            0.0
        };
        let dv = if slack_u > 0.0 {
            rng.random_range(-slack_u..=slack_u)
        } else {
            0.0
        };
        let normal = face.normal();
        let center = face.center + face.right * du + face.up * dv + normal * STICKER_LIFT_M;
        let (s, c) = tilt.sin_cos();
        let x = face.right * c + face.up * s;
        let y = -face.right * s + face.up * c;
        let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, normal]));
        per_face[face_index] += 1;
        spots.push(Spot {
            link_from_marker: Isometry3::from_parts(
                Translation3::from(center.coords),
                UnitQuaternion::from_rotation_matrix(&rotation),
            ),
            side_m: side,
            center,
            radius_m: side * sticker_scale * std::f64::consts::FRAC_1_SQRT_2,
        });
    }
    spots
}

/// Greedy choice of up to `wanted` non-overlapping spots: each pick adds the most cover, where
/// a state's cover is the sum over the chosen spots of the views seeing them (capped at
/// `full_cover` views each), counted up to [`COVER_TARGET`] markers; a marker counts by its
/// side relative to the largest candidate's (a larger marker's pose is the sharper). Staff
/// stick all the markers a link gets even where the cameras see no better spot (the annotator
/// then reports the ones never seen).
fn choose_spots(spots: &[Spot], seen: &[Vec<usize>], wanted: usize, full_cover: f64) -> Vec<usize> {
    let states = seen.first().map_or(0, Vec::len);
    let largest = spots.iter().map(|s| s.side_m).fold(0.0, f64::max);
    let weight =
        |c: usize, k: usize| (seen[c][k] as f64 / full_cover).min(1.0) * spots[c].side_m / largest;
    let mut cover = vec![0.0f64; states];
    let mut chain = vec![0.0f64; states];
    let mut chosen: Vec<usize> = Vec::new();
    while chosen.len() < wanted {
        let mut best: Option<(f64, usize)> = None;
        for c in 0..spots.len() {
            if chosen.iter().any(|&o| {
                (spots[o].center - spots[c].center).norm()
                    < spots[o].radius_m + spots[c].radius_m + 0.005
            }) {
                continue;
            }
            // Cover gained up to the target, then (a little) beyond it, then views in all; and
            // the chain: a marker seen in two neighbouring states ties the markers seen in
            // either together.
            let gain: f64 = (0..states)
                .map(|k| {
                    let w = weight(c, k);
                    let to_target = (cover[k] + w).min(COVER_TARGET) - cover[k].min(COVER_TARGET);
                    to_target + 0.05 * w + 0.001 * seen[c][k] as f64
                })
                .sum::<f64>()
                + (1..states)
                    .map(|k| {
                        let w = weight(c, k - 1).min(weight(c, k));
                        (chain[k] + w).min(1.0) - chain[k].min(1.0)
                    })
                    .sum::<f64>();
            if best.is_none_or(|(g, _)| gain > g) {
                best = Some((gain, c));
            }
        }
        let Some((_, c)) = best else { break };
        for (k, cover_k) in cover.iter_mut().enumerate() {
            *cover_k += weight(c, k);
        }
        for (k, chain_k) in chain.iter_mut().enumerate().skip(1) {
            *chain_k += weight(c, k - 1).min(weight(c, k));
        }
        chosen.push(c);
    }
    chosen
}

/// A box as its (min, max) corners, world frame.
type Bounds = [Vector3<f64>; 2];

/// A triangle's corners, world frame.
type Triangle = [Vector3<f64>; 3];

/// The object's triangles in the world at one state, for line-of-sight tests.
struct PosedObject {
    world_from_link: Vec<Isometry3<f64>>,
    /// Per mesh: its world bounds and triangles.
    meshes: Vec<(Bounds, Vec<Triangle>)>,
}

impl PosedObject {
    /// The object at `q`, with the hand (when given) holding the handle of the given joint.
    fn new(object: &ArticulatedObject, q: &[f64], hand: Option<(&HandModel, usize)>) -> Self {
        let world_from_link = object.link_poses(q);
        let world_from_hand =
            hand.map(|(hand, joint)| hand.holding(object, &world_from_link, joint));
        let object_meshes = object
            .links
            .iter()
            .zip(&world_from_link)
            .flat_map(|(link, pose)| link.meshes.iter().map(move |m| (m, *pose)));
        let hand_meshes = hand
            .zip(world_from_hand)
            .into_iter()
            .flat_map(|((hand, _), pose)| hand.meshes.iter().map(move |m| (m, pose)));
        let mut meshes = Vec::new();
        for (mesh, pose) in object_meshes.chain(hand_meshes) {
            let points: Vec<Vector3<f64>> = mesh
                .positions
                .iter()
                .map(|p| (pose * p.cast::<f64>()).coords)
                .collect();
            let Some(first) = points.first() else {
                continue;
            };
            let (lo, hi) = points
                .iter()
                .fold((*first, *first), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
            let triangles = mesh
                .triangles
                .iter()
                .map(|t| t.map(|i| points[i as usize]))
                .collect();
            meshes.push(([lo, hi], triangles));
        }
        Self {
            world_from_link,
            meshes,
        }
    }

    /// Whether a marker of `side_m` at `world_from_marker` faces `eye` within
    /// [`MAX_VIEW_ANGLE_DEG`] with nothing of the object (or the hand) on the lines to `eye`
    /// from its centre, its four corners and the white margin of its sticker around each corner
    /// (`sticker_side_m` across): a handle beside it may hide a corner from an oblique view,
    /// and a handle or fingers over the margin by a corner pull the detector's corner off (a
    /// drawer handle seen over one corner's margin: 2.2 px).
    fn sees(
        &self,
        world_from_marker: &Isometry3<f64>,
        side_m: f64,
        sticker_side_m: f64,
        eye: &nalgebra::Point3<f64>,
    ) -> bool {
        let normal = world_from_marker.rotation * Vector3::z();
        let centre = world_from_marker.translation.vector + normal * 0.002;
        let to_eye = eye.coords - centre;
        if normal.dot(&to_eye) < to_eye.norm() * MAX_VIEW_ANGLE_DEG.to_radians().cos() {
            return false;
        }
        let lifted = |c: Vector3<f64>| {
            (world_from_marker * nalgebra::Point3::from(c)).coords + normal * 0.002
        };
        // Each corner and the white margin around it, where the detector refines the corner:
        // half a margin and a whole one out along either edge and diagonally.
        let margin = (sticker_side_m - side_m) / 2.0;
        let around_corners = marker_corners(side_m).into_iter().flat_map(|c| {
            let out = Vector3::new(c.x.signum(), c.y.signum(), 0.0) * margin;
            let margin_points = [0.5, 1.0].into_iter().flat_map(move |m| {
                [out.x * Vector3::x(), out.y * Vector3::y(), out].map(|d| c + d * m)
            });
            std::iter::once(c).chain(margin_points)
        });
        std::iter::once(centre)
            .chain(around_corners.map(lifted))
            .all(|from| {
                let to_eye = eye.coords - from;
                !self.meshes.iter().any(|(bounds, triangles)| {
                    segment_meets_box(&from, &to_eye, bounds)
                        && triangles
                            .iter()
                            .any(|t| segment_meets_triangle(&from, &to_eye, t))
                })
            })
    }
}

/// Whether the segment `from + s·dir`, s in [0, 1], meets the box `[lo, hi]` (slab test).
fn segment_meets_box(
    from: &Vector3<f64>,
    dir: &Vector3<f64>,
    [lo, hi]: &[Vector3<f64>; 2],
) -> bool {
    let (mut s0, mut s1) = (0.0f64, 1.0f64);
    for k in 0..3 {
        if dir[k].abs() < 1e-12 {
            if from[k] < lo[k] || from[k] > hi[k] {
                return false;
            }
            continue;
        }
        let a = (lo[k] - from[k]) / dir[k];
        let b = (hi[k] - from[k]) / dir[k];
        s0 = s0.max(a.min(b));
        s1 = s1.min(a.max(b));
        if s0 > s1 {
            return false;
        }
    }
    true
}

/// Whether the segment `from + s·dir`, s in (0, 1), crosses the triangle (Möller–Trumbore).
fn segment_meets_triangle(from: &Vector3<f64>, dir: &Vector3<f64>, t: &[Vector3<f64>; 3]) -> bool {
    let e1 = t[1] - t[0];
    let e2 = t[2] - t[0];
    let p = dir.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-14 {
        return false;
    }
    let inv = 1.0 / det;
    let r = from - t[0];
    let u = r.dot(&p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return false;
    }
    let qv = r.cross(&e1);
    let v = dir.dot(&qv) * inv;
    if v < 0.0 || u + v > 1.0 {
        return false;
    }
    let s = e2.dot(&qv) * inv;
    s > 1e-9 && s < 1.0
}

/// How well one link's markers are seen over its sampled placement states.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkCoverage {
    /// The link's name.
    pub name: String,
    /// Share of the states with at least one of its markers in view.
    pub seen_one: f64,
    /// Share of the states with at least two of its markers in view.
    pub seen_two: f64,
    /// Share of neighbouring state pairs with one marker in view in both (what chains the
    /// link's markers into one constellation).
    pub chained: f64,
}

/// For each link (in link order, base first), how well `cameras` see its markers over its
/// sampled placement states (the fan of [`placement_views`] when there are no cameras), with
/// `hand` on the handle of the joint being swept.
#[must_use]
pub fn link_coverage(
    object: &ArticulatedObject,
    dictionary: &ArucoDictionary,
    cameras: &[PlacementCamera],
    hand: Option<&HandModel>,
) -> Vec<LinkCoverage> {
    let sticker_scale = sticker_scale(dictionary);
    let views: Vec<View<'_>> = if cameras.is_empty() {
        placement_views(object).into_iter().map(View::Eye).collect()
    } else {
        cameras.iter().map(View::Camera).collect()
    };
    (0..object.links.len())
        .map(|link| {
            let states = placement_states(object, link);
            // in_view[k]: the ids of the link's markers seen in state k.
            let in_view: Vec<Vec<u32>> = states
                .iter()
                .map(|(q, held)| {
                    let posed = PosedObject::new(object, q, hand.zip(*held));
                    object
                        .markers
                        .iter()
                        .filter(|m| m.link == link)
                        .filter(|m| {
                            let pose = posed.world_from_link[link] * m.link_from_marker;
                            views.iter().any(|v| {
                                posed.sees(&pose, m.side_m, m.side_m * sticker_scale, &v.eye())
                                    && v.frames(&pose, m.side_m)
                            })
                        })
                        .map(|m| m.id)
                        .collect()
                })
                .collect();
            let n = in_view.len().max(1) as f64;
            let pairs = in_view.len().saturating_sub(1).max(1) as f64;
            LinkCoverage {
                name: object.links[link].name.clone(),
                seen_one: in_view.iter().filter(|v| !v.is_empty()).count() as f64 / n,
                seen_two: in_view.iter().filter(|v| v.len() >= 2).count() as f64 / n,
                chained: in_view
                    .windows(2)
                    .filter(|w| w[0].iter().any(|id| w[1].contains(id)))
                    .count() as f64
                    / pairs,
            }
        })
        .collect()
}

/// The sticker meshes of every marker (marker frame), keyed by marker id.
pub fn sticker_meshes(
    object: &ArticulatedObject,
    dictionary: &ArucoDictionary,
) -> Result<HashMap<u32, Arc<Mesh>>, SimError> {
    let cells = dictionary.cells();
    let mut out = HashMap::new();
    for m in &object.markers {
        let pattern: Arc<[bool]> = dictionary
            .pattern(m.id)
            .map_err(|e| SimError::InvalidConfig(e.to_string()))?
            .into();
        let half = m.side_m / 2.0 * (f64::from(cells) + 2.0) / f64::from(cells);
        let material = Material {
            albedo: [1.0, 1.0, 1.0],
            texture: Some(Texture::Marker {
                pattern,
                cells,
                side_m: m.side_m as f32,
            }),
        };
        out.insert(
            m.id,
            Arc::new(Mesh::rectangle(-half, half, -half, half, true, material)),
        );
    }
    Ok(out)
}

/// The four corners of a marker's black border in its own frame, in OpenCV's detection order
/// (top-left, top-right, bottom-right, bottom-left).
#[must_use]
pub fn marker_corners(side_m: f64) -> [Vector3<f64>; 4] {
    let h = side_m / 2.0;
    [
        Vector3::new(-h, h, 0.0),
        Vector3::new(h, h, 0.0),
        Vector3::new(h, -h, 0.0),
        Vector3::new(-h, -h, 0.0),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::object::Category;

    /// Doors on vertical hinges and drawers are seen in every sampled state; lids, flaps and a
    /// rack hidden inside until it slides out are seen in most (their faces turn edge-on or
    /// away in between, and nothing in the virtual lab sticks out from them to carry a marker).
    #[test]
    fn every_movable_links_markers_stay_in_view_over_its_motion() {
        let mut short = Vec::new();
        let dictionary = ArucoDictionary::from_name(&MarkerConfig::default().dictionary).unwrap();
        for category in Category::ALL {
            for seed in 0..4 {
                let object =
                    crate::take::build_object(category, seed, &MarkerConfig::default()).unwrap();
                for (link, c) in link_coverage(&object, &dictionary, &[], None)
                    .into_iter()
                    .enumerate()
                    .skip(1)
                {
                    let (name, one, two) = (c.name, c.seen_one, c.seen_two);
                    let joint = object.joints.iter().find(|j| j.child == link).unwrap();
                    let always = match joint.kind {
                        crate::object::JointKind::Prismatic => joint.requires.is_none(),
                        crate::object::JointKind::Revolute => joint.axis.z.abs() > 0.9,
                    };
                    let need = if always { 1.0 } else { 7.0 / 13.0 - 1e-9 };
                    if one < need {
                        short.push(format!("{category}-{seed} {name}: {one:.2} (≥2: {two:.2})"));
                    }
                }
            }
        }
        assert!(short.is_empty(), "links out of view too often: {short:?}");
    }

    /// Staff check their markers while they pull the part: a marker under the fingers on the
    /// handle is not seen, though nothing of the object hides it.
    #[test]
    fn the_hand_that_pulls_a_drawer_hides_a_marker_under_its_fingers() {
        use rand::SeedableRng;
        let object =
            crate::take::build_object(Category::WashingMachine, 28, &MarkerConfig::default())
                .unwrap();
        let joint = object
            .joints
            .iter()
            .position(|j| j.name == "detergent_slide")
            .unwrap();
        let hand = HandModel::random(&object, &mut ChaCha8Rng::seed_from_u64(7));
        let q = vec![0.0; object.joints.len()];
        let j = &object.joints[joint];
        let world_from_child = object.link_poses(&q)[j.child];
        // A 2 cm marker on the drawer's front at the grasp point, facing the room (−y).
        let facing_room = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
            Vector3::x(),
            Vector3::z(),
            -Vector3::y(),
        ]));
        let world_from_marker = world_from_child
            * Isometry3::from_parts(
                Translation3::from(j.handle.coords - Vector3::y() * STICKER_LIFT_M),
                UnitQuaternion::from_rotation_matrix(&facing_room),
            );
        let eye = world_from_child * nalgebra::Point3::new(0.0, -1.5, 1.1);
        let bare = PosedObject::new(&object, &q, None);
        let held = PosedObject::new(&object, &q, Some((&hand, joint)));
        assert!(
            bare.sees(&world_from_marker, 0.02, 0.027, &eye),
            "nothing of the object hides it"
        );
        assert!(
            !held.sees(&world_from_marker, 0.02, 0.027, &eye),
            "the fingers hide it"
        );
    }

    /// A toilet seat lifts only with the lid up: its spots are scored with the lid held open,
    /// the hand on the seat.
    #[test]
    fn a_seat_is_checked_with_the_lid_it_needs_held_open() {
        let object =
            crate::take::build_object(Category::Toilet, 3, &MarkerConfig::default()).unwrap();
        let seat = object.links.iter().position(|l| l.name == "seat").unwrap();
        let seat_joint = object.joints.iter().position(|j| j.child == seat).unwrap();
        let lid_joint = object
            .joints
            .iter()
            .position(|j| j.name == "lid_hinge")
            .unwrap();
        let states = placement_states(&object, seat);
        assert_eq!(states.len(), STATES_PER_JOINT);
        for (q, held) in &states {
            assert!((q[lid_joint] - object.joints[lid_joint].upper).abs() < 1e-12);
            assert_eq!(*held, Some(seat_joint));
        }
        // The base's states: all closed with the hand away, then each joint open alone.
        let base = placement_states(&object, 0);
        assert_eq!(base[0].1, None);
        assert_eq!(base.len(), object.joints.len() + 1);
    }

    /// A 920 px lens: a 5 cm marker spans 40 px at 1.15 m, so staff print larger ones for an
    /// object watched from further away, up to the largest print.
    #[test]
    fn markers_grow_for_an_object_watched_from_afar_up_to_the_largest_print() {
        let config = MarkerConfig::default();
        let object =
            crate::take::build_object(Category::Fridge, 13, &MarkerConfig::default()).unwrap();
        let centre =
            object.world_from_base * nalgebra::Point3::new(0.0, 0.0, object.size_m[2] / 2.0);
        let intrinsics = CameraIntrinsics::new(
            1280,
            720,
            920.0,
            920.0,
            640.0,
            360.0,
            pokenet_geom::BrownConrady::default(),
        )
        .unwrap();
        let camera_at = |distance_m: f64| PlacementCamera {
            world_from_camera: crate::look_at(
                &(centre + Vector3::new(0.3, -distance_m, 0.2).normalize() * distance_m),
                &centre,
                0.0,
            ),
            intrinsics,
        };
        let side = |distances: &[f64]| {
            let cameras: Vec<PlacementCamera> = distances.iter().map(|&d| camera_at(d)).collect();
            preferred_side(&object, &config, &cameras)
        };
        let near = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(
            near(side(&[]), 0.05),
            "no cameras: the fan of views 1.5 m away"
        );
        assert!(near(side(&[0.8, 1.0]), 0.05), "near: the preferred side");
        // The farther camera decides: 40 px at 2.6 m.
        let far = side(&[1.0, 2.6]);
        assert!(near(far, 40.0 * 2.6 / 920.0), "{far}");
        assert!(near(side(&[10.0]), 0.15), "capped at the largest print");
        let fixed = MarkerConfig {
            target_side_px: 0.0,
            ..MarkerConfig::default()
        };
        assert!(near(
            preferred_side(&object, &fixed, &[camera_at(2.6)]),
            0.05
        ));
    }
}
