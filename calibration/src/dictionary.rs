use opencv::aruco::PREDEFINED_DICTIONARY_NAME as Cv;
use opencv::core::{Mat, Ptr};
use opencv::prelude::*;

use crate::CalibrationError;

/// The OpenCV predefined dictionaries by name, with their marker count.
const DICTIONARIES: &[(&str, Cv, u32)] = &[
    ("DICT_4X4_50", Cv::DICT_4X4_50, 50),
    ("DICT_4X4_100", Cv::DICT_4X4_100, 100),
    ("DICT_4X4_250", Cv::DICT_4X4_250, 250),
    ("DICT_4X4_1000", Cv::DICT_4X4_1000, 1000),
    ("DICT_5X5_50", Cv::DICT_5X5_50, 50),
    ("DICT_5X5_100", Cv::DICT_5X5_100, 100),
    ("DICT_5X5_250", Cv::DICT_5X5_250, 250),
    ("DICT_5X5_1000", Cv::DICT_5X5_1000, 1000),
    ("DICT_6X6_50", Cv::DICT_6X6_50, 50),
    ("DICT_6X6_100", Cv::DICT_6X6_100, 100),
    ("DICT_6X6_250", Cv::DICT_6X6_250, 250),
    ("DICT_6X6_1000", Cv::DICT_6X6_1000, 1000),
    ("DICT_7X7_50", Cv::DICT_7X7_50, 50),
    ("DICT_7X7_100", Cv::DICT_7X7_100, 100),
    ("DICT_7X7_250", Cv::DICT_7X7_250, 250),
    ("DICT_7X7_1000", Cv::DICT_7X7_1000, 1000),
    ("DICT_ARUCO_ORIGINAL", Cv::DICT_ARUCO_ORIGINAL, 1024),
    ("DICT_APRILTAG_16h5", Cv::DICT_APRILTAG_16h5, 30),
    ("DICT_APRILTAG_25h9", Cv::DICT_APRILTAG_25h9, 35),
    ("DICT_APRILTAG_36h10", Cv::DICT_APRILTAG_36h10, 2320),
    ("DICT_APRILTAG_36h11", Cv::DICT_APRILTAG_36h11, 587),
];

/// The names of every dictionary OpenCV predefines.
#[must_use]
pub fn dictionary_names() -> Vec<&'static str> {
    DICTIONARIES.iter().map(|d| d.0).collect()
}

/// An ArUco dictionary: the printed bit pattern of every marker id.
///
/// Bits come from OpenCV's own `drawMarker`, so what the virtual lab prints is what OpenCV's
/// detector decodes.
#[derive(Debug, Clone)]
pub struct ArucoDictionary {
    name: &'static str,
    cv_name: Cv,
    /// Data bits per side (4 for `DICT_4X4_*`).
    bits: u32,
    /// Per id, `(bits + 2)²` cells row by row from the top-left, including the one-cell black
    /// border; `true` = black ink.
    patterns: Vec<Vec<bool>>,
}

impl ArucoDictionary {
    /// Loads a predefined dictionary by its OpenCV name (`DICT_4X4_50`, ...).
    pub fn from_name(name: &str) -> Result<Self, CalibrationError> {
        let Some(&(name, cv_name, count)) = DICTIONARIES.iter().find(|d| d.0 == name) else {
            return Err(CalibrationError::UnknownDictionary {
                name: name.to_owned(),
                known: dictionary_names().join(", "),
            });
        };
        let dict = opencv::aruco::get_predefined_dictionary(cv_name)
            .map_err(CalibrationError::cv("getPredefinedDictionary"))?;
        let bits = u32::try_from(dict.marker_size()).unwrap_or(0);
        let cells = i32::try_from(bits + 2).unwrap_or(0);
        let mut patterns = Vec::with_capacity(count as usize);
        for id in 0..count {
            let mut img = Mat::default();
            opencv::aruco::draw_marker(&dict, id as i32, cells, &mut img, 1)
                .map_err(CalibrationError::cv("drawMarker"))?;
            let mut pattern = Vec::with_capacity((cells * cells) as usize);
            for y in 0..cells {
                for x in 0..cells {
                    let v = *img
                        .at_2d::<u8>(y, x)
                        .map_err(CalibrationError::cv("Mat::at_2d"))?;
                    pattern.push(v < 128);
                }
            }
            patterns.push(pattern);
        }
        Ok(Self {
            name,
            cv_name,
            bits,
            patterns,
        })
    }

    /// The OpenCV name.
    #[must_use]
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Number of markers.
    #[must_use]
    pub fn len(&self) -> u32 {
        self.patterns.len() as u32
    }

    /// Whether the dictionary has no markers (never, for predefined ones).
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.patterns.is_empty()
    }

    /// Data bits per side.
    #[must_use]
    pub fn bits(&self) -> u32 {
        self.bits
    }

    /// Cells per side of a printed marker, border included (`bits + 2`).
    #[must_use]
    pub fn cells(&self) -> u32 {
        self.bits + 2
    }

    /// The printed pattern of a marker: `cells()²` values row by row from the top-left of the
    /// marker as it is read, `true` = black.
    pub fn pattern(&self, id: u32) -> Result<&[bool], CalibrationError> {
        self.patterns
            .get(id as usize)
            .map(Vec::as_slice)
            .ok_or_else(|| CalibrationError::MarkerIdOutOfRange {
                id,
                dictionary: self.name.to_owned(),
                size: self.len(),
            })
    }

    /// Checks a marker id is in the dictionary.
    pub fn check_id(&self, id: u32) -> Result<(), CalibrationError> {
        self.pattern(id).map(|_| ())
    }

    /// The OpenCV dictionary object, for detection.
    pub fn to_opencv(&self) -> Result<Ptr<opencv::aruco::Dictionary>, CalibrationError> {
        opencv::aruco::get_predefined_dictionary(self.cv_name)
            .map_err(CalibrationError::cv("getPredefinedDictionary"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_have_a_black_border_and_differ() {
        let d = ArucoDictionary::from_name("DICT_4X4_50").unwrap();
        assert_eq!(d.len(), 50);
        assert_eq!(d.cells(), 6);
        let p = d.pattern(7).unwrap();
        for i in 0..6 {
            assert!(
                p[i] && p[30 + i] && p[i * 6] && p[i * 6 + 5],
                "border cell {i}"
            );
        }
        assert_ne!(d.pattern(0).unwrap(), d.pattern(1).unwrap());
    }

    #[test]
    fn unknown_names_and_ids_are_errors() {
        let err = ArucoDictionary::from_name("DICT_3X3_9").unwrap_err();
        assert!(err.to_string().contains("DICT_3X3_9"), "{err}");
        let d = ArucoDictionary::from_name("DICT_4X4_50").unwrap();
        let err = d.pattern(50).unwrap_err();
        assert!(err.to_string().contains("50 markers"), "{err}");
    }

    #[test]
    fn every_predefined_dictionary_loads() {
        for name in dictionary_names() {
            let d = ArucoDictionary::from_name(name).unwrap();
            assert!(!d.is_empty(), "{name}");
        }
    }
}
