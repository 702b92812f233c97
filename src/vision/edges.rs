//! Gradients and edges, by imageproc: the 3×3 Sobel operator and Canny's
//! detector (Gaussian σ = 1.4, non-maximum suppression, hysteresis).

use super::{invalid, is_empty, GrayImage};
use crate::error::Result;

/// Sobel derivatives of an image, row-major, edge pixels replicated at the
/// border. `gx` grows to the right, `gy` downwards (a bright-to-the-right
/// step gives `gx > 0`).
#[derive(Debug, Clone, PartialEq)]
pub struct Gradients {
    pub gx: Vec<f32>,
    pub gy: Vec<f32>,
    pub width: u32,
    pub height: u32,
}

impl Gradients {
    /// |∇I| at (x, y); 0 outside.
    pub fn magnitude(&self, x: u32, y: u32) -> f32 {
        if x >= self.width || y >= self.height {
            return 0.0;
        }
        let i = y as usize * self.width as usize + x as usize;
        self.gx[i].hypot(self.gy[i])
    }
}

/// The 3×3 Sobel gradients (unnormalised: a unit step gives 4).
pub fn sobel_gradients(image: &GrayImage) -> Gradients {
    let (width, height) = image.dimensions();
    if is_empty(image) {
        return Gradients {
            gx: Vec::new(),
            gy: Vec::new(),
            width,
            height,
        };
    }
    let gx = imageproc::gradients::horizontal_sobel(image);
    let gy = imageproc::gradients::vertical_sobel(image);
    Gradients {
        gx: gx.iter().map(|&v| v as f32).collect(),
        gy: gy.iter().map(|&v| v as f32).collect(),
        width,
        height,
    }
}

/// Canny edges (255 on an edge, 0 elsewhere): hysteresis between `low` and
/// `high` on the Sobel magnitude of the image blurred with σ = 1.4. Errors
/// when the thresholds are not finite, negative, or `low > high`. Images
/// under 3 pixels in either direction have no edge.
pub fn canny(image: &GrayImage, low: f32, high: f32) -> Result<GrayImage> {
    if !(low.is_finite() && high.is_finite() && low >= 0.0 && low <= high) {
        return Err(invalid(format!(
            "canny: thresholds must be finite with 0 <= low <= high (low {low}, high {high})"
        )));
    }
    if image.width() < 3 || image.height() < 3 {
        return Ok(GrayImage::new(image.width(), image.height()));
    }
    Ok(imageproc::edges::canny(image, low, high))
}
