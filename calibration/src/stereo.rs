//! Rig calibration: synchronised board views in several cameras → every camera's intrinsics
//! and its pose relative to camera 0 (`stereoCalibrate` with fixed intrinsics per pair, then a
//! joint refinement of everything over all views).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use pokenet_capture::{SyncOptions, Take};
use pokenet_geom::frame::{Camera, Rig as RigFrame};
use pokenet_geom::{Rig, RigCamera, StreamKind, Transform};
use serde::{Deserialize, Serialize};

use crate::detect::{BoardView, Detector, GreyImage};
use crate::intrinsics::{
    IntrinsicsOptions, IntrinsicsReport, Scan, calibrate_views, intrinsics_to_mats,
};
use crate::refine::{Observation, RefineCamera, refine};
use crate::{Board, CalibrationError};

/// A visitor of synchronised frames: `(set index, timestamp, camera → (source name, image))`.
pub type SetVisitor<'f> = dyn FnMut(
        usize,
        Option<u64>,
        &BTreeMap<String, (String, GreyImage<'_>)>,
    ) -> Result<(), CalibrationError>
    + 'f;

/// Synchronised images of several cameras.
pub trait RigSource {
    /// Names the images for messages.
    fn describe(&self) -> String;
    /// The colour cameras, the reference (camera 0) first.
    fn cameras(&self) -> Vec<String>;
    /// How many sets there are, when known before reading them (for progress bars).
    fn len_hint(&self) -> Option<usize> {
        None
    }
    /// Whether each set was captured at one instant (triggered stills, a stereo camera), so a
    /// view counts even when the board moved between sets. Recordings from free-running cameras
    /// are not: there only views where the board stands still are shared.
    fn simultaneous(&self) -> bool {
        false
    }
    /// Visits the synchronised sets in order; with `only`, just those.
    fn visit_sets(
        &self,
        only: Option<&BTreeSet<usize>>,
        f: &mut SetVisitor<'_>,
    ) -> Result<(), CalibrationError>;
    /// The rig the source was recorded with (device calibration of depth streams), if any.
    fn recorded_rig(&self) -> Option<&Rig> {
        None
    }
}

/// The colour streams of a recording, synchronised by the capture crate.
#[derive(Debug)]
pub struct RecordingRig {
    take: Take,
    cameras: Vec<String>,
}

impl RecordingRig {
    /// Every colour stream of the recording at `path`.
    pub fn open(path: &Path) -> Result<Self, CalibrationError> {
        let take = Take::open(path)?;
        let cameras: Vec<String> = take
            .rig()
            .cameras
            .iter()
            .filter(|c| c.kind == StreamKind::Color)
            .map(|c| c.name.clone())
            .collect();
        if cameras.len() < 2 {
            return Err(CalibrationError::InvalidInput(format!(
                "{} has {} colour stream(s); a rig calibration needs at least 2",
                path.display(),
                cameras.len()
            )));
        }
        Ok(Self { take, cameras })
    }
}

impl RigSource for RecordingRig {
    fn describe(&self) -> String {
        self.take.path().display().to_string()
    }

    fn cameras(&self) -> Vec<String> {
        self.cameras.clone()
    }

    fn recorded_rig(&self) -> Option<&Rig> {
        Some(self.take.rig())
    }

    fn len_hint(&self) -> Option<usize> {
        let info = self.take.stream(&self.cameras[0]).ok()?;
        usize::try_from(info.frame_count).ok()
    }

    fn visit_sets(
        &self,
        only: Option<&BTreeSet<usize>>,
        f: &mut SetVisitor<'_>,
    ) -> Result<(), CalibrationError> {
        let options = SyncOptions {
            reference: Some(self.cameras[0].clone()),
            ..SyncOptions::default()
        };
        for set in self.take.frame_sets(&options)? {
            let set = set?;
            if only.is_some_and(|o| !o.contains(&set.index)) {
                continue;
            }
            let greys: BTreeMap<String, (u32, u32, Vec<u8>)> = set
                .frames
                .iter()
                .filter(|(name, _)| self.cameras.contains(name))
                .filter_map(|(name, frame)| {
                    let (w, h) = frame.image.size();
                    frame.image.to_mono8().map(|g| (name.clone(), (w, h, g)))
                })
                .collect();
            let images: BTreeMap<String, (String, GreyImage<'_>)> = greys
                .iter()
                .map(|(name, (w, h, g))| {
                    (
                        name.clone(),
                        (
                            format!("{} set {} {name}", self.describe(), set.index),
                            GreyImage {
                                width: *w,
                                height: *h,
                                data: g,
                            },
                        ),
                    )
                })
                .collect();
            f(set.index, Some(set.reference_timestamp_ns), &images)?;
        }
        Ok(())
    }
}

/// Image files of several cameras, paired by the number in their names (`left07.jpg` with
/// `right07.jpg`).
#[derive(Debug, Clone)]
pub struct ImagePairs {
    cameras: Vec<(String, BTreeMap<u64, PathBuf>)>,
}

fn number_in(name: &str) -> Option<u64> {
    let digits: String = name
        .chars()
        .rev()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(char::is_ascii_digit)
        .collect();
    digits.chars().rev().collect::<String>().parse().ok()
}

impl ImagePairs {
    /// `(camera, files)` for every camera, the reference first.
    pub fn new(cameras: Vec<(String, Vec<PathBuf>)>) -> Result<Self, CalibrationError> {
        if cameras.len() < 2 {
            return Err(CalibrationError::InvalidInput(
                "a rig calibration needs images of at least 2 cameras".into(),
            ));
        }
        let mut out = Vec::new();
        for (name, files) in cameras {
            let mut by_number = BTreeMap::new();
            for f in files {
                let stem = f
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let Some(n) = number_in(&stem) else {
                    return Err(CalibrationError::InvalidInput(format!(
                        "{} has no number in its name to pair it with the other cameras' images",
                        f.display()
                    )));
                };
                if let Some(other) = by_number.insert(n, f.clone()) {
                    return Err(CalibrationError::InvalidInput(format!(
                        "{} and {} both have number {n}",
                        other.display(),
                        f.display()
                    )));
                }
            }
            out.push((name, by_number));
        }
        Ok(Self { cameras: out })
    }
}

impl RigSource for ImagePairs {
    fn describe(&self) -> String {
        let names: Vec<&str> = self.cameras.iter().map(|(n, _)| n.as_str()).collect();
        format!("image pairs of {}", names.join(", "))
    }

    fn cameras(&self) -> Vec<String> {
        self.cameras.iter().map(|(n, _)| n.clone()).collect()
    }

    fn len_hint(&self) -> Option<usize> {
        self.cameras.iter().map(|(_, files)| files.len()).max()
    }

    /// Numbered image pairs are stills taken together.
    fn simultaneous(&self) -> bool {
        true
    }

    fn visit_sets(
        &self,
        only: Option<&BTreeSet<usize>>,
        f: &mut SetVisitor<'_>,
    ) -> Result<(), CalibrationError> {
        let numbers: BTreeSet<u64> = self
            .cameras
            .iter()
            .flat_map(|(_, m)| m.keys().copied())
            .collect();
        for (set, n) in numbers.iter().enumerate() {
            if only.is_some_and(|o| !o.contains(&set)) {
                continue;
            }
            let mut mats = Vec::new();
            for (name, files) in &self.cameras {
                let Some(path) = files.get(n) else { continue };
                let file = path.display().to_string();
                let mat = opencv::imgcodecs::imread(&file, opencv::imgcodecs::IMREAD_GRAYSCALE)
                    .map_err(CalibrationError::cv("imread"))?;
                if mat.empty() {
                    return Err(CalibrationError::InvalidInput(format!(
                        "cannot read image {file}"
                    )));
                }
                mats.push((name.clone(), file, mat));
            }
            let mut images = BTreeMap::new();
            for (name, file, mat) in &mats {
                images.insert(
                    name.clone(),
                    (
                        file.clone(),
                        GreyImage {
                            width: mat.cols() as u32,
                            height: mat.rows() as u32,
                            data: mat
                                .data_bytes()
                                .map_err(CalibrationError::cv("Mat::data_bytes"))?,
                        },
                    ),
                );
            }
            f(set, None, &images)?;
        }
        Ok(())
    }
}

/// How a rig is calibrated.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigOptions {
    /// The intrinsics stage of every camera.
    pub intrinsics: IntrinsicsOptions,
    /// Fewest corners both cameras must share in a view.
    pub min_common_corners: usize,
    /// Largest number of shared views per camera pair.
    pub max_shared_views: usize,
    /// Refine everything jointly after the pairwise calibration.
    pub refine: bool,
    /// Rig id of the result (default: the recording's).
    pub rig_id: Option<String>,
}

impl Default for RigOptions {
    fn default() -> Self {
        Self {
            intrinsics: IntrinsicsOptions::default(),
            min_common_corners: 8,
            max_shared_views: 40,
            refine: true,
            rig_id: None,
        }
    }
}

/// One camera's pose relative to the reference.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PairReport {
    /// The camera.
    pub camera: String,
    /// The reference camera.
    pub reference: String,
    /// Views both saw, used.
    pub shared_views: usize,
    /// `stereoCalibrate`'s RMS with fixed intrinsics, px.
    pub stereo_rms_px: f64,
    /// Distance between the two cameras, metres.
    pub baseline_m: f64,
    /// Rotation between the two cameras, degrees.
    pub rotation_deg: f64,
}

/// The result of a rig calibration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RigReport {
    /// The calibrated rig (colour cameras calibrated; depth streams from the recording's device
    /// calibration, re-attached to their colour camera).
    pub rig: Rig,
    /// Where the images came from.
    pub source: String,
    /// Each colour camera's intrinsics stage.
    pub cameras: Vec<IntrinsicsReport>,
    /// Each camera against the reference.
    pub pairs: Vec<PairReport>,
    /// RMS per camera after the joint refinement (same order as `cameras`), px.
    pub refined_rms_px: Vec<f64>,
    /// Joint refinement iterations (0 when off).
    pub refine_iterations: usize,
    /// Streams whose calibration was copied from the recording, not calibrated here.
    pub from_device: Vec<String>,
    /// Plain-language warnings.
    pub warnings: Vec<String>,
}

fn rvec_tvec(m: &Mat) -> Result<Vector3<f64>, CalibrationError> {
    let g = |i| {
        m.at::<f64>(i)
            .copied()
            .map_err(CalibrationError::cv("Mat::at"))
    };
    Ok(Vector3::new(g(0)?, g(1)?, g(2)?))
}

fn rotation_from_mat(m: &Mat) -> Result<UnitQuaternion<f64>, CalibrationError> {
    let g = |r, c| {
        m.at_2d::<f64>(r, c)
            .copied()
            .map_err(CalibrationError::cv("Mat::at_2d"))
    };
    let r = nalgebra::Matrix3::new(
        g(0, 0)?,
        g(0, 1)?,
        g(0, 2)?,
        g(1, 0)?,
        g(1, 1)?,
        g(1, 2)?,
        g(2, 0)?,
        g(2, 1)?,
        g(2, 2)?,
    );
    Ok(UnitQuaternion::from_matrix(&r))
}

/// Calibrates a rig from synchronised board views.
pub fn calibrate_rig(
    source: &dyn RigSource,
    board: &Board,
    given: &BTreeMap<String, pokenet_geom::CameraIntrinsics>,
    options: &RigOptions,
    progress: &dyn Fn(usize),
) -> Result<RigReport, CalibrationError> {
    let detector = Detector::new(board)?;
    let cameras = source.cameras();
    let reference = cameras[0].clone();
    let source_name = source.describe();
    // Pass 1: the board in every camera of every set.
    let mut scans: BTreeMap<String, Scan> = cameras
        .iter()
        .map(|c| (c.clone(), Scan::default()))
        .collect();
    let mut sets = 0;
    source.visit_sets(None, &mut |set, ts, images| {
        for (cam, (name, image)) in images {
            let d = detector.detect(image, name, set, ts, None)?;
            if let Some(scan) = scans.get_mut(cam) {
                scan.add((image.width, image.height), d);
            }
        }
        sets += 1;
        progress(sets);
        Ok(())
    })?;
    // Intrinsics of every camera (unless given), from its own views.
    let mut reports: Vec<IntrinsicsReport> = Vec::new();
    let mut intrinsics: BTreeMap<String, pokenet_geom::CameraIntrinsics> = BTreeMap::new();
    for cam in &cameras {
        let scan = scans[cam].clone();
        let label = format!("{source_name}, camera {cam}");
        let mut again = |wanted: &BTreeSet<usize>,
                         k: &pokenet_geom::CameraIntrinsics|
         -> Result<BTreeMap<usize, BoardView>, CalibrationError> {
            let mut out = BTreeMap::new();
            source.visit_sets(Some(wanted), &mut |set, ts, images| {
                if let Some((name, image)) = images.get(cam)
                    && let Some(v) = detector.detect(image, name, set, ts, Some(k))?.view
                {
                    out.insert(set, v);
                }
                Ok(())
            })?;
            Ok(out)
        };
        let mut report = calibrate_views(
            cam,
            board,
            &detector,
            scan,
            &options.intrinsics,
            &label,
            &mut again,
        )?;
        if let Some(k) = given.get(cam) {
            if (k.width_px, k.height_px)
                != (report.intrinsics.width_px, report.intrinsics.height_px)
            {
                return Err(CalibrationError::InvalidInput(format!(
                    "the intrinsics given for {cam} are for {}x{} images, the recording's are {}x{}",
                    k.width_px,
                    k.height_px,
                    report.intrinsics.width_px,
                    report.intrinsics.height_px
                )));
            }
            report.intrinsics = *k;
            report
                .warnings
                .push("intrinsics were given; this stage's own estimate is not used".into());
        }
        intrinsics.insert(cam.clone(), report.intrinsics);
        reports.push(report);
    }
    // All detected views per camera (first pass; the refined ones for used views).
    let mut views: BTreeMap<String, BTreeMap<usize, BoardView>> = BTreeMap::new();
    for (cam, scan) in &scans {
        views.insert(
            cam.clone(),
            scan.views.iter().map(|v| (v.index, v.clone())).collect(),
        );
    }
    for r in &reports {
        for v in &r.used_views {
            views
                .get_mut(&r.camera)
                .map(|m| m.insert(v.index, v.clone()));
        }
    }
    let corners = board.inner_corners();
    // Pairwise: stereoCalibrate with fixed intrinsics for every camera against the reference.
    let mut pairs = Vec::new();
    let mut shared_sets: BTreeSet<usize> = BTreeSet::new();
    // Per camera, the sets its pair calibration kept (after its outlier pass).
    let mut chosen_sets: BTreeMap<String, BTreeSet<usize>> = BTreeMap::new();
    let mut camera_from_rig: BTreeMap<String, Isometry3<f64>> = BTreeMap::new();
    camera_from_rig.insert(reference.clone(), Isometry3::identity());
    let ref_views = &views[&reference];
    // Only views where the board stands still in both cameras: the cameras' clocks differ.
    let simultaneous = source.simultaneous();
    let still: BTreeMap<String, BTreeSet<usize>> = scans
        .iter()
        .map(|(cam, scan)| {
            let moving = crate::intrinsics::motion_px(&scan.views);
            let set = scan
                .views
                .iter()
                .zip(moving)
                .filter(|(_, m)| {
                    simultaneous || m.is_some_and(|m| m <= options.intrinsics.still_px)
                })
                .map(|(v, _)| v.index)
                .collect();
            (cam.clone(), set)
        })
        .collect();
    for cam in &cameras[1..] {
        let cam_views = &views[cam];
        let mut shared: Vec<(usize, Vec<u32>)> = Vec::new();
        for (set, rv) in ref_views {
            if !(still[&reference].contains(set) && still[cam].contains(set)) {
                continue;
            }
            let Some(cv) = cam_views.get(set) else {
                continue;
            };
            let ids: BTreeSet<u32> = cv.corners.iter().map(|c| c.0).collect();
            let common: Vec<u32> = rv
                .corners
                .iter()
                .map(|c| c.0)
                .filter(|id| ids.contains(id))
                .collect();
            if common.len() >= options.min_common_corners {
                shared.push((*set, common));
            }
        }
        // Distinct views only: a board held still gives many copies.
        let size = (
            intrinsics[&reference].width_px,
            intrinsics[&reference].height_px,
        );
        let diagonal = f64::from(size.0).hypot(f64::from(size.1));
        let mut chosen: Vec<(usize, Vec<u32>)> = Vec::new();
        for (set, common) in shared {
            let rv = &ref_views[&set];
            let moved = chosen.iter().all(|(s, _)| {
                let other = &ref_views[s];
                let om: BTreeMap<u32, nalgebra::Point2<f64>> =
                    other.corners.iter().copied().collect();
                let d: Vec<f64> = rv
                    .corners
                    .iter()
                    .filter_map(|(id, p)| om.get(id).map(|q| (p - q).norm()))
                    .collect();
                d.len() * 2 < rv.corners.len()
                    || d.iter().sum::<f64>() / d.len() as f64
                        > options.intrinsics.duplicate_fraction * diagonal
            });
            if moved {
                chosen.push((set, common));
            }
        }
        if chosen.len() > options.max_shared_views {
            let step = chosen.len() as f64 / options.max_shared_views as f64;
            chosen = (0..options.max_shared_views)
                .map(|i| chosen[(i as f64 * step) as usize].clone())
                .collect();
        }
        if chosen.len() < 3 {
            return Err(CalibrationError::TooFewViews {
                found: chosen.len(),
                needed: 3,
                why: format!(
                    "views where {reference} and {cam} both see {} or more corners of the board; show it to both cameras at once",
                    options.min_common_corners
                ),
                source_name: source_name.clone(),
            });
        }
        let build = |chosen: &[(usize, Vec<u32>)]| {
            let mut obj: Vector<Vector<Point3f>> = Vector::new();
            let mut img0: Vector<Vector<Point2f>> = Vector::new();
            let mut img1: Vector<Vector<Point2f>> = Vector::new();
            for (set, common) in chosen {
                let rm: BTreeMap<u32, nalgebra::Point2<f64>> =
                    ref_views[set].corners.iter().copied().collect();
                let cm: BTreeMap<u32, nalgebra::Point2<f64>> =
                    cam_views[set].corners.iter().copied().collect();
                obj.push(
                    common
                        .iter()
                        .map(|id| {
                            let p = corners[*id as usize];
                            Point3f::new(p.x as f32, p.y as f32, 0.0)
                        })
                        .collect(),
                );
                img0.push(
                    common
                        .iter()
                        .map(|id| {
                            let p = rm[id];
                            Point2f::new(p.x as f32, p.y as f32)
                        })
                        .collect(),
                );
                img1.push(
                    common
                        .iter()
                        .map(|id| {
                            let p = cm[id];
                            Point2f::new(p.x as f32, p.y as f32)
                        })
                        .collect(),
                );
            }
            (obj, img0, img1)
        };
        // stereoCalibrate with fixed intrinsics; views whose error is far above the others'
        // (a mis-detection, a frame pair that is not simultaneous) are dropped and it runs again.
        let mut r = Mat::default();
        let mut t = Mat::default();
        let mut rms = f64::INFINITY;
        for _ in 0..4 {
            let (obj, img0, img1) = build(&chosen);
            let (mut k0, mut d0) = intrinsics_to_mats(&intrinsics[&reference])?;
            let (mut k1, mut d1) = intrinsics_to_mats(&intrinsics[cam])?;
            let mut e = Mat::default();
            let mut f = Mat::default();
            let mut per_view = Mat::default();
            rms = opencv::calib3d::stereo_calibrate_extended(
                &obj,
                &img0,
                &img1,
                &mut k0,
                &mut d0,
                &mut k1,
                &mut d1,
                Size::new(size.0 as i32, size.1 as i32),
                &mut r,
                &mut t,
                &mut e,
                &mut f,
                &mut per_view,
                opencv::calib3d::CALIB_FIX_INTRINSIC,
                TermCriteria::new(3, 100, 1e-10).map_err(CalibrationError::cv("TermCriteria"))?,
            )
            .map_err(CalibrationError::cv("stereoCalibrate"))?;
            // Per view: the larger of its two cameras' errors.
            let errors: Vec<f64> = (0..chosen.len() as i32)
                .map(|i| {
                    let a = per_view
                        .at_2d::<f64>(i, 0)
                        .copied()
                        .unwrap_or(f64::INFINITY);
                    let b = per_view
                        .at_2d::<f64>(i, 1)
                        .copied()
                        .unwrap_or(f64::INFINITY);
                    a.max(b)
                })
                .collect();
            let mut sorted = errors.clone();
            sorted.sort_by(f64::total_cmp);
            let median = sorted[sorted.len() / 2];
            let limit = (options.intrinsics.outlier_factor * median).max(median + 0.2);
            let keep: Vec<bool> = errors.iter().map(|e| *e <= limit).collect();
            if keep.iter().all(|k| *k) || keep.iter().filter(|k| **k).count() < 3 {
                break;
            }
            let mut i = 0;
            chosen.retain(|_| {
                i += 1;
                keep[i - 1]
            });
        }
        shared_sets.extend(chosen.iter().map(|(s, _)| *s));
        chosen_sets.insert(cam.clone(), chosen.iter().map(|(s, _)| *s).collect());
        let pose =
            Isometry3::from_parts(Translation3::from(rvec_tvec(&t)?), rotation_from_mat(&r)?);
        camera_from_rig.insert(cam.clone(), pose);
        pairs.push(PairReport {
            camera: cam.clone(),
            reference: reference.clone(),
            shared_views: chosen.len(),
            stereo_rms_px: rms,
            baseline_m: pose.translation.vector.norm(),
            rotation_deg: pose.rotation.angle().to_degrees(),
        });
    }
    // Joint refinement over every used view of every camera.
    let mut refined_rms = reports.iter().map(|r| r.rms_px).collect::<Vec<_>>();
    let mut iterations = 0;
    if options.refine {
        let mut ref_cams: Vec<RefineCamera> = cameras
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let mut rc = RefineCamera::new(&intrinsics[c], camera_from_rig[c], i == 0);
                let o = &options.intrinsics;
                rc.fixed_aspect = o.fix_aspect_ratio;
                rc.fixed[6] = o.zero_tangent;
                rc.fixed[7] = o.zero_tangent;
                rc.fixed[8] = o.fix_k3;
                if given.contains_key(c) {
                    rc.fixed = [true; 9];
                }
                rc
            })
            .collect();
        // Sets used: every camera's intrinsic views and the shared views.
        let mut used_sets: BTreeSet<usize> = reports
            .iter()
            .flat_map(|r| r.used_views.iter().map(|v| v.index))
            .collect();
        used_sets.extend(&shared_sets);
        let set_list: Vec<usize> = used_sets.into_iter().collect();
        let mut poses: Vec<Isometry3<f64>> = Vec::new();
        let mut obs: Vec<Observation> = Vec::new();
        for set in &set_list {
            // One board pose per set for the cameras whose pair calibration kept the set (the
            // board stood still, or the set was taken at one instant, and the views agreed);
            // every other view gets a pose of its own (a moving board was in a different place
            // for each unsynchronised camera).
            let seen: Vec<(usize, &String)> = cameras
                .iter()
                .enumerate()
                .filter(|(_, c)| views[*c].contains_key(set))
                .collect();
            let in_group = |cam: &String| {
                if *cam == reference {
                    chosen_sets.values().any(|c| c.contains(set))
                } else {
                    chosen_sets.get(cam).is_some_and(|c| c.contains(set))
                }
            };
            let mut pose_of_set: Option<usize> = None;
            for (ci, cam) in seen {
                let v = &views[cam][set];
                let shared = in_group(cam);
                let index = match (shared, pose_of_set) {
                    (true, Some(p)) => p,
                    _ => {
                        let Some(camera_from_board) = solve_pose(board, v, &intrinsics[cam])?
                        else {
                            continue;
                        };
                        poses.push(camera_from_rig[cam].inverse() * camera_from_board);
                        if shared {
                            pose_of_set = Some(poses.len() - 1);
                        }
                        poses.len() - 1
                    }
                };
                obs.push(Observation {
                    camera: ci,
                    pose: index,
                    board_points: v
                        .corners
                        .iter()
                        .map(|(id, _)| corners[*id as usize])
                        .collect(),
                    pixels: v.corners.iter().map(|(_, p)| *p).collect(),
                });
            }
        }
        let result = refine(&mut ref_cams, &mut poses, &obs, 60);
        iterations = result.iterations;
        refined_rms = result.rms_px.clone();
        for (i, cam) in cameras.iter().enumerate() {
            if let Some(k) = ref_cams[i].to_intrinsics() {
                intrinsics.insert(cam.clone(), k);
            }
            camera_from_rig.insert(cam.clone(), ref_cams[i].camera_from_rig);
        }
        for p in &mut pairs {
            let pose = camera_from_rig[&p.camera];
            p.baseline_m = pose.translation.vector.norm();
            p.rotation_deg = pose.rotation.angle().to_degrees();
        }
    }
    // The rig: calibrated colour cameras, plus depth streams re-attached to their colour camera
    // with the device's own extrinsic.
    let recorded = source.recorded_rig();
    let mut rig_cameras: Vec<RigCamera> = cameras
        .iter()
        .map(|c| RigCamera {
            name: c.clone(),
            kind: StreamKind::Color,
            device_of: None,
            intrinsics: intrinsics[c],
            camera_from_rig: Transform::<Camera, RigFrame>::from_isometry(camera_from_rig[c]),
        })
        .collect();
    let mut from_device = Vec::new();
    if let Some(rec) = recorded {
        for depth in rec.cameras.iter().filter(|c| c.kind == StreamKind::Depth) {
            let Some(colour) = depth.device_of.as_ref() else {
                continue;
            };
            let (Ok(rec_colour), Some(new_colour)) =
                (rec.camera(colour), camera_from_rig.get(colour))
            else {
                continue;
            };
            let depth_from_colour = depth.camera_from_rig * rec_colour.camera_from_rig.inverse();
            let camera_from_rig_new =
                depth_from_colour * Transform::<Camera, RigFrame>::from_isometry(*new_colour);
            rig_cameras.push(RigCamera {
                camera_from_rig: camera_from_rig_new,
                ..depth.clone()
            });
            from_device.push(depth.name.clone());
        }
    }
    let rig = Rig {
        id: options
            .rig_id
            .clone()
            .or_else(|| recorded.map(|r| r.id.clone()))
            .unwrap_or_else(|| "rig".into()),
        cameras: rig_cameras,
    };
    rig.validate()
        .map_err(|e| CalibrationError::InvalidInput(format!("calibrated rig: {e}")))?;
    let mut warnings = Vec::new();
    for (r, rms) in reports.iter().zip(&refined_rms) {
        let limit = crate::rms_limit_px((r.intrinsics.width_px, r.intrinsics.height_px));
        if *rms > limit {
            warnings.push(format!("{}: RMS {rms:.2} px after the joint refinement is high (expect below {limit:.2} px)", r.camera));
        }
    }
    for p in &pairs {
        if p.shared_views < 8 {
            warnings.push(format!(
                "{} and {} saw the board together in only {} distinct views; 10 or more pin the extrinsic down",
                p.reference, p.camera, p.shared_views
            ));
        }
    }
    if !from_device.is_empty() {
        warnings.push(format!(
            "{} kept the device's own calibration (the board is not visible in depth)",
            from_device.join(", ")
        ));
    }
    Ok(RigReport {
        rig,
        source: source_name,
        cameras: reports,
        pairs,
        refined_rms_px: refined_rms,
        refine_iterations: iterations,
        from_device,
        warnings,
    })
}

/// The board pose in a view (`camera_from_board`), by `PnP`.
fn solve_pose(
    board: &Board,
    view: &BoardView,
    k: &pokenet_geom::CameraIntrinsics,
) -> Result<Option<Isometry3<f64>>, CalibrationError> {
    let corners = board.inner_corners();
    let obj: Vector<Point3f> = view
        .corners
        .iter()
        .map(|(id, _)| {
            let p: Point3<f64> = corners[*id as usize];
            Point3f::new(p.x as f32, p.y as f32, 0.0)
        })
        .collect();
    let img: Vector<Point2f> = view
        .corners
        .iter()
        .map(|(_, p)| Point2f::new(p.x as f32, p.y as f32))
        .collect();
    let (km, d) = intrinsics_to_mats(k)?;
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    let ok = opencv::calib3d::solve_pnp(
        &obj,
        &img,
        &km,
        &d,
        &mut rvec,
        &mut tvec,
        false,
        opencv::calib3d::SOLVEPNP_ITERATIVE,
    )
    .map_err(CalibrationError::cv("solvePnP"))?;
    if !ok {
        return Ok(None);
    }
    Ok(Some(Isometry3::from_parts(
        Translation3::from(rvec_tvec(&tvec)?),
        UnitQuaternion::from_scaled_axis(rvec_tvec(&rvec)?),
    )))
}
