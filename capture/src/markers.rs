//! Feedback while recording: downscaled previews of frames and `ArUco` detection on them, so the
//! operator sees which links of the object the cameras see.

use std::collections::BTreeMap;

use opencv::core::{Mat, Point2f, Ptr, Scalar, Size, Vec3b, Vector, VectorToVec};
use opencv::imgproc;

use crate::error::{CaptureError, Result};
use crate::image::FrameImage;
use crate::object::{ArucoDictionary, ObjectDescription};

/// A downscaled copy of a colour frame: BGR (to draw on and encode) and grey (to detect in).
pub(crate) struct Preview {
    pub(crate) bgr: Mat,
    pub(crate) grey: Mat,
}

fn dims(width: u32, height: u32) -> Result<(i32, i32)> {
    match (i32::try_from(height), i32::try_from(width)) {
        (Ok(r), Ok(c)) => Ok((r, c)),
        _ => Err(CaptureError::BadImage {
            what: "image too large for a preview".into(),
        }),
    }
}

/// The size a preview of a `width`×`height` image has: at most `max_width` wide, aspect kept.
pub(crate) fn preview_size(width: u32, height: u32, max_width: u32) -> (i32, i32) {
    let max_width = max_width.max(16);
    let (w, h) = if width <= max_width {
        (width, height)
    } else {
        let h = (u64::from(height) * u64::from(max_width) / u64::from(width.max(1))).max(1);
        (max_width, u32::try_from(h).unwrap_or(1))
    };
    (
        i32::try_from(w).unwrap_or(i32::MAX),
        i32::try_from(h).unwrap_or(i32::MAX),
    )
}

/// A preview of a colour frame at most `max_width` pixels wide; `None` for depth.
pub(crate) fn preview(image: &FrameImage, max_width: u32) -> Result<Option<Preview>> {
    let what = "making a preview";
    let (width, height) = image.size();
    let (rows, cols) = dims(width, height)?;
    let (pw, ph) = preview_size(width, height, max_width);
    let interpolation = imgproc::INTER_AREA;
    let mut small = Mat::default();
    let (bgr_code, grey_code) = match image {
        FrameImage::Rgb8 { data, .. } => {
            let mat = Mat::new_rows_cols_with_bytes::<Vec3b>(rows, cols, data)
                .map_err(CaptureError::opencv(what))?;
            imgproc::resize(&mat, &mut small, Size::new(pw, ph), 0.0, 0.0, interpolation)
                .map_err(CaptureError::opencv(what))?;
            (imgproc::COLOR_RGB2BGR, imgproc::COLOR_RGB2GRAY)
        }
        FrameImage::Mono8 { data, .. } => {
            let mat = Mat::new_rows_cols_with_data(rows, cols, data.as_slice())
                .map_err(CaptureError::opencv(what))?;
            imgproc::resize(&mat, &mut small, Size::new(pw, ph), 0.0, 0.0, interpolation)
                .map_err(CaptureError::opencv(what))?;
            (imgproc::COLOR_GRAY2BGR, -1)
        }
        FrameImage::Depth16 { .. } => return Ok(None),
    };
    let mut bgr = Mat::default();
    imgproc::cvt_color(&small, &mut bgr, bgr_code, 0).map_err(CaptureError::opencv(what))?;
    let grey = if grey_code < 0 {
        small
    } else {
        let mut g = Mat::default();
        imgproc::cvt_color(&small, &mut g, grey_code, 0).map_err(CaptureError::opencv(what))?;
        g
    };
    Ok(Some(Preview { bgr, grey }))
}

/// A depth frame downscaled (nearest neighbour, so no invented depths) to at most `max_width`.
pub(crate) fn depth_preview(image: &FrameImage, max_width: u32) -> Option<(u32, u32, Vec<u16>)> {
    let FrameImage::Depth16 {
        width,
        height,
        data_mm,
    } = image
    else {
        return None;
    };
    let (pw, ph) = preview_size(*width, *height, max_width);
    let (pw, ph) = (u32::try_from(pw).ok()?, u32::try_from(ph).ok()?);
    let mut out = Vec::with_capacity((pw * ph) as usize);
    for y in 0..ph {
        let sy = (u64::from(y) * u64::from(*height) / u64::from(ph)) as usize;
        for x in 0..pw {
            let sx = (u64::from(x) * u64::from(*width) / u64::from(pw)) as usize;
            out.push(data_mm[sy * (*width as usize) + sx]);
        }
    }
    Some((pw, ph, out))
}

/// JPEG bytes of a preview.
pub(crate) fn encode_jpeg(bgr: &Mat, quality: i32) -> Result<Vec<u8>> {
    let mut out = Vector::<u8>::new();
    let params = Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, quality]);
    opencv::imgcodecs::imencode(".jpg", bgr, &mut out, &params)
        .map_err(CaptureError::opencv("encoding a preview as JPEG"))?;
    Ok(out.to_vec())
}

/// The markers found in one image, by link.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub(crate) struct Sighting {
    /// Number of markers of each link (index into the object's links) found.
    pub(crate) per_link: BTreeMap<usize, usize>,
    /// Markers found whose id is on no link of the object.
    pub(crate) unknown: usize,
}

/// `ArUco` detection for an object description: which link each detected marker is on.
pub(crate) struct MarkerDetector {
    dictionary: Ptr<opencv::aruco::Dictionary>,
    params: Ptr<opencv::aruco::DetectorParameters>,
    link_of: BTreeMap<i32, usize>,
}

impl MarkerDetector {
    pub(crate) fn new(object: &ObjectDescription) -> Result<Self> {
        let dict = ArucoDictionary::by_name(&object.dictionary).ok_or_else(|| {
            CaptureError::invalid(format!("unknown marker dictionary {:?}", object.dictionary))
        })?;
        let dictionary = opencv::aruco::get_predefined_dictionary_i32(dict.opencv_id)
            .map_err(CaptureError::opencv("loading the marker dictionary"))?;
        let params = opencv::aruco::DetectorParameters::create()
            .map_err(CaptureError::opencv("creating the marker detector"))?;
        let mut link_of = BTreeMap::new();
        for (l, link) in object.links.iter().enumerate() {
            for m in &link.markers {
                if let Ok(id) = i32::try_from(m.id) {
                    link_of.insert(id, l);
                }
            }
        }
        Ok(Self {
            dictionary,
            params,
            link_of,
        })
    }

    /// Detects markers in a grey image; with `draw`, outlines them (green: on a link, red: not
    /// the object's) in that BGR image, which must have the grey image's size.
    pub(crate) fn detect(&self, grey: &Mat, draw: Option<&mut Mat>) -> Result<Sighting> {
        let what = "detecting markers";
        let mut corners: Vector<Vector<Point2f>> = Vector::new();
        let mut ids: Vector<i32> = Vector::new();
        let mut rejected: Vector<Vector<Point2f>> = Vector::new();
        opencv::aruco::detect_markers(
            grey,
            &self.dictionary,
            &mut corners,
            &mut ids,
            &self.params,
            &mut rejected,
        )
        .map_err(CaptureError::opencv(what))?;
        let mut sighting = Sighting::default();
        let mut known_corners: Vector<Vector<Point2f>> = Vector::new();
        let mut known_ids: Vector<i32> = Vector::new();
        let mut other_corners: Vector<Vector<Point2f>> = Vector::new();
        for (id, c) in ids.iter().zip(corners.iter()) {
            match self.link_of.get(&id) {
                Some(l) => {
                    *sighting.per_link.entry(*l).or_default() += 1;
                    known_corners.push(c);
                    known_ids.push(id);
                }
                None => {
                    sighting.unknown += 1;
                    other_corners.push(c);
                }
            }
        }
        if let Some(bgr) = draw {
            if !known_corners.is_empty() {
                opencv::aruco::draw_detected_markers(
                    bgr,
                    &known_corners,
                    &known_ids,
                    Scalar::new(0.0, 255.0, 0.0, 0.0),
                )
                .map_err(CaptureError::opencv(what))?;
            }
            if !other_corners.is_empty() {
                opencv::aruco::draw_detected_markers(
                    bgr,
                    &other_corners,
                    &Vector::<i32>::new(),
                    Scalar::new(0.0, 0.0, 255.0, 0.0),
                )
                .map_err(CaptureError::opencv(what))?;
            }
        }
        Ok(sighting)
    }
}

#[cfg(test)]
mod tests {
    use opencv::core::MatTraitConst;

    use super::*;

    #[test]
    fn preview_keeps_aspect() {
        assert_eq!(preview_size(1280, 720, 640), (640, 360));
        assert_eq!(preview_size(320, 240, 640), (320, 240));
        let img = FrameImage::Rgb8 {
            width: 64,
            height: 48,
            data: vec![100; 64 * 48 * 3],
        };
        let p = preview(&img, 32).unwrap().unwrap();
        assert_eq!(p.grey.cols(), 32);
        assert_eq!(p.grey.rows(), 24);
        assert_eq!(p.bgr.channels(), 3);
        let depth = FrameImage::Depth16 {
            width: 32,
            height: 2,
            data_mm: (0..64).collect(),
        };
        let every_other: Vec<u16> = (0..16).map(|i| i * 2).collect();
        assert_eq!(depth_preview(&depth, 16), Some((16, 1, every_other)));
    }

    #[test]
    fn detects_a_drawn_marker_on_its_link() {
        let yaml = "format_version: 1\nobject_id: o\ncategory: c\ninstance: i\n\
                    dictionary: DICT_4X4_50\nlinks:\n- name: base\n  markers:\n  - id: 3\n    \
                    side_m: 0.05\n- name: door\n  markers:\n  - id: 7\n    side_m: 0.05\n";
        let object = ObjectDescription::from_yaml_str(yaml).unwrap();
        let det = MarkerDetector::new(&object).unwrap();
        let dict = opencv::aruco::get_predefined_dictionary_i32(0).unwrap();
        let mut marker = Mat::default();
        opencv::aruco::draw_marker(&dict, 7, 120, &mut marker, 1).unwrap();
        let mut canvas =
            Mat::new_rows_cols_with_default(240, 320, opencv::core::CV_8UC1, Scalar::all(255.0))
                .unwrap();
        let mut roi =
            Mat::roi_mut(&mut canvas, opencv::core::Rect::new(100, 60, 120, 120)).unwrap();
        marker.copy_to(&mut roi).unwrap();
        let s = det.detect(&canvas, None).unwrap();
        assert_eq!(s.per_link.get(&1), Some(&1), "{s:?}");
        assert_eq!(s.unknown, 0);
    }
}
