//! One joint fitted to several marker groups of one link at once: one axis line for all of
//! them, each group with its own pose at the zero state.
//!
//! The joint's axis line is a property of the link's motion relative to its parent, not of
//! the frame its markers are tracked in: every rigidly attached group's track is
//! `parent_from_group(t) = J(θ(t)) · parent_from_group(0)`, with one `J` for all groups.
//! A stitched link's track ([`crate::stitch_detached_groups`]) takes each placed group's
//! pose on the link as known, so its fit follows the group that the others were placed
//! through. Fitting every group's track with the axis line shared and each group's pose at
//! its zero free lets each group pin the axis as well as its own views do (box-0041: the
//! lid's own markers, 0.15° by their own fit, against 0.7° for the group that placed them).
//! Each group's states keep the offset their hand-over gave: the models' parametrisation
//! fixes a group's turn about the axis (revolute) or its position along it (prismatic),
//! which its states would otherwise trade with.

use nalgebra::{Isometry3, Point3, Translation3, Unit, Vector3};

use crate::lm::{self, Noise};
use crate::model::{JointKind, Model, Sample};

/// Squared scaled residual (6 components: a chi-square with 6 degrees of freedom at
/// 99.9 %) beyond which a group's sample is an outlier of the shared fit.
const OUTLIER_CHI2: f64 = 22.46;
/// Least inliers of every group; with fewer, its own six parameters are barely pinned.
const MIN_GROUP_INLIERS: usize = 8;
/// Least share of a group's starting inliers that the shared joint must explain: a group
/// whose track no joint shared with the others explains (one that slides where the others
/// turn) is not placed by it.
const MIN_KEPT_SHARE: f64 = 0.5;

/// One group's track for [`fit_shared_axis`].
pub(crate) struct GroupTrack {
    /// `parent_from_group` per sample.
    pub poses: Vec<Isometry3<f64>>,
    /// Which samples to start from (the group's own fit's inliers).
    pub inliers: Vec<bool>,
    /// The group's pose at the zero state, to start from: its turn about the axis (or its
    /// position along it) is kept.
    pub at_zero: Isometry3<f64>,
    /// Its noise (its own fit's): position σ, metres, and rotation σ, radians.
    pub noise_m: f64,
    pub noise_rad: f64,
}

/// Fits one `kind` joint to every group's track (full poses) with one axis line, starting
/// from `direction` and `anchor_m`, each group's residuals scaled by its noise; returns each
/// group's pose at the zero state (`parent_from_group`). `None` for a rigid joint, for fewer
/// than two groups (or a group whose inliers are not one per pose), where a group keeps
/// fewer than [`MIN_GROUP_INLIERS`] inliers or under [`MIN_KEPT_SHARE`] of its starting
/// ones, or where the fit does not converge to finite figures.
pub(crate) fn fit_shared_axis(
    kind: JointKind,
    direction: &Unit<Vector3<f64>>,
    anchor_m: &Point3<f64>,
    groups: &[GroupTrack],
) -> Option<Vec<Isometry3<f64>>> {
    if kind == JointKind::Rigid
        || groups.len() < 2
        || groups.iter().any(|g| g.inliers.len() != g.poses.len())
    {
        return None;
    }
    let noise: Vec<Noise> = groups
        .iter()
        .map(|g| Noise {
            sigma_p: g.noise_m,
            sigma_r: g.noise_rad,
        })
        .collect();
    if noise.iter().any(|n| {
        !(n.sigma_p.is_finite() && n.sigma_p > 0.0 && n.sigma_r.is_finite() && n.sigma_r > 0.0)
    }) {
        return None;
    }
    let samples: Vec<Vec<Sample>> = groups
        .iter()
        .map(|g| {
            g.poses
                .iter()
                .map(|p| Sample {
                    pos: p.translation.vector,
                    rot: Some(p.rotation),
                    moving: false,
                    whiten: None,
                })
                .collect()
        })
        .collect();
    let count: usize = samples.iter().map(Vec::len).sum();
    let centroid = samples
        .iter()
        .flatten()
        .map(|s| s.pos)
        .sum::<Vector3<f64>>()
        / count.max(1) as f64;
    let mut models = Vec::with_capacity(groups.len());
    let mut states = Vec::with_capacity(groups.len());
    for ((g, s), noise) in groups.iter().zip(&samples).zip(&noise) {
        let model = Model::new(
            kind,
            true,
            direction.into_inner(),
            anchor_m.coords,
            g.at_zero.translation.vector,
            g.at_zero.rotation,
        )?;
        let mut q: Vec<f64> = s
            .iter()
            .map(|s| model.project(s, noise.sigma_p, noise.sigma_r))
            .collect();
        if kind == JointKind::Revolute {
            let every = vec![true; q.len()];
            crate::fit::unwrap_by_inliers(&mut q, &every);
        }
        models.push(model);
        states.push(q);
    }
    let mut inliers: Vec<Vec<bool>> = groups.iter().map(|g| g.inliers.clone()).collect();
    let starting: Vec<usize> = inliers
        .iter()
        .map(|i| i.iter().filter(|v| **v).count())
        .collect();
    // Refine from the groups' own inliers; then keep what the shared joint explains and
    // refine once more.
    for round in 0..2 {
        let too_few = inliers.iter().zip(&starting).any(|(i, &start)| {
            let kept = i.iter().filter(|v| **v).count();
            #[allow(clippy::cast_precision_loss)]
            let share = kept as f64 / start.max(1) as f64;
            kept < MIN_GROUP_INLIERS || share < MIN_KEPT_SHARE
        });
        if too_few {
            return None;
        }
        let mut lm_groups: Vec<lm::Group<'_>> = models
            .iter()
            .zip(&states)
            .zip(&samples)
            .zip(&inliers)
            .zip(&noise)
            .map(|((((m, q), s), i), noise)| lm::Group {
                model: *m,
                states: q.clone(),
                samples: s,
                inliers: i,
                noise: *noise,
            })
            .collect();
        let refined = lm::refine_groups(&mut lm_groups, &centroid, 30);
        if !refined.cost.is_finite() {
            return None;
        }
        for (k, g) in lm_groups.into_iter().enumerate() {
            models[k] = g.model;
            states[k] = g.states;
        }
        if round == 1 {
            break;
        }
        for (((m, (s, q)), i), noise) in models
            .iter()
            .zip(samples.iter().zip(&mut states))
            .zip(&mut inliers)
            .zip(&noise)
        {
            // The outliers' states: what best explains each, next to its neighbour's.
            crate::fit::project_outliers(m, s, *noise, q, i);
            let mut r = [0.0; 6];
            for (k, sample) in s.iter().enumerate() {
                let n = m.residual(sample, q[k], noise.sigma_p, noise.sigma_r, &mut r);
                i[k] = r[..n].iter().map(|v| v * v).sum::<f64>() <= OUTLIER_CHI2;
            }
        }
    }
    models.iter().all(Model::is_finite).then(|| {
        models
            .iter()
            .map(|m| Isometry3::from_parts(Translation3::from(m.p0), m.r0))
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use nalgebra::UnitQuaternion;

    use super::*;

    /// A marker group's pose at state zero, its track and its noise (metres).
    type Group = (Isometry3<f64>, Vec<Isometry3<f64>>, f64);

    /// A small deterministic jitter in [-1, 1].
    fn jitter(k: usize) -> f64 {
        ((k as f64 * 12.9898).sin() * 43_758.545_3).fract() * 2.0 - 1.0
    }

    /// A lid's hinge and two marker groups on the lid: the front one seen from 0 to 0.6 rad
    /// with 0.2 mm noise, the inner one from 0.5 to 1.4 rad with 0.5 mm noise (each
    /// coordinate uniform within it). Returns the
    /// axis, a point on it and each group's pose at state zero and its track.
    fn lid() -> (Unit<Vector3<f64>>, Point3<f64>, Vec<Group>) {
        let axis = Unit::new_normalize(Vector3::new(-0.94, -0.15, 0.29));
        let anchor = Point3::new(0.02, -0.16, 0.10);
        let rests = [
            Isometry3::from_parts(
                Translation3::new(0.05, 0.10, 0.30),
                UnitQuaternion::from_euler_angles(0.2, -0.1, 0.4),
            ),
            Isometry3::from_parts(
                Translation3::new(-0.08, 0.22, 0.18),
                UnitQuaternion::from_euler_angles(-0.5, 0.3, 1.1),
            ),
        ];
        let spans = [(0.0, 0.6, 2e-4), (0.5, 1.4, 5e-4)];
        let groups = rests
            .iter()
            .zip(spans)
            .enumerate()
            .map(|(g, (rest, (from, to, noise_m)))| {
                let track = (0..60_u32)
                    .map(|i| {
                        let q = from + (to - from) * f64::from(i) / 59.0;
                        let k = 1000 * g + 7 * i as usize;
                        let turn = Isometry3::rotation_wrt_point(
                            UnitQuaternion::from_axis_angle(&axis, q),
                            anchor,
                        );
                        let noise = Isometry3::from_parts(
                            Translation3::from(
                                Vector3::new(jitter(k), jitter(k + 1), jitter(k + 2)) * noise_m,
                            ),
                            UnitQuaternion::from_scaled_axis(
                                Vector3::new(jitter(k + 3), jitter(k + 4), jitter(k + 5)) * 1e-3,
                            ),
                        );
                        noise * turn * rest
                    })
                    .collect();
                (*rest, track, noise_m)
            })
            .collect();
        (axis, anchor, groups)
    }

    fn start(rest: &Isometry3<f64>, axis: &Unit<Vector3<f64>>, k: usize) -> Isometry3<f64> {
        // Off by 6 mm and a 1° tilt across the axis, as a placement through a joint fitted
        // with its axis off would be (its turn about the axis, the hand-over's, is kept).
        let (e1, _) = crate::model::tangent_basis(axis);
        let shift = Vector3::new(jitter(k), jitter(k + 1), jitter(k + 2)).normalize() * 0.006;
        Isometry3::from_parts(
            Translation3::from(rest.translation.vector + shift),
            UnitQuaternion::from_scaled_axis(e1 * 1.0_f64.to_radians()) * rest.rotation,
        )
    }

    fn tracks(groups: &[Group], axis: &Unit<Vector3<f64>>) -> Vec<GroupTrack> {
        groups
            .iter()
            .enumerate()
            .map(|(g, (rest, poses, noise_m))| GroupTrack {
                inliers: vec![true; poses.len()],
                poses: poses.clone(),
                at_zero: if g == 0 {
                    *rest
                } else {
                    start(rest, axis, 40 * g)
                },
                noise_m: *noise_m,
                noise_rad: 1e-3,
            })
            .collect()
    }

    /// Two groups placed on each other through an axis 2° off and 8 mm aside: the shared fit
    /// places them as they are, to well under the start's 6 mm and 1° (the inner group's pose
    /// at zero lies 0.5 rad and more from its views, so its noise counts several times).
    #[test]
    fn groups_placed_through_a_wrong_axis_are_placed_again_by_all_their_views() {
        let (axis, anchor, groups) = lid();
        let (e1, e2) = crate::model::tangent_basis(&axis);
        let wrong_axis = Unit::new_normalize(axis.into_inner() + e2 * 2.0_f64.to_radians().tan());
        let wrong_anchor = anchor + e1 * 0.008;
        let truth = groups[0].0.inverse() * groups[1].0;
        let tracks = tracks(&groups, &axis);
        let before = tracks[0].at_zero.inverse() * tracks[1].at_zero;
        let offset = |x: &Isometry3<f64>| {
            (
                (x.translation.vector - truth.translation.vector).norm() * 1e3,
                x.rotation.angle_to(&truth.rotation).to_degrees(),
            )
        };
        let (before_mm, before_deg) = offset(&before);
        assert!(
            before_mm > 5.0 && before_deg > 0.9,
            "{before_mm} {before_deg}"
        );
        let at_zero = fit_shared_axis(JointKind::Revolute, &wrong_axis, &wrong_anchor, &tracks)
            .expect("a shared fit");
        let (mm, deg) = offset(&(at_zero[0].inverse() * at_zero[1]));
        assert!(mm < 1.5 && deg < 0.2, "{mm} mm {deg}°");
    }

    /// A group whose track slides 20 mm without turning cannot share a hinge with one that
    /// turns: the fit refuses rather than bend the hinge to it.
    #[test]
    fn a_group_no_hinge_explains_is_refused() {
        let (axis, anchor, mut groups) = lid();
        let rest = groups[1].0;
        groups[1].1 = (0..60_u32)
            .map(|i| {
                let t = Translation3::new(0.02 * f64::from(i) / 59.0, 0.0, 0.0);
                t * rest
            })
            .collect();
        let tracks = tracks(&groups, &axis);
        assert!(fit_shared_axis(JointKind::Revolute, &axis, &anchor, &tracks).is_none());
        // One group alone is no shared fit.
        assert!(fit_shared_axis(JointKind::Revolute, &axis, &anchor, &tracks[..1]).is_none());
    }
}
