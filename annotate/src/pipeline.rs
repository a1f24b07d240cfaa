//! One take from recording to labels: tracking, the kinematic tree, a joint per movable link,
//! and the labels with their QA.

use std::io::BufReader;
use std::path::Path;

use nalgebra::{Isometry3, Point3, Vector3};
use pokenet_capture::{ObjectDescription, Take};
use pokenet_geom::frame::{Camera, Link, Marker};
use pokenet_geom::{Rig, Transform};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::labels::{
    InputFile, JointLabel, LABELS_SCHEMA, LABELS_VERSION, Labels, LinkLabel, OperationLabel, Qa,
    TakeInfo,
};
use crate::stitch::{motion, relative_state};
use crate::{
    AnnotateError, FitOptions, JointFit, JointKind, PoseSigma, PoseTrack, StitchedSigma,
    TrackOptions, Tracking, fit_joint, stitch_detached_groups, track_take,
};

/// How a take is annotated.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnnotateOptions {
    /// Marker tracking.
    pub track: TrackOptions,
    /// The joint fitter.
    pub fit: FitOptions,
    /// Warn when a link is seen in fewer than this share of the frames.
    pub min_seen_fraction: f64,
    /// Warn when a movable link is unseen for at least this long between two of its
    /// sightings, seconds.
    pub max_unseen_gap_s: f64,
    /// Warn when the chosen model beats the runner-up by less BIC than this.
    pub weak_bic_margin: f64,
    /// Warn when more than this share of a joint's samples are outliers.
    pub max_outlier_fraction: f64,
    /// Warn when a link's marker groups, stitched through its joint, lie further from the
    /// stitched joint than this many of their own 1σ (RMS: the Birge ratio its 1σ is
    /// scaled by, [`crate::StitchedSigma::disagreement`]).
    pub max_stitch_disagreement: f64,
    /// A movable link is put on another movable link (a rack on a door) when its fit there has
    /// less than this share of the residual of its fit on the base (and no more outliers), or
    /// when it rides on that link (a door-in-door carried by its door: still relative to the
    /// door while the door swings; the door's pose noise makes that fit's residual larger).
    pub reparent_residual_ratio: f64,
    /// Rounds in which each movable link's markers are placed again through its fitted
    /// joint and the link tracked and fitted again (see [`refit_through_joints`]); 0 keeps
    /// the tracking's constellations.
    pub joint_constellation_rounds: usize,
    /// Warn when a joint's axis 1σ is over this many degrees.
    pub max_axis_sigma_deg: f64,
    /// Warn when a revolute joint's anchor 1σ is over this many millimetres.
    pub max_anchor_sigma_mm: f64,
    /// Whether each joint's 1σ is made no smaller than the spread of its refits with one of
    /// the link's markers left out in turn (see [`marker_jackknife`]).
    pub marker_jackknife: bool,
    /// Whether each joint on the still base is adjusted to the marker corners at last: its
    /// axis, its markers' places and every frame set's state at once (the crate docs' Method,
    /// item 6).
    pub corner_adjustment: bool,
}

impl Default for AnnotateOptions {
    fn default() -> Self {
        Self {
            track: TrackOptions::default(),
            fit: FitOptions::default(),
            min_seen_fraction: 0.5,
            max_unseen_gap_s: 1.0,
            weak_bic_margin: 10.0,
            max_outlier_fraction: 0.1,
            max_stitch_disagreement: 2.0,
            reparent_residual_ratio: 0.5,
            joint_constellation_rounds: 2,
            marker_jackknife: true,
            corner_adjustment: true,
            max_axis_sigma_deg: 1.0,
            max_anchor_sigma_mm: 10.0,
        }
    }
}

/// Everything one take's annotation produced.
#[derive(Debug, Clone)]
pub struct TakeAnnotation {
    /// The labels.
    pub labels: Labels,
    /// The link poses they came from.
    pub tracking: Tracking,
    /// Per joint of `labels.joints`, its fit (in the parent link's frame).
    pub fits: Vec<JointFit>,
    /// The take as opened for the tracking, its frame headers read: [`crate::qa_pictures`]
    /// reads its frames from it without scanning the file again.
    pub take: Take,
}

/// SHA-256 of a file, hex.
///
/// Streamed in blocks: a recording of several hundred megabytes is never held in memory.
pub fn sha256_file(path: &Path) -> Result<String, AnnotateError> {
    let read_error = |source| AnnotateError::Read {
        path: path.to_owned(),
        source,
    };
    let file = std::fs::File::open(path).map_err(read_error)?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut BufReader::with_capacity(1 << 20, file), &mut hasher).map_err(read_error)?;
    Ok(format!("{:x}", hasher.finalize()))
}

/// `parent_from_child` per frame set for the child poses `child` (the child link's, or one
/// of its marker groups'); `None` where either is unknown.
pub(crate) fn relative_poses(
    tracking: &Tracking,
    parent: usize,
    child: &[Option<Transform<Camera, Link>>],
) -> Vec<Option<Isometry3<f64>>> {
    parent_poses(tracking, parent)
        .iter()
        .zip(child)
        .map(|(a, b)| Some(a.as_ref()?.inverse() * b.as_ref()?.isometry()))
        .collect()
}

/// `reference_from_parent` per frame set, as [`relative_poses`] takes it. The base stands
/// still in front of still cameras: one pose, averaged over every frame it was seen in,
/// instead of each frame's noisy one; it holds in the frames where the base's markers are
/// hidden (by the hand, or by a door opened in front of them) too. A movable parent's own
/// pose per frame set.
fn parent_poses(tracking: &Tracking, parent: usize) -> Vec<Option<Isometry3<f64>>> {
    let p = &tracking.links[parent];
    let still = (parent == 0).then(|| static_pose(&p.poses)).flatten();
    p.poses
        .iter()
        .map(|a| still.as_ref().or(a.as_ref()).map(|a| *a.isometry()))
        .collect()
}

/// The longest run of frame sets without a pose between two with one: the frame sets that
/// bound it (the last seen before, the first seen after).
fn longest_gap<T>(poses: &[Option<T>]) -> Option<(usize, usize)> {
    let seen: Vec<usize> = poses
        .iter()
        .enumerate()
        .filter_map(|(f, p)| p.as_ref().map(|_| f))
        .collect();
    seen.windows(2)
        .map(|w| (w[0], w[1]))
        .filter(|(a, b)| b - a > 1)
        .max_by_key(|(a, b)| b - a)
}

/// A robust mean of the poses seen: the rotation that minimises the chordal distance to the
/// others after dropping those more than 3 median deviations away, and the median translation.
pub(crate) fn static_pose(
    poses: &[Option<Transform<Camera, Link>>],
) -> Option<Transform<Camera, Link>> {
    let seen: Vec<_> = poses.iter().flatten().collect();
    if seen.is_empty() {
        return None;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let t = Vector3::new(
        median(seen.iter().map(|p| p.translation_m().x).collect()),
        median(seen.iter().map(|p| p.translation_m().y).collect()),
        median(seen.iter().map(|p| p.translation_m().z).collect()),
    );
    // Rotation: start from the pose nearest the median translation, keep the rotations close to
    // it, average their matrices and project back onto SO(3).
    let start = seen
        .iter()
        .min_by(|a, b| {
            (a.translation_m() - t)
                .norm()
                .total_cmp(&(b.translation_m() - t).norm())
        })?
        .rotation();
    let angles: Vec<f64> = seen.iter().map(|p| p.rotation().angle_to(&start)).collect();
    let mad = median(angles.clone()).max(1e-4);
    let mut sum = nalgebra::Matrix3::zeros();
    for (p, a) in seen.iter().zip(&angles) {
        if *a <= 3.0 * mad {
            sum += p.rotation().to_rotation_matrix().into_inner();
        }
    }
    // From the pose nearest the median as the guess, and a bounded number of iterations:
    // nalgebra's unbounded `from_matrix` from the identity never returned on fridge-0035's
    // base (flipped single-marker poses among its views).
    let r = nalgebra::Rotation3::from_matrix_eps(&sum, 1e-12, 100, start.to_rotation_matrix());
    Some(Transform::from_parts(
        t,
        nalgebra::UnitQuaternion::from_rotation_matrix(&r),
    ))
}

/// A fit of `child` on `parent`, with the frames its samples came from.
struct Candidate {
    parent: usize,
    frames: Vec<usize>,
    fit: JointFit,
    /// RMS of the corners' residuals under the joint where it was adjusted to them
    /// ([`corner_adjustment`]), pixels.
    corner_rms_px: Option<f64>,
}

/// `reference_from_child` per frame set as a joint predicts it, `J(θ) · X` on the parent's
/// pose: the joint fitted to the frame sets that see the link's most often seen marker
/// (`core`, where some do not), else the candidate's; `X` the child's pose at state zero
/// (the mean over that fit's inliers of `J(θ)⁻¹ · parent_from_child`); `θ` that fit's state
/// at its inliers and, at the frame sets with a pose that it left out, the state of the
/// pose's turn about the axis (revolute) or travel along it (prismatic) from `X`, which a
/// marker placed off by a shift leaves as it is. `None` at the fit's outliers and where the
/// joint or the parent's pose is unknown.
fn predicted_poses(
    tracking: &Tracking,
    child: usize,
    c: &Candidate,
    core: Option<&[bool]>,
    options: &FitOptions,
) -> Result<Option<Vec<Option<Isometry3<f64>>>>, AnnotateError> {
    let relative = relative_poses(tracking, c.parent, &tracking.links[child].poses);
    let core_fit = match core {
        Some(core) => fit_on_frames(tracking, c.parent, child, Some(core), options)?
            .filter(|core_fit| core_fit.fit.kind == c.fit.kind),
        None => None,
    };
    let Candidate { frames, fit, .. } = core_fit.as_ref().unwrap_or(c);
    let Some(axis) = fit.axis.as_ref() else {
        return Ok(None);
    };
    let mut states: Vec<Option<f64>> = vec![None; relative.len()];
    for (s, &f) in frames.iter().enumerate() {
        if fit.inliers[s] {
            states[f] = Some(fit.states[s]);
        }
    }
    let at_zero: Vec<Isometry3<f64>> = states
        .iter()
        .zip(&relative)
        .filter_map(|(q, p)| Some(motion(fit, (*q)?)?.inverse() * (*p)?))
        .collect();
    let Some(x) = crate::tracking::mean_pose(&at_zero) else {
        return Ok(None);
    };
    if core_fit.is_some() {
        let mut in_fit = vec![false; relative.len()];
        for &f in frames {
            in_fit[f] = true;
        }
        for ((q, p), in_fit) in states.iter_mut().zip(&relative).zip(in_fit) {
            if let (false, Some(p)) = (in_fit, p) {
                *q = Some(relative_state(fit.kind, &axis.direction, &x, p));
            }
        }
    }
    let predicted = parent_poses(tracking, c.parent)
        .iter()
        .zip(&states)
        .map(|(p, q)| Some(p.as_ref()? * motion(fit, (*q)?)? * x))
        .collect();
    Ok(Some(predicted))
}

/// Places each movable link's markers again through its fitted joint, tracks the link again
/// and refits its joint, `rounds` times. A marker seen alone in many frame sets (a door's
/// front marker while it is shut) keeps the tracking's placement, which the few views it
/// shares with the others set, and an error there moves the link's track by a fixed offset
/// wherever it is seen alone: the joint then fits two tracks at once (fridge-0024's door:
/// 3.3 mm residual RMS, the anchor 13.6 mm off). The joint's poses are made from every frame
/// set, so the views of such a marker against them place it by the motion of all the others
/// ([`crate::tracking::retrack_link`]).
///
/// The new track is kept only where it fits the images about as well as before and the
/// joint clearly better: its median reprojection RMS at most [`RETRACK_MAX_RMS_RATIO`] of
/// the old one (plus [`RETRACK_RMS_SLACK_PX`]), its joint of the same type with at most
/// [`RETRACK_MAX_RESIDUAL_RATIO`] of the old residual RMS. A marker placed wrong by the
/// poses of a wrong joint puts the views it shares with the others off, or the joint's
/// track. Left alone: links stitched from detached groups (placed through their joint
/// already, from the group that pins it best; placed again from the most seen marker's,
/// dishwasher-0004's door went 0.52° → 1.08° off for a residual 61 % smaller) and links
/// another link's joint is fitted on (their poses are that joint's reference: fridge-0002's
/// door-in-door went 0.11° → 0.72° off when its door's track improved). A kept refit's 1σ
/// is no smaller than the one of the fit it started from: placed by that joint, the track
/// agrees with it beyond what its data tell (fridge-0024's door: the anchor 11.3 mm off for
/// a 1σ of 1.7 mm, 4.0 mm before).
fn refit_through_joints(
    tracking: &mut Tracking,
    movable: &[usize],
    chosen: &mut [Option<Candidate>],
    rounds: usize,
    options: &FitOptions,
) -> Result<(), AnnotateError> {
    let parents: Vec<usize> = chosen.iter().flatten().map(|c| c.parent).collect();
    for _ in 0..rounds {
        for (k, &child) in movable.iter().enumerate() {
            let Some(c) = &chosen[k] else { continue };
            if tracking.links[child].stitched_sigma.is_some() || parents.contains(&child) {
                continue;
            }
            let core = crate::tracking::frames_seeing_its_most_seen_marker(tracking, child);
            let Some(predicted) = predicted_poses(tracking, child, c, core.as_deref(), options)?
            else {
                continue;
            };
            let before = tracking.links[child].clone();
            if !crate::tracking::retrack_link(tracking, child, &predicted) {
                continue;
            }
            let images_fit = tracking.links[child].median_rms_px()
                <= RETRACK_MAX_RMS_RATIO * before.median_rms_px() + RETRACK_RMS_SLACK_PX;
            let refit = fit_on(tracking, c.parent, child, options)?;
            match refit {
                Some(mut refit)
                    if images_fit
                        && refit.fit.kind == c.fit.kind
                        && refit.fit.residual_rms_mm
                            <= RETRACK_MAX_RESIDUAL_RATIO * c.fit.residual_rms_mm =>
                {
                    // The markers were placed by the joint the refit is fitted to, so its
                    // track agrees with that joint more than its data alone would: its 1σ
                    // claims no less than the fit it started from.
                    if let (Some(new), Some(old)) = (refit.fit.axis.as_mut(), c.fit.axis.as_ref()) {
                        new.axis_sigma_deg = new.axis_sigma_deg.max(old.axis_sigma_deg);
                        new.anchor_sigma_mm = new.anchor_sigma_mm.max(old.anchor_sigma_mm);
                    }
                    chosen[k] = Some(refit);
                }
                _ => tracking.links[child] = before,
            }
        }
    }
    Ok(())
}

/// The QA warning for a joint whose axis 1σ is over [`AnnotateOptions::max_axis_sigma_deg`]
/// or, revolute, whose anchor 1σ is over [`AnnotateOptions::max_anchor_sigma_mm`]; `None`
/// for one pinned well enough.
fn sigma_warning(
    name: &str,
    kind: JointKind,
    axis_sigma_deg: f64,
    anchor_sigma_mm: f64,
    options: &AnnotateOptions,
) -> Option<String> {
    let over = |sigma: f64, most: f64| sigma.is_nan() || sigma > most;
    let loose_axis = over(axis_sigma_deg, options.max_axis_sigma_deg);
    let loose_anchor =
        kind == JointKind::Revolute && over(anchor_sigma_mm, options.max_anchor_sigma_mm);
    (loose_axis || loose_anchor).then(|| {
        let anchor = if kind == JointKind::Revolute {
            format!(", its anchor to {anchor_sigma_mm:.1} mm")
        } else {
            String::new()
        };
        format!(
            "joint {name}: its views pin its axis only to {axis_sigma_deg:.2}° (1σ){anchor}; \
             more markers that the cameras see over the whole motion would pin it better"
        )
    })
}

/// Delete-one jackknife of `c`'s joint over `child`'s markers: the link tracked without each
/// of its placed markers in turn ([`crate::tracking::track_link_without`]) and its joint fitted
/// again on the same parent; the spread of those refits about `c`, `sqrt((k − 1)/k · Σ d²)`
/// over the `k` that fit a joint of `c`'s type, is the 1σ of the axis (degrees: the angle
/// between the axes) and of the anchor (millimetres: the refit's anchor from `c`'s axis line).
/// `None` where fewer than two refits do. Each marker's placement in the link is measured
/// once for the whole take, so its error moves the link's track by one fixed offset wherever
/// that marker is the one seen (a door's front marker while the door is shut): the fit's own
/// residuals, in time or along the state, cannot tell that offset from the motion, while a
/// refit without the marker shows what it moved (storage_furniture-0020's left door: the
/// anchor 1.46 mm off for a 1σ of 0.64 mm from the fit alone, 1.69 mm from its markers left
/// out in turn). The link's track is left as it was.
fn marker_jackknife(
    tracking: &mut Tracking,
    child: usize,
    c: &Candidate,
    options: &FitOptions,
) -> Result<Option<(f64, f64)>, AnnotateError> {
    let Some(axis) = c.fit.axis.as_ref() else {
        return Ok(None);
    };
    let markers: Vec<u32> = tracking.links[child]
        .link_from_marker
        .keys()
        .copied()
        .collect();
    let mut spread = crate::fit::AxisSpread::default();
    for id in markers {
        let Some(without) = crate::tracking::track_link_without(tracking, child, id) else {
            continue;
        };
        let kept = std::mem::replace(&mut tracking.links[child], without);
        let refit = fit_on(tracking, c.parent, child, options);
        tracking.links[child] = kept;
        let Some(refit) = refit? else { continue };
        let Some(refit_axis) = refit
            .fit
            .axis
            .as_ref()
            .filter(|_| refit.fit.kind == c.fit.kind)
        else {
            continue;
        };
        spread.add(
            &axis.direction,
            &axis.anchor_m,
            &refit_axis.direction,
            &refit_axis.anchor_m,
        );
    }
    if spread.refits() < 2 {
        return Ok(None);
    }
    let (axis_rad, anchor_m) = spread.over(spread.refits());
    Ok(Some((axis_rad.to_degrees(), anchor_m * 1e3)))
}

/// `c`, a joint of `child` on the still base, adjusted to the corners of `child`'s marker
/// views ([`crate::adjust`]); `None` where the take's views are not kept, the parent moves,
/// or the adjustment fails (the fit then stays as it is).
fn corner_adjustment(
    tracking: &Tracking,
    reference_from_base: &Transform<Camera, Link>,
    child: usize,
    c: &Candidate,
) -> Option<crate::adjust::Adjusted> {
    if c.parent != 0 {
        return None;
    }
    let axis = c.fit.axis?;
    let (views, max_view_px) = crate::tracking::corner_views(tracking, child)?;
    let fit = &c.fit;
    let relative = relative_poses(tracking, 0, &tracking.links[child].poses);
    let at_zero: Vec<Isometry3<f64>> = c
        .frames
        .iter()
        .enumerate()
        .filter(|(s, _)| fit.inliers[*s])
        .filter_map(|(s, &f)| Some(motion(fit, fit.states[s])?.inverse() * relative[f]?))
        .collect();
    let parent_from_link = crate::tracking::mean_pose(&at_zero)?;
    let parent_from_marker = tracking.links[child]
        .link_from_marker
        .iter()
        .map(|(id, x)| (*id, parent_from_link * x.isometry()))
        .collect();
    let t0_ns = tracking.frames.first().map_or(0, |f| f.timestamp_ns);
    let times_s: Vec<f64> = tracking
        .frames
        .iter()
        .map(|f| f.timestamp_ns.saturating_sub(t0_ns) as f64 * 1e-9)
        .collect();
    let start = crate::adjust::JointStart {
        kind: fit.kind,
        direction: axis.direction,
        point_m: axis.anchor_m,
        frames: &c.frames,
        states: &fit.states,
        inliers: &fit.inliers,
        zero_sample: fit.zero_sample,
        parent_from_marker,
        reference_from_parent: *reference_from_base.isometry(),
        times_s: &times_s,
        max_view_px,
    };
    crate::adjust::adjust_joint(&start, &views)
}

/// Puts `adjusted` ([`corner_adjustment`]) into `c`: the axis, the anchor and the states are
/// the adjustment's, the 1σ of the axis and the anchor kept no smaller than the fit's. The
/// states are zeroed and their operations found again by the conventions, with the
/// adjustment's state 1σ (its states scatter less than the poses' did: the synthetic door's
/// first rest and the start of its swing are told apart, where the fit's rest took in its
/// first 2°); the axis is turned round if the first operation no longer moves positive.
fn take_adjustment(
    c: &mut Candidate,
    adjusted: crate::adjust::Adjusted,
    timestamps_ns: &[u64],
    options: &FitOptions,
) {
    let fit = &mut c.fit;
    let Some(axis) = fit.axis else { return };
    let mut states = adjusted.states;
    // The typical state 1σ is the first rest's: the first inliers, as many as a rest needs. A
    // door facing the cameras turns its markers in depth, which pins its state several times
    // worse than once it is open; relative to the median over the whole take the rest's
    // samples would count as too poorly measured to make a rest.
    let mut first_rest: Vec<f64> = adjusted
        .state_sigmas
        .iter()
        .zip(&fit.inliers)
        .filter_map(|(s, &inlier)| s.filter(|_| inlier))
        .take(options.onset.rest_samples.max(2))
        .collect();
    if first_rest.is_empty() {
        return;
    }
    let state_sigma = crate::fit::median(&mut first_rest);
    let sigmas: Vec<f64> = adjusted
        .state_sigmas
        .iter()
        .map(|s| s.unwrap_or(state_sigma))
        .collect();
    let scales: Vec<f64> = sigmas.iter().map(|s| (s / state_sigma).max(1.0)).collect();
    let threshold = crate::fit::onset_threshold(fit.kind, state_sigma, &options.onset);
    let well_measured = (0..sigmas.len()).find(|&s| fit.inliers[s] && sigmas[s] <= state_sigma);
    let times: Vec<i64> = c
        .frames
        .iter()
        .map(|&f| i64::try_from(timestamps_ns[f]).unwrap_or(i64::MAX))
        .collect();
    let (zero_sample, mut operations) = crate::fit::zero_and_operations(
        &mut states,
        &fit.inliers,
        &scales,
        Some(&times),
        threshold,
        &options.onset,
        well_measured,
    );
    let mut direction = adjusted.direction;
    if !crate::fit::first_operation_positive(&states, &fit.inliers, &operations) {
        direction = -direction;
        crate::fit::reverse_states(&mut states, &mut operations);
    }
    let (lo, hi) = crate::fit::inlier_range(&states, &fit.inliers);
    fit.states = states;
    fit.zero_sample = zero_sample;
    fit.operations = operations;
    fit.state_sigma = state_sigma;
    fit.observed_range = [lo, hi];
    fit.axis = Some(crate::JointAxis {
        direction,
        anchor_m: adjusted.anchor_m,
        axis_sigma_deg: axis.axis_sigma_deg.max(adjusted.axis_sigma_deg),
        anchor_sigma_mm: axis.anchor_sigma_mm.max(adjusted.anchor_sigma_mm),
    });
    c.corner_rms_px = Some(adjusted.rms_px);
}

/// Largest ratio of a link's median reprojection RMS tracked again through its joint to the
/// tracking's own for the new track to be kept ([`refit_through_joints`]): a marker placed
/// better leaves the views it shares with the others fitting about as well or better
/// (fridge-0024's door: 1.1 % worse, for a joint residual a third smaller and the anchor
/// 13.6 → 11.3 mm off), and 2 % leaves room for the corners' noise.
const RETRACK_MAX_RMS_RATIO: f64 = 1.02;

/// What a median reprojection RMS may grow by beyond [`RETRACK_MAX_RMS_RATIO`] on a link
/// tracked again, pixels: frame sets whose views are fitted anew (a start or a planar
/// solution chosen differently) move a median of a few hundredths of a pixel by a few
/// thousandths.
const RETRACK_RMS_SLACK_PX: f64 = 0.002;

/// Largest ratio of the joint's residual RMS on a link tracked again through it to the one
/// before for the new track to be kept ([`refit_through_joints`]). The refit places markers
/// by the joint, so its track fits the joint a little better wherever its poses move: only a
/// clear gain shows that two tracks had been fitted at once (storage_furniture-0020's right
/// door: 1.7 % less residual, for an axis 0.15° → 0.47° off).
const RETRACK_MAX_RESIDUAL_RATIO: f64 = 0.95;

/// A movable parent's pose at `frame`: the mean (as [`static_pose`]) of its poses over the
/// run of frame sets about `frame` in which its fitted state stays within
/// [`REST_STATE_SIGMAS`] state 1σ of its state there. One frame set's pose of a door is off
/// by the door's full tracking noise, and every joint labelled on the door would carry it
/// (fridge-0002's door-in-door: 0.72° off for a 1σ of 0.05°). That frame set's pose alone
/// where the parent's fit does not cover it.
fn parent_pose_at_rest(
    tracking: &Tracking,
    parent: usize,
    parent_fit: Option<&Candidate>,
    frame: usize,
) -> Option<Transform<Camera, Link>> {
    let poses = &tracking.links[parent].poses;
    let single = poses[frame];
    let Some(fit) = parent_fit else {
        return single;
    };
    let Some(s0) = fit.frames.iter().position(|&f| f == frame) else {
        return single;
    };
    let q0 = fit.fit.states[s0];
    let tolerance = REST_STATE_SIGMAS * fit.fit.state_sigma;
    let at_rest = |s: &usize| fit.fit.inliers[*s] && (fit.fit.states[*s] - q0).abs() <= tolerance;
    let before = (0..s0).rev().take_while(at_rest);
    let after = (s0..fit.frames.len()).take_while(at_rest);
    let rest: Vec<_> = before.chain(after).map(|s| poses[fit.frames[s]]).collect();
    if rest.iter().flatten().count() < 2 {
        return single;
    }
    static_pose(&rest)
}

/// The QA warning for a stitched joint whose marker groups' own fits lie further from it
/// than `max_disagreement` of their 1σ (RMS), if they do.
pub(crate) fn stitch_warning(
    joint: &str,
    stitched: StitchedSigma,
    max_disagreement: f64,
) -> Option<String> {
    (stitched.disagreement > max_disagreement).then(|| {
        format!(
            "joint {joint}: the link's marker groups, stitched through the joint, disagree with \
             it by {:.1} times their own 1σ (RMS); its 1σ is scaled by that (more markers that \
             the cameras see over the whole motion would pin it)",
            stitched.disagreement
        )
    })
}

/// How far (in its state's 1σ) a movable parent's state may stray from its state at a frame
/// set for its pose there to be averaged with it ([`parent_pose_at_rest`]).
const REST_STATE_SIGMAS: f64 = 3.0;

/// How much larger a share of outliers a link's fit on another movable link may have than its
/// fit on the base, for that link to count as its parent.
const REPARENT_OUTLIER_SLACK: f64 = 0.05;

/// Least share of the frame sets of a link's fit on the base that its fit on another movable
/// link must cover, for that link to count as its parent.
const REPARENT_MIN_COVERAGE: f64 = 0.5;

/// Whether a link's fit `on_other` (relative to another movable link, over `other_frames`
/// frame sets) explains its motion better than its fit `on_base` (over `base_frames`): a
/// joint there too, over at least [`REPARENT_MIN_COVERAGE`] of the base fit's frame sets, with
/// under `residual_ratio` of the base fit's residual and no more outliers (within
/// [`REPARENT_OUTLIER_SLACK`]), or where the link `rides` on the other link ([`rides_on`],
/// asked only when the rest holds and the residuals do not decide). A fit that calls the samples it cannot explain outliers has a
/// small residual over the rest: a fridge door seen from its freezer drawer is still while the
/// drawer slides, and those samples are its outliers there. A fit over the few frame sets
/// where both links are seen has a small residual too: a toilet's lid seen from its seat only
/// while both are up. Rigid on the base yet moving on another link is not a joint of ours.
fn explains_better(
    on_other: &JointFit,
    other_frames: usize,
    on_base: &JointFit,
    base_frames: usize,
    residual_ratio: f64,
    rides: impl FnOnce() -> bool,
) -> bool {
    #[allow(clippy::cast_precision_loss)]
    let covers = other_frames as f64 >= REPARENT_MIN_COVERAGE * base_frames as f64;
    covers
        && on_other.kind != JointKind::Rigid
        && on_base.kind != JointKind::Rigid
        && ((on_other.residual_rms_mm < residual_ratio * on_base.residual_rms_mm
            && on_other.outlier_fraction <= on_base.outlier_fraction + REPARENT_OUTLIER_SLACK)
            || rides())
}

/// Frame sets apart (along the frame sets where the base, the child and the other link are all
/// seen) over which [`rides_on`] compares poses.
const RIDE_STEP: usize = 3;
/// A move over [`RIDE_STEP`] that counts as motion for [`rides_on`]: a turn (radians) or a
/// shift of the child's marker centroid (metres), either beyond.
const RIDE_MOVING: (f64, f64) = (0.05, 0.015);
/// A move under both of these counts as still for [`rides_on`].
const RIDE_STILL: (f64, f64) = (0.0175, 0.005);
/// Least steps that must show a ride for [`rides_on`].
const RIDE_MIN_VOTES: usize = 5;

/// Whether the data say `child` rides on the movable link `other` (a fridge's door-in-door on
/// its door): over steps of [`RIDE_STEP`] frame sets where `other` moves on the base, the child
/// moves on the base while still relative to `other` (carried) in at least [`RIDE_MIN_VOTES`]
/// of them, and is still on the base while it moves relative to `other` (what a link on the
/// base shows whenever `other` moves alone) in at most a tenth as many. A
/// door swung with its door-in-door shut carries it along; a door-in-door opened alone moves
/// the door relative to it, so the door does not ride on its door-in-door. Model-free: a fit
/// of the child on `other` has the other link's pose noise in it, and its residual can be
/// larger than that of a fit on the base that calls every frame set of the ride an outlier.
fn rides_on(tracking: &Tracking, child: usize, other: usize) -> bool {
    let link = &tracking.links[child];
    let centroid = centroid_m(link.link_from_marker.values()).coords;
    let child_on_base = relative_poses(tracking, 0, &link.poses);
    let other_on_base = relative_poses(tracking, 0, &tracking.links[other].poses);
    let child_on_other = relative_poses(tracking, other, &link.poses);
    let common: Vec<usize> = (0..child_on_base.len())
        .filter(|&f| {
            child_on_base[f].is_some() && other_on_base[f].is_some() && child_on_other[f].is_some()
        })
        .collect();
    // (turn, shift of the child's centroid) between two poses of a track.
    let moved = |track: &[Option<Isometry3<f64>>], a: usize, b: usize, point: &Vector3<f64>| {
        let (Some(x), Some(y)) = (track[a], track[b]) else {
            return (0.0, 0.0);
        };
        let turn = x.rotation.angle_to(&y.rotation);
        let shift = (x.transform_point(&Point3::from(*point))
            - y.transform_point(&Point3::from(*point)))
        .norm();
        (turn, shift)
    };
    let moving = |(turn, shift): (f64, f64)| turn > RIDE_MOVING.0 || shift > RIDE_MOVING.1;
    let still = |(turn, shift): (f64, f64)| turn < RIDE_STILL.0 && shift < RIDE_STILL.1;
    let other_centroid = centroid_m(tracking.links[other].link_from_marker.values()).coords;
    let (mut rides, mut stays) = (0usize, 0usize);
    for w in common.windows(RIDE_STEP + 1) {
        let (a, b) = (w[0], w[RIDE_STEP]);
        if !moving(moved(&other_on_base, a, b, &other_centroid)) {
            continue;
        }
        let on_base = moved(&child_on_base, a, b, &centroid);
        let on_other = moved(&child_on_other, a, b, &centroid);
        if moving(on_base) && still(on_other) {
            rides += 1;
        } else if still(on_base) && moving(on_other) {
            stays += 1;
        }
    }
    rides >= RIDE_MIN_VOTES && stays * 10 <= rides
}

fn fit_on(
    tracking: &Tracking,
    parent: usize,
    child: usize,
    options: &FitOptions,
) -> Result<Option<Candidate>, AnnotateError> {
    fit_on_frames(tracking, parent, child, None, options)
}

/// [`fit_on`] over the frame sets `only` marks (all where `None`).
fn fit_on_frames(
    tracking: &Tracking,
    parent: usize,
    child: usize,
    only: Option<&[bool]>,
    options: &FitOptions,
) -> Result<Option<Candidate>, AnnotateError> {
    let link = &tracking.links[child];
    let centroid = centroid_m(link.link_from_marker.values());
    let times_ns: Vec<u64> = tracking.frames.iter().map(|f| f.timestamp_ns).collect();
    let mut relative = relative_poses(tracking, parent, &link.poses);
    if let Some(only) = only {
        for (p, &keep) in relative.iter_mut().zip(only) {
            if !keep {
                *p = None;
            }
        }
    }
    let sigmas = relative_sigmas(tracking, parent, child, &relative);
    Ok(
        fit_relative(&relative, &sigmas, centroid, &times_ns, options)?.map(|(frames, fit)| {
            Candidate {
                parent,
                frames,
                fit,
                corner_rms_px: None,
            }
        }),
    )
}

/// Least poses of a relative track for a joint fit.
pub(crate) const MIN_FIT_FRAMES: usize = 10;

/// The 1σ of each frame set's `parent_from_child`: each pose's [`PoseSigma`] per pixel times
/// its corner noise, the larger of the frame's reprojection RMS and the link's median (a pose
/// fitted to a few corners can reproduce them better than they were measured), the parent's
/// and the child's combined (their covariances through `relative`, the frame sets'
/// `parent_from_child`). The still base's averaged pose adds nothing. `None` where a pose or
/// its sigma is missing.
pub(crate) fn relative_sigmas(
    tracking: &Tracking,
    parent: usize,
    child: usize,
    relative: &[Option<Isometry3<f64>>],
) -> Vec<Option<PoseSigma>> {
    let of = |link: &crate::LinkTracking| -> Vec<Option<PoseSigma>> {
        let median = link.median_rms_px();
        (0..tracking.frames.len())
            .map(|f| {
                let sigma = link.sigma_per_px.get(f).copied().flatten()?;
                let rms = link.rms_px.get(f).copied().flatten()?;
                Some(sigma.scaled(rms.max(median)))
            })
            .collect()
    };
    let child_sigmas = of(&tracking.links[child]);
    if parent == 0 {
        return child_sigmas;
    }
    of(&tracking.links[parent])
        .into_iter()
        .zip(child_sigmas)
        .zip(relative)
        .map(|((p, c), relative)| {
            let (p, c) = (p?, c?);
            let mut sigma = p.combined(c);
            sigma.covariance = relative_covariance(&p, &c, relative.as_ref()?);
            Some(sigma)
        })
        .collect()
}

/// The covariance of `parent_from_child = P⁻¹·C` (right perturbation `[ω, v]` in the child
/// frame) from the parent's and the child's own ([`PoseSigma::covariance`]): `C`'s error
/// enters as it is, `P`'s moved into the child frame (`P·exp(δ)` gives
/// `P⁻¹·C·exp(−Ad(child_from_parent)·δ)`, [`PoseSigma::moved`]). `None` where either is
/// missing.
fn relative_covariance(
    parent: &PoseSigma,
    child: &PoseSigma,
    parent_from_child: &Isometry3<f64>,
) -> Option<nalgebra::Matrix6<f64>> {
    Some(child.covariance? + parent.moved(parent_from_child).covariance?)
}

/// The joint fit to a relative track (`parent_from_child` per frame set; `None` with fewer than
/// [`MIN_FIT_FRAMES`] poses), with the frame set of each sample; the anchor is the axis point
/// nearest `centroid` (in the child frame). `sigmas` (per frame set, as
/// [`relative_sigmas`]; may be empty) go with the track where every pose has one.
pub(crate) fn fit_relative(
    relative: &[Option<Isometry3<f64>>],
    sigmas: &[Option<PoseSigma>],
    centroid: Point3<f64>,
    times_ns: &[u64],
    options: &FitOptions,
) -> Result<Option<(Vec<usize>, JointFit)>, AnnotateError> {
    let frames: Vec<usize> = (0..relative.len())
        .filter(|&f| relative[f].is_some())
        .collect();
    if frames.len() < MIN_FIT_FRAMES {
        return Ok(None);
    }
    let poses: Vec<Transform<crate::ParentLink, crate::ChildLink>> = frames
        .iter()
        .filter_map(|&f| relative[f].map(Transform::from_isometry))
        .collect();
    let times: Vec<i64> = frames
        .iter()
        .map(|&f| i64::try_from(times_ns[f]).unwrap_or(i64::MAX))
        .collect();
    let mut track = PoseTrack::from_poses(&poses)?.with_timestamps_ns(times)?;
    let frame_sigmas: Option<Vec<PoseSigma>> = frames
        .iter()
        .map(|&f| sigmas.get(f).copied().flatten())
        .collect();
    if let Some(frame_sigmas) = frame_sigmas {
        track = track.with_pose_sigmas(frame_sigmas)?;
    }
    let fit = fit_joint(
        &track,
        &FitOptions {
            reference_point_in_child_m: Some(centroid),
            ..options.clone()
        },
    )?;
    Ok(Some((frames, fit)))
}

/// Centroid of markers' positions in their link (or group) frame; the origin for none.
pub(crate) fn centroid_m<'a>(
    link_from_marker: impl Iterator<Item = &'a Transform<Link, Marker>>,
) -> Point3<f64> {
    let (sum, n) = link_from_marker.fold((Vector3::zeros(), 0usize), |(s, n), t| {
        (s + t.translation_m(), n + 1)
    });
    if n == 0 {
        return Point3::origin();
    }
    Point3::from(sum / n as f64)
}

/// Annotates one take: tracks the links, chooses each movable link's parent (the base, or the
/// movable link it rides on), fits its joint and writes the labels.
pub fn annotate_take(
    recording: &Path,
    rig_file: Option<&Path>,
    rig: &Rig,
    object_file: &Path,
    object: &ObjectDescription,
    options: &AnnotateOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<TakeAnnotation, AnnotateError> {
    // The recording's checksum is read on a thread of its own while the markers are detected,
    // in the time the detection leaves the cores idle (`pokenet bench annotate`'s take: 0.14 s
    // of hashing beside 2 s of detection on 2 cores). Where the take fails first, the thread
    // finishes on its own and its result is dropped.
    let recording_sha256 = {
        let recording = recording.to_owned();
        std::thread::spawn(move || sha256_file(&recording))
    };
    let take = Take::open(recording).map_err(|e| AnnotateError::Take {
        path: recording.to_owned(),
        reason: e.to_string(),
    })?;
    let mut tracking = track_take(&take, rig, object, &options.track, progress)?;
    let n = tracking.frames.len();
    let bad = |reason: String| AnnotateError::Take {
        path: recording.to_owned(),
        reason,
    };
    if n == 0 {
        return Err(bad("no frame sets to annotate".into()));
    }
    let base = 0;
    // `track_take` refuses a take whose base is never seen (`BaseNeverSeen`).
    let mut warnings = tracking.warnings.clone();
    // Marker groups never seen together with their link's others, placed through the joint.
    warnings.extend(stitch_detached_groups(&mut tracking, &options.fit)?);
    // Each movable link on the base first; then on another movable link when that explains its
    // motion much better (a rack riding on a door).
    let movable: Vec<usize> = (1..tracking.links.len()).collect();
    let mut on_base: Vec<Option<Candidate>> = Vec::new();
    for &child in &movable {
        on_base.push(fit_on(&tracking, base, child, &options.fit)?);
    }
    let mut chosen: Vec<Option<Candidate>> = Vec::new();
    for (k, &child) in movable.iter().enumerate() {
        let base_fit = on_base[k].as_ref();
        let mut best: Option<Candidate> = None;
        for &other in &movable {
            if other == child {
                continue;
            }
            let Some(c) = fit_on(&tracking, other, child, &options.fit)? else {
                continue;
            };
            let better = base_fit.is_some_and(|b| {
                explains_better(
                    &c.fit,
                    c.frames.len(),
                    &b.fit,
                    b.frames.len(),
                    options.reparent_residual_ratio,
                    || rides_on(&tracking, child, other),
                )
            });
            if better
                && best
                    .as_ref()
                    .is_none_or(|b| c.fit.residual_rms_mm < b.fit.residual_rms_mm)
            {
                best = Some(c);
            }
        }
        chosen.push(best.or_else(|| on_base[k].take()));
    }
    // Two levels at most: a link another one rides on stays on the base itself.
    let parents: Vec<usize> = chosen.iter().flatten().map(|c| c.parent).collect();
    for (k, &link) in movable.iter().enumerate() {
        if parents.contains(&link) && chosen[k].as_ref().is_some_and(|c| c.parent != base) {
            chosen[k] = on_base[k].take();
        }
    }
    refit_through_joints(
        &mut tracking,
        &movable,
        &mut chosen,
        options.joint_constellation_rounds,
        &options.fit,
    )?;
    if options.marker_jackknife {
        for (k, &child) in movable.iter().enumerate() {
            let Some(c) = &chosen[k] else { continue };
            if tracking.links[child].stitched_sigma.is_some() {
                continue;
            }
            if let Some((axis_deg, anchor_mm)) =
                marker_jackknife(&mut tracking, child, c, &options.fit)?
                && let Some(axis) = chosen[k].as_mut().and_then(|c| c.fit.axis.as_mut())
            {
                axis.axis_sigma_deg = axis.axis_sigma_deg.max(axis_deg);
                axis.anchor_sigma_mm = axis.anchor_sigma_mm.max(anchor_mm);
            }
        }
    }
    // The still base's pose, averaged over the take.
    let reference_from_base = static_pose(&tracking.links[base].poses);
    if options.corner_adjustment
        && let Some(reference_from_base) = &reference_from_base
    {
        // Each joint on its own, in parallel (the take's detection has left the cores idle).
        use rayon::prelude::*;
        let adjusted: Vec<Option<crate::adjust::Adjusted>> = movable
            .par_iter()
            .zip(chosen.par_iter())
            .map(|(&child, c)| {
                corner_adjustment(&tracking, reference_from_base, child, c.as_ref()?)
            })
            .collect();
        let timestamps_ns: Vec<u64> = tracking.frames.iter().map(|f| f.timestamp_ns).collect();
        for (c, adjusted) in chosen.iter_mut().zip(adjusted) {
            if let (Some(c), Some(adjusted)) = (c.as_mut(), adjusted) {
                take_adjustment(c, adjusted, &timestamps_ns, &options.fit);
            }
        }
    }
    // Labels.
    let name_of = |i: usize| tracking.links[i].name.clone();
    let mut links = Vec::new();
    for (i, link) in tracking.links.iter().enumerate() {
        let parent = if i == base {
            None
        } else {
            chosen[i - 1]
                .as_ref()
                .map(|c| name_of(c.parent))
                .or_else(|| Some(name_of(base)))
        };
        let seen_fraction = link.frames_seen as f64 / n as f64;
        if seen_fraction < options.min_seen_fraction {
            warnings.push(format!(
                "link {:?} is seen in only {:.0}% of the frames",
                link.name,
                seen_fraction * 100.0
            ));
        }
        // A movable part hidden for a long stretch between its sightings (a lid whose markers
        // turn away as it opens): whatever it did there is missing from its labels.
        if i != base
            && let Some((from, to)) = longest_gap(&link.poses)
        {
            let gap_s = tracking.frames[to]
                .timestamp_ns
                .saturating_sub(tracking.frames[from].timestamp_ns) as f64
                * 1e-9;
            if gap_s >= options.max_unseen_gap_s {
                warnings.push(format!(
                    "link {:?} is unseen for {gap_s:.1} s between frame sets {from} and {to}: a \
                     motion there is not in its labels (its observed range may be far short of \
                     what it did)",
                    link.name
                ));
            }
        }
        if link.flips_corrected > 0 {
            warnings.push(format!(
                "link {:?}: {} single-marker pose flips corrected",
                link.name, link.flips_corrected
            ));
        }
        links.push(LinkLabel {
            name: link.name.clone(),
            parent,
            frames_seen: link.frames_seen,
            seen_fraction,
            seen_by: link
                .seen_by
                .iter()
                .map(|(c, k)| (c.clone(), *k as f64 / n as f64))
                .collect(),
            reprojection_rms_px: link
                .rms_px
                .iter()
                .any(Option::is_some)
                .then(|| link.median_rms_px()),
        });
    }
    let mut joints = Vec::new();
    let mut fits = Vec::new();
    for (k, &child) in movable.iter().enumerate() {
        let Some(c) = &chosen[k] else {
            warnings.push(format!(
                "link {:?} is seen together with its parent too rarely to fit a joint",
                name_of(child)
            ));
            continue;
        };
        let fit = &c.fit;
        let Some(axis) = fit.axis else {
            warnings.push(format!(
                "link {:?} never moved relative to {:?}: no joint labelled",
                name_of(child),
                name_of(c.parent)
            ));
            continue;
        };
        // Into the reference frame with the parent's pose: the still base's (as its track was
        // made), or a movable parent's at the first frame of the track, averaged over the rest
        // of the parent about that frame.
        let reference_from_parent = if c.parent == base {
            reference_from_base
        } else {
            let parent_fit = movable
                .iter()
                .position(|&m| m == c.parent)
                .and_then(|k| chosen[k].as_ref());
            parent_pose_at_rest(&tracking, c.parent, parent_fit, c.frames[0])
        };
        let Some(reference_from_parent) = reference_from_parent else {
            warnings.push(format!(
                "link {:?}: its parent {:?} has no pose to put the joint in the reference frame; \
                 no joint labelled",
                name_of(child),
                name_of(c.parent)
            ));
            continue;
        };
        let direction = reference_from_parent.transform_vector(&axis.direction.into_inner());
        let anchor = reference_from_parent.transform_point(&axis.anchor_m);
        let mut states = vec![None; n];
        let mut inlier = vec![false; n];
        for (s, &f) in c.frames.iter().enumerate() {
            states[f] = Some(fit.states[s]);
            inlier[f] = fit.inliers[s];
        }
        let time =
            |sample: usize| tracking.frames[c.frames[sample.min(c.frames.len() - 1)]].timestamp_ns;
        let name = format!("{}_to_{}", name_of(c.parent), name_of(child));
        // A stitched track's own fit takes its groups' placements as known (see
        // `StitchedSigma`).
        let stitched = tracking.links[child].stitched_sigma;
        if fit.bic_margin.is_some_and(|m| m < options.weak_bic_margin) {
            warnings.push(format!(
                "joint {name}: weak BIC margin {:.1} to the runner-up model",
                fit.bic_margin.unwrap_or_default()
            ));
        }
        if let Some(w) =
            stitched.and_then(|s| stitch_warning(&name, s, options.max_stitch_disagreement))
        {
            warnings.push(w);
        }
        if fit.outlier_fraction > options.max_outlier_fraction {
            warnings.push(format!(
                "joint {name}: {:.0}% of the samples are outliers",
                fit.outlier_fraction * 100.0
            ));
        }
        let axis_sigma_deg = stitched.map_or(axis.axis_sigma_deg, |s| {
            axis.axis_sigma_deg.max(s.axis_sigma_deg)
        });
        let anchor_sigma_mm = stitched.map_or(axis.anchor_sigma_mm, |s| {
            axis.anchor_sigma_mm.max(s.anchor_sigma_mm)
        });
        if let Some(w) = sigma_warning(&name, fit.kind, axis_sigma_deg, anchor_sigma_mm, options) {
            warnings.push(w);
        }
        joints.push(JointLabel {
            name,
            parent: name_of(c.parent),
            child: name_of(child),
            kind: fit.kind,
            axis: [direction.x, direction.y, direction.z],
            anchor_m: [anchor.x, anchor.y, anchor.z],
            axis_sigma_deg,
            anchor_sigma_mm,
            state_unit: if fit.kind == JointKind::Revolute {
                "rad".into()
            } else {
                "m".into()
            },
            states,
            inlier,
            zero_frame: c.frames.get(fit.zero_sample).copied(),
            state_sigma: fit.state_sigma,
            observed_range: fit.observed_range,
            residual_rms_mm: fit.residual_rms_mm,
            residual_rms_deg: fit.residual_rms_deg,
            outlier_fraction: fit.outlier_fraction,
            bic_margin: fit.bic_margin,
            corner_rms_px: c.corner_rms_px,
            operations: fit
                .operations
                .iter()
                .map(|o| OperationLabel {
                    onset_ns: time(o.onset_sample),
                    end_ns: o.end_sample.map(time),
                    from_state: o.from_state,
                    to_state: o.to_state,
                })
                .collect(),
        });
        fits.push(fit.clone());
    }
    let mut order: Vec<(u64, String)> = joints
        .iter()
        .map(|j| {
            (
                j.operations.first().map_or(u64::MAX, |o| o.onset_ns),
                j.name.clone(),
            )
        })
        .collect();
    order.sort();
    for (t, name) in &order {
        if *t == u64::MAX {
            warnings.push(format!(
                "joint {name} has no clear motion onset; it is ordered last"
            ));
        }
    }
    let session = take.session();
    let mut inputs = vec![InputFile {
        role: "recording".into(),
        path: recording.display().to_string(),
        sha256: recording_sha256
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?,
    }];
    if let Some(rig_file) = rig_file {
        inputs.push(InputFile {
            role: "rig".into(),
            path: rig_file.display().to_string(),
            sha256: sha256_file(rig_file)?,
        });
    }
    inputs.push(InputFile {
        role: "object".into(),
        path: object_file.display().to_string(),
        sha256: sha256_file(object_file)?,
    });
    let labels = Labels {
        schema: LABELS_SCHEMA.into(),
        schema_version: LABELS_VERSION,
        software: format!("pokenet {}", env!("CARGO_PKG_VERSION")),
        inputs,
        take: TakeInfo {
            object_id: session.object_id.clone(),
            category: session.category.clone(),
            instance: session.instance.clone(),
            take: session.take,
            rig_id: rig.id.clone(),
        },
        frame: tracking.reference.clone(),
        timestamps_ns: tracking.frames.iter().map(|f| f.timestamp_ns).collect(),
        links,
        joints,
        order: order.into_iter().map(|(_, n)| n).collect(),
        qa: Qa {
            warnings,
            flips_corrected: tracking.links.iter().map(|l| l.flips_corrected).sum(),
            markers_rejected: tracking.links.iter().map(|l| l.markers_rejected).sum(),
        },
    };
    Ok(TakeAnnotation {
        labels,
        tracking,
        fits,
        take,
    })
}

#[cfg(test)]
mod tests {
    use std::f64::consts::PI;

    use nalgebra::Vector3;
    use pokenet_geom::Transform;
    use pokenet_geom::frame::{Camera, Link};

    use super::{explains_better, longest_gap, static_pose};
    use crate::{JointFit, JointKind};

    /// The streamed checksum is the digest of the whole file, across the read blocks' seams
    /// (here 2.5 blocks), and a file that cannot be read is an error naming it.
    #[test]
    fn sha256_of_a_file_read_in_blocks_is_the_digest_of_its_bytes() {
        use sha2::{Digest, Sha256};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("take.mcap");
        let bytes: Vec<u8> = (0..(5usize << 19)).map(|i| (i * 31 % 251) as u8).collect();
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(
            super::sha256_file(&path).unwrap(),
            format!("{:x}", Sha256::digest(&bytes))
        );
        std::fs::write(&path, b"abc").unwrap();
        assert_eq!(
            super::sha256_file(&path).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        let missing = dir.path().join("missing.mcap");
        let e = super::sha256_file(&missing).unwrap_err().to_string();
        assert!(e.contains("missing.mcap"), "{e}");
    }

    #[test]
    fn longest_gap_is_the_longest_run_hidden_between_two_sightings() {
        let seen = |pattern: &str| -> Vec<Option<()>> {
            pattern.chars().map(|c| (c == 'x').then_some(())).collect()
        };
        assert_eq!(longest_gap(&seen("xx..x.....xx")), Some((4, 10)));
        // Unseen at the start or the end is not a gap between sightings.
        assert_eq!(longest_gap(&seen("...xxx...")), None);
        assert_eq!(longest_gap(&seen("")), None);
        assert_eq!(longest_gap(&seen("x.x")), Some((0, 2)));
    }

    /// A fit of `kind` with the given residual and outlier share.
    fn fit_with(kind: JointKind, residual_rms_mm: f64, outlier_fraction: f64) -> JointFit {
        JointFit {
            kind,
            axis: None,
            states: Vec::new(),
            zero_sample: 0,
            observed_range: [0.0, 0.0],
            state_sigma: 0.0,
            residual_rms_mm,
            residual_rms_deg: None,
            sigma_position_mm: 0.0,
            sigma_rotation_deg: None,
            outlier_fraction,
            inliers: Vec::new(),
            candidates: Vec::new(),
            bic_margin: None,
            operations: Vec::new(),
        }
    }

    /// The virtual lab's fridge-0046: seen from its freezer drawer, the door is still while the
    /// drawer slides, and those samples (a third) are outliers of a small-residual prismatic
    /// fit; the door was put on the drawer. A rack riding on a door is still put on it.
    #[test]
    fn a_fit_that_calls_a_third_of_the_samples_outliers_does_not_take_the_link_off_the_base() {
        let door_on_base = fit_with(JointKind::Revolute, 1.3, 0.02);
        let door_on_drawer = fit_with(JointKind::Prismatic, 0.2, 0.32);
        assert!(!explains_better(
            &door_on_drawer,
            270,
            &door_on_base,
            270,
            0.5,
            || false
        ));
        let rack_on_base = fit_with(JointKind::Revolute, 9.0, 0.08);
        let rack_on_door = fit_with(JointKind::Prismatic, 0.3, 0.03);
        assert!(explains_better(
            &rack_on_door,
            270,
            &rack_on_base,
            270,
            0.5,
            || false
        ));
        // Rigid on either side is never a reason to move the link.
        let still = fit_with(JointKind::Rigid, 0.1, 0.0);
        assert!(!explains_better(
            &rack_on_door,
            270,
            &still,
            270,
            0.5,
            || false
        ));
        assert!(!explains_better(
            &still,
            270,
            &rack_on_base,
            270,
            0.5,
            || false
        ));
    }

    /// The virtual lab's toilet-0010: its seat is seen in 27 frame sets, all while the lid is
    /// up with it; the lid's fit on the seat over those had under half the residual of its fit
    /// on the base over 202, and the lid was put on the seat (its states 26° off).
    #[test]
    fn a_fit_over_a_few_frame_sets_seen_with_another_link_does_not_take_the_link_off_the_base() {
        let lid_on_base = fit_with(JointKind::Revolute, 5.3, 0.0);
        let lid_on_seat = fit_with(JointKind::Revolute, 2.3, 0.0);
        assert!(!explains_better(
            &lid_on_seat,
            27,
            &lid_on_base,
            202,
            0.5,
            || false
        ));
        assert!(explains_better(
            &lid_on_seat,
            150,
            &lid_on_base,
            202,
            0.5,
            || false
        ));
    }

    #[test]
    fn a_base_turned_half_a_turn_averages_to_that_turn() {
        // A base turned half a turn about the camera's x axis (its z up, the camera's y
        // down), as the virtual lab's bases mostly are, its position seen with a little noise:
        // the average must be that turn. (The projection's guess is the pose nearest the
        // median; this does not reproduce fridge-0035's endless `from_matrix`.)
        let half_turn = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI);
        let poses: Vec<Option<Transform<Camera, Link>>> = (0..20)
            .map(|i| {
                let wobble = f64::from(i % 5 - 2) * 1e-4;
                Some(Transform::from_parts(
                    Vector3::new(0.3 + wobble, -0.4, 2.6 - wobble),
                    half_turn,
                ))
            })
            .collect();
        let mean = static_pose(&poses).unwrap();
        let angle = mean.rotation().angle_to(&half_turn);
        assert!(angle < 1e-3, "{angle} rad from the half turn");
    }

    /// A fridge's door-in-door opened with the door shut (frames 0–30), then carried along as
    /// the door swings out (60–90) and back (90–120); the poses jitter by about 0.2 mm and
    /// 0.06°. With `camera_from_base · base_from_door(q)` (the door's true pose at its state
    /// `q`).
    fn door_in_door_tracking() -> (crate::Tracking, impl Fn(f64) -> nalgebra::Isometry3<f64>) {
        use std::collections::BTreeMap;

        use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};

        use crate::{LinkTracking, TrackedFrame, Tracking};

        let n = 120;
        let camera_from_base = Isometry3::from_parts(
            Translation3::new(0.1, 0.2, 2.5),
            UnitQuaternion::from_euler_angles(-1.9, 0.1, 0.2),
        );
        let up = Vector3::z_axis();
        let hinge = move |q: f64, at: Point3<f64>| {
            Isometry3::rotation_wrt_point(UnitQuaternion::from_axis_angle(&up, q), at)
        };
        let ramp = |f: usize, from: usize| ((f as f64 - from as f64) / 30.0).clamp(0.0, 1.0);
        // Zero mean: `fract` keeps the sign, `rem_euclid` does not.
        let jitter = |k: usize| ((k as f64 * 12.9898).sin() * 43_758.545).rem_euclid(1.0) - 0.5;
        let noisy = |x: Isometry3<f64>, k: usize| {
            Isometry3::from_parts(
                Translation3::new(4e-4 * jitter(6 * k), 4e-4 * jitter(6 * k + 1), 0.0),
                UnitQuaternion::from_scaled_axis(Vector3::new(
                    2e-3 * jitter(6 * k + 3),
                    2e-3 * jitter(6 * k + 4),
                    2e-3 * jitter(6 * k + 5),
                )),
            ) * x
        };
        let camera_from_door =
            move |q: f64| camera_from_base * hinge(q, Point3::new(0.4, -0.4, 0.0));
        let (mut base, mut door, mut panel) = (Vec::new(), Vec::new(), Vec::new());
        for f in 0..n {
            let q_panel = 1.4 * ramp(f, 0);
            let q_door = 1.2 * (ramp(f, 60) - ramp(f, 90));
            let door_from_panel = hinge(q_panel, Point3::new(0.1, -0.42, 0.0));
            let pose = |x: Isometry3<f64>, k| Some(Transform::from_isometry(noisy(x, k)));
            base.push(pose(camera_from_base, 3 * f));
            door.push(pose(camera_from_door(q_door), 3 * f + 1));
            panel.push(pose(camera_from_door(q_door) * door_from_panel, 3 * f + 2));
        }
        let link = |name: &str, poses: Vec<Option<Transform<Camera, Link>>>, at: [f64; 3]| {
            let at = Transform::from_isometry(Isometry3::translation(at[0], at[1], at[2]));
            LinkTracking::seen_as(name, poses, 1, at, 0.2)
        };
        let tracking = Tracking {
            reference: "cam0_depth".into(),
            frames: (0..n)
                .map(|f| TrackedFrame {
                    index: f,
                    timestamp_ns: 1_000_000_000 + f as u64 * 66_666_667,
                })
                .collect(),
            links: vec![
                link("base", base, [0.0, 0.0, 0.5]),
                link("door", door, [-0.2, -0.45, 0.9]),
                link("door_in_door", panel, [-0.1, -0.45, 1.2]),
            ],
            corner_inset_px: BTreeMap::new(),
            corner_inset_left_px: BTreeMap::new(),
            warnings: Vec::new(),
            views: None,
        };
        (tracking, camera_from_door)
    }

    /// The door-in-door rides on the door (its fit there has the door's pose noise in it, so
    /// the residual alone put it on the base, with the door's swing in its states), and the
    /// door does not ride on it (it moved relative to the door-in-door while that opened
    /// alone).
    #[test]
    fn a_door_in_door_carried_by_its_door_rides_on_it_and_not_the_door_on_it() {
        let (tracking, _) = door_in_door_tracking();
        assert!(super::rides_on(&tracking, 2, 1));
        assert!(!super::rides_on(&tracking, 1, 2));
    }

    /// A joint on the door is put into the camera frame by the door's pose where that joint's
    /// track starts. One frame set's pose carries the door's whole tracking noise into the
    /// joint (fridge-0002's door-in-door: 0.72° off for a 1σ of 0.05°); the mean over the
    /// door's rest about it does not.
    #[test]
    fn a_joint_on_a_door_is_placed_by_the_doors_rest_pose_not_by_one_frame() {
        let (tracking, camera_from_door) = door_in_door_tracking();
        let door = super::fit_on(&tracking, 0, 1, &crate::FitOptions::default())
            .unwrap()
            .expect("the door's fit");
        let truth = camera_from_door(0.0);
        let error = |p: &Transform<Camera, Link>| {
            let d = truth.inverse() * p.isometry();
            (d.rotation.angle(), d.translation.vector.norm())
        };
        // One frame set's pose is off by the noise; the rest's mean by far less.
        let single: Vec<(f64, f64)> = (0..50)
            .map(|f| error(&tracking.links[1].poses[f].unwrap()))
            .collect();
        let rms = |part: fn(&(f64, f64)) -> f64| {
            (single.iter().map(|e| part(e).powi(2)).sum::<f64>() / single.len() as f64).sqrt()
        };
        let (single_rad, single_m) = (rms(|e| e.0), rms(|e| e.1));
        for frame in [0, 20, 45] {
            let rest = super::parent_pose_at_rest(&tracking, 1, Some(&door), frame).unwrap();
            let (rest_rad, rest_m) = error(&rest);
            assert!(
                rest_rad < 0.3 * single_rad && rest_m < 0.6 * single_m,
                "frame {frame}: {:.3}° and {:.2} mm off (one frame: {:.3}° and {:.2} mm RMS)",
                rest_rad.to_degrees(),
                rest_m * 1e3,
                single_rad.to_degrees(),
                single_m * 1e3
            );
        }
        // Where the door moves, or has no fit, the frame set's own pose.
        let moving = 75;
        assert_eq!(
            super::parent_pose_at_rest(&tracking, 1, Some(&door), moving),
            tracking.links[1].poses[moving]
        );
        assert_eq!(
            super::parent_pose_at_rest(&tracking, 1, None, 0),
            tracking.links[1].poses[0]
        );
    }

    /// A door joint's axis error (degrees) and anchor error (millimetres) in the camera frame
    /// against the true `axis` through `hinge`.
    fn door_axis_errors(
        c: &super::Candidate,
        tracking: &crate::Tracking,
        axis: &nalgebra::Unit<Vector3<f64>>,
        hinge: &nalgebra::Point3<f64>,
    ) -> (f64, f64) {
        let camera_from_base = static_pose(&tracking.links[0].poses).unwrap();
        let a = c.fit.axis.as_ref().unwrap();
        let direction = camera_from_base.transform_vector(&a.direction.into_inner());
        let anchor = camera_from_base.transform_point(&a.anchor_m);
        let angle = pokenet_geom::safe_acos(direction.dot(axis).abs()).to_degrees();
        let off_mm = crate::fit::point_line_distance(&anchor, hinge, axis) * 1e3;
        (angle, off_mm)
    }

    /// fridge-0024's door: the marker seen alone while the door is near shut was placed
    /// wrong by the few views it shares with the other, and the frame sets it alone is seen in
    /// are off by as much; the joint fitted to both parts of the track lies between them.
    /// Placed again through the joint and tracked and fitted again, the door's track is one
    /// motion and the joint lies on the hinge.
    #[test]
    fn a_door_marker_seen_alone_while_shut_is_placed_through_the_joint() {
        let (mut tracking, axis, hinge, _) =
            crate::tracking::synthetic::door_with_a_misplaced_marker(0.02);
        let options = crate::FitOptions::default();
        let errors = |c: &super::Candidate, tracking: &crate::Tracking| {
            let (angle, off_mm) = door_axis_errors(c, tracking, &axis, &hinge);
            (angle, off_mm, c.fit.residual_rms_mm)
        };
        let fit = super::fit_on(&tracking, 0, 1, &options).unwrap().unwrap();
        let before = errors(&fit, &tracking);
        let mut chosen = vec![Some(fit)];
        super::refit_through_joints(&mut tracking, &[1], &mut chosen, 2, &options).unwrap();
        let after = errors(chosen[0].as_ref().unwrap(), &tracking);
        // Measured: 0.10° / 64.9 mm / 16.0 mm before, 0.04° / 0.49 mm / 0.65 mm after. The
        // residual RMS is unweighted: the errors along the camera's rays, which the poses'
        // weights allow for, keep it above the 0.34 mm of a fit that weighs every direction
        // alike.
        assert!(before.1 > 3.0 && before.2 > 1.0, "{before:?}");
        assert!(
            after.0 < 0.3 && after.1 < 2.0 && after.2 < 1.0,
            "{after:?} against {before:?}"
        );
        // Without rounds the tracking is left alone.
        let (mut untouched, ..) = crate::tracking::synthetic::door_with_a_misplaced_marker(0.02);
        let fit = super::fit_on(&untouched, 0, 1, &options).unwrap().unwrap();
        let poses = untouched.links[1].poses.clone();
        super::refit_through_joints(&mut untouched, &[1], &mut [Some(fit)], 0, &options).unwrap();
        assert_eq!(untouched.links[1].poses, poses);
        // Nor is a link stitched from detached groups (placed through its joint already).
        untouched.links[1].stitched_sigma = Some(crate::StitchedSigma {
            axis_sigma_deg: 0.1,
            anchor_sigma_mm: 1.0,
            disagreement: 1.0,
        });
        let fit = super::fit_on(&untouched, 0, 1, &options).unwrap().unwrap();
        super::refit_through_joints(&mut untouched, &[1], &mut [Some(fit)], 2, &options).unwrap();
        assert_eq!(untouched.links[1].poses, poses);
    }

    /// The same door adjusted to its corners instead: the misplaced marker's views are
    /// explained by the joint's motion with the marker's place free, so the place comes out
    /// right and the joint lies on the hinge without tracking the link again; the states
    /// follow the door's true turn.
    #[test]
    fn a_door_adjusted_to_its_corners_places_its_misplaced_marker_itself() {
        let (tracking, axis, hinge, truth) =
            crate::tracking::synthetic::door_with_a_misplaced_marker(0.02);
        let options = crate::FitOptions::default();
        let mut c = super::fit_on(&tracking, 0, 1, &options).unwrap().unwrap();
        let errors = |c: &super::Candidate| door_axis_errors(c, &tracking, &axis, &hinge);
        let before = errors(&c);
        let reference_from_base = static_pose(&tracking.links[0].poses).unwrap();
        let adjusted = super::corner_adjustment(&tracking, &reference_from_base, 1, &c).unwrap();
        let timestamps_ns: Vec<u64> = tracking.frames.iter().map(|f| f.timestamp_ns).collect();
        super::take_adjustment(&mut c, adjusted, &timestamps_ns, &options);
        let after = errors(&c);
        // Measured: 0.10° and 64.9 mm off before, 0.03° and 0.49 mm after (0.07 px RMS over
        // the corners); the inliers' states 0.15° off at most.
        assert!(before.1 > 3.0, "{before:?}");
        assert!(
            after.0 < 0.1 && after.1 < 1.0,
            "{after:?} against {before:?}"
        );
        assert!(
            c.corner_rms_px.is_some_and(|rms| rms < 0.2),
            "{:?}",
            c.corner_rms_px
        );
        // The inliers' states against the door's true turn from its zero frame set.
        let zero = c.frames[c.fit.zero_sample];
        let worst = c
            .frames
            .iter()
            .zip(&c.fit.states)
            .zip(&c.fit.inliers)
            .filter(|(_, inlier)| **inlier)
            .map(|((&f, q), _)| {
                let turn = truth[zero].rotation.angle_to(&truth[f].rotation);
                (q.abs() - turn).abs()
            })
            .fold(0.0, f64::max);
        assert!(worst.to_degrees() < 0.2, "{:.3}°", worst.to_degrees());
        // Without the take's views there is nothing to adjust.
        let mut without = tracking.clone();
        without.views = None;
        assert!(super::corner_adjustment(&without, &reference_from_base, 1, &c).is_none());
    }

    #[test]
    fn a_joint_its_views_pin_loosely_is_flagged() {
        let options = super::AnnotateOptions::default();
        let warn = |kind, axis, anchor| super::sigma_warning("j", kind, axis, anchor, &options);
        assert_eq!(warn(JointKind::Revolute, 0.3, 4.0), None);
        let w = warn(JointKind::Revolute, 2.27, 4.0).unwrap();
        assert!(w.contains("2.27°") && w.contains("4.0 mm"), "{w}");
        assert!(warn(JointKind::Revolute, 0.3, 24.0).is_some());
        assert!(warn(JointKind::Revolute, f64::NAN, 4.0).is_some());
        // A prismatic joint's anchor is only where its path runs.
        assert_eq!(warn(JointKind::Prismatic, 0.3, 24.0), None);
        let w = warn(JointKind::Prismatic, 54.0, 1.2).unwrap();
        assert!(!w.contains("mm"), "{w}");
    }

    /// The same door with its markers left as the tracking placed them, fitted with every
    /// pose weighted alike in every direction: the fit's own 1σ (its residuals in time and
    /// along the state) falls short of the misplaced marker's offset, and the refits without
    /// each marker in turn show it, so the 1σ reported is about the anchor's error.
    #[test]
    fn a_misplaced_marker_widens_the_anchor_sigma_to_the_anchors_error() {
        let (mut tracking, _, hinge, _) =
            crate::tracking::synthetic::door_with_a_misplaced_marker(0.02);
        let options = crate::FitOptions {
            anisotropic_weights: false,
            ..crate::FitOptions::default()
        };
        let fit = super::fit_on(&tracking, 0, 1, &options).unwrap().unwrap();
        let camera_from_base = static_pose(&tracking.links[0].poses).unwrap();
        let a = fit.fit.axis.as_ref().unwrap();
        let direction = camera_from_base.transform_vector(&a.direction.into_inner());
        let anchor = camera_from_base.transform_point(&a.anchor_m);
        let off_mm = crate::fit::point_line_distance(&anchor, &hinge, &direction) * 1e3;
        let poses = tracking.links[1].poses.clone();
        let (axis_deg, anchor_mm) = super::marker_jackknife(&mut tracking, 1, &fit, &options)
            .unwrap()
            .unwrap();
        // Measured: 28.0 mm off, the fit's 1σ 17.8 mm, the markers' jackknife 27.9 mm.
        assert!(
            a.anchor_sigma_mm < 0.8 * off_mm && anchor_mm > a.anchor_sigma_mm,
            "{off_mm:.2} mm off, the fit's 1σ {:.2} mm, jackknife {anchor_mm:.2} mm",
            a.anchor_sigma_mm
        );
        assert!(
            anchor_mm > 0.8 * off_mm && anchor_mm < 3.0 * off_mm,
            "{off_mm:.2} mm off, jackknife 1σ {anchor_mm:.2} mm"
        );
        assert!(axis_deg.is_finite() && axis_deg > 0.0, "{axis_deg}");
        // The link's track is left as it was.
        assert_eq!(tracking.links[1].poses, poses);
    }
}
