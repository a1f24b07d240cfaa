//! The crop of one clip: a region planned once from the object and the first frame, applied to
//! every frame (see the crate docs, *Crop*).

use serde::{Deserialize, Serialize};

use crate::CropOptions;
use std::collections::HashSet;

use nalgebra::Vector3;

use crate::cloud::{Plane, Voxel, clusters, find_plane, not_isolated, voxel_downsample, voxel_of};

/// The region of a clip, in the clip frame.
#[derive(Debug, Clone)]
pub struct CropRegion {
    /// Points of the object: the joint anchors of the labels, metres.
    pub seeds: Vec<[f32; 3]>,
    /// Centre of the outer ball (the seeds' centroid).
    pub centre: [f32; 3],
    /// Radius of the outer ball: the object's diagonal plus the margin, metres.
    pub radius_m: f64,
    /// The room's planes (support, walls); what is on or behind them is removed.
    pub planes: Vec<Plane>,
    /// Walls the object is set into (a window): what is on or behind them outside the
    /// object's rectangle is removed.
    pub walls_around: Vec<WallAround>,
    /// Object extents, largest first, metres.
    pub extent_m: [f64; 3],
    /// Voxels of the object's clusters in the first frame.
    pub object_voxels: HashSet<Voxel>,
}

/// A wall with the object set into it, and the object's rectangle in it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallAround {
    /// The wall.
    pub plane: Plane,
    /// Centre of the rectangle (the seeds' centroid), clip frame.
    pub centre: Vector3<f64>,
    /// Unit horizontal direction in the wall.
    pub across: Vector3<f64>,
    /// Unit upward direction in the wall.
    pub up: Vector3<f64>,
    /// Half width and half height of the rectangle with the margin, metres.
    pub half_m: [f64; 2],
}

impl WallAround {
    fn removes(&self, p: &[f32; 3], keep_above_m: f64) -> bool {
        let d = self.plane.distance(p);
        if d > keep_above_m.max(self.plane.band_m(p[2])) {
            return false;
        }
        let q = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])) - self.centre;
        q.dot(&self.across).abs() > self.half_m[0] || q.dot(&self.up).abs() > self.half_m[1]
    }
}

fn keeps(
    planes: &[Plane],
    walls: &[WallAround],
    p: &[f32; 3],
    keep_above_m: f64,
    band_cap_m: f64,
) -> bool {
    planes
        .iter()
        .all(|pl| pl.distance(p) > keep_above_m.max(pl.band_m(p[2]).min(band_cap_m)))
        && walls.iter().all(|w| !w.removes(p, keep_above_m))
}

/// Counts of one frame's crop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CropCounts {
    /// Valid depth points in the frame.
    pub in_view: usize,
    /// Inside the outer ball.
    pub in_region: usize,
    /// Left after the room planes.
    pub after_planes: usize,
    /// Left after the isolated outliers.
    pub after_outliers: usize,
    /// Kept: clusters at the object, and clusters near it (the hand).
    pub kept: usize,
}

fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

impl CropRegion {
    /// Plans the region from the seeds, the object's size and the first frame's points: the
    /// outer ball, the room's planes in it, then the first frame's object voxels.
    ///
    /// Planes are found by RANSAC one after the other (up to `max_planes`, each with at
    /// least 5 % of the points). A plane is the room's when the object is on its camera side —
    /// a plane facing up (the support; cameras stand upright, so up is about −y) with no seed
    /// below it, any other (a wall) with every seed at least the margin in front — and it is
    /// the room's kind of plane: wider than the object could be (beyond its two largest sides
    /// plus twice the margin) or with next to nothing seen behind it (under 3 % of the
    /// region's points, where an object's own face has the room behind it). What is on or
    /// behind a room plane is removed, from the search too.
    #[must_use]
    pub fn plan(
        seeds: &[[f32; 3]],
        size_m: [f64; 3],
        first_frame: &[[f32; 3]],
        options: &CropOptions,
    ) -> Self {
        let mut extent_m = size_m;
        extent_m.sort_by(|a, b| b.total_cmp(a));
        let n = seeds.len().max(1) as f32;
        let centre = [0, 1, 2].map(|k| seeds.iter().map(|s| s[k]).sum::<f32>() / n);
        let radius_m = (extent_m[0].powi(2) + extent_m[1].powi(2) + extent_m[2].powi(2)).sqrt()
            + options.margin_m;
        let r2 = (radius_m * radius_m) as f32;
        let inside: Vec<[f32; 3]> = first_frame
            .iter()
            .filter(|p| dist2(p, &centre) < r2)
            .copied()
            .collect();
        let all = voxel_downsample(&inside, 0.01);
        let mut pts = all.clone();
        let mut planes = Vec::new();
        let mut walls_around = Vec::new();
        let band_cap_m = (0.75 * extent_m[2]).max(options.plane_keep_above_m);
        for k in 0..options.max_planes {
            let Some(found) = find_plane(
                &pts,
                options.plane_distance_m,
                options.plane_iterations,
                k as u64 + 1,
                &|_| true,
            ) else {
                break;
            };
            if found.inliers < 200.max(pts.len() / 20) {
                break;
            }
            let wide = found.extent_m[0] > extent_m[0] + 2.0 * options.margin_m
                || found.extent_m[1] > extent_m[1] + 2.0 * options.margin_m;
            let behind = all
                .iter()
                .filter(|p| found.plane.distance(p) < -(options.plane_distance_m + 0.03))
                .count() as f64
                / all.len().max(1) as f64;
            let clearance = seeds
                .iter()
                .map(|s| found.plane.distance(s))
                .fold(f64::INFINITY, f64::min);
            let faces_up = -found.plane.normal.y > std::f64::consts::FRAC_1_SQRT_2;
            let object_in_front = if faces_up {
                clearance > -options.plane_distance_m
            } else {
                clearance > options.margin_m
            };
            let room = object_in_front && (wide || behind < 0.03);
            // A wall the object is set into (seeds within the margin of it): only what lies
            // outside the object's width × height around the seeds is the wall.
            let set_into =
                !faces_up && wide && behind < 0.15 && clearance.abs() <= options.margin_m;
            if room {
                planes.push(found.plane);
                pts.retain(|p| {
                    keeps(
                        &[found.plane],
                        &[],
                        p,
                        options.plane_keep_above_m,
                        band_cap_m,
                    )
                });
            } else if set_into {
                let n = found.plane.normal;
                let up = -Vector3::y();
                let up = (up - n * n.dot(&up)).normalize();
                let c = Vector3::new(
                    f64::from(centre[0]),
                    f64::from(centre[1]),
                    f64::from(centre[2]),
                );
                let wall = WallAround {
                    plane: found.plane,
                    centre: c,
                    across: n.cross(&up),
                    up,
                    half_m: [
                        size_m[0] / 2.0 + options.margin_m,
                        size_m[2] / 2.0 + options.margin_m,
                    ],
                };
                pts.retain(|p| !wall.removes(p, options.plane_keep_above_m));
                walls_around.push(wall);
            } else {
                pts.retain(|p| found.plane.distance(p).abs() >= options.plane_distance_m);
            }
        }
        // The support seen at a grazing angle is too small to come first: where no room plane
        // faces up, one more search among upward planes only (within 30° of up), below every
        // seed and wider than the object.
        let up = |p: &Plane| -p.normal.y > 0.866;
        if !planes.iter().any(up)
            && let Some(found) = find_plane(
                &pts,
                options.plane_distance_m,
                2 * options.plane_iterations,
                99,
                &up,
            )
        {
            let clearance = seeds
                .iter()
                .map(|s| found.plane.distance(s))
                .fold(f64::INFINITY, f64::min);
            if found.inliers >= 200
                && clearance > -options.plane_distance_m
                && found.extent_m[0] > extent_m[0] + 2.0 * options.margin_m
            {
                planes.push(found.plane);
            }
        }
        let mut region = Self {
            seeds: seeds.to_vec(),
            centre,
            radius_m,
            planes,
            walls_around,
            extent_m,
            object_voxels: HashSet::new(),
        };
        let (kept, object, _) = region.select(first_frame, options);
        let inv = (1.0 / options.voxel_m) as f32;
        region.object_voxels = kept
            .iter()
            .zip(&object)
            .filter(|(_, o)| **o)
            .map(|(&i, _)| voxel_of(&first_frame[i], inv))
            .collect();
        region
    }

    /// The widest band a room plane takes away: three quarters of the object's smallest side
    /// (a thin object on its support keeps its top).
    fn band_cap_m(&self, options: &CropOptions) -> f64 {
        (0.75 * self.extent_m[2]).max(options.plane_keep_above_m)
    }

    /// Crops one frame: the indices (into `points`) of the points kept, and the counts.
    #[must_use]
    pub fn crop(&self, points: &[[f32; 3]], options: &CropOptions) -> (Vec<usize>, CropCounts) {
        let (kept, _, counts) = self.select(points, options);
        (kept, counts)
    }

    /// The points kept, whether each is the object's (else the hand's), and the counts.
    fn select(
        &self,
        points: &[[f32; 3]],
        options: &CropOptions,
    ) -> (Vec<usize>, Vec<bool>, CropCounts) {
        let mut counts = CropCounts {
            in_view: points.len(),
            ..CropCounts::default()
        };
        let r2 = (self.radius_m * self.radius_m) as f32;
        let mut idx: Vec<usize> = (0..points.len())
            .filter(|&i| dist2(&points[i], &self.centre) < r2)
            .collect();
        counts.in_region = idx.len();
        let cap = self.band_cap_m(options);
        idx.retain(|&i| {
            keeps(
                &self.planes,
                &self.walls_around,
                &points[i],
                options.plane_keep_above_m,
                cap,
            )
        });
        counts.after_planes = idx.len();
        let sub: Vec<[f32; 3]> = idx.iter().map(|&i| points[i]).collect();
        let keep = not_isolated(&sub, options.voxel_m, options.min_neighbours);
        let (idx, sub): (Vec<usize>, Vec<[f32; 3]>) = idx
            .iter()
            .zip(&sub)
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|((i, p), _)| (*i, *p))
            .unzip();
        counts.after_outliers = idx.len();
        let (of, sizes) = clusters(&sub, options.voxel_m);
        // The object's clusters: at a seed, or on the first frame's object voxels (its
        // static parts stay where they were; moving parts stay attached to them).
        let seed_r2 = (2.0 * options.margin_m).max(2.0 * options.voxel_m).powi(2) as f32;
        let inv = (1.0 / options.voxel_m) as f32;
        let mut overlap = vec![0usize; sizes.len()];
        let mut at_seed = vec![false; sizes.len()];
        for (p, &c) in sub.iter().zip(&of) {
            let c = c as usize;
            if !at_seed[c] && self.seeds.iter().any(|s| dist2(p, s) < seed_r2) {
                at_seed[c] = true;
            }
            if self.object_voxels.contains(&voxel_of(p, inv)) {
                overlap[c] += 1;
            }
        }
        let mut object: Vec<bool> = (0..sizes.len())
            .map(|c| at_seed[c] || overlap[c] * 2 >= sizes[c].min(2 * options.min_cluster_points))
            .collect();
        if !object.iter().any(|&o| o) && !sizes.is_empty() {
            // Nothing at a seed (the parts near the anchors hidden): the cluster nearest to a
            // seed, if it is within the object's largest side.
            let mut best = (f32::INFINITY, 0usize);
            for (p, &c) in sub.iter().zip(&of) {
                if sizes[c as usize] >= options.min_neighbours {
                    let d = self
                        .seeds
                        .iter()
                        .map(|s| dist2(p, s))
                        .fold(f32::INFINITY, f32::min);
                    if d < best.0 {
                        best = (d, c as usize);
                    }
                }
            }
            if f64::from(best.0.sqrt()) < self.extent_m[0] {
                object[best.1] = true;
            }
        }
        // Other clusters of some size near the object (the hand and arm, a part cut off by a
        // gap) stay: their centroid inside the object's clusters' box plus the margin.
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let mut sums = vec![[0f64; 3]; sizes.len()];
        for (p, &c) in sub.iter().zip(&of) {
            for k in 0..3 {
                sums[c as usize][k] += f64::from(p[k]);
                if object[c as usize] {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
        }
        let m = options.margin_m.max(0.5 * self.extent_m[0]) as f32;
        let near: Vec<bool> = (0..sizes.len())
            .map(|c| {
                sizes[c] >= options.min_cluster_points
                    && (0..3).all(|k| {
                        let x = (sums[c][k] / sizes[c] as f64) as f32;
                        x > lo[k] - m && x < hi[k] + m
                    })
            })
            .collect();
        let mut kept = Vec::new();
        let mut is_object = Vec::new();
        for (&i, &c) in idx.iter().zip(&of) {
            let c = c as usize;
            if object[c] || near[c] {
                kept.push(i);
                is_object.push(object[c]);
            }
        }
        counts.kept = kept.len();
        (kept, is_object, counts)
    }
}

/// Seeds from joint anchors (metres, clip frame).
#[must_use]
pub fn seeds_from_anchors(anchors: &[Vector3<f64>]) -> Vec<[f32; 3]> {
    anchors
        .iter()
        .map(|a| [a.x as f32, a.y as f32, a.z as f32])
        .collect()
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// A synthetic room seen from the origin: floor 0.8 m below the camera, a wall at z = 1.95 m,
    /// a 0.5 × 0.4 × 0.3 m box standing on the floor at z ≈ 1.6 m, a hand-sized blob beside it
    /// and a few stray points. Returns the points and what each is (0 room, 1 object, 2 hand,
    /// 3 stray).
    fn scene(seed: u64) -> (Vec<[f32; 3]>, Vec<u8>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p = Vec::new();
        let mut what = Vec::new();
        let noise = |rng: &mut ChaCha8Rng, z: f32| rng.random_range(-1.0..1.0f32) * 0.002 * z * z;
        for _ in 0..30000 {
            let (x, z) = (
                rng.random_range(-1.5..1.5f32),
                rng.random_range(0.8..1.95f32),
            );
            // Floor, not under the box (occluded there).
            if x.abs() < 0.25 && z > 1.4 && z < 1.8 {
                continue;
            }
            p.push([x, 0.8 + noise(&mut rng, z), z]);
            what.push(0);
        }
        for _ in 0..30000 {
            let (x, y) = (
                rng.random_range(-1.5..1.5f32),
                rng.random_range(-1.0..0.8f32),
            );
            if x.abs() < 0.25 && y > 0.5 {
                continue;
            }
            p.push([x, y, 1.95 + noise(&mut rng, 1.95)]);
            what.push(0);
        }
        // The box's front face (z = 1.4) and top (y = 0.5).
        for _ in 0..8000 {
            let (x, y) = (
                rng.random_range(-0.25..0.25f32),
                rng.random_range(0.5..0.8f32),
            );
            p.push([x, y, 1.4 + noise(&mut rng, 1.4)]);
            what.push(1);
        }
        for _ in 0..6000 {
            let (x, z) = (
                rng.random_range(-0.25..0.25f32),
                rng.random_range(1.4..1.8f32),
            );
            p.push([x, 0.5 + noise(&mut rng, z), z]);
            what.push(1);
        }
        // A hand 10 cm in front of the box's right edge, not touching it.
        for _ in 0..1500 {
            p.push([
                0.3 + rng.random_range(-0.04..0.04f32),
                0.6 + rng.random_range(-0.04..0.04f32),
                1.28 + rng.random_range(-0.02..0.02f32),
            ]);
            what.push(2);
        }
        for _ in 0..20 {
            p.push([
                rng.random_range(-0.6..0.6f32),
                rng.random_range(-0.3..0.4f32),
                rng.random_range(0.9..1.3f32),
            ]);
            what.push(3);
        }
        (p, what)
    }

    #[test]
    fn crop_keeps_the_object_and_the_hand_and_drops_the_room_and_strays() {
        let (points, what) = scene(4);
        let options = CropOptions::default();
        // A hinge on the box's left front edge.
        let seeds = [[-0.25f32, 0.65, 1.4]];
        let region = CropRegion::plan(&seeds, [0.5, 0.4, 0.3], &points, &options);
        assert_eq!(
            region.planes.len(),
            2,
            "floor and wall: {:?}",
            region.planes
        );
        let (kept, counts) = region.crop(&points, &options);
        assert_eq!(counts.kept, kept.len());
        let count = |w: u8| kept.iter().filter(|&&i| what[i] == w).count();
        let total = |w: u8| what.iter().filter(|&&x| x == w).count();
        assert_eq!(count(0), 0, "room points kept");
        assert_eq!(count(3), 0, "stray points kept");
        assert!(
            count(1) as f64 > 0.97 * total(1) as f64,
            "{} of {}",
            count(1),
            total(1)
        );
        assert_eq!(count(2), total(2), "the hand near the object stays");
    }
}
