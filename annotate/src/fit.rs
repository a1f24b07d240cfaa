//! The joint fitter: sample consensus, EM over an inlier/outlier mixture with Levenberg–
//! Marquardt refinement, BIC model selection behind a minimum-motion gate, states, sign and
//! operations.

use std::f64::consts::PI;

use nalgebra::{DMatrix, Matrix3, Point3, Unit, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::lm::{self, Noise};
use crate::model::{JointKind, Model, Sample, Whitening, wrap_angle};
use crate::onset::{self, OnsetOptions, Operation};
use crate::{AnnotateError, PoseTrack};

/// Settings of [`fit_joint`]. The defaults suit hand-operated furniture tracked at 10–60 Hz.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitOptions {
    /// Hypotheses drawn per candidate model in the sample consensus.
    pub consensus_iterations: usize,
    /// Least rotation (radians) for a revolute joint, and for a full-pose track to count as
    /// moving; below it and below `min_travel_m` the joint is rigid.
    pub min_rotation_rad: f64,
    /// Least rotation (radians) for a revolute joint fitted to a position-only track, where
    /// the rotation is only seen as the path's bend: a drawer's slightly curved path (tracker
    /// distortion, play in the runners) bends by a few degrees.
    pub min_rotation_position_only_rad: f64,
    /// Least travel of the tracked point (metres) for a prismatic joint, and for a track to
    /// count as moving.
    pub min_travel_m: f64,
    /// Least position noise σ (metres) with which the sample consensus scores hypotheses
    /// (twice the noise seen in the track's second differences where that is more). Tracks
    /// of real mechanisms deviate from ideal joints by millimetres; a tighter scale makes the
    /// consensus prefer a model of part of the track.
    pub consensus_sigma_position_m: f64,
    /// Least orientation noise σ (radians) with which the sample consensus scores hypotheses.
    pub consensus_sigma_rotation_rad: f64,
    /// Least position noise σ the fitter assumes (metres); guards the likelihood against a
    /// near-perfect synthetic track.
    pub min_sigma_position_m: f64,
    /// Least orientation noise σ the fitter assumes (radians).
    pub min_sigma_rotation_rad: f64,
    /// Most samples the fitter may call outliers, as a fraction.
    pub max_outlier_fraction: f64,
    /// A point fixed on the child link, in the child frame (metres), whose positions define
    /// the anchor (full-pose tracks only, e.g. the centroid of the link's markers). `None`:
    /// the child origin, or the tracked point of a position-only track.
    pub reference_point_in_child_m: Option<Point3<f64>>,
    /// Whether each sample's errors are weighted by the shape of its pose covariance, where
    /// the track carries one ([`crate::PoseSigma::covariance`]): a pose pinned weakly along
    /// one direction (a marker seen by one camera, along its ray) counts less along it and
    /// more across it. Only the shape: every sample keeps the same overall weight.
    pub anisotropic_weights: bool,
    /// Least variance of a sample's error along any direction, as a share of its largest
    /// ([`FitOptions::anisotropic_weights`]): the pose covariance counts the corners' noise
    /// only, and errors that do not come from it (a marker's placement on its link, the
    /// calibration) add to every direction.
    pub anisotropy_floor: f64,
    /// Where a link's marker groups are stitched ([`crate::stitch_detached_groups`]), whether
    /// their poses on the link come from one fit of the joint to all their tracks with the
    /// axis line shared, each group's pose at its zero state free (else from the dominant
    /// group's joint alone).
    pub shared_axis: bool,
    /// How operations (motion onsets) are found.
    pub onset: OnsetOptions,
    /// Seed of the sample consensus (results are deterministic for a seed).
    pub seed: u64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            consensus_iterations: 200,
            min_rotation_rad: 2.5_f64.to_radians(),
            min_rotation_position_only_rad: 10.0_f64.to_radians(),
            min_travel_m: 0.01,
            consensus_sigma_position_m: 0.005,
            consensus_sigma_rotation_rad: 1.0_f64.to_radians(),
            min_sigma_position_m: 1e-5,
            min_sigma_rotation_rad: 1e-5,
            max_outlier_fraction: 0.5,
            reference_point_in_child_m: None,
            anisotropic_weights: true,
            anisotropy_floor: 0.01,
            shared_axis: true,
            onset: OnsetOptions::default(),
            seed: 0x706f_6b65,
        }
    }
}

/// Axis geometry of a prismatic or revolute joint, in the parent frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointAxis {
    /// Unit axis. Prismatic: positive states move the child along it. Revolute: positive
    /// states turn the child about it by the right-hand rule.
    pub direction: Unit<Vector3<f64>>,
    /// The point of the axis line nearest the centroid of the reference point's inlier
    /// positions (metres). For a prismatic joint the line runs through the reference point's
    /// path, so the anchor is the middle of that path.
    pub anchor_m: Point3<f64>,
    /// 1σ of the axis direction (degrees): the root of the trace of its 2×2 covariance, i.e.
    /// the RMS angle between the fitted and the true axis.
    pub axis_sigma_deg: f64,
    /// 1σ of the anchor across the axis (millimetres): the root of the trace of the 2×2
    /// covariance of the anchor perpendicular to the axis, i.e. the RMS distance of the true
    /// axis line from the fitted anchor.
    pub anchor_sigma_mm: f64,
}

/// One candidate model as fitted, for the record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateFit {
    /// The model.
    pub kind: JointKind,
    /// Bayesian information criterion, `−2 ln L + k ln n` (lower is better); `None` when the
    /// model could not be fitted at all.
    pub bic: Option<f64>,
    /// Free parameters `k` counted in the BIC (model, noise scales, outlier ratio; per-sample
    /// states are marginalised, not counted).
    pub parameters: usize,
    /// Whether the model passed the minimum-motion gate and could take part in the choice.
    pub eligible: bool,
    /// Why it was not eligible.
    pub rejected_because: Option<String>,
    /// Fraction of samples it calls outliers.
    pub outlier_fraction: f64,
    /// RMS of the inliers' position residuals, millimetres.
    pub residual_rms_mm: f64,
}

/// A fitted joint: the child link's motion relative to its parent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointFit {
    /// The chosen model.
    pub kind: JointKind,
    /// Axis geometry; `None` for a rigid joint.
    pub axis: Option<JointAxis>,
    /// Per-sample state: radians (revolute) or metres (prismatic), zero at
    /// [`JointFit::zero_sample`] (where the joint rests at the start, the mean over that rest);
    /// all zero for a rigid joint. Outliers carry the state that best explains them; see
    /// `inliers`.
    pub states: Vec<f64>,
    /// The sample the states are zero at: the first inlier, or where the track carries pose
    /// sigmas ([`PoseTrack::with_pose_sigmas`]) and the joint is already moving there, the
    /// first inlier measured at least as well as the median inlier. A first view through the
    /// demonstrator's fingers or at a grazing angle is off by up to a few degrees, and a zero
    /// there offsets every state by as much.
    pub zero_sample: usize,
    /// Observed range of the inlier states `[min, max]`: what the demonstration showed, not
    /// mechanical limits.
    pub observed_range: [f64; 2],
    /// 1σ of one sample's state (radians or metres), from the fit.
    pub state_sigma: f64,
    /// RMS of the inliers' position residuals, millimetres.
    pub residual_rms_mm: f64,
    /// RMS of the inliers' orientation residuals, degrees (full-pose tracks only).
    pub residual_rms_deg: Option<f64>,
    /// Position noise σ estimated by the fit, millimetres.
    pub sigma_position_mm: f64,
    /// Orientation noise σ estimated by the fit, degrees (full-pose tracks only).
    pub sigma_rotation_deg: Option<f64>,
    /// Fraction of samples that are outliers of the chosen model.
    pub outlier_fraction: f64,
    /// Per sample: whether it is an inlier of the chosen model.
    pub inliers: Vec<bool>,
    /// Every candidate model, in the order rigid, prismatic, revolute.
    pub candidates: Vec<CandidateFit>,
    /// BIC of the best other eligible candidate minus the chosen one's (positive); `None`
    /// when no other candidate was eligible.
    pub bic_margin: Option<f64>,
    /// Operations: each time the joint starts moving after a rest, in time order (empty for
    /// a rigid joint).
    pub operations: Vec<Operation>,
}

impl JointFit {
    /// The first operation, whose onset orders joints.
    #[must_use]
    pub fn first_onset(&self) -> Option<&Operation> {
        self.operations.first()
    }
}

/// Everything the candidate fits share.
struct Context<'a> {
    samples: &'a [Sample],
    with_rot: bool,
    /// Reference point positions in the parent frame, per sample.
    reference: Vec<Vector3<f64>>,
    reference_in_child: Vector3<f64>,
    sigma0: Noise,
    min_sigma: Noise,
    /// ln of the outlier density (uniform over positions and rotations).
    ln_outlier: f64,
    options: &'a FitOptions,
}

/// A fitted candidate.
struct Fitted {
    model: Model,
    states: Vec<f64>,
    inliers: Vec<bool>,
    noise: Noise,
    log_likelihood: f64,
    refined: lm::Refined,
    centroid: Vector3<f64>,
}

/// Fits rigid, prismatic and revolute models to a track and chooses one; see the crate docs
/// for the method and conventions.
pub fn fit_joint(track: &PoseTrack, options: &FitOptions) -> Result<JointFit, AnnotateError> {
    const MIN_SAMPLES: usize = 5;
    if track.len() < MIN_SAMPLES {
        return Err(AnnotateError::TooFewSamples {
            found: track.len(),
            needed: MIN_SAMPLES,
        });
    }
    check_options(track, options)?;
    let with_rot = track.has_orientation();
    let mut samples: Vec<Sample> = (0..track.len())
        .map(|i| {
            let rot = track.rotations().map(|r| r[i]);
            let whiten = match (rot, track.pose_sigmas()) {
                (Some(rot), Some(sigmas)) if options.anisotropic_weights => sigmas[i]
                    .covariance
                    .and_then(|c| Whitening::of(&c, &rot, options.anisotropy_floor)),
                _ => None,
            };
            Sample {
                pos: track.positions_m()[i].coords,
                rot,
                moving: false,
                whiten,
            }
        })
        .collect();
    let reference_in_child = options
        .reference_point_in_child_m
        .map_or_else(Vector3::zeros, |p| p.coords);
    let reference: Vec<Vector3<f64>> = samples
        .iter()
        .map(|s| {
            s.pos
                + s.rot
                    .map_or_else(Vector3::zeros, |r| r * reference_in_child)
        })
        .collect();
    let min_sigma = Noise {
        sigma_p: options.min_sigma_position_m,
        sigma_r: options.min_sigma_rotation_rad,
    };
    let sigma0 = difference_noise(&samples, min_sigma);
    mark_moving(&mut samples, &reference, sigma0);
    let ctx = Context {
        ln_outlier: outlier_log_density(&samples, with_rot),
        samples: &samples,
        with_rot,
        reference,
        reference_in_child,
        sigma0,
        min_sigma,
        options,
    };

    let mut fits: Vec<Option<Fitted>> = Vec::new();
    for (k, kind) in JointKind::ALL.into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed.wrapping_add(k as u64));
        fits.push(fit_candidate(kind, &ctx, &mut rng));
    }

    // Minimum-motion gate: what the track shows for most of its samples, or what the moving
    // models' inliers span (a door opened for a few seconds of a long take moves in under 15 %
    // of it).
    let n = samples.len();
    let revolute = fits[2].as_ref();
    let travel = observed_travel(&ctx.reference)
        .max(fits[1].as_ref().map_or(0.0, state_range))
        .max(revolute.map_or(0.0, |f| radius_of(&f.model, &f.centroid) * state_range(f)));
    let rotation = if with_rot {
        observed_rotation(&samples).max(revolute.map_or(0.0, state_range))
    } else {
        0.0
    };
    let moving = travel >= options.min_travel_m || rotation >= options.min_rotation_rad;
    let mut candidates = Vec::new();
    for (kind, fit) in JointKind::ALL.into_iter().zip(&fits) {
        let reason;
        let mut bic = None;
        let mut outlier_fraction = 1.0;
        let mut rms_mm = f64::NAN;
        let parameters = parameter_count(kind, with_rot);
        if let Some(f) = fit {
            #[allow(clippy::cast_precision_loss)]
            let ln_n = (n as f64).ln();
            #[allow(clippy::cast_precision_loss)]
            let b = -2.0 * f.log_likelihood + parameters as f64 * ln_n;
            bic = Some(b);
            outlier_fraction = outlier_fraction_of(&f.inliers);
            rms_mm = rms(f, &samples, false) * 1e3;
            reason = gate(kind, f, moving, options);
        } else {
            reason = Some("no model could be fitted".to_string());
        }
        candidates.push(CandidateFit {
            kind,
            bic,
            parameters,
            eligible: reason.is_none(),
            rejected_because: reason,
            outlier_fraction,
            residual_rms_mm: rms_mm,
        });
    }
    explained_turn_gate(&mut candidates, &fits, with_rot, options);
    let chosen = candidates
        .iter()
        .enumerate()
        .filter(|(_, c)| c.eligible)
        .min_by(|a, b| {
            a.1.bic
                .unwrap_or(f64::INFINITY)
                .total_cmp(&b.1.bic.unwrap_or(f64::INFINITY))
        })
        .map_or(0, |(i, _)| i);
    let chosen_bic = candidates[chosen].bic.unwrap_or(f64::INFINITY);
    let bic_margin = candidates
        .iter()
        .enumerate()
        .filter(|(i, c)| *i != chosen && c.eligible)
        .filter_map(|(_, c)| c.bic)
        .min_by(f64::total_cmp)
        .map(|b| b - chosen_bic);

    let kind = JointKind::ALL[chosen];
    let Some(fit) = fits[chosen].take() else {
        // Not even a rigid model could be fitted: every sample disagrees.
        return Err(AnnotateError::InvalidTrack(
            "no joint model explains the track".to_string(),
        ));
    };
    Ok(finish(kind, fit, &ctx, track, candidates, bic_margin))
}

fn check_options(track: &PoseTrack, o: &FitOptions) -> Result<(), AnnotateError> {
    let positive = [
        ("min_rotation_rad", o.min_rotation_rad),
        (
            "min_rotation_position_only_rad",
            o.min_rotation_position_only_rad,
        ),
        ("min_travel_m", o.min_travel_m),
        ("consensus_sigma_position_m", o.consensus_sigma_position_m),
        (
            "consensus_sigma_rotation_rad",
            o.consensus_sigma_rotation_rad,
        ),
        ("min_sigma_position_m", o.min_sigma_position_m),
        ("min_sigma_rotation_rad", o.min_sigma_rotation_rad),
        ("onset.sigmas", o.onset.sigmas),
        ("anisotropy_floor", o.anisotropy_floor),
    ];
    for (name, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return Err(AnnotateError::InvalidOptions(format!(
                "{name} must be positive and finite, got {v}"
            )));
        }
    }
    if !(o.max_outlier_fraction >= 0.0 && o.max_outlier_fraction < 1.0) {
        return Err(AnnotateError::InvalidOptions(format!(
            "max_outlier_fraction must be in [0, 1), got {}",
            o.max_outlier_fraction
        )));
    }
    if o.anisotropy_floor > 1.0 {
        return Err(AnnotateError::InvalidOptions(format!(
            "anisotropy_floor must be at most 1, got {}",
            o.anisotropy_floor
        )));
    }
    if o.consensus_iterations == 0 {
        return Err(AnnotateError::InvalidOptions(
            "consensus_iterations must be at least 1".to_string(),
        ));
    }
    if o.reference_point_in_child_m.is_some() && !track.has_orientation() {
        return Err(AnnotateError::InvalidOptions(
            "reference_point_in_child_m needs a track with orientations".to_string(),
        ));
    }
    Ok(())
}

/// Parameters counted in the BIC: the model's, the noise scales and the outlier ratio.
fn parameter_count(kind: JointKind, with_rot: bool) -> usize {
    crate::model::n_params(kind, with_rot) + if with_rot { 2 } else { 1 } + 1
}

/// How far a sample's neighbours may lie apart, in σ of the track's difference noise per
/// component, for the link to count as still there.
const STILL_SIGMAS: f64 = 6.0;

/// Marks the samples where the link moves: its reference point's or its orientation's change
/// between the two neighbouring samples exceeds [`STILL_SIGMAS`] of the difference noise (√2·σ
/// per component). Model-free, so every candidate model sees the same samples as still.
fn mark_moving(samples: &mut [Sample], reference: &[Vector3<f64>], sigma0: Noise) {
    let n = samples.len();
    let limit_p = STILL_SIGMAS * std::f64::consts::SQRT_2 * sigma0.sigma_p;
    let limit_r = STILL_SIGMAS * std::f64::consts::SQRT_2 * sigma0.sigma_r;
    let moving: Vec<bool> = (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            let dp = (reference[b] - reference[a]).norm();
            let dr = match (samples[a].rot, samples[b].rot) {
                (Some(ra), Some(rb)) => ra.angle_to(&rb),
                _ => 0.0,
            };
            dp > limit_p || dr > limit_r
        })
        .collect();
    for (s, m) in samples.iter_mut().zip(moving) {
        s.moving = m;
    }
}

/// Why a candidate may not be chosen, if it may not.
fn gate(kind: JointKind, f: &Fitted, moving: bool, o: &FitOptions) -> Option<String> {
    let range = state_range(f);
    match kind {
        JointKind::Rigid => None,
        _ if !moving => Some(format!(
            "the track moves less than {:.1} mm and {:.2}°",
            o.min_travel_m * 1e3,
            o.min_rotation_rad.to_degrees()
        )),
        JointKind::Prismatic => (range < o.min_travel_m).then(|| {
            format!(
                "travel {:.1} mm is under {:.1} mm",
                range * 1e3,
                o.min_travel_m * 1e3
            )
        }),
        JointKind::Revolute => {
            let radius = radius_of(&f.model, &f.centroid);
            let min_rotation = if f.model.with_rot {
                o.min_rotation_rad
            } else {
                o.min_rotation_position_only_rad
            };
            if range < min_rotation {
                Some(format!(
                    "rotation {:.2}° is under {:.2}°",
                    range.to_degrees(),
                    min_rotation.to_degrees()
                ))
            } else if !f.model.with_rot && radius * range < o.min_travel_m {
                Some(format!(
                    "arc {:.1} mm is under {:.1} mm",
                    radius * range * 1e3,
                    o.min_travel_m * 1e3
                ))
            } else {
                None
            }
        }
    }
}

/// How many more of the track's samples (as a fraction) a rigid or prismatic candidate may
/// call outliers than a revolute one that turns clearly, before it is ruled out.
const EXPLAINED_TURN_OUTLIERS: f64 = 0.15;

/// Multiple of [`FitOptions::min_rotation_rad`] a revolute candidate's inliers must turn for
/// [`explained_turn_gate`].
const EXPLAINED_TURN_ROTATIONS: f64 = 10.0;

/// Rules out rigid and prismatic candidates on a full-pose track that turns where they
/// cannot: an eligible revolute candidate whose inliers turn by at least
/// [`EXPLAINED_TURN_ROTATIONS`] × the least rotation explains all but a share of the samples
/// that is [`EXPLAINED_TURN_OUTLIERS`] smaller. The outlier model would otherwise let a model
/// that cannot turn explain one stretch tightly and call the rest (a door's closed pose and
/// its opening, a third of the take) outliers, which BIC can prefer over a revolute fit whose
/// residuals are loose where one small marker sees the open door at a slant.
fn explained_turn_gate(
    candidates: &mut [CandidateFit],
    fits: &[Option<Fitted>],
    with_rot: bool,
    options: &FitOptions,
) {
    let revolute = JointKind::ALL
        .iter()
        .position(|k| *k == JointKind::Revolute)
        .and_then(|i| Some((&candidates[i], fits[i].as_ref()?)));
    let Some((turning, fit)) = revolute else {
        return;
    };
    let turn = state_range(fit);
    if !(with_rot
        && turning.eligible
        && turn >= EXPLAINED_TURN_ROTATIONS * options.min_rotation_rad)
    {
        return;
    }
    let turning_outliers = turning.outlier_fraction;
    for c in candidates.iter_mut() {
        if c.kind != JointKind::Revolute
            && c.eligible
            && c.outlier_fraction >= turning_outliers + EXPLAINED_TURN_OUTLIERS
        {
            c.eligible = false;
            c.rejected_because = Some(format!(
                "it calls {:.0} % of the samples outliers where a revolute joint turning {:.0}° \
                 explains all but {:.0} %",
                c.outlier_fraction * 100.0,
                turn.to_degrees(),
                turning_outliers * 100.0
            ));
        }
    }
}

fn radius_of(m: &Model, point: &Vector3<f64>) -> f64 {
    let w = point - m.anchor;
    (w - m.axis * w.dot(&m.axis)).norm()
}

fn state_range(f: &Fitted) -> f64 {
    let (lo, hi) = inlier_range(&f.states, &f.inliers);
    if hi >= lo { hi - lo } else { 0.0 }
}

/// `(min, max)` of the inlier states; `(∞, −∞)` where there is none.
pub(crate) fn inlier_range(states: &[f64], inliers: &[bool]) -> (f64, f64) {
    states
        .iter()
        .zip(inliers)
        .filter(|(_, i)| **i)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, (&q, _)| {
            (a.0.min(q), a.1.max(q))
        })
}

/// The travel a track shows: the 85th percentile of the reference point's distances from its
/// start (the median of the first five samples), robust to up to 15% outliers.
fn observed_travel(reference: &[Vector3<f64>]) -> f64 {
    let head = &reference[..reference.len().min(5)];
    let mut start = Vector3::zeros();
    for c in 0..3 {
        let mut v: Vec<f64> = head.iter().map(|p| p[c]).collect();
        start[c] = median(&mut v);
    }
    let mut d: Vec<f64> = reference.iter().map(|p| (p - start).norm()).collect();
    d.sort_by(f64::total_cmp);
    d[((d.len() * 85) / 100).min(d.len() - 1)]
}

/// The rotation a full-pose track shows: the 85th percentile of the angles from the first
/// sample's rotation (robust to up to 15% outliers).
fn observed_rotation(samples: &[Sample]) -> f64 {
    let Some(first) = samples.iter().find_map(|s| s.rot) else {
        return 0.0;
    };
    let mut angles: Vec<f64> = samples
        .iter()
        .filter_map(|s| s.rot.map(|r| r.angle_to(&first)))
        .collect();
    // Ignore the largest 15% (outliers); what is left is a lower bound of the range.
    angles.sort_by(f64::total_cmp);
    let k = (angles.len() * 85) / 100;
    angles[k.min(angles.len() - 1)]
}

fn outlier_fraction_of(inliers: &[bool]) -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let f = inliers.iter().filter(|v| !**v).count() as f64 / inliers.len().max(1) as f64;
    f
}

/// RMS over inliers of position (metres) or rotation (radians) residuals.
fn rms(f: &Fitted, samples: &[Sample], rotation: bool) -> f64 {
    let mut sum = 0.0;
    let mut count = 0usize;
    for ((s, &q), _) in samples
        .iter()
        .zip(&f.states)
        .zip(&f.inliers)
        .filter(|(_, i)| **i)
    {
        // In metres and radians, not as the fit weighs them.
        let raw = Sample { whiten: None, ..*s };
        let (ep, er) = f.model.errors(&raw, q);
        sum += if rotation { er } else { ep };
        count += 1;
    }
    #[allow(clippy::cast_precision_loss)]
    let v = (sum / count.max(1) as f64).sqrt();
    v
}

/// The element at half the length of the sorted values (the upper median); 0 for none.
pub(crate) fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Noise from second differences (white noise: `Var(x₋ − 2x + x₊) = 6σ²`), robust (MAD).
/// Smooth motion sampled densely barely contributes; filtered tracks read low.
fn difference_noise(samples: &[Sample], floor: Noise) -> Noise {
    let mut dp = Vec::with_capacity(samples.len() * 3);
    let mut dr = Vec::new();
    for w in samples.windows(3) {
        let d = w[0].pos - 2.0 * w[1].pos + w[2].pos;
        dp.extend(d.iter().map(|v| v.abs()));
        if let (Some(a), Some(b), Some(c)) = (w[0].rot, w[1].rot, w[2].rot) {
            let d = (c * b.inverse()).scaled_axis() - (b * a.inverse()).scaled_axis();
            dr.extend(d.iter().map(|v| v.abs()));
        }
    }
    let scale = 1.4826 / 6.0_f64.sqrt();
    Noise {
        sigma_p: (median(&mut dp) * scale).max(floor.sigma_p),
        sigma_r: (median(&mut dr) * scale).max(floor.sigma_r),
    }
}

/// ln of the outlier density: uniform over the positions' bounding box grown by 5 cm on each
/// side, and (full poses) uniform over rotations (volume 8π²).
fn outlier_log_density(samples: &[Sample], with_rot: bool) -> f64 {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for s in samples {
        lo = lo.inf(&s.pos);
        hi = hi.sup(&s.pos);
    }
    let volume: f64 = (hi - lo).iter().map(|e| e + 0.1).product();
    let rot = if with_rot { (8.0 * PI * PI).ln() } else { 0.0 };
    -volume.ln() - rot
}

/// How the per-sample state's one degree of freedom splits between the position and the
/// rotation residuals: `(c_p, c_r)`, the effective residual dimensions per sample.
fn dof_split(m: &Model, noise: Noise, centroid: &Vector3<f64>) -> (f64, f64) {
    match m.kind {
        JointKind::Rigid => (3.0, 3.0),
        JointKind::Prismatic => (2.0, 3.0),
        JointKind::Revolute => {
            if !m.with_rot {
                return (2.0, 3.0);
            }
            let _ = centroid;
            let wp = radius_of(m, &m.p0).powi(2) / noise.sigma_p.powi(2);
            let wr = 1.0 / noise.sigma_r.powi(2);
            let share = wp / (wp + wr);
            (3.0 - share, 2.0 + share)
        }
    }
}

/// `|∂r/∂q|²` of the scaled residual: how many σ one unit of state moves a sample.
fn state_information(m: &Model, noise: Noise) -> f64 {
    match m.kind {
        JointKind::Rigid => 0.0,
        JointKind::Prismatic => 1.0 / noise.sigma_p.powi(2),
        JointKind::Revolute => {
            let rot = if m.with_rot {
                1.0 / noise.sigma_r.powi(2)
            } else {
                0.0
            };
            radius_of(m, &m.p0).powi(2) / noise.sigma_p.powi(2) + rot
        }
    }
}

/// Per-sample inlier log density, given the squared errors and the observed state range.
///
/// Rigid: the Gaussian of the residual. Prismatic and revolute: the state is marginalised
/// over a prior of width `W`, which leaves the Gaussian across the path times
/// `√(2π) / (W·|∂r/∂q|)`: for a moving sample, uniform over the observed range `L`; for a
/// still one, the state of its neighbours, within the [`STILL_SIGMAS`] that make it still (a
/// rest holds one state, not a fresh draw from the whole range per sample).
struct Density {
    with_rot: bool,
    noise: Noise,
    /// `[still, moving]`.
    constant: [f64; 2],
}

impl Density {
    fn new(m: &Model, noise: Noise, state_range: f64) -> Self {
        let ln2pi = (2.0 * PI).ln();
        let comps = if m.with_rot { 6.0 } else { 3.0 };
        let mut gaussian = -0.5 * comps * ln2pi - 3.0 * noise.sigma_p.ln();
        if m.with_rot {
            gaussian -= 3.0 * noise.sigma_r.ln();
        }
        let constant = [false, true].map(|moving| {
            if !m.has_state() {
                return gaussian;
            }
            let width = if moving {
                state_range * state_information(m, noise).sqrt()
            } else {
                STILL_SIGMAS * std::f64::consts::SQRT_2
            };
            gaussian + 0.5 * ln2pi - width.max((2.0 * PI).sqrt()).ln()
        });
        Self {
            with_rot: m.with_rot,
            noise,
            constant,
        }
    }

    fn ln(&self, s: &Sample, ep: f64, er: f64) -> f64 {
        let mut chi2 = ep / self.noise.sigma_p.powi(2);
        if self.with_rot {
            chi2 += er / self.noise.sigma_r.powi(2);
        }
        self.constant[usize::from(s.moving)] - 0.5 * chi2
    }
}

/// `ln((1−γ)·e^a + γ·e^b)` and the inlier posterior.
fn mixture(ln_inlier: f64, ln_outlier: f64, gamma: f64) -> (f64, f64) {
    let a = (1.0 - gamma).ln() + ln_inlier;
    let b = gamma.ln() + ln_outlier;
    let top = a.max(b);
    let ln_p = top + ((a - top).exp() + (b - top).exp()).ln();
    (ln_p, (a - ln_p).exp())
}

/// States of every sample by projection; revolute states unwrapped along time.
fn project_all(m: &Model, ctx: &Context<'_>, noise: Noise, states: &mut Vec<f64>) {
    states.clear();
    states.extend(
        ctx.samples
            .iter()
            .map(|s| m.project(s, noise.sigma_p, noise.sigma_r)),
    );
    if m.kind == JointKind::Revolute {
        for i in 1..states.len() {
            states[i] = states[i - 1] + wrap_angle(states[i] - states[i - 1]);
        }
    }
}

/// Unwraps revolute states along time: each inlier within π of the previous inlier, each
/// outlier within π of the last inlier before it (outliers never carry the unwrapping).
pub(crate) fn unwrap_by_inliers(states: &mut [f64], inliers: &[bool]) {
    let mut last: Option<f64> = None;
    for (q, &inlier) in states.iter_mut().zip(inliers) {
        if let Some(prev) = last {
            *q = prev + wrap_angle(*q - prev);
        }
        if inlier {
            last = Some(*q);
        }
    }
}

/// Re-projects the outliers' states, unwrapped next to the previous sample's state.
pub(crate) fn project_outliers(
    m: &Model,
    samples: &[Sample],
    noise: Noise,
    states: &mut [f64],
    inliers: &[bool],
) {
    for i in 0..states.len() {
        if inliers[i] {
            continue;
        }
        let q = m.project(&samples[i], noise.sigma_p, noise.sigma_r);
        states[i] = if m.kind == JointKind::Revolute && i > 0 {
            states[i - 1] + wrap_angle(q - states[i - 1])
        } else {
            q
        };
    }
}

fn percentile_range(values: &mut [f64]) -> f64 {
    if values.len() < 2 {
        return 0.0;
    }
    let n = values.len();
    let lo_k = n / 20;
    let hi_k = n - 1 - n / 20;
    let (_, lo, _) = values.select_nth_unstable_by(lo_k, f64::total_cmp);
    let lo = *lo;
    let (_, hi, _) = values.select_nth_unstable_by(hi_k, f64::total_cmp);
    (*hi - lo) * 1.1
}

/// One random minimal-set hypothesis, or `None` for a degenerate draw.
fn hypothesis(kind: JointKind, ctx: &Context<'_>, rng: &mut ChaCha8Rng) -> Option<Model> {
    let s = ctx.samples;
    let n = s.len();
    let rot = |i: usize| s[i].rot.unwrap_or_else(UnitQuaternion::identity);
    let min_sep = 3.0 * ctx.sigma0.sigma_p;
    match kind {
        JointKind::Rigid => {
            let i = rng.random_range(0..n);
            Model::new(kind, ctx.with_rot, Vector3::z(), s[i].pos, s[i].pos, rot(i))
        }
        JointKind::Prismatic => {
            let (i, j) = (rng.random_range(0..n), rng.random_range(0..n));
            let d = s[j].pos - s[i].pos;
            if d.norm() < min_sep {
                return None;
            }
            Model::new(kind, ctx.with_rot, d, s[i].pos, s[i].pos, rot(i))
        }
        JointKind::Revolute if !ctx.with_rot => {
            let (i, j, k) = (
                rng.random_range(0..n),
                rng.random_range(0..n),
                rng.random_range(0..n),
            );
            let (a, b, c) = (s[i].pos, s[j].pos, s[k].pos);
            let (u, v) = (b - a, c - a);
            if u.norm() < min_sep || v.norm() < min_sep || (c - b).norm() < min_sep {
                return None;
            }
            let w = u.cross(&v);
            let w2 = w.norm_squared();
            if w2 < 1e-6 * u.norm_squared() * v.norm_squared() {
                return None;
            }
            let center =
                a + (v.cross(&w) * u.norm_squared() + w.cross(&u) * v.norm_squared()) / (2.0 * w2);
            if (center - a).norm() > 20.0 {
                return None;
            }
            Model::new(kind, false, w, center, a, UnitQuaternion::identity())
        }
        JointKind::Revolute => {
            let (i, j) = (rng.random_range(0..n), rng.random_range(0..n));
            let rel = rot(j) * rot(i).inverse();
            let (axis, angle) = rel.axis_angle()?;
            let min_angle = (0.5 * ctx.options.min_rotation_rad).max(5.0 * ctx.sigma0.sigma_r);
            if angle < min_angle {
                return None;
            }
            // (I − R)·a = p_j − R·p_i, solved in the plane across the axis.
            let m: Matrix3<f64> = Matrix3::identity() - rel.to_rotation_matrix().into_inner();
            let rhs = s[j].pos - rel * s[i].pos;
            let anchor = m.svd(true, true).solve(&rhs, 1e-9).ok()?;
            Model::new(kind, true, axis.into_inner(), anchor, s[i].pos, rot(i))
        }
    }
}

/// MLESAC score of a hypothesis on a subsample: the mixture log-likelihood with the outlier
/// ratio re-estimated by EM (higher is better).
fn score(m: &Model, ctx: &Context<'_>, subsample: &[usize], scratch: &mut Vec<f64>) -> f64 {
    let noise = Noise {
        sigma_p: (2.0 * ctx.sigma0.sigma_p).max(ctx.options.consensus_sigma_position_m),
        sigma_r: (2.0 * ctx.sigma0.sigma_r).max(ctx.options.consensus_sigma_rotation_rad),
    };
    scratch.clear();
    scratch.extend(
        subsample
            .iter()
            .map(|&i| m.project(&ctx.samples[i], noise.sigma_p, noise.sigma_r)),
    );
    let mut errors = Vec::with_capacity(subsample.len());
    for (&i, &q) in subsample.iter().zip(scratch.iter()) {
        errors.push(m.errors(&ctx.samples[i], q));
    }
    let range = percentile_range(scratch);
    let density = Density::new(m, noise, range);
    let ln_in: Vec<f64> = subsample
        .iter()
        .zip(&errors)
        .map(|(&i, &(ep, er))| density.ln(&ctx.samples[i], ep, er))
        .collect();
    let mut gamma = 0.5_f64;
    let max_gamma = ctx.options.max_outlier_fraction.max(1e-6);
    let mut total = 0.0;
    for _ in 0..4 {
        total = 0.0;
        let mut w_sum = 0.0;
        for &l in &ln_in {
            let (ln_p, w) = mixture(l, ctx.ln_outlier, gamma);
            total += ln_p;
            w_sum += w;
        }
        #[allow(clippy::cast_precision_loss)]
        let g = 1.0 - w_sum / ln_in.len() as f64;
        gamma = g.clamp(1e-6, max_gamma);
    }
    total
}

/// Median of a chi distribution with `k` degrees of freedom (Wilson–Hilferty).
fn chi_median(k: f64) -> f64 {
    (k * (1.0 - 2.0 / (9.0 * k)).powi(3)).sqrt()
}

fn inlier_centroid(ctx: &Context<'_>, inliers: &[bool]) -> Vector3<f64> {
    let mut sum = Vector3::zeros();
    let mut count = 0.0;
    for (p, _) in ctx.reference.iter().zip(inliers).filter(|(_, i)| **i) {
        sum += p;
        count += 1.0;
    }
    if count > 0.0 { sum / count } else { sum }
}

fn fit_candidate(kind: JointKind, ctx: &Context<'_>, rng: &mut ChaCha8Rng) -> Option<Fitted> {
    let n = ctx.samples.len();
    let stride = n.div_ceil(300);
    let subsample: Vec<usize> = (0..n).step_by(stride).collect();
    let mut scratch = Vec::new();
    let mut best: Option<(f64, Model)> = None;
    for _ in 0..ctx.options.consensus_iterations {
        let Some(m) = hypothesis(kind, ctx, rng) else {
            continue;
        };
        let sc = score(&m, ctx, &subsample, &mut scratch);
        if sc.is_finite() && best.as_ref().is_none_or(|(b, _)| sc > *b) {
            best = Some((sc, m));
        }
    }
    let mut model = best?.1;
    let all = vec![true; n];
    let mut centroid = inlier_centroid(ctx, &all);
    model.slide_anchor_to(&centroid);

    // Robust start for the noise scales: the hypothesis' median error.
    let mut states = Vec::with_capacity(n);
    project_all(&model, ctx, ctx.sigma0, &mut states);
    let (cp, cr) = dof_split(&model, ctx.sigma0, &centroid);
    let errors: Vec<(f64, f64)> = ctx
        .samples
        .iter()
        .zip(&states)
        .map(|(s, &q)| model.errors(s, q))
        .collect();
    let mut ep: Vec<f64> = errors.iter().map(|e| e.0.sqrt()).collect();
    let mut er: Vec<f64> = errors.iter().map(|e| e.1.sqrt()).collect();
    let mut noise = Noise {
        sigma_p: (median(&mut ep) / chi_median(cp)).max(ctx.min_sigma.sigma_p),
        sigma_r: (median(&mut er) / chi_median(cr)).max(ctx.min_sigma.sigma_r),
    };
    let max_gamma = ctx.options.max_outlier_fraction.max(1e-9);
    let mut gamma = 0.1_f64.min(max_gamma).max(1e-9);
    let min_inliers = model.n_params() + 3;
    // EM on at most ~600 samples (every k-th), then one E-step and the final refinement on
    // all of them.
    let em_stride = n.div_ceil(600);
    let active: Vec<bool> = (0..n).map(|i| i % em_stride == 0).collect();
    let mut inliers = active.clone();
    let mut weights = vec![0.0; n];
    for iteration in 0..15 {
        let mut new_inliers = e_step(
            &model,
            ctx,
            &states,
            &inliers,
            &active,
            noise,
            gamma,
            &mut weights,
        );
        if new_inliers.iter().filter(|v| **v).count() < min_inliers {
            // A model that explains almost nothing (rigid on a moving track): fit it to
            // everything, so that it still has a likelihood to compare.
            new_inliers.clone_from(&active);
            weights
                .iter_mut()
                .zip(&active)
                .for_each(|(w, a)| *w = f64::from(u8::from(*a)));
        }
        // M-step: noise scales and outlier ratio, then the model.
        let (new_noise, new_gamma) = m_step(
            &model, ctx, &states, &active, &weights, noise, &centroid, max_gamma,
        );
        let stable = iteration > 0
            && new_inliers == inliers
            && (new_noise.sigma_p / noise.sigma_p - 1.0).abs() < 1e-2
            && (new_noise.sigma_r / noise.sigma_r - 1.0).abs() < 1e-2;
        inliers = new_inliers;
        noise = new_noise;
        gamma = new_gamma;
        centroid = inlier_centroid(ctx, &inliers);
        if stable {
            break;
        }
        lm::refine(
            &mut model,
            &mut states,
            ctx.samples,
            &inliers,
            noise,
            &centroid,
            2,
        );
        project_outliers(&model, ctx.samples, noise, &mut states, &inliers);
    }
    let everything = vec![true; n];
    if em_stride > 1 {
        project_outliers(
            &model,
            ctx.samples,
            noise,
            &mut states,
            &active.iter().map(|a| !a).collect::<Vec<_>>(),
        );
        inliers = e_step(
            &model,
            ctx,
            &states,
            &inliers,
            &everything,
            noise,
            gamma,
            &mut weights,
        );
        if inliers.iter().filter(|v| **v).count() < min_inliers {
            inliers.clone_from(&everything);
        }
        centroid = inlier_centroid(ctx, &inliers);
    }
    let refined = lm::refine(
        &mut model,
        &mut states,
        ctx.samples,
        &inliers,
        noise,
        &centroid,
        12,
    );
    project_outliers(&model, ctx.samples, noise, &mut states, &inliers);
    if model.kind == JointKind::Revolute {
        unwrap_by_inliers(&mut states, &inliers);
    }
    let (lo, hi) = inlier_range(&states, &inliers);
    let density = Density::new(&model, noise, if hi > lo { hi - lo } else { 0.0 });
    let log_likelihood = (0..n)
        .map(|i| {
            let (ep, er) = model.errors(&ctx.samples[i], states[i]);
            mixture(density.ln(&ctx.samples[i], ep, er), ctx.ln_outlier, gamma).0
        })
        .sum();
    Some(Fitted {
        model,
        states,
        inliers,
        noise,
        log_likelihood,
        refined,
        centroid,
    })
}

/// Distance from point `p` to the line through `a` along unit `d`.
pub(crate) fn point_line_distance(p: &Point3<f64>, a: &Point3<f64>, d: &Vector3<f64>) -> f64 {
    let v = p - a;
    (v - d * v.dot(d)).norm()
}

/// The point of the model's axis line nearest `centroid`.
fn anchor_of(
    m: &Model,
    centroid: &Vector3<f64>,
    reference_in_child: &Vector3<f64>,
) -> Vector3<f64> {
    let base = match m.kind {
        JointKind::Prismatic => m.p0 + m.r0 * reference_in_child,
        _ => m.anchor,
    };
    base + m.axis * (centroid - base).dot(&m.axis)
}

/// Axis and anchor 1σ (radians, metres) from the parameter covariance.
fn axis_uncertainty(
    m: &Model,
    covariance: &DMatrix<f64>,
    centroid: &Vector3<f64>,
    reference_in_child: &Vector3<f64>,
) -> (f64, f64) {
    let p = m.n_params();
    let h = 1e-7;
    let mut j_axis = DMatrix::zeros(3, p);
    let mut j_anchor = DMatrix::zeros(3, p);
    let mut delta = vec![0.0; p];
    for k in 0..p {
        delta[k] = h;
        let plus = m.perturb(&delta);
        delta[k] = -h;
        let minus = m.perturb(&delta);
        delta[k] = 0.0;
        let da = (plus.axis - minus.axis) / (2.0 * h);
        let dx = (anchor_of(&plus, centroid, reference_in_child)
            - anchor_of(&minus, centroid, reference_in_child))
            / (2.0 * h);
        // Only the anchor's motion across the axis moves the axis line.
        let dx = dx - m.axis * dx.dot(&m.axis);
        for c in 0..3 {
            j_axis[(c, k)] = da[c];
            j_anchor[(c, k)] = dx[c];
        }
    }
    let axis_cov = &j_axis * covariance * j_axis.transpose();
    let anchor_cov = &j_anchor * covariance * j_anchor.transpose();
    (
        axis_cov.trace().max(0.0).sqrt(),
        anchor_cov.trace().max(0.0).sqrt(),
    )
}

/// Where the runs of [`jackknife_in_runs`] start and end in `ordered`: `blocks` runs that each
/// hold an equal share of the moving samples ([`Sample::moving`]), the still ones going with
/// the run they lie in. What pins an axis is the motion; runs of equal sample counts put all
/// of a door opened once in a long take into one run, whose refit without it has nothing left
/// to turn and scatters by tens of degrees. With fewer moving samples than four per run, runs
/// of equal counts.
fn run_bounds(ordered: &[usize], samples: &[Sample], blocks: usize) -> Vec<(usize, usize)> {
    let moving = ordered.iter().filter(|&&i| samples[i].moving).count();
    if moving < 4 * blocks {
        return (0..blocks)
            .map(|b| (ordered.len() * b / blocks, ordered.len() * (b + 1) / blocks))
            .collect();
    }
    let mut bounds = vec![0];
    let mut seen = 0;
    for (k, &i) in ordered.iter().enumerate() {
        if samples[i].moving {
            // The run this moving sample opens.
            if seen > 0 && seen * blocks / moving > (seen - 1) * blocks / moving {
                bounds.push(k);
            }
            seen += 1;
        }
    }
    bounds.push(ordered.len());
    bounds.windows(2).map(|w| (w[0], w[1])).collect()
}

/// Runs (of time, then of state) the delete-one jackknife of [`jackknife_uncertainty`] leaves
/// out in turn. The tracking's errors are correlated over long stretches of a take, which
/// shorter runs do not see: on the 55 takes of `scripts/bench-annotate-accuracy.sh`, the
/// median anchor error over its 1σ is 0.70 with 3 runs, 0.94 with 4 and 1.30 with 8 (0.67 to
/// 0.83 for an honest 1σ, by how the error splits across the axis), and the true axis line
/// lies within 2σ of the anchor for 77.6, 72.4 and 69.0 % of the joints.
const JACKKNIFE_BLOCKS: usize = 3;

/// Delete-a-block jackknife of the axis direction and the axis line (radians, metres): the
/// inliers are cut into [`JACKKNIFE_BLOCKS`] runs, the model is refined without each run in
/// turn (from the full fit, states kept), and the spread of the refits about the full fit,
/// `sqrt((B − 1)/B · Σ d²)`, is the uncertainty. The runs are taken twice, in time (errors
/// that stay put for a while: one marker's bias while it is the one seen, a stretch of poor
/// views) and along the state (errors that follow the pose: a marker's bias that grows as it
/// turns away from the cameras), and the larger spread of each figure is kept. A refit that
/// cannot move (too few samples left) adds nothing.
fn jackknife_uncertainty(fit: &Fitted, ctx: &Context<'_>) -> (f64, f64) {
    let in_time: Vec<usize> = (0..fit.inliers.len()).filter(|&i| fit.inliers[i]).collect();
    let mut along_state = in_time.clone();
    along_state.sort_by(|&a, &b| fit.states[a].total_cmp(&fit.states[b]));
    let (time_axis, time_anchor) = jackknife_in_runs(fit, ctx, &in_time);
    let (state_axis, state_anchor) = jackknife_in_runs(fit, ctx, &along_state);
    (time_axis.max(state_axis), time_anchor.max(state_anchor))
}

/// The jackknife of [`jackknife_uncertainty`] with the inliers cut into runs in the order of
/// `ordered`.
fn jackknife_in_runs(fit: &Fitted, ctx: &Context<'_>, ordered: &[usize]) -> (f64, f64) {
    let blocks = JACKKNIFE_BLOCKS;
    if ordered.len() < 4 * blocks {
        return (0.0, 0.0);
    }
    let runs = run_bounds(ordered, ctx.samples, blocks);
    let full_anchor = Point3::from(anchor_of(
        &fit.model,
        &fit.centroid,
        &ctx.reference_in_child,
    ));
    let axis = fit.model.axis;
    let mut spread = AxisSpread::default();
    for (lo, hi) in runs {
        let mut inliers = fit.inliers.clone();
        for &i in &ordered[lo..hi] {
            inliers[i] = false;
        }
        let mut model = fit.model;
        let mut states = fit.states.clone();
        let _ = lm::refine(
            &mut model,
            &mut states,
            ctx.samples,
            &inliers,
            fit.noise,
            &fit.centroid,
            6,
        );
        let anchor = anchor_of(&model, &fit.centroid, &ctx.reference_in_child);
        spread.add(&axis, &full_anchor, &model.axis, &Point3::from(anchor));
    }
    spread.over(blocks)
}

/// The spread of a delete-one jackknife's refitted axis lines about the full fit's: per
/// refit, the angle between the axes (sign ignored, radians) and the distance of its anchor
/// from the full fit's axis line (metres); each figure `sqrt((n − 1)/n · Σ d²)` over `n`
/// deletions.
#[derive(Debug, Default)]
pub(crate) struct AxisSpread {
    sum_axis: f64,
    sum_anchor: f64,
    refits: usize,
}

impl AxisSpread {
    /// Adds one refit's deviation from the full fit's line (`axis` through `anchor`); one
    /// that is not finite adds nothing.
    pub fn add(
        &mut self,
        axis: &Vector3<f64>,
        anchor: &Point3<f64>,
        refit_axis: &Vector3<f64>,
        refit_anchor: &Point3<f64>,
    ) {
        let angle = pokenet_geom::safe_acos(refit_axis.dot(axis).abs());
        let off_line = point_line_distance(refit_anchor, anchor, axis);
        if angle.is_finite() && off_line.is_finite() {
            self.sum_axis += angle * angle;
            self.sum_anchor += off_line * off_line;
            self.refits += 1;
        }
    }

    /// Refits added.
    pub fn refits(&self) -> usize {
        self.refits
    }

    /// The spread of the axis (radians) and the anchor (metres) over `n` deletions.
    pub fn over(&self, n: usize) -> (f64, f64) {
        #[allow(clippy::cast_precision_loss)]
        let k = (n as f64 - 1.0) / n as f64;
        ((k * self.sum_axis).sqrt(), (k * self.sum_anchor).sqrt())
    }
}

fn finish(
    kind: JointKind,
    mut fit: Fitted,
    ctx: &Context<'_>,
    track: &PoseTrack,
    candidates: Vec<CandidateFit>,
    bic_margin: Option<f64>,
) -> JointFit {
    let n = fit.states.len();
    let residual_rms_mm = rms(&fit, ctx.samples, false) * 1e3;
    let residual_rms_deg = ctx
        .with_rot
        .then(|| rms(&fit, ctx.samples, true).to_degrees());
    let outlier_fraction = outlier_fraction_of(&fit.inliers);
    let sigma_position_mm = fit.noise.sigma_p * 1e3;
    let sigma_rotation_deg = ctx.with_rot.then(|| fit.noise.sigma_r.to_degrees());
    if kind == JointKind::Rigid {
        return JointFit {
            kind,
            axis: None,
            states: vec![0.0; n],
            zero_sample: fit.inliers.iter().position(|v| *v).unwrap_or(0),
            observed_range: [0.0, 0.0],
            state_sigma: 0.0,
            residual_rms_mm,
            residual_rms_deg,
            sigma_position_mm,
            sigma_rotation_deg,
            outlier_fraction,
            inliers: fit.inliers,
            candidates,
            bic_margin,
            operations: Vec::new(),
        };
    }
    // Honest scale: the reduced chi-square, inflated for residuals correlated in time.
    let refined = &fit.refined;
    let chi2 = if refined.dof > 0.0 {
        refined.cost / refined.dof
    } else {
        1.0
    };
    let rho = refined.autocorrelation.clamp(0.0, 0.95);
    let scale = chi2 * (1.0 + rho) / (1.0 - rho);
    let covariance = refined
        .schur
        .clone()
        .pseudo_inverse(1e-12)
        .unwrap_or_else(|_| {
            DMatrix::from_element(fit.model.n_params(), fit.model.n_params(), f64::INFINITY)
        })
        * scale;
    let (axis_sigma_rad, anchor_sigma_m) = axis_uncertainty(
        &fit.model,
        &covariance,
        &fit.centroid,
        &ctx.reference_in_child,
    );
    // Errors that stay put for a while (one marker's bias while it is the one seen, a stretch
    // of poor views) are not in the residuals' white-noise model; the spread of refits that
    // each leave one stretch of time out measures them.
    let (jack_axis_rad, jack_anchor_m) = jackknife_uncertainty(&fit, ctx);
    let axis_sigma_rad = axis_sigma_rad.max(jack_axis_rad);
    let anchor_sigma_m = anchor_sigma_m.max(jack_anchor_m);
    let state_sigma = (scale / state_information(&fit.model, fit.noise)).sqrt();

    let threshold = onset_threshold(kind, state_sigma, &ctx.options.onset);
    // Per sample, its state σ over the typical inlier's (a far, small marker alone in view
    // scatters by degrees): onsets need a move beyond the threshold times it.
    let scales: Vec<f64> = state_sigmas(track, &fit.model, ctx.samples)
        .map(|sigmas| relative_scales(&sigmas, &fit.inliers))
        .unwrap_or_default();
    let (zero_sample, mut operations) = zero_and_operations(
        &mut fit.states,
        &fit.inliers,
        &scales,
        track.timestamps_ns(),
        threshold,
        &ctx.options.onset,
        well_measured_zero(track, kind, &fit.inliers),
    );
    let mut axis = fit.model.axis;
    if !first_operation_positive(&fit.states, &fit.inliers, &operations) {
        axis = -axis;
        reverse_states(&mut fit.states, &mut operations);
    }
    let (lo, hi) = inlier_range(&fit.states, &fit.inliers);
    let anchor = anchor_of(&fit.model, &fit.centroid, &ctx.reference_in_child);
    JointFit {
        kind,
        axis: Some(JointAxis {
            direction: Unit::new_normalize(axis),
            anchor_m: Point3::from(anchor),
            axis_sigma_deg: axis_sigma_rad.to_degrees(),
            anchor_sigma_mm: anchor_sigma_m * 1e3,
        }),
        states: fit.states,
        zero_sample,
        observed_range: [lo, hi],
        state_sigma,
        residual_rms_mm,
        residual_rms_deg,
        sigma_position_mm,
        sigma_rotation_deg,
        outlier_fraction,
        inliers: fit.inliers,
        candidates,
        bic_margin,
        operations,
    }
}

/// Per sample, the 1σ of its state from the track's pose sigmas: a revolute joint's from the
/// rotation and from the position's turn about the axis at its radius, combined; a prismatic
/// joint's from the position. `None` without pose sigmas.
fn state_sigmas(track: &PoseTrack, model: &Model, samples: &[Sample]) -> Option<Vec<f64>> {
    let sigmas = track.pose_sigmas()?;
    Some(
        sigmas
            .iter()
            .zip(samples)
            .map(|(sigma, sample)| match model.kind {
                JointKind::Revolute => {
                    let v = sample.pos - model.anchor;
                    let radius = (v - model.axis * v.dot(&model.axis)).norm();
                    let mut information = (radius / sigma.translation_m.max(1e-12)).powi(2);
                    if sample.rot.is_some() {
                        information += sigma.rotation_rad.max(1e-12).powi(-2);
                    }
                    information.max(1e-300).sqrt().recip()
                }
                _ => sigma.translation_m,
            })
            .collect(),
    )
}

/// How far a state must move from its rest for an onset: [`OnsetOptions::sigmas`] times the
/// typical state 1σ, at least the kind's floor.
pub(crate) fn onset_threshold(kind: JointKind, state_sigma: f64, onset: &OnsetOptions) -> f64 {
    let floor = match kind {
        JointKind::Prismatic => onset.min_threshold_m,
        _ => onset.min_threshold_rad,
    };
    (onset.sigmas * state_sigma).max(floor)
}

/// Per sample, its state σ over the typical (median) inlier's, at least 1; all 1 where the
/// median is zero.
pub(crate) fn relative_scales(sigmas: &[f64], inliers: &[bool]) -> Vec<f64> {
    let mut typical: Vec<f64> = (0..sigmas.len())
        .filter(|&i| inliers[i])
        .map(|i| sigmas[i])
        .collect();
    let median = median(&mut typical);
    sigmas
        .iter()
        .map(|s| {
            if median > 0.0 {
                (s / median).max(1.0)
            } else {
                1.0
            }
        })
        .collect()
}

/// Zeroes `states` as the conventions say and finds the operations: zero first at the first
/// inlier; where the joint rests at the start, at the mean state of that rest (the first
/// sample's state with less noise), else at `well_measured` (the first inlier measured at
/// least as well as the median one) where given. Returns the zero sample and the operations
/// (`scales`, `timestamps_ns`, `threshold` and `onset` as [`onset::detect`] takes them).
pub(crate) fn zero_and_operations(
    states: &mut [f64],
    inliers: &[bool],
    scales: &[f64],
    timestamps_ns: Option<&[i64]>,
    threshold: f64,
    onset: &OnsetOptions,
    well_measured: Option<usize>,
) -> (usize, Vec<Operation>) {
    let first = inliers.iter().position(|v| *v).unwrap_or(0);
    let zero = states.get(first).copied().unwrap_or(0.0);
    for q in states.iter_mut() {
        *q -= zero;
    }
    let detect =
        |states: &[f64]| onset::detect(states, inliers, scales, timestamps_ns, threshold, onset);
    let mut operations = detect(states);
    let rest: Vec<f64> = operations
        .first()
        .map(|op| {
            (first..op.onset_sample)
                .filter(|&i| {
                    let scale = scales.get(i).copied().unwrap_or(1.0);
                    inliers[i]
                        && scale <= onset::REST_MAX_SCALE
                        && states[i].abs() <= threshold * scale.max(1.0)
                })
                .map(|i| states[i])
                .collect()
        })
        .unwrap_or_default();
    let mut zero_sample = first;
    let shift = if rest.len() > 1 {
        #[allow(clippy::cast_precision_loss)]
        Some(rest.iter().sum::<f64>() / rest.len() as f64)
    } else {
        well_measured.filter(|&z| z != first).map(|z| {
            zero_sample = z;
            states[z]
        })
    };
    if let Some(shift) = shift {
        for q in states.iter_mut() {
            *q -= shift;
        }
        if rest.len() > 1 {
            operations = detect(states);
        } else {
            // Found from the first sample's state, which the detector takes as the first rest;
            // only their states move.
            for op in &mut operations {
                op.from_state -= shift;
                op.to_state -= shift;
            }
        }
    }
    (zero_sample, operations)
}

/// Whether the first operation moves the states positive (without operations: whether the
/// inlier state furthest from zero is positive), as the axis sign convention wants.
pub(crate) fn first_operation_positive(
    states: &[f64],
    inliers: &[bool],
    operations: &[Operation],
) -> bool {
    let direction = operations.first().map_or_else(
        || {
            states
                .iter()
                .zip(inliers)
                .filter(|(_, i)| **i)
                .map(|(q, _)| *q)
                .max_by(|a, b| a.abs().total_cmp(&b.abs()))
                .unwrap_or(0.0)
        },
        |op| states[op.onset_sample] - op.from_state,
    );
    direction >= 0.0
}

/// The states and the operations' rest states negated, for an axis turned round.
pub(crate) fn reverse_states(states: &mut [f64], operations: &mut [Operation]) {
    for q in states.iter_mut() {
        *q = -*q;
    }
    for op in operations {
        op.from_state = -op.from_state;
        op.to_state = -op.to_state;
    }
}

/// The first inlier whose state is measured at least as well as the median inlier's, by the
/// track's pose sigmas: rotation for a revolute joint, translation for a prismatic one. `None`
/// where the track has none or no inlier.
fn well_measured_zero(track: &PoseTrack, kind: JointKind, inliers: &[bool]) -> Option<usize> {
    let sigmas = track.pose_sigmas()?;
    let of = |i: usize| match kind {
        JointKind::Prismatic => sigmas[i].translation_m,
        _ => sigmas[i].rotation_rad,
    };
    let mut values: Vec<f64> = (0..inliers.len()).filter(|&i| inliers[i]).map(of).collect();
    if values.is_empty() {
        return None;
    }
    let median = median(&mut values);
    (0..inliers.len()).find(|&i| inliers[i] && of(i) <= median)
}

/// E-step over the `active` samples: inlier posteriors into `weights`, and the inlier flags
/// (`w > ½`; inactive samples are not inliers).
#[allow(clippy::too_many_arguments)]
fn e_step(
    model: &Model,
    ctx: &Context<'_>,
    states: &[f64],
    inliers: &[bool],
    active: &[bool],
    noise: Noise,
    gamma: f64,
    weights: &mut [f64],
) -> Vec<bool> {
    let (lo, hi) = inlier_range(states, inliers);
    let density = Density::new(model, noise, if hi > lo { hi - lo } else { 0.0 });
    let mut flags = vec![false; states.len()];
    for i in 0..states.len() {
        if !active[i] {
            weights[i] = 0.0;
            continue;
        }
        let (ep, er) = model.errors(&ctx.samples[i], states[i]);
        let (_, w) = mixture(density.ln(&ctx.samples[i], ep, er), ctx.ln_outlier, gamma);
        weights[i] = w;
        flags[i] = w > 0.5;
    }
    flags
}

/// M-step for the noise scales and the outlier ratio over the `active` samples.
#[allow(clippy::too_many_arguments)]
fn m_step(
    model: &Model,
    ctx: &Context<'_>,
    states: &[f64],
    active: &[bool],
    weights: &[f64],
    noise: Noise,
    centroid: &Vector3<f64>,
    max_gamma: f64,
) -> (Noise, f64) {
    let (cp, cr) = dof_split(model, noise, centroid);
    let (mut sp, mut sr, mut ws, mut count) = (0.0, 0.0, 0.0, 0.0);
    let mut abs_p = Vec::with_capacity(states.len());
    let mut abs_r = Vec::with_capacity(states.len());
    for i in 0..states.len() {
        if !active[i] {
            continue;
        }
        let (ep, er) = model.errors(&ctx.samples[i], states[i]);
        sp += weights[i] * ep;
        sr += weights[i] * er;
        ws += weights[i];
        count += 1.0;
        abs_p.push(ep.sqrt());
        abs_r.push(er.sqrt());
    }
    // Never below the robust (median) scale: real residuals are heavier-tailed than a
    // Gaussian, and a mixture would otherwise shrink σ and call half the track outliers.
    let robust_p = median(&mut abs_p) / chi_median(cp);
    let robust_r = median(&mut abs_r) / chi_median(cr);
    let new_noise = Noise {
        sigma_p: (sp / (cp * ws))
            .sqrt()
            .max(robust_p)
            .max(ctx.min_sigma.sigma_p),
        sigma_r: if ctx.with_rot {
            (sr / (cr * ws))
                .sqrt()
                .max(robust_r)
                .max(ctx.min_sigma.sigma_r)
        } else {
            noise.sigma_r
        },
    };
    (new_noise, (1.0 - ws / count).clamp(1e-9, max_gamma))
}
