//! CPU image operations for localisation: fixed and Otsu binarisation,
//! erosion and dilation, connected components with region statistics,
//! background subtraction, normalised cross-correlation template matching,
//! edges, line segments by split-and-merge, least-squares line fitting and
//! circles by the Hough gradient method.
//!
//! Images are [`image::GrayImage`] (8-bit grey); [`to_gray8`] turns any
//! [`Frame`] into one. Pixel coordinates are (column, row) with pixel
//! centres at integer positions, the convention of
//! [`crate::locate::Geometry::px_to_um`].
//!
//! imageproc does the work where it fits (Otsu's level, morphology, Sobel,
//! Canny, the labels of connected components); what it lacks or does too
//! slowly is written here, each with a line saying why: NCC (imageproc's
//! `match_template` is a direct per-placement sum, about 45× slower than
//! OpenCV on 1024² with a 32² template), region statistics, chain tracing
//! and split-and-merge, line fits and the Hough gradient circle search.
//!
//! Every function returns an empty result, `None` or a typed
//! [`crate::Error`] for empty or 1×1 images, mismatched sizes, a template
//! larger than the image or absurd parameters; none panics on input.

use crate::error::{Error, Result};
use crate::frame::{luma, Frame, Pixels};
pub use image::GrayImage;

mod circles;
mod components;
mod edges;
mod lines;
mod morphology;
mod ncc;
mod threshold;

pub use circles::{hough_circles, Circle, HoughParams, RadiusChoice};
pub use components::{label_components, Components, Connectivity, Region};
pub use edges::{canny, sobel_gradients, Gradients};
pub use lines::{
    detect_segments, fit_line, fit_linear, trace_chains, LineFit, LinearFit, Segment, SegmentParams,
};
pub use morphology::{dilate, erode};
pub use ncc::{best_match, match_template_ncc, match_template_ncc_naive, Match, NccMap};
pub use threshold::{binarize, otsu_level, subtract_background, Polarity};

/// An axis-aligned rectangle of pixels: columns `x..x+width`, rows
/// `y..y+height`.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
pub struct Rect {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl Rect {
    pub fn new(x: u32, y: u32, width: u32, height: u32) -> Rect {
        Rect {
            x,
            y,
            width,
            height,
        }
    }

    /// The part of the rectangle inside a `width`×`height` image (possibly
    /// empty).
    pub fn clip(&self, width: u32, height: u32) -> Rect {
        let x0 = self.x.min(width);
        let y0 = self.y.min(height);
        let x1 = self.x.saturating_add(self.width).min(width);
        let y1 = self.y.saturating_add(self.height).min(height);
        Rect::new(x0, y0, x1 - x0, y1 - y0)
    }

    pub fn is_empty(&self) -> bool {
        self.width == 0 || self.height == 0
    }
}

/// The frame as 8-bit grey: Gray8 as is, Rgb8 by its luma
/// ([`crate::frame::luma`]), Gray16 scaled by 65535 → 255 (see
/// [`to_gray8_scaled`] for a camera with fewer bits).
pub fn to_gray8(frame: &Frame) -> GrayImage {
    // `Frame` guarantees at least 1×1 and a buffer of the right length, so
    // the scale cannot be zero and from_raw cannot fail.
    to_gray8_scaled(frame, 65535).unwrap_or_else(|_| GrayImage::new(0, 0))
}

/// As [`to_gray8`], with Gray16 samples scaled so that `max16` (the
/// camera's white, e.g. 4095 for 12 bits) becomes 255, rounded; values above
/// `max16` saturate. Gray8 and Rgb8 ignore `max16`.
pub fn to_gray8_scaled(frame: &Frame, max16: u16) -> Result<GrayImage> {
    let (w, h) = (frame.width(), frame.height());
    let data = match frame.pixels() {
        Pixels::Gray8(v) => v.clone(),
        Pixels::Rgb8(v) => v.chunks_exact(3).map(|p| luma(p[0], p[1], p[2])).collect(),
        Pixels::Gray16(v) => {
            if max16 == 0 {
                return Err(Error::InvalidParameter(
                    "to_gray8_scaled: the 16-bit white level must be positive".into(),
                ));
            }
            let m = max16 as u32;
            v.iter()
                .map(|&s| (((s as u32).min(m) * 255 + m / 2) / m) as u8)
                .collect()
        }
    };
    GrayImage::from_raw(w, h, data)
        .ok_or_else(|| Error::InvalidParameter("to_gray8: buffer does not match size".into()))
}

/// `true` when the image has no pixel.
pub(crate) fn is_empty(image: &GrayImage) -> bool {
    image.width() == 0 || image.height() == 0
}

/// An error for a parameter that is out of range.
pub(crate) fn invalid(what: impl Into<String>) -> Error {
    Error::InvalidParameter(what.into())
}
