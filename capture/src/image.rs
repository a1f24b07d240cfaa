//! Pixel buffers, their conversions and PNG coding.

use opencv::core::{Mat, MatTraitConst, MatTraitConstManual, Vec3b, Vector, VectorToVec};
use serde::{Deserialize, Serialize};

use crate::error::{CaptureError, Result};

/// The pixel layout of a colour image given to the writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelFormat {
    /// One byte of brightness per pixel.
    Mono8,
    /// Three bytes per pixel, in the order red, green, blue.
    Rgb8,
}

impl PixelFormat {
    /// Bytes per pixel.
    #[must_use]
    pub fn channels(self) -> usize {
        match self {
            Self::Mono8 => 1,
            Self::Rgb8 => 3,
        }
    }

    /// The Foxglove `RawImage` encoding name (`mono8`, `rgb8`).
    #[must_use]
    pub fn encoding(self) -> &'static str {
        match self {
            Self::Mono8 => "mono8",
            Self::Rgb8 => "rgb8",
        }
    }
}

/// A borrowed colour image: `height` rows of `width` pixels, rows packed without padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ColorImageRef<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixel layout of `data`.
    pub format: PixelFormat,
    /// `width * height * format.channels()` bytes, row-major.
    pub data: &'a [u8],
}

impl<'a> ColorImageRef<'a> {
    /// A mono8 image.
    #[must_use]
    pub fn mono8(width: u32, height: u32, data: &'a [u8]) -> Self {
        Self {
            width,
            height,
            format: PixelFormat::Mono8,
            data,
        }
    }

    /// An rgb8 image.
    #[must_use]
    pub fn rgb8(width: u32, height: u32, data: &'a [u8]) -> Self {
        Self {
            width,
            height,
            format: PixelFormat::Rgb8,
            data,
        }
    }

    /// Checks that `data` has exactly the bytes the size and format call for.
    pub fn check(&self, what: &str) -> Result<()> {
        let want = pixel_count(self.width, self.height)
            .and_then(|n| n.checked_mul(self.format.channels()));
        if want != Some(self.data.len()) {
            return Err(CaptureError::BadImage {
                what: format!(
                    "{what}: a {}x{} {} image needs {} bytes, got {}",
                    self.width,
                    self.height,
                    self.format.encoding(),
                    want.map_or_else(|| "too many".to_owned(), |n| n.to_string()),
                    self.data.len()
                ),
            });
        }
        Ok(())
    }
}

/// The pixels of one decoded frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameImage {
    /// Brightness, one byte per pixel, row-major.
    Mono8 {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// `width * height` bytes.
        data: Vec<u8>,
    },
    /// Red, green, blue bytes per pixel, row-major.
    Rgb8 {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// `width * height * 3` bytes.
        data: Vec<u8>,
    },
    /// Depth along the optical axis in millimetres, 0 = no reading, row-major.
    Depth16 {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// `width * height` values.
        data_mm: Vec<u16>,
    },
}

impl FrameImage {
    /// Width and height in pixels.
    #[must_use]
    pub fn size(&self) -> (u32, u32) {
        match self {
            Self::Mono8 { width, height, .. }
            | Self::Rgb8 { width, height, .. }
            | Self::Depth16 { width, height, .. } => (*width, *height),
        }
    }

    /// The colour image as a borrowed reference (`None` for depth).
    #[must_use]
    pub fn as_color(&self) -> Option<ColorImageRef<'_>> {
        match self {
            Self::Mono8 {
                width,
                height,
                data,
            } => Some(ColorImageRef::mono8(*width, *height, data)),
            Self::Rgb8 {
                width,
                height,
                data,
            } => Some(ColorImageRef::rgb8(*width, *height, data)),
            Self::Depth16 { .. } => None,
        }
    }

    /// The depth values in millimetres (`None` for colour).
    #[must_use]
    pub fn as_depth_mm(&self) -> Option<&[u16]> {
        match self {
            Self::Depth16 { data_mm, .. } => Some(data_mm),
            _ => None,
        }
    }

    /// The frame as a PNG file: 8-bit grey or colour, 16-bit grey millimetres for depth (lossless,
    /// so depth PNGs load back as millimetres in `OpenCV`, `Open3D` or numpy).
    pub fn to_png(&self) -> Result<Vec<u8>> {
        match self {
            Self::Depth16 {
                width,
                height,
                data_mm,
            } => {
                let what = "depth frame";
                let mat = Mat::new_rows_cols_with_data(
                    i32::try_from(*height).unwrap_or(i32::MAX),
                    i32::try_from(*width).unwrap_or(i32::MAX),
                    data_mm,
                )
                .map_err(|e| cv_err(what, &e))?;
                let mut out = Vector::<u8>::new();
                let params =
                    Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_PNG_COMPRESSION, 1]);
                if !opencv::imgcodecs::imencode(".png", &mat, &mut out, &params)
                    .map_err(|e| cv_err(what, &e))?
                {
                    return Err(CaptureError::BadImage {
                        what: format!("{what}: OpenCV could not encode the PNG"),
                    });
                }
                Ok(out.to_vec())
            }
            colour => {
                let image = colour.as_color().ok_or_else(|| CaptureError::BadImage {
                    what: "frame has no pixels".into(),
                })?;
                encode_png(&image, "colour frame")
            }
        }
    }

    /// The brightness image: the image itself for mono8, the luma of rgb8 (`OpenCV`'s
    /// `COLOR_RGB2GRAY`); `None` for depth.
    #[must_use]
    pub fn to_mono8(&self) -> Option<Vec<u8>> {
        match self {
            Self::Mono8 { data, .. } => Some(data.clone()),
            Self::Rgb8 { data, .. } => Some(rgb_to_luma(data)),
            Self::Depth16 { .. } => None,
        }
    }
}

/// `width * height`, or `None` on overflow.
pub(crate) fn pixel_count(width: u32, height: u32) -> Option<usize> {
    usize::try_from(width)
        .ok()?
        .checked_mul(usize::try_from(height).ok()?)
}

/// The luma of packed RGB pixels, bit-exact with `OpenCV` 4's `cvtColor(…, COLOR_RGB2GRAY)`:
/// `Y = (9798 R + 19235 G + 3735 B + 2^14) >> 15` (BT.601 weights in 15-bit fixed point).
#[must_use]
pub fn rgb_to_luma(rgb: &[u8]) -> Vec<u8> {
    rgb.chunks_exact(3)
        .map(|p| {
            let y = 9798 * u32::from(p[0]) + 19235 * u32::from(p[1]) + 3735 * u32::from(p[2]);
            // The weights sum to 2^15, so the result is at most 255.
            u8::try_from((y + (1 << 14)) >> 15).unwrap_or(u8::MAX)
        })
        .collect()
}

/// Swaps the first and third byte of every 3-byte pixel (RGB ↔ BGR).
pub(crate) fn swap_rb(data: &mut [u8]) {
    for p in data.chunks_exact_mut(3) {
        p.swap(0, 2);
    }
}

fn cv_err(what: &str, e: &opencv::Error) -> CaptureError {
    CaptureError::BadImage {
        what: format!("{what}: OpenCV: {e}"),
    }
}

/// Encodes a colour image as PNG (lossless; 1 channel for mono8, 3 for rgb8).
pub(crate) fn encode_png(image: &ColorImageRef<'_>, what: &str) -> Result<Vec<u8>> {
    image.check(what)?;
    let rows = i32::try_from(image.height).map_err(|_| CaptureError::BadImage {
        what: format!("{what}: image too large"),
    })?;
    let cols = i32::try_from(image.width).map_err(|_| CaptureError::BadImage {
        what: format!("{what}: image too large"),
    })?;
    let mut out = Vector::<u8>::new();
    let params = Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_PNG_COMPRESSION, 1]);
    let ok = match image.format {
        PixelFormat::Mono8 => {
            let mat = Mat::new_rows_cols_with_data(rows, cols, image.data)
                .map_err(|e| cv_err(what, &e))?;
            opencv::imgcodecs::imencode(".png", &mat, &mut out, &params)
        }
        PixelFormat::Rgb8 => {
            let mut bgr = image.data.to_vec();
            swap_rb(&mut bgr);
            let mat = Mat::new_rows_cols_with_bytes::<Vec3b>(rows, cols, &bgr)
                .map_err(|e| cv_err(what, &e))?;
            opencv::imgcodecs::imencode(".png", &mat, &mut out, &params)
        }
    }
    .map_err(|e| cv_err(what, &e))?;
    if !ok {
        return Err(CaptureError::BadImage {
            what: format!("{what}: OpenCV could not encode the PNG"),
        });
    }
    Ok(out.to_vec())
}

/// Decodes a PNG (or any format `OpenCV` reads) of 8-bit pixels with 1, 3 or 4 channels into
/// mono8 or rgb8 (alpha is dropped).
pub(crate) fn decode_image(bytes: &[u8], what: &str) -> Result<FrameImage> {
    if bytes.is_empty() {
        return Err(CaptureError::BadImage {
            what: format!("{what}: empty compressed image"),
        });
    }
    let buf = Mat::from_slice(bytes).map_err(|e| cv_err(what, &e))?;
    let mat = opencv::imgcodecs::imdecode(&buf, opencv::imgcodecs::IMREAD_UNCHANGED)
        .map_err(|e| cv_err(what, &e))?;
    if mat.empty() {
        return Err(CaptureError::BadImage {
            what: format!("{what}: the compressed image does not decode"),
        });
    }
    if mat.depth() != opencv::core::CV_8U {
        return Err(CaptureError::BadImage {
            what: format!("{what}: only 8-bit colour images are supported"),
        });
    }
    let width = u32::try_from(mat.cols()).unwrap_or(0);
    let height = u32::try_from(mat.rows()).unwrap_or(0);
    let channels = mat.channels();
    let mat = if mat.is_continuous() {
        mat
    } else {
        mat.try_clone().map_err(|e| cv_err(what, &e))?
    };
    let data = mat.data_bytes().map_err(|e| cv_err(what, &e))?;
    match channels {
        1 => Ok(FrameImage::Mono8 {
            width,
            height,
            data: data.to_vec(),
        }),
        3 => {
            let mut rgb = data.to_vec();
            swap_rb(&mut rgb);
            Ok(FrameImage::Rgb8 {
                width,
                height,
                data: rgb,
            })
        }
        4 => {
            let rgb = data
                .chunks_exact(4)
                .flat_map(|p| [p[2], p[1], p[0]])
                .collect();
            Ok(FrameImage::Rgb8 {
                width,
                height,
                data: rgb,
            })
        }
        n => Err(CaptureError::BadImage {
            what: format!("{what}: {n}-channel images are not supported"),
        }),
    }
}

/// Converts raw pixel rows from a `RawImage` into a frame image; `step` may include padding.
pub(crate) fn raw_to_frame(
    encoding: &str,
    width: u32,
    height: u32,
    step: u32,
    data: &[u8],
    what: &str,
) -> Result<FrameImage> {
    let bad = |why: String| CaptureError::BadImage {
        what: format!("{what}: {why}"),
    };
    let (bpp, kind) = match encoding {
        "mono8" | "8UC1" => (1, 0),
        "rgb8" => (3, 1),
        "bgr8" | "8UC3" => (3, 2),
        "16UC1" | "mono16" => (2, 3),
        other => {
            return Err(bad(format!(
                "raw image encoding {other:?} is not supported"
            )));
        }
    };
    let w = usize::try_from(width).map_err(|_| bad("width too large".into()))?;
    let h = usize::try_from(height).map_err(|_| bad("height too large".into()))?;
    let step = usize::try_from(step).map_err(|_| bad("step too large".into()))?;
    let row = w
        .checked_mul(bpp)
        .ok_or_else(|| bad("width too large".into()))?;
    if step < row {
        return Err(bad(format!(
            "step {step} is less than {row} bytes for {width} {encoding} pixels"
        )));
    }
    let need = if h == 0 {
        0
    } else {
        step.checked_mul(h - 1)
            .and_then(|n| n.checked_add(row))
            .ok_or_else(|| bad("image too large".into()))?
    };
    if data.len() < need {
        return Err(bad(format!(
            "{width}x{height} {encoding} with step {step} needs {need} bytes, the message has {}",
            data.len()
        )));
    }
    let mut packed = Vec::with_capacity(row * h);
    if step == row {
        packed.extend_from_slice(&data[..row * h]);
    } else {
        for r in 0..h {
            packed.extend_from_slice(&data[r * step..r * step + row]);
        }
    }
    Ok(match kind {
        0 => FrameImage::Mono8 {
            width,
            height,
            data: packed,
        },
        1 => FrameImage::Rgb8 {
            width,
            height,
            data: packed,
        },
        2 => {
            swap_rb(&mut packed);
            FrameImage::Rgb8 {
                width,
                height,
                data: packed,
            }
        }
        _ => FrameImage::Depth16 {
            width,
            height,
            data_mm: packed
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect(),
        },
    })
}

/// Little-endian bytes of depth values.
pub(crate) fn depth_to_le_bytes(depth_mm: &[u16]) -> Vec<u8> {
    let mut out = Vec::with_capacity(depth_mm.len() * 2);
    for v in depth_mm {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(len: usize, seed: u32) -> Vec<u8> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                s.to_le_bytes()[1]
            })
            .collect()
    }

    #[test]
    fn luma_matches_opencv() {
        let rgb = pattern(64 * 48 * 3, 3);
        let src = Mat::new_rows_cols_with_bytes::<Vec3b>(48, 64, &rgb).unwrap();
        let mut gray = Mat::default();
        opencv::imgproc::cvt_color_def(&src, &mut gray, opencv::imgproc::COLOR_RGB2GRAY).unwrap();
        assert_eq!(gray.data_bytes().unwrap(), rgb_to_luma(&rgb).as_slice());
    }

    #[test]
    fn png_round_trips_exactly() {
        let rgb = pattern(64 * 48 * 3, 5);
        let png = encode_png(&ColorImageRef::rgb8(64, 48, &rgb), "t").unwrap();
        assert_eq!(
            decode_image(&png, "t").unwrap(),
            FrameImage::Rgb8 {
                width: 64,
                height: 48,
                data: rgb
            }
        );
        let mono = pattern(64 * 48, 7);
        let png = encode_png(&ColorImageRef::mono8(64, 48, &mono), "t").unwrap();
        assert_eq!(
            decode_image(&png, "t").unwrap(),
            FrameImage::Mono8 {
                width: 64,
                height: 48,
                data: mono
            }
        );
    }

    #[test]
    fn garbage_png_is_an_error() {
        assert!(decode_image(b"\x89PNG\r\n\x1a\nnot really", "t").is_err());
        assert!(decode_image(&[], "t").is_err());
        assert!(encode_png(&ColorImageRef::rgb8(64, 48, &[0; 10]), "t").is_err());
    }

    #[test]
    fn raw_rows_with_padding_are_packed() {
        // 2x2 bgr8 with a step of 8 bytes.
        let data = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12];
        let img = raw_to_frame("bgr8", 2, 2, 8, &data, "t").unwrap();
        assert_eq!(
            img,
            FrameImage::Rgb8 {
                width: 2,
                height: 2,
                data: vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]
            }
        );
        assert!(raw_to_frame("16UC1", 2, 2, 3, &data, "t").is_err());
        assert!(raw_to_frame("rgb8", 2, 3, 8, &data, "t").is_err());
        assert!(raw_to_frame("yuv422", 2, 2, 8, &data, "t").is_err());
        let depth = raw_to_frame("16UC1", 2, 1, 4, &[1, 0, 0, 1], "t").unwrap();
        assert_eq!(depth.as_depth_mm().unwrap(), &[1, 256]);
    }
}
