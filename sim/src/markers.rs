//! Sticking ArUco markers on an object the way lab staff do: a few per link, on faces the
//! cameras see, roughly upright, never overlapping, each with a white quiet zone.

use std::collections::HashMap;
use std::sync::Arc;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use pokenet_calibration::ArucoDictionary;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::SimError;
use crate::mesh::{Material, Mesh, Texture};
use crate::object::{ArticulatedObject, MarkerPlacement, StickerFace};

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
            per_base: 3,
            per_link: 2,
            max_tilt_deg: 8.0,
        }
    }
}

/// Offset of a sticker from its surface (paper thickness), so it wins the depth test.
const STICKER_LIFT_M: f64 = 0.0006;

/// Places markers on every link of `object` and assigns distinct ids.
pub fn place_markers(
    object: &mut ArticulatedObject,
    config: &MarkerConfig,
    dictionary: &ArucoDictionary,
    rng: &mut ChaCha8Rng,
) -> Result<(), SimError> {
    let cells = f64::from(dictionary.cells());
    // The sticker is the marker plus one cell of white on every side.
    let sticker_scale = (cells + 2.0) / cells;
    let mut placements: Vec<MarkerPlacement> = Vec::new();
    for (link_index, link) in object.links.iter().enumerate() {
        let wanted = if link_index == 0 {
            config.per_base
        } else {
            config.per_link
        };
        let faces = &link.sticker_faces;
        if faces.is_empty() || wanted == 0 {
            continue;
        }
        // (centre, radius) of the stickers on this link, and how many each face has: staff
        // spread a link's markers over its faces, so some are seen whatever its state.
        let mut placed: Vec<(nalgebra::Point3<f64>, f64)> = Vec::new();
        let mut per_face = vec![0usize; faces.len()];
        let mut attempts = 0;
        // Staff put a link's first marker where the cameras in front of the object see it: on a
        // face looking forward (−y) when the link has one.
        let front = |f: &StickerFace| f.normal().y < -0.7;
        let has_front = faces.iter().any(front);
        while placed.len() < wanted && attempts < 400 {
            attempts += 1;
            let front_only =
                has_front && !faces.iter().zip(&per_face).any(|(f, n)| front(f) && *n > 0);
            let weights: Vec<f64> = faces
                .iter()
                .zip(&per_face)
                .map(|(f, n)| {
                    if front_only && !front(f) {
                        0.0
                    } else {
                        f.weight / (1.0 + 2.0 * *n as f64)
                    }
                })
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
            let side = config.side_m.min(fit * 0.98);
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
            let radius = side * sticker_scale * std::f64::consts::FRAC_1_SQRT_2;
            if placed
                .iter()
                .any(|(c, r)| (c - center).norm() < r + radius + 0.005)
            {
                continue;
            }
            let (s, c) = tilt.sin_cos();
            let x = face.right * c + face.up * s;
            let y = -face.right * s + face.up * c;
            let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, normal]));
            placed.push((center, radius));
            per_face[face_index] += 1;
            placements.push(MarkerPlacement {
                id: 0,
                link: link_index,
                side_m: side,
                link_from_marker: Isometry3::from_parts(
                    Translation3::from(center.coords),
                    UnitQuaternion::from_rotation_matrix(&rotation),
                ),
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
