//! Joint refinement of a rig: every camera's intrinsics, every camera's extrinsic and every board
//! pose, fitted together to all corners seen by any camera (Levenberg–Marquardt with a Huber
//! loss, numeric derivatives, normal equations solved with nalgebra's Cholesky).

use nalgebra::{
    DMatrix, DVector, Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3,
};
use pokenet_geom::{BrownConrady, CameraIntrinsics};

/// A camera of the refinement.
#[derive(Debug, Clone)]
pub(crate) struct RefineCamera {
    /// `[fx, fy, cx, cy, k1, k2, p1, p2, k3]`.
    pub(crate) intrinsics: [f64; 9],
    /// Parameters held fixed (same order).
    pub(crate) fixed: [bool; 9],
    /// Keep `fy / fx` at its start value.
    pub(crate) fixed_aspect: bool,
    /// `camera_from_rig`; the reference camera's is the identity and fixed.
    pub(crate) camera_from_rig: Isometry3<f64>,
    pub(crate) is_reference: bool,
    pub(crate) size: (u32, u32),
}

impl RefineCamera {
    pub(crate) fn new(
        k: &CameraIntrinsics,
        camera_from_rig: Isometry3<f64>,
        is_reference: bool,
    ) -> Self {
        let d = k.distortion;
        Self {
            intrinsics: [k.fx, k.fy, k.cx, k.cy, d.k1, d.k2, d.p1, d.p2, d.k3],
            fixed: [false; 9],
            fixed_aspect: false,
            camera_from_rig,
            is_reference,
            size: (k.width_px, k.height_px),
        }
    }

    pub(crate) fn to_intrinsics(&self) -> Option<CameraIntrinsics> {
        let p = self.intrinsics;
        CameraIntrinsics::new(
            self.size.0,
            self.size.1,
            p[0],
            p[1],
            p[2],
            p[3],
            BrownConrady {
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
                k3: p[8],
            },
        )
        .ok()
    }
}

/// The corners one camera saw of the board at one instant.
#[derive(Debug, Clone)]
pub(crate) struct Observation {
    pub(crate) camera: usize,
    pub(crate) pose: usize,
    pub(crate) board_points: Vec<Point3<f64>>,
    pub(crate) pixels: Vec<Point2<f64>>,
}

/// What the refinement reached.
#[derive(Debug, Clone)]
pub(crate) struct RefineResult {
    /// RMS reprojection error per camera, px.
    pub(crate) rms_px: Vec<f64>,
    /// Iterations run.
    pub(crate) iterations: usize,
}

const HUBER_PX: f64 = 1.5;

/// Where each block of parameters sits in the vector.
struct Layout {
    intrinsics: Vec<Vec<Option<usize>>>,
    extrinsic: Vec<Option<usize>>,
    pose: Vec<usize>,
    len: usize,
}

fn layout(cameras: &[RefineCamera], poses: usize) -> Layout {
    let mut n = 0;
    let mut intrinsics = Vec::new();
    for c in cameras {
        let mut v = Vec::new();
        for i in 0..9 {
            let fixed = c.fixed[i] || (i == 1 && c.fixed_aspect);
            v.push(if fixed {
                None
            } else {
                n += 1;
                Some(n - 1)
            });
        }
        intrinsics.push(v);
    }
    let mut extrinsic = Vec::new();
    for c in cameras {
        extrinsic.push(if c.is_reference {
            None
        } else {
            n += 6;
            Some(n - 6)
        });
    }
    let pose = (0..poses).map(|i| n + 6 * i).collect();
    Layout {
        intrinsics,
        extrinsic,
        pose,
        len: n + 6 * poses,
    }
}

fn perturb(iso: &Isometry3<f64>, d: &[f64]) -> Isometry3<f64> {
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2]));
    Isometry3::from_parts(
        Translation3::from(iso.translation.vector + Vector3::new(d[3], d[4], d[5])),
        dr * iso.rotation,
    )
}

fn project(
    intr: &[f64; 9],
    aspect: Option<f64>,
    camera_from_board: &Isometry3<f64>,
    p: &Point3<f64>,
) -> Point2<f64> {
    let q = camera_from_board * p;
    if q.z <= 1e-9 {
        return Point2::new(f64::NAN, f64::NAN);
    }
    let fy = aspect.map_or(intr[1], |a| intr[0] * a);
    let d = BrownConrady {
        k1: intr[4],
        k2: intr[5],
        p1: intr[6],
        p2: intr[7],
        k3: intr[8],
    }
    .distort(nalgebra::Vector2::new(q.x / q.z, q.y / q.z));
    Point2::new(intr[0] * d.x + intr[2], fy * d.y + intr[3])
}

struct State<'a> {
    cameras: &'a [RefineCamera],
    poses: &'a [Isometry3<f64>],
    aspect: Vec<Option<f64>>,
}

impl State<'_> {
    fn residuals(&self, o: &Observation, out: &mut Vec<f64>) {
        let c = &self.cameras[o.camera];
        let camera_from_board = c.camera_from_rig * self.poses[o.pose];
        out.clear();
        for (p, px) in o.board_points.iter().zip(&o.pixels) {
            let q = project(&c.intrinsics, self.aspect[o.camera], &camera_from_board, p);
            out.push(q.x - px.x);
            out.push(q.y - px.y);
        }
    }
}

/// Applies a parameter step.
fn apply(
    cameras: &mut [RefineCamera],
    poses: &mut [Isometry3<f64>],
    lay: &Layout,
    step: &DVector<f64>,
) {
    for (ci, c) in cameras.iter_mut().enumerate() {
        for (i, slot) in lay.intrinsics[ci].iter().enumerate() {
            if let Some(j) = slot {
                c.intrinsics[i] += step[*j];
            }
        }
        if let Some(j) = lay.extrinsic[ci] {
            let d: Vec<f64> = (0..6).map(|k| step[j + k]).collect();
            c.camera_from_rig = perturb(&c.camera_from_rig, &d);
        }
    }
    for (pi, p) in poses.iter_mut().enumerate() {
        let j = lay.pose[pi];
        let d: Vec<f64> = (0..6).map(|k| step[j + k]).collect();
        *p = perturb(p, &d);
    }
}

fn cost(
    cameras: &[RefineCamera],
    poses: &[Isometry3<f64>],
    obs: &[Observation],
    aspect: &[Option<f64>],
) -> f64 {
    let s = State {
        cameras,
        poses,
        aspect: aspect.to_vec(),
    };
    let mut r = Vec::new();
    let mut total = 0.0;
    for o in obs {
        s.residuals(o, &mut r);
        for pair in r.chunks(2) {
            let e = pair[0].hypot(pair[1]);
            total += if !e.is_finite() {
                1e6
            } else if e <= HUBER_PX {
                0.5 * e * e
            } else {
                HUBER_PX * (e - 0.5 * HUBER_PX)
            };
        }
    }
    total
}

/// Refines `cameras` and `poses` (`rig_from_board` per pose) against `obs` in place.
pub(crate) fn refine(
    cameras: &mut [RefineCamera],
    poses: &mut [Isometry3<f64>],
    obs: &[Observation],
    max_iterations: usize,
) -> RefineResult {
    let lay = layout(cameras, poses.len());
    let aspect: Vec<Option<f64>> = cameras
        .iter()
        .map(|c| c.fixed_aspect.then(|| c.intrinsics[1] / c.intrinsics[0]))
        .collect();
    let mut lambda = 1e-3;
    let mut current = cost(cameras, poses, obs, &aspect);
    let mut iterations = 0;
    let steps_intr = [1e-3, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-7, 1e-7, 1e-6];
    for _ in 0..max_iterations {
        iterations += 1;
        let mut h = DMatrix::<f64>::zeros(lay.len, lay.len);
        let mut g = DVector::<f64>::zeros(lay.len);
        let mut r0 = Vec::new();
        let mut rp = Vec::new();
        let mut rm = Vec::new();
        let mut scratch_cameras = cameras.to_vec();
        let mut scratch_poses = poses.to_vec();
        for o in obs {
            let state = State {
                cameras,
                poses,
                aspect: aspect.clone(),
            };
            state.residuals(o, &mut r0);
            if r0.iter().any(|v| !v.is_finite()) {
                continue;
            }
            // Huber weights per corner.
            let weights: Vec<f64> = r0
                .chunks(2)
                .map(|p| {
                    let e = p[0].hypot(p[1]);
                    if e <= HUBER_PX { 1.0 } else { HUBER_PX / e }
                })
                .collect();
            // The parameters this observation depends on, with their numeric (central)
            // derivatives; one parameter at a time is perturbed in scratch copies.
            let mut cols: Vec<(usize, Vec<f64>)> = Vec::new();
            let ci = o.camera;
            let residuals =
                |cams: &[RefineCamera], pose_list: &[Isometry3<f64>], out: &mut Vec<f64>| {
                    State {
                        cameras: cams,
                        poses: pose_list,
                        aspect: aspect.clone(),
                    }
                    .residuals(o, out);
                };
            let central = |rp: &[f64], rm: &[f64], hstep: f64| -> Vec<f64> {
                rp.iter()
                    .zip(rm)
                    .map(|(a, b)| (a - b) / (2.0 * hstep))
                    .collect()
            };
            for (i, slot) in lay.intrinsics[ci].iter().enumerate() {
                let Some(j) = slot else { continue };
                let hstep = steps_intr[i];
                scratch_cameras[ci].intrinsics[i] = cameras[ci].intrinsics[i] + hstep;
                residuals(&scratch_cameras, poses, &mut rp);
                scratch_cameras[ci].intrinsics[i] = cameras[ci].intrinsics[i] - hstep;
                residuals(&scratch_cameras, poses, &mut rm);
                scratch_cameras[ci].intrinsics[i] = cameras[ci].intrinsics[i];
                cols.push((*j, central(&rp, &rm, hstep)));
            }
            if let Some(j) = lay.extrinsic[ci] {
                for k in 0..6 {
                    let hstep = 1e-6;
                    let mut d = [0.0; 6];
                    d[k] = hstep;
                    scratch_cameras[ci].camera_from_rig = perturb(&cameras[ci].camera_from_rig, &d);
                    residuals(&scratch_cameras, poses, &mut rp);
                    d[k] = -hstep;
                    scratch_cameras[ci].camera_from_rig = perturb(&cameras[ci].camera_from_rig, &d);
                    residuals(&scratch_cameras, poses, &mut rm);
                    scratch_cameras[ci].camera_from_rig = cameras[ci].camera_from_rig;
                    cols.push((j + k, central(&rp, &rm, hstep)));
                }
            }
            let pj = lay.pose[o.pose];
            for k in 0..6 {
                let hstep = 1e-6;
                let mut d = [0.0; 6];
                d[k] = hstep;
                scratch_poses[o.pose] = perturb(&poses[o.pose], &d);
                residuals(cameras, &scratch_poses, &mut rp);
                d[k] = -hstep;
                scratch_poses[o.pose] = perturb(&poses[o.pose], &d);
                residuals(cameras, &scratch_poses, &mut rm);
                scratch_poses[o.pose] = poses[o.pose];
                cols.push((pj + k, central(&rp, &rm, hstep)));
            }
            for (a, (ja, da)) in cols.iter().enumerate() {
                let mut ga = 0.0;
                for (row, v) in da.iter().enumerate() {
                    ga += weights[row / 2] * v * r0[row];
                }
                g[*ja] += ga;
                for (jb, db) in &cols[a..] {
                    let mut s = 0.0;
                    for row in 0..da.len() {
                        s += weights[row / 2] * da[row] * db[row];
                    }
                    h[(*ja, *jb)] += s;
                    if ja != jb {
                        h[(*jb, *ja)] += s;
                    }
                }
            }
        }
        // Levenberg–Marquardt step, with λ raised until the cost falls.
        let mut improved = false;
        for _ in 0..10 {
            let mut damped = h.clone();
            for i in 0..lay.len {
                damped[(i, i)] += lambda * h[(i, i)].max(1e-9);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&(-&g));
            let mut cams = cameras.to_vec();
            let mut ps = poses.to_vec();
            apply(&mut cams, &mut ps, &lay, &step);
            let c = cost(&cams, &ps, obs, &aspect);
            if c < current {
                let decrease = (current - c) / current.max(1e-300);
                cameras.clone_from_slice(&cams);
                poses.copy_from_slice(&ps);
                current = c;
                lambda = (lambda * 0.3).max(1e-9);
                improved = decrease > 1e-12;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    // Keep a fixed aspect ratio exact.
    for (c, a) in cameras.iter_mut().zip(&aspect) {
        if let Some(a) = a {
            c.intrinsics[1] = c.intrinsics[0] * a;
        }
    }
    let state = State {
        cameras,
        poses,
        aspect: vec![None; cameras.len()],
    };
    let mut sums = vec![(0.0, 0usize); cameras.len()];
    let mut r = Vec::new();
    for o in obs {
        state.residuals(o, &mut r);
        for pair in r.chunks(2) {
            sums[o.camera].0 += pair[0] * pair[0] + pair[1] * pair[1];
            sums[o.camera].1 += 1;
        }
    }
    RefineResult {
        rms_px: sums
            .iter()
            .map(|(s, n)| (s / (*n).max(1) as f64).sqrt())
            .collect(),
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two cameras, a board at several poses: from a perturbed start the refinement returns to
    /// the true parameters.
    #[test]
    fn recovers_a_perturbed_rig() {
        let k = CameraIntrinsics::new(
            640,
            480,
            500.0,
            502.0,
            321.0,
            238.0,
            BrownConrady {
                k1: 0.05,
                k2: -0.02,
                p1: 0.001,
                p2: -0.0005,
                k3: 0.0,
            },
        )
        .unwrap();
        let cam1_from_rig = Isometry3::new(
            Vector3::new(-0.3, 0.01, 0.02),
            Vector3::new(0.02, 0.25, 0.01),
        );
        let truth = vec![
            RefineCamera::new(&k, Isometry3::identity(), true),
            RefineCamera::new(&k, cam1_from_rig, false),
        ];
        let board: Vec<Point3<f64>> = (0..6)
            .flat_map(|j| {
                (0..8).map(move |i| Point3::new(f64::from(i) * 0.04, f64::from(j) * 0.04, 0.0))
            })
            .collect();
        let poses: Vec<Isometry3<f64>> = (0..12)
            .map(|i| {
                let a = f64::from(i) * 0.5;
                Isometry3::new(
                    Vector3::new(
                        -0.15 + 0.05 * a.cos(),
                        -0.1 + 0.05 * a.sin(),
                        0.9 + 0.05 * f64::from(i % 3),
                    ),
                    Vector3::new(0.3 * a.sin(), 0.3 * a.cos(), 0.1 * a),
                )
            })
            .collect();
        let mut obs = Vec::new();
        for (pi, pose) in poses.iter().enumerate() {
            for (ci, c) in truth.iter().enumerate() {
                let pixels: Vec<Point2<f64>> = board
                    .iter()
                    .map(|p| project(&c.intrinsics, None, &(c.camera_from_rig * pose), p))
                    .collect();
                obs.push(Observation {
                    camera: ci,
                    pose: pi,
                    board_points: board.clone(),
                    pixels,
                });
            }
        }
        let mut cams = truth.clone();
        cams[0].intrinsics[0] += 8.0;
        cams[1].intrinsics[2] -= 5.0;
        cams[1].intrinsics[4] += 0.02;
        cams[1].camera_from_rig = perturb(
            &cams[1].camera_from_rig,
            &[0.01, -0.01, 0.005, 0.01, -0.02, 0.01],
        );
        let mut est: Vec<Isometry3<f64>> = poses
            .iter()
            .map(|p| perturb(p, &[0.01, 0.0, -0.01, 0.005, 0.005, -0.01]))
            .collect();
        let result = refine(&mut cams, &mut est, &obs, 50);
        assert!(result.rms_px.iter().all(|r| *r < 1e-6), "{result:?}");
        for (c, t) in cams.iter().zip(&truth) {
            for i in 0..9 {
                assert!(
                    (c.intrinsics[i] - t.intrinsics[i]).abs()
                        < 1e-5 * t.intrinsics[i].abs().max(1.0),
                    "param {i}"
                );
            }
        }
        let (angle, dist) = pokenet_geom::Transform::<
            pokenet_geom::frame::Camera,
            pokenet_geom::frame::Rig,
        >::from_isometry(cams[1].camera_from_rig)
        .distance_to(&pokenet_geom::Transform::from_isometry(cam1_from_rig));
        assert!(angle < 1e-8 && dist < 1e-8);
    }
}
