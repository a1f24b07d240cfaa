//! Annotation of articulated-object demonstrations: marker tracking ([`track_take`]), marker
//! groups never seen together placed through their link's joint
//! ([`stitch_detached_groups`]), the joint fitter ([`fit_joint`]) with the reader of plain pose
//! tracks, a take's labels
//! ([`annotate_take`], [`Labels`] with CSV and URDF exports, [`qa_pictures`]) and their
//! evaluation against the virtual lab's truth ([`evaluate`]).
//!
//! [`fit_joint`] takes a [`PoseTrack`] of one link relative to its parent (full poses, or only
//! the positions of a point on the link) and returns a [`JointFit`]: the joint type, its axis,
//! anchor and their 1σ uncertainties, per-sample states, the observed range, residuals,
//! outliers, the BIC of every candidate model and the operations (motion onsets) that order
//! joints.
//!
//! ```no_run
//! use pokenet_annotate::{FitOptions, PoseTrack, fit_joint};
//! let track = PoseTrack::load("drawer.log")?;
//! let fit = fit_joint(&track, &FitOptions::default())?;
//! println!("{} joint, axis {:?}", fit.kind, fit.axis.map(|a| a.direction));
//! # Ok::<(), pokenet_annotate::AnnotateError>(())
//! ```
//!
//! # Method
//! 1. **Sample consensus** per candidate (rigid, prismatic, revolute): hypotheses from minimal
//!    sets (1 sample; 2 positions for prismatic; 3 positions or 2 full poses for revolute),
//!    scored MLESAC-style by the log-likelihood of a Gaussian inlier / uniform outlier mixture
//!    whose outlier ratio is re-estimated by EM.
//! 2. **EM with Levenberg–Marquardt**: inlier posteriors, then noise scales and outlier
//!    ratio, then the model and every inlier's state refined jointly (states eliminated by the
//!    Schur complement). Noise scales never drop below the robust median-based scale. Where
//!    the track carries pose covariances ([`PoseSigma::covariance`], from the tracking's
//!    corners), each sample's position and rotation errors are weighted by their shape
//!    ([`FitOptions::anisotropic_weights`]): a marker seen by one camera pins its pose along
//!    that camera's ray tens of times worse than across it, and weighted alike in every
//!    direction those ray errors tilt the axis. Only the shape counts (determinant one,
//!    every variance held at [`FitOptions::anisotropy_floor`] of the largest at least), so
//!    each sample keeps its overall weight.
//! 3. **Choice** by BIC, `−2 ln L + k ln n`, with the per-sample state marginalised (so it is
//!    not counted in `k`): over the observed range where the link moves, and around its
//!    neighbours' state where the track is still (a rest holds one state; drawing it afresh
//!    from the whole range for every still sample made a door open for a few seconds of a
//!    long take cheaper as a still link with its motion as outliers). Still and moving
//!    samples are told apart from the track alone, the same for every model. The choice is
//!    made behind a **minimum-motion gate**: a track
//!    that moves less than [`FitOptions::min_travel_m`] and turns less than
//!    [`FitOptions::min_rotation_rad`] is rigid; a prismatic joint needs that travel, a
//!    revolute one that rotation (or [`FitOptions::min_rotation_position_only_rad`] of bend
//!    for a position-only track). On a full-pose track whose revolute candidate turns by at
//!    least ten times that rotation, a rigid or prismatic candidate that calls 15 % more of
//!    the samples outliers is ruled out: it cannot turn, and the outlier model would let it
//!    explain one stretch tightly and drop the turn (a door left open where one slanted
//!    marker sees it, its position scattered along that camera's ray).
//! 4. **Uncertainty** from the refined fit's covariance, `s²·(JᵀJ)⁻¹` with the states
//!    eliminated, scaled by the reduced chi-square `s²` and inflated by `(1+ρ)/(1−ρ)` for the
//!    lag-1 autocorrelation `ρ` of the residuals (filtered or drifting tracks), or a
//!    delete-a-block jackknife where that is larger. In a take ([`annotate_take`]) the 1σ is
//!    also no smaller than the spread of the joint refitted with each of the link's markers
//!    left out in turn ([`AnnotateOptions::marker_jackknife`]): a marker's placement on its
//!    link is one error for the whole take.
//! 5. **Marker groups of one link** never seen together ([`stitch_detached_groups`]) are
//!    placed on each other through the joint of the group that pins it best, their states
//!    tied where one group's sightings hand over to the other's; then every group's track
//!    is fitted at once with one axis line shared and each group's pose at its zero free
//!    ([`FitOptions::shared_axis`]), so each group pins the axis as well as its own views do
//!    and the placements follow from that one joint rather than from one group's.
//! 6. **Corner adjustment** (in a take, [`AnnotateOptions::corner_adjustment`]): each joint on
//!    the still base is fitted once more to the marker corners themselves, its axis line,
//!    every marker's place on the link and every frame set's state at once (Levenberg–Marquardt
//!    with Huber weights, the states eliminated by the Schur complement; the second camera's
//!    views at their own time through the state's rate). The poses the fitter worked on were
//!    each fitted to one frame set's corners with the markers placed once for the whole take:
//!    a small marker seen by one camera pins its pose poorly along that camera's ray, and a
//!    marker placed off moves every pose it is seen in by one offset. Fitted to the corners, a
//!    frame set has one unknown, its state, and each marker's place follows from all its
//!    views (the 55 benchmark takes: median axis error 0.073° → 0.047°, 95th percentile 1.13°
//!    → 0.84°, median anchor 1.22 → 0.67 mm). The 1σ stays no smaller than the fit's; the
//!    states are zeroed and their operations found again by the conventions.
//! 7. **States, sign, operations**: see the conventions.
//!
//! # Conventions
//! - **Frames**: a track holds `parent_from_child` (a
//!   [`pokenet_geom::Transform`]`<`[`ParentLink`]`, `[`ChildLink`]`>`): the child's origin and
//!   orientation in the parent's
//!   frame; a position-only track holds a point fixed on the child, in the parent frame. Every
//!   output (axis, anchor) is in the parent frame.
//! - **Pose covariances** ([`PoseSigma::covariance`]) are of the right perturbation
//!   `pose · exp([ω, v])`: rotation vector first, then the origin's translation, both in the
//!   link's own frame.
//! - **Units**: metres, radians and nanoseconds in values; uncertainties and residuals are
//!   reported in millimetres and degrees, and their names say so (`_mm`, `_deg`).
//! - **Axis sign**: chosen so that the first operation moves the state positive. Prismatic:
//!   positive states move the child along the axis. Revolute: positive states turn the child
//!   about the axis by the right-hand rule.
//! - **State zero**: the first sample (the first inlier if sample 0 is an outlier; where the
//!   joint rests at the start, the mean state of that rest; where it is already moving and
//!   the track carries pose sigmas, the first inlier measured at least as well as the median
//!   one: [`JointFit::zero_sample`]). States are continuous (revolute states are unwrapped, so
//!   they may pass ±π).
//! - **Anchor**: the point of the axis line nearest the centroid of the reference point's
//!   inlier positions (the tracked point, the child origin, or
//!   [`FitOptions::reference_point_in_child_m`]).
//! - **Uncertainties** are the root of the trace of the 2×2 covariance across the axis: the
//!   RMS angle between fitted and true axis, and the RMS distance of the true axis line from
//!   the anchor. Both are 1σ.
//! - **Observed range** is what the demonstration showed, not the mechanism's limits.
//! - **Operations**: the joint starts moving when its state stays more than
//!   [`OnsetOptions::sigmas`] state σ from the rest state for [`OnsetOptions::hold_samples`]
//!   inlier samples; it rests again when [`OnsetOptions::rest_samples`] inliers stay within
//!   that threshold of each other.
//! - **Determinism**: the sample consensus draws from `ChaCha8` seeded by
//!   [`FitOptions::seed`]; the same track and options give the same fit.

mod adjust;
mod edges;
mod error;
mod eval;
mod fit;
mod labels;
mod lm;
mod model;
mod onset;
mod pipeline;
mod qa;
mod shared;
mod stitch;
mod track;
mod tracking;
mod windows;

pub use edges::CameraResponse;
pub use error::AnnotateError;
pub use eval::{JointEval, TakeEval, evaluate};
pub use fit::{CandidateFit, FitOptions, JointAxis, JointFit, fit_joint};
pub use labels::{
    InputFile, JointLabel, LABELS_SCHEMA, LABELS_VERSION, Labels, LinkLabel, OperationLabel, Qa,
    TakeInfo, UrdfJoint, urdf_name, write_urdf_joint,
};
pub use model::JointKind;
pub use onset::{OnsetOptions, Operation};
pub use pipeline::{AnnotateOptions, TakeAnnotation, annotate_take, sha256_file};
pub use qa::qa_pictures;
pub use stitch::{
    CLEAR_MOTION, MAX_HAND_OVER_GAP_S, MAX_SPREAD_DEG, MAX_SPREAD_MM, stitch_detached_groups,
};
pub use track::{ChildLink, ParentLink, PoseTrack};
pub use tracking::{
    DetachedGroup, LinkTracking, PoseSigma, RecordingCheck, StitchedSigma, TrackOptions,
    TrackedFrame, Tracking, check_recording, detect_only, track_take,
};

#[cfg(test)]
mod tests;
