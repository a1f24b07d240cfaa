//! QA pictures of a labelled take: each joint's state over time, and one frame with the fitted
//! axes drawn on it.

use nalgebra::{Point3, Vector3};
use opencv::core::{Mat, Point, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use pokenet_capture::{SyncOptions, Take};
use pokenet_geom::{Rig, StreamKind};

use crate::{AnnotateError, JointKind, Labels, Tracking};

// By value: it is `map_err`'s argument.
#[allow(clippy::needless_pass_by_value)]
fn cv(e: opencv::Error) -> AnnotateError {
    AnnotateError::Picture(e.to_string())
}

fn png(mat: &Mat) -> Result<Vec<u8>, AnnotateError> {
    let mut buf = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", mat, &mut buf, &Vector::new()).map_err(cv)?;
    Ok(buf.to_vec())
}

fn text(mat: &mut Mat, s: &str, at: Point, colour: Scalar) -> Result<(), AnnotateError> {
    imgproc::put_text(
        mat,
        s,
        at,
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.5,
        colour,
        1,
        imgproc::LINE_AA,
        false,
    )
    .map_err(cv)
}

/// One panel per joint: state (degrees or millimetres) against time (seconds), inliers blue,
/// outliers red, unseen frames left out, each operation's onset as a green line.
fn states_png(labels: &Labels) -> Result<Vec<u8>, AnnotateError> {
    let (w, panel_h) = (900, 220);
    let panels = labels.joints.len().max(1) as i32;
    let mut mat = Mat::new_rows_cols_with_default(
        panel_h * panels,
        w,
        opencv::core::CV_8UC3,
        Scalar::all(255.0),
    )
    .map_err(cv)?;
    let t0 = labels.timestamps_ns.first().copied().unwrap_or(0);
    let t_end = labels
        .timestamps_ns
        .last()
        .copied()
        .unwrap_or(t0 + 1)
        .max(t0 + 1);
    let x_of = |t: u64| {
        60 + ((t.saturating_sub(t0)) as f64 / (t_end - t0) as f64 * f64::from(w - 80)) as i32
    };
    if labels.joints.is_empty() {
        text(
            &mut mat,
            "no joints labelled",
            Point::new(20, 40),
            Scalar::all(0.0),
        )?;
    }
    for (k, j) in labels.joints.iter().enumerate() {
        let top = k as i32 * panel_h;
        let scale = if j.kind == JointKind::Revolute {
            180.0 / std::f64::consts::PI
        } else {
            1000.0
        };
        let unit = if j.kind == JointKind::Revolute {
            "deg"
        } else {
            "mm"
        };
        let values: Vec<f64> = j.states.iter().flatten().map(|q| q * scale).collect();
        let lo = values
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .min(0.0);
        let hi = values
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            .max(lo + 1e-6);
        let y_of =
            |v: f64| top + panel_h - 30 - ((v - lo) / (hi - lo) * f64::from(panel_h - 60)) as i32;
        imgproc::rectangle_points(
            &mut mat,
            Point::new(60, top + 30),
            Point::new(w - 20, top + panel_h - 30),
            Scalar::all(200.0),
            1,
            imgproc::LINE_8,
            0,
        )
        .map_err(cv)?;
        for op in &j.operations {
            let x = x_of(op.onset_ns);
            imgproc::line(
                &mut mat,
                Point::new(x, top + 30),
                Point::new(x, top + panel_h - 30),
                Scalar::new(0.0, 160.0, 0.0, 0.0),
                1,
                imgproc::LINE_8,
                0,
            )
            .map_err(cv)?;
        }
        for (f, q) in j.states.iter().enumerate() {
            let Some(q) = q else { continue };
            let colour = if j.inlier[f] {
                Scalar::new(180.0, 90.0, 0.0, 0.0)
            } else {
                Scalar::new(0.0, 0.0, 220.0, 0.0)
            };
            imgproc::circle(
                &mut mat,
                Point::new(x_of(labels.timestamps_ns[f]), y_of(q * scale)),
                2,
                colour,
                -1,
                imgproc::LINE_8,
                0,
            )
            .map_err(cv)?;
        }
        text(
            &mut mat,
            &format!(
                "{} ({}): {:.1} .. {:.1} {unit}; green: operation onsets, red: outliers",
                j.name, j.kind, lo, hi
            ),
            Point::new(60, top + 20),
            Scalar::all(0.0),
        )?;
        text(
            &mut mat,
            &format!("{hi:.0}"),
            Point::new(5, top + 40),
            Scalar::all(80.0),
        )?;
        text(
            &mut mat,
            &format!("{lo:.0}"),
            Point::new(5, top + panel_h - 30),
            Scalar::all(80.0),
        )?;
        let secs = (t_end - t0) as f64 * 1e-9;
        text(
            &mut mat,
            &format!("{secs:.1} s"),
            Point::new(w - 70, top + panel_h - 10),
            Scalar::all(80.0),
        )?;
    }
    png(&mat)
}

/// The frame where most links are seen, in the colour camera of the labels' frame (its device,
/// or the first colour camera), with every joint's axis drawn (±25 cm about the anchor) and
/// named.
fn axes_png(
    take: &Take,
    rig: &Rig,
    labels: &Labels,
    tracking: &Tracking,
) -> Result<Option<Vec<u8>>, AnnotateError> {
    let reference = rig
        .camera(&labels.frame)
        .map_err(|e| AnnotateError::Picture(e.to_string()))?;
    let colour = reference
        .device_of
        .as_ref()
        .and_then(|d| rig.camera(d).ok())
        .or_else(|| rig.cameras.iter().find(|c| c.kind == StreamKind::Color));
    let Some(colour) = colour else {
        return Ok(None);
    };
    let best = (0..tracking.frames.len()).max_by_key(|&f| {
        tracking
            .links
            .iter()
            .filter(|l| l.poses[f].is_some())
            .count()
    });
    let Some(best) = best else {
        return Ok(None);
    };
    let wanted = tracking.frames[best].index;
    let options = SyncOptions {
        reference: Some(tracking.reference.clone()),
        ..SyncOptions::default()
    };
    // Only the chunks holding that set's frames are read (the take's chunk index).
    let set = take
        .frame_set(&options, wanted)
        .map_err(|e| AnnotateError::Take {
            path: take.path().to_owned(),
            reason: e.to_string(),
        })?;
    let grey = set.frames.get(&colour.name).and_then(|frame| {
        let (w, h) = frame.image.size();
        frame.image.to_mono8().map(|g| (w, h, g))
    });
    let Some((w, h, grey)) = grey else {
        return Ok(None);
    };
    let mono = Mat::new_rows_cols_with_data(h as i32, w as i32, &grey).map_err(cv)?;
    let mut mat = Mat::default();
    imgproc::cvt_color(&mono, &mut mat, imgproc::COLOR_GRAY2BGR, 0).map_err(cv)?;
    // colour_from_reference = colour_from_rig · rig_from_reference.
    let colour_from_reference = colour.camera_from_rig * reference.camera_from_rig.inverse();
    for j in &labels.joints {
        let anchor = Point3::from(j.anchor_m);
        let axis = Vector3::from(j.axis);
        let project = |p: Point3<f64>| {
            colour
                .intrinsics
                .project(&colour_from_reference.transform_point(&p))
        };
        let (Some(a), Some(b), Some(c)) = (
            project(anchor - axis * 0.25),
            project(anchor + axis * 0.25),
            project(anchor),
        ) else {
            continue;
        };
        let to = |p: nalgebra::Point2<f64>| Point::new(p.x.round() as i32, p.y.round() as i32);
        let colour = if j.kind == JointKind::Revolute {
            Scalar::new(0.0, 140.0, 255.0, 0.0)
        } else {
            Scalar::new(255.0, 120.0, 0.0, 0.0)
        };
        imgproc::arrowed_line(&mut mat, to(a), to(b), colour, 3, imgproc::LINE_AA, 0, 0.08)
            .map_err(cv)?;
        imgproc::circle(&mut mat, to(c), 6, colour, -1, imgproc::LINE_AA, 0).map_err(cv)?;
        text(
            &mut mat,
            &format!("{} ({})", j.name, j.kind),
            Point::new(to(c).x + 10, to(c).y - 10),
            colour,
        )?;
    }
    Ok(Some(png(&mat)?))
}

/// The QA pictures of a labelled take, named: `states.png` and, when a frame shows the links,
/// `axes.png`.
pub fn qa_pictures(
    take: &Take,
    rig: &Rig,
    labels: &Labels,
    tracking: &Tracking,
) -> Result<Vec<(String, Vec<u8>)>, AnnotateError> {
    let mut out = vec![("states.png".to_owned(), states_png(labels)?)];
    if let Some(axes) = axes_png(take, rig, labels, tracking)? {
        out.push(("axes.png".to_owned(), axes));
    }
    Ok(out)
}
