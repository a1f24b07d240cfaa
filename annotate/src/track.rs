use std::path::{Path, PathBuf};

use nalgebra::{Point3, UnitQuaternion};
use pokenet_geom::Transform;

use crate::{AnnotateError, PoseSigma};

/// Frame marker: the parent link of a joint (the base, or the link the moving part rides on).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParentLink;

/// Frame marker: the child link of a joint (the part that moves).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChildLink;

/// A track of one link relative to its parent: per sample the pose `parent_from_child`, or only
/// the position of a point on the child in the parent frame.
///
/// Samples are in time order. Timestamps are optional (a plain `x y z` log has none); where they
/// are given they increase strictly.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseTrack {
    timestamps_ns: Option<Vec<i64>>,
    positions_m: Vec<Point3<f64>>,
    rotations: Option<Vec<UnitQuaternion<f64>>>,
    pose_sigmas: Option<Vec<PoseSigma>>,
}

/// Column names of the file layouts, for error messages.
const NAMES_XYZ: [&str; 3] = ["x", "y", "z"];
const NAMES_T_XYZ: [&str; 4] = ["t", "x", "y", "z"];
const NAMES_XYZ_Q: [&str; 7] = ["x", "y", "z", "qx", "qy", "qz", "qw"];
const NAMES_T_XYZ_Q: [&str; 8] = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"];

impl PoseTrack {
    /// A position-only track: the positions (metres, parent frame) of one point fixed on the
    /// child link.
    pub fn from_positions(positions_m: Vec<Point3<f64>>) -> Result<Self, AnnotateError> {
        if let Some(i) = positions_m
            .iter()
            .position(|p| !p.coords.iter().all(|v| v.is_finite()))
        {
            return Err(AnnotateError::InvalidTrack(format!(
                "position {i} is not finite: {:?}",
                positions_m[i]
            )));
        }
        Ok(Self {
            timestamps_ns: None,
            positions_m,
            rotations: None,
            pose_sigmas: None,
        })
    }

    /// A full-pose track: `parent_from_child` per sample.
    pub fn from_poses(poses: &[Transform<ParentLink, ChildLink>]) -> Result<Self, AnnotateError> {
        if let Some(i) = poses.iter().position(|t| !t.is_finite()) {
            return Err(AnnotateError::InvalidTrack(format!(
                "pose {i} is not finite: {:?}",
                poses[i]
            )));
        }
        Ok(Self {
            timestamps_ns: None,
            positions_m: poses
                .iter()
                .map(|t| Point3::from(t.translation_m()))
                .collect(),
            rotations: Some(poses.iter().map(Transform::rotation).collect()),
            pose_sigmas: None,
        })
    }

    /// Attaches each sample's 1σ (rotation radians, translation metres), as the tracker
    /// measured it. The fit puts the states' zero on a well-measured sample (see
    /// [`crate::JointFit::zero_sample`]), and a poorly measured one needs a larger move to
    /// start an operation.
    pub fn with_pose_sigmas(mut self, sigmas: Vec<PoseSigma>) -> Result<Self, AnnotateError> {
        if sigmas.len() != self.len() {
            return Err(AnnotateError::InvalidTrack(format!(
                "{} pose sigmas for {} samples",
                sigmas.len(),
                self.len()
            )));
        }
        if let Some(i) = sigmas.iter().position(|s| {
            !(s.rotation_rad.is_finite() && s.translation_m.is_finite())
                || s.rotation_rad < 0.0
                || s.translation_m < 0.0
        }) {
            return Err(AnnotateError::InvalidTrack(format!(
                "pose sigma {i} is not a finite non-negative value: {:?}",
                sigmas[i]
            )));
        }
        self.pose_sigmas = Some(sigmas);
        Ok(self)
    }

    /// Attaches timestamps (nanoseconds, strictly increasing, one per sample).
    pub fn with_timestamps_ns(mut self, timestamps_ns: Vec<i64>) -> Result<Self, AnnotateError> {
        if timestamps_ns.len() != self.len() {
            return Err(AnnotateError::InvalidTrack(format!(
                "{} timestamps for {} samples",
                timestamps_ns.len(),
                self.len()
            )));
        }
        if let Some(i) = timestamps_ns.windows(2).position(|w| w[1] <= w[0]) {
            return Err(AnnotateError::InvalidTrack(format!(
                "timestamp {} ({} ns) is not after timestamp {} ({} ns)",
                i + 1,
                timestamps_ns[i + 1],
                i,
                timestamps_ns[i]
            )));
        }
        self.timestamps_ns = Some(timestamps_ns);
        Ok(self)
    }

    /// Reads a pose-track text file; see [`PoseTrack::parse`] for the format.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, AnnotateError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| AnnotateError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses a pose track from text; `path` only names the source in errors.
    ///
    /// One sample per line, fields separated by white space (commas are accepted too); blank
    /// lines and lines starting with `#` are skipped, and so is anything after a `#`. Layouts
    /// (every line of a file has the same one):
    ///
    /// | fields | meaning |
    /// |---|---|
    /// | 3 | `x y z`: position in metres, parent frame |
    /// | 4 | `t x y z`: time in seconds, then the position |
    /// | 7 | `x y z qx qy qz qw`: `parent_from_child` (translation, unit quaternion) |
    /// | 8 | `t x y z qx qy qz qw`: the TUM trajectory format |
    ///
    /// Times are decimal seconds (read exactly to the nanosecond when written without an
    /// exponent) and must increase strictly. Quaternions must have unit norm within 10⁻³ and
    /// are normalised.
    pub fn parse(text: &str, path: &Path) -> Result<Self, AnnotateError> {
        let mut expected: Option<(usize, usize)> = None; // (fields, first line)
        let mut times = Vec::new();
        let mut positions = Vec::new();
        let mut rotations = Vec::new();
        let mut values = Vec::with_capacity(8);
        for (index, raw) in text.lines().enumerate() {
            let line = index + 1;
            let content = raw.split('#').next().unwrap_or("").trim();
            if content.is_empty() {
                continue;
            }
            let fields: Vec<&str> = content
                .split(|c: char| c.is_whitespace() || c == ',')
                .filter(|f| !f.is_empty())
                .collect();
            let names: &[&'static str] = match fields.len() {
                3 => &NAMES_XYZ,
                4 => &NAMES_T_XYZ,
                7 => &NAMES_XYZ_Q,
                8 => &NAMES_T_XYZ_Q,
                found => {
                    return Err(AnnotateError::BadFieldCount {
                        path: path.to_path_buf(),
                        line,
                        found,
                    });
                }
            };
            match expected {
                None => expected = Some((fields.len(), line)),
                Some((n, first_line)) if n != fields.len() => {
                    return Err(AnnotateError::MixedFieldCount {
                        path: path.to_path_buf(),
                        line,
                        found: fields.len(),
                        expected: n,
                        first_line,
                    });
                }
                Some(_) => {}
            }
            values.clear();
            for (k, (field, name)) in fields.iter().zip(names).enumerate() {
                let value: f64 = field.parse().map_err(|_| AnnotateError::NotANumber {
                    path: path.to_path_buf(),
                    line,
                    field: k + 1,
                    name,
                    value: (*field).to_string(),
                })?;
                if !value.is_finite() {
                    return Err(AnnotateError::NotFinite {
                        path: path.to_path_buf(),
                        line,
                        field: k + 1,
                        name,
                        value,
                    });
                }
                values.push(value);
            }
            let has_time = names[0] == "t";
            let xyz = if has_time { &values[1..] } else { &values[..] };
            if has_time {
                let t_ns = seconds_to_ns(fields[0], values[0]).ok_or_else(|| {
                    AnnotateError::NotFinite {
                        path: path.to_path_buf(),
                        line,
                        field: 1,
                        name: "t",
                        value: values[0],
                    }
                })?;
                if let Some(&previous) = times.last()
                    && t_ns <= previous
                {
                    return Err(time_error(path, line, t_ns, previous));
                }
                times.push(t_ns);
            }
            positions.push(Point3::new(xyz[0], xyz[1], xyz[2]));
            if xyz.len() == 7 {
                let q = nalgebra::Quaternion::new(xyz[6], xyz[3], xyz[4], xyz[5]);
                let norm = q.norm();
                if (norm - 1.0).abs() > 1e-3 {
                    return Err(AnnotateError::BadQuaternion {
                        path: path.to_path_buf(),
                        line,
                        norm,
                    });
                }
                rotations.push(UnitQuaternion::from_quaternion(q));
            }
        }
        let Some((fields, _)) = expected else {
            return Err(AnnotateError::Empty {
                path: path.to_path_buf(),
            });
        };
        Ok(Self {
            timestamps_ns: (fields == 4 || fields == 8).then_some(times),
            positions_m: positions,
            rotations: (fields >= 7).then_some(rotations),
            pose_sigmas: None,
        })
    }

    /// Number of samples.
    #[must_use]
    pub fn len(&self) -> usize {
        self.positions_m.len()
    }

    /// Whether the track has no samples.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.positions_m.is_empty()
    }

    /// Whether every sample carries an orientation (a full pose), not only a position.
    #[must_use]
    pub fn has_orientation(&self) -> bool {
        self.rotations.is_some()
    }

    /// Timestamps in nanoseconds, where the track has them.
    #[must_use]
    pub fn timestamps_ns(&self) -> Option<&[i64]> {
        self.timestamps_ns.as_deref()
    }

    /// Positions in metres in the parent frame: the child origin (full poses) or the tracked
    /// point (position-only tracks).
    #[must_use]
    pub fn positions_m(&self) -> &[Point3<f64>] {
        &self.positions_m
    }

    /// Rotations of `parent_from_child`, where the track has orientations.
    #[must_use]
    pub fn rotations(&self) -> Option<&[UnitQuaternion<f64>]> {
        self.rotations.as_deref()
    }

    /// Each sample's 1σ, where the tracker measured them ([`PoseTrack::with_pose_sigmas`]).
    #[must_use]
    pub fn pose_sigmas(&self) -> Option<&[PoseSigma]> {
        self.pose_sigmas.as_deref()
    }

    /// Sample `i` as `parent_from_child`, where the track has orientations.
    #[must_use]
    pub fn pose(&self, i: usize) -> Option<Transform<ParentLink, ChildLink>> {
        let rotation = *self.rotations.as_ref()?.get(i)?;
        Some(Transform::from_parts(self.positions_m[i].coords, rotation))
    }
}

fn time_error(path: &Path, line: usize, t_ns: i64, previous_ns: i64) -> AnnotateError {
    #[allow(clippy::cast_precision_loss)]
    let to_s = |ns: i64| ns as f64 * 1e-9;
    AnnotateError::TimeNotIncreasing {
        path: PathBuf::from(path),
        line,
        time_s: to_s(t_ns),
        previous_s: to_s(previous_ns),
    }
}

/// Seconds to nanoseconds: exact for plain decimals (`1305031102.175304`), rounded for
/// exponent notation; `None` when out of range.
fn seconds_to_ns(text: &str, value: f64) -> Option<i64> {
    let (negative, digits) = match text.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, text.strip_prefix('+').unwrap_or(text)),
    };
    let (int_part, frac_part) = digits.split_once('.').unwrap_or((digits, ""));
    let plain = !int_part.is_empty()
        && int_part.bytes().all(|b| b.is_ascii_digit())
        && frac_part.bytes().all(|b| b.is_ascii_digit());
    if plain {
        let whole: i64 = int_part.parse().ok()?;
        let mut frac = 0_i64;
        let mut scale = 100_000_000_i64;
        for (k, b) in frac_part.bytes().enumerate() {
            if k < 9 {
                frac += i64::from(b - b'0') * scale;
                scale /= 10;
            } else if k == 9 && b >= b'5' {
                frac += 1; // round half up at the tenth digit
            }
        }
        let ns = whole.checked_mul(1_000_000_000)?.checked_add(frac)?;
        return Some(if negative { -ns } else { ns });
    }
    let ns = (value * 1e9).round();
    #[allow(clippy::cast_possible_truncation, clippy::cast_precision_loss)]
    (ns.abs() < i64::MAX as f64).then_some(ns as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<PoseTrack, AnnotateError> {
        PoseTrack::parse(text, Path::new("test.log"))
    }

    #[test]
    fn reads_positions_with_comments_and_blank_lines() {
        let track = parse("# a drawer\n0.1 0.2 0.3\n\n  0.4 0.5 0.6 # second\n").unwrap();
        assert_eq!(track.len(), 2);
        assert!(!track.has_orientation());
        assert!(track.timestamps_ns().is_none());
        assert_eq!(track.positions_m()[1], Point3::new(0.4, 0.5, 0.6));
    }

    #[test]
    fn reads_tum_layout_with_exact_times() {
        let track = parse(
            "1305031102.175304 1 2 3 0 0 0 1\n1305031102.211214 1 2 3.1 0 0 0.7071068 0.7071068\n",
        )
        .unwrap();
        assert_eq!(
            track.timestamps_ns().unwrap(),
            &[1_305_031_102_175_304_000, 1_305_031_102_211_214_000]
        );
        let pose = track.pose(1).unwrap();
        assert!((pose.rotation().angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        assert!((pose.translation_m().z - 3.1).abs() < 1e-12);
    }

    #[test]
    fn reads_times_with_positions() {
        let track = parse("0.5 1 2 3\n1.5e0 1 2 3\n").unwrap();
        assert_eq!(
            track.timestamps_ns().unwrap(),
            &[500_000_000, 1_500_000_000]
        );
    }

    #[test]
    fn errors_name_file_line_and_field() {
        let err = parse("0 0 0\n0 nan 0\n").unwrap_err();
        let msg = err.to_string();
        assert!(
            matches!(
                err,
                AnnotateError::NotFinite {
                    line: 2,
                    field: 2,
                    ..
                }
            ),
            "{msg}"
        );
        assert!(msg.contains("test.log") && msg.contains("(y)"), "{msg}");

        let err = parse("0 0 0\n0 0 inf\n").unwrap_err();
        assert!(
            matches!(
                err,
                AnnotateError::NotFinite {
                    line: 2,
                    field: 3,
                    ..
                }
            ),
            "{err}"
        );

        let err = parse("0 0 0\n0 abc 0\n").unwrap_err();
        assert!(
            matches!(
                err,
                AnnotateError::NotANumber {
                    line: 2,
                    field: 2,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("\"abc\""), "{err}");
    }

    #[test]
    fn empty_and_comment_only_files_are_errors() {
        for text in ["", "\n\n", "# nothing\n   \n"] {
            let err = parse(text).unwrap_err();
            assert!(matches!(err, AnnotateError::Empty { .. }), "{err}");
            assert!(err.to_string().contains("test.log"), "{err}");
        }
    }

    #[test]
    fn mixed_and_unknown_layouts_are_errors() {
        let err = parse("0 0 0\n\n0 0 0 0 0 0 1\n").unwrap_err();
        assert!(
            matches!(
                err,
                AnnotateError::MixedFieldCount {
                    line: 3,
                    found: 7,
                    expected: 3,
                    first_line: 1,
                    ..
                }
            ),
            "{err}"
        );
        let err = parse("0 0\n").unwrap_err();
        assert!(
            matches!(
                err,
                AnnotateError::BadFieldCount {
                    line: 1,
                    found: 2,
                    ..
                }
            ),
            "{err}"
        );
        let err = parse("0 0 0 0 0\n").unwrap_err();
        assert!(
            matches!(err, AnnotateError::BadFieldCount { found: 5, .. }),
            "{err}"
        );
    }

    #[test]
    fn bad_quaternions_and_time_order_are_errors() {
        let err = parse("0 0 0 0 0 0 2\n").unwrap_err();
        assert!(
            matches!(err, AnnotateError::BadQuaternion { line: 1, .. }),
            "{err}"
        );
        let err = parse("1.0 0 0 0\n1.0 0 0 0\n").unwrap_err();
        assert!(
            matches!(err, AnnotateError::TimeNotIncreasing { line: 2, .. }),
            "{err}"
        );
    }

    #[test]
    fn missing_file_names_the_path() {
        let err = PoseTrack::load("/nonexistent/track.log").unwrap_err();
        assert!(err.to_string().contains("/nonexistent/track.log"), "{err}");
    }

    #[test]
    fn in_memory_tracks_are_checked() {
        assert!(PoseTrack::from_positions(vec![Point3::new(0.0, f64::NAN, 0.0)]).is_err());
        let track = PoseTrack::from_positions(vec![Point3::origin(); 3]).unwrap();
        assert!(track.clone().with_timestamps_ns(vec![0, 1]).is_err());
        assert!(track.clone().with_timestamps_ns(vec![0, 2, 1]).is_err());
        assert!(track.with_timestamps_ns(vec![0, 1, 2]).is_ok());
    }
}
