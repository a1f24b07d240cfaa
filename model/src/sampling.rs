//! Farthest-point sampling and radius-limited k-nearest-neighbour search in plain Rust, and the
//! index tensors they give the set-abstraction layers.
//!
//! Everything here depends on point coordinates only, never on learned weights, so a frame's
//! whole sampling hierarchy (centroids and neighbours of all three set-abstraction layers) is
//! computed once, on the CPU and in parallel over frames, before the forward pass; the network
//! then gathers with these indices, which keeps the gathers differentiable.

use rayon::prelude::*;

/// Indices of `count` points chosen by farthest-point sampling, starting at point 0 (as the
/// reference CUDA kernel of PointNet++ does), so the result is deterministic.
///
/// With fewer points than `count` the indices cycle through the points.
pub fn farthest_point_sampling(points: &[[f32; 3]], count: usize) -> Vec<usize> {
    let n = points.len();
    if n == 0 || count == 0 {
        return Vec::new();
    }
    if count >= n {
        return (0..count).map(|i| i % n).collect();
    }
    let mut chosen = Vec::with_capacity(count);
    let mut nearest_sq = vec![f32::INFINITY; n];
    let mut current = 0usize;
    for _ in 0..count {
        chosen.push(current);
        let c = points[current];
        let mut best = (0usize, -1.0f32);
        for (i, (p, d)) in points.iter().zip(nearest_sq.iter_mut()).enumerate() {
            let dist = dist_sq(*p, c);
            if dist < *d {
                *d = dist;
            }
            if *d > best.1 {
                best = (i, *d);
            }
        }
        current = best.0;
    }
    chosen
}

fn dist_sq(a: [f32; 3], b: [f32; 3]) -> f32 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

/// For each query, the indices of its `k` nearest points (nearest first); neighbours farther
/// than `radius` are replaced by the nearest one, as the official implementation does.
///
/// A uniform grid of cell size `radius` finds the candidates, so the cost grows with the points
/// inside the radius rather than with all points. Ties are broken by the lower index.
pub fn radius_knn(
    points: &[[f32; 3]],
    queries: &[[f32; 3]],
    k: usize,
    radius: f32,
) -> Vec<Vec<usize>> {
    let grid = Grid::new(points, radius);
    let r_sq = radius * radius;
    queries
        .iter()
        .map(|q| {
            let mut found: Vec<(f32, usize)> = Vec::new();
            grid.for_each_near(*q, |i| {
                let d = dist_sq(points[i], *q);
                if d <= r_sq {
                    found.push((d, i));
                }
            });
            if found.is_empty() {
                // Only when the query is not one of the points: fall back to the nearest of all.
                let nearest = points
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (dist_sq(*p, *q), i))
                    .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                return nearest.map_or_else(Vec::new, |(_, i)| vec![i; k]);
            }
            let by_distance =
                |a: &(f32, usize), b: &(f32, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
            if found.len() > k {
                found.select_nth_unstable_by(k - 1, by_distance);
                found.truncate(k);
            }
            found.sort_unstable_by(by_distance);
            let nearest = found[0].1;
            let mut out: Vec<usize> = found.into_iter().map(|(_, i)| i).collect();
            out.resize(k, nearest);
            out
        })
        .collect()
}

/// A uniform grid over points, cells of one radius, so that every point within the radius of a
/// query lies in the 27 cells around the query's cell.
struct Grid {
    cell: f32,
    origin: [f32; 3],
    dims: [usize; 3],
    /// Start of each cell's run in `order` (`cells + 1` entries).
    starts: Vec<usize>,
    order: Vec<usize>,
}

impl Grid {
    fn new(points: &[[f32; 3]], cell: f32) -> Self {
        let cell = if cell.is_finite() && cell > 0.0 {
            cell
        } else {
            1.0
        };
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if points.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        // Cap the grid at 128 cells a side: beyond that a point cloud is sparse for its radius
        // and bigger cells only cost a few more candidates.
        let mut cell_size = cell;
        let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max);
        if extent / cell_size > 128.0 {
            cell_size = extent / 128.0;
        }
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / cell_size) as usize + 1);
        let cells = dims[0] * dims[1] * dims[2];
        let mut counts = vec![0usize; cells + 1];
        let index_of = |p: &[f32; 3]| {
            let c = [0, 1, 2].map(|a| (((p[a] - lo[a]) / cell_size) as usize).min(dims[a] - 1));
            (c[2] * dims[1] + c[1]) * dims[0] + c[0]
        };
        let cell_of: Vec<usize> = points.iter().map(index_of).collect();
        for &c in &cell_of {
            counts[c + 1] += 1;
        }
        for i in 0..cells {
            counts[i + 1] += counts[i];
        }
        let mut fill = counts.clone();
        let mut order = vec![0usize; points.len()];
        for (i, &c) in cell_of.iter().enumerate() {
            order[fill[c]] = i;
            fill[c] += 1;
        }
        Self {
            cell: cell_size,
            origin: lo,
            dims,
            starts: counts,
            order,
        }
    }

    fn for_each_near(&self, q: [f32; 3], mut f: impl FnMut(usize)) {
        let c = [0, 1, 2].map(|a| ((q[a] - self.origin[a]) / self.cell).floor() as i64);
        for dz in -1..=1i64 {
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    let at = [c[0] + dx, c[1] + dy, c[2] + dz];
                    if (0..3).any(|a| at[a] < 0 || at[a] >= self.dims[a] as i64) {
                        continue;
                    }
                    let idx = ((at[2] as usize * self.dims[1]) + at[1] as usize) * self.dims[0]
                        + at[0] as usize;
                    for &i in &self.order[self.starts[idx]..self.starts[idx + 1]] {
                        f(i);
                    }
                }
            }
        }
    }
}

/// The sampling of one set-abstraction layer: its centroid count, radius and neighbour count.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SamplingSpec {
    /// Centroids chosen by farthest-point sampling.
    pub centroids: usize,
    /// Neighbourhood radius (normalised units).
    pub radius: f32,
    /// Neighbours per centroid.
    pub neighbours: usize,
}

/// One frame's sampling hierarchy: for each layer, the centroids (indices into the previous
/// layer's points) and each centroid's neighbours (likewise).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameSampling {
    /// Per layer: `[centroids]` indices into the previous layer's points.
    pub centroids: Vec<Vec<usize>>,
    /// Per layer: `[centroids × neighbours]` indices into the previous layer's points.
    pub neighbours: Vec<Vec<usize>>,
}

/// Computes the sampling hierarchy of one frame.
pub fn frame_sampling(points: &[[f32; 3]], layers: &[SamplingSpec]) -> FrameSampling {
    let mut level: Vec<[f32; 3]> = points.to_vec();
    let mut centroids = Vec::with_capacity(layers.len());
    let mut neighbours = Vec::with_capacity(layers.len());
    for spec in layers {
        let chosen = farthest_point_sampling(&level, spec.centroids);
        let queries: Vec<[f32; 3]> = chosen.iter().map(|&i| level[i]).collect();
        let near = radius_knn(&level, &queries, spec.neighbours, spec.radius);
        neighbours.push(near.into_iter().flatten().collect());
        centroids.push(chosen);
        level = queries;
    }
    FrameSampling {
        centroids,
        neighbours,
    }
}

/// The sampling of many frames (in parallel), flattened into global indices for gathers over a
/// `[frames × points]` row layout: for layer `l`, `centroids[l]` has `frames × S_l` entries and
/// `neighbours[l]` has `frames × S_l × k_l`, each an index into the previous level's
/// `frames × S_{l-1}` rows.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchSampling {
    /// Per layer, global centroid indices.
    pub centroids: Vec<Vec<i64>>,
    /// Per layer, global neighbour indices.
    pub neighbours: Vec<Vec<i64>>,
}

/// Samples every frame (`frames[f]` has `points_per_frame` points) and flattens the indices.
pub fn batch_sampling(frames: &[Vec<[f32; 3]>], layers: &[SamplingSpec]) -> BatchSampling {
    let per_frame: Vec<FrameSampling> = frames
        .par_iter()
        .map(|f| frame_sampling(f, layers))
        .collect();
    let mut centroids = vec![Vec::new(); layers.len()];
    let mut neighbours = vec![Vec::new(); layers.len()];
    for (f, s) in per_frame.iter().enumerate() {
        for (l, spec) in layers.iter().enumerate() {
            let prev = if l == 0 {
                frames[f].len()
            } else {
                layers[l - 1].centroids
            };
            let base = (f * prev) as i64;
            centroids[l].extend(s.centroids[l].iter().map(|&i| base + i as i64));
            neighbours[l].extend(s.neighbours[l].iter().map(|&i| base + i as i64));
            debug_assert_eq!(s.neighbours[l].len(), spec.centroids * spec.neighbours);
        }
    }
    BatchSampling {
        centroids,
        neighbours,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.3..0.3),
                ]
            })
            .collect()
    }

    /// Farthest-point sampling written the obvious way: each step scans all chosen points.
    fn fps_brute(points: &[[f32; 3]], count: usize) -> Vec<usize> {
        let mut chosen = vec![0usize];
        while chosen.len() < count {
            let mut best = (0, -1.0f32);
            for (i, p) in points.iter().enumerate() {
                let d = chosen
                    .iter()
                    .map(|&c| dist_sq(*p, points[c]))
                    .fold(f32::INFINITY, f32::min);
                if d > best.1 {
                    best = (i, d);
                }
            }
            chosen.push(best.0);
        }
        chosen
    }

    #[test]
    fn fps_matches_brute_force() {
        let points = cloud(500, 1);
        assert_eq!(farthest_point_sampling(&points, 64), fps_brute(&points, 64));
    }

    #[test]
    fn fps_spreads_points_out() {
        // Two clusters far apart: the second pick must come from the other cluster.
        let mut points = vec![[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]];
        points.extend([[5.0, 5.0, 5.0], [5.01, 5.0, 5.0]]);
        let chosen = farthest_point_sampling(&points, 2);
        assert_eq!(chosen[0], 0);
        assert!(chosen[1] >= 3);
    }

    #[test]
    fn fps_with_fewer_points_than_asked_cycles() {
        let points = cloud(3, 2);
        assert_eq!(farthest_point_sampling(&points, 5).len(), 5);
    }

    fn knn_brute(points: &[[f32; 3]], q: [f32; 3], k: usize, radius: f32) -> Vec<usize> {
        let mut all: Vec<(f32, usize)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (dist_sq(*p, q), i))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let nearest = all[0].1;
        all.iter()
            .take(k)
            .map(|&(d, i)| if d <= radius * radius { i } else { nearest })
            .collect()
    }

    #[test]
    fn radius_knn_matches_brute_force() {
        let points = cloud(2000, 3);
        let queries: Vec<[f32; 3]> = cloud(100, 4)
            .into_iter()
            .chain(points[..50].iter().copied())
            .collect();
        for (k, radius) in [(8, 0.05), (32, 0.1), (16, 0.4), (4, 3.0)] {
            let got = radius_knn(&points, &queries, k, radius);
            for (q, g) in queries.iter().zip(&got) {
                assert_eq!(
                    g,
                    &knn_brute(&points, *q, k, radius),
                    "k {k} radius {radius}"
                );
            }
        }
    }

    #[test]
    fn batch_sampling_offsets_indices_per_frame() {
        let frames = vec![cloud(64, 5), cloud(64, 6)];
        let specs = [
            SamplingSpec {
                centroids: 16,
                radius: 0.3,
                neighbours: 4,
            },
            SamplingSpec {
                centroids: 4,
                radius: 0.6,
                neighbours: 2,
            },
        ];
        let b = batch_sampling(&frames, &specs);
        assert_eq!(b.centroids[0].len(), 32);
        assert_eq!(b.neighbours[0].len(), 2 * 16 * 4);
        assert_eq!(b.neighbours[1].len(), 2 * 4 * 2);
        assert!(b.centroids[0][16..].iter().all(|&i| (64..128).contains(&i)));
        assert!(b.neighbours[1][8..].iter().all(|&i| (16..32).contains(&i)));
        let single = frame_sampling(&frames[1], &specs);
        assert_eq!(
            b.centroids[1][4..]
                .iter()
                .map(|&i| (i - 16) as usize)
                .collect::<Vec<_>>(),
            single.centroids[1]
        );
    }
}
