//! Marker tracking: from a take's colour frames to one pose per link and frame set.
//!
//! [`track_take`] reads the take's synchronised frame sets and returns a [`Tracking`]: for every
//! link of the [`ObjectDescription`] its pose in the reference camera's frame at every frame set
//! (or `None` where the link is unseen), the reprojection RMS of that pose, the estimated
//! marker constellation and visibility counts. [`check_recording`] only detects markers and
//! compares what it saw with the description (unknown ids, ids never seen).
//!
//! # Method
//! 1. **Detection** per frame set and colour camera: `OpenCV`'s `ArUco` detector, then its
//!    sub-pixel corner refinement (`cornerSubPix` as `CORNER_REFINE_SUBPIX` runs it) on the
//!    whole image, its window sized to the marker: 7×7 at most, and never reaching 0.7 of a
//!    module inwards, so that it sees the outer corner alone and not the black border's inner
//!    one (which pulled small markers' corners 2–4 px). Each
//!    camera's frames are searched in order on a thread of their own (the reader on another):
//!    every `k`-th frame ([`TrackOptions::full_frame_every`], 4) whole, the others only in
//!    windows around where each marker seen so far was last seen and where its velocity takes
//!    it; a marker that appears is then looked for backwards, up to 32 frames, in the frames
//!    not yet searched for it where it would be, and at the end, where it was first found,
//!    in the frames before the look-back's that were searched in windows only (reading the
//!    take again as far as such frames go). A marker found in a window is found with the same
//!    id and the same corners, bit for bit, as in the whole frame: the windows keep 16 px
//!    beyond the reach of the detector's adaptive thresholds, and one found nearer a window's
//!    edge is looked for again in a window centred on it. So a marker is missed only where it
//!    outruns its window while it is not found in the frames around (a lid swinging shut
//!    behind the hand).
//!    Markers whose shortest side is under [`TrackOptions::min_marker_px`] are dropped.
//! 2. **Planar solutions**: per detected marker both poses of `solvePnPGeneric` with
//!    `SOLVEPNP_IPPE_SQUARE` (through the camera's lens model), with their reprojection errors.
//! 3. **Constellation** per link: for every pair of markers seen in the same image (or by the
//!    two cameras within 40 ms, through the rig calibration), the relative
//!    pose of every combination of their planar solutions; the true one is the one that stays
//!    the same from frame to frame, found by consensus (the hypothesis most co-observations
//!    agree with within 5° and 3 cm), then averaged over its inliers. Markers are chained to the
//!    anchor along the best-supported pairs (a maximum spanning tree).
//! 4. **Link pose** per frame set: candidates from every planar solution of every marker (both
//!    cameras), the previous frame set's pose and the previous pass's pose, scored by the
//!    truncated reprojection of *all* the link's corners in *all* cameras, which settles most
//!    planar flips (the wrong solution puts the other markers or the other camera's view off).
//!    The best distinct candidates are refined by Levenberg–Marquardt over the 6-dof pose
//!    (analytic Jacobian through the Brown–Conrady model), dropping the worst marker view while
//!    its RMS exceeds [`TrackOptions::max_reprojection_px`] and refitting. Where two candidates
//!    explain the corners equally well (one small marker in one camera), the one nearest the
//!    previous frame set's pose wins. The frame sets are fitted in parallel from the starts
//!    their own views and the previous pass give; a walk in order then adds the previous frame
//!    set's pose where it makes a start of its own and settles the ties, so the poses are
//!    those of a pass made in order.
//! 5. **Time**: the cameras are not synchronised (a frame of camera 1 may be ~16 ms from the
//!    reference frame). Each view is compared with the link pose predicted at that view's own
//!    timestamp, `rig_from_link(t_ref + τ) = rig_from_link(t_ref) · exp(τ·ξ)`, with the link's
//!    body velocity `ξ` taken from the neighbouring frame sets' poses.
//! 6. **Refinement**, four rounds: velocities from the last pass, every non-anchor marker's
//!    `link_from_marker` refitted by Levenberg–Marquardt over all its views with the link poses
//!    fixed (block-coordinate bundle adjustment), then the link poses again.
//! 7. **Corner inset**: steps 2–6 run in rounds. The views fused across the cameras show how
//!    far `OpenCV`'s corners lie inside the printed square (blur); each camera's corners are
//!    moved out by that inset and the links tracked again, until no inset changes by 0.01 px:
//!    first on every 3rd frame set, then on all ([`Tracking::corner_inset_px`],
//!    [`Tracking::corner_inset_left_px`]).
//!
//! 8. **Through the joint** (the pipeline's, once a link's joint is fitted): the views stay in
//!    memory with the [`Tracking`] (not serialised), and `retrack_link` refits every marker of
//!    a link against the poses its joint predicts, then tracks the link again. Step 6 holds
//!    a marker seen alone in many frame sets where its few shared views put it, since those
//!    frame sets' poses were made from its own placement; the joint's poses are not.
//!
//! No pose is invented: a link without an accepted view in a frame set is `None` there.
//!
//! # Conventions
//! - **Link frame** = the frame of the link's **anchor marker**: the first marker listed for
//!   the link in the description that is seen and tied (by co-visibility, directly or through
//!   other markers) to the largest group of the link's markers. Markers never tied to it are
//!   left out of [`LinkTracking::link_from_marker`]; each other group is tracked on its own in
//!   its own frame ([`LinkTracking::detached`]) and reported in [`Tracking::warnings`], for
//!   [`crate::stitch_detached_groups`] to place on the link through its joint.
//! - **Poses** are `reference_from_link` ([`Transform`]`<`[`Camera`]`, `[`Link`]`>`): the
//!   reference camera's optical frame (`OpenCV`: x right, y down, z forward), by default the
//!   rig's first depth stream, through the rig: `reference_from_rig · rig_from_link`.
//! - **Marker frame and corner order** are `OpenCV`'s `ArUco` ones (centre origin, x right,
//!   y up, z out of the face; top-left, top-right, bottom-right, bottom-left).
//! - **Units**: metres, pixels (`_px`, pixel centres at integers), nanoseconds (`_ns`).
//! - **Frames** ([`Tracking::frames`]) are the frame sets the reader yielded, in order; a frame
//!   set's time is its reference frame's timestamp.

use std::collections::VecDeque;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, mpsc};

use nalgebra::{
    Isometry3, Matrix2x3, Matrix3, Matrix6, Point2, Point3, Translation3, UnitQuaternion, Vector3,
    Vector6,
};
use opencv::core::{Mat, Point2d, Point2f, Point3d, Ptr, Vector};
use opencv::prelude::*;
use pokenet_capture::{
    ArucoDictionary, CaptureError, FrameImage, FrameSet, FrameSets, META_CALIBRATED,
    NOMINAL_RIG_ID, ObjectDescription, SyncOptions, Take, rgb_to_luma,
};
use pokenet_geom::frame::{Camera, Link, Marker};
use pokenet_geom::{CameraIntrinsics, Rig, StreamKind, Transform};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::AnnotateError;
use crate::edges::{CameraResponse, EdgeRefiner, Grey};
use crate::windows::{PixelWindow, merged, window_for};

/// Settings of [`track_take`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackOptions {
    /// Markers whose shortest projected side is shorter than this are ignored (their corners
    /// and ids are unreliable), pixels.
    pub min_marker_px: f64,
    /// A marker view whose corners' RMS reprojection error exceeds this after the link's pose
    /// fit is dropped as inconsistent, pixels.
    pub max_reprojection_px: f64,
    /// The stream whose frame the poses are in and whose frames drive the frame sets
    /// (default: the rig's first depth stream, else its first colour stream).
    pub reference: Option<String>,
    /// Re-measure every marker's corners from its four edges (see the `edges` module: unbiased
    /// under blur, unlike `OpenCV`'s corner refinement; on bright virtual-lab markers the mean
    /// corner error drops from ~0.7 px to ~0.1 px). Off by default for now: dim markers fail
    /// its checks and keep `OpenCV`'s corners, and where few such views are fused across the
    /// cameras their inset can no longer be estimated, which made single dim markers worse.
    /// On the 55 takes of `scripts/bench-annotate-accuracy.sh` it halves the median axis error
    /// (0.125° → 0.069°, states 0.216° → 0.185°) and brings the anchors' 1σ closer to honest
    /// (84.5 % → 89.7 % within 2σ), but the median anchor error grows (1.78 → 2.11 mm) and one
    /// take's order goes wrong (a washing machine's detergent drawer seen in few frames).
    pub edge_refinement: bool,
    /// The colour cameras' transfer function, which the edge refinement undoes.
    pub camera_response: CameraResponse,
    /// Each camera's whole frame is searched for markers every this many frame sets; in
    /// between only windows around where the markers seen so far were and are heading, and a
    /// marker that appears is looked for back to where it first showed (step 1 of the module
    /// docs: the same corners, bit for bit). 1 searches every frame whole, as
    /// [`detect_only`] does, with the frame sets in parallel.
    pub full_frame_every: usize,
}

impl Default for TrackOptions {
    fn default() -> Self {
        Self {
            min_marker_px: 12.0,
            max_reprojection_px: 2.0,
            reference: None,
            edge_refinement: false,
            camera_response: CameraResponse::Srgb,
            full_frame_every: 4,
        }
    }
}

/// The result of [`track_take`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Tracking {
    /// The reference stream: the poses are in its camera frame.
    pub reference: String,
    /// The frame sets, in order; every per-frame vector below has one entry per frame set.
    pub frames: Vec<TrackedFrame>,
    /// The links, in the description's order (base first).
    pub links: Vec<LinkTracking>,
    /// Per colour camera, the estimated inset of `OpenCV`'s marker corners, pixels (positive:
    /// the detector sees squares smaller than they are), from the views of links seen by two
    /// cameras at once; 0 where there are none. The corners of views the edge refinement
    /// could not measure ([`TrackOptions::edge_refinement`]) were moved out by it; refined
    /// corners carry no inset and are left alone.
    pub corner_inset_px: BTreeMap<String, f64>,
    /// Per colour camera, the part of its inset the last round of estimation still found, not
    /// applied, pixels: within 0.01 px once the estimate has settled.
    #[serde(default)]
    pub corner_inset_left_px: BTreeMap<String, f64>,
    /// What the caller should know (markers left out, unknown ids, a link never seen, a
    /// truncated take).
    pub warnings: Vec<String>,
    /// The marker views the links were tracked from, kept in memory so that a link can be
    /// tracked again with a constellation its joint placed ([`retrack_link`]). Not
    /// serialised: `None` in a tracking read from a file or built by hand.
    #[serde(skip)]
    pub(crate) views: Option<Arc<TakeViews>>,
}

/// A take's marker views per link, as [`track_take`] tracked them (corner insets applied).
pub(crate) struct TakeViews {
    cameras: Vec<ColourCamera>,
    times_s: Vec<f64>,
    max_px: f64,
    reference_from_rig: Isometry3<f64>,
    /// Per link: its markers and its views per frame set.
    links: Vec<LinkViews>,
}

/// One link's markers (id, side in metres) and its views per frame set.
type LinkViews = (Vec<(u32, f64)>, Vec<Vec<Observation>>);

impl std::fmt::Debug for TakeViews {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TakeViews")
            .field("cameras", &self.cameras.len())
            .field("frame_sets", &self.times_s.len())
            .field("links", &self.links.len())
            .finish_non_exhaustive()
    }
}

impl LinkTracking {
    /// The median over its frame sets of [`LinkTracking::rms_px`], pixels (0 where unseen).
    pub(crate) fn median_rms_px(&self) -> f64 {
        let mut rms: Vec<f64> = self.rms_px.iter().flatten().copied().collect();
        crate::fit::median(&mut rms)
    }
}

#[cfg(test)]
impl LinkTracking {
    /// A link tracked as one constellation of one marker (`marker` at `link_from_marker`),
    /// with `poses` and a reprojection RMS of `rms_px` wherever it is seen; for tests that
    /// build a [`Tracking`] by hand.
    pub(crate) fn seen_as(
        name: &str,
        poses: Vec<Option<Transform<Camera, Link>>>,
        marker: u32,
        link_from_marker: Transform<Link, Marker>,
        rms_px: f64,
    ) -> Self {
        Self {
            name: name.into(),
            rms_px: poses.iter().map(|p| p.map(|_| rms_px)).collect(),
            sigma_per_px: Vec::new(),
            frames_seen: poses.iter().flatten().count(),
            poses,
            link_from_marker: BTreeMap::from([(marker, link_from_marker)]),
            seen_by: BTreeMap::new(),
            flips_corrected: 0,
            markers_rejected: 0,
            detached: Vec::new(),
            stitched_sigma: None,
        }
    }
}

/// One frame set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrackedFrame {
    /// The frame set's index in the take's synchronisation plan.
    pub index: usize,
    /// Timestamp of its reference frame, ns.
    pub timestamp_ns: u64,
}

/// The track of one link.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LinkTracking {
    /// The link's name in the description.
    pub name: String,
    /// `reference_from_link` per frame set; `None` where the link is unseen (never invented).
    pub poses: Vec<Option<Transform<Camera, Link>>>,
    /// RMS reprojection error of every corner used for that frame set's pose, pixels.
    pub rms_px: Vec<Option<f64>>,
    /// How well that frame set's corners pin its pose, per pixel of corner noise (see
    /// [`PoseSigma`]); `None` where the link is unseen. Empty in trackings written before it.
    #[serde(default)]
    pub sigma_per_px: Vec<Option<PoseSigma>>,
    /// The estimated constellation: each placed marker's pose in the link (anchor-marker)
    /// frame; the anchor's is the identity.
    pub link_from_marker: BTreeMap<u32, Transform<Link, Marker>>,
    /// Colour camera → frame sets in which it saw at least one marker of this link.
    pub seen_by: BTreeMap<String, usize>,
    /// Frame sets with a pose.
    pub frames_seen: usize,
    /// Marker views whose lower-error planar (IPPE) solution was wrong and was replaced by the
    /// other one (the fused pose agrees with the other solution).
    pub flips_corrected: usize,
    /// Marker views dropped as inconsistent with the fused pose (over
    /// [`TrackOptions::max_reprojection_px`]).
    pub markers_rejected: usize,
    /// Groups of the link's markers never seen together with the markers above (a door's
    /// front and inner markers), each tracked on its own; most views first. The pipeline
    /// places them on the link through the link's joint where it can (see
    /// `pokenet_annotate::stitch_detached_groups`).
    #[serde(default)]
    pub detached: Vec<DetachedGroup>,
    /// Where detached groups were stitched onto the link: the least 1σ a joint fitted to the
    /// stitched track can claim (see `pokenet_annotate::stitch_detached_groups`). `None` for a
    /// link tracked as one constellation.
    #[serde(default)]
    pub stitched_sigma: Option<StitchedSigma>,
}

/// The least 1σ of a joint fitted to a stitched link's track: the joint as its placed groups'
/// own fits tell it, combined by inverse variance. Each group's placement on the link is
/// computed through the joint it is stitched by, so a fit over the stitched track takes six
/// degrees of freedom per group as known and its own 1σ is too small; with those offsets free,
/// only each group's own motion tells the axis, and their information adds. Where the
/// groups' own fits lie further from the stitched joint than their 1σ, the combination is
/// scaled by their Birge ratio.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StitchedSigma {
    /// Axis 1σ, degrees.
    pub axis_sigma_deg: f64,
    /// Anchor 1σ at the stitched track's anchor, millimetres.
    pub anchor_sigma_mm: f64,
    /// How far the groups' own fits lie from the stitched joint: the larger of the axis's and
    /// the anchor's Birge ratio (RMS distance in the groups' own 1σ; at least 1). 0 in
    /// trackings written before it.
    #[serde(default)]
    pub disagreement: f64,
}

/// A group of a link's markers tracked on its own ([`LinkTracking::detached`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DetachedGroup {
    /// Views of its markers.
    pub views: usize,
    /// Each member's pose in the group frame (the frame of its first listed marker).
    pub group_from_marker: BTreeMap<u32, Transform<Link, Marker>>,
    /// `reference_from_group` per frame set; `None` where the group is unseen.
    pub poses: Vec<Option<Transform<Camera, Link>>>,
    /// RMS reprojection error of the corners used for each pose, pixels.
    pub rms_px: Vec<Option<f64>>,
    /// How well the corners pin each pose, per pixel of corner noise (see [`PoseSigma`]).
    #[serde(default)]
    pub sigma_per_px: Vec<Option<PoseSigma>>,
    /// Why the pipeline could not place it on the link, once it tried.
    #[serde(default)]
    pub unplaced_because: Option<String>,
}

/// The 1σ of a tracked pose per pixel of corner noise: the normal equations of its fit over
/// every corner it kept, inverted (`(JᵀJ)⁻¹` for the right perturbation, in the link frame).
/// Multiplied by the corner noise (px) it is the pose's 1σ. Few corners, a small marker or a
/// grazing view pin a pose weakly, and it is large there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseSigma {
    /// Rotation: the root of the summed variances about the link's three axes, radians.
    pub rotation_rad: f64,
    /// Translation of the link's origin: the root of its summed variances, metres.
    pub translation_m: f64,
    /// The whole covariance behind the two figures, in their units squared: the right
    /// perturbation `[ω, v]` in the link frame (rotation vector, then the origin's
    /// translation), so its shape shows along which directions the pose is pinned weakly (a
    /// marker seen by one camera: along the camera's ray). Kept in memory for the joint
    /// fitter ([`crate::FitOptions::anisotropic_weights`]), not serialised; `None` where it
    /// is not known (two poses' figures [`PoseSigma::combined`] without their relative pose).
    #[serde(skip)]
    pub covariance: Option<Matrix6<f64>>,
}

impl PoseSigma {
    /// Root sum of squares: two independent poses composed (`a⁻¹·b`).
    #[must_use]
    pub fn combined(self, other: Self) -> Self {
        Self {
            rotation_rad: self.rotation_rad.hypot(other.rotation_rad),
            translation_m: self.translation_m.hypot(other.translation_m),
            covariance: None,
        }
    }

    /// The same pose's covariance for the frame `old_from_new` moves the link frame to (the
    /// pose `reference_from_old · old_from_new`): `Ad(new_from_old) · Σ · Ad(new_from_old)ᵀ`.
    /// The two figures stay as they are.
    #[must_use]
    pub fn moved(self, old_from_new: &Isometry3<f64>) -> Self {
        let adjoint = adjoint(&old_from_new.inverse());
        Self {
            covariance: self.covariance.map(|c| adjoint * c * adjoint.transpose()),
            ..self
        }
    }

    /// The two figures alone, with no covariance.
    #[must_use]
    pub fn new(rotation_rad: f64, translation_m: f64) -> Self {
        Self {
            rotation_rad,
            translation_m,
            covariance: None,
        }
    }

    /// Each part times `factor` (a corner noise in px gives the pose's 1σ).
    #[must_use]
    pub fn scaled(self, factor: f64) -> Self {
        Self {
            rotation_rad: self.rotation_rad * factor,
            translation_m: self.translation_m * factor,
            covariance: self.covariance.map(|c| c * (factor * factor)),
        }
    }
}

/// The adjoint of `x = (R, t)` for right perturbations `[ω, v]`: `x · exp(δ) = exp(Ad(x)·δ) · x`,
/// `Ad(x) = [[R, 0], [[t]×·R, R]]`.
pub(crate) fn adjoint(x: &Isometry3<f64>) -> Matrix6<f64> {
    let r = x.rotation.to_rotation_matrix().into_inner();
    let mut adjoint = Matrix6::zeros();
    adjoint.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    adjoint.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    adjoint
        .fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(x.translation.vector.cross_matrix() * r));
    adjoint
}

/// What [`check_recording`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecordingCheck {
    /// Ids detected that the description does not list → frame sets in which they were seen.
    pub unknown_ids: BTreeMap<u32, usize>,
    /// Ids the description lists that no frame shows, in the description's order.
    pub never_seen: Vec<u32>,
    /// Link → frame sets in which at least one of its markers was detected.
    pub per_link_frames: BTreeMap<String, usize>,
}

// ---------------------------------------------------------------------------------------------
// Detection
// ---------------------------------------------------------------------------------------------

/// One detected marker.
#[derive(Debug, Clone, Copy)]
struct Detected {
    id: u32,
    corners_px: [Point2<f64>; 4],
    /// Whether the corners were re-measured from the edges (else they are `OpenCV`'s).
    refined: bool,
}

/// What one colour camera showed in one frame set.
#[derive(Debug, Clone)]
struct CameraView {
    timestamp_ns: u64,
    markers: Vec<Detected>,
    /// Whether the whole frame was searched (else windows only).
    searched_whole: bool,
}

/// The detections of one frame set, per colour stream (in the order of the stream list given).
#[derive(Debug, Clone)]
struct SetDetections {
    index: usize,
    timestamp_ns: u64,
    cameras: Vec<Option<CameraView>>,
}

fn cv(action: &'static str) -> impl Fn(opencv::Error) -> AnnotateError {
    move |source| AnnotateError::OpenCv { action, source }
}

/// `OpenCV`'s detector for one dictionary (one per worker thread).
struct MarkerDetector {
    dictionary: Ptr<opencv::aruco::Dictionary>,
    params: Ptr<opencv::aruco::DetectorParameters>,
    /// `OpenCV`'s perimeter limits as fractions of the whole frame's longer side.
    perimeter_rates: (f64, f64),
    /// Re-measures corners from the edges; `None` keeps `OpenCV`'s.
    edges: Option<EdgeRefiner>,
    /// Modules across a marker: its bits plus the black border on both sides.
    modules: f64,
}

/// The half-size of `cornerSubPix`'s window for a marker detected at `corners_px`, pixels:
/// 0.7 of a module (the narrowest width across an edge over `modules`), at least 1 and at
/// most `max_win`.
///
/// A window that reaches a module inwards takes in the black border's inner corner where the
/// bit beside it is white, and `cornerSubPix` slides towards that corner, by the same 2–4 px in
/// every frame set, so neither averaging nor the outlier tests catch it. With `OpenCV`'s 7×7
/// window (half-size 3) for every marker, 40 of the 58 views of markers under 30 px in
/// fridge-0013's first second had a corner over 1.5 px off (3 with this window), and in 8 of
/// the benchmark's takes 28 % of the views of markers of 20–30 px had one over 2 px off
/// (3.9 %; the detector's whole pixels, unrefined: 3.7 %).
fn subpixel_half_window(corners_px: &[Point2<f64>; 4], modules: f64, max_win: i32) -> i32 {
    let mut width = f64::INFINITY;
    for k in 0..4 {
        let along = (corners_px[(k + 1) % 4] - corners_px[k]).normalize();
        let normal = nalgebra::Vector2::new(-along.y, along.x);
        width = width.min(crate::edges::width_across_edge(corners_px, k, &normal));
    }
    let win = (0.7 * width / modules).floor();
    if win.is_finite() {
        (win as i32).clamp(1, max_win.max(1))
    } else {
        1
    }
}

/// How [`detect_take`] detects and refines corners.
#[derive(Debug, Clone, Copy)]
struct Refinement {
    edges: bool,
    response: CameraResponse,
    /// Every this many frames a camera's whole frame is searched; in between, windows around
    /// the markers seen so far ([`TrackOptions::full_frame_every`]). 1: every frame whole.
    full_frame_every: usize,
}

/// Where [`MarkerDetector::detect`] looks.
#[derive(Debug, Clone, Copy)]
enum Search<'a> {
    /// The whole frame.
    Frame,
    /// Only these windows (disjoint), keeping only markers that keep clear of their inner
    /// edges ([`PixelWindow::holds`]).
    Windows(&'a [PixelWindow]),
}

impl MarkerDetector {
    fn new(dictionary: ArucoDictionary, refinement: Refinement) -> Result<Self, AnnotateError> {
        let edges = refinement
            .edges
            .then(|| EdgeRefiner::new(refinement.response, dictionary.marker_bits));
        let modules = f64::from(dictionary.marker_bits + 2);
        let dictionary = opencv::aruco::get_predefined_dictionary_i32(dictionary.opencv_id)
            .map_err(cv("loading the marker dictionary"))?;
        let mut params = opencv::aruco::DetectorParameters::create()
            .map_err(cv("creating the marker detector"))?;
        // The detector's own sub-pixel step (`CORNER_REFINE_SUBPIX`) is run by `detect` on
        // the whole frame, so that a marker found in a window gets the same corners.
        params.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_NONE);
        // At most a 7×7 window: OpenCV's default (half-size 5) reaches past the black border of
        // markers smaller than ~36 px and biases their corners inwards. Smaller markers get a
        // smaller one ([`subpixel_half_window`]).
        params.set_corner_refinement_win_size(3);
        let perimeter_rates = (
            params.min_marker_perimeter_rate(),
            params.max_marker_perimeter_rate(),
        );
        Ok(Self {
            dictionary,
            params,
            perimeter_rates,
            edges,
            modules,
        })
    }

    /// The markers in `image` found by `search`, by id; `intrinsics` (the camera's, when
    /// known) lets the edge refinement fit straight lines in undistorted coordinates.
    fn detect(
        &mut self,
        image: &FrameImage,
        intrinsics: Option<&CameraIntrinsics>,
        search: Search<'_>,
    ) -> Result<Vec<Detected>, AnnotateError> {
        let (width, height) = image.size();
        let (width, height) = (width as usize, height as usize);
        let luma;
        let grey: &[u8] = match image {
            FrameImage::Mono8 { data, .. } => data,
            FrameImage::Rgb8 { data, .. } => {
                luma = rgb_to_luma(data);
                &luma
            }
            FrameImage::Depth16 { .. } => return Ok(Vec::new()),
        };
        if grey.len() != width * height || grey.is_empty() {
            return Ok(Vec::new());
        }
        let whole = PixelWindow {
            x0: 0,
            y0: 0,
            x1: width,
            y1: height,
        };
        let mut found: Vec<(u32, [Point2<f64>; 4])> = Vec::new();
        let mut cut_off = Vec::new();
        match search {
            Search::Frame => {
                self.detect_in(grey, width, &whole, &whole, &mut found, &mut cut_off)?;
            }
            Search::Windows(windows) => {
                for w in windows {
                    self.detect_in(grey, width, w, &whole, &mut found, &mut cut_off)?;
                }
                // A marker too near a window's edge to trust is looked for again in a window
                // centred on it.
                cut_off.retain(|(id, _)| !found.iter().any(|(f, _)| f == id));
                let again: Vec<PixelWindow> = cut_off
                    .iter()
                    .filter_map(|(_, c)| window_for(c, None, width, height))
                    .collect();
                let mut more = Vec::new();
                for w in merged(again) {
                    self.detect_in(grey, width, &w, &whole, &mut more, &mut Vec::new())?;
                }
                for m in more {
                    if !found.iter().any(|(f, _)| *f == m.0) {
                        found.push(m);
                    }
                }
            }
        }
        // Disjoint windows find a marker once; a stable sort keeps repeated ids in the order
        // the detector gave them.
        found.sort_by_key(|(id, _)| *id);
        self.refine_subpixel(grey, width, height, &mut found)?;
        let mut out = Vec::with_capacity(found.len());
        for (id, mut corners_px) in found {
            let mut refined = false;
            if let Some(edges) = &self.edges {
                let grey = Grey {
                    data: grey,
                    width,
                    height,
                };
                if let Some(r) = edges.refine(grey, &corners_px, intrinsics) {
                    corners_px = r;
                    refined = true;
                }
            }
            out.push(Detected {
                id,
                corners_px,
                refined,
            });
        }
        Ok(out)
    }

    /// `OpenCV`'s sub-pixel corner refinement of the detector's `CORNER_REFINE_SUBPIX` (its
    /// iterations and accuracy; its window at most, smaller for small markers:
    /// [`subpixel_half_window`]), marker by marker, on the whole `width` × `height`
    /// image `grey`: where the corners were found (a window or the whole frame) cannot change
    /// them. A corner where `cornerSubPix` fails keeps the detector's pixel.
    fn refine_subpixel(
        &self,
        grey: &[u8],
        width: usize,
        height: usize,
        found: &mut [(u32, [Point2<f64>; 4])],
    ) -> Result<(), AnnotateError> {
        if found.is_empty() {
            return Ok(());
        }
        let (Ok(rows), Ok(cols)) = (i32::try_from(height), i32::try_from(width)) else {
            return Ok(());
        };
        let mat =
            Mat::new_rows_cols_with_data(rows, cols, grey).map_err(cv("wrapping an image"))?;
        let max_win = self.params.corner_refinement_win_size();
        let criteria = opencv::core::TermCriteria::new(
            opencv::core::TermCriteria_MAX_ITER + opencv::core::TermCriteria_EPS,
            self.params.corner_refinement_max_iterations(),
            self.params.corner_refinement_min_accuracy(),
        )
        .map_err(cv("refining marker corners"))?;
        for (_, corners_px) in found.iter_mut() {
            // The detector's corners are whole pixels: exact in f32.
            let mut points: Vector<Point2f> = corners_px
                .iter()
                .map(|p| Point2f::new(p.x as f32, p.y as f32))
                .collect();
            let win = subpixel_half_window(corners_px, self.modules, max_win);
            opencv::imgproc::corner_sub_pix(
                &mat,
                &mut points,
                opencv::core::Size::new(win, win),
                opencv::core::Size::new(-1, -1),
                criteria,
            )
            .map_err(cv("refining marker corners"))?;
            for (c, p) in corners_px.iter_mut().zip(points.iter()) {
                *c = Point2::new(f64::from(p.x), f64::from(p.y));
            }
        }
        Ok(())
    }

    /// Runs `OpenCV`'s detector on the window `w` of the `width`-wide image `grey` (all of
    /// it: `whole`) and appends what it finds, in whole-image pixels, to `found`, or to
    /// `cut_off` where the window's edge is too near to be sure of it.
    fn detect_in(
        &mut self,
        grey: &[u8],
        width: usize,
        w: &PixelWindow,
        whole: &PixelWindow,
        found: &mut Vec<(u32, [Point2<f64>; 4])>,
        cut_off: &mut Vec<(u32, [Point2<f64>; 4])>,
    ) -> Result<(), AnnotateError> {
        let (Ok(rows), Ok(cols)) = (i32::try_from(w.height()), i32::try_from(w.width())) else {
            return Ok(());
        };
        let copy: Vec<u8>;
        let pixels: &[u8] = if w == whole {
            grey
        } else {
            copy = (w.y0..w.y1)
                .flat_map(|y| &grey[y * width + w.x0..y * width + w.x1])
                .copied()
                .collect();
            &copy
        };
        let mat =
            Mat::new_rows_cols_with_data(rows, cols, pixels).map_err(cv("wrapping an image"))?;
        // OpenCV scales its perimeter limits by the image's longer side: keep the whole
        // frame's limits in pixels.
        let scale = whole.width().max(whole.height()) as f64 / w.width().max(w.height()) as f64;
        self.params
            .set_min_marker_perimeter_rate(self.perimeter_rates.0 * scale);
        self.params
            .set_max_marker_perimeter_rate(self.perimeter_rates.1 * scale);
        let mut corners: Vector<Vector<Point2f>> = Vector::new();
        let mut ids: Vector<i32> = Vector::new();
        let mut rejected: Vector<Vector<Point2f>> = Vector::new();
        opencv::aruco::detect_markers(
            &mat,
            &self.dictionary,
            &mut corners,
            &mut ids,
            &self.params,
            &mut rejected,
        )
        .map_err(cv("detecting markers"))?;
        for (id, c) in ids.iter().zip(corners.iter()) {
            let (Ok(id), 4) = (u32::try_from(id), c.len()) else {
                continue;
            };
            let mut corners_px = [Point2::origin(); 4];
            for (k, p) in c.iter().enumerate() {
                corners_px[k] =
                    Point2::new(f64::from(p.x) + w.x0 as f64, f64::from(p.y) + w.y0 as f64);
            }
            if w.holds(&corners_px, whole.x1, whole.y1) {
                found.push((id, corners_px));
            } else {
                cut_off.push((id, corners_px));
            }
        }
        Ok(())
    }
}

/// Detects markers in every frame set of `take` (colour streams `streams`), in parallel;
/// calls `progress` on the caller's thread. Returns the sets in order and a warning when the
/// take ends early.
/// `intrinsics` has one entry per stream (`None` where the lens is unknown).
fn detect_take(
    take: &Take,
    reference: Option<&str>,
    streams: &[String],
    intrinsics: &[Option<CameraIntrinsics>],
    dictionary: ArucoDictionary,
    refinement: Refinement,
    progress: &dyn Fn(usize, usize),
) -> Result<(Vec<SetDetections>, Option<String>), AnnotateError> {
    let sets = take.frame_sets(&SyncOptions {
        reference: reference.map(str::to_owned),
        ..SyncOptions::default()
    })?;
    let total = sets.plan().sets.len();
    // Fail here, not in every worker, when the detector cannot be made.
    MarkerDetector::new(dictionary, refinement)?;
    progress(0, total);
    let (tx, rx) = mpsc::channel::<Result<SetDetections, AnnotateError>>();
    let mut results = Vec::with_capacity(total);
    let mut first_error = None;
    let mut truncated = None;
    std::thread::scope(|scope| {
        if refinement.full_frame_every <= 1 {
            // Every frame whole: the frame sets in parallel.
            scope.spawn(move || {
                sets.par_bridge()
                    .map_init(
                        || MarkerDetector::new(dictionary, refinement),
                        |detector, set| -> Result<SetDetections, AnnotateError> {
                            let set = set?;
                            let detector =
                                detector.as_mut().map_err(|e| AnnotateError::OpenCv {
                                    action: "creating the marker detector",
                                    source: opencv::Error::new(
                                        opencv::core::StsError,
                                        e.to_string(),
                                    ),
                                })?;
                            let mut cameras = Vec::with_capacity(streams.len());
                            for (s, name) in streams.iter().enumerate() {
                                let intrinsics = intrinsics.get(s).and_then(Option::as_ref);
                                cameras.push(match set.frames.get(name) {
                                    Some(frame) if frame.kind == StreamKind::Color => {
                                        Some(CameraView {
                                            timestamp_ns: frame.timestamp_ns,
                                            markers: detector.detect(
                                                &frame.image,
                                                intrinsics,
                                                Search::Frame,
                                            )?,
                                            searched_whole: true,
                                        })
                                    }
                                    _ => None,
                                });
                            }
                            Ok(SetDetections {
                                index: set.index,
                                timestamp_ns: set.reference_timestamp_ns,
                                cameras,
                            })
                        },
                    )
                    .for_each_with(tx, |tx, r| {
                        // The receiver lives until every sender is gone.
                        let _ = tx.send(r);
                    });
            });
        } else {
            // Windows between whole frames: each camera's frames in order on a thread of its
            // own, the reader on another.
            let mut camera_tx = Vec::with_capacity(streams.len());
            let (found_tx, found_rx) = mpsc::channel::<Result<StreamFound, AnnotateError>>();
            for (s, name) in streams.iter().enumerate() {
                let (set_tx, set_rx) = mpsc::sync_channel::<Arc<FrameSet>>(4);
                camera_tx.push(set_tx);
                let found_tx = found_tx.clone();
                let intrinsics = intrinsics.get(s).and_then(Option::as_ref);
                scope.spawn(move || {
                    let mut detector = match MarkerDetector::new(dictionary, refinement) {
                        Ok(d) => d,
                        Err(e) => {
                            let _ = found_tx.send(Err(e));
                            return;
                        }
                    };
                    let mut stream = StreamSearch::new(refinement.full_frame_every);
                    for set in set_rx {
                        match stream.push(&mut detector, set, name, intrinsics) {
                            Ok(done) => {
                                for d in done {
                                    let _ = found_tx.send(Ok((s, d)));
                                }
                            }
                            Err(e) => {
                                let _ = found_tx.send(Err(e));
                                return;
                            }
                        }
                    }
                    for d in stream.finish() {
                        let _ = found_tx.send(Ok((s, d)));
                    }
                });
            }
            drop(found_tx);
            let n_streams = streams.len();
            scope.spawn(move || {
                // The reader: every frame set to every camera's thread, in order.
                // Set index → its reference timestamp, the views so far and how many there are.
                let mut pending: BTreeMap<usize, (u64, Vec<Option<CameraView>>, usize)> =
                    BTreeMap::new();
                let collect =
                    |pending: &mut BTreeMap<usize, (u64, Vec<_>, usize)>,
                     r: Result<StreamFound, AnnotateError>,
                     tx: &mpsc::Sender<Result<SetDetections, AnnotateError>>| {
                        let (s, (index, view)) = match r {
                            Ok(r) => r,
                            Err(e) => {
                                let _ = tx.send(Err(e));
                                return;
                            }
                        };
                        let Some(entry) = pending.get_mut(&index) else {
                            return;
                        };
                        entry.1[s] = view;
                        entry.2 += 1;
                        if entry.2 == n_streams
                            && let Some((timestamp_ns, cameras, _)) = pending.remove(&index)
                        {
                            let _ = tx.send(Ok(SetDetections {
                                index,
                                timestamp_ns,
                                cameras,
                            }));
                        }
                    };
                for set in sets {
                    match set {
                        Ok(mut set) => {
                            // The cameras' threads hold sets for their look-back: colour only.
                            set.frames.retain(|_, f| f.kind == StreamKind::Color);
                            let set = Arc::new(set);
                            if n_streams == 0 {
                                let _ = tx.send(Ok(SetDetections {
                                    index: set.index,
                                    timestamp_ns: set.reference_timestamp_ns,
                                    cameras: Vec::new(),
                                }));
                                continue;
                            }
                            let views = vec![None; n_streams];
                            pending.insert(set.index, (set.reference_timestamp_ns, views, 0));
                            for c in &camera_tx {
                                let _ = c.send(Arc::clone(&set));
                            }
                        }
                        Err(e) => {
                            let _ = tx.send(Err(e.into()));
                        }
                    }
                    for r in found_rx.try_iter() {
                        collect(&mut pending, r, &tx);
                    }
                }
                drop(camera_tx);
                for r in found_rx {
                    collect(&mut pending, r, &tx);
                }
            });
        }
        for r in rx {
            match r {
                Ok(set) => {
                    results.push(set);
                    progress(results.len(), total);
                }
                Err(AnnotateError::Capture(CaptureError::Truncated {
                    readable_frames, ..
                })) => {
                    truncated = Some(format!(
                        "the take is truncated: tracked the frame sets of its {readable_frames} \
                         readable frames"
                    ));
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
    });
    if let Some(e) = first_error {
        return Err(e);
    }
    results.sort_by_key(|s| s.index);
    if refinement.full_frame_every > 1 {
        // Planned from the frame headers the first read scanned (the take keeps them).
        let again = take.frame_sets(&SyncOptions {
            reference: reference.map(str::to_owned),
            ..SyncOptions::default()
        })?;
        let mut detector = MarkerDetector::new(dictionary, refinement)?;
        search_before_first(again, streams, intrinsics, &mut detector, &mut results)?;
    }
    Ok((results, truncated))
}

/// Where a marker was first found: its position in the detections and its corners there.
type FirstSeen = (usize, [Point2<f64>; 4]);

/// Looks for every marker, where it was first found, in the frames before that were searched
/// in windows only and lack it (beyond [`StreamSearch`]'s look-back: a marker the detector
/// finds only now and then, first in a frame searched in windows). Reads the take (`sets`)
/// again only as far as such frames go.
fn search_before_first(
    sets: FrameSets,
    streams: &[String],
    intrinsics: &[Option<CameraIntrinsics>],
    detector: &mut MarkerDetector,
    results: &mut [SetDetections],
) -> Result<(), AnnotateError> {
    // Per stream, each marker's first position in `results` and corners there.
    let mut first: Vec<BTreeMap<u32, FirstSeen>> = vec![BTreeMap::new(); streams.len()];
    for (p, set) in results.iter().enumerate() {
        for (s, view) in set.cameras.iter().enumerate() {
            for m in view.iter().flat_map(|v| &v.markers) {
                first[s].entry(m.id).or_insert((p, m.corners_px));
            }
        }
    }
    // The frame sets before a marker's first beyond the look-back, which searched the last
    // `LOOK_BACK_FRAMES` before it around where it was found.
    let beyond = |p: usize| p.saturating_sub(LOOK_BACK_FRAMES);
    // Where there is something to look for: a frame searched in windows only before those.
    let unsearched_before = |p: usize, s: usize| {
        results[..p]
            .iter()
            .any(|set| set.cameras[s].as_ref().is_some_and(|v| !v.searched_whole))
    };
    let Some(last) = first
        .iter()
        .enumerate()
        .flat_map(|(s, f)| f.values().map(move |(p, _)| (s, beyond(*p))))
        .filter(|(s, p)| unsearched_before(*p, *s))
        .map(|(_, p)| results[p].index)
        .max()
    else {
        return Ok(());
    };
    for set in sets {
        let set = set?;
        if set.index >= last {
            break;
        }
        let Ok(p) = results.binary_search_by_key(&set.index, |r| r.index) else {
            continue;
        };
        for (s, name) in streams.iter().enumerate() {
            let Some(view) = results[p].cameras[s].as_mut() else {
                continue;
            };
            let Some(frame) = set.frames.get(name).filter(|f| f.kind == StreamKind::Color) else {
                continue;
            };
            if view.searched_whole {
                continue;
            }
            let (width, height) = frame.image.size();
            let (width, height) = (width as usize, height as usize);
            let wanted: Vec<(u32, PixelWindow)> = first[s]
                .iter()
                .filter(|(id, (q, _))| p < beyond(*q) && !view.markers.iter().any(|m| m.id == **id))
                .filter_map(|(id, (_, c))| Some((*id, window_for(c, None, width, height)?)))
                .collect();
            if wanted.is_empty() {
                continue;
            }
            let windows = merged(wanted.iter().map(|(_, w)| *w).collect());
            let intrinsics = intrinsics.get(s).and_then(Option::as_ref);
            for hit in detector.detect(&frame.image, intrinsics, Search::Windows(&windows))? {
                if wanted.iter().any(|(id, _)| *id == hit.id)
                    && !view.markers.iter().any(|m| m.id == hit.id)
                {
                    let at = view.markers.partition_point(|m| m.id < hit.id);
                    view.markers.insert(at, hit);
                }
            }
        }
    }
    Ok(())
}

/// What a camera's thread found in one frame set: the stream's position in the stream list,
/// the set's index and the view (`None` where the set has no colour frame of the stream).
type StreamFound = (usize, (usize, Option<CameraView>));

/// Frames a marker that appears is looked for backwards, at most.
const LOOK_BACK_FRAMES: usize = 32;

/// Where a marker was last seen: the frame (counted in the stream), its corners and its
/// corners in the frame before that, where it was seen there too.
type LastSeen = (usize, [Point2<f64>; 4], Option<[Point2<f64>; 4]>);

/// A frame of one stream that may still gain markers looked for backwards.
struct Slot {
    set: Arc<FrameSet>,
    /// The stream's frame's timestamp, where the set has one.
    timestamp_ns: Option<u64>,
    /// Whether it follows the slot before without a frame set skipped.
    follows: bool,
    /// `None` where the set has no colour frame of the stream.
    found: Option<Vec<Detected>>,
    /// The window each id was looked for in; `None`: searched whole.
    searched: Option<BTreeMap<u32, PixelWindow>>,
}

/// The markers in one colour stream's frames, pushed in order. Every `full_frame_every`-th
/// frame, and every one that does not follow a frame of the stream, is searched whole; the
/// others only in windows around where each marker seen so far was last seen and where its
/// velocity takes it ([`window_for`]). A marker found that the frame before lacks is then
/// looked for backwards, up to [`LOOK_BACK_FRAMES`], in every frame not yet searched for it
/// where it would now be, in a window around where it was found after. [`search_before_first`]
/// covers what lies beyond the look-back.
struct StreamSearch {
    every: usize,
    /// Frames pushed.
    pushed: usize,
    slots: VecDeque<Slot>,
    recent: BTreeMap<u32, LastSeen>,
}

impl StreamSearch {
    fn new(full_frame_every: usize) -> Self {
        Self {
            every: full_frame_every.max(1),
            pushed: 0,
            slots: VecDeque::new(),
            recent: BTreeMap::new(),
        }
    }

    /// Searches `set`'s frame of stream `name`; returns the frames that can gain no more
    /// markers, as (set index, view).
    fn push(
        &mut self,
        detector: &mut MarkerDetector,
        set: Arc<FrameSet>,
        name: &str,
        intrinsics: Option<&CameraIntrinsics>,
    ) -> Result<Vec<(usize, Option<CameraView>)>, AnnotateError> {
        // `done` keeps the frames of the look-back, so the last one pushed is still held.
        let follows = self
            .slots
            .back()
            .is_some_and(|l| l.set.index + 1 == set.index);
        let k = self.pushed;
        self.pushed += 1;
        let frame = set.frames.get(name).filter(|f| f.kind == StreamKind::Color);
        let Some((image, timestamp_ns)) = frame.map(|f| (&f.image, f.timestamp_ns)) else {
            self.slots.push_back(Slot {
                set,
                timestamp_ns: None,
                follows,
                found: None,
                searched: None,
            });
            return Ok(self.done(false));
        };
        let (width, height) = image.size();
        let (width, height) = (width as usize, height as usize);
        let previous = self
            .slots
            .back()
            .filter(|_| follows)
            .and_then(|s| s.found.as_ref());
        let (found, searched) = if k.is_multiple_of(self.every) || previous.is_none() {
            (detector.detect(image, intrinsics, Search::Frame)?, None)
        } else {
            let mut ids = BTreeMap::new();
            for (id, (f, now, before)) in &self.recent {
                let ahead = before.map(|b| (b, k - f));
                if let Some(w) = window_for(now, ahead, width, height) {
                    ids.insert(*id, w);
                }
            }
            let windows = merged(ids.values().copied().collect());
            let found = detector.detect(image, intrinsics, Search::Windows(&windows))?;
            (found, Some(ids))
        };
        let newcomers: Vec<Detected> = match previous {
            Some(previous) => found
                .iter()
                .filter(|m| !previous.iter().any(|p| p.id == m.id))
                .copied()
                .collect(),
            None => Vec::new(),
        };
        for m in &found {
            let before = self
                .recent
                .get(&m.id)
                .filter(|(f, ..)| follows && *f + 1 == k)
                .map(|(_, c, _)| *c);
            self.recent.insert(m.id, (k, m.corners_px, before));
        }
        self.slots.push_back(Slot {
            set: Arc::clone(&set),
            timestamp_ns: Some(timestamp_ns),
            follows,
            found: Some(found),
            searched,
        });
        for m in newcomers {
            self.look_back(detector, &m, name, intrinsics, width, height)?;
        }
        Ok(self.done(false))
    }

    /// Looks for `m`, found in the newest frame, in the frames before it.
    fn look_back(
        &mut self,
        detector: &mut MarkerDetector,
        m: &Detected,
        name: &str,
        intrinsics: Option<&CameraIntrinsics>,
        width: usize,
        height: usize,
    ) -> Result<(), AnnotateError> {
        // From where it was found after; with its velocity while it is found frame after frame.
        let (mut next, mut after) = (m.corners_px, None);
        let newest = self.slots.len() - 1;
        for u in (newest.saturating_sub(LOOK_BACK_FRAMES)..newest).rev() {
            if !self.slots[u + 1].follows {
                break;
            }
            let slot = &mut self.slots[u];
            let image = slot
                .set
                .frames
                .get(name)
                .filter(|f| f.kind == StreamKind::Color)
                .map(|f| &f.image);
            let (Some(image), Some(found)) = (image, slot.found.as_mut()) else {
                break;
            };
            if found.iter().any(|d| d.id == m.id) {
                break;
            }
            let Some(ids) = slot.searched.as_mut() else {
                after = None;
                continue;
            };
            let Some(window) = window_for(&next, after.map(|a| (a, 1)), width, height) else {
                break;
            };
            // Looked for there already, in a window that held where it is now expected.
            if ids
                .get(&m.id)
                .is_some_and(|w| w.holds(&next, width, height))
            {
                after = None;
                continue;
            }
            ids.insert(m.id, window);
            let hit = detector
                .detect(image, intrinsics, Search::Windows(&[window]))?
                .into_iter()
                .find(|d| d.id == m.id);
            match hit {
                Some(hit) => {
                    let at = found.partition_point(|d| d.id < hit.id);
                    found.insert(at, hit);
                    (next, after) = (hit.corners_px, Some(next));
                }
                None => after = None,
            }
        }
        Ok(())
    }

    /// Takes the frames out that can gain no more markers (all of them at the `end`).
    fn done(&mut self, end: bool) -> Vec<(usize, Option<CameraView>)> {
        let keep = if end { 0 } else { LOOK_BACK_FRAMES };
        let mut out = Vec::new();
        while self.slots.len() > keep {
            let Some(slot) = self.slots.pop_front() else {
                break;
            };
            let view = slot
                .found
                .zip(slot.timestamp_ns)
                .map(|(markers, timestamp_ns)| CameraView {
                    timestamp_ns,
                    markers,
                    searched_whole: slot.searched.is_none(),
                });
            out.push((slot.set.index, view));
        }
        out
    }

    /// The frames still held.
    fn finish(mut self) -> Vec<(usize, Option<CameraView>)> {
        self.done(true)
    }
}

// ---------------------------------------------------------------------------------------------
// Geometry: projection, planar solutions, pose refinement
// ---------------------------------------------------------------------------------------------

/// Corners of a marker of side `side_m` in its frame, in detection order.
fn marker_corners_m(side_m: f64) -> [Point3<f64>; 4] {
    let h = side_m / 2.0;
    [
        Point3::new(-h, h, 0.0),
        Point3::new(h, h, 0.0),
        Point3::new(h, -h, 0.0),
        Point3::new(-h, -h, 0.0),
    ]
}

/// Pixel of a camera-frame point and its 2×3 Jacobian; `None` at or behind the camera plane.
pub(crate) fn project_with_jacobian(
    k: &CameraIntrinsics,
    p: &Point3<f64>,
) -> Option<(Point2<f64>, Matrix2x3<f64>)> {
    if p.z <= 1e-6 {
        return None;
    }
    let iz = 1.0 / p.z;
    let n = nalgebra::Vector2::new(p.x * iz, p.y * iz);
    let dn_dp = Matrix2x3::new(iz, 0.0, -n.x * iz, 0.0, iz, -n.y * iz);
    let d = k.distortion.distort(n);
    let jd = k.distortion.jacobian(n);
    let jd = nalgebra::Matrix2::new(
        k.fx * jd[(0, 0)],
        k.fx * jd[(0, 1)],
        k.fy * jd[(1, 0)],
        k.fy * jd[(1, 1)],
    );
    Some((
        Point2::new(k.fx * d.x + k.cx, k.fy * d.y + k.cy),
        jd * dn_dp,
    ))
}

/// The rigid motion `exp(δ)` of a 6-vector `(ω, v)`: rotation by the Rodrigues vector `ω`,
/// then translation `v` (first-order, which is all the solver and the motion model need).
pub(crate) fn small_motion(delta: &Vector6<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(delta[3], delta[4], delta[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2])),
    )
}

/// One marker view as a term of a pose fit: the corners `points_m` (marker frame) map to
/// pixels through `left · X · right`, with `X` the unknown.
#[derive(Debug, Clone, Copy)]
struct Term {
    intrinsics: CameraIntrinsics,
    left: Isometry3<f64>,
    right: Isometry3<f64>,
    points_m: [Point3<f64>; 4],
    pixels_px: [Point2<f64>; 4],
}

/// Penalty per corner that falls behind a camera, px².
const BEHIND_PX2: f64 = 1e8;

impl Term {
    /// Sum of squared corner residuals, px².
    fn cost(&self, x: &Isometry3<f64>) -> f64 {
        let chain = self.left * x * self.right;
        self.points_m
            .iter()
            .zip(&self.pixels_px)
            .map(|(p, px)| match self.intrinsics.project(&(chain * p)) {
                Some(q) => (q - px).norm_squared(),
                None => BEHIND_PX2,
            })
            .sum()
    }

    /// RMS corner residual, px.
    fn rms_px(&self, x: &Isometry3<f64>) -> f64 {
        (self.cost(x) / 4.0).sqrt()
    }

    /// Cost with every corner's squared residual truncated at `cap_px2`.
    fn truncated_cost(&self, x: &Isometry3<f64>, cap_px2: f64) -> f64 {
        let chain = self.left * x * self.right;
        self.points_m
            .iter()
            .zip(&self.pixels_px)
            .map(|(p, px)| match self.intrinsics.project(&(chain * p)) {
                Some(q) => (q - px).norm_squared().min(cap_px2),
                None => cap_px2,
            })
            .sum()
    }

    /// Adds this term's normal equations for the right perturbation `X·exp(δ)`.
    fn accumulate(&self, x: &Isometry3<f64>, jtj: &mut Matrix6<f64>, jtr: &mut Vector6<f64>) {
        let left_x = self.left * x;
        let r_lx: Matrix3<f64> = left_x.rotation.to_rotation_matrix().into_inner();
        for (p, px) in self.points_m.iter().zip(&self.pixels_px) {
            let q = self.right * p;
            let p_cam = left_x * q;
            let Some((proj, jp)) = project_with_jacobian(&self.intrinsics, &p_cam) else {
                continue;
            };
            let r = proj - px;
            // d p_cam / d ω = −R·[q]×, d p_cam / d v = R.
            let dp_dw = -r_lx * q.coords.cross_matrix();
            let mut j = nalgebra::Matrix2x6::zeros();
            j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(jp * dp_dw));
            j.fixed_view_mut::<2, 3>(0, 3).copy_from(&(jp * r_lx));
            *jtj += j.transpose() * j;
            *jtr += j.transpose() * r;
        }
    }
}

/// Levenberg–Marquardt over `X` for the active terms.
fn refine(x0: &Isometry3<f64>, terms: &[Term], active: &[bool]) -> Isometry3<f64> {
    let total = |x: &Isometry3<f64>| -> f64 {
        terms
            .iter()
            .zip(active)
            .filter(|(_, a)| **a)
            .map(|(t, _)| t.cost(x))
            .sum()
    };
    let mut x = *x0;
    let mut cost = total(&x);
    let mut lambda = 1e-4;
    for _ in 0..40 {
        let mut jtj = Matrix6::zeros();
        let mut jtr = Vector6::zeros();
        for (t, _) in terms.iter().zip(active).filter(|(_, a)| **a) {
            t.accumulate(&x, &mut jtj, &mut jtr);
        }
        let mut improved = false;
        let mut step_norm = 0.0;
        for _ in 0..8 {
            let mut a = jtj;
            for i in 0..6 {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-9);
            }
            let Some(delta) = a.cholesky().map(|c| c.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = x * small_motion(&delta);
            let c = total(&candidate);
            if c < cost {
                x = candidate;
                step_norm = delta.norm();
                let gain = cost - c;
                cost = c;
                lambda = (lambda * 0.3).max(1e-9);
                improved = gain > 1e-12 * cost.max(1e-12);
                break;
            }
            lambda *= 10.0;
        }
        if !improved || step_norm < 1e-12 {
            break;
        }
    }
    x
}

/// A robust pose fit: the pose, which terms it kept, the RMS over their corners and how well
/// they pin the pose (set for the fit a frame set keeps).
#[derive(Debug, Clone)]
struct Fit {
    x: Isometry3<f64>,
    kept: Vec<bool>,
    rms_px: f64,
    sigma_per_px: Option<PoseSigma>,
    rejected: usize,
}

/// [`PoseSigma`] of the pose `x` from the active terms; `None` where they do not pin it.
fn pose_sigma_per_px(x: &Isometry3<f64>, terms: &[Term], active: &[bool]) -> Option<PoseSigma> {
    let mut jtj = Matrix6::zeros();
    let mut jtr = Vector6::zeros();
    for (t, _) in terms.iter().zip(active).filter(|(_, a)| **a) {
        t.accumulate(x, &mut jtj, &mut jtr);
    }
    let covariance = jtj.cholesky()?.inverse();
    let part = |i: usize| {
        (covariance[(i, i)] + covariance[(i + 1, i + 1)] + covariance[(i + 2, i + 2)])
            .max(0.0)
            .sqrt()
    };
    let sigma = PoseSigma {
        rotation_rad: part(0),
        translation_m: part(3),
        covariance: Some(covariance),
    };
    (sigma.rotation_rad.is_finite() && sigma.translation_m.is_finite()).then_some(sigma)
}

/// Refines from `x0`, then drops the worst term while its RMS exceeds `max_px` and refits.
/// `None` when no term is left within `max_px`.
fn robust_fit(x0: &Isometry3<f64>, terms: &[Term], max_px: f64) -> Option<Fit> {
    let mut active = vec![true; terms.len()];
    let mut x = *x0;
    let mut rejected = 0;
    loop {
        x = refine(&x, terms, &active);
        let worst = terms
            .iter()
            .enumerate()
            .filter(|(i, _)| active[*i])
            .map(|(i, t)| (i, t.rms_px(&x)))
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        if worst.1 <= max_px {
            break;
        }
        active[worst.0] = false;
        rejected += 1;
        if !active.iter().any(|a| *a) {
            return None;
        }
    }
    let (sum, n) = terms
        .iter()
        .zip(&active)
        .filter(|(_, a)| **a)
        .fold((0.0, 0usize), |(s, n), (t, _)| (s + t.cost(&x), n + 4));
    let rms_px = (sum / n.max(1) as f64).sqrt();
    rms_px.is_finite().then_some(Fit {
        x,
        kept: active,
        rms_px,
        sigma_per_px: None,
        rejected,
    })
}

/// Both planar solutions of one marker view, `camera_from_marker` with their reprojection
/// RMS, lower error first.
fn planar_solutions(
    k_mat: &Mat,
    dist: &Mat,
    side_m: f64,
    corners_px: &[Point2<f64>; 4],
) -> Result<Vec<(Isometry3<f64>, f64)>, AnnotateError> {
    let object: Vector<Point3d> = marker_corners_m(side_m)
        .iter()
        .map(|p| Point3d::new(p.x, p.y, p.z))
        .collect();
    let image: Vector<Point2d> = corners_px.iter().map(|p| Point2d::new(p.x, p.y)).collect();
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let mut errors = Mat::default();
    let n = opencv::calib3d::solve_pnp_generic(
        &object,
        &image,
        k_mat,
        dist,
        &mut rvecs,
        &mut tvecs,
        false,
        opencv::calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
        &Mat::default(),
        &Mat::default(),
        &mut errors,
    )
    .map_err(cv(
        "solving a marker's planar pose (solvePnPGeneric, IPPE square)",
    ))?;
    let errors = mat_f64(&errors)?;
    let mut out = Vec::new();
    for i in 0..usize::try_from(n).unwrap_or(0).min(rvecs.len()) {
        let r = mat_f64(&rvecs.get(i).map_err(cv("reading a planar solution"))?)?;
        let t = mat_f64(&tvecs.get(i).map_err(cv("reading a planar solution"))?)?;
        if r.len() < 3 || t.len() < 3 {
            continue;
        }
        let pose = Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2])),
        );
        let err = errors.get(i).copied().unwrap_or(f64::INFINITY);
        if pose.translation.vector.iter().all(|v| v.is_finite()) && t[2] > 0.0 {
            out.push((pose, err));
        }
    }
    out.sort_by(|a, b| a.1.total_cmp(&b.1));
    Ok(out)
}

/// The values of a small matrix as `f64`, row-major.
fn mat_f64(m: &Mat) -> Result<Vec<f64>, AnnotateError> {
    if m.empty() {
        return Ok(Vec::new());
    }
    let mut d = Mat::default();
    m.convert_to(&mut d, opencv::core::CV_64F, 1.0, 0.0)
        .map_err(cv("converting a matrix"))?;
    let d = if d.is_continuous() {
        d
    } else {
        d.try_clone().map_err(cv("copying a matrix"))?
    };
    Ok(d.data_typed::<f64>()
        .map_err(cv("reading a matrix"))?
        .to_vec())
}

fn cv_camera(k: &CameraIntrinsics) -> Result<(Mat, Mat), AnnotateError> {
    let km = Mat::from_slice_2d(&[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        .map_err(cv("making a camera matrix"))?;
    let d = Mat::from_slice(&k.distortion.to_array())
        .map_err(cv("making distortion coefficients"))?
        .try_clone()
        .map_err(cv("making distortion coefficients"))?;
    Ok((km, d))
}

/// Rotation angle (rad) and translation distance (m) between two isometries.
fn pose_distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        a.rotation.angle_to(&b.rotation),
        (a.translation.vector - b.translation.vector).norm(),
    )
}

/// The mean of isometries: normalised sum of sign-aligned quaternions, mean translation.
pub(crate) fn mean_pose(poses: &[Isometry3<f64>]) -> Option<Isometry3<f64>> {
    let first = poses.first()?;
    let mut q = nalgebra::Vector4::zeros();
    let mut t = Vector3::zeros();
    for p in poses {
        let c = p.rotation.coords;
        q += if c.dot(&first.rotation.coords) < 0.0 {
            -c
        } else {
            c
        };
        t += p.translation.vector;
    }
    let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q));
    Some(Isometry3::from_parts(
        Translation3::from(t / poses.len() as f64),
        rotation,
    ))
}

// ---------------------------------------------------------------------------------------------
// Tracking of one link
// ---------------------------------------------------------------------------------------------

/// A colour camera of the rig.
#[derive(Debug, Clone)]
struct ColourCamera {
    name: String,
    intrinsics: CameraIntrinsics,
    camera_from_rig: Isometry3<f64>,
}

/// One marker view with its planar solutions.
#[derive(Debug, Clone)]
struct Observation {
    camera: usize,
    marker: u32,
    /// This view's time minus the frame set's reference time, seconds.
    offset_s: f64,
    corners_px: [Point2<f64>; 4],
    /// Whether the corners were re-measured from the edges (they carry no inset).
    refined: bool,
    /// `camera_from_marker`, lower reprojection error first.
    solutions: Vec<(Isometry3<f64>, f64)>,
}

/// The link's body velocity `(ω, v)` per second in the link frame:
/// `rig_from_link(t + τ) ≈ rig_from_link(t) · exp(τ·ξ)`.
type Velocity = Vector6<f64>;

struct LinkInput<'a> {
    name: &'a str,
    /// Marker id → side, in the description's order.
    markers: Vec<(u32, f64)>,
    /// Per frame set, its views of this link's markers.
    frames: Vec<Vec<Observation>>,
    /// Frame set times, seconds from the first.
    times_s: Vec<f64>,
    cameras: &'a [ColourCamera],
    max_px: f64,
}

struct LinkResult {
    rig_from_link: Vec<Option<Isometry3<f64>>>,
    rms_px: Vec<Option<f64>>,
    sigma_per_px: Vec<Option<PoseSigma>>,
    link_from_marker: BTreeMap<u32, Isometry3<f64>>,
    flips_corrected: usize,
    markers_rejected: usize,
    inset: Vec<InsetStats>,
    detached: Vec<DetachedResult>,
    warnings: Vec<String>,
}

/// A marker group of a link never seen together with the link's tracked markers.
struct DetachedResult {
    views: usize,
    group_from_marker: BTreeMap<u32, Isometry3<f64>>,
    rig_from_group: Vec<Option<Isometry3<f64>>>,
    rms_px: Vec<Option<f64>>,
    sigma_per_px: Vec<Option<PoseSigma>>,
}

/// Consensus of candidate relative poses: per co-observation a few candidates with their
/// reprojection cost (px), one of which is the constant truth. A hypothesis scores every
/// co-observation with its nearest agreeing candidate's cost, or a penalty where none agrees;
/// the lowest total wins. Moving markers settle it by agreement alone (the wrong combinations
/// drift from frame to frame); for a still link seen by one camera every combination agrees
/// with itself and the summed cost decides, which with edge-refined corners favours the true
/// planar solutions. Where a distinct hypothesis scores almost as well, the data cannot tell
/// them apart (a still pair of small markers in one camera: each marker's two planar
/// solutions reproduce its corners equally well) and the result says so.
fn consensus(samples: &[Vec<Candidate>]) -> Option<Consensus> {
    const MAX_ANGLE_RAD: f64 = 5.0 * std::f64::consts::PI / 180.0;
    const MAX_DIST_M: f64 = 0.03;
    /// Cost of a co-observation no candidate of which agrees, px.
    const MISS_PX: f64 = 8.0;
    let close = |a: &Isometry3<f64>, b: &Isometry3<f64>, scale: f64| {
        let (angle, dist) = pose_distance(a, b);
        angle < MAX_ANGLE_RAD * scale && dist < MAX_DIST_M * scale
    };
    let inliers = |h: &Isometry3<f64>, scale: f64| -> Vec<Isometry3<f64>> {
        samples
            .iter()
            .filter_map(|cands| {
                cands
                    .iter()
                    .filter(|c| close(&c.0, h, scale))
                    .min_by(|a, b| {
                        let da = pose_distance(&a.0, h);
                        let db = pose_distance(&b.0, h);
                        (da.0 + da.1).total_cmp(&(db.0 + db.1))
                    })
                    .map(|c| c.0)
            })
            .collect()
    };
    let step = (samples.len() / 60).max(1);
    let mut best: Option<(Isometry3<f64>, f64)> = None;
    let mut scored: Vec<(Isometry3<f64>, f64)> = Vec::new();
    for cands in samples.iter().step_by(step) {
        for (h, _) in cands {
            let score: f64 = samples
                .iter()
                .map(|c| {
                    c.iter()
                        .filter(|x| close(&x.0, h, 1.0))
                        .map(|x| x.1)
                        .fold(MISS_PX, f64::min)
                })
                .sum();
            scored.push((*h, score));
            if best.is_none_or(|(_, s)| score < s) {
                best = Some((*h, score));
            }
        }
    }
    let (mut h, best_score) = best?;
    // A distinct hypothesis (beyond twice the agreement tolerance) that agrees with almost as
    // many co-observations, or scores within 0.05 px per co-observation of the best.
    let agreeing = |x: &Isometry3<f64>| {
        samples
            .iter()
            .filter(|c| c.iter().any(|y| close(&y.0, x, 1.0)))
            .count()
    };
    let best_support = agreeing(&h);
    let ambiguous = scored.iter().any(|(x, score)| {
        !close(x, &h, 2.0)
            && (*score - best_score < 0.05 * samples.len() as f64
                || agreeing(x) * 5 >= best_support * 4)
    });
    for scale in [1.0, 0.5] {
        let set = inliers(&h, scale);
        if set.is_empty() {
            break;
        }
        h = mean_pose(&set)?;
    }
    let support = inliers(&h, 1.0).len();
    Some(Consensus {
        a_from_b: h,
        support,
        ambiguous,
    })
}

/// Co-observations that must agree on a pair's relative pose for it to tie the two markers.
const MIN_SUPPORT: usize = 3;

/// Share of a pair's co-observations that must agree on its relative pose. Low: two markers
/// of one link are rigidly tied, so agreement beyond chance is what counts, and small markers
/// seen at a slant agree within the tolerance in only a minority of views (a washing machine
/// door's 4.5 cm markers across its porthole: 62 of 422), while the planar flips' wrong
/// combinations drift apart as the link moves.
const MIN_SUPPORT_FRACTION: f64 = 0.1;

impl Consensus {
    /// Whether the relative pose ties a pair seen together `co_observations` times.
    fn ties(&self, co_observations: usize) -> bool {
        #[allow(clippy::cast_precision_loss)]
        let enough = self.support as f64 >= MIN_SUPPORT_FRACTION * co_observations as f64;
        self.support >= MIN_SUPPORT && enough
    }
}

/// A candidate relative pose `a_from_b` with its reprojection cost, px.
type Candidate = (Isometry3<f64>, f64);

/// The result of [`consensus`].
struct Consensus {
    /// The inlier mean.
    a_from_b: Isometry3<f64>,
    /// Co-observations that agree with it.
    support: usize,
    /// Whether a distinct relative pose explains the co-observations about as well.
    ambiguous: bool,
}

/// Views of two markers by different cameras further apart in time than this are not paired
/// for the constellation, seconds (the cameras are not synchronised; within a frame period's
/// few tens of milliseconds a moving link moves little, the consensus tolerates it and the
/// refinement compensates for it).
const MAX_CROSS_CAMERA_OFFSET_S: f64 = 0.04;

/// The link's marker groups (markers tied together by co-visibility), most views first, each
/// with `anchor_from_marker` for its members.
fn marker_groups(input: &LinkInput<'_>) -> (Vec<MarkerGroup>, Vec<String>) {
    let mut warnings = Vec::new();
    let mut views: BTreeMap<u32, usize> = BTreeMap::new();
    // (a, b) with a < b → per co-observation the candidate a_from_b.
    let mut pairs: BTreeMap<(u32, u32), Vec<Vec<Candidate>>> = BTreeMap::new();
    for obs in &input.frames {
        for o in obs {
            *views.entry(o.marker).or_default() += 1;
        }
        for (i, a) in obs.iter().enumerate() {
            for b in &obs[i + 1..] {
                // Two markers in one image, or in the two cameras' images of (nearly) one
                // instant: the rig's calibration ties them together, so markers that no single
                // camera sees together (one on a lid's front, one on its top) are still placed.
                if a.marker == b.marker
                    || (a.camera != b.camera
                        && (a.offset_s - b.offset_s).abs() > MAX_CROSS_CAMERA_OFFSET_S)
                {
                    continue;
                }
                let (a, b) = if a.marker < b.marker { (a, b) } else { (b, a) };
                let rig_from_camera_a = input.cameras[a.camera].camera_from_rig.inverse();
                let rig_from_camera_b = input.cameras[b.camera].camera_from_rig.inverse();
                let mut cands = Vec::with_capacity(4);
                for (ca, ea) in &a.solutions {
                    for (cb, eb) in &b.solutions {
                        let a_from_b =
                            (rig_from_camera_a * ca).inverse() * (rig_from_camera_b * cb);
                        cands.push((a_from_b, ea + eb));
                    }
                }
                pairs.entry((a.marker, b.marker)).or_default().push(cands);
            }
        }
    }
    let mut edges: BTreeMap<(u32, u32), (Isometry3<f64>, usize)> = BTreeMap::new();
    let mut ambiguous: BTreeSet<(u32, u32)> = BTreeSet::new();
    for (key, samples) in &pairs {
        if let Some(c) = consensus(samples)
            && c.ties(samples.len())
        {
            if c.ambiguous {
                ambiguous.insert(*key);
            }
            edges.insert(*key, (c.a_from_b, c.support));
        }
    }
    // Connected groups of seen markers, most views first.
    let seen: Vec<u32> = input
        .markers
        .iter()
        .map(|m| m.0)
        .filter(|id| views.contains_key(id))
        .collect();
    let mut group_of: BTreeMap<u32, usize> = BTreeMap::new();
    let mut members_of: Vec<Vec<u32>> = Vec::new();
    for &id in &seen {
        if group_of.contains_key(&id) {
            continue;
        }
        let g = members_of.len();
        let mut stack = vec![id];
        let mut members = Vec::new();
        group_of.insert(id, g);
        while let Some(m) = stack.pop() {
            members.push(m);
            for &(a, b) in edges.keys() {
                let other = if a == m {
                    b
                } else if b == m {
                    a
                } else {
                    continue;
                };
                if let std::collections::btree_map::Entry::Vacant(e) = group_of.entry(other) {
                    e.insert(g);
                    stack.push(other);
                }
            }
        }
        members_of.push(members);
    }
    let mut groups = Vec::with_capacity(members_of.len());
    for (g, members) in members_of.iter().enumerate() {
        // The group's anchor: its first listed marker.
        let Some(anchor) = seen.iter().copied().find(|id| group_of[id] == g) else {
            continue;
        };
        // Maximum spanning tree from the anchor (Prim).
        let mut placed: BTreeMap<u32, Isometry3<f64>> = BTreeMap::new();
        placed.insert(anchor, Isometry3::identity());
        loop {
            // (marker to place, anchor_from_marker, support, the edge used)
            type Step = (u32, Isometry3<f64>, usize, (u32, u32));
            let mut next: Option<Step> = None;
            for (&(a, b), (a_from_b, support)) in &edges {
                let (to, from_to) = match (placed.get(&a), placed.get(&b)) {
                    (Some(anchor_from_a), None) => (b, anchor_from_a * a_from_b),
                    (None, Some(anchor_from_b)) => (a, anchor_from_b * a_from_b.inverse()),
                    _ => continue,
                };
                if next.is_none_or(|(_, _, s, _)| *support > s) {
                    next = Some((to, from_to, *support, (a, b)));
                }
            }
            let Some((id, anchor_from_id, _, key)) = next else {
                break;
            };
            if ambiguous.contains(&key) {
                warnings.push(format!(
                    "link {:?}: the views of markers {} and {} fit two relative poses about \
                     equally well (small markers seen still or sliding without turning, whose \
                     planar solutions both explain their corners); the link's orientation may be \
                     off by a planar flip. Joints relative to a still link are unaffected",
                    input.name, key.0, key.1
                ));
            }
            placed.insert(id, anchor_from_id);
        }
        groups.push(MarkerGroup {
            anchor,
            placed,
            views: members.iter().map(|m| views[m]).sum(),
        });
    }
    // Most views first; on a tie, the group of the earlier listed marker.
    groups.sort_by_key(|g| std::cmp::Reverse(g.views));
    (groups, warnings)
}

/// A group of a link's markers tied together by co-visibility.
#[derive(Debug, Clone)]
struct MarkerGroup {
    /// The group's anchor: its first marker in the description's order.
    anchor: u32,
    /// `anchor_from_marker` of every member; the anchor's is the identity.
    placed: BTreeMap<u32, Isometry3<f64>>,
    /// Views of its members.
    views: usize,
}

/// The terms of one frame set's views of placed markers, each view predicted at its own time.
fn frame_terms(
    input: &LinkInput<'_>,
    observations: &[Observation],
    constellation: &BTreeMap<u32, Isometry3<f64>>,
    velocity: &Velocity,
) -> (Vec<Term>, Vec<usize>) {
    let mut terms = Vec::new();
    let mut index = Vec::new();
    for (i, o) in observations.iter().enumerate() {
        let Some(link_from_marker) = constellation.get(&o.marker) else {
            continue;
        };
        let Some(&(_, side_m)) = input.markers.iter().find(|m| m.0 == o.marker) else {
            continue;
        };
        let cam = &input.cameras[o.camera];
        terms.push(Term {
            intrinsics: cam.intrinsics,
            left: cam.camera_from_rig,
            right: small_motion(&(velocity * o.offset_s)) * link_from_marker,
            points_m: marker_corners_m(side_m),
            pixels_px: o.corners_px,
        });
        index.push(i);
    }
    (terms, index)
}

/// One pass over the frame sets: the fused pose of every frame set.
#[allow(clippy::too_many_arguments)]
fn pose_pass(
    input: &LinkInput<'_>,
    constellation: &BTreeMap<u32, Isometry3<f64>>,
    velocities: &[Velocity],
    previous_pass: &[Option<Isometry3<f64>>],
    max_px: f64,
    count: bool,
) -> (Vec<Option<Fit>>, usize, usize, Vec<InsetStats>) {
    /// How long a previous frame set's pose still serves as a prior, seconds.
    const PRIOR_S: f64 = 0.5;
    let cap_px2 = (4.0 * max_px.max(2.0)).powi(2);
    let mut fits: Vec<Option<Fit>> = Vec::with_capacity(input.frames.len());
    let mut last: Option<(f64, Isometry3<f64>)> = None;
    let mut flips = 0;
    let mut rejected = 0;
    let mut inset = vec![InsetStats::default(); input.cameras.len()];
    // Per frame set, in parallel: its terms and the fits from the starts its own views and the
    // last pass give. The prior, the pose chosen for the frame set before, is known only in
    // order; where it makes a start of its own, that fit is made below.
    let mut prepared: Vec<Option<PreparedFrame>> = input
        .frames
        .par_iter()
        .enumerate()
        .map(|(f, observations)| {
            let (terms, index) = frame_terms(input, observations, constellation, &velocities[f]);
            if terms.is_empty() {
                return None;
            }
            // Candidates: every planar solution of every view, (the prior,) the last pass's pose.
            let mut candidates: Vec<Isometry3<f64>> = Vec::new();
            for (t, &i) in terms.iter().zip(&index) {
                let o = &observations[i];
                let rig_from_camera = input.cameras[o.camera].camera_from_rig.inverse();
                for (camera_from_marker, _) in &o.solutions {
                    candidates.push(rig_from_camera * camera_from_marker * t.right.inverse());
                }
            }
            let solutions = candidates.len();
            candidates.extend(previous_pass.get(f).copied().flatten());
            let scored: Vec<(f64, Isometry3<f64>)> = candidates
                .iter()
                .map(|x| (truncated_cost(&terms, x, cap_px2), *x))
                .collect();
            let fits = distinct_starts(scored.clone())
                .into_iter()
                .map(|x| (x, robust_fit(&x, &terms, max_px)))
                .collect();
            Some(PreparedFrame {
                terms,
                index,
                scored,
                solutions,
                fits,
            })
        })
        .collect();
    for (f, (observations, frame)) in input.frames.iter().zip(&mut prepared).enumerate() {
        let Some(frame) = frame else {
            fits.push(None);
            continue;
        };
        let (terms, index) = (&frame.terms, &frame.index);
        let prior = last
            .filter(|(t, _)| input.times_s[f] - t <= PRIOR_S)
            .map(|(_, x)| x);
        let starts = match prior {
            Some(prior) => {
                let mut scored = frame.scored.clone();
                scored.insert(
                    frame.solutions,
                    (truncated_cost(terms, &prior, cap_px2), prior),
                );
                distinct_starts(scored)
            }
            None => frame.fits.iter().map(|(x, _)| *x).collect(),
        };
        let mut results: Vec<Fit> = starts
            .iter()
            .filter_map(
                |x| match frame.fits.iter_mut().find(|(y, _)| same_pose(x, y)) {
                    // The starts are distinct: each fit made above serves one of them at most.
                    Some((_, fit)) => fit.take(),
                    None => robust_fit(x, terms, max_px),
                },
            )
            .collect();
        // Most views kept, then lowest RMS.
        results.sort_by(|a, b| {
            let ka = a.kept.iter().filter(|k| **k).count();
            let kb = b.kept.iter().filter(|k| **k).count();
            kb.cmp(&ka).then(a.rms_px.total_cmp(&b.rms_px))
        });
        let mut chosen = results.first().cloned();
        // Equally good, distinct explanations (a planar flip nothing else settles): time decides.
        if let (Some(best), Some(prior)) = (&chosen, prior) {
            let kept = best.kept.iter().filter(|k| **k).count();
            let nearest = results
                .iter()
                .filter(|r| r.kept.iter().filter(|k| **k).count() == kept)
                .filter(|r| r.rms_px <= max_px.min(best.rms_px * 1.5 + 0.1))
                .min_by(|a, b| {
                    let da = pose_distance(&a.x, &prior);
                    let db = pose_distance(&b.x, &prior);
                    (da.0 + da.1).total_cmp(&(db.0 + db.1))
                })
                .cloned();
            if nearest.is_some() {
                chosen = nearest;
            }
        }
        if let Some(fit) = &chosen {
            last = Some((input.times_s[f], fit.x));
            if count {
                rejected += fit.rejected;
                let cameras_kept: BTreeSet<usize> = index
                    .iter()
                    .zip(&fit.kept)
                    .filter(|(_, k)| **k)
                    .map(|(&i, _)| observations[i].camera)
                    .collect();
                if cameras_kept.len() >= 2 {
                    for ((t, &i), kept) in terms.iter().zip(index).zip(&fit.kept) {
                        if *kept && !observations[i].refined {
                            inset[observations[i].camera].add(t, &fit.x);
                        }
                    }
                }
                for ((t, &i), kept) in terms.iter().zip(index).zip(&fit.kept) {
                    let o = &observations[i];
                    if !kept || o.solutions.len() < 2 {
                        continue;
                    }
                    let camera_from_marker = t.left * fit.x * t.right;
                    let d0 = pose_distance(&camera_from_marker, &o.solutions[0].0);
                    let d1 = pose_distance(&camera_from_marker, &o.solutions[1].0);
                    let apart = pose_distance(&o.solutions[0].0, &o.solutions[1].0).0;
                    if apart > 2f64.to_radians() && d1.0 < d0.0 {
                        flips += 1;
                    }
                }
            }
        }
        fits.push(chosen);
    }
    // Only the fits kept need their sigmas.
    fits.par_iter_mut().zip(&prepared).for_each(|(fit, frame)| {
        if let (Some(fit), Some(frame)) = (fit, frame) {
            fit.sigma_per_px = pose_sigma_per_px(&fit.x, &frame.terms, &fit.kept);
        }
    });
    (fits, flips, rejected, inset)
}

/// One frame set of a [`pose_pass`], made ready in parallel with the others.
struct PreparedFrame {
    terms: Vec<Term>,
    /// Per term, its observation.
    index: Vec<usize>,
    /// The candidate starts but the prior, with their costs: the planar solutions, then the
    /// last pass's pose.
    scored: Vec<(f64, Isometry3<f64>)>,
    /// How many of `scored` are planar solutions (the prior goes after them).
    solutions: usize,
    /// The fits from the starts `scored` gives without the prior.
    fits: Vec<(Isometry3<f64>, Option<Fit>)>,
}

/// Sum of the terms' truncated costs at `x`, px².
fn truncated_cost(terms: &[Term], x: &Isometry3<f64>, cap_px2: f64) -> f64 {
    terms.iter().map(|t| t.truncated_cost(x, cap_px2)).sum()
}

/// Up to three starts for the pose fit: the candidates in order of cost (ties in their given
/// order), each at least 1° or 5 mm from those before.
fn distinct_starts(mut scored: Vec<(f64, Isometry3<f64>)>) -> Vec<Isometry3<f64>> {
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut starts: Vec<Isometry3<f64>> = Vec::new();
    for (_, x) in &scored {
        if starts.iter().all(|s| {
            let (angle, dist) = pose_distance(s, x);
            angle > 1f64.to_radians() || dist > 0.005
        }) {
            starts.push(*x);
            if starts.len() == 3 {
                break;
            }
        }
    }
    starts
}

/// Whether two poses are the same numbers, bit for bit (a start whose fit is already made).
fn same_pose(a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
    let bits = |x: &Isometry3<f64>| {
        let (t, q) = (x.translation.vector, x.rotation.coords);
        [t.x, t.y, t.z, q.x, q.y, q.z, q.w].map(f64::to_bits)
    };
    bits(a) == bits(b)
}

/// Least-squares statistics of the corner inset: how far (px) the detected black square's
/// edges lie inside the edges the fused pose predicts. Blur and the camera's non-linear
/// response make a detector see a dark square slightly smaller than it is (~0.2 px per edge),
/// which a single view explains by a wrong distance (~1.5% of it for a 5 cm marker at 1.5 m).
/// Only views fused with another camera's observe it; see [`corner_outward`].
#[derive(Debug, Clone, Copy, Default)]
struct InsetStats {
    /// Σ residual · unit-inset displacement.
    num: f64,
    /// Σ |unit-inset displacement|².
    den: f64,
    /// Corners.
    corners: usize,
}

impl InsetStats {
    fn add(&mut self, term: &Term, x: &Isometry3<f64>) {
        let chain = term.left * x * term.right;
        let outward = corner_outward(&term.pixels_px);
        for ((p, px), d) in term.points_m.iter().zip(&term.pixels_px).zip(&outward) {
            if let Some(q) = term.intrinsics.project(&(chain * p)) {
                let r = q - px;
                self.num += r.dot(d);
                self.den += d.norm_squared();
                self.corners += 1;
            }
        }
    }

    fn merge(&mut self, other: &Self) {
        self.num += other.num;
        self.den += other.den;
        self.corners += other.corners;
    }

    /// The inset in px, where enough corners observe it.
    fn estimate_px(&self) -> Option<f64> {
        (self.corners >= 32 && self.den > 0.0).then(|| self.num / self.den)
    }
}

/// Per corner of a detected quad, the displacement that moves both of its edges outwards by
/// 1 px (for a square seen head-on, √2 px along the diagonal).
fn corner_outward(corners_px: &[Point2<f64>; 4]) -> [nalgebra::Vector2<f64>; 4] {
    let centre = Point2::from(
        corners_px
            .iter()
            .map(|p| p.coords)
            .sum::<nalgebra::Vector2<f64>>()
            / 4.0,
    );
    let normal = |a: &Point2<f64>, b: &Point2<f64>| {
        let e = b - a;
        let n = nalgebra::Vector2::new(e.y, -e.x).normalize();
        if n.dot(&(a - centre)) < 0.0 { -n } else { n }
    };
    let mut out = [nalgebra::Vector2::zeros(); 4];
    for k in 0..4 {
        let c = &corners_px[k];
        let n1 = normal(c, &corners_px[(k + 1) % 4]);
        let n2 = normal(&corners_px[(k + 3) % 4], c);
        let m = nalgebra::Matrix2::new(n1.x, n1.y, n2.x, n2.y);
        out[k] = m.try_inverse().map_or_else(
            || (c - centre).normalize(),
            |inv| inv * nalgebra::Vector2::new(1.0, 1.0),
        );
    }
    out
}

/// Body velocities from a pass's poses: central differences where both neighbours have a
/// pose, one-sided at the ends of a run, zero for an isolated frame set.
fn velocities(poses: &[Option<Isometry3<f64>>], times_s: &[f64]) -> Vec<Velocity> {
    /// Neighbours further apart than this give no velocity, seconds.
    const MAX_GAP_S: f64 = 0.25;
    let rate = |a: usize, b: usize| -> Option<Velocity> {
        let (pa, pb) = (poses[a]?, poses[b]?);
        let dt = times_s[b] - times_s[a];
        if dt <= 0.0 || dt > 2.0 * MAX_GAP_S {
            return None;
        }
        let d = pa.inverse() * pb;
        let w = d.rotation.scaled_axis() / dt;
        let v = d.translation.vector / dt;
        Some(Vector6::new(w.x, w.y, w.z, v.x, v.y, v.z))
    };
    (0..poses.len())
        .map(|f| {
            if poses[f].is_none() {
                return Velocity::zeros();
            }
            let prev = f.checked_sub(1);
            let next = (f + 1 < poses.len()).then_some(f + 1);
            prev.zip(next)
                .and_then(|(p, n)| rate(p, n))
                .or_else(|| prev.and_then(|p| rate(p, f)))
                .or_else(|| next.and_then(|n| rate(f, n)))
                .unwrap_or_else(Velocity::zeros)
        })
        .collect()
}

/// Refits the `link_from_marker` of every marker but `anchor` (of all where `None`) over all
/// its views in the frame sets with a link pose (`rig_from_link`), those poses fixed.
fn refine_constellation(
    input: &LinkInput<'_>,
    constellation: &mut BTreeMap<u32, Isometry3<f64>>,
    anchor: Option<u32>,
    rig_from_link: &[Option<Isometry3<f64>>],
    velocities: &[Velocity],
) {
    let ids: Vec<u32> = constellation.keys().copied().collect();
    for id in ids {
        if Some(id) == anchor {
            continue;
        }
        let Some(&(_, side_m)) = input.markers.iter().find(|m| m.0 == id) else {
            continue;
        };
        let mut terms = Vec::new();
        for (f, observations) in input.frames.iter().enumerate() {
            let Some(x) = &rig_from_link[f] else { continue };
            for o in observations.iter().filter(|o| o.marker == id) {
                let cam = &input.cameras[o.camera];
                terms.push(Term {
                    intrinsics: cam.intrinsics,
                    left: cam.camera_from_rig * x * small_motion(&(velocities[f] * o.offset_s)),
                    right: Isometry3::identity(),
                    points_m: marker_corners_m(side_m),
                    pixels_px: o.corners_px,
                });
            }
        }
        if terms.len() < 2 {
            continue;
        }
        if let Some(fit) = robust_fit(&constellation[&id], &terms, input.max_px) {
            // Keep the estimate only where most views agree with it.
            if fit.kept.iter().filter(|k| **k).count() * 2 >= terms.len() {
                constellation.insert(id, fit.x);
            }
        }
    }
}

/// Rounds of constellation refinement and pose passes per link.
const ROUNDS: usize = 4;

/// The pose fits of one constellation after the refinement rounds.
struct Tracked {
    fits: Vec<Option<Fit>>,
    flips: usize,
    rejected: usize,
    inset: Vec<InsetStats>,
}

impl Tracked {
    fn poses(&self) -> Vec<Option<Isometry3<f64>>> {
        self.fits.iter().map(|f| f.as_ref().map(|f| f.x)).collect()
    }

    fn sigmas_per_px(&self) -> Vec<Option<PoseSigma>> {
        self.fits
            .iter()
            .map(|f| f.as_ref().and_then(|f| f.sigma_per_px))
            .collect()
    }
}

/// Tracks one constellation: a pass without motion compensation, then [`ROUNDS`] of
/// constellation refinement and pose passes.
fn track_constellation(
    input: &LinkInput<'_>,
    constellation: &mut BTreeMap<u32, Isometry3<f64>>,
    anchor: u32,
) -> Tracked {
    let n = input.frames.len();
    // Pass 1 without motion compensation, with a loose threshold (views of a moving link by a
    // camera whose clock is off disagree by a few pixels until velocities are known).
    let zero = vec![Velocity::zeros(); n];
    let (mut fits, _, _, _) = pose_pass(
        input,
        constellation,
        &zero,
        &vec![None; n],
        4.0 * input.max_px,
        false,
    );
    let mut flips = 0;
    let mut rejected = 0;
    let mut inset = Vec::new();
    for round in 0..ROUNDS {
        let poses: Vec<Option<Isometry3<f64>>> =
            fits.iter().map(|f| f.as_ref().map(|f| f.x)).collect();
        let vel = velocities(&poses, &input.times_s);
        refine_constellation(input, constellation, Some(anchor), &poses, &vel);
        let last = round + 1 == ROUNDS;
        let (f, fl, rj, ins) = pose_pass(input, constellation, &vel, &poses, input.max_px, last);
        fits = f;
        flips = fl;
        rejected = rj;
        inset = ins;
    }
    Tracked {
        fits,
        flips,
        rejected,
        inset,
    }
}

fn track_link(input: &LinkInput<'_>) -> LinkResult {
    let n = input.frames.len();
    let (groups, mut warnings) = marker_groups(input);
    let Some((main, others)) = groups.split_first() else {
        return LinkResult {
            rig_from_link: vec![None; n],
            rms_px: vec![None; n],
            sigma_per_px: vec![None; n],
            link_from_marker: BTreeMap::new(),
            flips_corrected: 0,
            markers_rejected: 0,
            inset: vec![InsetStats::default(); input.cameras.len()],
            detached: Vec::new(),
            warnings,
        };
    };
    let anchor = main.anchor;
    let mut constellation = main.placed.clone();
    let tracked = track_constellation(input, &mut constellation, anchor);
    // Groups never seen together with the link's markers: tracked on their own, so that the
    // joint fit can place them on the link (see `stitch`).
    let detached: Vec<DetachedResult> = others
        .iter()
        .map(|g| {
            let mut placed = g.placed.clone();
            let tracked = track_constellation(input, &mut placed, g.anchor);
            let poses = tracked.poses();
            DetachedResult {
                rms_px: tracked
                    .fits
                    .iter()
                    .map(|f| f.as_ref().map(|f| f.rms_px))
                    .collect(),
                sigma_per_px: tracked.sigmas_per_px(),
                views: g.views,
                group_from_marker: placed,
                rig_from_group: poses,
            }
        })
        .collect();
    for g in &detached {
        warnings.push(format!(
            "link {:?}: markers {:?} ({} views) are never seen together with marker {anchor}'s \
             group; they are tracked on their own",
            input.name,
            g.group_from_marker.keys().collect::<Vec<_>>(),
            g.views
        ));
    }
    LinkResult {
        rig_from_link: tracked.poses(),
        rms_px: tracked
            .fits
            .iter()
            .map(|f| f.as_ref().map(|f| f.rms_px))
            .collect(),
        sigma_per_px: tracked.sigmas_per_px(),
        link_from_marker: constellation,
        flips_corrected: tracked.flips,
        markers_rejected: tracked.rejected,
        inset: tracked.inset,
        detached,
        warnings,
    }
}

// ---------------------------------------------------------------------------------------------
// Inputs
// ---------------------------------------------------------------------------------------------

/// Marker id → (link index, side in metres).
type MarkerTable = BTreeMap<u32, (usize, f64)>;

/// Checks the description (valid, marker ids unique) and returns its dictionary and
/// id → (link, side).
fn check_object(
    object: &ObjectDescription,
) -> Result<(ArucoDictionary, MarkerTable), AnnotateError> {
    let mut marker_of: MarkerTable = BTreeMap::new();
    for (l, link) in object.links.iter().enumerate() {
        for m in &link.markers {
            if let Some((first, _)) = marker_of.insert(m.id, (l, m.side_m)) {
                return Err(AnnotateError::DuplicateMarkerId {
                    object_id: object.object_id.clone(),
                    id: m.id,
                    first_link: object.links[first].name.clone(),
                    second_link: link.name.clone(),
                });
            }
        }
    }
    object
        .validate()
        .map_err(|source| AnnotateError::InvalidObject {
            object_id: object.object_id.clone(),
            source,
        })?;
    let dictionary = ArucoDictionary::by_name(&object.dictionary).ok_or_else(|| {
        AnnotateError::InvalidObject {
            object_id: object.object_id.clone(),
            source: CaptureError::InvalidInput {
                what: format!("unknown marker dictionary {:?}", object.dictionary),
            },
        }
    })?;
    Ok((dictionary, marker_of))
}

/// The names of the take's colour streams, in its order.
fn colour_streams(take: &Take) -> Vec<String> {
    take.streams()
        .iter()
        .filter(|s| s.kind == StreamKind::Color)
        .map(|s| s.name.clone())
        .collect()
}

/// Checks the rig against the take and returns the colour cameras and the reference stream.
fn check_rig(
    take: &Take,
    rig: &Rig,
    options: &TrackOptions,
) -> Result<(Vec<ColourCamera>, String), AnnotateError> {
    let mismatch = |reason: String| AnnotateError::RigMismatch {
        rig_id: rig.id.clone(),
        reason,
        path: take.path().to_owned(),
    };
    rig.validate().map_err(|e| mismatch(e.to_string()))?;
    let take_uncalibrated = take
        .session()
        .extra
        .get(META_CALIBRATED)
        .is_some_and(|v| v == "false");
    if rig.id == NOMINAL_RIG_ID || (take_uncalibrated && rig == take.rig()) {
        return Err(AnnotateError::Uncalibrated {
            rig_id: rig.id.clone(),
            path: take.path().to_owned(),
        });
    }
    let mut cameras = Vec::new();
    for stream in take
        .streams()
        .iter()
        .filter(|s| s.kind == StreamKind::Color)
    {
        let cam = rig.camera(&stream.name).map_err(|_| {
            mismatch(format!(
                "the take's colour stream {:?} is not in the rig (rig streams: {})",
                stream.name,
                rig.cameras
                    .iter()
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?;
        if cam.kind != StreamKind::Color {
            return Err(mismatch(format!(
                "stream {:?} is a colour stream in the take but not in the rig",
                stream.name
            )));
        }
        if cam.intrinsics.size() != (stream.width, stream.height) {
            return Err(mismatch(format!(
                "stream {:?} has {}x{} images but the rig calibrates it at {}x{}",
                stream.name,
                stream.width,
                stream.height,
                cam.intrinsics.width_px,
                cam.intrinsics.height_px
            )));
        }
        cameras.push(ColourCamera {
            name: stream.name.clone(),
            intrinsics: cam.intrinsics,
            camera_from_rig: *cam.camera_from_rig.isometry(),
        });
    }
    if cameras.is_empty() {
        return Err(mismatch("the take has no colour stream".into()));
    }
    let reference = match &options.reference {
        Some(r) => r.clone(),
        None => rig
            .cameras
            .iter()
            .find(|c| c.kind == StreamKind::Depth && take.stream(&c.name).is_ok())
            .or_else(|| {
                rig.cameras
                    .iter()
                    .find(|c| c.kind == StreamKind::Color && take.stream(&c.name).is_ok())
            })
            .map(|c| c.name.clone())
            .ok_or_else(|| mismatch("no stream of the rig is in the take".into()))?,
    };
    rig.camera(&reference).map_err(|_| {
        mismatch(format!(
            "the reference stream {reference:?} is not in the rig"
        ))
    })?;
    take.stream(&reference)?;
    Ok((cameras, reference))
}

// ---------------------------------------------------------------------------------------------
// Public entry points
// ---------------------------------------------------------------------------------------------

/// Raw marker detection over a take, for benchmarks: decodes every frame set and runs the
/// tracker's ArUco detection (sub-pixel corners) in every colour stream of `rig`, in parallel,
/// and nothing else. Returns the number of frame sets.
pub fn detect_only(
    take: &Take,
    rig: &Rig,
    object: &ObjectDescription,
) -> Result<usize, AnnotateError> {
    let (dictionary, _) = check_object(object)?;
    let streams: Vec<String> = rig
        .cameras
        .iter()
        .filter(|c| c.kind == StreamKind::Color)
        .map(|c| c.name.clone())
        .collect();
    let intrinsics: Vec<Option<CameraIntrinsics>> = rig
        .cameras
        .iter()
        .filter(|c| c.kind == StreamKind::Color)
        .map(|c| Some(c.intrinsics))
        .collect();
    let reference = rig.cameras.first().map(|c| c.name.clone());
    let refinement = Refinement {
        edges: false,
        response: CameraResponse::Srgb,
        full_frame_every: 1,
    };
    let (sets, _) = detect_take(
        take,
        reference.as_deref(),
        &streams,
        &intrinsics,
        dictionary,
        refinement,
        &|_, _| {},
    )?;
    Ok(sets.len())
}

/// Tracks every link of `object` through `take`, with the calibrated `rig` (which must have the
/// take's colour streams at their image sizes). See the module documentation for the method.
///
/// `progress(done, total)` is called on the caller's thread as frame sets are detected.
///
/// # Errors
/// An uncalibrated rig ([`AnnotateError::Uncalibrated`]), a rig that does not fit the take
/// ([`AnnotateError::RigMismatch`]), an invalid description or duplicate marker ids, a take
/// that cannot be read, and a base link that is never seen ([`AnnotateError::BaseNeverSeen`]).
pub fn track_take(
    take: &Take,
    rig: &Rig,
    object: &ObjectDescription,
    options: &TrackOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<Tracking, AnnotateError> {
    if !(options.min_marker_px.is_finite()
        && options.min_marker_px >= 0.0
        && options.max_reprojection_px.is_finite()
        && options.max_reprojection_px > 0.0)
    {
        return Err(AnnotateError::InvalidOptions(format!(
            "min_marker_px {} must be ≥ 0 and max_reprojection_px {} > 0",
            options.min_marker_px, options.max_reprojection_px
        )));
    }
    if options.full_frame_every == 0 {
        return Err(AnnotateError::InvalidOptions(
            "full_frame_every must be at least 1 (1: search every frame whole)".into(),
        ));
    }
    let (dictionary, marker_of) = check_object(object)?;
    let (cameras, reference) = check_rig(take, rig, options)?;
    let reference_from_rig = *rig
        .camera(&reference)
        .map_err(|e| AnnotateError::RigMismatch {
            rig_id: rig.id.clone(),
            reason: e.to_string(),
            path: take.path().to_owned(),
        })?
        .camera_from_rig
        .isometry();
    let stream_names: Vec<String> = cameras.iter().map(|c| c.name.clone()).collect();
    let intrinsics: Vec<Option<CameraIntrinsics>> =
        cameras.iter().map(|c| Some(c.intrinsics)).collect();
    let refinement = Refinement {
        edges: options.edge_refinement,
        response: options.camera_response,
        full_frame_every: options.full_frame_every,
    };
    let (sets, truncated) = detect_take(
        take,
        Some(&reference),
        &stream_names,
        &intrinsics,
        dictionary,
        refinement,
        progress,
    )?;
    let mut warnings: Vec<String> = truncated.into_iter().collect();

    // Visibility and unknown ids.
    let n_links = object.links.len();
    let mut seen_by: Vec<BTreeMap<String, usize>> = vec![BTreeMap::new(); n_links];
    let mut unknown: BTreeMap<u32, usize> = BTreeMap::new();
    let mut too_small = 0usize;
    for set in &sets {
        let mut unknown_here = BTreeSet::new();
        for (c, view) in set.cameras.iter().enumerate() {
            let Some(view) = view else { continue };
            let mut links_here = BTreeSet::new();
            for d in &view.markers {
                match marker_of.get(&d.id) {
                    Some((l, _)) => {
                        if shortest_side_px(&d.corners_px) >= options.min_marker_px {
                            links_here.insert(*l);
                        } else {
                            too_small += 1;
                        }
                    }
                    None => {
                        unknown_here.insert(d.id);
                    }
                }
            }
            for l in links_here {
                *seen_by[l].entry(cameras[c].name.clone()).or_default() += 1;
            }
        }
        for id in unknown_here {
            *unknown.entry(id).or_default() += 1;
        }
    }
    if !unknown.is_empty() {
        warnings.push(format!(
            "marker ids not in the description {:?} were seen (id: frame sets): {}",
            object.object_id,
            unknown
                .iter()
                .map(|(id, n)| format!("{id}: {n}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if too_small > 0 {
        warnings.push(format!(
            "{too_small} marker views smaller than {} px were ignored",
            options.min_marker_px
        ));
    }

    // Planar solutions per link, in parallel over links.
    let t0 = sets.first().map_or(0, |s| s.timestamp_ns);
    let times_s: Vec<f64> = sets
        .iter()
        .map(|s| (s.timestamp_ns.saturating_sub(t0)) as f64 * 1e-9)
        .collect();
    // Per link: planar solutions, constellation, poses (in parallel over links).
    let track_links = |sets: &[SetDetections], times_s: &[f64], inset_px: &[f64]| {
        (0..n_links)
            .into_par_iter()
            .map(|l| {
                let frames = link_observations(l, sets, &cameras, &marker_of, options, inset_px)?;
                let input = LinkInput {
                    name: &object.links[l].name,
                    markers: object.links[l]
                        .markers
                        .iter()
                        .map(|m| (m.id, m.side_m))
                        .collect(),
                    frames,
                    times_s: times_s.to_vec(),
                    cameras: &cameras,
                    max_px: options.max_reprojection_px,
                };
                let result = track_link(&input);
                Ok((result, (input.markers, input.frames)))
            })
            .collect::<Result<Vec<_>, AnnotateError>>()
            .map(|r| r.into_iter().unzip::<_, _, Vec<LinkResult>, Vec<_>>())
    };
    // The cameras' corner insets, from the views fused across cameras: while they change, the
    // corners are corrected and the links tracked again. First on every `INSET_STRIDE`-th
    // frame set (still at least `MIN_INSET_SETS` of them), then on all of them from there.
    let stride = (sets.len() / MIN_INSET_SETS).clamp(1, INSET_STRIDE);
    let mut inset_px = vec![0.0; cameras.len()];
    if stride > 1 {
        let sampled: Vec<SetDetections> = sets.iter().step_by(stride).cloned().collect();
        let sampled_times_s: Vec<f64> = times_s.iter().step_by(stride).copied().collect();
        for _ in 0..MAX_INSET_ROUNDS {
            let (results, _) = track_links(&sampled, &sampled_times_s, &inset_px)?;
            if !update_insets(&mut inset_px, &results) {
                break;
            }
        }
    }
    let mut results = Vec::new();
    let mut link_views = Vec::new();
    // The insets the kept results were tracked with (the last round's update is not applied).
    let mut applied_px = inset_px.clone();
    for round in 0..MAX_INSET_ROUNDS {
        applied_px.clone_from(&inset_px);
        (results, link_views) = track_links(&sets, &times_s, &inset_px)?;
        if !update_insets(&mut inset_px, &results) || round + 1 == MAX_INSET_ROUNDS {
            break;
        }
    }

    let mut links = Vec::with_capacity(n_links);
    for (l, result) in results.into_iter().enumerate() {
        let link = &object.links[l];
        if l == 0 && result.link_from_marker.is_empty() {
            return Err(AnnotateError::BaseNeverSeen {
                link: link.name.clone(),
                markers: link.markers.iter().map(|m| m.id).collect(),
                frame_sets: sets.len(),
                path: take.path().to_owned(),
            });
        }
        warnings.extend(result.warnings);
        let poses: Vec<Option<Transform<Camera, Link>>> = result
            .rig_from_link
            .iter()
            .map(|x| x.map(|x| Transform::from_isometry(reference_from_rig * x)))
            .collect();
        let frames_seen = poses.iter().filter(|p| p.is_some()).count();
        if frames_seen == 0 {
            warnings.push(format!(
                "link {:?} (markers {:?}) is never seen",
                link.name,
                link.markers.iter().map(|m| m.id).collect::<Vec<_>>()
            ));
        }
        links.push(LinkTracking {
            name: link.name.clone(),
            poses,
            rms_px: result.rms_px,
            sigma_per_px: result.sigma_per_px,
            link_from_marker: result
                .link_from_marker
                .iter()
                .map(|(id, x)| (*id, Transform::from_isometry(*x)))
                .collect(),
            seen_by: std::mem::take(&mut seen_by[l]),
            frames_seen,
            flips_corrected: result.flips_corrected,
            markers_rejected: result.markers_rejected,
            detached: result
                .detached
                .iter()
                .map(|g| DetachedGroup {
                    views: g.views,
                    group_from_marker: g
                        .group_from_marker
                        .iter()
                        .map(|(id, x)| (*id, Transform::from_isometry(*x)))
                        .collect(),
                    poses: g
                        .rig_from_group
                        .iter()
                        .map(|x| x.map(|x| Transform::from_isometry(reference_from_rig * x)))
                        .collect(),
                    rms_px: g.rms_px.clone(),
                    sigma_per_px: g.sigma_per_px.clone(),
                    unplaced_because: None,
                })
                .collect(),
            stitched_sigma: None,
        });
    }
    Ok(Tracking {
        corner_inset_px: cameras
            .iter()
            .zip(&applied_px)
            .map(|(c, i)| (c.name.clone(), *i))
            .collect(),
        corner_inset_left_px: cameras
            .iter()
            .zip(applied_px.iter().zip(&inset_px))
            .map(|(c, (applied, found))| (c.name.clone(), found - applied))
            .collect(),
        reference,
        frames: sets
            .iter()
            .map(|s| TrackedFrame {
                index: s.index,
                timestamp_ns: s.timestamp_ns,
            })
            .collect(),
        links,
        warnings,
        views: Some(Arc::new(TakeViews {
            cameras,
            times_s,
            max_px: options.max_reprojection_px,
            reference_from_rig,
            links: link_views,
        })),
    })
}

/// Per frame set, whether the most often seen marker of `link`'s constellation is seen in it
/// (by any camera); `None` without the take's views ([`Tracking::views`]) or a constellation
/// of two markers at least. Where every frame set that sees the link sees it, `None` too:
/// then no frame set's pose comes from the other markers alone.
pub(crate) fn frames_seeing_its_most_seen_marker(
    tracking: &Tracking,
    link: usize,
) -> Option<Vec<bool>> {
    let views = tracking.views.as_ref()?;
    let (_, frames) = views.links.get(link)?;
    let placed = &tracking.links[link].link_from_marker;
    if placed.len() < 2 {
        return None;
    }
    let seeing = |id: u32| -> Vec<bool> {
        frames
            .iter()
            .map(|obs| obs.iter().any(|o| o.marker == id))
            .collect()
    };
    let most = placed.keys().copied().max_by_key(|&id| {
        (
            seeing(id).iter().filter(|s| **s).count(),
            std::cmp::Reverse(id),
        )
    })?;
    let core = seeing(most);
    let posed = &tracking.links[link].poses;
    let without = core
        .iter()
        .zip(posed)
        .filter(|(c, p)| !**c && p.is_some())
        .count();
    (without > 0).then_some(core)
}

/// Tracks `link` again with its constellation placed by the poses its joint predicts,
/// `reference_from_link` per frame set (`None` where it predicts none): every marker refitted
/// over all its views with the link at those poses (the link frame then moved to the anchor
/// marker's new place, so the anchor stays at the identity), then one pass of link poses (as
/// [`track_take`]'s, velocities from the link's present poses). Returns whether it did: not
/// without the take's views ([`Tracking::views`]) or a constellation of two markers at least.
///
/// The tracking's own refinement holds the link's poses fixed, and where one marker alone
/// is seen (a door's front marker while it is shut) the pose comes from that marker's own
/// placement, so those frame sets keep it where it is: fridge-0024's door markers were placed
/// 26 to 34 mm from each other's truth. Poses of the joint place such a marker by the motion
/// the others show.
pub(crate) fn retrack_link(
    tracking: &mut Tracking,
    link: usize,
    reference_from_link: &[Option<Isometry3<f64>>],
) -> bool {
    let Some(views) = tracking.views.clone() else {
        return false;
    };
    let lt = &tracking.links[link];
    let name = lt.name.clone();
    let Some(input) = views_of(&views, link, &name, None) else {
        return false;
    };
    let mut constellation: BTreeMap<u32, Isometry3<f64>> = lt
        .link_from_marker
        .iter()
        .map(|(id, x)| (*id, *x.isometry()))
        .collect();
    let Some(anchor) = constellation
        .iter()
        .find(|(_, x)| **x == Isometry3::identity())
        .map(|(id, _)| *id)
    else {
        return false;
    };
    if constellation.len() < 2 || input.frames.len() != reference_from_link.len() {
        return false;
    }
    let present = rig_from_link(&views, lt);
    let rig_from_reference = views.reference_from_rig.inverse();
    let predicted: Vec<Option<Isometry3<f64>>> = reference_from_link
        .iter()
        .map(|p| p.map(|p| rig_from_reference * p))
        .collect();
    let vel = velocities(&present, &input.times_s);
    refine_constellation(&input, &mut constellation, None, &predicted, &vel);
    let anchor_from_link = constellation[&anchor].inverse();
    for x in constellation.values_mut() {
        *x = anchor_from_link * *x;
    }
    constellation.insert(anchor, Isometry3::identity());
    let previous: Vec<Option<Isometry3<f64>>> = present
        .iter()
        .map(|p| p.map(|p| p * anchor_from_link.inverse()))
        .collect();
    let lt = &mut tracking.links[link];
    track_poses_again(lt, &views, &input, &constellation, &vel, &previous);
    lt.link_from_marker = constellation
        .iter()
        .map(|(id, x)| (*id, Transform::from_isometry(*x)))
        .collect();
    true
}

/// One marker view's corners as the corner-level joint adjustment takes them
/// ([`crate::adjust`]): the view's camera, the marker's corners in its own frame and where
/// they were seen.
#[derive(Debug, Clone)]
pub(crate) struct CornerView {
    /// The frame set.
    pub frame: usize,
    /// The marker.
    pub marker: u32,
    /// The view's camera, from the reference frame the link poses are in.
    pub camera_from_reference: Isometry3<f64>,
    /// That camera's intrinsics.
    pub intrinsics: CameraIntrinsics,
    /// The view's time minus its frame set's, seconds.
    pub offset_s: f64,
    /// The marker's corners in its own frame, in detection order, metres.
    pub corners_m: [Point3<f64>; 4],
    /// Where they were seen (corner insets applied), pixels.
    pub corners_px: [Point2<f64>; 4],
}

/// The views of `link`'s placed markers in every frame set with a pose, each whose corners
/// its own best planar pose reprojects within [`TrackOptions::max_reprojection_px`] (RMS),
/// and that limit; `None` without the take's views ([`Tracking::views`]). Views the link's
/// pose fits dropped are kept: a marker placed wrong puts its views off every pose of the
/// link's others, and where they are dropped the markers no longer share a frame set.
pub(crate) fn corner_views(tracking: &Tracking, link: usize) -> Option<(Vec<CornerView>, f64)> {
    let views = tracking.views.as_ref()?;
    let lt = &tracking.links[link];
    let (markers, frames) = views.links.get(link)?;
    let rig_from_reference = views.reference_from_rig.inverse();
    let mut kept = Vec::new();
    for (f, observations) in frames.iter().enumerate() {
        if lt.poses.get(f).copied().flatten().is_none() {
            continue;
        }
        for o in observations {
            let Some(&(_, side_m)) = markers.iter().find(|m| m.0 == o.marker) else {
                continue;
            };
            let planar = o.solutions.first().is_some_and(|(_, e)| *e <= views.max_px);
            if !lt.link_from_marker.contains_key(&o.marker) || !planar {
                continue;
            }
            let cam = &views.cameras[o.camera];
            kept.push(CornerView {
                frame: f,
                marker: o.marker,
                camera_from_reference: cam.camera_from_rig * rig_from_reference,
                intrinsics: cam.intrinsics,
                offset_s: o.offset_s,
                corners_m: marker_corners_m(side_m),
                corners_px: o.corners_px,
            });
        }
    }
    Some((kept, views.max_px))
}

/// `link`'s views kept with the take ([`TakeViews`]) as a pose pass takes them, those of
/// marker `left_out` (where given) left out; `None` for a link the take has no views of.
fn views_of<'a>(
    views: &'a TakeViews,
    link: usize,
    name: &'a str,
    left_out: Option<u32>,
) -> Option<LinkInput<'a>> {
    let (markers, frames) = views.links.get(link)?;
    let kept = |id: u32| Some(id) != left_out;
    Some(LinkInput {
        name,
        markers: markers
            .iter()
            .copied()
            .filter(|(id, _)| kept(*id))
            .collect(),
        frames: frames
            .iter()
            .map(|obs| obs.iter().filter(|o| kept(o.marker)).cloned().collect())
            .collect(),
        times_s: views.times_s.clone(),
        cameras: &views.cameras,
        max_px: views.max_px,
    })
}

/// `lt`'s poses in the rig frame, as the pose passes take them.
fn rig_from_link(views: &TakeViews, lt: &LinkTracking) -> Vec<Option<Isometry3<f64>>> {
    let rig_from_reference = views.reference_from_rig.inverse();
    lt.poses
        .iter()
        .map(|p| p.map(|p| rig_from_reference * p.isometry()))
        .collect()
}

/// One pass of `input`'s link poses (as [`track_take`]'s) with `constellation`, written into
/// `lt`: its poses (in the reference frame), reprojection RMS, pose sigmas and counts.
fn track_poses_again(
    lt: &mut LinkTracking,
    views: &TakeViews,
    input: &LinkInput<'_>,
    constellation: &BTreeMap<u32, Isometry3<f64>>,
    vel: &[Velocity],
    previous: &[Option<Isometry3<f64>>],
) {
    let (fits, flips, rejected, _) =
        pose_pass(input, constellation, vel, previous, input.max_px, true);
    lt.poses = fits
        .iter()
        .map(|f| {
            f.as_ref()
                .map(|f| Transform::from_isometry(views.reference_from_rig * f.x))
        })
        .collect();
    lt.rms_px = fits.iter().map(|f| f.as_ref().map(|f| f.rms_px)).collect();
    lt.sigma_per_px = fits
        .iter()
        .map(|f| f.as_ref().and_then(|f| f.sigma_per_px))
        .collect();
    lt.frames_seen = lt.poses.iter().flatten().count();
    lt.flips_corrected = flips;
    lt.markers_rejected = rejected;
}

/// `link` tracked without marker `left_out`: one pass of link poses (as [`track_take`]'s)
/// from the views of its other markers, placed as they are, so the poses stay in the link's
/// frame and its constellation (`link_from_marker`, every marker) is kept as it is. `None`
/// without the take's views ([`Tracking::views`]), where `left_out` is not one of its placed
/// markers or none of the others is placed.
pub(crate) fn track_link_without(
    tracking: &Tracking,
    link: usize,
    left_out: u32,
) -> Option<LinkTracking> {
    let views = tracking.views.as_ref()?;
    let lt = &tracking.links[link];
    if !lt.link_from_marker.contains_key(&left_out) || lt.link_from_marker.len() < 2 {
        return None;
    }
    let input = views_of(views, link, &lt.name, Some(left_out))?;
    let constellation: BTreeMap<u32, Isometry3<f64>> = lt
        .link_from_marker
        .iter()
        .filter(|(id, _)| **id != left_out)
        .map(|(id, x)| (*id, *x.isometry()))
        .collect();
    let present = rig_from_link(views, lt);
    let vel = velocities(&present, &input.times_s);
    let mut without = lt.clone();
    track_poses_again(&mut without, views, &input, &constellation, &vel, &present);
    Some(without)
}

/// Moves each camera's corner inset by what the views fused across cameras in `results` still
/// show of it; whether one moved by more than 0.01 px.
fn update_insets(inset_px: &mut [f64], results: &[LinkResult]) -> bool {
    let mut changed = false;
    for (c, inset) in inset_px.iter_mut().enumerate() {
        let mut stats = InsetStats::default();
        for r in results {
            if let Some(s) = r.inset.get(c) {
                stats.merge(s);
            }
        }
        if let Some(delta) = stats.estimate_px() {
            let next = (*inset + delta).clamp(-MAX_INSET_PX, MAX_INSET_PX);
            changed |= (next - *inset).abs() > 0.01;
            *inset = next;
        }
    }
    changed
}

/// Rounds of corner-inset estimation at most, on the sampled frame sets and then on all (each
/// tracks every link once). A round finds only part of the inset still left, about half on
/// the 55 benchmark takes (the fused poses absorb the rest), so the insets creep up for
/// several rounds: 4 rounds left up to 0.1 px of them on some takes (a door's anchor 1.5 mm
/// off). The rounds stop once no inset changes by 0.01 px.
const MAX_INSET_ROUNDS: usize = 12;
/// The corner insets are first estimated on every this many frame sets (thousands of corners
/// still, at a third of the cost of a round), so that few rounds on all of them are left.
const INSET_STRIDE: usize = 3;
/// Frame sets the corner insets are estimated on at least (shorter takes: all of them).
const MIN_INSET_SETS: usize = 60;
/// Largest corner inset accepted, pixels.
const MAX_INSET_PX: f64 = 1.5;

/// Every frame set's views of link `l` with their planar solutions, corners moved out by each
/// camera's inset.
fn link_observations(
    l: usize,
    sets: &[SetDetections],
    cameras: &[ColourCamera],
    marker_of: &MarkerTable,
    options: &TrackOptions,
    inset_px: &[f64],
) -> Result<Vec<Vec<Observation>>, AnnotateError> {
    let cv_cameras = cameras
        .iter()
        .map(|c| cv_camera(&c.intrinsics))
        .collect::<Result<Vec<_>, _>>()?;
    let mut frames = Vec::with_capacity(sets.len());
    for set in sets {
        let mut obs = Vec::new();
        for (c, view) in set.cameras.iter().enumerate() {
            let Some(view) = view else { continue };
            for d in &view.markers {
                let Some(&(link, side_m)) = marker_of.get(&d.id) else {
                    continue;
                };
                if link != l || shortest_side_px(&d.corners_px) < options.min_marker_px {
                    continue;
                }
                let mut corners_px = d.corners_px;
                if inset_px[c] != 0.0 && !d.refined {
                    let outward = corner_outward(&d.corners_px);
                    for (p, o) in corners_px.iter_mut().zip(&outward) {
                        *p += o * inset_px[c];
                    }
                }
                let (k_mat, dist) = &cv_cameras[c];
                let solutions = planar_solutions(k_mat, dist, side_m, &corners_px)?;
                if solutions.is_empty() {
                    continue;
                }
                obs.push(Observation {
                    camera: c,
                    marker: d.id,
                    offset_s: (i128::from(view.timestamp_ns) - i128::from(set.timestamp_ns)) as f64
                        * 1e-9,
                    corners_px,
                    refined: d.refined,
                    solutions,
                });
            }
        }
        frames.push(obs);
    }
    Ok(frames)
}

fn shortest_side_px(corners_px: &[Point2<f64>; 4]) -> f64 {
    (0..4)
        .map(|k| (corners_px[k] - corners_px[(k + 1) % 4]).norm())
        .fold(f64::INFINITY, f64::min)
}

/// Detects markers in every frame set of `take` (all colour streams; no rig needed) and
/// compares them with `object`: ids seen that it does not list, ids it lists that are never
/// seen, and in how many frame sets each link shows at least one marker.
///
/// # Errors
/// An invalid description or duplicate marker ids, and a take that cannot be read.
pub fn check_recording(
    take: &Take,
    object: &ObjectDescription,
) -> Result<RecordingCheck, AnnotateError> {
    let (dictionary, marker_of) = check_object(object)?;
    let streams = colour_streams(take);
    let refinement = Refinement {
        edges: false,
        response: CameraResponse::Srgb,
        full_frame_every: 1,
    };
    let (sets, _) = detect_take(
        take,
        None,
        &streams,
        &vec![None; streams.len()],
        dictionary,
        refinement,
        &|_, _| {},
    )?;
    let mut check = RecordingCheck::default();
    let mut seen_ids = BTreeSet::new();
    let mut link_frames = vec![0usize; object.links.len()];
    for set in &sets {
        let ids: BTreeSet<u32> = set
            .cameras
            .iter()
            .flatten()
            .flat_map(|v| v.markers.iter().map(|d| d.id))
            .collect();
        let mut links_here = BTreeSet::new();
        for id in ids {
            match marker_of.get(&id) {
                Some((l, _)) => {
                    links_here.insert(*l);
                    seen_ids.insert(id);
                }
                None => *check.unknown_ids.entry(id).or_default() += 1,
            }
        }
        for l in links_here {
            link_frames[l] += 1;
        }
    }
    check.never_seen = object
        .links
        .iter()
        .flat_map(|l| l.markers.iter().map(|m| m.id))
        .filter(|id| !seen_ids.contains(id))
        .collect();
    check.per_link_frames = object
        .links
        .iter()
        .zip(link_frames)
        .map(|(l, n)| (l.name.clone(), n))
        .collect();
    Ok(check)
}

#[cfg(test)]
mod tests {
    use super::synthetic::camera;
    use super::*;

    /// Standard normal samples (Box–Muller), seeded.
    fn normal_samples(seed: u64) -> impl FnMut() -> f64 {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        move || {
            let u1: f64 = rand::Rng::random::<f64>(&mut rng).max(1e-300);
            let u2: f64 = rand::Rng::random(&mut rng);
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    #[test]
    fn projection_jacobian_matches_finite_differences() {
        let k = camera();
        let p = Point3::new(0.3, -0.2, 1.4);
        let (_, j) = project_with_jacobian(&k, &p).unwrap();
        for axis in 0..3 {
            let mut dp = Vector3::zeros();
            dp[axis] = 1e-6;
            let a = k.project(&(p + dp)).unwrap();
            let b = k.project(&(p - dp)).unwrap();
            let numeric = (a - b) / 2e-6;
            assert!((numeric.x - j[(0, axis)]).abs() < 1e-3, "{numeric} vs {j}");
            assert!((numeric.y - j[(1, axis)]).abs() < 1e-3, "{numeric} vs {j}");
        }
    }

    #[test]
    fn refinement_recovers_a_pose_from_two_markers_and_drops_a_bad_one() {
        let k = camera();
        let truth = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 1.5),
            UnitQuaternion::from_euler_angles(0.3, -0.4, 0.2),
        );
        let link_from_markers = [
            Isometry3::identity(),
            Isometry3::from_parts(
                Translation3::new(0.2, 0.0, 0.05),
                UnitQuaternion::from_euler_angles(0.0, 0.5, 0.0),
            ),
            Isometry3::from_parts(
                Translation3::new(-0.15, 0.1, 0.0),
                UnitQuaternion::identity(),
            ),
        ];
        let points_m = marker_corners_m(0.05);
        let mut terms: Vec<Term> = link_from_markers
            .iter()
            .map(|right| {
                let pixels_px = points_m.map(|p| k.project(&(truth * right * p)).unwrap());
                Term {
                    intrinsics: k,
                    left: Isometry3::identity(),
                    right: *right,
                    points_m,
                    pixels_px,
                }
            })
            .collect();
        // The third marker's corners are 6 px off, in a pattern no pose explains.
        for (k, p) in terms[2].pixels_px.iter_mut().enumerate() {
            p.x += if k % 2 == 0 { 6.0 } else { -6.0 };
        }
        let start = truth * small_motion(&Vector6::new(0.02, -0.03, 0.01, 0.01, 0.02, -0.03));
        let fit = robust_fit(&start, &terms, 2.0).unwrap();
        assert_eq!(fit.kept, vec![true, true, false]);
        assert_eq!(fit.rejected, 1);
        let (angle, dist) = pose_distance(&fit.x, &truth);
        assert!(angle < 1e-8 && dist < 1e-8, "{angle} rad, {dist} m");
        assert!(fit.rms_px < 1e-6);
    }

    /// The adjoint that moves pose covariances between frames (stitched groups, a joint on a
    /// movable link): a small motion on the right of a pose is the adjoint's on its left.
    #[test]
    fn the_adjoint_moves_a_right_perturbation_to_the_left() {
        let x = Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 1.1),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.4, 0.1, -0.7)),
        );
        let delta = Vector6::new(1e-4, -2e-4, 3e-4, 2e-4, 1e-4, -3e-4);
        let right = x * small_motion(&delta);
        let left = small_motion(&(adjoint(&x) * delta)) * x;
        let off = right.inverse() * left;
        assert!(off.translation.vector.norm() < 1e-7 && off.rotation.angle() < 1e-7);
        // A covariance moved into another frame and back is the same.
        let sigma = PoseSigma {
            covariance: Some(Matrix6::from_fn(
                |i, j| if i == j { 1.0 + i as f64 } else { 0.1 },
            )),
            ..PoseSigma::new(1.0, 1.0)
        };
        let back = sigma.moved(&x).moved(&x.inverse());
        assert!((back.covariance.unwrap() - sigma.covariance.unwrap()).norm() < 1e-9);
    }

    /// The pose sigma per pixel is what it claims: with 0.3 px of corner noise, refits scatter
    /// by 0.3 × it (within a fifth, over 300 noisy views of two markers), and one marker alone
    /// pins the pose worse than two.
    #[test]
    fn pose_sigma_per_px_matches_the_scatter_of_noisy_refits() {
        let k = camera();
        let truth = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 1.5),
            UnitQuaternion::from_euler_angles(0.3, -0.4, 0.2),
        );
        let rights = [
            Isometry3::identity(),
            Isometry3::from_parts(
                Translation3::new(0.2, 0.0, 0.05),
                UnitQuaternion::from_euler_angles(0.0, 0.5, 0.0),
            ),
        ];
        let points_m = marker_corners_m(0.05);
        let exact: Vec<Term> = rights
            .iter()
            .map(|right| Term {
                intrinsics: k,
                left: Isometry3::identity(),
                right: *right,
                points_m,
                pixels_px: points_m.map(|p| k.project(&(truth * right * p)).unwrap()),
            })
            .collect();
        let sigma = pose_sigma_per_px(&truth, &exact, &[true, true]).unwrap();
        let one = pose_sigma_per_px(&truth, &exact, &[true, false]).unwrap();
        assert!(
            one.rotation_rad > 1.5 * sigma.rotation_rad,
            "{one:?} vs {sigma:?}"
        );
        assert!(
            one.translation_m > 1.5 * sigma.translation_m,
            "{one:?} vs {sigma:?}"
        );
        let mut gauss = normal_samples(7);
        let noise_px = 0.3;
        let (mut rot2, mut trans2) = (0.0, 0.0);
        let runs = 300;
        for _ in 0..runs {
            let noisy: Vec<Term> = exact
                .iter()
                .map(|t| {
                    let mut t = *t;
                    for p in &mut t.pixels_px {
                        p.x += noise_px * gauss();
                        p.y += noise_px * gauss();
                    }
                    t
                })
                .collect();
            let x = refine(&truth, &noisy, &[true, true]);
            let delta = truth.inverse() * x;
            rot2 += delta.rotation.scaled_axis().norm_squared();
            trans2 += delta.translation.vector.norm_squared();
        }
        let rot = (rot2 / f64::from(runs)).sqrt();
        let trans = (trans2 / f64::from(runs)).sqrt();
        let ratio_rot = rot / (noise_px * sigma.rotation_rad);
        let ratio_trans = trans / (noise_px * sigma.translation_m);
        assert!(
            (ratio_rot - 1.0).abs() < 0.2,
            "rotation scatter / sigma {ratio_rot:.3}"
        );
        assert!(
            (ratio_trans - 1.0).abs() < 0.2,
            "translation scatter / sigma {ratio_trans:.3}"
        );
    }

    #[test]
    fn consensus_finds_the_constant_candidate() {
        let truth = Isometry3::from_parts(
            Translation3::new(0.2, 0.01, 0.0),
            UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0),
        );
        let samples: Vec<Vec<Candidate>> = (0..20)
            .map(|i| {
                let wrong = Isometry3::from_parts(
                    Translation3::new(0.2, 0.01 * f64::from(i), 0.1),
                    UnitQuaternion::from_euler_angles(0.05 * f64::from(i), 0.3, 0.0),
                );
                if i % 2 == 0 {
                    vec![(wrong, 0.1), (truth, 0.2)]
                } else {
                    vec![(truth, 0.2), (wrong, 0.1)]
                }
            })
            .collect();
        let c = consensus(&samples).unwrap();
        assert_eq!(c.support, 20);
        assert!(!c.ambiguous);
        let (angle, dist) = pose_distance(&c.a_from_b, &truth);
        assert!(angle < 1e-9 && dist < 1e-9);
    }

    /// washing_machine-0006 of the accuracy benchmark: two 4.5 cm markers on a door, seen
    /// together 422 times, agreed within the consensus tolerance in 62; the pair was not tied
    /// (30 % were required), the marker was tracked on its own and stitched 4° off.
    #[test]
    fn small_slanted_markers_that_agree_in_a_minority_of_views_are_tied() {
        let truth = Isometry3::from_parts(
            Translation3::new(0.3, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1),
        );
        let scattered = |i: u32| {
            let a = f64::from(i);
            Isometry3::from_parts(
                Translation3::new(0.3 + 0.05 * (a * 0.7).sin(), 0.05 * (a * 1.3).cos(), 0.0),
                UnitQuaternion::from_euler_angles(0.3 * (a * 0.9).sin(), 0.2, 0.1),
            )
        };
        let samples: Vec<Vec<Candidate>> = (0..140)
            .map(|i| {
                if i % 7 == 0 {
                    vec![(truth, 0.3), (scattered(i), 0.3)]
                } else {
                    vec![(scattered(i), 0.3), (scattered(i + 500), 0.3)]
                }
            })
            .collect();
        let c = consensus(&samples).unwrap();
        let (angle, dist) = pose_distance(&c.a_from_b, &truth);
        assert!(angle < 1e-9 && dist < 1e-9, "{angle} rad, {dist} m");
        assert_eq!(c.support, 20);
        assert!(c.ties(samples.len()), "20 of 140 agree");
        // Two agreeing views are chance, whatever their share.
        let few = &samples[..8];
        assert!(!consensus(few).unwrap().ties(few.len()));
    }

    /// A marker seen nearly face-on by one camera: its two planar solutions explain the corners
    /// about equally well, and the noise favours one or the other from frame set to frame set.
    /// The pose pass (its frame sets fitted in parallel) keeps the pose nearest the one chosen
    /// for the frame set before, so the link does not flip back and forth.
    #[test]
    fn a_face_on_markers_planar_flip_is_settled_by_the_frame_set_before() {
        let k = camera();
        let cameras = [ColourCamera {
            name: "cam0".into(),
            intrinsics: k,
            camera_from_rig: Isometry3::identity(),
        }];
        let (k_mat, dist) = cv_camera(&k).unwrap();
        let side_m = 0.05;
        let mut gauss = normal_samples(11);
        let n = 60;
        let mut frames = Vec::new();
        let mut ambiguous = 0;
        for f in 0..n {
            // 1.5 m away (30 px), turning slowly about the vertical, 8-14° off face-on.
            let turn = (8.0 + 6.0 * (f as f64 / n as f64)).to_radians();
            let truth = Isometry3::from_parts(
                Translation3::new(0.05, 0.02, 1.5),
                UnitQuaternion::from_euler_angles(0.1, turn, 0.0),
            );
            let corners_px = marker_corners_m(side_m).map(|p| {
                let q = k.project(&(truth * p)).unwrap();
                Point2::new(q.x + 0.15 * gauss(), q.y + 0.15 * gauss())
            });
            let solutions = planar_solutions(&k_mat, &dist, side_m, &corners_px).unwrap();
            let flipped_first = pose_distance(&solutions[0].0, &truth).0 > 12f64.to_radians();
            if solutions.len() == 2 && flipped_first {
                ambiguous += 1;
            }
            frames.push(vec![Observation {
                camera: 0,
                marker: 7,
                offset_s: 0.0,
                corners_px,
                refined: false,
                solutions,
            }]);
        }
        // The noise does make the flip the better explanation in some frame sets.
        assert!(
            ambiguous >= 5,
            "{ambiguous} of {n} frame sets favour the flip"
        );
        let input = LinkInput {
            name: "door",
            markers: vec![(7, side_m)],
            frames,
            times_s: (0..n).map(|f| f as f64 / 15.0).collect(),
            cameras: &cameras,
            max_px: 2.0,
        };
        let constellation = BTreeMap::from([(7, Isometry3::identity())]);
        let mut previous = vec![None; n];
        for _ in 0..2 {
            // The first pass from the frame sets alone, the second from the first's poses too.
            let (fits, _, _, _) = pose_pass(
                &input,
                &constellation,
                &vec![Velocity::zeros(); n],
                &previous,
                input.max_px,
                true,
            );
            // Whichever solution the first frame set's views favour, the link keeps it (one
            // marker in one camera cannot tell them apart); the noise never flips it.
            let jumps = fits
                .windows(2)
                .filter(|w| {
                    let (a, b) = (w[0].as_ref().unwrap().x, w[1].as_ref().unwrap().x);
                    pose_distance(&a, &b).0 > 12f64.to_radians()
                })
                .count();
            assert!(jumps <= 1, "{jumps} jumps of over 12° between frame sets");
            previous = fits.iter().map(|f| f.as_ref().map(|f| f.x)).collect();
        }
    }
}

/// Trackings made from synthetic marker views, for tests of what is done with them.
#[cfg(test)]
pub(crate) mod synthetic {
    use super::*;
    use nalgebra::Unit;

    /// The camera of the synthetic views (also the rig and the reference frame), with some
    /// lens distortion.
    pub(crate) fn camera() -> CameraIntrinsics {
        CameraIntrinsics::new(
            1280,
            720,
            900.0,
            905.0,
            640.0,
            360.0,
            pokenet_geom::BrownConrady::from_slice(&[-0.1, 0.05, 0.001, -0.002, 0.01]).unwrap(),
        )
        .unwrap()
    }

    /// A tracking, the door's axis, a point on it and the door's true poses.
    pub(crate) type SyntheticDoor = (
        Tracking,
        Unit<Vector3<f64>>,
        Point3<f64>,
        Vec<Isometry3<f64>>,
    );

    /// Marker 2 on a door at 1.2 m, its pose in the door (link) frame, whose anchor is marker 1.
    pub(crate) fn door_from_marker_2() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(-0.15, 0.06, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2),
        )
    }

    /// A base (marker 9, seen in every frame set) and a door on a vertical hinge (through
    /// `hinge`, along `axis`, in the camera frame), opened by 0.8 rad over 90 frame sets at
    /// 15 fps; markers 1 (the link's anchor) and 2, 5 cm, corners jittered by 0.1 px. Marker 2
    /// alone is seen while the door is near shut (the first 35 frame sets), both for 10, then
    /// marker 1 alone. The door is tracked by one pose pass with marker 2 placed
    /// `marker_2_error_m` off (along the door) and is left so: the frame sets it is seen alone
    /// in are off by as much, as a tracking's are where a marker's few shared views placed it
    /// wrong. Returns the tracking (with its views), the axis, a point on it and the door's
    /// true poses ([`SyntheticDoor`]).
    pub(crate) fn door_with_a_misplaced_marker(marker_2_error_m: f64) -> SyntheticDoor {
        let k = camera();
        let cameras = vec![ColourCamera {
            name: "cam0".into(),
            intrinsics: k,
            camera_from_rig: Isometry3::identity(),
        }];
        let (k_mat, dist) = cv_camera(&k).unwrap();
        let side_m = 0.08;
        let n = 90;
        let times_s: Vec<f64> = (0..n).map(|f| f as f64 / 15.0).collect();
        let axis = Vector3::y_axis();
        let hinge = Point3::new(-0.35, 0.0, 1.2);
        // Facing the camera: the marker's z (out of its face) towards it.
        let facing = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let door_at_zero = Isometry3::from_parts(Translation3::new(0.0, 0.0, 1.2), facing);
        let base_marker = Isometry3::from_parts(Translation3::new(-0.5, 0.25, 1.3), facing);
        let state = |f: usize| {
            let u = ((f as f64 - 10.0) / 70.0).clamp(0.0, 1.0);
            0.8 * u * u * (3.0 - 2.0 * u)
        };
        let door = |f: usize| {
            Isometry3::rotation_wrt_point(UnitQuaternion::from_axis_angle(&axis, state(f)), hinge)
                * door_at_zero
        };
        let mut jitter = {
            use rand::SeedableRng;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
            move || 0.05 * (rand::Rng::random::<f64>(&mut rng) * 2.0 - 1.0) * 3f64.sqrt()
        };
        let mut view = |marker: u32, camera_from_marker: Isometry3<f64>| {
            let corners_px = marker_corners_m(side_m).map(|p| {
                let q = k.project(&(camera_from_marker * p)).unwrap();
                Point2::new(q.x + jitter(), q.y + jitter())
            });
            Observation {
                camera: 0,
                marker,
                offset_s: 0.0,
                corners_px,
                refined: true,
                solutions: planar_solutions(&k_mat, &dist, side_m, &corners_px).unwrap(),
            }
        };
        let mut base_frames = Vec::new();
        let mut door_frames = Vec::new();
        for f in 0..n {
            base_frames.push(vec![view(9, base_marker)]);
            let mut seen = Vec::new();
            if f < 45 {
                seen.push(view(2, door(f) * door_from_marker_2()));
            }
            if f >= 35 {
                seen.push(view(1, door(f)));
            }
            door_frames.push(seen);
        }
        let track = |name: &str,
                     markers: Vec<(u32, f64)>,
                     frames: Vec<Vec<Observation>>,
                     constellation: BTreeMap<u32, Isometry3<f64>>| {
            let input = LinkInput {
                name,
                markers,
                frames,
                times_s: times_s.clone(),
                cameras: &cameras,
                max_px: 2.0,
            };
            let (fits, _, _, _) = pose_pass(
                &input,
                &constellation,
                &vec![Velocity::zeros(); n],
                &vec![None; n],
                input.max_px,
                true,
            );
            let link = LinkTracking {
                name: name.into(),
                poses: fits
                    .iter()
                    .map(|f| f.as_ref().map(|f| Transform::from_isometry(f.x)))
                    .collect(),
                rms_px: fits.iter().map(|f| f.as_ref().map(|f| f.rms_px)).collect(),
                sigma_per_px: fits
                    .iter()
                    .map(|f| f.as_ref().and_then(|f| f.sigma_per_px))
                    .collect(),
                link_from_marker: constellation
                    .iter()
                    .map(|(id, x)| (*id, Transform::from_isometry(*x)))
                    .collect(),
                seen_by: BTreeMap::new(),
                frames_seen: fits.iter().flatten().count(),
                flips_corrected: 0,
                markers_rejected: 0,
                detached: Vec::new(),
                stitched_sigma: None,
            };
            (link, (input.markers, input.frames))
        };
        let (base, base_views) = track(
            "base",
            vec![(9, side_m)],
            base_frames,
            BTreeMap::from([(9, Isometry3::identity())]),
        );
        let misplaced = door_from_marker_2() * Translation3::new(marker_2_error_m, 0.0, 0.0);
        let (door_link, door_views) = track(
            "door",
            vec![(1, side_m), (2, side_m)],
            door_frames,
            BTreeMap::from([(1, Isometry3::identity()), (2, misplaced)]),
        );
        let tracking = Tracking {
            reference: "cam0".into(),
            frames: (0..n)
                .map(|f| TrackedFrame {
                    index: f,
                    timestamp_ns: 1_000_000_000 + (times_s[f] * 1e9) as u64,
                })
                .collect(),
            links: vec![base, door_link],
            corner_inset_px: BTreeMap::new(),
            corner_inset_left_px: BTreeMap::new(),
            warnings: Vec::new(),
            views: Some(Arc::new(TakeViews {
                cameras,
                times_s,
                max_px: 2.0,
                reference_from_rig: Isometry3::identity(),
                links: vec![base_views, door_views],
            })),
        };
        (tracking, axis, hinge, (0..n).map(door).collect())
    }

    /// The tracking's own refinement (link poses fixed) cannot move a marker seen alone in
    /// most of its views: those views' poses were made from its placement, so they agree with
    /// it, and the few shared views move it little. Placed through the joint's poses instead,
    /// it lands where it is.
    #[test]
    fn a_marker_seen_mostly_alone_is_placed_by_the_joints_poses_not_by_its_own() {
        let (mut tracking, _, _, truth) = door_with_a_misplaced_marker(0.02);
        let views = tracking.views.clone().unwrap();
        let (markers, frames) = views.links[1].clone();
        let input = LinkInput {
            name: "door",
            markers,
            frames,
            times_s: views.times_s.clone(),
            cameras: &views.cameras,
            max_px: 2.0,
        };
        let n = input.frames.len();
        let placed_off = |c: &BTreeMap<u32, Isometry3<f64>>| {
            (c[&2].translation.vector - door_from_marker_2().translation.vector).norm()
        };
        let mut own: BTreeMap<u32, Isometry3<f64>> = tracking.links[1]
            .link_from_marker
            .iter()
            .map(|(id, x)| (*id, *x.isometry()))
            .collect();
        let tracked: Vec<Option<Isometry3<f64>>> = tracking.links[1]
            .poses
            .iter()
            .map(|p| p.map(|p| *p.isometry()))
            .collect();
        refine_constellation(
            &input,
            &mut own,
            Some(1),
            &tracked,
            &vec![Velocity::zeros(); n],
        );
        let own_off = placed_off(&own);
        assert!(
            own_off > 0.015,
            "refined in place: {:.1} mm off",
            own_off * 1e3
        );
        // The joint's poses: the truth here.
        let truth: Vec<Option<Isometry3<f64>>> = truth.into_iter().map(Some).collect();
        let mean_error = |tracking: &Tracking| {
            (0..35)
                .map(|f| {
                    let pose = tracking.links[1].poses[f].unwrap();
                    pose.isometry().translation.vector - truth[f].unwrap().translation.vector
                })
                .sum::<Vector3<f64>>()
                .norm()
                / 35.0
        };
        let before = mean_error(&tracking);
        assert!(retrack_link(&mut tracking, 1, &truth));
        let placed: BTreeMap<u32, Isometry3<f64>> = tracking.links[1]
            .link_from_marker
            .iter()
            .map(|(id, x)| (*id, *x.isometry()))
            .collect();
        let joint_off = placed_off(&placed);
        assert!(
            joint_off < 0.001,
            "placed through the joint: {:.2} mm off",
            joint_off * 1e3
        );
        // Marker 2's frame sets follow: the door where it is but for the noise of one view
        // of one marker (millimetres in depth), no longer 20 mm off all the same way.
        assert!(before > 0.015, "{:.2} mm", before * 1e3);
        let after = mean_error(&tracking);
        assert!(after < 0.001, "{:.2} mm", after * 1e3);
        // Without its views a tracking cannot be tracked again.
        tracking.views = None;
        assert!(!retrack_link(&mut tracking, 1, &truth));
    }
}

/// Detected corners against the renderer's truth on virtual-lab frames.
#[cfg(test)]
mod corner_accuracy {
    use super::*;
    use pokenet_capture::ColorEncoding;
    use pokenet_sim::{Category, GroundTruth, SimConfig, simulate, truth_path};

    fn truth_dictionary(recording: &std::path::Path) -> String {
        let truth = GroundTruth::load(&truth_path(recording)).unwrap();
        let id = truth.object.unwrap().object_id;
        ObjectDescription::load(recording.with_file_name(format!("{id}.object.yaml")))
            .unwrap()
            .dictionary
    }

    /// A simulated take of `category` with mono8 colour frames, `seconds` long at `fps`, in a
    /// temporary folder (kept while the first part lives).
    fn mono8_take(
        category: Category,
        seed: u64,
        fps: f64,
        seconds: f64,
    ) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("take.mcap");
        let mut config = SimConfig::object(category, seed);
        config.capture.fps = fps;
        config.capture.max_duration_s = seconds;
        config.capture.writer.color_encoding = ColorEncoding::Mono8;
        simulate(&config, &path, &|_| {}).unwrap();
        (dir, path)
    }

    /// Calls `visit` with every marker view the tracking's detector (`OpenCV`'s corners and its
    /// sub-pixel step as tracking runs them) finds in a 1 s take of `category` at 10 fps, the
    /// truth's corners for it, its image, its camera's lens and the markers' bits a side.
    fn for_each_detection(
        category: Category,
        seed: u64,
        mut visit: impl FnMut(&Detected, &[Point2<f64>; 4], Grey<'_>, &CameraIntrinsics, u32),
    ) {
        let (_dir, path) = mono8_take(category, seed, 10.0, 1.0);
        let truth = GroundTruth::load(&truth_path(&path)).unwrap();
        let object = truth.object.as_ref().unwrap();
        let take = Take::open(&path).unwrap();
        let dictionary = ArucoDictionary::by_name(&truth_dictionary(&path)).unwrap();
        let mut plain = MarkerDetector::new(
            dictionary,
            Refinement {
                edges: false,
                response: CameraResponse::Srgb,
                full_frame_every: 1,
            },
        )
        .unwrap();
        for set in take.frame_sets(&SyncOptions::default()).unwrap() {
            let set = set.unwrap();
            for frame in set.frames.values() {
                if frame.kind != StreamKind::Color {
                    continue;
                }
                let Some(sample) = truth.sample_at(frame.timestamp_ns) else {
                    continue;
                };
                let cam = truth.rig.camera(&frame.stream).unwrap();
                let camera_from_world = cam.camera_from_rig * truth.world_from_rig.inverse();
                let FrameImage::Mono8 {
                    data,
                    width,
                    height,
                } = &frame.image
                else {
                    continue;
                };
                for d in plain.detect(&frame.image, None, Search::Frame).unwrap() {
                    let Some(m) = object.markers.iter().position(|m| m.id == d.id) else {
                        continue;
                    };
                    let camera_from_marker = camera_from_world * sample.world_from_marker[m];
                    let truth_px: Vec<Point2<f64>> =
                        pokenet_sim::marker_corners(object.markers[m].side_m)
                            .iter()
                            .filter_map(|c| {
                                cam.intrinsics
                                    .project(&(camera_from_marker * Point3::from(*c)))
                            })
                            .collect();
                    let Ok(truth_px) = <[Point2<f64>; 4]>::try_from(truth_px) else {
                        continue;
                    };
                    let grey = Grey {
                        data,
                        width: *width as usize,
                        height: *height as usize,
                    };
                    visit(&d, &truth_px, grey, &cam.intrinsics, dictionary.marker_bits);
                }
            }
        }
    }

    /// The marker views detected, and per view that the edges refined its id, shortest side and
    /// mean corner error of `OpenCV`'s and of the refined corners.
    fn corner_errors(category: Category, seed: u64) -> (usize, Vec<(u32, f64, f64, f64)>) {
        let mut out = Vec::new();
        let mut views = 0;
        for_each_detection(category, seed, |d, truth_px, grey, intrinsics, bits| {
            views += 1;
            let refiner = EdgeRefiner::new(CameraResponse::Srgb, bits);
            let Some(refined) = refiner.refine(grey, &d.corners_px, Some(intrinsics)) else {
                return;
            };
            let mean = |c: &[Point2<f64>; 4]| {
                c.iter()
                    .zip(truth_px)
                    .map(|(a, b)| (a - b).norm())
                    .sum::<f64>()
                    / 4.0
            };
            out.push((
                d.id,
                shortest_side_px(&d.corners_px),
                mean(&d.corners_px),
                mean(&refined),
            ));
        });
        (views, out)
    }

    /// The detections of a simulated take's frame sets, every frame searched whole and with
    /// whole-frame searches every `every` frames (as `track_take` runs them).
    fn whole_and_windowed(
        category: Category,
        seed: u64,
        every: usize,
    ) -> (Vec<SetDetections>, Vec<SetDetections>) {
        let (_dir, path) = mono8_take(category, seed, 15.0, 4.0);
        let take = Take::open(&path).unwrap();
        let dictionary = ArucoDictionary::by_name(&truth_dictionary(&path)).unwrap();
        let streams = colour_streams(&take);
        let run = |full_frame_every| {
            let refinement = Refinement {
                edges: false,
                response: CameraResponse::Srgb,
                full_frame_every,
            };
            let intrinsics = vec![None; streams.len()];
            detect_take(
                &take,
                None,
                &streams,
                &intrinsics,
                dictionary,
                refinement,
                &|_, _| {},
            )
            .unwrap()
            .0
        };
        (run(1), run(every))
    }

    #[test]
    fn windowed_detection_finds_the_whole_frame_markers_with_the_same_corners() {
        // Doors and lids swing through the hand's reach at 15 fps (up to ~40 px a frame).
        for (category, seed) in [
            (Category::Microwave, 3),
            (Category::Dishwasher, 7),
            (Category::StorageFurniture, 9),
        ] {
            let (whole, windowed) = whole_and_windowed(category, seed, 4);
            assert_eq!(whole.len(), windowed.len());
            let (mut views, mut missed) = (0usize, 0usize);
            for (w, d) in whole.iter().zip(&windowed) {
                assert_eq!(w.index, d.index);
                let set = w.index;
                for (w, d) in w.cameras.iter().zip(&d.cameras) {
                    let (w, d) = (
                        w.as_ref().map_or(&[][..], |v| &v.markers),
                        d.as_ref().map_or(&[][..], |v| &v.markers),
                    );
                    views += w.len();
                    // Nothing found that the whole frame does not show, and at the same
                    // corners to the bit.
                    for m in d {
                        let same = w.iter().find(|x| x.id == m.id);
                        let same = same.unwrap_or_else(|| panic!("{category}: extra {}", m.id));
                        assert_eq!(m.corners_px, same.corners_px, "{category}: {}", m.id);
                    }
                    for m in w.iter().filter(|m| !d.iter().any(|x| x.id == m.id)) {
                        missed += 1;
                        eprintln!(
                            "{category}: set {set} missed {} at {:?}",
                            m.id, m.corners_px[0]
                        );
                    }
                }
            }
            eprintln!("{category}: {missed} of {views} views missed");
            assert!(views > 300, "{category}: {views}");
            assert!(
                missed * 200 <= views,
                "{category}: {missed} of {views} missed"
            );
        }
    }

    #[test]
    fn edge_refined_corners_beat_opencvs_on_rendered_markers() {
        // Bright microwave and drawer markers are refined and gain several times (all 68 and
        // 96 of 143 views with the markers placed and sized for the take's cameras: some
        // drawer markers are seen edge-on); the dim dishwasher's mostly fail the edge checks
        // and keep OpenCV's corners.
        for (category, seed, min_refined) in [
            (Category::Microwave, 11, 0.8),
            (Category::DrawerCabinet, 4, 0.6),
            (Category::Dishwasher, 5, 0.0),
        ] {
            let (views, errors) = corner_errors(category, seed);
            let n = errors.len() as f64;
            let opencv = errors.iter().map(|e| e.2).sum::<f64>() / n;
            let edges = errors.iter().map(|e| e.3).sum::<f64>() / n;
            eprintln!(
                "{category}: {} of {views} views refined; mean corner error OpenCV {opencv:.3} px, \
                 edges {edges:.3} px",
                errors.len()
            );
            assert!(
                errors.len() as f64 >= min_refined * views as f64,
                "{category}"
            );
            if !errors.is_empty() {
                assert!(edges < 0.6 * opencv, "{category}: {edges} vs {opencv}");
            }
        }
    }

    /// Per marker view the detector finds ([`for_each_detection`]), the largest distance of a
    /// corner from the truth, pixels, and the marker's shortest side.
    fn largest_corner_errors(category: Category, seed: u64) -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        for_each_detection(category, seed, |d, truth_px, _, _, _| {
            let largest = d
                .corners_px
                .iter()
                .zip(truth_px)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max);
            out.push((largest, shortest_side_px(&d.corners_px)));
        });
        out
    }

    #[test]
    fn the_subpixel_window_stays_inside_a_module() {
        let square = |w: f64, h: f64| {
            [
                Point2::new(100.0, 100.0),
                Point2::new(100.0 + w, 100.0),
                Point2::new(100.0 + w, 100.0 + h),
                Point2::new(100.0, 100.0 + h),
            ]
        };
        // 4×4 markers: 6 modules across.
        assert_eq!(subpixel_half_window(&square(25.0, 25.0), 6.0, 3), 2);
        assert_eq!(subpixel_half_window(&square(60.0, 60.0), 6.0, 3), 3);
        assert_eq!(subpixel_half_window(&square(12.0, 12.0), 6.0, 3), 1);
        // Foreshortened: the narrow way decides.
        assert_eq!(subpixel_half_window(&square(40.0, 16.0), 6.0, 3), 1);
        // Degenerate corners still give a usable window.
        assert_eq!(subpixel_half_window(&[Point2::origin(); 4], 6.0, 3), 1);
    }

    #[test]
    fn small_markers_corners_stay_on_the_outer_corner() {
        // The first second of fridge-0013 as the 55-take benchmark has it (the same object and
        // rig), its base markers of 17–27 px seen at 60–65° by one camera. With a 7×7
        // `cornerSubPix` window for every marker, 40 of the 58 views of markers under 30 px had
        // a corner over 1.5 px off, the same in every frame set (the window took in the black
        // border's inner corner); 3 with the window kept inside the border.
        let errors = largest_corner_errors(Category::Fridge, 13);
        let small: Vec<f64> = errors
            .iter()
            .filter(|(_, side)| *side < 30.0)
            .map(|(e, _)| *e)
            .collect();
        let off = small.iter().filter(|e| **e > 1.5).count();
        eprintln!(
            "{} views, {} of them of markers under 30 px, {off} of those with a corner over \
             1.5 px off",
            errors.len(),
            small.len()
        );
        assert!(small.len() >= 30, "{}", small.len());
        assert!(off * 10 <= small.len(), "{off} of {}", small.len());
    }
}
