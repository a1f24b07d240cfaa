//! Corner-level adjustment of a fitted joint: its axis line, the places of the link's markers
//! at the joint's zero and the state of every frame set, fitted at once to the marker corners
//! the cameras saw (a bundle adjustment with the link's motion held to its joint).
//!
//! The joint fitter works on the link's poses, one per frame set, each fitted to that frame
//! set's corners alone with the markers placed once for the whole take. A small marker seen
//! by one camera at a slant pins its pose along that camera's ray and in its own tilt poorly,
//! and a placement error moves every pose of the frame sets it is seen in by the same offset:
//! the poses carry errors the joint's one degree of freedom per frame set cannot have. Here
//! the corners are explained by the joint directly: a view of marker `m` in frame set `f` by
//! camera `c` is
//!
//! `pixel = project_c(camera_from_reference · reference_from_parent · J(θ_f + τ·θ̇_f) · Y_m · corner)`
//!
//! with `J` the joint's motion about (revolute) or along (prismatic) its axis line in the
//! parent frame, `Y_m` the marker's pose in the parent frame at state zero, `τ` the view's
//! time offset from its frame set and `θ̇_f` the state's rate there (held in a round: a
//! quadratic's slope through the neighbouring states, taken again from the adjusted states
//! after each round). Unknowns: the axis line (direction, and for a revolute joint its place
//! across the direction), every marker's `Y_m` and every inlier frame set's state.
//! Levenberg–Marquardt with Huber weights on the corners, the states eliminated by the Schur
//! complement (each view's corners depend on one state), in [`ROUNDS`] rounds with the views
//! the joint cannot explain dropped in between. The parent must stand still (the base): its
//! averaged pose only changes coordinates, and the axis in the reference frame does not
//! depend on it.
//!
//! Gauge: a marker's place at state zero and the states of the frame sets it is seen in trade
//! one for the other (turn the marker back about the axis, add the turn to the states). Per
//! group of markers linked by being seen in one frame set together, one frame set's state is
//! held (the fit's zero sample for the group that has it); a group never seen with the others
//! keeps the mean of the states its stitching handed over.

// Dense index arithmetic over small blocks reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use std::collections::BTreeMap;

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix2x3, Matrix3, Point3, SMatrix, Unit, UnitQuaternion,
    Vector2, Vector3,
};

use crate::JointKind;
use crate::model::tangent_basis;
use crate::tracking::{CornerView, project_with_jacobian, small_motion};

/// The joint as the pose-level fit left it, and what the adjustment needs of the take.
pub(crate) struct JointStart<'a> {
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Unit axis, parent frame.
    pub direction: Unit<Vector3<f64>>,
    /// A point of the axis line, parent frame, metres (revolute; ignored for prismatic).
    pub point_m: Point3<f64>,
    /// Per sample: its frame set.
    pub frames: &'a [usize],
    /// Per sample: its state (radians or metres).
    pub states: &'a [f64],
    /// Per sample: whether it is an inlier; only inliers' views are adjusted.
    pub inliers: &'a [bool],
    /// The sample whose state is held for the markers seen with it.
    pub zero_sample: usize,
    /// Per marker: `parent_from_marker` at state zero.
    pub parent_from_marker: BTreeMap<u32, Isometry3<f64>>,
    /// The still parent's pose in the reference frame.
    pub reference_from_parent: Isometry3<f64>,
    /// Per frame set: its time, seconds (any origin).
    pub times_s: &'a [f64],
    /// A view whose corners the adjusted joint reprojects with a larger RMS than this is
    /// dropped, pixels (the tracking's [`crate::TrackOptions::max_reprojection_px`]).
    pub max_view_px: f64,
}

/// The adjusted joint.
#[derive(Debug, Clone)]
pub(crate) struct Adjusted {
    /// Unit axis, parent frame.
    pub direction: Unit<Vector3<f64>>,
    /// The axis point nearest the centroid of the markers' centre's inlier positions (for a
    /// prismatic joint on the line of that centre's path), parent frame, metres.
    pub anchor_m: Point3<f64>,
    /// Per sample: its state; outliers and samples without views keep theirs. Zero where the
    /// start's was: the zero sample's state is held (see the module docs); the caller zeroes
    /// them again by the conventions.
    pub states: Vec<f64>,
    /// Per sample: its state's 1σ from the corners (the state alone, the rest held); `None`
    /// for samples without views.
    pub state_sigmas: Vec<Option<f64>>,
    /// Axis 1σ from the corners, degrees.
    pub axis_sigma_deg: f64,
    /// Anchor 1σ across the axis from the corners, millimetres (revolute; 0 for prismatic).
    pub anchor_sigma_mm: f64,
    /// RMS of the adjusted corners' residuals, pixels.
    pub rms_px: f64,
}

/// Neighbouring samples further apart than this give no state rate, seconds.
const MAX_RATE_GAP_S: f64 = 0.5;
/// Huber threshold on a corner's residual, in robust σ of the corners' residuals.
const HUBER_SIGMAS: f64 = 2.5;
/// Levenberg–Marquardt iterations at most per round.
const MAX_ITERATIONS: usize = 60;
/// Rounds of adjustment, each from the last, with the Huber scale estimated again and the
/// views over [`JointStart::max_view_px`] dropped in between.
const ROUNDS: usize = 3;

/// One view with its sample and per-view constants.
struct View<'a> {
    view: &'a CornerView,
    sample: usize,
    marker: usize,
    /// `camera_from_parent`.
    camera_from_parent: Isometry3<f64>,
    /// State rate at the sample, per second.
    rate: f64,
}

/// The unknowns.
#[derive(Clone)]
struct Params {
    direction: Unit<Vector3<f64>>,
    point_m: Point3<f64>,
    markers: Vec<Isometry3<f64>>,
    states: Vec<f64>,
}

/// One corner's residual (pixels) and its Jacobian over `[axis (4; a prismatic joint's last
/// two zero) | its marker (6) | its state (1)]`.
type CornerTerm = (Vector2<f64>, SMatrix<f64, 2, JACOBIAN_COLUMNS>);

/// Columns of a corner's Jacobian: the axis's 4, the marker's 6 and the state.
const JACOBIAN_COLUMNS: usize = 11;

/// A view's corner terms; `None` where a corner falls behind the camera.
fn view_terms(
    kind: JointKind,
    v: &View<'_>,
    x: &Params,
    basis: &(Vector3<f64>, Vector3<f64>),
) -> Option<[CornerTerm; 4]> {
    let theta = x.states[v.sample] + v.view.offset_s * v.rate;
    let y_pose = &x.markers[v.marker];
    let r_y: Matrix3<f64> = y_pose.rotation.to_rotation_matrix().into_inner();
    let d = x.direction.into_inner();
    let (e1, e2) = basis;
    let r0: Matrix3<f64> = match kind {
        JointKind::Revolute => UnitQuaternion::from_axis_angle(&x.direction, theta)
            .to_rotation_matrix()
            .into_inner(),
        _ => Matrix3::identity(),
    };
    let r_cp: Matrix3<f64> = v
        .camera_from_parent
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let mut out: [CornerTerm; 4] = [(Vector2::zeros(), SMatrix::zeros()); 4];
    for (k, (q, px)) in v.view.corners_m.iter().zip(&v.view.corners_px).enumerate() {
        let y = y_pose * q;
        let (p_parent, dp_dtheta, dp_dy) = match kind {
            JointKind::Revolute => {
                let arm = r0 * (y - x.point_m);
                (x.point_m + arm, d.cross(&arm), r0)
            }
            _ => (y + d * theta, d, Matrix3::identity()),
        };
        let c = v.camera_from_parent * p_parent;
        let (proj, jp) = project_with_jacobian(&v.view.intrinsics, &c)?;
        let g: Matrix2x3<f64> = jp * r_cp;
        let j: &mut SMatrix<f64, 2, JACOBIAN_COLUMNS> = &mut out[k].1;
        // Axis: the direction turned by `a1·e1 + a2·e2`, the point moved by `a3·e1 + a4·e2`.
        let axis_columns = match kind {
            JointKind::Revolute => {
                let lever = y - x.point_m;
                let arm = r0 * lever;
                let dp_dw = r0 * lever.cross_matrix() - arm.cross_matrix();
                let dp_dpoint = Matrix3::identity() - r0;
                [dp_dw * e1, dp_dw * e2, dp_dpoint * e1, dp_dpoint * e2]
            }
            // d P / d ω = −θ·[d]×: e1 → −θ·e2, e2 → θ·e1.
            _ => [-theta * e2, theta * e1, Vector3::zeros(), Vector3::zeros()],
        };
        for (col, dp) in axis_columns.iter().enumerate() {
            j.set_column(col, &(g * dp));
        }
        // Marker, right perturbation `Y·exp([ω, v])`: dy/dω = −R_Y·[q]×, dy/dv = R_Y.
        let gy = g * dp_dy;
        j.fixed_view_mut::<2, 3>(0, 4)
            .copy_from(&(gy * (-r_y * q.coords.cross_matrix())));
        j.fixed_view_mut::<2, 3>(0, 7).copy_from(&(gy * r_y));
        j.set_column(10, &(g * dp_dtheta));
        out[k].0 = proj - px;
    }
    Some(out)
}

/// Huber weight of a corner residual of norm `e` at threshold `k`.
fn huber_weight(e: f64, k: f64) -> f64 {
    if e <= k { 1.0 } else { k / e }
}

/// Huber cost of a corner residual of norm `e` at threshold `k`.
fn huber_cost(e: f64, k: f64) -> f64 {
    if e <= k {
        0.5 * e * e
    } else {
        k * (e - 0.5 * k)
    }
}

/// Corner residual norms of every view at `x`; `None` where one falls behind a camera.
fn residual_norms(kind: JointKind, views: &[View<'_>], x: &Params) -> Option<Vec<f64>> {
    let basis = tangent_basis(&x.direction);
    let mut out = Vec::with_capacity(views.len() * 4);
    for v in views {
        for (r, _) in view_terms(kind, v, x, &basis)? {
            out.push(r.norm());
        }
    }
    Some(out)
}

fn axis_params(kind: JointKind) -> usize {
    if kind == JointKind::Revolute { 4 } else { 2 }
}

/// The normal equations at `x`: `H_xx` (axis and markers), `H_xθ`, the diagonal `H_θθ`,
/// their gradients, over the free states `free` (sample → index among them).
struct Normal {
    h_xx: DMatrix<f64>,
    h_xt: DMatrix<f64>,
    g_x: DVector<f64>,
    g_t: DVector<f64>,
    /// Per sample (free or not): its state's information, `Σ w·j_θ²` (the diagonal `H_θθ`
    /// of the free ones).
    h_state: Vec<f64>,
    /// Per free state: its sample.
    free_sample: Vec<usize>,
    /// Σ w·e², and the corners counted.
    weighted_sq: f64,
    corners: usize,
}

fn normal_equations(
    kind: JointKind,
    views: &[View<'_>],
    x: &Params,
    free: &[Option<usize>],
    n_free: usize,
    k_px: f64,
) -> Option<Normal> {
    let n_axis = axis_params(kind);
    let p = n_axis + 6 * x.markers.len();
    let mut n = Normal {
        h_xx: DMatrix::zeros(p, p),
        h_xt: DMatrix::zeros(p, n_free),
        g_x: DVector::zeros(p),
        g_t: DVector::zeros(n_free),
        h_state: vec![0.0; x.states.len()],
        free_sample: free
            .iter()
            .enumerate()
            .filter_map(|(s, t)| t.map(|_| s))
            .collect(),
        weighted_sq: 0.0,
        corners: 0,
    };
    let basis = tangent_basis(&x.direction);
    for v in views {
        let m0 = n_axis + 6 * v.marker;
        let t = free[v.sample];
        // Jacobian column → parameter index (`None`: the state, or an unused axis column).
        let index = |k: usize| match k {
            k if k < n_axis => Some(k),
            k if (4..10).contains(&k) => Some(m0 + k - 4),
            _ => None,
        };
        for (r, j) in view_terms(kind, v, x, &basis)? {
            let w = huber_weight(r.norm(), k_px);
            n.weighted_sq += w * r.norm_squared();
            n.corners += 1;
            let jtj = j.transpose() * j * w;
            let jtr = j.transpose() * r * w;
            for a in 0..10 {
                let Some(ia) = index(a) else { continue };
                n.g_x[ia] += jtr[a];
                for b in 0..10 {
                    if let Some(ib) = index(b) {
                        n.h_xx[(ia, ib)] += jtj[(a, b)];
                    }
                }
                if let Some(t) = t {
                    n.h_xt[(ia, t)] += jtj[(a, 10)];
                }
            }
            n.h_state[v.sample] += jtj[(10, 10)];
            if let Some(t) = t {
                n.g_t[t] += jtr[10];
            }
        }
    }
    Some(n)
}

/// The Schur complement of the states, damped by `lambda`: `(S, g')`, with the states'
/// damped diagonal.
fn reduced(n: &Normal, lambda: f64) -> (DMatrix<f64>, DVector<f64>, DVector<f64>) {
    let mut s = n.h_xx.clone();
    for i in 0..s.nrows() {
        s[(i, i)] += lambda * n.h_xx[(i, i)].max(1e-12);
    }
    let d = DVector::from_iterator(
        n.free_sample.len(),
        n.free_sample
            .iter()
            .map(|&s| n.h_state[s] * (1.0 + lambda) + 1e-12),
    );
    let mut g = n.g_x.clone();
    for t in 0..d.len() {
        let h = n.h_xt.column(t);
        s -= h * h.transpose() / d[t];
        g -= h * (n.g_t[t] / d[t]);
    }
    (s, g, d)
}

fn apply(kind: JointKind, x: &Params, dx: &DVector<f64>, dt: &[(usize, f64)]) -> Params {
    let n_axis = axis_params(kind);
    let (e1, e2) = tangent_basis(&x.direction);
    let turn = UnitQuaternion::from_scaled_axis(e1 * dx[0] + e2 * dx[1]);
    let mut next = x.clone();
    next.direction = Unit::new_normalize(turn * x.direction.into_inner());
    if kind == JointKind::Revolute {
        next.point_m = x.point_m + e1 * dx[2] + e2 * dx[3];
    }
    for (m, pose) in next.markers.iter_mut().enumerate() {
        let o = n_axis + 6 * m;
        *pose *= small_motion(&dx.fixed_rows::<6>(o).into_owned());
    }
    for &(s, d) in dt {
        next.states[s] += d;
    }
    next
}

fn total_cost(norms: &[f64], k_px: f64) -> f64 {
    norms.iter().map(|&e| huber_cost(e, k_px)).sum()
}

/// Robust σ of corner residual norms (2-D Gaussian: the median norm is 1.1774 σ), pixels.
fn robust_sigma_px(norms: &[f64]) -> f64 {
    let mut v = norms.to_vec();
    crate::fit::median(&mut v) / 1.1774
}

/// Adjusts the joint `start` to the corners `views` (of the child link's placed markers);
/// `None` where too few views are left or the normal equations are singular (the fit is then
/// left as it was).
pub(crate) fn adjust_joint(start: &JointStart<'_>, views: &[CornerView]) -> Option<Adjusted> {
    let kind = start.kind;
    if !matches!(kind, JointKind::Revolute | JointKind::Prismatic) {
        return None;
    }
    let n_samples = start.frames.len();
    let mut sample_of = vec![None; start.times_s.len()];
    for (s, &f) in start.frames.iter().enumerate() {
        if start.inliers[s] {
            sample_of[f] = Some(s);
        }
    }
    let ids: Vec<u32> = start.parent_from_marker.keys().copied().collect();
    let rates = state_rates(start, start.states);
    let mut used: Vec<View<'_>> = views
        .iter()
        .filter_map(|view| {
            let sample = sample_of.get(view.frame).copied().flatten()?;
            let marker = ids.iter().position(|&id| id == view.marker)?;
            Some(View {
                view,
                sample,
                marker,
                camera_from_parent: view.camera_from_reference * start.reference_from_parent,
                rate: rates[sample],
            })
        })
        .collect();
    let mut x = Params {
        direction: start.direction,
        point_m: start.point_m,
        markers: ids.iter().map(|id| start.parent_from_marker[id]).collect(),
        states: start.states.to_vec(),
    };
    let mut gauge;
    let mut k_px = HUBER_SIGMAS * robust_sigma_px(&residual_norms(kind, &used, &x)?);
    let mut round = 0;
    loop {
        if used.len() < crate::pipeline::MIN_FIT_FRAMES {
            return None;
        }
        gauge = free_states(start, &used, ids.len(), n_samples);
        let n_free = gauge.free.iter().flatten().count();
        x = solve(kind, &used, x, &gauge.free, n_free, k_px)?;
        k_px = HUBER_SIGMAS * robust_sigma_px(&residual_norms(kind, &used, &x)?);
        // The rates again from the adjusted states.
        let rates = state_rates(start, &x.states);
        for v in &mut used {
            v.rate = rates[v.sample];
        }
        round += 1;
        if round == ROUNDS {
            break;
        }
        // Views the joint cannot explain (a corner caught on the wrong edge, a misread id)
        // are dropped, as the tracking's pose fits drop them, and the rest adjusted again.
        let basis = tangent_basis(&x.direction);
        used.retain(|v| {
            view_terms(kind, v, &x, &basis).is_some_and(|terms| {
                let sq: f64 = terms.iter().map(|(r, _)| r.norm_squared()).sum();
                (sq / 4.0).sqrt() <= start.max_view_px
            })
        });
    }
    let free = &gauge.free;
    let n_free = free.iter().flatten().count();
    // The zero sample's group keeps the held zero sample's state; every other group keeps the
    // mean of its states, which its stitching handed over, rather than one held sample's
    // noise.
    let mut shift = BTreeMap::new();
    for s in 0..n_samples {
        if let Some(g) = gauge.group[s]
            && Some(g) != gauge.main
        {
            let entry = shift.entry(g).or_insert((0.0, 0usize));
            entry.0 += x.states[s] - start.states[s];
            entry.1 += 1;
        }
    }
    let has_view: Vec<bool> = gauge.group.iter().map(Option::is_some).collect();
    let states: Vec<f64> = (0..n_samples)
        .map(|s| match gauge.group[s] {
            Some(g) => {
                let (sum, count) = shift.get(&g).copied().unwrap_or((0.0, 1));
                x.states[s] - sum / count.max(1) as f64
            }
            None => start.states[s],
        })
        .collect();
    // Uncertainty at the solution, undamped, scaled by the weighted residuals' chi-square. A
    // marker none of whose views are left has no information; it is coupled to nothing, and a
    // unit diagonal keeps the rest's inverse as it is.
    let normal = normal_equations(kind, &used, &x, free, n_free, k_px)?;
    let (mut s, _, _) = reduced(&normal, 0.0);
    for i in 0..s.nrows() {
        if normal.h_xx[(i, i)] <= 0.0 {
            s[(i, i)] = 1.0;
        }
    }
    let n_params = s.nrows() + n_free;
    let covariance = s.cholesky()?.inverse();
    let dof = (2 * normal.corners).saturating_sub(n_params).max(1);
    let s2 = normal.weighted_sq / dof as f64;
    let d = x.direction;
    let centre = centre_m(&x.markers);
    let anchor_m = anchor(kind, &x, &centre, start.inliers, &has_view);
    let axis_var = (covariance[(0, 0)] + covariance[(1, 1)]) * s2;
    let anchor_sigma_mm = if kind == JointKind::Revolute {
        // The anchor across the axis, `s` along it from the point: (a3 + s·a2, a4 − s·a1).
        let along = (anchor_m - x.point_m).dot(&d);
        let mut l = DMatrix::zeros(2, 4);
        l[(0, 1)] = along;
        l[(0, 2)] = 1.0;
        l[(1, 0)] = -along;
        l[(1, 3)] = 1.0;
        let c = covariance.view((0, 0), (4, 4)).into_owned();
        ((&l * c * l.transpose()).trace() * s2).max(0.0).sqrt() * 1e3
    } else {
        0.0
    };
    let state_sigmas: Vec<Option<f64>> = normal
        .h_state
        .iter()
        .map(|&h| (h > 0.0).then(|| (s2 / h).sqrt()))
        .collect();
    let norms = residual_norms(kind, &used, &x)?;
    let rms_px = (norms.iter().map(|e| e * e).sum::<f64>() / norms.len() as f64).sqrt();
    let axis_sigma_deg = axis_var.max(0.0).sqrt().to_degrees();
    (axis_sigma_deg.is_finite() && anchor_sigma_mm.is_finite()).then_some(Adjusted {
        direction: d,
        anchor_m,
        states,
        state_sigmas,
        axis_sigma_deg,
        anchor_sigma_mm,
        rms_px,
    })
}

/// Levenberg–Marquardt from `x` at Huber threshold `k_px`.
fn solve(
    kind: JointKind,
    views: &[View<'_>],
    mut x: Params,
    free: &[Option<usize>],
    n_free: usize,
    k_px: f64,
) -> Option<Params> {
    let mut cost = total_cost(&residual_norms(kind, views, &x)?, k_px);
    let mut lambda = 1e-3;
    for _ in 0..MAX_ITERATIONS {
        let normal = normal_equations(kind, views, &x, free, n_free, k_px)?;
        let mut improved = false;
        for _ in 0..10 {
            let (s, g, d) = reduced(&normal, lambda);
            let Some(chol) = s.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let dx = chol.solve(&(-&g));
            let mut dt = Vec::with_capacity(n_free);
            for (sample, t) in free.iter().enumerate() {
                if let Some(t) = *t {
                    let h = normal.h_xt.column(t);
                    dt.push((sample, (-normal.g_t[t] - h.dot(&dx)) / d[t]));
                }
            }
            let candidate = apply(kind, &x, &dx, &dt);
            let Some(norms) = residual_norms(kind, views, &candidate) else {
                lambda *= 10.0;
                continue;
            };
            let c = total_cost(&norms, k_px);
            if c < cost {
                let gain = cost - c;
                x = candidate;
                cost = c;
                lambda = (lambda * 0.3).max(1e-9);
                improved = gain > 1e-10 * cost.max(1e-12);
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Some(x)
}

/// Per sample, the state's rate (per second) from `states`: the slope at its time of a
/// quadratic through the inlier samples nearest it (up to [`RATE_NEIGHBOURS`] on each side,
/// within [`MAX_RATE_GAP_S`], itself where it is an inlier), a line through two, zero with
/// fewer. A first sample caught mid-motion has neighbours on one side only, where a
/// one-sided difference misses the motion's deceleration by as much as it changes over a
/// frame (a detergent drawer: 145 mm/s for some 250 mm/s, a millimetre over a camera's
/// 10 ms offset).
fn state_rates(start: &JointStart<'_>, states: &[f64]) -> Vec<f64> {
    let n = start.frames.len();
    let time = |s: usize| start.times_s[start.frames[s]];
    let near = |s: usize, o: usize| start.inliers[o] && (time(o) - time(s)).abs() <= MAX_RATE_GAP_S;
    (0..n)
        .map(|s| {
            let mut points: Vec<usize> = (0..s)
                .rev()
                .filter(|&o| near(s, o))
                .take(RATE_NEIGHBOURS)
                .collect();
            points.extend((s + 1..n).filter(|&o| near(s, o)).take(RATE_NEIGHBOURS));
            if start.inliers[s] {
                points.push(s);
            }
            slope_at(
                &points
                    .iter()
                    .map(|&o| (time(o) - time(s), states[o]))
                    .collect::<Vec<_>>(),
            )
        })
        .collect()
}

/// Inlier neighbours on each side a state's rate is taken from.
const RATE_NEIGHBOURS: usize = 2;

/// The slope at 0 of the least-squares quadratic through `(t, q)` points (a line through
/// two; 0 for fewer, or where their times do not pin it).
fn slope_at(points: &[(f64, f64)]) -> f64 {
    match points.len() {
        0 | 1 => 0.0,
        2 => {
            let ((t0, q0), (t1, q1)) = (points[0], points[1]);
            if (t1 - t0).abs() > 1e-9 {
                (q1 - q0) / (t1 - t0)
            } else {
                0.0
            }
        }
        _ => {
            let mut ata = Matrix3::<f64>::zeros();
            let mut atb = Vector3::<f64>::zeros();
            for &(t, q) in points {
                let row = Vector3::new(1.0, t, t * t);
                ata += row * row.transpose();
                atb += row * q;
            }
            ata.cholesky().map_or(0.0, |c| c.solve(&atb)[1])
        }
    }
}

/// Which samples' states are free (their index among the free ones): every sample with a
/// view but one per group of markers seen together (see the module docs), the zero sample
/// for its group, else the group's sample with the most views.
fn free_states(
    start: &JointStart<'_>,
    views: &[View<'_>],
    markers: usize,
    n_samples: usize,
) -> Gauge {
    // Union-find over markers, joined by a frame set that sees both.
    let mut parent: Vec<usize> = (0..markers).collect();
    fn root(parent: &mut [usize], mut a: usize) -> usize {
        while parent[a] != a {
            parent[a] = parent[parent[a]];
            a = parent[a];
        }
        a
    }
    let mut first_marker: Vec<Option<usize>> = vec![None; n_samples];
    let mut count = vec![0usize; n_samples];
    for v in views {
        count[v.sample] += 1;
        match first_marker[v.sample] {
            None => first_marker[v.sample] = Some(v.marker),
            Some(m) => {
                let (a, b) = (root(&mut parent, m), root(&mut parent, v.marker));
                parent[a] = b;
            }
        }
    }
    let mut held: BTreeMap<usize, usize> = BTreeMap::new();
    if let Some(m) = first_marker.get(start.zero_sample).copied().flatten() {
        held.insert(root(&mut parent, m), start.zero_sample);
    }
    for s in 0..n_samples {
        let Some(m) = first_marker[s] else { continue };
        let g = root(&mut parent, m);
        let best = *held.entry(g).or_insert(s);
        if best != start.zero_sample && count[s] > count[best] {
            held.insert(g, s);
        }
    }
    let group: Vec<Option<usize>> = (0..n_samples)
        .map(|s| first_marker[s].map(|m| root(&mut parent, m)))
        .collect();
    let main = group.get(start.zero_sample).copied().flatten();
    let held: Vec<usize> = held.into_values().collect();
    let mut next = 0;
    let free = (0..n_samples)
        .map(|s| {
            (count[s] > 0 && !held.contains(&s)).then(|| {
                next += 1;
                next - 1
            })
        })
        .collect();
    Gauge { free, group, main }
}

/// How the states are pinned: which are free, and the groups of markers seen together.
struct Gauge {
    /// Per sample: its index among the free states; `None` for a held state or a sample
    /// without views.
    free: Vec<Option<usize>>,
    /// Per sample with views: its group (a root marker index).
    group: Vec<Option<usize>>,
    /// The group of the zero sample.
    main: Option<usize>,
}

/// The centroid of the markers' centres at state zero, parent frame.
fn centre_m(markers: &[Isometry3<f64>]) -> Point3<f64> {
    let sum: Vector3<f64> = markers.iter().map(|m| m.translation.vector).sum();
    Point3::from(sum / markers.len().max(1) as f64)
}

/// The axis point nearest the centroid of `centre`'s positions over the adjusted inlier
/// samples; for a prismatic joint, on the line of `centre`'s path.
fn anchor(
    kind: JointKind,
    x: &Params,
    centre: &Point3<f64>,
    inliers: &[bool],
    has_view: &[bool],
) -> Point3<f64> {
    let d = x.direction.into_inner();
    let moved = |theta: f64| match kind {
        JointKind::Revolute => {
            x.point_m + UnitQuaternion::from_axis_angle(&x.direction, theta) * (centre - x.point_m)
        }
        _ => centre + d * theta,
    };
    let positions: Vec<Point3<f64>> = (0..x.states.len())
        .filter(|&s| inliers[s] && has_view[s])
        .map(|s| moved(x.states[s]))
        .collect();
    let mean = Point3::from(
        positions.iter().map(|p| p.coords).sum::<Vector3<f64>>() / positions.len().max(1) as f64,
    );
    let base = match kind {
        JointKind::Revolute => x.point_m,
        _ => *centre,
    };
    base + d * (mean - base).dot(&d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A still parent seen by two cameras (the second 0.4 m to the right, turned towards the
    /// scene, its views 12 ms after the frame set's), the parent at a pose of its own in the
    /// reference frame, and a child on a joint in the parent frame with markers 1 and 2 (8 cm)
    /// facing the cameras; 75 frame sets at 15 fps, the state eased from 0 to `travel` over
    /// frame sets 10 to 60. Corners jittered by up to 0.17 px.
    struct Scene {
        kind: JointKind,
        direction: Unit<Vector3<f64>>,
        point_m: Point3<f64>,
        markers: BTreeMap<u32, Isometry3<f64>>,
        reference_from_parent: Isometry3<f64>,
        travel: f64,
        times_s: Vec<f64>,
    }

    const OFFSET_S: f64 = 0.012;

    impl Scene {
        fn new(kind: JointKind) -> Self {
            let facing = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
            let (direction, point_m, travel) = match kind {
                JointKind::Revolute => (
                    Unit::new_normalize(Vector3::new(0.05, 1.0, 0.02)),
                    Point3::new(-0.3, 0.0, 1.1),
                    1.2,
                ),
                _ => (
                    Unit::new_normalize(Vector3::new(0.03, -0.02, -1.0)),
                    Point3::origin(),
                    0.3,
                ),
            };
            Self {
                kind,
                direction,
                point_m,
                markers: BTreeMap::from([
                    (
                        1,
                        Isometry3::from_parts(Translation3::new(0.05, -0.1, 1.1), facing),
                    ),
                    (
                        2,
                        Isometry3::from_parts(Translation3::new(-0.1, 0.12, 1.1), facing),
                    ),
                ]),
                reference_from_parent: Isometry3::from_parts(
                    Translation3::new(0.05, -0.02, 0.1),
                    UnitQuaternion::from_euler_angles(0.1, -0.05, 0.02),
                ),
                travel,
                times_s: (0..75).map(|f| f64::from(f) / 15.0).collect(),
            }
        }

        fn state_at(&self, t_s: f64) -> f64 {
            let u = ((t_s * 15.0 - 10.0) / 50.0).clamp(0.0, 1.0);
            self.travel * u * u * (3.0 - 2.0 * u)
        }

        fn motion(&self, theta: f64) -> Isometry3<f64> {
            match self.kind {
                JointKind::Revolute => Isometry3::rotation_wrt_point(
                    UnitQuaternion::from_axis_angle(&self.direction, theta),
                    self.point_m,
                ),
                _ => Isometry3::from_parts(
                    Translation3::from(self.direction.into_inner() * theta),
                    UnitQuaternion::identity(),
                ),
            }
        }

        /// The views of the markers `seen(frame, marker)` says are seen, by both cameras.
        fn views(&self, seen: impl Fn(usize, u32) -> bool) -> Vec<CornerView> {
            let k = crate::tracking::synthetic::camera();
            let cameras = [
                (Isometry3::identity(), 0.0),
                (
                    Isometry3::from_parts(
                        Translation3::new(-0.4, 0.0, 0.1),
                        UnitQuaternion::from_euler_angles(0.0, -0.3, 0.0),
                    ),
                    OFFSET_S,
                ),
            ];
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            let corners_m = {
                let h = 0.04;
                [
                    Point3::new(-h, h, 0.0),
                    Point3::new(h, h, 0.0),
                    Point3::new(h, -h, 0.0),
                    Point3::new(-h, -h, 0.0),
                ]
            };
            let mut views = Vec::new();
            for (frame, &t) in self.times_s.iter().enumerate() {
                for (&id, y) in &self.markers {
                    if !seen(frame, id) {
                        continue;
                    }
                    for (camera_from_reference, offset_s) in &cameras {
                        let chain = camera_from_reference
                            * self.reference_from_parent
                            * self.motion(self.state_at(t + offset_s))
                            * y;
                        let corners_px = corners_m.map(|p| {
                            let q = k.project(&(chain * p)).unwrap();
                            Point2::new(
                                q.x + rng.random_range(-0.17..0.17),
                                q.y + rng.random_range(-0.17..0.17),
                            )
                        });
                        views.push(CornerView {
                            frame,
                            marker: id,
                            camera_from_reference: *camera_from_reference,
                            intrinsics: k,
                            offset_s: *offset_s,
                            corners_m,
                            corners_px,
                        });
                    }
                }
            }
            views
        }
    }

    use nalgebra::Point2;

    /// The adjustment from a start off the truth: the axis turned by 1.5°, its point 6 mm
    /// away, marker 2 placed 8 mm off along x and turned by 2°, every state off by up to
    /// 0.02 (rad or m) and by `group_offset` more in the frame sets from 40 on, zero at the
    /// mean of the rest before the motion (frame sets 0 to 9).
    fn adjusted(
        scene: &Scene,
        views: &[CornerView],
        group_offset: f64,
    ) -> (Adjusted, Vec<f64>, Vec<f64>) {
        let n = scene.times_s.len();
        let frames: Vec<usize> = (0..n).collect();
        let truth: Vec<f64> = scene.times_s.iter().map(|&t| scene.state_at(t)).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut start_states: Vec<f64> = truth
            .iter()
            .enumerate()
            .map(|(f, q)| {
                q + rng.random_range(-0.02..0.02) + if f >= 40 { group_offset } else { 0.0 }
            })
            .collect();
        // Zero at the mean of the first rest, as the fit leaves its states.
        let rest: Vec<usize> = (0..10).collect();
        let zero = rest.iter().map(|&f| start_states[f]).sum::<f64>() / rest.len() as f64;
        for q in &mut start_states {
            *q -= zero;
        }
        let tilt = UnitQuaternion::from_scaled_axis(Vector3::new(1.5f64.to_radians(), 0.0, 0.0));
        let mut markers = scene.markers.clone();
        let m2 = markers.get_mut(&2).unwrap();
        *m2 = Translation3::new(0.008, 0.0, 0.0)
            * *m2
            * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 2f64.to_radians(), 0.0));
        let inliers = vec![true; n];
        let start = JointStart {
            kind: scene.kind,
            direction: Unit::new_normalize(tilt * scene.direction.into_inner()),
            point_m: scene.point_m + Vector3::new(0.004, 0.0, 0.0045),
            frames: &frames,
            states: &start_states,
            inliers: &inliers,
            zero_sample: 0,
            parent_from_marker: markers,
            reference_from_parent: scene.reference_from_parent,
            times_s: &scene.times_s,
            max_view_px: 2.0,
        };
        (adjust_joint(&start, views).unwrap(), truth, start_states)
    }

    fn axis_error_deg(a: &Adjusted, scene: &Scene) -> f64 {
        pokenet_geom::safe_acos(a.direction.dot(&scene.direction).abs()).to_degrees()
    }

    fn anchor_error_mm(a: &Adjusted, scene: &Scene) -> f64 {
        crate::fit::point_line_distance(&a.anchor_m, &scene.point_m, &scene.direction) * 1e3
    }

    /// Mean and largest |state − truth| of `a`, its states zeroed at the mean of the rest
    /// before the motion.
    fn state_errors(a: &Adjusted, truth: &[f64]) -> (f64, f64) {
        let zero = a.states[..10].iter().sum::<f64>() / 10.0;
        let errors: Vec<f64> = a
            .states
            .iter()
            .zip(truth)
            .map(|(q, t)| (q - zero - t).abs())
            .collect();
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        (mean, errors.iter().copied().fold(0.0, f64::max))
    }

    /// The scene's views with the second camera's time offset dropped, as if its views were
    /// taken at their frame set's time.
    fn offsets_dropped(views: &[CornerView]) -> Vec<CornerView> {
        let mut views = views.to_vec();
        for v in &mut views {
            v.offset_s = 0.0;
        }
        views
    }

    /// The adjustment of `kind`'s scene from [`adjusted`]'s start, its axis error (degrees),
    /// its states' mean and largest error, and their largest error with the second camera's
    /// views taken at their frame set's time.
    fn recovered(kind: JointKind) -> (Scene, Adjusted, f64, (f64, f64), f64) {
        let scene = Scene::new(kind);
        let views = scene.views(|_, _| true);
        let (a, truth, _) = adjusted(&scene, &views, 0.0);
        let axis = axis_error_deg(&a, &scene);
        let states = state_errors(&a, &truth);
        let (late, ..) = adjusted(&scene, &offsets_dropped(&views), 0.0);
        let (_, worst_late) = state_errors(&late, &truth);
        (scene, a, axis, states, worst_late)
    }

    #[test]
    fn a_door_is_recovered_from_its_corners_from_a_start_off_by_degrees_and_millimetres() {
        let (scene, a, axis, (mean, worst), worst_late) = recovered(JointKind::Revolute);
        let anchor = anchor_error_mm(&a, &scene);
        // Measured: 0.007°, 0.04 mm; states 0.017° mean, 0.084° at most (a still door's turn
        // moves its markers in depth, which 8 cm markers at 1.1 m pin to millimetres).
        assert!(axis < 0.05 && anchor < 0.5, "{axis:.3}° {anchor:.2} mm");
        assert!(
            mean.to_degrees() < 0.03 && worst.to_degrees() < 0.15,
            "{:.3}° {:.3}°",
            mean.to_degrees(),
            worst.to_degrees()
        );
        // The second camera's views are 12 ms late, at up to 0.54 rad/s: taken at their frame
        // set's time, the states are off by up to 0.62°.
        assert!(worst_late > 2.0 * worst, "{worst_late} against {worst}");
        assert!(a.rms_px < 0.15, "{} px", a.rms_px);
        // The 1σ from the corners is about the error, not far below or above it.
        assert!(a.axis_sigma_deg > 0.002 && a.axis_sigma_deg < 0.1, "{a:?}");
        assert!(a.anchor_sigma_mm > 0.01 && a.anchor_sigma_mm < 1.0, "{a:?}");
    }

    #[test]
    fn a_drawer_is_recovered_from_its_corners_with_its_second_cameras_late_views() {
        let (_, a, axis, (mean, worst), worst_late) = recovered(JointKind::Prismatic);
        assert!(axis < 0.05, "{axis:.3}°");
        // Measured: 0.13 mm mean, 0.65 mm at most (the drawer slides along the cameras' rays);
        // 1.55 mm at most with the second camera's views taken at their frame set's time.
        assert!(mean < 0.4e-3 && worst < 1.0e-3, "{mean} {worst}");
        assert!(worst_late > 1.5 * worst, "{worst_late} against {worst}");
        assert!(a.anchor_sigma_mm.abs() < f64::EPSILON);
    }

    /// Markers 1 and 2 never seen in one frame set: each group's states are held by one of
    /// its own, and the second group keeps the mean its start gave it (here off by 0.05 rad,
    /// as a stitching would have left it): the corners cannot tell that offset from the
    /// group's placement. The axis is pinned by both groups' motion all the same.
    #[test]
    fn a_group_never_seen_with_the_others_keeps_its_states_mean() {
        let scene = Scene::new(JointKind::Revolute);
        let views = scene.views(|f, id| if f < 40 { id == 1 } else { id == 2 });
        let (a, truth, start) = adjusted(&scene, &views, 0.05);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let change = mean(&a.states[40..]) - mean(&start[40..]);
        assert!(change.abs() < 1e-9, "{change}");
        let off = mean(&a.states[40..]) - mean(&truth[40..]);
        assert!(off > 0.04, "{off}");
        // Within each group the states follow the motion.
        let spread = a.states[40..]
            .iter()
            .zip(&truth[40..])
            .map(|(q, t)| (q - t - off).abs())
            .fold(0.0, f64::max);
        assert!(spread < 0.002, "{spread}");
        assert!(axis_error_deg(&a, &scene) < 0.1, "{a:?}");
    }

    /// A placed marker none of whose views are left (all in outlier frame sets, or dropped)
    /// has no information: the adjustment still stands, and the others' 1σ is what it was
    /// (dishwasher-0048's door and storage_furniture-0031's left door were left unadjusted).
    #[test]
    fn a_placed_marker_without_views_leaves_the_adjustment_standing() {
        let mut scene = Scene::new(JointKind::Revolute);
        let views = scene.views(|_, _| true);
        let (with_two, ..) = adjusted(&scene, &views, 0.0);
        let facing = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        scene.markers.insert(
            3,
            Isometry3::from_parts(Translation3::new(0.1, 0.1, 1.1), facing),
        );
        let (with_unseen, ..) = adjusted(&scene, &views, 0.0);
        assert!(
            axis_error_deg(&with_unseen, &scene) < 0.05,
            "{with_unseen:?}"
        );
        assert!(
            (with_unseen.axis_sigma_deg - with_two.axis_sigma_deg).abs()
                < 0.01 * with_two.axis_sigma_deg,
            "{with_unseen:?} against {with_two:?}"
        );
    }

    /// The analytic Jacobian of a view's corners against central differences of the
    /// residuals, for both joint kinds.
    #[test]
    fn corner_jacobians_match_finite_differences() {
        for kind in [JointKind::Revolute, JointKind::Prismatic] {
            let scene = Scene::new(kind);
            let views = scene.views(|f, _| f == 40);
            let ids: Vec<u32> = scene.markers.keys().copied().collect();
            let x = Params {
                direction: scene.direction,
                point_m: scene.point_m,
                markers: ids.iter().map(|id| scene.markers[id]).collect(),
                states: vec![scene.state_at(scene.times_s[40])],
            };
            let view = &views[3];
            let v = View {
                view,
                sample: 0,
                marker: ids.iter().position(|&id| id == view.marker).unwrap(),
                camera_from_parent: view.camera_from_reference * scene.reference_from_parent,
                rate: 0.3,
            };
            let basis = tangent_basis(&x.direction);
            let analytic = view_terms(kind, &v, &x, &basis).unwrap();
            let n_axis = axis_params(kind);
            let residuals = |x: &Params| view_terms(kind, &v, x, &basis).unwrap().map(|t| t.0);
            let h = 1e-6;
            for column in 0..JACOBIAN_COLUMNS {
                if (n_axis..4).contains(&column) {
                    continue;
                }
                let step = |sign: f64| {
                    let mut dx = DVector::zeros(n_axis + 6 * x.markers.len());
                    let mut dt = Vec::new();
                    match column {
                        c if c < 4 => dx[c] = sign * h,
                        10 => dt.push((0, sign * h)),
                        c => dx[n_axis + 6 * v.marker + c - 4] = sign * h,
                    }
                    residuals(&apply(kind, &x, &dx, &dt))
                };
                let (plus, minus) = (step(1.0), step(-1.0));
                for k in 0..4 {
                    let numeric = (plus[k] - minus[k]) / (2.0 * h);
                    let exact = analytic[k].1.column(column).into_owned();
                    assert!(
                        (numeric - exact).norm() < 1e-4 * (1.0 + exact.norm()),
                        "{kind:?} column {column} corner {k}: {numeric:?} vs {exact:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_state_rate_is_the_slope_of_a_quadratic_through_the_neighbours() {
        // q = 1 + 2t − 3t²: slope 2 at 0, from points on one side only too.
        let q = |t: f64| 1.0 + 2.0 * t - 3.0 * t * t;
        let one_sided: Vec<(f64, f64)> = [0.0, 0.1, 0.2].iter().map(|&t| (t, q(t))).collect();
        assert!((slope_at(&one_sided) - 2.0).abs() < 1e-9);
        let both: Vec<(f64, f64)> = [-0.2, -0.1, 0.1, 0.2].iter().map(|&t| (t, q(t))).collect();
        assert!((slope_at(&both) - 2.0).abs() < 1e-9);
        assert!((slope_at(&[(0.0, 1.0), (0.5, 2.0)]) - 2.0).abs() < 1e-12);
        assert!(slope_at(&[(0.0, 1.0)]).abs() < f64::EPSILON);
        assert!(slope_at(&[(0.1, 1.0), (0.1, 2.0)]).abs() < f64::EPSILON);
    }
}
