//! Triangle meshes with one material each: what the renderer draws.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Vector3};
use pokenet_calibration::BoardPattern;

/// Surface appearance.
#[derive(Debug, Clone)]
pub struct Material {
    /// Diffuse reflectance per channel (linear RGB, 0..1).
    pub albedo: [f32; 3],
    /// A printed pattern on a planar mesh, looked up in the mesh's local `(x, y)`.
    pub texture: Option<Texture>,
}

impl Material {
    /// A plain diffuse surface.
    #[must_use]
    pub fn diffuse(albedo: [f32; 3]) -> Self {
        Self {
            albedo,
            texture: None,
        }
    }
}

/// Reflectance of printed paper and toner (linear).
pub const PAPER_WHITE: f32 = 0.82;
/// Reflectance of black toner (linear).
pub const INK_BLACK: f32 = 0.04;

/// A printed pattern on a planar mesh. Lookups use the mesh's local coordinates.
#[derive(Debug, Clone)]
pub enum Texture {
    /// An ArUco marker in OpenCV's marker frame: centre at the origin, x right, y up on the
    /// printed face, the printed face towards +z. The black border spans `[-s/2, s/2]²`; the
    /// white quiet zone around it is part of the sticker.
    Marker {
        /// `cells²` values row by row from the top (`true` = black).
        pattern: Arc<[bool]>,
        /// Cells per side, border included.
        cells: u32,
        /// Marker side (black border outer edge) in metres.
        side_m: f32,
    },
    /// A calibration board in its board frame: x right, y down, printed face towards −z.
    Board(Arc<BoardPattern>),
}

impl Texture {
    /// Reflectance at local `(x, y)`: paper white or ink black.
    #[must_use]
    pub fn reflectance(&self, x: f32, y: f32) -> f32 {
        let black = match self {
            Texture::Marker {
                pattern,
                cells,
                side_m,
            } => {
                let half = side_m * 0.5;
                if x < -half || x >= half || y <= -half || y > half {
                    false
                } else {
                    let cell = side_m / *cells as f32;
                    let col = (((x + half) / cell) as u32).min(cells - 1);
                    let row = (((half - y) / cell) as u32).min(cells - 1);
                    pattern[(row * cells + col) as usize]
                }
            }
            Texture::Board(pattern) => pattern.is_black(f64::from(x), f64::from(y)),
        };
        if black { INK_BLACK } else { PAPER_WHITE }
    }
}

/// A triangle mesh in its local frame, counter-clockwise winding seen from outside (the front
/// face).
#[derive(Debug, Clone)]
pub struct Mesh {
    /// Vertex positions (local frame, metres).
    pub positions: Vec<Point3<f32>>,
    /// Vertex indices, counter-clockwise from the outside.
    pub triangles: Vec<[u32; 3]>,
    /// Appearance of the whole mesh.
    pub material: Material,
}

impl Mesh {
    /// An empty mesh.
    #[must_use]
    pub fn new(material: Material) -> Self {
        Self {
            positions: Vec::new(),
            triangles: Vec::new(),
            material,
        }
    }

    /// Appends another mesh's triangles, placed by `local_from_other`.
    pub fn append(&mut self, other: &Mesh, local_from_other: &Isometry3<f64>) {
        let base = self.positions.len() as u32;
        self.positions.extend(other.positions.iter().map(|p| {
            let q = local_from_other.transform_point(&p.cast::<f64>());
            q.cast::<f32>()
        }));
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
    }

    /// An axis-aligned box with the given centre and full size.
    #[must_use]
    pub fn cuboid(center: Point3<f64>, size: Vector3<f64>, material: Material) -> Self {
        let h = size / 2.0;
        let c = center;
        let corner = |sx: f64, sy: f64, sz: f64| {
            Point3::new(c.x + sx * h.x, c.y + sy * h.y, c.z + sz * h.z).cast::<f32>()
        };
        let positions = vec![
            corner(-1.0, -1.0, -1.0),
            corner(1.0, -1.0, -1.0),
            corner(1.0, 1.0, -1.0),
            corner(-1.0, 1.0, -1.0),
            corner(-1.0, -1.0, 1.0),
            corner(1.0, -1.0, 1.0),
            corner(1.0, 1.0, 1.0),
            corner(-1.0, 1.0, 1.0),
        ];
        let triangles = vec![
            [0, 2, 1],
            [0, 3, 2], // −z
            [4, 5, 6],
            [4, 6, 7], // +z
            [0, 1, 5],
            [0, 5, 4], // −y
            [2, 3, 7],
            [2, 7, 6], // +y
            [1, 2, 6],
            [1, 6, 5], // +x
            [3, 0, 4],
            [3, 4, 7], // −x
        ];
        Self {
            positions,
            triangles,
            material,
        }
    }

    /// A closed, possibly tapered cylinder along local +z from `z = 0` to `z = length`.
    #[must_use]
    pub fn cylinder(
        radius0: f64,
        radius1: f64,
        length: f64,
        segments: u32,
        material: Material,
    ) -> Self {
        let n = segments.max(3);
        let mut positions = Vec::with_capacity(2 * n as usize + 2);
        for ring in 0..2 {
            let (r, z) = if ring == 0 {
                (radius0, 0.0)
            } else {
                (radius1, length)
            };
            for i in 0..n {
                let a = std::f64::consts::TAU * f64::from(i) / f64::from(n);
                positions.push(Point3::new(r * a.cos(), r * a.sin(), z).cast::<f32>());
            }
        }
        positions.push(Point3::new(0.0, 0.0, 0.0));
        positions.push(Point3::new(0.0, 0.0, length as f32));
        let (bottom, top) = (2 * n, 2 * n + 1);
        let mut triangles = Vec::with_capacity(4 * n as usize);
        for i in 0..n {
            let j = (i + 1) % n;
            triangles.push([i, j, n + j]);
            triangles.push([i, n + j, n + i]);
            triangles.push([bottom, j, i]);
            triangles.push([top, n + i, n + j]);
        }
        Self {
            positions,
            triangles,
            material,
        }
    }

    /// A single-sided rectangle in the local plane `z = 0`, spanning `[x0, x1] × [y0, y1]`,
    /// facing +z when `faces_positive_z`, else −z.
    #[must_use]
    pub fn rectangle(
        x0: f64,
        x1: f64,
        y0: f64,
        y1: f64,
        faces_positive_z: bool,
        material: Material,
    ) -> Self {
        let positions = vec![
            Point3::new(x0, y0, 0.0).cast::<f32>(),
            Point3::new(x1, y0, 0.0).cast::<f32>(),
            Point3::new(x1, y1, 0.0).cast::<f32>(),
            Point3::new(x0, y1, 0.0).cast::<f32>(),
        ];
        let triangles = if faces_positive_z {
            vec![[0, 1, 2], [0, 2, 3]]
        } else {
            vec![[0, 2, 1], [0, 3, 2]]
        };
        Self {
            positions,
            triangles,
            material,
        }
    }

    /// Axis-aligned bounds of the vertices (local frame), or `None` for an empty mesh.
    #[must_use]
    pub fn bounds(&self) -> Option<(Point3<f32>, Point3<f32>)> {
        let first = *self.positions.first()?;
        Some(
            self.positions
                .iter()
                .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p))),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every face of a closed mesh must wind counter-clockwise seen from outside: the summed
    /// signed volume is positive and equals the box volume.
    #[test]
    fn cuboid_and_cylinder_wind_outwards() {
        let volume = |m: &Mesh| {
            m.triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = t.map(|i| m.positions[i as usize].coords.cast::<f64>());
                    a.dot(&b.cross(&c)) / 6.0
                })
                .sum::<f64>()
        };
        let b = Mesh::cuboid(
            Point3::new(0.3, -0.2, 0.5),
            Vector3::new(0.2, 0.3, 0.4),
            Material::diffuse([0.5; 3]),
        );
        assert!((volume(&b) - 0.024).abs() < 1e-6, "{}", volume(&b));
        let c = Mesh::cylinder(0.1, 0.1, 1.0, 64, Material::diffuse([0.5; 3]));
        let exact = std::f64::consts::PI * 0.01;
        assert!((volume(&c) - exact).abs() / exact < 0.01, "{}", volume(&c));
    }

    #[test]
    fn marker_texture_reads_rows_from_the_top() {
        // 3×3 cells, only the top-left cell black.
        let mut pattern = vec![false; 9];
        pattern[0] = true;
        let t = Texture::Marker {
            pattern: pattern.into(),
            cells: 3,
            side_m: 0.03,
        };
        let black = |x, y| t.reflectance(x, y) < 0.5;
        assert!(black(-0.012, 0.012));
        assert!(!black(0.012, 0.012));
        assert!(!black(-0.012, -0.012));
        assert!(!black(0.02, 0.0), "quiet zone");
    }
}
