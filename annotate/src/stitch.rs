//! Placing a link's detached marker groups on the link through its joint.
//!
//! A door's front markers are seen while it is nearly closed and its inner markers while it
//! is open, but maybe never both at once: the tracker cannot tie the two groups together by
//! co-visibility ([`crate::LinkTracking::detached`]) and tracks each on its own. Both move with
//! the same joint, though. [`stitch_detached_groups`] fits the joint to each group's track
//! relative to the still base and takes the model (axis, anchor and states `θ`) of the
//! *dominant* group: among those that move, the one through whose joint the most other groups
//! can be placed; on a tie not one that only slides while another group turns by 10° or more
//! about an axis known to 2° (a slide cannot turn it), then one that moves clearly
//! ([`CLEAR_MOTION`] times the least motion), then among those the one whose own fit pins
//! the axis best (the least axis 1σ: the stitched fit follows the dominant group, so its
//! errors become the link's), and among groups that barely move the one that moves most.
//! Every other group's track is a rigid offset of it,
//! `base_from_group(t) = J(θ(t)) · base_from_dominant(0) · dominant_from_group`, where `J`
//! is the joint's motion. The group's own states relative to its first kept sighting, `φ`,
//! come from its poses alone (its rotation about the axis, or its travel along it); only
//! their offset to `θ` is unknown, and continuity gives it. Where one group's sightings end
//! and the other's begin within [`MAX_HAND_OVER_GAP_S`], one polynomial in time (degree 0 to
//! 3, chosen by `AICc`) runs through both sides' states with the offset as one more unknown, so
//! a door that speeds up across the gap is followed rather than cut by straight lines; where
//! both are seen at once they are compared directly. These estimates are combined by their
//! weighted median, weighted by inverse variance (the gap's leverage times the samples'
//! noise). A sample that the others' polynomial misses by far more than their scatter and
//! than half of what its side moved is left out of it (a view flipped as a group leaves
//! sight). Where every hand-over that ties a group has a side at rest and no frame set sees
//! both, the link may have started or ended a swing while neither was seen, which no
//! polynomial through the two sides follows: the QA warns that the states of one of them may
//! be off by that swing. Only samples the fits keep hand over: the dominant group's inliers,
//! and the group's own fit's inliers where that fit moves (a view seen at a grazing angle as
//! a group leaves sight can be far off); where that leaves no hand-over, all samples do. Then
//! `dominant_from_group` is the mean over the group's kept frames of
//! `(J(φ + c) · base_from_dominant(0))⁻¹ · base_from_group`, which must agree over all its
//! frames (within [`MAX_SPREAD_DEG`] and [`MAX_SPREAD_MM`] RMS) or the group is left out. An
//! error in the offset only shifts the group's states.
//!
//! Placed through the dominant group's joint, every group inherits that joint's errors (the
//! dominant group of box-0041's lid pinned its axis to 0.7°; the lid's own markers, placed
//! by it, to 0.15° by their own fit, and the stitched axis was 1.6° off). So the placements
//! are made again ([`FitOptions::shared_axis`]): the joint is fitted to every placed group's
//! track at once, with one axis line for all and each group's pose at its zero state free
//! (each starting from its placement, with its own fit's inliers and noise); each group keeps
//! its turn about the axis (or its position along it), the hand-over's offset. A group that
//! the shared joint cannot explain (it keeps under half its inliers) leaves every placement
//! as it was. The final fit over the stitched track checks them again. Where
//! that fit chooses another joint type than the dominant group's, the placements were wrong
//! after all, and the next group in the order above gives the model instead (box-0008: the
//! lid's one small front marker, its depth noise along the camera's ray fitted as a 27 mm
//! slide, placed the inner markers, and the track stitched through it turned by 20°); where
//! no group's stitched track keeps its joint type, the link is left as it was tracked. Where
//! the link's own markers cannot be placed but a dominant group can carry the link, the link
//! is tracked by that group instead.
//!
//! The placements are made through the dominant group's joint, so a fit over the stitched
//! track takes each placed group's six degrees of freedom as known and its 1σ is too small
//! (dishwasher-0004: 0.14° for an axis 2.0° off). With those offsets free only each group's
//! own motion tells the joint, so a stitched link records the least 1σ its joint can claim,
//! the placed groups' own fits combined by inverse variance ([`StitchedSigma`]), scaled by
//! their Birge ratio where they disagree with the stitched joint beyond their 1σ; the
//! pipeline reports the larger of it and the stitched fit's.
//!
//! The base stands still in front of still cameras: its groups are placed from their
//! averaged poses.

use nalgebra::{DMatrix, DVector, Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use pokenet_geom::Transform;
use pokenet_geom::frame::{Camera, Link, Marker};

use crate::fit::point_line_distance;
use crate::pipeline::{MIN_FIT_FRAMES, centroid_m, fit_relative, relative_poses, static_pose};
use crate::shared::{GroupTrack, fit_shared_axis};
use crate::{AnnotateError, FitOptions, JointFit, JointKind, StitchedSigma, Tracking};

/// Longest gap between one group's last sighting and the other's first that still ties their
/// states, seconds.
pub const MAX_HAND_OVER_GAP_S: f64 = 0.5;
/// A group whose per-frame placements scatter more than this (RMS angle) about their mean is
/// not placed, degrees.
pub const MAX_SPREAD_DEG: f64 = 6.0;
/// The same for the placements' positions, millimetres.
pub const MAX_SPREAD_MM: f64 = 25.0;
/// A group's turn at least this large outranks groups that look like sliding, radians (10°).
const STRONG_TURN_RAD: f64 = 10.0 * std::f64::consts::PI / 180.0;
/// A group moves clearly when its track moves at least this many times the least motion of
/// a joint; the group that gives the joint model is one that moves clearly, where any does.
pub const CLEAR_MOTION: f64 = 3.0;
/// A group's clear turn takes the model from groups that only slide where its axis is known
/// to within this (1σ), degrees.
const CLEAR_TURN_MAX_SIGMA_DEG: f64 = 2.0;
/// A hand-over's sample that the others' polynomial misses by more than this many times
/// their scatter is left out ([`without_wild_samples`]).
const WILD_SIGMAS: f64 = 8.0;
/// ... and by more than this for a revolute joint, radians (0.5°: views that agree to within
/// it are noise, however precise the others are) ...
const WILD_FLOOR_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;
/// ... or a prismatic one, metres.
const WILD_FLOOR_M: f64 = 0.002;

/// A hand-over side whose states span at most this, radians (2°), stands still ...
const STILL_SPAN_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;
/// ... or metres.
const STILL_SPAN_M: f64 = 0.005;

/// The most a still side's states span in a `kind` joint's states.
fn still_span(kind: JointKind) -> f64 {
    match kind {
        JointKind::Prismatic => STILL_SPAN_M,
        _ => STILL_SPAN_RAD,
    }
}

/// The least miss of a wild hand-over sample in a `kind` joint's states.
fn wild_floor(kind: JointKind) -> f64 {
    match kind {
        JointKind::Prismatic => WILD_FLOOR_M,
        _ => WILD_FLOOR_RAD,
    }
}
/// Samples on each side of a hand-over that tie its states, at most.
const SIDE_SAMPLES: usize = 6;
/// Highest degree of the polynomial in time through a hand-over's samples.
const MAX_HAND_OVER_DEGREE: usize = 3;
/// How far back from a hand-over those samples may lie, seconds.
const SIDE_S: f64 = 0.4;
/// Least frame sets of a group's track for it to be placed at all.
const MIN_PLACE_FRAMES: usize = 3;

/// Per piece, its placement on the dominant piece with what [`place`] returns beside it, or
/// why it cannot be placed.
type Placements = Vec<Result<(Isometry3<f64>, usize, bool), String>>;

/// One tracked group of a link relative to the base: the link's own markers (`index` 0) or a
/// detached group (`index` k + 1 for `detached[k]`).
struct Piece {
    /// `base_from_piece` per frame set.
    relative: Vec<Option<Isometry3<f64>>>,
    /// Centroid of its markers in its frame.
    centroid: Point3<f64>,
    /// The joint fit to its track, with the frame set of each sample.
    fit: Option<(Vec<usize>, JointFit)>,
}

impl Piece {
    /// `base_from_piece` at its fit's state zero: the mean over the fit's inliers of
    /// `J(−θ) · base_from_piece`; `None` without a fit with an axis or inliers.
    fn at_zero(&self) -> Option<Isometry3<f64>> {
        let (frames, fit) = self.fit.as_ref()?;
        let at_zero: Vec<Isometry3<f64>> = frames
            .iter()
            .enumerate()
            .filter(|(i, _)| fit.inliers[*i])
            .filter_map(|(i, &f)| Some(motion(fit, -fit.states[i])? * self.relative[f]?))
            .collect();
        crate::tracking::mean_pose(&at_zero)
    }
}

/// Places the detached marker groups of every link on the link where the data allow it (see
/// the module docs), stitching their frame sets into the link's track; returns what it did
/// as warnings. Groups it cannot place stay in `detached`, with a warning that their views are
/// unused.
pub fn stitch_detached_groups(
    tracking: &mut Tracking,
    options: &FitOptions,
) -> Result<Vec<String>, AnnotateError> {
    let mut warnings = Vec::new();
    if tracking.links.is_empty() {
        return Ok(warnings);
    }
    if !tracking.links[0].detached.is_empty() {
        stitch_base(tracking, &mut warnings);
    }
    for link in 1..tracking.links.len() {
        if !tracking.links[link].detached.is_empty() {
            stitch_link(tracking, link, options, &mut warnings)?;
        }
    }
    for link in &tracking.links {
        for g in &link.detached {
            warnings.push(format!(
                "link {:?}: markers {:?} ({} views) could not be placed on the link (never seen \
                 together with its other markers{}); their views are unused",
                link.name,
                g.group_from_marker.keys().collect::<Vec<_>>(),
                g.views,
                g.unplaced_because
                    .as_ref()
                    .map_or(String::new(), |r| format!(", and {r}"))
            ));
        }
    }
    Ok(warnings)
}

/// The base's groups, from the averaged poses of still groups.
fn stitch_base(tracking: &mut Tracking, warnings: &mut Vec<String>) {
    let base = &mut tracking.links[0];
    let Some(camera_from_base) = static_pose(&base.poses).map(|p| *p.isometry()) else {
        return;
    };
    let detached = std::mem::take(&mut base.detached);
    for g in detached {
        let seen = g.poses.iter().flatten().count();
        let Some(camera_from_group) = (seen >= MIN_FIT_FRAMES)
            .then(|| static_pose(&g.poses))
            .flatten()
            .map(|p| *p.isometry())
        else {
            base.detached.push(g);
            continue;
        };
        let base_from_group = camera_from_base.inverse() * camera_from_group;
        let ids: Vec<u32> = g.group_from_marker.keys().copied().collect();
        merge(base, &g, &base_from_group);
        warnings.push(format!(
            "link {:?}: markers {ids:?} ({} views), never seen together with its other markers, \
             were placed from the still base's averaged poses",
            base.name, g.views
        ));
    }
}

/// Adds a group's markers and its frame sets (where the link itself is unseen) to the link.
fn merge(
    link: &mut crate::LinkTracking,
    group: &crate::tracking::DetachedGroup,
    link_from_group: &Isometry3<f64>,
) {
    for (id, x) in &group.group_from_marker {
        link.link_from_marker.insert(
            *id,
            Transform::<Link, Marker>::from_isometry(link_from_group * x.isometry()),
        );
    }
    let group_from_link = link_from_group.inverse();
    for (f, p) in group.poses.iter().enumerate() {
        if link.poses[f].is_none()
            && let Some(p) = p
        {
            link.poses[f] = Some(Transform::<Camera, Link>::from_isometry(
                p.isometry() * group_from_link,
            ));
            link.rms_px[f] = group.rms_px[f];
            // The group origin's figures: the link pose is the group's moved by a fixed
            // offset; its covariance moved into the link frame.
            if let Some(slot) = link.sigma_per_px.get_mut(f) {
                *slot = group
                    .sigma_per_px
                    .get(f)
                    .copied()
                    .flatten()
                    .map(|s| s.moved(&group_from_link));
            }
        }
    }
    link.frames_seen = link.poses.iter().flatten().count();
}

/// The least 1σ a fit over a stitched track can claim ([`StitchedSigma`]): the placed pieces'
/// own fits of the joint's type, their information summed; the anchor's taken at `anchor`
/// (a piece's anchor 1σ grows along the axis by its axis 1σ). Pieces whose own fit is of
/// another type, or has no finite 1σ, tell nothing. `None` where none tells anything.
///
/// The stitched fit follows the piece the others were placed through, so where that piece is
/// off, the stitched joint is off with it, and the pieces' own fits disagree with it by more
/// than their 1σ (box-0041: the lid's own markers, 0.15°, lay 1.5° from the stitched axis of
/// the group they were placed by). Each sum is then scaled by the Birge ratio, the root mean
/// square over the pieces of their distance from the stitched joint (`direction`, and the
/// `anchor` from the piece's axis line) in their own 1σ, where it exceeds 1: the scale the
/// Particle Data Group puts on a mean of measurements that disagree.
fn stitched_sigma(
    pieces: &[Piece],
    placed: &[Option<Isometry3<f64>>],
    kind: JointKind,
    direction: &Unit<Vector3<f64>>,
    anchor: &Point3<f64>,
) -> Option<StitchedSigma> {
    let (mut axis_information, mut anchor_information) = (0.0, 0.0);
    let (mut axis_chi2, mut anchor_chi2, mut count) = (0.0, 0.0, 0.0);
    for (piece, _) in pieces.iter().zip(placed).filter(|(_, x)| x.is_some()) {
        let Some((_, fit)) = &piece.fit else {
            continue;
        };
        let Some(axis) = fit.axis.as_ref().filter(|_| fit.kind == kind) else {
            continue;
        };
        let axis_rad = axis.axis_sigma_deg.to_radians();
        let along_m = (anchor - axis.anchor_m).dot(&axis.direction);
        let anchor_m = (axis.anchor_sigma_mm * 1e-3).hypot(axis_rad * along_m);
        if axis_rad.is_finite() && axis_rad > 0.0 && anchor_m.is_finite() && anchor_m > 0.0 {
            axis_information += axis_rad.powi(-2);
            anchor_information += anchor_m.powi(-2);
            let angle_rad = pokenet_geom::safe_acos(axis.direction.dot(direction).abs());
            let off_line_m = point_line_distance(anchor, &axis.anchor_m, &axis.direction);
            axis_chi2 += (angle_rad / axis_rad).powi(2);
            anchor_chi2 += (off_line_m / anchor_m).powi(2);
            count += 1.0;
        }
    }
    let birge = |chi2: f64| (chi2 / count).sqrt().max(1.0);
    let (axis_birge, anchor_birge) = (birge(axis_chi2), birge(anchor_chi2));
    (axis_information > 0.0).then(|| StitchedSigma {
        axis_sigma_deg: axis_information.sqrt().recip().to_degrees() * axis_birge,
        anchor_sigma_mm: anchor_information.sqrt().recip() * 1e3 * anchor_birge,
        disagreement: axis_birge.max(anchor_birge),
    })
}

/// The joint's motion `J(q)` in the parent frame.
pub(crate) fn motion(fit: &JointFit, q: f64) -> Option<Isometry3<f64>> {
    let axis = fit.axis.as_ref()?;
    match fit.kind {
        JointKind::Rigid => None,
        JointKind::Prismatic => Some(Isometry3::from_parts(
            Translation3::from(axis.direction.into_inner() * q),
            UnitQuaternion::identity(),
        )),
        JointKind::Revolute => Some(Isometry3::rotation_wrt_point(
            UnitQuaternion::from_axis_angle(&axis.direction, q),
            axis.anchor_m,
        )),
    }
}

/// How much a fit moves, in multiples of the least motion the fitter calls a joint.
fn motion_score(fit: &JointFit, options: &FitOptions) -> f64 {
    let range = fit.observed_range[1] - fit.observed_range[0];
    match fit.kind {
        JointKind::Rigid => 0.0,
        JointKind::Prismatic => range / options.min_travel_m,
        JointKind::Revolute => range / options.min_rotation_rad,
    }
}

/// A piece's state relative to its pose `reference`, along the joint's axis: its rotation
/// about the axis (revolute) or its travel along it (prismatic).
pub(crate) fn relative_state(
    kind: JointKind,
    axis: &Unit<Vector3<f64>>,
    reference: &Isometry3<f64>,
    pose: &Isometry3<f64>,
) -> f64 {
    match kind {
        JointKind::Revolute => {
            let q = (pose * reference.inverse()).rotation;
            let (w, v) = (q.w, q.imag());
            let s = if w < 0.0 { -1.0 } else { 1.0 };
            2.0 * (s * v.dot(axis)).atan2(s * w)
        }
        _ => (pose.translation.vector - reference.translation.vector).dot(axis),
    }
}

/// One hand-over's estimate of the state offset `c` ([`hand_over_offset`]).
#[derive(Debug, Clone, Copy)]
struct HandOver {
    /// The offset, rad or m.
    c: f64,
    /// Its variance per unit of sample variance, `(AᵀA)⁻¹` at `c`: how well the hand-over's
    /// timing (its gap, its samples on either side) pins the offset.
    leverage: f64,
    /// The fit's residual sum of squares and degrees of freedom, for the samples' noise.
    rss: f64,
    dof: usize,
}

/// The offset `c` with `θ ≈ φ + c` across one hand-over: one polynomial in time through both
/// sides' samples, `θ(t) = p(t)` before and `φ(t) + c = p(t)` after (or the other way round),
/// fitted by least squares together with `c`. Its degree (0 to [`MAX_HAND_OVER_DEGREE`]) is
/// the one with the least `AICc`, so a door that speeds up across the gap is followed by a cubic
/// where its samples are precise and by a line where they scatter. `before` holds the series
/// seen up to the hand-over, `after` the other, `before_is_theta` whether the first is θ's.
fn hand_over_offset(
    before: &[(f64, f64)],
    after: &[(f64, f64)],
    before_is_theta: bool,
    mid_s: f64,
    wild_floor: f64,
) -> Option<HandOver> {
    if before.is_empty() || after.is_empty() {
        return None;
    }
    // Samples (time, value, whether of the later series).
    let all: Vec<(f64, f64, bool)> = before
        .iter()
        .map(|&(t, v)| (t, v, false))
        .chain(after.iter().map(|&(t, v)| (t, v, true)))
        .collect();
    let samples = without_wild_samples(all, mid_s, wild_floor);
    let n = samples.len();
    // The best degree by `AICc`, and the fit of the highest degree up to 1 for too few samples
    // to score any.
    let mut best: Option<(f64, HandOver)> = None;
    let mut fallback: Option<HandOver> = None;
    for degree in 0..=MAX_HAND_OVER_DEGREE {
        let k = degree + 2;
        let Some(fit) = polynomial_with_offset(&samples, degree, mid_s) else {
            if n < k {
                break;
            }
            continue;
        };
        let estimate = HandOver {
            c: if before_is_theta { fit.d } else { -fit.d },
            leverage: fit.leverage,
            rss: fit.rss,
            dof: n - k,
        };
        if degree <= 1 {
            fallback = Some(estimate);
        }
        if n > k + 1 {
            // `AICc`, with the residual floored so an exact fit does not win by −∞.
            let (nf, kf) = (n as f64, k as f64);
            let score = nf * (fit.rss.max(1e-14 * nf) / nf).ln()
                + 2.0 * kf
                + 2.0 * kf * (kf + 1.0) / (nf - kf - 1.0);
            if best.as_ref().is_none_or(|(s, _)| score < *s) {
                best = Some((score, estimate));
            }
        }
    }
    best.map(|(_, e)| e).or(fallback)
}

/// One polynomial in time through a hand-over's samples with the later series offset by `d`
/// ([`polynomial_with_offset`]).
struct OffsetPolynomial {
    /// Coefficients in the scaled time `(t − mid) / SIDE_S`, lowest first.
    coefficients: Vec<f64>,
    /// The earlier series minus the later.
    d: f64,
    /// `(AᵀA)⁻¹` at `d`.
    leverage: f64,
    rss: f64,
}

impl OffsetPolynomial {
    /// What it predicts for a sample at `t_s` of the later series or not.
    fn predict(&self, t_s: f64, later: bool, mid_s: f64) -> f64 {
        let x = (t_s - mid_s) / SIDE_S;
        let p: f64 = self
            .coefficients
            .iter()
            .rev()
            .fold(0.0, |acc, c| acc * x + c);
        if later { p - self.d } else { p }
    }
}

/// The least-squares fit of a `degree` polynomial and the offset `d` to `samples` (time,
/// value, whether of the later series); `None` for fewer samples than unknowns or a singular
/// system (no sample of one series).
fn polynomial_with_offset(
    samples: &[(f64, f64, bool)],
    degree: usize,
    mid_s: f64,
) -> Option<OffsetPolynomial> {
    let n = samples.len();
    let k = degree + 2;
    if n < k {
        return None;
    }
    // Rows: the powers of the scaled time, then −1 for samples of the later series, whose
    // value plus `d` is the polynomial (so `d` is the earlier series minus the later).
    let a = DMatrix::from_fn(n, k, |i, j| {
        let (t, _, later) = samples[i];
        if j + 1 == k {
            if later { -1.0 } else { 0.0 }
        } else {
            ((t - mid_s) / SIDE_S).powi(j as i32)
        }
    });
    let b = DVector::from_iterator(n, samples.iter().map(|s| s.1));
    let x = a.clone().svd(true, true).solve(&b, 1e-12).ok()?;
    let inverse = (a.transpose() * &a).try_inverse()?;
    Some(OffsetPolynomial {
        coefficients: x.iter().take(k - 1).copied().collect(),
        d: x[k - 1],
        leverage: inverse[(k - 1, k - 1)],
        rss: (&a * &x - &b).norm_squared(),
    })
}

/// A hand-over's samples without those that the others, through one polynomial of the
/// highest degree they allow, miss by more than [`WILD_SIGMAS`] times their own scatter, by
/// more than `floor` ([`wild_floor`]) and by more than half of what the rest of its side
/// moved over its stretch (under 0.4 s, a state that far from its neighbours' is no motion):
/// a view flipped or seen at a grazing angle as a group leaves sight gives a state far off
/// its neighbours' (dishwasher-0026's door: one state 2.4 rad off the five before it), and in
/// a fit of a dozen samples it shifts the offset, and with it every state the hand-over ties
/// (by 14° there). One at a time, the worst first, while both series keep two samples.
fn without_wild_samples(
    mut samples: Vec<(f64, f64, bool)>,
    mid_s: f64,
    floor: f64,
) -> Vec<(f64, f64, bool)> {
    loop {
        let count = |later: bool| samples.iter().filter(|s| s.2 == later).count();
        let degree = (1..=MAX_HAND_OVER_DEGREE)
            .rev()
            .find(|d| samples.len() >= d + 2 + 3)
            .unwrap_or(0);
        let mut worst: Option<(usize, f64)> = None;
        for i in 0..samples.len() {
            if count(samples[i].2) <= 2 {
                continue;
            }
            let mut others = samples.clone();
            let (t, v, later) = others.remove(i);
            let Some(fit) = polynomial_with_offset(&others, degree, mid_s) else {
                continue;
            };
            let dof = others.len().saturating_sub(degree + 2);
            if dof == 0 {
                continue;
            }
            let sigma = (fit.rss / dof as f64).sqrt();
            let miss = (v - fit.predict(t, later, mid_s)).abs();
            // What the rest of its side moved over its stretch: a precise side that the
            // polynomial follows less well than its scatter (a door that speeds up into the
            // gap) is no wild sample.
            let moved = span(others.iter().filter(|s| s.2 == later).map(|s| s.1));
            if miss > floor && miss > WILD_SIGMAS * sigma && miss > 0.5 * moved {
                let ratio = miss / sigma.max(1e-300);
                if worst.is_none_or(|(_, r)| ratio > r) {
                    worst = Some((i, ratio));
                }
            }
        }
        match worst {
            Some((i, _)) => {
                samples.remove(i);
            }
            None => return samples,
        }
    }
}

/// How far apart the largest and the smallest of `values` are (−∞ for none).
fn span(values: impl Iterator<Item = f64>) -> f64 {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    hi - lo
}

/// The offset between two groups' states ([`state_offset`]).
#[derive(Debug, Clone, Copy)]
struct Offset {
    /// `c` with `θ ≈ φ + c`, rad or m.
    c: f64,
    /// Whether only hand-overs with a side at rest tie it (and no frame set sees both): the
    /// link may have started or ended a motion within the gap, which no polynomial through
    /// the two sides follows, and what it moved there is then missing from `c` (box-0008's
    /// lid swung open while neither group was seen, its inner group first seen as the lid
    /// slowed near the top; the open states were labelled 25° short).
    across_a_rest: bool,
}

/// The offset `c` with `θ ≈ φ + c` from hand-overs between the two state series
/// ([`hand_over_offset`]) and from frame sets where both are known; `None` where nothing ties
/// them. The estimates are combined by their weighted median, each weighted by its inverse
/// variance: its fit's residual variance times its leverage, so a long gap, few samples,
/// scattered ones or a curve the polynomial misses count less.
fn state_offset(
    theta: &[Option<f64>],
    phi: &[Option<f64>],
    times_s: &[f64],
    kind: JointKind,
) -> Option<Offset> {
    // Frame sets with exactly one of the two: (frame set, whether it is θ's).
    let alone: Vec<(usize, bool)> = theta
        .iter()
        .zip(phi)
        .enumerate()
        .filter_map(|(f, (a, b))| match (a, b) {
            (Some(_), None) => Some((f, true)),
            (None, Some(_)) => Some((f, false)),
            _ => None,
        })
        .collect();
    let side = |series: &[Option<f64>], from: usize, backwards: bool| -> Vec<(f64, f64)> {
        let t0 = times_s[from];
        let mut out = Vec::new();
        let mut f = from;
        loop {
            if (times_s[f] - t0).abs() > SIDE_S || out.len() == SIDE_SAMPLES {
                break;
            }
            if let Some(v) = series[f] {
                out.push((times_s[f], v));
            }
            if backwards {
                let Some(g) = f.checked_sub(1) else { break };
                f = g;
            } else {
                f += 1;
                if f >= series.len() {
                    break;
                }
            }
        }
        out
    };
    let mut hand_overs = Vec::new();
    for pair in alone.windows(2) {
        let ((a, a_theta), (b, b_theta)) = (pair[0], pair[1]);
        let gap_s = times_s[b] - times_s[a];
        if a_theta == b_theta || !(gap_s > 0.0 && gap_s <= MAX_HAND_OVER_GAP_S) {
            continue;
        }
        let (before, after) = if a_theta { (theta, phi) } else { (phi, theta) };
        let (before, after) = (side(before, a, true), side(after, b, false));
        let still = |side: &[(f64, f64)]| span(side.iter().map(|s| s.1)) <= still_span(kind);
        let across_a_rest = still(&before) || still(&after);
        hand_overs.extend(
            hand_over_offset(
                &before,
                &after,
                a_theta,
                0.5 * (times_s[a] + times_s[b]),
                wild_floor(kind),
            )
            .map(|h| (h, across_a_rest)),
        );
    }
    let across_a_rest = hand_overs.iter().all(|(_, rest)| *rest);
    // (estimate, variance): the hand-over's own residual variance (lack of fit included: a
    // line through a door that speeds up, a far-off view left in) times its leverage.
    let mut estimates: Vec<(f64, Option<f64>)> = hand_overs
        .iter()
        .map(|(h, _)| {
            let variance = (h.dof > 0).then(|| (h.rss / h.dof as f64).max(1e-14) * h.leverage);
            (h.c, variance)
        })
        .collect();
    let mut direct: Vec<f64> = theta
        .iter()
        .zip(phi)
        .filter_map(|(a, b)| Some((*a)? - (*b)?))
        .collect();
    if !direct.is_empty() {
        // Their median, with the variance of a median from their scatter (MAD) where there
        // are enough of them to show one.
        let m = direct.len();
        let median = crate::fit::median(&mut direct);
        let mut deviations: Vec<f64> = direct.iter().map(|d| (d - median).abs()).collect();
        let sigma = 1.4826 * crate::fit::median(&mut deviations);
        let variance =
            (m >= 3 && sigma > 0.0).then(|| sigma * sigma * std::f64::consts::FRAC_PI_2 / m as f64);
        estimates.push((median, variance));
    }
    let tied_directly = !direct.is_empty();
    weighted_median(&mut estimates).map(|c| Offset {
        c,
        across_a_rest: across_a_rest && !tied_directly,
    })
}

/// The weighted median of `(value, variance)` estimates, each weighted by its inverse
/// variance; estimates without a variance count only where none has one.
fn weighted_median(estimates: &mut [(f64, Option<f64>)]) -> Option<f64> {
    estimates.sort_by(|a, b| a.0.total_cmp(&b.0));
    let weighted = estimates.iter().any(|e| e.1.is_some());
    let weight = |e: &(f64, Option<f64>)| match (weighted, e.1) {
        (false, _) => 1.0,
        (true, Some(v)) => 1.0 / v.max(1e-14),
        (true, None) => 0.0,
    };
    let total: f64 = estimates.iter().map(weight).sum();
    let mut cumulative = 0.0;
    for e in estimates.iter() {
        cumulative += weight(e);
        if cumulative >= 0.5 * total {
            return Some(e.0);
        }
    }
    estimates.last().map(|e| e.0)
}

/// The RMS angle (degrees) and distance (millimetres) of poses from their mean.
fn spread(poses: &[Isometry3<f64>], mean: &Isometry3<f64>) -> (f64, f64) {
    let n = poses.len().max(1) as f64;
    let (mut a2, mut d2) = (0.0, 0.0);
    for p in poses {
        a2 += p.rotation.angle_to(&mean.rotation).powi(2);
        d2 += (p.translation.vector - mean.translation.vector).norm_squared();
    }
    ((a2 / n).sqrt().to_degrees(), (d2 / n).sqrt() * 1e3)
}

/// `dominant_from_piece` for a piece, through the dominant piece's joint; `None` where no
/// offset ties their states or the placements disagree (with the reason).
fn place(
    dominant: &Piece,
    piece: &Piece,
    times_s: &[f64],
) -> Result<(Isometry3<f64>, usize, bool), String> {
    let (frames, fit) = dominant
        .fit
        .as_ref()
        .ok_or_else(|| "the moving group has no joint fit".to_string())?;
    let axis = fit
        .axis
        .as_ref()
        .ok_or_else(|| "the joint has no axis".to_string())?;
    let n = times_s.len();
    let base_from_zero = dominant
        .at_zero()
        .ok_or("the moving group has no inlier samples")?;
    // Its states θ, and those of its inliers, to hand over.
    let mut theta = vec![None; n];
    let mut theta_inliers = vec![None; n];
    for (i, &f) in frames.iter().enumerate() {
        theta[f] = Some(fit.states[i]);
        if fit.inliers[i] {
            theta_inliers[f] = Some(fit.states[i]);
        }
    }
    // The piece's views that its own fit keeps where that fit moves (a view seen at a grazing
    // angle as a group leaves sight can be far off, and one at either end of a hand-over
    // would shift every state it ties); all of them where it stands still or has no fit.
    let mut kept = vec![true; n];
    if let Some((frames, own)) = &piece.fit
        && own.kind != JointKind::Rigid
    {
        for (i, &f) in frames.iter().enumerate() {
            kept[f] = own.inliers[i];
        }
    }
    let reference = piece
        .relative
        .iter()
        .zip(&kept)
        .find_map(|(p, k)| p.filter(|_| *k))
        .ok_or("it is never seen with the base")?;
    let phi: Vec<Option<f64>> = piece
        .relative
        .iter()
        .map(|p| p.map(|p| relative_state(fit.kind, &axis.direction, &reference, &p)))
        .collect();
    let phi_kept: Vec<Option<f64>> = phi
        .iter()
        .zip(&kept)
        .map(|(q, k)| q.filter(|_| *k))
        .collect();
    // The kept samples hand over where they can. Where dropping the others leaves no
    // hand-over close enough, all samples do: a lid seen over a few degrees only can look
    // like a slide whose inliers are its rests.
    let Offset { c, across_a_rest } = state_offset(&theta_inliers, &phi_kept, times_s, fit.kind)
        .or_else(|| state_offset(&theta, &phi, times_s, fit.kind))
        .ok_or("no hand-over ties its state to the moving group's")?;
    // Placements from every view (their scatter judges the group), their mean from the kept.
    let mut placements = Vec::new();
    let mut kept_placements = Vec::new();
    for ((p, q), k) in piece.relative.iter().zip(&phi).zip(&kept) {
        if let (Some(p), Some(q)) = (p, q)
            && let Some(j) = motion(fit, q + c)
        {
            let x = (j * base_from_zero).inverse() * p;
            placements.push(x);
            if *k {
                kept_placements.push(x);
            }
        }
    }
    let x = crate::tracking::mean_pose(&kept_placements).ok_or("it has no placements")?;
    let (deg, mm) = spread(&placements, &x);
    if deg > MAX_SPREAD_DEG || mm > MAX_SPREAD_MM {
        return Err(format!(
            "its placements on the link over {} frame sets scatter by {deg:.1}° / {mm:.0} mm RMS",
            placements.len()
        ));
    }
    Ok((x, placements.len(), across_a_rest))
}

/// The placed pieces' poses on the dominant piece (`placed`, `dominant_from_piece`) again
/// from one fit of the joint to all their tracks with the axis line shared
/// ([`fit_shared_axis`]), each starting from its placement through the dominant piece's
/// joint and its own fit's inliers and noise. Pieces without a fit of their own keep their
/// placement; where the shared fit fails, all do.
fn refine_placements(pieces: &[Piece], placed: &mut [Option<Isometry3<f64>>], dominant: usize) {
    let Some((_, fit)) = pieces[dominant].fit.as_ref() else {
        return;
    };
    let Some(axis) = fit.axis.as_ref() else {
        return;
    };
    let Some(base_from_dominant) = pieces[dominant].at_zero() else {
        return;
    };
    let mut members = Vec::new();
    let mut tracks = Vec::new();
    for (k, x) in placed.iter().enumerate() {
        let (Some(dominant_from_piece), Some((frames, own))) = (x, pieces[k].fit.as_ref()) else {
            continue;
        };
        let poses: Vec<Isometry3<f64>> = frames
            .iter()
            .filter_map(|&f| pieces[k].relative[f])
            .collect();
        if poses.len() != frames.len() {
            continue;
        }
        tracks.push(GroupTrack {
            poses,
            inliers: own.inliers.clone(),
            at_zero: base_from_dominant * dominant_from_piece,
            noise_m: own.sigma_position_mm * 1e-3,
            noise_rad: own.sigma_rotation_deg.unwrap_or(f64::NAN).to_radians(),
        });
        members.push(k);
    }
    let Some(d) = members.iter().position(|&k| k == dominant) else {
        return;
    };
    let Some(at_zero) = fit_shared_axis(fit.kind, &axis.direction, &axis.anchor_m, &tracks) else {
        return;
    };
    let dominant_from_base = at_zero[d].inverse();
    for (&k, base_from_piece) in members.iter().zip(&at_zero) {
        placed[k] = Some(dominant_from_base * base_from_piece);
    }
}

fn stitch_link(
    tracking: &mut Tracking,
    link: usize,
    options: &FitOptions,
    warnings: &mut Vec<String>,
) -> Result<(), AnnotateError> {
    let times_ns: Vec<u64> = tracking.frames.iter().map(|f| f.timestamp_ns).collect();
    let t0 = times_ns.first().copied().unwrap_or(0);
    let times_s: Vec<f64> = times_ns
        .iter()
        .map(|t| t.saturating_sub(t0) as f64 * 1e-9)
        .collect();
    let l = &tracking.links[link];
    let mut pieces = vec![Piece {
        relative: relative_poses(tracking, 0, &l.poses),
        centroid: centroid_m(l.link_from_marker.values()),
        fit: None,
    }];
    for g in &l.detached {
        pieces.push(Piece {
            relative: relative_poses(tracking, 0, &g.poses),
            centroid: centroid_m(g.group_from_marker.values()),
            fit: None,
        });
    }
    for piece in &mut pieces {
        piece.fit = fit_relative(&piece.relative, &[], piece.centroid, &times_ns, options)?;
    }
    // The model: of the groups whose tracks show the motion, the one through whose joint the
    // most other groups can be placed consistently; then the one that moves most. (A group
    // seen over a few degrees of a door's turn looks prismatic; one seen over most of it
    // places the others.)
    let candidates: Vec<(usize, f64)> = pieces
        .iter()
        .enumerate()
        .filter_map(|(k, p)| Some((k, motion_score(&p.fit.as_ref()?.1, options))))
        .filter(|(_, s)| *s >= 1.0)
        .collect();
    if candidates.is_empty() {
        for g in &mut tracking.links[link].detached {
            g.unplaced_because = Some("no group's track shows the joint's motion".into());
        }
        return Ok(());
    }
    let turns_clearly = |k: usize| {
        pieces[k].fit.as_ref().is_some_and(|(_, f)| {
            f.kind == JointKind::Revolute
                && f.observed_range[1] - f.observed_range[0] >= STRONG_TURN_RAD
        })
    };
    // Another group turns clearly enough to take the model from markers that only slide
    // where its axis is known too: a drawer's marker fitted by a wide arc (fridge-5024: 22°
    // at 34 mm RMS, its axis to 18°) is no turn.
    let any_turns = candidates.iter().any(|&(k, _)| {
        turns_clearly(k)
            && pieces[k].fit.as_ref().is_some_and(|(_, f)| {
                f.axis
                    .as_ref()
                    .is_some_and(|a| a.axis_sigma_deg <= CLEAR_TURN_MAX_SIGMA_DEG)
            })
    });
    /// Placed groups, no slide beside a clear turn, a clear motion, the sharpness of its own
    /// axis (its 1σ, negated), motion score.
    type Rank = (usize, bool, bool, f64, f64);
    let mut ranked: Vec<(usize, Rank, Placements)> = Vec::new();
    for &(d, score) in &candidates {
        let placements: Placements = (0..pieces.len())
            .map(|k| {
                if k == d {
                    Ok((Isometry3::identity(), 0, false))
                } else if pieces[k].relative.iter().flatten().count() < MIN_PLACE_FRAMES {
                    Err("it is seen too rarely".to_string())
                } else {
                    place(&pieces[d], &pieces[k], &times_s)
                }
            })
            .collect();
        let count = placements.iter().filter(|p| p.is_ok()).count();
        // A clear turn outranks what looks like sliding (a door seen over a few degrees
        // only), since a slide cannot turn a group by STRONG_TURN_RAD; then the group whose
        // own fit pins the axis best gives the model, since the others are placed through
        // it and the stitched fit follows it (dishwasher-0037: the door's own markers, 1.6°
        // 1σ, placed its inner group, 0.35°, and the stitched axis was 1.4° off).
        // Among groups that barely move, a small 1σ tells little (a drawer's front markers
        // seen only as it starts to move): the one that moves most.
        let no_slide_beside_turn = turns_clearly(d) || !any_turns;
        let moves_clearly = score >= CLEAR_MOTION;
        let sharpness = pieces[d]
            .fit
            .as_ref()
            .and_then(|(_, f)| f.axis.as_ref())
            .map(|a| -a.axis_sigma_deg)
            .filter(|s| moves_clearly && s.is_finite())
            .unwrap_or(f64::NEG_INFINITY);
        let key = (count, no_slide_beside_turn, moves_clearly, sharpness, score);
        ranked.push((d, key, placements));
    }
    // In that order (no NaN: an unknown 1σ is −∞ sharp); a stable sort keeps the earlier
    // group first on a tie.
    ranked.sort_by(|a, b| b.1.partial_cmp(&a.1).unwrap_or(std::cmp::Ordering::Equal));
    // The first model whose stitched track still looks like its joint (see the module docs).
    let mut first_mismatch: Option<String> = None;
    for (dominant, _, placements) in ranked {
        match stitch_through(
            tracking, link, &pieces, dominant, placements, &times_s, &times_ns, options, warnings,
        )? {
            None => return Ok(()),
            Some(reason) => {
                first_mismatch.get_or_insert(reason);
            }
        }
    }
    if let Some(reason) = first_mismatch {
        for g in &mut tracking.links[link].detached {
            g.unplaced_because = Some(reason.clone());
        }
    }
    Ok(())
}

/// Stitches `link`'s groups through the joint of piece `dominant` with `placements` (see
/// [`stitch_link`]). Returns `None` where the stitched track fits the joint's type; else the
/// link and `warnings` are left as they were and the reason is returned (the caller gives it
/// to the groups it cannot place).
#[allow(clippy::too_many_arguments)]
fn stitch_through(
    tracking: &mut Tracking,
    link: usize,
    pieces: &[Piece],
    dominant: usize,
    placements: Placements,
    times_s: &[f64],
    times_ns: &[u64],
    options: &FitOptions,
    warnings: &mut Vec<String>,
) -> Result<Option<String>, AnnotateError> {
    let mut placed: Vec<Option<Isometry3<f64>>> = vec![None; pieces.len()];
    let mut reasons: Vec<Option<String>> = vec![None; pieces.len()];
    let mut frame_sets = vec![0; pieces.len()];
    let mut across_a_rest = vec![false; pieces.len()];
    for (k, p) in placements.into_iter().enumerate() {
        match p {
            Ok((x, n, rest)) => {
                placed[k] = Some(x);
                frame_sets[k] = n;
                across_a_rest[k] = rest;
            }
            Err(reason) => reasons[k] = Some(reason),
        }
    }
    if options.shared_axis {
        refine_placements(pieces, &mut placed, dominant);
    }
    let kind = pieces[dominant]
        .fit
        .as_ref()
        .map_or(JointKind::Rigid, |f| f.1.kind);
    let before = tracking.links[link].clone();
    let link_tracking = &mut tracking.links[link];
    let name = link_tracking.name.clone();
    let mut detached = std::mem::take(&mut link_tracking.detached);
    // The link frame: the link's own markers' where they are placed, else the dominant
    // group's (the link's own markers are then left out).
    let link_from_dominant = if let Some(dominant_from_main) = placed[0] {
        dominant_from_main.inverse()
    } else {
        let group = detached[dominant - 1].clone();
        let old_ids: Vec<u32> = link_tracking.link_from_marker.keys().copied().collect();
        warnings.push(format!(
            "link {name:?}: its markers {old_ids:?} could not be tied to markers {:?}, which \
             show its motion ({}); the link is tracked by the latter and the former's views are \
             unused",
            group.group_from_marker.keys().collect::<Vec<_>>(),
            reasons[0].as_deref().unwrap_or("")
        ));
        link_tracking.link_from_marker.clear();
        link_tracking.poses = vec![None; times_s.len()];
        link_tracking.rms_px = vec![None; times_s.len()];
        link_tracking.sigma_per_px = vec![None; times_s.len()];
        merge(link_tracking, &group, &Isometry3::identity());
        Isometry3::identity()
    };
    // Groups by views (the dominant first): where two are seen, the first one's pose is kept.
    let mut order: Vec<usize> = (1..pieces.len()).filter(|k| placed[*k].is_some()).collect();
    order.sort_by_key(|k| (*k != dominant, std::cmp::Reverse(detached[k - 1].views)));
    for &k in &order {
        if placed[0].is_none() && k == dominant {
            continue;
        }
        let Some(dominant_from_piece) = placed[k] else {
            continue;
        };
        let group = &detached[k - 1];
        let link_from_group = link_from_dominant * dominant_from_piece;
        merge(link_tracking, group, &link_from_group);
        warnings.push(format!(
            "link {name:?}: markers {:?} ({} views), never seen together with its other markers, \
             were placed on the link through its {kind} joint (the state handed over between \
             them; placements over {} frame sets agree)",
            group.group_from_marker.keys().collect::<Vec<_>>(),
            group.views,
            if k == dominant {
                frame_sets[0]
            } else {
                frame_sets[k]
            }
        ));
        let rest = if k == dominant {
            across_a_rest[0]
        } else {
            across_a_rest[k]
        };
        if rest {
            warnings.push(format!(
                "link {name:?}: the states of markers {:?} were tied to its other markers' only \
                 across hand-overs where one of them was at rest; what the link moved while \
                 neither was seen is missing from the states of one of them, which may be off \
                 by as much",
                group.group_from_marker.keys().collect::<Vec<_>>(),
            ));
        }
    }
    let mut k = 0;
    detached.retain_mut(|g| {
        k += 1;
        g.unplaced_because = reasons[k].take();
        placed[k].is_none()
    });
    link_tracking.detached = detached;
    // The stitched track must still look like the joint it was stitched by; else the
    // placements were wrong after all, and the link goes back to how it was tracked.
    let stitched = relative_poses(tracking, 0, &tracking.links[link].poses);
    let centroid = centroid_m(tracking.links[link].link_from_marker.values());
    let refit = fit_relative(&stitched, &[], centroid, times_ns, options)?;
    if let Some((_, fit)) = &refit
        && fit.kind != kind
    {
        let reason = format!(
            "the link's track stitched from them fits a {} joint, not the {kind} joint they were \
             placed by",
            fit.kind
        );
        tracking.links[link] = before;
        warnings.retain(|w| !w.starts_with(&format!("link {name:?}: ")));
        return Ok(Some(reason));
    } else if let Some(axis) = refit.as_ref().and_then(|(_, f)| f.axis.as_ref()) {
        // Two or more pieces make up the link's track (its own markers where placed, and
        // every placed group, the dominant one among them).
        if placed.iter().flatten().count() >= 2 {
            tracking.links[link].stitched_sigma =
                stitched_sigma(pieces, &placed, kind, &axis.direction, &axis.anchor_m);
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::tracking::{DetachedGroup, LinkTracking, TrackedFrame};
    use crate::{PoseTrack, fit_joint};

    /// A small deterministic jitter in [-1, 1].
    fn jitter(k: usize) -> f64 {
        ((k as f64 * 12.9898).sin() * 43_758.545_3).fract() * 2.0 - 1.0
    }

    /// A dishwasher-like door: opens from 2 s to 4 s to 1.4 rad, rests, closes from 6 s to 8 s.
    /// Its front markers (the link's) are seen below 0.55 rad, its inner ones (a detached
    /// group) above, never both; poses jitter by about 0.5 mm and 0.2°.
    fn door_take(link_from_group: &Isometry3<f64>) -> (Tracking, Unit<Vector3<f64>>, Point3<f64>) {
        door_take_with(link_from_group, 1.0, 0.0)
    }

    /// [`door_take`] with the front markers' jitter times `front_noise`, and the inner group's
    /// track turning about the hinge tilted by `inner_tilt_rad` (a group whose views are off
    /// the same way all along).
    fn door_take_with(
        link_from_group: &Isometry3<f64>,
        front_noise: f64,
        inner_tilt_rad: f64,
    ) -> (Tracking, Unit<Vector3<f64>>, Point3<f64>) {
        let n = 150;
        let times_s: Vec<f64> = (0..n).map(|f| f as f64 / 15.0).collect();
        let angle = |t: f64| {
            let ramp = |a: f64, b: f64| ((t - a) / (b - a)).clamp(0.0, 1.0);
            let smooth = |x: f64| x * x * (3.0 - 2.0 * x);
            1.4 * (smooth(ramp(2.0, 4.0)) - smooth(ramp(6.0, 8.0)))
        };
        let camera_from_base = Isometry3::from_parts(
            Translation3::new(0.05, 0.1, 1.6),
            UnitQuaternion::from_euler_angles(2.8, 0.2, 0.1),
        );
        let axis = Unit::new_normalize(Vector3::new(1.0, 0.02, -0.03));
        let hinge = Point3::new(0.0, 0.3, 0.2);
        let base_from_closed = Isometry3::from_parts(
            Translation3::new(0.02, 0.05, 0.25),
            UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0),
        );
        let noisy_by = |x: Isometry3<f64>, k: usize, scale: f64| {
            Isometry3::from_parts(
                Translation3::new(
                    5e-4 * scale * jitter(6 * k),
                    5e-4 * scale * jitter(6 * k + 1),
                    5e-4 * scale * jitter(6 * k + 2),
                ),
                UnitQuaternion::from_scaled_axis(Vector3::new(
                    3.5e-3 * scale * jitter(6 * k + 3),
                    3.5e-3 * scale * jitter(6 * k + 4),
                    3.5e-3 * scale * jitter(6 * k + 5),
                )),
            ) * x
        };
        let noisy = |x: Isometry3<f64>, k: usize| noisy_by(x, k, 1.0);
        let tilted = UnitQuaternion::from_scaled_axis(Vector3::y() * inner_tilt_rad) * axis;
        let mut base = Vec::new();
        let mut front = Vec::new();
        let mut inner = Vec::new();
        for (f, &t) in times_s.iter().enumerate() {
            let q = angle(t);
            let turn =
                Isometry3::rotation_wrt_point(UnitQuaternion::from_axis_angle(&axis, q), hinge);
            let camera_from_door = camera_from_base * turn * base_from_closed;
            base.push(Some(Transform::from_isometry(noisy(
                camera_from_base,
                3 * f,
            ))));
            let seen_front = q < 0.55;
            front.push(seen_front.then(|| {
                Transform::from_isometry(noisy_by(camera_from_door, 3 * f + 1, front_noise))
            }));
            let turn_seen =
                Isometry3::rotation_wrt_point(UnitQuaternion::from_axis_angle(&tilted, q), hinge);
            let camera_from_inner = camera_from_base * turn_seen * base_from_closed;
            inner.push((!seen_front).then(|| {
                Transform::from_isometry(noisy(camera_from_inner * link_from_group, 3 * f + 2))
            }));
        }
        let link = |name: &str, poses: Vec<Option<Transform<Camera, Link>>>, marker: u32| {
            LinkTracking::seen_as(name, poses, marker, Transform::identity(), 0.3)
        };
        let mut door = link("door", front, 21);
        door.detached.push(DetachedGroup {
            views: inner.iter().flatten().count(),
            group_from_marker: BTreeMap::from([(31, Transform::identity())]),
            rms_px: inner.iter().map(|p| p.map(|_| 0.3)).collect(),
            sigma_per_px: Vec::new(),
            poses: inner,
            unplaced_because: None,
        });
        let tracking = Tracking {
            reference: "cam0_depth".into(),
            frames: (0..n)
                .map(|f| TrackedFrame {
                    index: f,
                    timestamp_ns: 1_000_000_000 + (times_s[f] * 1e9) as u64,
                })
                .collect(),
            links: vec![link("base", base, 1), door],
            corner_inset_px: BTreeMap::new(),
            corner_inset_left_px: BTreeMap::new(),
            warnings: Vec::new(),
            views: None,
        };
        (tracking, axis, hinge)
    }

    /// Where the door's inner markers sit on it: turned over, 30 cm along it.
    fn inner_markers_on_the_door() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.05, -0.3, -0.02),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.1, 0.0),
        )
    }

    #[test]
    fn a_doors_inner_markers_never_seen_with_its_front_ones_are_placed_through_the_hinge() {
        let link_from_group = inner_markers_on_the_door();
        let (mut tracking, axis, hinge) = door_take(&link_from_group);
        let seen_before = tracking.links[1].frames_seen;
        let inner_seen = tracking.links[1].detached[0].poses.iter().flatten().count();
        assert!(inner_seen >= 30 && seen_before + inner_seen == 150);
        let warnings = stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        let door = &tracking.links[1];
        assert!(door.detached.is_empty(), "{warnings:?}");
        assert_eq!(door.frames_seen, 150);
        let placed = door.link_from_marker[&31].isometry();
        let (angle, dist) = (
            placed
                .rotation
                .angle_to(&link_from_group.rotation)
                .to_degrees(),
            (placed.translation.vector - link_from_group.translation.vector).norm() * 1e3,
        );
        // The hand-over, in mid-turn, ties the states to about 0.5° (1σ) through the poses'
        // 0.2° jitter, and the group sits 0.55 m from the hinge.
        assert!(angle < 1.0 && dist < 10.0, "{angle:.2}° {dist:.1} mm");
        // The stitched track's joint: the hinge, from both groups' frame sets.
        let fit = stitched_door_fit(&tracking);
        assert_eq!(fit.kind, JointKind::Revolute);
        let fitted = fit.axis.unwrap();
        let err = pokenet_geom::safe_acos(fitted.direction.dot(&axis).abs()).to_degrees();
        assert!(err < 0.5, "axis {err:.2}°");
        let off =
            (fitted.anchor_m - hinge) - axis.into_inner() * (fitted.anchor_m - hinge).dot(&axis);
        assert!(off.norm() < 0.005, "anchor {:.1} mm", off.norm() * 1e3);
        assert!((fit.observed_range[1] - fit.observed_range[0] - 1.4).abs() < 0.05);
    }

    fn door_base(tracking: &Tracking) -> Transform<Camera, Link> {
        static_pose(&tracking.links[0].poses).unwrap()
    }

    /// The joint fitted to the door's stitched track relative to the still base.
    fn stitched_door_fit(tracking: &Tracking) -> JointFit {
        let base = *door_base(tracking).isometry();
        let poses: Vec<Transform<crate::ParentLink, crate::ChildLink>> = tracking.links[1]
            .poses
            .iter()
            .flatten()
            .map(|p| Transform::from_isometry(base.inverse() * p.isometry()))
            .collect();
        fit_joint(
            &PoseTrack::from_poses(&poses).unwrap(),
            &FitOptions::default(),
        )
        .unwrap()
    }

    /// The joint of a group's own track relative to the still base.
    fn own_fit(
        tracking: &Tracking,
        poses: &[Option<Transform<Camera, Link>>],
        centroid: Point3<f64>,
    ) -> crate::JointAxis {
        let times_ns: Vec<u64> = tracking.frames.iter().map(|f| f.timestamp_ns).collect();
        let relative = relative_poses(tracking, 0, poses);
        let (_, fit) = fit_relative(&relative, &[], centroid, &times_ns, &FitOptions::default())
            .unwrap()
            .unwrap();
        assert_eq!(fit.kind, JointKind::Revolute);
        fit.axis.unwrap()
    }

    /// The front and inner groups' own fits of `door_take_with`'s door.
    fn own_fits(tracking: &Tracking) -> (crate::JointAxis, crate::JointAxis) {
        let door = &tracking.links[1];
        let group = &door.detached[0];
        (
            own_fit(
                tracking,
                &door.poses,
                centroid_m(door.link_from_marker.values()),
            ),
            own_fit(
                tracking,
                &group.poses,
                centroid_m(group.group_from_marker.values()),
            ),
        )
    }

    fn angle_deg(a: &Unit<Vector3<f64>>, b: &Unit<Vector3<f64>>) -> f64 {
        pokenet_geom::safe_acos(a.dot(b).abs()).to_degrees()
    }

    /// Both groups move clearly and neither places more groups than the other: the model
    /// comes from the one whose own fit pins the axis best, here the inner group, since the
    /// front markers jitter eight times as much (here neither places the other, so the inner
    /// group carries the link). With the link's own markers first (as before), the front kept
    /// the model, 1.6° off, and the inner group's views went unused (dishwasher-0037, where
    /// each placed the other: the stitched axis 1.4° off; 0.13° with the sharper group's).
    #[test]
    fn the_group_that_pins_the_axis_best_gives_the_stitched_model() {
        let (mut tracking, axis, _) = door_take_with(&inner_markers_on_the_door(), 8.0, 0.0);
        let (front, inner) = own_fits(&tracking);
        let (front_err, inner_err) = (
            angle_deg(&front.direction, &axis),
            angle_deg(&inner.direction, &axis),
        );
        assert!(front.axis_sigma_deg > 3.0 * inner.axis_sigma_deg);
        stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        assert!(tracking.links[1].detached.is_empty());
        let stitched = stitched_door_fit(&tracking).axis.unwrap();
        let err = angle_deg(&stitched.direction, &axis);
        assert!(
            err < 2.0 * inner_err.max(0.05) && err < 0.2 * front_err,
            "stitched axis {err:.3}° off; the front's own {front_err:.3}°, the inner's \
             {inner_err:.3}°"
        );
    }

    /// The inner group's views are off the same way all along (its track turns about the
    /// hinge tilted by 1.5°), and its fit pins the axis best, so the stitched joint follows
    /// it (also where the groups share one axis line: that is what their views say); the
    /// front's own fit lies far outside its 1σ of that joint. The least 1σ grows by the Birge
    /// ratio to the size of the disagreement, where their combination alone claimed under a
    /// third of the error.
    #[test]
    fn a_stitched_sigma_grows_where_the_groups_own_fits_disagree_with_the_stitched_joint() {
        let (mut tracking, axis, _) =
            door_take_with(&inner_markers_on_the_door(), 1.5, 1.5f64.to_radians());
        let (front, inner) = own_fits(&tracking);
        let combined = (front.axis_sigma_deg.powi(-2) + inner.axis_sigma_deg.powi(-2))
            .sqrt()
            .recip();
        stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        let floor = tracking.links[1].stitched_sigma.unwrap();
        let stitched = stitched_door_fit(&tracking).axis.unwrap();
        let err = angle_deg(&stitched.direction, &axis);
        // The stitched joint follows the tilted group, whose views pin it best (with the axis
        // shared, 0.24° from the inner group's own axis and 1.55° from the front's), and the
        // combination alone is sure of far less than its error.
        assert!(
            angle_deg(&stitched.direction, &inner.direction)
                < 0.25 * angle_deg(&stitched.direction, &front.direction)
        );
        assert!(
            err > 2.5 * combined,
            "{err:.3}° off, combined 1σ {combined:.3}°"
        );
        let stitched_sigma = stitched.axis_sigma_deg.max(floor.axis_sigma_deg);
        assert!(
            err < 2.0 * stitched_sigma && floor.axis_sigma_deg > 1.5 * combined,
            "{err:.3}° off, 1σ {stitched_sigma:.3}° (least {:.3}°, combined {combined:.3}°)",
            floor.axis_sigma_deg
        );
        // The QA warns of it (`AnnotateOptions::max_stitch_disagreement`).
        assert!(floor.disagreement > 1.5, "{}", floor.disagreement);
        let warning = crate::pipeline::stitch_warning("base_to_door", floor, 1.5);
        assert!(
            warning.is_some_and(|w| w.contains("base_to_door") && w.contains("disagree")),
            "no warning"
        );
        assert!(crate::pipeline::stitch_warning("base_to_door", floor, 10.0).is_none());
    }

    #[test]
    fn a_stitched_links_sigma_is_what_its_groups_own_motions_tell() {
        // dishwasher-0004: the door's front markers turned 24° and its inner ones 33° while
        // seen; the fit over the stitched track, which takes the inner group's placement
        // (made through the front's hinge) as known, claimed 0.14° for an axis 2.0° off.
        let (mut tracking, _, _) = door_take(&inner_markers_on_the_door());
        let (front, inner) = own_fits(&tracking);
        stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        assert!(tracking.links[1].detached.is_empty());
        let floor = tracking.links[1]
            .stitched_sigma
            .expect("a stitched link has a least 1σ");
        let combined = (front.axis_sigma_deg.powi(-2) + inner.axis_sigma_deg.powi(-2)).sqrt();
        assert!(
            (floor.axis_sigma_deg * combined - 1.0).abs() < 1e-9,
            "{} vs {} and {}",
            floor.axis_sigma_deg,
            front.axis_sigma_deg,
            inner.axis_sigma_deg
        );
        // Neither group alone is as sure as both; the stitched track's own fit claims more.
        assert!(floor.axis_sigma_deg < front.axis_sigma_deg.min(inner.axis_sigma_deg));
        assert!(floor.anchor_sigma_mm.is_finite() && floor.anchor_sigma_mm > 0.0);
        let stitched = stitched_door_fit(&tracking).axis.unwrap();
        assert!(
            stitched.axis_sigma_deg < floor.axis_sigma_deg,
            "{} vs {}",
            stitched.axis_sigma_deg,
            floor.axis_sigma_deg
        );
    }

    #[test]
    fn a_link_tracked_as_one_constellation_has_no_stitched_sigma() {
        let (mut tracking, _, _) = door_take(&inner_markers_on_the_door());
        tracking.links[1].detached.clear();
        stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        assert!(tracking.links[1].stitched_sigma.is_none());
    }

    #[test]
    fn markers_that_only_seem_to_slide_do_not_keep_the_model_from_a_group_that_turns() {
        // toilet-0010: the seat's own marker, seen only while the seat was down, drifted by
        // 34 mm (a slide to the fitter, clear enough to keep the model); the group under the
        // seat turned by 41° while it was up. The seat was labelled prismatic.
        let link_from_group = inner_markers_on_the_door();
        let (mut tracking, axis, _) = door_take(&link_from_group);
        let times_s: Vec<f64> = tracking
            .frames
            .iter()
            .map(|f| (f.timestamp_ns - tracking.frames[0].timestamp_ns) as f64 * 1e-9)
            .collect();
        let front = &mut tracking.links[1].poses;
        for (f, &t) in times_s.iter().enumerate() {
            front[f] = if (2.0..=8.0).contains(&t) {
                None
            } else {
                let drift = Isometry3::translation(0.04 * t / 10.0, 0.0, 0.0);
                front[f].map(|p| Transform::from_isometry(drift * p.isometry()))
            };
        }
        tracking.links[1].frames_seen = front.iter().flatten().count();
        let warnings = stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("is tracked by the latter")),
            "{warnings:?}"
        );
        let fit = stitched_door_fit(&tracking);
        assert_eq!(fit.kind, JointKind::Revolute);
        let fitted = fit.axis.unwrap();
        let err = pokenet_geom::safe_acos(fitted.direction.dot(&axis).abs()).to_degrees();
        assert!(err < 1.0, "axis {err:.2}°");
    }

    #[test]
    fn a_group_whose_track_disagrees_with_the_joint_is_left_out() {
        let link_from_group = inner_markers_on_the_door();
        let (mut tracking, _, _) = door_take(&link_from_group);
        // The inner group's track flips by 20° halfway through its sightings (a planar flip
        // kept): no single place on the link explains it.
        let flip = Isometry3::rotation(Vector3::new(0.35, 0.0, 0.0));
        let poses = &mut tracking.links[1].detached[0].poses;
        let seen: Vec<usize> = (0..poses.len()).filter(|&f| poses[f].is_some()).collect();
        for &f in &seen[seen.len() / 2..] {
            poses[f] = poses[f].map(|p| Transform::from_isometry(p.isometry() * flip));
        }
        let warnings = stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        assert_eq!(tracking.links[1].detached.len(), 1);
        assert!(!tracking.links[1].link_from_marker.contains_key(&31));
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("scatter") && w.contains("unused")),
            "{warnings:?}"
        );
    }

    #[test]
    fn views_far_off_where_a_group_leaves_sight_do_not_shift_its_states() {
        // dishwasher-0015: the door's inner marker, seen at a grazing angle as it turned out
        // of sight, gave two views far off the hinge; the hand-over extrapolated through them
        // and every open state came out 47° short.
        let link_from_group = inner_markers_on_the_door();
        let (mut tracking, axis, hinge) = door_take(&link_from_group);
        let base = *door_base(&tracking).isometry();
        let poses = &mut tracking.links[1].detached[0].poses;
        let last: Vec<usize> = (1..poses.len() - 1)
            .filter(|&f| poses[f].is_some() && poses[f + 1].is_none())
            .collect();
        assert_eq!(last.len(), 1, "the inner group leaves sight once");
        let off_hinge = base
            * Isometry3::rotation_wrt_point(UnitQuaternion::from_axis_angle(&axis, -0.5), hinge)
            * Isometry3::rotation(Vector3::new(0.0, 0.05, 0.04))
            * base.inverse();
        for f in [last[0] - 1, last[0]] {
            poses[f] = poses[f].map(|p| Transform::from_isometry(off_hinge * p.isometry()));
        }
        let warnings = stitch_detached_groups(&mut tracking, &FitOptions::default()).unwrap();
        let door = &tracking.links[1];
        assert!(door.detached.is_empty(), "{warnings:?}");
        let placed = door.link_from_marker[&31].isometry();
        let angle = placed
            .rotation
            .angle_to(&link_from_group.rotation)
            .to_degrees();
        // Within the hand-over's own uncertainty (0.5° at 1σ in the test above, more here
        // where the two views left out widen the gap), not the far-off views' 29°.
        assert!(angle < 2.5, "placed {angle:.2}° off");
        let fit = stitched_door_fit(&tracking);
        let range = fit.observed_range[1] - fit.observed_range[0];
        assert!((range - 1.4).abs() < 0.045, "range {range:.3} rad");
    }

    /// Smooth-step states of a turn from 0 to 1.5 rad between 1 s and 3 s, at 15 fps, with
    /// θ seen until `end_s` and φ = θ − 0.3 from `start_s`, each jittered by `noise_rad`.
    fn turning_hand_over(
        end_s: f64,
        start_s: f64,
        noise_rad: f64,
    ) -> (Vec<Option<f64>>, Vec<Option<f64>>, Vec<f64>) {
        let times_s: Vec<f64> = (0..60).map(|f| f64::from(f) / 15.0).collect();
        let state = |t: f64| {
            let x = ((t - 1.0) / 2.0).clamp(0.0, 1.0);
            1.5 * x * x * (3.0 - 2.0 * x)
        };
        let theta = times_s
            .iter()
            .enumerate()
            .map(|(f, &t)| (t <= end_s + 1e-9).then(|| state(t) + noise_rad * jitter(2 * f)))
            .collect();
        let phi = times_s
            .iter()
            .enumerate()
            .map(|(f, &t)| {
                (t >= start_s - 1e-9).then(|| state(t) - 0.3 + noise_rad * jitter(2 * f + 1))
            })
            .collect();
        (theta, phi, times_s)
    }

    #[test]
    fn a_state_offset_across_a_hand_over_that_speeds_up_follows_the_curve() {
        // The turn speeds up across a 0.2 s gap: straight lines through four samples on
        // either side miss each other there by 0.011 rad (0.6°).
        let (theta, phi, times_s) = turning_hand_over(1.6, 1.8, 0.0);
        let c = state_offset(&theta, &phi, &times_s, JointKind::Revolute)
            .unwrap()
            .c;
        assert!((c - 0.3).abs() < 2e-3, "{c}");
        // Scattered samples are followed by a lower degree, not chased.
        let (theta, phi, times_s) = turning_hand_over(1.6, 1.8, 0.02);
        let c = state_offset(&theta, &phi, &times_s, JointKind::Revolute)
            .unwrap()
            .c;
        assert!((c - 0.3).abs() < 0.03, "{c}");
    }

    /// dishwasher-0026: the last view of the door's front markers before the hand-over gave a
    /// state 2.4 rad off the five before it, and the offset it tied put every state after
    /// the hand-over 14° off. The wild sample is left out of the hand-over's polynomial.
    #[test]
    fn a_wild_state_at_a_hand_over_does_not_shift_the_offset() {
        let (mut theta, phi, times_s) = turning_hand_over(1.6, 1.8, 0.002);
        let last = theta.iter().rposition(Option::is_some).unwrap();
        theta[last] = theta[last].map(|q| q - 2.4);
        let c = state_offset(&theta, &phi, &times_s, JointKind::Revolute)
            .unwrap()
            .c;
        assert!((c - 0.3).abs() < 0.01, "{c}");
    }

    #[test]
    fn a_precise_hand_over_outweighs_a_scattered_one() {
        // φ = θ − 0.3 seen from 1.2 s to 2.0 s between two sightings of θ. Around the second
        // hand-over φ scatters by up to 0.15 rad about a bias of −0.15 rad, and so does its
        // estimate of the offset (a plain median of the two would take that one).
        let times_s: Vec<f64> = (0..30).map(|f| f64::from(f) / 10.0).collect();
        let theta: Vec<Option<f64>> = times_s
            .iter()
            .map(|&t| (t <= 1.0 + 1e-9 || t >= 2.2 - 1e-9).then_some(0.8 * t))
            .collect();
        let phi: Vec<Option<f64>> = times_s
            .iter()
            .enumerate()
            .map(|(f, &t)| {
                let scatter = if t > 1.55 {
                    0.15 * jitter(f) - 0.15
                } else {
                    0.0
                };
                (1.2 - 1e-9..=2.0 + 1e-9)
                    .contains(&t)
                    .then_some(0.8 * t - 0.3 + scatter)
            })
            .collect();
        let late: Vec<Option<f64>> = theta
            .iter()
            .zip(&times_s)
            .map(|(v, &t)| v.filter(|_| t > 1.5))
            .collect();
        let scattered = state_offset(&late, &phi, &times_s, JointKind::Revolute)
            .unwrap()
            .c;
        assert!(scattered - 0.3 > 1e-3, "{scattered}");
        let c = state_offset(&theta, &phi, &times_s, JointKind::Revolute)
            .unwrap()
            .c;
        assert!((c - 0.3).abs() < 1e-6, "{c}");
    }

    /// box-0008: the lid rests shut while its front markers are seen and slows near the top
    /// once its inner ones are, and it swung open while neither was seen. The hand-over
    /// cannot see that motion; the offset says so, where a turn seen on both sides does not.
    #[test]
    fn a_hand_over_with_a_side_at_rest_is_flagged() {
        let times_s: Vec<f64> = (0..30).map(|f| f64::from(f) / 15.0).collect();
        let theta: Vec<Option<f64>> = times_s
            .iter()
            .enumerate()
            .map(|(f, &t)| (t <= 1.0 + 1e-9).then_some(1e-3 * jitter(f)))
            .collect();
        // Open by 0.85 rad from 1.0 s to 1.3 s; φ = θ − 0.3.
        let phi: Vec<Option<f64>> = times_s
            .iter()
            .enumerate()
            .map(|(f, &t)| (t >= 1.3 - 1e-9).then_some(0.85 - 0.3 + 1e-3 * jitter(f + 100)))
            .collect();
        let offset = state_offset(&theta, &phi, &times_s, JointKind::Revolute).unwrap();
        assert!(offset.across_a_rest);
        assert!((offset.c + 0.55).abs() < 0.01, "{}", offset.c);
        // Seen again as it slows towards the top: φ still turning after the gap.
        let phi_slowing: Vec<Option<f64>> = times_s
            .iter()
            .map(|&t| (t >= 1.3 - 1e-9).then(|| 0.55 + 0.2 * (1.0 - (-(t - 1.3) * 4.0).exp())))
            .collect();
        let offset = state_offset(&theta, &phi_slowing, &times_s, JointKind::Revolute).unwrap();
        assert!(offset.across_a_rest);
        // Turning on both sides of the gap: the polynomial follows it.
        let (theta, phi, times_s) = turning_hand_over(1.6, 1.8, 0.0);
        let offset = state_offset(&theta, &phi, &times_s, JointKind::Revolute).unwrap();
        assert!(!offset.across_a_rest);
    }

    #[test]
    fn a_state_offset_is_handed_over_across_a_steady_turn() {
        // θ = 0.8 t seen until t = 1.0; φ = θ − 0.3 seen from t = 1.2.
        let times_s: Vec<f64> = (0..30).map(|f| f64::from(f) / 10.0).collect();
        let theta: Vec<Option<f64>> = times_s
            .iter()
            .map(|&t| (t <= 1.0 + 1e-9).then_some(0.8 * t))
            .collect();
        let phi: Vec<Option<f64>> = times_s
            .iter()
            .map(|&t| (t >= 1.2 - 1e-9).then_some(0.8 * t - 0.3))
            .collect();
        let c = state_offset(&theta, &phi, &times_s, JointKind::Revolute)
            .unwrap()
            .c;
        assert!((c - 0.3).abs() < 1e-9, "{c}");
        // Too far apart: nothing ties them.
        let late: Vec<Option<f64>> = times_s
            .iter()
            .map(|&t| (t >= 1.7 - 1e-9).then_some(0.8 * t - 0.3))
            .collect();
        assert!(state_offset(&theta, &late, &times_s, JointKind::Revolute).is_none());
    }

    #[test]
    fn relative_state_is_the_signed_turn_about_the_axis() {
        let axis = Unit::new_normalize(Vector3::new(0.0, 1.0, 0.2));
        let reference = Isometry3::from_parts(
            Translation3::new(0.1, 0.2, 1.0),
            UnitQuaternion::from_euler_angles(0.3, 0.1, -0.2),
        );
        for q in [-1.2, -0.1, 0.0, 0.4, 1.7] {
            let turn = Isometry3::rotation_wrt_point(
                UnitQuaternion::from_axis_angle(&axis, q),
                Point3::new(0.5, 0.0, 1.2),
            );
            let s = relative_state(JointKind::Revolute, &axis, &reference, &(turn * reference));
            assert!((s - q).abs() < 1e-9, "{q}: {s}");
            let slide = Isometry3::from_parts(
                Translation3::from(axis.into_inner() * q),
                UnitQuaternion::identity(),
            );
            let s = relative_state(
                JointKind::Prismatic,
                &axis,
                &reference,
                &(slide * reference),
            );
            assert!((s - q).abs() < 1e-9, "{q}: {s}");
        }
    }
}
