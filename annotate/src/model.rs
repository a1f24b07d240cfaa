//! The three joint models as one parametrised pose-at-state function, with minimal local
//! parametrisations for least squares (no gauge freedom left, so the normal matrix is regular).

use nalgebra::{Matrix3, Matrix6, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The kind of a joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointKind {
    /// No relative motion: the child is fixed to its parent.
    Rigid,
    /// Translation along an axis; the state is in metres.
    Prismatic,
    /// Rotation about an axis line; the state is in radians.
    Revolute,
}

impl JointKind {
    /// All kinds, in the order candidates are reported.
    pub const ALL: [JointKind; 3] = [JointKind::Rigid, JointKind::Prismatic, JointKind::Revolute];

    /// The lowercase name (`"rigid"`, `"prismatic"`, `"revolute"`).
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            JointKind::Rigid => "rigid",
            JointKind::Prismatic => "prismatic",
            JointKind::Revolute => "revolute",
        }
    }
}

impl std::fmt::Display for JointKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One observed sample: a position and, for full poses, the rotation `parent_from_child`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sample {
    pub pos: Vector3<f64>,
    pub rot: Option<UnitQuaternion<f64>>,
    /// The link moves at this sample (from the track alone, the same for every model).
    pub moving: bool,
    /// How this sample's errors are weighted by direction; `None`: alike in every direction.
    pub whiten: Option<Whitening>,
}

/// A sample's errors mapped to ones alike in every direction: position and rotation errors
/// (parent frame) each times the inverse square root of their covariance's shape, that shape
/// scaled to a determinant of one so the sample's weight overall (and the likelihood's
/// normalisation) stays as it is.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Whitening {
    pub pos: Matrix3<f64>,
    pub rot: Matrix3<f64>,
}

impl Whitening {
    /// From a pose's covariance `[ω, v]` of the right perturbation in the child frame
    /// ([`crate::PoseSigma::covariance`]) and its rotation `parent_from_child`: the origin's
    /// position error in the parent frame is `R·v`, the rotation error `R·ω`. Each shape's
    /// eigenvalues are held at `floor` times its largest at least. `None` where a block is not
    /// positive definite.
    pub fn of(
        covariance: &Matrix6<f64>,
        parent_from_child: &UnitQuaternion<f64>,
        floor: f64,
    ) -> Option<Self> {
        let r = parent_from_child.to_rotation_matrix().into_inner();
        let block = |k: usize| -> Option<Matrix3<f64>> {
            let c: Matrix3<f64> = r * covariance.fixed_view::<3, 3>(k, k) * r.transpose();
            let c = 0.5 * (c + c.transpose());
            let eigen = c.symmetric_eigen();
            let largest = eigen.eigenvalues.max();
            if !(largest.is_finite() && largest > 0.0) {
                return None;
            }
            let held = eigen.eigenvalues.map(|l| l.max(floor * largest));
            let scale = held.iter().product::<f64>().cbrt();
            let inv_sqrt = held.map(|l| (scale / l).sqrt());
            Some(
                eigen.eigenvectors
                    * Matrix3::from_diagonal(&inv_sqrt)
                    * eigen.eigenvectors.transpose(),
            )
        };
        Some(Self {
            rot: block(0)?,
            pos: block(3)?,
        })
    }
}

impl Sample {
    /// A position error as weighted ([`Sample::whiten`]).
    pub fn whitened_pos(&self, e: Vector3<f64>) -> Vector3<f64> {
        self.whiten.map_or(e, |w| w.pos * e)
    }

    /// A rotation error (rotation vector) as weighted ([`Sample::whiten`]).
    pub fn whitened_rot(&self, e: Vector3<f64>) -> Vector3<f64> {
        self.whiten.map_or(e, |w| w.rot * e)
    }
}

/// A joint model: the child pose as a function of the state `q`.
///
/// * rigid: `T(q) = (r0, p0)`
/// * prismatic: `T(q) = (r0, p0 + q·axis)`
/// * revolute: `T(q) = (Rot(axis, q)·r0, anchor + Rot(axis, q)·(p0 − anchor))`
///
/// Local parameters (`perturb`), chosen so that no parameter change leaves every prediction
/// unchanged (that would make the normal matrix singular):
///
/// | kind | position only | full pose |
/// |---|---|---|
/// | rigid | `p0` (3) | `p0` (3), `r0` (3) |
/// | prismatic | axis (2), `p0` ⊥ axis (2) | + `r0` (3) |
/// | revolute | axis (2), anchor ⊥ axis (2), `p0` along axis and radius (2) | axis (2), anchor ⊥ axis (2), `p0` (3), `r0` about axes ⊥ axis (2) |
#[derive(Debug, Clone, Copy)]
pub(crate) struct Model {
    pub kind: JointKind,
    pub with_rot: bool,
    pub axis: Vector3<f64>,
    pub anchor: Vector3<f64>,
    pub p0: Vector3<f64>,
    pub r0: UnitQuaternion<f64>,
    e1: Vector3<f64>,
    e2: Vector3<f64>,
    radial: Vector3<f64>,
}

/// Two unit vectors completing `n` to a right-handed orthonormal basis.
pub(crate) fn tangent_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if n.x.abs() < 0.6 {
        Vector3::x()
    } else if n.y.abs() < 0.6 {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let e1 = (helper - n * n.dot(&helper)).normalize();
    let e2 = n.cross(&e1);
    (e1, e2)
}

/// Wraps an angle to `(-π, π]`.
pub(crate) fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI { w + TAU } else { w }
}

impl Model {
    pub fn new(
        kind: JointKind,
        with_rot: bool,
        axis: Vector3<f64>,
        anchor: Vector3<f64>,
        p0: Vector3<f64>,
        r0: UnitQuaternion<f64>,
    ) -> Option<Self> {
        let n = axis.try_normalize(1e-12)?;
        let mut m = Self {
            kind,
            with_rot,
            axis: n,
            anchor,
            p0,
            r0,
            e1: Vector3::zeros(),
            e2: Vector3::zeros(),
            radial: Vector3::zeros(),
        };
        m.rebase();
        m.is_finite().then_some(m)
    }

    pub fn is_finite(&self) -> bool {
        self.axis.iter().all(|v| v.is_finite())
            && self.anchor.iter().all(|v| v.is_finite())
            && self.p0.iter().all(|v| v.is_finite())
            && self.r0.coords.iter().all(|v| v.is_finite())
    }

    /// Number of local parameters.
    pub fn n_params(&self) -> usize {
        n_params(self.kind, self.with_rot)
    }

    /// Recomputes the local bases after a change.
    fn rebase(&mut self) {
        let (e1, e2) = tangent_basis(&self.axis);
        self.e1 = e1;
        self.e2 = e2;
        let w = self.p0 - self.anchor;
        let w_perp = w - self.axis * w.dot(&self.axis);
        self.radial = w_perp.try_normalize(1e-12).unwrap_or(e1);
    }

    /// Moves the revolute anchor along the axis to the foot of `point` (a gauge change: no
    /// prediction changes).
    pub fn slide_anchor_to(&mut self, point: &Vector3<f64>) {
        if self.kind == JointKind::Revolute {
            self.anchor += self.axis * (point - self.anchor).dot(&self.axis);
        }
    }

    /// The model after a local parameter step `delta` (length `n_params`).
    pub fn perturb(&self, delta: &[f64]) -> Self {
        let mut m = *self;
        let rot = |v: &[f64]| UnitQuaternion::from_scaled_axis(Vector3::new(v[0], v[1], v[2]));
        match (self.kind, self.with_rot) {
            (JointKind::Rigid, _) => {
                m.p0 += Vector3::new(delta[0], delta[1], delta[2]);
                if self.with_rot {
                    m.r0 = rot(&delta[3..6]) * self.r0;
                }
            }
            (JointKind::Prismatic, _) => {
                m.axis = (self.axis + self.e1 * delta[0] + self.e2 * delta[1]).normalize();
                m.p0 += self.e1 * delta[2] + self.e2 * delta[3];
                if self.with_rot {
                    m.r0 = rot(&delta[4..7]) * self.r0;
                }
            }
            (JointKind::Revolute, false) => {
                m.axis = (self.axis + self.e1 * delta[0] + self.e2 * delta[1]).normalize();
                m.anchor += self.e1 * delta[2] + self.e2 * delta[3];
                m.p0 += self.axis * delta[4] + self.radial * delta[5];
            }
            (JointKind::Revolute, true) => {
                m.axis = (self.axis + self.e1 * delta[0] + self.e2 * delta[1]).normalize();
                m.anchor += self.e1 * delta[2] + self.e2 * delta[3];
                m.p0 += Vector3::new(delta[4], delta[5], delta[6]);
                let w = self.e1 * delta[7] + self.e2 * delta[8];
                m.r0 = UnitQuaternion::from_scaled_axis(w) * self.r0;
            }
        }
        m.rebase();
        m
    }

    /// The predicted child pose at state `q`.
    pub fn predict(&self, q: f64) -> (Vector3<f64>, UnitQuaternion<f64>) {
        match self.kind {
            JointKind::Rigid => (self.p0, self.r0),
            JointKind::Prismatic => (self.p0 + self.axis * q, self.r0),
            JointKind::Revolute => {
                let rot = UnitQuaternion::from_axis_angle(&Unit::new_unchecked(self.axis), q);
                (self.anchor + rot * (self.p0 - self.anchor), rot * self.r0)
            }
        }
    }

    /// The state that best explains a sample (closed form: exact for positions, a weighted
    /// blend of the position angle and the rotation twist for full revolute poses). Revolute
    /// states are in `(-π, π]` relative to `p0`; callers unwrap them along time.
    pub fn project(&self, s: &Sample, sigma_p: f64, sigma_r: f64) -> f64 {
        match self.kind {
            JointKind::Rigid => 0.0,
            JointKind::Prismatic => (s.pos - self.p0).dot(&self.axis),
            JointKind::Revolute => {
                let n = self.axis;
                let w0 = self.p0 - self.anchor;
                let w0 = w0 - n * w0.dot(&n);
                let v = s.pos - self.anchor;
                let v = v - n * v.dot(&n);
                let radius2 = w0.norm_squared().min(v.norm_squared());
                let theta_pos = n.dot(&w0.cross(&v)).atan2(w0.dot(&v));
                match (self.with_rot, s.rot) {
                    (true, Some(r)) => {
                        let rel = r * self.r0.inverse();
                        let qv = rel.quaternion();
                        let theta_rot = wrap_angle(2.0 * qv.imag().dot(&n).atan2(qv.w));
                        let w_rot = 1.0 / (sigma_r * sigma_r);
                        let w_pos = radius2 / (sigma_p * sigma_p);
                        wrap_angle(
                            theta_rot + w_pos / (w_rot + w_pos) * wrap_angle(theta_pos - theta_rot),
                        )
                    }
                    _ => theta_pos,
                }
            }
        }
    }

    /// Residual of a sample at state `q`, scaled by the noise: `[position / σ_p, rotation /
    /// σ_r]` (rotation as the rotation vector of `observed · predicted⁻¹`). Returns the
    /// number of components used (3 or 6).
    pub fn residual(
        &self,
        s: &Sample,
        q: f64,
        sigma_p: f64,
        sigma_r: f64,
        out: &mut [f64; 6],
    ) -> usize {
        let (p, r) = self.predict(q);
        let dp = s.whitened_pos(s.pos - p) / sigma_p;
        out[..3].copy_from_slice(dp.as_slice());
        match (self.with_rot, s.rot) {
            (true, Some(obs)) => {
                let dr = s.whitened_rot((obs * r.inverse()).scaled_axis()) / sigma_r;
                out[3..].copy_from_slice(dr.as_slice());
                6
            }
            _ => 3,
        }
    }

    /// Squared position error (m²) and squared rotation error (rad²) at state `q`, as the fit
    /// weighs them ([`Sample::whiten`]).
    pub fn errors(&self, s: &Sample, q: f64) -> (f64, f64) {
        let (p, r) = self.predict(q);
        let ep = s.whitened_pos(s.pos - p).norm_squared();
        let er = match (self.with_rot, s.rot) {
            (true, Some(obs)) => match s.whiten {
                Some(w) => (w.rot * (obs * r.inverse()).scaled_axis()).norm_squared(),
                None => (obs * r.inverse()).angle().powi(2),
            },
            _ => 0.0,
        };
        (ep, er)
    }

    /// Whether the model has a per-sample state.
    pub fn has_state(&self) -> bool {
        self.kind != JointKind::Rigid
    }
}

/// Number of local parameters of a model kind.
pub(crate) fn n_params(kind: JointKind, with_rot: bool) -> usize {
    match (kind, with_rot) {
        (JointKind::Rigid, false) => 3,
        (JointKind::Rigid, true) => 6,
        (JointKind::Prismatic, false) => 4,
        (JointKind::Prismatic, true) => 7,
        (JointKind::Revolute, false) => 6,
        (JointKind::Revolute, true) => 9,
    }
}

/// How many of a model's first local parameters place its axis line ([`Model::perturb`]):
/// revolute the axis and the anchor across it (4), prismatic the axis (2), rigid none. Models
/// of one link's marker groups share these and differ in the rest (each group's pose at its
/// zero state).
pub(crate) fn shared_params(kind: JointKind) -> usize {
    match kind {
        JointKind::Rigid => 0,
        JointKind::Prismatic => 2,
        JointKind::Revolute => 4,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A position pinned 30 times worse along one direction than across it: the whitening
    /// keeps the product of its weights (determinant one), shrinks an error along that
    /// direction against one across it by the ratio the floor allows, and turns with the pose.
    #[test]
    fn whitening_weighs_errors_by_the_shape_of_their_covariance() {
        let weak = Vector3::new(1.0, 2.0, 2.0) / 3.0;
        let across = Vector3::new(2.0, -1.0, 0.0).normalize();
        let mut covariance = Matrix6::identity() * 1e-6;
        let position = Matrix3::identity() * 1e-8 + weak * weak.transpose() * (9e-6 - 1e-8);
        covariance.fixed_view_mut::<3, 3>(3, 3).copy_from(&position);
        let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -0.2, 0.5));
        for floor in [1e-4, 0.01] {
            let w = Whitening::of(&covariance, &turn, floor).unwrap();
            assert!(
                (w.pos.determinant() - 1.0).abs() < 1e-9,
                "{}",
                w.pos.determinant()
            );
            assert!((w.rot - Matrix3::identity()).norm() < 1e-9);
            let ratio = (w.pos * (turn * weak)).norm() / (w.pos * (turn * across)).norm();
            // Every variance is held at `floor` of the largest at least, so the weights
            // differ by 1/√floor at most.
            let expected = (1e-8 / 9e-6_f64).max(floor).sqrt();
            assert!(
                (ratio - expected).abs() < 1e-6 * expected.max(1.0),
                "{ratio} {expected}"
            );
        }
        // Not positive definite: no weights.
        assert!(Whitening::of(&Matrix6::zeros(), &turn, 0.01).is_none());
    }

    #[test]
    fn revolute_projection_inverts_prediction() {
        let m = Model::new(
            JointKind::Revolute,
            true,
            Vector3::new(0.1, 0.2, 1.0),
            Vector3::new(0.3, -0.2, 0.1),
            Vector3::new(0.5, 0.4, 0.2),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.2, 0.1, -0.3)),
        )
        .unwrap();
        for q in [-2.5, -0.3, 0.0, 0.7, 3.0] {
            let (pos, rot) = m.predict(q);
            let s = Sample {
                pos,
                rot: Some(rot),
                moving: false,
                whiten: None,
            };
            assert!((m.project(&s, 1e-3, 1e-2) - q).abs() < 1e-9, "{q}");
            let mut r = [0.0; 6];
            assert_eq!(m.residual(&s, q, 1e-3, 1e-2, &mut r), 6);
            assert!(r.iter().all(|v| v.abs() < 1e-9));
        }
    }

    #[test]
    fn perturbation_changes_predictions_in_every_direction() {
        // No gauge freedom: every local parameter moves some prediction.
        for kind in JointKind::ALL {
            for with_rot in [false, true] {
                let m = Model::new(
                    kind,
                    with_rot,
                    Vector3::new(0.0, 0.3, 1.0),
                    Vector3::new(0.1, 0.0, 0.0),
                    Vector3::new(0.5, 0.2, 0.1),
                    UnitQuaternion::identity(),
                )
                .unwrap();
                let n = m.n_params();
                let states = [0.0, 0.3, 0.6, 0.9];
                let latent = if m.has_state() { states.len() } else { 0 };
                let mut columns = nalgebra::DMatrix::zeros(states.len() * 6, n + latent);
                for (i, &q) in states.iter().enumerate().take(latent) {
                    let (pa, ra) = m.predict(q - 1e-6);
                    let (pb, rb) = m.predict(q + 1e-6);
                    let dp = (pb - pa) / 2e-6;
                    let dr = (rb * ra.inverse()).scaled_axis() / 2e-6;
                    for c in 0..3 {
                        columns[(6 * i + c, n + i)] = dp[c];
                        columns[(6 * i + 3 + c, n + i)] = if with_rot { dr[c] } else { 0.0 };
                    }
                }
                for k in 0..n {
                    let mut delta = vec![0.0; n];
                    delta[k] = 1e-6;
                    let mp = m.perturb(&delta);
                    for (i, &q) in states.iter().enumerate() {
                        let (p0, r0) = m.predict(q);
                        let (p1, r1) = mp.predict(q);
                        let dp = (p1 - p0) / 1e-6;
                        let dr = (r1 * r0.inverse()).scaled_axis() / 1e-6;
                        for c in 0..3 {
                            columns[(6 * i + c, k)] = dp[c];
                            columns[(6 * i + 3 + c, k)] = if with_rot { dr[c] } else { 0.0 };
                        }
                    }
                }
                // The states' directions must be independent of the parameters too.
                let rank = columns.svd(false, false).rank(1e-6);
                assert_eq!(rank, n + latent, "{kind} with_rot={with_rot}");
            }
        }
    }

    #[test]
    fn wrap_angle_range() {
        use std::f64::consts::PI;
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-12);
    }
}
