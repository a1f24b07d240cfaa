//! The crop of one clip: a region planned once from the object and the first frame, applied to
//! every frame (see the crate docs, *Crop*).

use serde::{Deserialize, Serialize};

use crate::CropOptions;
use std::collections::{HashMap, HashSet};

use nalgebra::Vector3;

use crate::cloud::{
    FoundPlane, Plane, Voxel, clusters, find_plane, find_plane_seen_through, not_isolated,
    voxel_downsample, voxel_of,
};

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
    /// Centre of the rectangle (the centre of the object's opening in the wall), clip frame.
    pub centre: Vector3<f64>,
    /// Unit horizontal direction in the wall.
    pub across: Vector3<f64>,
    /// Unit upward direction in the wall.
    pub up: Vector3<f64>,
    /// Half width and half height of the rectangle, metres.
    pub half_m: [f64; 2],
}

impl WallAround {
    /// The object's opening in `plane` (see [`opening_in`]): upright, with `up` (the room's up,
    /// from its support, else the camera's −y) made perpendicular to the wall. Up must be the
    /// room's: the camera's −y of a pitched camera, seen through a wall at a slant, leans in the
    /// wall (by the pitch times the sine of the angle off-axis), and so would the rectangle,
    /// taking wall in at two corners and leaving the window's at the other two. Searched within
    /// the object's size (width, height above the floor) and the margin of the seeds' `centre`
    /// (the seeds lie on the object), in the first frame's points of the region (`inside`).
    fn find(
        plane: &Plane,
        up: &Vector3<f64>,
        inside: &[[f32; 3]],
        centre: &[f32; 3],
        size_m: [f64; 3],
        options: &CropOptions,
    ) -> Option<Self> {
        let n = plane.normal;
        let up = (up - n * n.dot(up)).try_normalize(1e-9)?;
        let across = n.cross(&up);
        opening_in(
            plane,
            inside,
            &v3(centre),
            [&across, &up],
            [size_m[0] + options.margin_m, size_m[2] + options.margin_m],
            options.surface_cell_m,
            options.plane_keep_above_m,
        )
        .map(|(centre, half_m)| Self {
            plane: *plane,
            centre,
            across,
            up,
            half_m,
        })
    }

    /// Whether a point projects into the rectangle.
    fn contains(&self, p: &[f32; 3]) -> bool {
        let q = v3(p) - self.centre;
        q.dot(&self.across).abs() <= self.half_m[0] && q.dot(&self.up).abs() <= self.half_m[1]
    }

    fn removes(&self, p: &[f32; 3], keep_above_m: f64) -> bool {
        let d = self.plane.distance(p);
        if d > keep_above_m.max(self.plane.band_m(p[2])) {
            return false;
        }
        !self.contains(p)
    }
}

/// The room's up from its support: the normal of the upward plane (within 45° of the camera's
/// −y) nearest below `centre` (the one the object stands on; the floor under a window). `None`
/// where there is none.
fn support_up(planes: &[Plane], centre: &[f32; 3]) -> Option<Vector3<f64>> {
    planes
        .iter()
        .filter(|p| -p.normal.y > std::f64::consts::FRAC_1_SQRT_2)
        .min_by(|a, b| {
            let key = |p: &Plane| {
                let d = p.distance(centre);
                if d >= 0.0 { d } else { f64::INFINITY }
            };
            key(a).total_cmp(&key(b))
        })
        .map(|p| p.normal)
}

fn v3(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

/// A square cell of a plane, in two directions of the plane.
type Cell = (i32, i32);

/// Two unit directions spanning the plane of `normal`.
fn plane_basis(normal: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if normal.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = normal.cross(&helper).normalize();
    (u, normal.cross(&u))
}

fn cell_of(q: &Vector3<f64>, u: &Vector3<f64>, v: &Vector3<f64>, inv: f64) -> Cell {
    (
        (q.dot(u) * inv).floor() as i32,
        (q.dot(v) * inv).floor() as i32,
    )
}

/// The points of one cell of a plane near it: their count and summed distance and depth.
#[derive(Debug, Clone, Copy, Default)]
struct CellStat {
    n: u32,
    sum_d: f64,
    sum_z: f64,
}

impl CellStat {
    fn add(&mut self, d: f64, z: f32) {
        self.n += 1;
        self.sum_d += d;
        self.sum_z += f64::from(z);
    }

    /// The mean distance of the cell's points from the plane where it stands clearly off it:
    /// at least three points and a mean beyond three standard errors and half the depth noise
    /// σ at the cell's depth (the plane's own cells average to about zero).
    fn off_plane(&self, plane: &Plane) -> Option<f64> {
        if self.n < 3 {
            return None;
        }
        let n = f64::from(self.n);
        let z = self.sum_z / n;
        let mean = self.sum_d / n;
        let sigma = noise_at(plane, z);
        (mean.abs() > (3.0 * sigma / n.sqrt()).max(0.5 * sigma)).then_some(mean)
    }
}

/// The depth noise σ of a plane's points at depth `z`, at least a millimetre.
fn noise_at(plane: &Plane, z_m: f64) -> f64 {
    (plane.noise_per_m2 * z_m * z_m).max(0.001)
}

/// The cells of a room plane where something stands on it in this frame (their points' mean
/// distance is clearly above the plane): a thin object lying on its support, the foot of an
/// object standing on it. There the plane's band shrinks to half the depth noise, so what is
/// on the plane stays, while the plane's own cells (mean zero) keep the full band.
fn raised_cells(
    plane: &Plane,
    points: &[[f32; 3]],
    idx: &[usize],
    cell_m: f64,
    keep_above_m: f64,
    band_cap_m: f64,
) -> HashSet<Cell> {
    let (u, v) = plane_basis(&plane.normal);
    let inv = 1.0 / cell_m;
    let mut cells: HashMap<Cell, CellStat> = HashMap::new();
    for &i in idx {
        let p = &points[i];
        let d = plane.distance(p);
        let band = keep_above_m.max(plane.band_m(p[2]).min(band_cap_m));
        if d > -band && d <= 3.0 * band {
            cells
                .entry(cell_of(&v3(p), &u, &v, inv))
                .or_default()
                .add(d, p[2]);
        }
    }
    cells
        .into_iter()
        .filter(|(_, s)| s.off_plane(plane).is_some_and(|m| m > 0.0))
        .map(|(c, _)| c)
        .collect()
}

/// The object's opening in a wall it may be set into, from the first frame: within `half_m`
/// of `centre` (along the wall's `across` and `up`), the cells whose points stand clearly off
/// the wall (a frame proud of it, glass and sashes behind it); the largest 8-connected group
/// of them, which must be partly behind the wall (a recess: the wall has a hole there, where
/// an object standing in front of a solid wall has nothing behind it). Returns the centre and
/// the half sizes of the group's rectangle.
fn opening_in(
    plane: &Plane,
    points: &[[f32; 3]],
    centre: &Vector3<f64>,
    axes: [&Vector3<f64>; 2],
    half_m: [f64; 2],
    cell_m: f64,
    keep_above_m: f64,
) -> Option<(Vector3<f64>, [f64; 2])> {
    let [across, up] = axes;
    let inv = 1.0 / cell_m;
    let mut cells: HashMap<Cell, CellStat> = HashMap::new();
    let mut samples = Vec::new();
    for p in points {
        let d = plane.distance(p);
        let band = keep_above_m.max(plane.band_m(p[2]));
        if !(-0.5..=3.0 * band).contains(&d) {
            continue;
        }
        let q = v3(p) - centre;
        let (a, b) = (q.dot(across), q.dot(up));
        if a.abs() > half_m[0] || b.abs() > half_m[1] {
            continue;
        }
        cells
            .entry(((a * inv).floor() as i32, (b * inv).floor() as i32))
            .or_default()
            .add(d, p[2]);
        samples.push([a, b, d, f64::from(p[2])]);
    }
    let off: HashMap<Cell, (f64, u32)> = cells
        .iter()
        .filter_map(|(c, s)| s.off_plane(plane).map(|m| (*c, (m, s.n))))
        .collect();
    // The largest group by points (cells visited in a fixed order: deterministic).
    let mut keys: Vec<Cell> = off.keys().copied().collect();
    keys.sort_unstable();
    let mut seen: HashSet<Cell> = HashSet::new();
    let mut best: Option<(u64, Vec<Cell>)> = None;
    for start in keys {
        if !seen.insert(start) {
            continue;
        }
        let mut group = vec![start];
        let mut k = 0;
        while k < group.len() {
            let (x, y) = group[k];
            k += 1;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    let c = (x + dx, y + dy);
                    if off.contains_key(&c) && seen.insert(c) {
                        group.push(c);
                    }
                }
            }
        }
        let points_in: u64 = group.iter().map(|c| u64::from(off[c].1)).sum();
        if best.as_ref().is_none_or(|(n, _)| points_in > *n) {
            best = Some((points_in, group));
        }
    }
    let (_, group) = best?;
    let behind = group.iter().filter(|c| off[*c].0 < 0.0).count();
    if group.len() < 4 || behind * 10 < group.len() {
        return None;
    }
    let range = |f: fn(&Cell) -> i32| {
        let lo = group.iter().map(f).min().unwrap_or(0);
        let hi = group.iter().map(f).max().unwrap_or(0) + 1;
        (f64::from(lo) * cell_m, f64::from(hi) * cell_m)
    };
    let (a0, a1) = range(|c| c.0);
    let (b0, b1) = range(|c| c.1);
    // Each side refined to a third of a cell (away from the corners).
    let (ai, bi) = ((a0 + cell_m, a1 - cell_m), (b0 + cell_m, b1 - cell_m));
    let a0 = refine_edge(plane, &samples, 0, a0, -1.0, bi, cell_m);
    let a1 = refine_edge(plane, &samples, 0, a1, 1.0, bi, cell_m);
    let b0 = refine_edge(plane, &samples, 1, b0, -1.0, ai, cell_m);
    let b1 = refine_edge(plane, &samples, 1, b1, 1.0, ai, cell_m);
    Some((
        centre + across * (0.5 * (a0 + a1)) + up * (0.5 * (b0 + b1)),
        [0.5 * (a1 - a0), 0.5 * (b1 - b0)],
    ))
}

/// One side of an opening's rectangle, refined to a third of a cell: `samples` are `[along
/// 0, along 1, distance, depth]`, the side runs along axis `1 − axis` within `span` and lies
/// at `edge`, `outward` pointing out of the rectangle. In strips a third of a cell wide from
/// three cells inside to the edge, the new edge is the outer side of the outermost strip that
/// stands clearly off the wall (as a cell does, [`CellStat::off_plane`]).
fn refine_edge(
    plane: &Plane,
    samples: &[[f64; 4]],
    axis: usize,
    edge: f64,
    outward: f64,
    span: (f64, f64),
    cell_m: f64,
) -> f64 {
    const STRIPS: usize = 9;
    let width = cell_m / 3.0;
    let mut strips = [CellStat::default(); STRIPS];
    for s in samples {
        let other = s[1 - axis];
        if other < span.0 || other > span.1 {
            continue;
        }
        let inward = (edge - s[axis]) * outward.signum();
        if !(0.0..3.0 * cell_m).contains(&inward) {
            continue;
        }
        let k = ((inward / width) as usize).min(STRIPS - 1);
        strips[k].add(s[2], s[3] as f32);
    }
    // Strip 0 is the outermost.
    (0..STRIPS)
        .find(|&k| strips[k].off_plane(plane).is_some())
        .map_or(edge, |k| edge - k as f64 * width * outward.signum())
}

/// Whether a room plane keeps a point: beyond its band (see [`CropRegion::plan`]), which
/// shrinks to half the depth noise in the plane's raised cells (`raised`, where computed).
fn plane_keeps(
    pl: &Plane,
    raised: Option<(&HashSet<Cell>, f64)>,
    p: &[f32; 3],
    keep_above_m: f64,
    band_cap_m: f64,
) -> bool {
    let d = pl.distance(p);
    if d > keep_above_m.max(pl.band_m(p[2]).min(band_cap_m)) {
        return true;
    }
    let Some((raised, cell_m)) = raised.filter(|(r, _)| !r.is_empty()) else {
        return false;
    };
    let (u, v) = plane_basis(&pl.normal);
    d > 0.5 * noise_at(pl, f64::from(p[2]))
        && raised.contains(&cell_of(&v3(p), &u, &v, 1.0 / cell_m))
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
        .all(|pl| plane_keeps(pl, None, p, keep_above_m, band_cap_m))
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
            let found = if -found.plane.normal.y > std::f64::consts::FRAC_1_SQRT_2 {
                support_under_thin_object(&pts, found, extent_m[2], options)
            } else {
                found
            };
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
            // A plane mostly inside the opening of a wall the object is set into is the
            // object's (a pane, a sash), never the room's.
            let inliers: Vec<&[f32; 3]> = pts
                .iter()
                .filter(|p| found.plane.distance(p).abs() < options.plane_distance_m)
                .collect();
            let in_opening = inliers
                .iter()
                .filter(|p| walls_around.iter().any(|w: &WallAround| w.contains(p)))
                .count();
            if 2 * in_opening > inliers.len() {
                pts.retain(|p| found.plane.distance(p).abs() >= options.plane_distance_m);
                continue;
            }
            let object_in_front = if faces_up {
                clearance > -options.plane_distance_m
            } else {
                clearance > options.margin_m
            };
            // A wall the object may be set into (seeds within the margin of it): where the
            // first frame shows an opening in it (see `opening_in`), only what lies outside
            // the opening's rectangle is the wall.
            // Up in the wall is the support's where one is found already, else the camera's −y
            // (see `WallAround::find`).
            let opening =
                if !faces_up && wide && behind < 0.15 && clearance.abs() <= options.margin_m {
                    let up = support_up(&planes, &centre).unwrap_or(-Vector3::y());
                    WallAround::find(&found.plane, &up, &inside, &centre, size_m, options)
                } else {
                    None
                };
            // A wall is wide, or has next to nothing seen behind it; a wide one with much of the
            // region behind it (15 %, as for an opening) is not a wall but something standing
            // beside the object, which reaches behind its plane (a cabinet's side next to a
            // microwave): taken for the room, it would cut the object's far part away.
            // A wide wall with nothing seen behind it and no seed behind it is the room's even
            // where the object stands within the margin of it (a bin against the wall).
            // An upward plane just above a support already found (by less than the object's
            // smallest side and the margin, at the object) is the top of a thin object lying on
            // it: nothing is seen far below it, and the support's noise spreads its inliers
            // wide. Not the room's; nor one within the margin below it at the object, which is
            // the support again (its noise beyond its band, its edge), at a slant through the
            // thin object's top.
            let lying_on_support = faces_up
                && planes.iter().any(|q: &Plane| {
                    let above = q.distance(&centre) - found.plane.distance(&centre);
                    q.normal.dot(&found.plane.normal) > 0.98
                        && above > -options.margin_m
                        && above < extent_m[2] + options.margin_m
                });
            let room = opening.is_none()
                && !lying_on_support
                && ((object_in_front && ((wide && (faces_up || behind < 0.15)) || behind < 0.03))
                    || (!faces_up
                        && wide
                        && behind < 0.03
                        && clearance > -options.plane_distance_m));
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
            } else if let Some(wall) = opening {
                pts.retain(|p| {
                    !wall.removes(p, options.plane_keep_above_m)
                        && wall.plane.distance(p).abs() >= options.plane_distance_m
                });
                walls_around.push(wall);
            } else {
                pts.retain(|p| found.plane.distance(p).abs() >= options.plane_distance_m);
            }
        }
        // The support seen at a grazing angle is too small to come first: where no room plane
        // faces up within reach of the object (the object's largest side and the margin below
        // its lowest seed: a floor further down is under the table the object stands on), one
        // more search among upward planes only (within 30° of up), below every seed.
        let up = |p: &Plane| -p.normal.y > 0.866;
        let reach_m = extent_m[0] + options.margin_m;
        let under_object = |p: &Plane| {
            up(p)
                && seeds
                    .iter()
                    .map(|s| p.distance(s))
                    .fold(f64::INFINITY, f64::min)
                    <= reach_m
        };
        if !planes.iter().any(under_object)
            && let Some(found) = find_plane(
                &pts,
                options.plane_distance_m,
                2 * options.plane_iterations,
                99,
                &up,
            )
        {
            let found = support_under_thin_object(&pts, found, extent_m[2], options);
            let clearance = seeds
                .iter()
                .map(|s| found.plane.distance(s))
                .fold(f64::INFINITY, f64::min);
            let below =
                |p: &&[f32; 3]| found.plane.distance(p) < -(options.plane_distance_m + 0.03);
            let behind = all.iter().filter(below).count() as f64 / all.len().max(1) as f64;
            // What is below it, less what an upward room plane further down takes (the floor
            // under the table whose top this is).
            let lower: Vec<Plane> = planes.iter().copied().filter(up).collect();
            let left: Vec<&[f32; 3]> = all
                .iter()
                .filter(|p| keeps(&lower, &[], p, options.plane_keep_above_m, band_cap_m))
                .collect();
            let behind_left =
                left.iter().copied().filter(below).count() as f64 / left.len().max(1) as f64;
            // As a room plane of the first search: wider than the object could be or with
            // nothing seen behind (below) it — the floor far below a window — but never with
            // most of the region below it (the object's own top, a seed on it), not counting
            // what the floor takes.
            let wide = found.extent_m[0] > extent_m[0] + 2.0 * options.margin_m;
            if found.inliers >= 200
                && clearance > -options.plane_distance_m
                && (wide || behind < 0.03)
                && behind_left < 0.5
            {
                planes.push(found.plane);
            }
        }
        // A wall's opening found before the support (or with none): found again with the
        // support's up, the rectangle upright in the room.
        if let Some(up) = support_up(&planes, &centre) {
            for wall in &mut walls_around {
                if let Some(upright) =
                    WallAround::find(&wall.plane, &up, &inside, &centre, size_m, options)
                {
                    *wall = upright;
                }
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
        // Everything the first frame keeps: the object's clusters and those near them, which
        // are the object's too where something in front (the demonstrator's arm) splits it.
        let (kept, _, _) = region.select(first_frame, options);
        let inv = (1.0 / options.voxel_m) as f32;
        region.object_voxels = kept
            .iter()
            .map(|&i| voxel_of(&first_frame[i], inv))
            .collect();
        region
    }

    /// Gravity's direction in the clip frame from the support (a room plane facing up): minus
    /// its normal. Of several, the one nearest below the seeds' centre (the one the object
    /// stands on). `None` where no support was found (a window in a wall, a support out of
    /// view).
    #[must_use]
    pub fn gravity(&self) -> Option<Vector3<f64>> {
        support_up(&self.planes, &self.centre).map(|up| -up)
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
        let keep_above = options.plane_keep_above_m;
        let cell_m = options.surface_cell_m;
        let raised: Vec<HashSet<Cell>> = self
            .planes
            .iter()
            .map(|pl| raised_cells(pl, points, &idx, cell_m, keep_above, cap))
            .collect();
        idx.retain(|&i| {
            let p = &points[i];
            self.planes
                .iter()
                .zip(&raised)
                .all(|(pl, r)| plane_keeps(pl, Some((r, cell_m)), p, keep_above, cap))
                && self.walls_around.iter().all(|w| !w.removes(p, keep_above))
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
        // Each cluster's span across the image (x) and its lowest point's height (y down).
        let mut span = vec![[f32::INFINITY, f32::NEG_INFINITY]; sizes.len()];
        for (p, &c) in sub.iter().zip(&of) {
            let s = &mut span[c as usize];
            s[0] = s[0].min(p[0]);
            s[1] = s[1].max(p[0]);
        }
        let m = options.margin_m.max(0.5 * self.extent_m[0]) as f32;
        let near: Vec<bool> = (0..sizes.len())
            .map(|c| {
                let mean = |k: usize| (sums[c][k] / sizes[c] as f64) as f32;
                sizes[c] >= options.min_cluster_points
                    && (0..3).all(|k| mean(k) > lo[k] - m && mean(k) < hi[k] + m)
                    && !support_edge(span[c], mean(1), [lo[0], hi[0]], hi[1])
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

/// The support under a thin object, from an upward plane `found` by the room search: an
/// object thinner than three times the search's tolerance (a closed laptop) has its top within
/// reach of the support's plane, and a plane through its top and the support beyond it, at a
/// slant, can win. Near that plane, the upward plane within 15° of it found with a tolerance
/// of at most 0.4 of the object's thickness and nothing seen through it (see
/// [`find_plane_seen_through`]): the lower layer, the support itself, where it has more than
/// the object's top, where it is tilted from `found` by more than 1°.
fn support_under_thin_object(
    pts: &[[f32; 3]],
    found: FoundPlane,
    thickness_m: f64,
    options: &CropOptions,
) -> FoundPlane {
    if thickness_m >= 3.0 * options.plane_distance_m {
        return found;
    }
    let reach = thickness_m + 0.03;
    let near: Vec<[f32; 3]> = pts
        .iter()
        .filter(|p| found.plane.distance(p).abs() < reach)
        .copied()
        .collect();
    let n0 = found.plane.normal;
    let tolerance = (0.4 * thickness_m).min(options.plane_distance_m);
    find_plane_seen_through(
        &near,
        tolerance,
        reach + 0.03,
        2 * options.plane_iterations,
        7,
        &|p: &Plane| p.normal.dot(&n0) > 15f64.to_radians().cos(),
    )
    // Only a tilt says two layers were bridged; a plane the layer merely shifts (by its
    // noise, where that is as wide as the tolerance) stays.
    .filter(|support| support.plane.normal.angle(&n0) > 1f64.to_radians())
    .unwrap_or(found)
}

/// Whether a cluster near the object is the edge of its support seen edge-on (the support's
/// top hidden or at a grazing angle, so no support plane was found): a cluster reaching beyond
/// the object's clusters on both sides across the image (`span` against `object_span`, x in
/// metres) with its centroid (`mean_y`) below the object's lowest point (`object_bottom_y`; y
/// is down, cameras stand upright). A hand or an arm comes in from one side; what runs past
/// the object on both sides under it is what it stands on.
fn support_edge(span: [f32; 2], mean_y: f32, object_span: [f32; 2], object_bottom_y: f32) -> bool {
    span[0] < object_span[0] && span[1] > object_span[1] && mean_y > object_bottom_y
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
        // Gravity from the floor (y = 0.8 m, level): the camera's +y.
        let g = region.gravity().expect("a support");
        assert!(g.dot(&Vector3::y()) > 0.9999, "gravity {g:?}");
        let (kept, counts) = region.crop(&points, &options);
        assert_eq!(counts.kept, kept.len());
        let count = |w: u8| kept.iter().filter(|&&i| what[i] == w).count();
        let total = |w: u8| what.iter().filter(|&&x| x == w).count();
        // The floor's cells at the box's foot are raised (the box stands there): a few floor
        // points there stay.
        let floor_kept = kept
            .iter()
            .filter(|&&i| what[i] == 0 && points[i][1] > 0.78)
            .count();
        assert!(
            count(0) == floor_kept && floor_kept * 200 < kept.len(),
            "room points kept: {} ({floor_kept} of the floor) of {}",
            count(0),
            kept.len()
        );
        assert_eq!(count(3), 0, "stray points kept");
        assert!(
            count(1) as f64 > 0.97 * total(1) as f64,
            "{} of {}",
            count(1),
            total(1)
        );
        assert_eq!(count(2), total(2), "the hand near the object stays");
    }

    /// Depth noise of about σ = `k` z² (a sum of uniforms, roughly Gaussian).
    fn depth_noise(rng: &mut ChaCha8Rng, k: f32, z: f32) -> f32 {
        let u: f32 = (0..4).map(|_| rng.random_range(-1.0..1.0f32)).sum();
        u * 0.866 * k * z * z
    }

    /// Share of kept points on `object` (or on what `also` accepts) and share of the object's
    /// points kept.
    /// The window scenes' opening is 1.0 × 0.9 m, and the crop keeps the window with 95 %
    /// precision and recall.
    fn assert_the_openings_size_and_crop(
        region: &CropRegion,
        points: &[[f32; 3]],
        what: &[u8],
        options: &CropOptions,
    ) {
        let wall = &region.walls_around[0];
        assert!(
            (wall.half_m[0] - 0.5).abs() < 0.025 && (wall.half_m[1] - 0.45).abs() < 0.025,
            "half sizes {:?}",
            wall.half_m
        );
        let (kept, _) = region.crop(points, options);
        let (precision, recall) = scores(&kept, what, 1, 1);
        assert!(precision >= 0.95, "precision {precision:.3}");
        assert!(recall >= 0.95, "recall {recall:.3}");
    }

    fn scores(kept: &[usize], what: &[u8], object: u8, also: u8) -> (f64, f64) {
        let on = kept
            .iter()
            .filter(|&&i| what[i] == object || what[i] == also)
            .count();
        let obj_kept = kept.iter().filter(|&&i| what[i] == object).count();
        let total = what.iter().filter(|&&w| w == object).count();
        (
            on as f64 / kept.len().max(1) as f64,
            obj_kept as f64 / total.max(1) as f64,
        )
    }

    /// A window set into a wall facing the camera 2 m away: the wall with an opening of
    /// 1.0 × 0.9 m whose centre is 0.6 m above the sill's height, a frame 6 cm wide standing
    /// 2 cm proud of the wall, glass 5 cm behind it. The object's size is its height above the
    /// floor (as the virtual lab writes it), twice the window's, and the joint's anchor is off
    /// the window's centre. Returns the points and what each is (0 wall, 1 window).
    fn window_scene(seed: u64) -> (Vec<[f32; 3]>, Vec<u8>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (cx, cy, half) = (0.1f32, -0.1f32, [0.5f32, 0.45f32]);
        let mut p = Vec::new();
        let mut what = Vec::new();
        for i in 0..300 {
            for j in 0..240 {
                let x = -1.5 + i as f32 * 0.01 + rng.random_range(0.0..0.01f32);
                let y = -1.2 + j as f32 * 0.01 + rng.random_range(0.0..0.01f32);
                let (ax, ay) = ((x - cx).abs(), (y - cy).abs());
                let (z, w) = if ax > half[0] || ay > half[1] {
                    (2.0, 0)
                } else if ax > half[0] - 0.06 || ay > half[1] - 0.06 {
                    (1.98, 1)
                } else {
                    (2.05, 1)
                };
                p.push([x, y, z + depth_noise(&mut rng, 0.002, z)]);
                what.push(w);
            }
        }
        (p, what)
    }

    #[test]
    fn a_window_set_into_a_wall_keeps_its_frame_and_not_the_wall_around_it() {
        let (points, what) = window_scene(7);
        let options = CropOptions::default();
        // A sliding sash's anchor: on the window, 0.25 m right of and 0.2 m above its centre.
        let seeds = [[0.35f32, -0.3, 2.03]];
        let region = CropRegion::plan(&seeds, [1.0, 0.15, 1.9], &points, &options);
        assert_eq!(region.walls_around.len(), 1, "{:?}", region.walls_around);
        let wall = &region.walls_around[0];
        // The rectangle is the opening's, centred on the window, not on the anchor.
        let c = [wall.centre.x, wall.centre.y];
        assert!(
            (c[0] - 0.1).abs() < 0.02 && (c[1] + 0.1).abs() < 0.02,
            "centre {c:?}"
        );
        assert_the_openings_size_and_crop(&region, &points, &what, &options);
    }

    /// A closed laptop (0.36 × 0.25 m, 2.5 cm thick, thinner than the table's noise band of
    /// 2.5σ) lying on a table seen from above and in front, a wall behind, depth noise about
    /// 1 cm at 1.8 m. Returns the points and what each is (0 room, 1 laptop).
    fn laptop_scene(seed: u64) -> (Vec<[f32; 3]>, Vec<u8>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (table_y, top_y) = (0.6f32, 0.575f32);
        let inside = |x: f32, z: f32| x.abs() < 0.18 && z > 1.7 && z < 1.95;
        let mut p = Vec::new();
        let mut what = Vec::new();
        for _ in 0..40000 {
            let (x, z) = (
                rng.random_range(-1.0..1.0f32),
                rng.random_range(1.2..2.4f32),
            );
            if inside(x, z) {
                p.push([x, top_y + depth_noise(&mut rng, 0.003, z), z]);
                what.push(1);
            } else {
                p.push([x, table_y + depth_noise(&mut rng, 0.003, z), z]);
                what.push(0);
            }
        }
        // Its front face (2.5 cm high) and the wall behind the table.
        for _ in 0..600 {
            let (x, y) = (
                rng.random_range(-0.18..0.18f32),
                rng.random_range(top_y..table_y),
            );
            p.push([x, y, 1.7 + depth_noise(&mut rng, 0.003, 1.7)]);
            what.push(1);
        }
        for _ in 0..30000 {
            let (x, y) = (
                rng.random_range(-1.0..1.0f32),
                rng.random_range(-0.6..0.6f32),
            );
            p.push([x, y, 2.45 + depth_noise(&mut rng, 0.003, 2.45)]);
            what.push(0);
        }
        (p, what)
    }

    /// A depth camera's return along `ray` hitting a surface with unit `normal` at ray
    /// parameter `t`: none for grazing dropouts (from none at 72° of incidence to all at 84°),
    /// else the point with depth noise σ = 0.0029 z² along the ray.
    fn depth_return(
        rng: &mut ChaCha8Rng,
        ray: &Vector3<f64>,
        t: f64,
        normal: &Vector3<f64>,
    ) -> Option<[f32; 3]> {
        let cos = (ray.normalize().dot(normal)).abs();
        let incidence = pokenet_geom::safe_acos(cos).to_degrees();
        if rng.random_range(72.0..84.0) < incidence {
            return None;
        }
        let z = t as f32 + depth_noise(rng, 0.0029, t as f32);
        let q = ray * f64::from(z);
        Some([q.x as f32, q.y as f32, q.z as f32])
    }

    /// A closed laptop (0.33 × 0.25 m, 2.5 cm thick) on a table 23 cm below a level camera,
    /// as a depth camera sees them: rays through a 320 × 240 image (f = 300 px) cast onto the
    /// table and the laptop's top and front, depth noise σ = 0.0029 z² along the ray, nothing
    /// read beyond 84° of incidence. The table and the laptop's top are seen at a grazing
    /// angle, about as densely, and a plane at a slant through the laptop's top and the table
    /// behind it fits the search's tolerance. Returns the points and what each is (0 room,
    /// 1 laptop).
    fn low_laptop_scene(seed: u64) -> (Vec<[f32; 3]>, Vec<u8>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (table_y, thick) = (0.23f64, 0.025f64);
        let (x0, x1, z0, z1) = (-0.165f64, 0.165f64, 1.55f64, 1.8f64);
        let mut p = Vec::new();
        let mut what = Vec::new();
        for v in 0..240 {
            for u in 0..320 {
                let ray = Vector3::new(
                    (f64::from(u) - 160.0) / 300.0,
                    (f64::from(v) - 120.0) / 300.0,
                    1.0,
                );
                // Nearest hit: the laptop's top, its front face, the table, the wall at 2.6 m.
                let mut hits: Vec<(f64, Vector3<f64>, u8)> = Vec::new();
                let top_y = table_y - thick;
                if ray.y > 0.0 {
                    let t = top_y / ray.y;
                    let q = ray * t;
                    if (x0..x1).contains(&q.x) && (z0..z1).contains(&q.z) {
                        hits.push((t, Vector3::y(), 1));
                    }
                    let t = table_y / ray.y;
                    let q = ray * t;
                    if q.x.abs() < 0.4 && (1.25..2.0).contains(&q.z) {
                        hits.push((t, Vector3::y(), 0));
                    }
                }
                let t = z0;
                let q = ray * t;
                if (x0..x1).contains(&q.x) && (top_y..table_y).contains(&q.y) {
                    hits.push((t, Vector3::z(), 1));
                }
                // The table's front edge, 4 cm thick.
                let t = 1.25;
                let q = ray * t;
                if q.x.abs() < 0.4 && (table_y..table_y + 0.04).contains(&q.y) {
                    hits.push((t, Vector3::z(), 0));
                }
                let t = 2.6;
                let q = ray * t;
                if q.y < 0.5 {
                    hits.push((t, Vector3::z(), 0));
                }
                let Some(&(t, n, w)) = hits.iter().min_by(|a, b| a.0.total_cmp(&b.0)) else {
                    continue;
                };
                if let Some(q) = depth_return(&mut rng, &ray, t, &n) {
                    p.push(q);
                    what.push(w);
                }
            }
        }
        (p, what)
    }

    /// Crops `low_laptop_scene` with `options` and checks the support is level within 0.5°,
    /// precision ≥ 0.95 and recall ≥ 0.8 on the laptop.
    fn assert_the_low_laptops_support_is_level(options: &CropOptions) {
        let (points, what) = low_laptop_scene(11);
        // The hinge along the laptop's back edge, on the base's top.
        let seeds = [[0.0f32, 0.212, 1.8]];
        let region = CropRegion::plan(&seeds, [0.33, 0.25, 0.025], &points, options);
        let (kept, _) = region.crop(&points, options);
        let (precision, recall) = scores(&kept, &what, 1, 1);
        let g = region.gravity().expect("a support");
        assert!(
            g.angle(&Vector3::y()).to_degrees() < 0.5,
            "the support's normal {g:?} (recall {recall:.3}): {:?}",
            region.planes
        );
        assert!(precision >= 0.95, "precision {precision:.3}");
        assert!(recall >= 0.8, "recall {recall:.3}: {:?}", region.planes);
    }

    #[test]
    fn a_closed_laptop_seen_from_low_is_not_fitted_into_the_support() {
        // Measured: support 0.11° off level, precision 1.000, recall 0.816; with the plain
        // search's support (1.9° off, through the laptop's front and the table's edge) the
        // recall was 0.529. The rest of the front face within the band is in cells the
        // table's points outnumber, and the top's sparse grazing points are isolated.
        assert_the_low_laptops_support_is_level(&CropOptions::default());
    }

    #[test]
    fn a_thin_object_lying_on_its_support_is_not_taken_for_the_support() {
        let (points, what) = laptop_scene(3);
        let options = CropOptions::default();
        // The hinge along the laptop's back edge.
        let seeds = [[0.0f32, 0.575, 1.95]];
        let region = CropRegion::plan(&seeds, [0.36, 0.25, 0.025], &points, &options);
        assert!(
            region.planes.iter().any(|p| -p.normal.y > 0.9),
            "the table is a room plane: {:?}",
            region.planes
        );
        let (kept, _) = region.crop(&points, &options);
        let (precision, recall) = scores(&kept, &what, 1, 1);
        assert!(precision >= 0.95, "precision {precision:.3}");
        assert!(recall >= 0.9, "recall {recall:.3}");
    }

    /// A box (0.48 × 0.34 m face, 0.33 m deep) on a table whose top the camera sees edge-on:
    /// of the table only its front edge shows, a strip 4 cm high and 1.3 m wide, 20 cm in front
    /// of the box and just below its bottom, so no support plane can be found; a wall behind,
    /// and a hand coming in from the right. Returns the points and what each is (0 room,
    /// 1 box, 2 hand).
    fn table_edge_scene(seed: u64) -> (Vec<[f32; 3]>, Vec<u8>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p = Vec::new();
        let mut what = Vec::new();
        let mut grid = |x0: f32, x1: f32, y0: f32, y1: f32, z: f32, w: u8, p: &mut Vec<_>| {
            let (nx, ny) = (((x1 - x0) / 0.005) as i32, ((y1 - y0) / 0.005) as i32);
            for i in 0..nx {
                for j in 0..ny {
                    let x = x0 + (i as f32 + rng.random_range(0.0..1.0f32)) * 0.005;
                    let y = y0 + (j as f32 + rng.random_range(0.0..1.0f32)) * 0.005;
                    let zz = z + depth_noise(&mut rng, 0.003, z);
                    // The box hides the wall behind it, the strip the box's foot.
                    if w == 0 && z > 2.0 && (-0.2..0.28).contains(&x) && y < 0.15 {
                        continue;
                    }
                    p.push([x, y, zz]);
                    what.push(w);
                }
            }
        };
        grid(-1.2, 1.2, -0.9, 0.9, 2.1, 0, &mut p);
        grid(-0.65, 0.65, 0.15, 0.19, 1.42, 0, &mut p);
        grid(-0.2, 0.28, -0.18, 0.15, 1.62, 1, &mut p);
        grid(0.33, 0.45, -0.12, -0.04, 1.56, 2, &mut p);
        (p, what)
    }

    #[test]
    fn a_support_seen_edge_on_is_not_kept_as_a_hand() {
        let (points, what) = table_edge_scene(5);
        let options = CropOptions::default();
        // The lid's hinge along the box's back top edge.
        let seeds = [[0.04f32, -0.18, 1.95]];
        let region = CropRegion::plan(&seeds, [0.48, 0.34, 0.33], &points, &options);
        assert!(
            !region.planes.iter().any(|p| -p.normal.y > 0.9),
            "no support plane to find: {:?}",
            region.planes
        );
        let (kept, _) = region.crop(&points, &options);
        let (precision, recall) = scores(&kept, &what, 1, 2);
        assert!(precision >= 0.95, "precision {precision:.3}");
        assert!(recall >= 0.95, "recall {recall:.3}");
        let hand = kept.iter().filter(|&&i| what[i] == 2).count();
        let total = what.iter().filter(|&&w| w == 2).count();
        assert_eq!(hand, total, "the hand from one side stays");
    }

    /// A box 0.5 m deep whose near face is 1.3 m from the camera, and beside it, 20 cm to its
    /// left, a tall panel facing the camera at 1.5 m (a cabinet's side), the room's wall at
    /// 2 m: the panel is wide like a wall, with the seed in front of it, but the box's side
    /// and the wall lie on behind its plane. Returns the points and what each is (0 room,
    /// 1 box).
    fn panel_beside_scene(seed: u64) -> (Vec<[f32; 3]>, Vec<u8>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p = Vec::new();
        let mut what = Vec::new();
        let step = 0.006;
        let mut add = |a0: f32, a1: f32, b0: f32, b1: f32, f: &dyn Fn(f32, f32) -> [f32; 3], w| {
            for i in 0..((a1 - a0) / step) as i32 {
                for j in 0..((b1 - b0) / step) as i32 {
                    let a = a0 + (i as f32 + rng.random_range(0.0..1.0f32)) * step;
                    let b = b0 + (j as f32 + rng.random_range(0.0..1.0f32)) * step;
                    let mut q = f(a, b);
                    q[2] += depth_noise(&mut rng, 0.003, q[2]);
                    p.push(q);
                    what.push(w);
                }
            }
        };
        add(-1.2, -0.1, -0.9, 0.9, &|x, y| [x, y, 1.5], 0);
        // The room's wall behind, where neither the panel nor the box hides it.
        let wall = |x, y| [x, y, 2.0];
        add(-0.1, 0.05, -0.9, 0.9, &wall, 0);
        add(0.75, 1.2, -0.9, 0.9, &wall, 0);
        add(0.05, 0.75, -0.9, -0.25, &wall, 0);
        add(0.05, 0.75, 0.25, 0.9, &wall, 0);
        add(0.1, 0.6, -0.2, 0.2, &|x, y| [x, y, 1.3], 1);
        add(1.3, 1.8, -0.2, 0.2, &|z, y| [0.1, y, z], 1);
        (p, what)
    }

    #[test]
    fn a_wide_plane_with_the_object_reaching_behind_it_is_not_a_wall() {
        let (points, what) = panel_beside_scene(6);
        let options = CropOptions::default();
        let seeds = [[0.35f32, 0.0, 1.3]];
        let region = CropRegion::plan(&seeds, [0.5, 0.4, 0.5], &points, &options);
        let (kept, _) = region.crop(&points, &options);
        let (precision, recall) = scores(&kept, &what, 1, 1);
        assert!(precision >= 0.95, "precision {precision:.3}");
        assert!(
            recall >= 0.95,
            "recall {recall:.3}: planes {:?}",
            region.planes
        );
    }

    #[test]
    fn gravity_is_the_support_normal_for_a_pitched_camera() {
        // The first scene seen by a camera pitched 25° down: every point rotated about x.
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), 25f64.to_radians());
        let turn = |p: &[f32; 3]| {
            let q = r * v3(p);
            [q.x as f32, q.y as f32, q.z as f32]
        };
        let (points, _) = scene(4);
        let points: Vec<[f32; 3]> = points.iter().map(turn).collect();
        let seeds = [turn(&[-0.25, 0.65, 1.4])];
        let region = CropRegion::plan(&seeds, [0.5, 0.4, 0.3], &points, &CropOptions::default());
        let g = region.gravity().expect("a support");
        let truth = r * Vector3::y();
        assert!(
            g.angle(&truth).to_degrees() < 0.5,
            "gravity {g:?}, truth {truth:?}"
        );
    }

    /// An axis-aligned rectangle of a scene: `axis` is its normal's (it lies at `lo[axis]`),
    /// within `lo..hi` along the other two; what it is.
    type Rect = ([f64; 3], [f64; 3], usize, u8);

    /// A depth camera's points of rectangles: rays through a 320 × 320 image (f = 300 px) to
    /// the nearest rectangle, depth noise σ = 0.0029 z² along the ray, grazing dropouts from
    /// 72° to 84° of incidence (as `low_laptop_scene`).
    fn cast(seed: u64, rects: &[Rect]) -> (Vec<[f32; 3]>, Vec<u8>) {
        cast_from(seed, rects, &nalgebra::Isometry3::identity())
    }

    /// As [`cast`], the rectangles given in a scene frame and the camera at `scene_from_camera`
    /// (the points in the camera's frame).
    fn cast_from(
        seed: u64,
        rects: &[Rect],
        scene_from_camera: &nalgebra::Isometry3<f64>,
    ) -> (Vec<[f32; 3]>, Vec<u8>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let origin = scene_from_camera.translation.vector;
        let camera_from_scene = scene_from_camera.rotation.inverse();
        let mut p = Vec::new();
        let mut what = Vec::new();
        for v in 0..320 {
            for u in 0..320 {
                let ray = Vector3::new(
                    (f64::from(u) - 160.0) / 300.0,
                    (f64::from(v) - 160.0) / 300.0,
                    1.0,
                );
                let dir = scene_from_camera.rotation * ray;
                let hit = rects
                    .iter()
                    .filter_map(|&(lo, hi, axis, w)| {
                        let t = (lo[axis] - origin[axis]) / dir[axis];
                        let q = origin + dir * t;
                        let inside = (0..3).all(|k| k == axis || (lo[k]..hi[k]).contains(&q[k]));
                        (t > 0.0 && inside).then_some((t, axis, w))
                    })
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                let Some((t, axis, w)) = hit else {
                    continue;
                };
                let mut normal = Vector3::zeros();
                normal[axis] = 1.0;
                let normal = camera_from_scene * normal;
                if let Some(q) = depth_return(&mut rng, &ray, t, &normal) {
                    p.push(q);
                    what.push(w);
                }
            }
        }
        (p, what)
    }

    /// A microwave (0.5 wide, 0.3 high, 0.4 deep; door on the left half, hinged at its left
    /// edge; a panel on the right; its top above the camera, unseen) on a table whose top, 25 cm
    /// below the camera, is seen at a grazing angle; the floor 60 cm further down, a wall
    /// behind, a cupboard to the left. Closed (`open` false): an arm 45 cm in front of it hides
    /// a strip of its front, splitting it in two. Open: the door swung 90° towards the camera,
    /// the hand at its edge, the cavity dark. Returns the points and what each is (0 room, 1 microwave, 2 arm/hand).
    fn microwave_on_table_scene(seed: u64, open: bool) -> (Vec<[f32; 3]>, Vec<u8>) {
        let (front, back, top, table, floor) = (1.4, 1.8, -0.05, 0.25, 0.85);
        let mut rects: Vec<Rect> = vec![
            // Table top and its front edge, floor, wall.
            ([-1.0, table, 1.2], [0.5, table, 1.9], 1, 0),
            ([-1.0, table, 1.2], [0.5, table + 0.03, 1.2], 2, 0),
            ([-3.0, floor, 0.5], [3.0, floor, 2.0], 1, 0),
            ([-3.0, -2.0, 2.0], [3.0, floor, 2.0], 2, 0),
            // A cupboard's door to the left, on the table, set back.
            ([-1.4, -0.6, 1.7], [-0.7, table, 1.7], 2, 0),
            // The panel, the right side.
            ([-0.3, top, front], [-0.05, table, front], 2, 1),
            ([-0.05, top, front], [-0.05, table, back], 0, 1),
        ];
        if open {
            rects.push(([-0.55, top, front - 0.25], [-0.55, table, front], 0, 1));
            rects.push(([-0.62, 0.0, 1.12], [-0.57, 0.1, 1.12], 2, 2));
        } else {
            rects.push(([-0.55, top, front], [-0.3, table, front], 2, 1));
            rects.push(([-0.22, -0.4, 0.95], [-0.18, 0.2, 0.95], 2, 2));
        }
        cast(seed, &rects)
    }

    #[test]
    fn a_table_above_a_far_floor_is_removed_and_an_arm_in_front_splits_nothing() {
        let options = CropOptions::default();
        // The door's hinge, at the microwave's front left edge, at its foot.
        let seeds = [[-0.55f32, 0.25, 1.4]];
        let (first, _) = microwave_on_table_scene(3, false);
        let region = CropRegion::plan(&seeds, [0.5, 0.4, 0.3], &first, &options);
        let g = region.gravity().expect("a support");
        let table = region
            .planes
            .iter()
            .find(|p| -p.normal.y > 0.99 && p.distance(&[-0.3, 0.25, 1.5]).abs() < 0.02);
        assert!(
            table.is_some(),
            "the table top is a room plane: {:?}",
            region.planes
        );
        // Measured: the table 1.47° off level (the grazing fit leans to its front edge);
        // before, only the floor was a room plane and no search looked for the table.
        assert!(g.angle(&Vector3::y()).to_degrees() < 2.0, "gravity {g:?}");
        for (seed, open) in [(3, false), (4, true)] {
            let (points, what) = microwave_on_table_scene(seed, open);
            let (kept, _) = region.crop(&points, &options);
            let (precision, recall) = scores(&kept, &what, 1, 2);
            assert!(precision >= 0.95, "open {open}: precision {precision:.3}");
            // Measured: closed 1.000 / 0.988, open 0.997 / 0.992; with only the first
            // frame's object clusters as the object (not the part the arm cut off) the open
            // door's frame kept 0.348 of the microwave.
            assert!(recall >= 0.9, "open {open}: recall {recall:.3}");
        }
    }

    #[test]
    fn a_thin_objects_support_from_the_grazing_search_is_not_fitted_through_its_top() {
        // No room search: the support comes from the search among upward planes alone (as
        // where the room's search spends its planes on walls and faces). Measured: support
        // 0.11° off level, precision 1.000, recall 0.816; the plain fit of the grazing search
        // gave 2.46° and recall 0.228.
        assert_the_low_laptops_support_is_level(&CropOptions {
            max_planes: 0,
            ..CropOptions::default()
        });
    }

    /// A window (1.0 × 0.9 m opening, its frame 6 cm wide and 2 cm proud of the wall, glass
    /// 5 cm behind it) set into a wall 2.4 m ahead in a level scene frame (y down), its sill
    /// 0.85 m above the floor, seen 32° off-axis by a camera 1.2 m above the floor pitched
    /// 10° down (as `cast` sees them). Returns the scene's points in the camera's frame, what
    /// each is (0 room, 1 window) and the scene's pose (`scene_from_camera`).
    fn window_seen_askew_scene(seed: u64) -> (Vec<[f32; 3]>, Vec<u8>, nalgebra::Isometry3<f64>) {
        let (wall, floor, frame) = (2.4, 1.2, 0.06);
        let (x0, x1, y0, y1) = (-0.5, 0.5, -0.55, 0.35);
        let mut rects: Vec<Rect> = vec![
            // The floor and the wall around the opening.
            ([-4.0, floor, 0.0], [4.0, floor, wall], 1, 0),
            ([-4.0, -2.0, wall], [x0, floor, wall], 2, 0),
            ([x1, -2.0, wall], [4.0, floor, wall], 2, 0),
            ([x0, -2.0, wall], [x1, y0, wall], 2, 0),
            ([x0, y1, wall], [x1, floor, wall], 2, 0),
            // The glass behind the opening.
            ([x0, y0, wall + 0.05], [x1, y1, wall + 0.05], 2, 1),
        ];
        // The frame's four bars, proud of the wall.
        let z = wall - 0.02;
        rects.extend([
            ([x0, y0, z], [x1, y0 + frame, z], 2, 1),
            ([x0, y1 - frame, z], [x1, y1, z], 2, 1),
            ([x0, y0, z], [x0 + frame, y1, z], 2, 1),
            ([x1 - frame, y0, z], [x1, y1, z], 2, 1),
        ]);
        let yaw = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), -32f64.to_radians());
        let pitch = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), -10f64.to_radians());
        let scene_from_camera = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(1.3, 0.0, 0.3),
            nalgebra::UnitQuaternion::from_rotation_matrix(&(yaw * pitch)),
        );
        let (points, what) = cast_from(seed, &rects, &scene_from_camera);
        (points, what, scene_from_camera)
    }

    #[test]
    fn a_window_seen_askew_by_a_pitched_camera_gets_an_upright_opening() {
        let options = CropOptions::default();
        let (points, what, scene_from_camera) = window_seen_askew_scene(5);
        // A sliding sash's anchor on the glass, right of and above the window's centre; the
        // object's size is its top's height above the floor.
        let anchor = scene_from_camera.inverse() * nalgebra::Point3::new(0.25, -0.3, 2.42);
        let seeds = [[anchor.x as f32, anchor.y as f32, anchor.z as f32]];
        let region = CropRegion::plan(&seeds, [1.0, 0.15, 1.75], &points, &options);
        assert_eq!(region.walls_around.len(), 1, "{:?}", region.walls_around);
        let wall = &region.walls_around[0];
        // The rectangle's up is the scene's (the floor's normal), not the camera's −y seen
        // through the wall at a slant; its centre and sides are the opening's. Measured: up
        // 0.06° off, centre 0.5 cm from the opening's, precision 0.995, recall 0.990; with the
        // camera's −y the rectangle leaned 5.33°, its centre 3 cm low, recall 0.906.
        let up = scene_from_camera.inverse() * -Vector3::y();
        let tilt = wall.up.angle(&up).to_degrees();
        let centre = scene_from_camera * nalgebra::Point3::from(wall.centre);
        assert!(tilt < 0.5, "the rectangle's up {tilt:.2}° off the scene's");
        assert!(
            centre.x.abs() < 0.02 && (centre.y + 0.1).abs() < 0.02,
            "centre {centre:?} in the scene"
        );
        assert_the_openings_size_and_crop(&region, &points, &what, &options);
    }
}
