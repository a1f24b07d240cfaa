//! Search windows for marker detection between full-frame detections.
//!
//! A marker seen in one frame is looked for in the next frame only around where it was and
//! where it is heading (constant velocity from the frame before); `OpenCV`'s detector finds the
//! same marker with the same corners in a window as in the whole frame, provided the marker
//! keeps [`EDGE_PX`] from every edge of the window that is not an edge of the image (see the
//! tracking module's step 1 for how the windows are used and checked).
//!
//! # Conventions
//! Pixel coordinates as `OpenCV`'s: x right, y down, pixel centres at integers; a window is the
//! half-open pixel range `x0..x1` × `y0..y1`, always inside its image.

use nalgebra::Point2;

/// Pixels a marker's corners must keep from a window's inner edges for the detector to see the
/// marker exactly as in the whole frame: the widest adaptive-threshold block (23 px, so 11 px
/// either side) and the detector's 3 px minimum distance to the image border, plus 2 px.
pub(crate) const EDGE_PX: f64 = 16.0;

/// An axis-aligned pixel rectangle inside an image of `width` × `height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PixelWindow {
    pub(crate) x0: usize,
    pub(crate) y0: usize,
    pub(crate) x1: usize,
    pub(crate) y1: usize,
}

impl PixelWindow {
    /// The bounding box of `points` grown by `margin_px` on every side and clipped to the image;
    /// `None` where nothing of it is inside the image (or a point is not finite).
    pub(crate) fn around(
        points: impl IntoIterator<Item = Point2<f64>>,
        margin_px: f64,
        width: usize,
        height: usize,
    ) -> Option<Self> {
        let (mut lo, mut hi) = (
            Point2::new(f64::INFINITY, f64::INFINITY),
            Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
        );
        for p in points {
            if !(p.x.is_finite() && p.y.is_finite()) {
                return None;
            }
            lo = Point2::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = Point2::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        // Saturating float-to-integer casts: far-off points clip to the image's edges.
        let clip = |v: f64, n: usize| v.clamp(0.0, n as f64) as usize;
        let w = Self {
            x0: clip((lo.x - margin_px).floor(), width),
            y0: clip((lo.y - margin_px).floor(), height),
            x1: clip((hi.x + margin_px).ceil() + 1.0, width),
            y1: clip((hi.y + margin_px).ceil() + 1.0, height),
        };
        (w.x0 < w.x1 && w.y0 < w.y1).then_some(w)
    }

    pub(crate) fn width(&self) -> usize {
        self.x1 - self.x0
    }

    pub(crate) fn height(&self) -> usize {
        self.y1 - self.y0
    }

    fn overlaps(&self, other: &Self) -> bool {
        self.x0 < other.x1 && other.x0 < self.x1 && self.y0 < other.y1 && other.y0 < self.y1
    }

    fn union(&self, other: &Self) -> Self {
        Self {
            x0: self.x0.min(other.x0),
            y0: self.y0.min(other.y0),
            x1: self.x1.max(other.x1),
            y1: self.y1.max(other.y1),
        }
    }

    /// Whether every corner keeps [`EDGE_PX`] from each edge of the window that lies inside
    /// the image (`width` × `height`), where the detector would see a cut-off image.
    pub(crate) fn holds(&self, corners_px: &[Point2<f64>; 4], width: usize, height: usize) -> bool {
        corners_px.iter().all(|p| {
            (self.x0 == 0 || p.x >= self.x0 as f64 + EDGE_PX)
                && (self.y0 == 0 || p.y >= self.y0 as f64 + EDGE_PX)
                && (self.x1 == width || p.x <= (self.x1 - 1) as f64 - EDGE_PX)
                && (self.y1 == height || p.y <= (self.y1 - 1) as f64 - EDGE_PX)
        })
    }
}

/// The window to look for a marker at corners `now` in a later frame: around them and, given
/// its corners in the frame before `now` and how many frames later (`before`), where constant
/// velocity takes them; with room for the marker to speed up, slow down or turn (half its
/// size, at least 16 px) beyond [`EDGE_PX`].
pub(crate) fn window_for(
    now: &[Point2<f64>; 4],
    before: Option<([Point2<f64>; 4], usize)>,
    width: usize,
    height: usize,
) -> Option<PixelWindow> {
    let side_px = (0..4)
        .map(|k| (now[(k + 1) % 4] - now[k]).norm())
        .fold(0.0, f64::max);
    let margin_px = EDGE_PX + (0.5 * side_px).max(16.0);
    let next = before.map(|(b, frames)| {
        let mut p = *now;
        for (q, (n, b)) in p.iter_mut().zip(now.iter().zip(&b)) {
            *q = n + (n - b) * frames as f64;
        }
        p
    });
    PixelWindow::around(
        now.iter().chain(next.iter().flatten()).copied(),
        margin_px,
        width,
        height,
    )
}

/// `windows` with every overlapping pair replaced by its bounding box, until none overlap.
pub(crate) fn merged(mut windows: Vec<PixelWindow>) -> Vec<PixelWindow> {
    let mut changed = true;
    while changed {
        changed = false;
        let mut out: Vec<PixelWindow> = Vec::with_capacity(windows.len());
        for w in windows {
            match out.iter_mut().find(|o| o.overlaps(&w)) {
                Some(o) => {
                    *o = o.union(&w);
                    changed = true;
                }
                None => out.push(w),
            }
        }
        windows = out;
    }
    windows
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x: f64, y: f64, side: f64) -> [Point2<f64>; 4] {
        [
            Point2::new(x, y),
            Point2::new(x + side, y),
            Point2::new(x + side, y + side),
            Point2::new(x, y + side),
        ]
    }

    #[test]
    fn a_window_covers_the_marker_and_its_predicted_place_with_room_to_spare() {
        let before = square(100.0, 200.0, 40.0);
        let now = square(130.0, 200.0, 40.0);
        let w = window_for(&now, Some((before, 1)), 1280, 720).unwrap();
        // Margin 16 + max(20, 16) = 36 around x 130..200 (now and predicted), y 200..240.
        assert_eq!((w.x0, w.x1, w.y0, w.y1), (94, 237, 164, 277));
        assert!(w.holds(&now, 1280, 720));
        assert!(w.holds(&square(160.0, 200.0, 40.0), 1280, 720));
        // Past the prediction by more than the room left: the detection would be cut off.
        assert!(!w.holds(&square(190.0, 200.0, 40.0), 1280, 720));
    }

    #[test]
    fn windows_at_the_image_border_are_clipped_and_the_border_is_no_inner_edge() {
        let now = square(2.0, 700.0, 15.0);
        let w = window_for(&now, None, 1280, 720).unwrap();
        assert_eq!((w.x0, w.y1), (0, 720));
        assert!(w.holds(&now, 1280, 720));
        assert!(window_for(&square(-500.0, -500.0, 20.0), None, 1280, 720).is_none());
        let nan = [Point2::new(f64::NAN, 0.0); 4];
        assert!(window_for(&nan, None, 1280, 720).is_none());
    }

    #[test]
    fn overlapping_windows_merge_transitively_and_apart_ones_stay() {
        let w = |x0, x1| PixelWindow {
            x0,
            y0: 0,
            x1,
            y1: 10,
        };
        // 0..10 and 20..30 only overlap through 8..22, which comes last.
        let m = merged(vec![w(0, 10), w(20, 30), w(50, 60), w(8, 22)]);
        assert_eq!(m, vec![w(0, 30), w(50, 60)]);
        assert_eq!(merged(vec![w(0, 10), w(10, 20)]).len(), 2);
    }
}
