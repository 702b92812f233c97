//! Fixed and Otsu binarisation, and background subtraction (paper A §IV.B:
//! the needle that moves is what differs from a background image).

use super::{is_empty, GrayImage};
use crate::error::{Error, Result};

/// Which side of the level is foreground (255) in [`binarize`].
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Polarity {
    /// Dark objects on a bright background: pixels `<= level` become 255
    /// (silhouettes of glass needles, paper A §III.D).
    #[default]
    Dark,
    /// Bright objects: pixels `> level` become 255.
    Bright,
}

/// Otsu's threshold level (between-class variance maximum): the classes are
/// `<= level` and `> level`, so `binarize(img, otsu_level(img), _)` splits
/// them. 0 for an empty or uniform image. By imageproc.
pub fn otsu_level(image: &GrayImage) -> u8 {
    if is_empty(image) {
        return 0;
    }
    imageproc::contrast::otsu_level(image)
}

/// A binary image (0 / 255) of the pixels on the `polarity` side of
/// `level`. `Dark` and `Bright` are exact complements.
pub fn binarize(image: &GrayImage, level: u8, polarity: Polarity) -> GrayImage {
    let mut out = image.clone();
    match polarity {
        Polarity::Dark => out
            .iter_mut()
            .for_each(|p| *p = if *p <= level { 255 } else { 0 }),
        Polarity::Bright => out
            .iter_mut()
            .for_each(|p| *p = if *p > level { 255 } else { 0 }),
    }
    out
}

/// Background subtraction: 255 where `|image − background| > threshold`,
/// else 0. [`Error::SizeMismatch`] when the two differ in size.
pub fn subtract_background(
    image: &GrayImage,
    background: &GrayImage,
    threshold: u8,
) -> Result<GrayImage> {
    if image.dimensions() != background.dimensions() {
        return Err(Error::SizeMismatch {
            want_w: background.width(),
            want_h: background.height(),
            got_w: image.width(),
            got_h: image.height(),
        });
    }
    let mut out = image.clone();
    out.iter_mut()
        .zip(background.iter())
        .for_each(|(p, &b)| *p = if p.abs_diff(b) > threshold { 255 } else { 0 });
    Ok(out)
}
