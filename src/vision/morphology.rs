//! Binary erosion and dilation with a square structuring element (the L∞
//! ball of radius r, a (2r+1)² square), by imageproc.

use super::{is_empty, GrayImage};
use imageproc::distance_transform::Norm;

/// Erosion: a pixel stays foreground (non-zero) only if every pixel of the
/// (2r+1)² square around it is. Pixels outside the image count as
/// foreground (imageproc's distance transform), so objects touching the
/// border are not eaten from outside. Returns 0 / 255.
pub fn erode(image: &GrayImage, radius: u8) -> GrayImage {
    // Likewise an image without background (see `dilate`).
    if is_empty(image) || image.iter().all(|&p| p != 0) {
        return GrayImage::from_pixel(image.width(), image.height(), image::Luma([255]));
    }
    imageproc::morphology::erode(image, Norm::LInf, radius)
}

/// Dilation: a pixel becomes foreground if any pixel of the (2r+1)² square
/// around it is. Returns 0 / 255.
pub fn dilate(image: &GrayImage, radius: u8) -> GrayImage {
    // imageproc's distance transform reads an image without foreground as
    // all near, so that case is answered here.
    if is_empty(image) || image.iter().all(|&p| p == 0) {
        return GrayImage::new(image.width(), image.height());
    }
    imageproc::morphology::dilate(image, Norm::LInf, radius)
}
