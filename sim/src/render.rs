//! The renderer: visibility by z-buffer rasterisation in an ideal pinhole image, shading by exact
//! ray–plane intersection for every pixel of the *distorted* image.
//!
//! 1. Every triangle is moved into the camera frame, clipped at the near plane and rasterised
//!    into a pinhole image with the camera's focal lengths that covers the undistorted field of
//!    view ("ideal grid"). Each ideal pixel keeps the nearest triangle.
//! 2. Every output pixel has a precomputed undistorted ray (through the Brown–Conrady model). Its
//!    triangle is read from the ideal grid, and the ray is intersected exactly with that
//!    triangle's plane: depth, incidence angle and printed patterns are therefore exact for the
//!    true (distorted) camera, not interpolated.
//! 3. Pixels on a printed pattern (markers, boards) are supersampled `S × S` inside the pixel,
//!    so printed edges are anti-aliased at their true sub-pixel position.

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use pokenet_geom::CameraIntrinsics;
use rayon::prelude::*;

use crate::mesh::Mesh;

/// Label of pixels that see nothing.
pub const LABEL_NONE: u16 = 0;
/// Label of the room: floor, walls, tables.
pub const LABEL_ENVIRONMENT: u16 = 1;
/// Label of the demonstrator's hand and forearm.
pub const LABEL_HAND: u16 = 2;
/// Label of a calibration board.
pub const LABEL_BOARD: u16 = 3;
/// Label of object link `i` is `LABEL_LINK0 + i`.
pub const LABEL_LINK0: u16 = 10;

const NO_TRIANGLE: u32 = u32::MAX;
const NEAR_M: f32 = 0.05;
const BAND_ROWS: usize = 16;

/// One mesh placed in the world.
#[derive(Debug, Clone, Copy)]
pub struct SceneItem<'a> {
    /// The mesh, in its local frame.
    pub mesh: &'a Mesh,
    /// Where it is.
    pub world_from_local: Isometry3<f64>,
    /// What the label image says for its pixels.
    pub label: u16,
}

/// Lighting of a frame.
#[derive(Debug, Clone, Copy)]
pub struct Lighting {
    /// Unit direction *towards* the key light, world frame.
    pub to_light_in_world: Vector3<f64>,
    /// Key light irradiance (1 ≈ a well-lit lab).
    pub key: f32,
    /// Ambient (sky and bounce) light.
    pub ambient: f32,
}

impl Default for Lighting {
    fn default() -> Self {
        Self {
            to_light_in_world: Vector3::new(0.3, -0.5, 0.8).normalize(),
            key: 0.75,
            ambient: 0.35,
        }
    }
}

/// What to produce.
#[derive(Debug, Clone, Copy)]
pub struct RenderOptions {
    /// Linear radiance per pixel (for colour cameras).
    pub radiance: bool,
    /// Depth and incidence per pixel (for depth cameras).
    pub depth: bool,
    /// Supersampling per side on printed patterns (1 = off).
    pub supersample: u32,
}

/// One rendered view, row-major, `width × height`.
#[derive(Debug, Clone, Default)]
pub struct RenderedView {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Linear RGB radiance (empty unless asked for).
    pub radiance: Vec<[f32; 3]>,
    /// Distance along the optical axis in metres, 0 where nothing is seen (empty unless asked).
    pub depth_m: Vec<f32>,
    /// |cos| of the angle between the ray and the surface normal (empty unless depth asked).
    pub incidence_cos: Vec<f32>,
    /// What each pixel sees ([`LABEL_NONE`], [`LABEL_ENVIRONMENT`], …).
    pub labels: Vec<u16>,
}

#[derive(Debug, Clone, Copy)]
struct Tri {
    sx: [f32; 3],
    sy: [f32; 3],
    iz: [f32; 3],
    /// Unit normal (camera frame), towards the camera.
    n: Vector3<f32>,
    /// Plane offset: `n · p = d` for points on the triangle.
    d: f32,
    item: u32,
    /// Flat-shaded radiance of an unprinted point (albedo × irradiance).
    color: [f32; 3],
}

#[derive(Debug, Clone, Copy)]
struct ItemShading {
    label: u16,
    /// For textured items: maps camera-frame points to the mesh's local frame.
    local_from_camera: Option<Isometry3<f32>>,
    textured: bool,
}

/// A renderer for one camera. Holds the per-pixel rays and scratch buffers, so rendering many
/// frames allocates nothing.
#[derive(Debug, Clone)]
pub struct CameraRenderer {
    intrinsics: CameraIntrinsics,
    width: usize,
    height: usize,
    /// Undistorted normalised ray `(x/z, y/z)` of each output pixel.
    rays: Vec<[f32; 2]>,
    /// Ideal-grid index of each output pixel (nearest ideal pixel).
    ideal_index: Vec<u32>,
    ideal_w: usize,
    ideal_h: usize,
    ideal_cx: f32,
    ideal_cy: f32,
    fx: f32,
    fy: f32,
    ideal_tri: Vec<u32>,
    ideal_iz: Vec<f32>,
    tris: Vec<Tri>,
}

impl CameraRenderer {
    /// Precomputes the rays of every pixel. Fails when the distortion cannot be inverted over
    /// the image (a lens model that folds over).
    pub fn new(intrinsics: &CameraIntrinsics) -> Result<Self, String> {
        let width = intrinsics.width_px as usize;
        let height = intrinsics.height_px as usize;
        // Exact rays on a grid every `GRID` pixels, bilinear in between: the lens model is
        // smooth, so the interpolation error stays below 1e-3 px, at 1/16 of the cost.
        const GRID: usize = 4;
        let gw = (width - 1).div_ceil(GRID) + 1;
        let gh = (height - 1).div_ceil(GRID) + 1;
        let nodes: Vec<[f64; 2]> = (0..gh)
            .into_par_iter()
            .flat_map_iter(|gy| {
                (0..gw).map(move |gx| {
                    intrinsics
                        .pixel_to_normalized(&Point2::new((gx * GRID) as f64, (gy * GRID) as f64))
                        .map(|n| [n.x, n.y])
                })
            })
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| {
                format!(
                    "the distortion {:?} cannot be inverted over the {width}x{height} image",
                    intrinsics.distortion
                )
            })?;
        let rays: Vec<[f32; 2]> = (0..height)
            .into_par_iter()
            .flat_map_iter(|y| {
                let gy = (y / GRID).min(gh - 2);
                let ty = (y - gy * GRID) as f64 / GRID as f64;
                let nodes = &nodes;
                (0..width).map(move |x| {
                    let gx = (x / GRID).min(gw - 2);
                    let tx = (x - gx * GRID) as f64 / GRID as f64;
                    let at = |i: usize, j: usize| nodes[j * gw + i];
                    let (a, b, c, d) = (
                        at(gx, gy),
                        at(gx + 1, gy),
                        at(gx, gy + 1),
                        at(gx + 1, gy + 1),
                    );
                    let lerp = |k: usize| {
                        let top = a[k] + (b[k] - a[k]) * tx;
                        let bottom = c[k] + (d[k] - c[k]) * tx;
                        (top + (bottom - top) * ty) as f32
                    };
                    [lerp(0), lerp(1)]
                })
            })
            .collect();
        // Folding check: rays must be monotonic along rows and columns.
        for y in 0..height {
            for x in 1..width {
                if rays[y * width + x][0] <= rays[y * width + x - 1][0] {
                    return Err(format!(
                        "the distortion {:?} folds over at pixel ({x}, {y})",
                        intrinsics.distortion
                    ));
                }
            }
        }
        let (mut lo_x, mut lo_y, mut hi_x, mut hi_y) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for r in &rays {
            lo_x = lo_x.min(r[0]);
            hi_x = hi_x.max(r[0]);
            lo_y = lo_y.min(r[1]);
            hi_y = hi_y.max(r[1]);
        }
        let fx = intrinsics.fx as f32;
        let fy = intrinsics.fy as f32;
        let ideal_cx = -lo_x * fx + 2.0;
        let ideal_cy = -lo_y * fy + 2.0;
        let ideal_w = ((hi_x - lo_x) * fx).ceil() as usize + 5;
        let ideal_h = ((hi_y - lo_y) * fy).ceil() as usize + 5;
        if ideal_w > 4 * width || ideal_h > 4 * height {
            return Err(format!(
                "the distortion {:?} widens the field of view more than 4x",
                intrinsics.distortion
            ));
        }
        let ideal_index = rays
            .iter()
            .map(|r| {
                let u = (r[0] * fx + ideal_cx).round() as usize;
                let v = (r[1] * fy + ideal_cy).round() as usize;
                (v.min(ideal_h - 1) * ideal_w + u.min(ideal_w - 1)) as u32
            })
            .collect();
        Ok(Self {
            intrinsics: *intrinsics,
            width,
            height,
            rays,
            ideal_index,
            ideal_w,
            ideal_h,
            ideal_cx,
            ideal_cy,
            fx,
            fy,
            ideal_tri: vec![NO_TRIANGLE; ideal_w * ideal_h],
            ideal_iz: vec![0.0; ideal_w * ideal_h],
            tris: Vec::new(),
        })
    }

    /// The camera model this renderer draws for.
    #[must_use]
    pub fn intrinsics(&self) -> &CameraIntrinsics {
        &self.intrinsics
    }

    /// The undistorted ray `(x/z, y/z)` of pixel `(x, y)`.
    #[must_use]
    pub fn ray(&self, x: usize, y: usize) -> [f32; 2] {
        self.rays[y * self.width + x]
    }

    /// Renders the scene seen from a camera at `world_from_camera`.
    pub fn render(
        &mut self,
        items: &[SceneItem<'_>],
        world_from_camera: &Isometry3<f64>,
        lighting: &Lighting,
        options: &RenderOptions,
        out: &mut RenderedView,
    ) {
        let camera_from_world = world_from_camera.inverse();
        let to_light = (camera_from_world * lighting.to_light_in_world).cast::<f32>();
        let shading = self.prepare(items, &camera_from_world, &to_light, lighting);
        self.rasterise();
        self.shade(items, &shading, options, out);
    }

    fn prepare(
        &mut self,
        items: &[SceneItem<'_>],
        camera_from_world: &Isometry3<f64>,
        to_light: &Vector3<f32>,
        lighting: &Lighting,
    ) -> Vec<ItemShading> {
        self.tris.clear();
        let mut shading = Vec::with_capacity(items.len());
        let (fx, fy, cx, cy) = (self.fx, self.fy, self.ideal_cx, self.ideal_cy);
        let mut cam_pts: Vec<Point3<f32>> = Vec::new();
        for (item_index, item) in items.iter().enumerate() {
            let camera_from_local = camera_from_world * item.world_from_local;
            let textured = item.mesh.material.texture.is_some();
            shading.push(ItemShading {
                label: item.label,
                local_from_camera: textured.then(|| camera_from_local.inverse().cast::<f32>()),
                textured,
            });
            let m = camera_from_local.cast::<f32>();
            cam_pts.clear();
            cam_pts.extend(item.mesh.positions.iter().map(|p| m.transform_point(p)));
            for t in &item.mesh.triangles {
                let [a, b, c] = t.map(|i| cam_pts[i as usize]);
                let n = (b - a).cross(&(c - a));
                let norm = n.norm();
                // Back faces and degenerate triangles are invisible.
                if norm < 1e-12 || n.dot(&a.coords) >= 0.0 {
                    continue;
                }
                let n = n / norm;
                let d = n.dot(&a.coords);
                // Flat Lambert shading: visible faces have their outward normal towards the
                // camera; the key light lights them where it is on the same side.
                let irradiance = lighting.ambient + lighting.key * n.dot(to_light).max(0.0);
                let albedo = item.mesh.material.albedo;
                let color = albedo.map(|a| a * irradiance);
                let mut poly = [Point3::origin(); 4];
                let count = clip_near(&[a, b, c], &mut poly);
                for k in 1..count.saturating_sub(1) {
                    let v = [poly[0], poly[k], poly[k + 1]];
                    let mut tri = Tri {
                        sx: [0.0; 3],
                        sy: [0.0; 3],
                        iz: [0.0; 3],
                        n,
                        d,
                        item: item_index as u32,
                        color,
                    };
                    for (j, p) in v.iter().enumerate() {
                        let iz = 1.0 / p.z;
                        tri.sx[j] = p.x * iz * fx + cx;
                        tri.sy[j] = p.y * iz * fy + cy;
                        tri.iz[j] = iz;
                    }
                    self.tris.push(tri);
                }
            }
        }
        shading
    }

    fn rasterise(&mut self) {
        let w = self.ideal_w;
        let h = self.ideal_h;
        let tris = &self.tris;
        // Bin triangles by the bands their rows touch.
        let bands = h.div_ceil(BAND_ROWS);
        let mut bins: Vec<Vec<u32>> = vec![Vec::new(); bands];
        for (i, t) in tris.iter().enumerate() {
            let lo = t.sy.iter().copied().fold(f32::MAX, f32::min).max(0.0);
            let hi = t.sy.iter().copied().fold(f32::MIN, f32::max);
            if hi < 0.0 || lo > (h - 1) as f32 {
                continue;
            }
            let b0 = (lo.ceil() as usize) / BAND_ROWS;
            let b1 = ((hi.floor().max(0.0) as usize).min(h - 1)) / BAND_ROWS;
            for bin in &mut bins[b0..=b1.max(b0)] {
                bin.push(i as u32);
            }
        }
        self.ideal_tri
            .par_chunks_mut(w * BAND_ROWS)
            .zip(self.ideal_iz.par_chunks_mut(w * BAND_ROWS))
            .zip(bins.par_iter())
            .enumerate()
            .for_each(|(band, ((ids, izs), bin))| {
                ids.fill(NO_TRIANGLE);
                izs.fill(0.0);
                let y0 = band * BAND_ROWS;
                let rows = ids.len() / w;
                for &ti in bin {
                    raster_triangle(&tris[ti as usize], ti, y0, rows, w, ids, izs);
                }
            });
    }

    fn shade(
        &self,
        items: &[SceneItem<'_>],
        shading: &[ItemShading],
        options: &RenderOptions,
        out: &mut RenderedView,
    ) {
        let (w, h) = (self.width, self.height);
        out.width = w;
        out.height = h;
        let n = w * h;
        out.labels.resize(n, 0);
        if options.radiance {
            out.radiance.resize(n, [0.0; 3]);
        } else {
            out.radiance.clear();
        }
        if options.depth {
            out.depth_m.resize(n, 0.0);
            out.incidence_cos.resize(n, 0.0);
        } else {
            out.depth_m.clear();
            out.incidence_cos.clear();
        }
        let ss = options.supersample.max(1);
        let ctx = ShadeCtx {
            r: self,
            items,
            shading,
            ss,
        };
        let want_radiance = options.radiance;
        let want_depth = options.depth;
        let mut radiance_rows: Vec<&mut [[f32; 3]]> = if want_radiance {
            out.radiance.chunks_mut(w).collect()
        } else {
            (0..h).map(|_| <&mut [[f32; 3]]>::default()).collect()
        };
        let mut depth_rows: Vec<(&mut [f32], &mut [f32])> = if want_depth {
            out.depth_m
                .chunks_mut(w)
                .zip(out.incidence_cos.chunks_mut(w))
                .collect()
        } else {
            (0..h)
                .map(|_| (<&mut [f32]>::default(), <&mut [f32]>::default()))
                .collect()
        };
        out.labels
            .par_chunks_mut(w)
            .zip(radiance_rows.par_iter_mut())
            .zip(depth_rows.par_iter_mut())
            .enumerate()
            .for_each(|(y, ((labels, radiance), (depth, incidence)))| {
                if want_radiance {
                    ctx.shade_radiance_row(y, labels, radiance);
                }
                if want_depth {
                    ctx.shade_depth_row(y, labels, depth, incidence);
                }
            });
    }
}

struct ShadeCtx<'a> {
    r: &'a CameraRenderer,
    items: &'a [SceneItem<'a>],
    shading: &'a [ItemShading],
    ss: u32,
}

/// Radiance of pixels that see nothing (a dim, distant room).
const BACKGROUND: [f32; 3] = [0.05, 0.05, 0.06];

impl ShadeCtx<'_> {
    /// Colour: flat-shaded triangles, printed patterns sampled on their exact rays.
    #[inline(never)]
    fn shade_radiance_row(&self, y: usize, labels: &mut [u16], radiance: &mut [[f32; 3]]) {
        let r = self.r;
        let row = y * r.width;
        for x in 0..r.width {
            let ti = r.ideal_tri[r.ideal_index[row + x] as usize];
            if ti == NO_TRIANGLE {
                labels[x] = LABEL_NONE;
                radiance[x] = BACKGROUND;
                continue;
            }
            let tri = &r.tris[ti as usize];
            let sh = &self.shading[tri.item as usize];
            labels[x] = sh.label;
            radiance[x] = if sh.textured {
                let reflect = self.printed_reflectance(x, y, tri, sh);
                tri.color.map(|c| c * reflect)
            } else {
                tri.color
            };
        }
    }

    /// Depth: the exact ray–plane intersection of every pixel's ray with its triangle.
    #[inline(never)]
    fn shade_depth_row(
        &self,
        y: usize,
        labels: &mut [u16],
        depth: &mut [f32],
        incidence: &mut [f32],
    ) {
        let r = self.r;
        let row = y * r.width;
        for x in 0..r.width {
            let ideal = r.ideal_index[row + x] as usize;
            let ti = r.ideal_tri[ideal];
            if ti == NO_TRIANGLE {
                labels[x] = LABEL_NONE;
                depth[x] = 0.0;
                incidence[x] = 0.0;
                continue;
            }
            let tri = &r.tris[ti as usize];
            let [rx, ry] = r.rays[row + x];
            let ray = Vector3::new(rx, ry, 1.0);
            let denom = tri.n.dot(&ray);
            let raster_z = 1.0 / r.ideal_iz[ideal];
            let mut z = if denom < -1e-6 {
                tri.d / denom
            } else {
                raster_z
            };
            // The nearest ideal pixel can belong to a triangle the exact ray just misses (at
            // silhouettes); then the plane's extension is meaningless and the raster depth is
            // used.
            if z.is_nan() || z <= NEAR_M || (z - raster_z).abs() > 0.02 * raster_z {
                z = raster_z;
            }
            labels[x] = self.shading[tri.item as usize].label;
            depth[x] = z;
            incidence[x] = (-denom / ray.norm()).clamp(0.0, 1.0);
        }
    }

    /// Mean printed reflectance over `ss × ss` samples inside the pixel, each on its exact ray.
    fn printed_reflectance(&self, x: usize, y: usize, tri: &Tri, sh: &ItemShading) -> f32 {
        let r = self.r;
        let texture = self.items[tri.item as usize]
            .mesh
            .material
            .texture
            .as_ref()
            .expect("textured item has a texture");
        let local_from_camera = sh
            .local_from_camera
            .expect("textured item has a local frame");
        let [rx, ry] = r.rays[y * r.width + x];
        let hit = |sx: f32, sy: f32| {
            let ray = Vector3::new(sx, sy, 1.0);
            let denom = tri.n.dot(&ray);
            if denom < -1e-6 {
                let z = tri.d / denom;
                let p = local_from_camera.transform_point(&Point3::new(sx * z, sy * z, z));
                texture.reflectance(p.x, p.y)
            } else {
                texture.reflectance(f32::MAX, f32::MAX)
            }
        };
        if self.ss == 1 {
            return hit(rx, ry);
        }
        // Ray derivatives by central differences of the ray map (the map is smooth).
        let xl = x.saturating_sub(1);
        let xr = (x + 1).min(r.width - 1);
        let yu = y.saturating_sub(1);
        let yd = (y + 1).min(r.height - 1);
        let dx_span = (xr - xl) as f32;
        let dy_span = (yd - yu) as f32;
        let a = r.rays[y * r.width + xr];
        let b = r.rays[y * r.width + xl];
        let c = r.rays[yd * r.width + x];
        let d = r.rays[yu * r.width + x];
        let drdx = [(a[0] - b[0]) / dx_span, (a[1] - b[1]) / dx_span];
        let drdy = [(c[0] - d[0]) / dy_span, (c[1] - d[1]) / dy_span];
        let n = self.ss;
        let mut sum = 0.0;
        for j in 0..n {
            let oy = (j as f32 + 0.5) / n as f32 - 0.5;
            for i in 0..n {
                let ox = (i as f32 + 0.5) / n as f32 - 0.5;
                sum += hit(
                    rx + drdx[0] * ox + drdy[0] * oy,
                    ry + drdx[1] * ox + drdy[1] * oy,
                );
            }
        }
        sum / (n * n) as f32
    }
}

/// Clips a triangle against `z ≥ NEAR_M`; returns the vertex count of the polygon (0, 3 or 4).
fn clip_near(v: &[Point3<f32>; 3], out: &mut [Point3<f32>; 4]) -> usize {
    let mut count = 0;
    for i in 0..3 {
        let a = v[i];
        let b = v[(i + 1) % 3];
        let a_in = a.z >= NEAR_M;
        let b_in = b.z >= NEAR_M;
        if a_in {
            out[count] = a;
            count += 1;
        }
        if a_in != b_in {
            let t = (NEAR_M - a.z) / (b.z - a.z);
            out[count] = a + (b - a) * t;
            count += 1;
        }
    }
    count
}

/// Rasterises one triangle into rows `y0 .. y0 + rows` of the ideal grid.
#[inline(never)]
fn raster_triangle(
    t: &Tri,
    ti: u32,
    y0: usize,
    rows: usize,
    w: usize,
    ids: &mut [u32],
    izs: &mut [f32],
) {
    let (ax, ay) = (t.sx[0], t.sy[0]);
    let (mut bx, mut by, mut cx, mut cy) = (t.sx[1], t.sy[1], t.sx[2], t.sy[2]);
    let (iza, mut izb, mut izc) = (t.iz[0], t.iz[1], t.iz[2]);
    let mut area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax);
    if area.abs() < 1e-9 {
        return;
    }
    if area < 0.0 {
        std::mem::swap(&mut bx, &mut cx);
        std::mem::swap(&mut by, &mut cy);
        std::mem::swap(&mut izb, &mut izc);
        area = -area;
    }
    let min_x = ax.min(bx).min(cx).ceil().max(0.0) as i64;
    let max_x = (ax.max(bx).max(cx).floor() as i64).min(w as i64 - 1);
    let band_lo = y0 as i64;
    let band_hi = (y0 + rows) as i64 - 1;
    let min_y = (ay.min(by).min(cy).ceil() as i64).max(band_lo);
    let max_y = (ay.max(by).max(cy).floor() as i64).min(band_hi);
    if min_x > max_x || min_y > max_y {
        return;
    }
    let inv_area = 1.0 / area;
    // Edge functions, each linear in x along a row: w(x) = w(x0) + dw · (x − x0).
    let e = |x0: f32, y0: f32, x1: f32, y1: f32, px: f32, py: f32| {
        (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)
    };
    let dwa = -(cy - by);
    let dwb = -(ay - cy);
    let dwc = -(by - ay);
    for py in min_y..=max_y {
        let fy = py as f32;
        let fx0 = min_x as f32;
        let wa0 = e(bx, by, cx, cy, fx0, fy);
        let wb0 = e(cx, cy, ax, ay, fx0, fy);
        let wc0 = e(ax, ay, bx, by, fx0, fy);
        // The span of x where all three are ≥ 0, found per edge instead of per pixel.
        let mut lo = 0.0f32;
        let mut hi = (max_x - min_x) as f32;
        let mut empty = false;
        for (w0, dw) in [(wa0, dwa), (wb0, dwb), (wc0, dwc)] {
            if dw > 0.0 {
                lo = lo.max((-w0 / dw).ceil());
            } else if dw < 0.0 {
                hi = hi.min((w0 / -dw).floor());
            } else if w0 < 0.0 {
                empty = true;
            }
        }
        if empty || lo > hi {
            continue;
        }
        let row = (py as usize - y0) * w;
        let (lo, hi) = (lo as i64, hi as i64);
        let iz_at = |k: f32| {
            let wa = wa0 + dwa * k;
            let wb = wb0 + dwb * k;
            let wc = wc0 + dwc * k;
            (wa * iza + wb * izb + wc * izc) * inv_area
        };
        let iz0 = iz_at(lo as f32);
        let diz = (dwa * iza + dwb * izb + dwc * izc) * inv_area;
        for k in lo..=hi {
            let iz = iz0 + diz * (k - lo) as f32;
            let idx = row + (min_x + k) as usize;
            if iz > izs[idx] {
                izs[idx] = iz;
                ids[idx] = ti;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Material;
    use pokenet_geom::BrownConrady;

    fn camera() -> CameraIntrinsics {
        CameraIntrinsics::new(
            320,
            240,
            300.0,
            300.0,
            159.5,
            119.5,
            BrownConrady {
                k1: 0.08,
                k2: -0.1,
                p1: 0.001,
                p2: 0.0,
                k3: 0.0,
            },
        )
        .unwrap()
    }

    /// A wall facing the camera: every pixel's depth is the exact ray–plane intersection.
    #[test]
    fn depth_of_a_plane_is_exact_through_distortion() {
        let intr = camera();
        let mut r = CameraRenderer::new(&intr).unwrap();
        // A tilted plane 1.5 m ahead: big enough to fill the view.
        let wall = Mesh::rectangle(-5.0, 5.0, -5.0, 5.0, false, Material::diffuse([0.5; 3]));
        let world_from_wall =
            Isometry3::new(Vector3::new(0.0, 0.0, 1.5), Vector3::new(0.3, 0.2, 0.0));
        let items = [SceneItem {
            mesh: &wall,
            world_from_local: world_from_wall,
            label: 7,
        }];
        let mut out = RenderedView::default();
        r.render(
            &items,
            &Isometry3::identity(),
            &Lighting::default(),
            &RenderOptions {
                radiance: true,
                depth: true,
                supersample: 1,
            },
            &mut out,
        );
        let n = world_from_wall.rotation * Vector3::z();
        let p0 = world_from_wall.translation.vector;
        let mut worst = 0.0f64;
        for y in 0..240 {
            for x in 0..320 {
                let z = f64::from(out.depth_m[y * 320 + x]);
                assert!(z > 0.0, "pixel ({x}, {y}) sees nothing");
                let p = intr
                    .backproject(&Point2::new(x as f64, y as f64), z)
                    .unwrap();
                worst = worst.max((p.coords - p0).dot(&n).abs());
                assert_eq!(out.labels[y * 320 + x], 7);
            }
        }
        assert!(worst < 1e-5, "worst distance to the plane {worst} m");
    }

    /// A nearer box occludes a farther one.
    #[test]
    fn nearer_surfaces_occlude() {
        let intr = camera();
        let mut r = CameraRenderer::new(&intr).unwrap();
        let far = Mesh::cuboid(
            Point3::new(0.0, 0.0, 3.0),
            Vector3::new(2.0, 2.0, 0.1),
            Material::diffuse([0.2; 3]),
        );
        let near = Mesh::cuboid(
            Point3::new(0.0, 0.0, 1.0),
            Vector3::new(0.1, 0.1, 0.1),
            Material::diffuse([0.9; 3]),
        );
        let items = [
            SceneItem {
                mesh: &far,
                world_from_local: Isometry3::identity(),
                label: 20,
            },
            SceneItem {
                mesh: &near,
                world_from_local: Isometry3::identity(),
                label: 21,
            },
        ];
        let mut out = RenderedView::default();
        let opts = RenderOptions {
            radiance: false,
            depth: true,
            supersample: 1,
        };
        r.render(
            &items,
            &Isometry3::identity(),
            &Lighting::default(),
            &opts,
            &mut out,
        );
        let centre = 120 * 320 + 160;
        assert_eq!(out.labels[centre], 21);
        assert!(
            (out.depth_m[centre] - 0.95).abs() < 1e-4,
            "{}",
            out.depth_m[centre]
        );
        let side = 120 * 320 + 200;
        assert_eq!(out.labels[side], 20);
        assert!((out.depth_m[side] - 2.95).abs() < 1e-3);
    }

    #[test]
    fn triangles_crossing_the_camera_plane_are_clipped() {
        let intr = camera();
        let mut r = CameraRenderer::new(&intr).unwrap();
        // A floor under the camera that extends behind it.
        // Local +z turns into −y (up in the OpenCV frame), towards the camera.
        let floor = Mesh::rectangle(-5.0, 5.0, -5.0, 5.0, true, Material::diffuse([0.5; 3]));
        let world_from_floor = Isometry3::new(
            Vector3::new(0.0, 0.5, 0.0),
            Vector3::new(std::f64::consts::FRAC_PI_2, 0.0, 0.0),
        );
        let items = [SceneItem {
            mesh: &floor,
            world_from_local: world_from_floor,
            label: 1,
        }];
        let mut out = RenderedView::default();
        let opts = RenderOptions {
            radiance: false,
            depth: true,
            supersample: 1,
        };
        r.render(
            &items,
            &Isometry3::identity(),
            &Lighting::default(),
            &opts,
            &mut out,
        );
        // The bottom row sees the floor; the top row sees nothing.
        let bottom = 239 * 320 + 160;
        let top = 160;
        assert_eq!(out.labels[bottom], 1);
        assert_eq!(out.labels[top], LABEL_NONE);
        let ray = r.ray(160, 239);
        let expected = 0.5 / ray[1];
        assert!((out.depth_m[bottom] - expected).abs() < 1e-4 * expected);
    }
}

#[cfg(test)]
mod edge_tests {
    use super::*;
    use crate::mesh::{INK_BLACK, Material, PAPER_WHITE, Texture};

    /// A printed black half-plane seen by an ideal camera: per row, the black area between two
    /// white columns must put the edge exactly where the projection says.
    #[test]
    fn printed_edges_are_rendered_at_their_true_position() {
        let intr = CameraIntrinsics::new(
            400,
            300,
            500.0,
            500.0,
            199.5,
            149.5,
            pokenet_geom::BrownConrady::none(),
        )
        .unwrap();
        let mut r = CameraRenderer::new(&intr).unwrap();
        // A 1 m marker-like texture: 3×3 cells, only the right column white.
        let mut pattern = vec![true; 9];
        for row in 0..3 {
            pattern[row * 3 + 2] = false;
        }
        let material = Material {
            albedo: [1.0; 3],
            texture: Some(Texture::Marker {
                pattern: pattern.into(),
                cells: 3,
                side_m: 1.0,
            }),
        };
        let quad = Mesh::rectangle(-0.9, 0.9, -0.9, 0.9, true, material);
        // Facing the camera (+z of the marker towards −z of the camera), 2 m away, slightly turned.
        // Rolled by 3°, so along the rows the edge sweeps through every sub-pixel position.
        let pose = Isometry3::from_parts(
            nalgebra::Translation3::new(0.013, 0.0, 2.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.05)
                * nalgebra::UnitQuaternion::from_euler_angles(0.0, std::f64::consts::PI + 0.2, 0.0),
        );
        let items = [SceneItem {
            mesh: &quad,
            world_from_local: pose,
            label: 9,
        }];
        let mut out = RenderedView::default();
        let light = Lighting {
            to_light_in_world: Vector3::new(0.0, 0.0, -1.0),
            key: 0.0,
            ambient: 1.0,
        };
        for ss in [1u32, 3, 5] {
            r.render(
                &items,
                &Isometry3::identity(),
                &light,
                &RenderOptions {
                    radiance: true,
                    depth: false,
                    supersample: ss,
                },
                &mut out,
            );
            // The edge between black cell 1 and white cell 2 is at marker x = 1/6 m.
            let mut worst = 0.0f64;
            for y in 120..180usize {
                let ray_y = f64::from(r.ray(200, y)[1]);
                // Intersect the ray plane y with the marker plane and find the projected edge.
                let edge_dir = pose.rotation * Vector3::y();
                let p0 = pose * Point3::new(1.0 / 6.0, 0.0, 0.0);
                // Points on the edge line: p0 + t·edge_dir; pick t so the point's y/z = ray_y.
                let t = (ray_y * p0.z - p0.y) / (edge_dir.y - ray_y * edge_dir.z);
                let p = p0 + edge_dir * t;
                let edge_px = intr.project(&p).unwrap().x;
                // Black area in pixels over a window around the edge.
                let lo = (edge_px as usize).saturating_sub(6);
                let hi = lo + 12;
                let black: f64 = (lo..=hi)
                    .map(|x| {
                        let v = f64::from(out.radiance[y * 400 + x][0]);
                        (f64::from(PAPER_WHITE) - v) / f64::from(PAPER_WHITE - INK_BLACK)
                    })
                    .sum();
                // The marker faces the camera, so its x runs right to left in the image: black
                // lies right of the edge, from the edge to hi + 0.5.
                let black_right = out.radiance[y * 400 + hi][0] < out.radiance[y * 400 + lo][0];
                assert!(black_right);
                let measured = hi as f64 + 0.5 - black;
                let tol = 0.5 / f64::from(ss) + 0.02;
                worst = worst.max((measured - edge_px).abs());
                assert!(
                    (measured - edge_px).abs() < tol,
                    "ss {ss} row {y}: edge at {measured:.3}, true {edge_px:.3}"
                );
            }
            eprintln!("supersample {ss}: worst edge error {worst:.3} px");
            assert!(
                ss == 1 || worst < 0.5 / f64::from(ss),
                "supersampling does not refine the edge"
            );
        }
    }
}
