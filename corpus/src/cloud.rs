//! Point clouds from depth images, and the geometric steps of the crop: voxel grids, planes
//! (RANSAC, refined by least squares), isolated outliers, connected clusters.

use std::collections::HashMap;

use nalgebra::{Matrix3, Point2, SymmetricEigen, Vector3};
use pokenet_geom::CameraIntrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::CorpusError;

/// The undistorted ray `(x/z, y/z)` of every pixel of a depth camera, row-major: a depth
/// reading `z` at pixel `i` is the point `(x·z, y·z, z)` in the camera frame. The rays come
/// from [`CameraIntrinsics::pixel_to_normalized`] (Brown–Conrady inverted), once per camera.
#[derive(Debug, Clone)]
pub struct DepthRays {
    width: usize,
    height: usize,
    rays: Vec<[f32; 2]>,
}

impl DepthRays {
    /// The rays of a camera. Pixels whose distortion cannot be inverted get no ray (their
    /// readings are dropped).
    pub fn new(intrinsics: &CameraIntrinsics) -> Result<Self, CorpusError> {
        let (w, h) = (intrinsics.width_px as usize, intrinsics.height_px as usize);
        if w == 0 || h == 0 {
            return Err(CorpusError::Settings("depth camera of size 0".into()));
        }
        let mut rays = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let n = intrinsics.pixel_to_normalized(&Point2::new(x as f64, y as f64));
                rays.push(n.map_or([f32::NAN; 2], |n| [n.x as f32, n.y as f32]));
            }
        }
        Ok(Self {
            width: w,
            height: h,
            rays,
        })
    }

    /// Image size `(width, height)`.
    #[must_use]
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// The points of a depth image (millimetres along the optical axis, 0 = none) with
    /// `min_z ≤ z < max_z`, and the pixel index of each.
    #[must_use]
    pub fn backproject(
        &self,
        depth_mm: &[u16],
        min_z_m: f64,
        max_z_m: f64,
    ) -> (Vec<[f32; 3]>, Vec<u32>) {
        let mut points = Vec::new();
        let mut pixels = Vec::new();
        let (lo, hi) = (min_z_m as f32, max_z_m as f32);
        for (i, (&d, r)) in depth_mm.iter().zip(&self.rays).enumerate() {
            if d == 0 {
                continue;
            }
            let z = f32::from(d) * 0.001;
            if z < lo || z >= hi || !r[0].is_finite() {
                continue;
            }
            points.push([r[0] * z, r[1] * z, z]);
            pixels.push(i as u32);
        }
        (points, pixels)
    }
}

/// Integer coordinates of a voxel.
pub type Voxel = (i32, i32, i32);

pub(crate) fn voxel_of(p: &[f32; 3], inv: f32) -> Voxel {
    (
        (p[0] * inv).floor() as i32,
        (p[1] * inv).floor() as i32,
        (p[2] * inv).floor() as i32,
    )
}

/// Points per voxel.
pub(crate) fn voxel_counts(points: &[[f32; 3]], voxel_m: f64) -> HashMap<Voxel, u32> {
    let inv = (1.0 / voxel_m) as f32;
    let mut counts: HashMap<Voxel, u32> = HashMap::with_capacity(points.len() / 4);
    for p in points {
        *counts.entry(voxel_of(p, inv)).or_insert(0) += 1;
    }
    counts
}

/// Which points are *not* isolated: their voxel and its 26 neighbours hold at least
/// `min_neighbours` points (the point itself included).
pub(crate) fn not_isolated(points: &[[f32; 3]], voxel_m: f64, min_neighbours: usize) -> Vec<bool> {
    let counts = voxel_counts(points, voxel_m);
    let inv = (1.0 / voxel_m) as f32;
    let mut around: HashMap<Voxel, u32> = HashMap::with_capacity(counts.len());
    let mut out = Vec::with_capacity(points.len());
    for p in points {
        let v = voxel_of(p, inv);
        let n = *around.entry(v).or_insert_with(|| {
            let mut n = 0;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        n += counts
                            .get(&(v.0 + dx, v.1 + dy, v.2 + dz))
                            .copied()
                            .unwrap_or(0);
                    }
                }
            }
            n
        });
        out.push(n as usize >= min_neighbours);
    }
    out
}

/// Connected clusters of occupied voxels (26-neighbourhood): the cluster index of every point
/// and the number of points of each cluster.
pub(crate) fn clusters(points: &[[f32; 3]], voxel_m: f64) -> (Vec<u32>, Vec<usize>) {
    let inv = (1.0 / voxel_m) as f32;
    let counts = voxel_counts(points, voxel_m);
    let mut label: HashMap<Voxel, u32> = HashMap::with_capacity(counts.len());
    let mut sizes = Vec::new();
    let mut keys: Vec<Voxel> = counts.keys().copied().collect();
    keys.sort_unstable();
    let mut stack = Vec::new();
    for start in keys {
        if label.contains_key(&start) {
            continue;
        }
        let id = sizes.len() as u32;
        let mut size = 0usize;
        label.insert(start, id);
        stack.push(start);
        while let Some(v) = stack.pop() {
            size += counts[&v] as usize;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let n = (v.0 + dx, v.1 + dy, v.2 + dz);
                        if counts.contains_key(&n) && !label.contains_key(&n) {
                            label.insert(n, id);
                            stack.push(n);
                        }
                    }
                }
            }
        }
        sizes.push(size);
    }
    let of_point = points.iter().map(|p| label[&voxel_of(p, inv)]).collect();
    (of_point, sizes)
}

/// A plane `normal · p = offset`, unit normal pointing to the camera's side, and the spread of
/// its points: depth noise grows with the square of the distance (σ = `noise_per_m2` · z²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// Unit normal, towards the camera (the origin).
    pub normal: Vector3<f64>,
    /// Offset: `normal · p` for points of the plane.
    pub offset: f64,
    /// Robust σ of its points' distances divided by z², 1/m (0 where unknown).
    pub noise_per_m2: f64,
}

impl Plane {
    /// Signed distance, positive on the camera's side.
    #[must_use]
    pub fn distance(&self, p: &[f32; 3]) -> f64 {
        self.normal.dot(&Vector3::new(
            f64::from(p[0]),
            f64::from(p[1]),
            f64::from(p[2]),
        )) - self.offset
    }

    /// Half-width of the plane's band at depth `z`: 2.5 σ of its points there.
    #[must_use]
    pub fn band_m(&self, z_m: f32) -> f64 {
        2.5 * self.noise_per_m2 * f64::from(z_m) * f64::from(z_m)
    }

    /// The least-squares plane of points (centroid and smallest eigenvector of the scatter),
    /// facing the origin.
    pub(crate) fn fit(points: &[[f32; 3]]) -> Option<Self> {
        if points.len() < 3 {
            return None;
        }
        let v = |p: &[f32; 3]| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let c: Vector3<f64> = points.iter().map(v).sum::<Vector3<f64>>() / points.len() as f64;
        let mut s = Matrix3::zeros();
        for p in points {
            let d = v(p) - c;
            s += d * d.transpose();
        }
        let eig = SymmetricEigen::new(s);
        let i = eig.eigenvalues.imin();
        let n = eig.eigenvectors.column(i).into_owned();
        Self::through(n, &c)
    }

    fn through(n: Vector3<f64>, point: &Vector3<f64>) -> Option<Self> {
        let norm = n.norm();
        if norm.is_nan() || norm <= 1e-12 {
            return None;
        }
        let mut n = n / norm;
        let mut offset = n.dot(point);
        // The camera (origin) on the positive side: n·0 − offset > 0.
        if offset > 0.0 {
            n = -n;
            offset = -offset;
        }
        Some(Self {
            normal: n,
            offset,
            noise_per_m2: 0.0,
        })
    }
}

/// A plane found by [`find_plane`] and its inliers' extent.
#[derive(Debug, Clone)]
pub(crate) struct FoundPlane {
    pub plane: Plane,
    /// Inliers among the points searched.
    pub inliers: usize,
    /// Robust extents of the inliers along the plane's two principal directions (2nd–98th
    /// percentile), larger first, metres.
    pub extent_m: [f64; 2],
}

/// The plane with the most inliers (within `distance_m`) by RANSAC over `iterations` random
/// triples whose plane `accept` takes, refined by least squares on its inliers. Deterministic
/// for a seed.
pub(crate) fn find_plane(
    points: &[[f32; 3]],
    distance_m: f64,
    iterations: usize,
    seed: u64,
    accept: &dyn Fn(&Plane) -> bool,
) -> Option<FoundPlane> {
    find_plane_seen_through(points, distance_m, 0.0, iterations, seed, accept)
}

/// [`find_plane`] for a surface nothing is seen through: a hypothesis scores its inliers less
/// the points up to `behind_m` behind it (beyond twice `distance_m`), which it would hide if it
/// were there. A plane cutting at a slant through two layers — a thin object's top and the
/// support under it — has the lower layer's near part behind it and loses to the layer itself.
/// With `behind_m` = 0 it is plain RANSAC.
pub(crate) fn find_plane_seen_through(
    points: &[[f32; 3]],
    distance_m: f64,
    behind_m: f64,
    iterations: usize,
    seed: u64,
    accept: &dyn Fn(&Plane) -> bool,
) -> Option<FoundPlane> {
    if points.len() < 3 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v = |p: &[f32; 3]| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    let score = |plane: &Plane| {
        let mut n = 0i64;
        for p in points {
            let d = plane.distance(p);
            if d.abs() < distance_m {
                n += 1;
            } else if d < -2.0 * distance_m && d > -behind_m {
                n -= 1;
            }
        }
        n
    };
    let mut best: Option<(i64, Plane)> = None;
    for _ in 0..iterations {
        let [a, b, c] = [0; 3].map(|_| v(&points[rng.random_range(0..points.len())]));
        let Some(plane) = Plane::through((b - a).cross(&(c - a)), &a) else {
            continue;
        };
        if !accept(&plane) {
            continue;
        }
        let n = score(&plane);
        if best.as_ref().is_none_or(|(m, _)| n > *m) {
            best = Some((n, plane));
        }
    }
    let (_, mut plane) = best?;
    // Two rounds of least squares on the inliers.
    for _ in 0..2 {
        let inliers: Vec<[f32; 3]> = points
            .iter()
            .filter(|p| plane.distance(p).abs() < distance_m)
            .copied()
            .collect();
        plane = Plane::fit(&inliers)?;
    }
    // Noise: robust σ of |d| / z² over the points near the plane.
    let mut scaled: Vec<f64> = points
        .iter()
        .filter_map(|p| {
            let d = plane.distance(p).abs();
            (d < 3.0 * distance_m).then(|| d / f64::from(p[2] * p[2]).max(1e-6))
        })
        .collect();
    scaled.sort_by(f64::total_cmp);
    plane.noise_per_m2 = scaled.get(scaled.len() / 2).map_or(0.0, |m| 1.4826 * m);
    let inliers: Vec<Vector3<f64>> = points
        .iter()
        .filter(|p| plane.distance(p).abs() < distance_m)
        .map(v)
        .collect();
    Some(FoundPlane {
        plane,
        inliers: inliers.len(),
        extent_m: extents_in_plane(&inliers, &plane.normal),
    })
}

/// Robust extents (2nd–98th percentile ranges) of points along the two principal directions
/// of their spread across `normal`, larger first.
fn extents_in_plane(points: &[Vector3<f64>], normal: &Vector3<f64>) -> [f64; 2] {
    if points.len() < 3 {
        return [0.0; 2];
    }
    let c: Vector3<f64> = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let helper = if normal.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = normal.cross(&helper).normalize();
    let w = normal.cross(&u);
    let mut s = nalgebra::Matrix2::zeros();
    let uv: Vec<nalgebra::Vector2<f64>> = points
        .iter()
        .map(|p| nalgebra::Vector2::new((p - c).dot(&u), (p - c).dot(&w)))
        .collect();
    for q in &uv {
        s += q * q.transpose();
    }
    let eig = SymmetricEigen::new(s);
    let mut out = [0.0; 2];
    for (k, o) in out.iter_mut().enumerate() {
        let dir = eig.eigenvectors.column(k).into_owned();
        let mut t: Vec<f64> = uv.iter().map(|q| q.dot(&dir)).collect();
        t.sort_by(f64::total_cmp);
        let at = |f: f64| t[((t.len() - 1) as f64 * f).round() as usize];
        *o = at(0.98) - at(0.02);
    }
    if out[0] < out[1] {
        out.swap(0, 1);
    }
    out
}

/// One point per occupied voxel (the first one seen), for faster plane search.
pub(crate) fn voxel_downsample(points: &[[f32; 3]], voxel_m: f64) -> Vec<[f32; 3]> {
    let inv = (1.0 / voxel_m) as f32;
    let mut seen = std::collections::HashSet::with_capacity(points.len() / 4);
    points
        .iter()
        .filter(|p| seen.insert(voxel_of(p, inv)))
        .copied()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_back_project_through_the_distortion_as_the_camera_projects() {
        let k = CameraIntrinsics::new(
            64,
            48,
            60.0,
            61.0,
            31.2,
            23.7,
            pokenet_geom::BrownConrady::from_slice(&[-0.2, 0.05, 0.001, -0.002, 0.0]).unwrap(),
        )
        .unwrap();
        let rays = DepthRays::new(&k).unwrap();
        let depth = vec![1500u16; 64 * 48];
        let (points, pixels) = rays.backproject(&depth, 0.1, 5.0);
        assert_eq!(points.len(), 64 * 48);
        for (p, &i) in points.iter().zip(&pixels).step_by(97) {
            let q = k
                .project(&nalgebra::Point3::new(
                    f64::from(p[0]),
                    f64::from(p[1]),
                    f64::from(p[2]),
                ))
                .unwrap();
            let (x, y) = ((i % 64) as f64, (i / 64) as f64);
            assert!(
                (q.x - x).abs() < 1e-3 && (q.y - y).abs() < 1e-3,
                "{q} vs {x} {y}"
            );
        }
    }

    #[test]
    fn ransac_finds_the_floor_under_clutter_and_its_extent() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut pts = Vec::new();
        for _ in 0..3000 {
            // A floor 1 m below the camera, 2 m × 1 m.
            pts.push([
                rng.random_range(-1.0..1.0f32),
                1.0 + rng.random_range(-0.003..0.003f32),
                rng.random_range(1.0..2.0f32),
            ]);
        }
        for _ in 0..1000 {
            pts.push([
                rng.random_range(-0.2..0.2f32),
                rng.random_range(0.3..0.9f32),
                rng.random_range(1.3..1.5f32),
            ]);
        }
        let f = find_plane(&pts, 0.01, 200, 3, &|_| true).unwrap();
        assert!(f.plane.normal.y < -0.999, "{:?}", f.plane);
        assert!((f.plane.offset + 1.0).abs() < 0.002, "{:?}", f.plane);
        assert!(f.inliers >= 3000);
        assert!(
            (f.extent_m[0] - 1.92).abs() < 0.05 && (f.extent_m[1] - 0.96).abs() < 0.05,
            "{:?}",
            f.extent_m
        );
    }

    #[test]
    fn clusters_and_isolated_points() {
        let mut pts = Vec::new();
        for i in 0..100 {
            pts.push([i as f32 * 0.005, 0.0, 1.0]);
        }
        for i in 0..50 {
            pts.push([1.0 + i as f32 * 0.005, 0.0, 1.0]);
        }
        pts.push([0.5, 0.5, 1.0]);
        let (of, sizes) = clusters(&pts, 0.02);
        assert_eq!(sizes.len(), 3);
        assert_eq!(sizes[of[0] as usize], 100);
        assert_eq!(sizes[of[120] as usize], 50);
        let keep = not_isolated(&pts, 0.02, 3);
        assert!(keep[..150].iter().all(|&k| k));
        assert!(!keep[150]);
    }
}
