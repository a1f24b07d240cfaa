//! Where calibration images come from: a folder of image files, or a camera stream of a
//! recording (the capture crate's format).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use opencv::prelude::*;
use pokenet_capture::Take;
use pokenet_geom::StreamKind;

use crate::CalibrationError;
use crate::detect::GreyImage;

/// A visitor of frames: `(index, source name, timestamp, image)`.
pub type FrameVisitor<'f> =
    dyn FnMut(usize, &str, Option<u64>, GreyImage<'_>) -> Result<(), CalibrationError> + 'f;

/// A sequence of grey frames of one camera.
pub trait FrameSource {
    /// Names the images for messages (`take.mcap, stream cam0`).
    fn describe(&self) -> String;
    /// How many frames there are, when known before reading them (for progress bars).
    fn len_hint(&self) -> Option<usize> {
        None
    }
    /// Visits the frames in order; with `only`, just those indices (a second pass).
    fn visit(
        &self,
        only: Option<&BTreeSet<usize>>,
        f: &mut FrameVisitor<'_>,
    ) -> Result<(), CalibrationError>;
}

/// Image files (PNG, JPEG, … anything OpenCV reads), sorted by name.
#[derive(Debug, Clone)]
pub struct ImageFolder {
    label: String,
    files: Vec<PathBuf>,
}

const IMAGE_EXTENSIONS: [&str; 7] = ["png", "jpg", "jpeg", "bmp", "tif", "tiff", "pgm"];

impl ImageFolder {
    /// Every image file in `dir` (not recursive).
    pub fn open(dir: &Path) -> Result<Self, CalibrationError> {
        let entries = std::fs::read_dir(dir).map_err(|source| CalibrationError::Io {
            action: "reading folder",
            path: dir.to_owned(),
            source,
        })?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| {
                p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(CalibrationError::InvalidInput(format!(
                "no image files ({}) in folder {}",
                IMAGE_EXTENSIONS.join(", "),
                dir.display()
            )));
        }
        Ok(Self {
            label: format!("folder {}", dir.display()),
            files,
        })
    }

    /// Given files, in the order given.
    pub fn from_files(label: &str, files: Vec<PathBuf>) -> Result<Self, CalibrationError> {
        if files.is_empty() {
            return Err(CalibrationError::InvalidInput(format!(
                "no image files for {label}"
            )));
        }
        Ok(Self {
            label: label.to_owned(),
            files,
        })
    }

    /// The files.
    #[must_use]
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl FrameSource for ImageFolder {
    fn describe(&self) -> String {
        self.label.clone()
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.files.len())
    }

    fn visit(
        &self,
        only: Option<&BTreeSet<usize>>,
        f: &mut FrameVisitor<'_>,
    ) -> Result<(), CalibrationError> {
        let mut first: Option<(String, (u32, u32))> = None;
        for (i, path) in self.files.iter().enumerate() {
            if only.is_some_and(|o| !o.contains(&i)) {
                continue;
            }
            let name = path.display().to_string();
            let mat = opencv::imgcodecs::imread(&name, opencv::imgcodecs::IMREAD_GRAYSCALE)
                .map_err(CalibrationError::cv("imread"))?;
            if mat.empty() {
                return Err(CalibrationError::InvalidInput(format!(
                    "cannot read image {name}: not an image, or damaged"
                )));
            }
            let size = (mat.cols() as u32, mat.rows() as u32);
            match &first {
                None => first = Some((name.clone(), size)),
                Some((first_name, first_size)) if *first_size != size => {
                    return Err(CalibrationError::MixedImageSizes {
                        first: first_name.clone(),
                        first_size: *first_size,
                        other: name,
                        other_size: size,
                    });
                }
                Some(_) => {}
            }
            let mat = if mat.is_continuous() {
                mat
            } else {
                mat.try_clone()
                    .map_err(CalibrationError::cv("Mat::clone"))?
            };
            let data = mat
                .data_bytes()
                .map_err(CalibrationError::cv("Mat::data_bytes"))?;
            f(
                i,
                &name,
                None,
                GreyImage {
                    width: size.0,
                    height: size.1,
                    data,
                },
            )?;
        }
        Ok(())
    }
}

/// One colour stream of a recording.
#[derive(Debug)]
pub struct RecordingStream {
    take: Take,
    stream: String,
}

impl RecordingStream {
    /// The stream `stream` of the recording at `path`.
    pub fn open(path: &Path, stream: &str) -> Result<Self, CalibrationError> {
        let take = Take::open(path)?;
        let info = take.stream(stream)?;
        if info.kind != StreamKind::Color {
            return Err(CalibrationError::InvalidInput(format!(
                "stream {stream:?} of {} is a depth stream; calibrate a colour stream",
                path.display()
            )));
        }
        Ok(Self {
            take,
            stream: stream.to_owned(),
        })
    }

    /// The recording.
    #[must_use]
    pub fn take(&self) -> &Take {
        &self.take
    }
}

impl FrameSource for RecordingStream {
    fn describe(&self) -> String {
        format!("{}, stream {}", self.take.path().display(), self.stream)
    }

    fn len_hint(&self) -> Option<usize> {
        let info = self.take.stream(&self.stream).ok()?;
        usize::try_from(info.frame_count).ok()
    }

    fn visit(
        &self,
        only: Option<&BTreeSet<usize>>,
        f: &mut FrameVisitor<'_>,
    ) -> Result<(), CalibrationError> {
        let mut index = 0;
        for frame in self.take.frames() {
            let frame = frame?;
            if frame.stream != self.stream {
                continue;
            }
            let i = index;
            index += 1;
            if only.is_some_and(|o| !o.contains(&i)) {
                continue;
            }
            let (width, height) = frame.image.size();
            let grey = frame.image.to_mono8().ok_or_else(|| {
                CalibrationError::InvalidInput(format!(
                    "stream {} has no colour frames",
                    self.stream
                ))
            })?;
            let name = format!("{} frame {i}", self.describe());
            f(
                i,
                &name,
                Some(frame.timestamp_ns),
                GreyImage {
                    width,
                    height,
                    data: &grey,
                },
            )?;
        }
        Ok(())
    }
}
